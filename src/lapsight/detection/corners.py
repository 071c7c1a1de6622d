"""The band's four corners in one window: regrouping, sub-pixel edges, corner selection.

Following the paper's detection steps 3-8 (HSV in the ROI, regrouping of the band's separated
parts by a convex hull, line detection, flattening of only the few candidate points, corners from
the trapezoid geometry), with the line detection done as sub-pixel edge fits; the paper's Canny +
Hough version is kept as :func:`measure_band_hough`, and ``lapsight bench track`` measures both
on the same frames:

1. HSV mask of the window; its parts (split by a thread or another shaft) are regrouped by the
   convex hull of all of them; the hull's minimum-area rectangle gives the band's axis.
2. Side edges: scan lines across the band; on each, the sub-pixel crossing of luma or the chroma
   score (:mod:`lapsight.detection.color`), in linear light, halfway between inside and outside,
   corrected for the band's own shading (a Lambertian cylinder fitted to the rows, blurred as the
   ends show the image is blurred). The points are flattened with the camera model and a
   straight line is fitted to each side: a cylinder's silhouette is a straight line in the
   flattened image.
3. End edges: scan lines along the band at several lateral positions; their crossings trace each
   end circle's image, half an ellipse tangent to both side lines at the corners. Fitting
   y = y0 + b sqrt(1 - x^2) (x the lateral position between the side lines, -1..1) puts the
   corners at y0 on the side lines, wherever the ellipse bulges.
4. Corners c0, c1 (distal) and c2, c3 (proximal) in the order of docs/formats.md (E +- r n, not
   the points where the ellipse touches the side lines); raw pixels by distorting the flattened
   corners back.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import CameraModel
from lapsight.detection import _scan
from lapsight.detection.color import BandColor

_STEP = 0.5  # px between samples along a scan line (_scan.blur_sigma's table is for 0.5)
_SIDE_ROWS = 11
_END_COLS = 13
_MIN_CONTRAST = 12.0  # chroma-score difference between band and outside worth an edge
_MIN_POINTS = 3
_SIDE_T = np.linspace(-0.32, 0.32, _SIDE_ROWS)  # side rows, as shares of the band's length
_END_X = np.linspace(-0.8, 0.8, _END_COLS)  # end columns, as shares of its half-width
_LUMA_CLEAR = 30.0  # luma step (8-bit levels) that makes a side edge clear in luma alone
_END_W_X = np.array([-0.3, 0.0, 0.3])  # end_weights' samples across, shares of the half-width
_END_W_DARK = (5.0, 15.0)  # end_weights: the band this much darker in luma: blend from, to
_CLIP_LEVEL = 250.0  # side_color: an 8-bit sample this high may be clipped
_CLIP_SHARE = 0.2  # side_color: a channel clipped in this share of the band's or beside it
_CLIP_CHROMA_KEEP = 0.5  # side_color: the chroma score without it keeps this share of its step
_CLIP_NEAR = np.array([1.5, 2.25, 3.0])  # side_color: samples this far in and out of a side, px
_CLIP_ALONG = np.array([-0.25, 0.0, 0.25])  # side_color: rows along, shares of the length


@dataclass(frozen=True, slots=True)
class BandMeasurement:
    """What one window shows of a band.

    ``corners_px`` (4, 2) float64 raw pixels and ``corners_flat`` (4, 2) flattened pixels, NaN
    rows for an end that was not seen (c0, c1 distal; c2, c3 proximal); ``ends_found`` (2,) bool
    (distal, proximal); ``area_px`` the regrouped (convex hull) area in px^2; ``centroid_px`` (2,)
    the hull's centroid; ``axis`` (2,) unit vector toward the distal end in the raw image;
    ``length_px``, ``width_px`` the hull's minimum-area rectangle; ``parts`` how many separate
    pieces were regrouped; ``apex_flat`` (2, 2) flattened pixels, the apex of each end's visible
    arc (its point midway between the side lines: distal, proximal; NaN rows for an end not
    seen), what the image shows of the end before the end fit's priors place its corners;
    ``bulge_cos``: cos psi as the ends' free fits say it, whatever the 3D told the end fit
    (positive: the tip end is the farther; NaN: no end fitted; :func:`_fit_ends`)."""

    corners_px: np.ndarray
    corners_flat: np.ndarray
    ends_found: np.ndarray
    area_px: float
    centroid_px: np.ndarray
    axis: np.ndarray
    length_px: float
    width_px: float
    parts: int
    apex_flat: np.ndarray | None = None
    bulge_cos: float = math.nan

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


def _sample(img: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of ``img`` (H, W, 3) uint8 at window points ``pts`` (..., 2): the
    8-bit sRGB values (..., 3) and the linear-light ones (..., 3), on the same 0..255 scale,
    interpolated between the pixels' linear values (as the lens blurs them)."""
    shape = pts.shape[:-1]
    flat = pts.reshape(1, -1, 2).astype(np.float32)
    out = []
    for src in (img, _scan.SRGB_TO_LINEAR.astype(np.float32)[img]):
        s = cv2.remap(
            src, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        out.append(s.reshape(*shape, 3).astype(np.float32))
    return out[0], out[1]


def _crossings(
    walk: np.ndarray, walk_lin: np.ndarray, lo: np.ndarray, hi: np.ndarray, length: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Per row of ``walk`` (R, S), profiles that start inside the band and go out, the
    sub-sample index of the band's edge: the strongest step of the profile, of either sign (a
    band is darker than the pad but brighter than the box floor).

    The steepest slope of ``walk`` (8-bit sRGB values) locates the edge; its sub-pixel position
    is where ``walk_lin``, the same profile in linear light, crosses the level halfway between
    its values just inside and just outside the edge (1.5-3 px either side). In linear light a
    symmetric blur of a step between two levels crosses their midpoint exactly at the edge;
    the sRGB midpoint lies toward the darker side, by a third of a pixel at a blur of 1.2 px.
    Local levels follow the band's shading, which darkens toward its silhouette, where a level
    taken at the centre would not. The levels are taken again about the first crossing, so that
    their two windows are symmetric about the edge rather than about the steepest sample. Per
    row, the step is looked for only between sample indices ``lo`` and ``hi`` (where the mask
    puts a side edge: a shadow's far edge just beyond can be the stronger step), and only the
    first ``length`` samples are the row's own (the rest pads). Returns (index (R,) float,
    valid (R,) bool, contrast (R,): the sRGB step between the levels, the linear levels
    inside and outside the crossing (R,) each, and the sRGB profile's own crossing (R,; -1 if
    none), which picks between luma and chroma (in linear light the chroma of a band's shaded
    side can come close to the pad's, where its crossing goes astray) and places a chroma
    edge)."""
    n_rows = walk.shape[0]
    g = np.abs(walk[:, 2:] - walk[:, :-2])
    col = np.arange(g.shape[1])[None, :]
    g[(col < (lo - 1)[:, None]) | (col >= (hi - 1)[:, None])] = 0.0
    i0 = np.argmax(g, axis=1) + 1  # steepest slope, sample index in walk
    rows = np.arange(n_rows)[:, None]
    k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
    offs = np.arange(k0, k1 + 1)[None, :]
    last = (length - 1)[:, None]

    def levels(prof: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inner = np.maximum(centre[:, None] - offs, 0)
        outer = np.minimum(centre[:, None] + offs, last)
        n = offs.shape[1]
        return np.add.reduce(prof[rows, inner], axis=1) / n, np.add.reduce(
            prof[rows, outer], axis=1
        ) / n

    def crossing(centre: np.ndarray, prof: np.ndarray = walk_lin) -> tuple[np.ndarray, np.ndarray]:
        # The crossing nearest the centre: search the window centre - k0 .. centre + k0.
        v_in, v_out = levels(prof, centre)
        level = 0.5 * (v_in + v_out)
        sign = np.where(v_in >= v_out, 1.0, -1.0)[:, None]  # make every edge a fall
        win = np.minimum(np.maximum(centre[:, None] + np.arange(-k0, k0 + 1)[None, :], 0), last)
        vals = sign * (prof[rows, win] - level[:, None])
        above = vals >= 0.0
        change = above[:, :-1] & ~above[:, 1:]
        j = np.argmax(change, axis=1)[:, None]
        s0 = np.take_along_axis(vals, j, axis=1)[:, 0]
        s1 = np.take_along_axis(vals, np.minimum(j + 1, vals.shape[1] - 1), axis=1)[:, 0]
        frac = np.minimum(np.maximum(s0 / np.where(s0 != s1, s0 - s1, 1.0), 0.0), 1.0)
        return np.take_along_axis(win, j, axis=1)[:, 0] + frac, change.any(axis=1)

    idx, found = crossing(i0)
    again = np.where(found, np.floor(idx + 0.5).astype(np.intp), i0)
    idx2, found2 = crossing(again)
    final = found & found2
    idx = np.where(final, idx2, idx)
    lin_in, lin_out = levels(walk_lin, np.where(final, again, i0))
    v_in, v_out = levels(walk, i0)
    contrast = np.abs(v_in - v_out)
    valid = found & (contrast > _MIN_CONTRAST) & (i0 > k0) & (i0 < length - k0)
    idx_s, found_s = crossing(i0, walk)
    return idx, valid, contrast, lin_in, lin_out, np.where(found_s, idx_s, -1.0)


def _slope_ratio(walk_lin: np.ndarray, idx: float, v_in: float, v_out: float) -> float:
    """The steepest step of a linear-light profile (S,) about its crossing ``idx``: the largest
    difference of two samples a sample apart on either side, refined by a parabola, over the
    step between the levels ``v_in``, ``v_out``; -1 if there is none."""
    n = len(walk_lin)
    c = math.floor(idx + 0.5)
    js = np.arange(max(c - 2, 1), min(c + 3, n - 1))
    dv = abs(v_in - v_out)
    if not len(js) or dv <= 1e-9:
        return -1.0
    d = np.abs(walk_lin[js + 1] - walk_lin[js - 1])
    jb = int(js[np.argmax(d)])
    best = float(d.max())
    if 2 <= jb <= n - 3:
        dm = abs(float(walk_lin[jb] - walk_lin[jb - 2]))
        dp = abs(float(walk_lin[jb + 2] - walk_lin[jb]))
        curv = dm - 2.0 * best + dp
        if curv < 0.0:
            best -= 0.125 * (dp - dm) ** 2 / curv
    return best / dv


def _blur_sigma(ratio: float) -> float:
    """The Gaussian blur (px) of a step whose :func:`_slope_ratio` is ``ratio``: a blurred step
    of 1 has its largest difference one pixel apart erf(0.5 / (sigma sqrt 2)); its levels 1.5-3 px
    either side lose the blur's tails there (by bisection over 0.15-4 px)."""
    k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
    t = np.arange(k0, k1 + 1) * _STEP
    lo, hi = 0.15, 4.0
    for _ in range(_scan.BLUR_STEPS):
        sig = 0.5 * (lo + hi)
        leak = float(np.mean([0.5 * math.erfc(v / (sig * math.sqrt(2.0))) for v in t]))
        r = math.erf(_STEP / (sig * math.sqrt(2.0))) / max(1.0 - 2.0 * leak, 1e-6)
        lo, hi = (sig, hi) if r > ratio else (lo, sig)
    return 0.5 * (lo + hi)


def _arc_blur_corrected(t: np.ndarray, ok: np.ndarray, x: np.ndarray, sigma: float) -> np.ndarray:
    """The end columns' crossings ``t`` (C,) (px outward along the axis, at lateral offsets
    ``x`` (C,) px; ``ok`` the valid ones) without the blur's shift of a curved edge: the level
    halfway across a boundary of curvature kappa blurred by a Gaussian of ``sigma`` lies
    sigma^2 kappa / 2 toward its centre of curvature. The arc is the parabola t = a + b x + c x^2
    through the valid crossings, kappa = 2 c / (1 + t'^2)^1.5, so the shift along a column is
    sigma^2 c / (1 + t'^2)."""
    if ok.sum() < 4:
        return t
    M = np.stack([np.ones(int(ok.sum())), x[ok], x[ok] ** 2], axis=1)
    A = M.T @ M
    if abs(np.linalg.det(A)) < 1e-9 * max(A[0, 0] * A[1, 1] * A[2, 2], 1e-30):
        return t
    _a, b, c = np.linalg.solve(A, M.T @ t[ok])
    slope = b + 2.0 * c * x
    return np.where(ok, t - sigma * sigma * c / (1.0 + slope * slope), t)


def _lambert_fit(
    prof: np.ndarray,
    offs: np.ndarray,
    e_pos: np.ndarray,
    e_neg: np.ndarray,
    rows: np.ndarray,
    blur_px: float,
) -> tuple[float, float, float] | None:
    """The band's cross-section in linear light, pooled over its side rows ``prof`` (R, S) at
    offsets ``offs`` (S,) px along +n: a Lambertian cylinder lit by the ambient and one
    direction, y = alpha + max(0, beta xi + gamma sqrt(1 - xi^2)), xi from -1 on the -n edge to
    +1 on the +n edge of each row (``e_neg``, ``e_pos`` (R,): the edges' distances from the
    centre line); only the ``rows`` (R,) bool, only where the edges' blur (``blur_px`` either
    side) does not reach. The clamp at 0 is the shadowed side beyond the terminator: fitted
    with the samples past it taking the ambient alone. Returns (alpha, beta, gamma) or None."""
    h = 0.5 * (e_pos + e_neg)
    c = 0.5 * (e_pos - e_neg)
    use = rows & (h > blur_px + 2.0 * _STEP)
    h, c = h[use, None], c[use, None]
    xi = (offs[None, ::2] - c) / h  # every other sample: the shading is smooth
    sel = np.abs(xi) <= 1.0 - blur_px / h
    xi, y = xi[sel], prof[use][:, ::2][sel]
    if len(xi) < 8:
        return None
    q = np.sqrt(1.0 - xi * xi)
    act = np.ones(len(xi), bool)
    coef = (0.0, 0.0, 0.0)
    for _ in range(4):
        M = np.stack([np.ones_like(xi), xi * act, q * act], axis=1)
        A, b = M.T @ M, M.T @ y
        ok = act.sum() >= 3 and abs(np.linalg.det(A)) >= 1e-9 * max(
            A[0, 0] * A[1, 1] * A[2, 2], 1e-30
        )
        coef = tuple(np.linalg.solve(A, b)) if ok else (float(y.mean()), 0.0, 0.0)
        on = coef[1] * xi + coef[2] * q > 0.0
        if (on == act).all():
            break
        act = on
    return coef


def _shading_offset(
    coef: tuple[float, float, float], h: float, sgn: float, v_in: float, v_out: float, sig: float
) -> float | None:
    """Where the edge rule of :func:`_crossings` puts the +n (``sgn`` 1) or -n (-1) edge of the
    cross-section ``coef`` of :func:`_lambert_fit` (its edges at +-``h`` px) blurred by a
    Gaussian of ``sig`` px, less the edge itself (px, outward): the rule's bias on this band.
    The level outside is the one that gives the rule's outer level ``v_out`` (the measured);
    None where the rule's inner level is not ``v_in`` within a quarter of the step (the model
    does not describe this edge), or the bias is beyond _scan.SHADING_MAX_PX. Computed on a grid
    _scan.FINE times finer than the samples, the cell across the edge split between band and
    outside."""
    alpha, beta, gamma = coef
    k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
    F = _scan.FINE
    fine = _STEP / F
    c0 = int(h / _STEP + 0.5)
    J = 2 * k0 + k1 + 2
    n = 2 * J + 1
    M = int(4.0 * sig / fine) + 1
    w = np.exp(-0.5 * (np.arange(-M, M + 1) * fine / sig) ** 2)
    w /= w.sum()
    y = (F * (c0 - J) - M + np.arange(F * (n - 1) + 2 * M + 1)) * fine  # outward distance
    out = np.clip((y + 0.5 * fine - h) / fine, 0.0, 1.0)  # the share of each cell past the edge
    xi = np.maximum(sgn * np.minimum(y, h) / h, -1.0)
    lam = beta * xi + gamma * np.sqrt(np.maximum(1.0 - xi * xi, 0.0))
    p_in = (alpha + np.maximum(lam, 0.0)) * (1.0 - out)
    # Sample j (outward distance (c0 - J + j) step) is fine cell F j + M of the grid.
    q0 = np.convolve(p_in, w[::-1], mode="valid")[::F]
    qb = np.convolve(out, w[::-1], mode="valid")[::F]
    win = np.arange(k0, k1 + 1)

    def cross_at(walk: np.ndarray, c: int) -> tuple[float, bool, float]:
        s_in = float(walk[np.maximum(c - win, 0)].mean())
        s_out = float(walk[np.minimum(c + win, n - 1)].mean())
        level, sg = 0.5 * (s_in + s_out), (1.0 if s_in >= s_out else -1.0)
        for jj in range(2 * k0):
            a = min(max(c - k0 + jj, 0), n - 1)
            b = min(max(c - k0 + jj + 1, 0), n - 1)
            s0, s1 = sg * (walk[a] - level), sg * (walk[b] - level)
            if s0 >= 0.0 and s1 < 0.0:
                frac = s0 / (s0 - s1) if s0 != s1 else 0.0
                return a + min(max(frac, 0.0), 1.0), True, s_in
        return 0.0, False, s_in

    c, idx, s_in = J, float(J), v_in
    for _ in range(2):
        ab = qb[np.minimum(c + win, n - 1)].sum()
        if ab <= 1e-9:
            return None
        B = (v_out * len(win) - q0[np.minimum(c + win, n - 1)].sum()) / ab
        walk = q0 + B * qb
        idx, found, s_in = cross_at(walk, J)
        if not found:
            return None
        c = math.floor(idx + 0.5)
        idx2, found2, s_in2 = cross_at(walk, c)
        if found2:
            idx, s_in = idx2, s_in2
        c = math.floor(idx + 0.5)
    d = (c0 - J + idx) * _STEP - h
    if abs(s_in - v_in) > 0.25 * abs(v_in - v_out) or abs(d) > _scan.SHADING_MAX_PX:
        return None
    return d


def _shading_corrected(
    lin: list[np.ndarray],
    offs: np.ndarray,
    edge: np.ndarray,
    ok: np.ndarray,
    luma: np.ndarray,
    v_in: np.ndarray,
    v_out: np.ndarray,
    sig_p: list[float],
) -> np.ndarray:
    """The side edges ``edge`` (2, R) (distances from the centre line, +n side then -n) moved by
    the bias the edge rule has on the band's own cross-section: per profile (``lin``: linear
    luma, chroma (R, S) at ``offs``) and side, the Lambertian fit of the rows
    (:func:`_lambert_fit`) blurred by that profile's blur (``sig_p``: luma, chroma, px) and
    measured with the rule
    (:func:`_shading_offset`), where the rows ``ok`` use that profile (``luma`` (2, R) bool)
    with their levels ``v_in``, ``v_out`` (2, R). Again if that moved an edge by
    _scan.SHADING_AGAIN_PX or more: the second fit takes the corrected edges. Returns the
    corrected (2, R)."""
    both = ok[0] & ok[1]
    corr = np.zeros((2, 2))  # profile (luma, chroma), side

    def moved(cr: np.ndarray) -> np.ndarray:
        return edge - np.where(luma, cr[0][:, None], cr[1][:, None])

    for it in range(2):
        if it == 1 and np.abs(corr).max() < _scan.SHADING_AGAIN_PX:
            break  # the edges hardly moved: the fit would not change
        e = moved(corr)
        if not both.any():
            break
        h = _median(0.5 * (e[0] + e[1])[both])
        new = np.zeros((2, 2))
        for prof in range(2):
            rows = ok & (luma == (prof == 0))
            if not rows.any():
                continue
            coef = _lambert_fit(lin[prof], offs, e[0], e[1], both, 2.5 * sig_p[prof])
            if coef is None:
                continue
            for side, sgn in ((0, 1.0), (1, -1.0)):
                if rows[side].any():
                    d = _shading_offset(coef, h, sgn, _median(v_in[side][rows[side]]),
                                        _median(v_out[side][rows[side]]), sig_p[prof])  # fmt: skip
                    new[prof, side] = 0.0 if d is None else d
        corr = new
    return moved(corr)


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


def end_weights(
    window: np.ndarray, c: np.ndarray, L: float, W: float, u: np.ndarray, color: BandColor
) -> np.ndarray:
    """The end columns' profile weights (3,) on B, G, R for the band whose regrouped rectangle
    is centred on ``c`` (window pixels), ``L`` x ``W`` px, its axis ``u``.

    The colour's fixed profile, luma plus half the chroma score, suits a band brighter than the
    shaft beyond its ends: there its luma and chroma steps add up, and luma is sent at full
    resolution. A band darker than the shaft in luma (a purple or blue tape on polished metal)
    has the two steps opposed, and across the end's middle they nearly cancel: the end then
    went to the shaft's own steps beyond (variant 22 of ``lapsight bench robustness``: a purple
    band on a grey shaft before lighter jaws, the distal end 3-4 px out in 13 % of frames).
    There the profile becomes the band's own contrast against the shaft,

        w = (m_band - m_out) / |m_band - m_out|,

    m the mean colours of a few samples inside the band near each end and 2.5-4.5 px beyond
    it, across the middle 0.3 of the half-width: of all profiles linear in B, G, R the one with
    the largest step between the two, and, linear, still halfway across it at the edge. The
    two are blended by how much darker the band is (``_END_W_DARK``: fixed until 5 levels of
    luma, the band's own from 15), so that a band about as bright as its shaft does not jump
    between them from frame to frame (chroma-heavy profiles put the ends of such a green band
    0.2 px inward: the JPEG's chroma is at half resolution, subsampled in gamma-encoded
    values). Where the means hardly differ, or the band's chroma score is not the higher, the
    fixed profile."""
    # Per end (distal, proximal), one point inside and three outside, each at three places
    # across (_scan.end_sample_points; 8-bit values: only the direction is wanted).
    map_x, map_y = _scan.end_sample_points(
        float(c[0]), float(c[1]), float(L), float(W), float(u[0]), float(u[1]), _END_W_X
    )
    smp = cv2.remap(window, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    # The mean inside less the mean outside (3,), its length, its chroma score and its luma.
    d, norm, d_w, d_luma = _scan.end_contrast(smp, color.w, color.w_side)
    if norm < _MIN_CONTRAST or d_w <= 0.0:
        return color.w_end
    darker = -d_luma  # how much darker than the shaft the band is in luma
    beta = min(max((darker - _END_W_DARK[0]) / (_END_W_DARK[1] - _END_W_DARK[0]), 0.0), 1.0)
    if beta == 0.0:
        return color.w_end
    scale = float(np.linalg.norm(color.w_end))  # the fixed profile's: the same contrast scale
    w = (1.0 - beta) * (color.w_end / scale) + beta * (d / norm)
    return w * (scale / float(np.linalg.norm(w)))


def side_color(
    window: np.ndarray, c: np.ndarray, L: float, W: float, u: np.ndarray, color: BandColor
) -> BandColor:
    """The colour whose luma profile (``w_side``) finds the sides of the band whose regrouped
    rectangle is centred on ``c`` (window pixels), ``L`` x ``W`` px, its axis ``u``: ``color``
    itself, less every channel that the sensor clipped where the edge rule takes a side's
    levels.

    A blurred step crosses the level halfway between its two sides at the edge, in each
    channel on its own and in any weighted sum of them, but only where neither side is
    clipped: a channel held at 255 on a pad or on an orange tape pulls that side's level
    down, and the luma's halfway level with it, toward the other side (``lapsight bench
    edges`` at +1 stop: the widths 1-4 % short). So a channel at :data:`_CLIP_LEVEL` or above
    in :data:`_CLIP_SHARE` of the samples 1.5-3 px inside or beyond either side (across the
    middle half of the band's length) is left out of the luma, its other weights scaled to the
    same sum (its contrast thresholds stay in the same units). ``color`` itself where no
    channel is clipped, or every one. (A highlight along the band's middle, clipped or not, is
    no level of its edges.) The chroma score (``w``), which the side rows take where the
    luma's step is not clear or the two disagree, loses the clipped channel too where what is
    left of it still keeps :data:`_CLIP_CHROMA_KEEP` of its step between the band and beside
    it (a green tape on a pink pad whose red is clipped); an orange tape's hue against a pink
    pad is in the clipped red, and there it keeps its weights (tried without the rule on
    ``bench robustness``'s variants 6 and 9: their orange bands' lengths and tips worse)."""
    # Where the edge rule takes its levels: 1.5-3 px inside and beyond each side edge, (4, 3):
    # inside the +n side, beyond it, inside the -n side, beyond it; the nearest pixels
    # (truncating x + 0.5 is rounding wherever it is not clipped to the window anyway).
    smp, top = _scan.side_samples(
        window, float(c[0]), float(c[1]), float(L), float(W), float(u[0]), float(u[1]),
        _CLIP_ALONG, _CLIP_NEAR,
    )  # fmt: skip
    if top < _CLIP_LEVEL:
        return color  # nothing clipped near the sides (most frames)
    share = (smp.reshape(3, 4, 3, 3) >= _CLIP_LEVEL).mean(axis=(0, 2))  # (part, channel)
    clipped = (share >= _CLIP_SHARE).any(axis=0)
    if not clipped.any() or clipped.all():
        return color
    luma, chroma = _declipped(color, clipped)
    if chroma is not None:
        d = smp.reshape(3, 4, 3, 3).astype(np.float32)
        d = (d[:, 0::2] - d[:, 1::2]).reshape(-1, 3).mean(axis=0)  # inside minus beside, (3,)
        if abs(float(d @ chroma)) >= _CLIP_CHROMA_KEEP * abs(float(d @ color.w)):
            return dataclasses.replace(color, w_side=luma, w=chroma)
    return dataclasses.replace(color, w_side=luma)


_DECLIPPED: dict[tuple[bytes, bytes, bytes], tuple[np.ndarray, np.ndarray | None]] = {}


def _declipped(color: BandColor, clipped: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`side_color`'s weights without the channels ``clipped`` (3,) bool: the luma's,
    scaled to the same sum, and the chroma score's, scaled to the same length (None when
    nothing of it is left). Worked out once per colour and set of channels."""
    key = (color.w_side.tobytes(), color.w.tobytes(), clipped.tobytes())
    if key not in _DECLIPPED:
        luma = np.where(clipped, 0.0, color.w_side)
        luma *= float(color.w_side.sum()) / float(luma.sum())
        chroma = np.where(clipped, 0.0, color.w)
        norm = float(np.linalg.norm(chroma))
        _DECLIPPED[key] = (
            luma,
            chroma * (float(np.linalg.norm(color.w)) / norm) if norm > 0.0 else None,
        )
    return _DECLIPPED[key]


def scan_edges(
    window: np.ndarray,
    c: np.ndarray,
    L: float,
    W: float,
    u: np.ndarray,
    color: BandColor,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
    w_end: np.ndarray | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The scan-line edge search (compiled kernel): the side edge points (+n side, -n side),
    the end edge points (distal, proximal), window pixels, and which end points are clear of
    the corners' blur, as :func:`scan_edges_numpy`."""
    side, side_ok, end, end_ok, end_core = _scan_raw(
        window, c, L, W, u, color, mask, mask_origin, w_end
    )
    return (
        [side[0][side_ok[0]], side[1][side_ok[1]]],
        [end[0][end_ok[0]], end[1][end_ok[1]]],
        [end_core[0][end_ok[0]], end_core[1][end_ok[1]]],
    )


def _scan_raw(
    window: np.ndarray,
    c: np.ndarray,
    L: float,
    W: float,
    u: np.ndarray,
    color: BandColor,
    mask: np.ndarray | None,
    mask_origin: tuple[float, float],
    w_end: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The compiled :func:`~lapsight.detection._scan.scan_edges` as it returns: every scan
    line's point and whether it was kept (sides, ends) and which end points are clear of the
    corners' blur; :func:`scan_edges` keeps the kept, ``measure_band`` packs them."""
    return _scan.scan_edges(
        window,
        float(c[0]),
        float(c[1]),
        float(L),
        float(W),
        float(u[0]),
        float(u[1]),
        color.w_side,
        color.w,
        color.w_end if w_end is None else w_end,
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


def scan_edges_numpy(
    window: np.ndarray,
    c: np.ndarray,
    L: float,
    W: float,
    u: np.ndarray,
    color: BandColor,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
    w_end: np.ndarray | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The scan-line edge search in numpy: the reference of the compiled
    :func:`lapsight.detection._scan.scan_edges` (the tests hold them together). Returns the side
    edge points (+n side, -n side) and the end edge points (distal, proximal), window pixels,
    and per end which of its points are clear of the corners' blur (bool).

    ``mask``: the band's colour mask (uint8), its pixel (0, 0) at window pixel ``mask_origin``
    (x, y). With it, each end column's edge is looked for from ``_scan.END_SLACK_PX`` inside
    the column's outermost run of band colour outward: a thread wound over the band, or its
    strand across it, makes steps inside the band as strong as the end's own; past the thread
    the band's colour goes on to its true end. Without it, the strongest step of the column.

    ``w_end`` (3,): the end columns' profile weights on B, G, R (:func:`end_weights`); None,
    the colour's fixed ``w_end``."""
    if w_end is None:
        w_end = color.w_end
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
    samples, samples_lin = _sample(
        window, np.concatenate([rows.reshape(-1, 2), cols.reshape(-1, 2), cols_p.reshape(-1, 2)])
    )
    profiles = []  # the 8-bit sRGB profiles, then the same in linear light
    for smp in (samples, samples_lin):
        side_smp = smp[: R * S].reshape(R, S, 3)
        ends = (smp[R * S :] @ w_end).reshape(2 * _END_COLS, T)
        profiles.append((side_smp @ color.w_side, side_smp @ color.w, ends))
    # The end columns' linear luma and chroma: the side rows' own profiles' blur.
    ends_p = [(samples_lin[R * S :] @ w).reshape(2 * _END_COLS, T) for w in (color.w_side, color.w)]
    # Every walk starts inside the band and goes out: the side rows toward +n and -n, in luma
    # and in chroma, then the end columns; padded to one width and searched in one call.
    # The mask's rectangle puts each side edge W / 2 from the centre line, within ~1 px.
    slack = min(3.0, max(1.5, 0.2 * W))
    near = (int((W / 2 - slack) / _STEP), int((W / 2 + slack) / _STEP) + 1)
    width = max(k + 1, T)
    walks = np.empty((2, 4 * R + 2 * _END_COLS, width), np.float32)
    for walk, (luma, chroma, ends) in zip(walks, profiles, strict=True):
        for j, w in enumerate((luma[:, k:], luma[:, k::-1], chroma[:, k:], chroma[:, k::-1])):
            walk[j * R : (j + 1) * R, : k + 1] = w
            walk[j * R : (j + 1) * R, k + 1 :] = w[:, -1:]
        walk[4 * R :, :T] = ends
        walk[4 * R :, T:] = ends[:, -1:]
    lo = np.zeros(walks.shape[1], np.intp)
    hi = np.full(walks.shape[1], T, np.intp)
    length = np.full(walks.shape[1], T, np.intp)
    lo[: 4 * R], hi[: 4 * R], length[: 4 * R] = near[0], near[1], k + 1
    end_seen = np.ones(2 * _END_COLS, bool)
    if mask is not None:
        pts = np.concatenate([cols.reshape(-1, 2), cols_p.reshape(-1, 2)])
        mj = np.floor(pts[:, 0] - mask_origin[0] + 0.5).astype(np.intp)
        mi = np.floor(pts[:, 1] - mask_origin[1] + 0.5).astype(np.intp)
        inside = (mi >= 0) & (mi < mask.shape[0]) & (mj >= 0) & (mj < mask.shape[1])
        on: np.ndarray = np.zeros(len(pts), bool)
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
    idx, ok, contrast, lin_in, lin_out, idx_s = _crossings(walks[0], walks[1], lo, hi, length)
    # Luma (full resolution in a JPEG stream) where its step is clear; the chroma score where it
    # is not (a band next to its own shadow on the pad has little luma contrast).
    # A shadow on the pad right beside the band puts a luma step (the shadow's far edge) near
    # the band's own: where luma and chroma disagree by over a pixel, chroma is right.
    ok[2 * R : 4 * R] &= idx_s[2 * R : 4 * R] >= 0.0  # chroma needs its 8-bit crossing too
    agree = ~ok[2 * R : 4 * R] | (np.abs(idx_s[: 2 * R] - idx_s[2 * R : 4 * R]) <= 1.0 / _STEP)
    use_luma = ok[: 2 * R] & (contrast[: 2 * R] >= _LUMA_CLEAR) & agree
    # Chroma's crossing in linear light, unless it strays from its 8-bit one (JPEG subsamples
    # chroma in gamma-encoded values): _scan.CHROMA_STRAY_PX.
    ic, sc = idx[2 * R : 4 * R], idx_s[2 * R : 4 * R]
    ic = np.where(np.abs(ic - sc) > _scan.CHROMA_STRAY_PX / _STEP, sc, ic)
    edge = np.where(use_luma, idx[: 2 * R], ic) * _STEP
    valid = use_luma | ok[2 * R : 4 * R]
    t_cross = t_in[0] + idx[4 * R :] * _STEP
    ok_end = ok[4 * R :] & end_seen
    core = ok_end.copy()  # and clear of the corners' blur
    # The blur, from the ends' steps (band to shaft: the same shading on both sides of them).
    central = np.tile(np.abs(_END_X) <= _scan.SIGMA_COLUMNS, 2) & ok_end
    ratios = [
        r
        for r in (
            _slope_ratio(walks[1, 4 * R + i, :T], idx[4 * R + i], lin_in[4 * R + i],
                         lin_out[4 * R + i])
            for i in np.flatnonzero(central)
        )
        if r > 0
    ]  # fmt: skip
    if ratios:
        sigma = _blur_sigma(_median(np.array(ratios)))
        # The side rows' own profiles' blur, on the same steps (in a JPEG stream the chroma is
        # at half resolution: blurred more than luma); the end profile's where too faint.
        k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
        sig_p = [sigma, sigma]
        for p_i, prof in enumerate(ends_p):
            rs = []
            for i in np.flatnonzero(central):
                c_i = math.floor(idx[4 * R + i] + 0.5)
                pi = prof[i, np.maximum(c_i - np.arange(k0, k1 + 1), 0)].mean()
                po = prof[i, np.minimum(c_i + np.arange(k0, k1 + 1), T - 1)].mean()
                if abs(pi - po) >= _scan.SIGMA_MIN_STEP:
                    r = _slope_ratio(prof[i], idx[4 * R + i], pi, po)
                    if r > 0:
                        rs.append(r)
            if rs:
                sig_p[p_i] = _blur_sigma(_median(np.array(rs)))
        v_in = np.where(use_luma, lin_in[: 2 * R], lin_in[2 * R : 4 * R])
        v_out = np.where(use_luma, lin_out[: 2 * R], lin_out[2 * R : 4 * R])
        lin = [profiles[1][0], profiles[1][1]]  # linear luma, chroma (R, S)
        edge = _shading_corrected(lin, offs, edge.reshape(2, R), valid.reshape(2, R),
                                  use_luma.reshape(2, R), v_in.reshape(2, R),
                                  v_out.reshape(2, R), sig_p).ravel()  # fmt: skip
        # The ends' corrections take the lesser of the end profile's blur and luma's: in a JPEG
        # stream the end profile's chroma, at half resolution, looks blurred where the geometry
        # of the corners and the arc is that of the sharper luma.
        sig_e = min(sigma, sig_p[0])
        # An end column this near a side edge sees the blurred corner, where the band reaches
        # further out beside it: its crossing lies outward. It helps find which way the end
        # bulges, but only the columns clear of it place the end.
        for side, on_side in ((0, xs >= 0.0), (1, xs < 0.0)):
            sel = valid[side * R : (side + 1) * R]
            if sel.any():
                edge_s = _median(edge[side * R : (side + 1) * R][sel])
                near_corner = on_side & (edge_s - np.abs(xs) < _scan.CORNER_CLEAR * sig_e)
                core &= ~np.tile(near_corner, 2)
        t_cross = t_cross.copy()
        for e in range(2):
            sel = slice(e * _END_COLS, (e + 1) * _END_COLS)
            t_cross[sel] = _arc_blur_corrected(t_cross[sel], core[sel], xs, sig_e)
    side_pts = [
        c + ts[valid[:R], None] * u + edge[:R][valid[:R], None] * n,
        c + ts[valid[R:], None] * u - edge[R:][valid[R:], None] * n,
    ]
    end_pts, end_core = [], []
    for e, sgn in enumerate((1.0, -1.0)):  # distal (+u), then proximal
        sel = slice(e * _END_COLS, (e + 1) * _END_COLS)
        o = ok_end[sel]
        end_pts.append(c + xs[o, None] * n + sgn * t_cross[sel][o, None] * u)
        end_core.append(core[sel][o])
    return side_pts, end_pts, end_core


def fit_corners_numpy(
    f_pos: np.ndarray,
    f_neg: np.ndarray,
    f_dist: np.ndarray,
    f_prox: np.ndarray,
    hint: np.ndarray,
    aspect: float,
    f: float,
    core: tuple[np.ndarray, np.ndarray] | None = None,
    inner: float = 1.0,
    tip_sign: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The side lines and end fits in numpy, on local-view points: the reference of the compiled
    :func:`lapsight.detection._scan.fit_corners`. ``hint`` (2,): the distal direction; ``core``:
    per end, which points are clear of the corners' blur (default all), the only ones the fit
    with the band's shape takes; ``inner``: the shaft's diameter over the band's, ``tip_sign``
    which end is the farther (:func:`_fit_ends`). Returns the corners (4, 2) (NaN rows for an
    end not found), the ends found (2,), each end's arc apex (2, 2) and the free fits' cos psi
    (:func:`_fit_ends`; NaN: no end fitted)."""
    line_pos, line_neg = _fit_line(f_pos), _fit_line(f_neg)
    # A side with too few clear edge points (noise, a shadow, the pad's edge behind it) borrows
    # the other side's direction: the two silhouettes are nearly parallel over a band's length.
    if line_pos is None and line_neg is not None and len(f_pos):
        line_pos = (np.median(f_pos, axis=0), line_neg[1])
    elif line_neg is None and line_pos is not None and len(f_neg):
        line_neg = (np.median(f_neg, axis=0), line_pos[1])
    corners_loc = np.full((4, 2), np.nan)
    apex_loc = np.full((2, 2), np.nan)
    found = np.zeros(2, bool)
    bulge = math.nan
    if line_pos is not None and line_neg is not None:
        d_pos, d_neg = line_pos[1], line_neg[1]
        axis_f = d_pos if d_pos @ d_neg > 0 else -d_pos
        axis_f = axis_f + (d_neg if d_neg @ axis_f > 0 else -d_neg)
        axis_f /= np.linalg.norm(axis_f)
        # Orient along the raw-image distal direction (the local view keeps it locally).
        if axis_f @ hint < 0:
            axis_f = -axis_f
        if core is None:
            core = (np.ones(len(f_dist), bool), np.ones(len(f_prox), bool))
        fitted, apexes, bulge = _fit_ends(
            f_dist, f_prox, line_pos, line_neg, axis_f, aspect, f, core, inner, tip_sign
        )
        for k, apex in enumerate(apexes):
            if apex is not None:
                apex_loc[k] = apex
        for k, ends in enumerate(fitted):
            if ends is not None:
                found[k] = True
                p_pos, p_neg = ends
                if k == 0:
                    corners_loc[0], corners_loc[1] = p_pos, p_neg
                else:
                    corners_loc[3], corners_loc[2] = p_pos, p_neg
    return corners_loc, found, apex_loc, bulge


def measure_band(
    window: np.ndarray,
    origin: tuple[int, int],
    hull: HullResult,
    color: BandColor,
    camera: CameraModel,
    toward_proximal: np.ndarray | None,
    aspect: float = 0.25,
    mask: np.ndarray | None = None,
    mask_origin: tuple[float, float] = (0.0, 0.0),
    inner: float = 1.0,
    tip_sign: float = 0.0,
) -> BandMeasurement | None:
    """Sub-pixel corners of the band regrouped as ``hull`` in ``window`` (a BGR view whose top-left
    pixel is ``origin`` (x, y) in the image). ``toward_proximal`` (2,): a raw-image direction from
    the band toward its trocar (which end is distal); None keeps the rectangle's orientation.
    ``aspect``: the band's diameter over its length (from the rig). ``mask``: the colour mask
    the hull came from, its pixel (0, 0) at window pixel ``mask_origin`` (x, y): the ends are
    then looked for at the band colour's outermost reach (:func:`scan_edges_numpy`).
    ``inner``: the shaft's diameter over the band's (tape over the shaft; :func:`_fit_ends`).
    ``tip_sign``: +1 if the tip end is known to be the farther from the camera (from the 3D),
    -1 the nearer, 0 unknown (the ends' own bulge then says)."""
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
    centre = np.array([cx, cy])
    w_end = end_weights(window, centre, L, W, u, color)
    sides = side_color(window, centre, L, W, u, color)
    side, side_ok, end, end_ok, end_core = _scan_raw(
        window, centre, L, W, u, sides, split, mask_origin, w_end
    )

    # --- flatten the candidate points only, fit, select the corners -------------------------
    # The points kept, in image pixels: the +n side's, the -n side's, the distal end's, then
    # the proximal end's (counts), and which end points are clear of the corners' blur.
    allpts, counts, core_d, core_p = _scan.pack_edges(
        side, side_ok, end, end_ok, end_core, float(ox), float(oy)
    )
    if len(allpts) == 0:
        return None
    # A local pinhole view centred on the band (the flattened image rotated so the band is on
    # the axis): lines stay lines and conics conics, and its scale is the same in every
    # direction, which the band-shape prior of _fit_ends needs (20 degrees off axis, a flattened
    # image stretches radially by 6 %). The view (_LocalView), the points into it, the fit
    # there, and the corners and the ends' apexes back: one compiled call (_scan.fit_band).
    flat = camera.flatten(allpts)
    corners_flat, found, apex_flat, ok, normalised, bulge = _scan.fit_band(
        flat, int(counts[0]), int(counts[1]), int(counts[2]), core_d, core_p, camera.K,
        camera.K_inv, float(u[0]), float(u[1]), float(aspect), _MIN_POINTS, float(inner),
        float(tip_sign), float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
        float(camera.skew),
    )  # fmt: skip
    corners_px = np.full((4, 2), np.nan)
    if ok.any():
        corners_px[ok] = camera.distort_normalised(normalised[ok])  # (camera.unflatten's)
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
        apex_flat=apex_flat,
        bulge_cos=float(bulge),
    )


@dataclass(frozen=True, slots=True)
class _LocalView:
    """A virtual pinhole camera with the real one's centre and focal length ``f``, rotated by
    ``R`` (3, 3) so that its axis passes through a chosen image point: the numpy reference of
    the view :func:`lapsight.detection._scan.fit_band` fits a band in (the tests hold the two
    together)."""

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
    core: tuple[np.ndarray, np.ndarray],
    inner: float = 1.0,
    tip_sign: float = 0.0,
) -> tuple[list[tuple[np.ndarray, np.ndarray] | None], list[np.ndarray | None], float]:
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
    y0, k refitted, twice, on the points flagged in ``core`` (per end: clear of the corners'
    blur; all if fewer than two). Returns [(corner on +n, corner on -n) or None], distal then
    proximal, and each end's apex (2,) or None: the fitted arc's point at x = 0, midway between
    the side lines, which rests on the end's central points and not on the fixed bulge (the 3D
    models it from its own pose: :func:`lapsight.pose._pivot.band_apex`). ``tip_sign`` (+1 /
    -1, 0 unknown): whether the tip end is the farther from the camera, from the 3D pose; it
    decides b's sign where the ends' own bulge would. Returned third: cos psi as the free fits'
    bulges say it, whatever ``tip_sign`` (b_e = (w_e / 2) cos psi over the ends fitted, least
    squares: 2 sum b_e w_e / sum w_e^2; NaN: no end fitted), which the 3D checks its pose
    against.

    Tape over the shaft (``inner`` = the shaft's diameter over the band's, below 1) leaves an
    annular face at each end of the band, and the camera sees one of them: the distal one when
    the tip end is the nearer (b < 0 there), else the proximal one. There the band's colour
    ends where the shaft emerges from the face, and the shaft, nearer the camera than the face,
    hides its inner part: across the middle the boundary is the near half of the shaft's
    circle, y = y0 + k x + b sqrt(inner^2 - x^2) (the rim's ellipse scaled by ``inner`` about
    the end's centre), and the rim (where the corners are) shows only beyond |x| = inner, where
    the end's scan lines do not reach (``_END_X``). Fitted with the rim's arc instead, that end
    comes out (1 - inner) b too far out along the band (0.3 mm of tape on a 5 mm shaft at
    1280x720: the band 0.7-0.9 px too long, ``tests/test_edges.py``)."""
    # Lines and axis as plain floats: this runs per band per frame on a handful of points, where
    # numpy's per-call overhead on 2-vectors would dominate.
    p1x, p1y = (float(v) for v in line_pos[0])
    d1x, d1y = (float(v) for v in line_pos[1])
    p2x, p2y = (float(v) for v in line_neg[0])
    d2x, d2y = (float(v) for v in line_neg[1])
    ax, ay = float(axis[0]), float(axis[1])
    ends: list = []
    fits: list = []
    q_mid = [1.0, 1.0]  # the arc's sqrt term at x = 0: 1, or inner at a seen face
    for pts, cor in zip((f_dist, f_prox), core, strict=True):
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
            x, sq, y, cor = x[keep], sq[keep], y[keep], cor[keep]
            coef = _lsq3(x, sq, y)
        if cor.sum() >= 2:
            x, sq, y = x[cor], sq[cor], y[cor]
        ends.append((x, sq, _median(width), y))
        fits.append(coef)

    b_num = sum(c[2] * e[2] for c, e in zip(fits, ends, strict=True) if c is not None)
    b_den = sum(e[2] * e[2] for e in ends if e is not None)
    bulge = 2.0 * b_num / b_den if b_den > 1e-12 else math.nan

    def corner(px: float, py: float, dx: float, dy: float, y_end: float) -> tuple[float, float]:
        t = (y_end - (px * ax + py * ay)) / (dx * ax + dy * ay)
        return px + t * dx, py + t * dy

    if fits[0] is not None and fits[1] is not None:
        # b > 0 (bulging toward the tip) when the tip end is the farther: psi < 90 degrees.
        # The 3D knows it (tip_sign); else the ends' own bulge, which a blurred or taped end
        # can tip the wrong way, and then each end moves by about 2 b along the band.
        farther_tip = (
            tip_sign > 0
            if tip_sign != 0
            else (fits[0][2] * ends[0][2] + fits[1][2] * ends[1][2]) >= 0
        )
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
            shift = []
            psis = (psi - delta / 2, psi + delta / 2)
            for e, ((x, sq, w, y), psi_e) in enumerate(zip(ends, psis, strict=True)):
                b = 0.5 * w * math.cos(psi_e)
                # The corners are E +- r n (docs/formats.md), not the arc's tangent points with
                # the side lines: seen from the camera those lie further along the band's axis,
                # by (w/2)^2 / f cot(psi) (the tangent circle through E's ray is r^2 / |E - C|
                # nearer the camera).
                shift.append(
                    (0.5 * w) ** 2 / f * math.cos(psi_e) / max(math.sin(psi_e), _scan.SIN_PSI_MIN)
                )
                q_mid[e] = 1.0
                if inner < 1.0 and (b > 0.0) == (e == 1):  # the face seen
                    sq = np.sqrt(np.maximum(inner * inner - x * x, 0.0))
                    q_mid[e] = inner
                # y - b sqrt(1 - x^2) = y0 + k x: a straight-line regression.
                yy = y - b * sq
                n = len(x)
                sx, sy = float(x.sum()), float(yy.sum())
                vxx = float(x @ x) - sx * sx / n
                k = (float(x @ yy) - sx * sy / n) / vxx if vxx > 1e-12 else 0.0
                new.append(((sy - k * sx) / n, k, b))
            fits = new
    apexes: list[np.ndarray | None] = []
    for fit, qm in zip(fits, q_mid, strict=True):
        if fit is None or abs(d1x * ax + d1y * ay) < 1e-6 or abs(d2x * ax + d2y * ay) < 1e-6:
            apexes.append(None)
            continue
        ya = fit[0] + fit[2] * qm
        a1, a2 = corner(p1x, p1y, d1x, d1y, ya), corner(p2x, p2y, d2x, d2y, ya)
        apexes.append(np.array([0.5 * (a1[0] + a2[0]), 0.5 * (a1[1] + a2[1])]))
    if fits[0] is not None and fits[1] is not None:
        fits = [(y0 - sh, k, b) for (y0, k, b), sh in zip(fits, shift, strict=True)]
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
    return out, apexes, bulge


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
