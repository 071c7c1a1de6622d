"""Compiled core of the model-based 3D estimator: the band's outline predicted from the pivot
parameters, and its Gauss-Newton (Levenberg-Marquardt) fit to the measured corners.

Hand-written because the problem is three parameters and eight residuals per frame: scipy's
``least_squares`` costs about a millisecond in call overhead alone, fifty times this kernel's
time, and the per-frame budget is 0.3 ms.

Geometry (docs/pose3d.md). The shaft through the trocar ``T`` (box frame, mm) has the direction
of the paper's Eq. 4, Rot(z, alpha) Rot(x, beta) applied to the y axis:

    d(alpha, beta) = (-sin(alpha) cos(beta), cos(alpha) cos(beta), sin(beta)),

and the tip lies ``s`` mm along it: tip = T + s d (Eq. 5 with y0 = s). The band's end circles are
centred ``E_dist = tip - o d`` and ``E_prox = tip - (o + l) d``; each one's silhouette seen from
the camera centre ``C`` is the pair ``E +- r n`` with ``n`` the unit vector of ``d x (E - C)``
(docs/formats.md, truth.csv). Those four points, in the camera frame ``X_c = R X + t``, projected
by the ideal pinhole (x/z, y/z), are compared with the measured corners flattened by the real
camera model (exact undistortion, no linearisation of the fisheye).
"""

from __future__ import annotations

import math

import numpy as np

from lapsight.kernels import kernels

#: numba's JIT, or the run kernels built ahead of time (:mod:`lapsight.kernels`).
_kernels = kernels("pivot")
njit = _kernels.njit


@njit(cache=True)
def direction(alpha, beta, out):
    """The shaft direction of Eq. 4 into ``out`` (3,)."""
    cb = np.cos(beta)
    out[0] = -np.sin(alpha) * cb
    out[1] = np.cos(alpha) * cb
    out[2] = np.sin(beta)


@njit(cache=True)
def band_outline(p, T, R, t, C, r, o, length, out):
    """The four outline corners (c0, c1 distal, c2, c3 proximal) of the band for pivot
    parameters ``p`` = (alpha, beta, s), as ideal normalised image coordinates into ``out``
    (4, 2). ``R``, ``t``: the box frame's pose in the camera frame; ``C`` the camera centre in
    the box frame. Returns False if a corner is behind the camera."""
    return _outline(p, T, R, t, C, r, o, length, out)


@njit(cache=True)
def _outline(p, T, R, t, C, r, o, length, out):
    """:func:`band_outline` (a run kernel's name is its built version; the kernels call this)."""
    d = np.empty(3)
    direction(p[0], p[1], d)
    ok = True
    for e in range(2):
        back = o if e == 0 else o + length
        E = np.empty(3)
        for k in range(3):
            E[k] = T[k] + (p[2] - back) * d[k]
        v0, v1, v2 = E[0] - C[0], E[1] - C[1], E[2] - C[2]
        nx = d[1] * v2 - d[2] * v1
        ny = d[2] * v0 - d[0] * v2
        nz = d[0] * v1 - d[1] * v0
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-12:
            return False
        nx, ny, nz = nx / nn, ny / nn, nz / nn
        for side in range(2):
            sg = 1.0 if side == 0 else -1.0
            X0 = E[0] + sg * r * nx
            X1 = E[1] + sg * r * ny
            X2 = E[2] + sg * r * nz
            xc = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2 + t[0]
            yc = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2 + t[1]
            zc = R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2 + t[2]
            if zc < 1e-6:
                ok = False
                zc = 1e-6
            # c0 = E_d + r n, c1 = E_d - r n, c2 = E_p - r n, c3 = E_p + r n
            k = (0 if side == 0 else 1) if e == 0 else (3 if side == 0 else 2)
            out[k, 0] = xc / zc
            out[k, 1] = yc / zc
    return ok


@njit(cache=True)
def band_apex(p, T, R, t, C, r, r_in, o, length, out):
    """The apex of each end's visible arc (distal, proximal) for pivot parameters ``p``, as
    ideal normalised image coordinates into ``out`` (2, 2): the end circle's point nearest the
    camera, E + rho m with m the unit part of C - E across the shaft. It lies in the plane
    through the camera centre and the axis, so its image is on the band's image axis, midway
    between the silhouettes. rho is the band's radius ``r`` at an end whose annular face the
    camera does not see, and the shaft's ``r_in`` at the one whose face it sees (tape over the
    shaft: the band's colour ends there where the shaft emerges; docs/pose3d.md). ``r_in`` 0,
    or not below ``r``: the band's radius at both."""
    d = np.empty(3)
    direction(p[0], p[1], d)
    for e in range(2):
        back = o if e == 0 else o + length
        E0 = T[0] + (p[2] - back) * d[0]
        E1 = T[1] + (p[2] - back) * d[1]
        E2 = T[2] + (p[2] - back) * d[2]
        v0, v1, v2 = C[0] - E0, C[1] - E1, C[2] - E2
        vd = v0 * d[0] + v1 * d[1] + v2 * d[2]
        m0, m1, m2 = v0 - vd * d[0], v1 - vd * d[1], v2 - vd * d[2]
        mn = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        if mn < 1e-12:
            out[e, 0], out[e, 1] = np.nan, np.nan
            continue
        # The distal face (normal +d) is seen when d points toward the camera; the proximal
        # face (normal -d) when it points away.
        seen = vd > 0.0 if e == 0 else vd < 0.0
        rho = r_in if (seen and 0.0 < r_in < r) else r
        X0 = E0 + rho * m0 / mn
        X1 = E1 + rho * m1 / mn
        X2 = E2 + rho * m2 / mn
        xc = R[0, 0] * X0 + R[0, 1] * X1 + R[0, 2] * X2 + t[0]
        yc = R[1, 0] * X0 + R[1, 1] * X1 + R[1, 2] * X2 + t[1]
        zc = max(R[2, 0] * X0 + R[2, 1] * X1 + R[2, 2] * X2 + t[2], 1e-6)
        out[e, 0] = xc / zc
        out[e, 1] = yc / zc


SQRT_HALF = math.sqrt(0.5)


# The small matrix algebra below is written out in loops. numba's matrix products and
# np.linalg call BLAS and LAPACK through scipy, whose import alone costs a run's start-up
# 0.2 s (lapsight.kernels); these are 8 x 3 and 3 x 3.
@njit(cache=True)
def _normal(J, e, A, g):
    """The normal equations of the weighted residuals: A = J^T J (3, 3) and g = J^T e (3,), of
    ``J`` (8, 3) and ``e`` (8,)."""
    for a in range(3):
        s = 0.0
        for i in range(8):
            s += J[i, a] * e[i]
        g[a] = s
        for b in range(a, 3):
            s = 0.0
            for i in range(8):
                s += J[i, a] * J[i, b]
            A[a, b] = s
            A[b, a] = s


@njit(cache=True)
def _det3(A):
    """The determinant of a 3 x 3 matrix."""
    return (
        A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
        + A[0, 1] * (A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2])
        + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])
    )


@njit(cache=True)
def _inv3(A, out):
    """A^-1 of a 3 x 3 matrix into ``out`` by its adjugate (Cramer's rule); returns det(A), and
    leaves ``out`` as it was when that is 0 or not finite."""
    d = _det3(A)
    if d == 0.0 or not np.isfinite(d):
        return d
    out[0, 0] = (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) / d
    out[1, 0] = (A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]) / d
    out[2, 0] = (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]) / d
    out[0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) / d
    out[1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) / d
    out[2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) / d
    out[0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) / d
    out[1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) / d
    out[2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) / d
    return d


@njit(cache=True)
def _apex_offset(apex, corners, a, b, axis):
    """How far ``apex`` (2,) lies along ``axis`` from the midpoint of ``corners`` rows a, b."""
    return (apex[0] - 0.5 * (corners[a, 0] + corners[b, 0])) * axis[0] + (
        apex[1] - 0.5 * (corners[a, 1] + corners[b, 1])
    ) * axis[1]


@njit(cache=True)
def _residuals(p, T, R, t, C, r, o, length, meas, w_across, w_along, axis, res, tmp, wr, r_in, apx):
    """Weighted residuals (8,) into ``res``: each corner's difference split into the band's
    image axis (``axis`` (2,) unit, normalised coordinates) and across it, weighted by
    ``w_along`` and ``w_across`` (1 / sigma, in normalised units). Where both corners of an end
    are measured, their two across residuals e_0, e_1 become the end's centre line and width,

        ((e_0 + e_1) / sqrt 2,  wr (e_0 - e_1) / sqrt 2),

    the width weighted ``wr`` times the centre line's (``wr`` = 1: the corners as they are).
    Tape, blur and shading bias the width; they hardly move the centre line.

    ``meas`` (6, 2): rows 4 and 5 the measured apex of each end's visible arc (NaN: none).
    Where an end's apex and both its corners are measured, the corners' along residuals are
    taken about the apex: each gets the apex's offset from the corners' midpoint, model minus
    measured, so that their mean along the axis is the apex's residual (the image's own
    evidence of the end) and their difference the chord's tilt. The corners' place along the
    band then no longer rests on the bulge the 2D end fit assumed from each frame's width and
    length (:func:`band_apex`); ``apx`` (2, 2) scratch."""
    ok = band_outline(p, T, R, t, C, r, o, length, tmp)
    for k in range(4):
        dx = tmp[k, 0] - meas[k, 0]
        dy = tmp[k, 1] - meas[k, 1]
        res[2 * k] = (dx * axis[0] + dy * axis[1]) * w_along[k]
        res[2 * k + 1] = (-dx * axis[1] + dy * axis[0]) * w_across[k]
    if np.isfinite(meas[4, 0]) or np.isfinite(meas[5, 0]):
        band_apex(p, T, R, t, C, r, r_in, o, length, apx)
        for e in range(2):
            a, b = (0, 1) if e == 0 else (3, 2)
            use = np.isfinite(meas[4 + e, 0]) and np.isfinite(apx[e, 0])
            if not (use and w_along[a] > 0 and w_along[b] > 0):
                continue
            q = _apex_offset(apx[e], tmp, a, b, axis) - _apex_offset(meas[4 + e], meas, a, b, axis)
            res[2 * a] += q * w_along[a]
            res[2 * b] += q * w_along[b]
    if wr != 1.0:
        for a, b in ((0, 1), (3, 2)):
            if w_across[a] > 0 and w_across[b] > 0:
                ea, eb = res[2 * a + 1], res[2 * b + 1]
                res[2 * a + 1] = (ea + eb) * SQRT_HALF
                res[2 * b + 1] = wr * (ea - eb) * SQRT_HALF
    return ok


@njit(cache=True)
def _jacobian(p, h, T, R, t, C, r, o, length, m, wa, wl, ax, J, pp, rp, rm, tmp, wr, r_in, apx):
    """Central-difference Jacobian (8, 3) of the weighted residuals at ``p`` into ``J``."""
    for j in range(3):
        pp[:] = p
        pp[j] += h[j]
        _residuals(pp, T, R, t, C, r, o, length, m, wa, wl, ax, rp, tmp, wr, r_in, apx)
        pp[j] -= 2 * h[j]
        _residuals(pp, T, R, t, C, r, o, length, m, wa, wl, ax, rm, tmp, wr, r_in, apx)
        for i in range(8):
            J[i, j] = (rp[i] - rm[i]) / (2 * h[j])


@njit(cache=True)
def fit_pivot(
    p0,
    T,
    R,
    t,
    C,
    r,
    o,
    length,
    meas,
    w_across,
    w_along,
    max_iter,
    out_p,
    out_cov,
    wr=1.0,
    r_in=0.0,
):
    """Levenberg-Marquardt fit of (alpha, beta, s) from ``p0`` to the measured corners ``meas``
    (4, 2) ideal normalised coordinates, rows with NaN ignored (weight 0). Writes the parameters
    into ``out_p`` (3,) and their covariance (J^T J)^-1 (unit-weight residuals) into ``out_cov``
    (3, 3); returns the final RMS of the weighted residuals (NaN if the fit failed). ``wr``:
    the ends' widths' weight relative to their centre lines (:func:`_residuals`). ``meas`` may
    have two more rows, the apex of each end's visible arc, and ``r_in`` is then the shaft's
    radius under the tape (:func:`band_apex`)."""
    m = np.full((6, 2), np.nan)
    for k in range(4, meas.shape[0]):
        m[k, 0], m[k, 1] = meas[k, 0], meas[k, 1]
    apx = np.empty((2, 2))
    wa = np.empty(4)
    wl = np.empty(4)
    n_ok = 0
    for k in range(4):
        if np.isfinite(meas[k, 0]) and np.isfinite(meas[k, 1]):
            m[k, 0], m[k, 1] = meas[k, 0], meas[k, 1]
            wa[k], wl[k] = w_across[k], w_along[k]
            n_ok += 1
        else:
            m[k, 0], m[k, 1] = 0.0, 0.0
            wa[k], wl[k] = 0.0, 0.0
    if n_ok < 2:
        return np.nan
    # The band's image axis: proximal end centre -> distal end centre (of what is measured).
    ax = np.zeros(2)
    tmp = np.empty((4, 2))
    band_outline(p0, T, R, t, C, r, o, length, tmp)
    src = np.empty((4, 2))
    for k in range(4):
        use = wa[k] > 0
        src[k, 0] = m[k, 0] if use else tmp[k, 0]
        src[k, 1] = m[k, 1] if use else tmp[k, 1]
    ax[0] = src[0, 0] + src[1, 0] - src[2, 0] - src[3, 0]
    ax[1] = src[0, 1] + src[1, 1] - src[2, 1] - src[3, 1]
    an = np.sqrt(ax[0] * ax[0] + ax[1] * ax[1])
    if an < 1e-12:
        return np.nan
    ax /= an
    p = p0.copy()
    res = np.empty(8)
    res_new = np.empty(8)
    J = np.empty((8, 3))
    h = np.array([1e-6, 1e-6, 1e-4])
    if not _residuals(p, T, R, t, C, r, o, length, m, wa, wl, ax, res, tmp, wr, r_in, apx):
        return np.nan
    cost = (res * res).sum()
    lam = 1e-3
    pp = np.empty(3)
    rp = np.empty(8)
    rm = np.empty(8)
    A = np.empty((3, 3))
    Ad = np.empty((3, 3))
    Ai = np.empty((3, 3))
    g = np.empty(3)
    for _ in range(max_iter):
        _jacobian(p, h, T, R, t, C, r, o, length, m, wa, wl, ax, J, pp, rp, rm, tmp, wr, r_in, apx)
        _normal(J, res, A, g)
        improved = False
        for _try in range(8):
            Ad[:, :] = A
            for j in range(3):
                Ad[j, j] += lam * (A[j, j] + 1e-12)
            d = _inv3(Ad, Ai)
            if d == 0.0 or not np.isfinite(d):
                lam *= 10.0
                continue
            for j in range(3):  # the step -Ad^-1 g
                pp[j] = p[j] - (Ai[j, 0] * g[0] + Ai[j, 1] * g[1] + Ai[j, 2] * g[2])
            ok = _residuals(
                pp, T, R, t, C, r, o, length, m, wa, wl, ax, res_new, tmp, wr, r_in, apx
            )
            c_new = (res_new * res_new).sum()
            if ok and c_new <= cost:
                p[:] = pp
                res[:] = res_new
                small = cost - c_new <= 1e-10 * (cost + 1e-30)
                cost = c_new
                lam = max(lam * 0.3, 1e-7)
                improved = True
                break
            lam *= 10.0
        if not improved or small:
            break
    # Covariance at the solution.
    _jacobian(p, h, T, R, t, C, r, o, length, m, wa, wl, ax, J, pp, rp, rm, tmp, wr, r_in, apx)
    _normal(J, res, A, g)
    if not abs(_det3(A)) >= 1e-300:
        return np.nan
    _inv3(A, out_cov)
    out_p[:] = p
    return np.sqrt(cost / max(2 * n_ok - 3, 1))


@njit(cache=True)
def radius_information(p, T, R, t, C, r, o, length, meas, w_across, w_along, out, wr=1.0, r_in=0.0):
    """What one frame says about the band's radius at the pivot fit ``p`` (alpha, beta, s) made
    with radius ``r``: the Gauss-Newton step of the joint fit (alpha, beta, s, r) reduced to r,

        S = J_r^T J_r - J_r^T J_p (J_p^T J_p)^-1 J_p^T J_r        (r's information, Schur)
        g = J_r^T e - J_r^T J_p (J_p^T J_p)^-1 J_p^T e             (its gradient)
        delta_r = -g / S,

    J_p, J_r the weighted residuals' derivatives by the pivot parameters and by r, e the
    residuals (unit-weight, as :func:`fit_pivot`'s). The pose that fixes S is the band's ends
    along its image axis with the trocar and the length: independent of the width. Writes
    (delta_r, S) into ``out`` (2,); returns False if the frame says nothing (S <= 0). ``meas``
    and ``r_in`` as :func:`fit_pivot`'s."""
    m = np.full((6, 2), np.nan)
    for k in range(4, meas.shape[0]):
        m[k, 0], m[k, 1] = meas[k, 0], meas[k, 1]
    apx = np.empty((2, 2))
    wa = np.empty(4)
    wl = np.empty(4)
    for k in range(4):
        if np.isfinite(meas[k, 0]) and np.isfinite(meas[k, 1]):
            m[k, 0], m[k, 1] = meas[k, 0], meas[k, 1]
            wa[k], wl[k] = w_across[k], w_along[k]
        else:
            return False  # all four corners, or nothing: a missing end pins no radius
    tmp = np.empty((4, 2))
    band_outline(p, T, R, t, C, r, o, length, tmp)
    ax = np.empty(2)
    ax[0] = m[0, 0] + m[1, 0] - m[2, 0] - m[3, 0]
    ax[1] = m[0, 1] + m[1, 1] - m[2, 1] - m[3, 1]
    an = np.sqrt(ax[0] * ax[0] + ax[1] * ax[1])
    if an < 1e-12:
        return False
    ax /= an
    res = np.empty(8)
    if not _residuals(p, T, R, t, C, r, o, length, m, wa, wl, ax, res, tmp, wr, r_in, apx):
        return False
    J = np.empty((8, 3))
    h = np.array([1e-6, 1e-6, 1e-4])
    pp = np.empty(3)
    rp = np.empty(8)
    rm = np.empty(8)
    _jacobian(p, h, T, R, t, C, r, o, length, m, wa, wl, ax, J, pp, rp, rm, tmp, wr, r_in, apx)
    hr = 1e-4
    _residuals(p, T, R, t, C, r + hr, o, length, m, wa, wl, ax, rp, tmp, wr, r_in, apx)
    _residuals(p, T, R, t, C, r - hr, o, length, m, wa, wl, ax, rm, tmp, wr, r_in, apx)
    Jr = (rp - rm) / (2 * hr)
    A = np.empty((3, 3))
    Jte = np.empty(3)
    _normal(J, res, A, Jte)
    if not abs(_det3(A)) >= 1e-300:
        return False
    Ai = np.empty((3, 3))
    _inv3(A, Ai)
    B = np.zeros(3)  # J^T J_r
    for a in range(3):
        for i in range(8):
            B[a] += J[i, a] * Jr[i]
    S = (Jr * Jr).sum()
    g = (Jr * res).sum()
    for a in range(3):
        Ainv_B = Ai[a, 0] * B[0] + Ai[a, 1] * B[1] + Ai[a, 2] * B[2]
        S -= B[a] * Ainv_B
        g -= Ainv_B * Jte[a]
    if not S > 0:
        return False
    out[0] = -g / S
    out[1] = S
    return True


@njit(cache=True)
def covered(flat, K_inv, R, C, T, tip, o, r, jaw_r, margin, depth, out):
    """Which corners' viewing rays pass within ``margin`` of the other instrument, nearer the
    camera than ``depth``: ``flat`` (4, 2) flattened pixels of the ideal camera ``K_inv``
    (its inverse intrinsics); the other instrument
    a cylinder about its axis from its trocar ``T`` to its ``tip`` (box frame), of radius ``r``
    up to ``o`` before the tip (its band's distal end) and ``jaw_r`` beyond (its jaws); R the
    box-to-camera rotation, C the camera centre (box frame). ``out`` (4,) bool. For each ray
    C + lam q (q unit) and the axis T + mu e (mu in [0, n]): the closest approach, mu clipped
    to the segment, lam the ray depth of the axis point's foot."""
    ex, ey, ez = tip[0] - T[0], tip[1] - T[1], tip[2] - T[2]
    n = math.sqrt(ex * ex + ey * ey + ez * ez)
    ex, ey, ez = ex / n, ey / n, ez / n
    wx, wy, wz = C[0] - T[0], C[1] - T[1], C[2] - T[2]
    de = ex * wx + ey * wy + ez * wz
    for k in range(4):
        # The ray in the box frame: R^T (x, y, 1), normalised.
        u, v = flat[k, 0], flat[k, 1]
        x = K_inv[0, 0] * u + K_inv[0, 1] * v + K_inv[0, 2]
        y = K_inv[1, 1] * v + K_inv[1, 2]
        qx = R[0, 0] * x + R[1, 0] * y + R[2, 0]
        qy = R[0, 1] * x + R[1, 1] * y + R[2, 1]
        qz = R[0, 2] * x + R[1, 2] * y + R[2, 2]
        qn = math.sqrt(qx * qx + qy * qy + qz * qz)
        qx, qy, qz = qx / qn, qy / qn, qz / qn
        b = qx * ex + qy * ey + qz * ez
        dr = qx * wx + qy * wy + qz * wz
        den = max(1.0 - b * b, 1e-9)
        mu = min(max((de - b * dr) / den, 0.0), n)
        px, py, pz = T[0] + mu * ex - C[0], T[1] + mu * ey - C[1], T[2] + mu * ez - C[2]
        lam = qx * px + qy * py + qz * pz  # the axis point's depth along the ray
        gx, gy, gz = lam * qx - px, lam * qy - py, lam * qz - pz
        gap = math.sqrt(gx * gx + gy * gy + gz * gz)
        radius = jaw_r if mu > n - o else r
        out[k] = gap < radius + margin and lam < depth
    return out


@njit(cache=True)
def end_shifts(meas, tip, T, R, t, C, r, o, length, expected, out):
    """How far each end's measured corners ``meas`` (4, 2) lie from the outline of the band
    whose tip is at ``tip`` (box frame; the shaft from the trocar ``T`` through it): the mean
    distance of the distal corners into ``out[0]``, of the proximal into ``out[1]`` (ideal
    normalised units; NaN where a corner is missing). ``expected`` (4, 2) gets the outline."""
    d0, d1, d2 = tip[0] - T[0], tip[1] - T[1], tip[2] - T[2]
    n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    p = np.empty(3)
    p[0] = math.atan2(-d0 / n, d1 / n)  # estimators.pivot_of_direction (Eq. 4)
    p[1] = math.asin(max(-1.0, min(1.0, d2 / n)))
    p[2] = n
    _outline(p, T, R, t, C, r, o, length, expected)
    for e in range(2):
        s = 0.0
        for k in range(2 * e, 2 * e + 2):
            dx, dy = meas[k, 0] - expected[k, 0], meas[k, 1] - expected[k, 1]
            s += math.sqrt(dx * dx + dy * dy)
        out[e] = 0.5 * s


@njit(cache=True)
def normalise(K_inv, flat, out):
    """Flattened pixels ``flat`` (N, 2) of the ideal camera (inverse intrinsics ``K_inv``) ->
    ideal normalised coordinates into ``out`` (N, 2): y = (v - cy) / fy, x = (u - cx - skew y)
    / fx, written with K_inv's entries (NaN rows stay NaN)."""
    for k in range(flat.shape[0]):
        u, v = flat[k, 0], flat[k, 1]
        out[k, 1] = K_inv[1, 1] * v + K_inv[1, 2]
        out[k, 0] = K_inv[0, 0] * u + K_inv[0, 1] * v + K_inv[0, 2]


# The fit read as a tip: written out so that the estimator's per-frame step makes no small
# numpy calls (each costs about a microsecond).
@njit(cache=True)
def fit_tip(p, T, cov, scale, z, Rz, J):
    """A pivot fit ``p`` = (alpha, beta, s) with covariance ``cov`` (3, 3) as a measurement of
    the tip: z = T + s d(alpha, beta) (Eq. 5) into ``z`` (3,) and J cov J^T ``scale`` into
    ``Rz`` (3, 3), J = d tip / d p (written into ``J`` (3, 3))."""
    a, b, s = p[0], p[1], p[2]
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    z[0] = T[0] - s * sa * cb
    z[1] = T[1] + s * ca * cb
    z[2] = T[2] + s * sb
    J[0, 0], J[0, 1], J[0, 2] = -s * ca * cb, s * sa * sb, -sa * cb
    J[1, 0], J[1, 1], J[1, 2] = -s * sa * cb, -s * ca * sb, ca * cb
    J[2, 0], J[2, 1], J[2, 2] = 0.0, s * cb, sb
    for i in range(3):
        for j in range(3):
            v = 0.0
            for k in range(3):
                for m in range(3):
                    v += J[i, k] * cov[k, m] * J[j, m]
            Rz[i, j] = v * scale


@njit(cache=True)
def hidden(flat, K_inv, R, C, x, dt, T, o, length, own, xo, dto, To, oo, lengtho, ro, jaw_r,
           margin, tipo, out):  # fmt: skip
    """``ModelEstimator.hidden_corners`` in one call: which corners ``flat`` (4, 2) of a band
    the other instrument may cover, each filter's tip carried ``dt`` / ``dto`` s ahead on its
    velocity (states ``x``, ``xo`` (6,)): none if a corner is missing or the other's band is
    not yet beyond its trocar (``To``, its tip offset ``oo`` and band length ``lengtho``);
    else :func:`covered` of the other's shaft (radius ``ro``, jaws ``jaw_r``) nearer the camera
    than this band's centre (``own``: this band's filter has a state; else any depth). ``tipo``
    (3,) gets the other's tip; ``out`` (4,) bool."""
    for k in range(4):
        out[k] = False
    for k in range(4):
        if not (np.isfinite(flat[k, 0]) and np.isfinite(flat[k, 1])):
            return out
    h = max(dto, 0.0)
    for i in range(3):
        tipo[i] = xo[i] + xo[i + 3] * h
    d0, d1, d2 = tipo[0] - To[0], tipo[1] - To[1], tipo[2] - To[2]
    if math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < oo + lengtho:
        return out
    depth = np.inf  # this band's depth unknown yet: the other may be in front
    if own:
        h = max(dt, 0.0)
        t0, t1, t2 = x[0] + x[3] * h, x[1] + x[4] * h, x[2] + x[5] * h
        d0, d1, d2 = t0 - T[0], t1 - T[1], t2 - T[2]
        s = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-12
        c = o + length / 2.0
        b0, b1, b2 = t0 - d0 / s * c - C[0], t1 - d1 / s * c - C[1], t2 - d2 / s * c - C[2]
        depth = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    return covered(flat, K_inv, R, C, To, tipo, oo, ro, jaw_r, margin, depth, out)


@njit(cache=True)
def plausible(p, T, o, length, lo, hi):
    """``ModelEstimator._plausible``: the pose's whole band beyond the trocar (insertion
    ``p[2]`` at least ``o + length``) and its tip T + p[2] d(p) within [``lo``, ``hi``]."""
    if p[2] < o + length:
        return False
    cb = np.cos(p[1])  # d(p): direction()'s Eq. 4, without its array
    d = (-np.sin(p[0]) * cb, np.cos(p[0]) * cb, np.sin(p[1]))
    for i in range(3):
        v = T[i] + p[2] * d[i]
        if not (v >= lo[i] and v <= hi[i]):
            return False
    return True


# The run kernels (kernels.MODULES names them) as built ahead of time, when they were built
# from this source (lapsight.kernels); else numba's JIT of them, as defined above.
_kernels.run_all(globals())


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, with the argument types the model
    estimator passes (a kernel is compiled, and cached, once per signature: ``fit_pivot`` with
    its ``wr`` given, as the estimator calls it)."""
    direction(0.0, -0.7, np.empty(3))
    T = np.array([-120.0, -130.0, 170.0])
    R = np.diag([1.0, -1.0, -1.0])
    t = np.array([0.0, 0.0, 250.0])
    C = -R.T @ t
    p = np.array([0.0, -0.7, 200.0])
    meas = np.full((6, 2), np.nan)  # the corners, then the ends' apexes
    band_outline(p, T, R, t, C, 2.5, 15.0, 20.0, meas)
    band_apex(p, T, R, t, C, 2.5, 2.4, 15.0, 20.0, meas[4:])
    w = np.ones(4)
    fit_pivot(
        p, T, R, t, C, 2.5, 15.0, 20.0, meas, w, w, 5, np.empty(3), np.empty((3, 3)), 1.0, 2.4
    )
    radius_information(p, T, R, t, C, 2.5, 15.0, 20.0, meas, w, w, np.empty(2), 1.0, 2.4)
    covered(meas, np.eye(3), R, C, T, T + np.array([0.0, 200.0, -150.0]), 15.0, 2.5, 7.75, 1.0,
            1e9, np.zeros(4, np.bool_))  # fmt: skip
    x6 = np.zeros(6)
    hidden(meas, np.eye(3), R, C, x6, 0.04, T, 15.0, 20.0, True, x6, 0.04, T, 15.0, 20.0, 2.5,
           7.75, 1.0, np.empty(3), np.zeros(4, np.bool_))  # fmt: skip
    plausible(p, T, 15.0, 20.0, np.full(3, -1e3), np.full(3, 1e3))
    fit_tip(p, T, np.eye(3), 1.0, np.empty(3), np.empty((3, 3)), np.empty((3, 3)))
    end_shifts(meas[:4].copy(), p, T, R, t, C, 2.5, 15.0, 20.0, np.empty((4, 2)), np.empty(2))
    for n in (4, 2):  # the corners, the ends' apexes
        normalise(np.eye(3), np.zeros((n, 2)), np.empty((n, 2)))
