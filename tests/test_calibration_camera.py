"""Camera calibration: rendered boards through known cameras give those cameras back, OpenCV's
sample photographs give OpenCV's reference, bad views are dropped with their reason, and the
command line writes the rig or says in one line what is wrong."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from lapsight.calibration import (
    Board,
    BoardView,
    CalibrationError,
    CalibrationImages,
    InputImage,
    calibrate_camera,
    detect_boards,
    update_rig_camera,
)
from lapsight.camera import CameraModel, PinholeCamera
from lapsight.errors import SourceError
from lapsight.rig import load_rig, save_rig
from lapsight.synthetic.scene import default_rig
from tests.boards import (
    FISHEYE,
    FISHEYE_POSES,
    PINHOLE,
    PINHOLE_POSES,
    board_points,
    pose_facing,
    render_views,
)
from tests.conftest import cli

BOARD = Board(9, 6, 25.0)
DATA = Path(__file__).parent / "data" / "opencv-chessboard-left"

# Rendered boards: the corner finder against the renderer's true corners.
CORNER_RMS_PX = 0.12
CORNER_MAX_PX = 0.35
# Rendered boards: the calibration against the camera that rendered them.
FOCAL_REL_TOL = 0.005
PRINCIPAL_POINT_TOL_PX = 1.0
RENDERED_RMS_PX = 0.2
PROJECTION_TOL_PX = 0.5
# The principal point trades off against the views' rotations: an error of a pixel in (cx, cy)
# is one of ~0.1 deg in where the camera points, which the box's pose then absorbs. So the
# projections are compared after the small rotation that best aligns the two cameras' frames.
ALIGNING_ROTATION_MAX_DEG = 0.2

# OpenCV's sample photographs against OpenCV's reference (tests/data/.../README.md), which came
# from 13 views where we have 6: the focal lengths and the principal point agree closely, and so
# does the distortion as a function over the image the boards cover, but not every coefficient:
# k2 and k3 trade off against each other with 6 views (ours k2 = +0.078, k3 = +0.051 against
# the reference's -0.039, +0.238), so only k1's sign is asserted.
REF_K = np.array([[535.9157, 0.0, 342.2832], [0.0, 535.9157, 235.5708], [0.0, 0.0, 1.0]])
REF_D = np.array([-0.26637, -0.03859, 0.001783, -0.000281, 0.23839])
REAL_FOCAL_REL_TOL = 0.01  # measured 0.3 %
REAL_PRINCIPAL_POINT_TOL_PX = 4.0  # measured 2.2 px, 0.5 px
REAL_RMS_PX = 0.5  # measured 0.174 px (OpenCV's reference: 0.39 px over its 13 views)
REAL_VIEW_RMS_PX = 0.3  # measured 0.15-0.20 px per view
REAL_TANGENTIAL_MAX = 0.005  # |p1|, |p2|; measured 0.0016, 0.0002 (reference 0.0018, 0.0003)
REAL_DISTORTION_FIELD_TOL_PX = 1.5  # measured 1.07 px, of a field up to 21.8 px
REAL_RADIAL_FACTOR_TOL = 0.005  # measured 0.15 %


def _views(rendered) -> list[BoardView]:
    return detect_boards(
        [InputImage(f"view{i}.png", r.image) for i, r in enumerate(rendered)], BOARD
    )


@pytest.fixture(scope="module")
def fisheye_rendered():
    return render_views(FISHEYE, FISHEYE_POSES)


@pytest.fixture(scope="module")
def pinhole_rendered():
    return render_views(PINHOLE, PINHOLE_POSES)


@pytest.fixture(scope="module")
def real_views() -> list[BoardView]:
    return detect_boards(CalibrationImages(DATA), BOARD)


def _coverage_pixels(views: list[BoardView], width: int, height: int, step: int = 8):
    """Pixels (N, 2) on a ``step`` grid inside the hull of some view's corners."""
    mask = np.zeros((height, width), np.uint8)
    for v in views:
        hull = cv2.convexHull(v.corners_px.astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    v, u = np.nonzero(mask[::step, ::step])
    return np.stack([u * step, v * step], axis=1).astype(np.float64)


def _assert_recovers(result, true: CameraModel, views: list[BoardView]) -> None:
    K = result.K
    assert K[0, 0] == pytest.approx(true.fx, rel=FOCAL_REL_TOL)
    assert K[1, 1] == pytest.approx(true.fy, rel=FOCAL_REL_TOL)
    assert K[0, 2] == pytest.approx(true.cx, abs=PRINCIPAL_POINT_TOL_PX)
    assert K[1, 2] == pytest.approx(true.cy, abs=PRINCIPAL_POINT_TOL_PX)
    assert result.rms_px < RENDERED_RMS_PX
    assert len(result.used_views) == len(views) and not result.notes
    # The distortion as the camera uses it: rays through the image the boards cover, projected
    # by the calibrated and the true camera, up to the aligning rotation (see above).
    uv = _coverage_pixels(views, true.width, true.height)
    assert len(uv) > 1000
    rays = true.unproject(uv)
    ours = result.camera()

    def residuals(rvec: np.ndarray) -> np.ndarray:
        R, _ = cv2.Rodrigues(rvec)
        return (ours.project(rays @ R.T) - uv).ravel()

    fit = least_squares(residuals, np.zeros(3))
    assert np.rad2deg(np.linalg.norm(fit.x)) < ALIGNING_ROTATION_MAX_DEG
    assert np.linalg.norm(fit.fun.reshape(-1, 2), axis=1).max() < PROJECTION_TOL_PX


# --------------------------------------------------------------------------------------------
# Rendered boards
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["fisheye", "pinhole"])
def test_corners_match_the_rendered_truth(which, fisheye_rendered, pinhole_rendered):
    rendered = fisheye_rendered if which == "fisheye" else pinhole_rendered
    views = _views(rendered)
    errors = []
    for view, truth in zip(views, rendered, strict=True):
        assert view.corners_px is not None, view.name
        assert view.corners_px.shape == (BOARD.cols * BOARD.rows, 2)
        # The finder's order need not be the renderer's: match each corner to the nearest.
        d = np.linalg.norm(view.corners_px[:, None] - truth.corners_px[None], axis=2)
        assert len(set(d.argmin(axis=1))) == len(d)
        errors.append(d.min(axis=1))
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e**2)) < CORNER_RMS_PX
    assert e.max() < CORNER_MAX_PX


def test_fisheye_recovers_the_rendering_camera(fisheye_rendered):
    views = _views(fisheye_rendered)
    result = calibrate_camera(views, BOARD, "fisheye")
    assert result.model == "fisheye" and result.D.shape == (4,)
    assert (result.width, result.height) == (FISHEYE.width, FISHEYE.height)
    _assert_recovers(result, FISHEYE, views)


def test_pinhole_recovers_the_rendering_camera(pinhole_rendered):
    views = _views(pinhole_rendered)
    result = calibrate_camera(views, BOARD, "pinhole")
    assert result.model == "pinhole" and result.D.shape == (5,)
    _assert_recovers(result, PINHOLE, views)


def test_result_is_frozen(pinhole_rendered):
    result = calibrate_camera(_views(pinhole_rendered), BOARD, "pinhole")
    with pytest.raises(ValueError):
        result.K[0, 0] = 1.0
    with pytest.raises(AttributeError):
        result.rms_px = 0.0  # type: ignore[misc]


def _projected_views(camera: CameraModel, poses, n_extra_noise: float = 0.05):
    """Views made of the true corners projected by ``camera`` plus seeded noise (px)."""
    rng = np.random.default_rng(7)
    obj = board_points(BOARD.cols, BOARD.rows, BOARD.square_mm)
    views = []
    for i, pose in enumerate(poses):
        rvec, tvec = pose_facing(*pose, BOARD.cols, BOARD.rows, BOARD.square_mm)
        R, _ = cv2.Rodrigues(rvec)
        uv = camera.project(obj @ R.T + tvec) + rng.normal(0, n_extra_noise, (len(obj), 2))
        views.append(BoardView(f"view{i}", uv, (camera.width, camera.height)))
    return views


def test_a_view_the_fisheye_calibration_fails_with_is_found_and_dropped():
    # Corners scattered at random over the image: OpenCV 5's fisheye calibration raises
    # (CALIB_CHECK_COND, naming another view than this one, or InitExtrinsics).
    views = _projected_views(FISHEYE, FISHEYE_POSES)
    rng = np.random.default_rng(3)
    bad = BoardView("scrambled", rng.uniform([0, 0], [639, 479], (54, 2)), (640, 480))
    views.insert(2, bad)
    obj = BOARD.object_points()
    with pytest.raises(cv2.error):
        cv2.fisheye.calibrate(
            [obj.reshape(1, -1, 3)] * len(views),
            [v.corners_px.reshape(1, -1, 2) for v in views],
            (640, 480),
            None,
            None,
            flags=cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
            | cv2.fisheye.CALIB_FIX_SKEW
            | cv2.fisheye.CALIB_CHECK_COND,
        )
    result = calibrate_camera(views, BOARD, "fisheye")
    dropped = {v.name: v.reason for v in result.dropped_views}
    assert list(dropped) == ["scrambled"]
    assert "fisheye calibration fails with it" in dropped["scrambled"]
    assert any(n.startswith("scrambled: dropped") for n in result.notes)
    assert result.K[0, 0] == pytest.approx(FISHEYE.fx, rel=FOCAL_REL_TOL)
    assert result.rms_px < RENDERED_RMS_PX


@pytest.mark.parametrize(
    "corners, reason",
    [
        (np.stack([np.linspace(100, 500, 54), np.linspace(100, 300, 54)], axis=1), "on a line"),
        (np.full((54, 2), 700.0), "not all inside the image"),
        (np.full((10, 2), 300.0), "it has 10 corners"),
    ],
)
def test_unusable_corners_are_dropped_with_their_reason(corners, reason):
    views = _projected_views(PINHOLE, PINHOLE_POSES)
    views.append(BoardView("bad", corners, (640, 480)))
    result = calibrate_camera(views, BOARD, "pinhole")
    assert [(v.name, reason in (v.reason or "")) for v in result.dropped_views] == [("bad", True)]
    assert np.isnan(result.views[-1].rms_px)
    assert result.K[0, 0] == pytest.approx(PINHOLE.fx, rel=FOCAL_REL_TOL)


def test_views_that_barely_differ_in_tilt_are_flagged():
    pose, turned = PINHOLE_POSES[1], ((-10.0, -7.0), 420.0, (25.0, -25.0, 5.0))
    views = _projected_views(PINHOLE, [pose, pose, pose, turned, turned])
    result = calibrate_camera(views, BOARD, "pinhole")
    assert len(result.notes) == 1 and "differ by at most 5 deg" in result.notes[0]


def test_a_view_of_another_size_is_dropped():
    views = _projected_views(PINHOLE, PINHOLE_POSES)
    views.append(BoardView("big", views[0].corners_px, (1280, 960)))
    result = calibrate_camera(views, BOARD, "pinhole")
    assert result.views[-1].reason == "it is 1280x960, the other views are 640x480"


# --------------------------------------------------------------------------------------------
# OpenCV's sample photographs
# --------------------------------------------------------------------------------------------


def test_real_photographs_match_opencvs_reference(real_views):
    result = calibrate_camera(real_views, BOARD, "pinhole")
    assert len(result.used_views) == 6 and not result.notes
    K, D = result.K, result.D
    assert K[0, 0] == pytest.approx(REF_K[0, 0], rel=REAL_FOCAL_REL_TOL)
    assert K[1, 1] == pytest.approx(REF_K[1, 1], rel=REAL_FOCAL_REL_TOL)
    assert K[0, 2] == pytest.approx(REF_K[0, 2], abs=REAL_PRINCIPAL_POINT_TOL_PX)
    assert K[1, 2] == pytest.approx(REF_K[1, 2], abs=REAL_PRINCIPAL_POINT_TOL_PX)
    assert result.rms_px < REAL_RMS_PX
    assert max(v.rms_px for v in result.views) < REAL_VIEW_RMS_PX
    assert np.sign(D[0]) == np.sign(REF_D[0]) == -1  # barrel distortion
    assert abs(D[2]) < REAL_TANGENTIAL_MAX and abs(D[3]) < REAL_TANGENTIAL_MAX

    ours, ref = result.camera(), PinholeCamera(640, 480, REF_K, REF_D)
    # The distortion field, each relative to its own K: where each camera moves a raw pixel
    # when it flattens it, over the image the boards cover.
    uv = _coverage_pixels(real_views, 640, 480)
    field_ref = ref.flatten(uv) - uv
    diff = np.linalg.norm((ours.flatten(uv) - uv) - field_ref, axis=1)
    assert np.linalg.norm(field_ref, axis=1).max() > 15  # a real, strong distortion
    assert diff.max() < REAL_DISTORTION_FIELD_TOL_PX
    # The radial factor 1 + k1 r^2 + k2 r^4 + k3 r^6 out to the largest radius covered.
    r_max = np.hypot(*ours.undistort_points(uv).T).max()
    r = np.linspace(0, r_max, 50)

    def radial(d: np.ndarray) -> np.ndarray:
        return 1 + d[0] * r**2 + d[1] * r**4 + d[4] * r**6

    np.testing.assert_allclose(radial(D), radial(REF_D), atol=REAL_RADIAL_FACTOR_TOL)


def test_an_outlier_view_is_dropped_and_the_calibration_rerun(real_views):
    rng = np.random.default_rng(5)
    shaken = BoardView(
        "shaken.jpg", real_views[2].corners_px + rng.normal(0, 3, (54, 2)), (640, 480)
    )
    views = [*real_views, shaken]
    result = calibrate_camera(views, BOARD, "pinhole")
    last = result.views[-1]
    assert not last.used and last.reason.startswith("an outlier") and last.rms_px > 3
    assert [n.split(":")[0] for n in result.notes] == ["shaken.jpg"]
    assert "calibrated again without it" in result.notes[0]
    clean = calibrate_camera(real_views, BOARD, "pinhole")
    np.testing.assert_allclose(result.K, clean.K)
    assert result.rms_px == pytest.approx(clean.rms_px)


# --------------------------------------------------------------------------------------------
# Clear errors
# --------------------------------------------------------------------------------------------


def test_fewer_than_three_views_is_a_clear_error(real_views):
    views = [
        *real_views[:2],
        BoardView("empty.png", None, (640, 480), "the 9x6 board is not found"),
    ]
    with pytest.raises(CalibrationError) as err:
        calibrate_camera(views, BOARD, "pinhole")
    message = str(err.value)
    assert "only 2 of the 3 views can be used" in message
    assert "empty.png" in message and "at least 3" in message


def test_a_board_never_found_is_a_clear_error():
    views = [BoardView(f"v{i}.png", None, (640, 480), "not found") for i in range(4)]
    with pytest.raises(CalibrationError, match="not found in any of the 4 views"):
        calibrate_camera(views, BOARD, "fisheye")


@pytest.mark.parametrize(
    "text, message",
    [
        ("9", "COLSxROWS"),
        ("9x6x2", "COLSxROWS"),
        ("axb", "COLSxROWS"),
        ("2x6", "at least 3 x 3"),
    ],
)
def test_bad_board_sizes_say_what_is_expected(text, message):
    with pytest.raises(CalibrationError, match=message):
        Board.parse(text)


def test_board_points_are_row_by_row_in_millimetres():
    pts = Board(4, 3, 20.0).object_points()
    assert pts.shape == (12, 3)
    np.testing.assert_array_equal(
        pts[:5], [[0, 0, 0], [20, 0, 0], [40, 0, 0], [60, 0, 0], [0, 20, 0]]
    )


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


def test_a_video_is_sampled_evenly(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(12):
        writer.write(np.full((48, 64, 3), 10 * i, np.uint8))
    writer.release()
    images = CalibrationImages([path], max_views=4)
    assert len(images) == 4 and images.total == 12
    assert images.description == f"4 of the 12 frames of {path}, spread evenly"
    frames = list(images)
    assert [f.name for f in frames] == ["frame 0", "frame 4", "frame 7", "frame 11"]
    assert all(f.image is not None and f.image.shape == (48, 64, 3) for f in frames)


def test_image_lists_and_folders(tmp_path):
    for i in range(5):
        cv2.imwrite(str(tmp_path / f"im{i}.png"), np.zeros((8, 8), np.uint8))
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    folder = CalibrationImages(tmp_path, max_views=3)
    assert [im.name for im in folder] == ["broken.jpg", "im1.png", "im4.png"]
    broken = next(iter(folder))
    assert broken.image is None and broken.error == "cannot decode the image"
    listed = CalibrationImages([tmp_path / "im1.png", tmp_path / "im3.png"])
    assert [im.name for im in listed] == ["im1.png", "im3.png"]
    for bad, message in [
        ([tmp_path / "nope.png"], "no such file"),
        ([tmp_path / "im1.png", tmp_path], "a folder among other inputs"),
        ([tmp_path / "im1.png", tmp_path / "notes.txt"], "not an image"),
    ]:
        (tmp_path / "notes.txt").write_text("x")
        with pytest.raises(SourceError, match=message):
            CalibrationImages(bad)


# --------------------------------------------------------------------------------------------
# The rig
# --------------------------------------------------------------------------------------------


def test_the_rig_gets_the_camera_and_loses_the_old_pose(real_views):
    rig = default_rig(640, 480)
    assert rig.camera.has_pose
    result = calibrate_camera(real_views, BOARD, "pinhole")
    update = update_rig_camera(rig, result)
    cam = update.rig.camera
    assert update.pose_dropped and cam.rvec is None and cam.tvec is None
    assert cam.model == "pinhole" and (cam.width, cam.height) == (640, 480)
    np.testing.assert_array_equal(np.array(cam.K), result.K)
    np.testing.assert_array_equal(np.array(cam.D), result.D)
    assert update.rig.pad == rig.pad and update.rig.instruments == rig.instruments
    assert any("pose" in n and "calibrate pose" in n for n in update.notes)
    # The same intrinsics again: a pose made with them stays.
    again = update_rig_camera(
        type(rig)(
            camera=type(cam)(**{**_fields(cam), "rvec": (3.0, 0.0, 0.0), "tvec": (0, 0, 250.0)}),
            pad=rig.pad,
            instruments=rig.instruments,
        ),
        result,
    )
    assert not again.pose_dropped and again.rig.camera.tvec == (0, 0, 250.0)


def _fields(obj) -> dict:
    return {name: getattr(obj, name) for name in obj.__slots__}


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pinhole_folder(tmp_path_factory, pinhole_rendered) -> Path:
    folder = tmp_path_factory.mktemp("pinhole_views")
    for i, r in enumerate(pinhole_rendered):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), r.image)
    cv2.imwrite(str(folder / "view99_blank.png"), np.full((480, 640), 128, np.uint8))
    return folder


@pytest.fixture()
def rig_file(tmp_path) -> Path:
    path = tmp_path / "rig.toml"
    save_rig(default_rig(640, 480), path)
    return path


def test_cli_writes_the_rigs_camera(pinhole_folder, rig_file, tmp_path, capsys):
    out = tmp_path / "calibrated.toml"
    before = rig_file.read_text()
    code = cli(
        "calibrate", "camera", pinhole_folder, "--rig", rig_file, "--model", "pinhole", "--out", out
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert rig_file.read_text() == before  # --out: the rig itself is untouched
    cam = load_rig(out).camera
    assert cam.model == "pinhole" and not cam.has_pose
    assert cam.K[0][0] == pytest.approx(PINHOLE.fx, rel=FOCAL_REL_TOL)
    assert cam.K[0][2] == pytest.approx(PINHOLE.cx, abs=PRINCIPAL_POINT_TOL_PX)
    text = captured.out
    assert "calibration views: 8 images in" in text
    assert "view99_blank.png" in text and "not found" in text
    assert "pinhole 640x480 from 7 of 8 views" in text
    assert "pose" in text and "[camera] written to" in text


def test_cli_without_a_board_in_any_image(tmp_path, rig_file, capsys):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"wall{i}.png"), np.full((120, 160), 90 + i, np.uint8))
    assert cli("calibrate", "camera", tmp_path, "--rig", rig_file) == 1
    err = capsys.readouterr().err
    assert "9x6 chessboard is not found in any of the 3 views" in err and "--board" in err


def test_cli_with_too_few_views(pinhole_folder, rig_file, capsys):
    files = [pinhole_folder / "view00.png", pinhole_folder / "view01.png"]
    assert cli("calibrate", "camera", *files, "--rig", rig_file) == 1
    err = capsys.readouterr().err
    assert "only 2 of the 2 views can be used" in err and "at least 3" in err


def test_cli_without_the_rig_file(pinhole_folder, tmp_path, capsys):
    missing = tmp_path / "none" / "rig.toml"
    assert cli("calibrate", "camera", pinhole_folder, "--rig", missing) == 2
    err = capsys.readouterr().err
    assert "no such rig file" in err and "lapsight synth" in err and "docs/formats.md" in err
    assert not missing.exists()


def test_cli_help_explains_the_options(capsys):
    assert cli("calibrate", "camera", "--help") == 0
    text = capsys.readouterr().out
    for word in ("--rig", "--board", "--square-mm", "--model", "--max-views", "--out", "9x6"):
        assert word in text, word
