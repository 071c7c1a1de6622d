"""Camera models against OpenCV: projection, un-projection, flattening, poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lapsight.camera import FisheyeCamera, PinholeCamera, Pose, camera_from_config, look_at_pose
from lapsight.synthetic.scene import default_camera

# The reference agreement the renderer must reach is 0.05 px; the models are exact re-writes of
# cv2's formulas, so they agree to rounding.
PROJECTION_TOL_PX = 1e-6

FISHEYE_K = np.array([[900.0, 0.0, 963.2], [0.0, 901.5, 537.4], [0.0, 0.0, 1.0]])
# OpenCV's own sample camera (tests/data/opencv-chessboard-left/left_intrinsics.yml).
PINHOLE_K = np.array([[535.9157, 0.0, 342.2832], [0.0, 535.9157, 235.5708], [0.0, 0.0, 1.0]])
PINHOLE_D = np.array([-0.26637, -0.03859, 0.001783, -0.000281, 0.23839])


def _points(rng: np.random.Generator, n: int, half_angle_deg: float) -> np.ndarray:
    """Random camera-frame points in a cone of ``half_angle_deg`` about the axis, 50-400 mm."""
    theta = np.deg2rad(half_angle_deg) * np.sqrt(rng.random(n))
    phi = rng.uniform(0, 2 * np.pi, n)
    dist = rng.uniform(50, 400, n)
    return (
        np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
        * dist[:, None]
    )


@pytest.mark.parametrize(
    "D",
    [
        (0.021, -0.0093, 0.0031, -0.00052),
        (0.0, 0.0, 0.0, 0.0),
        (-0.05, 0.02, -0.004, 0.0002),
    ],
)
def test_fisheye_project_matches_cv2(D):
    cam = FisheyeCamera(1920, 1080, FISHEYE_K, np.array(D))
    X = _points(np.random.default_rng(1), 2000, 75.0)
    ours = cam.project(X)
    ref, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < PROJECTION_TOL_PX


def test_pinhole_project_matches_cv2():
    cam = PinholeCamera(640, 480, PINHOLE_K, PINHOLE_D)
    X = _points(np.random.default_rng(2), 2000, 35.0)
    ours = cam.project(X)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < PROJECTION_TOL_PX


@pytest.mark.parametrize(
    "cam",
    [
        FisheyeCamera(1920, 1080, FISHEYE_K, np.array([0.021, -0.0093, 0.0031, -0.00052])),
        PinholeCamera(640, 480, PINHOLE_K, PINHOLE_D),
    ],
    ids=["fisheye", "pinhole"],
)
def test_unproject_round_trip_over_the_whole_image(cam):
    v, u = np.mgrid[0 : cam.height : 7, 0 : cam.width : 7]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    assert np.abs(cam.project(rays * 123.0) - uv).max() < 1e-6


def test_fisheye_flattening_matches_cv2_undistort_points():
    cam = FisheyeCamera(1920, 1080, FISHEYE_K, np.array([0.021, -0.0093, 0.0031, -0.00052]))
    uv = np.random.default_rng(3).uniform([0, 0], [1919, 1079], (500, 2))
    ref = cv2.fisheye.undistortPoints(
        uv.reshape(-1, 1, 2),
        cam.K,
        cam.D,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14),
    ).reshape(-1, 2)
    np.testing.assert_allclose(cam.undistort_points(uv), ref, atol=1e-8)


def test_pose_conventions_match_cv2():
    pose = look_at_pose(np.array([0.0, -35.0, 250.0]), np.array([0.0, 5.0, 0.0]), 0.02)
    np.testing.assert_allclose(pose.centre_box, [0.0, -35.0, 250.0], atol=1e-9)
    X = np.random.default_rng(4).uniform(-80, 80, (50, 3))
    cam = FisheyeCamera(1920, 1080, FISHEYE_K, np.zeros(4))
    ref, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), pose.rvec, pose.t, cam.K, cam.D)
    np.testing.assert_allclose(cam.project_box(X, pose), ref.reshape(-1, 2), atol=1e-6)
    # The target projects onto the optical axis; image x runs along box +x.
    on_axis = pose.to_camera(np.array([[0.0, 5.0, 0.0]]))[0]
    assert np.hypot(on_axis[0], on_axis[1]) < 1e-9 and on_axis[2] > 0
    right = pose.to_camera(np.array([[10.0, 5.0, 0.0]]))[0]
    assert right[0] > 9.9  # roll is only 0.02 rad
    again = Pose.from_rvec_tvec(pose.rvec, pose.t)
    np.testing.assert_allclose(again.R, pose.R, atol=1e-12)


@pytest.mark.parametrize("size", [(1920, 1080), (1280, 720), (640, 480), (320, 240)])
def test_default_camera_keeps_the_lens_across_resolutions(size):
    """Same lens at every resolution: a ray lands at the same normalised distorted position, and
    the image's vertical field of view is the 1920x1080 one's whenever the sensor is 16:9 or
    narrower (4:3 crops the sides)."""
    cfg = default_camera(*size)
    cam = camera_from_config(cfg)
    ref = camera_from_config(default_camera(1920, 1080))
    ray = np.array([[0.2, -0.1, 1.0]])
    norm = (cam.project(ray)[0] - cam.K[:2, 2]) / np.diag(cam.K)[:2]
    norm_ref = (ref.project(ray)[0] - ref.K[:2, 2]) / np.diag(ref.K)[:2]
    np.testing.assert_allclose(norm, norm_ref, atol=1e-9)
    top = cam.unproject(np.array([[cam.cx, -0.5]]))[0]
    top_ref = ref.unproject(np.array([[ref.cx, -0.5]]))[0]
    assert abs(np.arccos(top[2]) - np.arccos(top_ref[2])) < 0.01
    assert cfg.rvec is not None and cfg.tvec is not None


def test_default_trocars_are_outside_the_image():
    """The shafts enter the picture from its edges, as in a real box trainer."""
    from lapsight.camera import pose_from_config
    from lapsight.synthetic.scene import default_rig

    for size in ((1920, 1080), (1280, 720), (640, 480), (320, 240)):
        rig = default_rig(*size)
        cam, pose = camera_from_config(rig.camera), pose_from_config(rig.camera)
        trocars = np.array([i.trocar_mm for i in rig.instruments])
        assert not cam.in_image(cam.project_box(trocars, pose)).any()
