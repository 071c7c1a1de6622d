"""A constant-velocity Kalman filter of the tip in 3D (box frame, mm), with a full 3x3
measurement covariance per frame.

The model fit measures the tip far better across the viewing ray than along it (depth comes
from a band 18 px wide): the filter takes each frame's covariance as it is, so it averages depth
over many frames while following lateral motion at once. Written out (6 states, a few 3x3 and
6x6 products) rather than with cv2.KalmanFilter because R changes every frame and the update is
the textbook one (Kalman 1960; notation as in Labbe's "Kalman and Bayesian Filters in Python").

State x = (position (3,), velocity (3,)); white-noise acceleration of standard deviation
``accel_mm_s2`` (the process noise, tuned on the synthetic box-edges scenario: docs/pose3d.md).
"""

from __future__ import annotations

import numpy as np


class TipKalman:
    """Tip position and velocity; ``predict(dt)``, ``update(z, R)``; ``damping_per_s`` slows the
    velocity while only predicting (an instrument hidden by the other usually slows down)."""

    def __init__(self, accel_mm_s2: float = 300.0, damping_per_s: float = 2.0) -> None:
        self.q = accel_mm_s2**2
        self.damping = damping_per_s
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.initialised = False
        self._F = np.eye(6)
        self._Q = np.zeros((6, 6))
        # The last prediction (x, P, F) for a smoother, None after a reset.
        self.last_prediction: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def reset(self, z: np.ndarray, R: np.ndarray) -> None:
        """Start at the measured position ``z`` (3,) with covariance ``R`` (3, 3), at rest."""
        self.x[:3] = z
        self.x[3:] = 0.0
        self.P[:] = 0.0
        self.P[:3, :3] = R
        self.P[3:, 3:] = np.eye(3) * 100.0**2
        self.initialised = True
        self.last_prediction = None

    def predict(self, dt: float, coasting: bool = False) -> np.ndarray:
        """Advance by ``dt`` s; returns the predicted position (3,). ``coasting``: no measurement
        came last frame, so the velocity decays."""
        F, Q = self._F, self._Q
        F[:3, 3:] = np.eye(3) * dt
        # Q of white-noise acceleration: [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] q per axis.
        q = self.q
        for k in range(3):
            Q[k, k] = 0.25 * dt**4 * q
            Q[k, k + 3] = Q[k + 3, k] = 0.5 * dt**3 * q
            Q[k + 3, k + 3] = dt**2 * q
        decay = np.exp(-self.damping * dt) if coasting else 1.0
        for k in range(3, 6):
            F[k, k] = decay  # the smoother gets the transition that was applied
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q
        self.last_prediction = (self.x.copy(), self.P.copy(), F.copy())
        return self.x[:3].copy()

    def update(self, z: np.ndarray, R: np.ndarray) -> None:
        """Take the measurement ``z`` (3,) of the position with covariance ``R`` (3, 3)."""
        S = self.P[:3, :3] + R
        K = self.P[:, :3] @ np.linalg.inv(S)  # (6, 3)
        self.x = self.x + K @ (z - self.x[:3])
        I_KH = np.eye(6)
        I_KH[:, :3] -= K
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T  # Joseph form: stays symmetric

    @property
    def position(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def position_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()
