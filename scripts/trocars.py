#!/usr/bin/env python
"""``calibrate trocars`` on the variants' sweep clips, with its constants changed: the harness
behind docs/pose3d.md's "Trocars" figures (issue 12, setting B).

``lapsight bench robustness`` runs the calibration once per variant, inside the whole benchmark.
To try a change of :mod:`lapsight.pose.trocar` alone, track each sweep once and keep the 2D::

    .venv/bin/python scripts/trocars.py cache              # the 24 variants' sweeps
    .venv/bin/python scripts/trocars.py solve '{}'         # today's constants
    .venv/bin/python scripts/trocars.py solve '{"APEX_MIN_WIDTH_PX": Infinity}' 10 13
    .venv/bin/python scripts/trocars.py holds '{"TOUCH_MEDIAN_FRAMES": 1}'

``cache`` tracks each variant's sweep as setting B of ``bench robustness`` does (the pose from
the pad, the trocars 15 mm off, ``calibration.trocars.sweep_observations``) and pickles the
observations beside the clip (``sweep-obs.pkl``). ``solve`` sets the module constants given
(JSON) on :mod:`lapsight.pose.trocar`, estimates every trocar, and prints per variant each
instrument's error (mm), its part along the camera-trocar line, the touches used of the still
spells found and the band diameter's error, then over the 17 variants at 1280x720 and above the
median and mean of each variant's worse trocar and how many bands are within issue 12's 2 mm.
``holds`` counts the truth's holds of the tip on the pad that ``still_spells`` finds. The 2D is
as it was when cached: a change to the tracking needs ``cache`` again.
"""

from __future__ import annotations

import argparse
import csv
import json
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "benchmarks" / "cache"
HD_VARIANTS = [0, 1, 3, 4, 5, 6, 8, 9, 10, 12, 13, 15, 16, 17, 18, 20, 22]
ALL_VARIANTS = list(range(24))


def _setup(n: int):
    """(sweep folder, rough rig, true rig, camera, pose) of variant ``n``, rendered if needed."""
    from lapsight.bench.robustness import ROUGH_TROCAR_OFFSET, _pad_pose_rig, ensure_variant
    from lapsight.calibration.trocars import offset_trocars
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.rig import load_rig
    from lapsight.synthetic.variants import draw_variant

    say = lambda s: print(f"  {s}", flush=True)  # noqa: E731
    session = ensure_variant(CACHE, n, "box-edges", 60.0, say)
    pad_rig = _pad_pose_rig(session, load_rig(session / "rig.toml"))
    sweep = ensure_variant(CACHE, n, "sweep", None, say)
    pose = pose_from_config(pad_rig.camera)
    assert pose is not None  # the pad's
    rough = offset_trocars(pad_rig, ROUGH_TROCAR_OFFSET)
    return sweep, rough, draw_variant(n).true_rig, camera_from_config(pad_rig.camera), pose


def cache(n: int) -> None:
    from lapsight.calibration.trocars import sweep_observations

    sweep, rough, _true, cam, pose = _setup(n)
    per, times = sweep_observations(sweep / "video.avi", rough, cam, pose)
    with open(sweep / "sweep-obs.pkl", "wb") as fh:
        pickle.dump({"per": per, "times": times}, fh)
    print(f"variant {n}: cached", flush=True)


def _load(n: int):
    sweep, rough, true, cam, pose = _setup(n)
    path = sweep / "sweep-obs.pkl"
    if not path.exists():
        sys.exit(f"{path} is missing: run `scripts/trocars.py cache {n}` first")
    with open(path, "rb") as fh:
        obs = pickle.load(fh)
    return sweep, rough, true, cam, pose, obs["per"], obs["times"]


def _apply(overrides: dict) -> None:
    from lapsight.pose import trocar

    for k, v in overrides.items():
        if not hasattr(trocar, k):
            sys.exit(f"lapsight.pose.trocar has no constant {k}")
        setattr(trocar, k, v)


def solve(variants: list[int]) -> None:
    from lapsight.pose.trocar import TrocarError, estimate_trocar

    worst: dict[int, float] = {}
    bands: list[float] = []
    for n in variants:
        _sweep, rough, true, cam, pose, per, times = _load(n)
        row = []
        errs = []
        for ins, t in zip(rough.instruments, true.instruments, strict=True):
            try:
                e = estimate_trocar(ins, cam, pose, per[ins.name], times_s=times[ins.name])
            except TrocarError as exc:
                row.append(f"{ins.name}: {exc}")
                errs.append(float("inf"))
                continue
            T = np.array(t.trocar_mm)
            u = (T - pose.centre_box) / np.linalg.norm(T - pose.centre_box)
            err = e.trocar_mm - T
            d_true = t.marker.band_diameter_mm or t.marker.diameter_mm
            errs.append(float(np.linalg.norm(err)))
            row.append(
                f"{ins.name} {errs[-1]:6.2f} mm (along {float(err @ u):+6.2f}) "
                f"touches {e.touches}/{e.still_spells} diam {e.band_diameter_mm - d_true:+.3f}"
                + (f" [{e.band_diameter_bound}]" if e.band_diameter_bound else "")
            )
        worst[n] = max(errs)
        if n in HD_VARIANTS:
            bands += errs
        print(f"{n:2d}  " + "   ".join(row), flush=True)
    hd = [worst[n] for n in variants if n in HD_VARIANTS]
    if hd:
        print(
            f"1280x720 and above ({len(hd)} variants): worse trocar median {np.median(hd):.2f} "
            f"mean {np.mean(hd):.2f} mm; bands within 2 mm {sum(b <= 2.0 for b in bands)} of "
            f"{len(bands)} (median {np.median(bands):.2f} mm); variants with both within 2 mm "
            f"{sum(w <= 2.0 for w in hd)}"
        )


def holds(variants: list[int]) -> None:
    from lapsight.pose.trocar import still_spells
    from lapsight.tracking.tracker import DETECTED

    total = found = false = 0
    for n in variants:
        sweep, rough, _true, _cam, _pose, per, times = _load(n)
        with open(sweep / "truth.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        for ins in rough.instruments:
            obs, t = per[ins.name], np.asarray(times[ins.name])
            use = [
                i
                for i, o in enumerate(obs)
                if o.status == DETECTED and np.isfinite(o.corners_flat).all()
            ]
            tt = t[use]
            spells = still_spells(np.array([obs[i].corners_flat for i in use]), tt)
            tr = [r for r in rows if r["instrument"] == ins.name]
            z = np.array([float(r["z_mm"]) for r in tr])
            ts = np.array([float(r["time_s"]) for r in tr])
            xy = np.array([[float(r["x_mm"]), float(r["y_mm"])] for r in tr])
            step = np.r_[np.linalg.norm(np.diff(xy, axis=0), axis=1), 1.0]
            idx = np.flatnonzero((np.abs(z) < 1e-6) & (step < 1e-6))
            groups = [
                g for g in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(g) >= 10
            ]
            hit = [False] * len(groups)
            for sp in spells:
                a, b = tt[sp[0]], tt[sp[-1]]
                on = [
                    k for k, g in enumerate(groups) if ts[g[0]] - 0.1 <= b and a <= ts[g[-1]] + 0.1
                ]
                for k in on:
                    hit[k] = True
                false += not on
            total += len(groups)
            found += sum(hit)
            for g, h in zip(groups, hit, strict=True):
                if not h:
                    seen = int(((tt >= ts[g[0]]) & (tt <= ts[g[-1]])).sum())
                    print(f"  variant {n} {ins.name}: the hold at {ts[g[0]]:.2f} s missed "
                          f"({seen} of {len(g)} frames detected)")  # fmt: skip
    print(f"holds of the pad {total}, found {found}; still spells off the holds {false}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["cache", "solve", "holds"])
    ap.add_argument(
        "overrides", nargs="?", default="{}", help="JSON: module constants (solve, holds)"
    )
    ap.add_argument("variants", nargs="*", type=int)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.what == "cache":
        # (no overrides: the first positional is a variant)
        picks = ([int(args.overrides)] if args.overrides != "{}" else []) + args.variants
        for n in picks or ALL_VARIANTS:
            cache(n)
        return
    _apply(json.loads(args.overrides))
    picks = args.variants or ALL_VARIANTS
    solve(picks) if args.what == "solve" else holds(picks)


if __name__ == "__main__":
    main()
