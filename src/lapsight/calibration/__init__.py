"""Calibration of a set-up: the camera's intrinsics from chessboard views (``camera``)."""

from lapsight.calibration.camera import (
    DEFAULT_MAX_VIEWS,
    MIN_VIEWS,
    Board,
    BoardView,
    CalibrationError,
    CalibrationImages,
    CameraCalibration,
    InputImage,
    RigUpdate,
    ViewResult,
    calibrate_camera,
    detect_boards,
    find_board,
    open_rig_for_update,
    update_rig_camera,
)

__all__ = [
    "DEFAULT_MAX_VIEWS",
    "MIN_VIEWS",
    "Board",
    "BoardView",
    "CalibrationError",
    "CalibrationImages",
    "CameraCalibration",
    "InputImage",
    "RigUpdate",
    "ViewResult",
    "calibrate_camera",
    "detect_boards",
    "find_board",
    "open_rig_for_update",
    "update_rig_camera",
]
