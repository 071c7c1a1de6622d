"""The camera pose from the pad: corners and pose against the renderer's true pose, the corner
labels, the Euler convention, the clear errors, ensure_pose and ``lapsight calibrate pose``.

Tolerances are a little above what docs/pose.md reports as measured (static scene, JPEG 85)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from lapsight.camera import camera_from_config, look_at_pose, pose_from_config
from lapsight.cli import main
from lapsight.colors import PAD_PRESET, hsv_range_center, hsv_to_bgr
from lapsight.pose.pad import (
    PadPose,
    PoseError,
    detect_pad,
    ensure_pose,
    euler_deg,
    pad_corners_box,
    pose_difference,
    pose_from_pad,
    rig_with_pose,
)
from lapsight.rig import load_rig, save_rig
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import build
from lapsight.synthetic.scene import default_rig
from tests.conftest import synth_static

JPEG_QUALITY = 85
# Measured (docs/pose.md): 640x480 centre 0.15-0.18 mm, rotation 0.04 deg, corners <= 0.07 px;
# 320x240 centre 0.85-0.93 mm, rotation 0.17-0.19 deg, corners <= 0.10 px.
TOLERANCE = {
    (640, 480): {"centre_mm": 0.4, "rotation_deg": 0.1, "corner_px": 0.15},
    (320, 240): {"centre_mm": 1.3, "rotation_deg": 0.3, "corner_px": 0.2},
}
# The corners' reprojection error through the fitted pose (measured <= 0.03 px).
REPROJECTION_RMS_PX = 0.1
# The refined corners against those of the mask's contour (measured 5 to 10 times better).
REFINEMENT_GAIN = 3.0


def _render(rig, seed: int = 0) -> np.ndarray:
    """Frame 0 of the static scenario for ``rig``, through JPEG at quality 85."""
    scenario = build("static", rig, seed)
    image, _ = Renderer(rig, seed=seed).render(
        scenario.poses_at(0.0), None, np.random.default_rng(seed)
    )
    return _jpeg(image)


def _jpeg(image: np.ndarray) -> np.ndarray:
    """The image through JPEG at quality 85, as the synthetic session's video stores it."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _with_pose(rig, centre, target, roll_rad: float = 0.0):
    pose = look_at_pose(np.array(centre, float), np.array(target, float), roll_rad)
    return rig_with_pose(rig, pose)


def _true_corners(rig) -> np.ndarray:
    cam = camera_from_config(rig.camera)
    return cam.project_box(pad_corners_box(rig), pose_from_config(rig.camera))


@pytest.fixture(scope="module")
def scenes():
    """(rig, frame) of the default trainer at 640x480 and 320x240, rendered once."""
    out = {}
    for size in TOLERANCE:
        rig = default_rig(*size)
        out[size] = (rig, _render(rig))
    return out


@pytest.mark.parametrize("size", list(TOLERANCE))
def test_pose_matches_the_rendered_pose(scenes, size):
    rig, image = scenes[size]
    tol = TOLERANCE[size]
    cam = camera_from_config(rig.camera)
    det = detect_pad(image, rig, cam)
    found = pose_from_pad(det, rig, cam)
    corner_err = np.hypot(*(det.corners_px - _true_corners(rig)).T)
    assert corner_err.max() < tol["corner_px"]
    centre_mm, rotation_deg = pose_difference(found.pose, pose_from_config(rig.camera))
    assert centre_mm < tol["centre_mm"]
    assert rotation_deg < tol["rotation_deg"]
    assert found.rms_px < REPROJECTION_RMS_PX
    assert found.reprojection_px.shape == (4,)
    np.testing.assert_allclose(found.rms_px, np.sqrt(np.mean(found.reprojection_px**2)))
    # The default camera: 250 mm above the pad, looking 9.1 deg forward of straight down.
    assert found.height_mm == pytest.approx(250.0, abs=tol["centre_mm"])
    assert found.tilt_deg == pytest.approx(9.09, abs=0.1 + tol["rotation_deg"])


@pytest.mark.parametrize("size", list(TOLERANCE))
def test_edge_refinement_beats_the_contour_polygon(scenes, size):
    rig, image = scenes[size]
    det = detect_pad(image, rig, camera_from_config(rig.camera))
    truth = _true_corners(rig)
    refined = np.hypot(*(det.corners_px - truth).T).max()
    coarse = np.hypot(*(det.coarse_px - truth).T).max()
    assert refined * REFINEMENT_GAIN < coarse
    # Every side was measured along most of its length, instruments and shadows crossing it.
    assert (det.edge_points > 50).all()
    assert (det.edge_rms_px < 0.3).all()


# Camera set-ups the corner labels and the edges must survive (320x240 unless the feature needs
# more pixels). Tolerances: camera centre mm, rotation deg; measured: rolled 0.35-0.38 mm and
# 0.08-0.09 deg, pinhole 0.11 mm 0.02 deg, square pad 0.20 mm 0.06 deg, near face 0.10 mm
# 0.015 deg.
VARIANTS = {
    # Rolled 0.6 rad (34 deg) about the optical axis: the near side still lowest in the image.
    "rolled": ((320, 240), lambda r: _with_pose(r, (0, -35, 250), (0, 5, 0), 0.6), 0.8, 0.2),
    "rolled the other way": (
        (320, 240),
        lambda r: _with_pose(r, (0, -35, 250), (0, 5, 0), -0.6),
        0.8,
        0.2,
    ),
    # A pinhole camera with barrel distortion.
    "pinhole": (
        (320, 240),
        lambda r: replace(
            r,
            camera=replace(
                r.camera,
                model="pinhole",
                K=((210.0, 0.0, 160.5), (0.0, 210.0, 119.0), (0.0, 0.0, 1.0)),
                D=(-0.05, 0.01, 0.0, 0.0, 0.0),
            ),
        ),
        0.8,
        0.2,
    ),
    # A square pad: the aspect cannot tell the sides apart, the image's bottom does.
    "square pad": ((320, 240), lambda r: replace(r, pad=replace(r.pad, depth_mm=160.0)), 0.8, 0.2),
    # The camera behind the pad's near edge sees its 10 mm side face (3.4 px wide here): the
    # edge must be the top surface's, not the face's bottom (6.5 mm off without the face scan).
    "near face in view": (
        (640, 480),
        lambda r: _with_pose(r, (0, -120, 230), (0, 0, 0)),
        0.25,
        0.04,
    ),
}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_pose_in_other_set_ups(name):
    size, make, centre_tol, rotation_tol = VARIANTS[name]
    rig = make(default_rig(*size))
    image = _render(rig)
    cam = camera_from_config(rig.camera)
    det = detect_pad(image, rig, cam)
    # Box-frame order: each detected corner is the true corner of that name.
    assert np.hypot(*(det.corners_px - _true_corners(rig)).T).max() < 0.5
    found = pose_from_pad(det, rig, cam)
    centre_mm, rotation_deg = pose_difference(found.pose, pose_from_config(rig.camera))
    assert centre_mm < centre_tol
    assert rotation_deg < rotation_tol


def test_an_instrument_across_the_pad_does_not_hide_it(small_rig, renderer):
    """At 7.6 s of the suturing session the right instrument lies across the pad and cuts its
    mask in three pieces (the whole pad is used, not the largest piece; measured 0.99 mm,
    0.20 deg, corners within 0.09 px)."""
    scenario = build("suturing", small_rig, 0)
    image, _ = renderer.render(
        scenario.poses_at(7.6), scenario.thread_at(7.6), np.random.default_rng(0)
    )
    cam = camera_from_config(small_rig.camera)
    det = detect_pad(_jpeg(image), small_rig, cam)
    assert np.hypot(*(det.corners_px - _true_corners(small_rig)).T).max() < 0.2
    found = pose_from_pad(det, small_rig, cam)
    centre_mm, rotation_deg = pose_difference(found.pose, pose_from_config(small_rig.camera))
    assert centre_mm < TOLERANCE[(320, 240)]["centre_mm"]
    assert rotation_deg < TOLERANCE[(320, 240)]["rotation_deg"]


# Euler angles: rotations about the box's x, y, z away from looking straight down.
EULER_CASES = [
    # (camera centre, target, roll rad) -> (a, b, c) degrees
    ((0, 0, 250), (0, 0, 0), 0.0, (0.0, 0.0, 0.0)),
    # Looking 10 deg forward (towards +y): a = +10.
    ((0, 0, 250), (0, 250 * np.tan(np.radians(10)), 0), 0.0, (10.0, 0.0, 0.0)),
    # Looking 10 deg to the right (towards +x): a rotation about y by -10.
    ((0, 0, 250), (250 * np.tan(np.radians(10)), 0, 0), 0.0, (0.0, -10.0, 0.0)),
    # Rolled about the optical axis while looking straight down: about the vertical.
    ((0, 0, 250), (0, 0, 0), np.radians(5), (0.0, 0.0, -5.0)),
]


@pytest.mark.parametrize(("centre", "target", "roll", "expected"), EULER_CASES)
def test_euler_angles_convention(centre, target, roll, expected):
    pose = look_at_pose(np.array(centre, float), np.array(target, float), roll)
    np.testing.assert_allclose(euler_deg(pose), expected, atol=1e-6)


def _pink_disc(size=(320, 240)) -> np.ndarray:
    w, h = size
    image = np.zeros((h, w, 3), np.uint8)
    pink = tuple(int(v) for v in hsv_to_bgr(hsv_range_center(*PAD_PRESET)))
    cv2.circle(image, (w // 2, h // 2), h // 3, pink, -1)
    return image


def _shifted_left(image: np.ndarray, px: int) -> np.ndarray:
    out = np.zeros_like(image)
    out[:, :-px] = image[:, px:]
    return out


ERROR_CASES = {
    "black": (lambda img: np.zeros_like(img), "the pad was not found in frame 7"),
    "wrong size": (lambda img: img[:200], "is 320x200 pixels but the rig's camera is 320x240"),
    "grey": (lambda img: cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), "not a colour (BGR, 8-bit) image"),
    "disc": (lambda img: _pink_disc(), "outline in frame 7 is not four-sided"),
    "off the image": (lambda img: _shifted_left(img, 130), "the pad runs off the edge of frame 7"),
}


@pytest.mark.parametrize("name", list(ERROR_CASES))
def test_no_pad_is_a_clear_error(scenes, name):
    rig, image = scenes[(320, 240)]
    make, message = ERROR_CASES[name]
    with pytest.raises(PoseError) as info:
        detect_pad(make(image), rig, camera_from_config(rig.camera), where="frame 7")
    assert message in str(info.value)
    assert "\n" not in str(info.value)
    assert info.value.exit_code != 0


def test_ensure_pose_keeps_a_given_pose_and_finds_a_missing_one(scenes):
    rig, image = scenes[(320, 240)]
    cam = camera_from_config(rig.camera)
    same, none = ensure_pose(rig, image, cam)
    assert same is rig and none is None
    bare = replace(rig, camera=replace(rig.camera, rvec=None, tvec=None))
    posed, found = ensure_pose(bare, image, cam)
    assert isinstance(found, PadPose)
    assert posed.camera.has_pose
    assert replace(posed, camera=bare.camera) == bare  # nothing else changed
    centre_mm, _ = pose_difference(pose_from_config(posed.camera), pose_from_config(rig.camera))
    assert centre_mm < TOLERANCE[(320, 240)]["centre_mm"]
    assert "mm" in str(found) and "px" in str(found)
    with pytest.raises(PoseError, match="the pad was not found in the first frame"):
        ensure_pose(bare, np.zeros_like(image), cam)


# ------------------------------------------------------------------ lapsight calibrate pose -----


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 3-frame static session at 320x240 and a copy of its rig without the camera pose."""
    out = tmp_path_factory.mktemp("pose")
    synth_static(out, "320x240", 0.12)
    truth = load_rig(out / "rig.toml")
    bare = out / "bare.toml"
    save_rig(replace(truth, camera=replace(truth.camera, rvec=None, tvec=None)), bare)
    return out, truth, bare


def test_calibrate_pose_writes_the_pose_into_the_rig(session, tmp_path, capsys):
    out, truth, bare = session
    target = tmp_path / "posed.toml"
    assert (
        main(
            [
                "calibrate",
                "pose",
                "--rig",
                str(bare),
                "--video",
                str(out / "video.avi"),
                "--out",
                str(target),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "pad found in frame 0 of" in text
    assert "rvec" in text and "tvec" in text and "above the pad" in text and "Euler" in text
    assert "reprojection error" in text
    posed = load_rig(target)
    assert posed.camera.has_pose
    centre_mm, rotation_deg = pose_difference(
        pose_from_config(posed.camera), pose_from_config(truth.camera)
    )
    assert centre_mm < TOLERANCE[(320, 240)]["centre_mm"]
    assert rotation_deg < TOLERANCE[(320, 240)]["rotation_deg"]
    # Everything but rvec/tvec kept.
    assert replace(posed, camera=truth.camera, source=truth.source) == truth
    assert not load_rig(bare).camera.has_pose  # --out leaves --rig alone


def test_calibrate_pose_without_a_pad_is_one_line_and_leaves_the_rig(session, tmp_path, capsys):
    _, _, bare = session
    video = tmp_path / "black.avi"
    writer = cv2.VideoWriter(
        str(video), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (320, 240)
    )
    for _ in range(3):
        writer.write(np.zeros((240, 320, 3), np.uint8))
    writer.release()
    before = bare.read_text()
    assert main(["calibrate", "pose", "--rig", str(bare), "--video", str(video)]) == 1
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1
    assert f"the pad was not found in frames 0-2 of {video}" in lines[0]  # 3 frames
    assert "pad.hsv_low/high (lapsight colors sample)" in lines[0]
    assert bare.read_text() == before


def test_calibrate_pose_frame_beyond_the_video(session, capsys):
    out, _, bare = session
    video = out / "video.avi"
    assert (
        main(["calibrate", "pose", "--rig", str(bare), "--video", str(video), "--frame", "9"]) == 1
    )
    assert "there is no frame 9" in capsys.readouterr().err
