#!/usr/bin/env python
"""Where the bands' ends err along the band, and which part of a variant makes them err: the
harness behind docs/pose3d.md's "The ends' constant bias" (issue 12).

``render`` draws a short session of ``synth --variant N`` with one part of the set-up taken
away (the blur, the tape, the specular light, the second light, the noise, all shading, or
everything at once: ``pure``), and writes its frames as the camera stream does (``avi``:
Motion-JPEG, chroma at half resolution), as JPEG with full-resolution chroma (``jpeg444``,
quality 100), or losslessly (``png``)::

    .venv/bin/python scripts/endbias.py render 3 pure --format png
    .venv/bin/python scripts/endbias.py measure benchmarks/cache/endbias/v03-pure-png
    .venv/bin/python scripts/endbias.py measure benchmarks/cache/endbias/v03-* --edges left
    .venv/bin/python scripts/endbias.py model benchmarks/cache/endbias/v03-pure-png left 100
    .venv/bin/python scripts/endbias.py measure benchmarks/cache/endbias/v05-* --diameter true

``measure`` tracks each folder as setting A of ``bench robustness`` does (the pose from the pad
in the first frame; the model estimator feeding the 2D its diameter and view) and prints per
band, on the detected and visible frames, the corners' error along the band (truth.csv's
corners, flattened): the distal end, the proximal end (each + outward), the length and the
width, mean and sd in pixels. ``--edges NAME`` also measures that band's end edge points
themselves against the exact image of its end circles (truth.toml's pose, trocar and band
radius): the signed distance of each point to the nearest point of the projected circle, +
outward, in the local view the end fit works in. The renders go to ``benchmarks/cache/endbias``.

``model`` predicts, from a frame's colours either side of each end, how far the stream's
chroma at half resolution moves the end rule's crossing (:func:`chroma_offset`).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "cache" / "endbias"
WHAT = ("base", "noblur", "notape", "nospec", "onelight", "nonoise", "flat", "pure")


def _without(variant, what: str):
    """``variant`` with one part of its set-up taken away (see the module docstring)."""
    sc, rig = variant.scene, variant.true_rig
    flat = dict(ambient=1.0, diffuse=0.0, metal_specular=0.0, tape_specular=0.0)
    if what == "noblur":
        sc = dataclasses.replace(sc, blur_sigma_px=0.0)
    elif what == "nospec":
        sc = dataclasses.replace(sc, metal_specular=0.0, tape_specular=0.0)
    elif what == "onelight":
        sc = dataclasses.replace(sc, extra_lights=())
    elif what == "nonoise":
        sc = dataclasses.replace(sc, noise_sigma=0.0)
    elif what == "flat":
        sc = dataclasses.replace(sc, shadow_strength=0.0, **flat)
    elif what == "pure":
        sc = dataclasses.replace(
            sc, shadow_strength=0.0, blur_sigma_px=0.0, noise_sigma=0.0, extra_lights=(), **flat
        )
    if what in ("notape", "pure"):
        ins = tuple(
            dataclasses.replace(
                i, marker=dataclasses.replace(i.marker, band_diameter_mm=i.marker.diameter_mm)
            )
            for i in rig.instruments
        )
        rig = dataclasses.replace(rig, instruments=ins)
    return dataclasses.replace(variant, scene=sc, true_rig=rig)


class _FrameFiles:
    """Stands in for ``cv2.VideoWriter`` in :func:`write_session`: each frame to
    ``frames/NNNNNN.png`` or ``.jpg`` (quality 100, chroma at full resolution) beside the
    session's other files, which the tracker reads as a folder of images."""

    def __init__(self, path: str, fmt: str) -> None:
        self.dir = Path(path).parent / "frames"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fmt, self.i = fmt, 0

    def isOpened(self) -> bool:  # cv2's name
        return True

    def set(self, *_args) -> None:
        pass

    def write(self, frame: np.ndarray) -> None:
        if self.fmt == "png":
            cv2.imwrite(str(self.dir / f"{self.i:06d}.png"), frame)
        else:
            params = [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_SAMPLING_FACTOR]
            params.append(cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444)
            cv2.imwrite(str(self.dir / f"{self.i:06d}.jpg"), frame, params)
        self.i += 1

    def release(self) -> None:
        pass


def render(n: int, what: str, fmt: str, seconds: float) -> Path:
    from lapsight.synthetic import session
    from lapsight.synthetic.variants import draw_variant

    out = OUT / f"v{n:02d}-{what}-{fmt}"
    v = _without(draw_variant(n), what)
    opts = session.variant_options(v, seconds=seconds, preview=False)
    if fmt == "avi":
        if what == "pure":
            opts = dataclasses.replace(opts, jpeg_quality=100)
        session.write_session(out, opts, variant=v)
        return out

    class _Writer(_FrameFiles):
        def __init__(self, path: str, *_args) -> None:
            super().__init__(path, fmt)

        @staticmethod
        def fourcc(*_args) -> int:
            return 0

    class _Cv2:  # cv2 as write_session sees it, its video writer replaced
        VideoWriter = _Writer

        def __getattr__(self, name: str):
            return getattr(cv2, name)

    real = session.cv2
    session.cv2 = _Cv2()  # type: ignore[assignment]
    try:
        session.write_session(out, opts, variant=v)
    finally:
        session.cv2 = real
    return out


def _source(folder: Path) -> Path:
    return folder / "frames" if (folder / "frames").is_dir() else folder / "video.avi"


def _geometry(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors along the band (toward the distal end) and across it, from its corners."""
    ax = (c[0] + c[1] - c[2] - c[3]) / 2
    ax = ax / np.linalg.norm(ax)
    return ax, np.array([-ax[1], ax[0]])


def measure(folder: Path, edges: str | None, diameter: str = "estimate") -> None:
    import lapsight.detection.corners as corners_mod
    import lapsight.tracking.tracker as tracker_mod
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.camera.models import Pose
    from lapsight.detection import _scan
    from lapsight.formats import read_truth
    from lapsight.pose.pad import ensure_pose
    from lapsight.processing import FrameProcessor
    from lapsight.rig import load_rig
    from lapsight.sources.video import FrameSource

    rig = load_rig(folder / "rig.toml")
    cam = camera_from_config(rig.camera)
    with FrameSource(_source(folder)) as src:
        first = next(fr.image for fr in src if fr.image is not None)
    rig, _ = ensure_pose(rig, first, cam)
    proc = FrameProcessor(rig, "model", camera=cam, pose=pose_from_config(rig.camera))
    truth_toml = tomllib.loads((folder / "truth.toml").read_text())
    true_d = {i["name"]: i["band_diameter_mm"] for i in truth_toml["instruments"]}
    fixed = proc.tracker.use_band_diameter  # --diameter true: the end fit's band held at the truth
    if diameter == "rig":  # the rig's shaft diameter throughout: no estimate handed back
        proc.tracker.use_band_diameter = lambda name, d: None  # type: ignore[method-assign]
    truth = read_truth(folder / "truth.csv")
    key = {
        (int(f), str(i)): k
        for k, (f, i) in enumerate(zip(truth.frame, truth.instrument, strict=True))
    }
    t = truth_toml
    true_pose = Pose.from_rvec_tvec(np.array(t["camera"]["rvec"]), np.array(t["camera"]["tvec"]))
    inst = {i["name"]: i for i in t["instruments"]}

    # --edges: every measure_band call's end points, in the local view they are fitted in.
    calls: list = []
    if edges is not None:
        seen: dict = {}
        fit = _scan.fit_band
        band = tracker_mod.measure_band

        def fit_spy(flat, n_pos, n_neg, n_dist, *rest):
            # The view the compiled fit makes (corners._LocalView) and its end points there.
            view = corners_mod._LocalView.around(cam, np.add.reduce(flat, axis=0) / len(flat))
            local = view.to_local(flat)
            e = n_pos + n_neg
            seen["pts"] = (local[e : e + n_dist].copy(), local[e + n_dist :].copy())
            seen["view"] = view
            return fit(flat, n_pos, n_neg, n_dist, *rest)

        def band_spy(*a, **k):
            m = band(*a, **k)
            if m is not None:
                calls.append((m, seen["pts"], seen["view"]))
            return m

        _scan.fit_band = fit_spy
        tracker_mod.measure_band = band_spy
    rows: dict[str, list] = {}
    dist: dict[int, list] = {0: [], 1: []}
    circle = np.linspace(0.0, 2 * np.pi, 4000, endpoint=False)
    with FrameSource(_source(folder), prefetch=2) as src:
        for fr in src:
            if fr.image is None:
                continue
            calls.clear()
            obs = proc.track(fr.image, fr.time_s)
            proc.estimate(obs, fr.time_s)
            if diameter == "true":
                for name, d in true_d.items():
                    fixed(name, d)
            for ob in obs:
                j = key.get((fr.index, ob.instrument))
                if j is None or ob.status != "detected" or truth.visibility[j] != "visible":
                    continue
                c, T = ob.corners_flat, truth.corners_px[j]
                if not np.isfinite(c).all() or np.linalg.norm(ob.corners_px - T, axis=1).max() > 8:
                    continue
                T = cam.flatten(T)
                ax, nr = _geometry(T)
                e = c - T
                width = (
                    abs((c[0] - c[1] + c[3] - c[2]) @ nr) - abs((T[0] - T[1] + T[3] - T[2]) @ nr)
                ) / 2
                rows.setdefault(ob.instrument, []).append(
                    ((e[0] + e[1]) @ ax / 2, -(e[2] + e[3]) @ ax / 2, width)
                )
                if ob.instrument != edges or not calls:
                    continue
                Tpx = truth.corners_px[j]
                _, (f_dist, f_prox), view = min(
                    calls, key=lambda cl: np.nan_to_num(
                        np.linalg.norm(cl[0].corners_px - Tpx, axis=1).max(), nan=1e9)
                )  # fmt: skip
                band_truth = inst[edges]
                tip, trocar = truth.tip_mm[j], np.array(band_truth["trocar_mm"])
                d = (tip - trocar) / np.linalg.norm(tip - trocar)
                e1 = np.cross(d, [0.0, 0.0, 1.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(d, e1)
                r = band_truth["band_diameter_mm"] / 2
                for k, (off, pts, out) in enumerate(
                    ((band_truth["tip_offset_mm"], f_dist, 1.0),
                     (band_truth["tip_offset_mm"] + band_truth["length_mm"], f_prox, -1.0))
                ):  # fmt: skip
                    if len(pts) == 0:
                        continue
                    E = tip - off * d
                    ring = E + r * (np.cos(circle)[:, None] * e1 + np.sin(circle)[:, None] * e2)
                    local = view.to_local(cam.flatten(cam.project_box(ring, true_pose)))
                    ends = cam.project_box(np.array([E, E + d]), true_pose)
                    a2 = view.to_local(cam.flatten(ends))
                    u = (a2[1] - a2[0]) / np.linalg.norm(a2[1] - a2[0])
                    gap = np.linalg.norm(pts[:, None, :] - local[None], axis=2)
                    near = local[gap.argmin(axis=1)]
                    dist[k].extend(np.sign((pts - near) @ u * out) * gap.min(axis=1))
    if edges is not None:  # the spies out again, for the next folder
        _scan.fit_band, tracker_mod.measure_band = fit, band
    print(f"{folder.name}: corners along the band (px, + outward), mean ± sd")
    for name, r in rows.items():
        a = np.array(r)
        length = a[:, 0] + a[:, 1]
        print(
            f"  {name}: {len(a)} frames | distal {a[:, 0].mean():+.2f} ± {a[:, 0].std():.2f} | "
            f"proximal {a[:, 1].mean():+.2f} ± {a[:, 1].std():.2f} | length "
            f"{length.mean():+.2f} ± {length.std():.2f} | width {a[:, 2].mean():+.2f} ± "
            f"{a[:, 2].std():.2f}"
        )
    for k, end in ((0, "distal"), (1, "proximal")):
        if dist[k]:
            g = np.array(dist[k])
            print(
                f"  {edges} {end} edge points against the true end circle: {len(g)}, mean "
                f"{g.mean():+.3f} px, median {np.median(g):+.3f}, sd {g.std():.3f}"
            )


GAMMA = 2.2
LUMA = np.array([0.114, 0.587, 0.299])  # on B, G, R: the JPEG's Y'


def chroma_offset(
    inside8: np.ndarray, outside8: np.ndarray, w: np.ndarray, sig_l: float, sig_c: float
) -> float:
    """Where the end rule (``_scan._cross_at``: halfway between the linear levels 1.5-3 px
    either side) puts a step from 8-bit colour ``inside8`` to ``outside8`` (BGR) on the profile
    of weights ``w`` (linear light), relative to the true edge (px, + outward): a forward model
    of one scan line from the scene to the decoded pixels. The optics blur the step by
    ``sig_l`` px in linear light; the stream then blurs its chroma (each channel minus Y') by
    ``sig_c`` px in gamma-encoded values: JPEG's 4:2:0 chroma is a 2x2 average, replicated on
    decoding (libjpeg without fancy upsampling, FFmpeg) for a variance of 1/3 + 1/3 px^2
    (``sig_c`` 0.816), or interpolated (cv2.imdecode) for 1/3 + 2/3 (1.0); 0 for PNG."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.special import ndtr

    def lin(v):
        return 255.0 * (np.clip(v, 0.0, 255.0) / 255.0) ** GAMMA

    dx = 0.02
    x = np.arange(-12.0, 12.0, dx)
    a, b = lin(np.asarray(inside8, float)), lin(np.asarray(outside8, float))
    mix = b + (a - b) * ndtr(-x / max(sig_l, 1e-3))[:, None]
    enc = 255.0 * (mix / 255.0) ** (1.0 / GAMMA)
    y = enc @ LUMA
    chroma = enc - y[:, None]
    if sig_c > 0:
        chroma = gaussian_filter1d(chroma, sig_c / dx, axis=0, mode="nearest")
    prof = lin(y[:, None] + chroma) @ w
    c = 0.0
    for _ in range(4):
        v_in = prof[(x >= c - 3.0) & (x <= c - 1.5)].mean()
        v_out = prof[(x >= c + 1.5) & (x <= c + 3.0)].mean()
        level, sgn = 0.5 * (v_in + v_out), np.sign(v_in - v_out)
        j = np.flatnonzero((sgn * (prof[:-1] - level) >= 0) & (sgn * (prof[1:] - level) < 0))
        if len(j) == 0:
            return float("nan")
        j = j[np.argmin(np.abs(x[j] - c))]
        c = float(x[j] + dx * (prof[j] - level) / (prof[j] - prof[j + 1]))
    return c


def model(folder: Path, name: str, frame: int, sig_l: float) -> None:
    """:func:`chroma_offset` for ``name``'s two ends in ``frame``, the colours taken 3.5 px
    either side of the step along the band's axis (truth.csv's corners)."""
    from lapsight.detection.color import BandColor
    from lapsight.formats import read_truth
    from lapsight.rig import load_rig
    from lapsight.sources.video import FrameSource

    ins = load_rig(folder / "rig.toml").instrument(name)
    color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
    truth = read_truth(folder / "truth.csv")
    j = next(k for k, (f, i) in enumerate(zip(truth.frame, truth.instrument, strict=True))
             if int(f) == frame and i == name)  # fmt: skip
    with FrameSource(_source(folder)) as src:
        img = next(fr.image for fr in src if fr.index == frame)
    c = truth.corners_px[j]
    ax, _ = _geometry(c)
    for end, E, sgn in (("distal", (c[0] + c[1]) / 2, 1.0), ("proximal", (c[2] + c[3]) / 2, -1.0)):

        def at(o: float, E=E, sgn=sgn) -> np.ndarray:
            p = np.round(E + sgn * o * ax).astype(int)
            return img[p[1], p[0]].astype(float)

        walk = [at(o) for o in range(-12, 16)]
        step = int(np.argmax([np.abs(walk[i + 1] - walk[i]).sum() for i in range(27)])) - 11.5
        a8, b8 = at(step - 3.5), at(step + 3.5)
        got = "  ".join(
            f"sig_c {sc}: {chroma_offset(a8, b8, color.w_end, sig_l, sc):+.3f}"
            for sc in (0.0, 0.816, 1.0)
        )
        print(f"{name} {end}: inside {a8} outside {b8} | the end rule's offset (px): {got}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    r = sub.add_parser("render", help="a short variant session with one part taken away")
    r.add_argument("variant", type=int)
    r.add_argument("without", choices=WHAT, help="what to take away (base: nothing)")
    r.add_argument("--format", choices=("avi", "png", "jpeg444"), default="avi")
    r.add_argument("--seconds", type=float, default=12.0)
    m = sub.add_parser("measure", help="the corners' and the end edges' errors along the band")
    m.add_argument("folders", nargs="+", type=Path)
    m.add_argument("--edges", metavar="NAME", help="also this band's end edge points")
    m.add_argument(
        "--diameter", choices=("estimate", "true", "rig"), default="estimate",
        help="the band diameter the end fit takes: the 3D's estimate (as lapsight tracks), "
        "truth.toml's (an oracle) or the rig's shaft diameter throughout",
    )  # fmt: skip
    f = sub.add_parser("model", help="the stream's chroma path's offset of a band's end rule")
    f.add_argument("folder", type=Path)
    f.add_argument("instrument")
    f.add_argument("frame", type=int)
    f.add_argument("--blur", type=float, default=0.35, help="the optics' blur (px)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    if args.what == "model":
        model(args.folder, args.instrument, args.frame, args.blur)
        return 0
    if args.what == "render":
        print(render(args.variant, args.without, args.format, args.seconds))
        return 0
    for folder in args.folders:
        measure(folder, args.edges, args.diameter)
    return 0


if __name__ == "__main__":
    sys.exit(main())
