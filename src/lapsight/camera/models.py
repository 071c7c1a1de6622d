"""Camera models with the same conventions as OpenCV, and the box frame's pose.

One class per model, each owning its geometry: ``project`` (camera-frame points -> raw pixels),
``unproject`` (raw pixels -> unit rays in the camera frame) and ``undistort_points`` (raw pixels ->
flattened, ideal-pinhole normalised coordinates, the paper's "flattening").

Conventions (those of ``cv2.fisheye`` and ``cv2.projectPoints``):

* camera frame: x right, y down, z forward (the optical axis), millimetres;
* pixels: (0, 0) is the centre of the top-left pixel, u right, v down;
* the box frame's pose in the camera frame: ``X_cam = R(rvec) @ X_box + tvec``.

``project`` and ``unproject`` are vectorised numpy re-implementations (cv2's versions cost a
Python call per array and ``cv2.fisheye.undistortPoints`` stops iterating at a coarse tolerance);
the tests check them against cv2 to well under 0.05 px.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from lapsight.errors import RigError

if TYPE_CHECKING:
    from lapsight.rig import CameraConfig

_NEWTON_STEPS = 12
#: How far off the optical axis a model is used at most, whatever its polynomial says: a
#: fisheye's equidistant model holds past 90 degrees, a pinhole's never reaches 90.
_MAX_ANGLE_FISHEYE = math.radians(175.0)
_MAX_ANGLE_PINHOLE = math.radians(89.0)


@dataclass(frozen=True, slots=True)
class Pose:
    """The box frame's pose in the camera frame: ``X_cam = R @ X_box + t``.

    Fields: ``R`` (3, 3) float64 rotation; ``t`` (3,) float64 mm; ``rvec`` (3,) float64 Rodrigues
    vector, radians.
    """

    R: np.ndarray
    t: np.ndarray
    rvec: np.ndarray

    @classmethod
    def from_rvec_tvec(cls, rvec: np.ndarray, tvec: np.ndarray) -> Pose:
        rvec = np.asarray(rvec, np.float64).reshape(3)
        R, _ = cv2.Rodrigues(rvec)
        return cls(R=R, t=np.asarray(tvec, np.float64).reshape(3).copy(), rvec=rvec.copy())

    @classmethod
    def from_R_t(cls, R: np.ndarray, t: np.ndarray) -> Pose:
        R = np.asarray(R, np.float64).reshape(3, 3)
        rvec, _ = cv2.Rodrigues(R)
        return cls(R=R.copy(), t=np.asarray(t, np.float64).reshape(3).copy(), rvec=rvec.reshape(3))

    @property
    def centre_box(self) -> np.ndarray:
        """The camera centre in the box frame, (3,) mm: C = -R^T t."""
        return -self.R.T @ self.t

    def to_camera(self, X_box: np.ndarray) -> np.ndarray:
        """Box-frame points (..., 3) mm -> camera-frame points (..., 3) mm."""
        return X_box @ self.R.T + self.t


class CameraModel(ABC):
    """A central camera with intrinsics ``K`` (3, 3) and distortion ``D``, image ``width`` x
    ``height`` pixels."""

    model: str = ""

    def __init__(self, width: int, height: int, K: np.ndarray, D: np.ndarray) -> None:
        self.width = int(width)
        self.height = int(height)
        self.K = np.asarray(K, np.float64).reshape(3, 3).copy()
        self.D = np.asarray(D, np.float64).ravel().copy()
        self.fx, self.fy = self.K[0, 0], self.K[1, 1]
        self.cx, self.cy = self.K[0, 2], self.K[1, 2]
        self.skew = self.K[0, 1]
        self.K_inv = np.linalg.inv(self.K)
        self.max_angle_rad = self._monotonic_limit()
        corners = np.array(
            [[x, y] for x in (-0.5, self.width / 2, self.width - 0.5)
             for y in (-0.5, self.height / 2, self.height - 0.5)]
        )  # fmt: skip
        rays = self.unproject(corners)
        #: The largest angle off the optical axis that the image shows (its corners and edges).
        self.image_angle_rad = float(np.arccos(np.clip(rays[:, 2], -1.0, 1.0)).max())

    # -- where the model holds ---------------------------------------------------------------
    @abstractmethod
    def _radial(self, theta: np.ndarray) -> np.ndarray:
        """The distorted radius (normalised units) of rays ``theta`` rad off the axis, without
        tangential terms: a fisheye's theta_d, a pinhole's r (1 + k1 r^2 + ...), r = tan theta."""

    def _monotonic_limit(self) -> float:
        """The largest angle off the axis up to which the distorted radius still grows: beyond
        it a distortion polynomial folds back (a real pinhole calibration often does a few tens
        of degrees past its image) and maps far-off points into the image."""
        cap = _MAX_ANGLE_FISHEYE if self.model == "fisheye" else _MAX_ANGLE_PINHOLE
        theta = np.linspace(0.0, cap, 8192)
        rd = self._radial(theta)
        bad = np.flatnonzero(~(np.diff(rd) > 0))
        return float(theta[bad[0]]) if bad.size else cap

    def covers_image(self) -> bool:
        """Is the model valid over the whole image (monotonic out to its corners)?"""
        return self.max_angle_rad > self.image_angle_rad

    def valid(self, X_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N,) bool: within the cone where the model holds."""
        X = np.asarray(X_cam, np.float64).reshape(-1, 3)
        angle = np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])
        return np.isfinite(angle) & (angle < self.max_angle_rad)

    def direction_toward(self, uv: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
        """The raw-image unit direction (2,) at pixel ``uv`` (2,) in which a 3D line from the
        point seen at ``uv`` toward ``X_cam`` (3,) (camera frame, anywhere: off the image,
        beside or behind the camera) starts out. Worked with rays and the ideal projection, so
        it never pushes ``X_cam`` through the distortion model: for a point P = z q (q the
        ray of ``uv``, z > 0), d/dlambda of the ideal projection of P + lambda (X - P) at 0 is
        proportional to X_xy - p X_z, p = q_xy / q_z."""
        uv = np.asarray(uv, np.float64).reshape(1, 2)
        q = self.unproject(uv)[0]
        X = np.asarray(X_cam, np.float64).reshape(3)
        p = q[:2] / q[2]
        d_ideal = X[:2] - p * X[2]
        n = math.hypot(d_ideal[0], d_ideal[1])
        if not n > 0:
            return np.zeros(2)
        # A step of about a pixel in the ideal image, back through the distortion.
        step = 1.0 / max(self.fx, self.fy)
        p1 = p + step * d_ideal / n
        ray = np.array([[p1[0], p1[1], 1.0]])
        uv1 = self.project(ray)[0]
        d = uv1 - uv[0]
        m = math.hypot(d[0], d[1])
        return d / m if m > 0 else np.zeros(2)

    def project_bounds(self, X_cam: np.ndarray) -> tuple[float, float, float, float] | None:
        """The image rectangle (u0, v0, u1, v1) that the points ``X_cam`` (N, 3) span, for
        window placement: points outside the model's valid cone lie off the image, so any
        of them widens the rectangle to the image border on its side (judged by its ray's
        direction); None when no point is in front of the camera."""
        X = np.asarray(X_cam, np.float64).reshape(-1, 3)
        ok = self.valid(X)
        if not ok.any():
            return None
        uv = self.project(X[ok])
        u0, v0 = uv.min(axis=0)
        u1, v1 = uv.max(axis=0)
        for x, y, _z in X[~ok]:
            if x < 0:
                u0 = -0.5
            if x > 0:
                u1 = self.width - 0.5
            if y < 0:
                v0 = -0.5
            if y > 0:
                v1 = self.height - 0.5
        return float(u0), float(v0), float(u1), float(v1)

    # -- distortion in normalised coordinates (model specific) ---------------------------------
    @abstractmethod
    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (x/z, y/z) (N, 2) -> distorted normalised (N, 2)."""

    @abstractmethod
    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> unit ray directions in the camera frame (N, 3) float64."""

    @abstractmethod
    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) mm -> raw pixels (N, 2) float64."""

    # -- shared ------------------------------------------------------------------------------------
    def _to_pixels(self, xd: np.ndarray, yd: np.ndarray) -> np.ndarray:
        u = self.fx * xd + self.skew * yd + self.cx
        v = self.fy * yd + self.cy
        return np.stack([u, v], axis=-1)

    def _from_pixels(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        yd = (uv[:, 1] - self.cy) / self.fy
        xd = (uv[:, 0] - self.cx - self.skew * yd) / self.fx
        return xd, yd

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> flattened ideal normalised coordinates (x/z, y/z) (N, 2).

        Only valid for rays in front of the camera (angle from the axis < 90 degrees)."""
        rays = self.unproject(uv)
        return rays[:, :2] / rays[:, 2:3]

    # The hot loop flattens only a few dozen points per frame: one cv2 call each way beats
    # numpy's per-operation overhead there (the numpy versions above serve whole images).
    _CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)

    def flatten(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) -> flattened pixels (N, 2) of the ideal pinhole camera with K."""
        src = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
        return self._flatten(src).reshape(-1, 2)

    def unflatten(self, uv_flat: np.ndarray) -> np.ndarray:
        """Flattened pixels (N, 2) -> raw pixels (N, 2): the inverse of :meth:`flatten`."""
        src = np.ascontiguousarray(uv_flat, np.float64).reshape(-1, 2)
        yn = (src[:, 1] - self.cy) / self.fy
        xn = (src[:, 0] - self.cx - self.skew * yn) / self.fx
        return self.distort_normalised(np.stack([xn, yn], axis=1))

    def distort_normalised(self, xy_norm: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (x/z, y/z) (N, 2) -> raw pixels (N, 2): the second half
        of :meth:`unflatten`, for a caller that has them (the compiled band fit)."""
        src = np.ascontiguousarray(xy_norm, np.float64).reshape(-1, 1, 2)
        return self._unflatten(src).reshape(-1, 2)

    @abstractmethod
    def _flatten(self, src: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _unflatten(self, xy_norm: np.ndarray) -> np.ndarray: ...

    def project_box(self, X_box: np.ndarray, pose: Pose) -> np.ndarray:
        """Box-frame points (N, 3) mm -> raw pixels (N, 2)."""
        return self.project(pose.to_camera(np.asarray(X_box, np.float64).reshape(-1, 3)))

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N, 2) pixels -> (N,) bool: inside the image, pixel centres from 0 to width - 1."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= -0.5 + margin)
            & (uv[:, 0] < self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin)
            & (uv[:, 1] < self.height - 0.5 - margin)
        )

    def ray_field(self, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Unit rays for every pixel centre plus ``offset`` px: (height, width, 3) float32."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        uv = np.stack([u.ravel() + offset[0], v.ravel() + offset[1]], axis=1)
        return self.unproject(uv).astype(np.float32).reshape(self.height, self.width, 3)

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same lens on a sensor resampled to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        # Pixel centres move with the resampling: c' = (c + 0.5) * s - 0.5.
        K[0, 2] = (self.cx + 0.5) * sx - 0.5
        K[1, 2] = (self.cy + 0.5) * sy - 0.5
        return type(self)(width, height, K, self.D)


class FisheyeCamera(CameraModel):
    """cv2.fisheye's equidistant model: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6
    + k4 theta^8), with theta the angle of the ray from the optical axis."""

    model = "fisheye"

    def _theta_d(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, k3, k4 = self.D
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _radial(self, theta: np.ndarray) -> np.ndarray:
        return self._theta_d(theta)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        r = np.hypot(xy[:, 0], xy[:, 1])
        theta = np.arctan(r)
        scale = np.divide(self._theta_d(theta), r, out=np.ones_like(r), where=r > 1e-12)
        return xy * scale[:, None]

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        X = np.asarray(X_cam, np.float64).reshape(-1, 3)
        rxy = np.hypot(X[:, 0], X[:, 1])
        # atan2 rather than atan(r/z): identical in front of the camera, and right beyond 90 deg.
        theta = np.arctan2(rxy, X[:, 2])
        scale = np.divide(self._theta_d(theta), rxy, out=np.zeros_like(rxy), where=rxy > 1e-12)
        scale[~(theta < self.max_angle_rad)] = np.nan  # beyond where the model holds
        return self._to_pixels(X[:, 0] * scale, X[:, 1] * scale)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        xd, yd = self._from_pixels(uv)
        theta_d = np.hypot(xd, yd)
        k1, k2, k3, k4 = self.D
        theta = theta_d.copy()
        for _ in range(_NEWTON_STEPS):  # Newton on theta_d(theta) = theta_d, monotonic in range
            t2 = theta * theta
            f = self._theta_d(theta) - theta_d
            df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta -= f / df
        s = np.divide(np.sin(theta), theta_d, out=np.ones_like(theta), where=theta_d > 1e-12)
        return np.stack([xd * s, yd * s, np.cos(theta)], axis=1)

    def _flatten(self, src: np.ndarray) -> np.ndarray:
        return cv2.fisheye.undistortPoints(src, self.K, self.D, P=self.K, criteria=self._CRITERIA)

    def _unflatten(self, xy_norm: np.ndarray) -> np.ndarray:
        return cv2.fisheye.distortPoints(xy_norm, self.K, self.D)


class PinholeCamera(CameraModel):
    """cv2's standard model with D = (k1, k2, p1, p2, k3): radial and tangential distortion."""

    model = "pinhole"

    def _radial(self, theta: np.ndarray) -> np.ndarray:
        k1, k2, _p1, _p2, k3 = self.D
        r2 = np.tan(theta) ** 2
        return np.sqrt(r2) * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        k1, k2, p1, p2, k3 = self.D
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        X = np.asarray(X_cam, np.float64).reshape(-1, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = X[:, :2] / X[:, 2:3]
        # Behind the camera, or beyond where the polynomial still grows: no image point (it
        # would fold back into the image, in the opposite quadrant for points behind).
        xy[~self.valid(X)] = np.nan
        d = self.distort_normalized(xy)
        return self._to_pixels(d[:, 0], d[:, 1])

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        xd, yd = self._from_pixels(uv)
        k1, k2, p1, p2, k3 = self.D
        x, y = xd.copy(), yd.copy()
        for _ in range(_NEWTON_STEPS):  # 2-D Newton with the analytic Jacobian of the distortion
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            g = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d(radial)/d(r2)
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            j11 = radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * g + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * g + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j12
            x -= (j22 * fx - j12 * fy) / det
            y -= (j11 * fy - j12 * fx) / det
        rays = np.stack([x, y, np.ones_like(x)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def _flatten(self, src: np.ndarray) -> np.ndarray:
        return cv2.undistortPoints(src, self.K, self.D, P=self.K, criteria=self._CRITERIA)

    def _unflatten(self, xy_norm: np.ndarray) -> np.ndarray:
        X = np.concatenate([xy_norm.reshape(-1, 2), np.ones((xy_norm.shape[0], 1))], axis=1)
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.D)
        return uv


def camera_from_config(cfg: CameraConfig) -> CameraModel:
    """Build the camera model a rig's ``[camera]`` table describes."""
    cls = {"fisheye": FisheyeCamera, "pinhole": PinholeCamera}.get(cfg.model)
    if cls is None:
        raise RigError(f"camera.model must be 'fisheye' or 'pinhole', got {cfg.model!r}")
    return cls(cfg.width, cfg.height, np.array(cfg.K, np.float64), np.array(cfg.D, np.float64))


def pose_from_config(cfg: CameraConfig) -> Pose | None:
    """The box frame's pose from a rig's ``[camera]`` rvec/tvec, or None when the rig has none."""
    if cfg.rvec is None or cfg.tvec is None:
        return None
    return Pose.from_rvec_tvec(np.array(cfg.rvec), np.array(cfg.tvec))


def look_at_pose(centre_box: np.ndarray, target_box: np.ndarray, roll_rad: float = 0.0) -> Pose:
    """The pose of a camera at ``centre_box`` looking at ``target_box`` (both (3,) mm, box frame),
    image x along box +x and image up toward box +y, then rolled by ``roll_rad`` about its axis."""
    C = np.asarray(centre_box, np.float64)
    z = np.asarray(target_box, np.float64) - C
    z /= np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return Pose.from_R_t(R, -R @ C)
