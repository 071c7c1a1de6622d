"""The band's four corners in one window: regrouping, sub-pixel edges, corner selection.

Following the paper's detection steps 3-8 (HSV in the ROI, regrouping of the band's separated
parts by a convex hull, line detection, flattening of only the few candidate points, corners from
the trapezoid geometry), with the line detection done as sub-pixel edge fits; the paper's Canny +
Hough version is kept as :func:`measure_band_hough`, and ``lapsight bench track`` measures both
on the same frames:

1. HSV mask of the window; its parts (split by a thread or another shaft) are regrouped by the
   convex hull of all of them; the hull's minimum-area rectangle gives the band's axis.
2. Side edges: scan lines across the band; on each, the sub-pixel crossing of the chroma score
   (:mod:`lapsight.detection.colour`) halfway between inside and outside. The points are flattened
   with the camera model and a straight line is fitted to each side: a cylinder's silhouette is a
   straight line in the flattened image.
3. End edges: scan lines along the band at several lateral positions; their crossings trace each
   end circle's image, half an ellipse tangent to both side lines at the corners. Fitting
   y = y0 + b sqrt(1 - x^2) (x the lateral position between the side lines, -1..1) puts the
   corners at y0 on the side lines, wherever the ellipse bulges.
4. Corners c0, c1 (distal) and c2, c3 (proximal) in the order of docs/formats.md; raw pixels by
   distorting the flattened corners back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import CameraModel
from lapsight.detection import _scan
from lapsight.detection.colour import BandColour

_STEP = 0.5  # px between samples along a scan line
_SIDE_ROWS = 11
_END_COLS = 13
_MIN_CONTRAST = 12.0  # chroma-score difference between band and outside worth an edge
_MIN_POINTS = 3
_SIDE_T = np.linspace(-0.32, 0.32, _SIDE_ROWS)  # side rows, as shares of the band's length
_END_X = np.linspace(-0.8, 0.8, _END_COLS)  # end columns, as shares of its half-width
_LUMA_CLEAR = 30.0  # luma step (8-bit levels) that makes a side edge clear in luma alone


@dataclass(frozen=True, slots=True)
class BandMeasurement:
    """What one window shows of a band.

    ``corners_px`` (4, 2) float64 raw pixels and ``corners_flat`` (4, 2) flattened pixels, NaN
    rows for an end that was not seen (c0, c1 distal; c2, c3 proximal); ``ends_found`` (2,) bool
    (distal, proximal); ``area_px`` the regrouped (convex hull) area in px^2; ``centroid_px`` (2,)
    the hull's centroid; ``axis`` (2,) unit vector toward the distal end in the raw image;
    ``length_px``, ``width_px`` the hull's minimum-area rectangle; ``parts`` how many separate
    pieces were regrouped."""

    corners_px: np.ndarray
    corners_flat: np.ndarray
    ends_found: np.ndarray
    area_px: float
    centroid_px: np.ndarray
    axis: np.ndarray
    length_px: float
    width_px: float
    parts: int

    @property
    def complete(self) -> bool:
        return bool(self.ends_found.all())


@dataclass(frozen=True, slots=True)
class HullResult:
    """The regrouped band in a window: hull (K, 2) float32 in window pixels, its area (px^2),
    the number of parts, and the minimum-area rectangle (centre (2,), (w, h), angle deg)."""

    hull: np.ndarray
    area: float
    parts: int
    rect: tuple

    def shifted(self, dx: float, dy: float) -> HullResult:
        """The same hull in a window whose origin is (dx, dy) px up and left of this one's."""
        if dx == 0 and dy == 0:
            return self
        (cx, cy), size, ang = self.rect
        off = np.array([dx, dy], np.float32)
        return HullResult(self.hull + off, self.area, self.parts, ((cx + dx, cy + dy), size, ang))


def regroup(mask: np.ndarray, min_part_px: float) -> HullResult | None:
    """Paper step 5: the convex hull of every band-coloured part of the window large enough to
    be tape rather than noise (so a band split by a thread or a shaft becomes one region)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    areas = np.array([cv2.contourArea(c) for c in contours])
    biggest = float(areas.max())
    if biggest < min_part_px:
        return None
    keep = [
        c for c, a in zip(contours, areas, strict=True) if a >= max(min_part_px, 0.04 * biggest)
    ]
    pts = np.vstack(keep).reshape(-1, 2).astype(np.float32)
    hull = cv2.convexHull(pts).reshape(-1, 2)
    area = float(cv2.contourArea(hull))
    return HullResult(hull=hull, area=area, parts=len(keep), rect=cv2.minAreaRect(hull))


def _sample(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W, 3) at window points ``pts`` (..., 2) -> (..., 3)."""
    shape = pts.shape[:-1]
    flat = pts.reshape(1, -1, 2).astype(np.float32)
    out = cv2.remap(
        img, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(*shape, 3)


def _crossings(
    walk: np.ndarray, lo: np.ndarray, hi: np.ndarray, length: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row of ``walk`` (R, S), profiles that start inside the band and go out, the
    sub-sample index of the band's edge: the strongest step of the profile, of either sign (a
    band is darker than the pad but brighter than the box floor).

    Two passes: the steepest slope locates the edge; then the crossing of the level halfway
    between the profile just inside and just outside it (1.5-3 px either side) gives its
    sub-pixel position. Local levels follow the band's shading, which darkens toward its
    silhouette, where a level taken at the centre would not. Per row, the step is looked for
    only between sample indices ``lo`` and ``hi`` (where the mask puts a side edge: a shadow's
    far edge just beyond can be the stronger step), and only the first ``length`` samples are
    the row's own (the rest pads). Returns (index (R,) float, valid (R,) bool, contrast (R,))."""
    n_rows = walk.shape[0]
    g = np.abs(walk[:, 2:] - walk[:, :-2])
    col = np.arange(g.shape[1])[None, :]
    g[(col < (lo - 1)[:, None]) | (col >= (hi - 1)[:, None])] = 0.0
    i0 = np.argmax(g, axis=1) + 1  # steepest slope, sample index in walk
    rows = np.arange(n_rows)
    k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
    offs = np.arange(k0, k1 + 1)
    last = (length - 1)[:, None]
    inner = np.maximum(i0[:, None] - offs[None, :], 0)
    outer = np.minimum(i0[:, None] + offs[None, :], last)
    v_in = np.add.reduce(walk[rows[:, None], inner], axis=1) / len(offs)
    v_out = np.add.reduce(walk[rows[:, None], outer], axis=1) / len(offs)
    level = 0.5 * (v_in + v_out)
    sign = np.where(v_in >= v_out, 1.0, -1.0)[:, None]  # make every edge a fall
    # The crossing nearest the steepest slope: search the window i0 - k0 .. i0 + k0.
    win = np.minimum(np.maximum(i0[:, None] + np.arange(-k0, k0 + 1)[None, :], 0), last)
    vals = sign * (walk[rows[:, None], win] - level[:, None])
    above = vals >= 0.0
    change = above[:, :-1] & ~above[:, 1:]
    j = np.argmax(change, axis=1)
    s0 = vals[rows, j]
    s1 = vals[rows, np.minimum(j + 1, vals.shape[1] - 1)]
    frac = np.minimum(np.maximum(s0 / np.where(s0 != s1, s0 - s1, 1.0), 0.0), 1.0)
    idx = win[rows, j] + frac
    contrast = np.abs(v_in - v_out)
    valid = change.any(axis=1) & (contrast > _MIN_CONTRAST) & (i0 > k0) & (i0 < length - k0)
    return idx, valid, contrast


def _fit_line(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Total-least-squares line through (N, 2) points, one outlier pass: (point, unit dir)."""
    if len(pts) < _MIN_POINTS:
        return None
    for _ in range(2):
        c = np.add.reduce(pts, axis=0) / len(pts)
        q = pts - c
        sxx, syy, sxy = q[:, 0] @ q[:, 0], q[:, 1] @ q[:, 1], q[:, 0] @ q[:, 1]
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # principal axis of the scatter
        d = np.array([np.cos(ang), np.sin(ang)])
        res = np.abs(q @ np.array([-d[1], d[0]]))
        keep = res <= max(3.0 * _median(res), 0.5)
        if keep.all() or keep.sum() < _MIN_POINTS:
            break
        pts = pts[keep]
    return c, d


def band_axis(hull: HullResult) -> tuple[float, float, np.ndarray]:
    """The regrouped band's length and width (px) and its axis (2,) unit vector, from the hull's
    minimum-area rectangle (the axis's sign is arbitrary)."""
    (_, _), (rw, rh), ang = hull.rect
    if rw >= rh:
        L, W, theta = rw, rh, np.deg2rad(ang)
    else:
        L, W, theta = rh, rw, np.deg2rad(ang + 90.0)
    return float(L), float(W), np.array([np.cos(theta), np.sin(theta)])


_NO_MASK = np.zeros((1, 1), np.uint8)


def scan_edges(
    window: np.ndarray,
    c: np.ndarray,
    L: float,
    W: float,
    u: np.ndarray,
    colour: BandColour,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The scan-line edge search (compiled kernel): the side edge points (+n side, -n side) and
    the end edge points (distal, proximal), window pixels, as :func:`scan_edges_numpy`."""
    side, side_ok, end, end_ok = _scan.scan_edges(
        window,
        float(c[0]),
        float(c[1]),
        float(L),
        float(W),
        float(u[0]),
        float(u[1]),
        colour.w_side,
        colour.w,
        colour.w_end,
        _SIDE_T,
        _END_X,
        _STEP,
        _MIN_CONTRAST,
        _LUMA_CLEAR,
        _NO_MASK if mask is None else mask,
        float(mask_origin[0]),
        float(mask_origin[1]),
        mask is not None,
    )
    return [side[0][side_ok[0]], side[1][side_ok[1]]], [end[0][end_ok[0]], end[1][end_ok[1]]]


def scan_edges_numpy(
    window: np.ndarray,
    c: np.ndarray,
    L: float,
    W: float,
    u: np.ndarray,
    colour: BandColour,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The scan-line edge search in numpy: the reference of the compiled
    :func:`lapsight.detection._scan.scan_edges` (the tests hold them together). Returns the side
    edge points (+n side, -n side) and the end edge points (distal, proximal), window pixels.

    ``mask``: the band's colour mask (uint8), its pixel (0, 0) at window pixel ``mask_origin``
    (x, y). With it, each end column's edge is looked for from ``_scan.END_SLACK_PX`` inside
    the column's outermost run of band colour outward: a thread wound over the band, or its
    strand across it, makes steps inside the band as strong as the end's own; past the thread
    the band's colour goes on to its true end. Without it, the strongest step of the column."""
    n = np.array([u[1], -u[0]])
    margin = 3.0 + 0.15 * W
    k = int(np.ceil((W / 2 + margin) / _STEP))
    offs = np.arange(-k, k + 1) * _STEP  # symmetric: both half-rows are k + 1 samples
    ts = _SIDE_T * L
    xs = _END_X * (W / 2)
    reach = 0.8 * W + 2.0  # the end arc lies within W / 2 of the hull's end: avoid the middle
    t_in = np.arange(max(L / 2 - reach, 0.0), L / 2 + 4.0 + 1e-9, _STEP)  # inside -> past the end
    rows = c + ts[:, None, None] * u + offs[None, :, None] * n  # (R, S, 2)
    cols = c + xs[:, None, None] * n + t_in[None, :, None] * u  # distal columns
    cols_p = c + xs[:, None, None] * n - t_in[None, :, None] * u  # proximal columns
    R, S, T = _SIDE_ROWS, len(offs), len(t_in)
    samples = _sample(
        window, np.concatenate([rows.reshape(-1, 2), cols.reshape(-1, 2), cols_p.reshape(-1, 2)])
    ).astype(np.float32)
    side = samples[: R * S].reshape(R, S, 3)
    luma, chroma = side @ colour.w_side, side @ colour.w
    ends = (samples[R * S :] @ colour.w_end).reshape(2 * _END_COLS, T)
    # Every walk starts inside the band and goes out: the side rows toward +n and -n, in luma
    # and in chroma, then the end columns; padded to one width and searched in one call.
    # The mask's rectangle puts each side edge W / 2 from the centre line, within ~1 px.
    slack = min(3.0, max(1.5, 0.2 * W))
    near = (int((W / 2 - slack) / _STEP), int((W / 2 + slack) / _STEP) + 1)
    width = max(k + 1, T)
    walks = np.empty((4 * R + 2 * _END_COLS, width), np.float32)
    for i, w in enumerate((luma[:, k:], luma[:, k::-1], chroma[:, k:], chroma[:, k::-1])):
        walks[i * R : (i + 1) * R, : k + 1] = w
        walks[i * R : (i + 1) * R, k + 1 :] = w[:, -1:]
    walks[4 * R :, :T] = ends
    walks[4 * R :, T:] = ends[:, -1:]
    lo = np.zeros(len(walks), np.intp)
    hi = np.full(len(walks), T, np.intp)
    length = np.full(len(walks), T, np.intp)
    lo[: 4 * R], hi[: 4 * R], length[: 4 * R] = near[0], near[1], k + 1
    end_seen = np.ones(2 * _END_COLS, bool)
    if mask is not None:
        pts = np.concatenate([cols.reshape(-1, 2), cols_p.reshape(-1, 2)])
        mj = np.floor(pts[:, 0] - mask_origin[0] + 0.5).astype(np.intp)
        mi = np.floor(pts[:, 1] - mask_origin[1] + 0.5).astype(np.intp)
        inside = (mi >= 0) & (mi < mask.shape[0]) & (mj >= 0) & (mj < mask.shape[1])
        on = np.zeros(len(pts), bool)
        on[inside] = mask[mi[inside], mj[inside]] != 0
        on = on.reshape(2 * _END_COLS, T)
        # The outermost run of _scan.END_RUN_PX of band colour (a lone pixel is JPEG noise).
        run = max(round(_scan.END_RUN_PX / _STEP), 1)
        csum = np.concatenate([np.zeros((len(on), 1), np.intp), np.cumsum(on, axis=1)], axis=1)
        full = (csum[:, run:] - csum[:, :-run]) == run  # full[:, j]: samples j .. j+run-1 all on
        end_seen = full.any(axis=1)
        outer = full.shape[1] - 1 - np.argmax(full[:, ::-1], axis=1) + run - 1
        slack_e = round(_scan.END_SLACK_PX / _STEP)
        lo[4 * R :] = np.maximum(outer - slack_e, 0)
    idx, ok, contrast = _crossings(walks, lo, hi, length)
    # Luma (full resolution in a JPEG stream) where its step is clear; the chroma score where it
    # is not (a band next to its own shadow on the pad has little luma contrast).
    # A shadow on the pad right beside the band puts a luma step (the shadow's far edge) near
    # the band's own: where luma and chroma disagree by over a pixel, chroma is right.
    agree = ~ok[2 * R : 4 * R] | (np.abs(idx[: 2 * R] - idx[2 * R : 4 * R]) <= 1.0 / _STEP)
    use_luma = ok[: 2 * R] & (contrast[: 2 * R] >= _LUMA_CLEAR) & agree
    edge = np.where(use_luma, idx[: 2 * R], idx[2 * R : 4 * R]) * _STEP
    valid = use_luma | ok[2 * R : 4 * R]
    side_pts = [
        c + ts[valid[:R], None] * u + edge[:R][valid[:R], None] * n,
        c + ts[valid[R:], None] * u - edge[R:][valid[R:], None] * n,
    ]
    t_cross = t_in[0] + idx[4 * R :] * _STEP
    ok_end = ok[4 * R :] & end_seen
    end_pts = []
    for e, sgn in enumerate((1.0, -1.0)):  # distal (+u), then proximal
        sel = slice(e * _END_COLS, (e + 1) * _END_COLS)
        o = ok_end[sel]
        end_pts.append((xs[o], c + xs[o, None] * n + sgn * t_cross[sel][o, None] * u))

    return side_pts, [end_pts[0][1], end_pts[1][1]]


def fit_corners_numpy(
    f_pos: np.ndarray,
    f_neg: np.ndarray,
    f_dist: np.ndarray,
    f_prox: np.ndarray,
    hint: np.ndarray,
    aspect: float,
    f: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The side lines and end fits in numpy, on local-view points: the reference of the compiled
    :func:`lapsight.detection._scan.fit_corners`. ``hint`` (2,): the distal direction.
    Returns the corners (4, 2) (NaN rows for an end not found) and the ends found (2,)."""
    line_pos, line_neg = _fit_line(f_pos), _fit_line(f_neg)
    # A side with too few clear edge points (noise, a shadow, the pad's edge behind it) borrows
    # the other side's direction: the two silhouettes are nearly parallel over a band's length.
    if line_pos is None and line_neg is not None and len(f_pos):
        line_pos = (np.median(f_pos, axis=0), line_neg[1])
    elif line_neg is None and line_pos is not None and len(f_neg):
        line_neg = (np.median(f_neg, axis=0), line_pos[1])
    corners_loc = np.full((4, 2), np.nan)
    found = np.zeros(2, bool)
    if line_pos is not None and line_neg is not None:
        d_pos, d_neg = line_pos[1], line_neg[1]
        axis_f = d_pos if d_pos @ d_neg > 0 else -d_pos
        axis_f = axis_f + (d_neg if d_neg @ axis_f > 0 else -d_neg)
        axis_f /= np.linalg.norm(axis_f)
        # Orient along the raw-image distal direction (the local view keeps it locally).
        if axis_f @ hint < 0:
            axis_f = -axis_f
        fitted = _fit_ends(f_dist, f_prox, line_pos, line_neg, axis_f, aspect, f)
        for k, ends in enumerate(fitted):
            if ends is not None:
                found[k] = True
                p_pos, p_neg = ends
                if k == 0:
                    corners_loc[0], corners_loc[1] = p_pos, p_neg
                else:
                    corners_loc[3], corners_loc[2] = p_pos, p_neg
    return corners_loc, found


def measure_band(
    window: np.ndarray,
    origin: tuple[int, int],
    hull: HullResult,
    colour: BandColour,
    camera: CameraModel,
    toward_proximal: np.ndarray | None,
    aspect: float = 0.25,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
) -> BandMeasurement | None:
    """Sub-pixel corners of the band regrouped as ``hull`` in ``window`` (a BGR view whose top-left
    pixel is ``origin`` (x, y) in the image). ``toward_proximal`` (2,): a raw-image direction from
    the band toward its trocar (which end is distal); None keeps the rectangle's orientation.
    ``aspect``: the band's diameter over its length (from the rig). ``mask``: the colour mask
    the hull came from, its pixel (0, 0) at window pixel ``mask_origin`` (x, y): the ends are
    then looked for at the band colour's outermost reach (:func:`scan_edges_numpy`)."""
    (cx, cy), _, _ = hull.rect
    L, W, u = band_axis(hull)
    if W < 1.5 or L < 2.0:
        return None
    if toward_proximal is not None and u @ toward_proximal > 0:
        u = -u
    ox, oy = origin

    # --- scan lines: rows across the band for its sides, columns along it for its ends -------
    # (n = (u_y, -u_x) is the +n side of docs/formats.md's corners c0 and c3.)
    # In one piece, the strongest step of each end column is the band's end; split (a thread
    # wound over it, its strand across), the thread's own steps can be stronger: the ends are
    # then looked for at the band colour's outer reach.
    split = mask if hull.parts > 1 else None
    side_pts, ends = scan_edges(window, np.array([cx, cy]), L, W, u, colour, split, mask_origin)
    end_pts = [(None, ends[0]), (None, ends[1])]

    # --- flatten the candidate points only, fit, select the corners -------------------------
    counts = [len(side_pts[0]), len(side_pts[1]), len(end_pts[0][1]), len(end_pts[1][1])]
    allpts = np.vstack([side_pts[0], side_pts[1], end_pts[0][1], end_pts[1][1]]) + (ox, oy)
    if len(allpts) == 0:
        return None
    # A local pinhole view centred on the band (the flattened image rotated so the band is on
    # the axis): lines stay lines and conics conics, and its scale is the same in every
    # direction, which the band-shape prior of _fit_ends needs (20 degrees off axis, a flattened
    # image stretches radially by 6 %).
    flat = camera.flatten(allpts)
    view = _LocalView.around(camera, np.add.reduce(flat, axis=0) / len(flat))
    local = view.to_local(flat)
    a, b, e = counts[0], counts[0] + counts[1], counts[0] + counts[1] + counts[2]
    f_pos, f_neg, f_dist, f_prox = local[:a], local[a:b], local[b:e], local[e:]
    hint = view.R[:2, :2] @ u  # the raw-image distal direction, in the local view
    corners_loc, found = _scan.fit_corners(
        f_pos, f_neg, f_dist, f_prox, float(hint[0]), float(hint[1]), aspect, view.f, _MIN_POINTS
    )
    corners_flat = np.full((4, 2), np.nan)
    corners_px = np.full((4, 2), np.nan)
    ok = np.isfinite(corners_loc).all(axis=1)
    if ok.any():
        corners_flat[ok] = view.to_flat(corners_loc[ok])
        corners_px[ok] = camera.unflatten(corners_flat[ok])
    hull_pts = hull.hull.astype(np.float64)
    m = cv2.moments(hull.hull)
    centroid = (
        np.array([m["m10"], m["m01"]]) / m["m00"] if m["m00"] > 0 else hull_pts.mean(axis=0)
    ) + (ox, oy)
    return BandMeasurement(
        corners_px=corners_px,
        corners_flat=corners_flat,
        ends_found=found,
        area_px=hull.area,
        centroid_px=centroid,
        axis=u,
        length_px=float(L),
        width_px=float(W),
        parts=hull.parts,
    )


@dataclass(frozen=True, slots=True)
class _LocalView:
    """A virtual pinhole camera with the real one's centre and focal length ``f``, rotated by
    ``R`` (3, 3) so that its axis passes through a chosen image point."""

    K: np.ndarray
    K_inv: np.ndarray
    R: np.ndarray
    f: float

    @classmethod
    def around(cls, camera: CameraModel, flat_centre: np.ndarray) -> _LocalView:
        """The view whose axis is the ray of ``flat_centre`` (flattened pixels)."""
        K, K_inv = camera.K, camera.K_inv
        zx = K_inv[0, 0] * flat_centre[0] + K_inv[0, 1] * flat_centre[1] + K_inv[0, 2]
        zy = K_inv[1, 1] * flat_centre[1] + K_inv[1, 2]
        zn = math.sqrt(zx * zx + zy * zy + 1.0)
        zx, zy, zz = zx / zn, zy / zn, 1.0 / zn
        xx, xy, xz = 1.0 - zx * zx, -zx * zy, -zx * zz  # camera x without its z component
        xn = math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / xn, xy / xn, xz / xn
        R = np.array(
            [
                [xx, xy, xz],
                [zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx],  # z cross x
                [zx, zy, zz],
            ]
        )
        return cls(K=K, K_inv=K_inv, R=R, f=float(K[0, 0]))

    def to_local(self, flat: np.ndarray) -> np.ndarray:
        rays = np.column_stack([flat, np.ones(len(flat))]) @ self.K_inv.T @ self.R.T
        return self.f * rays[:, :2] / rays[:, 2:3]

    def to_flat(self, local: np.ndarray) -> np.ndarray:
        rays = np.column_stack([local / self.f, np.ones(len(local))]) @ self.R  # R^T applied
        pix = rays @ self.K.T
        return pix[:, :2] / pix[:, 2:3]


def _fit_ends(
    f_dist: np.ndarray,
    f_prox: np.ndarray,
    line_pos: tuple[np.ndarray, np.ndarray],
    line_neg: tuple[np.ndarray, np.ndarray],
    axis: np.ndarray,
    aspect: float,
    f: float,
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """The corners of each end from its crossings (flattened, (N, 2)) and the side lines.

    An end circle's image is an ellipse tangent to both side lines at the corners; their chord is
    the diameter conjugate to the axis. In the oblique frame (x along the chord, -1 on the -n line
    to +1 on the +n line; y along the distal ``axis``) the visible half is
    y = y0 + k x + b sqrt(1 - x^2). Where the arc meets a side line it is tangent to it, so the
    corners' position along the line is ill-conditioned from the arc alone (0.1 px of side-line
    error moves them by a pixel); the band's known shape conditions it: seen at angle psi to its
    axis, a band of length l and diameter 2r has b = (w/2) |cos psi| with
    sin psi = (L / w) (2r / l) (orthographic), L the corner-to-corner length and w the width in
    the image. So: a free fit gives b's sign and a first L; then b is fixed from the geometry and
    y0, k refitted, twice. Returns [(corner on +n, corner on -n) or None], distal then proximal."""
    # Lines and axis as plain floats: this runs per band per frame on a handful of points, where
    # numpy's per-call overhead on 2-vectors would dominate.
    p1x, p1y = (float(v) for v in line_pos[0])
    d1x, d1y = (float(v) for v in line_pos[1])
    p2x, p2y = (float(v) for v in line_neg[0])
    d2x, d2y = (float(v) for v in line_neg[1])
    ax, ay = float(axis[0]), float(axis[1])
    ends: list = []
    fits: list = []
    for pts in (f_dist, f_prox):
        if len(pts) < _MIN_POINTS + 1:
            ends.append(None)
            fits.append(None)
            continue
        X, Y = pts[:, 0], pts[:, 1]
        dist1 = np.abs((X - p1x) * -d1y + (Y - p1y) * d1x)
        dist2 = np.abs((X - p2x) * -d2y + (Y - p2y) * d2x)
        width = dist1 + dist2
        x = (dist2 - dist1) / np.maximum(width, 1e-9)  # +1 on the +n line, -1 on the -n line
        sq = np.sqrt(np.maximum(1.0 - x * x, 0.0))
        y = X * ax + Y * ay
        coef = _lsq3(x, sq, y)
        res = np.abs(coef[0] + coef[1] * x + coef[2] * sq - y)
        keep = res <= max(3.0 * _median(res), 0.4)
        if not keep.all() and keep.sum() > 3:
            x, sq, y = x[keep], sq[keep], y[keep]
            coef = _lsq3(x, sq, y)
        ends.append((x, sq, _median(width), y))
        fits.append(coef)

    def corner(px: float, py: float, dx: float, dy: float, y_end: float) -> tuple[float, float]:
        t = (y_end - (px * ax + py * ay)) / (dx * ax + dy * ay)
        return px + t * dx, py + t * dy

    if fits[0] is not None and fits[1] is not None:
        # b > 0 (bulging toward the tip) when the tip end is the farther: psi < 90 degrees.
        farther_tip = (fits[0][2] * ends[0][2] + fits[1][2] * ends[1][2]) >= 0
        w_mean = 0.5 * (ends[0][2] + ends[1][2])
        # Perspective: the rays to the two ends differ by delta, and psi (the angle between the
        # tip direction and the ray) is smaller at the tip end by delta: psi_d,p = psi -/+ delta/2.
        mids = []
        for y0, k, _b in fits:
            a1 = corner(p1x, p1y, d1x, d1y, y0 + k)
            a2 = corner(p2x, p2y, d2x, d2y, y0 - k)
            mids.append((0.5 * (a1[0] + a2[0]), 0.5 * (a1[1] + a2[1]), f))
        (ux, uy, uz), (vx, vy, vz) = mids
        cosd = (ux * vx + uy * vy + uz * vz) / (
            math.sqrt(ux * ux + uy * uy + uz * uz) * math.sqrt(vx * vx + vy * vy + vz * vz)
        )
        delta = math.acos(max(-1.0, min(1.0, cosd)))
        for _ in range(2):
            L = fits[0][0] - fits[1][0]
            psi = math.asin(min(abs(L) / w_mean * aspect, 1.0))
            if not farther_tip:
                psi = math.pi - psi
            new = []
            for (x, sq, w, y), psi_e in zip(ends, (psi - delta / 2, psi + delta / 2), strict=True):
                b = 0.5 * w * math.cos(psi_e)
                # y - b sqrt(1 - x^2) = y0 + k x: a straight-line regression.
                yy = y - b * sq
                n = len(x)
                sx, sy = float(x.sum()), float(yy.sum())
                vxx = float(x @ x) - sx * sx / n
                k = (float(x @ yy) - sx * sy / n) / vxx if vxx > 1e-12 else 0.0
                new.append(((sy - k * sx) / n, k, b))
            fits = new
    out: list[tuple[np.ndarray, np.ndarray] | None] = []
    for fit in fits:
        if fit is None or abs(d1x * ax + d1y * ay) < 1e-6 or abs(d2x * ax + d2y * ay) < 1e-6:
            out.append(None)
            continue
        y0, k, _b = fit
        out.append(
            (
                np.array(corner(p1x, p1y, d1x, d1y, y0 + k)),
                np.array(corner(p2x, p2y, d2x, d2y, y0 - k)),
            )
        )
    return out


def _median(a: np.ndarray) -> float:
    """Median (upper for an even count) of a small 1-D array, without np.median's overhead."""
    k = len(a) // 2
    return float(np.partition(a, k)[k])


def _lsq3(x: np.ndarray, q: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least squares of y = c0 + c1 x + c2 q by the 3x3 normal equations, solved by Cramer's
    rule in plain floats (per band per frame: numpy's solver costs more than the sums)."""
    M = np.vstack([np.ones_like(x), x, q])
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = (M @ M.T).tolist()
    b0, b1, b2 = (M @ y).tolist()
    c00 = a11 * a22 - a12 * a12
    c01 = a01 * a22 - a12 * a02
    c02 = a01 * a12 - a11 * a02
    d = a00 * c00 - a01 * c01 + a02 * c02
    if abs(d) < 1e-12:
        d = 1e-12
    # Cramer's rule with the symmetric matrix's cofactors.
    x0 = (b0 * c00 - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / d
    x1 = (a00 * (b1 * a22 - a12 * b2) - b0 * c01 + a02 * (a01 * b2 - b1 * a02)) / d
    x2 = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * c02) / d
    return x0, x1, x2


def measure_band_hough(
    window: np.ndarray,
    origin: tuple[int, int],
    hull: HullResult,
    camera: CameraModel,
    toward_proximal: np.ndarray | None,
) -> np.ndarray | None:
    """The paper's corner finding, as a baseline for the benchmark: Canny edges of the regrouped
    (convex hull) region, a probabilistic Hough transform for its straight segments, flattening
    of only the segments' end points, and the trapezoid selection: along the band's axis, the
    two candidates farthest apart across it at each end (the end segments C and B, parallel).
    Returns the corners (4, 2) in raw pixels in docs/formats.md's order, or None."""
    region = np.zeros(window.shape[:2], np.uint8)
    cv2.fillConvexPoly(region, np.round(hull.hull).astype(np.int32), 255)
    edges = cv2.Canny(region, 50, 150)
    (_, _), (rw, rh), _ = hull.rect
    min_len = max(3, int(0.25 * min(rw, rh)))
    lines = cv2.HoughLinesP(
        edges, 1, np.pi / 180, threshold=max(4, min_len // 2), minLineLength=min_len, maxLineGap=3
    )
    if lines is None or len(lines) < 2:
        return None
    pts = lines.reshape(-1, 2).astype(np.float64) + origin
    flat = camera.flatten(pts)
    c = flat.mean(axis=0)
    q = flat - c
    _, v = np.linalg.eigh(q.T @ q)
    u = v[:, 1]  # the band's axis: the candidates' principal direction
    if toward_proximal is not None and u @ toward_proximal > 0:
        u = -u
    n = np.array([u[1], -u[0]])
    along, across = q @ u, q @ n
    span = along.max() - along.min()
    if span <= 0:
        return None
    corners = np.empty((4, 2))
    distal = along >= along.max() - 0.25 * span
    proximal = along <= along.min() + 0.25 * span
    for sel, (i_pos, i_neg) in ((distal, (0, 1)), (proximal, (3, 2))):
        idx = np.flatnonzero(sel)
        corners[i_pos] = flat[idx[np.argmax(across[idx])]]
        corners[i_neg] = flat[idx[np.argmin(across[idx])]]
    return camera.unflatten(corners)
