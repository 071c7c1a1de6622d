"""A constant-velocity Kalman filter of the band's four corners, one 2-state filter per image
coordinate, run side by side (vectorised over the 8 coordinates).

Written here rather than with cv2.KalmanFilter because an occluded end hides only some of the
corners: the update must take a measurement of any subset of the eight coordinates, which a
filter with a fixed measurement matrix H cannot. The coordinates are independent under this
model, so the 16-state filter is exactly eight 2-state ones (Kalman 1960; notation as in
Labbe's "Kalman and Bayesian Filters in Python": x, P, F, Q, H, R).
"""

from __future__ import annotations

import math

import numpy as np

from lapsight.tracking import _kf

_ALL_KNOWN = np.ones(4, np.bool_)


class CornerKalman:
    """State per coordinate: position (px) and velocity (px/s) of each of 8 corner coordinates.

    ``accel_px_s2``: the white-noise acceleration's standard deviation (process noise);
    ``meas_px``: the measurement noise's standard deviation; ``damping_per_s``: how fast the
    velocity decays while only predicting (an occluded instrument is usually slowing down, and a
    long extrapolation at full speed would run away)."""

    def __init__(
        self, accel_px_s2: float = 1500.0, meas_px: float = 0.5, damping_per_s: float = 2.0
    ) -> None:
        self.q = accel_px_s2**2
        self.r = meas_px**2
        self.damping = damping_per_s
        self.x = np.zeros((8, 2))  # [position, velocity] per coordinate
        self.P = np.zeros((8, 2, 2))
        self.initialised = False

    def reset(self, corners: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Start from measured corners (4, 2) px, with an optional velocity (4, 2) px/s."""
        self.x[:, 0] = corners.reshape(8)
        self.x[:, 1] = 0.0 if velocity is None else velocity.reshape(8)
        self.P[:] = np.diag([self.r, 200.0**2])
        self.initialised = True

    def _transition(self, dt: float, coasting: bool) -> np.ndarray:
        """F for a step of ``dt`` s (the velocity decaying while ``coasting``)."""
        F = np.array([[1.0, dt], [0.0, 1.0]])
        if coasting:
            F[1, 1] = np.exp(-self.damping * dt)
        return F

    def predicted(self, dt: float, coasting: bool = False) -> np.ndarray:
        """The state (8, 2) that :meth:`predict` would give, the filter left as it is."""
        return self.x @ self._transition(dt, coasting).T

    def predict(self, dt: float, coasting: bool = False) -> np.ndarray:
        """x <- F x, P <- F P F^T + Q for a step of ``dt`` s, Q that of a white-noise
        acceleration over dt (the discretised continuous model; compiled:
        :func:`lapsight.tracking._kf.ck_predict`); returns the corners (4, 2)."""
        c = math.exp(-self.damping * dt) if coasting else 1.0
        _kf.ck_predict(self.x, self.P, float(dt), c, float(self.q))
        return self.corners

    def update(
        self, corners: np.ndarray, known: np.ndarray | None = None, meas_px: float | None = None
    ) -> np.ndarray:
        """Correct with measured corners (4, 2); ``known`` (4,) bool marks the measured ones
        (NaN rows are ignored too). H = [1, 0] per coordinate."""
        z = np.ascontiguousarray(corners, np.float64).reshape(8)
        r = self.r if meas_px is None else meas_px**2
        seen = _ALL_KNOWN if known is None else np.asarray(known, np.bool_)
        if seen.shape != (4,):  # (the compiled update reads one flag per corner, unchecked)
            raise ValueError(f"known must be 4 flags, one per corner, got shape {seen.shape}")
        # S = H P H^T + R, K = P H^T S^-1, x <- x + K y, P <- (I - K H) P (compiled:
        # lapsight.tracking._kf.ck_update).
        _kf.ck_update(self.x, self.P, z, seen, float(r))
        return self.corners

    @property
    def corners(self) -> np.ndarray:
        return self.x[:, 0].reshape(4, 2).copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.x[:, 1].reshape(4, 2).copy()
