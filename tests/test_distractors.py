"""Things of the band's colour that are not the band: FLS pegs and rings on the pad, a long
shaft of the band's colour. Painted into rendered frames in the band's exact colour
(tests/distractors.py), they must neither move the band's corners nor be called the band
(docs/tracking.md, "Things of the band's colour that are not the band")."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lapsight.detection.candidates import explains_corners, on_its_shaft, select
from lapsight.detection.color import BandColor
from lapsight.synthetic import scenarios
from lapsight.synthetic.render import InstrumentPose, Renderer
from lapsight.synthetic.scene import default_rig
from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerTracker
from tests.distractors import (
    band_bgr,
    paint_pegs_and_rings,
    paint_shaft,
    shaft_beside,
)

CORNER_MAX_PX = 1.0  # the band's corners beside distractors, against the renderer's truth
SAME_PX = 0.05  # ... and against the same frame without them
FPS = 25.0
SIZE = (640, 480)


# ----------------------------------------------------------------------------- fixtures -------
@pytest.fixture(scope="module")
def rig():
    return default_rig(*SIZE)


@pytest.fixture(scope="module")
def renderer(rig):
    return Renderer(rig, seed=0)


def _frames(renderer, rig, times, hide=(), paint=None):
    """Rendered frames (with the instruments in ``hide`` left out) and their truths."""
    scen = scenarios.build("box-edges", rig, seed=0)
    rng = np.random.default_rng(7)
    out = []
    for t in times:
        poses = [p for p in scen.poses_at(t) if p.name not in hide]
        img, truths = renderer.render(poses, None, rng)
        out.append((t, img, {tr.name: tr for tr in truths}))
    return out


TIMES = [1.0 + k / FPS for k in range(8)]


# ----------------------------------------------------------------------- tracker, end to end --
def _line_distance(points: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> float:
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    return float(np.abs((points - p0) @ np.array([-d[1], d[0]])).min())


def test_bands_are_found_beside_pegs_rings_and_shafts(renderer, rig):
    """A peg and a ring of each band's colour at each pad corner, and a long shaft of each band's
    colour not toward its trocar: first well away from the band (the workspace searches at
    start-up see it whole), then just clear of it (7 px), inside the region the tracker
    thresholds for the band. In every
    frame every band is detected with the corners it has without them, within CORNER_MAX_PX of
    the truth."""
    clean = _frames(renderer, rig, TIMES)
    probe = MarkerTracker(rig)
    W, H = SIZE
    far = {"left": ((0.0, 0.1 * H), (W, 0.35 * H)), "right": ((0.0, 0.9 * H), (W, 0.95 * H))}
    painted = []
    for k, (t, img, truths) in enumerate(clean):
        img = img.copy()
        paint_pegs_and_rings(img, rig, renderer.cam, renderer.pose)
        for tr in probe.trackers:
            corners = truths[tr.name].corners_px
            width = 1.1 * np.linalg.norm(corners[0] - corners[1])
            if k < 3:
                p0, p1 = (np.array(p) for p in far[tr.name])
                assert _line_distance(corners, p0, p1) > 40.0  # the set-up
            else:
                toward = tr.toward_trocar(corners.mean(axis=0))
                p0, p1 = shaft_beside(corners, toward, width, SIZE)
            paint_shaft(img, p0, p1, width, band_bgr(rig, tr.name))
        painted.append((t, img, truths))
    runs = {}
    for key, frames in (("clean", clean), ("painted", painted)):
        tracker = MarkerTracker(rig)
        runs[key] = [{o.instrument: o for o in tracker(img, t)} for t, img, _ in frames]
    for k, (_t, _img, truths) in enumerate(clean):
        for name, tr in truths.items():
            ob, ref = runs["painted"][k][name], runs["clean"][k][name]
            assert tr.visibility == "visible" and ref.status == DETECTED  # the set-up
            assert ob.status == DETECTED, (k, name, ob.status, ob.search)
            err = np.linalg.norm(ob.corners_px - tr.corners_px, axis=1)
            assert err.max() < CORNER_MAX_PX, (k, name, err)
            assert np.abs(ob.corners_px - ref.corners_px).max() < SAME_PX, (k, name)
            if k >= 3:
                assert ob.others >= 1, (k, name)  # the shaft was in the band's window


def test_distractors_alone_are_never_detected(renderer, rig):
    """Pegs, rings and a long shaft of the left band's colour with no left instrument in the box:
    the workspace searches at start-up and the full-frame searches after them find nothing."""
    frames = _frames(renderer, rig, TIMES, hide=("left",))
    tracker = MarkerTracker(rig)
    W, H = SIZE
    for t, img, truths in frames:
        img = img.copy()
        paint_pegs_and_rings(img, rig, renderer.cam, renderer.pose)
        paint_shaft(img, (0.2 * W, 0.15 * H), (0.95 * W, 0.55 * H), 9.0, band_bgr(rig, "left"))
        obs = {o.instrument: o for o in tracker(img, t)}
        assert obs["left"].status == LOST, (t, obs["left"].search)
        assert obs["right"].status == DETECTED and "left" not in truths


def test_a_band_gone_is_not_replaced_by_a_shaft_of_its_color(renderer, rig):
    """The band is tracked, then its instrument is gone and a shaft of its colour lies across
    where it was, 60 degrees off the direction toward its trocar (issue 12: a green shaft taken
    for the green band): the tracker predicts, then, after max_predict_s, reports it lost, and
    never calls the shaft the band."""
    seen = _frames(renderer, rig, TIMES[:3])
    tracker = MarkerTracker(rig)
    for t, img, _truths in seen:
        assert {o.instrument: o.status for o in tracker(img, t)}["right"] == DETECTED
    right = tracker.trackers[1]
    c = right.last.mean(axis=0)
    d = np.array([[0.5, -0.866], [0.866, 0.5]]) @ right.toward_trocar(c)
    t_last = seen[-1][0]
    ((_, img, _),) = _frames(renderer, rig, [t_last + 1 / FPS], hide=("right",))
    paint_pegs_and_rings(img, rig, renderer.cam, renderer.pose)
    paint_shaft(img, c - 2000 * d, c + 2000 * d, 10.0, band_bgr(rig, "right"))
    n = int(tracker.cfg.max_predict_s * FPS) + 3
    statuses = [
        {o.instrument: o.status for o in tracker(img, t_last + k / FPS)}["right"]
        for k in range(1, n + 1)
    ]
    assert DETECTED not in statuses, statuses
    assert statuses[0] == PREDICTED and statuses[-1] == LOST, statuses


# ------------------------------------------------------------------- the rule, blob by blob ---
@pytest.fixture(scope="module")
def band(renderer, rig):
    """The right band at one pose: its truth corners and its tracker (with the envelope)."""
    tracker = MarkerTracker(rig)
    tr = tracker.trackers[1]
    g = renderer.geometry(InstrumentPose("right", np.array([30.0, 10.0, 15.0])))
    return renderer.corners(g), tr


def _blob(shape, corners, scale_across=1.0, scale_along=1.0, turn_deg=0.0):
    """A band-shaped mask: the quadrilateral of ``corners`` scaled across and along its axis and
    turned about its centre."""
    c = corners.mean(axis=0)
    u = corners[:2].mean(axis=0) - corners[2:].mean(axis=0)
    u /= np.linalg.norm(u)
    n = np.array([-u[1], u[0]])
    q = corners - c
    q = np.outer(q @ u * scale_along, u) + np.outer(q @ n * scale_across, n)
    a = np.radians(turn_deg)
    q = q @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(c + q).astype(np.int32)], 255)
    return m, c + q


@pytest.mark.parametrize(
    "what, across, along, turn, hole, hull_ok, corners_ok",
    [
        ("the band", 1.0, 1.0, 0.0, 0.0, True, True),
        ("the band, 12 % thicker tape", 1.12, 1.0, 0.0, 0.0, True, True),
        ("a shaft: three times as long", 1.0, 3.0, 0.0, 0.0, False, False),
        ("turned 30 degrees off the trocar", 1.0, 1.0, 30.0, 0.0, False, False),
        ("round, as wide as long", 3.5, 1.0, 0.0, 0.0, False, False),
        ("the band with a ring's hole", 1.0, 1.0, 0.0, 0.6, False, True),
        # The hull's judgement allows for JPEG's spread colour (up to 7 px wider): only the
        # measured corners show this one's width.
        ("a peg: 1.5 times as wide", 1.5, 1.0, 0.0, 0.0, True, False),
    ],
)
def test_which_blobs_a_band_about_its_trocar_explains(
    band, what, across, along, turn, hole, hull_ok, corners_ok
):
    """The two judgements of docs/tracking.md on blobs made from the band's own outline: the
    colour mask's hull (select) and the measured corners (explains_corners)."""
    corners, tr = band
    mask, quad = _blob((SIZE[1], SIZE[0]), corners, across, along, turn)
    if hole:
        c = quad.mean(axis=0)
        cv2.fillPoly(mask, [np.round(c + hole * (quad - c)).astype(np.int32)], 0)
    found = select(
        mask, 8.0, (0, 0), 1.0, tr.envelope, tr.band_shape, tr._toward_fast, image_size=SIZE
    )
    # (A band but for its width is offered too, flagged, when nothing else is there.)
    assert any(not c.width_only for c in found) == hull_ok, what
    # ``quad`` keeps docs/formats.md's corner order, as measured corners have it.
    ok = explains_corners(quad, tr.envelope, tr.band_shape, tr._toward_fast, False)
    assert ok == corners_ok, what


def test_a_trocar_known_roughly_loosens_the_axis_judgement(band, rig):
    """A band turned off the direction toward its trocar, as a trocar guessed 15-20 mm off
    makes it look (``calibrate trocars`` starts from such a rig). Its measured corners turned
    11 degrees and its colour mask's hull 16 degrees (the hull's tolerance is the wider) are
    refused with the trocar taken as known, and taken as the band with ``trocar_slack_deg`` 8;
    turned 30 degrees, refused either way."""
    import dataclasses

    from lapsight.tracking.tracker import TrackerConfig

    corners, tr = band
    rough = MarkerTracker(rig, dataclasses.replace(TrackerConfig(), trocar_slack_deg=8.0))
    loose = rough.trackers[1]
    assert loose.envelope is not None and loose.envelope.axis_slack_deg == 8.0
    for turn, judge, expect in ((11.0, "corners", True), (16.0, "hull", True),
                                (30.0, "corners", False), (30.0, "hull", False)):  # fmt: skip
        mask, quad = _blob((SIZE[1], SIZE[0]), corners, 1.0, 1.0, turn)
        for t, want in ((tr, False), (loose, expect)):
            if judge == "hull":
                found = select(
                    mask, 8.0, (0, 0), 1.0, t.envelope, t.band_shape, t._toward_fast,
                    image_size=SIZE,
                )  # fmt: skip
                ok = any(not c.width_only for c in found)
            else:
                ok = explains_corners(quad, t.envelope, t.band_shape, t._toward_fast, False)
            assert ok == want, (turn, judge, t.envelope.axis_slack_deg)


@pytest.mark.parametrize(
    "what, along, hole, hull_ok, corners_ok",
    [
        ("the band", 1.0, 0.0, True, True),
        # Side on, a band's hull is (l + d) / d times as long as wide, JPEG's spread allowed for;
        # its measured corners, l / d.
        ("a shaft: three times as long", 3.0, 0.0, True, False),
        ("a shaft: five times as long", 5.0, 0.0, False, False),
        ("a ring", 1.0, 0.6, False, None),
    ],
)
def test_without_a_camera_pose_only_the_shape_is_judged(
    band, what, along, hole, hull_ok, corners_ok
):
    """No pose, no envelope: a blob longer than the band can look side on, or with a hole, is
    still not the band."""
    corners, tr = band
    mask, quad = _blob((SIZE[1], SIZE[0]), corners, 1.0, along)
    if hole:
        c = quad.mean(axis=0)
        cv2.fillPoly(mask, [np.round(c + hole * (quad - c)).astype(np.int32)], 0)
    found = select(mask, 8.0, (0, 0), 1.0, None, tr.band_shape, tr._toward_fast, image_size=SIZE)
    # (A band but for its width is offered too, flagged, when nothing else is there.)
    assert any(not c.width_only for c in found) == hull_ok, what
    if corners_ok is not None:
        ok = explains_corners(quad, None, tr.band_shape, tr._toward_fast, False)
        assert ok == corners_ok, what


def test_a_bands_shaft_runs_on_beyond_it_a_pegs_pad_does_not(renderer, rig):
    """Beyond a band's proximal end its shaft runs on to the trocar; beyond the same outline
    moved onto the bare pad (where a peg or a ring would stand) lies the pad."""
    ((_t, img, truths),) = _frames(renderer, rig, TIMES[:1])
    pad = BandColor.from_hsv(*rig.pad.hsv_range)
    centre = renderer.cam.project_box(np.array([[0.0, 30.0, 0.0]]), renderer.pose)[0]
    for tr in truths.values():
        c = tr.corners_px
        assert on_its_shaft(img, c, pad), tr.name
        assert not on_its_shaft(img, c - c.mean(axis=0) + centre, pad), tr.name


# ------------------------------------------------------ a band joined to something beside it --
def _beside(corners: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A strip ``share`` of the band's width wide along its whole length, against one of its
    sides (the ends' midpoints moved across by half the band's and half the strip's width)."""
    dm, pm = 0.5 * (corners[0] + corners[1]), 0.5 * (corners[2] + corners[3])
    w = 0.5 * (np.linalg.norm(corners[0] - corners[1]) + np.linalg.norm(corners[3] - corners[2]))
    a = (dm - pm) / np.linalg.norm(dm - pm)
    n = np.array([-a[1], a[0]])
    off = n * (0.5 * w + 0.5 * share * w - 0.5)  # overlapping the side by half a pixel
    return dm + off, pm + off, share * w


def test_a_band_joined_to_a_strip_of_its_colour_is_not_taken_for_the_band_partly_hidden(
    renderer, rig, monkeypatch
):
    """The band tracked, then a strip of its colour half its width against its side (variant 18
    of bench robustness: a peg beside the band, one blob 32 % wider; the tracker here has no 3D
    and allows the tape 30 %): the blob is no
    band about its trocar, and on the predicted band it is not the band partly hidden either
    (that looks shorter or narrower, never wider): the band is predicted, not detected 30 %
    wide. Without that rule (``Prediction.hides`` always true), the blob is taken, its corners
    several px off: the case is real."""
    from lapsight.detection import candidates

    frames = _frames(renderer, rig, TIMES)

    def run():
        tracker = MarkerTracker(rig)
        out = []
        for k, (t, img, truths) in enumerate(frames):
            if k >= 4:
                img = img.copy()
                p0, p1, w = _beside(truths["left"].corners_px, 0.5)
                paint_shaft(img, p0, p1, w, band_bgr(rig, "left"))
            out.append({o.instrument: o for o in tracker(img, t)}["left"])
        return out

    runs = {"rule": run()}
    monkeypatch.setattr(candidates.Prediction, "hides", lambda self, c: True)
    runs["without"] = run()
    for k, (_t, _img, truths) in enumerate(frames):
        true = truths["left"].corners_px
        for key, obs in runs.items():
            ob = obs[k]
            if k < 4:
                assert ob.status == DETECTED, (key, k)
                continue
            err = np.linalg.norm(ob.corners_px - true, axis=1).max()
            if key == "rule":
                assert ob.status == PREDICTED or err < CORNER_MAX_PX, (k, ob.status, err)
    taken = [
        np.linalg.norm(ob.corners_px - truths["left"].corners_px, axis=1).max()
        for ob, (_t, _i, truths) in zip(runs["without"][4:], frames[4:], strict=True)
        if ob.status == DETECTED
    ]
    assert taken and max(taken) > 3.0, taken
    assert any(ob.status == PREDICTED for ob in runs["rule"][4:])


def test_a_band_partly_hidden_may_look_shorter_or_narrower_never_wider():
    """``Prediction.hides``: the predicted band's corners against measured ones."""
    from lapsight.detection.candidates import PARTLY_HIDDEN_PX, PARTLY_HIDDEN_WIDER, Prediction

    c = np.array([[100.0, 0.0], [100.0, 20.0], [40.0, 20.0], [40.0, 0.0]])
    p = Prediction(c, 60.0, 1200.0)
    assert p.width_px == pytest.approx(20.0)
    shorter = c.copy()
    shorter[:2, 0] = 70.0
    assert p.hides(shorter)
    narrower = c.copy()
    narrower[[1, 2], 1] = 14.0
    assert p.hides(narrower)
    one_end = c.copy()
    one_end[:2] = np.nan
    assert p.hides(one_end)
    edge = PARTLY_HIDDEN_WIDER * 20.0 + PARTLY_HIDDEN_PX
    for w, ok in ((edge - 0.05, True), (edge + 0.05, False), (26.0, False)):
        wider = c.copy()
        wider[[1, 2], 1] = w
        assert p.hides(wider) is ok, w
    assert not p.hides(np.full((4, 2), np.nan))


# ------------------------------------------------ which end is the farther, before the 3D ----
def _true_view_cos(renderer, rig, name: str, tip: np.ndarray) -> float:
    """cos psi from the truth: the shaft toward the tip against the ray to the band's centre."""
    ins = rig.instrument(name)
    T = np.asarray(ins.trocar_mm, float)
    d = (tip - T) / np.linalg.norm(tip - T)
    centre = tip - (ins.marker.tip_offset_mm + ins.marker.length_mm / 2) * d
    ray = centre - renderer.pose.centre_box
    return float(d @ ray / np.linalg.norm(ray))


def test_which_end_is_the_farther_comes_from_the_span_and_the_trocar(renderer, rig):
    """``span_view_cos`` on the renderer's exact corners, over the box-edges frames: within 0.05
    of the truth's cos psi, never the wrong sign; NaN with a corner missing or no camera pose."""
    tracker = MarkerTracker(rig)
    seen = []
    for _t, _img, truths in _frames(renderer, rig, [k * 0.4 for k in range(25)]):
        for tr in tracker.trackers:
            truth = truths[tr.name]
            if truth.visibility != "visible":
                continue
            est = tr.span_view_cos(truth.corners_px)
            true = _true_view_cos(renderer, rig, tr.name, truth.tip_mm)
            seen.append(true)
            assert est == pytest.approx(true, abs=0.05), (tr.name, est, true)
    assert len(seen) >= 40 and max(seen) > 0.3  # the set-up: views of both kinds
    tr = tracker.trackers[0]
    assert np.isnan(tr.span_view_cos(np.full((4, 2), np.nan)))
    tr.trocar_cam = None  # no camera pose: no trocar in the camera's frame
    assert np.isnan(tr.span_view_cos(truth.corners_px))


def test_before_the_3d_the_ends_are_fitted_as_with_the_3ds_view(renderer, rig, monkeypatch):
    """A tracker's first frame, no 3D yet: its corners are those it finds when handed the true
    view (as the 3D hands it on), to 0.01 px; handed the wrong one instead, they move along
    the band by more than half a pixel: the view matters, and the span gave the right one.
    The span is asked only while there is no view from the 3D."""
    from lapsight.tracking.tracker import InstrumentTracker

    ((t, img, truths),) = _frames(renderer, rig, [1.0])
    asked = []
    span_view_cos = InstrumentTracker.span_view_cos

    def counted(self, c):
        asked.append(self.name)
        return span_view_cos(self, c)

    monkeypatch.setattr(InstrumentTracker, "span_view_cos", counted)
    corners, calls = {}, {}
    for key in ("none", "true", "wrong"):
        tracker = MarkerTracker(rig)
        if key != "none":
            for tr in tracker.trackers:
                cos = _true_view_cos(renderer, rig, tr.name, truths[tr.name].tip_mm)
                assert abs(cos) > 0.15  # the set-up: the view is told
                tracker.use_band_view(tr.name, cos if key == "true" else -cos)
        asked.clear()
        corners[key] = {o.instrument: o.corners_px for o in tracker(img, t)}
        calls[key] = sorted(set(asked))
    assert calls == {"none": ["left", "right"], "true": [], "wrong": []}
    for name in ("left", "right"):
        assert np.abs(corners["none"][name] - corners["true"][name]).max() < 0.01, name
        assert np.abs(corners["wrong"][name] - corners["true"][name]).max() > 0.5, name
