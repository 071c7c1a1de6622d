"""The synthetic renderer is exact by construction: its geometry against cv2, its colours against
the rig's HSV ranges, and its truth against what it draws."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lapsight.colors import in_hsv_range
from lapsight.synthetic.render import InstrumentPose, ThreadWrap

PROJECTION_TOL_PX = 0.05  # renderer's projection vs cv2.fisheye.projectPoints
EDGE_TOL_PX = 0.3  # where the rendered band edge crosses 50 %, vs its cv2 projection
BAND_HSV_SHARE = 0.97  # share of the band's inner pixels inside the rig's HSV range
PAD_HSV_SHARE = 0.99

POSES = [
    [
        InstrumentPose("left", np.array([-30.0, 0.0, 10.0]), 0.2, 0.3),
        InstrumentPose("right", np.array([35.0, 10.0, 20.0]), 0.1, 1.0),
    ],
    [
        InstrumentPose("left", np.array([-5.0, 25.0, 3.0]), 0.0, -0.5),
        InstrumentPose("right", np.array([55.0, -20.0, 40.0]), 0.3, 2.0),
    ],
]


def _silhouette_points(rig, pose, name: str) -> np.ndarray:
    """The band's four outline corners in the box frame, computed here independently."""
    ins = rig.instrument(name)
    tip = next(p.tip_mm for p in pose if p.name == name)
    T = np.asarray(ins.trocar_mm)
    d = (tip - T) / np.linalg.norm(tip - T)
    R, _ = cv2.Rodrigues(np.array(rig.camera.rvec))
    C = -R.T @ np.array(rig.camera.tvec)
    r = ins.marker.diameter_mm / 2
    E_d = tip - ins.marker.tip_offset_mm * d
    E_p = E_d - ins.marker.length_mm * d
    out = []
    for E, signs in ((E_d, (1, -1)), (E_p, (-1, 1))):
        n = np.cross(d, E - C)
        n /= np.linalg.norm(n)
        out += [E + s * r * n for s in signs]
    return np.array(out)


def _cv2_project(rig, X: np.ndarray) -> np.ndarray:
    cam = rig.camera
    uv, _ = cv2.fisheye.projectPoints(
        X.reshape(-1, 1, 3),
        np.array(cam.rvec),
        np.array(cam.tvec),
        np.array(cam.K),
        np.array(cam.D),
    )
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("k", range(len(POSES)))
def test_truth_corners_match_cv2_projection(renderer, small_rig, k):
    _, truths = renderer.render(POSES[k], rng=np.random.default_rng(0))
    for tr in truths:
        ref = _cv2_project(small_rig, _silhouette_points(small_rig, POSES[k], tr.name))
        assert np.isfinite(tr.corners_px).all()
        assert np.abs(tr.corners_px - ref).max() < PROJECTION_TOL_PX


def _band_edge_crossing(img: np.ndarray, p_in: np.ndarray, p_out: np.ndarray) -> np.ndarray:
    """Where the red channel crosses halfway between band and pad along p_in -> p_out (px)."""
    ts = np.linspace(0.0, 1.0, 401)
    pts = p_in + np.outer(ts, p_out - p_in)
    red = cv2.remap(
        img[..., 2].astype(np.float32),
        pts[:, 0:1].astype(np.float32),
        pts[:, 1:2].astype(np.float32),
        cv2.INTER_LINEAR,
    ).ravel()
    half = 0.5 * (red[0] + red[-1])
    i = int(np.argmax(red > half))
    f = (half - red[i - 1]) / (red[i] - red[i - 1])
    return pts[i - 1] + f * (pts[i] - pts[i - 1])


def test_rendered_band_edge_is_where_cv2_projects_it(clean_renderer, small_rig):
    """The anti-aliased silhouette of the band lies on the cv2 projection of the cylinder's
    silhouette line, to a fraction of a pixel (noise and shadows off)."""
    pose = [
        InstrumentPose("left", np.array([-20.0, 5.0, 8.0])),
        InstrumentPose("right", np.array([45.0, 0.0, 20.0])),
    ]
    img, _ = clean_renderer.render(pose, rng=np.random.default_rng(0))
    P = _silhouette_points(small_rig, pose, "left")
    # Midpoints of each silhouette line in 3D project onto the edge (a straight 3D line).
    for a, b in ((0, 3), (1, 2)):
        mid3 = 0.5 * (P[a] + P[b])
        other = 0.5 * (P[{0: 1, 1: 0}[a]] + P[{3: 2, 2: 3}[b]])
        m, o = _cv2_project(small_rig, np.array([mid3, other]))
        normal = (m - o) / np.linalg.norm(m - o)
        crossing = _band_edge_crossing(img, m - 2.0 * normal, m + 2.5 * normal)
        assert abs(float((crossing - m) @ normal)) < EDGE_TOL_PX


@pytest.mark.parametrize("k", range(len(POSES)))
def test_band_pixels_have_the_band_color(renderer, small_rig, k):
    img, truths = renderer.render(POSES[k], rng=np.random.default_rng(1))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    for tr in truths:
        quad = np.zeros(img.shape[:2], np.uint8)
        cv2.fillConvexPoly(quad, np.round(tr.corners_px).astype(np.int32), 1)
        inner = cv2.erode(quad, np.ones((3, 3), np.uint8)).astype(bool)
        assert inner.sum() > 20
        m = small_rig.instrument(tr.name).marker
        share = in_hsv_range(hsv[inner], m.hsv_low, m.hsv_high).mean()
        assert share >= BAND_HSV_SHARE, (tr.name, share)
        other = next(i for i in small_rig.instruments if i.name != tr.name).marker
        assert in_hsv_range(hsv[inner], other.hsv_low, other.hsv_high).mean() < 0.01


def test_pad_pixels_have_the_pad_color(renderer, small_rig):
    bg = renderer.background
    hsv = cv2.cvtColor(bg, cv2.COLOR_BGR2HSV)
    pad = small_rig.pad
    corners = np.array([[x, y, 0.0] for x, y in ((-70, -50), (70, -50), (70, 50), (-70, 50))])
    poly = np.round(renderer.cam.project_box(corners, renderer.pose)).astype(np.int32)
    mask = np.zeros(bg.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, poly, 1)
    share = in_hsv_range(hsv[mask.astype(bool)], pad.hsv_low, pad.hsv_high).mean()
    assert share >= PAD_HSV_SHARE


@pytest.mark.parametrize("k", range(len(POSES)))
def test_truth_corners_lie_on_the_band_outline(renderer, small_rig, k):
    """40 % of the way from each corner to the band's centre is band; 2 px outside, away from
    the centre, is not."""
    img, truths = renderer.render(POSES[k], rng=np.random.default_rng(2))

    def hsv_at(p: np.ndarray) -> np.ndarray:  # bilinear: the band is only ~4 px wide here
        x = np.float32([[p[0]]])
        y = np.float32([[p[1]]])
        bgr = cv2.remap(img, x, y, cv2.INTER_LINEAR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)[0, 0]

    for tr in truths:
        m = small_rig.instrument(tr.name).marker
        centre = tr.corners_px.mean(axis=0)
        for c in tr.corners_px:
            u = (centre - c) / np.linalg.norm(centre - c)
            assert in_hsv_range(hsv_at(c + 0.4 * (centre - c)), m.hsv_low, m.hsv_high)
            assert not in_hsv_range(hsv_at(c - 2.0 * u), m.hsv_low, m.hsv_high)


@pytest.mark.parametrize("k", range(len(POSES)))
def test_truth_outline_is_a_cylinder_about_the_trocar_tip_line(renderer, small_rig, k):
    """From the truth alone: each silhouette line (c0-c3, c1-c2) back-projects to a plane through
    the camera centre tangent to a cylinder of the shaft's radius whose axis passes through both
    the trocar and the tip, so the tip lies on the line through its trocar."""
    _, truths = renderer.render(POSES[k], rng=np.random.default_rng(0))
    cam, pose = renderer.cam, renderer.pose
    for tr in truths:
        ins = small_rig.instrument(tr.name)
        r = ins.marker.diameter_mm / 2
        for a, b in ((0, 3), (1, 2)):
            rays = cam.unproject(tr.corners_px[[a, b]]) @ pose.R  # box-frame directions
            n = np.cross(rays[0], rays[1])
            n /= np.linalg.norm(n)
            for X in (np.asarray(ins.trocar_mm), tr.tip_mm):
                assert abs(abs(float((X - pose.centre_box) @ n)) - r) < 0.05


def test_visibility_follows_what_hides_the_band(renderer, small_rig):
    base = POSES[0]
    _, t_free = renderer.render(base, rng=np.random.default_rng(0))
    assert [t.visibility for t in t_free] == ["visible", "visible"]
    # A thread wound over the left band hides part of it.
    _, t_thread = renderer.render(
        base, ThreadWrap("left", span_mm=6.0, turns=2.5), np.random.default_rng(0)
    )
    left = t_thread[0]
    assert left.visibility == "partial" and 0.5 < left.shown_px / left.full_px < 0.995
    # The right instrument pulled back to 40 mm inside its trocar: its band leaves the view.
    T = np.asarray(small_rig.instrument("right").trocar_mm)
    tip = base[1].tip_mm
    out = [base[0], InstrumentPose("right", T + 40.0 * (tip - T) / np.linalg.norm(tip - T))]
    _, t_out = renderer.render(out, rng=np.random.default_rng(0))
    assert t_out[1].visibility == "out_of_view" and t_out[1].full_px == 0
    assert np.isnan(t_out[1].corners_px).all()


def test_same_seed_same_pixels(small_rig):
    from lapsight.synthetic.render import Renderer

    a = Renderer(small_rig, seed=5).render(POSES[0], rng=np.random.default_rng(9))[0]
    b = Renderer(small_rig, seed=5).render(POSES[0], rng=np.random.default_rng(9))[0]
    c = Renderer(small_rig, seed=6).render(POSES[0], rng=np.random.default_rng(9))[0]
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_motion_blur_smears_a_moving_band(clean_renderer):
    still = [
        InstrumentPose("left", np.array([-20.0, 0.0, 8.0])),
        InstrumentPose("right", np.array([40.0, 0.0, 20.0])),
    ]
    moving = [
        [InstrumentPose("left", np.array([-20.0 + dx, 0.0, 8.0])), still[1]]
        for dx in np.linspace(-3, 3, 5)
    ]
    sharp, _ = clean_renderer.render(still, rng=np.random.default_rng(0))
    blurred, truths = clean_renderer.render(still, rng=np.random.default_rng(0), blur_poses=moving)
    diff = np.abs(sharp.astype(int) - blurred.astype(int)).sum(axis=2)
    assert diff.max() > 30  # edges of the moving band changed
    assert truths[0].visibility == "visible"


def test_a_thick_band_seen_near_end_on_is_drawn_to_its_far_rim():
    """Each instrument part is ray-cast only inside its projected outline. Seen at psi from its
    axis, an end circle bulges r cos psi past its centre along the image axis, more than the
    silhouette lines' extension r sin psi when the band is seen within ~35 degrees of end-on:
    the outline must enclose the end circles themselves. A 10 mm shaft with 0.25 mm of tape,
    seen 30 degrees from its axis: just inside the far rim, every point is the band's colour
    (before, a crescent there showed the dark shaft behind it)."""
    import dataclasses

    from lapsight.synthetic.render import Renderer
    from lapsight.synthetic.scene import SceneConfig, default_rig

    base = default_rig(1280, 720)  # (at 320x240 the outline's margin alone covers the bulge)
    R, _ = cv2.Rodrigues(np.array(base.camera.rvec))
    C = -R.T @ np.array(base.camera.tvec)
    tip = np.array([-20.0, 10.0, 10.0])
    band_mid = tip - 25.0 * np.array([0.0, 0.0, -1.0])  # about where the band will be
    view = (band_mid - C) / np.linalg.norm(band_mid - C)  # camera -> band
    side = np.cross(view, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    d = np.cos(np.radians(30.0)) * view + np.sin(np.radians(30.0)) * side  # trocar -> tip
    trocar = tip - 170.0 * d
    ins = base.instruments[0]
    marker = dataclasses.replace(
        ins.marker, diameter_mm=10.0, band_diameter_mm=10.5, length_mm=25.0, tip_offset_mm=15.0
    )
    thick = dataclasses.replace(ins, trocar_mm=tuple(trocar), marker=marker)
    rig = dataclasses.replace(base, instruments=(thick, *base.instruments[1:]))
    r = Renderer(rig, SceneConfig(noise_sigma=0.0, shadow_strength=0.0), seed=0)
    far = 0.0 if ins.name == "left" else 40.0
    poses = [InstrumentPose(ins.name, tip)] + [
        InstrumentPose(i.name, np.array([55.0 + far, -20.0, 40.0])) for i in rig.instruments[1:]
    ]
    img, _ = r.render(poses, rng=np.random.default_rng(0))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    E = tip - 15.0 * d  # the distal end circle's centre
    to_cam = C - E
    m = to_cam - (to_cam @ d) * d
    m /= np.linalg.norm(m)
    n = np.cross(d, m)
    psi = np.degrees(np.arccos(abs(float(d @ (E - C))) / np.linalg.norm(E - C)))
    assert 25.0 < psi < 35.0, psi  # the case: seen ~30 degrees from its axis
    inside = []
    for phi in np.radians(np.linspace(-45.0, 45.0, 7)):
        rim = E + 5.25 * (np.cos(phi) * m + np.sin(phi) * n)
        uv = _cv2_project(rig, np.array([rim, rim - 1.0 * d]))
        step = uv[1] - uv[0]
        q = uv[0] + step / np.linalg.norm(step) * 1.5  # 1.5 px inside the rim
        x, y = (int(v) for v in np.round(q))
        inside.append(in_hsv_range(hsv[y : y + 1, x : x + 1].reshape(-1, 3),
                                   marker.hsv_low, marker.hsv_high)[0])  # fmt: skip
    assert all(inside), inside
