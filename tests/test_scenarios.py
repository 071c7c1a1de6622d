"""The scenarios: deterministic, robot-like or human-like as promised, and their events happen."""

from __future__ import annotations

import numpy as np
import pytest

from lapsight.synthetic import scenarios as sc
from lapsight.synthetic.motion import Path, Segment, trapezoid_duration

ROBOT_SPEED_TOL = 1e-6  # mm/s over the cruise speed


@pytest.mark.parametrize("name", sc.SCENARIOS)
def test_same_seed_same_session(small_rig, name):
    a, b = sc.build(name, small_rig, seed=3), sc.build(name, small_rig, seed=3)
    t = np.linspace(0, a.duration_s, 500)
    for ins in small_rig.instruments:
        np.testing.assert_array_equal(a.tip_positions(ins.name, t), b.tip_positions(ins.name, t))
    if name != "static":  # different seed, different session
        c = sc.build(name, small_rig, seed=4)
        assert not np.allclose(a.tip_positions("left", t), c.tip_positions("left", t))


@pytest.mark.parametrize("name", sc.SCENARIOS)
def test_tips_stay_reachable_and_above_the_pad(small_rig, name):
    s = sc.build(name, small_rig, seed=0)
    t = np.linspace(0, s.duration_s, 2000)
    for ins in small_rig.instruments:
        tips = s.tip_positions(ins.name, t)
        reach = np.linalg.norm(tips - np.asarray(ins.trocar_mm), axis=1)
        if name == "sweep":  # it touches the pad (z = 0) on purpose
            assert tips[:, 2].min() >= -1e-9
        else:
            assert tips[:, 2].min() > 0.5  # never through the pad
        assert reach.min() > ins.marker.tip_offset_mm + ins.marker.length_mm


def test_box_edges_traces_all_twelve_edges_of_each_box_with_each_hand(small_rig):
    s = sc.box_edges(small_rig, seed=0)
    labels = [ev.label for ev in s.events]
    assert labels == [f"{h}:{b}" for h in ("left", "right") for b in sc.BOXES]
    for ev in s.events:
        hand, box = ev.label.split(":")
        t = np.arange(ev.start_s, ev.end_s, 0.002)
        path = s.tip_positions(hand, t)
        lo, hi = path.min(axis=0), path.max(axis=0)
        np.testing.assert_allclose(hi - lo, sc.BOXES[box], atol=1e-6)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        for i in range(8):
            for j in range(i + 1, 8):
                if np.count_nonzero(corners[i] != corners[j]) != 1:
                    continue  # not an edge
                for f in (0.25, 0.5, 0.75):
                    p = corners[i] + f * (corners[j] - corners[i])
                    assert np.linalg.norm(path - p, axis=1).min() < 0.1, (ev.label, i, j)
        # Robot-like: never faster than the cruise speed, the other hand still.
        v = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.002
        assert v.max() <= sc.ROBOT_SPEED_MM_S + ROBOT_SPEED_TOL + 0.1
        other = "right" if hand == "left" else "left"
        still = s.tip_positions(other, t)
        assert np.ptp(still, axis=0).max() == 0.0


def test_trapezoid_segment_reaches_cruise_speed_and_stops():
    D, vmax, a = 60.0, 25.0, 150.0
    T = trapezoid_duration(D, vmax, a)
    seg = Segment(0.0, T, np.zeros(3), np.array([D, 0, 0]), "trapezoid", a)
    tau = np.linspace(0, 1, 20001)
    s = seg.fraction(tau) * D
    v = np.gradient(s, tau * T)
    assert abs(v.max() - vmax) < 0.05
    assert v[0] < 0.1 and v[-1] < 0.1
    assert s[-1] == pytest.approx(D)


def test_minimum_jerk_reach_is_smooth_and_rests_at_both_ends():
    p = Path([0, 0, 0]).minjerk([30, 0, 0], 1.0)
    t = np.linspace(0, 1, 1001)
    x = p(t)[:, 0]
    v = np.gradient(x, t)
    assert v[0] == pytest.approx(0, abs=0.1) and v[-1] == pytest.approx(0, abs=0.1)
    assert v.max() == pytest.approx(1.875 * 30, rel=1e-3)  # peak speed 15/8 D/T
    assert x[500] == pytest.approx(15.0)


def _render_at(renderer, scenario, t):
    return renderer.render(scenario.poses_at(t), scenario.thread_at(t), np.random.default_rng(0))


def test_suturing_has_its_crossing_thread_and_exit(renderer, small_rig):
    s = sc.suturing(small_rig, seed=0)
    ev = {e.label.split(":")[0].split(" ")[0]: e for e in s.events}
    assert set(ev) == {"crossing", "thread", "exit"}
    cross = ev["crossing"]
    mid = 0.5 * (cross.start_s + cross.end_s)
    _, tr = _render_at(renderer, s, mid)
    assert tr[0].visibility == "occluded"  # the left band fully hidden by the right shaft
    _, tr = _render_at(renderer, s, cross.start_s + 0.25 * (cross.end_s - cross.start_s))
    assert tr[0].visibility == "partial"
    # The right tip is in the left half during the crossing: a region excursion.
    assert s.tip_positions("right", np.array([mid]))[0, 0] < 0
    thr = ev["thread"]
    _, tr = _render_at(renderer, s, 0.5 * (thr.start_s + thr.end_s))
    assert tr[0].visibility == "partial"
    ex = ev["exit"]
    assert 0.8 <= ex.end_s - ex.start_s <= 1.5
    _, tr = _render_at(renderer, s, 0.5 * (ex.start_s + ex.end_s))
    assert tr[1].visibility == "out_of_view"


def test_static_is_still(small_rig):
    s = sc.static(small_rig, seed=0)
    t = np.linspace(0, s.duration_s, 100)
    for ins in small_rig.instruments:
        assert np.ptp(s.tip_positions(ins.name, t), axis=0).max() == 0.0


def test_unknown_scenario_names_the_choices(small_rig):
    with pytest.raises(ValueError, match="box-edges, suturing, static"):
        sc.build("knot", small_rig)


def test_the_sweep_touches_the_pad_three_times_and_starts_in_the_air():
    from lapsight.synthetic.scene import default_rig

    rig = default_rig(1280, 720)
    s = sc.sweep(rig, seed=4)
    assert s.duration_s == pytest.approx(16.0)
    for name in ("left", "right"):
        touches = [e for e in s.events if e.label == f"{name}:touch"]
        assert len(touches) == len(sc.SWEEP_TOUCHES_MM) == 3
        for e in touches:
            assert e.end_s - e.start_s == pytest.approx(sc.SWEEP_TOUCH_S)
            t = np.linspace(e.start_s, e.end_s, 11)
            tips = s.tip_positions(name, t)
            np.testing.assert_allclose(tips[:, 2], 0.0, atol=1e-9)  # on the pad
            assert np.ptp(tips, axis=0).max() < 1e-9  # held still
        z = s.tip_positions(name, np.arange(0.0, s.duration_s, 0.04))[:, 2]
        assert z[0] > 0 and z.min() >= -1e-9  # in the air first; never below the pad
    # The first revision, which the variant generator's checks keep using: no touches, 12 s.
    old = sc.sweep(rig, seed=4, touches=False)
    assert old.duration_s == 12.0 and not old.events
    assert old.tip_positions("left", np.arange(0, 12, 0.04))[:, 2].min() > 2.0
    assert sc.revision_tag("sweep") == "-r2-v2" and sc.revision_tag("box-edges") == "-v2"
