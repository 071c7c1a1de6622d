"""Colour: the HSV threshold of a band inside a window, and the band's "chroma score".

The HSV mask finds the band (the paper's HSV decomposition). For sub-pixel edges a continuous
quantity is needed whose 50 % level sits on the geometric edge whatever the background is; the
band's *chroma score* is that: the pixel's chroma (the opponent pair R - G, (R + G)/2 - B)
projected on the band's own hue direction. It is high on the band, near 0 on grey metal and the
dark box, negative on the pink pad, and, being linear in B, G, R, it keeps the anti-aliased and
blurred edge profile symmetric about the true edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.colors import hsv_range_center, hsv_to_bgr


@dataclass(frozen=True, slots=True)
class BandColor:
    """A band's colour for detection: inclusive OpenCV HSV bounds (one or two ranges when the hue
    wraps around 180), the chroma-score weights ``w`` (3,) float64 on B, G, R, and the weights of
    the profiles whose edges give the sides (``w_side``) and the ends (``w_end``) of the band."""

    ranges: tuple[tuple[np.ndarray, np.ndarray], ...]
    w: np.ndarray
    w_side: np.ndarray
    w_end: np.ndarray

    @classmethod
    def from_hsv(cls, low: tuple[int, int, int], high: tuple[int, int, int]) -> BandColor:
        lo = np.array(low, np.uint8)
        hi = np.array(high, np.uint8)
        ranges: tuple[tuple[np.ndarray, np.ndarray], ...]
        if low[0] <= high[0]:
            ranges = ((lo, hi),)
        else:  # hue wraps: [low_h, 179] and [0, high_h]
            ranges = (
                (lo, np.array([179, high[1], high[2]], np.uint8)),
                (np.array([0, low[1], low[2]], np.uint8), hi),
            )
        b, g, r = (float(v) for v in hsv_to_bgr(hsv_range_center(low, high)))
        ca, cb = r - g, 0.5 * (r + g) - b
        norm = float(np.hypot(ca, cb)) or 1.0
        cos, sin = ca / norm, cb / norm
        # score = cos (R - G) + sin ((R + G)/2 - B), written as weights on (B, G, R).
        w = np.array([-sin, -cos + 0.5 * sin, cos + 0.5 * sin], np.float64)
        # Luma is sent at full resolution in a JPEG stream, chroma at half (4:2:0): the side
        # edges (band and shaft against the brighter pad) are found in luma alone; the ends
        # (band against the dark shaft) in luma plus half the chroma score, since luma alone
        # barely separates a blue band from dark metal. Measured in ``lapsight bench track``.
        luma = np.array([0.114, 0.587, 0.299], np.float64)
        return cls(ranges=ranges, w=w, w_side=luma, w_end=luma + 0.5 * w)

    def mask(self, bgr: np.ndarray, hsv_buf: np.ndarray | None = None) -> np.ndarray:
        """uint8 (H, W) mask, 255 where ``bgr`` (H, W, 3) is inside the band's HSV range."""
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV, dst=hsv_buf)
        lo, hi = self.ranges[0]
        m = cv2.inRange(hsv, lo, hi)
        for lo, hi in self.ranges[1:]:
            cv2.bitwise_or(m, cv2.inRange(hsv, lo, hi), dst=m)
        return m

    def score(self, bgr_samples: np.ndarray) -> np.ndarray:
        """Chroma score of sampled colours (..., 3) uint8 or float -> (...) float32."""
        return bgr_samples.astype(np.float32) @ self.w
