"""Compiled scan-line kernel of :func:`lapsight.detection.corners.measure_band`.

The edge search samples ~1000 points along ~70 short scan lines per band per frame. In numpy it
costs a few dozen array operations whose per-call overhead, not the arithmetic, dominates; the
same loops compiled with numba run about ten times faster. The numpy version
(:func:`lapsight.detection.corners.scan_edges_numpy`) stays as the reference the tests compare
this one with.
"""

from __future__ import annotations

import numpy as np
from numba import njit

END_SLACK_PX = 2.0
"""A split band's end column is searched from this many pixels inside its outermost run of band
colour (the colour mask's reach) outward: a thread wound over the band or its loose strand across
it makes steps inside the band as strong as the end's own."""
END_RUN_PX = 1.5
"""The band colour's reach along an end column: its outermost run this long (a lone pixel of
the colour in the metal beyond, JPEG noise, is not the band)."""


@njit(cache=True)
def _bilinear(img, x, y, out):
    """Bilinear sample of a uint8 (H, W, 3) image at (x, y), the border replicated."""
    H, W = img.shape[0], img.shape[1]
    x = min(max(x, 0.0), W - 1.0)
    y = min(max(y, 0.0), H - 1.0)
    x0, y0 = int(x), int(y)
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    for ch in range(3):
        top = img[y0, x0, ch] * (1.0 - fx) + img[y0, x1, ch] * fx
        bottom = img[y1, x0, ch] * (1.0 - fx) + img[y1, x1, ch] * fx
        out[ch] = top * (1.0 - fy) + bottom * fy


@njit(cache=True)
def _cross(walk, lo, hi, n, step, min_contrast):
    """One row of ``corners._crossings``: (sub-sample index, valid, contrast)."""
    k0 = round(1.5 / step)
    k1 = round(3.0 / step)
    best, i0 = -1.0, 1
    for i in range(max(lo - 1, 0), min(hi - 1, n - 2)):
        g = abs(walk[i + 2] - walk[i])
        if g > best:
            best, i0 = g, i + 1
    v_in, v_out = 0.0, 0.0
    for o in range(k0, k1 + 1):
        v_in += walk[max(i0 - o, 0)]
        v_out += walk[min(i0 + o, n - 1)]
    v_in /= k1 - k0 + 1
    v_out /= k1 - k0 + 1
    level = 0.5 * (v_in + v_out)
    sgn = 1.0 if v_in >= v_out else -1.0
    found, idx = False, 0.0
    for jj in range(2 * k0):
        a = min(max(i0 - k0 + jj, 0), n - 1)
        b = min(max(i0 - k0 + jj + 1, 0), n - 1)
        s0 = sgn * (walk[a] - level)
        s1 = sgn * (walk[b] - level)
        if s0 >= 0.0 and s1 < 0.0:
            frac = s0 / (s0 - s1) if s0 != s1 else 0.0
            idx = a + min(max(frac, 0.0), 1.0)
            found = True
            break
    contrast = abs(v_in - v_out)
    valid = found and contrast > min_contrast and k0 < i0 < n - k0
    return idx, valid, contrast


@njit(cache=True)
def scan_edges(
    img,
    cx,
    cy,
    L,
    W,
    ux,
    uy,
    w_side,
    w_chroma,
    w_end,
    side_t,
    end_x,
    step,
    min_contrast,
    luma_clear,
    mask,
    mask_x,
    mask_y,
    use_mask,
):
    """Side and end edge points of a band in window pixels: side_pts (2, R, 2) (the +n side,
    then the -n side), side_ok (2, R), end_pts (2, C, 2) (distal, then proximal), end_ok (2, C).
    The same scan lines, profiles and rules as the numpy reference. ``mask`` (uint8, its pixel
    (0, 0) at window pixel (mask_x, mask_y)), if ``use_mask``: the band's colour mask, which
    starts each end column's search next to its outermost run of band colour."""
    nx, ny = uy, -ux
    R, C = side_t.size, end_x.size
    k = int(np.ceil((W / 2 + 3.0 + 0.15 * W) / step))
    S = 2 * k + 1
    px = np.empty(3)
    luma = np.empty((R, S))
    chroma = np.empty((R, S))
    for r in range(R):
        t = side_t[r] * L
        for j in range(S):
            o = (j - k) * step
            _bilinear(img, cx + t * ux + o * nx, cy + t * uy + o * ny, px)
            luma[r, j] = px[0] * w_side[0] + px[1] * w_side[1] + px[2] * w_side[2]
            chroma[r, j] = px[0] * w_chroma[0] + px[1] * w_chroma[1] + px[2] * w_chroma[2]
    slack = min(3.0, max(1.5, 0.2 * W))
    lo = int((W / 2 - slack) / step)
    hi = int((W / 2 + slack) / step) + 1
    side_pts = np.empty((2, R, 2))
    side_ok = np.zeros((2, R), np.bool_)
    walk = np.empty(k + 1)
    for side in range(2):
        sgn = 1.0 if side == 0 else -1.0
        for r in range(R):
            for j in range(k + 1):
                walk[j] = luma[r, k + j] if side == 0 else luma[r, k - j]
            il, okl, cl = _cross(walk, lo, hi, k + 1, step, min_contrast)
            for j in range(k + 1):
                walk[j] = chroma[r, k + j] if side == 0 else chroma[r, k - j]
            ic, okc, _cc = _cross(walk, lo, hi, k + 1, step, min_contrast)
            agree = (not okc) or abs(il - ic) <= 1.0 / step
            use_luma = okl and cl >= luma_clear and agree
            e = (il if use_luma else ic) * step
            t = side_t[r] * L
            side_pts[side, r, 0] = cx + t * ux + sgn * e * nx
            side_pts[side, r, 1] = cy + t * uy + sgn * e * ny
            side_ok[side, r] = use_luma or okc
    reach = 0.8 * W + 2.0
    t0 = max(L / 2 - reach, 0.0)
    T = int(np.ceil((L / 2 + 4.0 + 1e-9 - t0) / step))
    end_pts = np.empty((2, C, 2))
    end_ok = np.zeros((2, C), np.bool_)
    walk_t = np.empty(T)
    MH, MW = mask.shape[0], mask.shape[1]
    near_end = int(END_SLACK_PX / step + 0.5)
    run = max(int(END_RUN_PX / step + 0.5), 1)
    on_t = np.zeros(T, np.bool_)
    for e in range(2):
        sgn = 1.0 if e == 0 else -1.0
        for ci in range(C):
            xo = end_x[ci] * (W / 2)
            for j in range(T):
                t = t0 + j * step
                x, y = cx + xo * nx + sgn * t * ux, cy + xo * ny + sgn * t * uy
                _bilinear(img, x, y, px)
                walk_t[j] = px[0] * w_end[0] + px[1] * w_end[1] + px[2] * w_end[2]
                if use_mask:
                    mi, mj = int(np.floor(y - mask_y + 0.5)), int(np.floor(x - mask_x + 0.5))
                    on_t[j] = 0 <= mi < MH and 0 <= mj < MW and mask[mi, mj] != 0
            if use_mask:
                # The outermost run of END_RUN_PX of band colour (a lone pixel is noise).
                outer, count = -1, 0
                for j in range(T - 1, -1, -1):
                    count = count + 1 if on_t[j] else 0
                    if count == run:
                        outer = j + run - 1
                        break
                if outer < 0:
                    end_ok[e, ci] = False
                    end_pts[e, ci, 0] = end_pts[e, ci, 1] = 0.0
                    continue
                lo_e, hi_e = max(outer - near_end, 0), T
            else:
                lo_e, hi_e = 0, T
            i, ok, _c = _cross(walk_t, lo_e, hi_e, T, step, min_contrast)
            tc = t0 + i * step
            end_pts[e, ci, 0] = cx + xo * nx + sgn * tc * ux
            end_pts[e, ci, 1] = cy + xo * ny + sgn * tc * uy
            end_ok[e, ci] = ok
    return side_pts, side_ok, end_pts, end_ok


@njit(cache=True)
def _upper_median(a):
    """The element at n // 2 of the sorted values (the numpy reference's ``_median``)."""
    return np.sort(a)[a.size // 2]


@njit(cache=True)
def _fit_line(pts, min_points):
    """Total-least-squares line with one outlier pass: (px, py, dx, dy, ok)."""
    n = pts.shape[0]
    if n < min_points:
        return 0.0, 0.0, 1.0, 0.0, False
    keep = np.ones(n, np.bool_)
    px = py = dx = dy = 0.0
    for _ in range(2):
        m = 0
        sx = sy = 0.0
        for i in range(n):
            if keep[i]:
                sx += pts[i, 0]
                sy += pts[i, 1]
                m += 1
        px, py = sx / m, sy / m
        sxx = syy = sxy = 0.0
        for i in range(n):
            if keep[i]:
                qx, qy = pts[i, 0] - px, pts[i, 1] - py
                sxx += qx * qx
                syy += qy * qy
                sxy += qx * qy
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        dx, dy = np.cos(ang), np.sin(ang)
        res = np.empty(m)
        idx = np.empty(m, np.int64)
        j = 0
        for i in range(n):
            if keep[i]:
                res[j] = abs((pts[i, 0] - px) * -dy + (pts[i, 1] - py) * dx)
                idx[j] = i
                j += 1
        limit = max(3.0 * _upper_median(res), 0.5)
        drop = 0
        for j in range(m):
            if res[j] > limit:
                drop += 1
        if drop == 0 or m - drop < min_points:
            break
        for j in range(m):
            if res[j] > limit:
                keep[idx[j]] = False
    return px, py, dx, dy, True


@njit(cache=True)
def _lsq3(x, q, y):
    """y = c0 + c1 x + c2 q by the normal equations (Cramer's rule)."""
    n = x.size
    a00 = float(n)
    a01 = x.sum()
    a02 = q.sum()
    a11 = (x * x).sum()
    a12 = (x * q).sum()
    a22 = (q * q).sum()
    b0, b1, b2 = y.sum(), (x * y).sum(), (q * y).sum()
    c00 = a11 * a22 - a12 * a12
    c01 = a01 * a22 - a12 * a02
    c02 = a01 * a12 - a11 * a02
    d = a00 * c00 - a01 * c01 + a02 * c02
    if abs(d) < 1e-12:
        d = 1e-12
    x0 = (b0 * c00 - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / d
    x1 = (a00 * (b1 * a22 - a12 * b2) - b0 * c01 + a02 * (a01 * b2 - b1 * a02)) / d
    x2 = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * c02) / d
    return x0, x1, x2


@njit(cache=True)
def fit_corners(f_pos, f_neg, f_dist, f_prox, hint_x, hint_y, aspect, f, min_points):
    """The side lines and the end fits of ``corners.measure_band`` (local-view pixels): the
    corners (4, 2) (NaN rows for an end not found) and which ends were found (2,)."""
    corners = np.full((4, 2), np.nan)
    found = np.zeros(2, np.bool_)
    p1x, p1y, d1x, d1y, ok1 = _fit_line(f_pos, min_points)
    p2x, p2y, d2x, d2y, ok2 = _fit_line(f_neg, min_points)
    # A side with too few points borrows the other side's direction.
    if not ok1 and ok2 and f_pos.shape[0] > 0:
        p1x, p1y, d1x, d1y, ok1 = (np.median(f_pos[:, 0]), np.median(f_pos[:, 1]), d2x, d2y, True)
    elif not ok2 and ok1 and f_neg.shape[0] > 0:
        p2x, p2y, d2x, d2y, ok2 = (np.median(f_neg[:, 0]), np.median(f_neg[:, 1]), d1x, d1y, True)
    if not (ok1 and ok2):
        return corners, found
    if d1x * d2x + d1y * d2y > 0:
        ax, ay = d1x + d2x, d1y + d2y
    else:
        ax, ay = d1x - d2x, d1y - d2y
    norm = np.sqrt(ax * ax + ay * ay)
    if norm < 1e-12:
        return corners, found
    ax, ay = ax / norm, ay / norm
    if ax * hint_x + ay * hint_y < 0:
        ax, ay = -ax, -ay
    fits = np.zeros((2, 3))
    have = np.zeros(2, np.bool_)
    width_med = np.zeros(2)
    xs = []
    qs = []
    ys = []
    for e in range(2):
        pts = f_dist if e == 0 else f_prox
        n = pts.shape[0]
        x = np.empty(n)
        q = np.empty(n)
        y = np.empty(n)
        w = np.empty(n)
        for i in range(n):
            X, Y = pts[i, 0], pts[i, 1]
            dist1 = abs((X - p1x) * -d1y + (Y - p1y) * d1x)
            dist2 = abs((X - p2x) * -d2y + (Y - p2y) * d2x)
            w[i] = dist1 + dist2
            x[i] = (dist2 - dist1) / max(w[i], 1e-9)
            q[i] = np.sqrt(max(1.0 - x[i] * x[i], 0.0))
            y[i] = X * ax + Y * ay
        if n >= min_points + 1:
            c0, c1, c2 = _lsq3(x, q, y)
            res = np.abs(c0 + c1 * x + c2 * q - y)
            keep = res <= max(3.0 * _upper_median(res), 0.4)
            if keep.sum() < n and keep.sum() > 3:
                x, q, y = x[keep], q[keep], y[keep]
                c0, c1, c2 = _lsq3(x, q, y)
            fits[e, 0], fits[e, 1], fits[e, 2] = c0, c1, c2
            have[e] = True
            width_med[e] = _upper_median(w)
        xs.append(x)
        qs.append(q)
        ys.append(y)
    den1 = d1x * ax + d1y * ay
    den2 = d2x * ax + d2y * ay
    if abs(den1) < 1e-6 or abs(den2) < 1e-6:
        return corners, found  # (numba raises on a division by zero where numpy gives inf)
    if have[0] and have[1] and 0.5 * (width_med[0] + width_med[1]) > 1e-9:
        farther_tip = (fits[0, 2] * width_med[0] + fits[1, 2] * width_med[1]) >= 0
        w_mean = 0.5 * (width_med[0] + width_med[1])
        mids = np.zeros((2, 3))
        for e in range(2):
            y0, k = fits[e, 0], fits[e, 1]
            t1 = (y0 + k - (p1x * ax + p1y * ay)) / den1
            t2 = (y0 - k - (p2x * ax + p2y * ay)) / den2
            mids[e, 0] = 0.5 * (p1x + t1 * d1x + p2x + t2 * d2x)
            mids[e, 1] = 0.5 * (p1y + t1 * d1y + p2y + t2 * d2y)
            mids[e, 2] = f
        cosd = (mids[0, 0] * mids[1, 0] + mids[0, 1] * mids[1, 1] + mids[0, 2] * mids[1, 2]) / (
            np.sqrt((mids[0] ** 2).sum()) * np.sqrt((mids[1] ** 2).sum())
        )
        delta = np.arccos(min(1.0, max(-1.0, cosd)))
        for _ in range(2):
            L = fits[0, 0] - fits[1, 0]
            psi = np.arcsin(min(abs(L) / w_mean * aspect, 1.0))
            if not farther_tip:
                psi = np.pi - psi
            new = np.zeros((2, 3))
            for e in range(2):
                psi_e = psi - delta / 2 if e == 0 else psi + delta / 2
                b = 0.5 * width_med[e] * np.cos(psi_e)
                x, q, y = xs[e], qs[e], ys[e]
                yy = y - b * q
                n = x.size
                sx, sy = x.sum(), yy.sum()
                vxx = (x * x).sum() - sx * sx / n
                k = ((x * yy).sum() - sx * sy / n) / vxx if vxx > 1e-12 else 0.0
                new[e, 0], new[e, 1], new[e, 2] = (sy - k * sx) / n, k, b
            fits = new
    for e in range(2):
        if not have[e]:
            continue
        y0, k = fits[e, 0], fits[e, 1]
        t1 = (y0 + k - (p1x * ax + p1y * ay)) / den1
        t2 = (y0 - k - (p2x * ax + p2y * ay)) / den2
        i_pos, i_neg = (0, 1) if e == 0 else (3, 2)
        corners[i_pos, 0], corners[i_pos, 1] = p1x + t1 * d1x, p1y + t1 * d1y
        corners[i_neg, 0], corners[i_neg, 1] = p2x + t2 * d2x, p2y + t2 * d2y
        found[e] = True
    return corners, found


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, not on the first tracked frame."""
    img = np.zeros((32, 32, 3), np.uint8)
    w = np.ones(3)
    scan_edges(
        img,
        16.0,
        16.0,
        12.0,
        4.0,
        1.0,
        0.0,
        w,
        w,
        w,
        np.zeros(3),
        np.zeros(3),
        0.5,
        12.0,
        30.0,
        np.zeros((32, 32), np.uint8),
        0.0,
        0.0,
        True,
    )
    # A level band 40 px long and 10 px wide: sides along x, ends at x = +-20.
    t = np.linspace(-12.0, 12.0, 7)
    side_a = np.stack((t, np.full(7, 5.0)), axis=1)
    side_b = np.stack((t, np.full(7, -5.0)), axis=1)
    s = np.linspace(-4.0, 4.0, 7)
    end_a = np.stack((np.full(7, 20.0) + 0.1 * s * s, s), axis=1)
    end_b = np.stack((np.full(7, -20.0) + 0.1 * s * s, s), axis=1)
    fit_corners(side_a, side_b, end_a, end_b, 1.0, 0.0, 0.25, 900.0, 3)
    zeros = np.zeros((4, 2))
    fit_corners(zeros, zeros, zeros, zeros, 1.0, 0.0, 0.25, 900.0, 3)  # degenerate: no error
