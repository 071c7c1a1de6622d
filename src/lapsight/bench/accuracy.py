"""``lapsight bench accuracy``: the tips in 3D against the robot, through ``evaluate``'s protocol.

On the synthetic box-edges scenario (all four boxes, both hands; rendered once into a cache
folder) at 1920x1080, 1280x720 and 640x480, JPEG 85, the 2D tracker runs once per frame and the
3D estimators take the same observations ("model" smoothed over 0.5 s as ``lapsight track``
runs it, "model-causal" the live station's causal filter (what its feedback events use),
"model-live" its 3D readout and live trajectory (the window smoother, 3 frames late), and
"paper"); each one's trajectory is
evaluated against robot.csv (125 Hz) by :func:`lapsight.evaluation.protocol.evaluate_files` with
its defaults (the paper's protocol: synchronised by time, start and end aligned, zero-padding
resampling): max, RMSE and p95 per axis, for ``detected`` frames and for every frame with a
position. Also measured:

* the suturing scenario's crossings and exit: max error per axis over the frames of gaps (runs
  of non-``visible`` frames) up to 0.5 s, against truth.csv frame by frame;
* the 3D estimation's time per instrument per frame (median, p99), both estimators;
* the realistic set-ups at 1920x1080: the camera pose from the pad in the first frame instead of
  the renderer's, and the trocars from ``calibrate trocars`` on a sweep clip.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lapsight.bench.results import EMPTY_IF_NONE, OMIT_IF_NONE, Summary
from lapsight.bench.stats import machine
from lapsight.bench.track import GAP_MAX_S, _short_gaps, _truth_arrays, ensure_session
from lapsight.camera import camera_from_config, pose_from_config
from lapsight.evaluation.protocol import evaluate_files
from lapsight.formats import TrajectoryWriter, read_truth
from lapsight.pipeline import DEFAULT_SMOOTH_S, resolve_offline
from lapsight.pose.estimators import ModelEstimator, PaperEstimator
from lapsight.pose.smoother import LagSmoother, WindowSmoother
from lapsight.processing import FrameProcessor
from lapsight.rig import Rig, load_rig
from lapsight.sources.video import FrameSource

ESTIMATORS = ("model", "model-causal", "model-live", "paper")

Axes = list[float]  # x, y, z (lists, as the JSON holds them)


@dataclass(frozen=True, slots=True)
class AxisErrors:
    """Both instruments together on one frame set: the count, and max |error|, RMSE and p95
    |error| per axis, mm."""

    n: int
    max_abs_mm: Axes
    rmse_mm: Axes
    p95_abs_mm: Axes


@dataclass(frozen=True, slots=True)
class Evaluated:
    """One trajectory through ``evaluate``'s protocol: each instrument's figures (its
    ``InstrumentResult.to_dict()``, the JSON ``evaluate`` writes) and both together on the
    ``detected`` frames and on every frame with a position."""

    instruments: dict[str, dict[str, object]]
    detected: AxisErrors
    positioned: AxisErrors


@dataclass(frozen=True, slots=True)
class GapErrors:
    """One estimator over the frames of short gaps: how many, how many without a position,
    and max |error| and RMSE per axis (None: no frame had a position)."""

    gap_frames: int
    gap_frames_without_position: int
    max_abs_mm: Axes | None
    rmse_mm: Axes | None


@dataclass(frozen=True, slots=True)
class SuturingGaps:
    """The suturing scenario's gaps, by estimator; the JSON puts ``gap_max_s`` beside them."""

    by_estimator: dict[str, GapErrors]
    gap_max_s: float

    def to_json(self) -> dict[str, object]:
        from lapsight.bench.results import to_json

        return {**to_json(self.by_estimator), "gap_max_s": self.gap_max_s}


@dataclass(frozen=True, slots=True)
class EstimateSpeed:
    """An estimator's time per instrument per frame: the least over the passes (``best``)
    and every pass pooled; the JSON holds ``best``'s keys with ``every_pass`` beside them."""

    best: Summary
    every_pass: Summary

    def to_json(self) -> dict[str, object]:
        return {**self.best.to_json(), "every_pass": self.every_pass.to_json()}


@dataclass(frozen=True, slots=True)
class PadPoseRun:
    """The model estimator with the camera pose from the pad, and that pose's error."""

    camera_centre_error_mm: float
    rotation_error_deg: float
    model: Evaluated


@dataclass(frozen=True, slots=True)
class TrocarRun:
    """The model estimator with the pad's pose and the trocars from ``calibrate trocars``:
    each trocar's distance from the truth, its standard deviations per axis and each band's
    diameter found, by instrument."""

    trocar_error_mm: dict[str, float]
    trocar_sd_mm: dict[str, Axes]
    band_diameter_mm: dict[str, float]
    model: Evaluated


@dataclass(frozen=True, slots=True)
class Realistic:
    """The realistic set-ups at the first resolution."""

    pose_from_pad: PadPoseRun
    pose_from_pad_and_trocars: TrocarRun


@dataclass(frozen=True, slots=True, kw_only=True)
class AccuracyBench:
    """``bench accuracy``'s result. ``box_edges``: by size ("1920x1080"), then by estimator;
    the parts not run (``--speed-only``, ``--no-realistic``) are None, written as ``{}``."""

    benchmark: str = "accuracy"
    jpeg_quality: int
    box_seconds: float | None
    machine: dict[str, object]
    box_edges: dict[str, dict[str, Evaluated]] = field(default_factory=dict)
    suturing_gaps: SuturingGaps | None = field(default=None, metadata=EMPTY_IF_NONE)
    estimate_ms_per_instrument: dict[str, EstimateSpeed]
    realistic: Realistic | None = field(default=None, metadata=EMPTY_IF_NONE)
    # Timed in the first size's tracking run too, beside a decoding thread (for the record).
    estimate_ms_beside_decoding: dict[str, Summary] | None = field(
        default=None, metadata=OMIT_IF_NONE
    )


def run_estimators(
    session: Path, rig: Rig, tag: str, progress: Callable[[str], None], video: str = "video.avi"
) -> tuple[dict[str, Path], dict[str, list[float]], dict]:
    """Track the session once; the estimators on the same observations, each writing a
    trajectory into the session folder: "model" as ``lapsight track`` runs it (the frame
    processor with the bands' diameters learnt online and fed back to the 2D, then the whole
    3D solved again with the final diameters and smoothed over the default lag:
    :func:`lapsight.pipeline.resolve_offline`), "model-causal" the live station's causal
    filter (the processor's own), "model-live" the station's 3D readout (that filter's tips
    through :class:`~lapsight.pose.smoother.WindowSmoother`, 3 frames late), and "paper".
    Returns the trajectories, the estimators' times (ms per instrument per frame) and the
    bands' diameters the model found
    (:class:`~lapsight.pose.estimators.DiameterEstimate` by instrument)."""
    cam = camera_from_config(rig.camera)
    pose = pose_from_config(rig.camera)
    proc = FrameProcessor(rig, "model", camera=cam, pose=pose)
    paper = proc.new_estimator("paper")
    assert isinstance(proc.estimator, ModelEstimator)
    live = WindowSmoother(proc.estimator)
    with FrameSource(session / video) as probe:
        fps = probe.fps
    paths = {name: session / f"traj-{tag}-{name}.csv" for name in ESTIMATORS}
    writers = {
        name: TrajectoryWriter(paths[name], corners=True, uncertainty=True) for name in ESTIMATORS
    }
    ms: dict[str, list[float]] = {name: [] for name in ESTIMATORS}
    n_ins = len(rig.instruments)
    kept = []
    try:
        with FrameSource(session / video, prefetch=4) as src:
            for fr in src:
                if fr.image is None:
                    continue
                obs = proc.track(fr.image, fr.time_s)
                payload = (fr.index, fr.time_s, obs)
                kept.append(payload)
                t0 = time.perf_counter()
                tips = proc.estimate(obs, fr.time_s)
                t1 = time.perf_counter()
                writers["model-causal"].write_frame(*payload, tips)
                t2 = time.perf_counter()
                ready = live.push(payload, tips)
                ms["model-live"].append((t1 - t0 + time.perf_counter() - t2) * 1e3 / n_ins)
                for (i_k, t_k, obs_k), tips_k in ready:
                    writers["model-live"].write_frame(i_k, t_k, obs_k, tips_k)
                t2 = time.perf_counter()
                writers["paper"].write_frame(*payload, paper(obs, fr.time_s))
                ms["model-causal"].append((t1 - t0) * 1e3 / n_ins)
                ms["paper"].append((time.perf_counter() - t2) * 1e3 / n_ins)
                if fr.index % 250 == 0:
                    progress(f"{session.name} ({tag}): frame {fr.index}")
        for (i_k, t_k, obs_k), tips_k in live.flush():
            writers["model-live"].write_frame(i_k, t_k, obs_k, tips_k)
        for (i_k, t_k, obs_k), tips_k in resolve_offline(proc, kept, round(DEFAULT_SMOOTH_S * fps)):
            writers["model"].write_frame(i_k, t_k, obs_k, tips_k)
    finally:
        for w in writers.values():
            w.close()
    assert isinstance(proc.estimator, ModelEstimator)
    return paths, ms, proc.estimator.diameters(session=True)


def _evaluated(traj: Path, robot: Path) -> Evaluated:
    """evaluate's protocol: per instrument and frame set, plus both instruments together."""
    ev = evaluate_files(traj, robot)
    both: dict[str, AxisErrors] = {}
    for fs in ("detected", "positioned"):
        rows = [r.stats(fs) for r in ev.instruments]
        n = sum(r.n for r in rows)
        both[fs] = AxisErrors(
            n=n,
            max_abs_mm=np.nanmax([r.max_abs_mm for r in rows], axis=0).tolist(),
            rmse_mm=np.sqrt(
                np.nansum([np.square(r.rmse_mm) * r.n for r in rows], axis=0) / max(n, 1)
            ).tolist(),
            p95_abs_mm=np.nanmax([r.p95_abs_mm for r in rows], axis=0).tolist(),
        )
    return Evaluated(
        instruments={r.instrument: r.to_dict() for r in ev.instruments},
        detected=both["detected"],
        positioned=both["positioned"],
    )


def _gap_errors(session: Path, traj: Path, rig: Rig) -> GapErrors:
    """Max and RMSE per axis over the frames of short gaps (truth.csv, frame by frame)."""
    from lapsight.formats import read_trajectory

    truth = read_truth(session / "truth.csv")
    n_frames = int(truth.frame.max()) + 1
    names = [i.name for i in rig.instruments]
    vis = _truth_arrays(truth, names, n_frames)
    tr = read_trajectory(traj)
    errs, frames, lost = [], 0, 0
    for name in names:
        t_tip = truth.for_instrument(name)
        tip = np.full((n_frames, 3), np.nan)
        tip[t_tip.frame] = t_tip.tip_mm
        gaps = _short_gaps(vis[name][1], 25.0)
        mine = tr.for_instrument(name)
        for f, xyz in zip(mine.frame, mine.xyz_mm, strict=True):
            if f < n_frames and gaps[f]:
                frames += 1
                if np.isfinite(xyz).all():
                    errs.append(np.abs(xyz - tip[f]))
                else:
                    lost += 1
    e = np.asarray(errs).reshape(-1, 3)
    return GapErrors(
        gap_frames=frames,
        gap_frames_without_position=lost,
        max_abs_mm=e.max(axis=0).tolist() if len(e) else None,
        rmse_mm=np.sqrt((e**2).mean(axis=0)).tolist() if len(e) else None,
    )


def _estimate_speed(
    cache: Path,
    quality: int,
    progress,
    passes: int = 3,
    size: tuple[int, int] = (1920, 1080),
    seconds: float = 8.0,
) -> dict[str, EstimateSpeed]:
    """The 3D estimators' time per instrument per frame, on the observations of the 8 s
    suturing clip at 1920x1080 (tracked first, kept in memory): like ``bench track``'s speed,
    nothing else runs meanwhile (no decoding thread), and each frame's time is the least over
    ``passes`` passes of a fresh estimator (timeit's convention)."""
    session = ensure_session(cache, "suturing", *size, seconds, quality, progress)
    rig = load_rig(session / "rig.toml")
    cam, pose = camera_from_config(rig.camera), pose_from_config(rig.camera)
    assert pose is not None  # the synthetic sessions' rigs have a camera pose
    proc = FrameProcessor(rig, "model", camera=cam, pose=pose)
    progress("3D speed: tracking the clip")
    with FrameSource(session / "video.avi") as src:
        fps = src.fps
        frames = [
            (fr.time_s, proc.track(fr.image, fr.time_s)) for fr in src if fr.image is not None
        ]
    n_ins = len(rig.instruments)
    out: dict[str, EstimateSpeed] = {}
    for name in ESTIMATORS:
        times = np.empty((passes, len(frames)))
        for p in range(passes):
            est: PaperEstimator | ModelEstimator
            smoother: LagSmoother | WindowSmoother | None = None
            if name == "paper":
                est = proc.new_estimator("paper")
            else:
                model_est = proc.new_estimator("model")
                assert isinstance(model_est, ModelEstimator)
                est = model_est
                if name == "model":
                    smoother = LagSmoother(model_est, round(DEFAULT_SMOOTH_S * fps))
                elif name == "model-live":
                    smoother = WindowSmoother(model_est)
            for i, (t, obs) in enumerate(frames):
                t0 = time.perf_counter()
                tips = est(obs, t)
                if smoother is not None:
                    smoother.push(i, tips)
                times[p, i] = (time.perf_counter() - t0) * 1e3 / n_ins
        out[name] = EstimateSpeed(Summary.of(times.min(axis=0)), Summary.of(times.ravel()))
    return out


def bench_accuracy(
    cache: Path,
    resolutions: Sequence[tuple[int, int]] = ((1920, 1080), (1280, 720), (640, 480)),
    box_seconds: float | None = None,
    quality: int = 85,
    realistic: bool = True,
    progress: Callable[[str], None] = lambda s: None,
    speed_only: bool = False,
    suturing_seconds: float | None = None,
    speed_seconds: float = 8.0,
) -> AccuracyBench:
    """Run the benchmark (``speed_only``: the estimators' time only). ``suturing_seconds``
    shortens the suturing scenario (None: all of it) and ``speed_seconds`` the speed part's
    clip, for small runs; the speed part runs at the first resolution."""
    cv2.setNumThreads(1)
    w, h = resolutions[0]
    speed = _estimate_speed(cache, quality, progress, size=(w, h), seconds=speed_seconds)
    if speed_only:
        return AccuracyBench(
            jpeg_quality=quality,
            box_seconds=box_seconds,
            machine=machine(),
            estimate_ms_per_instrument=speed,
        )
    box_edges: dict[str, dict[str, Evaluated]] = {}
    beside: dict[str, Summary] | None = None
    for w, h in resolutions:
        size = f"{w}x{h}"
        session = ensure_session(cache, "box-edges", w, h, box_seconds, quality, progress)
        rig = load_rig(session / "rig.toml")
        progress(f"box-edges {size}: tracking")
        trajs, ms, _ = run_estimators(session, rig, "rig", progress)
        box_edges[size] = {
            name: _evaluated(trajs[name], session / "robot.csv") for name in ESTIMATORS
        }
        if (w, h) == tuple(resolutions[0]):
            beside = {n: Summary.of(v) for n, v in ms.items() if v}
    w, h = resolutions[0]  # the gaps and the realistic set-ups: at the first size
    session = ensure_session(cache, "suturing", w, h, suturing_seconds, quality, progress)
    rig = load_rig(session / "rig.toml")
    progress("suturing: tracking")
    trajs, _, _ = run_estimators(session, rig, "rig", progress)
    gaps = {name: _gap_errors(session, trajs[name], rig) for name in ESTIMATORS}
    return AccuracyBench(
        jpeg_quality=quality,
        box_seconds=box_seconds,
        machine=machine(),
        box_edges=box_edges,
        suturing_gaps=SuturingGaps(gaps, GAP_MAX_S),
        estimate_ms_per_instrument=speed,
        realistic=_realistic(cache, (w, h), box_seconds, quality, progress) if realistic else None,
        estimate_ms_beside_decoding=beside,
    )


def _realistic(cache, size, box_seconds, quality, progress) -> Realistic:
    """The box-edges run with the pose from the pad, then also the trocars from a sweep."""
    from lapsight.calibration.trocars import offset_trocars, trocars_from_video, with_trocars
    from lapsight.pose.pad import ensure_pose

    w, h = size
    session = ensure_session(cache, "box-edges", w, h, box_seconds, quality, progress)
    true_rig = load_rig(session / "rig.toml")
    no_pose = dataclasses.replace(
        true_rig, camera=dataclasses.replace(true_rig.camera, rvec=None, tvec=None)
    )
    with FrameSource(session / "video.avi") as src:
        first = next(fr.image for fr in src if fr.image is not None)
    cam = camera_from_config(true_rig.camera)
    pad_rig, _ = ensure_pose(no_pose, first, cam)
    true_pose, est_pose = pose_from_config(true_rig.camera), pose_from_config(pad_rig.camera)
    assert true_pose is not None and est_pose is not None  # a synthetic rig's; the pad's
    centre_err = float(np.linalg.norm(est_pose.centre_box - true_pose.centre_box))
    dR = est_pose.R @ true_pose.R.T
    rot_err = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    progress("box-edges: tracking with the pose from the pad")
    trajs, _, _ = run_estimators(session, pad_rig, "pad", progress)
    from_pad = PadPoseRun(centre_err, rot_err, _evaluated(trajs["model"], session / "robot.csv"))
    sweep = ensure_session(cache, "sweep", w, h, None, quality, progress)
    progress("sweep: estimating the trocars")
    # The rig's trocars only tell the band's ends apart: start them 15 mm off.
    rough = offset_trocars(pad_rig, (10.0, -8.0, 8.0))
    # The same box, camera and pad: the sweep is tracked with the pose from the pad too.
    found = trocars_from_video(sweep / "video.avi", rough, cam, est_pose)
    troc_rig = with_trocars(pad_rig, found)
    progress("box-edges: tracking with the pad's pose and the calibrated trocars")
    trajs, _, _ = run_estimators(session, troc_rig, "pad-trocars", progress)
    with_trocs = TrocarRun(
        trocar_error_mm={
            e.instrument: float(np.linalg.norm(e.trocar_mm - np.array(i.trocar_mm)))
            for e, i in zip(found, true_rig.instruments, strict=True)
        },
        trocar_sd_mm={e.instrument: e.sd_mm.tolist() for e in found},
        band_diameter_mm={e.instrument: e.band_diameter_mm for e in found},
        model=_evaluated(trajs["model"], session / "robot.csv"),
    )
    return Realistic(from_pad, with_trocs)
