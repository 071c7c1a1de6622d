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
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np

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


def trajectory_errors(traj_path: Path, truth_path: Path, true_rig: Rig, diag: float) -> dict:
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
    per: dict[str, dict] = {}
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
    return {"both": both, "instruments": per}


def _figures(e, ray, visible, detected, false, positioned, n_det) -> dict:
    nan3 = [math.nan] * 3
    return {
        "frames": int(positioned),
        "detection": detected / visible if visible else math.nan,
        "coverage": positioned / max(n_det - false, 1) if n_det else math.nan,
        "false_detections": int(false),
        "rmse_mm": np.sqrt((e**2).mean(axis=0)).tolist() if len(e) else nan3,
        "max_mm": np.abs(e).max(axis=0).tolist() if len(e) else nan3,
        "ray_bias_pct": 100.0 * float(ray.mean()) if len(ray) else math.nan,
    }


def run_variant(n: int, cache: Path, seconds: float, setting_b: bool = True) -> dict:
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
    out: dict = {
        "variant": n,
        "summary": variant_summary(v),
        "resolution": list(v.resolution),
        "model": v.model,
        "distractors": v.has_distractors,
    }
    pad_rig = _pad_pose_rig(session, user)
    t_pose, e_pose = pose_from_config(true_rig.camera), pose_from_config(pad_rig.camera)
    assert t_pose is not None and e_pose is not None  # a synthetic rig's; the pad's
    out["pad_pose_centre_error_mm"] = float(np.linalg.norm(e_pose.centre_box - t_pose.centre_box))
    trajs, _, diam = run_estimators(session, pad_rig, "A", say)
    truth_d = {
        i.name: i.marker.band_diameter_mm or i.marker.diameter_mm for i in true_rig.instruments
    }
    out["A"] = {
        est: trajectory_errors(path, session / "truth.csv", true_rig, diag)
        for est, path in trajs.items()
    }
    out["A"]["diameter"] = {
        name: {
            "estimated_mm": d.diameter_mm,
            "true_mm": truth_d[name],
            "error_mm": d.diameter_mm - truth_d[name],
            "frames": d.frames,
        }
        for name, d in diam.items()
    }
    if setting_b:
        sweep = ensure_variant(cache, n, "sweep", None, say)
        rough = offset_trocars(pad_rig, ROUGH_TROCAR_OFFSET)
        cam = camera_from_config(pad_rig.camera)
        found = trocars_from_video(sweep / "video.avi", rough, cam, e_pose)
        troc_rig = with_trocars(pad_rig, found)
        trajs_b, _, diam_b = run_estimators(session, troc_rig, "B", say)
        out["B"] = {
            "trocar_error_mm": {
                f.instrument: float(np.linalg.norm(f.trocar_mm - np.array(i.trocar_mm)))
                for f, i in zip(found, true_rig.instruments, strict=True)
            },
            "calibrated_diameter_mm": {f.instrument: f.band_diameter_mm for f in found},
            # The still spells seen and those taken as touches of the pad (the depth's anchor).
            "still_spells": {f.instrument: f.still_spells for f in found},
            "touches": {f.instrument: f.touches for f in found},
            "model": trajectory_errors(trajs_b["model"], session / "truth.csv", true_rig, diag),
            "diameter_mm": {name: d.diameter_mm for name, d in diam_b.items()},
        }
    out["checks"] = check_targets(out)
    return out


def _axes_max(values: Sequence[float]) -> float:
    return float(np.nanmax(values)) if len(values) else math.nan


def check_targets(r: dict) -> dict:
    """Each target of :data:`TARGETS` that applies to this variant: pass (True) or miss."""
    w, h = r["resolution"]
    hd = w * h >= 1280 * 720
    fhd = w >= 1920 and h >= 1080
    A = r["A"]
    checks: dict[str, bool] = {}
    if hd:
        # The live station's 3D: its readout and live trajectory (the window smoother).
        off, cau = A["model"]["both"], A["model-live"]["both"]
        checks["offline_rmse"] = _axes_max(off["rmse_mm"]) <= TARGETS["hd_offline_rmse_mm"]
        checks["offline_max"] = _axes_max(off["max_mm"]) <= TARGETS["hd_offline_max_mm"]
        checks["causal_rmse"] = _axes_max(cau["rmse_mm"]) <= TARGETS["hd_causal_rmse_mm"]
        checks["causal_max"] = _axes_max(cau["max_mm"]) <= TARGETS["hd_causal_max_mm"]
        if fhd:
            checks["fhd_offline_max"] = _axes_max(off["max_mm"]) <= TARGETS["fhd_offline_max_mm"]
        checks["ray_bias"] = abs(off["ray_bias_pct"]) <= TARGETS["ray_bias_pct"]
        checks["coverage"] = off["coverage"] >= TARGETS["coverage"]
        checks["no_false_detection"] = off["false_detections"] <= TARGETS["false_detections"]
        checks["diameter"] = all(
            abs(d["error_mm"]) <= TARGETS["diameter_mm"] for d in A["diameter"].values()
        )
        if "B" in r:
            B = r["B"]
            checks["B_trocars"] = max(B["trocar_error_mm"].values()) <= TARGETS["B_trocar_mm"]
            bm = B["model"]["both"]
            checks["B_rmse"] = _axes_max(bm["rmse_mm"]) <= TARGETS["B_offline_rmse_mm"]
            checks["B_max"] = _axes_max(bm["max_mm"]) <= TARGETS["B_offline_max_mm"]
    return checks


def bench_robustness(
    cache: Path,
    variants: Sequence[int],
    seconds: float = 60.0,
    setting_b: bool = True,
    jobs: int = 1,
    progress: Callable[[str], None] = lambda s: None,
    on_result: Callable[[dict], None] | None = None,
) -> dict:
    """Run every variant (``jobs`` processes); returns the JSON-ready result. ``on_result`` is
    called with each variant's result as it finishes (a failed variant gives its error)."""
    out: dict = {
        "benchmark": "robustness",
        "seconds": seconds,
        "targets": TARGETS,
        "machine": machine(),
        "variants": [],
    }
    cache.mkdir(parents=True, exist_ok=True)

    def keep(res: dict) -> None:
        out["variants"].append(res)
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
    out["variants"].sort(key=lambda r: r["variant"])
    out["summary"] = summarise(out["variants"])
    return out


def _guarded(n: int, cache: Path, seconds: float, setting_b: bool) -> dict:
    """:func:`run_variant`, a failure kept as the variant's result (the others go on)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        return run_variant(n, cache, seconds, setting_b)
    except Exception as exc:  # one variant's failure is that variant's result
        return {"variant": n, "error": f"{type(exc).__name__}: {exc}"}


def summarise(results: Sequence[dict]) -> dict:
    """Targets met over all variants, and the worst variant by offline max error (HD ones)."""
    ok = [r for r in results if "error" not in r]
    misses: dict[str, list[int]] = {}
    for r in ok:
        for name, passed in r["checks"].items():
            if not passed:
                misses.setdefault(name, []).append(r["variant"])
    hd = [r for r in ok if r["resolution"][0] * r["resolution"][1] >= 1280 * 720]
    worst = max(hd, key=lambda r: _axes_max(r["A"]["model"]["both"]["max_mm"]), default=None)
    return {
        "variants": len(results),
        "failed": [r["variant"] for r in results if "error" in r],
        "hd_variants": len(hd),
        "all_targets_met": not misses and len(ok) == len(results),
        "misses": misses,
        "worst_variant": worst["variant"] if worst else None,
        "worst_offline_max_mm": _axes_max(worst["A"]["model"]["both"]["max_mm"]) if worst else None,
    }
