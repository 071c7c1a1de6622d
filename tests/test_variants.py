"""The variant generator (`lapsight synth --variant N`): deterministic, inside its documented
ranges, realistic rigs for the user and exact truth apart, and renders that stay exact with tape
thicker than the shaft, optical blur, distractors and pinhole cameras whose trocars lie far
outside the cone where their distortion polynomial holds."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import cv2
import numpy as np
import pytest

from lapsight.camera import camera_from_config, pose_from_config
from lapsight.colors import in_hsv_range
from lapsight.rig import parse_rig, rig_to_toml
from lapsight.synthetic.render import _LUT_SIZE, InstrumentPose, Renderer
from lapsight.synthetic.scenarios import ROBOT_SPEED_MM_S, build
from lapsight.synthetic.scene import Distractor
from lapsight.synthetic.variants import (
    BENCHMARK_VARIANTS,
    draw_variant,
    truth_toml,
    variant_summary,
)
from tests.conftest import cli

CORNER_TOL_PX = 0.01  # truth corners vs an independent projection of E +- r_band n
EDGE_TOL_PX = 0.25  # the blurred band's side edges (50 % in linear light) vs the truth
BLUR_COMPOSITE_LEVELS = 2  # per-region blur vs blurring the whole sharp frame, 8-bit levels
BAND_HSV_SHARE = 0.9  # share of a band's inner pixels inside the user rig's HSV range
SMALL = (480, 270)


@pytest.fixture(scope="module")
def variants():
    return [draw_variant(n) for n in range(BENCHMARK_VARIANTS)]


def _small(v, size=SMALL, noise=True, blur=None, distractors=True):
    """The variant on a small sensor (fast tests), optionally without noise or blur."""
    v = v.resized(*size)
    scene = v.scene
    if not noise:
        scene = dataclasses.replace(scene, noise_sigma=0.0)
    if blur is not None:
        scene = dataclasses.replace(scene, blur_sigma_px=blur)
    if not distractors:
        scene = dataclasses.replace(scene, distractors=())
    return dataclasses.replace(v, scene=scene)


def _poses(v, t):
    return build("box-edges", v.true_rig, v.seed, fitted=True).poses_at(t)


def _silhouette_box(v, poses, name, radius=None):
    """The band's four outline points (4, 3) in the box frame, computed here from the truth
    toml's figures: E +- r_band n, n = unit(d x (E - C)) at each end circle (``radius``
    instead of r_band if given)."""
    truth = tomllib.loads(truth_toml(v))
    ins = next(i for i in truth["instruments"] if i["name"] == name)
    R, _ = cv2.Rodrigues(np.array(truth["camera"]["rvec"]))
    C = -R.T @ np.array(truth["camera"]["tvec"])
    tip = next(p.tip_mm for p in poses if p.name == name)
    T = np.array(ins["trocar_mm"])
    d = (tip - T) / np.linalg.norm(tip - T)
    r = ins["band_diameter_mm"] / 2 if radius is None else radius
    E_d = tip - ins["tip_offset_mm"] * d
    E_p = E_d - ins["length_mm"] * d
    out = []
    for E, signs in ((E_d, (1, -1)), (E_p, (-1, 1))):
        n = np.cross(d, E - C)
        n /= np.linalg.norm(n)
        out += [E + s * r * n for s in signs]
    return np.array(out)


def _cv2_project(rig, X):
    cam = rig.camera
    args = (np.array(cam.rvec), np.array(cam.tvec), np.array(cam.K), np.array(cam.D))
    if cam.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), *args)
    else:
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), *args)
    return uv.reshape(-1, 2)


# ------------------------------------------------------------------------- determinism ------------
def test_same_number_same_variant_and_same_first_frame():
    a, b = draw_variant(7), draw_variant(7)
    assert a == b
    assert rig_to_toml(a.user_rig) == rig_to_toml(b.user_rig)
    assert truth_toml(a) == truth_toml(b)
    assert draw_variant(8).true_rig != a.true_rig
    assert a.resolution == (640, 480)  # rendered at its own size, as the benchmark does
    frames = []
    for v in (a, b):
        img, _ = Renderer(v.true_rig, v.scene, seed=v.seed).render(
            _poses(v, 0.0), rng=np.random.default_rng(v.seed + 1)
        )
        frames.append(img.tobytes())
    assert frames[0] == frames[1]


def test_variant_numbers_are_checked():
    for bad in (-1, 2.5, "3", True):
        with pytest.raises(ValueError, match="integer >= 0"):
            draw_variant(bad)


# ------------------------------------------------------------------------- ranges -----------------
def test_the_benchmark_variants_cover_the_documented_mix(variants):
    sizes = [v.resolution for v in variants]
    assert sizes.count((1920, 1080)) >= 6
    assert sum(w * h >= 1280 * 720 for w, h in sizes) >= 16
    assert sizes.count((640, 480)) == 4
    models = [v.model for v in variants]
    assert models.count("fisheye") == models.count("pinhole") == 12
    assert {v.placement for v in variants} == {"sides", "front", "lid"}
    assert 6 <= sum(v.has_distractors for v in variants) <= 10
    assert {len(v.scene.lights) for v in variants} == {1, 2}
    assert all(len(variant_summary(v)) == 14 for v in variants)


@pytest.mark.parametrize("n", range(BENCHMARK_VARIANTS))
def test_every_draw_is_inside_its_ranges(variants, n):
    v = variants[n]
    rig, sc = v.true_rig, v.scene
    cam = camera_from_config(rig.camera)
    pose = pose_from_config(rig.camera)
    assert cam.covers_image()
    lo, hi = (100.0, 150.0) if v.model == "fisheye" else (70.0, 110.0)
    assert lo <= v.hfov_deg <= hi
    assert 180.0 <= v.height_mm <= 320.0 and 0.0 <= v.tilt_deg <= 15.0
    assert v.height_mm == pytest.approx(pose.centre_box[2], abs=0.01)
    # The whole pad in view.
    hx, hy = rig.pad.width_mm / 2, rig.pad.depth_mm / 2
    corners = np.array([[x, y, 0.0] for x in (-hx, hx) for y in (-hy, hy)])
    assert cam.in_image(cam.project_box(corners, pose)).all()
    left, right = rig.instruments
    assert left.trocar_mm[0] < 0 < right.trocar_mm[0]
    for ins, tape in zip(rig.instruments, v.tape_mm, strict=True):
        x, y, z = ins.trocar_mm
        assert 150.0 <= math.hypot(x, y) <= 260.0 and 0.0 < z <= 220.0
        m = ins.marker
        assert 10.0 <= m.length_mm <= 25.0 and 10.0 <= m.tip_offset_mm <= 25.0
        assert 3.0 <= m.diameter_mm <= 10.0
        assert 0.0 <= tape <= 0.3
        assert m.band_diameter_mm == pytest.approx(m.diameter_mm + 2 * tape, abs=1e-3)
    assert 0.0 <= sc.blur_sigma_px <= 1.2 and -1.0 <= sc.exposure_stops <= 1.0
    assert 50 <= v.jpeg_quality <= 95 and len(sc.lights) in (1, 2)
    assert len(sc.band_bgr) == 2 and sc.band_bgr[0] != sc.band_bgr[1]
    assert len(sc.distractors) in (0, 4)


@pytest.mark.parametrize("n", range(BENCHMARK_VARIANTS))
def test_the_edge_traces_fit_the_variant(variants, n):
    """Robot-like (never above the cruise speed), at least 60 s, over the pad, reachable."""
    v = variants[n]
    s = build("box-edges", v.true_rig, v.seed, fitted=True)
    assert s.duration_s >= 60.0
    t = np.arange(0.0, s.duration_s, 0.004)
    hx, hy = v.true_rig.pad.width_mm / 2, v.true_rig.pad.depth_mm / 2
    tracing = np.zeros(t.size - 1, bool)
    for ev in s.events:
        tracing |= (t[:-1] >= ev.start_s) & (t[1:] <= ev.end_s)
    for ins in v.true_rig.instruments:
        tips = s.tip_positions(ins.name, t)
        speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / 0.004
        assert speed[tracing].max() <= ROBOT_SPEED_MM_S + 0.1
        assert np.abs(tips[:, 0]).max() < hx and np.abs(tips[:, 1]).max() < hy
        assert tips[:, 2].min() >= 4.9
        reach = np.linalg.norm(tips - np.asarray(ins.trocar_mm), axis=1)
        assert reach.min() > ins.marker.tip_offset_mm + ins.marker.length_mm + 30.0
    traced = [e for e in s.events if ":" in e.label]
    assert traced and all(e.end_s - e.start_s > 10.0 for e in traced)
    sw = build("sweep", v.true_rig, v.seed, fitted=True)
    for ins in v.true_rig.instruments:
        tips = sw.tip_positions(ins.name, t[t < sw.duration_s])
        reach = np.linalg.norm(tips - np.asarray(ins.trocar_mm), axis=1)
        assert reach.min() > ins.marker.tip_offset_mm + ins.marker.length_mm


# ------------------------------------------------------------------------- the two rigs -----------
def test_the_user_rig_knows_what_a_user_knows(variants):
    for v in variants:
        user, true = v.user_rig, v.true_rig
        text = rig_to_toml(user)
        assert parse_rig(text) == dataclasses.replace(user, source="rig.toml")
        assert "rvec" not in text and "tvec" not in text and "band_diameter_mm" not in text
        assert not user.camera.has_pose and true.camera.has_pose
        assert (user.camera.K, user.camera.D) == (true.camera.K, true.camera.D)
        for u, t in zip(user.instruments, true.instruments, strict=True):
            assert u.trocar_mm == t.trocar_mm
            assert u.marker.diameter_mm == t.marker.diameter_mm  # the shaft's
            assert u.marker.band_diameter_mm is None and t.marker.band_diameter_mm is not None
            assert (u.marker.length_mm, u.marker.tip_offset_mm) == (
                t.marker.length_mm,
                t.marker.tip_offset_mm,
            )
        assert (user.pad.width_mm, user.pad.depth_mm) == (true.pad.width_mm, true.pad.depth_mm)


def test_truth_toml_holds_what_the_user_rig_lacks():
    v = draw_variant(3)
    truth = tomllib.loads(truth_toml(v, {"scenario": "box-edges", "fps": 25.0}))
    assert truth["variant"]["number"] == 3 and truth["variant"]["description"] == v.description
    assert truth["session"]["scenario"] == "box-edges"
    assert truth["camera"]["rvec"] == list(v.true_rig.camera.rvec)
    assert truth["camera"]["tvec"] == list(v.true_rig.camera.tvec)
    for t, ins in zip(truth["instruments"], v.true_rig.instruments, strict=True):
        assert t["trocar_mm"] == list(ins.trocar_mm)
        assert t["band_diameter_mm"] == ins.marker.band_diameter_mm
        assert t["shaft_diameter_mm"] == ins.marker.diameter_mm
        assert t["tape_thickness_mm"] == pytest.approx(
            (t["band_diameter_mm"] - t["shaft_diameter_mm"]) / 2, abs=1e-4
        )
    assert len(truth["lights"]) == len(v.scene.lights)
    for key in ("blur_sigma_px", "exposure_stops", "gamma", "white_balance_bgr", "noise_sigma"):
        assert key in truth["optics"]
    assert [d["kind"] for d in truth["distractors"]] == [d.kind for d in v.scene.distractors]
    assert all(len(d["centre_mm"]) == 3 and len(d["bgr"]) == 3 for d in truth["distractors"])


# ------------------------------------------------------------------------- geometry ---------------
def test_truth_corners_use_the_tape_over_the_shaft(variants):
    """Corners of a band whose tape is thick: the projection of E +- r_band n, through cv2."""
    v = max(variants, key=lambda v: max(v.tape_mm))
    assert max(v.tape_mm) > 0.2
    v = _small(v)
    r = Renderer(v.true_rig, v.scene, seed=0)
    for t in (2.0, 20.0):
        poses = _poses(v, t)
        _, truths = r.render(poses, rng=np.random.default_rng(0))
        for tr in truths:
            ref = _cv2_project(v.true_rig, _silhouette_box(v, poses, tr.name))
            ok = np.isfinite(tr.corners_px).all(axis=1)
            assert ok.all()
            assert np.abs(tr.corners_px - ref).max() < CORNER_TOL_PX
            # The shaft's radius would put them elsewhere (a test that can fail).
            j = [i.name for i in v.true_rig.instruments].index(tr.name)
            if v.tape_mm[j] > 0.2:
                r_shaft = v.true_rig.instrument(tr.name).marker.diameter_mm / 2
                shaft = _cv2_project(v.true_rig, _silhouette_box(v, poses, tr.name, r_shaft))
                assert np.abs(tr.corners_px - shaft).max() > 0.1


def _pinhole_far_trocars(variants):
    out = [v for v in variants if v.model == "pinhole" and max(v.trocar_off_axis_deg) >= 60.0]
    assert len(out) >= 4
    return out


def test_pinhole_cameras_with_trocars_far_off_axis_render_exactly(variants):
    """Trocars 60-95 degrees off a pinhole's axis, beyond where its polynomial folds back: the
    frame renders, the shaft reaches the image border, the corners are cv2's projection and the
    band is drawn in its colour."""
    beyond = 0
    for v0 in _pinhole_far_trocars(variants):
        v = _small(v0, noise=False, distractors=False)
        cam = camera_from_config(v.true_rig.camera)
        pose = pose_from_config(v.true_rig.camera)
        troc = pose.to_camera(np.array([i.trocar_mm for i in v.true_rig.instruments]))
        beyond += int((~cam.valid(troc)).sum())
        r = Renderer(v.true_rig, v.scene, seed=0)
        poses = _poses(v, 8.0)
        img, truths = r.render(poses, rng=np.random.default_rng(0))
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        for tr, ins in zip(truths, v.user_rig.instruments, strict=True):
            ref = _cv2_project(v.true_rig, _silhouette_box(v, poses, tr.name))
            assert tr.visibility == "visible"
            assert np.abs(tr.corners_px - ref).max() < CORNER_TOL_PX
            # The band's surface line that faces the camera, on the half away from the shaft
            # that comes toward the camera (which may hide the other half): tape colour.
            g = r.geometry(next(p for p in poses if p.name == tr.name))
            C = pose.centre_box
            s0, s1 = g.s_band
            toward_tip = (C - g.point(0.5 * (s0 + s1))) @ g.d > 0
            f = np.linspace(0.1, 0.45, 8) if toward_tip else np.linspace(0.55, 0.9, 8)
            E = g.point(s0 + f * (s1 - s0))
            m = (C - E) - np.outer((C - E) @ g.d, g.d)
            m /= np.linalg.norm(m, axis=1, keepdims=True)
            px = np.round(_cv2_project(v.true_rig, E + g.r_band * m)).astype(int)
            share = in_hsv_range(
                hsv[px[:, 1], px[:, 0]], ins.marker.hsv_low, ins.marker.hsv_high
            ).mean()
            assert share >= BAND_HSV_SHARE, (v0.number, tr.name, share)
            # The shaft, from the band toward its trocar, is drawn wherever it is in the image.
            axis = g.point(np.linspace(0.0, g.s_band[0] - 3 * g.r, 400))
            Xc = pose.to_camera(axis)
            ok = cam.valid(Xc)
            uv = cam.project(Xc[ok])
            inside = cam.in_image(uv, margin=3.0)
            px = np.round(uv[inside]).astype(int)
            changed = np.abs(img[px[:, 1], px[:, 0]].astype(int) - r.background[px[:, 1], px[:, 0]])
            assert len(px) > 20 and (changed.sum(axis=1) > 6).mean() > 0.97, v0.number
    assert beyond >= 4  # the case that matters: the trocar cannot be projected at all


def _edge_crossing(lin: np.ndarray, p_in: np.ndarray, p_out: np.ndarray) -> np.ndarray:
    """Where a linear-light channel crosses halfway between band and pad along p_in -> p_out."""
    ts = np.linspace(0.0, 1.0, 801)
    pts = p_in + np.outer(ts, p_out - p_in)
    val = cv2.remap(
        lin, pts[:, 0:1].astype(np.float32), pts[:, 1:2].astype(np.float32), cv2.INTER_LINEAR
    ).ravel()
    half = 0.5 * (val[0] + val[-1])
    above = val > half if val[-1] > val[0] else val < half
    i = int(np.argmax(above))
    f = (half - val[i - 1]) / (val[i] - val[i - 1])
    return pts[i - 1] + f * (pts[i] - pts[i - 1])


def _linear(img: np.ndarray, scene) -> np.ndarray:
    """Decode the renderer's tone curve and gain (clipped highlights aside)."""
    gain = 2.0**scene.exposure_stops * np.asarray(scene.white_balance, np.float32)
    return ((img.astype(np.float32) / 255.0) ** scene.gamma / gain).astype(np.float32)


def _no_shadows(scene):
    return dataclasses.replace(
        scene,
        shadow_strength=0.0,
        extra_lights=tuple(
            dataclasses.replace(li, shadow_strength=0.0) for li in scene.extra_lights
        ),
    )


def test_blurred_band_stays_where_the_truth_says(variants):
    """Blur sigma 1.2 px in linear light: blurring region by region equals blurring the whole
    frame; the band's centroid (its linear-light difference from the empty pad, which blur
    cannot move) is the sharp band's; and both bands' side edges cross 50 % on the truth's
    silhouette lines."""
    v0 = next(v for v in variants if v.number == 12)
    sharp_v = _small(v0, size=(960, 540), noise=False, blur=0.0, distractors=False)
    sharp_v = dataclasses.replace(sharp_v, scene=_no_shadows(sharp_v.scene))
    blur_v = dataclasses.replace(
        sharp_v, scene=dataclasses.replace(sharp_v.scene, blur_sigma_px=1.2)
    )
    pose = [
        InstrumentPose("left", np.array([-25.0, 5.0, 12.0])),
        InstrumentPose("right", np.array([30.0, -5.0, 20.0])),
    ]
    rs = Renderer(sharp_v.true_rig, sharp_v.scene, seed=0)
    rb = Renderer(blur_v.true_rig, blur_v.scene, seed=0)
    sharp, truths = rs.render(pose)
    blurred, _ = rb.render(pose)
    lin, lin_b = _linear(sharp, sharp_v.scene), _linear(blurred, blur_v.scene)
    # The per-box composite is the whole frame blurred in linear light, then encoded.
    again = rb.encode(cv2.GaussianBlur(lin, (2 * rb._blur_r + 1,) * 2, 1.2))
    assert np.abs(again.astype(int) - blurred.astype(int)).max() <= BLUR_COMPOSITE_LEVELS
    empty = _linear(rs.background, sharp_v.scene), _linear(rb.background, blur_v.scene)
    for j, tr in enumerate(truths):
        band = _linear(np.uint8([[blur_v.scene.band_bgr[j]]]), blur_v.scene)[0, 0]
        pad = _linear(np.uint8([[blur_v.scene.pad_bgr]]), blur_v.scene)[0, 0]
        w = band - pad  # the band's colour direction against the pad
        c = tr.corners_px.mean(axis=0)
        L = 2.0 * np.ptp(tr.corners_px, axis=0).max()
        x0, y0 = (int(v) for v in c - L)
        x1, y1 = (int(v) for v in c + L)
        # Only the band: the rendered band's own pixels (tape colour), grown by the blur.
        hsv = cv2.cvtColor(sharp, cv2.COLOR_BGR2HSV)
        m = v0.user_rig.instruments[j].marker
        own = in_hsv_range(hsv, m.hsv_low, m.hsv_high).astype(np.uint8)
        own = cv2.dilate(own, np.ones((11, 11), np.uint8))[y0:y1, x0:x1].astype(bool)
        cents = []
        for img, bg in zip((lin, lin_b), empty, strict=True):
            mass = ((img - bg)[y0:y1, x0:x1] @ w) * own
            yy, xx = np.mgrid[y0:y1, x0:x1]
            cents.append(np.array([(mass * xx).sum(), (mass * yy).sum()]) / mass.sum())
        assert np.linalg.norm(cents[0] - cents[1]) < 0.05, tr.name
        P = _silhouette_box(blur_v, pose, tr.name)
        channel = int(np.argmax(np.abs(w)))
        for a, b, oa, ob in ((0, 3, 1, 2), (1, 2, 0, 3)):  # each side line at mid-band
            mid = _cv2_project(blur_v.true_rig, 0.5 * (P[a] + P[b]))[0]
            other = _cv2_project(blur_v.true_rig, 0.5 * (P[oa] + P[ob]))[0]
            width = np.linalg.norm(mid - other)
            normal = (mid - other) / width
            for img in (lin, lin_b):
                crossing = _edge_crossing(
                    np.ascontiguousarray(img[..., channel]),
                    mid - 0.45 * width * normal,
                    mid + 5.0 * normal,
                )
                assert abs(float((crossing - mid) @ normal)) < EDGE_TOL_PX, (tr.name, a)


def test_encoding_follows_exposure_gamma_and_white_balance():
    v = draw_variant(0)
    r = Renderer(_small(v, size=(64, 48)).true_rig, v.scene, seed=0)
    lin = np.full((1, 3), 0.2, np.float32)
    gain = 2.0**v.scene.exposure_stops * np.asarray(v.scene.white_balance)
    expect = np.clip(0.2 * gain, 0, 1) ** (1 / v.scene.gamma) * 255
    assert np.abs(r.encode(lin)[0].astype(float) - expect).max() <= 255 / _LUT_SIZE * 8 + 0.5


# ------------------------------------------------------------------------- distractors ------------
def test_distractors_stand_on_the_pad_in_the_bands_colors(variants):
    v0 = next(v for v in variants if v.has_distractors and v.model == "fisheye")
    v = _small(v0, size=(640, 360), noise=False)
    r = Renderer(v.true_rig, v.scene, seed=0)
    hsv = cv2.cvtColor(r.background, cv2.COLOR_BGR2HSV)
    cam, pose = r.cam, r.pose
    hx, hy = v.true_rig.pad.width_mm / 2, v.true_rig.pad.depth_mm / 2
    kinds = []
    for dsc in v.scene.distractors:
        kinds.append(dsc.kind)
        cx, cy = dsc.centre_mm
        assert abs(cx) + dsc.radius_mm < hx and abs(cy) + dsc.radius_mm < hy  # on the pad
        assert abs(cx) / hx > 0.45 and abs(cy) / hy > 0.45  # near a corner
        marker = v.user_rig.instrument(dsc.like).marker
        mid = (dsc.radius_mm + dsc.inner_radius_mm) / 2 if dsc.kind == "ring" else 0.0
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        top = np.stack(
            [cx + mid * np.cos(ang), cy + mid * np.sin(ang), np.full(16, dsc.height_mm)], 1
        )
        px = np.round(cam.project_box(top, pose)).astype(int)
        share = in_hsv_range(hsv[px[:, 1], px[:, 0]], marker.hsv_low, marker.hsv_high).mean()
        assert share >= 0.75, (dsc.kind, dsc.like, share)
    assert sorted(kinds) == ["peg", "peg", "ring", "ring"]
    # The override: the same variant without them, or another one with them.
    bare = draw_variant(v0.number, distractors=False)
    assert not bare.has_distractors
    assert dataclasses.replace(bare, scene=v0.scene, description=v0.description) == v0
    plain = next(v for v in variants if not v.has_distractors)
    assert len(draw_variant(plain.number, distractors=True).scene.distractors) == 4


def test_a_band_behind_a_peg_is_partly_hidden(variants):
    """The truth counts a distractor between the camera and a band as hiding it: a tall peg
    stood on the sight line to the left band's centre."""
    v = _small(variants[0], noise=False)
    r0 = Renderer(v.true_rig, v.scene, seed=0)
    poses = _poses(v, 10.0)
    g = r0.geometry(poses[0])
    B = g.point(0.5 * sum(g.s_band))
    Q = B + 0.3 * (r0.C - B)  # on the sight line, toward the camera
    peg = Distractor("peg", (float(Q[0]), float(Q[1])), 2.0, float(Q[2]) + 15.0, (40, 200, 40))
    scene = dataclasses.replace(v.scene, distractors=(peg,))
    _, truths = Renderer(v.true_rig, scene, seed=0).render(poses, rng=np.random.default_rng(0))
    _, free = r0.render(poses, rng=np.random.default_rng(0))
    left = truths[0]
    assert free[0].visibility == "visible" and left.full_px == pytest.approx(free[0].full_px)
    assert left.shown_px < 0.9 * left.full_px
    assert left.visibility in ("partial", "occluded")


# ------------------------------------------------------------------------- the command ------------
def test_synth_variant_end_to_end(tmp_path, capsys):
    out = tmp_path / "v3"
    assert cli("synth", "--variant", 3, "--seconds", 0.2, "--no-preview", "--out", out) == 0
    assert "variant 3:" in capsys.readouterr().out
    for name in ("video.avi", "rig.toml", "truth.csv", "robot.csv", "truth.toml"):
        assert (out / name).stat().st_size > 0, name
    v = draw_variant(3)
    user = (out / "rig.toml").read_text()
    assert parse_rig(user) == dataclasses.replace(v.user_rig, source="rig.toml")
    truth = tomllib.loads((out / "truth.toml").read_text())
    assert truth["session"]["frames"] == 5 and truth["session"]["jpeg_quality"] == v.jpeg_quality
    cap = cv2.VideoCapture(str(out / "video.avi"))
    ok, frame = cap.read()
    assert ok and frame.shape == (1080, 1920, 3)
    from lapsight.formats import read_truth

    rows = read_truth(out / "truth.csv")
    assert len(rows) == 10 and set(rows.visibility) <= {"visible", "partial"}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--resolution", "640x480"], "--resolution cannot be used with --variant"),
        (["--jpeg-quality", "90"], "--jpeg-quality cannot be used with --variant"),
        (["--seed", "4"], "--seed cannot be used with --variant"),
    ],
)
def test_variant_conflicts_say_what_to_do(tmp_path, capsys, extra, message):
    assert cli("synth", "--variant", 2, *extra, "--out", tmp_path / "x") == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_distractor_flag_needs_a_variant(tmp_path, capsys):
    assert cli("synth", "--distractors", "--out", tmp_path / "x") == 2
    assert "go with --variant" in capsys.readouterr().err


def test_list_variants_prints_the_table(capsys):
    assert cli("synth", "--list-variants") == 0
    out = capsys.readouterr().out
    for n in range(BENCHMARK_VARIANTS):
        assert f" {n} " in out
    assert "fisheye" in out and "pinhole" in out and "1920x1080" in out and "pegs" in out
