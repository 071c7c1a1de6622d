"""Offline runs that wire the stages: frames -> 2D tracking -> 3D tips -> trajectory CSV
(+ overlay video).

Without a camera pose in the rig, the box's pose is found from the pad in the first frame
(:func:`lapsight.pose.pad.ensure_pose`) before tracking starts.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypedDict

import numpy as np

from lapsight.errors import LapsightError, RigError
from lapsight.formats import TrajectoryWriter, read_trajectory, read_truth
from lapsight.pose.estimators import DiameterEstimate, ModelConfig, ModelEstimator
from lapsight.pose.lags import DEFAULT_SMOOTH_S
from lapsight.pose.smoother import LagSmoother, SessionSmoother
from lapsight.processing import FrameProcessor
from lapsight.rig import Rig
from lapsight.sinks.outputs import SpaceLimits, check_output_folder
from lapsight.sinks.overlay import OverlayWriter, draw
from lapsight.sources.jpeg import JpegError
from lapsight.sources.video import Frame, FrameSource
from lapsight.tracking.log import ObservationLog
from lapsight.tracking.tracker import DETECTED

#: If an instrument has not been detected once in this many first frames, say so.
NOTHING_FOUND_FRAMES = 25
#: An instrument detected in at least this many frames of which under 10 % give a 3D pose has a
#: band the rig's geometry cannot explain: say so and fail the run (its rows are all written).
IMPOSSIBLE_MIN_FRAMES = 10


@dataclass
class TrackResult:
    """What a tracking run did: frames read, per instrument the count of each status, the
    tracking time per frame (ms, decode excluded) and the 3D estimation's, the problems met (one
    line each), the rig used (with the pose found from the pad, if it was) and that pose.
    ``frames_written``: frames whose rows are in the trajectory; ``interrupted``: the run was
    asked to stop (``stop``) before the source ended."""

    frames: int = 0
    frames_written: int = 0
    interrupted: bool = False
    status: dict[str, Counter] = field(default_factory=dict)
    track_ms: list[float] = field(default_factory=list)
    estimate_ms: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    rig: Rig | None = None
    pad_pose: object | None = None
    measured_3d: dict[str, int] = field(default_factory=dict)
    impossible: list[str] = field(default_factory=list)
    diameters: dict[str, DiameterEstimate] = field(default_factory=dict)
    bands_path: Path | None = None
    #: How the frames were decoded ("roi", "full", "opencv"); for "roi" the pixels decoded
    #: (margins included) and the frames where the tracker needed more than was decoded ahead.
    decode: str = "opencv"
    decoded_px: int = 0
    decode_misses: int = 0


def track_video(
    source: str | Path,
    rig: Rig,
    out: str | Path,
    overlay: str | Path | None = None,
    fps: float | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    warn: Callable[[str], None] | None = None,
    estimator: str = "model",
    smooth_s: float = DEFAULT_SMOOTH_S,
    stop: threading.Event | None = None,
    space: SpaceLimits | None = None,
    model: ModelConfig | None = None,
    fsync: bool = False,
    decode: str = "roi",
) -> TrackResult:
    """Track every frame of ``source`` and write the trajectory to ``out``, the tips in 3D with
    the estimator called ``estimator`` ("model" or "paper", :mod:`lapsight.pose.estimators`).
    ``smooth_s`` > 0: the model estimator's tips are smoothed over that many seconds of later
    frames (:mod:`lapsight.pose.smoother`; rows are written that much later); 0: causal, as
    the live station. ``model``: the model estimator's settings (None: its defaults; the
    docs' ablations change one of them). ``fsync``: every flush of the trajectory also goes to
    the disk (``os.fsync``). ``decode``: how a Motion-JPEG file's frames are decoded
    (:class:`~lapsight.sources.video.FrameSource`): "roi" only the tracker's windows (decoded
    ahead on a second core, the rest on demand: the same pixels where the tracker reads, so
    the same trajectory as "full"), "full" every pixel, "opencv" through OpenCV's VideoCapture.

    Frames that cannot be decoded, or whose size is not the rig's, are reported through ``warn``
    and skipped (no rows); every frame tracked is written as it comes. A first decoded frame
    of another size than the rig's camera stops the run before anything is written: RigError
    (the rig is not this camera's, or not at this resolution).

    The output folders are checked first (writable, free space against ``space``: OutputError
    before any frame is read). Once ``stop`` is set the run ends after the frame in hand, the
    smoother's window is flushed and ``result.interrupted`` is True: the trajectory then holds
    every frame tracked. An exception part way (KeyboardInterrupt included) flushes them too."""
    result = TrackResult()
    say = warn or (lambda msg: None)
    for path, what in ((out, "trajectory"), (overlay, "overlay")):
        if path is not None:
            low = check_output_folder(Path(path).parent, space, what=what)
            if low:
                say(low)
    W, H = rig.camera.width, rig.camera.height
    names = [ins.name for ins in rig.instruments]
    result.status = {n: Counter() for n in names}
    seen = dict.fromkeys(names, False)
    result.measured_3d = dict.fromkeys(names, 0)
    proc: FrameProcessor | None = None
    smoother: LagSmoother | None = None
    lag = 0
    kept = ObservationLog(names)  # compact: a long video's frames are many
    if overlay is not None and decode == "roi":
        decode = "full"  # the overlay draws every pixel of every frame
    with contextlib.ExitStack() as stack:
        frames = stack.enter_context(
            FrameSource(
                source, fps, prefetch=_PREFETCH.get(decode, 4), decode=decode,
                workers=_WORKERS.get(decode, 1), note=say,
            )
        )  # fmt: skip
        result.decode = frames.decode
        lookahead = _PREFETCH.get(decode, 4) + _WORKERS.get(decode, 1)
        stream = _first_frame_fits(frames, rig, source)
        traj = stack.enter_context(
            TrajectoryWriter(out, corners=True, uncertainty=True, fsync=fsync)
        )
        ov = OverlayWriter(overlay, frames.fps, (W, H)) if overlay else None
        try:
            for fr in stream:
                if stop is not None and stop.is_set():
                    result.interrupted = True
                    break
                result.frames += 1
                if progress:
                    progress(fr.index + 1, frames.frame_count)
                if fr.image is None:
                    msg = f"{source}: {fr.error}; skipped (the frame is left out of {out})"
                    result.problems.append(msg)
                    say(msg)
                    continue
                h, w = fr.image.shape[:2]
                if (w, h) != (W, H):
                    msg = (
                        f"{source}: frame {fr.index} is {w}x{h} but the rig's camera is "
                        f"{W}x{H}; skipped (calibrate for this resolution or give the rig "
                        "that matches the video)"
                    )
                    result.problems.append(msg)
                    say(msg)
                    continue
                region = fr.region
                if proc is None:
                    where = f"frame {fr.index} of {source}"
                    first = region.full() if region is not None else fr.image
                    proc = FrameProcessor.from_rig(rig, first, estimator, model, where)
                    rig, result.pad_pose = proc.rig, proc.pad_pose
                    for msg in proc.warnings:
                        result.problems.append(msg)
                        say(msg)
                    lag = round(smooth_s * frames.fps) if estimator == "model" else 0
                    est = proc.estimator
                    smoother = (
                        LagSmoother(est, lag)
                        if lag > 0 and isinstance(est, ModelEstimator)
                        else None
                    )
                    result.rig = rig
                t0 = time.perf_counter()
                ahead = region.decodes if region is not None else 0
                try:
                    obs = proc.track(fr.image, fr.time_s, region.need if region else None)
                except JpegError as exc:  # corrupt data met where the tracker looked
                    msg = f"{source}: frame {fr.index}: {exc}; skipped (left out of {out})"
                    result.problems.append(msg)
                    say(msg)
                    continue
                t1 = time.perf_counter()
                tips = proc.estimate(obs, fr.time_s)
                result.track_ms.append((t1 - t0) * 1e3)
                result.estimate_ms.append((time.perf_counter() - t1) * 1e3)
                if region is not None:
                    result.decoded_px += region.decoded_px
                    result.decode_misses += region.decodes > ahead
                    frames.hint(proc.regions_ahead(fr.time_s, frames.fps, lookahead))
                for ob in obs:
                    seen[ob.instrument] |= ob.status == DETECTED
                payload = (fr.index, fr.time_s, obs)
                ready = [(payload, tips)]
                if smoother is not None:
                    # Offline: solved again at the end, once the bands' diameters are known
                    # (_second_pass); what is written meanwhile is kept if the run dies.
                    kept.append(*payload)
                    ready = smoother.push(payload, tips)
                for done, smoothed in ready:
                    _write_rows(traj, result, done, smoothed)
                if ov is not None:
                    px = proc.tip_pixels(tips)  # this frame's causal tips, as live
                    ov.write(draw(fr.image, obs, fr.index, fr.time_s, tips, px))
                if fr.index + 1 == NOTHING_FOUND_FRAMES:
                    for n, ok in seen.items():
                        if not ok:
                            msg = (
                                f"{source}: the rig's colour for {n!r} found nothing in the "
                                f"first {NOTHING_FOUND_FRAMES} frames; check its marker "
                                "colour in the rig (hsv_low/hsv_high or color) and the "
                                "lighting; tracking goes on"
                            )
                            result.problems.append(msg)
                            say(msg)
        finally:
            if smoother is not None:  # the frames still in the window: nothing is lost
                for done, smoothed in smoother.flush():
                    _write_rows(traj, result, done, smoothed)
            if proc is not None and isinstance(proc.estimator, ModelEstimator):
                result.diameters = proc.estimator.diameters(session=True)
            if ov is not None:
                ov.close()
    if kept and proc is not None:  # at the end, or stopped part way: every frame again
        _second_pass(out, result, proc, kept, lag, model, fsync)
    if result.diameters:
        result.bands_path, warnings = write_bands(out, result.diameters, say)
        result.problems.extend(warnings)
    for n in names:
        detected = result.status[n][DETECTED]
        if detected >= IMPOSSIBLE_MIN_FRAMES and result.measured_3d[n] < 0.1 * detected:
            ins = rig.instrument(n)
            m = ins.marker
            d = result.diameters.get(n)
            fitted = f" (its fitted diameter {d.diameter_mm:.2f} mm)" if d and d.frames else ""
            msg = (
                f"{source}: {n!r}'s band was detected in {detected} frames but no 3D pose "
                f"fits it in {detected - result.measured_3d[n]} of them: its outline is "
                f"impossible for a {m.band_prior_mm:g} mm x {m.length_mm:g} mm band{fitted} "
                "on a shaft "
                f"through the trocar at {list(ins.trocar_mm)} seen by this camera; check "
                "marker.diameter_mm, length_mm and trocar_mm in the rig (lapsight calibrate "
                "trocars) and the camera's intrinsics (lapsight calibrate camera)"
            )
            result.problems.append(msg)
            result.impossible.append(n)
            say(msg)
    misfits = proc.tracker.width_misfits() if proc is not None else {}
    for n, (misfit_frames, diameter) in misfits.items():
        detected = result.status[n][DETECTED]
        if misfit_frames >= IMPOSSIBLE_MIN_FRAMES and detected < 0.1 * (detected + misfit_frames):
            # The 2D stage takes nothing for the band that no band of the rig's size about its
            # trocar can be: a band of another diameter is not detected at all.
            m = rig.instrument(n).marker
            msg = (
                f"{source}: {n!r}'s band was not found: in {misfit_frames} frames a blob of its "
                f"colour lay on a shaft toward its trocar with a band's length, but as wide as a "
                f"{diameter:.1f} mm band, where the rig has {m.band_prior_mm:g} mm; a band of "
                "the rig's size cannot look like that, so it was not taken for the band; check "
                "marker.diameter_mm (the shaft's diameter under the tape), band_diameter_mm, "
                "length_mm and trocar_mm in the rig"
            )
            result.problems.append(msg)
            if n not in result.impossible:
                result.impossible.append(n)
            say(msg)
    return result


#: The decoding threads' lead (frames queued) and count per decode mode: a region decoded
#: ahead comes from a prediction that many frames old, so the lead is kept short.
_PREFETCH = {"roi": 1, "full": 3, "opencv": 4}
#: One thread decodes the regions: a second decodes its frame from a staler prediction and
#: takes a core from the tracker (scripts/frame_cost.py workers, 2 cores, 2026-12-25: 1920x1080
#: 2.7-3.3 s against 2.9-3.9 s; 1280x720 2.1-3.6 s against 2.2-3.6 s); every pixel of a 1080p
#: frame takes two (3.2-4.3 s against 3.9-5.5 s with one).
_WORKERS = {"roi": 1, "full": 2, "opencv": 1}
#: A band diameter fitted this far (relative) from the rig's is worth a warning: tape alone
#: adds up to about 12 %.
DIAMETER_WARN = 0.15


def bands_path(out: str | Path) -> Path:
    """The sidecar beside a trajectory: what the estimator found of each band
    (``traj.csv`` -> ``traj.bands.json``; the CSV stays as docs/formats.md documents it)."""
    out = Path(out)
    return out.with_name(out.stem + ".bands.json")


def write_bands(out, diameters: dict[str, DiameterEstimate], say) -> tuple[Path | None, list]:
    """Write :func:`bands_path` beside the trajectory ``out`` and warn (``say``) of a diameter
    far from the rig's. Returns the file written (None if it could not be) and the warnings."""
    rows, problems = [], []
    for n, d in diameters.items():
        row = d.as_dict()
        row["far_from_rig"] = bool(d.frames and abs(d.change) > DIAMETER_WARN)
        rows.append(row)
        if row["far_from_rig"]:
            msg = (
                f"{n!r}: the band's fitted diameter is {d.diameter_mm:.2f} mm, "
                f"{100 * d.change:+.0f} % from the rig's {d.prior_mm:g} mm (tape adds up to "
                "about 12 %): check marker.diameter_mm and length_mm (measure the band with a "
                "ruler), trocar_mm (lapsight calibrate trocars) and the camera's intrinsics"
            )
            problems.append(msg)
            say(msg)
        if d.held:
            msg = (
                f"{n!r}: the band's widths say {d.held_mm:.2f} mm, thinner than the shaft under "
                f"its tape (the rig's diameter_mm {d.shaft_mm:g} mm); its diameter is held at "
                f"{d.diameter_mm:.2f} mm. Tape cannot make a band thinner than its shaft: check "
                "marker.diameter_mm, trocar_mm (lapsight calibrate trocars) and the camera's "
                "intrinsics"
            )
            problems.append(msg)
            say(msg)
    path = bands_path(out)
    try:
        path.write_text(json.dumps({"instruments": rows}, indent=2) + "\n")
    except OSError as exc:
        say(f"{path}: cannot write the band estimates ({exc.strerror}); the trajectory is kept")
        return None, problems
    return path, problems


def _splice_backward(proc: FrameProcessor, first: ModelEstimator, kept, model) -> None:
    """The session's 3D run backward in time (the frames' times mirrored: the filter steps
    forward), the bands' diameters estimated as the first pass did; its measurements then
    stand in for the first pass's over its first frames, up to where the two agree
    (:meth:`~lapsight.pose.estimators.ModelEstimator.splice_backward`)."""
    back = proc.new_estimator("model", model)
    assert isinstance(back, ModelEstimator)
    t_end = kept[-1][1]
    for payload in reversed(kept):
        back(payload[2], t_end - payload[1])
    first.splice_backward(back, t_end)


def resolve_offline(proc: FrameProcessor, kept, lag: int, model: ModelConfig | None = None):
    """The offline 3D, frame by frame: every kept frame's ``(index, time_s, observations)``
    again, through a fresh model estimator whose bands' diameters follow ``proc``'s
    estimator's measurements from both sides of each frame
    (:meth:`~lapsight.pose.estimators.ModelEstimator.diameter_schedules`: the first frames' tips
    do not carry the estimate's start, nor the last minute's light the whole session),
    smoothed: with ``lag`` > 0 over the whole session, robustly (each fit judged by the frames
    before and after it: :class:`~lapsight.pose.smoother.SessionSmoother`; with
    ``ModelConfig(offline_session=False)`` the fixed-lag smoother over ``lag`` frames instead),
    0: the causal filter. Yields ``(payload, tips)`` in frame order (the session smoother: all
    once the last frame is in). ``lapsight track`` and a live session's stored trajectory both
    come from here."""
    est = proc.new_estimator("model", model)
    assert isinstance(est, ModelEstimator)
    first = proc.estimator
    if isinstance(first, ModelEstimator) and est.cfg.offline_both_ways and kept:
        _splice_backward(proc, first, kept, model)
    plans = first.diameter_schedules() if isinstance(first, ModelEstimator) else {}
    if lag > 0 and est.cfg.offline_session:
        smoother: LagSmoother | SessionSmoother = SessionSmoother(est)
    else:
        smoother = LagSmoother(est, lag)
    for payload in kept:
        for name, (ts, ds) in plans.items():
            est.fix_diameter(name, float(np.interp(payload[1], ts, ds)))
        yield from smoother.push(payload, est(payload[2], payload[1]))
    yield from smoother.flush()


def _second_pass(
    out, result: TrackResult, proc: FrameProcessor, kept, lag: int, model, fsync: bool = False
) -> None:
    """:func:`resolve_offline` into a new trajectory that then replaces the first pass's
    (atomically: a failure or a kill part way leaves the first pass's file as it was),
    counted in ``result`` afresh."""
    out = Path(out)
    tmp = out.with_name(out.name + ".partial")
    counts = (result.frames_written, result.status, result.measured_3d)
    result.frames_written = 0
    result.status = {n: Counter() for n in result.status}
    result.measured_3d = dict.fromkeys(result.measured_3d, 0)
    try:
        with TrajectoryWriter(tmp, corners=True, uncertainty=True, fsync=fsync) as traj:
            for payload, tips in resolve_offline(proc, kept, lag, model):
                _write_rows(traj, result, payload, tips)
        os.replace(tmp, out)
    except BaseException:
        result.frames_written, result.status, result.measured_3d = counts
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _write_rows(traj, result: TrackResult, payload, tips) -> None:
    """One frame's rows (:meth:`~lapsight.formats.TrajectoryWriter.write_frame`), counted in
    ``result``."""
    index, time_s, obs = payload
    result.frames_written += 1
    for ob, tip, status in zip(obs, tips, traj.write_frame(index, time_s, obs, tips), strict=True):
        result.status[ob.instrument][status] += 1
        result.measured_3d[ob.instrument] += tip.status == DETECTED


def _first_frame_fits(frames: FrameSource, rig: Rig, source) -> Iterator[Frame]:
    """The frames of ``frames``, once the first decoded one has been looked at: if its size is
    not the rig's camera's, RigError before anything is written (a video's frames all have one
    size; later frames of another size are skipped one by one)."""
    stream = iter(frames)
    head: list[Frame] = []
    for fr in stream:
        head.append(fr)
        if fr.image is None:
            continue
        h, w = fr.image.shape[:2]
        try:
            check_frame_size(rig, source, w, h, fr.index)
        except RigError:
            stream.close()  # type: ignore[attr-defined]  # a generator: stops the decoder
            raise
        break
    return itertools.chain(head, stream)


#: How many first frames :func:`first_frame_size` reads for one that decodes.
PROBE_FRAMES = 100


def check_frame_size(
    rig: Rig, source: str | Path, w: int, h: int, index: int, done: str = "nothing was tracked"
) -> None:
    """RigError unless a ``w`` x ``h`` px frame (frame ``index`` of ``source``) is the size of
    the rig's camera: one line naming both sizes, what was not done (``done``) and what to do.
    Every entry point that reads a video file with a rig checks its first frame with this
    (:func:`check_source_size`), before anything is tracked or written."""
    W, H = rig.camera.width, rig.camera.height
    if (w, h) != (W, H):
        raise RigError(
            f"{source}: frame {index} is {w}x{h} but the rig's camera ({rig.source}) is "
            f"{W}x{H}; {done}: give the rig made for this camera at {w}x{h} (lapsight calibrate "
            f"camera writes one), or record at {W}x{H}"
        )


def first_frame_size(source: str | Path) -> tuple[int, int, int] | None:
    """``(index, width, height)`` of the first frame of the video file or image folder
    ``source`` that decodes (of its first :data:`PROBE_FRAMES`), None if none does; SourceError
    if it cannot be opened."""
    with FrameSource(source) as frames:
        for fr in itertools.islice(frames, PROBE_FRAMES):
            if fr.image is not None:
                h, w = fr.image.shape[:2]
                return fr.index, w, h
    return None


def check_source_size(source: str | Path, rig: Rig, done: str = "nothing was done") -> None:
    """:func:`check_frame_size` of the first decoded frame of ``source``, when it is a video
    file or an image folder (a camera or a stream is not opened here: the stages check its
    frames as they come). A source that cannot be opened or decoded is left to the command,
    which says so in its own terms."""
    path = Path(source)
    if str(source).isdigit() or not (path.is_file() or path.is_dir()):
        return  # "0" is a camera index to FrameSource, even beside a file of that name
    try:
        found = first_frame_size(path)
    except LapsightError:
        return
    if found is not None:
        index, w, h = found
        check_frame_size(rig, source, w, h, index, done)


class TruthAgreement(TypedDict):
    """:func:`truth_agreement`'s figures: tip errors (3,) per axis x, y, z, mm."""

    detection_rate: float
    corner_error_median_px: float
    corner_error_p95_px: float
    tip_rmse_mm: np.ndarray
    tip_max_mm: np.ndarray
    tip_frames: int


def truth_agreement(traj_path: str | Path, truth_path: str | Path) -> TruthAgreement:
    """How a trajectory agrees with a synthetic session's truth, frame by frame: the share of
    visible band-frames called detected, the corner error (px) of those, and the tip error per
    axis (mm: RMSE and max over the frames with a 3D position)."""
    traj, truth = read_trajectory(traj_path), read_truth(truth_path)
    key = {
        (int(f), str(n)): i
        for i, (f, n) in enumerate(zip(truth.frame, truth.instrument, strict=True))
    }
    errs, tip_err, visible, detected = [], [], 0, 0
    for i in range(len(traj)):
        j = key.get((int(traj.frame[i]), str(traj.instrument[i])))
        if j is None:
            continue
        if np.isfinite(traj.xyz_mm[i]).all():
            tip_err.append(traj.xyz_mm[i] - truth.tip_mm[j])
        if truth.visibility[j] != "visible":
            continue
        visible += 1
        if traj.status[i] == DETECTED and traj.corners_px is not None:
            detected += 1
            errs.extend(np.linalg.norm(traj.corners_px[i] - truth.corners_px[j], axis=1))
    e = np.asarray(errs)
    te = np.abs(np.asarray(tip_err)).reshape(-1, 3)
    return {
        "detection_rate": detected / visible if visible else float("nan"),
        "corner_error_median_px": float(np.median(e)) if e.size else float("nan"),
        "corner_error_p95_px": float(np.percentile(e, 95)) if e.size else float("nan"),
        "tip_rmse_mm": np.sqrt((te**2).mean(axis=0)) if len(te) else np.full(3, np.nan),
        "tip_max_mm": te.max(axis=0) if len(te) else np.full(3, np.nan),
        "tip_frames": len(te),
    }
