"""2D tracking: Eq. 1's window, regrouping, corner selection, the Kalman hand-over, identity."""

from __future__ import annotations

import numpy as np
import pytest

from lapsight.detection import corners
from lapsight.detection.color import BandColor
from lapsight.detection.corners import measure_band, regroup
from lapsight.detection.roi import RoiParams, square_window, window_edge
from lapsight.synthetic.render import InstrumentPose, Renderer, ThreadWrap
from lapsight.synthetic.scenarios import suturing
from lapsight.synthetic.scene import default_rig
from lapsight.tracking import occlusion
from lapsight.tracking.kalman import CornerKalman
from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerTracker

CORNER_MEDIAN_PX = 0.6  # noise on, no JPEG (the JPEG figures are the benchmark's)
CORNER_MAX_PX = 2.0
GAP_CENTROID_PX = 5.0

P = RoiParams()


@pytest.mark.parametrize(
    "a_prev, speed, expected",
    [
        (0.0, 0.0, 100.0),  # omega_min
        (18000.0, 0.0, 400.0),  # omega_max at a_max
        (9000.0, 0.0, 250.0),
        (0.0, 30.0, 200.0),  # at c_g,vmax the window doubles
        (18000.0, 15.0, 600.0),
        (40000.0, 0.0, 400.0),  # area beyond a_max is capped
    ],
)
def test_window_edge_is_eq1(a_prev, speed, expected):
    assert window_edge(a_prev, speed, P) == pytest.approx(expected)


def test_eq1_constants_scale_with_the_image():
    s = P.scaled(960)
    assert (s.a_max_px2, s.omega_max_px, s.omega_min_px, s.cg_vmax_px) == (4500, 200, 50, 15)
    assert window_edge(4500.0, 15.0, s) == pytest.approx(400.0)


def test_square_window_is_clipped_to_the_image():
    assert square_window(np.array([5.0, 5.0]), 20.0, 100, 80) == (0, 0, 16, 16)
    x0, y0, x1, y1 = square_window(np.array([500.0, 500.0]), 20.0, 100, 80)
    assert x0 == x1 or y0 == y1  # outside: empty


@pytest.fixture(scope="module")
def rig():
    return default_rig(640, 360)


@pytest.fixture(scope="module")
def renderer(rig):
    return Renderer(rig, seed=0)


def _measure(renderer, rig, poses, thread=None, seed=0, window=80):
    img, truths = renderer.render(poses, thread, np.random.default_rng(seed))
    out = []
    for tr in truths:
        ins = rig.instrument(tr.name)
        color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
        c = tr.corners_px.mean(axis=0)
        x0, y0 = np.maximum(np.round(c - window / 2).astype(int), 0)
        win = img[y0 : y0 + window, x0 : x0 + window]
        hull = regroup(color.mask(win), 4.0)
        trocar = renderer.cam.project_box(np.asarray(ins.trocar_mm), renderer.pose)[0]
        toward = (trocar - c) / np.linalg.norm(trocar - c)
        m = measure_band(
            win,
            (x0, y0),
            hull,
            color,
            renderer.cam,
            toward,
            ins.marker.diameter_mm / ins.marker.length_mm,
        )
        out.append((tr, hull, m))
    return out


POSES = [
    [
        InstrumentPose("left", np.array([-30.0, 0.0, 10.0])),
        InstrumentPose("right", np.array([35.0, 10.0, 20.0]), 0.1, 1.0),
    ],
    [
        InstrumentPose("left", np.array([-5.0, 25.0, 3.0]), 0.0, -0.5),
        InstrumentPose("right", np.array([55.0, -20.0, 40.0]), 0.3, 2.0),
    ],
    [
        InstrumentPose("left", np.array([-45.0, -20.0, 30.0])),
        InstrumentPose("right", np.array([10.0, 30.0, 5.0])),
    ],
]


@pytest.fixture(scope="module")
def rig720():
    return default_rig(1280, 720)


@pytest.fixture(scope="module")
def renderer720(rig720):
    return Renderer(rig720, seed=0)


@pytest.mark.parametrize("k", range(len(POSES)))
def test_corner_selection_finds_the_true_corners_in_order(renderer720, rig720, k):
    for tr, _hull, m in _measure(renderer720, rig720, POSES[k], window=120):
        assert m is not None and m.complete
        err = np.linalg.norm(m.corners_px - tr.corners_px, axis=1)
        assert err.max() < CORNER_MAX_PX, (tr.name, err)
        # The same order as the truth: c0, c1 distal; c2, c3 proximal.
        assert np.median(err) < CORNER_MEDIAN_PX


def test_regrouping_joins_a_band_split_by_a_thread(renderer720, rig720):
    clean = _measure(renderer720, rig720, POSES[0], window=120)[0]
    wrap = ThreadWrap("left", span_mm=4.0, turns=1.5)
    wrapped = _measure(renderer720, rig720, POSES[0], wrap, window=120)[0]
    tr, hull, m = wrapped
    assert tr.visibility == "partial"
    assert hull.parts >= 2  # the thread cuts the band's mask in pieces...
    assert hull.area == pytest.approx(clean[1].area, rel=0.15)  # ...the hull is the whole band
    assert np.linalg.norm(m.corners_px - tr.corners_px, axis=1).max() < CORNER_MAX_PX


def test_a_split_bands_ends_are_found_past_the_thread(renderer720, rig720, monkeypatch):
    """The suturing knot: a thread wound over the band and its strand across it make steps inside
    the band stronger than its ends. Given the colour mask, the ends are looked for at the band
    colour's outer reach: every corner within CORNER_MAX_PX, where the strongest step of each
    end column alone, in the colour's fixed end profile, puts whole ends several pixels inside
    (the profile from the band's own contrast, corners.end_weights, weakens the thread's steps
    too)."""
    scen = suturing(rig720, seed=0)
    wrap = next(e for e in scen.events if e.label.startswith("thread"))
    ins = rig720.instrument("left")
    color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
    trocar = renderer720.cam.project_box(np.asarray(ins.trocar_mm), renderer720.pose)[0]
    aspect = ins.marker.diameter_mm / ins.marker.length_mm
    with_mask, without = [], []
    for t in np.arange(wrap.start_s + 0.2, wrap.end_s, 0.25):
        img, truths = renderer720.render(
            scen.poses_at(t), scen.thread_at(t), np.random.default_rng(0)
        )
        tr = next(x for x in truths if x.name == "left")
        c = tr.corners_px.mean(axis=0)
        x0, y0 = np.maximum(np.round(c - 50).astype(int), 0)
        win = img[y0 : y0 + 100, x0 : x0 + 100]
        mask = color.mask(win)
        hull = regroup(mask, 4.0)
        toward = (trocar - c) / np.linalg.norm(trocar - c)
        m = measure_band(win, (x0, y0), hull, color, renderer720.cam, toward, aspect, mask=mask)
        with_mask.append(np.linalg.norm(m.corners_px - tr.corners_px, axis=1).max())
        with monkeypatch.context() as mp:
            mp.setattr(corners, "end_weights", lambda *a: color.w_end)
            m = measure_band(win, (x0, y0), hull, color, renderer720.cam, toward, aspect)
        without.append(np.linalg.norm(m.corners_px - tr.corners_px, axis=1).max())
    assert len(with_mask) >= 10
    assert max(with_mask) < CORNER_MAX_PX, with_mask
    assert max(without) > 5.0, without  # the case is real: the strongest step is the thread's


def test_kalman_predicts_constant_velocity_and_takes_partial_updates():
    kf = CornerKalman(accel_px_s2=10.0, meas_px=0.2)
    c0 = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 30.0], [10.0, 30.0]])
    v = np.array([50.0, -25.0])  # px/s
    kf.reset(c0)
    for k in range(1, 30):
        kf.predict(0.04)
        kf.update(c0 + v * 0.04 * k)
    pred = kf.predict(0.04)
    np.testing.assert_allclose(pred, c0 + v * 0.04 * 30, atol=0.2)
    before = kf.corners
    meas = before + 3.0
    known = np.array([True, False, False, False])
    after = kf.update(meas, known)
    assert np.all(after[1:] == before[1:])  # unmeasured corners untouched
    assert np.all(after[0] > before[0])


def test_crossing_geometry_eq2_eq3():
    band = np.array([[0.0, 0.0], [0.0, 10.0], [40.0, 10.0], [40.0, 0.0]])  # distal at x = 0
    across = np.array([[20.0, -30.0], [28.0, -30.0], [28.0, 80.0], [20.0, 80.0]])  # a shaft over it
    away = across + [200.0, 0.0]
    assert occlusion.crossing(band, across, 3.0)
    assert not occlusion.crossing(band, away, 3.0)
    assert occlusion.near_border(np.array([5.0, 50.0]), 10.0, 100, 100)
    assert not occlusion.near_border(np.array([50.0, 50.0]), 10.0, 100, 100)


@pytest.fixture(scope="module")
def crossing_run(rig, renderer):
    """Track the suturing scenario from 1 s before its crossing to 1 s after it, at 640x360."""
    scen = suturing(rig, seed=0)
    ev = next(e for e in scen.events if e.label.startswith("crossing"))
    fps = 25.0
    frames = range(int((ev.start_s - 1.0) * fps), int((ev.end_s + 1.0) * fps))
    tracker = MarkerTracker(rig)
    rng = np.random.default_rng(3)
    rows = []
    for f in frames:
        t = f / fps
        img, truths = renderer.render(scen.poses_at(t), scen.thread_at(t), rng)
        obs = tracker(img, t)
        rows.append((f, {o.instrument: o for o in obs}, {tr.name: tr for tr in truths}))
    return rows


def test_tracker_detects_visible_bands(crossing_run):
    vis = [(o[n], t[n]) for _f, o, t in crossing_run for n in o if t[n].visibility == "visible"]
    detected = [(ob, tr) for ob, tr in vis if ob.status == DETECTED]
    assert len(detected) / len(vis) >= 0.97
    err = np.concatenate(
        [np.linalg.norm(ob.corners_px - tr.corners_px, axis=1) for ob, tr in detected]
    )
    assert np.median(err) < CORNER_MEDIAN_PX


def test_kalman_takes_over_during_the_crossing_and_hands_back(crossing_run):
    left = [(o["left"], t["left"]) for _f, o, t in crossing_run]
    hidden = [i for i, (_ob, tr) in enumerate(left) if tr.visibility == "occluded"]
    assert hidden, "the scenario must hide the left band"
    assert all(left[i][0].status == PREDICTED for i in hidden)
    errs = [
        np.linalg.norm(left[i][0].centroid_px - left[i][1].corners_px.mean(axis=0)) for i in hidden
    ]
    assert np.median(errs) < GAP_CENTROID_PX * 640 / 1920 * 3  # 5 px at 1920 wide, scaled
    after = [ob.status for ob, tr in left[hidden[-1] + 1 :] if tr.visibility == "visible"]
    assert after and after[-10:].count(DETECTED) == 10  # detected again once it reappears


def test_left_stays_left(crossing_run):
    for _f, obs, truths in crossing_run:
        if any(o.status == LOST for o in obs.values()):
            continue
        for name, ob in obs.items():
            other = "right" if name == "left" else "left"
            own_t, other_t = truths[name].corners_px, truths[other].corners_px
            # Where one band lies right over the other their centroids nearly coincide and
            # "nearer the other" says nothing about identity: judge only frames where they differ.
            apart = (
                np.isfinite(own_t).all()
                and np.isfinite(other_t).all()
                and (np.linalg.norm(own_t.mean(0) - other_t.mean(0)) > 12.0)
            )
            if apart:
                c = ob.centroid_px
                assert np.linalg.norm(c - own_t.mean(0)) <= np.linalg.norm(c - other_t.mean(0))


def test_fast_least_squares_matches_numpy():
    from lapsight.detection.corners import _lsq3

    rng = np.random.default_rng(4)
    for _ in range(20):
        x = rng.uniform(-1, 1, 13)
        q = np.sqrt(1 - x * x)
        y = rng.normal(0, 5) + rng.normal(0, 2) * x + rng.normal(0, 3) * q + rng.normal(0, 0.1, 13)
        ref = np.linalg.lstsq(np.column_stack([np.ones_like(x), x, q]), y, rcond=None)[0]
        np.testing.assert_allclose(_lsq3(x, q, y), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("k", range(len(POSES)))
def test_compiled_scan_matches_the_numpy_reference(renderer720, rig720, k):
    """The numba scan kernel finds the same edge points as the numpy reference (their bilinear
    sampling differs: cv2.remap interpolates in 1/32 px steps)."""
    from lapsight.detection.corners import band_axis, scan_edges, scan_edges_numpy

    for tr, _hull, _m in _measure(renderer720, rig720, POSES[k], window=120):
        img, _ = renderer720.render(POSES[k], rng=np.random.default_rng(0))
        c = tr.corners_px.mean(axis=0)
        x0, y0 = np.maximum(np.round(c - 60).astype(int), 0)
        win = img[y0 : y0 + 120, x0 : x0 + 120]
        ins = rig720.instrument(tr.name)
        color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
        mask = color.mask(win)
        hull = regroup(mask, 4.0)
        L, W, u = band_axis(hull)
        c = np.array(hull.rect[0])
        # Without the mask, and with it (a split band's search), its origin shifted as the
        # tracker's focus region shifts it.
        for kw in ({}, {"mask": mask}, {"mask": mask[3:, 2:], "mask_origin": (2.0, 3.0)}):
            sides, ends, _core = scan_edges_numpy(win, c, L, W, u, color, **kw)
            got_sides, got_ends, _got_core = scan_edges(win, c, L, W, u, color, **kw)
            for ref, got in zip(sides + ends, got_sides + got_ends, strict=True):
                assert abs(len(got) - len(ref)) <= 1
                if len(got) == len(ref):
                    assert np.abs(got - ref).max() < 0.1


def test_compiled_fits_match_the_numpy_reference():
    """The numba side-line and end fits give the numpy reference's corners on noisy edge
    points of a synthetic band (a pinhole view: straight sides, elliptical ends)."""
    from lapsight.detection import _scan
    from lapsight.detection.corners import _MIN_POINTS, fit_corners_numpy

    rng = np.random.default_rng(7)
    for trial in range(20):
        ang = rng.uniform(0, np.pi)
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([u[1], -u[0]])
        c = rng.uniform(-50, 50, 2)
        L, W, b = rng.uniform(40, 80), rng.uniform(12, 20), rng.uniform(-4, 4)
        ts = np.linspace(-0.3, 0.3, 11) * L
        sides = [
            c + ts[:, None] * u + s * W / 2 * n + rng.normal(0, 0.1, (11, 2)) for s in (1.0, -1.0)
        ]
        xs = np.linspace(-0.8, 0.8, 13)
        ends = []
        for e in (1.0, -1.0):
            y = e * L / 2 + b * np.sqrt(1 - xs**2)
            ends.append(c + y[:, None] * u + xs[:, None] * W / 2 * n + rng.normal(0, 0.1, (13, 2)))
        if trial % 5 == 0:
            ends[1] = ends[1][:2]  # an end hidden: too few points
        # Some end points near the corners: in the free fit only.
        core = [np.abs(np.linspace(-0.8, 0.8, 13)[: len(e)]) < 0.7 for e in ends]
        inner = 1.0 if trial % 2 else 0.9  # tape over the shaft: the seen face's shaft arc
        sign = (0.0, 1.0, -1.0)[trial % 3]  # which end is the farther: from the ends, or told
        ref = fit_corners_numpy(
            sides[0], sides[1], ends[0], ends[1], u, 0.25, 900.0, core, inner, sign
        )
        got = _scan.fit_corners(
            sides[0],
            sides[1],
            ends[0],
            ends[1],
            core[0],
            core[1],
            float(u[0]),
            float(u[1]),
            0.25,
            900.0,
            _MIN_POINTS,
            inner,
            sign,
        )
        np.testing.assert_array_equal(got[1], ref[1])
        ok = ref[1].repeat(2)
        np.testing.assert_allclose(got[0][ok], ref[0][ok], atol=1e-6)
        np.testing.assert_allclose(got[2], ref[2], atol=1e-6)  # the apexes, NaN where none
        np.testing.assert_allclose(got[3], ref[3], atol=1e-9)  # the free fits' cos psi
        # ... which is what the ends' bulge b = (W / 2) cos psi says, whatever the sign told.
        assert abs(got[3] - 2.0 * b / W) < 0.05, (got[3], 2.0 * b / W)


def test_the_3d_says_which_way_the_ends_bulge():
    """The tip end the farther (b = +2 px at both ends, a band 16 px wide and 60 long), but the
    distal end's points bulge the other way (a blurred or taped end): the ends' own bulge then
    says the tip is the nearer, b's sign flips and the proximal corners move 3 px along the
    band. Told by the 3D (tip_sign = +1), they stay where they are."""
    from lapsight.detection import _scan
    from lapsight.detection.corners import _MIN_POINTS, fit_corners_numpy

    u = np.array([1.0, 0.0])  # distal along +x; the +n side at y < 0
    ts = np.linspace(-19.0, 19.0, 11)
    sides = [np.column_stack([ts, np.full(11, s)]) for s in (-8.0, 8.0)]
    xs = np.linspace(-0.8, 0.8, 13)
    q = np.sqrt(1.0 - xs**2)
    # Concave (b = -2.5 fitted freely) but at the right place on average for b = +2.
    dist = np.column_stack([30.0 + 2.0 * q - 4.5 * (q - q.mean()), -8.0 * xs])
    prox = np.column_stack([-30.0 + 2.0 * q, -8.0 * xs])
    aspect = np.sqrt(1.0 - 0.25**2) * 16.0 / 60.0  # cos psi = 2 b / w = 0.25
    core = np.ones(13, bool)
    for sign, off in ((0.0, True), (1.0, False)):
        ref, _, _, _ = fit_corners_numpy(
            *sides, dist, prox, u, aspect, 900.0, (core, core), 1.0, sign
        )
        got, _, _, bulge = _scan.fit_corners(
            *sides, dist, prox, core, core, 1.0, 0.0, aspect, 900.0, _MIN_POINTS, 1.0, sign
        )
        np.testing.assert_allclose(got, ref, atol=1e-6)
        err = np.abs(got[2:, 0] + 30.0).max()  # the proximal corners along the band
        assert (err > 2.0) if off else (err < 0.1), (sign, got[2:])
        # The free bulge says the ends' own (wrong) sign either way: it is what the 3D checks.
        assert bulge < 0.0, bulge


def test_compiled_fits_survive_degenerate_points():
    """numba raises on a division by zero where numpy gives inf: degenerate edge points must
    give 'no corners', not an exception."""
    from lapsight.detection import _scan

    z = np.zeros((5, 2))
    c = np.ones(5, bool)
    corners, found, _, bulge = _scan.fit_corners(z, z, z, z, c, c, 1.0, 0.0, 0.25, 900.0, 3)
    assert corners.shape == (4, 2) and found.shape == (2,) and np.isnan(bulge)
    # Side lines perpendicular to the axis hint's own perpendicular: no usable direction.
    side = np.stack([np.zeros(5), np.arange(5.0)], axis=1)
    corners, found, _, _ = _scan.fit_corners(
        side, side + [0.0, 0.0], z, z, c, c, 0.0, 1.0, 0.25, 900.0, 3
    )
    assert corners.shape == (4, 2)
    one = np.ones((5, 2))  # every point of a side in one place: no exception, a defined answer
    corners, found, _, _ = _scan.fit_corners(
        one, one + [0, 1], one, one, c, c, 1.0, 0.0, 0.25, 900.0, 3
    )
    assert corners.shape == (4, 2) and found.shape == (2,)


def test_a_shiny_band_split_lengthwise_by_its_highlight_is_one_band(tmp_path, monkeypatch):
    """Variant 16's box: a shiny orange tape whose specular highlight runs along the band, paler
    than the rig's saturation range, so the band's mask is two strips side by side. Each strip
    alone measured a band half as wide, which no band about its trocar could be, and the left
    band was lost for seconds at a time (30 % of its frames). Joined (candidates'
    _join_lengthwise), it is detected in every frame."""
    import cv2

    from lapsight.detection import candidates
    from lapsight.synthetic.scenarios import build
    from lapsight.synthetic.variants import draw_variant

    v = draw_variant(16)
    r = Renderer(v.true_rig, v.scene, seed=v.seed)
    scen = build("box-edges", v.true_rig, seed=v.seed, fitted=True)
    video = str(tmp_path / "clip.avi")
    wr = cv2.VideoWriter(
        video, cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (r.W, r.H)
    )
    wr.set(cv2.VIDEOWRITER_PROP_QUALITY, v.jpeg_quality)
    truths = []
    for k in range(24, 42):
        img, tr = r.render(scen.poses_at(k / 25.0), rng=np.random.default_rng(k))
        wr.write(img)
        truths.append(next(x for x in tr if x.name == "left"))
    wr.release()

    def run() -> list[float]:
        tracker = MarkerTracker(v.true_rig)
        cap, errs = cv2.VideoCapture(video), []
        for k, tr in enumerate(truths):
            ob = tracker(cap.read()[1], k / 25.0)[0]
            off = np.linalg.norm(ob.corners_px - tr.corners_px, axis=1).max()
            errs.append(float(off) if ob.status == DETECTED else np.inf)
        return errs

    errs = run()
    # Within 4 px (1.3-3.7 measured: the highlight's edges, and no 3D here to steady the ends).
    assert max(errs[2:]) < 4.0, errs  # (the first two frames: the start-up search)
    with monkeypatch.context() as mp:
        mp.setattr(candidates, "_join_lengthwise", lambda parts, *a: parts)
        assert not np.isfinite(run()[2:]).all()  # the case is real: the strips alone lose it


def test_band_fit_in_one_call_matches_the_local_view_and_the_fit():
    """``_scan.fit_band`` (measure_band's local view, the fit there and the way back, compiled
    in one call) against the numpy view (``corners._LocalView``) and ``fit_corners``: noisy
    edge points of a band seen by a fisheye and by a distorted pinhole camera off its axis, to
    1e-7 px (the products summed in order, not by BLAS), and the normalised corners
    ``CameraModel.unflatten`` takes; an end with too few points gives NaN rows in both."""
    from lapsight.camera.models import FisheyeCamera, PinholeCamera
    from lapsight.detection import _scan
    from lapsight.detection.corners import _MIN_POINTS, _LocalView

    K = np.array([[640.0, 0.2, 641.0], [0.0, 642.0, 359.0], [0.0, 0.0, 1.0]])
    fisheye = FisheyeCamera(1280, 720, K, np.array([0.02, -0.01, 0.003, -0.001]))
    pinhole = PinholeCamera(1280, 720, K, np.array([-0.08, 0.02, -0.0001, 0.0002, -0.005]))
    rng = np.random.default_rng(11)
    for trial in range(48):
        cam = fisheye if trial % 2 else pinhole
        ang = rng.uniform(0, np.pi)
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([u[1], -u[0]])
        c = np.array([641.0, 359.0]) + rng.uniform(100, 300) * np.array(
            [np.cos(trial), np.sin(trial)]
        )
        L, W, b = rng.uniform(30, 70), rng.uniform(10, 20), rng.uniform(-4, 4)
        ts = np.linspace(-0.3, 0.3, 11) * L
        sides = [c + ts[:, None] * u + s * W / 2 * n + rng.normal(0, 0.1, (11, 2)) for s in (1, -1)]
        xs = np.linspace(-0.8, 0.8, 13)
        ends = [
            c + (e * L / 2 + b * np.sqrt(1 - xs**2))[:, None] * u + xs[:, None] * W / 2 * n
            for e in (1.0, -1.0)
        ]
        if trial % 6 == 0:
            ends[1] = ends[1][:2]
        core = [np.abs(xs[: len(e)]) < 0.7 for e in ends]
        flat = np.vstack(sides + ends)
        counts = [len(sides[0]), len(sides[1]), len(ends[0])]
        inner, sign = (1.0, 0.9)[trial // 2 % 2], (0.0, 1.0, -1.0)[trial % 3]
        view = _LocalView.around(cam, np.add.reduce(flat, axis=0) / len(flat))
        local = view.to_local(flat)
        a, b2, e2 = counts[0], counts[0] + counts[1], sum(counts)
        hint = view.R[:2, :2] @ u
        ref_c, ref_found, ref_apex, ref_bulge = _scan.fit_corners(
            local[:a], local[a:b2], local[b2:e2], local[e2:], core[0], core[1],
            float(hint[0]), float(hint[1]), 0.25, view.f, _MIN_POINTS, inner, sign,
        )  # fmt: skip
        got_c, got_found, got_apex, ok, normalised, bulge = _scan.fit_band(
            flat, *counts, core[0], core[1], cam.K, cam.K_inv, float(u[0]), float(u[1]), 0.25,
            _MIN_POINTS, inner, sign, cam.fx, cam.fy, cam.cx, cam.cy, cam.skew,
        )  # fmt: skip
        np.testing.assert_array_equal(got_found, ref_found)
        assert abs(bulge - ref_bulge) < 1e-9, (bulge, ref_bulge)
        np.testing.assert_array_equal(ok, np.isfinite(ref_c).all(axis=1))
        assert ok.any() and (trial % 6 != 0 or not ok.all())
        np.testing.assert_allclose(got_c[ok], view.to_flat(ref_c[ok]), rtol=0, atol=1e-7)
        has = np.isfinite(ref_apex).all(axis=1)
        np.testing.assert_allclose(got_apex[has], view.to_flat(ref_apex[has]), rtol=0, atol=1e-7)
        assert np.isnan(got_c[~ok]).all() and np.isnan(got_apex[~has]).all()
        np.testing.assert_allclose(
            cam.distort_normalised(normalised[ok]), cam.unflatten(got_c[ok]), rtol=0, atol=1e-9
        )
    # No points at all: no corners, and no exception.
    none = np.zeros(0, bool)
    got_c, got_found, got_apex, ok, normalised, bulge = _scan.fit_band(
        np.zeros((0, 2)), 0, 0, 0, none, none, cam.K, cam.K_inv, 1.0, 0.0, 0.25, _MIN_POINTS,
        1.0, 0.0, cam.fx, cam.fy, cam.cx, cam.cy, cam.skew,
    )  # fmt: skip
    assert not got_found.any() and not ok.any() and np.isnan(got_c).all()
    assert np.isnan(got_apex).all() and np.isnan(normalised).all() and np.isnan(bulge)


def test_band_edge_points_packed_in_one_call():
    """``_scan.pack_edges``: the kept points of the two sides and the two ends in that order,
    moved by the window's origin, and the ends' core flags, as boolean indexing gives them."""
    from lapsight.detection import _scan

    rng = np.random.default_rng(3)
    side, end = rng.normal(0, 20, (2, 9, 2)), rng.normal(0, 20, (2, 7, 2))
    side_ok, end_ok = rng.random((2, 9)) < 0.7, rng.random((2, 7)) < 0.6
    end_ok[1] = False  # an end with no point
    end_core = rng.random((2, 7)) < 0.5
    pts, counts, core_d, core_p = _scan.pack_edges(side, side_ok, end, end_ok, end_core, 7.0, -3.0)
    want = np.vstack(
        [side[0][side_ok[0]], side[1][side_ok[1]], end[0][end_ok[0]], end[1][end_ok[1]]]
    )
    np.testing.assert_array_equal(pts, want + (7, -3))
    assert counts.tolist() == [side_ok[0].sum(), side_ok[1].sum(), end_ok[0].sum(), 0]
    np.testing.assert_array_equal(core_d, end_core[0][end_ok[0]])
    assert core_p.shape == (0,)


def test_the_colour_samples_beside_a_band_are_the_windows_pixels():
    """``_scan.side_samples`` and ``_scan.end_sample_points`` / ``end_contrast`` (side_color's
    and end_weights' samples, compiled) give exactly what the numpy expressions they replace
    give: the nearest pixels beside the sides (clipped to the window), and the float32 map of
    the end samples and the difference of the means inside and beyond the ends."""
    import cv2

    from lapsight.detection import _scan
    from lapsight.detection.corners import _CLIP_ALONG, _CLIP_NEAR, _END_W_X

    rng = np.random.default_rng(5)
    frame = rng.integers(0, 256, (90, 130, 3), dtype=np.uint8)
    window = frame[10:80, 5:120]  # a view, as the tracker's
    h, w = window.shape[:2]
    for _ in range(30):
        c = rng.uniform([-5, -5], [w + 5, h + 5])  # partly outside: clipped to the window
        L, W = rng.uniform(8, 60), rng.uniform(4, 25)
        ang = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(ang), np.sin(ang)])
        n = np.array([u[1], -u[0]])
        inner = np.maximum(W / 2 - _CLIP_NEAR, 0.0)
        across = np.concatenate([inner, W / 2 + _CLIP_NEAR, -inner, -W / 2 - _CLIP_NEAR])
        pts = c + 0.5 + (_CLIP_ALONG * L)[:, None, None] * u + across[None, :, None] * n
        xi = np.clip(pts[..., 0].astype(np.intp), 0, w - 1)
        yi = np.clip(pts[..., 1].astype(np.intp), 0, h - 1)
        want = window[yi, xi]
        smp, top = _scan.side_samples(window, *map(float, c), L, W, *map(float, u), _CLIP_ALONG,
                                      _CLIP_NEAR)  # fmt: skip
        np.testing.assert_array_equal(smp, want)
        assert top == int(want.max())
        t = np.array([max(L / 2 - W / 2 - 1.5, 0.0), L / 2 + 2.5, L / 2 + 3.5, L / 2 + 4.5])
        along = (np.array([[1.0], [-1.0]]) * t)[:, :, None, None] * u
        ref = (c + along + (_END_W_X * (W / 2))[:, None] * n).astype(np.float32).reshape(1, 24, 2)
        map_x, map_y = _scan.end_sample_points(*map(float, c), L, W, *map(float, u), _END_W_X)
        np.testing.assert_array_equal(map_x, ref[..., 0])
        np.testing.assert_array_equal(map_y, ref[..., 1])
        got = cv2.remap(window, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        s = got.reshape(2, 4, 3, 3).astype(np.float32)
        d_ref = s[:, 0].reshape(-1, 3).mean(axis=0) - s[:, 1:].reshape(-1, 3).mean(axis=0)
        cw, cl = rng.normal(0, 1, 3), rng.normal(0, 1, 3)
        d, norm, d_w, d_luma = _scan.end_contrast(got, cw, cl)
        np.testing.assert_array_equal(d, d_ref.astype(np.float64))
        assert norm == pytest.approx(np.linalg.norm(d), rel=1e-15, abs=1e-12)
        assert d_w == pytest.approx(d @ cw, rel=1e-12, abs=1e-12)
        assert d_luma == pytest.approx(d @ cl, rel=1e-12, abs=1e-12)


def test_shape_misfit_compiled_is_the_numpy_formula():
    """``_scan.shape_misfit`` (candidates._misfit's shape term) against the numpy formula it
    replaced, on random envelopes with implausible (NaN) distances, for a whole band, a part of
    one and a width left unjudged; NaN exactly where no distance explains the hull."""
    import math

    from lapsight.detection import _scan
    from lapsight.detection.candidates import MASK

    tol = MASK

    def numpy_term(w, span, cap, df, L, W, partial, width, extra):
        w_lo, w_hi = tol.width_lo_px + extra, tol.width_hi_px + extra
        l_lo, l_hi = tol.length_lo_px + extra, tol.length_hi_px + extra
        w = w.astype(np.float64) * df
        Lk = span.astype(np.float64) + cap.astype(np.float64) * df
        with np.errstate(invalid="ignore"):
            ok = tol.length_hi * Lk + l_hi >= L
            if width:
                ok &= (tol.width_lo * w - w_lo <= W) & (tol.width_hi * w + w_hi >= W)
            if not partial:
                ok &= tol.length_lo * Lk - l_lo <= L
        if not ok.any():
            return math.nan
        rw = np.abs(np.log((W + w_hi) / (w[ok] + w_hi))) / math.log(tol.width_hi / tol.width_lo)
        if not width:
            rw = 0.0
        rl = np.log((L + l_hi) / (Lk[ok] + l_hi))
        if partial:
            rl = np.where(rl > 0.0, rl, -0.5 * rl)
        rl = np.abs(rl) / math.log(tol.length_hi / tol.length_lo)
        return float((rw + rl).min())

    rng = np.random.default_rng(2)
    nan_seen = finite_seen = 0
    for trial in range(300):
        k = 12
        w = rng.uniform(5, 30, k).astype(np.float32)
        span = (w * rng.uniform(1.5, 4, k)).astype(np.float32)
        cap = (w * rng.uniform(0.0, 0.5, k)).astype(np.float32)
        bad = rng.random(k) < 0.3
        w[bad] = span[bad] = cap[bad] = np.nan
        df, extra = float(rng.uniform(0.9, 1.15)), float(rng.choice([0.0, 2.0]))
        L, W = float(rng.uniform(5, 120)), float(rng.uniform(3, 40))
        partial, width = bool(trial % 2), bool(trial % 5)
        want = numpy_term(w, span, cap, df, L, W, partial, width, extra)
        got = _scan.shape_misfit(
            w, span, cap, df, L, W, tol.length_lo, tol.length_hi, tol.width_lo, tol.width_hi,
            tol.length_lo_px + extra, tol.length_hi_px + extra, tol.width_lo_px + extra,
            tol.width_hi_px + extra, tol.log_length, tol.log_width, width, partial,
        )  # fmt: skip
        if math.isnan(want):
            assert math.isnan(got)
            nan_seen += 1
        else:
            assert got == pytest.approx(want, rel=1e-12, abs=1e-14)
            finite_seen += 1
    assert nan_seen > 20 and finite_seen > 20  # both cases met


def test_the_corners_filter_compiled_step_is_the_textbook_filter():
    """CornerKalman's compiled predict and update (tracking/_kf.py) against the same filter in
    numpy (x <- F x, P <- F P F^T + Q; the update of only the coordinates measured: NaN ones
    and those of unknown corners left alone), over a run of steps with coasting, partial and
    empty measurements, to 1e-9."""
    rng = np.random.default_rng(4)
    kf = CornerKalman(accel_px_s2=1500.0, meas_px=0.5, damping_per_s=5.0)
    kf.reset(rng.uniform(0, 500, (4, 2)), rng.normal(0, 50, (4, 2)))
    x, P = kf.x.copy(), kf.P.copy()
    changed = 0
    for step in range(60):
        dt = float(rng.uniform(0.02, 0.08))
        coasting = step % 7 == 3
        F = np.array([[1.0, dt], [0.0, np.exp(-5.0 * dt) if coasting else 1.0]])
        Q = kf.q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        x, P = x @ F.T, F @ P @ F.T + Q
        got = kf.predict(dt, coasting)
        np.testing.assert_allclose(got, x[:, 0].reshape(4, 2), rtol=1e-12, atol=1e-9)
        z = (x[:, 0] + rng.normal(0, 1.0, 8)).reshape(4, 2)
        z[rng.random((4, 2)) < 0.15] = np.nan
        known = rng.random(4) < 0.8 if step % 3 else None
        meas = 0.7 if step % 5 == 0 else None
        kf.update(z, known, meas)
        ok = np.isfinite(z.reshape(8)) & (np.repeat(known, 2) if known is not None else True)
        if ok.any():
            r = kf.r if meas is None else meas**2
            Pk = P[ok]
            K = Pk[:, :, 0] / (Pk[:, 0, 0] + r)[:, None]
            x[ok] += K * (z.reshape(8)[ok] - x[ok, 0])[:, None]
            P[ok] = Pk - K[:, :, None] * Pk[:, None, 0, :]
            changed += 1
        np.testing.assert_allclose(kf.x, x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(kf.P, P, rtol=1e-12, atol=1e-9)
    assert changed > 30  # the updates did run
