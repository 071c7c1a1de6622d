"""A constant-velocity Kalman filter of the tip in 3D (box frame, mm), with a full 3x3
measurement covariance per frame.

The model fit measures the tip far better across the viewing ray than along it (depth comes
from a band 18 px wide): the filter takes each frame's covariance as it is, so it averages depth
over many frames while following lateral motion at once. Written out (6 states, a few 3x3 and
6x6 products) rather than with cv2.KalmanFilter because R changes every frame and the update is
the textbook one (Kalman 1960; notation as in Labbe's "Kalman and Bayesian Filters in Python").
The step itself is compiled, with the session smoother's own model and algebra
(``_rts.kf_predict``, ``kf_update``, ``kf_distance``): as numpy calls on 6 x 6 matrices it was a
fifth of the estimator's per-frame time (docs/pose3d.md).

State x = (position (3,), velocity (3,)); white-noise acceleration of standard deviation
``accel_mm_s2`` (the process noise, tuned on the synthetic box-edges scenario: docs/pose3d.md).
"""

from __future__ import annotations

import math

import numpy as np

from lapsight.pose import _rts


class TipKalman:
    """Tip position and velocity; ``predict(dt)``, ``update(z, R)``; ``damping_per_s`` slows the
    velocity while only predicting (an instrument hidden by the other usually slows down)."""

    def __init__(self, accel_mm_s2: float = 300.0, damping_per_s: float = 2.0) -> None:
        self.q = float(accel_mm_s2) ** 2  # the compiled step takes floats
        self.damping = float(damping_per_s)
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.initialised = False
        self._F = np.eye(6)
        self._Q = np.zeros((6, 6))
        # Scratch of the compiled step (_rts.kf_*): a step allocates nothing.
        self._v6 = np.empty(6)
        self._m66 = np.empty((6, 6))
        self._ikh = np.empty((6, 6))
        self._K = np.empty((6, 3))
        self._KR = np.empty((6, 3))
        self._m33 = np.empty((3, 3))
        self._i33 = np.empty((3, 3))
        self._w33 = np.empty((3, 3))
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
        # F = [[I, dt I], [0, decay I]]; Q of white-noise acceleration, [[dt^4/4, dt^3/2],
        # [dt^3/2, dt^2]] q per axis; the smoother gets the transition that was applied.
        decay = math.exp(-self.damping * dt) if coasting else 1.0
        _rts.kf_predict(
            self.x, self.P, self._F, self._Q, float(dt), self.q, decay, self._v6, self._m66
        )
        self.last_prediction = (self.x.copy(), self.P.copy(), self._F.copy())
        return self.x[:3].copy()

    def update(self, z: np.ndarray, R: np.ndarray) -> None:
        """Take the measurement ``z`` (3,) of the position with covariance ``R`` (3, 3)."""
        # K = P H^T (H P H^T + R)^-1, x += K (z - H x), P = (I - K H) P (I - K H)^T + K R K^T
        # (Joseph form: stays symmetric). A measurement whose covariance is not finite is no
        # measurement: the state stays as it was.
        code = _rts.kf_update(
            self.x, self.P, np.ascontiguousarray(z, np.float64),
            np.ascontiguousarray(R, np.float64), self._K, self._KR, self._m33, self._i33,
            self._w33, self._ikh, self._m66,
        )  # fmt: skip
        if code == 1:
            raise np.linalg.LinAlgError("TipKalman.update: singular innovation covariance")

    def distance2(self, z: np.ndarray, R: np.ndarray) -> float:
        """The squared Mahalanobis distance of the measurement ``z`` (3,) of covariance ``R``
        from the predicted position: (z - H x)^T (H P H^T + R)^-1 (z - H x)."""
        e = np.ascontiguousarray(z, np.float64) - self.x[:3]
        return float(
            _rts.kf_distance(
                self.P, np.ascontiguousarray(R, np.float64), e, self._m33, self._i33, self._w33
            )
        )

    @property
    def position(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def position_cov(self) -> np.ndarray:
        return self.P[:3, :3].copy()
