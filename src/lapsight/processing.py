"""One frame's journey through the stages: the 2D tracker's band corners, the 3D tips, and what
the 3D estimator learns of each band (its effective diameter, and which of its ends is the
farther from the camera) fed back to the 2D tracker's band shape. Every entry point that turns
frames into tips (``lapsight track``, the live station, the benchmarks) steps a
:class:`FrameProcessor`, so a stage is added in one place.
"""

from __future__ import annotations

import math

import numpy as np

from lapsight.camera import CameraModel, Pose
from lapsight.pose.estimators import ModelConfig, ModelEstimator, TipEstimate, make_estimator
from lapsight.rig import Rig
from lapsight.tracking.tracker import MarkerObservation, MarkerTracker


def camera_warnings(cam: CameraModel, source: str) -> list[str]:
    """What is wrong with a camera model where the method needs it: a distortion polynomial
    that folds back inside the image (points there cannot be told apart from points further
    out, and the undistorted corners are wrong)."""
    if cam.covers_image():
        return []
    return [
        f"{source}: the camera's {cam.model} distortion (camera.D) stops growing "
        f"{np.degrees(cam.max_angle_rad):.0f} degrees off the axis, but the image reaches "
        f"{np.degrees(cam.image_angle_rad):.0f} degrees: the model is not valid in the image's "
        "outer part and tips seen there will be wrong; calibrate the camera again with the "
        "chessboard in the image's corners too (lapsight calibrate camera)"
    ]


class FrameProcessor:
    """``processor.track(image, t)`` then ``processor.estimate(observations, t)`` (or both at
    once with ``processor(image, t)``): the tracker and the estimator of one rig, the rig's
    camera pose given or in the rig."""

    def __init__(
        self,
        rig: Rig,
        estimator: str = "model",
        model: ModelConfig | None = None,
        camera: CameraModel | None = None,
        pose: Pose | None = None,
    ) -> None:
        self.rig = rig
        self.tracker = MarkerTracker(rig, camera=camera, pose=pose)
        if self.tracker.pose is None:
            raise ValueError(f"{rig.source}: the rig has no camera pose (calibrate pose first)")
        self.estimator = make_estimator(estimator, rig, self.tracker.cam, self.tracker.pose, model)
        self.warnings = camera_warnings(self.tracker.cam, rig.source)
        # Per instrument: its trocar (box frame, mm) and the band centre's distance behind the
        # tip along the shaft, for the view of the band handed back to the 2D stage.
        self._shafts = {
            i.name: (tuple(float(v) for v in i.trocar_mm), i.marker.tip_offset_mm
                     + 0.5 * i.marker.length_mm)
            for i in rig.instruments
        }  # fmt: skip
        self._centre = tuple(float(v) for v in self.tracker.pose.centre_box)

    @property
    def camera(self) -> CameraModel:
        return self.tracker.cam

    @property
    def pose(self) -> Pose:
        assert self.tracker.pose is not None
        return self.tracker.pose

    def track(self, image: np.ndarray, t: float) -> tuple[MarkerObservation, ...]:
        """The 2D stage: each band's corners in ``image`` (BGR) at time ``t`` s."""
        return self.tracker(image, t)

    def estimate(
        self, observations: tuple[MarkerObservation, ...], t: float
    ) -> tuple[TipEstimate, ...]:
        """The 3D stage: each tip, and handed back to the 2D stage the bands' diameters and
        which of each band's ends is the farther from the camera (:meth:`view_cos`)."""
        tips = self.estimator(observations, t)
        est = self.estimator
        if isinstance(est, ModelEstimator):  # (the paper's tips are too rough to feed back)
            for name, g in est.geo.items():
                if est.radius[name].frames:
                    self.tracker.use_band_diameter(name, 2.0 * g.r)
            for tip in tips:
                self.tracker.use_band_view(tip.instrument, self.view_cos(tip))
        return tips

    def view_cos(self, tip: TipEstimate) -> float:
        """cos psi: the shaft's direction toward the tip against the viewing ray to the band's
        centre (positive: the tip end is the farther), from ``tip``'s 3D position; NaN without
        one. The 2D end fit reads the ends' bulge from it (docs/tracking.md)."""
        (tx, ty, tz), back = self._shafts[tip.instrument]
        x, y, z = (float(v) for v in tip.tip_mm)
        dx, dy, dz = x - tx, y - ty, z - tz
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not n > 0:  # NaN (no tip) or the tip on the trocar
            return math.nan
        dx, dy, dz = dx / n, dy / n, dz / n
        cx, cy, cz = self._centre
        rx, ry, rz = x - back * dx - cx, y - back * dy - cy, z - back * dz - cz
        m = math.sqrt(rx * rx + ry * ry + rz * rz)
        return (dx * rx + dy * ry + dz * rz) / m if m > 0 else math.nan

    def __call__(
        self, image: np.ndarray, t: float
    ) -> tuple[tuple[MarkerObservation, ...], tuple[TipEstimate, ...]]:
        obs = self.track(image, t)
        return obs, self.estimate(obs, t)
