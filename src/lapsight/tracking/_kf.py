"""Compiled step of the band corners' filter (:class:`lapsight.tracking.kalman.CornerKalman`):
eight independent constant-velocity filters, one per image coordinate of the four corners.

Hand-written (numba) for the same reason as the filter itself (its module's docstring): a
measurement of any subset of the coordinates. In numpy the step is a dozen array operations on
(8, 2) arrays, whose per-call overhead, not the arithmetic, is the cost; these loops do the
same sums one coordinate at a time.

Per coordinate, state x = (position, velocity), px and px/s (Labbe's notation):

    predict:  x <- F x,  P <- F P F^T + Q,   F = [[1, dt], [0, c]],
              Q = q [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]   (white-noise acceleration)
    update:   S = P00 + r,  K = P[:, 0] / S,  x <- x + K (z - x0),  P <- P - K P[0, :]

with c = exp(-damping dt) while coasting, else 1.
"""

from __future__ import annotations

import numpy as np

from lapsight.kernels import kernels

#: numba's JIT, or the run kernels built ahead of time (:mod:`lapsight.kernels`).
_kernels = kernels("track")
njit = _kernels.njit


@njit(cache=True)
def ck_predict(x, P, dt, c, q):
    """In place: each coordinate's state ``x`` (8, 2) and covariance ``P`` (8, 2, 2) a step
    of ``dt`` s on (the velocity times ``c``; ``q`` the acceleration's variance)."""
    q00, q01, q11 = q * (dt**4 / 4), q * (dt**3 / 2), q * dt**2
    for i in range(x.shape[0]):
        v = x[i, 1]
        x[i, 0] = x[i, 0] + dt * v
        x[i, 1] = c * v
        f00 = P[i, 0, 0] + dt * P[i, 1, 0]  # F P
        f01 = P[i, 0, 1] + dt * P[i, 1, 1]
        f10 = c * P[i, 1, 0]
        f11 = c * P[i, 1, 1]
        P[i, 0, 0] = f00 + dt * f01 + q00  # (F P) F^T + Q
        P[i, 0, 1] = c * f01 + q01
        P[i, 1, 0] = f10 + dt * f11 + q01
        P[i, 1, 1] = c * f11 + q11


@njit(cache=True)
def ck_update(x, P, z, known, r):
    """In place: each coordinate measured at ``z`` (8,) (those finite whose corner is
    ``known`` (4,)) with variance ``r`` corrects its state and covariance; returns whether any
    was measured."""
    measured = False
    for i in range(x.shape[0]):
        if not (np.isfinite(z[i]) and known[i // 2]):
            continue
        measured = True
        p00, p01, p10 = P[i, 0, 0], P[i, 0, 1], P[i, 1, 0]
        S = p00 + r  # H P H^T + R
        k0, k1 = p00 / S, p10 / S  # P H^T S^-1
        y = z[i] - x[i, 0]
        x[i, 0] += k0 * y
        x[i, 1] += k1 * y
        P[i, 0, 0] = p00 - k0 * p00  # (I - K H) P
        P[i, 0, 1] = p01 - k0 * p01
        P[i, 1, 0] = p10 - k1 * p00
        P[i, 1, 1] = P[i, 1, 1] - k1 * p01
    return measured


# The run kernels (kernels.MODULES names them) as built ahead of time, when they were built
# from this source (lapsight.kernels); else numba's JIT of them, as defined above.
_kernels.run_all(globals())


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, with the tracker's argument
    types."""
    x, P = np.zeros((8, 2)), np.zeros((8, 2, 2))
    ck_predict(x, P, 0.04, 1.0, 1.0)
    ck_update(x, P, np.zeros(8), np.ones(4, np.bool_), 0.25)
