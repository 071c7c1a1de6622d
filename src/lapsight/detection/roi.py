"""The dynamic region of interest (the paper's Eq. 1) and the practical workspace."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lapsight.rig import TrackingConfig

_RIG_DEFAULTS = TrackingConfig()

#: ``need(x0, y0, x1, y1)``: called before a region (end-exclusive px) of a frame is read, so a
#: frame decoded only in part decodes it first (:class:`lapsight.sources.jpeg.RegionImage`).
Need = Callable[[int, int, int, int], None]


@dataclass(frozen=True, slots=True)
class RoiParams:
    """Eq. 1's constants in pixels, for an image ``reference_width_px`` wide (the paper's camera:
    a_max 18,000 px^2, omega_max 400 px, omega_min 100 px, c_g,vmax 30 px/frame), scaled to
    other image sizes by :meth:`scaled`. The defaults are the rig's ``[tracking]`` defaults
    (:class:`lapsight.rig.TrackingConfig`, the one schema)."""

    a_max_px2: float = _RIG_DEFAULTS.a_max_px2
    omega_max_px: float = _RIG_DEFAULTS.omega_max_px
    omega_min_px: float = _RIG_DEFAULTS.omega_min_px
    cg_vmax_px: float = _RIG_DEFAULTS.cg_vmax_px
    reference_width_px: float = _RIG_DEFAULTS.reference_width_px

    def scaled(self, width: int) -> RoiParams:
        s = width / self.reference_width_px
        return RoiParams(
            self.a_max_px2 * s * s,
            self.omega_max_px * s,
            self.omega_min_px * s,
            self.cg_vmax_px * s,
            float(width),
        )


def window_edge(a_prev: float, speed: float, p: RoiParams) -> float:
    """Eq. 1: the ROI's edge from the previous marker area a_prev (px^2) and the centroid's speed
    ||grad c_g|| (px/frame):

        omega = [a_prev (omega_max - omega_min) / a_max + omega_min] [||grad c_g|| / c_g,vmax + 1]
    """
    size = min(a_prev, p.a_max_px2) * (p.omega_max_px - p.omega_min_px) / p.a_max_px2
    return (size + p.omega_min_px) * (speed / p.cg_vmax_px + 1.0)


def square_window(
    centre: np.ndarray | tuple[float, float], edge: float, width: int, height: int
) -> tuple[int, int, int, int]:
    """The square of ``edge`` px about ``centre`` (x, y), clipped to the image: (x0, y0, x1, y1),
    end-exclusive; empty (x0 == x1) when it lies outside."""
    h = edge / 2
    cx, cy = float(centre[0]), float(centre[1])
    x0 = min(max(math.floor(cx - h), 0), width)
    y0 = min(max(math.floor(cy - h), 0), height)
    x1 = min(max(math.ceil(cx + h) + 1, 0), width)
    y1 = min(max(math.ceil(cy + h) + 1, 0), height)
    return x0, y0, max(x0, x1), max(y0, y1)
