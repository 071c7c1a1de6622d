"""``lapsight bench robustness``: the 3D on box trainers it was never tuned on.

Every variant of :mod:`lapsight.synthetic.variants` (camera model, optics, tape,
trocar placement, light, compression, distractors) is rendered once into the cache: at least
60 s of robot-like edge traces fitted to its pad (``box-edges``), and a 12 s sweep. Then, per
variant, on detected frames and with **absolute** errors against truth.csv (never start/end
aligned: alignment hides exactly the constant bias along the viewing ray that depth from one
camera is prone to):

* **setting A**, the rig as a careful user writes it (``rig.toml`` of the variant: the true
  trocars, the shaft's diameter, no camera pose: it comes from the pad in the first frame):
  the model estimator offline (as ``lapsight track``), live (as the live station's 3D readout:
  the causal filter through the window smoother, 3 frames late; the causal filter alone is
  reported too), and the seed paper's estimator on the same observations;
* **setting B**, the trocars and the bands' diameters from ``calibrate trocars`` on the
  variant's sweep clip (started from trocars 15 mm off), then the same run.

Figures per variant: detection (share of visible band-frames detected), RMSE and max per axis,
the mean error along the viewing ray as a percentage of the distance (signed: negative is too
close to the camera), the estimated band diameter against the truth, 3D coverage (share of
detected band-frames with a 3D position) and false detections (band-frames called detected
where the truth has no band in view, or more than 8 px (at 1920 wide) from it). The targets of
issue 12 are checked for every variant; :data:`TARGETS` lists them.

Variants run in parallel processes with ``jobs`` > 1 (each renders and tracks on one core).
The result is a :class:`RobustnessBench`: frozen dataclasses all the way down, which pickle
across the processes and whose JSON (:func:`lapsight.bench.results.to_json`) has the keys this
benchmark has always written.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lapsight.bench.results import OMIT_IF_NONE, to_json
from lapsight.bench.stats import machine
from lapsight.camera import camera_from_config, pose_from_config
from lapsight.formats import read_trajectory, read_truth
from lapsight.rig import Rig

#: Issue 12's targets (setting A unless named; "hd": 1280x720 and above, "fhd": 1920x1080).
TARGETS = {
    "hd_offline_rmse_mm": 0.7,
    "hd_offline_max_mm": 2.0,
    "hd_causal_rmse_mm": 1.0,
    "hd_causal_max_mm": 3.0,
    "fhd_offline_max_mm": 1.5,
    "ray_bias_pct": 0.2,
    "coverage": 0.99,
    "false_detections": 0,
    "diameter_mm": 0.05,
    "B_trocar_mm": 2.0,
    "B_offline_rmse_mm": 1.0,
    "B_offline_max_mm": 3.0,
}
#: A detected band-frame this far from the truth's band (px at 1920 wide) is a false detection.
FALSE_PX = 8.0
#: Rendered sessions are re-rendered when the generator changes: bump with it.
GENERATOR_VERSION = 2
#: Setting B starts ``calibrate trocars`` from trocars this far off (mm, box frame).
ROUGH_TROCAR_OFFSET = (10.0, -8.0, 8.0)

XYZ = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Figures:
    """The figures of one trajectory against the truth, for one instrument or both pooled (see
    the module docstring); NaN where there is nothing to measure (no band visible, no
    detection, no 3D position)."""

    frames: int  # band-frames with a 3D position that count (not false detections)
    detection: float  # share of the visible band-frames detected
    coverage: float  # share of the detected band-frames (not false) with a 3D position
    false_detections: int
    rmse_mm: XYZ
    max_mm: XYZ  # the largest absolute error per axis
    ray_bias_pct: float  # mean error along the viewing ray, % of the distance (- too close)


@dataclass(frozen=True, slots=True)
class TrajectoryErrors:
    """One estimator's figures: over both instruments, and per instrument by name."""

    both: Figures
    instruments: dict[str, Figures]


@dataclass(frozen=True, slots=True)
class DiameterError:
    """One band's diameter as the model estimator found it, against the variant's truth."""

    estimated_mm: float
    true_mm: float
    error_mm: float
    frames: int  # the frames that pinned the estimate


@dataclass(frozen=True, slots=True)
class SettingA:
    """Setting A of one variant: each estimator's figures by name ("model", "model-causal",
    "model-live", "paper") and the bands' diameters the model estimator found."""

    estimators: dict[str, TrajectoryErrors]
    diameter: dict[str, DiameterError]

    def to_json(self) -> dict[str, Any]:
        # The estimators' names (not identifiers) sit beside "diameter", as they always have.
        out = {name: to_json(e) for name, e in self.estimators.items()}
        out["diameter"] = to_json(self.diameter)
        return out


@dataclass(frozen=True, slots=True)
class SettingB:
    """Setting B of one variant: the trocars and band diameters from ``calibrate trocars`` on
    the sweep, and the model estimator run with them. Maps are by instrument."""

    trocar_error_mm: dict[str, float]  # the found trocar's distance from the true one
    calibrated_diameter_mm: dict[str, float]
    # The still spells seen and those taken as touches of the pad (the depth's anchor).
    still_spells: dict[str, int]
    touches: dict[str, int]
    model: TrajectoryErrors
    diameter_mm: dict[str, float]  # what the model estimator then found


@dataclass(frozen=True, slots=True)
class VariantResult:
    """One variant measured: what it is (``summary``: :func:`variant_summary`'s row), the pad's
    pose error, settings A and B (None: not run) and the targets checked (name -> met)."""

    variant: int
    summary: dict[str, str]
    resolution: tuple[int, int]
    model: str  # the camera model, "pinhole" or "fisheye"
    distractors: bool
    pad_pose_centre_error_mm: float
    A: SettingA
    B: SettingB | None = field(default=None, metadata=OMIT_IF_NONE)
    checks: dict[str, bool] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class FailedVariant:
    """A variant whose run raised: its error, kept as its result so that the others go on."""

    variant: int
    error: str


@dataclass(frozen=True, slots=True)
class RobustnessSummary:
    """Over all variants: the failed ones, the targets missed (target -> variants) and the
    worst HD variant by offline max error (None: no HD variant ran)."""

    variants: int
    failed: tuple[int, ...]
    hd_variants: int
    all_targets_met: bool
    misses: dict[str, tuple[int, ...]]
    worst_variant: int | None
    worst_offline_max_mm: float | None


@dataclass(frozen=True, slots=True)
class RobustnessBench:
    """``lapsight bench robustness``'s result: the variants in number order, and their
    summary."""

    benchmark: str
    seconds: float
    targets: dict[str, float]
    machine: dict[str, object]
    variants: tuple[VariantResult | FailedVariant, ...]
    summary: RobustnessSummary


def ensure_variant(
    cache: Path, n: int, scenario: str, seconds: float | None, progress: Callable[[str], None]
) -> Path:
    """Variant ``n``'s ``scenario`` rendered into the cache (once): its folder."""
    from lapsight.synthetic.scenarios import revision_tag
    from lapsight.synthetic.session import variant_options, write_session
    from lapsight.synthetic.variants import draw_variant

    span = "all" if seconds is None else f"{seconds:g}s"
    folder = (
        cache / f"variant-{n:02d}-{scenario}-{span}-g{GENERATOR_VERSION}{revision_tag(scenario)}"
    )
    done = folder / ".complete"
    if done.exists():
        return folder
    if folder.exists():  # a render cut short: start it again
        shutil.rmtree(folder)
    v = draw_variant(n)
    progress(f"variant {n}: rendering {scenario} ({v.resolution[0]}x{v.resolution[1]})")
    write_session(folder, variant_options(v, scenario, seconds=seconds, preview=False), variant=v)
    done.write_text("")
    return folder


def _pad_pose_rig(session: Path, rig: Rig) -> Rig:
    """The rig with the camera pose found from the pad in the session's first frame."""
    from lapsight.pose.pad import ensure_pose
    from lapsight.sources.video import FrameSource

    with FrameSource(session / "video.avi") as src:
        first = next(fr.image for fr in src if fr.image is not None)
    posed, _ = ensure_pose(rig, first, camera_from_config(rig.camera))
    return posed


def trajectory_errors(
    traj_path: Path, truth_path: Path, true_rig: Rig, diag: float
) -> TrajectoryErrors:
    """The figures of one trajectory against the truth (see the module docstring): per
    instrument and over both. ``diag`` scales the false-detection distance (image width /
    1920)."""
    traj, truth = read_trajectory(traj_path), read_truth(truth_path)
    true_pose = pose_from_config(true_rig.camera)
    assert true_pose is not None  # a synthetic session's rig has the true camera pose
    C = true_pose.centre_box
    key = {
        (int(f), str(n)): i
        for i, (f, n) in enumerate(zip(truth.frame, truth.instrument, strict=True))
    }
    per: dict[str, Figures] = {}
    keys = ("err", "ray", "visible", "detected", "false", "positioned", "n_det")
    pooled: dict[str, list] = {k: [] for k in keys}
    for name in [i.name for i in true_rig.instruments]:
        err, ray, visible, detected, false, positioned = [], [], 0, 0, 0, 0
        for i in np.flatnonzero(traj.instrument == name):
            j = key.get((int(traj.frame[i]), name))
            if j is None:
                continue
            vis = truth.visibility[j]
            visible += vis == "visible"
            if traj.status[i] != "detected":
                continue
            t_c, m_c = (
                truth.corners_px[j],
                traj.corners_px[i] if traj.corners_px is not None else None,
            )
            ok = np.isfinite(t_c).all(axis=1)
            if m_c is not None:
                ok &= np.isfinite(m_c).all(axis=1)
            off = (
                float(np.median(np.linalg.norm(m_c[ok] - t_c[ok], axis=1)))
                if m_c is not None and ok.any()
                else np.inf
            )
            if vis in ("out_of_view", "occluded") or off > FALSE_PX * diag:
                false += 1
                continue
            detected += vis == "visible"
            xyz = traj.xyz_mm[i]
            if not np.isfinite(xyz).all():
                continue
            positioned += 1
            e = xyz - truth.tip_mm[j]
            v = truth.tip_mm[j] - C
            dist = float(np.linalg.norm(v))
            err.append(e)
            ray.append(float(e @ v) / dist / dist)
        e = np.asarray(err).reshape(-1, 3)
        n_det = int((traj.status[traj.instrument == name] == "detected").sum())
        per[name] = _figures(e, np.asarray(ray), visible, detected, false, positioned, n_det)
        for k, val in zip(keys, (e, np.asarray(ray), visible, detected, false, positioned, n_det),
                          strict=True):  # fmt: skip
            pooled[k].append(val)
    both = _figures(
        np.vstack(pooled["err"]),
        np.concatenate(pooled["ray"]),
        sum(pooled["visible"]),
        sum(pooled["detected"]),
        sum(pooled["false"]),
        sum(pooled["positioned"]),
        sum(pooled["n_det"]),
    )
    return TrajectoryErrors(both=both, instruments=per)


def _xyz(a: np.ndarray) -> XYZ:
    return float(a[0]), float(a[1]), float(a[2])


def _figures(e, ray, visible, detected, false, positioned, n_det) -> Figures:
    nan3 = (math.nan, math.nan, math.nan)
    return Figures(
        frames=int(positioned),
        detection=float(detected / visible) if visible else math.nan,
        coverage=float(positioned / max(n_det - false, 1)) if n_det else math.nan,
        false_detections=int(false),
        rmse_mm=_xyz(np.sqrt((e**2).mean(axis=0))) if len(e) else nan3,
        max_mm=_xyz(np.abs(e).max(axis=0)) if len(e) else nan3,
        ray_bias_pct=100.0 * float(ray.mean()) if len(ray) else math.nan,
    )


def run_variant(n: int, cache: Path, seconds: float, setting_b: bool = True) -> VariantResult:
    """Render (once) and measure variant ``n``: settings A and B. One process, one core."""
    from lapsight.bench.accuracy import run_estimators
    from lapsight.calibration.trocars import offset_trocars, trocars_from_video, with_trocars
    from lapsight.rig import load_rig
    from lapsight.synthetic.variants import draw_variant, variant_summary

    cv2.setNumThreads(1)
    say = lambda s: None  # noqa: E731  (the parent shows progress per variant)
    v = draw_variant(n)
    session = ensure_variant(cache, n, "box-edges", seconds, say)
    user = load_rig(session / "rig.toml")
    true_rig = v.true_rig
    w, _h = v.resolution
    diag = w / 1920.0
    pad_rig = _pad_pose_rig(session, user)
    t_pose, e_pose = pose_from_config(true_rig.camera), pose_from_config(pad_rig.camera)
    assert t_pose is not None and e_pose is not None  # a synthetic rig's; the pad's
    trajs, _, diam = run_estimators(session, pad_rig, "A", say)
    truth_d = {
        i.name: i.marker.band_diameter_mm or i.marker.diameter_mm for i in true_rig.instruments
    }
    setting_a = SettingA(
        estimators={
            est: trajectory_errors(path, session / "truth.csv", true_rig, diag)
            for est, path in trajs.items()
        },
        diameter={
            name: DiameterError(
                estimated_mm=float(d.diameter_mm),
                true_mm=float(truth_d[name]),
                error_mm=float(d.diameter_mm - truth_d[name]),
                frames=int(d.frames),
            )
            for name, d in diam.items()
        },
    )
    setting_b_result: SettingB | None = None
    if setting_b:
        sweep = ensure_variant(cache, n, "sweep", None, say)
        rough = offset_trocars(pad_rig, ROUGH_TROCAR_OFFSET)
        cam = camera_from_config(pad_rig.camera)
        found = trocars_from_video(sweep / "video.avi", rough, cam, e_pose)
        troc_rig = with_trocars(pad_rig, found)
        trajs_b, _, diam_b = run_estimators(session, troc_rig, "B", say)
        setting_b_result = SettingB(
            trocar_error_mm={
                f.instrument: float(np.linalg.norm(f.trocar_mm - np.array(i.trocar_mm)))
                for f, i in zip(found, true_rig.instruments, strict=True)
            },
            calibrated_diameter_mm={f.instrument: float(f.band_diameter_mm) for f in found},
            still_spells={f.instrument: int(f.still_spells) for f in found},
            touches={f.instrument: int(f.touches) for f in found},
            model=trajectory_errors(trajs_b["model"], session / "truth.csv", true_rig, diag),
            diameter_mm={name: float(d.diameter_mm) for name, d in diam_b.items()},
        )
    out = VariantResult(
        variant=n,
        summary=variant_summary(v),
        resolution=(int(w), int(_h)),
        model=v.model,
        distractors=v.has_distractors,
        pad_pose_centre_error_mm=float(np.linalg.norm(e_pose.centre_box - t_pose.centre_box)),
        A=setting_a,
        B=setting_b_result,
    )
    return dataclasses.replace(out, checks=check_targets(out))


def _axes_max(values: Sequence[float]) -> float:
    return float(np.nanmax(values)) if len(values) else math.nan


def check_targets(r: VariantResult) -> dict[str, bool]:
    """Each target of :data:`TARGETS` that applies to this variant: pass (True) or miss (its
    own ``checks`` are not read)."""
    w, h = r.resolution
    hd = w * h >= 1280 * 720
    fhd = w >= 1920 and h >= 1080
    A = r.A
    checks: dict[str, bool] = {}
    if hd:
        # The live station's 3D: its readout and live trajectory (the window smoother).
        off, cau = A.estimators["model"].both, A.estimators["model-live"].both
        checks["offline_rmse"] = _axes_max(off.rmse_mm) <= TARGETS["hd_offline_rmse_mm"]
        checks["offline_max"] = _axes_max(off.max_mm) <= TARGETS["hd_offline_max_mm"]
        checks["causal_rmse"] = _axes_max(cau.rmse_mm) <= TARGETS["hd_causal_rmse_mm"]
        checks["causal_max"] = _axes_max(cau.max_mm) <= TARGETS["hd_causal_max_mm"]
        if fhd:
            checks["fhd_offline_max"] = _axes_max(off.max_mm) <= TARGETS["fhd_offline_max_mm"]
        checks["ray_bias"] = abs(off.ray_bias_pct) <= TARGETS["ray_bias_pct"]
        checks["coverage"] = off.coverage >= TARGETS["coverage"]
        checks["no_false_detection"] = off.false_detections <= TARGETS["false_detections"]
        checks["diameter"] = all(
            abs(d.error_mm) <= TARGETS["diameter_mm"] for d in A.diameter.values()
        )
        if r.B is not None:
            B = r.B
            checks["B_trocars"] = max(B.trocar_error_mm.values()) <= TARGETS["B_trocar_mm"]
            bm = B.model.both
            checks["B_rmse"] = _axes_max(bm.rmse_mm) <= TARGETS["B_offline_rmse_mm"]
            checks["B_max"] = _axes_max(bm.max_mm) <= TARGETS["B_offline_max_mm"]
    return checks


def bench_robustness(
    cache: Path,
    variants: Sequence[int],
    seconds: float = 60.0,
    setting_b: bool = True,
    jobs: int = 1,
    progress: Callable[[str], None] = lambda s: None,
    on_result: Callable[[VariantResult | FailedVariant], None] | None = None,
) -> RobustnessBench:
    """Run every variant (``jobs`` processes); returns the result. ``on_result`` is called with
    each variant's result as it finishes (a failed variant gives its error)."""
    done: list[VariantResult | FailedVariant] = []
    cache.mkdir(parents=True, exist_ok=True)

    def keep(res: VariantResult | FailedVariant) -> None:
        done.append(res)
        if on_result:
            on_result(res)

    if jobs <= 1:
        for n in variants:
            progress(f"variant {n}")
            keep(_guarded(n, cache, seconds, setting_b))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(_guarded, n, cache, seconds, setting_b): n for n in variants}
            for fut in as_completed(futures):
                keep(fut.result())
    ordered = tuple(sorted(done, key=lambda r: r.variant))
    return RobustnessBench(
        benchmark="robustness",
        seconds=seconds,
        targets=TARGETS,
        machine=machine(),
        variants=ordered,
        summary=summarise(ordered),
    )


def _guarded(n: int, cache: Path, seconds: float, setting_b: bool) -> VariantResult | FailedVariant:
    """:func:`run_variant`, a failure kept as the variant's result (the others go on)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return run_variant(n, cache, seconds, setting_b)
    except Exception as exc:  # one variant's failure is that variant's result
        return FailedVariant(variant=n, error=f"{type(exc).__name__}: {exc}")


def _offline_max(r: VariantResult) -> float:
    return _axes_max(r.A.estimators["model"].both.max_mm)


def summarise(results: Sequence[VariantResult | FailedVariant]) -> RobustnessSummary:
    """Targets met over all variants, and the worst variant by offline max error (HD ones)."""
    ok = [r for r in results if isinstance(r, VariantResult)]
    misses: dict[str, list[int]] = {}
    for r in ok:
        for name, passed in r.checks.items():
            if not passed:
                misses.setdefault(name, []).append(r.variant)
    hd = [r for r in ok if r.resolution[0] * r.resolution[1] >= 1280 * 720]
    worst = max(hd, key=_offline_max, default=None)
    return RobustnessSummary(
        variants=len(results),
        failed=tuple(r.variant for r in results if isinstance(r, FailedVariant)),
        hd_variants=len(hd),
        all_targets_met=not misses and len(ok) == len(results),
        misses={name: tuple(ns) for name, ns in misses.items()},
        worst_variant=worst.variant if worst else None,
        worst_offline_max_mm=_offline_max(worst) if worst else None,
    )
