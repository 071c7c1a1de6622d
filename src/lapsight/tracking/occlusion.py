"""Crossing and exit detection from the geometry of the two instruments (the paper's Eq. 2, 3).

A band is about to be hidden by the other instrument when some of its segments' midpoints lie
inside the other's shaft strip: between the other band's two side lines (Eq. 2's signed distances
have opposite signs), on the shaft's side of its tip; or when the two bands' segment midpoints come
within a band width of each other (Eq. 3's distance). It leaves the view when its centroid comes
within half a window of the image border.
"""

from __future__ import annotations

import numpy as np


def segment_midpoints(c: np.ndarray) -> np.ndarray:
    """Midpoints (4, 2) of the band's four outline segments c0c1, c1c2, c2c3, c3c0."""
    return 0.5 * (c + np.roll(c, -1, axis=0))


def signed_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eq. 2: signed distances of points (N, 2) from the line through a and b (px)."""
    d = b - a
    n = np.array([-d[1], d[0]]) / (np.hypot(d[0], d[1]) + 1e-12)
    return (p - a) @ n


def in_shaft(points: np.ndarray, other: np.ndarray, margin_px: float) -> np.ndarray:
    """Which points (N, 2) lie on the other instrument's band or shaft (corners ``other`` (4, 2)),
    within ``margin_px``: between its side lines (Eq. 2's signed distances of opposite signs or
    small) and not beyond its tip."""
    s1 = signed_distance(points, other[1], other[2])
    s2 = signed_distance(points, other[0], other[3])
    between = (np.sign(s1) != np.sign(s2)) | (np.minimum(abs(s1), abs(s2)) < margin_px)
    tip_mid = 0.5 * (other[0] + other[1])
    axis = 0.5 * (other[2] + other[3]) - tip_mid
    behind_tip = (points - tip_mid) @ axis > -margin_px * np.linalg.norm(axis)
    return between & behind_tip


def crossing(mine: np.ndarray, other: np.ndarray, margin_px: float) -> bool:
    """Does the other instrument (its corners ``other`` (4, 2)) lie over or next to this band
    (``mine`` (4, 2))? Both NaN-free, c0, c1 distal."""
    # Quick rejection: all of this band on one side of the other's centre line, farther than the
    # other's half width plus the margin, cannot touch its shaft strip (Eq. 2).
    ax0, ay0 = 0.5 * (other[0, 0] + other[1, 0]), 0.5 * (other[0, 1] + other[1, 1])
    ax1, ay1 = 0.5 * (other[2, 0] + other[3, 0]), 0.5 * (other[2, 1] + other[3, 1])
    dx, dy = ax1 - ax0, ay1 - ay0
    norm = (dx * dx + dy * dy) ** 0.5 + 1e-12
    d = ((mine[:, 0] - ax0) * -dy + (mine[:, 1] - ay0) * dx) / norm
    half_w = 0.5 * max(
        float(np.hypot(*(other[0] - other[1]))), float(np.hypot(*(other[2] - other[3])))
    )
    if (d.min() > half_w + margin_px) or (d.max() < -half_w - margin_px):
        return False
    m = segment_midpoints(mine)
    # The other's side lines run c1 -> c2 and c0 -> c3 (distal -> proximal), and its shaft goes
    # on past c2, c3 toward its trocar.
    if np.any(in_shaft(np.vstack([m, mine]), other, margin_px)):
        return True
    # Eq. 3: distances between the segments' midpoints.
    d = np.linalg.norm(m[:, None, :] - segment_midpoints(other)[None, :, :], axis=2)
    return bool(d.min() < margin_px)


def near_border(centre: np.ndarray, half_window: float, width: int, height: int) -> bool:
    """The centroid is within ``half_window`` px of the image border (or beyond it)."""
    x, y = centre
    return bool(
        x < half_window
        or y < half_window
        or x > width - 1 - half_window
        or y > height - 1 - half_window
    )
