"""Camera models (fisheye, pinhole) and the box frame's pose."""

from lapsight.camera.models import (
    CameraModel,
    FisheyeCamera,
    PinholeCamera,
    Pose,
    camera_from_config,
    look_at_pose,
    pose_from_config,
)

__all__ = [
    "CameraModel",
    "FisheyeCamera",
    "PinholeCamera",
    "Pose",
    "camera_from_config",
    "look_at_pose",
    "pose_from_config",
]
