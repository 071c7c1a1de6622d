#!/usr/bin/env python
"""The offline 3D solved again from cached 2D observations, with settings changed: the harness
behind docs/pose3d.md's "What the frames show" (issue 12).

``lapsight bench robustness`` tracks each variant in 2D and 3D together (the 2D takes the 3D's
diameter and view). To try a change of the offline 3D alone, track once and keep the 2D::

    .venv/bin/python scripts/offline3d.py cache            # the 17 variants at 1280x720 and above
    .venv/bin/python scripts/offline3d.py cache box-edges-1280x720-q85-60s  # bench accuracy's
    .venv/bin/python scripts/offline3d.py solve '{}'       # today's settings
    .venv/bin/python scripts/offline3d.py solve '{"sigma_width_px": 0.5}' 10 13
    .venv/bin/python scripts/offline3d.py solve '{}' --path window:3:25   # the live readout
    .venv/bin/python scripts/offline3d.py corners          # docs/pose3d.md's corner errors
    .venv/bin/python scripts/offline3d.py solve '{}' --unbias L  # an oracle: no mean length error
    .venv/bin/python scripts/offline3d.py solve '{}' --unbias A  # ... no mean apex error
    .venv/bin/python scripts/offline3d.py solve '{}' --unbias m --first-pass  # ... and no width
                                                   # error in any frame (w: each end's own)
    .venv/bin/python scripts/offline3d.py apexes 3 8       # each band's mean apex errors
    .venv/bin/python scripts/offline3d.py selfcal 0 1      # a band's length bias from its session?
    .venv/bin/python scripts/offline3d.py viewsign         # span_view_cos (cache all 24 first)
    .venv/bin/python scripts/offline3d.py solve '{}' 11 --first-pass  # with the backward splice
    .venv/bin/python scripts/offline3d.py solve '{"offline_both_ways": false}' 11 --first-pass
    .venv/bin/python scripts/offline3d.py solve '{}' --true-diameter   # an oracle: the diameter
    .venv/bin/python scripts/offline3d.py solve '{}' 3 --proximal-shift -0.4  # and its residual

``cache`` tracks each session of ``benchmarks/cache`` as setting A of ``bench robustness`` does
(a variant: the pose from the pad; a bench accuracy render: the rig's pose) and pickles its
observations and first-pass diameter schedules beside it (``obs.pkl``). ``solve`` runs
:func:`lapsight.pipeline.resolve_offline` on them with ``ModelConfig`` overrides (JSON) and
prints, per session, the worst instrument's worst-axis RMSE and max error (mm, absolute
against truth.csv, on detected frames within 8 px (at 1920 wide) of the truth's band), then
their median and mean and how many meet issue 12's 0.7 / 2.0 mm. The 2D is as it was when
cached: a change to the 2D needs ``cache`` again.
"""

from __future__ import annotations

import argparse
import dataclasses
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


def _folder(name: str) -> Path:
    from lapsight.bench.robustness import GENERATOR_VERSION
    from lapsight.synthetic.scenarios import revision_tag

    if name.isdigit():
        tag = revision_tag("box-edges")
        return CACHE / f"variant-{int(name):02d}-box-edges-60s-g{GENERATOR_VERSION}{tag}"
    return CACHE / name


def cache(name: str) -> None:
    from lapsight.bench.robustness import _pad_pose_rig
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.processing import FrameProcessor
    from lapsight.rig import load_rig
    from lapsight.sources.video import FrameSource

    session = _folder(name)
    rig = load_rig(session / "rig.toml")
    if name.isdigit():
        rig = _pad_pose_rig(session, rig)
    proc = FrameProcessor(
        rig, "model", camera=camera_from_config(rig.camera), pose=pose_from_config(rig.camera)
    )
    kept = []
    with FrameSource(session / "video.avi", prefetch=4) as src:
        for fr in src:
            if fr.image is None:
                continue
            obs = proc.track(fr.image, fr.time_s)
            kept.append((fr.index, fr.time_s, obs))
            proc.estimate(obs, fr.time_s)
    data = {"rig": rig, "kept": kept, "schedules": proc.estimator.diameter_schedules()}
    (session / "obs.pkl").write_bytes(pickle.dumps(data))
    print(f"{name}: {len(kept)} frames cached", flush=True)


def _processor(rig, schedules: dict):
    """What :func:`lapsight.pipeline.resolve_offline` needs of a frame processor, for cached
    2D: the rig, its camera and pose, a way to make estimators, and a first pass whose
    diameter schedules are ``schedules`` (the cached first pass's, or {} for the rig's
    diameters), unspliced (they are the first pass's own)."""
    from types import SimpleNamespace

    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.pose.estimators import ModelEstimator

    class _First(ModelEstimator):
        def __init__(self) -> None:
            pass

        def diameter_schedules(self):
            return schedules

        def splice_backward(self, back, t_end):
            return {}

    cam, pose = camera_from_config(rig.camera), pose_from_config(rig.camera)
    return SimpleNamespace(
        rig=rig, camera=cam, pose=pose, estimator=_First(),
        new_estimator=lambda kind, model: ModelEstimator(rig, cam, pose, model),
    )  # fmt: skip


def _causal(rig, kept, cfg, lag: int | None, window: int):
    """The live station's paths on the cached 2D: a fresh model estimator (its diameters
    learnt online), alone (``lag`` None) or through the window smoother."""
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.pose.estimators import ModelEstimator
    from lapsight.pose.smoother import WindowSmoother

    est = ModelEstimator(rig, camera_from_config(rig.camera), pose_from_config(rig.camera), cfg)
    sm = WindowSmoother(est, lag, window) if lag is not None else None
    for payload in kept:
        tips = est(payload[2], payload[1])
        if sm is None:
            yield payload, tips
        else:
            yield from sm.push(payload, tips)
    if sm is not None:
        yield from sm.flush()


def _truth_rows(d: dict, session: Path):
    """The cached rig's camera, the session's truth.csv and its row per (frame, instrument)."""
    from lapsight.camera import camera_from_config
    from lapsight.formats import read_truth

    truth = read_truth(session / "truth.csv")
    pairs = zip(truth.frame, truth.instrument, strict=True)
    key = {(int(f), str(i)): k for k, (f, i) in enumerate(pairs)}
    return camera_from_config(d["rig"].camera), truth, key


def _each_observation(d: dict, change) -> dict:
    """The cached observations ``d`` with every observation replaced by ``change(frame index,
    observation)`` (which returns it, or a changed copy)."""
    kept = []
    for idx, t, obs in d["kept"]:
        moved = [change(idx, ob) for ob in obs]
        kept.append((idx, t, type(obs)(moved) if isinstance(obs, tuple) else moved))
    return dict(d, kept=kept)


def _unbiased(d: dict, session: Path, what: str) -> dict:
    """An oracle: the cached observations with each band's mean error of its length (``what``
    has "L") and of its width ("W") against truth.csv taken away (flattened pixels, the ends
    and the sides moved by half of it each, in every frame)."""
    cam, truth, key = _truth_rows(d, session)

    def shape(c: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
        ax = (c[0] + c[1] - c[2] - c[3]) / 2
        length = float(np.linalg.norm(ax))
        ax = ax / length
        nr = np.array([-ax[1], ax[0]])
        return length, abs(float((c[0] - c[1] + c[3] - c[2]) @ nr)) / 2, ax, nr

    errs: dict[str, list] = {}
    for idx, _t, obs in d["kept"]:
        for ob in obs:
            j = key.get((idx, ob.instrument))
            c = ob.corners_flat
            if j is None or ob.status != "detected" or truth.visibility[j] != "visible":
                continue
            if not np.isfinite(c).all():
                continue
            if np.linalg.norm(ob.corners_px - truth.corners_px[j], axis=1).max() > 8:
                continue
            L, w, _, _ = shape(c)
            Lt, wt, _, _ = shape(cam.flatten(truth.corners_px[j]))
            errs.setdefault(ob.instrument, []).append((L - Lt, w - wt))
    bias = {k: np.mean(v, axis=0) for k, v in errs.items()}

    def unbiased(_idx: int, ob):
        c = ob.corners_flat
        if not (np.isfinite(c).all() and ob.instrument in bias):
            return ob
        dL, dw = bias[ob.instrument]
        dL, dw = (dL if "L" in what else 0.0), (dw if "W" in what else 0.0)
        _, _, ax, nr = shape(c)
        c = c.copy()
        c[:2] -= ax * dL / 2
        c[2:] += ax * dL / 2
        for a, b in ((0, 1), (3, 2)):
            out = np.sign((c[a] - c[b]) @ nr) * nr * dw / 2
            c[a] -= out
            c[b] += out
        return dataclasses.replace(ob, corners_flat=c)

    return _each_observation(d, unbiased)


def _widths_exact(d: dict, session: Path, what: str) -> dict:
    """An oracle, frame by frame: each end's width across the band (flattened px) made the
    truth's ("w"), or only the two ends' mean width made the truth's mean, their difference
    kept ("m"); the corners moved across the axis about each end's midpoint, the centre line
    and the ends kept."""
    cam, truth, key = _truth_rows(d, session)

    def exact(idx: int, ob):
        j = key.get((idx, ob.instrument))
        c = ob.corners_flat
        ok = j is not None and ob.status == "detected" and truth.visibility[j] == "visible"
        if not (ok and np.isfinite(c).all()):
            return ob
        ct = cam.flatten(truth.corners_px[j])
        ax = (c[0] + c[1] - c[2] - c[3]) / 2
        ax = ax / np.linalg.norm(ax)
        nr = np.array([-ax[1], ax[0]])
        ends = ((0, 1), (3, 2))
        dw = np.array([abs((ct[a] - ct[b]) @ nr) - abs((c[a] - c[b]) @ nr) for a, b in ends])
        if what == "m":
            dw[:] = dw.mean()
        c = c.copy()
        for (a, b), e in zip(ends, dw, strict=True):
            out = np.sign((c[a] - c[b]) @ nr) * nr * e / 2
            c[a] += out
            c[b] -= out
        return dataclasses.replace(ob, corners_flat=c)

    return _each_observation(d, exact)


def _apex_errors(
    d: dict, session: Path, seen_out: dict | None = None
) -> dict[tuple[int, str], np.ndarray]:
    """Per detected band-frame of the cached observations: each end's measured apex
    (``apex_flat``: distal, proximal) minus the exact image of the true end circle's apex
    (truth.toml's pose, radii and trocar; the band's radius at the end whose face is hidden,
    the shaft's at the seen one, as ``_pivot.band_apex``), along the measured axis (+ toward the
    distal end), flattened px (2,). ``seen_out`` gets, per key, whether each end's face is seen
    (2,) bool."""
    import tomllib

    from lapsight.formats import read_truth

    t = tomllib.loads((session / "truth.toml").read_text())
    cam = t["camera"]
    K, R = np.array(cam["K"]), cv2.Rodrigues(np.array(cam["rvec"], float))[0]
    tv, C = np.array(cam["tvec"]), np.array(cam["centre_mm"])
    geo = {i["name"]: i for i in t["instruments"]}
    truth = read_truth(session / "truth.csv")
    pairs = zip(truth.frame, truth.instrument, strict=True)
    key = {(int(f), str(i)): k for k, (f, i) in enumerate(pairs)}
    out = {}
    for idx, _t, obs in d["kept"]:
        for ob in obs:
            j = key.get((idx, ob.instrument))
            a = ob.apex_flat
            if j is None or ob.status != "detected" or truth.visibility[j] != "visible":
                continue
            if a is None or not np.isfinite(a).all():
                continue
            g, tip = geo[ob.instrument], truth.tip_mm[j]
            u = (tip - np.array(g["trocar_mm"])) / np.linalg.norm(tip - np.array(g["trocar_mm"]))
            true = np.empty((2, 2))
            faces = np.zeros(2, bool)
            for e, back in enumerate((g["tip_offset_mm"], g["tip_offset_mm"] + g["length_mm"])):
                E = tip - back * u
                v = C - E
                m = v - (v @ u) * u
                seen = (v @ u > 0) if e == 0 else (v @ u < 0)
                faces[e] = seen
                rho = (g["shaft_diameter_mm"] if seen else g["band_diameter_mm"]) / 2
                X = R @ (E + rho * m / np.linalg.norm(m)) + tv
                true[e] = (K @ (X / X[2]))[:2]
            ax = (a[0] - a[1]) / np.linalg.norm(a[0] - a[1])
            out[(idx, ob.instrument)] = (a - true) @ ax
            if seen_out is not None:
                seen_out[(idx, ob.instrument)] = faces
    return out


def _apexes_moved(d: dict, by: dict[str, np.ndarray] | np.ndarray) -> dict:
    """The cached observations with each band's apexes and corners moved along its axis, end
    by end (distal, proximal: flattened px, + toward the distal end), in every frame: ``by``
    (2,) for every band, or per instrument."""

    def moved(_idx: int, ob):
        a = ob.apex_flat
        e = by.get(ob.instrument) if isinstance(by, dict) else by
        if e is None or a is None or not np.isfinite(a).all():
            return ob
        ax = (a[0] - a[1]) / np.linalg.norm(a[0] - a[1])
        c = ob.corners_flat.copy()
        c[:2] += ax * e[0]
        c[2:] += ax * e[1]
        return dataclasses.replace(ob, apex_flat=a + np.outer(e, ax), corners_flat=c)

    return _each_observation(d, moved)


def _apexes_unbiased(d: dict, session: Path) -> dict:
    """An oracle: the cached observations with each band's mean apex error
    (:func:`_apex_errors`) taken away from its apexes and corners, end by end, in every
    frame."""
    errs = _apex_errors(d, session)
    mean = {
        name: -np.mean([e for (_f, n), e in errs.items() if n == name], axis=0)
        for name in {n for _f, n in errs}
    }
    return _apexes_moved(d, mean)


def _shifted(d: dict, px: float) -> dict:
    """The cached observations with every band's proximal apex and corners moved ``px``
    (flattened) along the band's axis, + toward the distal end."""
    return _apexes_moved(d, np.array([0.0, px]))


def apex_report(name: str) -> None:
    """Per band: the mean (sd) error of each end's apex and of the length between them."""
    session = _folder(name)
    d = pickle.loads((session / "obs.pkl").read_bytes())
    seen: dict = {}
    errs = _apex_errors(d, session, seen)
    for ins in sorted({n for _f, n in errs}):
        keys = [k for k in errs if k[1] == ins]
        e = np.array([errs[k] for k in keys])
        f = np.array([seen[k] for k in keys])
        L = e[:, 0] - e[:, 1]
        by_face = " ".join(
            f"{end} {'seen' if face else 'hidden'} {e[f[:, j] == face, j].mean():+.2f} "
            f"({int((f[:, j] == face).sum())})"
            for j, end in enumerate(("distal", "proximal"))
            for face in (False, True)
            if (f[:, j] == face).any()
        )
        print(
            f"{name} {ins}: distal {e[:, 0].mean():+.2f} ({e[:, 0].std():.2f}) proximal "
            f"{e[:, 1].mean():+.2f} ({e[:, 1].std():.2f}) length {L.mean():+.2f} "
            f"({L.std():.2f}) px, {len(e)} frames | {by_face}"
        )


#: What ``apexcorr`` sets against each band's seen-proximal apex error: the scene's numbers in
#: truth.toml, the band's luma (its tape's BGR) and its median width in the image.
COVARIATES = ("luma", "tape", "blur", "gamma", "exposure", "ambient", "metal_specular",
              "tape_specular", "lights", "jpeg", "width_px", "shaft_mm")  # fmt: skip


def apex_covariates(names: list[str]) -> None:
    """Per band: the mean apex error of its proximal end where its face is seen (and of its
    distal end where hidden), beside what might make it; then each covariate's correlation
    with the seen proximal error over all the bands."""
    import tomllib

    rows = []
    for name in names:
        session = _folder(name)
        d = pickle.loads((session / "obs.pkl").read_bytes())
        seen: dict = {}
        errs = _apex_errors(d, session, seen)
        t = tomllib.loads((session / "truth.toml").read_text())
        widths: dict[str, list[float]] = {}
        for _idx, _t, obs in d["kept"]:
            for ob in obs:
                c = ob.corners_flat
                if c is not None and np.isfinite(c).all():
                    widths.setdefault(ob.instrument, []).append(float(np.linalg.norm(c[0] - c[1])))
        opt, light = t["optics"], t["lighting"]
        for g in t["instruments"]:
            keys = [k for k in errs if k[1] == g["name"]]
            prox = [errs[k][1] for k in keys if seen[k][1]]
            dist = [errs[k][0] for k in keys if not seen[k][0]]
            if not prox:
                continue
            b, gr, r = g["tape_bgr"]
            rows.append({
                "band": f"{name} {g['name']} ({g['tape_colour']})",
                "proximal": float(np.mean(prox)),
                "distal": float(np.mean(dist)) if dist else float("nan"),
                "luma": 0.114 * b + 0.587 * gr + 0.299 * r,
                "tape": g["tape_thickness_mm"],
                "blur": opt["blur_sigma_px"],
                "gamma": opt["gamma"],
                "exposure": opt["exposure_stops"],
                "ambient": light["ambient"],
                "metal_specular": light["metal_specular"],
                "tape_specular": light["tape_specular"],
                "lights": len(t["lights"]),
                "jpeg": opt["jpeg_quality"],
                "width_px": float(np.median(widths.get(g["name"], [np.nan]))),
                "shaft_mm": g["shaft_diameter_mm"],
            })  # fmt: skip
    for row in rows:
        rest = " ".join(f"{k}={row[k]:.3g}" for k in COVARIATES)
        print(f"{row['band']}: proximal (seen) {row['proximal']:+.2f} px, distal (hidden) "
              f"{row['distal']:+.2f} px | {rest}")  # fmt: skip
    p = np.array([row["proximal"] for row in rows])
    for k in COVARIATES:
        x = np.array([row[k] for row in rows], float)
        print(f"{k}: r = {np.corrcoef(x, p)[0, 1]:+.2f} over {len(rows)} bands")


def view_sign_report(names: list[str], every: int = 10) -> None:
    """docs/tracking.md's check of ``InstrumentTracker.span_view_cos``: on every ``every``-th
    cached frame's detected bands, the cos psi it gives from the measured corners against the
    truth's (truth.toml's trocar, truth.csv's tip), and how often its sign is wrong from each
    threshold on (where the truth is at least 0.1 from side-on)."""
    import tomllib

    from lapsight.formats import read_truth
    from lapsight.tracking.tracker import MarkerTracker

    rows = []
    for name in names:
        session = _folder(name)
        d = pickle.loads((session / "obs.pkl").read_bytes())
        t = tomllib.loads((session / "truth.toml").read_text())
        C, geo = np.array(t["camera"]["centre_mm"]), {i["name"]: i for i in t["instruments"]}
        trackers = {tr.name: tr for tr in MarkerTracker(d["rig"]).trackers}
        truth = read_truth(session / "truth.csv")
        pairs = zip(truth.frame, truth.instrument, strict=True)
        key = {(int(f), str(i)): k for k, (f, i) in enumerate(pairs)}
        for idx, _t, obs in d["kept"][::every]:
            for ob in obs:
                if ob.status != "detected" or not np.isfinite(ob.corners_px).all():
                    continue
                g, tip = geo[ob.instrument], truth.tip_mm[key[(idx, ob.instrument)]]
                u = tip - np.array(g["trocar_mm"])
                u /= np.linalg.norm(u)
                ray = tip - (g["tip_offset_mm"] + g["length_mm"] / 2) * u - C
                true = float(u @ ray / np.linalg.norm(ray))
                rows.append((trackers[ob.instrument].span_view_cos(ob.corners_px), true))
    a = np.array(rows)
    ok = np.isfinite(a[:, 0])
    print(f"{len(a)} band-frames; off by {np.std(a[ok, 0] - a[ok, 1]):.3f} (sd)")
    for least in (0.1, 0.15, 0.2, 0.3):
        used = (np.abs(a[:, 0]) >= least) & (np.abs(a[:, 1]) >= 0.1)
        wrong = used & (np.sign(a[:, 0]) != np.sign(a[:, 1]))
        print(f"|cos psi| >= {least}: {used.sum()} used, {wrong.sum()} with the wrong sign")


def solve(
    name: str,
    overrides: dict,
    path: str = "offline",
    detail: list | None = None,
    unbias: str = "",
    first_pass: bool = False,
    true_diameter: bool = False,
    proximal_shift: float = 0.0,
    residuals: dict | None = None,
) -> dict[str, tuple[float, float]]:
    """``path``: "offline" (``lapsight track``), "causal" (the live filter alone) or
    "window:LAG:FRAMES" (the live station's window smoother). ``detail``: a list that gets, per
    band-frame counted, (session, instrument, tip error (3,), true tip (3,), corners (4, 2),
    true corners (4, 2)), for :func:`corner_report`. ``unbias``: "L", "W" or "LW", the oracle
    of :func:`_unbiased`; "w" or "m", that of :func:`_widths_exact`; "A", that of
    :func:`_apexes_unbiased`. ``true_diameter``: an oracle, each band's diameter fixed at the
    truth's (``estimate_diameter`` off). ``proximal_shift``: every band's proximal apex and
    corners moved this far (flattened px, + toward the distal end) first; ``residuals``: a dict
    that gets, per instrument, the mean squared ``residual_px`` of the fits (offline path), to
    see whether the 3D's own fit prefers one shift over another."""

    from lapsight.formats import read_truth
    from lapsight.pipeline import DEFAULT_SMOOTH_S, resolve_offline
    from lapsight.pose.estimators import ModelConfig, ModelEstimator

    session = _folder(name)
    if not (session / "obs.pkl").is_file():
        raise SystemExit(
            f"{session}: no cached observations; run `scripts/offline3d.py cache {name}` first "
            "(after `lapsight bench robustness` has rendered it)"
        )
    d = pickle.loads((session / "obs.pkl").read_bytes())
    if unbias == "A":
        d = _apexes_unbiased(d, session)
    elif unbias in ("w", "m"):
        d = _widths_exact(d, session, unbias)
    elif unbias:
        d = _unbiased(d, session, unbias)
    if proximal_shift:
        d = _shifted(d, proximal_shift)
    rig = d["rig"]
    if true_diameter:
        import tomllib

        band = {
            i["name"]: i["band_diameter_mm"]
            for i in tomllib.loads((session / "truth.toml").read_text())["instruments"]
        }
        rig = dataclasses.replace(rig, instruments=tuple(
            dataclasses.replace(i, marker=dataclasses.replace(
                i.marker, band_diameter_mm=band[i.name]))
            for i in rig.instruments
        ))  # fmt: skip
        overrides = dict(overrides, estimate_diameter=False)

    cfg = dataclasses.replace(ModelConfig(), **overrides)
    proc = _processor(rig, {} if true_diameter else d["schedules"])
    if first_pass:  # the first pass's 3D run again on the cached 2D, its measurements kept
        proc.estimator = ModelEstimator(rig, proc.camera, proc.pose, cfg)
        for _idx, t, obs in d["kept"]:
            proc.estimator(obs, t)
    truth = read_truth(session / "truth.csv")
    pairs = zip(truth.frame, truth.instrument, strict=True)
    key = {(int(f), str(i)): k for k, (f, i) in enumerate(pairs)}
    near = 8.0 * rig.camera.width / 1920.0
    errs: dict[str, list] = {}
    lag = round(DEFAULT_SMOOTH_S * 25)
    if path == "offline":
        solved = resolve_offline(proc, d["kept"], lag, cfg)
    elif path == "causal":
        solved = _causal(rig, d["kept"], cfg, None, 0)
    else:
        _, w_lag, w_frames = path.split(":")
        solved = _causal(rig, d["kept"], cfg, int(w_lag), int(w_frames))
    res2: dict[str, list[float]] = {}
    for (idx, _t, obs), tips in solved:
        for ob, tip in zip(obs, tips, strict=True):
            if np.isfinite(tip.residual_px):
                res2.setdefault(ob.instrument, []).append(tip.residual_px**2)
            j = key.get((idx, ob.instrument))
            if j is None or ob.status != "detected" or truth.visibility[j] != "visible":
                continue
            c = ob.corners_px
            if c is None or np.median(np.linalg.norm(c - truth.corners_px[j], axis=1)) > near:
                continue  # a false detection: bench robustness counts it apart
            if np.isfinite(tip.tip_mm).all():
                errs.setdefault(ob.instrument, []).append(tip.tip_mm - truth.tip_mm[j])
                if detail is not None:
                    detail.append(
                        (name, ob.instrument, tip.tip_mm - truth.tip_mm[j], truth.tip_mm[j], c,
                         truth.corners_px[j])
                    )  # fmt: skip
    if residuals is not None:
        residuals.update({k: float(np.mean(v)) for k, v in res2.items()})
    out = {}
    for k, e in errs.items():
        e = np.array(e)
        out[k] = (float(np.sqrt((e**2).mean(0)).max()), float(np.abs(e).max(0).max()))
    return out


def _fits(name: str, d: dict, overrides: dict) -> dict[tuple[int, str], np.ndarray]:
    """The offline 3D's tips (box frame, mm) per (frame, instrument) of the cached
    observations ``d``, the diameter fixed at the rig's (no schedules), with ``overrides``."""

    from lapsight.pipeline import DEFAULT_SMOOTH_S, resolve_offline
    from lapsight.pose.estimators import ModelConfig

    rig = d["rig"]

    cfg = dataclasses.replace(ModelConfig(), estimate_diameter=False, **overrides)
    proc = _processor(rig, {})  # no first-pass diameters: the rig's throughout
    out = {}
    for (idx, _t, obs), tips in resolve_offline(proc, d["kept"], round(DEFAULT_SMOOTH_S * 25), cfg):
        for ob, tip in zip(obs, tips, strict=True):
            if ob.status == "detected" and np.isfinite(tip.tip_mm).all():
                out[(idx, ob.instrument)] = tip.tip_mm.copy()
    return out


def selfcal(name: str, step: float = 0.5) -> dict[str, tuple[float, float]]:
    """Is a band's constant length bias (px) found from its own session? The 3D from the
    length alone (the width's weight off, the rig's diameter), then, per band, a regression of
    the measured end widths minus those that pose predicts on [1, w, -w s]: the width's own
    offset, the diameter's relative error and the proximal shift x (px, + toward the distal
    end) that would make the length right, ``s`` each frame's relative depth change per px of
    proximal shift (solved again with the shift ``step``). Returns per band (x found, x of the
    truth's mean apex errors: distal minus proximal)."""
    from lapsight.camera import camera_from_config, pose_from_config

    session = _folder(name)
    d = pickle.loads((session / "obs.pkl").read_bytes())
    rig = d["rig"]
    cam, pose = camera_from_config(rig.camera), pose_from_config(rig.camera)
    K = np.array([[cam.fx, cam.skew, cam.cx], [0.0, cam.fy, cam.cy]])
    C = pose.centre_box
    off = {"sigma_width_px": 1e3}
    base = _fits(name, d, off)
    moved = _fits(name, _shifted(d, step), off)
    geo = {i.name: i for i in rig.instruments}
    obs_of = {(idx, ob.instrument): ob for idx, _t, obs in d["kept"] for ob in obs}
    rows: dict[str, list] = {}
    for key, tip in base.items():
        if key not in moved:
            continue
        ob = obs_of[key]
        c = ob.corners_flat
        if c is None or not np.isfinite(c).all() or ob.apex_flat is None:
            continue
        g = geo[key[1]]
        T = np.array(g.trocar_mm, float)
        u = (tip - T) / np.linalg.norm(tip - T)
        r = g.marker.diameter_mm / 2
        wp = []
        for back in (g.marker.tip_offset_mm, g.marker.tip_offset_mm + g.marker.length_mm):
            E = tip - back * u
            n = np.cross(u, E - C)
            n /= np.linalg.norm(n)
            pts = pose.to_camera(np.stack([E + r * n, E - r * n]))
            px = (K @ np.c_[pts[:, :2] / pts[:, 2:], np.ones(2)].T).T
            wp.append(np.linalg.norm(px[0] - px[1]))
        ax = (c[0] + c[1] - c[2] - c[3]) / 2
        ax /= np.linalg.norm(ax)
        nr = np.array([-ax[1], ax[0]])
        wm = [abs((c[0] - c[1]) @ nr), abs((c[3] - c[2]) @ nr)]
        z0 = np.linalg.norm(tip - C)
        s = (np.linalg.norm(moved[key] - C) - z0) / z0 / step
        for e in range(2):
            rows.setdefault(key[1], []).append((wm[e] - wp[e], wp[e], s))
    errs = _apex_errors(d, session)
    out = {}
    for ins, v in sorted(rows.items()):
        a = np.array(v)
        A = np.c_[np.ones(len(a)), a[:, 1], -a[:, 1] * a[:, 2]]
        coef, *_ = np.linalg.lstsq(A, a[:, 0], rcond=None)
        res = a[:, 0] - A @ coef
        cov = np.linalg.inv(A.T @ A) * res.var()
        e = np.array([v for (_f, n), v in errs.items() if n == ins])
        true_x = float((e[:, 0] - e[:, 1]).mean())
        print(
            f"{name} {ins}: x {coef[2]:+.3f} (se {np.sqrt(cov[2, 2]):.3f}) px, truth "
            f"{true_x:+.3f}; width offset {coef[0]:+.2f} px, diameter {100 * coef[1]:+.2f} %; "
            f"s {a[:, 2].mean():.4f} ({a[:, 2].std():.4f}) /px, {len(a) // 2} frames",
            flush=True,
        )
        c2, *_ = np.linalg.lstsq(A[:, 1:], a[:, 0], rcond=None)  # no width offset
        print(f"  without the width offset: x {c2[1]:+.3f} px, diameter {100 * c2[0]:+.2f} %")
        out[ins] = (float(coef[2]), true_x)
    return out


def corner_report(detail: list) -> None:
    """docs/pose3d.md's "Where the corners go wrong": per band, the corners' errors against
    truth.csv's across the band (sd) and along it (both ends together, sd; the length's sd); then,
    pooled, the tip's error along the viewing ray by how side-on the band is seen (|cos psi|:
    the shaft against the ray to the band's centre, from truth.toml)."""
    import tomllib

    per: dict[tuple[str, str], list] = {}
    by_psi: list[tuple[float, float, float, float]] = []  # |cos psi|, ray err, dist, max err
    geo: dict[str, tuple] = {}
    for name, ins, err, tip, c, T in detail:
        if name not in geo:
            t = tomllib.loads((_folder(name) / "truth.toml").read_text())
            shafts = {
                i["name"]: (np.array(i["trocar_mm"]), i["tip_offset_mm"] + i["length_mm"] / 2)
                for i in t["instruments"]
            }
            geo[name] = (np.array(t["camera"]["centre_mm"]), shafts)
        C, shafts = geo[name]
        trocar, back = shafts[ins]
        u = (tip - trocar) / np.linalg.norm(tip - trocar)
        ray = tip - back * u - C
        dist = np.linalg.norm(tip - C)
        ax = (T[0] + T[1] - T[2] - T[3]) / 2
        ax /= np.linalg.norm(ax)
        nr = np.array([-ax[1], ax[0]])
        e = c - T
        per.setdefault((name, ins), []).append(
            (e.mean(axis=0) @ nr, (e[0] + e[1]) @ ax / 2, (e[2] + e[3]) @ ax / 2)
        )
        ray_err = err @ ((tip - C) / dist)
        by_psi.append((abs(u @ ray) / np.linalg.norm(ray), ray_err, dist, np.abs(err).max()))
    print("band: across sd px | along, both ends together, sd px | length sd px")
    for (name, ins), rows in per.items():
        a = np.array(rows)
        print(
            f"{name} {ins}: {a[:, 0].std():.2f} | {((a[:, 1] + a[:, 2]) / 2).std():.2f} | "
            f"{(a[:, 1] - a[:, 2]).std():.2f}"
        )
    b = np.array(by_psi)
    print("|cos psi|: band-frames, tip error along the ray rms mm (% of distance), > 2 mm")
    for lo, hi in ((0, 0.1), (0.1, 0.2), (0.2, 0.35), (0.35, 0.5), (0.5, 0.7), (0.7, 1.01)):
        m = (b[:, 0] >= lo) & (b[:, 0] < hi)
        if m.any():
            rms = np.sqrt((b[m, 1] ** 2).mean())
            pct = 100 * np.sqrt(((b[m, 1] / b[m, 2]) ** 2).mean())
            print(
                f"{lo:.2f}-{min(hi, 1):.2f}: {m.sum()}, {rms:.2f} mm ({pct:.2f} %), "
                f"{100 * (b[m, 3] > 2).mean():.1f} %"
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cache", help="track the sessions once and keep their 2D")
    c.add_argument("sessions", nargs="*", help="variant numbers or cache folder names")
    s = sub.add_parser("solve", help="the offline 3D again, with ModelConfig overrides")
    s.add_argument("overrides", help="JSON, e.g. '{\"gate_run\": 2}'")
    s.add_argument("sessions", nargs="*")
    s.add_argument(
        "--path", default="offline",
        help="offline (lapsight track), causal (the live filter) or window:LAG:FRAMES",
    )  # fmt: skip
    s.add_argument(
        "--unbias", choices=("L", "W", "LW", "A", "w", "m"), default="",
        help="an oracle: each band's mean length (L) and/or width (W) error taken away first, "
        "(A) each end's mean apex error, or in every frame each end's width made the truth's "
        "(w) or the two ends' mean width (m); with w or m, add --first-pass (the cached "
        "diameters are from the widths as measured)",
    )  # fmt: skip
    s.add_argument(
        "--first-pass", action="store_true",
        help="run the first pass's 3D again on the cached 2D instead of taking its cached "
        "diameters (the backward splice, ModelConfig.offline_both_ways, needs its measurements)",
    )  # fmt: skip
    s.add_argument(
        "--true-diameter", action="store_true",
        help="an oracle: each band's diameter fixed at the truth's, not estimated",
    )  # fmt: skip
    s.add_argument(
        "--proximal-shift", type=float, default=None, metavar="PX",
        help="move every band's proximal apex and corners PX (flattened, + toward the distal "
        "end) first, and print the fits' mean squared residual",
    )  # fmt: skip
    k = sub.add_parser("corners", help="where the corners err, and what it costs along the ray")
    k.add_argument("sessions", nargs="*")
    x = sub.add_parser("apexes", help="each band's mean apex errors against the truth's")
    x.add_argument("sessions", nargs="*")
    r = sub.add_parser("apexcorr", help="the seen proximal ends' apex errors against the scene")
    r.add_argument("sessions", nargs="*")
    q = sub.add_parser("selfcal", help="each band's length bias found from its own session?")
    q.add_argument("sessions", nargs="*")
    v = sub.add_parser("viewsign", help="span_view_cos against the truth's cos psi")
    v.add_argument("sessions", nargs="*")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    names = args.sessions or [str(n) for n in HD_VARIANTS]
    per_session = {"cache": cache, "apexes": apex_report, "selfcal": selfcal}
    if args.what in per_session:
        for n in names:
            per_session[args.what](n)
        return 0
    if args.what == "apexcorr":
        apex_covariates(names)
        return 0
    if args.what == "viewsign":
        view_sign_report(args.sessions or [str(n) for n in ALL_VARIANTS])
        return 0
    if args.what == "corners":
        detail: list = []
        for n in names:
            solve(n, {}, detail=detail)
        corner_report(detail)
        return 0
    rmse, mx = [], []
    for n in names:
        res: dict[str, float] = {}
        o = solve(
            n, json.loads(args.overrides), args.path, unbias=args.unbias,
            first_pass=args.first_pass, true_diameter=args.true_diameter,
            proximal_shift=args.proximal_shift or 0.0, residuals=res,
        )  # fmt: skip
        r, m = max(x[0] for x in o.values()), max(x[1] for x in o.values())
        rmse.append(r)
        mx.append(m)
        each = " ".join(f"{k} {a:.2f}/{b:.2f}" for k, (a, b) in o.items())
        fit = ""
        if args.proximal_shift is not None:
            fit = " | mean residual^2 " + " ".join(f"{k} {v:.4f}" for k, v in sorted(res.items()))
        print(f"{n}: rmse {r:.2f} max {m:.2f}  ({each}){fit}", flush=True)
    print(
        f"MEDIAN rmse {np.median(rmse):.2f} max {np.median(mx):.2f} | mean rmse "
        f"{np.mean(rmse):.2f} max {np.mean(mx):.2f} | meet rmse {sum(r <= 0.7 for r in rmse)} "
        f"max {sum(m <= 2.0 for m in mx)} of {len(names)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
