"""Band edges without bias under optical blur and shading (docs/tracking.md, "Edge bias under
blur and shading"): the blur estimate, the shading model against its numpy twin, and the
corners' mean bias on rendered frames blurred in linear light."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lapsight.bench.edges import band_errors, optics
from lapsight.detection import _scan
from lapsight.detection.color import BandColor
from lapsight.detection.corners import (
    _STEP,
    _blur_sigma,
    _lambert_fit,
    _shading_offset,
    _slope_ratio,
    measure_band,
    regroup,
)
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import build
from lapsight.synthetic.scene import SceneConfig, default_rig

# Mean biases over the 12 box-edges poses per band of the integration test (1280x720 crops, the
# band ~15 px wide; one pose's own shadow or pad texture moves its corners by up to 0.3 px, so a
# dozen poses pin the mean to about 0.1 px; `lapsight bench edges` measures it on hundreds of
# frames). The same frames before the edge model: width -0.14 px, length +0.2 px and the distal
# corners +0.4 px along the axis without blur; -0.77 px, +0.93-1.14 px and +1.5 px at 1.2 px.
WIDTH_BIAS_PX = 0.2
LENGTH_BIAS_PX = 0.15
CORNER_BIAS_PX = 0.4  # 0.35 before the renderer drew end circles whole (now 0.354)
BLUR_REL = 0.04  # the blur estimate, relative


def _blurred_step(sigma: float, edge: float, n: int = 40, lo: float = 20.0, hi: float = 120.0):
    """A step from ``hi`` to ``lo`` at ``edge`` px blurred by a Gaussian, sampled every _STEP."""
    x = np.arange(n) * _STEP
    return lo + (hi - lo) * 0.5 * np.array(
        [math.erfc((v - edge) / (sigma * math.sqrt(2.0))) for v in x]
    )


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.2, 1.6])
@pytest.mark.parametrize("edge", [8.0, 8.1, 8.25, 8.37])  # the edge between samples, or on one
def test_the_blur_is_measured_from_a_steps_slope(sigma, edge):
    """(Below a blur of 0.5 px the samples, every 0.5 px, see the step's steepest part at some
    phases only: up to 11 % too much blur at 0.3 px. Even a sharp frame's pixels and the
    bilinear sampling blur the edge by about 0.45 px.)"""
    walk = _blurred_step(sigma, edge)
    k0, k1 = round(1.5 / _STEP), round(3.0 / _STEP)
    c = round(edge / _STEP)
    v_in = walk[c - k1 : c - k0 + 1].mean()
    v_out = walk[c + k0 : c + k1 + 1].mean()
    ratio = _slope_ratio(walk, edge / _STEP, v_in, v_out)
    assert _blur_sigma(ratio) == pytest.approx(sigma, rel=BLUR_REL)
    assert _scan.blur_sigma(ratio) == pytest.approx(_blur_sigma(ratio), rel=1e-3)


@pytest.mark.parametrize("sigma", [0.5, 1.0, 1.4])
def test_a_flat_band_needs_no_shading_correction(sigma):
    """With no shading (beta = gamma = 0) the rule's crossing is the edge itself."""
    for sgn in (1.0, -1.0):
        d = _shading_offset((60.0, 0.0, 0.0), 8.0, sgn, 60.0, 10.0, sigma)
        assert d == pytest.approx(0.0, abs=0.01)


@pytest.mark.parametrize(
    "coef, h, sgn, sigma, sign",
    [
        # Lit from the camera: darker toward both silhouettes. Against a dark outside the inner
        # level (1.5-3 px in) is above the edge's own, so the rule puts the edge inside it.
        ((5.0, 0.0, 50.0), 6.3, 1.0, 1.0, -1),
        ((5.0, 0.0, 50.0), 9.0, -1.0, 0.5, -1),
        ((5.0, -20.0, 50.0), 11.7, -1.0, 0.4, -1),
        ((10.0, 40.0, 30.0), 8.0, 1.0, 0.6, 0),  # lit from the +n side
        ((10.0, 40.0, 30.0), 8.0, -1.0, 1.2, 0),  # its -n side past the terminator
    ],
)
def test_the_shading_offset_kernel_matches_numpy(coef, h, sgn, sigma, sign):
    alpha, beta, gamma = coef
    xi = sgn * (h - 2.25) / h  # the inner level's window, 1.5-3 px inside
    v_in = alpha + max(beta * xi + gamma * math.sqrt(1 - xi * xi), 0.0)
    v_out = 1.0
    ref = _shading_offset(coef, h, sgn, v_in, v_out, sigma)
    got, ok = _scan.shading_offset(alpha, beta, gamma, h, sgn, v_in, v_out, sigma, _STEP)
    assert ref is not None and ok
    assert got == pytest.approx(ref, abs=1e-6)
    if sign:
        assert sign * ref > 0.15


def test_the_lambert_fit_kernel_matches_numpy():
    rng = np.random.default_rng(3)
    k, R = 30, 11
    offs = (np.arange(2 * k + 1) - k) * _STEP
    e_pos = 8.0 + rng.normal(0, 0.2, R)
    e_neg = 7.6 + rng.normal(0, 0.2, R)
    prof = np.empty((R, 2 * k + 1))
    for r in range(R):
        xi = np.clip((offs - 0.5 * (e_pos[r] - e_neg[r])) / (0.5 * (e_pos[r] + e_neg[r])), -1, 1)
        prof[r] = 12.0 + np.maximum(25.0 * xi + 40.0 * np.sqrt(1 - xi * xi), 0) + rng.normal(0, 0.3)
    rows = np.ones(R, bool)
    ref = _lambert_fit(prof, offs, e_pos, e_neg, rows, 1.5)
    n = R * (2 * k + 1)
    got = _scan.lambert_fit(
        prof, k, _STEP, e_pos, e_neg, rows, 1.5, *(np.empty(n) for _ in range(3)), np.empty(n, bool)
    )
    assert got[3]
    np.testing.assert_allclose(got[:3], ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ref, (12.0, 25.0, 40.0), atol=1.0)


@pytest.fixture(scope="module")
def clean720():
    rig = default_rig(1280, 720)
    return rig, Renderer(rig, SceneConfig(noise_sigma=0.0), seed=0)


def _box_edges_errors(rig, renderer, sigma, diameter_mm=None, inner=1.0, per_span=3, keep=None):
    """Per band, :func:`band_errors` of ``measure_band`` on ``per_span`` poses of each of its
    box-edges spans, the frame blurred by ``sigma`` px in linear light; the end fit's shape for
    a band ``diameter_mm`` across (the rig's shaft by default), ``inner`` as measure_band's.
    ``keep``: a list that gets each (name, measurement, truth)."""
    scen = build("box-edges", rig)
    rng = np.random.default_rng(11)
    errs = {name: [] for name in ("left", "right")}
    for name in errs:
        ins = rig.instrument(name)
        color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
        spans = [(iv.start_s, iv.end_s) for iv in scen.events if iv.label.startswith(name)]
        trocar = renderer.cam.project_box(np.asarray(ins.trocar_mm), renderer.pose)[0]
        for a, b in spans:
            for t in np.linspace(a, b, per_span + 2)[1:-1]:
                clean, truths = renderer.render(scen.poses_at(float(t)), rng=rng)
                img = optics(clean, sigma, 0.0, 1.6, rng)
                tr = next(x for x in truths if x.name == name)
                if tr.visibility != "visible":
                    continue
                c = tr.corners_px.mean(axis=0)
                x0, y0 = np.maximum(np.round(c - 60).astype(int), 0)
                win = img[y0 : y0 + 120, x0 : x0 + 120]
                mask = color.mask(win)
                hull = regroup(mask, 4.0)
                toward = (trocar - c) / np.linalg.norm(trocar - c)
                m = measure_band(
                    win,
                    (int(x0), int(y0)),
                    hull,
                    color,
                    renderer.cam,
                    toward,
                    (diameter_mm or ins.marker.diameter_mm) / ins.marker.length_mm,
                    mask=mask,
                    inner=inner,
                )
                assert m is not None and m.complete
                errs[name].append(band_errors(m.corners_px, tr.corners_px))
                if keep is not None:
                    keep.append((name, m, tr))
    return errs


@pytest.mark.parametrize("sigma", [0.0, 0.6, 1.2])
def test_corners_are_unbiased_under_blur_in_linear_light(clean720, sigma):
    """The mean width, length and per-corner bias over box-edges poses of both bands, the frame
    blurred in linear light before the sensor noise (lapsight bench edges measures the same on
    whole clips and more lightings)."""
    rig, renderer = clean720
    errs = _box_edges_errors(rig, renderer, sigma)
    for name, rows in errs.items():
        assert len(rows) >= 10, name
        width = np.mean([r.width for r in rows])
        length = np.mean([r.length for r in rows])
        along = np.mean([r.along for r in rows], axis=0)
        across = np.mean([r.across for r in rows], axis=0)
        assert abs(width) < WIDTH_BIAS_PX, (name, width)
        assert abs(length) < LENGTH_BIAS_PX, (name, length)
        assert np.abs(along).max() < CORNER_BIAS_PX, (name, along)
        assert np.abs(across).max() < CORNER_BIAS_PX, (name, across)


@pytest.fixture(scope="module")
def taped720(clean720):
    """clean720's rig with 0.3 mm of tape over the 5 mm shaft (bands 5.6 mm), rendered."""
    rig, _ = clean720
    ins = tuple(
        dataclasses.replace(i, marker=dataclasses.replace(i.marker, band_diameter_mm=5.6))
        for i in rig.instruments
    )
    taped = dataclasses.replace(rig, instruments=ins)
    return taped, Renderer(taped, SceneConfig(noise_sigma=0.0), seed=0)


def test_a_thick_tapes_seen_face_ends_on_the_shaft(taped720):
    """0.3 mm of tape over the 5 mm shaft: at the end whose annular face the camera sees, the
    band's colour ends where the shaft emerges. Fitted with the rim's arc, the band comes out
    too long (measured: +0.67 and +0.88 px on the two bands at a blur of 0.6 px); with the
    shaft's arc inside it (``inner`` = 5.0 / 5.6) +0.11 and +0.30 px."""
    taped, renderer = taped720
    for inner, lo, hi in ((1.0, 0.5, 3.0), (5.0 / 5.6, -0.4, 0.4)):
        errs = _box_edges_errors(taped, renderer, 0.6, diameter_mm=5.6, inner=inner, per_span=2)
        for name, rows in errs.items():
            length = float(np.mean([r.length for r in rows]))
            assert lo < length < hi, (inner, name, length)


def test_an_ends_apex_stays_where_the_end_fits_diameter_moves_its_corners(taped720):
    """The end fit places an end's corners through the bulge it takes from the band's diameter;
    the arc's apex (``apex_flat``) rests on the end's central edge points. 0.3 mm of tape over
    the 5 mm shaft, blur 0.6 px: told the shaft's 5.0 mm instead of the band's 5.6 mm, the
    corners' length moves by 0.69 px on average, the apexes by 0.10 px (distal) and 0.02 px
    (proximal), and they lie on the end circles' points nearest the camera at the true pose
    (the 3D's model of them, ``pose._pivot.band_apex``: the shaft's radius at a seen face),
    -0.10 +- 0.17 px along the band."""
    from lapsight.pose import _pivot
    from lapsight.pose.estimators import pivot_of_direction

    taped, renderer = taped720
    cam, pose = renderer.cam, renderer.pose
    lengths, apexes, model_err = {}, {}, []
    for d_mm in (5.0, 5.6):
        keep: list = []
        errs = _box_edges_errors(
            taped, renderer, 0.6, diameter_mm=d_mm, inner=5.0 / d_mm, per_span=2, keep=keep
        )
        lengths[d_mm] = np.mean([r.length for rows in errs.values() for r in rows])
        apexes[d_mm] = np.array([m.apex_flat for _, m, _ in keep])
        for name, m, tr in keep:
            mk = taped.instrument(name).marker
            T = np.asarray(taped.instrument(name).trocar_mm, np.float64)
            a, b = pivot_of_direction((tr.tip_mm - T) / np.linalg.norm(tr.tip_mm - T))
            p = np.array([a, b, np.linalg.norm(tr.tip_mm - T)])
            out = np.empty((2, 2))
            _pivot.band_apex(
                p, T, pose.R, pose.t, pose.centre_box, 2.8, 2.5, mk.tip_offset_mm,
                mk.length_mm, out,
            )  # fmt: skip
            want = np.column_stack([out, np.ones(2)]) @ cam.K.T[:, :2]  # flattened px
            axis = m.corners_flat[:2].mean(0) - m.corners_flat[2:].mean(0)
            axis /= np.linalg.norm(axis)
            model_err.extend((m.apex_flat - want) @ axis)
    assert abs(lengths[5.0] - lengths[5.6]) > 0.5, lengths  # the corners move
    moved = np.linalg.norm(apexes[5.0] - apexes[5.6], axis=2).mean(axis=0)  # per end
    assert moved.max() < 0.15 and moved.mean() < 0.08, moved  # the apexes hardly
    assert abs(np.mean(model_err)) < 0.2 and np.std(model_err) < 0.3, model_err


def test_the_end_profile_is_the_bands_own_contrast(tmp_path, monkeypatch):
    """Variant 22's box: a dark purple band on a grey shaft whose lighter jaws begin 2 mm past
    the band, in the benchmark's MJPEG at quality 62. Band and shaft differ in chroma, hardly in
    luma, so a fixed luma-plus-chroma end profile loses the distal end to the shaft's and the
    jaws' steps; the profile from the band's own colour against the shaft's beyond its ends
    (corners.end_weights) keeps the distal apex within a pixel of the truth's in every frame."""
    import cv2

    from lapsight.detection import corners
    from lapsight.synthetic.variants import draw_variant

    v = draw_variant(22)
    rig = v.true_rig
    r = Renderer(rig, v.scene, seed=v.seed)
    scen = build("box-edges", rig, seed=v.seed, fitted=True)
    ins, user = rig.instrument("left"), v.user_rig.instrument("left")
    m = ins.marker
    color = BandColor.from_hsv(user.marker.hsv_low, user.marker.hsv_high)
    T = np.asarray(ins.trocar_mm)
    video = str(tmp_path / "one.avi")
    errors: dict[str, list[float]] = {"own": [], "fixed": []}
    for frame in range(120, 170, 4):
        t = frame / 25.0
        img, truths = r.render(scen.poses_at(t), rng=np.random.default_rng(frame))
        wr = cv2.VideoWriter(
            video, cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter.fourcc(*"MJPG"), 25.0, img.shape[1::-1]
        )
        wr.set(cv2.VIDEOWRITER_PROP_QUALITY, v.jpeg_quality)
        wr.write(img)
        wr.release()
        img = cv2.VideoCapture(video).read()[1]
        tr = next(x for x in truths if x.name == "left")
        x0, y0 = np.maximum(np.round(tr.corners_px.mean(axis=0) - 60).astype(int), 0)
        win = img[y0 : y0 + 120, x0 : x0 + 120]
        mask = color.mask(win)
        tip = scen.poses_at(t)[0].tip_mm
        d = (tip - T) / np.linalg.norm(tip - T)
        E = tip - m.tip_offset_mm * d  # the distal end circle's centre, the farther end here
        to_cam = r.C - E
        near = to_cam - (to_cam @ d) * d
        # The true apex (docs/pose3d.md): the end circle's point nearest the camera.
        apex = E + m.band_prior_mm / 2 * near / np.linalg.norm(near)
        px = r.cam.project_box(np.array([apex, E + 3 * d, E, E - (m.length_mm + 10) * d]), r.pose)
        flat = r.cam.flatten(px[:3])
        axis = (flat[1] - flat[2]) / np.linalg.norm(flat[1] - flat[2])
        back = px[3]
        c = tr.corners_px.mean(axis=0)
        toward = (back - c) / np.linalg.norm(back - c)
        for kind in ("own", "fixed"):
            with monkeypatch.context() as mp:
                if kind == "fixed":
                    mp.setattr(corners, "end_weights", lambda *a: color.w_end)
                got = measure_band(win, (int(x0), int(y0)), regroup(mask, 4.0), color, r.cam,
                                   toward, m.band_prior_mm / m.length_mm, mask=mask,
                                   inner=m.diameter_mm / m.band_prior_mm, tip_sign=1.0)  # fmt: skip
            assert got is not None
            err = (got.apex_flat[0] - flat[0]) @ axis
            errors[kind].append(float(err) if np.isfinite(err) else np.inf)
    assert max(map(abs, errors["own"])) < 1.0, errors["own"]
    assert max(map(abs, errors["fixed"])) > 2.5, errors["fixed"]  # the case is real


# ----------------------------------------------- a channel clipped by the sensor --------------
def _clipped_band(pad_rgb_lin, band_rgb_lin, sigma=0.9, gain=1.0, size=(120, 80), angle=20.0):
    """A flat band 14 px wide, 40 px long, its axis ``angle`` degrees from x, centred in a
    ``size`` (w, h) image: pad and band colours in linear light (R, G, B), times ``gain``, blurred
    by ``sigma`` px in linear light (the lens), then gamma-encoded and clipped at 255 (the
    sensor). Returns the BGR uint8 image, the centre, the axis u and the half-width."""
    import cv2

    w, h = size
    F = 8  # sub-samples per pixel
    yy, xx = np.mgrid[0 : h * F, 0 : w * F]
    x, y = (xx + 0.5) / F - 0.5, (yy + 0.5) / F - 0.5
    c = np.array([w / 2 - 0.3, h / 2 + 0.2])
    a = math.radians(angle)
    u = np.array([math.cos(a), math.sin(a)])
    n = np.array([u[1], -u[0]])
    along, across = (x - c[0]) * u[0] + (y - c[1]) * u[1], (x - c[0]) * n[0] + (y - c[1]) * n[1]
    inside = (np.abs(across) <= 7.0) & (np.abs(along) <= 20.0)
    lin = np.where(inside[..., None], np.array(band_rgb_lin), np.array(pad_rgb_lin)) * gain
    lin = cv2.GaussianBlur(lin.astype(np.float32), (0, 0), sigma * F)
    lin = lin.reshape(h, F, w, F, 3).mean(axis=(1, 3))
    srgb = np.clip(255.0 * np.clip(lin, 0.0, None) ** (1 / 2.2), 0, 255).round()
    return np.ascontiguousarray(srgb[..., ::-1].astype(np.uint8)), c, u, 7.0


def _side_errors(img, c, u, half, color):
    """The mean outward error (px) of each side's edge points from the true side lines."""
    from lapsight.detection.corners import scan_edges

    sides, _ends, _core = scan_edges(img, c, 40.0, 2 * half, u, color)
    n = np.array([u[1], -u[0]])
    return [float(np.mean(s * ((p - c) @ n) - half)) for s, p in zip((1, -1), sides, strict=True)]


def test_the_sides_leave_out_a_channel_clipped_beside_the_band():
    """A pink pad whose red the sensor clips (+1 stop), a dark green band: the colour's luma,
    the pad's red held at 255, puts both sides inward; without red it is on the edges. A
    channel clipped nowhere leaves the colour as it is."""
    from lapsight.colors import PRESETS
    from lapsight.detection.corners import side_color

    color = BandColor.from_hsv(*PRESETS["green"])
    pad, band = (0.95, 0.35, 0.45), (0.02, 0.10, 0.04)
    img, c, u, half = _clipped_band(pad, band, gain=1.6)
    assert img[5, 5, 2] == 255 and img[5, 5, :2].max() < 250  # only the pad's red is clipped
    sides = side_color(img, c, 40.0, 2 * half, u, color)
    assert sides.w_side[2] == 0.0 and sides.w_side.sum() == pytest.approx(color.w_side.sum())
    # The chroma score without red would lose its step: as it was.
    np.testing.assert_array_equal(sides.w, color.w)
    assert sides.ranges is color.ranges and sides.w_end is color.w_end
    np.testing.assert_allclose(sides.w_side[:2] * color.w_side[:2].sum(),
                               color.w_side[:2] * sides.w_side[:2].sum())  # fmt: skip
    plain = _side_errors(img, c, u, half, color)
    fixed = _side_errors(img, c, u, half, sides)
    assert min(plain) < -0.15, plain  # the case is real: inward
    assert max(abs(e) for e in fixed) < 0.06, fixed
    # Red and blue clipped on the pad: the luma is green alone, and so is the chroma score
    # (without them it keeps its step: the side rows that take it are on the edges too).
    img, c, u, half = _clipped_band(pad, band, gain=2.5)
    sides = side_color(img, c, 40.0, 2 * half, u, color)
    assert (sides.w_side[[0, 2]] == 0.0).all() and (sides.w[[0, 2]] == 0.0).all()
    assert min(_side_errors(img, c, u, half, color)) < -0.3
    assert max(abs(e) for e in _side_errors(img, c, u, half, sides)) < 0.06
    # Not clipped (the same scene a stop darker): the colour itself, the edges exact.
    img, c, u, half = _clipped_band(pad, band, gain=0.8)
    assert side_color(img, c, 40.0, 2 * half, u, color) is color
    assert max(abs(e) for e in _side_errors(img, c, u, half, color)) < 0.06


def test_a_clipped_highlight_along_the_middle_is_no_level_of_the_edges():
    """Red held at 255 only along the band's middle (a highlight): the sides' levels, 1.5-3 px
    inside and beyond them, are not clipped, and the colour stays as it is."""
    from lapsight.colors import PRESETS
    from lapsight.detection.corners import side_color

    color = BandColor.from_hsv(*PRESETS["orange"])
    img, c, u, half = _clipped_band((0.2, 0.2, 0.2), (0.9, 0.3, 0.05), gain=1.0)
    n = np.array([u[1], -u[0]])
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    mid = np.abs((xx - c[0]) * n[0] + (yy - c[1]) * n[1]) <= 2.0
    img = img.copy()
    img[mid & (np.abs((xx - c[0]) * u[0] + (yy - c[1]) * u[1]) <= 18.0), 2] = 255
    assert side_color(img, c, 40.0, 2 * half, u, color) is color
