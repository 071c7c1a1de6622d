"""The 3D estimators: the band outline model, the pivot fit, the 3D filter, the paper's method and
the trocar estimation, on exact and noisy corners of known poses."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lapsight.camera import camera_from_config, pose_from_config
from lapsight.pose import _pivot
from lapsight.pose.estimators import (
    ModelEstimator,
    PaperEstimator,
    pivot_of_direction,
    tip_jacobian,
)
from lapsight.pose.kalman3d import TipKalman
from lapsight.pose.trocar import estimate_trocar, intersect_lines, line_distances
from lapsight.synthetic.scene import default_rig
from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerObservation


@pytest.fixture(scope="module")
def setup():
    rig = default_rig(1920, 1080)
    return rig, camera_from_config(rig.camera), pose_from_config(rig.camera)


def truth_corners(rig, pose, name, tip):
    """The band's corners per docs/formats.md (box frame, mm), written out independently."""
    ins = rig.instrument(name)
    T = np.array(ins.trocar_mm)
    d = (tip - T) / np.linalg.norm(tip - T)
    r, o, length = ins.marker.diameter_mm / 2, ins.marker.tip_offset_mm, ins.marker.length_mm
    C = pose.centre_box
    out = []
    for E, signs in ((tip - o * d, (1, -1)), (tip - (o + length) * d, (-1, 1))):
        n = np.cross(d, E - C)
        n /= np.linalg.norm(n)
        out.extend(E + s * r * n for s in signs)
    return np.array(out)


def observation(cam, pose, box_pts, name, status=DETECTED, noise=0.0, rng=None):
    uv = cam.project_box(box_pts, pose)
    if noise:
        uv = uv + rng.normal(0, noise, uv.shape)
    flat = cam.flatten(uv)
    return MarkerObservation(
        name, status, uv, flat, uv.mean(0), (0, 0, 1, 1), "roi", 100.0, False, False
    )


def test_band_outline_is_the_formats_corners(setup):
    rig, cam, pose = setup
    ins = rig.instrument("left")
    T = np.array(ins.trocar_mm)
    tip = np.array([-30.0, 10.0, 20.0])
    a, b = pivot_of_direction((tip - T) / np.linalg.norm(tip - T))
    p = np.array([a, b, np.linalg.norm(tip - T)])
    out = np.empty((4, 2))
    m = ins.marker
    ok = _pivot.band_outline(
        p, T, pose.R, pose.t, pose.centre_box, m.diameter_mm / 2, m.tip_offset_mm,
        m.length_mm, out,
    )  # fmt: skip
    assert ok
    raw = cam.unflatten(np.column_stack([out, np.ones(4)]) @ cam.K.T[:, :2])
    expected = cam.project_box(truth_corners(rig, pose, "left", tip), pose)
    np.testing.assert_allclose(raw, expected, atol=1e-6)


def test_tip_jacobian_matches_finite_differences():
    p = np.array([0.4, -0.8, 210.0])
    T = np.zeros(3)

    def tip(q):
        d = np.empty(3)
        _pivot.direction(q[0], q[1], d)
        return T + q[2] * d

    h = 1e-6
    num = np.column_stack([(tip(p + h * e) - tip(p - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(tip_jacobian(p), num, atol=1e-5)


def test_model_recovers_the_tip_from_exact_corners(setup):
    rig, cam, pose = setup
    est = ModelEstimator(rig, cam, pose)
    for tip in ([-40.0, -20.0, 5.0], [-10.0, 30.0, 40.0], [-60.0, 0.0, 60.0]):
        tip = np.array(tip)
        ob = observation(cam, pose, truth_corners(rig, pose, "left", tip), "left")
        est = ModelEstimator(rig, cam, pose)  # fresh: the first fit starts from the corners
        got = est.step(ob, 0.0)
        assert got.status == DETECTED
        np.testing.assert_allclose(got.tip_mm, tip, atol=1e-3)
        assert got.residual_px < 1e-3


def test_model_with_noisy_corners_and_the_filter(setup):
    """0.2 px of corner noise on a still tip: each frame's fit is off by about a millimetre in
    depth, the filter's average over 50 frames by a few tenths, and its standard deviation
    says so."""
    rig, cam, pose = setup
    rng = np.random.default_rng(1)
    tip = np.array([-35.0, 5.0, 15.0])
    box = truth_corners(rig, pose, "left", tip)
    est = ModelEstimator(rig, cam, pose)
    errs = []
    for k in range(50):
        got = est.step(observation(cam, pose, box, "left", noise=0.2, rng=rng), k / 25)
        errs.append(got.tip_mm - tip)
    final = np.abs(errs[-1])
    assert final.max() < 0.6, final
    assert (np.abs(errs[-1]) < 3.5 * got.sd_mm + 0.05).all(), (errs[-1], got.sd_mm)


def test_model_carries_a_hidden_tip_and_then_loses_it(setup):
    rig, cam, pose = setup
    est = ModelEstimator(rig, cam, pose)
    v = np.array([20.0, 0.0, 0.0])  # mm/s
    t = 0.0
    for k in range(25):
        t = k / 25
        tip = np.array([-50.0, 0.0, 10.0]) + v * t
        est.step(observation(cam, pose, truth_corners(rig, pose, "left", tip), "left"), t)
    hidden = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    t_hide = t
    seen = np.array([-50.0, 0.0, 10.0]) + v * t_hide
    damping = est.cfg.coast_damping_per_s
    ahead = []
    for k in range(1, 8):  # 0.28 s hidden: the filter moves the tip on, slowing down
        got = est.step(hidden, t_hide + k / 25)
        assert got.status == PREDICTED
        off = got.tip_mm - seen
        assert np.abs(off[1:]).max() < 0.2  # along the motion only
        ahead.append(off[0])
    # Forward, at full speed for the first missed frame, then ever slower, and no further than
    # the decaying velocity carries it: v / damping (2 mm here) past the first frame's 0.8 mm.
    steps = np.diff([0.0, *ahead])
    assert (steps > 0).all() and (np.diff(steps) < 1e-6).all() and steps[-1] < 0.3 * steps[0]
    assert ahead[-1] < np.linalg.norm(v) * (1 / damping + 2 / 25) + 0.1, ahead
    for k in range(8, 40):
        got = est.step(hidden, t_hide + k / 25)
    assert got.status == LOST and np.isnan(got.tip_mm).all()


def test_model_loses_a_tip_whose_band_left_the_image(setup):
    """A band lost in 2D right after the tracker saw it near the border (``exiting``) took
    the tip out of view: the tip is lost in that frame, not extrapolated out there; a band lost
    in the middle of the image is carried on (predicted)."""
    rig, cam, pose = setup
    tip = np.array([-50.0, 0.0, 10.0])
    lost = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    for exiting, expected in ((True, LOST), (False, PREDICTED)):
        est = ModelEstimator(rig, cam, pose)
        for k in range(10):
            ob = observation(cam, pose, truth_corners(rig, pose, "left", tip), "left")
            ob = dataclasses.replace(ob, exiting=exiting and k >= 8)
            assert est.step(ob, k / 25).status == DETECTED
        assert est.step(lost, 10 / 25).status == expected


def test_model_accepts_a_tip_above_the_trocars(setup):
    """The trocars sit low in the box's front wall: a tip lifted above them (toward the camera,
    as the suturing crossing does) is still inside the box."""
    rig, cam, pose = setup
    top = max(ins.trocar_mm[2] for ins in rig.instruments)
    assert pose.centre_box[2] > top + 20.0
    tip = np.array([-40.0, -15.0, top + 6.0])
    est = ModelEstimator(rig, cam, pose)
    got = est.step(observation(cam, pose, truth_corners(rig, pose, "left", tip), "left"), 0.0)
    assert got.status == DETECTED
    np.testing.assert_allclose(got.tip_mm, tip, atol=1e-3)


def test_model_flags_corners_the_other_instrument_may_cover(setup):
    """A corner whose viewing ray passes within the margin of the other instrument's shaft or
    jaws, that instrument in front of the band, is flagged; nothing is flagged when the other
    instrument passes behind the band or far from it."""
    rig, cam, pose = setup
    left_tip = np.array([-25.0, 0.0, 6.0])
    corners = truth_corners(rig, pose, "left", left_tip)

    def flagged(right_tip):
        est = ModelEstimator(rig, cam, pose)
        for k in range(3):  # both filters running
            obs = tuple(
                observation(cam, pose, truth_corners(rig, pose, n, tip), n)
                for n, tip in (("left", left_tip), ("right", right_tip))
            )
            est(obs, k / 25)
        return est.hidden_corners(obs[0], obs[1], 3 / 25)

    # The right tip's jaws right over the left band's distal corner c0, 60 mm nearer the camera.
    C = pose.centre_box
    c0 = corners[0]
    over = c0 + (C - c0) / np.linalg.norm(C - c0) * 60.0
    got = flagged(over)
    assert got[0] and not got[2:].any(), got
    # The same line of sight but 20 mm beyond the band: behind it, nothing is covered.
    behind = c0 - (C - c0) / np.linalg.norm(C - c0) * 20.0
    assert not flagged(behind).any()
    assert not flagged(np.array([40.0, 10.0, 20.0])).any()  # far away


def _hidden_reference(flat, K_inv, R, C, x, dt, T, o, length, own, xo, dto, To, oo, lo_, ro,
                      jaw_r, margin):  # fmt: skip
    """The numpy version of ``_pivot.hidden`` (``ModelEstimator.hidden_corners`` before it was
    compiled), its own ray geometry written out."""
    none = np.zeros(4, bool)
    if not np.isfinite(flat).all():
        return none
    tip_o = xo[:3] + xo[3:] * max(dto, 0.0)
    if np.linalg.norm(tip_o - To) < oo + lo_:
        return none
    depth = np.inf
    if own:
        tip = x[:3] + x[3:] * max(dt, 0.0)
        d = tip - T
        depth = np.linalg.norm(tip - d / (np.linalg.norm(d) + 1e-12) * (o + length / 2.0) - C)
    e = (tip_o - To) / np.linalg.norm(tip_o - To)
    n = np.linalg.norm(tip_o - To)
    out = np.zeros(4, bool)
    for k in range(4):
        q = R.T @ (K_inv @ np.array([flat[k, 0], flat[k, 1], 1.0]))
        q /= np.linalg.norm(q)
        w = C - To
        b, de, dr = q @ e, e @ w, q @ w
        mu = min(max((de - b * dr) / max(1.0 - b * b, 1e-9), 0.0), n)
        P = To + mu * e - C
        lam = q @ P
        gap = np.linalg.norm(lam * q - P)
        out[k] = gap < (jaw_r if mu > n - oo else ro) + margin and lam < depth
    return out


def test_the_compiled_cover_check_is_the_numpy_one(setup):
    """``_pivot.hidden`` (hidden_corners in one call) against the numpy version on random
    states: the other instrument in front, behind, not yet past its trocar, a corner missing,
    this band's filter without a state."""
    rig, cam, pose = setup
    rng = np.random.default_rng(3)
    R, C = pose.R, pose.centre_box
    To = np.asarray(rig.instrument("right").trocar_mm, float)
    T = np.asarray(rig.instrument("left").trocar_mm, float)
    left_tip = np.array([-25.0, 0.0, 6.0])
    flat = cam.flatten(cam.project_box(truth_corners(rig, pose, "left", left_tip), pose))
    c0 = truth_corners(rig, pose, "left", left_tip)[0]
    seen = set()
    for k in range(400):
        x = np.concatenate([left_tip + rng.normal(0, 3, 3), rng.normal(0, 50, 3)])
        pick = k % 4
        if pick == 0:  # the other's jaws over c0, in front
            tip_o = c0 + (C - c0) / np.linalg.norm(C - c0) * rng.uniform(20, 80)
        elif pick == 1:  # behind
            tip_o = c0 - (C - c0) / np.linalg.norm(C - c0) * rng.uniform(10, 40)
        elif pick == 2:  # anywhere
            tip_o = rng.uniform([-60, -40, 0], [60, 40, 60])
        else:  # hardly past its trocar
            tip_o = To + (c0 - To) / np.linalg.norm(c0 - To) * rng.uniform(0, 40)
        xo = np.concatenate([tip_o, rng.normal(0, 50, 3)])
        f = flat.copy()
        if k % 7 == 0:
            f[rng.integers(4)] = np.nan
        args = (f, cam.K_inv, R, C, x, float(rng.uniform(-0.01, 0.08)), T, 15.0, 20.0,
                bool(k % 5), xo, float(rng.uniform(-0.01, 0.08)), To, 15.0, 20.0, 2.5, 7.75,
                1.0)  # fmt: skip
        got = _pivot.hidden(*args, np.empty(3), np.zeros(4, np.bool_))
        want = _hidden_reference(*args)
        np.testing.assert_array_equal(got, want, err_msg=f"case {k}")
        seen.add(int(got.sum()))
    assert seen >= {0, 1}  # both verdicts were met


def test_the_compiled_plausibility_is_the_numpy_one(setup):
    """``_pivot.plausible`` against ``T + s d(p)`` within the box, on random poses (NaN too)."""
    rig, _, _ = setup
    T = np.asarray(rig.instrument("left").trocar_mm, float)
    lo, hi = np.array([-120.0, -90.0, -2.0]), np.array([120.0, 90.0, 240.0])
    rng = np.random.default_rng(4)
    verdicts = set()
    for k in range(500):
        p = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.2, 0.2), rng.uniform(0, 320)])
        if k % 50 == 0:
            p[rng.integers(3)] = np.nan
        d = np.empty(3)
        _pivot.direction(p[0], p[1], d)
        tip = T + p[2] * d
        want = bool(p[2] >= 35.0 and (tip >= lo).all() and (tip <= hi).all())
        assert bool(_pivot.plausible(p, T, 15.0, 20.0, lo, hi)) == want, (k, p)
        verdicts.add(want)
    assert verdicts == {True, False}


def test_model_rejects_a_fit_outside_the_box(setup):
    """Corners of a band far below the pad are no measurement: the tip is not invented."""
    rig, cam, pose = setup
    est = ModelEstimator(rig, cam, pose)
    tip = np.array([-30.0, 0.0, -80.0])  # 80 mm under the pad's surface
    got = est.step(observation(cam, pose, truth_corners(rig, pose, "left", tip), "left"), 0.0)
    assert got.status == LOST


def test_paper_estimator_on_exact_corners(setup):
    """The paper's depth from each end's image length is exact only for an end seen square on;
    on exact corners its tip is still within a few millimetres, and its noise sensitivity is
    what the benchmark measures."""
    rig, cam, pose = setup
    est = PaperEstimator(rig, cam, pose)
    tip = np.array([-30.0, 10.0, 10.0])
    got = est.step(observation(cam, pose, truth_corners(rig, pose, "left", tip), "left"), 0.0)
    err = np.linalg.norm(got.tip_mm - tip)
    assert err < 6.0, err
    # 0.3 px of noise on the corners moves it by centimetres: the depth difference of the two
    # ends (20 mm apart) drowns.
    rng = np.random.default_rng(0)
    noisy = [
        est.step(
            observation(
                cam, pose, truth_corners(rig, pose, "left", tip), "left", noise=0.3, rng=rng
            ),
            0.0,
        ).tip_mm
        for _ in range(40)
    ]
    assert np.std(np.array(noisy), axis=0).max() > 5.0


def test_intersect_lines_exact():
    rng = np.random.default_rng(3)
    T = np.array([-120.0, -130.0, 170.0])
    d = rng.normal(size=(30, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = T + d * rng.uniform(50, 250, (30, 1))
    np.testing.assert_allclose(intersect_lines(P, d), T, atol=1e-9)
    assert line_distances(T, P, d).max() < 1e-9


def test_trocar_from_noisy_sweep(setup):
    """A sweep of 60 poses with 0.15 px of corner noise and no touches of the pad: the trocar
    within 1 mm of its line from the camera (the axis planes, width-free), and within 4 % of
    its distance along it, where only the band's width places it (measured over seeds 7-12:
    0.3-0.7 mm off the line, 1.1-6.6 mm along it of 173 mm), the reported sd saying so."""
    rig, cam, pose = setup
    ins = rig.instrument("left")
    rng = np.random.default_rng(7)
    obs = []
    for _ in range(60):
        tip = np.array([rng.uniform(-70, -15), rng.uniform(-45, 45), rng.uniform(4, 55)])
        obs.append(
            observation(
                cam, pose, truth_corners(rig, pose, "left", tip), "left", noise=0.15, rng=rng
            )
        )
    est = estimate_trocar(ins, cam, pose, obs)
    T = np.array(ins.trocar_mm)
    u = (T - pose.centre_box) / np.linalg.norm(T - pose.centre_box)
    e = est.trocar_mm - T
    assert np.linalg.norm(e - (e @ u) * u) < 1.0, (est.trocar_mm, est.lines_mm)
    assert abs(e @ u) < 0.04 * np.linalg.norm(T - pose.centre_box), (est.trocar_mm, est.lines_mm)
    assert est.frames >= 50
    assert (est.sd_mm > 0).all() and (est.sd_mm < 5).all()


def test_kalman_follows_a_line_with_depth_noise():
    """Noise mostly along one axis (as depth is): the filter's RMSE there is well under the
    measurements', and it follows the motion without lag beyond a millimetre."""
    rng = np.random.default_rng(0)
    kf = TipKalman(accel_mm_s2=200.0)
    Rm = np.diag([0.05, 0.05, 1.0]) ** 2
    errs_meas, errs_kf = [], []
    for k in range(200):
        t = k / 25
        true = np.array([30.0 * t, 0.0, 10.0])
        z = true + rng.multivariate_normal(np.zeros(3), Rm)
        if k == 0:
            kf.reset(z, Rm)
        else:
            kf.predict(1 / 25)
            kf.update(z, Rm)
        if k > 50:
            errs_meas.append(z - true)
            errs_kf.append(kf.position - true)
    rm = np.sqrt(np.mean(np.square(errs_meas), axis=0))
    rk = np.sqrt(np.mean(np.square(errs_kf), axis=0))
    assert rk[2] < 0.8 * rm[2]  # measured 0.65
    assert np.abs(np.mean(errs_kf, axis=0)).max() < 1.0
    assert math.isfinite(rk.sum())


def _spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def test_kalman_step_is_the_textbook_one():
    """TipKalman's compiled predict and update (``_rts.kf_*``, with the session smoother's
    transition and algebra) against the textbook formulas in numpy: F = [[I, dt I], [0, c I]],
    Q white-noise acceleration, the Joseph-form update; and the gate's Mahalanobis distance
    against np.linalg.solve."""
    rng = np.random.default_rng(3)
    kf = TipKalman(accel_mm_s2=200.0, damping_per_s=10.0)
    kf.reset(np.array([1.0, -2.0, 30.0]), _spd(rng, 3))
    kf.P[:] = _spd(rng, 6, 4.0)
    kf.x[3:] = [5.0, -3.0, 1.0]
    q = 200.0**2
    for dt, coasting in ((0.04, False), (0.08, True), (0.02, False)):
        x, P = kf.x.copy(), kf.P.copy()
        c = math.exp(-10.0 * dt) if coasting else 1.0
        F = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), c * np.eye(3)]])
        G = np.vstack([0.5 * dt**2 * np.eye(3), dt * np.eye(3)])
        pred = kf.predict(dt, coasting)
        np.testing.assert_allclose(kf.x, F @ x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(kf.P, F @ P @ F.T + q * G @ G.T, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(pred, (F @ x)[:3], rtol=1e-12)
        np.testing.assert_array_equal(kf.last_prediction[2], F)
        z, R = kf.x[:3] + rng.normal(size=3), _spd(rng, 3, 0.5)
        x, P = kf.x.copy(), kf.P.copy()
        S = P[:3, :3] + R
        e = z - x[:3]
        assert kf.distance2(z, R) == pytest.approx(e @ np.linalg.solve(S, e), rel=1e-12)
        K = P[:, :3] @ np.linalg.inv(S)
        IKH = np.eye(6)
        IKH[:, :3] -= K
        kf.update(z, R)
        np.testing.assert_allclose(kf.x, x + K @ e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(kf.P, IKH @ P @ IKH.T + K @ R @ K.T, rtol=1e-10, atol=1e-9)


def test_kalman_update_refuses_a_singular_or_unknown_innovation_and_changes_nothing():
    kf = TipKalman()
    kf.reset(np.zeros(3), np.zeros((3, 3)))
    kf.P[:] = 0.0
    x, P = kf.x.copy(), kf.P.copy()
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        kf.update(np.ones(3), np.zeros((3, 3)))
    np.testing.assert_array_equal(kf.x, x)
    np.testing.assert_array_equal(kf.P, P)
    assert kf.distance2(np.ones(3), np.zeros((3, 3))) == math.inf
    kf.update(np.ones(3), np.full((3, 3), np.nan))  # no measurement: nothing changes
    np.testing.assert_array_equal(kf.x, x)
    np.testing.assert_array_equal(kf.P, P)


def test_a_fit_read_as_a_tip_is_eq_5_and_its_jacobian():
    """``_pivot.fit_tip``: z = T + s d(alpha, beta) and Rz = J cov J^T scale, J the tip's
    Jacobian (tip_jacobian, itself checked against finite differences above)."""
    rng = np.random.default_rng(4)
    p, T, cov = np.array([0.4, -0.8, 210.0]), np.array([-120.0, 40.0, 90.0]), _spd(rng, 3, 1e-4)
    z, Rz, J = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    _pivot.fit_tip(p, T, cov, 2.5, z, Rz, J)
    d = np.empty(3)
    _pivot.direction(p[0], p[1], d)
    np.testing.assert_allclose(z, T + p[2] * d, rtol=1e-14)
    Jt = tip_jacobian(p)
    np.testing.assert_allclose(J, Jt, rtol=1e-14)
    np.testing.assert_allclose(Rz, 2.5 * Jt @ cov @ Jt.T, rtol=1e-12)


def test_end_shifts_are_each_ends_distance_from_the_predicted_outline(setup):
    """``_pivot.end_shifts`` (the false-end check's kernel) against the outline of the tip's
    pose through ``band_outline``: each end's mean corner distance, NaN for a missing one."""
    rig, _cam, pose = setup
    ins = rig.instrument("left")
    T = np.array(ins.trocar_mm)
    r, o, length = ins.marker.diameter_mm / 2, ins.marker.tip_offset_mm, ins.marker.length_mm
    tip = np.array([-30.0, 10.0, 25.0])
    a, b = pivot_of_direction((tip - T) / np.linalg.norm(tip - T))
    outline = np.empty((4, 2))
    _pivot.band_outline(
        np.array([a, b, np.linalg.norm(tip - T)]), T, pose.R, pose.t, pose.centre_box, r, o,
        length, outline,
    )  # fmt: skip
    meas = outline + np.array([[0.001, 0.0], [0.0, 0.002], [0.0, -0.004], [0.003, 0.004]])
    got, expected = np.empty(2), np.empty((4, 2))
    _pivot.end_shifts(meas, tip, T, pose.R, pose.t, pose.centre_box, r, o, length, expected, got)
    np.testing.assert_allclose(expected, outline, atol=1e-15)
    np.testing.assert_allclose(got, [0.0015, 0.0045], rtol=1e-9)
    meas[2] = np.nan
    _pivot.end_shifts(meas, tip, T, pose.R, pose.t, pose.centre_box, r, o, length, expected, got)
    assert got[0] == pytest.approx(0.0015) and np.isnan(got[1])


def test_normalise_is_the_inverse_intrinsics_and_keeps_nan_rows(setup):
    _rig, cam, _pose = setup
    flat = np.array([[100.0, 200.0], [np.nan, np.nan], [1900.5, 10.25], [960.0, 540.0]])
    out = np.empty((4, 2))
    _pivot.normalise(cam.K_inv, flat, out)
    ref = (cam.K_inv @ np.column_stack([flat, np.ones(4)]).T).T[:, :2]
    np.testing.assert_allclose(out[[0, 2, 3]], ref[[0, 2, 3]], rtol=1e-14, atol=1e-15)
    assert np.isnan(out[1]).all()


def test_lag_smoother_keeps_every_frame_in_order_and_beats_the_filter(setup):
    """A tip moving at 30 mm/s with 0.3 px of corner noise and a 0.3 s occlusion: the smoothed
    tips come out in frame order, every frame once, lag frames late; their error is below the
    causal filter's, and the hidden frames are interpolated across the gap."""
    from lapsight.pose.smoother import LagSmoother

    rig, cam, pose = setup
    rng = np.random.default_rng(5)
    est = ModelEstimator(rig, cam, pose)
    sm = LagSmoother(est, 12)
    hidden = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    truth, causal, out = {}, {}, []
    for k in range(100):
        t = k / 25
        tip = np.array([-60.0 + 30.0 * t * 0.5, 10.0 * math.sin(t), 10.0 + 5 * t])
        truth[k] = tip
        ob = hidden if 50 <= k < 58 else observation(
            cam, pose, truth_corners(rig, pose, "left", tip), "left", noise=0.3, rng=rng
        )  # fmt: skip
        (e,) = est((ob,), t)
        causal[k] = e.tip_mm
        ready = sm.push(k, (e,))
        assert len(ready) == (1 if k >= 12 else 0)
        out += ready
    out += sm.flush()
    assert [k for k, _ in out] == list(range(100))
    err_s = np.array([np.linalg.norm(tips[0].tip_mm - truth[k]) for k, tips in out if k > 5])
    err_c = np.array([np.linalg.norm(causal[k] - truth[k]) for k in range(6, 100)])
    assert np.sqrt((err_s**2).mean()) < 0.8 * np.sqrt((err_c**2).mean())
    gap = [np.linalg.norm(tips[0].tip_mm - truth[k]) for k, tips in out if 50 <= k < 58]
    assert max(gap) < 1.5, gap


def _lag_reference(states, lag):
    """The fixed-lag RTS of docs/pose3d.md step 4 in numpy (LagSmoother before its kernels):
    each frame's state smoothed over the chain of the next ``lag`` frames, per frame's
    ``(x_f, P_f, (x_p, P_p, F) or None)`` or None (lost)."""
    out = []
    for k, s in enumerate(states):
        if s is None:
            out.append(None)
            continue
        chain = [k]
        while len(chain) <= lag and chain[-1] + 1 < len(states):
            nxt = states[chain[-1] + 1]
            if nxt is None or nxt[2] is None:
                break
            chain.append(chain[-1] + 1)
        xs = states[chain[-1]][0]
        for j in reversed(chain[:-1]):
            _, P_p, F = states[j + 1][2]
            G = states[j][1] @ F.T @ np.linalg.inv(P_p)
            xs = states[j][0] + G @ (xs - states[j + 1][2][0])
        out.append(xs[:3])
    return out


def test_the_lag_smoothers_ring_and_kernels_are_the_numpy_smoother(setup):
    """LagSmoother (its ring of states, the gains and the backward pass compiled) against the
    fixed-lag smoother in numpy, over a track with noise, a coasting gap and a loss with a
    restart: every frame's tip to 1e-9 mm, lag frames late, the lost frames left as they are."""
    from lapsight.pose.smoother import LagSmoother

    rig, cam, pose = setup
    rng = np.random.default_rng(8)
    gone = MarkerObservation(
        "left", LOST, np.full((4, 2), np.nan), np.full((4, 2), np.nan), np.full(2, np.nan),
        (0, 0, 0, 0), "roi", np.nan, False, False,
    )  # fmt: skip
    for lag in (0, 1, 5, 12):
        est = ModelEstimator(rig, cam, pose)
        sm = LagSmoother(est, lag)
        states, raw, got = [], [], []
        for k in range(150):
            t = k / 25
            tip = np.array([-50.0 + 12.0 * t, 8.0 * math.sin(t), 12.0 + 4.0 * math.cos(t)])
            hidden = 40 <= k < 46 or 90 <= k < 110  # coasting, then a loss (0.8 s): restart
            ob = gone if hidden else observation(
                cam, pose, truth_corners(rig, pose, "left", tip), "left", noise=0.3, rng=rng
            )  # fmt: skip
            (e,) = est((ob,), t)
            s = est.last_state.get("left")
            states.append(None if s is None else (s[0].copy(), s[1].copy(), s[2]))
            raw.append(e)
            got += sm.push(k, (e,))
            assert len(got) == max(0, k + 1 - lag)
        got += sm.flush()
        assert [k for k, _ in got] == list(range(150))
        want = _lag_reference(states, lag)
        assert sum(w is None for w in want) > 0
        for (k, (e,)), w in zip(got, want, strict=True):
            if w is None:
                assert e is raw[k]
            else:
                np.testing.assert_allclose(e.tip_mm, w, rtol=0, atol=1e-9, err_msg=f"{lag} {k}")


def test_model_follows_a_manoeuvre(setup):
    """A quick pull back along the shaft (a velocity step the constant-velocity model did not
    foresee) makes every fit disagree with the prediction the same way: after one gated frame
    the fits are taken whole and the filter catches up; gated throughout, it lags behind."""
    from lapsight.pose.estimators import ModelConfig

    rig, cam, pose = setup
    T = np.array(rig.instrument("left").trocar_mm)
    start = np.array([-30.0, 0.0, 10.0])
    back = (T - start) / np.linalg.norm(T - start)

    def run(cfg, tips):
        est = ModelEstimator(rig, cam, pose, cfg)
        errs = []
        for k, tip in enumerate(tips):
            got = est.step(observation(cam, pose, truth_corners(rig, pose, "left", tip), "left"),
                           k / 25)  # fmt: skip
            errs.append(np.linalg.norm(got.tip_mm - tip))
        return np.array(errs)

    # Still for 1 s, then pulled back at 150 mm/s.
    pull = [start] * 25 + [start + back * 150.0 * k / 25 for k in range(1, 16)]
    default = run(ModelConfig(), pull)
    always_gated = run(ModelConfig(gate_run=1_000_000), pull)
    assert default[-10:].max() < 1.0, default[-10:]
    assert always_gated[-10:].max() > 3.0 * default[-10:].max(), always_gated[-10:]


def test_make_estimator_takes_the_model_settings(setup):
    from lapsight.pose.estimators import ModelConfig, make_estimator

    rig, cam, pose = setup
    assert make_estimator("model", rig, cam, pose, ModelConfig(gate_run=3)).cfg.gate_run == 3
    assert make_estimator("model", rig, cam, pose).cfg == ModelConfig()
