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
):
    """Side and end edge points of a band in window pixels: side_pts (2, R, 2) (the +n side,
    then the -n side), side_ok (2, R), end_pts (2, C, 2) (distal, then proximal), end_ok (2, C).
    The same scan lines, profiles and rules as the numpy reference."""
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
    for e in range(2):
        sgn = 1.0 if e == 0 else -1.0
        for ci in range(C):
            xo = end_x[ci] * (W / 2)
            for j in range(T):
                t = t0 + j * step
                _bilinear(img, cx + xo * nx + sgn * t * ux, cy + xo * ny + sgn * t * uy, px)
                walk_t[j] = px[0] * w_end[0] + px[1] * w_end[1] + px[2] * w_end[2]
            i, ok, _c = _cross(walk_t, 0, T, T, step, min_contrast)
            tc = t0 + i * step
            end_pts[e, ci, 0] = cx + xo * nx + sgn * tc * ux
            end_pts[e, ci, 1] = cy + xo * ny + sgn * tc * uy
            end_ok[e, ci] = ok
    return side_pts, side_ok, end_pts, end_ok


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel now, not on the first tracked frame."""
    img = np.zeros((32, 32, 3), np.uint8)
    w = np.ones(3)
    scan_edges(
        img, 16.0, 16.0, 12.0, 4.0, 1.0, 0.0, w, w, w, np.zeros(3), np.zeros(3), 0.5, 12.0, 30.0
    )
