"""From trajectory rows to filtered tip kinematics: order, gaps, segments, filter, derivatives.

One instrument's rows become a :class:`TipTrack`: its samples in time order with the time each
stands for, and its :class:`Segment` s, the stretches of known positions resampled to a uniform
grid, low-pass filtered and differentiated (velocity, acceleration, jerk). Every metric of
:mod:`lapsight.assessment.metrics` is computed from these. The rules (docs/metrics.md, "Input
and gaps"):

* rows are sorted by ``time_s`` (an :class:`AssessmentWarning` says so when they were not);
  rows repeating a time with the same status and position are dropped (with a warning); rows
  repeating a time with a different status or position are refused (:class:`AssessmentError`);
* a sample's position is known when its status is ``detected`` or ``predicted`` and x, y, z are
  all finite; ``lost`` rows and NaN positions are unknown;
* a sample stands for half of the time step on each side of it, so the samples' times add up to
  the track's duration and a change of state between two samples is placed half-way; a step
  longer than ``gap_factor`` median steps is a hole in the time stamps and belongs to no sample;
* unknown stretches up to ``max_bridge_s`` long are bridged (the positions are interpolated
  linearly across, as a tracker's prediction would); longer ones end a segment.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, filtfilt, savgol_filter

from lapsight.errors import AssessmentError

FILTER_METHODS = ("butterworth", "savgol", "none")
_DIFF_WINDOW = 7
_DIFF_ORDER = 5


class AssessmentWarning(UserWarning):
    """A trajectory was assessed after a repair: rows sorted by time or repeated rows dropped."""


@dataclass(frozen=True, slots=True)
class FilterSpec:
    """How tip positions are smoothed before they are differentiated (docs/metrics.md#filtering).

    * ``method``: ``"butterworth"`` (zero-phase low-pass: ``scipy.signal.filtfilt`` of an
      ``order`` Butterworth, so the effective order is twice that), ``"savgol"``
      (Savitzky-Golay: a least-squares polynomial of ``savgol_polyorder`` over a window of
      ``savgol_window_s``; its derivatives are the polynomial's) or ``"none"``;
    * ``cutoff_hz``: the Butterworth's -3 dB frequency of one pass, Hz (filtfilt: -6 dB);
    * ``resample_hz``: the uniform grid the samples are interpolated to first; None: the
      track's own median rate (for lapsight's video tracks the grid is the frames).

    A cut-off at or above 0.9 of the Nyquist frequency leaves the positions as they are.
    """

    method: str = "butterworth"
    cutoff_hz: float = 2.0
    order: int = 2
    savgol_window_s: float = 0.8
    savgol_polyorder: int = 3
    resample_hz: float | None = None

    def __post_init__(self) -> None:
        if self.method not in FILTER_METHODS:
            raise AssessmentError(
                f"filter method must be one of {', '.join(FILTER_METHODS)}, got {self.method!r}"
            )
        if not (math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise AssessmentError(f"filter cutoff_hz must be > 0 Hz, got {self.cutoff_hz}")
        if not 1 <= self.order <= 8:
            raise AssessmentError(f"filter order must be 1..8, got {self.order}")
        if not (math.isfinite(self.savgol_window_s) and self.savgol_window_s > 0):
            raise AssessmentError(
                f"filter savgol_window_s must be > 0 s, got {self.savgol_window_s}"
            )
        if not 3 <= self.savgol_polyorder <= 7:
            raise AssessmentError(
                "filter savgol_polyorder must be 3..7 (jerk is its third derivative), "
                f"got {self.savgol_polyorder}"
            )
        if self.resample_hz is not None and not (
            math.isfinite(self.resample_hz) and self.resample_hz > 0
        ):
            raise AssessmentError(f"filter resample_hz must be > 0 Hz, got {self.resample_hz}")


@dataclass(frozen=True, slots=True, eq=False)
class Segment:
    """A stretch of known tip positions on a uniform grid ``t_s = t0_s + arange(n) / fs_hz``.

    * ``p_mm`` (n, 3) float64, mm: filtered positions in the box frame;
    * ``v_mm_s`` (n, 3) mm/s, ``a_mm_s2`` (n, 3) mm/s², ``j_mm_s3`` (n, 3) mm/s³: their first
      three time derivatives;
    * ``speed_mm_s`` (n,) mm/s: ``|v|``.
    """

    t0_s: float
    fs_hz: float
    p_mm: np.ndarray
    v_mm_s: np.ndarray
    a_mm_s2: np.ndarray
    j_mm_s3: np.ndarray
    speed_mm_s: np.ndarray

    @property
    def n(self) -> int:
        return int(self.p_mm.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """(n,) float64, s: the grid's times."""
        return self.t0_s + np.arange(self.n) / self.fs_hz

    @property
    def duration_s(self) -> float:
        """The grid's span, ``(n - 1) / fs``, s."""
        return (self.n - 1) / self.fs_hz

    def weights_s(self) -> np.ndarray:
        """(n,) float64, s: trapezoid weights (``dt``, half at both ends); they sum to
        :attr:`duration_s`, so ``sum(w · f)`` is the integral of ``f`` over the segment."""
        w = np.full(self.n, 1.0 / self.fs_hz)
        if self.n:
            w[0] *= 0.5
            w[-1] *= 0.5
        if self.n == 1:
            w[0] = 0.0
        return w

    def sample(self, t_s: np.ndarray, values: np.ndarray) -> np.ndarray:
        """``values`` ((n,) or (n, k), on this grid) linearly interpolated at ``t_s`` (m,);
        NaN outside the segment's span."""
        grid = self.t_s
        vals = values.reshape(self.n, -1)
        out = np.full((t_s.shape[0], vals.shape[1]), np.nan)
        tol = 1e-9 + 1e-6 / self.fs_hz
        inside = (t_s >= grid[0] - tol) & (t_s <= grid[-1] + tol)
        for k in range(vals.shape[1]):
            out[inside, k] = np.interp(t_s[inside], grid, vals[:, k])
        return out.reshape((t_s.shape[0], *values.shape[1:]))


@dataclass(frozen=True, slots=True, eq=False)
class TipTrack:
    """One instrument's samples, in time order, and its filtered segments.

    * ``time_s`` (N,) float64, s, strictly increasing; ``status`` (N,) str;
    * ``xyz_mm`` (N, 3) float64, mm, as given (NaN where unknown);
    * ``known`` (N,) bool: the position is known (detected or predicted, finite);
    * ``weight_s`` (N,) float64, s: the time each sample stands for;
    * ``hole_s``: time in holes of the time stamps (steps > ``gap_factor`` median steps), s;
    * ``median_dt_s``: the median time step (NaN with fewer than 2 samples), s;
    * ``segments``: the filtered stretches of known positions.
    """

    name: str
    time_s: np.ndarray
    status: np.ndarray
    xyz_mm: np.ndarray
    known: np.ndarray
    weight_s: np.ndarray
    hole_s: float
    median_dt_s: float
    segments: tuple[Segment, ...]

    @property
    def duration_s(self) -> float:
        """Last minus first sample time, s (0 for one sample)."""
        return float(self.time_s[-1] - self.time_s[0]) if self.time_s.size else 0.0


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def order_rows(
    name: str, time_s: np.ndarray, status: np.ndarray, xyz_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows sorted by time, exact repeats dropped (warnings say so); AssessmentError for
    rows that repeat a time with a different status or position, or a non-finite time."""
    if not np.all(np.isfinite(time_s)):
        bad = time_s[~np.isfinite(time_s)][0]
        raise AssessmentError(
            f"instrument {name!r}: time_s must be finite seconds, got {bad}; fix the trajectory"
        )
    order = np.argsort(time_s, kind="stable")
    if np.any(order != np.arange(order.size)):
        warnings.warn(
            f"instrument {name!r}: the rows are not in time order; assessed after sorting "
            "them by time_s",
            AssessmentWarning,
            stacklevel=3,
        )
        time_s, status, xyz_mm = time_s[order], status[order], xyz_mm[order]
    repeat = np.flatnonzero(np.diff(time_s) == 0) + 1
    if repeat.size:
        for i in repeat:
            if status[i] != status[i - 1] or not _same(xyz_mm[i], xyz_mm[i - 1]):
                raise AssessmentError(
                    f"instrument {name!r}: two rows at time_s = {time_s[i]:.6f} disagree "
                    f"({status[i - 1]} {xyz_mm[i - 1].tolist()} vs {status[i]} "
                    f"{xyz_mm[i].tolist()}); keep one row per instrument per time"
                )
        keep = np.ones(time_s.size, dtype=bool)
        keep[repeat] = False
        warnings.warn(
            f"instrument {name!r}: {repeat.size} repeated row(s) (same time, status and "
            "position) dropped",
            AssessmentWarning,
            stacklevel=3,
        )
        time_s, status, xyz_mm = time_s[keep], status[keep], xyz_mm[keep]
    return time_s, status, xyz_mm


def _derivatives(
    p: np.ndarray, fs: float, spec: FilterSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Filtered positions and their first three derivatives on a uniform grid (n, 3) each."""
    n = p.shape[0]
    dt = 1.0 / fs
    if spec.method == "savgol":
        window = round(spec.savgol_window_s * fs) | 1  # odd, as savgol_filter needs
        window = min(window, n if n % 2 else n - 1)
        if window > spec.savgol_polyorder:
            out = [
                savgol_filter(p, window, spec.savgol_polyorder, deriv=k, delta=dt, axis=0)
                for k in range(4)
            ]
            return out[0], out[1], out[2], out[3]
    elif spec.method == "butterworth" and spec.cutoff_hz < 0.9 * (fs / 2.0) and n > 3:
        b, a = butter(spec.order, spec.cutoff_hz / (fs / 2.0))
        # filtfilt: forward then backward, so no phase lag (a lag would shift the region
        # excursions and the bimanual correlation in time). The ends are padded with the
        # segment's point reflection (value and slope kept: a straight line passes exactly)
        # over 6 periods of the cut-off (6 fs / fc samples), so the filter's start-up transient
        # dies out before the data; short segments pad what they have.
        padlen = min(n - 1, math.ceil(6.0 * fs / spec.cutoff_hz))
        p = filtfilt(b, a, p, axis=0, padtype="odd", padlen=padlen)
    if n < 2:
        zero = np.zeros_like(p)
        return p, zero, zero.copy(), zero.copy()
    if n >= _DIFF_WINDOW:
        # Derivatives of the local quintic through 7 samples (a Savitzky-Golay differentiator
        # that does not smooth: exact for polynomials up to degree 5, a minimum-jerk reach
        # among them); the end samples use the end window's polynomial, which chained
        # central differences get badly wrong for jerk.
        d = [
            savgol_filter(p, _DIFF_WINDOW, _DIFF_ORDER, deriv=k, delta=dt, axis=0, mode="interp")
            for k in (1, 2, 3)
        ]
        return p, d[0], d[1], d[2]
    # Too short for that: central differences (one-sided at the ends).
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    j = np.gradient(a, dt, axis=0)
    return p, v, a, j


def make_segment(t_s: np.ndarray, xyz_mm: np.ndarray, fs: float, spec: FilterSpec) -> Segment:
    """The known samples ``(t_s, xyz_mm)`` of one stretch resampled at ``fs`` from ``t_s[0]``
    (linear interpolation), filtered by ``spec`` and differentiated."""
    span = float(t_s[-1] - t_s[0])
    n = math.floor(span * fs + 1e-6) + 1
    grid = t_s[0] + np.arange(n) / fs
    if n == t_s.size and np.allclose(grid, t_s, rtol=0.0, atol=1e-6 / fs):
        p = xyz_mm.copy()  # already on the grid: no interpolation
    else:
        p = np.stack([np.interp(grid, t_s, xyz_mm[:, k]) for k in range(3)], axis=1)
    p, v, a, j = _derivatives(p, fs, spec)
    return Segment(
        t0_s=float(t_s[0]),
        fs_hz=fs,
        p_mm=p,
        v_mm_s=v,
        a_mm_s2=a,
        j_mm_s3=j,
        speed_mm_s=np.linalg.norm(v, axis=1),
    )


def prepare_track(
    name: str,
    time_s: np.ndarray,
    status: np.ndarray,
    xyz_mm: np.ndarray,
    spec: FilterSpec,
    *,
    max_bridge_s: float = 2.0,
    gap_factor: float = 3.0,
) -> TipTrack:
    """One instrument's rows (any order) as a :class:`TipTrack` (rules: module docstring)."""
    time_s = np.asarray(time_s, dtype=np.float64)
    status = np.asarray(status, dtype=str)
    xyz_mm = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
    time_s, status, xyz_mm = order_rows(name, time_s, status, xyz_mm)
    known = (status != "lost") & np.all(np.isfinite(xyz_mm), axis=1)
    n = time_s.size
    weight = np.zeros(n)
    hole = 0.0
    median_dt = math.nan
    segments: list[Segment] = []
    if n >= 2:
        dt = np.diff(time_s)
        median_dt = float(np.median(dt))
        is_hole = dt > gap_factor * median_dt
        step = np.where(is_hole, 0.0, dt)
        # Each sample stands for half of each (non-hole) step beside it.
        weight[:-1] += 0.5 * step
        weight[1:] += 0.5 * step
        hole = float(dt[is_hole].sum())
        fs = spec.resample_hz if spec.resample_hz is not None else 1.0 / median_dt
        idx = np.flatnonzero(known)
        if idx.size:
            # A segment ends where consecutive known samples are further apart than the bridge.
            limit = max(max_bridge_s, gap_factor * median_dt)
            cuts = np.flatnonzero(np.diff(time_s[idx]) > limit) + 1
            for run in np.split(idx, cuts):
                segments.append(make_segment(time_s[run], xyz_mm[run], fs, spec))
    elif n == 1 and known[0]:
        segments.append(make_segment(time_s, xyz_mm, 1.0, FilterSpec(method="none")))
    return TipTrack(
        name=name,
        time_s=time_s,
        status=status,
        xyz_mm=xyz_mm,
        known=known,
        weight_s=weight,
        hole_s=hole,
        median_dt_s=median_dt,
        segments=tuple(segments),
    )
