"""A ray-casting renderer of the box trainer that is exact by construction.

Every pixel is un-projected through the rig's own camera model (fisheye or pinhole, with cv2's
conventions) to a ray from the camera centre, and the ray is intersected analytically with the
scene: the box floor and walls, the pink pad (a textured slab), and per instrument a shaft
cylinder whose tape band is the stretch of that cylinder between the band's two end circles, an
end cap, and two jaws. Four rays per pixel (a rotated-grid pattern) anti-alias every edge, so the
band's outline in the image is where the camera model puts it, to a small fraction of a pixel.

The static background is rendered once. Per frame only the pixels inside each instrument's
projected outline (plus a margin) are ray-cast, and only the shadow's outline on the pad is
re-shaded, so a 1920x1080 frame costs a few tens of milliseconds on one core.

This is a purpose-built renderer (no library ray-casts cv2's fisheye model, and a generic one would
not give the per-pixel band coverage the truth file needs); the camera model it un-projects with
is tested against cv2.fisheye.projectPoints / cv2.projectPoints.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import camera_from_config, pose_from_config
from lapsight.colors import hsv_range_center, hsv_to_bgr
from lapsight.errors import RigError
from lapsight.rig import Rig
from lapsight.sources.synthetic.scene import SceneConfig

#: Rotated-grid supersampling offsets in pixels (4 rays per pixel).
SUBSAMPLES = ((-0.125, -0.375), (0.375, -0.125), (0.125, 0.375), (-0.375, 0.125))
_GAMMA = 2.2
_VISIBLE_SHARE = 0.995
_OCCLUDED_SHARE = 0.05


def _lin(bgr: Sequence[float]) -> np.ndarray:
    """sRGB 0..255 (approximated as gamma 2.2) -> linear 0..1, float32 (3,)."""
    return (np.asarray(bgr, np.float32) / 255.0) ** _GAMMA


_LUT_SIZE = 4096
_SRGB_LUT = (np.linspace(0.0, 1.0, _LUT_SIZE) ** (1.0 / _GAMMA) * 255.0 + 0.5).astype(np.uint8)


def _to_srgb(lin: np.ndarray) -> np.ndarray:
    """Linear (..., 3) -> uint8 sRGB, clipped (a 4096-entry table: finer than 8-bit output in
    every range but the darkest few levels)."""
    i = np.clip(lin * (_LUT_SIZE - 1) + 0.5, 0, _LUT_SIZE - 1).astype(np.int32)
    return _SRGB_LUT[i]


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
    s_band: tuple[float, float]  # band's proximal and distal s (distance from T along d)
    s_end: float  # where the shaft ends and the jaws begin
    jaws: tuple[tuple[np.ndarray, np.ndarray, float], ...]  # (start, end, radius)
    tip: np.ndarray

    def point(self, s: float | np.ndarray) -> np.ndarray:
        return self.T + np.multiply.outer(s, self.d)


class Renderer:
    """Renders frames of one rig's box trainer. The rig must have a camera pose."""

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
        self._band_lin = {
            ins.name: _lin(hsv_to_bgr(hsv_range_center(ins.marker.hsv_low, ins.marker.hsv_high)))
            for ins in rig.instruments
        }
        self._light = _unit(np.asarray(self.scene.light_dir, np.float64)).astype(np.float32)
        # Box-frame unit rays, one (H*W, 3) float32 field per subsample.
        self._rays = [
            self.cam.ray_field(o).reshape(-1, 3) @ pose.R.astype(np.float32) for o in SUBSAMPLES
        ]
        centre_ray = self.cam.ray_field().reshape(-1, 3)
        sin2 = 1.0 - np.clip(centre_ray[:, 2], -1, 1) ** 2
        self._vignette = (1.0 - self.scene.vignetting * sin2).astype(np.float32)
        self._render_background()
        self._make_noise_bank()
        self._mask = np.zeros((self.H, self.W), np.uint8)
        self._tmp = np.zeros((self.H, self.W), np.uint8)
        self._posmap = np.full(self.H * self.W, -1, np.int32)
        self._slot = {ins.name: j for j, ins in enumerate(rig.instruments)}
        self._shadow_factor = np.ones(self.H * self.W, np.float32)

    # ---------------------------------------------------------------- background (once) ----------
    def _render_background(self) -> None:
        sc = self.scene
        hx, hy = self.rig.pad.width_mm / 2, self.rig.pad.depth_mm / 2
        floor_z = -sc.pad_thickness_mm
        tex = self._pad_texture()
        acc = np.zeros((self.H * self.W, 3), np.float32)
        t_centre = None
        C = self.C.astype(np.float32)
        for k, V in enumerate(self._rays):
            t = np.full(V.shape[0], np.inf, np.float32)
            mat = np.zeros(V.shape[0], np.int8)  # 0 wall, 1 floor, 2 pad top, 3 pad side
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

            P = C + t[:, None] * V
            albedo = np.empty_like(V)
            albedo[:] = _lin(sc.wall_bgr)
            albedo[mat == 1] = _lin(sc.floor_bgr)
            on_pad = mat >= 2
            u = ((P[on_pad, 0] + hx) / sc.pad_texture_mm - 0.5).astype(np.float32)
            v = ((hy - P[on_pad, 1]) / sc.pad_texture_mm - 0.5).astype(np.float32)
            albedo[on_pad] = _sample(tex, u, v)
            albedo[mat == 3] *= 0.8
            ndotl = np.clip(normal @ self._light, 0.0, None)
            lit = albedo * (sc.ambient + sc.diffuse * ndotl)[:, None]
            # A faint sheen on the moist pad.
            h = _unit_rows(self._light[None, :] - V)
            spec = np.clip(np.einsum("ij,ij->i", normal, h), 0, None) ** 30
            lit += (0.04 * spec * on_pad)[:, None]
            acc += lit
            if k == 0:
                t_centre = t
        self._bg_lin = (acc / len(self._rays)) * self._vignette[:, None]
        self._bg_t = t_centre
        V0 = self._rays[0]
        self._bg_xyz = C + self._bg_t[:, None] * V0
        self.background = _to_srgb(self._bg_lin).reshape(self.H, self.W, 3)

    def _pad_texture(self) -> np.ndarray:
        """The pad's surface: pink with multi-scale mottling and a few incision lines, linear
        float32 (rows along -y, columns along +x)."""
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
        # Incisions to suture: darker red cuts.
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
        tex = tex * (1 - w) + w * _lin((70, 40, 150))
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
        return _Geometry(pose.name, T, d, L, r, s_band, s_end, tuple(jaws), tip)

    def corners(self, g: _Geometry) -> np.ndarray:
        """The band's four outline corners in raw pixels (4, 2), NaN where off the image:
        for each end circle E, the silhouette points E +/- r n, n = unit(d x (E - C))."""
        pts = []
        for s, order in ((g.s_band[1], (1.0, -1.0)), (g.s_band[0], (-1.0, 1.0))):
            E = g.point(s)
            n = _unit(np.cross(g.d, E - self.C))
            pts.extend(E + sgn * g.r * n for sgn in order)
        uv = self.cam.project_box(np.array(pts), self.pose)
        uv[~self.cam.in_image(uv)] = np.nan
        return uv

    def _outline_polygon(
        self, P0: np.ndarray, P1: np.ndarray, radius: float, n_samples: int = 6
    ) -> np.ndarray:
        """Image polygon (K, 2) int32 that encloses the projection of a cylinder of ``radius``
        from P0 to P1 (box frame, mm), with a margin of ~2.5 px."""
        s = np.linspace(0.0, 1.0, n_samples)
        axis = P0 + np.multiply.outer(s, P1 - P0)
        d = _unit(P1 - P0)
        depth = np.linalg.norm(axis - self.C, axis=1)
        rr = radius + 2.5 * depth / max(self.cam.fx, self.cam.fy)
        n = np.cross(d, axis - self.C)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        ends = np.zeros((n_samples, 1))
        ends[0], ends[-1] = -1.0, 1.0  # extend both ends along the axis by the margin
        along = (rr[:, None] * ends) * d
        side_a = axis + rr[:, None] * n + along
        side_b = axis - rr[:, None] * n + along
        uv = self.cam.project_box(np.vstack([side_a, side_b[::-1]]), self.pose)
        return np.round(np.clip(uv, -1e5, 1e5)).astype(np.int32)

    def _instrument_polygons(self, g: _Geometry, chunks: int = 8) -> list[tuple[np.ndarray, int]]:
        """Polygons covering one instrument: the shaft in ``chunks`` pieces (small bounding
        boxes even for a diagonal shaft) and the tip (end cap and jaws)."""
        j = self._slot[g.name]
        edges = np.linspace(0.0, g.s_end, chunks + 1)
        polys = [
            (self._outline_polygon(g.point(a), g.point(b), g.r + 0.1), 1 << (2 * j))
            for a, b in itertools.pairwise(edges)
        ]
        spread = max((float(np.linalg.norm(b - g.tip)) + rj for _, b, rj in g.jaws), default=0.0)
        polys.append(
            (
                self._outline_polygon(
                    g.point(g.s_end - 0.5), g.tip + 0.5 * g.d, max(g.r, spread) + 0.2, 3
                ),
                1 << (2 * j + 1),
            )
        )
        return polys

    def _collect(self, polys: list[tuple[np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices (M,) int64 of the pixels inside any polygon, and their label bits (M,)
        uint8 (the OR of the bits of the polygons that contain them)."""
        boxes = []
        for poly, bit in polys:
            x0, y0 = np.maximum(poly.min(axis=0) - 1, 0)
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
            return np.empty(0, np.int64), np.empty(0, np.uint8)
        return np.concatenate(idx), np.concatenate(lab)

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

        # Shadows on the pad and floor (soft-edged, from the shafts only).
        shadow_idx, _ = self._collect(self._shadow_polygons(geos))
        if shadow_idx.size:
            fac = self._shadow_on(shadow_idx, geos)
            self._shadow_factor[shadow_idx] = fac
            flat[shadow_idx] = _to_srgb(self._bg_lin[shadow_idx] * fac[:, None])

        polys = [p for inst in instants for g in inst for p in self._instrument_polygons(g)]
        idx, labels = self._collect(polys)
        shown = dict.fromkeys(self._slot, 0.0)
        full = dict.fromkeys(self._slot, 0.0)
        if idx.size:
            bg = self._bg_lin[idx] * self._shadow_factor[idx, None]
            vign = self._vignette[idx, None]  # the background is vignetted already
            acc = np.zeros((idx.size, 3), np.float32)
            band_shown = {name: np.zeros(idx.size, np.float32) for name in self._slot}
            band_full = {name: np.zeros(idx.size, np.float32) for name in self._slot}
            t_bg = self._bg_t[idx]
            truth_instant = (len(instants) - 1) // 2
            n_sub = len(self._rays)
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
            flat[idx] = _to_srgb(acc / (len(self._rays) * len(instants)))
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

        Returns the shaded linear colour (M, 3) float32 and ``hit`` (M,) bool; per instrument two
        float (M,) arrays, 1 where its band is the first thing the ray meets and 1 where the ray
        meets its band before the background (ignoring the other instruments); and, with
        ``find_edges``, ``edge`` (M,) bool: an edge of the image passes within about a pixel of
        the ray (so its pixel needs all four rays)."""
        sc = self.scene
        C = self.C
        M = V.shape[0]
        t_best = t_bg.copy()
        prim = np.full(M, -1, np.int16)
        s_hit = np.zeros(M, np.float32)
        edge = np.zeros(M, bool)
        px_mm = 1.0 / max(self.cam.fx, self.cam.fy)  # one pixel's angle, radians
        band_full = {g.name: np.zeros(M, np.float32) for g in geos}
        # Primitive table: (instrument index, part, P0, d, r); part 0 shaft, 1 cap, 2 jaw.
        table: list[tuple[int, int, np.ndarray, np.ndarray, float]] = []
        for j, g in enumerate(geos):
            bit = self._slot[g.name]
            cand = np.flatnonzero(labels & (1 << (2 * bit)))
            tip_cand = np.flatnonzero(labels & (1 << (2 * bit + 1)))
            table.append((j, 0, g.T, g.d, g.r))
            t, s, dist, t_axis, sin_a = _ray_cylinder(C, V[cand], g.T, g.d, g.r, find_edges)
            ok = (s >= 0.0) & (s <= g.s_end) & (t < t_bg[cand])
            on_band = ok & (s >= g.s_band[0]) & (s <= g.s_band[1])
            band_full[g.name][cand[on_band]] = 1.0
            if find_edges:
                tol = 1.0 * px_mm * t_axis  # a pixel, in mm at the shaft
                near = np.abs(dist - g.r) < tol
                tol_s = tol / np.maximum(sin_a, 0.05)
                near |= ok & ((np.abs(s - g.s_band[0]) < tol_s) | (np.abs(s - g.s_band[1]) < tol_s))
                edge[cand[near]] = True
                edge[tip_cand] = True  # the cap and jaws are small: always supersampled
            self._keep_nearest(len(table) - 1, cand, t, s, ok, t_best, prim, s_hit)
            table.append((j, 1, g.point(g.s_end), g.d, g.r))
            t, inside = _ray_disc(C, V[tip_cand], g.point(g.s_end), g.d, g.r)
            zeros = np.zeros_like(t)
            self._keep_nearest(len(table) - 1, tip_cand, t, zeros, inside, t_best, prim, s_hit)
            for a, b, rj in g.jaws:
                ln = float(np.linalg.norm(b - a))
                dj = (b - a) / ln
                table.append((j, 2, a, dj, rj))
                t, s, *_ = _ray_cylinder(C, V[tip_cand], a, dj, rj, False)
                ok = (s >= 0.0) & (s <= ln)
                self._keep_nearest(len(table) - 1, tip_cand, t, s, ok, t_best, prim, s_hit)
        hit = prim >= 0
        color = np.zeros((M, 3), np.float32)
        band_hit = {g.name: np.zeros(M, np.float32) for g in geos}
        L = self._light
        for p, (j, part, P0, d, r) in enumerate(table):
            win = np.flatnonzero(prim == p)
            if not win.size:
                continue
            Vw = V[win]
            if part == 1:
                n = np.broadcast_to(d.astype(np.float32), Vw.shape)
            else:
                P = C + t_best[win, None] * Vw
                n = (P - P0 - np.multiply.outer(s_hit[win], d)) / r
            ndotl = np.clip(n @ L, 0.0, None)
            h = _unit_rows(L[None, :] - Vw)
            ndoth = np.clip(np.einsum("ij,ij->i", n, h), 0.0, None)
            diffuse = sc.ambient + sc.diffuse * ndotl
            metal = _lin(sc.jaw_bgr if part == 2 else sc.shaft_bgr)
            col = np.multiply.outer(diffuse, metal)
            col += (sc.metal_specular * ndoth**sc.metal_shininess)[:, None]
            if part == 0:
                g = geos[j]
                sw = s_hit[win]
                on_band = np.flatnonzero((sw >= g.s_band[0]) & (sw <= g.s_band[1]))
                if on_band.size:
                    tape = np.multiply.outer(diffuse[on_band], self._band_lin[g.name])
                    tape += (sc.tape_specular * ndoth[on_band] ** sc.tape_shininess)[:, None]
                    col[on_band] = tape
                    band_hit[g.name][win[on_band]] = 1.0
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
        """Polygons where a shaft's shadow may fall on the pad plane (z = 0)."""
        L = self._light.astype(np.float64)
        polys = []
        for g in geos:
            edges = np.linspace(0.0, g.L, 7)
            for a, b in itertools.pairwise(edges):
                Pa, Pb = g.point(a), g.point(b)
                sa = Pa - (Pa[2] / L[2]) * L
                sb = Pb - (Pb[2] / L[2]) * L
                polys.append(
                    (self._outline_polygon(sa, sb, g.r + self.scene.shadow_penumbra_mm + 1), 1)
                )
        return polys

    def _shadow_on(self, idx: np.ndarray, geos: Sequence[_Geometry]) -> np.ndarray:
        """Light reaching the background points at ``idx``: 1 lit, 1 - shadow_strength in full
        shadow, a smooth penumbra in between (by the light ray's distance from each shaft axis)."""
        sc = self.scene
        P = self._bg_xyz[idx].astype(np.float64)
        L = self._light.astype(np.float64)
        lit = np.ones(idx.size, np.float64)
        for g in geos:
            w = P - g.T
            cr = np.cross(L, g.d)
            crn = np.linalg.norm(cr)
            dist = np.abs(w @ cr) / crn
            # Closest points of the axis T + s d and the light ray P + t L: where along the shaft
            # the ray passes (s) and whether the shaft is toward the light (t > 0).
            ld = L @ g.d
            wl, wd = w @ L, w @ g.d
            den = 1.0 - ld * ld
            s = (wd - ld * wl) / den
            t = (ld * wd - wl) / den
            along = (s >= 0) & (s <= g.L) & (t > 0)
            x = np.clip((dist - g.r) / sc.shadow_penumbra_mm + 0.5, 0.0, 1.0)
            occl = np.where(along, 1.0 - x * x * (3 - 2 * x), 0.0)
            lit = np.minimum(lit, 1.0 - sc.shadow_strength * occl)
        return lit.astype(np.float32)

    def _draw_thread(
        self, frame: np.ndarray, thread: ThreadWrap, geos: Sequence[_Geometry]
    ) -> np.ndarray:
        """Draw a suture thread wound over a band (the half of each turn that faces the camera)
        and running to its anchor on the pad. Returns the flat indices of the pixels it covers.

        The thread is drawn as anti-aliased image lines rather than ray-cast: it is thinner than
        two pixels, and only the band pixels it hides matter to the truth."""
        g = next((g for g in geos if g.name == thread.instrument), None)
        if g is None:
            return np.empty(0, np.int64)
        sc = self.scene
        s_c = g.s_band[1] - thread.centre_frac * (g.s_band[1] - g.s_band[0])
        e1 = _unit(np.cross(g.d, [0.0, 0.0, 1.0]))
        e2 = np.cross(g.d, e1)
        ang = np.linspace(0.0, 2 * np.pi * thread.turns, int(60 * thread.turns) + 2)
        s = s_c + (ang / ang[-1] - 0.5) * thread.span_mm
        rad = g.r + sc.thread_diameter_mm / 2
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
    s = wd + t * vd
    if not distances:
        return t, s, None, None, None
    # |w + tV - s d|^2 is minimal at t* = -b/2a, where it equals r^2 - disc / a.
    a_safe = np.maximum(a, 1e-9)
    dist = np.sqrt(np.maximum(r * r - disc / a_safe, 0.0))
    return t, s, dist, np.abs(half_b) / a_safe, np.sqrt(a_safe)


def _ray_disc(
    C: np.ndarray, V: np.ndarray, Q: np.ndarray, n: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray]:
    """Intersection of rays C + t V with the disc of radius r at Q, normal n."""
    n32 = n.astype(np.float32)
    q = (Q - C).astype(np.float32)
    vn = V @ n32
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float(q @ n32) / vn
    P = t[:, None] * V - q
    inside = np.isfinite(t) & (t > 0) & (np.einsum("ij,ij->i", P, P) <= r * r)
    return np.where(inside, t, np.inf).astype(np.float32), inside
