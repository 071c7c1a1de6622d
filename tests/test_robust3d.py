"""3D that does not hang on what a user cannot know (issue 12): camera geometry off the image
(a real pinhole calibration's polynomial folds back a few tens of degrees past its image), the
band's effective diameter estimated online, and what ``track`` reports of it."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest

from lapsight.camera import Pose, camera_from_config, look_at_pose, pose_from_config
from lapsight.camera.models import FisheyeCamera, PinholeCamera
from lapsight.pose import _pivot
from lapsight.pose.estimators import BandRadius, ModelConfig, ModelEstimator, pivot_of_direction
from lapsight.synthetic.scene import default_rig
from lapsight.tracking.tracker import (
    DETECTED,
    InstrumentTracker,
    MarkerObservation,
    MarkerTracker,
    TrackerConfig,
)
from tests.conftest import cli
from tests.test_pose3d import observation


def _pinhole(width=1920, height=1080, hfov_deg=90.0):
    """A wide pinhole with the barrel distortion a real calibration of such a lens gives."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0, width / 2 - 0.5 + 4.0], [0, f, height / 2 - 0.5 - 3.0], [0, 0, 1.0]])
    return PinholeCamera(width, height, K, np.array([-0.15, 0.03, 4e-4, -3e-4, -0.002]))


def _fisheye(width=1280, height=720):
    K = np.array([[600.0, 0, 641.0], [0, 600.0, 358.0], [0, 0, 1.0]])
    return FisheyeCamera(width, height, K, np.array([0.021, -0.0093, 0.0031, -0.00052]))


# ----------------------------------------------------------------------- the valid cone --------
def test_pinhole_polynomial_folds_back_and_project_refuses_beyond():
    cam = _pinhole()
    assert cam.covers_image()
    assert math.radians(50) < cam.max_angle_rad < math.radians(80)
    # Just inside the cone: a proper image point; past it, and behind the camera: none.
    inside = np.array([[math.tan(cam.max_angle_rad - 0.05), 0.0, 1.0]])
    assert np.isfinite(cam.project(inside)).all()
    for angle in (cam.max_angle_rad + 0.02, math.radians(85)):
        far = np.array([[math.sin(angle), 0.0, math.cos(angle)]])
        assert np.isnan(cam.project(far)).all()
    assert np.isnan(cam.project(np.array([[10.0, 5.0, -100.0]]))).all()
    # What the polynomial alone does there: the point folds back toward the image centre.
    xy = np.array([[math.tan(math.radians(80)), 0.0]])
    assert cam.distort_normalized(xy)[0, 0] < math.tan(cam.max_angle_rad)


def test_fisheye_cone_goes_past_ninety_degrees():
    cam = _fisheye()
    assert cam.max_angle_rad > math.radians(100)
    assert np.isfinite(cam.project(np.array([[1.0, 0.0, -0.1]]))).all()


@pytest.mark.parametrize("make", [_pinhole, _fisheye])
@pytest.mark.parametrize("off_axis_deg", [50.0, 65.0, 75.0, 85.0])
def test_direction_toward_a_point_off_the_image(make, off_axis_deg):
    """The image direction from a band toward its trocar, however far off the axis the
    trocar is: the tangent of the true 3D line's image, to a fraction of a degree."""
    cam = make()
    rng = np.random.default_rng(int(off_axis_deg))
    for _ in range(10):
        uv = rng.uniform([0.2 * cam.width, 0.2 * cam.height], [0.8 * cam.width, 0.8 * cam.height])
        P = cam.unproject(uv[None])[0] * rng.uniform(150, 300)
        a = math.radians(off_axis_deg)
        phi = rng.uniform(0, 2 * math.pi)
        T = 250.0 * np.array([math.sin(a) * math.cos(phi), math.sin(a) * math.sin(phi), 0.0])
        T[2] = 250.0 * math.cos(a)
        got = cam.direction_toward(uv, T)
        # The truth: a short step along the 3D line, projected (it stays in view).
        step = (
            cam.project((P + 1e-3 * (T - P) / np.linalg.norm(T - P))[None])[0]
            - cam.project(P[None])[0]
        )
        want = step / np.linalg.norm(step)
        assert math.degrees(math.acos(min(1.0, float(got @ want)))) < 0.5


def test_tracker_finds_the_proximal_end_with_trocars_far_outside_a_pinhole_view():
    """The trocars 60-80 degrees off the axis of a distorted pinhole: projected through the
    polynomial they landed in the opposite quadrant and every band came out reversed."""
    rig = default_rig(1920, 1080)
    cam = _pinhole()
    pose = look_at_pose(np.array([0.0, -20.0, 200.0]), np.array([0.0, 0.0, 0.0]))
    beyond = 0
    for T in ([-230.0, -60.0, 150.0], [210.0, 40.0, 120.0], [-60.0, -240.0, 180.0]):
        ins = dataclasses.replace(rig.instruments[0], trocar_mm=tuple(T))
        off = math.degrees(
            math.acos(pose.to_camera(np.array(T))[2] / np.linalg.norm(pose.to_camera(np.array(T))))
        )
        assert 55 < off < 95  # beside the camera, even
        tr = InstrumentTracker(ins, cam, pose, (0, 0, 1920, 1080), TrackerConfig())
        for tip in ([-20.0, 10.0, 10.0], [30.0, -20.0, 30.0]):
            tip = np.array(tip)
            d = (tip - np.array(T)) / np.linalg.norm(tip - np.array(T))
            dist, prox = tip - 15.0 * d, tip - 35.0 * d
            uv = cam.project_box(np.array([dist, prox]), pose)
            want = (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])
            got = tr.toward_trocar(uv.mean(axis=0))
            assert got @ want > 0.98, (T, tip, got, want)
        if off > math.degrees(cam.max_angle_rad):  # pushed through the polynomial: none
            beyond += 1
            assert np.isnan(cam.project_box(np.array(T), pose)).all()
    assert beyond >= 1


def test_workspace_window_with_corners_outside_the_cone():
    rig = default_rig(1920, 1080)
    cam = _pinhole(hfov_deg=75.0)
    # Low and tilted: the workspace's far top corners are out of the valid cone.
    pose = look_at_pose(np.array([0.0, -150.0, 120.0]), np.array([0.0, 20.0, 0.0]))
    tracker = MarkerTracker(rig, camera=cam, pose=pose)
    x0, y0, x1, y1 = tracker.workspace()
    assert 0 <= x0 < x1 <= 1920 and 0 <= y0 < y1 <= 1080
    pad = np.array([[x, y, 0.0] for x in (-80.0, 80.0) for y in (-60.0, 60.0)])
    uv = cam.project_box(pad, pose)
    ok = np.isfinite(uv).all(axis=1) & cam.in_image(uv)
    assert ok.any()
    assert (uv[ok, 0] >= x0 - 1).all() and (uv[ok, 0] <= x1 + 1).all()
    assert (uv[ok, 1] >= y0 - 1).all() and (uv[ok, 1] <= y1 + 1).all()


# ----------------------------------------------------------------- the band's diameter ---------
@pytest.fixture(scope="module")
def setup():
    rig = default_rig(1920, 1080)
    return rig, camera_from_config(rig.camera), pose_from_config(rig.camera)


def _band_corners(rig, pose: Pose, name: str, tip: np.ndarray, r: float) -> np.ndarray:
    """The band's four outline corners (box frame) for a band of radius ``r``."""
    ins = rig.instrument(name)
    T = np.array(ins.trocar_mm)
    d = (tip - T) / np.linalg.norm(tip - T)
    o, length = ins.marker.tip_offset_mm, ins.marker.length_mm
    out = []
    for E, signs in ((tip - o * d, (1, -1)), (tip - (o + length) * d, (-1, 1))):
        n = np.cross(d, E - pose.centre_box)
        n /= np.linalg.norm(n)
        out.extend(E + s * r * n for s in signs)
    return np.array(out)


def _path(k: int) -> np.ndarray:
    t = k / 25.0
    return np.array([-40.0 + 20 * math.sin(0.7 * t), 10 * math.cos(0.5 * t), 20 + 15 * math.sin(t)])


def _run(rig, cam, pose, true_d, cfg=None, frames=150, noise=0.1, seed=3):
    rng = np.random.default_rng(seed)
    est = ModelEstimator(rig, cam, pose, cfg)
    errs = []
    for k in range(frames):
        tip = _path(k)
        box = _band_corners(rig, pose, "left", tip, true_d / 2)
        got = est.step(observation(cam, pose, box, "left", noise=noise, rng=rng), k / 25.0)
        errs.append(got.tip_mm - tip if got.status == DETECTED else np.full(3, np.nan))
    return est, np.array(errs)


@pytest.mark.parametrize("true_d", [5.0, 5.2, 5.6])
def test_the_band_diameter_is_estimated_and_depth_follows(setup, true_d):
    """Tape over a 5 mm shaft (rig: 5 mm): the diameter is found within 0.02 mm and the tips
    lose the bias along the viewing ray that the rig's value gives them."""
    rig, cam, pose = setup
    est, errs = _run(rig, cam, pose, true_d)
    d = est.diameters()["left"]
    assert abs(d.diameter_mm - true_d) < 0.02, d
    assert d.frames > 100
    assert np.isfinite(errs).all()  # every frame gives a 3D position
    late = errs[50:]
    assert np.sqrt((late**2).mean(axis=0)).max() < 0.35
    if true_d != 5.0:
        _, fixed = _run(rig, cam, pose, true_d, ModelConfig(estimate_diameter=False))
        # With the rig's 5 mm: tips too close to the camera (up), by less than the tape's
        # share of the distance since the ends' centre lines and lengths weigh more than the
        # widths (ModelConfig.sigma_width_px), or (thick tape) no pose fits at all.
        bias = np.nanmean(fixed[50:, 2]) if np.isfinite(fixed[50:, 2]).any() else np.inf
        assert np.isnan(fixed).any() or abs(bias) > max(0.25, 5 * abs(late[:, 2].mean()))


def test_a_band_is_never_estimated_much_thinner_than_its_shaft(setup, tmp_path):
    """Tape lies over the shaft: a band whose widths say 4.5 mm on the rig's 5 mm shaft (a
    pose that fits the wrong depth does that, or a rig whose diameter_mm is too large) is held
    at 0.95 of the shaft, the width's own bias (blur, shading) allowed, and the run says so
    (the sidecar's ``thinner_than_shaft_mm`` and a warning); the upper bound stays the rig's
    value plus 30 %."""
    from lapsight.pipeline import write_bands

    rig, cam, pose = setup
    est, _ = _run(rig, cam, pose, 4.5, frames=60)
    assert 4.75 - 1e-9 <= est.diameters()["left"].diameter_mm < 4.8
    assert est._bounds("left") == pytest.approx((2.375, 3.25))
    said: list[str] = []
    path, problems = write_bands(tmp_path / "t.csv", est.diameters(session=True), said.append)
    assert path is not None and said == problems and len(problems) == 1
    assert "thinner than the shaft" in problems[0] and "diameter_mm 5 mm" in problems[0]
    row = json.loads(path.read_text())["instruments"][0]
    assert row["band_diameter_mm"] == pytest.approx(4.75)
    assert 4.4 < row["thinner_than_shaft_mm"] < 4.6
    free, _ = _run(rig, cam, pose, 4.5, ModelConfig(band_min_over_shaft=0.0), frames=60)
    assert free.diameters()["left"].diameter_mm < 4.6  # without the bound it follows
    assert not free.diameters(session=True)["left"].held
    taped, _ = _run(rig, cam, pose, 5.2, frames=60)  # tape: nothing to say
    _, problems = write_bands(tmp_path / "u.csv", taped.diameters(session=True), said.append)
    row = json.loads((tmp_path / "u.bands.json").read_text())["instruments"][0]
    assert problems == [] and row["thinner_than_shaft_mm"] is None


def test_a_measured_band_diameter_in_the_rig_is_the_prior(setup):
    rig, cam, pose = setup
    ins = rig.instruments[0]
    marker = dataclasses.replace(ins.marker, band_diameter_mm=5.3)
    rig2 = dataclasses.replace(rig, instruments=(dataclasses.replace(ins, marker=marker),))
    est = ModelEstimator(rig2, cam, pose, ModelConfig(estimate_diameter=False))
    assert est.diameters()["left"].diameter_mm == pytest.approx(5.3)
    assert est.diameters()["left"].shaft_mm == pytest.approx(5.0)


def test_band_radius_gates_an_outlier_and_forgets_slowly():
    br = BandRadius(2.5, 0.25, memory_s=30.0)
    for k in range(50):
        assert br.update(2.6, 1e4, k * 0.04)
    assert br.r == pytest.approx(2.6, abs=1e-3)
    assert not br.update(3.4, 1e4, 2.1)  # a thread or the other shaft: far off, gated
    assert br.r == pytest.approx(2.6, abs=1e-3)
    assert br.frames == 50


def test_offline_radius_weighs_both_sides_and_the_session_takes_the_median():
    """The first 40 s measure 2.60 mm, the last 20 s 2.45 mm (the edges biased in another
    light): offline, each time takes the frames about it, on both sides (tau = 10 s), so the
    first half stays near 2.60 where the final online value is near 2.45; the session's one
    radius is the information-weighted median."""
    br = BandRadius(2.5, 0.25, memory_s=30.0)
    ts = np.arange(0.0, 60.0, 0.1)
    for t in ts:
        assert br.update(2.60 if t < 40.0 else 2.45, 400.0, float(t), 0.02)
    tk, rk = br.schedule(10.0)
    np.testing.assert_array_equal(tk, ts)
    # 25 s from the step, its other side weighs e^-2.5 of one side: 0.15 mm x 0.08 / 2
    assert abs(rk[ts < 15.0] - 2.60).max() < 0.008
    # At the end only one side is there, the step 16-20 s back: e^-1.6 of the mass before it.
    assert abs(rk[ts > 56.0] - 2.45).max() < 0.03
    assert br.r < 2.50  # online, the last frames dominate
    assert br.session_r() == pytest.approx(2.60)
    # The cap (floor 0.02 mm: 2500 of information at most) keeps the prior's say: 16 of 2516.
    assert abs(rk[0] - 2.60) > 0.5 * 16 / 2516 * 0.1
    empty = BandRadius(2.5, 0.25, memory_s=30.0)
    assert len(empty.schedule()[0]) == 0 and empty.session_r() == 2.5


def _two_passes(wrong_until_s: float):
    """A forward and a backward pass's radius measurements of the same frames (every 0.1 s
    over 20 s; the backward one's times mirrored, newest first): both 2.60 mm, except the
    forward pass's before ``wrong_until_s``, on the second pose, 2.30 mm."""
    ts = np.round(np.arange(0.0, 20.0, 0.1), 6)
    fwd, back = BandRadius(2.5, 0.25, 30.0, gate=1e9), BandRadius(2.5, 0.25, 30.0, gate=1e9)
    for t in ts:
        assert fwd.update(2.30 if t < wrong_until_s else 2.60 + 1e-4 * t, 400.0, float(t))
    t_end = float(ts[-1])
    for t in ts[::-1]:
        assert back.update(2.60, 100.0, t_end - float(t))
    return ts, fwd, back, t_end


def test_the_first_seconds_of_a_start_on_the_second_pose_take_the_backward_pass():
    """A start on the second pose (variant 11 of bench robustness: its right band's radius
    measured 10-18 % thin for the first seconds): the measurements before the two passes
    agree come from the backward pass, the rest stay the forward pass's own."""
    ts, fwd, back, t_end = _two_passes(wrong_until_s=4.0)
    t0 = fwd.splice(back, t_end)
    assert t0 == pytest.approx(4.0)
    t, r, S, _ = (np.frombuffer(a, np.float64) for a in fwd._log)
    np.testing.assert_allclose(t, ts, atol=1e-6)  # one measurement a frame, in time order
    np.testing.assert_allclose(r[ts < 3.95], 2.60)  # the backward pass's
    np.testing.assert_allclose(S[ts < 3.95], 100.0)
    np.testing.assert_allclose(r[ts > 3.95], 2.60 + 1e-4 * ts[ts > 3.95])  # its own
    np.testing.assert_allclose(S[ts > 3.95], 400.0)
    assert abs(fwd.schedule(10.0)[1][0] - 2.60) < 0.01
    # Unspliced, the schedule's start is 0.1 mm thin: the offline tips several mm off.
    _, plain, _, _ = _two_passes(wrong_until_s=4.0)
    assert plain.schedule(10.0)[1][0] < 2.50


def test_two_passes_that_agree_or_never_agree_splice_nothing():
    _, fwd, back, t_end = _two_passes(wrong_until_s=0.0)
    before = [bytes(a) for a in fwd._log]
    assert fwd.splice(back, t_end) == pytest.approx(0.0)
    assert [bytes(a) for a in fwd._log] == before
    _, fwd, back, t_end = _two_passes(wrong_until_s=99.0)
    before = [bytes(a) for a in fwd._log]
    assert math.isnan(fwd.splice(back, t_end))
    assert [bytes(a) for a in fwd._log] == before


def _left_band_pose(setup):
    """The left instrument with its tip at (-30, 0, 10) mm: the camera, the trocar, the band's
    offset and length, the tip, its pivot parameters and the box's pose (R, t, C)."""
    rig, cam, pose = setup
    ins = rig.instrument("left")
    T, o, length = np.array(ins.trocar_mm), ins.marker.tip_offset_mm, ins.marker.length_mm
    tip = np.array([-30.0, 0.0, 10.0])
    a, b = pivot_of_direction((tip - T) / np.linalg.norm(tip - T))
    p = np.array([a, b, np.linalg.norm(tip - T)])
    return cam, T, o, length, tip, p, (pose.R, pose.t, pose.centre_box)


def test_radius_information_recovers_a_radius_step(setup):
    """One Gauss-Newton step of the joint fit from a pose fitted at the wrong radius."""
    cam, T, o, length, _tip, p, (R, t, C) = _left_band_pose(setup)
    meas = np.empty((4, 2))
    _pivot.band_outline(p, T, R, t, C, 2.6, o, length, meas)
    w_a, w_l = np.full(4, cam.fx / 0.25), np.full(4, cam.fx / 0.6)
    fitted, cov = np.empty(3), np.empty((3, 3))
    _pivot.fit_pivot(p, T, R, t, C, 2.5, o, length, meas, w_a, w_l, 30, fitted, cov)
    out = np.empty(2)
    assert _pivot.radius_information(fitted, T, R, t, C, 2.5, o, length, meas, w_a, w_l, out)
    assert 2.5 + out[0] == pytest.approx(2.6, abs=0.003)
    assert 1 / math.sqrt(out[1]) < 0.1  # one frame pins the radius to a tenth of a mm
    meas[0] = np.nan  # a missing corner pins nothing
    assert not _pivot.radius_information(fitted, T, R, t, C, 2.5, o, length, meas, w_a, w_l, out)


def _fit_depth_error(setup, widen_px: float, shift_px: float, wr: float) -> float:
    """The tip's error (mm) of a pivot fit to exact corners whose ends are widened by
    ``widen_px`` (each side outward) and shifted across the band by ``shift_px``, with the
    width weighed ``wr`` times the centre line."""
    cam, T, o, length, tip, p, (R, t, C) = _left_band_pose(setup)
    meas = np.empty((4, 2))
    _pivot.band_outline(p, T, R, t, C, 2.5, o, length, meas)
    for i, j in ((0, 1), (3, 2)):  # each end: c_i = E + r n, c_j = E - r n
        n = (meas[i] - meas[j]) / np.linalg.norm(meas[i] - meas[j])
        meas[i] += (widen_px + shift_px) / cam.fx * n
        meas[j] += (-widen_px + shift_px) / cam.fx * n
    w_a, w_l = np.full(4, cam.fx / 0.25), np.full(4, cam.fx / 0.6)
    fitted, cov = np.empty(3), np.empty((3, 3))
    rms = _pivot.fit_pivot(p, T, R, t, C, 2.5, o, length, meas, w_a, w_l, 30, fitted, cov, wr)
    assert np.isfinite(rms)
    return float(np.linalg.norm(T + fitted[2] * _direction(fitted) - tip))


def _direction(p: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    _pivot.direction(p[0], p[1], out)
    return out


def test_an_ends_width_weighs_less_than_its_centre_line(setup):
    """Exact corners are fitted exactly whatever the weights; a width 0.5 px too wide at both
    ends (tape, blur) moves the tip less with the width's own weight (ModelConfig's 0.7 px:
    wr = 0.5); a centre line shifted by 0.5 px (the same corner noise, no bias) moves it as
    the corners' weights say, with or without."""
    assert _fit_depth_error(setup, 0.0, 0.0, 1.0) < 1e-6
    assert _fit_depth_error(setup, 0.0, 0.0, 0.5) < 1e-6
    full, light = _fit_depth_error(setup, 0.5, 0.0, 1.0), _fit_depth_error(setup, 0.5, 0.0, 0.5)
    assert full > 1.5  # mm (2.04): depth from the width, as issue 12 found it
    assert light < 0.35 * full  # (0.59 mm)
    shifted = [_fit_depth_error(setup, 0.0, 0.5, wr) for wr in (1.0, 0.5)]
    assert shifted[1] == pytest.approx(shifted[0], rel=0.05)  # (0.14 mm both)
    est = ModelEstimator(*setup)
    assert est._wr == pytest.approx(math.sqrt(2) * 0.25 / 0.7)


def _nearest_circle_point(E, d, C, rho, R, t):
    """Brute force: the point of the circle (centre E, axis d, radius rho) nearest the camera
    centre C, projected by the ideal pinhole (normalised)."""
    u = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    th = np.linspace(0.0, 2 * np.pi, 3601)
    for _ in range(3):  # a grid, then finer grids about its best point
        X = E + rho * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * w)
        best = th[np.argmin(np.linalg.norm(X - C, axis=1))]
        th = np.linspace(best - 2 * (th[1] - th[0]), best + 2 * (th[1] - th[0]), 3601)
    Xb = E + rho * (np.cos(best) * u + np.sin(best) * w)
    xc = R @ Xb + t
    return xc[:2] / xc[2]


@pytest.mark.parametrize("toward", [False, True])  # the shaft pointing away from the camera
def test_band_apex_is_the_end_circles_point_nearest_the_camera(setup, toward):
    """The apex of each end's visible arc is the end circle's point nearest the camera: the
    band's radius at the end whose face is hidden, the shaft's where the face is seen."""
    _cam, T, o, length, tip, _p, (R, t, C) = _left_band_pose(setup)
    if toward:  # the tip end the nearer: a third of the way from the trocar to the camera
        tip = T + 0.33 * (C - T) + np.array([0.0, 40.0, -40.0])
    a, b = pivot_of_direction((tip - T) / np.linalg.norm(tip - T))
    p = np.array([a, b, np.linalg.norm(tip - T)])
    d = _direction(p)
    r, r_in = 2.65, 2.5
    out = np.empty((2, 2))
    _pivot.band_apex(p, T, R, t, C, r, r_in, o, length, out)
    ends = (tip - o * d, tip - (o + length) * d)
    # The distal face (normal +d) is seen when d points toward the camera.
    seen = (float(d @ (C - ends[0])) > 0, float(d @ (C - ends[1])) < 0)
    assert seen[0] != seen[1]  # one face seen, the other hidden
    assert seen[0] == toward
    for e in range(2):
        rho = r_in if seen[e] else r
        want = _nearest_circle_point(ends[e], d, C, rho, R, t)
        np.testing.assert_allclose(out[e], want, atol=1e-8)  # r against r_in: 1e-3
    _pivot.band_apex(p, T, R, t, C, r, 0.0, o, length, out)  # no shaft radius: the band's
    for e in range(2):
        np.testing.assert_allclose(out[e], _nearest_circle_point(ends[e], d, C, r, R, t), atol=1e-8)


def test_the_end_apexes_place_the_band_where_the_corners_bulge_prior_did_not(setup):
    """The 2D places each end's corners through the bulge it assumes from the frame's own
    width and length; a wrong bulge moves both corners of an end along the band while the
    arc's apex stays where the image shows it. Given the apexes, the fit takes the ends'
    place from them, and the tip is where it was; from the corners alone it is not."""
    cam, T, o, length, tip, p, (R, t, C) = _left_band_pose(setup)
    r, r_in = 2.65, 2.5
    meas = np.full((6, 2), np.nan)
    _pivot.band_outline(p, T, R, t, C, r, o, length, meas)
    _pivot.band_apex(p, T, R, t, C, r, r_in, o, length, meas[4:])
    axis = meas[0] + meas[1] - meas[2] - meas[3]
    axis /= np.linalg.norm(axis)
    # The distal corners 0.6 px further out, the proximal 0.3 px further in: the band 0.9 px
    # long, as a bulge assumed too flat at one end and too round at the other makes it.
    meas[:2] += 0.6 / cam.fx * axis
    meas[2:4] += 0.3 / cam.fx * axis
    w_a, w_l = np.full(4, cam.fx / 0.25), np.full(4, cam.fx / 0.6)
    errs = []
    for rows in (meas[:4].copy(), meas):
        fitted, cov = np.empty(3), np.empty((3, 3))
        rms = _pivot.fit_pivot(
            p, T, R, t, C, r, o, length, rows, w_a, w_l, 30, fitted, cov, 1.0, r_in
        )
        assert np.isfinite(rms)
        errs.append(float(np.linalg.norm(T + fitted[2] * _direction(fitted) - tip)))
    assert errs[0] > 0.4  # mm: the corners alone (0.61 mm)
    assert errs[1] < 1e-6  # the apexes put the ends back


# ----------------------------------------------------------------------- track reports it ------
def test_track_writes_the_band_estimates_and_warns_when_far_from_the_rig(tmp_path, capsys):
    from tests.conftest import synth_static

    synth_static(tmp_path / "s", "960x540", 0.6)
    rig_text = (tmp_path / "s" / "rig.toml").read_text()
    # The rig says 4 mm, the rendered band is 5 mm: 25 % off, more than tape explains.
    (tmp_path / "off.toml").write_text(rig_text.replace("diameter_mm = 5.0", "diameter_mm = 4.0"))
    capsys.readouterr()
    code = cli(
        "track", tmp_path / "s" / "video.avi", "--rig", tmp_path / "off.toml",
        "--out", tmp_path / "traj.csv",
    )  # fmt: skip
    captured = capsys.readouterr()
    out = captured.out + captured.err
    side = json.loads((tmp_path / "traj.bands.json").read_text())
    rows = {r["instrument"]: r for r in side["instruments"]}
    assert set(rows) == {"left", "right"}
    for r in rows.values():
        assert r["rig_diameter_mm"] == 4.0
        # Pulled a little toward the rig's 4 mm: bands 10 px wide pin the diameter loosely.
        assert 4.5 < r["band_diameter_mm"] < 5.25
        assert r["far_from_rig"] is True
    assert "effective diameter" in out
    assert "from the rig's 4 mm" in " ".join(out.split())
    assert code == 0


# ----------------------------------------------------------------- calibrate trocars -----------
def _sweep(rig, cam, pose, true_d, n, noise, seed):
    from lapsight.pose.trocar import axis_plane_normal  # noqa: F401  (the module under test)

    rng = np.random.default_rng(seed)
    obs = []
    for _ in range(n):
        tip = np.array([rng.uniform(-70, -15), rng.uniform(-45, 45), rng.uniform(4, 55)])
        box = _band_corners(rig, pose, "left", tip, true_d / 2)
        obs.append(observation(cam, pose, box, "left", noise=noise, rng=rng))
    return obs


def test_axis_planes_contain_the_trocar(setup):
    """Each frame's plane through the camera and the band's axis contains the trocar, whatever
    the band's diameter: exact corners, any tape."""
    from lapsight.pose.estimators import _normalised
    from lapsight.pose.trocar import axis_plane_normal, trocar_direction

    rig, cam, pose = setup
    T = np.array(rig.instrument("left").trocar_mm)
    v = pose.to_camera(T)
    v /= np.linalg.norm(v)
    normals = []
    for ob in _sweep(rig, cam, pose, 5.6, 20, 0.0, 1):
        n = axis_plane_normal(_normalised(cam, ob.corners_flat))
        assert abs(n @ v) < 1e-9
        normals.append(n)
    u, keep = trocar_direction(np.array(normals), 5)
    assert keep.all()
    assert abs(u @ v) > 1 - 1e-12


@pytest.mark.parametrize("true_d", [5.0, 5.4])
def test_calibrate_trocars_finds_the_trocar_and_the_band_diameter(setup, true_d):
    """The rig says 5 mm; the band is ``true_d``. The trocar's depth along its line and the
    band's diameter trade off along a shallow ridge (the band's length is the only anchor),
    where the rig's weak prior pulls a little: exact corners of 30 frames give both within
    1.5 mm and 0.05 mm; 0.1 px of noise on 200 frames, within 2 mm and 0.05 mm."""
    from lapsight.pose.trocar import estimate_trocar

    rig, cam, pose = setup
    ins = rig.instrument("left")
    T = np.array(ins.trocar_mm)
    est = estimate_trocar(ins, cam, pose, _sweep(rig, cam, pose, true_d, 30, 0.0, 2))
    assert np.linalg.norm(est.trocar_mm - T) < (0.01 if true_d == 5.0 else 1.5), est
    assert est.band_diameter_mm == pytest.approx(true_d, abs=1e-3 if true_d == 5.0 else 0.05)
    est = estimate_trocar(ins, cam, pose, _sweep(rig, cam, pose, true_d, 200, 0.1, 3))
    assert np.linalg.norm(est.trocar_mm - T) < 2.0, est
    assert est.band_diameter_mm == pytest.approx(true_d, abs=0.05)
    assert 0 < est.band_diameter_sd_mm < 0.1


def test_calibrate_trocars_cli_writes_the_band_diameter_and_warns_without_touches(tmp_path, capsys):
    """The first 8 s of the sweep at 640x360 through the CLI (the whole clip's figures: the slow
    test below): the bands' diameters written as band_diameter_mm beside the shaft's
    diameter_mm, and an instrument whose touches of the pad the clip cut off is warned of."""
    from tests.conftest import cli

    assert cli(
        "synth", "--scenario", "sweep", "--resolution", "640x360", "--seconds", "8",
        "--out", tmp_path / "s",
    ) == 0  # fmt: skip
    capsys.readouterr()
    code = cli(
        "calibrate", "trocars", "--rig", tmp_path / "s" / "rig.toml",
        "--video", tmp_path / "s" / "video.avi", "--out", tmp_path / "cal.toml",
    )  # fmt: skip
    out = " ".join(capsys.readouterr().out.split())
    assert code == 0, out
    assert "right: 0 touch(es) of the pad found" in out and "written to" in out
    from lapsight.rig import load_rig

    cal = load_rig(tmp_path / "cal.toml")
    for ins in cal.instruments:
        assert ins.marker.diameter_mm == 5.0  # the shaft's, as documented
        assert ins.marker.band_diameter_mm == pytest.approx(5.0, abs=0.25)
    # A rig whose shaft is thicker than the band it carries: no tape explains that outline.
    rig_text = (tmp_path / "s" / "rig.toml").read_text()
    assert rig_text.count("diameter_mm = 5.0") == 2
    (tmp_path / "thick.toml").write_text(rig_text.replace("diameter_mm = 5.0", "diameter_mm = 6.5"))
    code = cli(
        "calibrate", "trocars", "--rig", tmp_path / "thick.toml",
        "--video", tmp_path / "s" / "video.avi", "--out", tmp_path / "thick-cal.toml",
    )  # fmt: skip
    out = " ".join(capsys.readouterr().out.split())
    assert code == 0, out
    assert "the band's outline asks for a band thinner than tape over the rig's 6.5 mm" in out
    assert out.count("a band thinner than tape over the rig's 6.5 mm shaft allows") == 2
    assert re.search(r"held at 6\.1[78] mm \(not written\)", out), out
    for ins in load_rig(tmp_path / "thick-cal.toml").instruments:
        assert ins.marker.band_diameter_mm is None  # the rig's own: none


@pytest.mark.slow
def test_calibrate_trocars_writes_the_band_diameter(tmp_path, capsys):
    """The whole sweep clip (16 s, three touches of the pad per instrument) at 960x540, through
    the CLI (30 s: behind the slow marker; the default suite runs the 8 s test above): each
    trocar from its touches (measured 2.9 and 4.4 mm off, 2-3 touches used), the band's
    diameter (measured 4.97 and 5.02 mm; the band is the 5 mm shaft here) written as
    band_diameter_mm, diameter_mm left as the shaft's. A clip without touches is warned of."""
    from tests.conftest import cli

    assert cli(
        "synth", "--scenario", "sweep", "--resolution", "960x540", "--out", tmp_path / "s",
    ) == 0  # fmt: skip
    capsys.readouterr()
    code = cli(
        "calibrate", "trocars", "--rig", tmp_path / "s" / "rig.toml",
        "--video", tmp_path / "s" / "video.avi", "--out", tmp_path / "cal.toml",
    )  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert "touch(es) of the pad found" not in out
    from lapsight.rig import load_rig

    true = load_rig(tmp_path / "s" / "rig.toml")
    cal = load_rig(tmp_path / "cal.toml")
    for ins, t in zip(cal.instruments, true.instruments, strict=True):
        assert ins.marker.diameter_mm == 5.0  # the shaft's, as documented
        assert ins.marker.band_diameter_mm == pytest.approx(5.0, abs=0.08)
        assert np.linalg.norm(np.subtract(ins.trocar_mm, t.trocar_mm)) < 5.0
    code = cli(
        "calibrate", "trocars", "--rig", tmp_path / "s" / "rig.toml",
        "--video", tmp_path / "s" / "video.avi", "--out", tmp_path / "cut.toml",
        "--max-frames", "30",
    )  # fmt: skip
    assert "touch(es) of the pad found" in " ".join(capsys.readouterr().out.split())


def test_a_camera_model_not_valid_over_its_image_is_reported():
    from lapsight.processing import camera_warnings

    assert camera_warnings(_pinhole(), "rig.toml") == []
    w, h = 1920, 1080
    f = (w / 2) / math.tan(math.radians(110) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    folded = PinholeCamera(w, h, K, np.array([-0.32, 0.12, 0.0, 0.0, -0.02]))
    assert not folded.covers_image()
    (msg,) = camera_warnings(folded, "rig.toml")
    assert "not valid" in msg and "calibrate camera" in msg


def test_the_3d_tells_the_2d_which_end_of_the_band_is_the_farther():
    """FrameProcessor.view_cos: the shaft's direction toward the tip against the viewing ray.
    Camera above the pad, trocars above its sides: a tip down on the pad is farther from the
    camera than its band (positive); one raised toward the camera past the band's height is
    nearer (negative); no tip, no answer. The tracker turns it into the end fit's tip_sign."""
    from types import SimpleNamespace

    from lapsight.processing import FrameProcessor
    from lapsight.tracking.tracker import _tip_sign

    proc = FrameProcessor(default_rig(1280, 720))
    ins = proc.rig.instrument("left")
    T, C = np.asarray(ins.trocar_mm), proc.pose.centre_box
    down = SimpleNamespace(instrument="left", tip_mm=np.array([-20.0, 0.0, 0.0]))
    c = proc.view_cos(down)
    d = (down.tip_mm - T) / np.linalg.norm(down.tip_mm - T)
    E = down.tip_mm - (ins.marker.tip_offset_mm + 0.5 * ins.marker.length_mm) * d
    assert c == pytest.approx(d @ (E - C) / np.linalg.norm(E - C), abs=1e-12)
    assert c > 0.1 and _tip_sign(c) == 1.0
    # Straight from the camera through the trocar and beyond: the tip end is the nearer.
    up = SimpleNamespace(instrument="left", tip_mm=T + 60.0 * (C - T) / np.linalg.norm(C - T))
    assert proc.view_cos(up) < -0.9 and _tip_sign(proc.view_cos(up)) == -1.0
    gone = SimpleNamespace(instrument="left", tip_mm=np.full(3, np.nan))
    assert math.isnan(proc.view_cos(gone)) and _tip_sign(math.nan) == 0.0
    assert _tip_sign(0.05) == 0.0  # seen within 6 degrees of side-on: the 3D does not say


def test_truncating_the_band_radius_gives_back_its_state_then():
    """BandRadius.truncate(t): the estimate, its sd, the count and the log as they were at t
    (what a restart of the 3D keeps), and nothing before any measurement."""
    rng = np.random.default_rng(4)
    br = BandRadius(2.5, 0.25, memory_s=30.0)
    then = None
    for k in range(40):
        br.update(2.6 + rng.normal(0, 0.02), 400.0, k / 25.0, 0.005)
        if k == 19:
            then = (br.r, br.sd, br.frames, br.schedule())
    br.truncate(19 / 25.0)
    assert (br.r, br.sd, br.frames) == then[:3]
    np.testing.assert_array_equal(br.schedule()[1], then[3][1])
    br.truncate(-math.inf)
    assert br.frames == 0 and br.r == 2.5 and br.sd == pytest.approx(0.25)


def test_a_band_whose_ends_bulge_against_its_pose_starts_its_3d_anew(setup):
    """ModelConfig.restart_frames (25 by default, 8 here): the ends' own bulge (bulge_cos) says
    the other end is the farther in 8 frames in a row where both it and the pose can tell
    (|cos psi| >= 0.15): the 3D starts anew from the image, and the band's radius goes back to
    what it was when the two last agreed. A frame where the bulge cannot tell holds the run;
    one that agrees ends it."""
    from lapsight.pose.estimators import band_view_cos
    from tests.test_pose3d import truth_corners

    rig, cam, pose = setup
    tip = np.array([-35.0, 5.0, 15.0])
    ob = observation(cam, pose, truth_corners(rig, pose, "left", tip), "left")
    ins = rig.instrument("left")
    back = ins.marker.tip_offset_mm + 0.5 * ins.marker.length_mm
    c = band_view_cos(ins.trocar_mm, tip, back, pose.centre_box)
    assert c > 0.3  # the tip end the farther, plainly

    eight = ModelConfig(restart_frames=8)
    assert ModelConfig().restart_frames == 25

    def run(bulges, cfg=eight):
        est = ModelEstimator(rig, cam, pose, cfg)
        out = []
        for k, b in enumerate(bulges):
            got = est((dataclasses.replace(ob, bulge_cos=b),), k / 25.0)[0]
            out.append((got, set(est.restarted), est.radius["left"].frames))
        return est, out

    agree, against, unsure = c, -c, 0.1
    est, out = run([agree] * 10 + [against] * 4 + [unsure, math.nan] + [against] * 4)
    assert est.restarts["left"] == [19 / 25.0]
    assert [k for k, (_, r, _) in enumerate(out) if r] == [19]
    # The agreeing frames measured the radius, the disagreeing ones too (the same corners
    # here), until the restart dropped the latter; the frame restarted on measures it again.
    assert out[18][2] == out[9][2] + 9 and out[19][2] == out[9][2] + 1
    got = out[19][0]
    assert got.status == DETECTED
    np.testing.assert_allclose(got.tip_mm, tip, atol=1e-3)  # the same corners: the same tip
    # An agreeing frame in the run ends it; a weak bulge (|cos| < 0.15) never counts.
    est, _ = run([agree] * 3 + [against] * 7 + [agree] + [against] * 7 + [-0.1] * 20)
    assert est.restarts["left"] == []
    est, _ = run([against] * 30, ModelConfig(restart_frames=0))
    assert est.restarts["left"] == []
    # Said in the sidecar beside the trajectory (docs/formats.md).
    est, _ = run([agree] * 2 + [against] * 8)
    assert est.diameters()["left"].as_dict()["restarts_s"] == [0.36]
    assert est.diameters()["right"].as_dict()["restarts_s"] == []


def test_bench_robustness_figures_are_absolute_and_count_false_detections(tmp_path):
    """bench robustness's figures on a hand-made trajectory: absolute errors (no alignment),
    the mean error along the viewing ray as a share of the distance, and band-frames detected
    where the band is not (hidden, or corners more than FALSE_PX off) counted apart and left out
    of the errors; then the targets checked and the worst variant named."""
    from lapsight.bench.robustness import (
        FALSE_PX,
        TARGETS,
        DiameterError,
        FailedVariant,
        SettingA,
        VariantResult,
        check_targets,
        summarise,
        trajectory_errors,
    )

    rig = default_rig(1920, 1080)
    C = pose_from_config(rig.camera).centre_box
    corners = np.array([[900.0, 500.0], [910.0, 490.0], [950.0, 530.0], [940.0, 540.0]])
    cells = lambda c: ",".join(f"{v:.4f}" for v in c.ravel())  # noqa: E731
    truth = ["frame,time_s,instrument,x_mm,y_mm,z_mm,visibility," + ",".join(
        f"c{k}_{a}" for k in range(4) for a in "uv")]  # fmt: skip
    traj = ["frame,time_s,instrument,status,x_mm,y_mm,z_mm,u_px,v_px," + ",".join(
        f"c{k}_{a}" for k in range(4) for a in "uv") + ",sd_x_mm,sd_y_mm,sd_z_mm"]  # fmt: skip
    tip = np.array([10.0, 20.0, 30.0])
    ray = (tip - C) / np.linalg.norm(tip - C)
    for f in range(10):
        vis = "occluded" if f == 9 else "visible"
        for name, off in (("left", np.array([0.5, 0.0, 0.0])), ("right", -2.0 * ray)):
            truth.append(f"{f},{f / 25:.6f},{name},{cells(tip)},{vis},{cells(corners)}")
            c = corners + (FALSE_PX + 1.0 if (name == "right" and f == 3) else 0.0)
            est = tip + off
            traj.append(
                f"{f},{f / 25:.6f},{name},detected,{cells(est)},920,515,{cells(c)},0.1,0.1,0.1"
            )
    (tmp_path / "truth.csv").write_text("\n".join(truth) + "\n")
    (tmp_path / "traj.csv").write_text("\n".join(traj) + "\n")
    r = trajectory_errors(tmp_path / "traj.csv", tmp_path / "truth.csv", rig, 1.0)
    left, right = r.instruments["left"], r.instruments["right"]
    assert left.false_detections == 1 and right.false_detections == 2  # hidden, far off
    np.testing.assert_allclose(left.rmse_mm, [0.5, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(left.max_mm, [0.5, 0.0, 0.0], atol=1e-3)
    dist = float(np.linalg.norm(tip - C))
    assert right.ray_bias_pct == pytest.approx(-200.0 / dist, rel=1e-3)  # toward the camera
    assert left.coverage == pytest.approx(1.0)
    result = VariantResult(
        variant=7,
        summary={},
        resolution=(1920, 1080),
        model="pinhole",
        distractors=False,
        pad_pose_centre_error_mm=0.0,
        A=SettingA(
            estimators={"model": r, "model-live": r},
            diameter={
                "left": DiameterError(5.21, 5.2, 0.01, 10),
                "right": DiameterError(5.0, 5.2, -0.2, 10),
            },
        ),
    )
    checks = check_targets(result)
    assert checks["offline_rmse"] is (max(r.both.rmse_mm) <= TARGETS["hd_offline_rmse_mm"])
    assert not checks["no_false_detection"] and not checks["diameter"]
    assert "B_trocars" not in checks  # setting B not run
    result = dataclasses.replace(result, checks=checks)
    small = dataclasses.replace(result, variant=2, resolution=(640, 480), checks={})
    s = summarise([result, small, FailedVariant(3, "RuntimeError: boom")])
    assert s.worst_variant == 7 and s.hd_variants == 1 and s.failed == (3,)
    assert not s.all_targets_met and 7 in s.misses["no_false_detection"]


# ------------------------------------------------- the offline 3D: a burst of wrong fits -------
def _offline(rig, cam, pose, kept, cfg):
    """resolve_offline's tips (one instrument, "left") in frame order, and the frame indices."""
    from types import SimpleNamespace

    from lapsight.pipeline import resolve_offline
    from lapsight.pose.estimators import make_estimator

    proc = SimpleNamespace(
        rig=rig,
        camera=cam,
        pose=pose,
        estimator=None,  # no first pass: the rig's diameters throughout
        new_estimator=lambda kind, model: make_estimator(kind, rig, cam, pose, model),
    )
    out = list(resolve_offline(proc, kept, 12, cfg))
    return [p[0] for p, _ in out], np.array([tips[0].tip_mm for _, tips in out])


def _scaled_obs(cam, pose, rig, tip, scale, rng, noise=0.15):
    """The left band's observation of ``tip``, its outline scaled about its centre by ``1 +
    scale`` (the band seen too large, everything consistent: the fit puts it nearer, with a
    small residual) and 0.15 px of noise."""
    from tests.test_pose3d import truth_corners

    uv = cam.project_box(truth_corners(rig, pose, "left", tip), pose)
    uv = uv.mean(0) + (1.0 + scale) * (uv - uv.mean(0)) + rng.normal(0, noise, uv.shape)
    return MarkerObservation(
        "left", DETECTED, uv, cam.flatten(uv), uv.mean(0), (0, 0, 1, 1), "roi", 100.0, False,
        False,
    )  # fmt: skip


def test_offline_sets_aside_a_burst_of_wrong_fits(setup):
    """Three frames in a row whose band looks 15 % too large (fits 30-40 mm off along the
    viewing ray, with small residuals) on a smooth path. The causal filter gates the first and
    takes the next as a manoeuvre; the fixed-lag smoother over it (the previous offline path)
    is 8.4 mm off there. The session smoother judges each fit by the frames on both sides:
    measured 1.6 mm, the burst's weights ~1e-3, and the other frames as before."""
    rig, cam, pose = setup
    rng = np.random.default_rng(2)
    truth, kept = [], []
    for k in range(200):
        tip = _path(k)
        truth.append(tip)
        scale = 0.15 if 100 <= k < 103 else 0.0
        kept.append((k, k / 25.0, (_scaled_obs(cam, pose, rig, tip, scale, rng),)))
    truth = np.array(truth)
    cfg = ModelConfig(estimate_diameter=False)
    frames, new = _offline(rig, cam, pose, kept, cfg)
    assert frames == list(range(200))
    _, old = _offline(rig, cam, pose, kept, dataclasses.replace(cfg, offline_session=False))
    e_new, e_old = (np.linalg.norm(x - truth, axis=1) for x in (new, old))
    burst, rest = slice(100, 103), np.r_[10:95, 108:200]
    assert e_old[burst].max() > 6.0, e_old[burst]  # measured 8.39
    assert e_new[burst].max() < 2.5, e_new[burst]  # measured 1.58
    assert e_new[rest].max() < 0.5 and np.sqrt((e_new[rest] ** 2).mean()) < 0.2  # 0.34, 0.13


def test_offline_still_follows_a_genuine_fast_move(setup):
    """Still for a second, then pulled back along the shaft at 150 mm/s from one frame to the
    next, then stopped dead: every fit after each step is off the prediction the same way, and
    the frames after it agree with it, so the session smoother takes the move. Only the two
    frames at the steps fit no constant-velocity path from either side (weights ~0.1); measured
    3.4 mm there (the fixed-lag path 4.2 mm), 0.4 mm during the pull and once still."""
    from lapsight.pose.smoother import SessionSmoother

    rig, cam, pose = setup
    T = np.array(rig.instrument("left").trocar_mm)
    start = np.array([-30.0, 0.0, 10.0])
    back = (T - start) / np.linalg.norm(T - start)
    path = [start] * 25 + [start + back * 150.0 * k / 25 for k in range(1, 16)]
    path = np.array(path + [path[-1]] * 25)
    rng = np.random.default_rng(4)
    kept = [
        (k, k / 25.0, (_scaled_obs(cam, pose, rig, p, 0.0, rng, 0.05),)) for k, p in enumerate(path)
    ]
    cfg = ModelConfig(estimate_diameter=False)
    _, new = _offline(rig, cam, pose, kept, cfg)
    _, old = _offline(rig, cam, pose, kept, dataclasses.replace(cfg, offline_session=False))
    e_new, e_old = (np.linalg.norm(x - path, axis=1) for x in (new, old))
    assert e_new.max() < 3.6 and e_new.max() < e_old.max(), (e_new.max(), e_old.max())
    assert e_new[28:37].max() < 0.6 and e_new[-10:].max() < 0.6  # pulling; still again
    est = ModelEstimator(rig, cam, pose, cfg)
    sm = SessionSmoother(est)
    for payload in kept:
        sm.push(payload, est(payload[2], payload[1]))
    sm.flush()
    w = sm.weights["left"]
    assert (w < 0.5).sum() <= 2 and (w[28:37] == 1.0).all()


def test_session_smoother_is_the_filters_rts_without_outliers(setup):
    """With no reweighting and no gate, the session smoother is the full Rauch-Tung-Striebel
    pass over the estimator's own filter: the fixed-lag smoother with a lag longer than the
    session gives the same tips, across a hidden stretch (coasting, its velocity decaying) and
    a restart after a loss."""
    from lapsight.pose.smoother import LagSmoother, SessionSmoother
    from lapsight.tracking.tracker import LOST

    rig, cam, pose = setup
    rng = np.random.default_rng(7)
    cfg = ModelConfig(estimate_diameter=False, gate_chi2=1e12)
    gone = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    seq = []
    for k in range(160):
        hidden = 60 <= k < 66 or 100 <= k < 120  # coasting, then lost (0.8 s): a restart
        seq.append(gone if hidden else _scaled_obs(cam, pose, rig, _path(k), 0.0, rng, 0.2))
    a, b = ModelEstimator(rig, cam, pose, cfg), ModelEstimator(rig, cam, pose, cfg)
    lag, ses = LagSmoother(a, 1000), SessionSmoother(b, iterations=0)
    for k, ob in enumerate(seq):
        lag.push(k, a((ob,), k / 25.0))
        ses.push(k, b((ob,), k / 25.0))
    x = [tips[0] for _, tips in lag.flush()]
    y = [tips[0] for _, tips in ses.flush()]
    assert [e.status for e in x] == [e.status for e in y]
    assert sum(e.status == LOST for e in y) > 0
    for e, f in zip(x, y, strict=True):
        if e.status != LOST:
            np.testing.assert_allclose(f.tip_mm, e.tip_mm, atol=2e-3)
            assert (f.sd_mm <= e.sd_mm + 1e-6).all()  # the smoothed sd: at most the filtered


# ------------------------------------------------ the live station's 3D: the window smoother ---
def test_window_smoother_over_the_whole_session_is_the_session_smoother(setup):
    """A window longer than the session and a lag as long: every frame comes out of the flush,
    solved over all of it, as the session smoother solves it (same reweighting), across a
    coasting stretch and a restart after a loss."""
    from lapsight.pose.smoother import SessionSmoother, WindowSmoother
    from lapsight.tracking.tracker import LOST

    rig, cam, pose = setup
    rng = np.random.default_rng(11)
    cfg = ModelConfig(estimate_diameter=False)
    gone = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    est = ModelEstimator(rig, cam, pose, cfg)
    win, ses = WindowSmoother(est, lag_frames=150, window_frames=200), SessionSmoother(est)
    for k in range(150):
        hidden = 40 <= k < 45 or 80 <= k < 100
        scale = 0.15 if 60 <= k < 63 else 0.0  # a burst of wrong fits to reweight
        ob = gone if hidden else _scaled_obs(cam, pose, rig, _path(k), scale, rng, 0.2)
        tips = est((ob,), k / 25.0)
        assert win.push(k, tips) == []  # nothing is final before 150 frames
        ses.push(k, tips)
    x, y = win.flush(), ses.flush()
    assert [p for p, _ in x] == [p for p, _ in y] == list(range(150))
    for (_, (e,)), (_, (f,)) in zip(x, y, strict=True):
        assert e.status == f.status
        if f.status != LOST:
            np.testing.assert_allclose(e.tip_mm, f.tip_mm, atol=1e-9)
            np.testing.assert_allclose(e.sd_mm, f.sd_mm, atol=1e-9)


def test_window_smoother_solves_each_frame_over_its_own_window(setup):
    """A 12-frame window and a lag of 3 over 120 frames (the ring shifts many times): frame k
    is the robust smoothing of frames k-8 .. k+3 alone, the first fit there starting the
    chain."""
    from lapsight.pose import _rts
    from lapsight.pose.smoother import SessionSmoother, WindowSmoother

    rig, cam, pose = setup
    rng = np.random.default_rng(5)
    est = ModelEstimator(rig, cam, pose, ModelConfig(estimate_diameter=False))
    win, ses = WindowSmoother(est, lag_frames=3, window_frames=12), SessionSmoother(est)
    out = []
    for k in range(120):
        scale = 0.15 if k in (50, 51, 90) else 0.0
        tips = est((_scaled_obs(cam, pose, rig, _path(k), scale, rng, 0.2),), k / 25.0)
        out += win.push(k, tips)
        ses.push(k, tips)
    out += win.flush()
    assert [p for p, _ in out] == list(range(120))
    kind, dt, decay, z, R = ses._rec["left"]
    kind = np.frombuffer(kind, np.int64)
    dt, decay = np.frombuffer(dt), np.frombuffer(decay)
    z, R = np.frombuffer(z).reshape(-1, 3), np.frombuffer(R).reshape(-1, 3, 3)
    for k in (20, 50, 51, 52, 90, 100):
        a, b = k + 3 - 11, k + 4
        kw = kind[a:b].copy()
        kw[0] = _rts.START
        m = b - a
        lam, xs, Ps, d2 = np.ones(m), np.empty((m, 6)), np.empty((m, 3, 3)), np.empty(m)
        _rts.irls(kw, dt[a:b], decay[a:b], z[a:b], R[a:b], lam, win.q, win.chi2, win.iterations,
                  xs, Ps, d2)  # fmt: skip
        np.testing.assert_allclose(out[k][1][0].tip_mm, xs[m - 4, :3], atol=1e-9)


def _live_burst(setup, length: int, lag: int):
    """Errors (mm, per frame) of the causal filter and of the window smoother (``lag``) on a
    smooth path with a burst of ``length`` wrong fits from frame 100 (the band 15 % too
    large)."""
    from lapsight.pose.smoother import WindowSmoother

    rig, cam, pose = setup
    rng = np.random.default_rng(2)
    est = ModelEstimator(rig, cam, pose, ModelConfig(estimate_diameter=False))
    win = WindowSmoother(est, lag_frames=lag, window_frames=25)
    truth, causal, lagged = [], [], []
    for k in range(200):
        tip = _path(k)
        truth.append(tip)
        scale = 0.15 if 100 <= k < 100 + length else 0.0
        tips = est((_scaled_obs(cam, pose, rig, tip, scale, rng),), k / 25.0)
        causal.append(tips[0].tip_mm)
        lagged += [t[0].tip_mm for _, t in win.push(k, tips)]
    lagged += [t[0].tip_mm for _, t in win.flush()]
    return (np.linalg.norm(np.array(x) - np.array(truth), axis=1) for x in (causal, lagged))


def test_window_smoother_sets_aside_a_burst_the_causal_filter_takes(setup):
    """The causal filter takes the second fit of a burst off the same way as a manoeuvre: two
    wrong frames put it 16 mm off (measured). Three frames of lag let the window smoother judge
    each by the frames after it too: measured 1.1 mm. A burst as long as the lag is only
    halved (22 -> 7.5 mm: the frames after its first are as wrong); the offline session
    smoother sets it aside (the offline test above). Elsewhere the lag is better than the
    filter (RMSE 0.13 against 0.24 mm)."""
    e_c, e_w = _live_burst(setup, 2, 3)
    assert e_c[100:104].max() > 10.0, e_c[100:104]
    assert e_w[100:104].max() < 1.5, e_w[100:104]
    rest = np.r_[10:95, 110:200]
    assert np.sqrt((e_w[rest] ** 2).mean()) < 0.8 * np.sqrt((e_c[rest] ** 2).mean())
    e_c, e_w = _live_burst(setup, 3, 3)
    assert e_w[100:105].max() < 0.5 * e_c[100:105].max(), (e_w[100:105], e_c[100:105])


# ------------------------------------------------ calibrate trocars: the touches of the pad ----
def _touch_sweep(rig, cam, pose, true_d, rng, noise, holds):
    """A sweep of 200 poses (0.04 s apart) and, after it, ``holds``: tips (box frame) each held
    25 frames. Returns (observations, times)."""
    obs, times = [], []
    tips = [
        np.array([rng.uniform(-70, -15), rng.uniform(-45, 45), rng.uniform(4, 55)])
        for _ in range(200)
    ]
    for tip in tips:
        box = _band_corners(rig, pose, "left", tip, true_d / 2)
        obs.append(observation(cam, pose, box, "left", noise=noise, rng=rng))
    for tip in holds:
        box = _band_corners(rig, pose, "left", np.asarray(tip, float), true_d / 2)
        exact = observation(cam, pose, box, "left")
        for _ in range(25):  # still: the same corners, a little noise
            uv = exact.corners_px + rng.normal(0, noise, (4, 2))
            obs.append(dataclasses.replace(exact, corners_px=uv, corners_flat=cam.flatten(uv)))
    times = list(np.arange(len(obs)) * 0.04)
    return obs, times


def test_still_spells_are_the_holds():
    from lapsight.pose.trocar import still_spells

    rng = np.random.default_rng(0)
    band = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 40.0], [0.0, 40.0]])
    flat, times = [], []
    for k in range(100):  # moving 2 px a frame, still over frames 30-59, a gap at 80
        shift = 2.0 * min(k, 30) + 2.0 * max(0, k - 59)
        flat.append(band + shift + rng.normal(0, 0.1, (4, 2)))
        times.append(k * 0.04 + (1.0 if k >= 80 else 0.0))
    spells = still_spells(np.array(flat), np.array(times))
    assert len(spells) == 1
    assert spells[0][0] in (29, 30) and spells[0][-1] in (59, 60)


def test_touches_of_the_pad_pin_the_trocars_depth(setup):
    """The band is 5.4 mm, the rig says 5.0, with 0.15 px of noise: the band's outline alone
    leaves the trocar's depth on a shallow ridge with the diameter. Three touches of the pad
    (the tip at z = 0, held a second) pin it, and a hold in the air (z = 25 mm) is told from
    them; without the times (no touches) the trocar is further off."""
    from lapsight.pose.trocar import estimate_trocar

    rig, cam, pose = setup
    ins = rig.instrument("left")
    T = np.array(ins.trocar_mm)
    holds = [(-30.0, -30.0, 0.0), (-60.0, 10.0, 0.0), (-45.0, 20.0, 25.0), (-25.0, 35.0, 0.0)]
    obs, times = _touch_sweep(rig, cam, pose, 5.4, np.random.default_rng(3), 0.15, holds)
    est = estimate_trocar(ins, cam, pose, obs, times_s=times)
    assert est.still_spells == 4 and est.touches == 3
    assert max(abs(h) for h in est.touch_heights_mm) < 0.5, est.touch_heights_mm
    with_touches = float(np.linalg.norm(est.trocar_mm - T))
    assert with_touches < 1.5, est
    assert est.band_diameter_mm == pytest.approx(5.4, abs=0.05)
    blind = estimate_trocar(ins, cam, pose, obs)
    assert blind.touches == 0
    assert float(np.linalg.norm(blind.trocar_mm - T)) > with_touches


def test_still_spells_hold_through_a_pixel_of_jitter(monkeypatch):
    """A still band 10 px wide whose corners jitter by 0.6 px (sd) from frame to frame, as a
    narrow band's do at 1280x720 (JPEG, sensor noise): more than the 0.75 px stillness
    tolerance at some frame of the hold. The running median finds the hold whole; without it
    (one frame) the hold is cut short or lost."""
    from lapsight.pose import trocar

    rng = np.random.default_rng(4)
    band = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 40.0], [0.0, 40.0]])
    flat, times = [], []
    for k in range(110):  # moving 3 px a frame, still over frames 30-59
        shift = 3.0 * min(k, 30) + 3.0 * max(0, k - 59)
        flat.append(band + shift + rng.normal(0, 0.6, (4, 2)))
        times.append(k * 0.04)
    flat_a, times_a = np.array(flat), np.array(times)
    (spell,) = trocar.still_spells(flat_a, times_a)
    assert 27 <= spell[0] <= 31 and 58 <= spell[-1] <= 62, spell
    monkeypatch.setattr(trocar, "TOUCH_MEDIAN_FRAMES", 1)
    raw = trocar.still_spells(flat_a, times_a)
    assert not any(sp[0] <= 33 and sp[-1] >= 56 for sp in raw), raw


def test_a_band_thinner_than_its_shaft_is_held_at_the_bound_and_said(setup):
    """Corners drawn for a band of 4.0 mm on a shaft the rig says is 5.0 mm: no tape explains
    it (a wrong diameter_mm, length or camera calibration). The fit keeps the band at 0.95 of
    the shaft (``ModelConfig.band_min_over_shaft``), where the online estimator keeps it too,
    and says so (``band_diameter_bound``); a band as the rig says is not flagged."""
    from lapsight.pose.trocar import estimate_trocar

    rig, cam, pose = setup
    ins = rig.instrument("left")
    thin = estimate_trocar(ins, cam, pose, _sweep(rig, cam, pose, 4.0, 40, 0.0, 5))
    assert thin.band_diameter_bound == "low"
    assert thin.band_diameter_mm == pytest.approx(0.95 * 5.0, abs=0.01)
    fine = estimate_trocar(ins, cam, pose, _sweep(rig, cam, pose, 5.0, 40, 0.0, 5))
    assert fine.band_diameter_bound == ""
    assert fine.band_diameter_mm == pytest.approx(5.0, abs=0.01)


def test_the_depth_scan_spans_the_rigs_trocar_when_the_lines_miss(setup):
    """The bands' 3D lines, each placed by its width, can meet far from the trocar (measured:
    22 mm from the camera against 188 mm, on variant 12's right instrument). The depth scan
    then reaches the truth only from the rig's own trocar, projected on the camera-trocar
    line: with both starts it finds the touches and the depth within 3 %; from the lines'
    alone, neither."""
    from lapsight.pose.trocar import _depth_scan, _frame_meas, still_spells

    rig, cam, pose = setup
    ins = rig.instrument("left")
    T = np.array(ins.trocar_mm)
    holds = [(-30.0, -30.0, 0.0), (-60.0, 10.0, 0.0), (-25.0, 35.0, 0.0)]
    obs, times = _touch_sweep(rig, cam, pose, 5.0, np.random.default_rng(6), 0.1, holds)
    meas = [_frame_meas(cam, ob) for ob in obs]
    spells = still_spells(np.array([ob.corners_flat for ob in obs]), np.array(times))
    assert len(spells) == 3
    C = pose.centre_box
    lam_true = float(np.linalg.norm(T - C))
    u = (T - C) / lam_true
    m = ins.marker
    ol, r0 = (m.tip_offset_mm, m.length_mm, m.diameter_mm / 2.0), m.diameter_mm / 2.0
    args = (r0, (0.95 * r0, 1.3 * r0), meas, ol, pose.R, pose.t, float(cam.K[0, 0]), spells)
    lam, on_pad = _depth_scan(C, u, (22.0, lam_true + 15.0), *args)
    assert lam == pytest.approx(lam_true, rel=0.03) and len(on_pad) == 3
    lam, on_pad = _depth_scan(C, u, (22.0,), *args)
    assert abs(lam / lam_true - 1.0) > 0.3 and on_pad == []
