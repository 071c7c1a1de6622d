"""The seed paper's validation protocol: a tracked tip path against a reference path.

The paper (Testing And Verification) compares the tip trajectory tracked in the video with the
one a robot's encoders recorded at 125 Hz: "we first transform the trajectory retrieved from the
video tracking into the robot base frame. We then synchronize the two datasets [...]. We
eliminate the Euclidian distance between [...] the initial and final points of the trajectories,
in order to align them as closely as possible. We then apply a zero-padding in frequency domain
to equate the sample size [...]. Finally, we apply a norm distance measure between [...] every
corresponding couple [...] to find out the maximal distance". Each step is one function here:

1. :func:`register_rigid`: optional rigid registration into the reference frame (Kabsch);
2. :func:`synchronise` and :func:`find_time_offset`: samples matched by ``time_s``, with an
   optional search of a clock offset;
3. :func:`align_endpoints`: one translation that aligns the start and end points;
4. :func:`resample_zero_padding`: the tracked path resampled to the reference's rate;
5. :func:`error_stats`: max, RMSE and p95 per axis and of the 3D distance.

:func:`evaluate_instrument` runs them for one instrument, :func:`evaluate` for every instrument
of a trajectory, :func:`evaluate_files` from the CSV files. docs/evaluation.md explains each step
and what lapsight decided where the paper is brief.

Units: millimetres in the box frame (docs/formats.md), seconds.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.signal import resample
from scipy.spatial.transform import Rotation

from lapsight.errors import LapsightError
from lapsight.formats import read_robot, read_trajectory, read_truth

ReferenceKind = Literal["robot", "truth", "trajectory"]
FrameSet = Literal["detected", "positioned", "resampled"]

FRAME_SETS: tuple[FrameSet, ...] = ("detected", "positioned", "resampled")
"""The sample sets metrics are given for: ``detected`` frames; ``positioned`` frames (detected or
predicted: every frame with a position, i.e. not lost); ``resampled``: the paper's comparison,
the positioned path resampled to the reference's rate (step 4)."""

TIME_TOLERANCE_S = 2e-6
"""Two times closer than this are the same instant: CSV times have 6 decimals."""

MAX_GAP_SAMPLES = 1.5
"""A path is interpolated between two samples at most this many sample spacings apart; wider
gaps (lost frames, a reference's own gaps) leave the times inside them undefined."""

MIN_SPREAD_MM = 1.0
"""Registration needs a path that spans a plane: the RMS spread of the tracked points along
their second principal axis must reach this, or the rotation is not determined."""

MIN_PAIRS = 3
"""Registration needs at least this many time-matched pairs."""


class EvaluationError(LapsightError):
    """Files that are well formed but cannot be compared: no 3D positions, instruments that do
    not match, time ranges that do not overlap, a path that cannot be registered (exit code 1).
    """

    exit_code = 1


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)
class TipPath:
    """One instrument's tip over time, tracked or reference.

    * ``time_s`` (N,) float64, seconds, strictly increasing;
    * ``xyz_mm`` (N, 3) float64, mm, box frame; NaN where unknown;
    * ``status`` (N,) str: ``detected``, ``predicted`` or ``lost`` per sample (a reference
      path: ``detected`` wherever it has a position, ``lost`` elsewhere).
    """

    time_s: np.ndarray
    xyz_mm: np.ndarray
    status: np.ndarray

    def __post_init__(self) -> None:
        time_s = np.asarray(self.time_s, dtype=np.float64).reshape(-1)
        xyz = np.asarray(self.xyz_mm, dtype=np.float64).reshape(-1, 3)
        status = np.asarray(self.status, dtype=str).reshape(-1)
        if not len(time_s) == len(xyz) == len(status):
            raise ValueError(
                f"time_s, xyz_mm and status lengths differ: {len(time_s)}, {len(xyz)}, "
                f"{len(status)}"
            )
        if not np.isfinite(time_s).all() or (np.diff(time_s) <= 0).any():
            raise ValueError("time_s must be finite and strictly increasing")
        object.__setattr__(self, "time_s", time_s)
        object.__setattr__(self, "xyz_mm", xyz)
        object.__setattr__(self, "status", status)

    @classmethod
    def from_samples(cls, time_s: np.ndarray, xyz_mm: np.ndarray) -> TipPath:
        """A reference path from its samples: ``detected`` where finite, ``lost`` elsewhere."""
        xyz = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
        status = np.where(np.isfinite(xyz).all(axis=1), "detected", "lost")
        return cls(time_s=time_s, xyz_mm=xyz, status=status)

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def positioned(self) -> np.ndarray:
        """(N,) bool: the samples with a position (not lost and no NaN coordinate)."""
        return (self.status != "lost") & np.isfinite(self.xyz_mm).all(axis=1)


@dataclass(frozen=True, slots=True)
class PathSet:
    """The tip paths of one file: ``kind`` (robot, truth or trajectory), ``source`` (the file
    name, for messages) and ``paths``: instrument name -> :class:`TipPath`, in file order."""

    kind: ReferenceKind
    source: str
    paths: Mapping[str, TipPath]

    @property
    def instruments(self) -> tuple[str, ...]:
        return tuple(self.paths)


def _tip_path(
    source: str, name: str, time_s: np.ndarray, xyz_mm: np.ndarray, status: np.ndarray
) -> TipPath:
    """A TipPath from file rows in any order; EvaluationError if two rows share a time."""
    order = np.argsort(time_s, kind="stable")
    time_s = time_s[order]
    same = np.flatnonzero(np.diff(time_s) <= TIME_TOLERANCE_S)
    if same.size:
        raise EvaluationError(
            f"{source}: instrument {name!r} has two rows at time {time_s[same[0]]:.6f} s; "
            "give one row per instrument per time"
        )
    return TipPath(time_s=time_s, xyz_mm=xyz_mm[order], status=status[order])


def detect_kind(path: str | Path) -> ReferenceKind:
    """Which format a CSV file is, from its header: ``trajectory`` (it has ``status``),
    ``truth`` (it has ``visibility``) or else ``robot``.

    A file whose header cannot be read is taken as ``robot``, whose reader then says what is
    wrong with it.
    """
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            head = f.read(64 * 1024)
    except (OSError, UnicodeDecodeError):
        return "robot"
    for row in csv.reader(io.StringIO(head)):
        names = {cell.strip() for cell in row}
        if not names - {""}:
            continue  # a blank line before the header
        if "status" in names:
            return "trajectory"
        if "visibility" in names:
            return "truth"
        return "robot"
    return "robot"


def read_paths(path: str | Path, kind: ReferenceKind | None = None) -> PathSet:
    """Read a robot.csv, truth.csv or trajectory into tip paths (``kind`` None: detected from
    the header). FormatError from the readers for a malformed file."""
    kind = kind or detect_kind(path)
    source = str(path)
    paths: dict[str, TipPath] = {}
    if kind == "trajectory":
        traj = read_trajectory(path)
        for name in traj.instruments:
            traj_rows = traj.for_instrument(name)
            paths[name] = _tip_path(
                source, name, traj_rows.time_s, traj_rows.xyz_mm, traj_rows.status
            )
    elif kind == "truth":
        truth = read_truth(path)
        for name in truth.instruments:
            truth_rows = truth.for_instrument(name)
            status = np.full(len(truth_rows), "detected")
            paths[name] = _tip_path(source, name, truth_rows.time_s, truth_rows.tip_mm, status)
    elif kind == "robot":
        robot = read_robot(path)
        for name in robot.instruments:
            robot_rows = robot.for_instrument(name)
            status = np.full(len(robot_rows), "detected")
            paths[name] = _tip_path(source, name, robot_rows.time_s, robot_rows.xyz_mm, status)
    else:
        raise ValueError(f"kind must be robot, truth or trajectory, got {kind!r}")
    return PathSet(kind=kind, source=source, paths=paths)


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EvaluationOptions:
    """Which optional steps to run.

    * ``register``: step 1, rigid registration of the tracked path into the reference frame;
    * ``time_offset``: step 2's search of a clock offset between the files, within
      +-``max_offset_s`` seconds;
    * ``align``: step 3, the paper's alignment of the start and end points (on by default, as
      the paper always does it; off measures the absolute error in the box frame).
    """

    register: bool = False
    time_offset: bool = False
    max_offset_s: float = 1.0
    align: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_offset_s) and self.max_offset_s > 0):
            raise ValueError(
                f"max_offset_s must be a positive number of seconds, got {self.max_offset_s}"
            )


def _num(value: float) -> float | None:
    """A float for JSON: NaN (no value) becomes None."""
    return None if math.isnan(value) else float(value)


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return (x, y, z)


_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Errors of the tracked tip against the reference over one set of samples.

    ``n`` samples. Per axis, (x, y, z) in mm: ``max_abs_mm`` the largest absolute error (the
    paper's figure), ``rmse_mm`` the root mean square, ``p95_abs_mm`` the 95th percentile of the
    absolute error, ``mean_mm`` the signed mean (the bias, tracked minus reference). Of the 3D
    Euclidean distance, mm: ``max_distance_mm``, ``rmse_distance_mm``, ``p95_distance_mm``.
    All NaN when ``n`` is 0.
    """

    n: int
    max_abs_mm: tuple[float, float, float] = _NAN3
    rmse_mm: tuple[float, float, float] = _NAN3
    p95_abs_mm: tuple[float, float, float] = _NAN3
    mean_mm: tuple[float, float, float] = _NAN3
    max_distance_mm: float = math.nan
    rmse_distance_mm: float = math.nan
    p95_distance_mm: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (NaN as None)."""
        out: dict[str, Any] = {"n": self.n}
        for key in ("max_abs_mm", "rmse_mm", "p95_abs_mm", "mean_mm"):
            out[key] = dict(zip("xyz", (_num(v) for v in getattr(self, key)), strict=True))
        for key in ("max_distance_mm", "rmse_distance_mm", "p95_distance_mm"):
            out[key] = _num(getattr(self, key))
        return out


@dataclass(frozen=True, slots=True)
class RigidTransform:
    """A rotation and translation found by :func:`register_rigid`: ``q = R p + t``, p tracked,
    q reference.

    ``R`` (3, 3) rotation as a tuple of rows; ``t_mm`` (3,) mm; ``angle_deg`` the rotation angle
    and ``axis`` its unit axis (box frame; (0, 0, 1) when the angle is 0); ``rms_mm`` the RMS
    distance of the registered pairs; ``pairs`` how many time-matched pairs it was fitted on.
    """

    R: tuple[tuple[float, float, float], ...]
    t_mm: tuple[float, float, float]
    angle_deg: float
    axis: tuple[float, float, float]
    rms_mm: float
    pairs: int

    def apply(self, xyz_mm: np.ndarray) -> np.ndarray:
        """(N, 3) mm points mapped into the reference frame (NaN stays NaN)."""
        return np.asarray(xyz_mm, dtype=np.float64) @ np.asarray(self.R).T + np.asarray(self.t_mm)

    def to_dict(self) -> dict[str, Any]:
        return {
            "R": [list(row) for row in self.R],
            "t_mm": list(self.t_mm),
            "angle_deg": self.angle_deg,
            "axis": list(self.axis),
            "rms_mm": self.rms_mm,
            "pairs": self.pairs,
        }


@dataclass(frozen=True, slots=True)
class FrameCounts:
    """How one instrument's trajectory rows split.

    ``rows`` in the trajectory; ``detected``, ``predicted``, ``lost`` by status; excluded from
    the metrics: the lost ones, ``nan_position`` (detected or predicted rows with a NaN
    coordinate) and ``outside_reference`` (rows with a position at a time the reference does
    not cover).
    """

    rows: int
    detected: int
    predicted: int
    lost: int
    nan_position: int
    outside_reference: int

    @property
    def excluded(self) -> int:
        """Rows left out of the metrics: lost, NaN or outside the reference."""
        return self.lost + self.nan_position + self.outside_reference


@dataclass(frozen=True, slots=True, eq=False)
class ComparedSeries:
    """What was compared for one instrument, for plots and custom analyses.

    * ``time_s`` (N,) float64 s: the trajectory's rows (time offset applied);
    * ``status`` (N,) str: their status;
    * ``tracked_mm`` (N, 3) float64 mm: the tracked tip after registration and alignment, NaN
      where it has no position;
    * ``reference_mm`` (N, 3) float64 mm: the reference at those times (step 2), NaN where it is
      not defined;
    * ``reference_time_s`` (M,), ``reference_xyz_mm`` (M, 3): the reference's own samples
      over the trajectory's time span.
    """

    time_s: np.ndarray
    status: np.ndarray
    tracked_mm: np.ndarray
    reference_mm: np.ndarray
    reference_time_s: np.ndarray
    reference_xyz_mm: np.ndarray

    @property
    def error_mm(self) -> np.ndarray:
        """(N, 3) float64 mm: tracked minus reference, NaN where either is unknown."""
        return self.tracked_mm - self.reference_mm


@dataclass(frozen=True, slots=True, eq=False)
class InstrumentEvaluation:
    """The protocol's result for one instrument.

    ``counts`` the rows and the exclusions; ``registration`` step 1's transform (None when not
    asked); ``alignment_mm`` step 3's translation added to the tracked path (None when not
    asked or nothing to align); ``detected``, ``positioned``, ``resampled`` the metrics per
    frame set (see :data:`FRAME_SETS`); ``series`` the compared samples.
    """

    instrument: str
    counts: FrameCounts
    registration: RigidTransform | None
    alignment_mm: tuple[float, float, float] | None
    detected: ErrorStats
    positioned: ErrorStats
    resampled: ErrorStats
    series: ComparedSeries = field(repr=False)

    def stats(self, frame_set: FrameSet) -> ErrorStats:
        """The metrics of one of :data:`FRAME_SETS`."""
        if frame_set not in FRAME_SETS:
            raise ValueError(f"frame_set must be one of {', '.join(FRAME_SETS)}, got {frame_set!r}")
        return getattr(self, frame_set)

    def to_dict(self) -> dict[str, Any]:
        return {
            "counts": asdict(self.counts) | {"excluded": self.counts.excluded},
            "registration": None if self.registration is None else self.registration.to_dict(),
            "alignment_mm": None if self.alignment_mm is None else list(self.alignment_mm),
            "frame_sets": {name: self.stats(name).to_dict() for name in FRAME_SETS},
        }


@dataclass(frozen=True, slots=True, eq=False)
class Evaluation:
    """The protocol's result for a trajectory against a reference.

    ``trajectory`` and ``reference`` the sources (file names); ``reference_kind`` robot, truth
    or trajectory; ``time_offset_s`` the clock offset found (tracked time + offset = reference
    time; None when not searched); ``instruments`` one result per tracked instrument, in the
    trajectory's order; ``reference_only`` instruments the reference has but the trajectory
    does not.
    """

    trajectory: str
    reference: str
    reference_kind: ReferenceKind
    options: EvaluationOptions
    time_offset_s: float | None
    instruments: tuple[InstrumentEvaluation, ...]
    reference_only: tuple[str, ...] = ()

    def instrument(self, name: str) -> InstrumentEvaluation:
        """The result of instrument ``name`` (KeyError if it was not evaluated)."""
        for result in self.instruments:
            if result.instrument == name:
                return result
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``json.dumps(..., allow_nan=False)`` works on it)."""
        return {
            "trajectory": self.trajectory,
            "reference": self.reference,
            "reference_kind": self.reference_kind,
            "options": asdict(self.options),
            "time_offset_s": self.time_offset_s,
            "instruments": {r.instrument: r.to_dict() for r in self.instruments},
            "reference_only": list(self.reference_only),
        }


# --------------------------------------------------------------------------------------------
# Sampling helpers
# --------------------------------------------------------------------------------------------


def sample_spacing(time_s: np.ndarray) -> float:
    """The nominal spacing of samples at ``time_s`` (s): the median step, refined over the
    whole span so that rounding of the times to 6 decimals cannot drift a long grid."""
    time_s = np.asarray(time_s, dtype=np.float64)
    if time_s.size < 2:
        return math.nan
    step = float(np.median(np.diff(time_s)))
    span = float(time_s[-1] - time_s[0])
    return span / max(round(span / step), 1)


def _defined(time_s: np.ndarray, at_s: np.ndarray, spacing: float) -> np.ndarray:
    """(K,) bool: the times ``at_s`` a path sampled at ``time_s`` is defined at: inside its
    span, and either on a sample or between two at most MAX_GAP_SAMPLES spacings apart."""
    n = time_s.size
    if n == 0:
        return np.zeros(at_s.shape, dtype=bool)
    inside = (at_s >= time_s[0] - TIME_TOLERANCE_S) & (at_s <= time_s[-1] + TIME_TOLERANCE_S)
    if n == 1:
        return inside
    left = np.clip(np.searchsorted(time_s, at_s + TIME_TOLERANCE_S, side="right") - 1, 0, n - 1)
    right = np.minimum(left + 1, n - 1)
    on_sample = np.abs(time_s[left] - at_s) <= TIME_TOLERANCE_S
    short_gap = time_s[right] - time_s[left] <= MAX_GAP_SAMPLES * spacing + TIME_TOLERANCE_S
    return inside & (on_sample | short_gap)


def _interp(time_s: np.ndarray, xyz_mm: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at_s, time_s, xyz_mm[:, k]) for k in range(3)], axis=1)


@dataclass(frozen=True, slots=True, eq=False)
class _Grid:
    """A tracked path on a uniform time grid: ``time_s`` (G,), ``xyz_mm`` (G, 3) with gaps
    filled linearly, ``valid`` (G,) False inside gaps, ``spacing_s``."""

    time_s: np.ndarray
    xyz_mm: np.ndarray
    valid: np.ndarray
    spacing_s: float


#: A uniform grid may have at most this many samples per row of the path (more: a hole in the
#: time stamps, refused rather than filled).
MAX_GRID_PER_ROW = 10


def _uniform_grid(path: TipPath) -> _Grid | None:
    """The positioned samples of ``path`` on a uniform grid at the path's own spacing, from its
    first to its last positioned sample (None if it has fewer than two)."""
    ok = path.positioned
    t, xyz = path.time_s[ok], path.xyz_mm[ok]
    spacing = sample_spacing(path.time_s)
    if t.size < 2:
        return None
    count = round((t[-1] - t[0]) / spacing) + 1
    if count > MAX_GRID_PER_ROW * path.time_s.size + 1000:
        # A hole in the time stamps (a clock that jumped): the grid would be sized by the hole.
        k = int(np.argmax(np.diff(path.time_s)))
        raise EvaluationError(
            f"the time stamps jump {path.time_s[k + 1] - path.time_s[k]:.6g} s between "
            f"{path.time_s[k]:.6f} s and {path.time_s[k + 1]:.6f} s: the protocol puts the "
            f"whole path on one grid of {spacing:.4g} s steps, which would take {count} "
            "samples; evaluate the rows before and after the jump separately"
        )
    grid = t[0] + np.arange(count) * spacing
    return _Grid(grid, _interp(t, xyz, grid), _defined(t, grid, spacing), spacing)


# --------------------------------------------------------------------------------------------
# The protocol's steps
# --------------------------------------------------------------------------------------------


def synchronise(reference: TipPath, time_s: np.ndarray) -> np.ndarray:
    """Step 2, synchronisation: the reference's tip at the times ``time_s`` (s).

    The paper synchronises the 125 Hz robot log with the 25 fps video; here samples are matched
    by ``time_s`` (never by frame, docs/formats.md) and the reference is interpolated linearly
    to each time, which at 125 Hz is well below a millimetre for a hand-speed tip. Returns
    (K, 3) float64 mm, NaN at times outside the reference or inside a gap of it.
    """
    at = np.asarray(time_s, dtype=np.float64).reshape(-1)
    ok = reference.positioned
    t, xyz = reference.time_s[ok], reference.xyz_mm[ok]
    out = np.full((at.size, 3), np.nan)
    if t.size == 0:
        return out
    defined = _defined(t, at, sample_spacing(reference.time_s))
    if t.size == 1:
        out[defined] = xyz[0]
    else:
        out[defined] = _interp(t, xyz, at[defined])
    return out


def _speed(grid_xyz: np.ndarray, valid: np.ndarray, spacing_s: float, window: int) -> np.ndarray:
    """(G-1,) tip speed in mm/s between grid samples, averaged over ``window`` steps; NaN where
    a step touches a gap."""
    step = np.linalg.norm(np.diff(grid_xyz, axis=0), axis=1) / spacing_s
    ok = valid[1:] & valid[:-1] & np.isfinite(step)
    kernel = np.ones(window)
    total = np.convolve(np.where(ok, step, 0.0), kernel, mode="same")
    count = np.convolve(ok.astype(np.float64), kernel, mode="same")
    return np.where(count == window, total / np.maximum(count, 1), np.nan)


def find_time_offset(
    pairs: Sequence[tuple[TipPath, TipPath]],
    max_offset_s: float = 1.0,
    smooth_s: float = 0.2,
) -> float:
    """Step 2's optional clock-offset search: the offset (s) that best lines up the tracked
    and reference tips' speeds (tracked time + offset = reference time).

    ``pairs`` (tracked, reference) per instrument: one offset for all, as they share the video's
    clock. Speed is used because it does not change under the rigid transform of step 1, so the
    search can run before registration. For each candidate offset (a reference sample step
    apart, within +-``max_offset_s``) the reference is interpolated to the tracked grid shifted
    by it, both speeds are averaged over ``smooth_s`` and their Pearson correlation is pooled
    over the instruments; the best offset is refined by a parabola through its neighbours.
    Raises EvaluationError if the tips hardly move, or the best offset is at the edge of the
    range.
    """
    grids: list[tuple[_Grid, np.ndarray, TipPath, int]] = []
    steps: list[float] = []
    for tracked, reference in pairs:
        grid = _uniform_grid(tracked)
        if grid is None:
            continue
        window = min(max(1, round(smooth_s / grid.spacing_s)), len(grid.time_s) - 1)
        speed = _speed(grid.xyz_mm, grid.valid, grid.spacing_s, window)
        grids.append((grid, speed, reference, window))
        steps.append(sample_spacing(reference.time_s[reference.positioned]))
    finite_steps = [s for s in steps if math.isfinite(s)]
    if not grids or not finite_steps:
        raise EvaluationError(
            "cannot search a time offset: no instrument has two positions in both files"
        )
    step = min(finite_steps)
    lags = np.arange(-round(max_offset_s / step), round(max_offset_s / step) + 1) * step

    scores = np.full(lags.size, -np.inf)
    overlap = np.zeros(lags.size, dtype=int)
    for i, lag in enumerate(lags):
        a_parts, b_parts = [], []
        for grid, speed, reference, window in grids:
            ref = synchronise(reference, grid.time_s + lag)
            ref_speed = _speed(ref, np.isfinite(ref).all(axis=1), grid.spacing_s, window)
            both = np.isfinite(speed) & np.isfinite(ref_speed)
            a_parts.append(speed[both])
            b_parts.append(ref_speed[both])
        a, b = np.concatenate(a_parts), np.concatenate(b_parts)
        overlap[i] = a.size
        if a.size < 2:
            continue
        a, b = a - a.mean(), b - b.mean()
        norm = math.sqrt(float(a @ a) * float(b @ b))
        if norm > 1e-9 * max(a.size, 1):
            scores[i] = float(a @ b) / norm
    # An offset that leaves little overlap could win on a few samples: keep those with at
    # least half the best overlap.
    scores[overlap < max(10, overlap.max() // 2)] = -np.inf
    if not np.isfinite(scores).any():
        raise EvaluationError(
            "cannot search a time offset: the tips hardly move, or the files overlap too little "
            f"in time within +-{max_offset_s:g} s; run without --time-offset"
        )
    best = int(np.argmax(scores))
    if best in (0, lags.size - 1) or not np.isfinite(scores[[best - 1, best + 1]]).all():
        raise EvaluationError(
            f"the best time offset is at the edge of the search range (+-{max_offset_s:g} s); "
            "widen --max-offset"
        )
    # Parabola through the peak and its neighbours: sub-step offset.
    c_m, c_0, c_p = scores[best - 1], scores[best], scores[best + 1]
    curvature = c_m - 2 * c_0 + c_p
    shift = 0.5 * (c_m - c_p) / curvature if curvature < 0 else 0.0
    return float(lags[best] + shift * step)


def register_rigid(tracked_mm: np.ndarray, reference_mm: np.ndarray) -> RigidTransform:
    """Step 1, "transform the trajectory retrieved from the video tracking into the robot base
    frame": the rotation R and translation t minimising sum |R p + t - q|^2 over time-matched
    pairs (p tracked, q reference), by Kabsch's SVD (Umeyama without scale).

    ``tracked_mm``, ``reference_mm`` (N, 3) mm, finite, row i of one matching row i of the
    other. Raises EvaluationError with fewer than :data:`MIN_PAIRS` pairs or a path that does not
    span a plane (the rotation about a line is not determined).
    """
    P = np.asarray(tracked_mm, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(reference_mm, dtype=np.float64).reshape(-1, 3)
    if len(P) < MIN_PAIRS:
        raise EvaluationError(
            f"cannot register: {len(P)} time-matched pair(s), at least {MIN_PAIRS} are needed"
        )
    mu_p, mu_q = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - mu_p, Q - mu_q
    spread = np.linalg.svd(Pc, compute_uv=False) / math.sqrt(len(P))
    if spread[1] < MIN_SPREAD_MM:
        raise EvaluationError(
            f"cannot register: the tracked path is nearly a point or a straight line (RMS "
            f"spread {spread[0]:.2f}, {spread[1]:.2f} mm along its two main axes; at least "
            f"{MIN_SPREAD_MM:g} mm across is needed), so the rotation is not determined; run "
            "without --register"
        )
    H = Pc.T @ Qc  # cross-covariance, 3 x 3
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) > 0 else -1.0  # a rotation, never a reflection
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = mu_q - R @ mu_p
    rotvec = Rotation.from_matrix(R).as_rotvec()  # angle from the rotation vector: stable at 0
    angle = float(np.linalg.norm(rotvec))
    axis = rotvec / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    residual = P @ R.T + t - Q
    return RigidTransform(
        R=tuple(_triple(row) for row in R),
        t_mm=_triple(t),
        angle_deg=math.degrees(angle),
        axis=_triple(axis),
        rms_mm=float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))),
        pairs=len(P),
    )


def align_endpoints(tracked_mm: np.ndarray, reference_mm: np.ndarray) -> np.ndarray:
    """Step 3, "eliminate the Euclidian distance between [...] robot recorded and tracked
    trajectories considering the initial and final points": the translation (3,) mm to add to
    the tracked path.

    ``tracked_mm``, ``reference_mm`` (N, 3) mm time-matched pairs in time order; their first
    and last rows are the start and end points. One translation cannot zero two distances, so
    this is the one that minimises their sum of squares: the mean of the start and end
    differences (reference minus tracked). N = 1 uses the one pair.
    """
    P = np.asarray(tracked_mm, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(reference_mm, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise ValueError("align_endpoints needs at least one pair")
    ends = [0, len(P) - 1] if len(P) > 1 else [0]
    return np.mean(Q[ends] - P[ends], axis=0)


def resample_zero_padding(xyz: np.ndarray, num: int) -> np.ndarray:
    """Step 4, "a zero-padding in frequency domain to equate the sample size": ``xyz`` (N, D)
    uniformly spaced samples resampled to ``num`` samples over the same span, the first and
    last kept at the first and last input instants (output spacing (N-1)/(num-1) inputs).

    The zero padding is scipy.signal.resample's. Its FFT takes the signal as periodic, and a
    path that does not end where it started would jump at the wrap and ring (Gibbs) along the
    whole path, centimetres at its ends. So the straight line from the first to the last sample
    is taken out first and the rest extended by odd reflection, which is smooth across the wrap,
    and the line is put back after: exact for a line plus sines of period 2(N-1)/k samples
    below the Nyquist rate, a few hundredths of a millimetre on a generic smooth hand path.
    """
    x = np.asarray(xyz, dtype=np.float64)
    squeeze = x.ndim == 1
    x = x.reshape(len(x), -1)
    n = len(x)
    if num < 2 or n < 2:
        raise ValueError(f"resampling needs at least 2 samples in and out, got {n} and {num}")
    if not np.isfinite(x).all():
        raise ValueError("resampling needs finite samples; fill the gaps first")
    line_in = np.linspace(0.0, 1.0, n)[:, None] * (x[-1] - x[0]) + x[0]
    r = x - line_in
    extended = np.concatenate([r, -r[-2:0:-1]], axis=0)  # odd about both ends: period 2(n-1)
    fine = resample(extended, 2 * (num - 1), axis=0)[:num]
    line_out = np.linspace(0.0, 1.0, num)[:, None] * (x[-1] - x[0]) + x[0]
    out = fine + line_out
    return out[:, 0] if squeeze else out


def error_stats(error_mm: np.ndarray) -> ErrorStats:
    """Step 5, the metrics: of ``error_mm`` (N, 3) mm (tracked minus reference, finite rows),
    the max absolute error per axis (the paper reports these: 1.5 mm in x, 4 in y, 3 in z),
    RMSE, p95, mean per axis, and max, RMSE and p95 of the 3D distance ("the maximal
    distance between the two trajectories")."""
    e = np.asarray(error_mm, dtype=np.float64).reshape(-1, 3)
    if len(e) == 0:
        return ErrorStats(n=0)
    a = np.abs(e)
    d = np.linalg.norm(e, axis=1)
    return ErrorStats(
        n=len(e),
        max_abs_mm=_triple(a.max(axis=0)),
        rmse_mm=_triple(np.sqrt(np.mean(e**2, axis=0))),
        p95_abs_mm=_triple(np.percentile(a, 95, axis=0)),
        mean_mm=_triple(e.mean(axis=0)),
        max_distance_mm=float(d.max()),
        rmse_distance_mm=float(np.sqrt(np.mean(d**2))),
        p95_distance_mm=float(np.percentile(d, 95)),
    )


def resampled_errors(tracked: TipPath, reference: TipPath) -> np.ndarray:
    """Steps 4 and 5 as the paper pairs them: the tracked path's positioned samples (gaps from
    lost frames filled linearly) put on a uniform grid at their own rate, resampled by
    :func:`resample_zero_padding` to the reference's rate, and compared with the reference at
    the resampled instants. Returns (M, 3) mm errors (tracked minus reference) of the resampled
    samples that are neither inside a gap of the trajectory nor outside the reference."""
    grid = _uniform_grid(tracked)
    ref_ok = reference.positioned
    ref_spacing = sample_spacing(reference.time_s[ref_ok])
    if grid is None or not math.isfinite(ref_spacing):
        return np.empty((0, 3))
    span = grid.time_s[-1] - grid.time_s[0]
    num = round(span / ref_spacing) + 1
    fine = resample_zero_padding(grid.xyz_mm, num)
    fine_t = grid.time_s[0] + np.linspace(0.0, span, num)
    # A resampled instant counts only if both grid samples around it are real, not gap fill.
    pos = (fine_t - grid.time_s[0]) / grid.spacing_s
    last = len(grid.time_s) - 1
    lo = np.clip(np.floor(pos + 1e-6).astype(int), 0, last)
    hi = np.clip(np.ceil(pos - 1e-6).astype(int), 0, last)
    ref = synchronise(reference, fine_t)
    keep = grid.valid[lo] & grid.valid[hi] & np.isfinite(ref).all(axis=1)
    return fine[keep] - ref[keep]


# --------------------------------------------------------------------------------------------
# The whole protocol
# --------------------------------------------------------------------------------------------


def _shifted(path: TipPath, offset_s: float) -> TipPath:
    if offset_s == 0.0:
        return path
    return TipPath(time_s=path.time_s + offset_s, xyz_mm=path.xyz_mm, status=path.status)


def evaluate_instrument(
    tracked: TipPath,
    reference: TipPath,
    options: EvaluationOptions | None = None,
    *,
    instrument: str = "",
    time_offset_s: float = 0.0,
) -> InstrumentEvaluation:
    """The protocol for one instrument: ``tracked`` against ``reference``.

    ``time_offset_s`` is added to the tracked times first (see :func:`find_time_offset`).
    Then step 2 (the reference at the tracked times), step 1 if ``options.register`` (fitted on
    detected frames' pairs, or every positioned frame's if fewer than :data:`MIN_PAIRS` are
    detected), step 3 if ``options.align`` (on the first and last positioned pairs), step 5 on
    the detected and positioned frames, and steps 4-5 for the ``resampled`` set. Steps run in
    this order because registration needs time-matched pairs.
    """
    options = options or EvaluationOptions()
    if len(tracked) == 0:
        raise ValueError("the tracked path has no samples")
    tracked = _shifted(tracked, time_offset_s)
    status = tracked.status
    xyz = tracked.xyz_mm.copy()
    has_position = status != "lost"
    finite = np.isfinite(xyz).all(axis=1)
    ref_at = synchronise(reference, tracked.time_s)
    matched = has_position & finite & np.isfinite(ref_at).all(axis=1)
    detected = matched & (status == "detected")

    registration = None
    if options.register:
        fit = detected if detected.sum() >= MIN_PAIRS else matched
        try:
            registration = register_rigid(xyz[fit], ref_at[fit])
        except EvaluationError as exc:
            raise EvaluationError(f"instrument {instrument!r}: {exc}") from None
        xyz = registration.apply(xyz)

    alignment = None
    if options.align and matched.any():
        alignment = align_endpoints(xyz[matched], ref_at[matched])
        xyz = xyz + alignment

    xyz[~(has_position & finite)] = np.nan
    error = xyz - ref_at
    aligned = TipPath(time_s=tracked.time_s, xyz_mm=xyz, status=status)

    span = (reference.time_s >= tracked.time_s[0] - TIME_TOLERANCE_S) & (
        reference.time_s <= tracked.time_s[-1] + TIME_TOLERANCE_S
    )
    counts = FrameCounts(
        rows=len(tracked),
        detected=int((status == "detected").sum()),
        predicted=int((status == "predicted").sum()),
        lost=int((~has_position).sum()),
        nan_position=int((has_position & ~finite).sum()),
        outside_reference=int((has_position & finite & ~matched).sum()),
    )
    return InstrumentEvaluation(
        instrument=instrument,
        counts=counts,
        registration=registration,
        alignment_mm=None if alignment is None else _triple(alignment),
        detected=error_stats(error[detected]),
        positioned=error_stats(error[matched]),
        resampled=error_stats(resampled_errors(aligned, reference)),
        series=ComparedSeries(
            time_s=tracked.time_s,
            status=status,
            tracked_mm=xyz,
            reference_mm=ref_at,
            reference_time_s=reference.time_s[span],
            reference_xyz_mm=reference.xyz_mm[span],
        ),
    )


def _check_inputs(tracked: PathSet, reference: PathSet) -> tuple[str, ...]:
    """EvaluationError for inputs that cannot be compared; the reference-only instruments."""
    if not any(p.positioned.any() for p in tracked.paths.values()):
        raise EvaluationError(
            f"{tracked.source}: the trajectory has no 3D positions (x_mm, y_mm, z_mm are nan "
            "or the status is lost in every row), so there is nothing to compare; was it "
            "tracked before the 3D estimator? Give a trajectory with 3D tip positions"
        )
    if not any(p.positioned.any() for p in reference.paths.values()):
        raise EvaluationError(f"{reference.source}: the reference has no 3D positions")
    missing = [name for name in tracked.instruments if name not in reference.paths]
    if missing:
        raise EvaluationError(
            f"instrument(s) {', '.join(map(repr, missing))} of {tracked.source} are not in "
            f"{reference.source}, which has {', '.join(map(repr, reference.instruments))}; "
            "both files must name the instruments alike"
        )
    return tuple(name for name in reference.instruments if name not in tracked.paths)


def _check_overlap(tracked: PathSet, reference: PathSet, offset_s: float, slack_s: float) -> None:
    for name, path in tracked.paths.items():
        ref = reference.paths[name]
        ok = ref.positioned
        if not ok.any():
            raise EvaluationError(
                f"instrument {name!r}: {reference.source} has no 3D positions for it"
            )
        t0, t1 = path.time_s[0] + offset_s, path.time_s[-1] + offset_s
        r0, r1 = ref.time_s[ok][0], ref.time_s[ok][-1]
        if t1 < r0 - slack_s - TIME_TOLERANCE_S or t0 > r1 + slack_s + TIME_TOLERANCE_S:
            shift = f" (with the time offset {offset_s:+.3f} s)" if offset_s else ""
            raise EvaluationError(
                f"instrument {name!r}: the time ranges do not overlap: {tracked.source} covers "
                f"{t0:.3f}-{t1:.3f} s{shift}, {reference.source} {r0:.3f}-{r1:.3f} s; "
                "are they from the same session?"
            )


def evaluate(
    tracked: PathSet,
    reference: PathSet,
    options: EvaluationOptions | None = None,
) -> Evaluation:
    """The protocol for every instrument of ``tracked`` against ``reference``.

    Raises EvaluationError if the trajectory has no 3D positions, names an instrument the
    reference does not have, or does not overlap the reference in time, and as the steps do.
    """
    options = options or EvaluationOptions()
    reference_only = _check_inputs(tracked, reference)
    offset = 0.0
    if options.time_offset:
        _check_overlap(tracked, reference, 0.0, options.max_offset_s)
        pairs = [(path, reference.paths[name]) for name, path in tracked.paths.items()]
        offset = find_time_offset(pairs, options.max_offset_s)
    _check_overlap(tracked, reference, offset, 0.0)
    results = tuple(
        evaluate_instrument(
            path, reference.paths[name], options, instrument=name, time_offset_s=offset
        )
        for name, path in tracked.paths.items()
    )
    return Evaluation(
        trajectory=tracked.source,
        reference=reference.source,
        reference_kind=reference.kind,
        options=options,
        time_offset_s=offset if options.time_offset else None,
        instruments=results,
        reference_only=reference_only,
    )


def evaluate_files(
    trajectory: str | Path,
    reference: str | Path,
    options: EvaluationOptions | None = None,
) -> Evaluation:
    """The protocol from files: a trajectory CSV against a robot.csv, truth.csv or another
    trajectory (told apart by their headers). FormatError for a malformed file."""
    return evaluate(read_paths(trajectory, "trajectory"), read_paths(reference), options)
