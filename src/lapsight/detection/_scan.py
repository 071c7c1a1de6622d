"""Compiled scan-line kernel of :func:`lapsight.detection.corners.measure_band`.

The edge search samples ~1500 points along ~70 short scan lines per band per frame, locates each
edge in linear light, measures the blur on the band's ends and corrects the side edges for the
band's shading (``shading_correction``), then fits the side lines and the ends. In numpy it
costs a few dozen array operations whose per-call overhead, not the arithmetic, dominates; the
same loops compiled with numba run about ten times faster. The numpy version
(:func:`lapsight.detection.corners.scan_edges_numpy`) stays as the reference the tests compare
this one with.
"""

from __future__ import annotations

import math

import numpy as np

from lapsight.kernels import kernels

#: numba's JIT, or the run kernels built ahead of time (:mod:`lapsight.kernels`).
_kernels = kernels("scan")
njit = _kernels.njit

SQRT2 = math.sqrt(2.0)

END_SLACK_PX = 2.0
"""A split band's end column is searched from this many pixels inside its outermost run of band
colour (the colour mask's reach) outward: a thread wound over the band or its loose strand across
it makes steps inside the band as strong as the end's own."""
SIGMA_COLUMNS = 0.5
"""The blur is measured on the end columns within this share of the half-width of the axis,
where they cross the end's arc nearly square."""
CORNER_CLEAR = 2.5
"""End columns nearer a side edge than this many blur sigmas are left out of the end's fit."""
SIGMA_MIN_STEP = 4.0
"""The step (linear levels, 0-255) a profile needs at the band's end for its own blur to be
measured there; with less, the side rows take the blur of the end's profile."""
CHROMA_STRAY_PX = 0.5
"""A side row's chroma crossing in linear light this far from its 8-bit one is not used: a JPEG
stream subsamples chroma in gamma-encoded values, where the linear-light crossing strays by up
to a pixel (measured); the blur moves the two apart by 0.35 px at most."""
SHADING_AGAIN_PX = 0.1
"""A shading correction this large is worked out again from the corrected edges."""
BLUR_STEPS = 14
"""Bisection steps of the numpy reference's blur over 0.15-4 px: to 0.0003 px."""
FINE = 2
"""Cells per sample of the grid on which :func:`shading_offset` blurs the model."""
SHADING_MAX_PX = 1.0
"""The largest correction of a side edge for the band's shading; beyond it the model is not
believed and the edge stays where the rule put it."""
SIN_PSI_MIN = 0.25
"""The corners' shift from the end arc's tangent points (``fit_corners``) grows as cot(psi), psi
the angle between the band's axis and the viewing ray: it is taken at psi no smaller than
asin(SIN_PSI_MIN) (a band seen nearly end-on)."""
END_RUN_PX = 1.5
"""The band colour's reach along an end column: its outermost run this long (a lone pixel of
the colour in the metal beyond, JPEG noise, is not the band)."""


GAMMA = 2.2
"""The camera's transfer curve, taken as a pure power law (the renderer's, and near sRGB's)."""
SRGB_TO_LINEAR = ((np.arange(256) / 255.0) ** GAMMA) * 255.0
"""8-bit sRGB level -> linear light on the same 0..255 scale, (256,) float64."""


@njit(cache=True)
def _bilinear(img, x, y, out, out_lin):
    """Bilinear sample of a uint8 (H, W, 3) image at (x, y), the border replicated: the 8-bit
    values into ``out`` (3,), and the pixels' linear-light values interpolated into ``out_lin``."""
    H, W = img.shape[0], img.shape[1]
    x = min(max(x, 0.0), W - 1.0)
    y = min(max(y, 0.0), H - 1.0)
    x0, y0 = int(x), int(y)
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    fx, fy = x - x0, y - y0
    w00, w01 = (1.0 - fx) * (1.0 - fy), fx * (1.0 - fy)
    w10, w11 = (1.0 - fx) * fy, fx * fy
    for ch in range(3):
        a, b = img[y0, x0, ch], img[y0, x1, ch]
        c, d = img[y1, x0, ch], img[y1, x1, ch]
        out[ch] = a * w00 + b * w01 + c * w10 + d * w11
        out_lin[ch] = (
            SRGB_TO_LINEAR[a] * w00
            + SRGB_TO_LINEAR[b] * w01
            + SRGB_TO_LINEAR[c] * w10
            + SRGB_TO_LINEAR[d] * w11
        )


@njit(cache=True)
def _cross_at(walk_lin, c, n, k0, k1):
    """The crossing of the linear-light profile nearest sample ``c``: the level halfway between
    its means 1.5-3 px inside and outside ``c``, searched for from ``c - k0`` to ``c + k0``.
    Returns (sub-sample index, found, inner level, outer level)."""
    v_in, v_out = 0.0, 0.0
    for o in range(k0, k1 + 1):
        v_in += walk_lin[max(c - o, 0)]
        v_out += walk_lin[min(c + o, n - 1)]
    v_in /= k1 - k0 + 1
    v_out /= k1 - k0 + 1
    level = 0.5 * (v_in + v_out)
    sgn = 1.0 if v_in >= v_out else -1.0
    for jj in range(2 * k0):
        a = min(max(c - k0 + jj, 0), n - 1)
        b = min(max(c - k0 + jj + 1, 0), n - 1)
        s0 = sgn * (walk_lin[a] - level)
        s1 = sgn * (walk_lin[b] - level)
        if s0 >= 0.0 and s1 < 0.0:
            frac = s0 / (s0 - s1) if s0 != s1 else 0.0
            return a + min(max(frac, 0.0), 1.0), True, v_in, v_out
    return 0.0, False, v_in, v_out


@njit(cache=True)
def _cross(walk, walk_lin, lo, hi, n, step, min_contrast):
    """One row of ``corners._crossings``: (sub-sample index, valid, contrast, the linear levels
    inside and outside the crossing, and the sRGB profile's own crossing (-1 if none), which picks
    between luma and chroma and places a chroma edge)."""
    k0 = round(1.5 / step)
    k1 = round(3.0 / step)
    best, i0 = -1.0, 1
    for i in range(max(lo - 1, 0), min(hi - 1, n - 2)):
        g = abs(walk[i + 2] - walk[i])
        if g > best:
            best, i0 = g, i + 1
    idx, found, v_in_l, v_out_l = _cross_at(walk_lin, i0, n, k0, k1)
    if found:
        idx2, found2, a_in, a_out = _cross_at(walk_lin, int(np.floor(idx + 0.5)), n, k0, k1)
        if found2:
            idx, v_in_l, v_out_l = idx2, a_in, a_out
    idx_s, found_s, v_in, v_out = _cross_at(walk, i0, n, k0, k1)
    contrast = abs(v_in - v_out)
    valid = found and contrast > min_contrast and k0 < i0 < n - k0
    return idx, valid, contrast, v_in_l, v_out_l, idx_s if found_s else -1.0


@njit(cache=True)
def _levels_at(walk, c, n, k0, k1):
    """A profile's means k0..k1 samples inside and outside sample ``c``: (inner, outer)."""
    v_in, v_out = 0.0, 0.0
    for o in range(k0, k1 + 1):
        v_in += walk[max(c - o, 0)]
        v_out += walk[min(c + o, n - 1)]
    return v_in / (k1 - k0 + 1), v_out / (k1 - k0 + 1)


@njit(cache=True)
def _slope_ratio(walk_lin, idx, n, v_in, v_out):
    """The steepest step of a linear-light profile about its crossing ``idx`` (the largest
    difference two samples apart, refined by a parabola) over the step between its levels."""
    c = int(np.floor(idx + 0.5))
    best, jb = -1.0, -1
    for j in range(max(c - 2, 1), min(c + 3, n - 1)):
        d = abs(walk_lin[j + 1] - walk_lin[j - 1])
        if d > best:
            best, jb = d, j
    dv = abs(v_in - v_out)
    if jb < 0 or dv <= 1e-9:
        return -1.0
    if 2 <= jb <= n - 3:
        dm = abs(walk_lin[jb] - walk_lin[jb - 2])
        dp = abs(walk_lin[jb + 2] - walk_lin[jb])
        curv = dm - 2.0 * best + dp
        if curv < 0.0:
            best -= 0.125 * (dp - dm) * (dp - dm) / curv
    return best / dv


def _blur_ratio(sig: float, step: float, k0: int, k1: int) -> float:
    """The two-sample slope ratio (:func:`_slope_ratio`) of a step blurred by a Gaussian of
    ``sig`` px: erf(step / (sig sqrt 2)) over what the levels' windows k0..k1 samples either
    side keep of the step (they see the blur's tails)."""
    leak = sum(0.5 * math.erfc(o * step / (sig * SQRT2)) for o in range(k0, k1 + 1))
    return math.erf(step / (sig * SQRT2)) / max(1.0 - 2.0 * leak / (k1 - k0 + 1), 1e-6)


BLUR_TABLE_PX = np.geomspace(0.15, 4.0, 512)
"""The blurs of the table :func:`blur_sigma` interpolates (for 0.5 px samples and the 1.5-3 px
windows of :func:`_cross`; relative error below 1e-4)."""
BLUR_TABLE_RATIO = np.array([_blur_ratio(s, 0.5, 3, 6) for s in BLUR_TABLE_PX])


@njit(cache=True)
def blur_sigma(ratio):
    """The Gaussian blur (px) of a step whose :func:`_slope_ratio` is ``ratio`` (the largest
    two-sample difference over the step between the levels 1.5-3 px either side), from the
    table of :func:`_blur_ratio` (its ratio falls as the blur grows), clamped to 0.15-4 px."""
    tab, sig = BLUR_TABLE_RATIO, BLUR_TABLE_PX
    n = tab.size
    if ratio >= tab[0]:
        return sig[0]
    if ratio <= tab[n - 1]:
        return sig[n - 1]
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if tab[mid] > ratio:
            lo = mid
        else:
            hi = mid
    f = (tab[lo] - ratio) / (tab[lo] - tab[hi])
    return sig[lo] + f * (sig[hi] - sig[lo])


@njit(cache=True)
def _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """The symmetric 3x3 system by Cramer's rule: (x0, x1, x2, ok)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a01 * a22 - a12 * a02
    c02 = a01 * a12 - a11 * a02
    d = a00 * c00 - a01 * c01 + a02 * c02
    if abs(d) < 1e-9 * max(a00 * a11 * a22, 1e-30):
        return 0.0, 0.0, 0.0, False
    x0 = (b0 * c00 - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / d
    x1 = (a00 * (b1 * a22 - a12 * b2) - b0 * c01 + a02 * (a01 * b2 - b1 * a02)) / d
    x2 = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * c02) / d
    return x0, x1, x2, True


@njit(cache=True)
def lambert_fit(prof, k, step, e_pos, e_neg, rows, blur_px, xi_buf, q_buf, y_buf, act):
    """The band's cross-section in linear light, pooled over its side rows: a Lambertian
    cylinder, y = alpha + max(0, beta xi + gamma sqrt(1 - xi^2)) with xi from -1 on the -n edge
    to +1 on the +n edge of each row (``e_neg``, ``e_pos``: its edges' distances from the centre
    line), fitted where the edges' blur (``blur_px`` either side) does not reach: the ambient
    level and the light's direction about the axis. ``prof`` (R, 2k + 1), sample j at offset
    (j - k) step along +n; ``rows`` (R,) bool: the rows to use; ``xi_buf``, ``q_buf``, ``y_buf``
    (R (2k + 1),) float and ``act`` bool: scratch. Returns (alpha, beta, gamma, ok)."""
    m = 0
    for r in range(prof.shape[0]):
        if not rows[r]:
            continue
        h = 0.5 * (e_pos[r] + e_neg[r])
        c = 0.5 * (e_pos[r] - e_neg[r])
        if h <= blur_px + 2.0 * step:
            continue
        lim = 1.0 - blur_px / h
        for j in range(0, prof.shape[1], 2):  # every other sample: the shading is smooth
            xi = ((j - k) * step - c) / h
            if -lim <= xi <= lim:
                xi_buf[m] = xi
                q_buf[m] = math.sqrt(1.0 - xi * xi)
                y_buf[m] = prof[r, j]
                act[m] = True
                m += 1
    if m < 8:
        return 0.0, 0.0, 0.0, False
    alpha = beta = gamma = 0.0
    for _ in range(4):
        a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        n_act = 0
        for i in range(m):
            a00 += 1.0
            b0 += y_buf[i]
            if act[i]:
                xi = xi_buf[i]
                q = q_buf[i]
                a01 += xi
                a02 += q
                a11 += xi * xi
                a12 += xi * q
                a22 += q * q
                b1 += xi * y_buf[i]
                b2 += q * y_buf[i]
                n_act += 1
        ok = False
        if n_act >= 3:
            alpha, beta, gamma, ok = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2)
        if not ok:
            alpha, beta, gamma = b0 / a00, 0.0, 0.0
        changed = False
        for i in range(m):
            on = beta * xi_buf[i] + gamma * q_buf[i] > 0.0
            if on != act[i]:
                act[i] = on
                changed = True
        if not changed:
            break
    return alpha, beta, gamma, True


@njit(cache=True)
def shading_offset(alpha, beta, gamma, h, sgn, v_in, v_out, sig, step):
    """Where the edge rule of :func:`_cross` puts the +n (``sgn`` 1) or -n (-1) edge of the
    Lambertian cross-section of :func:`lambert_fit` (edges at +-``h`` px), blurred by a
    Gaussian of ``sig`` px, against the edge itself: (outward offset px, ok). The level outside
    is the one that gives the rule's outer level ``v_out`` (the measured one); not ok where the
    rule's inner level is not the measured ``v_in`` within a quarter of the step (the model
    does not describe this edge). Evaluated on a grid FINE times finer than the samples, the
    cell across the edge split between the band and the outside."""
    k0 = round(1.5 / step)
    k1 = round(3.0 / step)
    fine = step / FINE
    c0 = int(h / step + 0.5)
    J = 2 * k0 + k1 + 2
    n = 2 * J + 1
    M = int(4.0 * sig / fine) + 1
    w = np.empty(2 * M + 1)
    tot = 0.0
    for mm in range(-M, M + 1):
        w[mm + M] = math.exp(-0.5 * (mm * fine / sig) ** 2)
        tot += w[mm + M]
    i_lo = FINE * (c0 - J) - M
    nf = FINE * (n - 1) + 2 * M + 1
    p_in = np.empty(nf)
    p_out = np.empty(nf)
    for i in range(nf):
        y = (i_lo + i) * fine  # outward distance from the centre line
        out = min(max((y + 0.5 * fine - h) / fine, 0.0), 1.0)  # share of the cell past the edge
        yy = min(y, h)
        xi = sgn * yy / h
        if xi < -1.0:
            xi = -1.0
        lam = beta * xi + gamma * math.sqrt(max(1.0 - xi * xi, 0.0))
        p_in[i] = (alpha + max(lam, 0.0)) * (1.0 - out)
        p_out[i] = out
    q0 = np.empty(n)
    qb = np.empty(n)
    for j in range(n):
        a = 0.0
        b = 0.0
        base = FINE * j
        for mm in range(2 * M + 1):
            a += p_in[base + mm] * w[mm]
            b += p_out[base + mm] * w[mm]
        q0[j] = a / tot
        qb[j] = b / tot
    walk = np.empty(n)
    c = J  # the sample nearest the edge, in the local arrays
    idx = float(J)
    s_in = v_in
    for _ in range(2):
        # The outside level that gives the measured outer level about centre c.
        a0 = ab = 0.0
        for o in range(k0, k1 + 1):
            a0 += q0[min(c + o, n - 1)]
            ab += qb[min(c + o, n - 1)]
        if ab <= 1e-9:
            return 0.0, False
        B = (v_out * (k1 - k0 + 1) - a0) / ab
        for j in range(n):
            walk[j] = q0[j] + B * qb[j]
        idx, found, s_in, _s_out = _cross_at(walk, J, n, k0, k1)
        if not found:
            return 0.0, False
        c = int(np.floor(idx + 0.5))
        idx2, found2, s_in2, _s_out = _cross_at(walk, c, n, k0, k1)
        if found2:
            idx, s_in = idx2, s_in2
        c = int(np.floor(idx + 0.5))
    if abs(s_in - v_in) > 0.25 * abs(v_in - v_out):
        return 0.0, False
    d = (c0 - J + idx) * step - h
    if abs(d) > SHADING_MAX_PX:
        return 0.0, False
    return d, True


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
    then the -n side), side_ok (2, R), end_pts (2, C, 2) (distal, then proximal), end_ok (2, C),
    end_core (2, C): the valid end points clear of the corners' blur.
    The same scan lines, profiles and rules as the numpy reference. ``mask`` (uint8, its pixel
    (0, 0) at window pixel (mask_x, mask_y)), if ``use_mask``: the band's colour mask, which
    starts each end column's search next to its outermost run of band colour."""
    nx, ny = uy, -ux
    R, C = side_t.size, end_x.size
    k = int(np.ceil((W / 2 + 3.0 + 0.15 * W) / step))
    S = 2 * k + 1
    px = np.empty(3)
    pl = np.empty(3)
    luma = np.empty((R, S))
    chroma = np.empty((R, S))
    luma_l = np.empty((R, S))
    chroma_l = np.empty((R, S))
    for r in range(R):
        t = side_t[r] * L
        for j in range(S):
            o = (j - k) * step
            _bilinear(img, cx + t * ux + o * nx, cy + t * uy + o * ny, px, pl)
            luma[r, j] = px[0] * w_side[0] + px[1] * w_side[1] + px[2] * w_side[2]
            chroma[r, j] = px[0] * w_chroma[0] + px[1] * w_chroma[1] + px[2] * w_chroma[2]
            luma_l[r, j] = pl[0] * w_side[0] + pl[1] * w_side[1] + pl[2] * w_side[2]
            chroma_l[r, j] = pl[0] * w_chroma[0] + pl[1] * w_chroma[1] + pl[2] * w_chroma[2]
    slack = min(3.0, max(1.5, 0.2 * W))
    lo = int((W / 2 - slack) / step)
    hi = int((W / 2 + slack) / step) + 1
    # Each side row's edge, in luma or in the chroma score (the rule of the numpy reference):
    # its distance from the centre line, and the linear levels either side of it.
    e_side = np.zeros((2, R))
    side_ok = np.zeros((2, R), np.bool_)
    side_luma = np.zeros((2, R), np.bool_)
    v_side = np.zeros((2, 2, R))  # (inner, outer), side, row
    walk = np.empty(k + 1)
    walk_l = np.empty(k + 1)
    for side in range(2):
        for r in range(R):
            for j in range(k + 1):
                jj = k + j if side == 0 else k - j
                walk[j], walk_l[j] = luma[r, jj], luma_l[r, jj]
            il, okl, cl, li, lo_, sl = _cross(walk, walk_l, lo, hi, k + 1, step, min_contrast)
            for j in range(k + 1):
                jj = k + j if side == 0 else k - j
                walk[j], walk_l[j] = chroma[r, jj], chroma_l[r, jj]
            ic, okc, _cc, ci_, co_, sc = _cross(walk, walk_l, lo, hi, k + 1, step, min_contrast)
            okc = okc and sc >= 0.0
            if abs(ic - sc) > CHROMA_STRAY_PX / step:
                ic = sc
            agree = (not okc) or abs(sl - sc) <= 1.0 / step
            use_luma = okl and cl >= luma_clear and agree
            e_side[side, r] = (il if use_luma else ic) * step
            side_ok[side, r] = use_luma or okc
            side_luma[side, r] = use_luma
            v_side[0, side, r] = li if use_luma else ci_
            v_side[1, side, r] = lo_ if use_luma else co_
    reach = 0.8 * W + 2.0
    t0 = max(L / 2 - reach, 0.0)
    T = int(np.ceil((L / 2 + 4.0 + 1e-9 - t0) / step))
    end_pts = np.empty((2, C, 2))
    end_ok = np.zeros((2, C), np.bool_)
    walk_t = np.empty(T)
    walk_tl = np.empty(T)
    MH, MW = mask.shape[0], mask.shape[1]
    near_end = int(END_SLACK_PX / step + 0.5)
    run = max(int(END_RUN_PX / step + 0.5), 1)
    on_t = np.zeros(T, np.bool_)
    ratios = np.empty(2 * C)
    n_ratio = 0
    walk_p = np.empty((2, T))  # linear luma and chroma along the end column
    ratios_p = np.empty((2, 2 * C))
    n_p = np.zeros(2, np.int64)
    k0, k1 = round(1.5 / step), round(3.0 / step)
    t_end = np.zeros((2, C))
    end_core = np.zeros((2, C), np.bool_)  # valid and clear of the corners' blur
    for e in range(2):
        sgn = 1.0 if e == 0 else -1.0
        for ci in range(C):
            xo = end_x[ci] * (W / 2)
            central = abs(end_x[ci]) <= SIGMA_COLUMNS
            for j in range(T):
                t = t0 + j * step
                x, y = cx + xo * nx + sgn * t * ux, cy + xo * ny + sgn * t * uy
                _bilinear(img, x, y, px, pl)
                walk_t[j] = px[0] * w_end[0] + px[1] * w_end[1] + px[2] * w_end[2]
                walk_tl[j] = pl[0] * w_end[0] + pl[1] * w_end[1] + pl[2] * w_end[2]
                if central:
                    walk_p[0, j] = pl[0] * w_side[0] + pl[1] * w_side[1] + pl[2] * w_side[2]
                    walk_p[1, j] = pl[0] * w_chroma[0] + pl[1] * w_chroma[1] + pl[2] * w_chroma[2]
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
            i, ok, _c, vi, vo, _s = _cross(walk_t, walk_tl, lo_e, hi_e, T, step, min_contrast)
            if ok and central:
                ratio = _slope_ratio(walk_tl, i, T, vi, vo)
                if ratio > 0.0:
                    ratios[n_ratio] = ratio
                    n_ratio += 1
                # The side rows' own profiles' blur, on the same step (in a JPEG stream the
                # chroma is at half resolution: blurred more than luma).
                for prof in range(2):
                    pi, po = _levels_at(walk_p[prof], int(np.floor(i + 0.5)), T, k0, k1)
                    if abs(pi - po) >= SIGMA_MIN_STEP:
                        ratio = _slope_ratio(walk_p[prof], i, T, pi, po)
                        if ratio > 0.0:
                            ratios_p[prof, n_p[prof]] = ratio
                            n_p[prof] += 1
            t_end[e, ci] = t0 + i * step
            end_ok[e, ci] = ok
            end_core[e, ci] = ok
    # The blur, from the ends' steps (band to shaft: the same shading on both sides of them).
    if n_ratio > 0:
        sigma = blur_sigma(_upper_median(ratios[:n_ratio]))
        sig_p = np.full(2, sigma)
        for prof in range(2):
            if n_p[prof] > 0:
                sig_p[prof] = blur_sigma(_upper_median(ratios_p[prof, : n_p[prof]]))
        shading_correction(luma_l, chroma_l, k, step, e_side, side_ok, side_luma, v_side, sig_p)
        # The ends' corrections take the lesser of the end profile's blur and luma's: in a JPEG
        # stream the end profile's chroma, at half resolution, looks blurred where the geometry
        # of the corners and the arc is that of the sharper luma.
        sig_e = min(sigma, sig_p[0])
        # An end column this near a side edge sees the blurred corner, where the band reaches
        # further out beside it: its crossing lies outward. Only the columns clear of it count.
        for side in range(2):
            n_e = 0
            for r in range(R):
                if side_ok[side, r]:
                    ratios[n_e] = e_side[side, r]
                    n_e += 1
            if n_e == 0:
                continue
            edge = _upper_median(ratios[:n_e])
            for e in range(2):
                for ci in range(C):
                    xo = end_x[ci] * (W / 2)
                    if (xo >= 0.0) == (side == 0) and edge - abs(xo) < CORNER_CLEAR * sig_e:
                        end_core[e, ci] = False
        for e in range(2):
            arc_blur_correction(t_end[e], end_core[e], end_x * (W / 2), sig_e)
    for e in range(2):
        sgn = 1.0 if e == 0 else -1.0
        for ci in range(C):
            xo = end_x[ci] * (W / 2)
            end_pts[e, ci, 0] = cx + xo * nx + sgn * t_end[e, ci] * ux
            end_pts[e, ci, 1] = cy + xo * ny + sgn * t_end[e, ci] * uy
    side_pts = np.empty((2, R, 2))
    for side in range(2):
        sgn = 1.0 if side == 0 else -1.0
        for r in range(R):
            t = side_t[r] * L
            side_pts[side, r, 0] = cx + t * ux + sgn * e_side[side, r] * nx
            side_pts[side, r, 1] = cy + t * uy + sgn * e_side[side, r] * ny
    return side_pts, side_ok, end_pts, end_ok, end_core


@njit(cache=True)
def arc_blur_correction(t, ok, x, sigma):
    """Undo the blur's shift of a curved edge: the level halfway across a boundary of curvature
    kappa blurred by a Gaussian of ``sigma`` lies sigma^2 kappa / 2 toward its centre of
    curvature. ``t`` (C,): the end columns' crossings (px outward along the axis, corrected in
    place) at lateral offsets ``x`` (C,) px, ``ok`` (C,) the valid ones; the arc is the
    parabola t = a + b x + c x^2 through them, kappa = 2 c / (1 + t'^2)^1.5, and the shift
    along a column sigma^2 c / (1 + t'^2)."""
    a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
    m = 0
    for i in range(t.size):
        if ok[i]:
            xi, x2 = x[i], x[i] * x[i]
            a00 += 1.0
            a01 += xi
            a02 += x2
            a11 += x2
            a12 += x2 * xi
            a22 += x2 * x2
            b0 += t[i]
            b1 += xi * t[i]
            b2 += x2 * t[i]
            m += 1
    if m < 4:
        return
    _a, b, c, ok_s = _solve3(a00, a01, a02, a11, a12, a22, b0, b1, b2)
    if not ok_s:
        return
    for i in range(t.size):
        if ok[i]:
            slope = b + 2.0 * c * x[i]
            t[i] -= sigma * sigma * c / (1.0 + slope * slope)


@njit(cache=True)
def shading_correction(luma_l, chroma_l, k, step, e_side, side_ok, side_luma, v_side, sig_p):
    """Move each side edge (``e_side`` (2, R), in place) by the bias the edge rule has on the
    band's own cross-section: per profile (luma, chroma) and side, the Lambertian fit of the
    rows (:func:`lambert_fit`) blurred by that profile's blur (``sig_p`` (2,) px) and measured
    with the rule
    (:func:`shading_offset`). Again if that moved an edge by SHADING_AGAIN_PX or more: the
    second fit takes the corrected edges."""
    R = e_side.shape[1]
    both = side_ok[0] & side_ok[1]
    corr = np.zeros((2, 2))  # profile (luma, chroma), side
    e_pos = np.empty(R)
    e_neg = np.empty(R)
    xi_buf = np.empty(R * luma_l.shape[1])
    q_buf = np.empty(R * luma_l.shape[1])
    y_buf = np.empty(R * luma_l.shape[1])
    act = np.empty(R * luma_l.shape[1], np.bool_)
    h_buf = np.empty(R)
    vi_buf = np.empty(R)
    vo_buf = np.empty(R)
    for it in range(2):
        if it == 1 and np.abs(corr).max() < SHADING_AGAIN_PX:
            break  # the edges hardly moved: the fit would not change
        for r in range(R):
            e_pos[r] = e_side[0, r] - corr[0 if side_luma[0, r] else 1, 0]
            e_neg[r] = e_side[1, r] - corr[0 if side_luma[1, r] else 1, 1]
        n_h = 0
        for r in range(R):
            if both[r]:
                h_buf[n_h] = 0.5 * (e_pos[r] + e_neg[r])
                n_h += 1
        new = np.zeros((2, 2))
        if n_h == 0:
            break
        h = _upper_median(h_buf[:n_h])
        for prof in range(2):
            alpha = beta = gamma = 0.0
            fitted = False
            for side in range(2):
                n_v = 0
                for r in range(R):
                    if side_ok[side, r] and side_luma[side, r] == (prof == 0):
                        vi_buf[n_v] = v_side[0, side, r]
                        vo_buf[n_v] = v_side[1, side, r]
                        n_v += 1
                if n_v == 0:
                    continue
                if not fitted:
                    alpha, beta, gamma, ok = lambert_fit(
                        luma_l if prof == 0 else chroma_l,
                        k,
                        step,
                        e_pos,
                        e_neg,
                        both,
                        2.5 * sig_p[prof],
                        xi_buf,
                        q_buf,
                        y_buf,
                        act,
                    )
                    fitted = True
                    if not ok:
                        break
                d, ok_d = shading_offset(
                    alpha,
                    beta,
                    gamma,
                    h,
                    1.0 if side == 0 else -1.0,
                    _upper_median(vi_buf[:n_v]),
                    _upper_median(vo_buf[:n_v]),
                    sig_p[prof],
                    step,
                )
                new[prof, side] = d if ok_d else 0.0
        corr = new
    for side in range(2):
        for r in range(R):
            e_side[side, r] -= corr[0 if side_luma[side, r] else 1, side]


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
def fit_corners(
    f_pos,
    f_neg,
    f_dist,
    f_prox,
    core_dist,
    core_prox,
    hint_x,
    hint_y,
    aspect,
    f,
    min_points,
    inner=1.0,
    tip_sign=0.0,
):
    """The side lines and the end fits of ``corners.measure_band`` (local-view pixels): the
    corners (4, 2) (NaN rows for an end not found) and which ends were found (2,). The free fit
    of each end takes all its points; the fit with the band's shape only those flagged in
    ``core_dist``, ``core_prox`` (bool, clear of the corners' blur), if there are two.
    ``inner``: the shaft's diameter over the band's (tape over the shaft: below 1); at the end
    whose annular face the camera sees, the band's colour ends where the shaft emerges, the
    near half of a circle ``inner`` times the rim's (``corners._fit_ends``). ``tip_sign``: +1
    (-1) if the 3D says the tip end is the farther (nearer), 0 to let the ends' bulge say.
    Also returns the ends' apexes (2, 2) and ``bulge``: cos psi as the free fits' bulges say it,
    whatever ``tip_sign`` (b_e = (w_e / 2) cos psi, least squares over the ends fitted:
    2 sum b_e w_e / sum w_e^2; positive: the tip end is the farther; NaN: no end fitted), which
    the 3D checks its own pose against (``pose.estimators.ModelEstimator``, a restart)."""
    corners = np.full((4, 2), np.nan)
    apex = np.full((2, 2), np.nan)
    found = np.zeros(2, np.bool_)
    bulge = np.nan
    p1x, p1y, d1x, d1y, ok1 = _fit_line(f_pos, min_points)
    p2x, p2y, d2x, d2y, ok2 = _fit_line(f_neg, min_points)
    # A side with too few points borrows the other side's direction.
    if not ok1 and ok2 and f_pos.shape[0] > 0:
        p1x, p1y, d1x, d1y, ok1 = (np.median(f_pos[:, 0]), np.median(f_pos[:, 1]), d2x, d2y, True)
    elif not ok2 and ok1 and f_neg.shape[0] > 0:
        p2x, p2y, d2x, d2y, ok2 = (np.median(f_neg[:, 0]), np.median(f_neg[:, 1]), d1x, d1y, True)
    if not (ok1 and ok2):
        return corners, found, apex, bulge
    if d1x * d2x + d1y * d2y > 0:
        ax, ay = d1x + d2x, d1y + d2y
    else:
        ax, ay = d1x - d2x, d1y - d2y
    norm = np.sqrt(ax * ax + ay * ay)
    if norm < 1e-12:
        return corners, found, apex, bulge
    ax, ay = ax / norm, ay / norm
    if ax * hint_x + ay * hint_y < 0:
        ax, ay = -ax, -ay
    fits = np.zeros((2, 3))
    shift = np.zeros(2)  # along the axis, from the arc's tangent points to the corners
    have = np.zeros(2, np.bool_)
    width_med = np.zeros(2)
    q_mid = np.ones(2)  # the arc's sqrt term at x = 0: 1, or inner at a seen face
    xs = []
    qs = []
    ys = []
    for e in range(2):
        pts = f_dist if e == 0 else f_prox
        core = core_dist if e == 0 else core_prox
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
                x, q, y, core = x[keep], q[keep], y[keep], core[keep]
                c0, c1, c2 = _lsq3(x, q, y)
            fits[e, 0], fits[e, 1], fits[e, 2] = c0, c1, c2
            have[e] = True
            width_med[e] = _upper_median(w)
        if core.sum() >= 2:
            x, q, y = x[core], q[core], y[core]
        xs.append(x)
        qs.append(q)
        ys.append(y)
    b_num = 0.0
    b_den = 0.0
    for e in range(2):
        if have[e]:
            b_num += fits[e, 2] * width_med[e]
            b_den += width_med[e] * width_med[e]
    if b_den > 1e-12:
        bulge = 2.0 * b_num / b_den
    den1 = d1x * ax + d1y * ay
    den2 = d2x * ax + d2y * ay
    if abs(den1) < 1e-6 or abs(den2) < 1e-6:
        # (numba raises on a division by zero where numpy gives inf)
        return corners, found, apex, bulge
    if have[0] and have[1] and 0.5 * (width_med[0] + width_med[1]) > 1e-9:
        if tip_sign != 0.0:
            farther_tip = tip_sign > 0.0
        else:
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
                # The corners are E +- r n (docs/formats.md), not the arc's tangent points
                # with the side lines: those lie (w/2)^2 / f cot(psi) further along +axis.
                half = 0.5 * width_med[e]
                shift[e] = half * half / f * np.cos(psi_e) / max(np.sin(psi_e), SIN_PSI_MIN)
                x, q, y = xs[e], qs[e], ys[e]
                q_mid[e] = 1.0
                if inner < 1.0 and (b > 0.0) == (e == 1):
                    # The face seen: y = y0 + k x + b sqrt(inner^2 - x^2), the shaft's emergence.
                    q = np.sqrt(np.maximum(inner * inner - x * x, 0.0))
                    q_mid[e] = inner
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
        # The arc's apex, its point at x = 0 (midway between the side lines): what the image
        # shows of the end with no prior in it (the bulge b only interpolates between the
        # central points); the 3D models it from its own pose (pose._pivot.band_apex).
        ya = fits[e, 0] + fits[e, 2] * q_mid[e]
        t1 = (ya - (p1x * ax + p1y * ay)) / den1
        t2 = (ya - (p2x * ax + p2y * ay)) / den2
        apex[e, 0] = 0.5 * (p1x + t1 * d1x + p2x + t2 * d2x)
        apex[e, 1] = 0.5 * (p1y + t1 * d1y + p2y + t2 * d2y)
        y0, k = fits[e, 0] - shift[e], fits[e, 1]
        t1 = (y0 + k - (p1x * ax + p1y * ay)) / den1
        t2 = (y0 - k - (p2x * ax + p2y * ay)) / den2
        i_pos, i_neg = (0, 1) if e == 0 else (3, 2)
        corners[i_pos, 0], corners[i_pos, 1] = p1x + t1 * d1x, p1y + t1 * d1y
        corners[i_neg, 0], corners[i_neg, 1] = p2x + t2 * d2x, p2y + t2 * d2y
        found[e] = True
    return corners, found, apex, bulge


_fit_corners = fit_corners  # the compiled function itself, for fit_band (not the run wrapper)


@njit(cache=True)
def fit_band(
    flat, n_pos, n_neg, n_dist, core_dist, core_prox, K, K_inv, ux, uy, aspect, min_points,
    inner, tip_sign, fx, fy, cx, cy, skew,
):  # fmt: skip
    """``corners.measure_band``'s fit in one call, from its edge points in flattened pixels
    (``flat`` (N, 2): the +n side's ``n_pos``, the -n side's ``n_neg``, the distal end's
    ``n_dist``, then the proximal end's): the local pinhole view whose axis is the points' mean
    ray (``corners._LocalView``: the camera's ``K``, ``K_inv`` (3, 3), rotated), the points
    into it, :func:`fit_corners` there (``ux``, ``uy``: the raw-image distal direction; the
    rest as :func:`fit_corners`), and its corners and apexes back to flattened pixels. Returns
    the corners (4, 2) and the ends' apexes (2, 2), NaN rows where there is none, which ends
    were found (2,), which corners are finite (4,), and the corners in normalised coordinates
    (4, 2), through the camera's ``fx``, ``fy``, ``cx``, ``cy`` and ``skew`` as
    ``CameraModel.unflatten`` takes them (what the camera's distortion then maps to raw
    pixels), and :func:`fit_corners`' free ``bulge`` (cos psi; NaN without an end fit). The
    same arithmetic as the view's numpy methods, one call instead of a dozen (the
    matrix products summed in order: they differ from numpy's BLAS by a rounding at most)."""
    n = flat.shape[0]
    out = np.full((6, 2), np.nan)
    ok = np.zeros(4, np.bool_)
    nrm = np.full((4, 2), np.nan)
    if n == 0:  # no point, no view (numba raises on a division by zero)
        return out[:4], np.zeros(2, np.bool_), out[4:], ok, nrm, np.nan
    # The view's axis: the ray of the points' mean (_LocalView.around).
    sx = 0.0
    sy = 0.0
    for i in range(n):
        sx += flat[i, 0]
        sy += flat[i, 1]
    mx, my = sx / n, sy / n
    zx = K_inv[0, 0] * mx + K_inv[0, 1] * my + K_inv[0, 2]
    zy = K_inv[1, 1] * my + K_inv[1, 2]
    zn = math.sqrt(zx * zx + zy * zy + 1.0)
    zx, zy, zz = zx / zn, zy / zn, 1.0 / zn
    xx, xy, xz = 1.0 - zx * zx, -zx * zy, -zx * zz  # camera x without its z component
    xn = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / xn, xy / xn, xz / xn
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = xx, xy, xz
    R[1, 0], R[1, 1], R[1, 2] = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    R[2, 0], R[2, 1], R[2, 2] = zx, zy, zz
    f = K[0, 0]
    # The points into the view (_LocalView.to_local): f (R K^-1 [x, y, 1])_xy / (...)_z.
    local = np.empty((n, 2))
    for i in range(n):
        x, y = flat[i, 0], flat[i, 1]
        r0 = x * K_inv[0, 0] + y * K_inv[0, 1] + K_inv[0, 2]
        r1 = x * K_inv[1, 0] + y * K_inv[1, 1] + K_inv[1, 2]
        r2 = x * K_inv[2, 0] + y * K_inv[2, 1] + K_inv[2, 2]
        s0 = r0 * R[0, 0] + r1 * R[0, 1] + r2 * R[0, 2]
        s1 = r0 * R[1, 0] + r1 * R[1, 1] + r2 * R[1, 2]
        s2 = r0 * R[2, 0] + r1 * R[2, 1] + r2 * R[2, 2]
        local[i, 0] = f * s0 / s2
        local[i, 1] = f * s1 / s2
    a, b, e = n_pos, n_pos + n_neg, n_pos + n_neg + n_dist
    hx = R[0, 0] * ux + R[0, 1] * uy  # the distal direction, in the view
    hy = R[1, 0] * ux + R[1, 1] * uy
    corners, found, apex, bulge = _fit_corners(
        local[:a], local[a:b], local[b:e], local[e:], core_dist, core_prox, hx, hy, aspect, f,
        min_points, inner, tip_sign,
    )  # fmt: skip
    # Back to flattened pixels (_LocalView.to_flat): K R^T [x / f, y / f, 1], per finite row.
    for k in range(6):
        lx, ly = (corners[k, 0], corners[k, 1]) if k < 4 else (apex[k - 4, 0], apex[k - 4, 1])
        if not (np.isfinite(lx) and np.isfinite(ly)):
            continue
        v0, v1 = lx / f, ly / f
        t0 = v0 * R[0, 0] + v1 * R[1, 0] + R[2, 0]
        t1 = v0 * R[0, 1] + v1 * R[1, 1] + R[2, 1]
        t2 = v0 * R[0, 2] + v1 * R[1, 2] + R[2, 2]
        p0 = K[0, 0] * t0 + K[0, 1] * t1 + K[0, 2] * t2
        p1 = K[1, 0] * t0 + K[1, 1] * t1 + K[1, 2] * t2
        p2 = K[2, 0] * t0 + K[2, 1] * t1 + K[2, 2] * t2
        out[k, 0], out[k, 1] = p0 / p2, p1 / p2
        if k < 4:
            ok[k] = True
    for k in range(4):
        if ok[k]:
            yn = (out[k, 1] - cy) / fy
            nrm[k, 0], nrm[k, 1] = (out[k, 0] - cx - skew * yn) / fx, yn
    return out[:4], found, out[4:], ok, nrm, bulge


@njit(cache=True)
def side_samples(window, cx, cy, L, W, ux, uy, along, near):
    """``corners.side_color``'s samples: the window's pixels (nearest, indexed as numpy does)
    at the shares ``along`` (3,) of the band's length ``L`` and, across, ``near`` (3,) px inside
    and beyond each side of the band ``W`` wide centred on (``cx``, ``cy``) (window pixels),
    its axis (``ux``, ``uy``): (along, 12, BGR) uint8, the 12 in the order inside the +n side,
    beyond it, inside the -n side, beyond it; and their largest value."""
    h, w = window.shape[0], window.shape[1]
    nx, ny = uy, -ux
    across = np.empty(12)
    for j in range(3):
        inner = max(W / 2 - near[j], 0.0)
        across[j] = inner
        across[3 + j] = W / 2 + near[j]
        across[6 + j] = -inner
        across[9 + j] = -W / 2 - near[j]
    smp = np.empty((along.shape[0], 12, 3), np.uint8)
    top = 0
    for i in range(along.shape[0]):
        s = along[i] * L
        for j in range(12):
            x = cx + 0.5 + s * ux + across[j] * nx
            y = cy + 0.5 + s * uy + across[j] * ny
            xi = min(max(int(x), 0), w - 1)
            yi = min(max(int(y), 0), h - 1)
            for ch in range(3):
                v = window[yi, xi, ch]
                smp[i, j, ch] = v
                top = max(top, int(v))
    return smp, top


@njit(cache=True)
def end_sample_points(cx, cy, L, W, ux, uy, across):
    """``corners.end_weights``' sample points (window pixels, float32, (1, 24) for x and y, the
    maps of ``cv2.remap``): per end (distal, then proximal), one point inside the band
    ``max(L / 2 - W / 2 - 1.5, 0)`` px from its centre (``cx``, ``cy``) along its axis (``ux``,
    ``uy``) and three beyond its end, 2.5, 3.5 and 4.5 px, each at the shares ``across`` (3,) of
    the half-width."""
    nx, ny = uy, -ux
    t = (max(L / 2 - W / 2 - 1.5, 0.0), L / 2 + 2.5, L / 2 + 3.5, L / 2 + 4.5)
    map_x = np.empty((1, 24), np.float32)
    map_y = np.empty((1, 24), np.float32)
    k = 0
    for e in range(2):
        sign = 1.0 if e == 0 else -1.0
        for j in range(4):
            s = sign * t[j]
            for m in range(3):
                a = across[m] * (W / 2)
                map_x[0, k] = cx + s * ux + a * nx
                map_y[0, k] = cy + s * uy + a * ny
                k += 1
    return map_x, map_y


@njit(cache=True)
def end_contrast(smp, w, w_side):
    """``corners.end_weights``' contrast from its samples (``cv2.remap``'s (1, 24, 3) uint8, as
    :func:`end_sample_points` orders them): the mean colour of the points inside the band less
    that of the points beyond its ends, d (3,), each mean in float32 as numpy takes it; its
    length, and its products with the chroma score ``w`` and the luma ``w_side`` (3,)."""
    d = np.empty(3)
    for ch in range(3):
        s_in = np.float32(0.0)
        s_out = np.float32(0.0)
        for e in range(2):
            for j in range(4):
                for m in range(3):
                    v = np.float32(smp[0, 12 * e + 3 * j + m, ch])
                    if j == 0:
                        s_in += v
                    else:
                        s_out += v
        d[ch] = np.float64(s_in / np.float32(6.0) - s_out / np.float32(18.0))
    norm = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    dw = d[0] * w[0] + d[1] * w[1] + d[2] * w[2]
    dw_side = d[0] * w_side[0] + d[1] * w_side[1] + d[2] * w_side[2]
    return d, norm, dw, dw_side


@njit(cache=True)
def pack_edges(side, side_ok, end, end_ok, end_core, ox, oy):
    """:func:`scan_edges`' points in image pixels, the window's origin (``ox``, ``oy``) added,
    in one array: those kept of the +n side, the -n side, the distal end, then the proximal
    end, (N, 2); their counts (4,); and which of each end's kept points are clear of the
    corners' blur (distal, proximal)."""
    counts = np.zeros(4, np.int64)
    for k in range(2):
        counts[k] = side_ok[k].sum()
        counts[2 + k] = end_ok[k].sum()
    pts = np.empty((counts.sum(), 2))
    core_d = np.empty(counts[2], np.bool_)
    core_p = np.empty(counts[3], np.bool_)
    i = 0
    for k in range(2):
        for r in range(side.shape[1]):
            if side_ok[k, r]:
                pts[i, 0], pts[i, 1] = side[k, r, 0] + ox, side[k, r, 1] + oy
                i += 1
    for k in range(2):
        j = 0
        for r in range(end.shape[1]):
            if end_ok[k, r]:
                pts[i, 0], pts[i, 1] = end[k, r, 0] + ox, end[k, r, 1] + oy
                if k == 0:
                    core_d[j] = end_core[k, r]
                else:
                    core_p[j] = end_core[k, r]
                i += 1
                j += 1
    return pts, counts, core_d, core_p


@njit(cache=True)
def shape_misfit(
    w, span, cap, diameter_factor, L, W, length_lo, length_hi, width_lo, width_hi, l_lo, l_hi,
    w_lo, w_hi, log_l, log_w, width, partial,
):  # fmt: skip
    """``candidates._misfit``'s shape term: over the distances of a band about its trocar (its
    image width ``w``, span and caps ``cap`` (K,) px, NaN where implausible, for the rig's
    diameter times ``diameter_factor``), those whose band can look ``L`` x ``W`` px within the
    tolerances (the ratios ``length_lo`` .. ``width_hi`` and the pixel slacks ``l_lo`` ..
    ``w_hi``; ``partial``: no lower bound on the length; ``width`` False: the width not
    judged), the least sum of the length's and the width's log ratios to the band's there, in
    units of their tolerances' (``log_l``, ``log_w``); NaN where none can. In float64 (the
    envelope's float32 values widened first)."""
    best = np.inf
    found = False
    for k in range(w.shape[0]):
        wk = np.float64(w[k]) * diameter_factor
        Lk = np.float64(span[k]) + np.float64(cap[k]) * diameter_factor
        ok = length_hi * Lk + l_hi >= L  # (NaN: an implausible pose, never ok)
        if width:
            ok = ok and (width_lo * wk - w_lo <= W) and (width_hi * wk + w_hi >= W)
        if not partial:
            ok = ok and (length_lo * Lk - l_lo <= L)
        if not ok:
            continue
        rw = abs(math.log((W + w_hi) / (wk + w_hi))) / log_w if width else 0.0
        rl = math.log((L + l_hi) / (Lk + l_hi))
        if partial and not rl > 0.0:  # may be short, but a whole band explains it better
            rl = -0.5 * rl
        v = rw + abs(rl) / log_l
        if v < best:
            best = v
        found = True
    return best if found else np.nan


# The run kernels (kernels.MODULES names them) as built ahead of time, when they were built
# from this source (lapsight.kernels); else numba's JIT of them, as defined above.
_kernels.run_all(globals())


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, not on the first tracked frame:
    with the argument types the tracker passes, so that only what a run calls is loaded (a
    kernel is compiled, and cached, once per signature): a window of the frame (a view, numba's
    layout 'A', not a whole C-contiguous image), and every argument of fit_corners given."""
    img = np.zeros((32, 34, 3), np.uint8)[:, 1:33]  # a window of a frame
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
    core = np.ones(7, np.bool_)
    fit_corners(side_a, side_b, end_a, end_b, core, core, 1.0, 0.0, 0.25, 900.0, 3, 1.0, 0.0)
    zeros = np.zeros((4, 2))
    none = np.ones(4, np.bool_)
    # No points at all: no error.
    fit_corners(zeros, zeros, zeros, zeros, none, none, 1.0, 0.0, 0.25, 900.0, 3, 1.0, 0.0)
    # The same band through fit_band: a camera 900 px in focal length, the band's points
    # flattened about the image centre.
    K = np.array([[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]])
    flat = np.vstack((side_a, side_b, end_a, end_b)) + (640.0, 360.0)
    fit_band(
        flat, 7, 7, 7, core, core, K, np.linalg.inv(K), 1.0, 0.0, 0.25, 3, 1.0, 0.0,
        900.0, 900.0, 640.0, 360.0, 0.0,
    )  # fmt: skip
    pts = np.zeros((2, 5, 2))
    ok = np.ones((2, 5), np.bool_)
    pack_edges(pts, ok, pts, ok, ok, 10.0, 20.0)
    near = np.array([1.5, 2.25, 3.0])
    side_samples(img, 16.0, 16.0, 12.0, 4.0, 1.0, 0.0, np.array([-0.25, 0.0, 0.25]), near)
    end_sample_points(16.0, 16.0, 12.0, 4.0, 1.0, 0.0, np.array([-0.3, 0.0, 0.3]))
    end_contrast(np.zeros((1, 24, 3), np.uint8), w, w)
    widths = np.array([10.0, np.nan, 12.0], np.float32)
    shape_misfit(widths, widths, widths, 1.0, 20.0, 11.0, 0.8, 1.2, 0.8, 1.2, 2.0, 2.0, 1.0, 1.0,
                 0.4, 0.4, True, False)  # fmt: skip
