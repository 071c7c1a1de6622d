"""Chessboards seen through a known camera, ray-traced, for calibration tests.

Every pixel is sampled at 4 x 4 points; each point's ray (``camera.unproject``) is intersected
with the board's plane and coloured by the square it lands on, so the image is exactly the
camera's view of the board, anti-aliased by box filtering. The board frame: x along the rows of
inner corners, y down the columns, z = 0 the board's plane, millimetres; inner corner (i, j) is at
(i * square_mm, j * square_mm, 0). A view's pose is ``X_cam = R(rvec) @ X_board + tvec``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import CameraModel, FisheyeCamera, PinholeCamera

SUPERSAMPLING = 4
BLACK, WHITE, BACKGROUND = 25.0, 225.0, 110.0  # grey levels
NOISE_SIGMA = 1.5  # grey levels of seeded sensor noise

# The cameras the tests calibrate. The fisheye is the default rig's lens at 640x480 (f = 900 px
# at 1920 wide) with a slightly off-centre principal point and unequal focal lengths; the
# pinhole is OpenCV's sample camera (tests/data/opencv-chessboard-left/left_intrinsics.yml).
FISHEYE = FisheyeCamera(
    640,
    480,
    np.array([[300.0, 0.0, 323.4], [0.0, 301.2, 236.1], [0.0, 0.0, 1.0]]),
    np.array([0.021, -0.0093, 0.0031, -0.00052]),
)
PINHOLE = PinholeCamera(
    640,
    480,
    np.array([[535.9157, 0.0, 342.2832], [0.0, 535.9157, 235.5708], [0.0, 0.0, 1.0]]),
    np.array([-0.26637, -0.03859, 0.001783, -0.000281, 0.23839]),
)


@dataclass(frozen=True, slots=True)
class RenderedBoard:
    """One rendered view: ``image`` (H, W) uint8 grey; ``corners_px`` (cols * rows, 2) float64,
    the true inner corners in raw pixels, row by row; ``rvec``, ``tvec`` (3,) the board's pose
    (radians, mm)."""

    image: np.ndarray
    corners_px: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray


def board_points(cols: int, rows: int, square_mm: float) -> np.ndarray:
    """The inner corners in the board frame, (cols * rows, 3) float64 mm, row by row."""
    i, j = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * square_mm


def pose_facing(
    off_axis_deg: tuple[float, float],
    distance_mm: float,
    tilt_deg: tuple[float, float, float],
    cols: int,
    rows: int,
    square_mm: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A board pose ``(rvec, tvec)``: the board's centre ``distance_mm`` from the camera in the
    direction ``off_axis_deg`` (x/z = tan of the first angle, y/z = tan of the second: right and
    down of the optical axis), the board facing the camera, then turned by the rotation vector
    ``tilt_deg`` (degrees, in the board's own frame)."""
    ax, ay = np.deg2rad(off_axis_deg)
    los = np.array([np.tan(ax), np.tan(ay), 1.0])
    los /= np.linalg.norm(los)
    z = -los  # the board's normal points back at the camera
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_face = np.stack([x, y, z], axis=1)  # columns: the board's axes in the camera frame
    R_tilt, _ = cv2.Rodrigues(np.deg2rad(np.asarray(tilt_deg, np.float64)))
    R = R_face @ R_tilt
    centre = np.array([(cols - 1) * square_mm / 2, (rows - 1) * square_mm / 2, 0.0])
    rvec, _ = cv2.Rodrigues(R)
    return rvec.ravel(), distance_mm * los - R @ centre


class BoardRenderer:
    """Renders a ``cols`` x ``rows`` inner-corner chessboard of ``square_mm`` squares with a white
    margin one square wide, seen by ``camera``. The rays of the 4 x 4 samples per pixel are
    computed once and reused for every pose."""

    def __init__(self, camera: CameraModel, cols: int, rows: int, square_mm: float) -> None:
        self.camera = camera
        self.cols, self.rows, self.square_mm = cols, rows, square_mm
        n = SUPERSAMPLING
        offsets = (np.arange(n) + 0.5) / n - 0.5  # sample points inside the pixel, px
        self.rays = [camera.ray_field((ox, oy)) for oy in offsets for ox in offsets]

    def render(self, rvec: np.ndarray, tvec: np.ndarray, seed: int = 0) -> RenderedBoard:
        """The board at pose ``(rvec, tvec)`` with seeded sensor noise, and its true corners."""
        R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
        t = np.asarray(tvec, np.float64)
        # In the board frame the ray s * d starts at o = -R^T t and runs along R^T d; it meets
        # the board's plane z = 0 at s = -o_z / (R^T d)_z.
        o = (-R.T @ t).astype(np.float32)
        sq = self.square_mm
        accum = np.zeros((self.camera.height, self.camera.width), np.float32)
        for rays in self.rays:
            d = rays @ R.astype(np.float32)  # R^T d for every ray, as rows
            with np.errstate(divide="ignore", invalid="ignore"):
                s = -o[2] / d[..., 2]
            hit = np.isfinite(s) & (s > 0)
            # Squares are numbered from the one left of / above corner (0, 0): index -1.
            qx = np.floor((o[0] + s * d[..., 0]) / sq)
            qy = np.floor((o[1] + s * d[..., 1]) / sq)
            on_board = (qx >= -1) & (qx <= self.cols - 1) & (qy >= -1) & (qy <= self.rows - 1)
            on_margin = (qx >= -2) & (qx <= self.cols) & (qy >= -2) & (qy <= self.rows) & hit
            black = on_board & hit & ((qx + qy) % 2 == 0)
            accum += np.where(black, BLACK, np.where(on_margin, WHITE, BACKGROUND))
        accum /= len(self.rays)
        rng = np.random.default_rng(seed)
        accum += rng.normal(0.0, NOISE_SIGMA, accum.shape).astype(np.float32)
        image = np.clip(np.rint(accum), 0, 255).astype(np.uint8)
        X_cam = board_points(self.cols, self.rows, sq) @ R.T + t
        return RenderedBoard(image, self.camera.project(X_cam), np.asarray(rvec, np.float64), t)


# Poses for a 9 x 6 board of 25 mm squares: (direction of the board's centre, right and down of
# the optical axis, degrees; distance, mm; tilt, a rotation vector in degrees, see pose_facing).
# They spread the board over the image, out to its corners, and tilt it both ways about both
# axes, which is what pins down the focal lengths and the distortion.
Poses = list[tuple[tuple[float, float], float, tuple[float, float, float]]]
FISHEYE_POSES: Poses = [
    ((0.0, 0.0), 125.0, (0.0, 0.0, 0.0)),
    ((-30.0, -25.0), 305.0, (-20.0, 25.0, 5.0)),
    ((30.0, -25.0), 320.0, (-20.0, -25.0, -5.0)),
    ((-30.0, 25.0), 325.0, (20.0, 25.0, 10.0)),
    ((30.0, 25.0), 325.0, (20.0, -25.0, -10.0)),
    ((0.0, -30.0), 315.0, (-35.0, 0.0, 0.0)),
    ((-35.0, 0.0), 225.0, (0.0, -35.0, 90.0)),
    ((35.0, 5.0), 230.0, (10.0, 35.0, 80.0)),
    ((5.0, 10.0), 290.0, (-30.0, 30.0, 20.0)),
]
PINHOLE_POSES: Poses = [
    ((0.0, 0.0), 255.0, (0.0, 0.0, 0.0)),
    ((-10.0, -7.0), 420.0, (20.0, -25.0, 5.0)),
    ((10.0, -7.0), 420.0, (20.0, 25.0, -5.0)),
    ((-10.0, 7.0), 410.0, (-20.0, -25.0, 10.0)),
    ((10.0, 7.0), 410.0, (-20.0, 25.0, -10.0)),
    ((0.0, -5.0), 500.0, (35.0, 0.0, 30.0)),
    ((-5.0, 3.0), 325.0, (-30.0, 35.0, 0.0)),
]


def render_views(
    camera: CameraModel,
    poses: Poses,
    cols: int = 9,
    rows: int = 6,
    square_mm: float = 25.0,
) -> list[RenderedBoard]:
    """Render the board at each pose (seeded noise, seed = the view's index)."""
    renderer = BoardRenderer(camera, cols, rows, square_mm)
    views = []
    for i, (direction, distance, tilt) in enumerate(poses):
        rvec, tvec = pose_facing(direction, distance, tilt, cols, rows, square_mm)
        views.append(renderer.render(rvec, tvec, seed=i))
    return views
