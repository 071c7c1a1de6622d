"""A ray-casting renderer of the box trainer that is exact by construction.

Every pixel is un-projected through the rig's own camera model (fisheye or pinhole, with cv2's
conventions) to a ray from the camera centre, and the ray is intersected analytically with the
scene: the box floor and walls, the pad (a textured slab), optional distractors on it (pegs and
rings of a band's colour), and per instrument a shaft cylinder, its tape band (a cylinder of the
band's own outer radius between the band's two end circles, with the annular steps from shaft to
tape at both ends), an end cap and two jaws. Four rays per pixel (a rotated-grid pattern)
anti-alias every edge, so the band's outline in the image is where the camera model puts it, to a
small fraction of a pixel.

The image is formed in linear light under one or more directional lights (each casting the
shafts' shadows), then optionally blurred by a Gaussian point-spread function, exposed (a gain
per channel: exposure and white balance), tone-encoded with the scene's gamma, and given sensor
noise; the video writer adds JPEG.

The static background is rendered (and blurred) once. Per frame only the pixels inside each
instrument's projected outline (plus a margin) are ray-cast, and only the shadow's outline on the
pad is re-shaded (and re-blurred, in small boxes about them), so a 1920x1080 frame costs a few
tens of milliseconds on one core. Outlines are projected only inside the camera model's valid
cone (``CameraModel.valid``: a distortion polynomial folds back beyond it); the parts of a shaft
that reach beyond that cone lie off the image, which the cone contains, and are dropped.

This is a purpose-built renderer (no library ray-casts cv2's fisheye model, and a generic one would
not give the per-pixel band coverage the truth file needs); the camera model it un-projects with
is tested against cv2.fisheye.projectPoints / cv2.projectPoints.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import camera_from_config, pose_from_config
from lapsight.colors import hsv_range_center, hsv_to_bgr
from lapsight.errors import RigError
from lapsight.rig import Rig
from lapsight.synthetic.scene import Distractor, SceneConfig

#: Rotated-grid supersampling offsets in pixels (4 rays per pixel).
SUBSAMPLES = ((-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125))
_GAMMA = 2.2  #: the sRGB colours of the materials are decoded with this gamma
_VISIBLE_SHARE = 0.995
_OCCLUDED_SHARE = 0.05
#: An outline that reaches beyond the camera model's valid cone is halved at most this often.
_MAX_SPLIT = 7
#: The renderer's revision: a cached render of an older one is rendered again
#: (:func:`lapsight.synthetic.scenarios.revision_tag`). 2: outlines cover the end circles'
#: bulge (a band seen near end-on had lost part of its far rim).
RENDERER_REVISION = 2
#: The angles of the ring drawn about each axis sample of an outline (16 points: the polygon's
#: inscribed radius is 2 % short, well inside the outline's 2.5 px margin).
_RING = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
_RING_COS, _RING_SIN = np.cos(_RING)[:, None], np.sin(_RING)[:, None]
_CONE_MARGIN_RAD = math.radians(0.5)
# Primitive kinds of an instrument.
_SHAFT, _CAP, _JAW, _BAND, _STEP = range(5)


def _lin(bgr: Sequence[float]) -> np.ndarray:
    """sRGB 0..255 (approximated as gamma 2.2) -> linear 0..1, float32 (3,)."""
    return (np.asarray(bgr, np.float32) / 255.0) ** _GAMMA


_LUT_SIZE = 4096


def _tone_lut(gamma: float) -> np.ndarray:
    """The tone curve v = lin ** (1 / gamma) as a 4096-entry uint8 table over lin in 0..1 (finer
    than 8-bit output in every range but the darkest few levels)."""
    return (np.linspace(0.0, 1.0, _LUT_SIZE) ** (1.0 / gamma) * 255.0 + 0.5).astype(np.uint8)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True, slots=True)
class InstrumentPose:
    """One instrument at one instant: ``tip_mm`` (3,) float64, box frame, mm; the jaws' opening
    half-angle ``jaw_open_rad`` and the roll of the jaws about the shaft ``roll_rad`` (radians)."""

    name: str
    tip_mm: np.ndarray
    jaw_open_rad: float = 0.1
    roll_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class ThreadWrap:
    """A suture thread wound over an instrument's band.

    ``instrument`` names it; the helix is centred ``centre_frac`` of the way from the band's distal
    to its proximal edge, spans ``span_mm`` along the shaft in ``turns`` turns, and then runs to
    ``anchor_mm`` (3,) on the pad."""

    instrument: str
    centre_frac: float = 0.5
    span_mm: float = 3.0
    turns: float = 1.5
    anchor_mm: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class InstrumentTruth:
    """What the renderer knows of one instrument in one frame.

    ``tip_mm`` (3,) float64 box frame mm; ``corners_px`` (4, 2) float64 raw pixels, NaN where off
    the image (c0, c1 distal, c2, c3 proximal, tracing the outline); ``visibility`` one of visible,
    partial, occluded, out_of_view; ``shown_px`` and ``full_px``: the band's area in pixels as shown
    and as it would be with nothing in front of it (inside the image)."""

    name: str
    tip_mm: np.ndarray
    corners_px: np.ndarray
    visibility: str
    shown_px: float
    full_px: float


@dataclass(frozen=True, slots=True)
class _Geometry:
    """One instrument's primitives at one instant (box frame, mm)."""

    name: str
    T: np.ndarray  # trocar
    d: np.ndarray  # unit shaft direction, trocar -> tip
    L: float  # trocar -> tip distance
    r: float  # shaft radius
    r_band: float  # the band's outer radius (the shaft's plus the tape's thickness)
    s_band: tuple[float, float]  # band's proximal and distal s (distance from T along d)
    s_end: float  # where the shaft ends and the jaws begin
    jaws: tuple[tuple[np.ndarray, np.ndarray, float], ...]  # (start, end, radius)
    tip: np.ndarray

    def point(self, s: float | np.ndarray) -> np.ndarray:
        return self.T + np.multiply.outer(s, self.d)


class Renderer:
    """Renders frames of one rig's box trainer. The rig must have a camera pose.

    The band's true outer diameter is the rig's ``marker.band_diameter_mm`` when it gives one,
    else ``marker.diameter_mm`` (no tape thickness)."""

    def __init__(self, rig: Rig, scene: SceneConfig | None = None, seed: int = 0) -> None:
        self.rig = rig
        self.scene = scene or SceneConfig()
        self.cam = camera_from_config(rig.camera)
        pose = pose_from_config(rig.camera)
        if pose is None:
            raise RigError(
                f"{rig.source}: camera.rvec and camera.tvec are needed to render a scene "
                "(the box frame's pose in the camera frame)"
            )
        self.pose = pose
        self.C = pose.centre_box.astype(np.float64)
        self.W, self.H = self.cam.width, self.cam.height
        self._rng_static = np.random.default_rng(seed)
        self._instruments = {ins.name: ins for ins in rig.instruments}
        sc = self.scene
        if sc.band_bgr and len(sc.band_bgr) != len(rig.instruments):
            raise ValueError(
                f"scene.band_bgr gives {len(sc.band_bgr)} colours for {len(rig.instruments)} "
                "instruments: give one per instrument, in the rig's order, or none"
            )
        self._band_lin = {
            ins.name: _lin(
                sc.band_bgr[j]
                if sc.band_bgr
                else hsv_to_bgr(hsv_range_center(ins.marker.hsv_low, ins.marker.hsv_high))
            )
            for j, ins in enumerate(rig.instruments)
        }
        self._lights = [
            (_unit(np.asarray(li.direction, np.float64)).astype(np.float32), li) for li in sc.lights
        ]
        # The sensor: per-channel gain (exposure, white balance) and the tone curve.
        gain = 2.0**sc.exposure_stops * np.asarray(sc.white_balance, np.float64)
        self._enc_scale = (gain * (_LUT_SIZE - 1)).astype(np.float32)
        self._lut = _tone_lut(sc.gamma)
        self._blur_r = math.ceil(3.0 * sc.blur_sigma_px) if sc.blur_sigma_px > 0 else 0
        # Box-frame unit rays, one (H*W, 3) float32 field per subsample.
        self._rays = [
            self.cam.ray_field(o).reshape(-1, 3) @ pose.R.astype(np.float32) for o in SUBSAMPLES
        ]
        centre_ray = self.cam.ray_field().reshape(-1, 3)
        sin2 = 1.0 - np.clip(centre_ray[:, 2], -1, 1) ** 2
        self._vignette = (1.0 - sc.vignetting * sin2).astype(np.float32)
        self._render_background()
        self._make_noise_bank()
        self._mask = np.zeros((self.H, self.W), np.uint8)
        self._tmp = np.zeros((self.H, self.W), np.uint8)
        self._posmap = np.full(self.H * self.W, -1, np.int32)
        self._slot = {ins.name: j for j, ins in enumerate(rig.instruments)}
        self._shadow_factor = np.ones(self.H * self.W, np.float32)
        self._lin_buf = self._bg_lin.copy() if self._blur_r else None

    # ---------------------------------------------------------------- the sensor -----------------
    def encode(self, lin: np.ndarray) -> np.ndarray:
        """Linear light (..., 3) float32 -> uint8 (..., 3): the gain per channel (2^exposure x
        white balance), clipped, then the tone curve v = lin^(1/gamma)."""
        i = lin * self._enc_scale
        i += 0.5
        np.clip(i, 0, _LUT_SIZE - 1, out=i)
        return self._lut[i.astype(np.int32)]

    def _blur(self, img: np.ndarray) -> np.ndarray:
        """The optics' Gaussian point-spread function (sigma ``blur_sigma_px``) on a linear
        (h, w, 3) float32 image, reflecting at its borders."""
        k = 2 * self._blur_r + 1
        return cv2.GaussianBlur(img, (k, k), self.scene.blur_sigma_px)

    # ---------------------------------------------------------------- background (once) ----------
    def _render_background(self) -> None:
        sc = self.scene
        hx, hy = self.rig.pad.width_mm / 2, self.rig.pad.depth_mm / 2
        floor_z = -sc.pad_thickness_mm
        tex = self._pad_texture()
        acc = np.zeros((self.H * self.W, 3), np.float32)
        t_centre = None
        C = self.C.astype(np.float32)
        d_pixels = [self._pixels_near(dsc) for dsc in sc.distractors]
        d_albedo = [_lin(dsc.bgr) for dsc in sc.distractors]
        for k, V in enumerate(self._rays):
            t = np.full(V.shape[0], np.inf, np.float32)
            # 0 wall, 1 floor, 2 pad top, 3 pad side, 4 + i distractor i
            mat = np.zeros(V.shape[0], np.int8)
            normal = np.zeros_like(V)

            def plane(
                axis: int,
                value: float,
                bounds,
                material: int,
                n_sign: float,
                V=V,
                t=t,
                mat=mat,
                normal=normal,
            ) -> None:
                with np.errstate(divide="ignore", invalid="ignore"):
                    tt = (value - C[axis]) / V[:, axis]
                ok = np.isfinite(tt) & (tt > 0) & (tt < t)
                for ax, lo, hi in bounds:
                    coord = C[ax] + tt * V[:, ax]
                    ok &= (coord >= lo) & (coord <= hi)
                t[ok] = tt[ok]
                mat[ok] = material
                normal[ok] = 0.0
                normal[ok, axis] = n_sign

            big = 1e4
            bx, by, top = sc.box_half_x_mm, sc.box_half_y_mm, sc.box_top_z_mm
            plane(2, floor_z, [(0, -bx, bx), (1, -by, by)], 1, 1.0)
            for sgn in (-1.0, 1.0):
                plane(0, sgn * bx, [(1, -big, big), (2, floor_z, top)], 0, -sgn)
                plane(1, sgn * by, [(0, -big, big), (2, floor_z, top)], 0, -sgn)
                plane(0, sgn * hx, [(1, -hy, hy), (2, floor_z, 0.0)], 3, sgn)
                plane(1, sgn * hy, [(0, -hx, hx), (2, floor_z, 0.0)], 3, sgn)
            plane(2, 0.0, [(0, -hx, hx), (1, -hy, hy)], 2, 1.0)
            for i, (dsc, px) in enumerate(zip(sc.distractors, d_pixels, strict=True)):
                td, nd = _ray_distractor(self.C, V[px], dsc)
                closer = td < t[px]
                sel = px[closer]
                t[sel] = td[closer]
                mat[sel] = 4 + i
                normal[sel] = nd[closer]

            P = C + t[:, None] * V
            albedo = np.empty_like(V)
            albedo[:] = _lin(sc.wall_bgr)
            albedo[mat == 1] = _lin(sc.floor_bgr)
            on_pad = mat >= 2
            on_pad &= mat <= 3
            u = ((P[on_pad, 0] + hx) / sc.pad_texture_mm - 0.5).astype(np.float32)
            v = ((hy - P[on_pad, 1]) / sc.pad_texture_mm - 0.5).astype(np.float32)
            albedo[on_pad] = _sample(tex, u, v)
            albedo[mat == 3] *= 0.8
            plastic = mat >= 4
            for i, a in enumerate(d_albedo):
                albedo[mat == 4 + i] = a
            shade = np.full(V.shape[0], sc.ambient, np.float32)
            spec = np.zeros(V.shape[0], np.float32)
            for L, light in self._lights:
                ndotl = np.clip(normal @ L, 0.0, None)
                h = _unit_rows(L[None, :] - V)
                ndoth = np.clip(np.einsum("ij,ij->i", normal, h), 0, None)
                if sc.distractors:
                    lit = self._distractor_light(P, L, sc.distractors)
                    ndotl *= lit
                    ndoth *= lit
                shade += light.diffuse * ndotl
                # A faint sheen on the moist pad, a plastic one on the distractors.
                spec += light.specular * (
                    0.04 * ndoth**30 * on_pad
                    + sc.tape_specular * ndoth**sc.tape_shininess * plastic
                )
            lit_col = albedo * shade[:, None]
            lit_col += spec[:, None]
            acc += lit_col
            if k == 0:
                t_centre = t
        self._bg_lin = (acc / len(self._rays)) * self._vignette[:, None]
        assert t_centre is not None  # set by the first of the (non-empty) subsample fields
        self._bg_t = t_centre
        V0 = self._rays[0]
        self._bg_xyz = C + self._bg_t[:, None] * V0
        img = self._bg_lin.reshape(self.H, self.W, 3)
        if self._blur_r:
            img = self._blur(img)
        self.background = self.encode(img)

    def _pixels_near(self, dsc: Distractor) -> np.ndarray:
        """Flat indices (M,) of the pixels whose rays may meet distractor ``dsc``: its bounding
        box's image (sampled on a 3 x 3 x 3 grid, 3 px margin), or every pixel when part of the
        box is outside the camera model's valid cone."""
        cx, cy = dsc.centre_mm
        R = dsc.radius_mm
        g = np.array(
            [[x, y, z] for x in (cx - R, cx, cx + R) for y in (cy - R, cy, cy + R)
             for z in (0.0, dsc.height_mm / 2, dsc.height_mm)]
        )  # fmt: skip
        X = self.pose.to_camera(g)
        if not self.cam.valid(X).all():
            return np.arange(self.H * self.W, dtype=np.int64)
        uv = self.cam.project(X)
        x0, y0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 3, 0, [self.W, self.H])
        x1, y1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 4, 0, [self.W, self.H])
        yy, xx = np.mgrid[y0:y1, x0:x1]
        return (yy.astype(np.int64) * self.W + xx).ravel()

    @staticmethod
    def _distractor_light(
        P: np.ndarray, L: np.ndarray, distractors: Sequence[Distractor]
    ) -> np.ndarray:
        """(M,) float32: 1 where the light from direction ``L`` (unit, toward the light) reaches
        the points ``P`` (M, 3), 0 where a distractor (its bounding cylinder) is in the way.

        The shadow ray P + t L is between the object's base (z = 0) and top (z = h) for t in
        [-P_z / L_z, (h - P_z) / L_z]; it is blocked when its x-y track over that stretch
        passes within the radius of the object's axis."""
        M = P.shape[0]
        lit = np.ones(M, np.float32)
        Lz = float(L[2])
        Lxy = np.asarray(L[:2], np.float64)
        for dsc in distractors:
            c = np.asarray(dsc.centre_mm, np.float64)
            h, R = dsc.height_mm, dsc.radius_mm
            # Only points that could be in its shadow: within R of the footprint swept away
            # from the light by up to t_max (points at most 20 mm below the pad's top).
            t_max = (h + 20.0) / Lz
            lo = c - R + np.minimum(0.0, -t_max * Lxy)
            hi = c + R + np.maximum(0.0, -t_max * Lxy)
            with np.errstate(invalid="ignore"):
                inx = (P[:, 0] >= lo[0]) & (P[:, 0] <= hi[0])
                cand = np.flatnonzero(inx & (P[:, 1] >= lo[1]) & (P[:, 1] <= hi[1]))
            if not cand.size:
                continue
            Q = P[cand].astype(np.float64)
            t0 = np.maximum(-Q[:, 2] / Lz, 0.05)  # not the point's own surface
            t1 = (h - Q[:, 2]) / Lz
            w = Q[:, :2] - c
            # Closest approach of w + t Lxy to the axis, t clamped to [t0, t1].
            lxy2 = float(Lxy @ Lxy)
            tc = -(w @ Lxy) / lxy2 if lxy2 > 1e-12 else t0
            tc = np.clip(tc, t0, np.maximum(t0, t1))
            closest = w + tc[:, None] * Lxy
            blocked = (t1 > t0) & (np.einsum("ij,ij->i", closest, closest) < R * R)
            lit[cand[blocked]] = 0.0
        return lit

    def _pad_texture(self) -> np.ndarray:
        """The pad's surface: its colour with multi-scale mottling and a few incision lines,
        linear float32 (rows along -y, columns along +x)."""
        sc = self.scene
        rng = self._rng_static
        tw = int(np.ceil(self.rig.pad.width_mm / sc.pad_texture_mm)) + 1
        th = int(np.ceil(self.rig.pad.depth_mm / sc.pad_texture_mm)) + 1
        n = np.zeros((th, tw), np.float32)
        for sigma, weight in ((1.0, 0.35), (4.0, 0.4), (16.0, 0.6)):
            layer = cv2.GaussianBlur(
                rng.standard_normal((th, tw)).astype(np.float32), (0, 0), sigma
            )
            n += weight * layer / (layer.std() + 1e-9)
        n *= sc.pad_texture_contrast / (n.std() + 1e-9)
        tex = np.empty((th, tw, 3), np.float32)
        tex[:] = _lin(sc.pad_bgr)
        tex *= (1.0 + n)[..., None]
        # Incisions to suture: darker cuts.
        cuts = np.zeros((th, tw), np.uint8)
        for _ in range(3):
            x0 = rng.uniform(0.25, 0.75) * tw
            y0 = rng.uniform(0.2, 0.8) * th
            ang = rng.uniform(-0.4, 0.4)
            half = rng.uniform(0.08, 0.15) * tw
            p0 = (int(x0 - half * np.cos(ang)), int(y0 - half * np.sin(ang)))
            p1 = (int(x0 + half * np.cos(ang)), int(y0 + half * np.sin(ang)))
            cv2.line(cuts, p0, p1, 255, max(1, int(0.6 / sc.pad_texture_mm)), cv2.LINE_AA)
        w = cv2.GaussianBlur(cuts.astype(np.float32) / 255.0, (0, 0), 1.0)[..., None]
        tex = tex * (1 - w) + w * _lin(sc.incision_bgr)
        return tex

    def _make_noise_bank(self) -> None:
        """Gaussian sensor noise, pre-drawn: a few frames larger than the image, read at a random
        offset each frame (drawing 6 M normals per 1080p frame would cost more than the render)."""
        pad = 32
        self._noise = []
        sigma = self.scene.noise_sigma
        for _ in range(3):
            n = self._rng_static.normal(0.0, sigma, (self.H + pad, self.W + pad, 3))
            n = np.rint(n).clip(-127, 127)
            self._noise.append(
                (np.clip(n, 0, None).astype(np.uint8), np.clip(-n, 0, None).astype(np.uint8))
            )
        self._noise_pad = pad

    # ---------------------------------------------------------------- per frame ------------------
    def geometry(self, pose: InstrumentPose) -> _Geometry:
        """The primitives of one instrument at ``pose``."""
        ins = self._instruments[pose.name]
        m = ins.marker
        T = np.asarray(ins.trocar_mm, np.float64)
        tip = np.asarray(pose.tip_mm, np.float64)
        v = tip - T
        L = float(np.linalg.norm(v))
        if m.tip_offset_mm + m.length_mm >= L:
            raise ValueError(
                f"{pose.name}: the tip is {L:.1f} mm from its trocar, closer than the band "
                f"({m.tip_offset_mm + m.length_mm:.1f} mm from the tip)"
            )
        d = v / L
        r = m.diameter_mm / 2
        r_band = m.band_prior_mm / 2
        s_distal = L - m.tip_offset_mm
        s_band = (s_distal - m.length_mm, s_distal)
        jaw_len = min(self.scene.jaw_length_mm, 0.8 * m.tip_offset_mm)
        s_end = L - jaw_len
        jaws: list[tuple[np.ndarray, np.ndarray, float]] = []
        if jaw_len > 0.5:
            # Jaw plane: perpendicular to the shaft, rolled by roll_rad about it.
            e1 = _unit(np.cross(d, [0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else np.cross(d, [1, 0, 0]))
            e2 = np.cross(d, e1)
            e = np.cos(pose.roll_rad) * e1 + np.sin(pose.roll_rad) * e2
            rj = min(self.scene.jaw_diameter_mm / 2, r * 0.45)
            base = T + s_end * d
            spread = jaw_len * np.tan(pose.jaw_open_rad)
            for sgn in (-1.0, 1.0):
                a = base + sgn * (r - rj) * 0.6 * e
                b = tip + sgn * (rj * 0.5 + spread) * e
                jaws.append((a, b, rj))
        return _Geometry(pose.name, T, d, L, r, r_band, s_band, s_end, tuple(jaws), tip)

    def corners(self, g: _Geometry) -> np.ndarray:
        """The band's four outline corners in raw pixels (4, 2), NaN where off the image:
        for each end circle E, the silhouette points E +/- r_band n, n = unit(d x (E - C)),
        with r_band the band's true outer radius."""
        pts: list[np.ndarray] = []
        for s, order in ((g.s_band[1], (1.0, -1.0)), (g.s_band[0], (-1.0, 1.0))):
            E = g.point(s)
            n = _unit(np.cross(g.d, E - self.C))
            pts.extend(E + sgn * g.r_band * n for sgn in order)
        uv = self.cam.project_box(np.array(pts), self.pose)
        uv[~self.cam.in_image(uv)] = np.nan
        return uv

    def _outline_polygons(
        self, P0: np.ndarray, P1: np.ndarray, radius: float, n_samples: int = 6, _depth: int = 0
    ) -> list[np.ndarray]:
        """Image polygons (K, 2) int32 that together enclose the projection of a cylinder of
        ``radius`` from P0 to P1 (box frame, mm), with a margin of ~2.5 px.

        Only points inside the camera model's valid cone are projected (beyond it a distortion
        polynomial folds back and ``project`` gives NaN). A piece with a vertex outside the cone
        is halved until each half either projects whole or lies outside the image's own cone
        (its bounding sphere, seen from the camera, starts beyond ``image_angle_rad``), which is
        then dropped: the valid cone contains the image, so nothing visible is lost."""
        s = np.linspace(0.0, 1.0, n_samples)
        axis = P0 + np.multiply.outer(s, P1 - P0)
        d = _unit(P1 - P0)
        depth = np.linalg.norm(axis - self.C, axis=1)
        rr = radius + 2.5 * depth / max(self.cam.fx, self.cam.fy)
        ends = np.zeros((n_samples, 1))
        ends[0], ends[-1] = -1.0, 1.0  # extend both ends along the axis by the margin
        # A ring of the grown radius about each axis sample: the piece's projection is (up to
        # the distortion between samples, which the margin covers) the convex hull of the rings'.
        # The silhouette lines alone would miss the end circles' bulge along the image axis,
        # up to r cos psi for a piece seen at psi from its axis: a band seen within ~35 degrees
        # of end-on lost its far rim's pixels to the shaft behind it.
        ring = _ring(float(d[0]), float(d[1]), float(d[2]))
        centres = axis + (rr[:, None] * ends) * d
        pts = centres[:, None, :] + rr[:, None, None] * ring[None, :, :]
        X = self.pose.to_camera(pts.reshape(-1, 3))
        ok = self.cam.valid(X)
        if ok.all():
            uv = self.cam.project(X)
            return [_hull(uv)]
        if self._outside_image(P0, P1, float(rr.max())):
            return []
        if _depth >= _MAX_SPLIT:  # a sliver along the cone's edge: its valid vertices
            if np.count_nonzero(ok) < 3:
                return []
            return [_hull(self.cam.project(X[ok]))]
        M = 0.5 * (P0 + P1)
        return self._outline_polygons(
            P0, M, radius, n_samples, _depth + 1
        ) + self._outline_polygons(M, P1, radius, n_samples, _depth + 1)

    def _outside_image(self, P0: np.ndarray, P1: np.ndarray, radius: float) -> bool:
        """Is the cylinder piece P0-P1 of ``radius`` (box frame, mm) surely off the image? Its
        bounding sphere (centre M, radius rho) spans the angles theta(M) +/- asin(rho / |M|)
        off the optical axis; off the image when even the smallest exceeds the image's."""
        Xc = self.pose.to_camera(0.5 * (P0 + P1))
        rho = 0.5 * float(np.linalg.norm(P1 - P0)) + radius
        dist = float(np.linalg.norm(Xc))
        if dist <= rho:
            return False  # the camera is inside the sphere
        theta = math.atan2(math.hypot(Xc[0], Xc[1]), Xc[2])
        return theta - math.asin(rho / dist) > self.cam.image_angle_rad + _CONE_MARGIN_RAD

    def _instrument_polygons(self, g: _Geometry, chunks: int = 8) -> list[tuple[np.ndarray, int]]:
        """Polygons covering one instrument: the shaft in ``chunks`` pieces (small bounding
        boxes even for a diagonal shaft), the tip (end cap and jaws) and the band. Label bits:
        shaft 1 << 2j, tip 1 << (2j + 1), band 1 << (4 + j) for the rig's instrument j."""
        j = self._slot[g.name]
        edges = np.linspace(0.0, g.s_end, chunks + 1)
        radius = max(g.r, g.r_band) + 0.1
        polys = [
            (poly, 1 << (2 * j))
            for a, b in itertools.pairwise(edges)
            for poly in self._outline_polygons(g.point(a), g.point(b), radius)
        ]
        spread = max((float(np.linalg.norm(b - g.tip)) + rj for _, b, rj in g.jaws), default=0.0)
        tip_polys = self._outline_polygons(
            g.point(g.s_end - 0.5), g.tip + 0.5 * g.d, max(g.r, spread) + 0.2, 3
        )
        polys += [(poly, 1 << (2 * j + 1)) for poly in tip_polys]
        band_polys = self._outline_polygons(
            g.point(g.s_band[0]), g.point(g.s_band[1]), g.r_band + 0.1, 3
        )
        polys += [(poly, 1 << (4 + j)) for poly in band_polys]
        return polys

    def _collect(
        self, polys: list[tuple[np.ndarray, int]]
    ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int, int]]]:
        """Flat indices (M,) int64 of the pixels inside any polygon, their label bits (M,)
        uint8 (the OR of the bits of the polygons that contain them), and the polygons' pixel
        boxes (x0, y0, x1, y1), end-exclusive, clipped to the image."""
        boxes = []
        for poly, bit in polys:
            x0, y0 = (int(v) for v in np.maximum(poly.min(axis=0) - 1, 0))
            x1 = min(int(poly[:, 0].max()) + 2, self.W)
            y1 = min(int(poly[:, 1].max()) + 2, self.H)
            if x1 <= x0 or y1 <= y0:
                continue
            tmp = self._tmp[y0:y1, x0:x1]
            tmp[:] = 0
            # One polygon per call: fillPoly's even-odd rule would cut overlaps out.
            cv2.fillPoly(tmp, [poly - np.array([x0, y0], np.int32)], bit)
            region = self._mask[y0:y1, x0:x1]
            cv2.bitwise_or(region, tmp, dst=region)
            boxes.append((x0, y0, x1, y1))
        idx, lab = [], []
        for x0, y0, x1, y1 in boxes:
            crop = self._mask[y0:y1, x0:x1]
            yy, xx = np.nonzero(crop)
            if yy.size:
                lab.append(crop[yy, xx])
                idx.append((yy + y0).astype(np.int64) * self.W + (xx + x0))
                crop[:] = 0  # later boxes that overlap this one find these pixels taken
        if not idx:
            return np.empty(0, np.int64), np.empty(0, np.uint8), boxes
        return np.concatenate(idx), np.concatenate(lab), boxes

    def render(
        self,
        poses: Sequence[InstrumentPose],
        thread: ThreadWrap | None = None,
        rng: np.random.Generator | None = None,
        blur_poses: Sequence[Sequence[InstrumentPose]] | None = None,
    ) -> tuple[np.ndarray, list[InstrumentTruth]]:
        """Render one frame with the instruments at ``poses``.

        ``blur_poses``: the instruments at several instants across the exposure (motion blur,
        averaged); the truth is that of ``poses`` (mid-exposure). Returns the BGR uint8 (H, W, 3)
        image and the truth of each instrument."""
        geos = [self.geometry(p) for p in poses]
        instants = [[self.geometry(p) for p in ps] for ps in blur_poses] if blur_poses else [geos]
        frame = self.background.copy()
        flat = frame.reshape(-1, 3)
        changed: list[tuple[np.ndarray, np.ndarray]] = []  # (flat indices, linear colours)

        # Shadows on the pad and floor (soft-edged, from the shafts only).
        shadow_idx, _, shadow_boxes = self._collect(self._shadow_polygons(geos))
        if shadow_idx.size:
            fac = self._shadow_on(shadow_idx, geos)
            self._shadow_factor[shadow_idx] = fac
            changed.append((shadow_idx, self._bg_lin[shadow_idx] * fac[:, None]))

        polys = [p for inst in instants for g in inst for p in self._instrument_polygons(g)]
        idx, labels, boxes = self._collect(polys)
        shown = dict.fromkeys(self._slot, 0.0)
        full = dict.fromkeys(self._slot, 0.0)
        band_shown: dict[str, np.ndarray] = {}
        band_full: dict[str, np.ndarray] = {}
        n_sub = len(self._rays)
        if idx.size:
            bg = self._bg_lin[idx] * self._shadow_factor[idx, None]
            vign = self._vignette[idx, None]  # the background is vignetted already
            acc = np.zeros((idx.size, 3), np.float32)
            band_shown = {name: np.zeros(idx.size, np.float32) for name in self._slot}
            band_full = {name: np.zeros(idx.size, np.float32) for name in self._slot}
            t_bg = self._bg_t[idx]
            truth_instant = (len(instants) - 1) // 2
            for k_inst, inst in enumerate(instants):
                # Adaptive supersampling: one ray per pixel, then the other three only where an
                # edge (a silhouette, a band end, the jaws) passes within about a pixel.
                first = self._trace(np.take(self._rays[0], idx, axis=0), t_bg, inst, labels, True)
                color, hit, b_hit, b_full, edge = first
                shade = np.where(hit[:, None], color * vign, bg)
                e = np.flatnonzero(edge)
                acc += n_sub * shade
                acc[e] -= (n_sub - 1) * shade[e]
                tally = {name: (n_sub * b_hit[name], n_sub * b_full[name]) for name in b_hit}
                for name, (h, f) in tally.items():
                    h[e] = b_hit[name][e]
                    f[e] = b_full[name][e]
                for V_all in self._rays[1:]:
                    color, hit, b_hit, b_full, _ = self._trace(
                        np.take(V_all, idx[e], axis=0), t_bg[e], inst, labels[e], False
                    )
                    acc[e] += np.where(hit[:, None], color * vign[e], bg[e])
                    for name, (h, f) in tally.items():
                        h[e] += b_hit[name]
                        f[e] += b_full[name]
                if k_inst == truth_instant:
                    for name, (h, f) in tally.items():
                        band_shown[name] += h
                        band_full[name] += f
            changed.append((idx, acc / (n_sub * len(instants))))
        if self._blur_r:
            self._compose_blurred(frame, changed, shadow_boxes + boxes)
        else:
            for ix, lin in changed:
                flat[ix] = self.encode(lin)
        if idx.size:
            if thread is not None:
                covered = self._draw_thread(frame, thread, geos)
                if covered.size:
                    # Thread pixels hide the band beneath them.
                    self._posmap[idx] = np.arange(idx.size, dtype=np.int32)
                    pos = self._posmap[covered]
                    pos = pos[pos >= 0]
                    self._posmap[idx] = -1
                    for name in band_shown:
                        band_shown[name][pos] = 0.0
            for name in band_shown:
                shown[name] = float(band_shown[name].sum()) / n_sub
                full[name] = float(band_full[name].sum()) / n_sub
        if shadow_idx.size:
            self._shadow_factor[shadow_idx] = 1.0

        # Sensor noise, then the truth.
        rng = rng or np.random.default_rng()
        k = int(rng.integers(len(self._noise)))
        dy, dx = (int(v) for v in rng.integers(0, self._noise_pad, 2))
        pos_n, neg_n = self._noise[k]
        cv2.add(frame, pos_n[dy : dy + self.H, dx : dx + self.W], dst=frame)
        cv2.subtract(frame, neg_n[dy : dy + self.H, dx : dx + self.W], dst=frame)

        truths = []
        for g in geos:
            corners = self.corners(g)
            truths.append(
                InstrumentTruth(
                    name=g.name,
                    tip_mm=g.tip.copy(),
                    corners_px=corners,
                    visibility=_classify(shown[g.name], full[g.name], corners),
                    shown_px=shown[g.name],
                    full_px=full[g.name],
                )
            )
        return frame, truths

    def _compose_blurred(
        self,
        frame: np.ndarray,
        changed: Sequence[tuple[np.ndarray, np.ndarray]],
        boxes: Sequence[tuple[int, int, int, int]],
    ) -> None:
        """Write the changed pixels (flat indices, linear colours) into ``frame`` through the
        optics' blur: the linear image is the background with them pasted in; each box of
        changed pixels, grown by the kernel's radius R (the blur spreads a change that far), is
        blurred from the image grown by 2 R (so every output pixel sees its whole kernel, or the
        image border as the once-blurred background did) and encoded."""
        buf = self._lin_buf
        assert buf is not None  # allocated whenever there is a blur, the only case that calls this
        for ix, lin in changed:
            buf[ix] = lin
        img = buf.reshape(self.H, self.W, 3)
        R = self._blur_r
        for x0, y0, x1, y1 in _merge_boxes(boxes, 2 * R):
            ox0, oy0 = max(x0 - R, 0), max(y0 - R, 0)
            ox1, oy1 = min(x1 + R, self.W), min(y1 + R, self.H)
            ix0, iy0 = max(x0 - 2 * R, 0), max(y0 - 2 * R, 0)
            ix1, iy1 = min(x1 + 2 * R, self.W), min(y1 + 2 * R, self.H)
            out = self._blur(np.ascontiguousarray(img[iy0:iy1, ix0:ix1]))
            frame[oy0:oy1, ox0:ox1] = self.encode(out[oy0 - iy0 : oy1 - iy0, ox0 - ix0 : ox1 - ix0])
        for ix, _ in changed:
            buf[ix] = self._bg_lin[ix]

    # ---------------------------------------------------------------- ray casting ----------------
    def _trace(
        self,
        V: np.ndarray,
        t_bg: np.ndarray,
        geos: Sequence[_Geometry],
        labels: np.ndarray,
        find_edges: bool,
    ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
        """Cast rays ``V`` (M, 3) from the camera centre against the instruments; each primitive
        is tested only on the rays whose ``labels`` bit says they fall in its outline.

        An instrument is the union of its shaft (radius r, outside the band's stretch), its band
        (radius r_band between the band's end circles s0..s1), the annular steps between them at
        s0 and s1 (when r_band > r), the end cap and the jaws; the nearest primitive hit is the
        first crossing of that solid's surface.

        Returns the shaded linear colour (M, 3) float32 and ``hit`` (M,) bool; per instrument two
        float (M,) arrays, 1 where its band is the first thing the ray meets and 1 where the ray
        meets its band at all (ignoring the other instruments and the distractors: nothing of the
        box itself is ever in front of a band); and, with ``find_edges``, ``edge`` (M,) bool: an
        edge of the image passes within about a pixel of the ray (so its pixel needs all four
        rays)."""
        sc = self.scene
        C = self.C
        M = V.shape[0]
        t_best = t_bg.copy()
        prim = np.full(M, -1, np.int16)
        s_hit = np.zeros(M, np.float32)
        edge = np.zeros(M, bool)
        px_mm = 1.0 / max(self.cam.fx, self.cam.fy)  # one pixel's angle, radians
        band_full = {g.name: np.zeros(M, np.float32) for g in geos}
        # Primitive table: (instrument index, kind, P0, d, r): a cylinder about P0 + s d, or a
        # disc at P0 facing d.
        table: list[tuple[int, int, np.ndarray, np.ndarray, float]] = []
        for j, g in enumerate(geos):
            bit = self._slot[g.name]
            cand = np.flatnonzero(labels & (1 << (2 * bit)))
            tip_cand = np.flatnonzero(labels & (1 << (2 * bit + 1)))
            band_cand = np.flatnonzero(labels & (1 << (4 + bit)))
            s0, s1 = g.s_band
            table.append((j, _SHAFT, g.T, g.d, g.r))
            t, s, dist, t_axis, sin_a = _ray_cylinder(C, V[cand], g.T, g.d, g.r, find_edges)
            on_shaft = (s >= 0.0) & (s <= g.s_end)
            ok = on_shaft & ((s < s0) | (s > s1))
            self._keep_nearest(len(table) - 1, cand, t, s, ok, t_best, prim, s_hit)
            # The band counts where it is nearer than its own shaft (which can hide a step).
            t_shaft = np.full(M, np.inf, np.float32)
            t_shaft[cand[ok]] = t[ok]
            Vb = V[band_cand]
            table.append((j, _BAND, g.T, g.d, g.r_band))
            tb, sb, dist_b, tb_axis, sin_b = _ray_cylinder(C, Vb, g.T, g.d, g.r_band, find_edges)
            ok_band = (sb >= s0) & (sb <= s1)
            self._keep_nearest(len(table) - 1, band_cand, tb, sb, ok_band, t_best, prim, s_hit)
            t_band = np.where(ok_band, tb, np.inf)
            if g.r_band > g.r:  # the steps from shaft to tape, facing away from the band
                for s_step, sgn in ((s0, -1.0), (s1, 1.0)):
                    Q = g.point(s_step)
                    table.append((j, _STEP, Q, sgn * g.d, g.r_band))
                    ts, inside = _ray_disc(C, Vb, Q, g.d, g.r_band, g.r)
                    zeros = np.zeros_like(ts)
                    self._keep_nearest(
                        len(table) - 1, band_cand, ts, zeros, inside, t_best, prim, s_hit
                    )
                    t_band = np.minimum(t_band, ts)
            on_band = t_band < t_shaft[band_cand]
            band_full[g.name][band_cand[on_band]] = 1.0
            if find_edges:
                # _ray_cylinder gives the distances whenever asked for them (find_edges).
                assert dist is not None and t_axis is not None and sin_a is not None
                assert dist_b is not None and tb_axis is not None and sin_b is not None
                # Within a pixel (in mm at the shaft) of a silhouette or of a band end.
                tol = 1.0 * px_mm * t_axis
                tol_s = tol / np.maximum(sin_a, 0.05)
                near = np.abs(dist - g.r) < tol
                near |= on_shaft & ((np.abs(s - s0) < tol_s) | (np.abs(s - s1) < tol_s))
                edge[cand[near]] = True
                tol = 1.0 * px_mm * tb_axis
                tol_s = tol / np.maximum(sin_b, 0.05)
                near = np.abs(dist_b - g.r_band) < tol
                near |= np.isfinite(tb) & ((np.abs(sb - s0) < tol_s) | (np.abs(sb - s1) < tol_s))
                edge[band_cand[near]] = True
                edge[tip_cand] = True  # the cap and jaws are small: always supersampled
            table.append((j, _CAP, g.point(g.s_end), g.d, g.r))
            t, inside = _ray_disc(C, V[tip_cand], g.point(g.s_end), g.d, g.r)
            zeros = np.zeros_like(t)
            self._keep_nearest(len(table) - 1, tip_cand, t, zeros, inside, t_best, prim, s_hit)
            for a, b, rj in g.jaws:
                ln = float(np.linalg.norm(b - a))
                dj = (b - a) / ln
                table.append((j, _JAW, a, dj, rj))
                t, s, *_ = _ray_cylinder(C, V[tip_cand], a, dj, rj, False)
                ok = (s >= 0.0) & (s <= ln)
                self._keep_nearest(len(table) - 1, tip_cand, t, s, ok, t_best, prim, s_hit)
        hit = prim >= 0
        color = np.zeros((M, 3), np.float32)
        band_hit = {g.name: np.zeros(M, np.float32) for g in geos}
        for p, (j, kind, P0, d, r) in enumerate(table):
            win = np.flatnonzero(prim == p)
            if not win.size:
                continue
            Vw = V[win]
            if kind in (_CAP, _STEP):
                n = np.broadcast_to(d.astype(np.float32), Vw.shape)
            else:
                P = C + t_best[win, None] * Vw
                n = (P - P0 - np.multiply.outer(s_hit[win], d)) / r
            tape = kind in (_BAND, _STEP)
            shin = sc.tape_shininess if tape else sc.metal_shininess
            diffuse = np.full(win.size, sc.ambient, np.float32)
            spec = np.zeros(win.size, np.float32)
            for L, light in self._lights:
                diffuse += light.diffuse * np.clip(n @ L, 0.0, None)
                h = _unit_rows(L[None, :] - Vw)
                spec += light.specular * np.clip(np.einsum("ij,ij->i", n, h), 0.0, None) ** shin
            if tape:
                col = np.multiply.outer(diffuse, self._band_lin[geos[j].name])
                col += (sc.tape_specular * spec)[:, None]
                band_hit[geos[j].name][win] = 1.0
            else:
                col = np.multiply.outer(diffuse, _lin(sc.jaw_bgr if kind == _JAW else sc.shaft_bgr))
                col += (sc.metal_specular * spec)[:, None]
            color[win] = col
        return color, hit, band_hit, band_full, edge

    @staticmethod
    def _keep_nearest(
        p: int,
        cand: np.ndarray,
        t: np.ndarray,
        s: np.ndarray,
        ok: np.ndarray,
        t_best: np.ndarray,
        prim: np.ndarray,
        s_hit: np.ndarray,
    ) -> None:
        """Z-buffer step: where primitive ``p`` is hit (``ok``) nearer than ``t_best``, keep it."""
        closer = ok & (t < t_best[cand])
        sel = cand[closer]
        t_best[sel] = t[closer]
        prim[sel] = p
        s_hit[sel] = s[closer]

    def _shadow_polygons(self, geos: Sequence[_Geometry]) -> list[tuple[np.ndarray, int]]:
        """Polygons where a shaft's shadow from any light may fall: on the pad's top (z = 0)
        and on the floor beside it (z = -pad_thickness_mm)."""
        polys = []
        for L32, light in self._lights:
            L = L32.astype(np.float64)
            for z0 in (0.0, -self.scene.pad_thickness_mm):
                for g in geos:
                    edges = np.linspace(0.0, g.L, 7)
                    for a, b in itertools.pairwise(edges):
                        Pa, Pb = g.point(a), g.point(b)
                        sa = Pa - ((Pa[2] - z0) / L[2]) * L
                        sb = Pb - ((Pb[2] - z0) / L[2]) * L
                        radius = g.r + light.penumbra_mm + 1
                        polys += [(poly, 1) for poly in self._outline_polygons(sa, sb, radius)]
        return polys

    def _shadow_on(self, idx: np.ndarray, geos: Sequence[_Geometry]) -> np.ndarray:
        """Light reaching the background points at ``idx``: 1 lit; each light whose way a shaft
        blocks removes its ``shadow_strength``, with a smooth penumbra (by the light ray's
        distance from each shaft axis); the shafts' shadows from one light do not add up."""
        P = self._bg_xyz[idx].astype(np.float64)
        lit = np.ones(idx.size, np.float64)
        for L32, light in self._lights:
            L = L32.astype(np.float64)
            occl_max = np.zeros(idx.size, np.float64)
            for g in geos:
                w = P - g.T
                cr = np.cross(L, g.d)
                crn = np.linalg.norm(cr)
                dist = np.abs(w @ cr) / crn
                # Closest points of the axis T + s d and the light ray P + t L: where along the
                # shaft the ray passes (s) and whether the shaft is toward the light (t > 0).
                ld = L @ g.d
                wl, wd = w @ L, w @ g.d
                den = 1.0 - ld * ld
                s = (wd - ld * wl) / den
                t = (ld * wd - wl) / den
                along = (s >= 0) & (s <= g.L) & (t > 0)
                x = np.clip((dist - g.r) / light.penumbra_mm + 0.5, 0.0, 1.0)
                occl = np.where(along, 1.0 - x * x * (3 - 2 * x), 0.0)
                occl_max = np.maximum(occl_max, occl)
            lit -= light.shadow_strength * occl_max
        return np.clip(lit, 0.0, 1.0).astype(np.float32)

    def _draw_thread(
        self, frame: np.ndarray, thread: ThreadWrap, geos: Sequence[_Geometry]
    ) -> np.ndarray:
        """Draw a suture thread wound over a band (the half of each turn that faces the camera)
        and running to its anchor on the pad. Returns the flat indices of the pixels it covers.

        The thread is drawn as anti-aliased image lines rather than ray-cast (and after the
        optics' blur): it is thinner than two pixels, and only the band pixels it hides matter to
        the truth."""
        g = next((g for g in geos if g.name == thread.instrument), None)
        if g is None:
            return np.empty(0, np.int64)
        sc = self.scene
        s_c = g.s_band[1] - thread.centre_frac * (g.s_band[1] - g.s_band[0])
        e1 = _unit(np.cross(g.d, [0.0, 0.0, 1.0]))
        e2 = np.cross(g.d, e1)
        ang = np.linspace(0.0, 2 * np.pi * thread.turns, int(60 * thread.turns) + 2)
        s = s_c + (ang / ang[-1] - 0.5) * thread.span_mm
        rad = g.r_band + sc.thread_diameter_mm / 2
        radial = np.outer(np.cos(ang), e1) + np.outer(np.sin(ang), e2)
        pts = g.point(s) + rad * radial
        facing = np.einsum("ij,ij->i", radial, self.C - pts) > 0
        runs: list[np.ndarray] = []
        cur: list[np.ndarray] = []
        for p, f in zip(pts, facing, strict=True):
            if f:
                cur.append(p)
            elif cur:
                runs.append(np.array(cur))
                cur = []
        if cur:
            runs.append(np.array(cur))
        if thread.anchor_mm is not None:
            # Leave the band from its last point and sag down to the anchor.
            start = pts[-1]
            end = np.asarray(thread.anchor_mm, np.float64)
            u = np.linspace(0, 1, 40)[:, None]
            sag = np.array([0.0, 0.0, -1.0]) * (np.sin(np.pi * u) * 4.0)
            runs.append(start + u * (end - start) + sag)
        scale = 16.0  # cv2 shift: 4 fractional bits for sub-pixel lines
        mask = self._mask
        f = max(self.cam.fx, self.cam.fy)
        touched = []
        for run in runs:
            if len(run) < 2:
                continue
            uv = self.cam.project_box(run, self.pose)
            uv = uv[np.isfinite(uv).all(axis=1)]  # beyond the camera model's valid cone
            if len(uv) < 2:
                continue
            depth = float(np.linalg.norm(run.mean(axis=0) - self.C))
            width = max(1, round(sc.thread_diameter_mm * f / depth))
            pl = np.round(uv * scale).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(frame, [pl], False, sc.thread_bgr, width, cv2.LINE_AA, shift=4)
            cv2.polylines(mask, [pl], False, 1, width, cv2.LINE_8, shift=4)
            touched.append(uv)
        if not touched:
            return np.empty(0, np.int64)
        uv = np.vstack(touched)
        x0, y0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 4, 0, [self.W, self.H])
        x1, y1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 5, 0, [self.W, self.H])
        crop = mask[y0:y1, x0:x1]
        yy, xx = np.nonzero(crop)
        crop[:] = 0
        return (yy + y0).astype(np.int64) * self.W + (xx + x0)


def _ring(dx: float, dy: float, dz: float) -> np.ndarray:
    """``_RING``'s unit points (16, 3) about the unit axis (dx, dy, dz): e1 = d x z (or d x x
    for an axis near z), e2 = d x e1; plain floats (np.cross costs tens of microseconds a call,
    and a frame draws some 40 outlines)."""
    if abs(dz) < 0.9:
        ax, ay, az = dy, -dx, 0.0
    else:
        ax, ay, az = 0.0, dz, -dy
    k = 1.0 / math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax * k, ay * k, az * k
    e1 = np.array([ax, ay, az])
    e2 = np.array([dy * az - dz * ay, dz * ax - dx * az, dx * ay - dy * ax])
    return _RING_COS * e1 + _RING_SIN * e2


def _hull(uv: np.ndarray) -> np.ndarray:
    """The convex hull (K, 2) int32 of projected outline points ``uv`` (N, 2), rounded."""
    pts = np.round(np.clip(uv, -1e5, 1e5)).astype(np.int32)
    return cv2.convexHull(pts).reshape(-1, 2)


def _merge_boxes(
    boxes: Sequence[tuple[int, int, int, int]], grow: int
) -> list[tuple[int, int, int, int]]:
    """Fewer, larger pixel boxes (x0, y0, x1, y1) covering ``boxes``: two that overlap once
    grown by ``grow`` are replaced by the box around both when that costs at most a third more
    area than the two (grown) apart (each box then costs one blur, not one per overlap)."""

    def area(b: tuple[int, int, int, int]) -> int:
        return (b[2] - b[0] + 2 * grow) * (b[3] - b[1] + 2 * grow)

    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] - grow > b[2] + grow or b[0] - grow > a[2] + grow:
                    continue
                if a[1] - grow > b[3] + grow or b[1] - grow > a[3] + grow:
                    continue
                u = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                if area(u) <= 1.34 * (area(a) + area(b)):
                    out[i] = u
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def _classify(shown: float, full: float, corners: np.ndarray) -> str:
    if full <= 0.0:
        return "out_of_view"
    share = shown / full
    if share < _OCCLUDED_SHARE:
        return "occluded"
    if share >= _VISIBLE_SHARE and np.isfinite(corners).all():
        return "visible"
    return "partial"


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear texture look-up at texel coordinates (N,) -> (N, channels)."""
    n = u.size
    cols = 1024  # cv2.remap wants maps shorter than 32767 rows
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n], mv[:n] = u, v
    out = cv2.remap(
        tex,
        mu.reshape(rows, cols),
        mv.reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(rows * cols, -1)[:n]


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _ray_cylinder(
    C: np.ndarray, V: np.ndarray, P0: np.ndarray, d: np.ndarray, r: float, distances: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """Nearest intersection of rays C + t V (V unit, (M, 3)) with the infinite cylinder of radius r
    about the line P0 + s d. Returns t (M,) (inf where missed) and s (M,) at the hit; with
    ``distances`` also each ray's closest distance to the axis (mm), the ray parameter there, and
    the sine of the angle between ray and axis."""
    w = (C - P0).astype(np.float32)
    d32 = d.astype(np.float32)
    vd = V @ d32
    wd = float(w @ d32)
    a = 1.0 - vd * vd  # sin^2 of the angle between ray and axis
    half_b = V @ w - wd * vd
    c = float(w @ w) - wd * wd - r * r
    disc = half_b * half_b - a * c
    ok = (disc >= 0.0) & (half_b < 0.0)
    root = np.sqrt(np.where(ok, disc, 0.0))
    # Stable form of the near root: t = c / (-b/2 + sqrt(disc)), no cancellation when -b > 0.
    with np.errstate(divide="ignore"):
        t = np.where(ok, c / (-half_b + root), np.inf).astype(np.float32)
    with np.errstate(invalid="ignore"):  # a missed ray square to the axis: inf * 0, unused
        s = wd + t * vd
    if not distances:
        return t, s, None, None, None
    # |w + tV - s d|^2 is minimal at t* = -b/2a, where it equals r^2 - disc / a.
    a_safe = np.maximum(a, 1e-9)
    dist = np.sqrt(np.maximum(r * r - disc / a_safe, 0.0))
    return t, s, dist, np.abs(half_b) / a_safe, np.sqrt(a_safe)


def _ray_disc(
    C: np.ndarray, V: np.ndarray, Q: np.ndarray, n: np.ndarray, r: float, r_inner: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Intersection of rays C + t V with the disc of radius r at Q, normal n (an annulus when
    ``r_inner`` > 0: r_inner <= |P - Q| <= r). Returns t (inf where missed) and the hit mask."""
    n32 = n.astype(np.float32)
    q = (Q - C).astype(np.float32)
    vn = V @ n32
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float(q @ n32) / vn
    P = t[:, None] * V - q
    rho2 = np.einsum("ij,ij->i", P, P)
    inside = np.isfinite(t) & (t > 0) & (rho2 <= r * r)
    if r_inner > 0:
        inside &= rho2 >= r_inner * r_inner
    return np.where(inside, t, np.inf).astype(np.float32), inside


def _ray_distractor(C: np.ndarray, V: np.ndarray, dsc: Distractor) -> tuple[np.ndarray, np.ndarray]:
    """Rays C + t V (V (M, 3) unit) against a distractor on the pad: t (M,) float32 (inf where
    missed) and the unit normal (M, 3) float32 at the hit.

    A peg is a vertical cylinder of radius R from z = 0 to h with a flat top. A ring is the
    solid between the vertical cylinders of radius R (seen from outside: the near root) and
    r_i (seen from the hole: the far root) from z = 0 to h, with a flat top whose normal is
    bent like a torus' seen from above: with u = (rho - R_c) / a in -1..1 (R_c the tube's
    centre radius, a its half-width), n = u e_rho + sqrt(1 - u^2) e_z."""
    C = np.asarray(C, np.float64)
    V = np.asarray(V, np.float64)
    c = np.asarray(dsc.centre_mm, np.float64)
    h, R = dsc.height_mm, dsc.radius_mm
    ox, oy = C[0] - c[0], C[1] - c[1]
    vx, vy, vz = V[:, 0], V[:, 1], V[:, 2]
    a = vx * vx + vy * vy
    hb = ox * vx + oy * vy

    def wall(radius: float, far: bool) -> np.ndarray:
        disc = hb * hb - a * (ox * ox + oy * oy - radius * radius)
        ok = (disc >= 0) & (a > 1e-12)
        root = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((-hb + root) if far else (-hb - root)) / a
        z = C[2] + t * vz
        return np.where(ok & (t > 0) & (z >= 0.0) & (z <= h), t, np.inf)

    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = (h - C[2]) / vz
    x_top, y_top = ox + t_top * vx, oy + t_top * vy
    rho_top = np.hypot(x_top, y_top)
    inner = dsc.inner_radius_mm if dsc.kind == "ring" else 0.0
    top_ok = np.isfinite(t_top) & (t_top > 0) & (rho_top <= R) & (rho_top >= inner)
    candidates = [wall(R, far=False), np.where(top_ok, t_top, np.inf)]
    if dsc.kind == "ring":
        candidates.append(wall(inner, far=True))
    T = np.stack(candidates)
    which = np.argmin(T, axis=0)
    t = T[which, np.arange(T.shape[1])]
    P = C + np.where(np.isfinite(t), t, 0.0)[:, None] * V
    radial = np.stack([P[:, 0] - c[0], P[:, 1] - c[1], np.zeros(len(t))], axis=1)
    rho = np.maximum(np.hypot(radial[:, 0], radial[:, 1]), 1e-9)
    radial /= rho[:, None]
    normal = radial.copy()  # the outer wall
    normal[which == 2] *= -1.0  # the hole's wall faces its axis
    top = which == 1
    if dsc.kind == "ring":
        Rc, half = 0.5 * (R + inner), 0.5 * (R - inner)
        u = np.clip((rho[top] - Rc) / half, -0.95, 0.95)
        normal[top] = u[:, None] * radial[top]
        normal[top, 2] = np.sqrt(1.0 - u * u)
    else:
        normal[top] = (0.0, 0.0, 1.0)
    return t.astype(np.float32), normal.astype(np.float32)
