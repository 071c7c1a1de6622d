"""Compiled core of the offline session smoother (:class:`lapsight.pose.smoother.SessionSmoother`):
one instrument's whole session through the estimator's 3D filter and a Rauch-Tung-Striebel pass,
each fit's covariance divided by a robust weight, and each fit's distance from what all the
*other* frames say of it.

Hand-written (numba) because it must be the estimator's own filter (``kalman3d.TipKalman``: its
constant-velocity model, the velocity's decay while coasting, the chain cut where the tip was
lost or the filter started anew) run over tens of thousands of frames several times per session.
filterpy's ``rts_smoother`` is a Python loop over numpy calls (about a hundred times slower at
this size), takes one transition for all steps, and has neither per-frame weights nor cuts.

Model (docs/pose3d.md), state x = (position, velocity) in mm and mm/s:

    x_k = F_k x_k-1 + G_k a_k,   a_k ~ N(0, q I),
    z_k = H x_k + v_k,           v_k ~ N(0, R_k / lambda_k),
    F_k = [[I, dt I], [0, c_k I]],   G_k = [dt^2/2 I, dt I]^T,   H = [I 0]

with c_k = exp(-damping dt) while coasting (no fit in the frame before), else 1, so that
Q_k = G_k G_k^T q is ``TipKalman.predict``'s; z_k, R_k frame k's pivot fit as a tip and its
covariance; lambda_k in (0, 1] the fit's robust weight.
"""

from __future__ import annotations

import numpy as np

from lapsight.kernels import kernels

#: numba's JIT, or the run kernels built ahead of time (:mod:`lapsight.kernels`).
_kernels = kernels("rts")
njit = _kernels.njit

#: What a frame is to the filter: no tip (the chain is cut), the first of a chain (a diffuse
#: prior, then its fit), predicted and updated by a fit, predicted only.
LOST, START, FIT, COAST = 0, 1, 2, 3
#: The diffuse prior of a chain's first state: position variance (mm^2; a metre) and velocity
#: variance ((mm/s)^2; the 100 mm/s of the estimator's reset).
PRIOR_POS_VAR = 1e6
PRIOR_VEL_VAR = 1e4


@njit(cache=True)
def _transition(dt, c, q, F, Q):
    """F and Q of one step (``TipKalman.predict``'s, written out per axis)."""
    F[:] = 0.0
    Q[:] = 0.0
    for i in range(3):
        F[i, i] = 1.0
        F[i, i + 3] = dt
        F[i + 3, i + 3] = c
        Q[i, i] = 0.25 * dt**4 * q
        Q[i, i + 3] = 0.5 * dt**3 * q
        Q[i + 3, i] = 0.5 * dt**3 * q
        Q[i + 3, i + 3] = dt**2 * q


# The matrix algebra below is written out in loops. numba's matrix products and np.linalg
# call BLAS and LAPACK through scipy, whose import alone costs a run's start-up 0.2 s
# (lapsight.kernels); these are 6 x 6 at most.
@njit(cache=True)
def _mm(A, B, out):
    """out = A B (``B`` may be a transposed view: ``_mm(A, B.T, out)`` is A B^T)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(cache=True)
def _mv(A, x, out):
    """out = A x."""
    for i in range(A.shape[0]):
        s = 0.0
        for k in range(A.shape[1]):
            s += A[i, k] * x[k]
        out[i] = s


@njit(cache=True)
def _inv(A, out, work):
    """A^-1 into ``out`` by Gauss-Jordan elimination with partial pivoting (``work``: an array of
    A's shape); returns det(A), 0 (``out`` not the inverse) when A is singular."""
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            work[i, j] = A[i, j]
            out[i, j] = 1.0 if i == j else 0.0
    det = 1.0
    for c in range(n):
        p, best = c, abs(work[c, c])
        for r in range(c + 1, n):
            if abs(work[r, c]) > best:
                p, best = r, abs(work[r, c])
        if not best > 0.0 or not np.isfinite(best):
            return 0.0
        if p != c:
            for j in range(n):
                work[c, j], work[p, j] = work[p, j], work[c, j]
                out[c, j], out[p, j] = out[p, j], out[c, j]
            det = -det
        piv = work[c, c]
        det *= piv
        for j in range(n):
            work[c, j] /= piv
            out[c, j] /= piv
        for r in range(n):
            f = work[r, c]
            if r != c and f != 0.0:
                for j in range(n):
                    work[r, j] -= f * work[c, j]
                    out[r, j] -= f * out[c, j]
    return det


# The causal filter's step (``kalman3d.TipKalman``, docs/pose3d.md step 3): the same model and
# the same algebra as the smoother's above, written out so that the estimator's per-frame step
# allocates nothing and makes no small numpy calls (each costs about a microsecond; on 6 x 6
# matrices these were a fifth of the step).
@njit(cache=True)
def kf_predict(x, P, F, Q, dt, q, decay, tmp6, tmp66):
    """The prediction over ``dt`` s, in place: x = F x, P = F P F^T + Q (F and Q of
    :func:`_transition`, written into ``F``, ``Q`` (6, 6); ``decay`` the velocity's c)."""
    _transition(dt, decay, q, F, Q)
    _mv(F, x, tmp6)
    x[:] = tmp6
    _mm(F, P, tmp66)
    _mm(tmp66, F.T, P)
    P += Q


@njit(cache=True)
def kf_distance(P, R, innov, tmp33, inv33, work33):
    """The squared Mahalanobis distance innov^T (H P H^T + R)^-1 innov of a position
    measurement (covariance ``R`` (3, 3)) from the prediction (``P`` (6, 6)); inf if the sum
    is singular."""
    for i in range(3):
        for j in range(3):
            tmp33[i, j] = P[i, j] + R[i, j]
    if _inv(tmp33, inv33, work33) == 0.0:
        return np.inf
    s = 0.0
    for i in range(3):
        for j in range(3):
            s += innov[i] * inv33[i, j] * innov[j]
    return s


@njit(cache=True)
def kf_update(x, P, z, R, K, KR, tmp33, inv33, work33, IKH, tmp66):
    """The update with the position ``z`` (3,) of covariance ``R`` (3, 3), in place (Joseph
    form, which keeps P symmetric): K = P H^T (H P H^T + R)^-1, x += K (z - H x),
    P = (I - K H) P (I - K H)^T + K R K^T. Returns 0, or, with nothing changed, 2 if
    H P H^T + R is not finite and 1 if it is singular."""
    for i in range(3):
        for j in range(3):
            tmp33[i, j] = P[i, j] + R[i, j]
            if not np.isfinite(tmp33[i, j]):
                return 2
    if _inv(tmp33, inv33, work33) == 0.0:
        return 1
    _mm(P[:, :3], inv33, K)
    e0, e1, e2 = z[0] - x[0], z[1] - x[1], z[2] - x[2]
    for i in range(6):
        x[i] += K[i, 0] * e0 + K[i, 1] * e1 + K[i, 2] * e2
        for j in range(6):
            IKH[i, j] = (1.0 if i == j else 0.0) - (K[i, j] if j < 3 else 0.0)
    _mm(IKH, P, tmp66)
    _mm(tmp66, IKH.T, P)
    _mm(K, R, KR)
    _mm(KR, K.T, tmp66)
    P += tmp66
    return 0


@njit(cache=True)
def smooth(kind, dt, decay, z, R, lam, q, xs, Ps, d2):
    """One instrument's whole session: forward filter, RTS backward pass, deleted residuals.

    In: ``kind`` (N,) int64 (LOST, START, FIT, COAST); ``dt`` (N,) s since the frame before;
    ``decay`` (N,) the velocity's factor c_k; ``z`` (N, 3) and ``R`` (N, 3, 3) the fits (not
    read where ``kind`` is COAST or LOST); ``lam`` (N,) their weights; ``q`` the process noise
    (mm/s^2)^2. Out: ``xs`` (N, 6) the smoothed states x_k|n (NaN where LOST), ``Ps``
    (N, 3, 3) their position covariances, ``d2`` (N,) each fit's squared Mahalanobis distance
    from the prediction of all the other frames (NaN where there is no fit).

    Forward (Kalman 1960) and backward (Rauch, Tung and Striebel 1965):

        x_k|k-1 = F_k x_k-1|k-1,                  P_k|k-1 = F_k P_k-1|k-1 F_k^T + Q_k
        K_k = P_k|k-1 H^T (H P_k|k-1 H^T + R_k / lambda_k)^-1
        x_k|k = x_k|k-1 + K_k (z_k - H x_k|k-1),  P_k|k = (I - K_k H) P_k|k-1
        C_k = P_k|k F_k+1^T P_k+1|k^-1
        x_k|n = x_k|k + C_k (x_k+1|n - x_k+1|k),  P_k|n = P_k|k + C_k (P_k+1|n - P_k+1|k) C_k^T

    Deleted residual (the fit judged by every other frame, before and after it). Let the other
    frames predict z_k with mean m and covariance P⁻; taking z_k with R~ = R_k / lambda_k
    gives x_k|n. With e = z_k - H x_k|n and S = H P_k|n H^T, the Gaussian update gives
    R~ - S = R~ (P⁻ + R~)^-1 R~, hence

        z_k - m = R~ (R~ - S)^-1 e,     P⁻ = R~ (R~ - S)^-1 R~ - R~,
        d2_k = (z_k - m)^T (P⁻ + R_k)^-1 (z_k - m),

    in the fit's own, unweighted R_k: chi-square with 3 degrees of freedom if the fit is as
    good as it says."""
    n = kind.shape[0]
    xf = np.zeros((n, 6))
    Pf = np.zeros((n, 6, 6))
    xp = np.zeros((n, 6))
    Pp = np.zeros((n, 6, 6))
    F = np.zeros((6, 6))
    Q = np.zeros((6, 6))
    x = np.zeros(6)
    P = np.zeros((6, 6))
    # Work arrays, allocated once.
    S, Si, W3 = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    T3, U3 = np.empty((3, 3)), np.empty((3, 3))
    PH, K = np.empty((6, 3)), np.empty((6, 3))
    T6, U6, C, W6 = np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6))
    r3, t3, v = np.empty(3), np.empty(3), np.empty(3)
    t6, d6 = np.empty(6), np.empty(6)
    for k in range(n):
        c = kind[k]
        if c == LOST:
            continue
        if c == START:
            x[:] = 0.0
            x[:3] = z[k]
            P[:, :] = 0.0
            for i in range(3):
                P[i, i] = PRIOR_POS_VAR
                P[i + 3, i + 3] = PRIOR_VEL_VAR
        else:
            _transition(dt[k], decay[k], q, F, Q)
            _mv(F, xf[k - 1], x)
            _mm(F, Pf[k - 1], T6)
            _mm(T6, F.T, P)
            P += Q
        xp[k] = x
        Pp[k] = P
        if c != COAST:  # START or FIT (LOST went on above)
            for i in range(3):
                for j in range(3):
                    S[i, j] = P[i, j] + R[k, i, j] / lam[k]
            PH[:, :] = P[:, :3]
            _inv(S, Si, W3)
            _mm(PH, Si, K)  # the gain
            for i in range(3):
                r3[i] = z[k, i] - x[i]
            _mv(K, r3, t6)
            x += t6
            _mm(K, PH.T, T6)
            for i in range(6):
                for j in range(i + 1):
                    P[i, j] = P[j, i] = 0.5 * ((P[i, j] - T6[i, j]) + (P[j, i] - T6[j, i]))
        xf[k] = x
        Pf[k] = P
    # Backward, from each chain's end (the session's last frame, or the one before a cut).
    Pn = np.zeros((6, 6))
    Pk = np.zeros((6, 6))
    for k in range(n - 1, -1, -1):
        if kind[k] == LOST:
            xs[k, :] = np.nan
            Ps[k, :, :] = np.nan
            continue
        if k == n - 1 or kind[k + 1] == LOST or kind[k + 1] == START:
            xs[k] = xf[k]
            Pk[:, :] = Pf[k]
        else:
            _transition(dt[k + 1], decay[k + 1], q, F, Q)
            _mm(Pf[k], F.T, T6)
            _inv(Pp[k + 1], U6, W6)
            _mm(T6, U6, C)  # the smoother's gain
            for i in range(6):
                d6[i] = xs[k + 1, i] - xp[k + 1, i]
            _mv(C, d6, t6)
            for i in range(6):
                xs[k, i] = xf[k, i] + t6[i]
            for i in range(6):
                for j in range(6):
                    U6[i, j] = Pn[i, j] - Pp[k + 1, i, j]
            _mm(C, U6, T6)
            _mm(T6, C.T, U6)
            for i in range(6):
                for j in range(6):
                    Pk[i, j] = Pf[k, i, j] + U6[i, j]
        Pn[:, :] = Pk
        for i in range(3):
            for j in range(3):
                Ps[k, i, j] = 0.5 * (Pk[i, j] + Pk[j, i])
    for k in range(n):
        d2[k] = np.nan
        if kind[k] != START and kind[k] != FIT:
            continue
        for i in range(3):
            for j in range(3):
                T3[i, j] = R[k, i, j] / lam[k]  # R~
                S[i, j] = T3[i, j] - Ps[k, i, j]  # R~ - S
        if not _inv(S, Si, W3) > 0.0:  # the frame alone placed the tip: nothing to judge it by
            d2[k] = 0.0
            continue
        for i in range(3):
            r3[i] = z[k, i] - xs[k, i]
        _mv(Si, r3, t3)
        _mv(T3, t3, v)  # z_k - m
        _mm(T3, Si, U3)
        _mm(U3, T3, K[:3])  # R~ (R~ - S)^-1 R~
        for i in range(3):
            for j in range(3):
                U3[i, j] = K[i, j] - T3[i, j] + R[k, i, j]  # P- + R_k
        if _inv(U3, Si, W3) == 0.0:
            continue
        _mv(Si, v, t3)
        d2[k] = v[0] * t3[0] + v[1] * t3[1] + v[2] * t3[2]


@njit(cache=True)
def irls(kind, dt, decay, z, R, lam, q, chi2, iterations, xs, Ps, d2):
    """The session smoother's robust passes (``smoother.SessionSmoother``): :func:`smooth`, then
    each fit's weight lambda_k = min(1, chi2 / d2_k) from its deleted distance, up to
    ``iterations`` times, stopping once no weight moves by 1e-3. ``lam`` (N,): in, the starting
    weights (ones); out, the final ones. One compiled call: the live window smoother runs it
    every frame, where numpy's per-call overhead on 25-frame arrays would cost more than the
    passes themselves."""
    n = kind.shape[0]
    for it in range(iterations + 1):
        smooth(kind, dt, decay, z, R, lam, q, xs, Ps, d2)
        if it == iterations:
            return
        moved = 0.0
        for k in range(n):
            new = chi2 / d2[k] if np.isfinite(d2[k]) and d2[k] > chi2 else 1.0
            moved = max(moved, abs(new - lam[k]))
        if moved < 1e-3:  # the weights stand: this pass's smoothing is the answer
            return
        for k in range(n):
            lam[k] = chi2 / d2[k] if np.isfinite(d2[k]) and d2[k] > chi2 else 1.0


# The fixed-lag smoother (``smoother.LagSmoother``, docs/pose3d.md step 4) over its ring of the
# last frames' filter states: written out for the same reason as the filter's step (its numpy
# version, a 6 x 6 inverse and a dozen small products a frame, was 4 % of a tracking run).
@njit(cache=True)
def lag_gain(P_f, F, P_p, G, tmp66, inv66, work66):
    """The smoother's gain C_k = P_k|k F_k+1^T P_k+1|k^-1 into ``G`` (6, 6), from the frame's
    filtered covariance ``P_f``, the next step's transition ``F`` and predicted covariance
    ``P_p``; returns det(P_p), 0 (``G`` not set: the chain is cut there) if it is singular."""
    det = _inv(P_p, inv66, work66)
    if det == 0.0:
        return 0.0
    _mm(P_f, F.T, tmp66)
    _mm(tmp66, inv66, G)
    return det


@njit(cache=True)
def lag_back(xf, xp, G, joined, head, count, out, tmp6):
    """The smoothed state of the ring's oldest frame (slot ``head`` of the ``count`` frames
    waiting; the ring's slots wrap at its length) into ``out`` (6,): backward over its chain
    (the frames joined to the next by a gain, ``joined``) from the chain's far end,
    x_k|n = x_k|k + C_k (x_k+1|n - x_k+1|k); ``xf`` the filtered states, ``xp`` each frame's
    prediction from the frame before. Returns the chain's length."""
    cap = xf.shape[0]
    m = 1
    k = head
    while m < count and joined[k]:
        k = (k + 1) % cap
        m += 1
    for r in range(6):
        out[r] = xf[k, r]
    for j in range(m - 2, -1, -1):
        kk = (head + j) % cap
        nxt = (kk + 1) % cap
        for r in range(6):
            tmp6[r] = out[r] - xp[nxt, r]
        for r in range(6):
            s = 0.0
            for c in range(6):
                s += G[kk, r, c] * tmp6[c]
            out[r] = xf[kk, r] + s
    return m


# The run kernels (kernels.MODULES names them) as built ahead of time, when they were built
# from this source (lapsight.kernels); else numba's JIT of them, as defined above.
_kernels.run_all(globals())


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, with the argument types the
    session smoother and the causal filter pass."""
    n = 3
    kind = np.array([START, FIT, COAST], np.int64)
    R = np.ascontiguousarray(np.tile(np.eye(3), (n, 1, 1)))
    irls(kind, np.full(n, 0.04), np.ones(n), np.zeros((n, 3)), R, np.ones(n), 4e4, 16.0, 1,
         np.empty((n, 6)), np.empty((n, 3, 3)), np.empty(n))  # fmt: skip
    x, P, R3, e66 = np.zeros(6), np.eye(6), np.eye(3), np.empty((6, 6))
    kf_predict(x, P, np.empty((6, 6)), np.empty((6, 6)), 0.04, 4e4, 1.0, np.empty(6), e66)
    e33, f33, g33 = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    kf_distance(P, R3, np.ones(3), e33, f33, g33)
    kf_update(x, P, np.ones(3), R3, np.empty((6, 3)), np.empty((6, 3)), e33, f33, g33,
              np.empty((6, 6)), e66)  # fmt: skip
    ring = np.zeros((3, 6))
    lag_gain(np.eye(6), np.eye(6), np.eye(6), np.empty((6, 6)), e66, np.empty((6, 6)),
             np.empty((6, 6)))  # fmt: skip
    lag_back(ring, ring, np.zeros((3, 6, 6)), np.zeros(3, np.bool_), 0, 1, np.empty(6),
             np.empty(6))  # fmt: skip
