"""Colour ranges for the tape markers and the pad, in OpenCV's 8-bit HSV convention.

OpenCV stores hue in 0..179 (degrees / 2) and saturation and value in 0..255. A range is a pair
``(low, high)`` of ``(H, S, V)`` triples with inclusive bounds. When ``low[0] > high[0]`` the hue
range wraps around 180: red tape sits on both sides of hue 0, so its range is written
``(170, ...)``..``(8, ...)`` and means ``H >= 170 or H <= 8``.
"""

from __future__ import annotations

import cv2
import numpy as np

HSV = tuple[int, int, int]
"""An OpenCV HSV triple: H in 0..179, S and V in 0..255."""

HSVRange = tuple[HSV, HSV]
"""An inclusive ``(low, high)`` HSV range; hue wraps around 180 when ``low[0] > high[0]``."""

HUE_PERIOD = 180
"""OpenCV's 8-bit hue is degrees / 2, so the hue circle has 180 steps."""

PRESETS: dict[str, HSVRange] = {
    "blue": ((95, 80, 40), (130, 255, 255)),
    "green": ((40, 70, 40), (85, 255, 255)),
    "yellow": ((20, 80, 80), (35, 255, 255)),
    "orange": ((8, 120, 80), (20, 255, 255)),
    # Red straddles hue 0, so its range wraps: H >= 170 or H <= 8.
    "red": ((170, 120, 60), (8, 255, 255)),
    "purple": ((130, 60, 40), (160, 255, 255)),
}
"""Tape colour presets by name: OpenCV HSV ranges tuned for coloured tape under box-trainer LEDs."""

PAD_PRESET: HSVRange = ((140, 30, 90), (179, 190, 255))
"""Default HSV range of the pink silicone practice pad (the rig's ``[pad]`` may override it)."""

# The fraction of the way from low to high S and V used for a representative colour: near the top
# so drawings look vivid, but not at the bound, so small conversion errors stay inside the range.
_VIVID = 0.75


def _check_triple(name: str, hsv: HSV) -> None:
    if len(hsv) != 3:
        raise ValueError(f"{name} must be an (H, S, V) triple, got {hsv!r}")
    h, s, v = hsv
    if not (0 <= h < HUE_PERIOD and 0 <= s <= 255 and 0 <= v <= 255):
        raise ValueError(f"{name} must have H in 0..179 and S, V in 0..255, got {hsv!r}")


def in_hsv_range(hsv: np.ndarray, low: HSV, high: HSV) -> np.ndarray:
    """Which pixels of an HSV image lie inside the inclusive range ``low``..``high``.

    ``hsv`` is any array of shape ``(..., 3)`` in OpenCV 8-bit HSV (H 0..179, S and V 0..255),
    usually from ``cv2.cvtColor(image, cv2.COLOR_BGR2HSV)``. The hue test wraps around 180 when
    ``low[0] > high[0]`` (``H >= low[0] or H <= high[0]``); S and V are plain inclusive ranges.
    Returns a boolean array of shape ``hsv.shape[:-1]``.
    """
    hsv = np.asarray(hsv)
    if hsv.ndim < 1 or hsv.shape[-1] != 3:
        raise ValueError(f"hsv must have shape (..., 3), got {hsv.shape}")
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    lh, ls, lv = (int(x) for x in low)
    hh, hs, hv = (int(x) for x in high)
    hue_ok = (h >= lh) | (h <= hh) if lh > hh else (h >= lh) & (h <= hh)
    return hue_ok & (s >= ls) & (s <= hs) & (v >= lv) & (v <= hv)


def hsv_range_center(low: HSV, high: HSV) -> HSV:
    """A representative colour inside the range ``low``..``high``, as an OpenCV HSV triple.

    Hue is the midpoint of the range, taken the short way across 0 when the range wraps; S and V
    sit 75 % of the way from low to high so the colour is vivid. The result is always inside the
    range. Raises ValueError for values out of OpenCV's HSV bounds or low S/V above high S/V.
    """
    _check_triple("low", low)
    _check_triple("high", high)
    lh, ls, lv = (int(x) for x in low)
    hh, hs, hv = (int(x) for x in high)
    if ls > hs or lv > hv:
        raise ValueError(f"low S and V must not exceed high S and V, got {low!r}..{high!r}")
    # A wrapping range covers lh..179 then 0..hh; walk half its span from lh and fold back.
    span = hh - lh if lh <= hh else hh + HUE_PERIOD - lh
    h = (lh + span // 2) % HUE_PERIOD
    s = ls + round(_VIVID * (hs - ls))
    v = lv + round(_VIVID * (hv - lv))
    return (h, s, v)


def hsv_to_bgr(hsv: HSV) -> tuple[int, int, int]:
    """Convert one OpenCV HSV triple (H 0..179, S, V 0..255) to a BGR triple (0..255 each).

    Uses ``cv2.cvtColor`` so the result matches what OpenCV would compute for an image; handy for
    drawing overlays in the colour a marker is detected by.
    """
    _check_triple("hsv", hsv)
    pixel = np.array([[hsv]], dtype=np.uint8)
    b, g, r = cv2.cvtColor(pixel, cv2.COLOR_HSV2BGR)[0, 0]
    return (int(b), int(g), int(r))
