"""Calibration of a set-up: the camera's intrinsics from chessboard views (``camera``)."""

from lapsight.calibration import camera
from lapsight.calibration.camera import *  # noqa: F403 (the package exports camera's __all__)

__all__ = camera.__all__
