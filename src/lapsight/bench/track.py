"""``lapsight bench track``: the 2D tracker against ground truth and against peers, same frames.

On synthetic sessions (rendered once into a cache folder) it measures, for our tracker:

* corner error on frames whose band is ``visible`` and that we call ``detected`` (median, p95);
* detection rate: ``detected`` among ``visible`` band-frames;
* centroid error while the band is ``partial``, ``occluded`` or ``out_of_view`` in gaps of up to
  0.5 s (where the truth has all four corners), and how often we still give a position; and
  the same over every such frame, whatever the gap's length;
* identity swaps: band-frames whose reported centroid is nearer the other band's true centroid;
* tracking time per frame for both instruments (decode excluded; median, p99) and the throughput
  of decode + tracking against decode alone;

the paper's own corner finding (Canny + Hough + trapezoid selection) in the same windows on the
same frames, against our sub-pixel edge fits; and, as baselines run on the very same decoded
frames: a naive full-frame HSV + largest-contour
detector (what the paper's dynamic ROI avoids), and OpenCV's CSRT and KCF trackers initialised
from the first frame's true band box (what a user would otherwise pick): centroid error and
frames per second.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lapsight.bench.results import Summary
from lapsight.bench.stats import machine
from lapsight.detection.color import BandColor
from lapsight.detection.corners import measure_band_hough, regroup
from lapsight.formats import read_truth
from lapsight.processing import FrameProcessor
from lapsight.rig import load_rig
from lapsight.sources.video import FrameSource
from lapsight.synthetic.session import SynthOptions, write_session
from lapsight.tracking.tracker import DETECTED, LOST, MarkerTracker

GAP_MAX_S = 0.5


@dataclass(frozen=True, slots=True)
class TrackAccuracy:
    """Our 2D tracker on one scenario against the truth (the module's docstring says what each
    figure is); None where no frame had it."""

    corner_error_px: Summary | None
    detection_rate: float | None
    gap_centroid_error_px: Summary | None
    gap_frames: int
    hidden_centroid_error_px: Summary | None
    gap_frames_with_position: int
    identity_swaps: int
    track_ms: Summary
    fps: float
    paper_hough_corner_error_px: Summary | None
    paper_hough_failed: int


@dataclass(frozen=True, slots=True)
class PeerResult:
    """A baseline tracker on the same frames: centroid error on visible frames, and speed."""

    centroid_error_px: Summary | None
    visible_frames_without_estimate: int
    track_ms: Summary
    fps: float


@dataclass(frozen=True, slots=True)
class TrackSpeed:
    """Tracking time per frame at one size (best of ``passes``, and every pass) and the
    throughput of decoding and tracking against decoding alone."""

    track_ms: Summary
    track_ms_every_pass: Summary
    passes: int
    decode_only_fps: float
    decode_and_track_fps: float
    throughput_ratio: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackBench:
    """``bench track``'s result: accuracy and peers by scenario, speed by size ("640x480")."""

    benchmark: str = "track"
    jpeg_quality: int
    machine: dict[str, object]
    accuracy: dict[str, TrackAccuracy]
    speed: dict[str, TrackSpeed]
    peers: dict[str, dict[str, PeerResult]]


def ensure_session(
    cache: Path,
    scenario: str,
    width: int,
    height: int,
    seconds: float | None,
    quality: int,
    progress: Callable[[str], None],
) -> Path:
    """The rendered session for these settings, rendering it into ``cache`` if missing. A
    session is rendered into a ``.partial`` folder renamed when complete, so an interrupted
    run leaves nothing that looks finished."""
    from lapsight.synthetic.scenarios import revision_tag

    tag = f"{scenario}-{width}x{height}-q{quality}" + (f"-{seconds:g}s" if seconds else "")
    tag += revision_tag(scenario)
    out = cache / tag
    if not (out / "truth.csv").exists():
        progress(f"rendering {tag} (cached for later runs)")
        partial = cache / f"{tag}.partial"
        if partial.exists():
            shutil.rmtree(partial)
        write_session(
            partial,
            SynthOptions(
                scenario=scenario,
                width=width,
                height=height,
                jpeg_quality=quality,
                seconds=seconds,
                preview=False,
            ),
            progress=lambda i, n: progress(f"rendering {tag}: {i}/{n}") if i % 50 == 0 else None,
        )
        if out.exists():
            shutil.rmtree(out)
        partial.rename(out)
    return out


def _truth_arrays(truth, names: Sequence[str], n_frames: int):
    """Per instrument: corners (F, 4, 2) and visibility (F,) indexed by frame."""
    out = {}
    for name in names:
        t = truth.for_instrument(name)
        corners = np.full((n_frames, 4, 2), np.nan)
        vis = np.full(n_frames, "out_of_view", dtype=object)
        k = t.frame < n_frames
        corners[t.frame[k]] = t.corners_px[k]
        vis[t.frame[k]] = t.visibility[k]
        out[name] = (corners, vis)
    return out


def _short_gaps(vis: np.ndarray, fps: float) -> np.ndarray:
    """Frames inside runs of non-visible frames no longer than GAP_MAX_S."""
    mask = np.zeros(len(vis), bool)
    i = 0
    while i < len(vis):
        if vis[i] != "visible":
            j = i
            while j < len(vis) and vis[j] != "visible":
                j += 1
            if (j - i) / fps <= GAP_MAX_S + 1e-9:
                mask[i:j] = True
            i = j
        else:
            i += 1
    return mask


def _hough_corners(tracker: MarkerTracker, image: np.ndarray, ob) -> np.ndarray | None:
    """The paper's Canny + Hough corners in the window our tracker searched (same input)."""
    tr = next(t for t in tracker.trackers if t.name == ob.instrument)
    x0, y0, x1, y1 = ob.roi
    window = image[y0:y1, x0:x1]
    hull = regroup(tr.color.mask(window), tr.cfg.min_part_px * tr.s * tr.s)
    if hull is None:
        return None
    toward = tr.toward_trocar(np.array(hull.rect[0]) + (x0, y0))
    return measure_band_hough(window, (x0, y0), hull, tr.cam, toward)


def _ours(session: Path, progress, hough: bool = False) -> TrackAccuracy:
    rig = load_rig(session / "rig.toml")
    names = [i.name for i in rig.instruments]
    tracker = FrameProcessor(rig, estimator=None).tracker  # the 2D stage alone
    got: dict[str, list] = {n: [] for n in names}
    truth_t = read_truth(session / "truth.csv")
    truth = _truth_arrays(truth_t, names, int(truth_t.frame.max()) + 1)
    hough_err: list[float] = []
    hough_missing = 0
    ms = []
    with FrameSource(session / "video.avi") as src:
        fps = src.fps
        for fr in src:
            if fr.image is None:
                continue
            t0 = time.perf_counter()
            obs = tracker(fr.image, fr.time_s)
            ms.append((time.perf_counter() - t0) * 1e3)
            for ob in obs:
                got[ob.instrument].append((ob.status, ob.corners_px))
                tc, vis = truth[ob.instrument]
                if hough and ob.status == DETECTED and vis[fr.index] == "visible":
                    hc = _hough_corners(tracker, fr.image, ob)
                    if hc is None:
                        hough_missing += 1
                    else:
                        hough_err.extend(np.linalg.norm(hc - tc[fr.index], axis=1))
            if fr.index % 100 == 0:
                progress(f"ours: frame {fr.index}")
    n = len(ms)
    corner_err, cent_gap, cent_hidden = [], [], []
    visible, detected, swaps, gap_frames, gap_given = 0, 0, 0, 0, 0
    for k, name in enumerate(names):
        tc, vis = truth[name]
        other = truth[names[1 - k]][0] if len(names) == 2 else None
        gaps = _short_gaps(vis, fps)
        for f, (status, c) in enumerate(got[name][:n]):
            if vis[f] == "visible":
                visible += 1
                if status == DETECTED:
                    detected += 1
                    corner_err.extend(np.linalg.norm(c - tc[f], axis=1))
            elif np.isfinite(tc[f]).all():
                err = float(np.linalg.norm(c.mean(0) - tc[f].mean(0))) if status != LOST else None
                if err is not None:
                    cent_hidden.append(err)
                if gaps[f]:
                    gap_frames += 1
                    if err is not None:
                        gap_given += 1
                        cent_gap.append(err)
            if (
                status != LOST
                and other is not None
                and np.isfinite(tc[f]).all()
                and np.isfinite(other[f]).all()
            ):
                own = np.linalg.norm(c.mean(0) - tc[f].mean(0))
                if np.linalg.norm(c.mean(0) - other[f].mean(0)) < own:
                    swaps += 1
    return TrackAccuracy(
        corner_error_px=Summary.maybe(corner_err, "px"),
        detection_rate=detected / visible if visible else None,
        gap_centroid_error_px=Summary.maybe(cent_gap, "px"),
        gap_frames=gap_frames,
        hidden_centroid_error_px=Summary.maybe(cent_hidden, "px"),
        gap_frames_with_position=gap_given,
        identity_swaps=swaps,
        track_ms=Summary.of(ms),
        fps=1e3 / float(np.mean(ms)),
        paper_hough_corner_error_px=Summary.maybe(hough_err, "px"),
        paper_hough_failed=hough_missing,
    )


def _track_speed(session: Path, passes: int = 3) -> tuple[Summary, Summary]:
    """Tracking time per frame for both instruments, decode excluded: the clip is decoded into
    memory first (no decoding thread competes with the tracker), then tracked ``passes`` times
    by a fresh tracker (the same work each time: it is deterministic). Each frame's time is the
    least over the passes, timeit's convention: on a shared machine interference only adds.
    Returns the best-of-passes summary and that of every pass pooled."""
    rig = load_rig(session / "rig.toml")
    with FrameSource(session / "video.avi", prefetch=0) as src:
        frames = [(fr.image, fr.time_s) for fr in src if fr.image is not None]
    times = np.empty((passes, len(frames)))
    for p in range(passes):
        tracker = FrameProcessor(rig, estimator=None).track
        for i, (image, t) in enumerate(frames):
            t0 = time.perf_counter()
            tracker(image, t)
            times[p, i] = (time.perf_counter() - t0) * 1e3
    return Summary.of(times.min(axis=0)), Summary.of(times.ravel())


def _decode_only(session: Path) -> float:
    """Frames per second of decoding the video alone."""
    cap = cv2.VideoCapture(str(session / "video.avi"))
    n, t0 = 0, time.perf_counter()
    while cap.read()[0]:
        n += 1
    return n / (time.perf_counter() - t0)


def _decode_and_track(session: Path) -> float:
    """Frames per second of decoding and tracking, as ``lapsight track`` runs them: decoding a
    few frames ahead in a thread while the tracker works on the current one."""
    rig = load_rig(session / "rig.toml")
    tracker = FrameProcessor(rig, estimator=None).track
    n, t0 = 0, time.perf_counter()
    with FrameSource(session / "video.avi", prefetch=4) as src:
        for fr in src:
            if fr.image is not None:
                tracker(fr.image, fr.time_s)
                n += 1
    return n / (time.perf_counter() - t0)


def _peers(session: Path, progress) -> dict[str, PeerResult]:
    """Naive full-frame detector, CSRT and KCF: centroid error on visible frames, fps."""
    rig = load_rig(session / "rig.toml")
    names = [i.name for i in rig.instruments]
    colors = {
        i.name: BandColor.from_hsv(i.marker.hsv_low, i.marker.hsv_high) for i in rig.instruments
    }
    truth_t = read_truth(session / "truth.csv")
    n_frames = int(truth_t.frame.max()) + 1
    truth = _truth_arrays(truth_t, names, n_frames)
    results: dict[str, PeerResult] = {}
    for method in ("naive full-frame HSV", "OpenCV CSRT", "OpenCV KCF"):
        errs, lost, ms = [], 0, []
        trackers: dict[str, cv2.Tracker] = {}
        cap = cv2.VideoCapture(str(session / "video.avi"))
        f = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            t0 = time.perf_counter()
            est = {}
            if method.startswith("naive"):
                hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
                for name in names:
                    lo, hi = colors[name].ranges[0]
                    mask: np.ndarray = cv2.inRange(hsv, lo, hi)
                    for lo2, hi2 in colors[name].ranges[1:]:
                        mask |= cv2.inRange(hsv, lo2, hi2)
                    cnts, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                    if cnts:
                        mo = cv2.moments(max(cnts, key=cv2.contourArea))
                        if mo["m00"] > 0:
                            est[name] = np.array([mo["m10"], mo["m01"]]) / mo["m00"]
            else:
                for name in names:
                    if name not in trackers:
                        c = truth[name][0][0]
                        if not np.isfinite(c).all():
                            continue
                        x, y, w, h = cv2.boundingRect(np.round(c).astype(np.int32))
                        tr = (
                            cv2.TrackerCSRT.create()
                            if "CSRT" in method
                            else cv2.TrackerKCF.create()
                        )
                        tr.init(img, (x, y, max(w, 4), max(h, 4)))
                        trackers[name] = tr
                        est[name] = c.mean(axis=0)
                        continue
                    ok2, box = trackers[name].update(img)
                    if ok2:
                        x, y, w, h = box
                        est[name] = np.array([x + w / 2, y + h / 2])
            ms.append((time.perf_counter() - t0) * 1e3)
            for name in names:
                tc, vis = truth[name]
                if f < len(vis) and vis[f] == "visible":
                    if name in est:
                        errs.append(float(np.linalg.norm(est[name] - tc[f].mean(axis=0))))
                    else:
                        lost += 1
            f += 1
            if f % 100 == 0:
                progress(f"{method}: frame {f}")
        results[method] = PeerResult(
            centroid_error_px=Summary.maybe(errs, "px"),
            visible_frames_without_estimate=lost,
            track_ms=Summary.of(ms),
            fps=1e3 / float(np.mean(ms)),
        )
    return results


def bench_track(
    cache: Path,
    accuracy_resolution: tuple[int, int] = (1920, 1080),
    speed_resolutions: Sequence[tuple[int, int]] = ((640, 480), (1280, 720), (1920, 1080)),
    box_seconds: float | None = 60.0,
    quality: int = 85,
    peers: bool = True,
    progress: Callable[[str], None] = lambda s: None,
    accuracy: bool = True,
    suturing_seconds: float | None = None,
    speed_seconds: float = 8.0,
) -> TrackBench:
    """Run the benchmark (``accuracy`` False: the speed part only). ``suturing_seconds`` and
    ``speed_seconds`` shorten the suturing clips (None: the whole scenario), for small runs."""
    cv2.setNumThreads(1)
    w, h = accuracy_resolution
    accuracy_out: dict[str, TrackAccuracy] = {}
    peers_out: dict[str, dict[str, PeerResult]] = {}
    speed_out: dict[str, TrackSpeed] = {}
    scenarios = (("box-edges", box_seconds), ("suturing", suturing_seconds))
    for scenario, secs in scenarios if accuracy else ():
        session = ensure_session(cache, scenario, w, h, secs, quality, progress)
        progress(f"{scenario}: tracking")
        accuracy_out[scenario] = _ours(session, progress, hough=True)
        if peers:
            peers_out[scenario] = _peers(session, progress)
    passes = 3
    for sw, sh in speed_resolutions:
        session = ensure_session(cache, "suturing", sw, sh, speed_seconds, quality, progress)
        progress(f"speed {sw}x{sh}")
        best, every = _track_speed(session, passes)
        # Throughputs: the best of 3 runs each (interference only slows a run down).
        dec = max(_decode_only(session) for _ in range(3))
        both = max(_decode_and_track(session) for _ in range(3))
        speed_out[f"{sw}x{sh}"] = TrackSpeed(best, every, passes, dec, both, both / dec)
    return TrackBench(
        jpeg_quality=quality,
        machine=machine(),
        accuracy=accuracy_out,
        speed=speed_out,
        peers=peers_out,
    )
