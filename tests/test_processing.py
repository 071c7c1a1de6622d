"""processing.FrameProcessor: one frame through the stages, as every entry point runs it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lapsight.pose.estimators import ModelEstimator, PaperEstimator
from lapsight.processing import FrameProcessor, FrameResult
from lapsight.synthetic.scenarios import build

FPS = 25.0


@pytest.fixture(scope="module")
def clip(small_rig, renderer):
    """Two seconds of the suturing scenario at 320x240: (time, image) pairs."""
    scenario = build("suturing", small_rig, seed=1)
    rng = np.random.default_rng(2)
    return [(k / FPS, renderer.render(scenario.poses_at(k / FPS), rng=rng)[0]) for k in range(50)]


def _same(a, b) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))


def test_a_step_is_the_two_stages_and_its_result_is_frozen(small_rig, clip):
    stepped = FrameProcessor(small_rig)
    halves = FrameProcessor(small_rig)
    for t, image in clip:
        result = stepped.step(image, t)
        obs = halves.track(image, t)
        tips = halves.estimate(obs, t)
        assert isinstance(result, FrameResult) and result.time_s == t
        assert [o.status for o in result.observations] == [o.status for o in obs]
        for a, b in zip(result.observations, obs, strict=True):
            assert _same(a.corners_px, b.corners_px)
        for a, b in zip(result.tips, tips, strict=True):
            assert a.status == b.status and _same(a.tip_mm, b.tip_mm)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.tips = ()  # type: ignore[misc]
    detected = sum(o.status == "detected" for o in result.observations)
    assert detected == 2  # the clip is tracked, not merely stepped through


def test_the_windows_it_asks_for_are_the_ones_it_searches(small_rig, clip):
    """windows_at(t) before a step is the window that step searches first (an ROI search keeps
    it as the observation's roi), and asking changes nothing."""
    asked = FrameProcessor(small_rig)
    plain = FrameProcessor(small_rig)
    rois = 0
    for t, image in clip:
        wins = asked.windows_at(t)
        result = asked.step(image, t)
        reference = plain.step(image, t)
        for win, ob, ref in zip(wins, result.observations, reference.observations, strict=True):
            assert _same(ob.corners_px, ref.corners_px) and ob.roi == ref.roi
            x0, y0, x1, y1 = win
            assert 0 <= x0 < x1 <= small_rig.camera.width
            assert 0 <= y0 < y1 <= small_rig.camera.height
            if ob.search == "roi":
                assert ob.roi == win
                rois += 1
    assert rois > 50  # most band-frames after the first ones are ROI searches


def test_a_2d_only_processor_needs_no_pose(small_rig, clip):
    no_pose = dataclasses.replace(
        small_rig, camera=dataclasses.replace(small_rig.camera, rvec=None, tvec=None)
    )
    with pytest.raises(ValueError, match="no camera pose"):
        FrameProcessor(no_pose)
    proc = FrameProcessor(no_pose, estimator=None)
    t, image = clip[0]
    result = proc.step(image, t)
    assert result.tips == () and len(result.observations) == len(small_rig.instruments)
    with pytest.raises(ValueError, match="2D-only"):
        proc.estimate(result.observations, t)


def test_from_rig_finds_the_pose_from_the_pad(small_rig, clip):
    no_pose = dataclasses.replace(
        small_rig, camera=dataclasses.replace(small_rig.camera, rvec=None, tvec=None)
    )
    proc = FrameProcessor.from_rig(no_pose, clip[0][1])
    assert proc.pad_pose is not None and proc.rig.camera.has_pose
    true_centre = FrameProcessor(small_rig).pose.centre_box
    assert np.linalg.norm(proc.pose.centre_box - true_centre) < 2.0  # mm, at 320x240
    kept = FrameProcessor.from_rig(small_rig, clip[0][1])
    assert kept.pad_pose is None and kept.rig is small_rig


def test_new_estimators_share_the_processors_camera_and_pose(small_rig):
    proc = FrameProcessor(small_rig, "paper")
    assert isinstance(proc.estimator, PaperEstimator)
    model = proc.new_estimator("model")
    assert isinstance(model, ModelEstimator) and model is not proc.estimator
    assert isinstance(proc.new_estimator(), PaperEstimator)  # the processor's own kind
