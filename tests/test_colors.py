"""Tests of lapsight.colors: HSV ranges with hue wrap-around, representative colours, BGR."""

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lapsight.colors import PAD_PRESET, PRESETS, hsv_range_center, hsv_to_bgr, in_hsv_range

ALL_RANGES = [*PRESETS.items(), ("pad", PAD_PRESET)]

RED = PRESETS["red"]  # (170, 120, 60)..(8, 255, 255): wraps around 180


def _hue_distance(a: int, b: int) -> int:
    """Shortest distance between two OpenCV hues on the 180-step circle."""
    return abs((a - b + 90) % 180 - 90)


@pytest.mark.parametrize(
    ("hsv", "expected"),
    [
        ((170, 200, 200), True),  # the low hue bound, inclusive
        ((175, 200, 200), True),
        ((179, 200, 200), True),
        ((0, 200, 200), True),  # across the wrap
        ((8, 200, 200), True),  # the high hue bound, inclusive
        ((9, 200, 200), False),
        ((169, 200, 200), False),
        ((90, 200, 200), False),  # between the bounds: outside a wrapping range
        ((0, 119, 200), False),  # S below range
        ((0, 120, 60), True),  # S and V at their low bounds
        ((0, 255, 59), False),  # V below range
    ],
)
def test_wrapping_hue_range(hsv, expected):
    pixel = np.array(hsv, np.uint8)
    assert bool(in_hsv_range(pixel, *RED)) is expected


@pytest.mark.parametrize(
    ("hsv", "expected"),
    [
        ((95, 80, 40), True),
        ((130, 255, 255), True),
        ((94, 200, 200), False),
        ((131, 200, 200), False),
        ((0, 200, 200), False),  # a non-wrapping range does not reach across 0
        ((179, 200, 200), False),
        ((112, 79, 200), False),
    ],
)
def test_plain_hue_range(hsv, expected):
    assert bool(in_hsv_range(np.array(hsv, np.uint8), *PRESETS["blue"])) is expected


def test_in_hsv_range_is_vectorised_and_keeps_the_shape():
    img = np.zeros((4, 5, 3), np.uint8)
    img[1, 2] = (175, 200, 200)
    img[3, 4] = (3, 200, 200)
    mask = in_hsv_range(img, *RED)
    assert mask.shape == (4, 5)
    assert mask.dtype == bool
    assert set(zip(*np.nonzero(mask), strict=True)) == {(1, 2), (3, 4)}


def test_in_hsv_range_matches_cv2_inrange_on_a_plain_range():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    img[..., 0] %= 180
    low, high = PRESETS["green"]
    expected = cv2.inRange(img, np.array(low, np.uint8), np.array(high, np.uint8)) > 0
    np.testing.assert_array_equal(in_hsv_range(img, low, high), expected)


def test_in_hsv_range_wrap_is_the_union_of_two_cv2_ranges():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    img[..., 0] %= 180
    (lh, ls, lv), (hh, hs, hv) = RED
    upper = cv2.inRange(img, np.array((lh, ls, lv), np.uint8), np.array((179, hs, hv), np.uint8))
    lower = cv2.inRange(img, np.array((0, ls, lv), np.uint8), np.array((hh, hs, hv), np.uint8))
    np.testing.assert_array_equal(in_hsv_range(img, *RED), (upper > 0) | (lower > 0))


def test_in_hsv_range_rejects_a_wrong_shape():
    with pytest.raises(ValueError, match="shape"):
        in_hsv_range(np.zeros((4, 4), np.uint8), *RED)


@pytest.mark.parametrize(("name", "rng"), ALL_RANGES, ids=[n for n, _ in ALL_RANGES])
def test_center_is_inside_every_preset(name, rng):
    centre = hsv_range_center(*rng)
    assert bool(in_hsv_range(np.array(centre, np.uint8), *rng)), (name, centre)


@pytest.mark.parametrize(
    ("low", "high", "expected"),
    [
        ((170, 120, 60), (8, 255, 255), (179, 221, 206)),  # hue midpoint across the wrap
        ((100, 0, 0), (120, 100, 200), (110, 75, 150)),  # 75 % of the way up S and V
        ((10, 50, 50), (10, 50, 50), (10, 50, 50)),  # a single colour
        ((178, 0, 0), (0, 255, 255), (179, 191, 191)),
    ],
)
def test_center_values(low, high, expected):
    assert hsv_range_center(low, high) == expected


@given(
    lo=st.tuples(st.integers(0, 179), st.integers(0, 255), st.integers(0, 255)),
    hi=st.tuples(st.integers(0, 179), st.integers(0, 255), st.integers(0, 255)),
)
def test_center_is_always_inside(lo, hi):
    # Make S and V ordered; hue is free, so both plain and wrapping ranges come up.
    low = (lo[0], min(lo[1], hi[1]), min(lo[2], hi[2]))
    high = (hi[0], max(lo[1], hi[1]), max(lo[2], hi[2]))
    centre = hsv_range_center(low, high)
    assert bool(in_hsv_range(np.array(centre, np.uint8), low, high))


@pytest.mark.parametrize(
    ("low", "high"),
    [((0, 200, 0), (10, 100, 255)), ((0, 0, 200), (10, 255, 100)), ((180, 0, 0), (10, 1, 1))],
)
def test_center_rejects_invalid_ranges(low, high):
    with pytest.raises(ValueError):
        hsv_range_center(low, high)


@pytest.mark.parametrize(
    ("hsv", "bgr"),
    [
        ((0, 255, 255), (0, 0, 255)),  # red
        ((60, 255, 255), (0, 255, 0)),  # green (120 degrees)
        ((120, 255, 255), (255, 0, 0)),  # blue (240 degrees)
        ((0, 0, 255), (255, 255, 255)),
        ((0, 0, 0), (0, 0, 0)),
    ],
)
def test_hsv_to_bgr_primaries(hsv, bgr):
    assert hsv_to_bgr(hsv) == bgr


@pytest.mark.parametrize(("name", "rng"), ALL_RANGES, ids=[n for n, _ in ALL_RANGES])
def test_hsv_to_bgr_round_trips_through_cv2(name, rng):
    centre = hsv_range_center(*rng)
    bgr = hsv_to_bgr(centre)
    assert all(isinstance(c, int) and 0 <= c <= 255 for c in bgr)
    back = cv2.cvtColor(np.array([[bgr]], np.uint8), cv2.COLOR_BGR2HSV)[0, 0]
    # 8-bit quantisation moves vivid colours by a step or two, never out of their range.
    assert _hue_distance(int(back[0]), centre[0]) <= 2
    assert abs(int(back[1]) - centre[1]) <= 4
    assert abs(int(back[2]) - centre[2]) <= 1
    assert bool(in_hsv_range(back, *rng)), (name, centre, back)


def test_hsv_to_bgr_rejects_out_of_range():
    with pytest.raises(ValueError):
        hsv_to_bgr((180, 0, 0))
