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
    for k in range(n):
        c = kind[k]
        if c == LOST:
            continue
        if c == START:
            x = np.zeros(6)
            x[:3] = z[k]
            P = np.zeros((6, 6))
            for i in range(3):
                P[i, i] = PRIOR_POS_VAR
                P[i + 3, i + 3] = PRIOR_VEL_VAR
        else:
            _transition(dt[k], decay[k], q, F, Q)
            x = F @ xf[k - 1]
            P = F @ Pf[k - 1] @ F.T + Q
        xp[k] = x
        Pp[k] = P
        if c != COAST:  # START or FIT (LOST went on above)
            S = np.ascontiguousarray(P[:3, :3]) + R[k] / lam[k]
            PH = np.ascontiguousarray(P[:, :3])
            K = PH @ np.linalg.inv(S)
            x = x + K @ (z[k] - x[:3])
            P = P - K @ PH.T
            P = 0.5 * (P + P.T)
        xf[k] = x
        Pf[k] = P
    # Backward, from each chain's end (the session's last frame, or the one before a cut).
    Pn = np.zeros((6, 6))
    for k in range(n - 1, -1, -1):
        if kind[k] == LOST:
            xs[k, :] = np.nan
            Ps[k, :, :] = np.nan
            continue
        if k == n - 1 or kind[k + 1] == LOST or kind[k + 1] == START:
            xs[k] = xf[k]
            Pk = Pf[k].copy()
        else:
            _transition(dt[k + 1], decay[k + 1], q, F, Q)
            C = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])
            xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
            Pk = Pf[k] + C @ (Pn - Pp[k + 1]) @ C.T
        Pn = Pk
        for i in range(3):
            for j in range(3):
                Ps[k, i, j] = 0.5 * (Pk[i, j] + Pk[j, i])
    for k in range(n):
        d2[k] = np.nan
        if kind[k] != START and kind[k] != FIT:
            continue
        Rt = R[k] / lam[k]
        A = Rt - Ps[k]
        if np.linalg.det(A) <= 0.0:  # the frame alone placed the tip: nothing to judge it by
            d2[k] = 0.0
            continue
        Ai = np.linalg.inv(A)
        v = Rt @ (Ai @ (z[k] - xs[k, :3]))
        d2[k] = v @ np.linalg.solve(Rt @ Ai @ Rt - Rt + R[k], v)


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


# The run kernels as built ahead of time, when they were built from this source
# (lapsight.kernels); else numba's JIT of them, as defined above.
irls = _kernels.run(irls)


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel now."""
    n = 3
    kind = np.array([START, FIT, COAST], np.int64)
    R = np.ascontiguousarray(np.tile(np.eye(3), (n, 1, 1)))
    irls(kind, np.full(n, 0.04), np.ones(n), np.zeros((n, 3)), R, np.ones(n), 4e4, 16.0, 1,
         np.empty((n, 6)), np.empty((n, 3, 3)), np.empty(n))  # fmt: skip
