"""Tip trajectories: robot-like straight moves with trapezoidal speed, human-like minimum-jerk
reaches, and physiological tremor. Every path is a function of time, evaluated vectorised.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Segment:
    """A straight move from ``p0`` to ``p1`` (3,) mm over ``[t0, t0 + duration]`` seconds.

    ``profile``: "minjerk" (Flash & Hogan: s = 10 tau^3 - 15 tau^4 + 6 tau^5), "trapezoid"
    (constant acceleration ``accel``, cruise, constant deceleration) or "hold"."""

    t0: float
    duration: float
    p0: np.ndarray
    p1: np.ndarray
    profile: str = "minjerk"
    accel: float = 0.0

    def fraction(self, tau: np.ndarray) -> np.ndarray:
        """Share of the distance covered at normalised time ``tau`` in [0, 1]."""
        if self.profile == "hold":
            return np.zeros_like(tau)
        if self.profile == "minjerk":
            return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        # Trapezoid: accelerate for ta, cruise, decelerate for ta, all within duration T.
        T = self.duration
        D = float(np.linalg.norm(self.p1 - self.p0))
        if D == 0.0:
            return np.zeros_like(tau)
        a = self.accel
        # ta from D = a ta (T - ta): the smaller root.
        ta = (T - np.sqrt(max(T * T - 4 * D / a, 0.0))) / 2
        t = tau * T
        v = a * ta
        acc = 0.5 * a * t * t
        cruise = 0.5 * a * ta * ta + v * (t - ta)
        dec = D - 0.5 * a * (T - t) ** 2
        s = np.where(t < ta, acc, np.where(t <= T - ta, cruise, dec))
        return np.clip(s / D, 0.0, 1.0)


def trapezoid_duration(distance_mm: float, vmax: float, accel: float) -> float:
    """Time of a rest-to-rest move of ``distance_mm`` at cruise speed ``vmax`` (mm/s) and
    acceleration ``accel`` (mm/s^2)."""
    if distance_mm <= vmax * vmax / accel:
        return 2.0 * np.sqrt(distance_mm / accel)
    return distance_mm / vmax + vmax / accel


class Path:
    """A tip path built from consecutive segments; holds its last point after the end."""

    def __init__(self, start: Sequence[float] | np.ndarray) -> None:
        self.segments: list[Segment] = []
        self._t = 0.0
        self._p = np.asarray(start, np.float64)

    @property
    def end_time(self) -> float:
        return self._t

    @property
    def end_point(self) -> np.ndarray:
        return self._p.copy()

    def hold(self, duration: float) -> Path:
        self.segments.append(Segment(self._t, duration, self._p, self._p, "hold"))
        self._t += duration
        return self

    def hold_until(self, t: float) -> Path:
        if t > self._t:
            self.hold(t - self._t)
        return self

    def minjerk(self, p1: Sequence[float] | np.ndarray, duration: float) -> Path:
        end = np.asarray(p1, np.float64)
        self.segments.append(Segment(self._t, duration, self._p, end, "minjerk"))
        self._t += duration
        self._p = end
        return self

    def robot_line(self, p1: Sequence[float] | np.ndarray, vmax: float, accel: float) -> Path:
        end = np.asarray(p1, np.float64)
        T = trapezoid_duration(float(np.linalg.norm(end - self._p)), vmax, accel)
        self.segments.append(Segment(self._t, T, self._p, end, "trapezoid", accel))
        self._t += T
        self._p = end
        return self

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Tip positions at times ``t`` (N,) s -> (N, 3) mm."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        out = np.empty((t.size, 3))
        starts = np.array([s.t0 for s in self.segments])
        k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.segments) - 1)
        for i in np.unique(k):
            seg = self.segments[i]
            sel = k == i
            tau = np.clip((t[sel] - seg.t0) / max(seg.duration, 1e-12), 0.0, 1.0)
            out[sel] = seg.p0 + np.multiply.outer(seg.fraction(tau), seg.p1 - seg.p0)
        return out


@dataclass(frozen=True, slots=True)
class Tremor:
    """Physiological tremor (a few 8-12 Hz sinusoids) plus slow postural drift, per axis, mm."""

    freqs: np.ndarray  # (K, 3) Hz
    amps: np.ndarray  # (K, 3) mm
    phases: np.ndarray  # (K, 3) rad

    @classmethod
    def draw(
        cls, rng: np.random.Generator, amplitude_mm: float = 0.12, drift_mm: float = 0.35
    ) -> Tremor:
        fast_f = rng.uniform(8.0, 12.0, (3, 3))
        slow_f = rng.uniform(0.2, 0.8, (2, 3))
        freqs = np.vstack([fast_f, slow_f])
        amps = np.vstack([np.full((3, 3), amplitude_mm / np.sqrt(3)), np.full((2, 3), drift_mm)])
        return cls(freqs, amps, rng.uniform(0, 2 * np.pi, freqs.shape))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, np.float64))
        arg = 2 * np.pi * self.freqs[None] * t[:, None, None] + self.phases[None]
        return (self.amps[None] * np.sin(arg)).sum(axis=1)
