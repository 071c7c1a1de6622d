"""The compact log of every frame's observations (lapsight.tracking.log): what goes in comes
back value for value, in a fraction of the objects' memory."""

from __future__ import annotations

import numpy as np
import pytest

from lapsight.tracking.log import ObservationLog
from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerObservation


def _obs(name: str, k: int, status: str) -> MarkerObservation:
    rng = np.random.default_rng(k)
    c = rng.normal(300.0, 50.0, (4, 2))
    if status == LOST:
        c[:] = np.nan
    return MarkerObservation(
        instrument=name,
        status=status,
        corners_px=c,
        corners_flat=c * 1.01,
        centroid_px=c.mean(axis=0),
        roi=(k, k + 1, k + 200, k + 150),
        search=("roi", "workspace", "none")[k % 3],
        area_px=float("nan") if status == LOST else 123.5 + k,
        crossing=k % 2 == 0,
        exiting=k % 5 == 0,
        parts=1 + k % 3,
        others=k % 4,
        apex_flat=_apex(status, c, k),
        bulge_cos=float("nan") if status != DETECTED else 0.01 * (k % 50) - 0.25,
    )


def _apex(status: str, c: np.ndarray, k: int) -> np.ndarray | None:
    """The end apexes: a detected band's, its distal end unseen in every fourth frame."""
    if status != DETECTED:
        return None
    return c[:2] * 1.02 if k % 4 else np.array([[np.nan, np.nan], [301.5, 299.0]])


def _same(a: MarkerObservation, b: MarkerObservation) -> bool:
    for f in ("corners_px", "corners_flat", "centroid_px"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for f in ("instrument", "status", "roi", "search", "crossing", "exiting", "parts", "others"):
        assert getattr(a, f) == getattr(b, f), f
    assert a.area_px == b.area_px or (np.isnan(a.area_px) and np.isnan(b.area_px))
    assert a.bulge_cos == b.bulge_cos or (np.isnan(a.bulge_cos) and np.isnan(b.bulge_cos))
    assert (a.apex_flat is None) == (b.apex_flat is None)
    if a.apex_flat is not None:
        np.testing.assert_array_equal(a.apex_flat, b.apex_flat)
    return True


def test_every_frame_comes_back_value_for_value_through_the_growth():
    log = ObservationLog(["left", "right"], capacity=4)
    frames = []
    for k in range(37):  # grows 4 -> 8 -> ... -> 64
        status = (DETECTED, PREDICTED, LOST)[k % 3]
        obs = (_obs("left", k, status), _obs("right", k + 100, DETECTED))
        log.append(k * 2, k / 25.0, obs)
        frames.append((k * 2, k / 25.0, obs))
    assert len(log) == 37 and log[-1][0] == 72 and log[0][1] == 0.0
    for (i, t, obs), (i2, t2, obs2) in zip(log, frames, strict=True):
        assert (i, t) == (i2, t2)
        assert all(_same(a, b) for a, b in zip(obs, obs2, strict=True))
    with pytest.raises(IndexError):
        log[37]
    with pytest.raises(ValueError, match="the log keeps"):
        log.append(99, 9.0, (frames[0][2][1], frames[0][2][0]))  # the instruments swapped
    log.clear()
    assert len(log) == 0 and list(log) == []


def test_the_log_costs_a_fraction_of_the_objects():
    import tracemalloc

    made = [(_obs("left", k, DETECTED), _obs("right", k, DETECTED)) for k in range(4096)]
    tracemalloc.start()
    frames = [(k, k / 25.0, tuple(_copy(o) for o in obs)) for k, obs in enumerate(made)]
    as_objects = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    log = ObservationLog(["left", "right"], capacity=1)
    for k, t, obs in frames:
        log.append(k, t, obs)
    per_frame = log.nbytes / len(log)
    assert per_frame == 2 * 220 + 16  # the capacity is exactly full at 4096
    assert as_objects / len(frames) > 3 * per_frame  # (about 1.6 KB a frame as objects)


def _copy(o: MarkerObservation) -> MarkerObservation:
    """The observation with arrays of its own, as the tracker makes them each frame."""
    import dataclasses

    return dataclasses.replace(
        o,
        corners_px=o.corners_px.copy(),
        corners_flat=o.corners_flat.copy(),
        centroid_px=o.centroid_px.copy(),
        apex_flat=None if o.apex_flat is None else o.apex_flat.copy(),
    )


def test_keep_until_drops_the_frames_after_one():
    """A live session's offline pass takes the frames its live trajectory has rows for
    (``_Recording.last_row``): the frames after that one go, the rest stay as they were."""
    log = ObservationLog(["left", "right"], capacity=2)
    for k in range(10):
        log.append(k, k / 25.0, (_obs("left", k, DETECTED), _obs("right", k, DETECTED)))
    log.keep_until(6)
    assert len(log) == 7 and [f[0] for f in log] == list(range(7))
    assert _same(log[6][2][0], _obs("left", 6, DETECTED))
    log.keep_until(99)  # none after it: all kept
    assert len(log) == 7
    log.keep_until(-1)  # no row at all: none kept
    assert len(log) == 0
    log.append(0, 0.0, (_obs("left", 0, DETECTED), _obs("right", 0, DETECTED)))
    assert len(log) == 1  # and it takes frames again
