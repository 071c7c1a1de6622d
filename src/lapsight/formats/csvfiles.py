"""Readers and writers of lapsight's CSV files: ``truth.csv``, ``robot.csv`` and trajectories.

docs/formats.md is the contract these follow; users' own scripts read and write the same files, so
columns are always found by header name and new optional columns may only ever be appended.

Conventions: positions are in the box frame (origin at the centre of the pad's top surface, x to
the trainee's right, y away from the trainee, z up), millimetres; pixels are raw (distorted) image
pixels in OpenCV's convention ((0, 0) is the centre of the top-left pixel, u right, v down); times
are seconds.

Writers are context managers. They write the header on open, buffer whole lines in memory and hand
them to the operating system at least once a second (checked on each write) and on close, so a
reader opening the file meanwhile sees only whole lines and at most about a second of lag. Readers
return frozen dataclasses of numpy arrays and raise :class:`~lapsight.errors.FormatError` naming
the file, line and column of anything that does not follow the contract.
"""

from __future__ import annotations

import contextlib
import csv
import difflib
import gc
import io
import math
import operator
import os
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike

from lapsight.errors import FormatError, OutputError

CORNER_COLUMNS: tuple[str, ...] = (
    "c0_u",
    "c0_v",
    "c1_u",
    "c1_v",
    "c2_u",
    "c2_v",
    "c3_u",
    "c3_v",
)
"""The band outline's four corners in raw image pixels, u then v of c0..c3 (blank = none)."""

TRUTH_COLUMNS: tuple[str, ...] = (
    "frame",
    "time_s",
    "instrument",
    "x_mm",
    "y_mm",
    "z_mm",
    "visibility",
    *CORNER_COLUMNS,
)
"""The columns of ``truth.csv``, in the order lapsight writes them."""

ROBOT_COLUMNS: tuple[str, ...] = ("time_s", "instrument", "x_mm", "y_mm", "z_mm")
"""The columns of ``robot.csv``, in the order lapsight writes them."""

TRAJECTORY_COLUMNS: tuple[str, ...] = (
    "frame",
    "time_s",
    "instrument",
    "status",
    "x_mm",
    "y_mm",
    "z_mm",
    "u_px",
    "v_px",
)
"""The required columns of a trajectory; :data:`CORNER_COLUMNS` may follow them."""

SD_COLUMNS: tuple[str, ...] = ("sd_x_mm", "sd_y_mm", "sd_z_mm")
"""Optional trajectory columns after the corners: the tip's standard deviation per axis (mm)."""

VISIBILITY: tuple[str, ...] = ("visible", "partial", "occluded", "out_of_view")
"""The values of ``truth.csv``'s ``visibility`` column (defined in docs/formats.md)."""

STATUS: tuple[str, ...] = ("detected", "predicted", "lost")
"""The values of a trajectory's ``status`` column."""
DETECTED, PREDICTED, LOST = STATUS
"""A band's status (the 2D tracker's, and a tip's in 3D), as the trajectory spells it: the one
place these words are defined."""

FLUSH_INTERVAL_S = 1.0
"""Writers hand buffered lines to the operating system at least this often (seconds)."""

# A long burst of writes inside one second (write_many of a whole recording) must not grow the
# buffer without bound, so writers also flush once this many characters are pending.
_MAX_PENDING_CHARS = 1 << 20

# How much of a bad cell to quote in an error message: enough to recognise it, not a whole line.
_QUOTE_CHARS = 40

_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1


class TruncatedFileWarning(UserWarning):
    """A CSV file ended in a partial line (its writer stopped mid-write); that line was ignored."""


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def _as_array(value: Any, dtype: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    """``value`` as an array of ``dtype`` and shape ``(N, *shape_tail)``, or ValueError."""
    array = np.asarray(value, dtype=dtype)
    if array.size == 0:
        array = array.reshape((0, *shape_tail))  # [] is a fine empty column of any shape
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        wanted = ", ".join(["N", *(str(n) for n in shape_tail)])
        raise ValueError(f"{name} must have shape ({wanted}), got {array.shape}")
    return array


def _check_lengths(table: object, names: Sequence[str]) -> None:
    lengths = {name: len(getattr(table, name)) for name in names}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"table fields have different lengths: {lengths}")


def _first_appearance(names: np.ndarray) -> tuple[str, ...]:
    """The distinct values of ``names`` in the order they first appear."""
    unique, first = np.unique(names, return_index=True)
    return tuple(str(unique[i]) for i in np.argsort(first, kind="stable"))


# eq=False: the fields are numpy arrays, whose == is elementwise, so a generated __eq__ (and the
# __hash__ frozen would add) could only raise; tables compare by identity instead.
@dataclass(frozen=True, slots=True, eq=False)
class TruthTable:
    """The rows of a ``truth.csv``: the true tip and band outline per frame per instrument.

    Fields (N rows, in file order):

    * ``frame`` (N,) int64: video frame index (frame i is at time i / fps);
    * ``time_s`` (N,) float64, seconds;
    * ``instrument`` (N,) str (numpy unicode): instrument name, e.g. ``"left"``;
    * ``tip_mm`` (N, 3) float64, mm: the tip in the box frame;
    * ``visibility`` (N,) str: one of :data:`VISIBILITY`;
    * ``corners_px`` (N, 4, 2) float64, raw image pixels (u, v): the band outline c0..c3, NaN
      where a corner is off the image.
    """

    frame: np.ndarray
    time_s: np.ndarray
    instrument: np.ndarray
    tip_mm: np.ndarray
    visibility: np.ndarray
    corners_px: np.ndarray

    def __post_init__(self) -> None:
        # Normalise dtypes and shapes once so every consumer can rely on the documented ones.
        object.__setattr__(self, "frame", _as_array(self.frame, np.int64, (), "frame"))
        object.__setattr__(self, "time_s", _as_array(self.time_s, np.float64, (), "time_s"))
        object.__setattr__(self, "instrument", _as_array(self.instrument, str, (), "instrument"))
        object.__setattr__(self, "tip_mm", _as_array(self.tip_mm, np.float64, (3,), "tip_mm"))
        object.__setattr__(self, "visibility", _as_array(self.visibility, str, (), "visibility"))
        corners = _as_array(self.corners_px, np.float64, (4, 2), "corners_px")
        object.__setattr__(self, "corners_px", corners)
        _check_lengths(
            self, ("frame", "time_s", "instrument", "tip_mm", "visibility", "corners_px")
        )

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def instruments(self) -> tuple[str, ...]:
        """The instrument names, in order of first appearance."""
        return _first_appearance(self.instrument)

    def for_instrument(self, name: str) -> TruthTable:
        """The rows of instrument ``name`` (an empty table if it has none), in file order."""
        keep = self.instrument == name
        return TruthTable(
            frame=self.frame[keep],
            time_s=self.time_s[keep],
            instrument=self.instrument[keep],
            tip_mm=self.tip_mm[keep],
            visibility=self.visibility[keep],
            corners_px=self.corners_px[keep],
        )


@dataclass(frozen=True, slots=True, eq=False)
class RobotTable:
    """The rows of a ``robot.csv``: tip positions sampled at 125 Hz, like a robot's encoders.

    Fields (N rows, in file order, which is sorted by time then instrument):

    * ``time_s`` (N,) float64, seconds;
    * ``instrument`` (N,) str (numpy unicode): instrument name;
    * ``xyz_mm`` (N, 3) float64, mm: the tip in the box frame.
    """

    time_s: np.ndarray
    instrument: np.ndarray
    xyz_mm: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "time_s", _as_array(self.time_s, np.float64, (), "time_s"))
        object.__setattr__(self, "instrument", _as_array(self.instrument, str, (), "instrument"))
        object.__setattr__(self, "xyz_mm", _as_array(self.xyz_mm, np.float64, (3,), "xyz_mm"))
        _check_lengths(self, ("time_s", "instrument", "xyz_mm"))

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def instruments(self) -> tuple[str, ...]:
        """The instrument names, in order of first appearance."""
        return _first_appearance(self.instrument)

    def for_instrument(self, name: str) -> RobotTable:
        """The rows of instrument ``name`` (an empty table if it has none), in file order."""
        keep = self.instrument == name
        return RobotTable(
            time_s=self.time_s[keep], instrument=self.instrument[keep], xyz_mm=self.xyz_mm[keep]
        )


@dataclass(frozen=True, slots=True, eq=False)
class TrajectoryTable:
    """The rows of a trajectory (tracker output, lapsight's or another tracker's).

    Fields (N rows, in file order):

    * ``frame`` (N,) int64: video frame index;
    * ``time_s`` (N,) float64, seconds (the time base that counts when comparing trajectories);
    * ``instrument`` (N,) str (numpy unicode): instrument name;
    * ``status`` (N,) str: one of :data:`STATUS`;
    * ``xyz_mm`` (N, 3) float64, mm: the tip in the box frame, NaN when unknown (always when lost);
    * ``uv_px`` (N, 2) float64, raw image pixels: the band's image centroid, NaN when unknown;
    * ``corners_px`` (N, 4, 2) float64 raw image pixels, NaN where blank, or None when the file
      has no corner columns;
    * ``extra``: the file's other columns, name -> (N,) str array of the raw (stripped) cells.
    """

    frame: np.ndarray
    time_s: np.ndarray
    instrument: np.ndarray
    status: np.ndarray
    xyz_mm: np.ndarray
    uv_px: np.ndarray
    corners_px: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", _as_array(self.frame, np.int64, (), "frame"))
        object.__setattr__(self, "time_s", _as_array(self.time_s, np.float64, (), "time_s"))
        object.__setattr__(self, "instrument", _as_array(self.instrument, str, (), "instrument"))
        object.__setattr__(self, "status", _as_array(self.status, str, (), "status"))
        object.__setattr__(self, "xyz_mm", _as_array(self.xyz_mm, np.float64, (3,), "xyz_mm"))
        object.__setattr__(self, "uv_px", _as_array(self.uv_px, np.float64, (2,), "uv_px"))
        names = ["frame", "time_s", "instrument", "status", "xyz_mm", "uv_px"]
        if self.corners_px is not None:
            corners = _as_array(self.corners_px, np.float64, (4, 2), "corners_px")
            object.__setattr__(self, "corners_px", corners)
            names.append("corners_px")
        extra = {
            str(key): _as_array(value, str, (), f"extra[{key!r}]")
            for key, value in self.extra.items()
        }
        object.__setattr__(self, "extra", extra)
        _check_lengths(self, names)
        for key, value in extra.items():
            if len(value) != len(self.frame):
                raise ValueError(f"extra[{key!r}] has {len(value)} rows, the table {len(self)}")

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def instruments(self) -> tuple[str, ...]:
        """The instrument names, in order of first appearance."""
        return _first_appearance(self.instrument)

    def for_instrument(self, name: str) -> TrajectoryTable:
        """The rows of instrument ``name`` (an empty table if it has none), in file order."""
        keep = self.instrument == name
        return TrajectoryTable(
            frame=self.frame[keep],
            time_s=self.time_s[keep],
            instrument=self.instrument[keep],
            status=self.status[keep],
            xyz_mm=self.xyz_mm[keep],
            uv_px=self.uv_px[keep],
            corners_px=None if self.corners_px is None else self.corners_px[keep],
            extra={key: value[keep] for key, value in self.extra.items()},
        )


# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------


def _shorten(text: str) -> str:
    return text if len(text) <= _QUOTE_CHARS else text[:_QUOTE_CHARS] + "..."


def _fixed(value: float, decimals: int) -> str:
    """``value`` with ``decimals`` decimals, never in scientific notation; NaN as ``nan``."""
    if math.isnan(value):
        return "nan"
    # Values that would print as -0.0000 print as 0.0000: a sign without digits only confuses.
    if abs(value) < 0.5 * 10.0**-decimals:
        value = 0.0
    return f"{value:.{decimals}f}"


_SMALL4 = 0.5 * 10.0**-4  # what prints as -0.0000 at 4 decimals (_fixed's test)


def _fixed4(values: list[float]) -> list[str]:
    """``_fixed(v, 4)`` of each of ``values``, at a list comprehension's cost (a trajectory's
    rows are formatted a frame at a time)."""
    return ["%.4f" % (0.0 if -_SMALL4 < v < _SMALL4 else v) for v in values]  # NaN: "nan"


def _zero_small(values: np.ndarray, decimals: int) -> np.ndarray:
    """``values`` with those that print as -0.000… at ``decimals`` decimals replaced by 0.0."""
    return np.where(np.abs(values) < 0.5 * 10.0**-decimals, 0.0, values)


def _csv_cell(text: str) -> str:
    """``text`` as one CSV cell, quoted by the csv module if it contains a comma or quote."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="").writerow([text])
    return buffer.getvalue()


def _check_instrument(instrument: object) -> str:
    if not isinstance(instrument, str) or not instrument or instrument != instrument.strip():
        raise ValueError(
            f"instrument must be a non-empty name without surrounding spaces, got {instrument!r}"
        )
    # Line breaks would make one row span lines, and readers treat lines as the unit of a crash.
    if "\n" in instrument or "\r" in instrument:
        raise ValueError(f"instrument must not contain line breaks, got {instrument!r}")
    # NUL: numpy's str arrays drop trailing NULs, so the name would not read back.
    if "\x00" in instrument:
        raise ValueError(f"instrument must not contain NUL characters, got {instrument!r}")
    return instrument


def _check_choice(value: object, allowed: tuple[str, ...], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
    return str(value)


def _check_frame(frame: object) -> int:
    try:
        index = operator.index(frame)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"frame must be an integer, got {frame!r}") from None
    if isinstance(frame, bool) or not _INT64_MIN <= index <= _INT64_MAX:
        raise ValueError(f"frame must be an int64 integer, got {frame!r}")
    return index


def _check_time(time_s: object) -> float:
    try:
        value = float(time_s)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"time_s must be a number of seconds, got {time_s!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"time_s must be finite, got {time_s!r}")
    return value


def _vector(value: ArrayLike, shape: tuple[int, ...], name: str, *, allow_nan: bool) -> np.ndarray:
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == shape:
        # The writer's own rows (a few per frame): the same checks on the values as floats,
        # without numpy's per-call cost on a handful of them.
        values = value.ravel().tolist()
        if not any(map(math.isinf, values)) and (allow_nan or not any(map(math.isnan, values))):
            return value
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        shown = _shorten(repr(value))
        raise ValueError(f"{name} must be numbers of shape {shape}, got {shown}") from None
    if array.size == 0 and math.prod(shape) == 0:
        array = array.reshape(shape)  # an empty batch may come as a plain []
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if np.isinf(array).any() or (not allow_nan and np.isnan(array).any()):
        what = "finite or NaN" if allow_nan else "finite"
        raise ValueError(f"{name} must be {what}, got {_shorten(repr(array.tolist()))}")
    return array


def _corner_cells(corners_px: ArrayLike | None) -> list[str]:
    """The eight corner cells: 4 decimals, or blank for a corner that is off the image/unknown."""
    if corners_px is None:
        return [""] * len(CORNER_COLUMNS)
    corners = _vector(corners_px, (4, 2), "corners_px", allow_nan=True)
    cells = _fixed4(corners.ravel().tolist())
    for k, (u, v) in enumerate(corners.tolist()):
        # A corner is one point: if either coordinate is unknown the point is, so blank both.
        if math.isnan(u) or math.isnan(v):
            cells[2 * k] = cells[2 * k + 1] = ""
    return cells


class _CsvWriter:
    """Shared machinery: header on open, whole lines only, flush at least once a second.

    ``fsync``: every flush also asks the disk to keep what was written (``os.fsync``), so a
    power cut loses at most the last second of rows, not what the operating system had not yet
    written out. It costs a disk round trip per flush (docs/reliability.md has the figures)."""

    def __init__(self, path: str | Path, columns: Sequence[str], fsync: bool = False) -> None:
        self.path = Path(path)
        self.columns: tuple[str, ...] = tuple(columns)
        self.fsync = bool(fsync)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Unbuffered: this class does its own buffering of whole lines, so the file only
            # ever receives complete lines in one write call.
            self._file = open(self.path, "wb", buffering=0)  # noqa: SIM115 (closed by close())
        except OSError as exc:
            raise OutputError(
                f"{self.path}: cannot write this file ({exc.strerror or exc}); "
                "choose an output path in a folder you can write to"
            ) from exc
        self._pending = io.StringIO()
        self._csv = csv.writer(self._pending, lineterminator="\n")
        self._closed = False
        self._last_flush = time.monotonic()
        self._csv.writerow(self.columns)
        try:
            self.flush()
        except OutputError:
            self._closed = True
            self._file.close()
            raise

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def _emit(self, rows: Sequence[Sequence[str]]) -> None:
        """Buffer rows of ready-formatted cells (the csv module quotes where needed)."""
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        self._csv.writerows(rows)
        self._maybe_flush()

    def _emit_text(self, text: str) -> None:
        """Buffer ready-made whole lines (each cell already quoted, each line ending in \\n)."""
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        self._pending.write(text)
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        if (
            time.monotonic() - self._last_flush >= FLUSH_INTERVAL_S
            or self._pending.tell() >= _MAX_PENDING_CHARS
        ):
            self.flush()

    def flush(self) -> None:
        """Hand every buffered line to the operating system (other readers then see them)."""
        if self._closed:
            return
        data = memoryview(self._pending.getvalue().encode("utf-8"))
        self._pending.seek(0)
        self._pending.truncate()
        try:
            # A raw write may be short (signals, pipes); loop so no line is left half written.
            while data:
                written = self._file.write(data)
                if not written:
                    raise OSError("the file accepted no bytes")
                data = data[written:]
            if self.fsync:
                os.fsync(self._file.fileno())
        except OSError as exc:
            raise OutputError(
                f"{self.path}: writing failed ({exc.strerror or exc}); "
                "check the disk has space and the path is still writable"
            ) from exc
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush and close the file; further writes raise ValueError. Closing twice is fine."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            self._file.close()

    def __del__(self) -> None:
        # A writer dropped without close() (an exception in the caller's loop) still leaves its
        # buffered whole lines on disk, as the file object itself would.
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):
                self.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class TruthWriter(_CsvWriter):
    """Writes a ``truth.csv`` row by row (see :data:`TRUTH_COLUMNS` and docs/formats.md)."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(path, TRUTH_COLUMNS)

    def write(
        self,
        frame: int,
        time_s: float,
        instrument: str,
        tip_mm: ArrayLike,
        visibility: str,
        corners_px: ArrayLike,
    ) -> None:
        """Write one row.

        ``frame`` video frame index; ``time_s`` seconds; ``tip_mm`` (3,) box-frame mm, finite;
        ``visibility`` one of :data:`VISIBILITY`; ``corners_px`` (4, 2) raw pixels (u, v) of
        c0..c3, NaN for a corner off the image. Raises ValueError for invalid values.
        """
        tip = _vector(tip_mm, (3,), "tip_mm", allow_nan=False)
        row = [
            str(_check_frame(frame)),
            _fixed(_check_time(time_s), 6),
            _check_instrument(instrument),
            *(_fixed(x, 4) for x in tip.tolist()),
            _check_choice(visibility, VISIBILITY, "visibility"),
            *_corner_cells(corners_px),
        ]
        self._emit([row])


class RobotWriter(_CsvWriter):
    """Writes a ``robot.csv`` (see :data:`ROBOT_COLUMNS`), rows sorted by time then instrument.

    Each :meth:`write_many` batch is sorted by (time rounded to the written 6 decimals,
    instrument); a batch that would start before the last written row raises ValueError, so pass
    all instruments' samples of a time span in one call.
    """

    def __init__(self, path: str | Path) -> None:
        super().__init__(path, ROBOT_COLUMNS)
        self._last_key: tuple[float, str] | None = None

    def write(self, time_s: float, instrument: str, xyz_mm: ArrayLike) -> None:
        """Write one row: ``time_s`` seconds, ``xyz_mm`` (3,) box-frame mm."""
        self.write_many(
            np.array([_check_time(time_s)]), instrument, np.reshape(np.asarray(xyz_mm), (1, -1))
        )

    def write_many(
        self, time_s: ArrayLike, instrument: str | Sequence[str] | np.ndarray, xyz_mm: ArrayLike
    ) -> None:
        """Write N rows: ``time_s`` (N,) s; ``instrument`` one name or (N,) names; ``xyz_mm`` (N, 3)
        box-frame mm, finite. Raises ValueError for invalid values or out-of-order rows."""
        times = np.asarray(time_s, dtype=np.float64)
        if times.ndim != 1:
            raise ValueError(f"time_s must have shape (N,), got {times.shape}")
        n = times.shape[0]
        xyz = _vector(xyz_mm, (n, 3), "xyz_mm", allow_nan=False)
        if not np.isfinite(times).all():
            raise ValueError("time_s must be finite")
        if isinstance(instrument, str):
            names = [_check_instrument(instrument)] * n
        else:
            names = [_check_instrument(name) for name in np.asarray(instrument).tolist()]
            if len(names) != n:
                raise ValueError(f"instrument must be one name or {n} names, got {len(names)}")
        if n == 0:
            return
        # Order by the values as written, so float noise below 1 µs cannot misorder rows.
        rounded = np.round(times, 6)
        order = np.lexsort((np.asarray(names), rounded))
        first = (float(rounded[order[0]]), names[order[0]])
        if self._last_key is not None and first < self._last_key:
            raise ValueError(
                f"robot rows must be sorted by time then instrument: a row at {first} follows "
                f"{self._last_key}; pass all instruments' samples of a time span in one call"
            )
        self._last_key = (float(rounded[order[-1]]), names[order[-1]])
        # Formatting is the cost of a long recording, so one %-template per row instead of a cell
        # at a time; instrument names go through the csv module once each for quoting.
        quoted = {name: _csv_cell(name) for name in set(names)}
        rows = zip(
            _zero_small(times[order], 6).tolist(),
            [quoted[names[i]] for i in order.tolist()],
            *_zero_small(xyz[order], 4).T.tolist(),
            strict=True,
        )
        # %-formatting a tuple is the fastest way to turn one row into text.
        line = "%.6f,%s,%.4f,%.4f,%.4f\n"
        self._emit_text("".join([line % row for row in rows]))


class TrajectoryWriter(_CsvWriter):
    """Writes a trajectory (see :data:`TRAJECTORY_COLUMNS`), optionally with corner columns."""

    def __init__(
        self,
        path: str | Path,
        corners: bool = False,
        uncertainty: bool = False,
        fsync: bool = False,
    ) -> None:
        self.corners = bool(corners)
        self.uncertainty = bool(uncertainty)
        super().__init__(
            path,
            TRAJECTORY_COLUMNS
            + (CORNER_COLUMNS if corners else ())
            + (SD_COLUMNS if uncertainty else ()),
            fsync=fsync,
        )

    def write(
        self,
        frame: int,
        time_s: float,
        instrument: str,
        status: str,
        xyz_mm: ArrayLike,
        uv_px: ArrayLike,
        corners_px: ArrayLike | None = None,
        sd_mm: ArrayLike | None = None,
    ) -> None:
        """Write one row.

        ``status`` one of :data:`STATUS`; ``xyz_mm`` (3,) box-frame mm and ``uv_px`` (2,) raw
        pixels (the band's image centroid), NaN where unknown and all NaN when ``lost``;
        ``corners_px`` (4, 2) raw pixels, NaN where unknown, or None (all blank); only allowed
        when the writer was opened with ``corners=True``; ``sd_mm`` (3,) the tip's standard
        deviation per axis (NaN where unknown), only with ``uncertainty=True``. Raises ValueError
        for invalid values.
        """
        status = _check_choice(status, STATUS, "status")
        xyz = _vector(xyz_mm, (3,), "xyz_mm", allow_nan=True)
        uv = _vector(uv_px, (2,), "uv_px", allow_nan=True)
        if status == "lost" and not (np.isnan(xyz).all() and np.isnan(uv).all()):
            raise ValueError("a lost row has no position: pass NaN for every xyz_mm and uv_px")
        if corners_px is not None and not self.corners:
            raise ValueError(
                "corners_px given but this trajectory has no corner columns; "
                "open the writer with corners=True"
            )
        row = [
            str(_check_frame(frame)),
            _fixed(_check_time(time_s), 6),
            _check_instrument(instrument),
            status,
            *_fixed4(xyz.tolist() + uv.tolist()),
        ]
        if self.corners:
            row += _corner_cells(corners_px)
        if sd_mm is not None and not self.uncertainty:
            raise ValueError("sd_mm given but the writer was opened without uncertainty=True")
        if self.uncertainty:
            sd = (
                np.full(3, np.nan)
                if sd_mm is None
                else _vector(sd_mm, (3,), "sd_mm", allow_nan=True)
            )
            row += _fixed4(sd.tolist())
        self._emit([row])

    def write_frame(self, frame: int, time_s: float, observations, tips) -> list[str]:
        """One frame's rows, an instrument each: its 2D observation (``instrument``,
        ``status``, ``centroid_px``, ``corners_px``) and its tip (``status``, ``tip_mm``,
        ``sd_mm``), in the same order. The row's status is the 2D one, unless the band is lost
        in 2D and the 3D filter still carries the tip (then ``predicted``). Returns the
        statuses written."""
        statuses = []
        for ob, tip in zip(observations, tips, strict=True):
            status = ob.status if ob.status != LOST else tip.status
            uv = ob.centroid_px if status != LOST else (np.nan, np.nan)
            corners = ob.corners_px if self.corners else None
            self.write(frame, time_s, ob.instrument, status, tip.tip_mm, uv, corners, tip.sd_mm)
            statuses.append(status)
        return statuses


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------

_HOW_TO_FIX = "see docs/formats.md"


def _quote(cell: str) -> str:
    """A cell for a message: quoted, and cut short so the message stays one readable line."""
    return repr(_shorten(cell))


@contextmanager
def _gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector: millions of new row lists (none of them in a cycle)
    would otherwise trigger it over and over and triple the time to parse a long recording."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _is_blank(row: list[str]) -> bool:
    return not row or (len(row) == 1 and not row[0].strip())


@dataclass(frozen=True, slots=True)
class _Cells:
    """A CSV file split into cells: ``columns[name]`` holds that column's cells, one per row.

    ``text`` is the decoded file, kept to find line numbers, which only error messages need.
    """

    path: Path
    text: str
    header: tuple[str, ...]
    columns: dict[str, list[str]]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def line(self, row: int) -> int:
        """The 1-based line data row ``row`` ends on (-1: the header).

        Found by re-reading the text, so the fast path never tracks lines (quoted cells may
        span lines, so the row index alone does not give the line).
        """
        reader = csv.reader(io.StringIO(self.text, newline=""))
        seen = -2
        for parsed in reader:
            if not _is_blank(parsed):
                seen += 1
                if seen == row:
                    break
        return reader.line_num

    def error(self, row: int, column: str, message: str) -> FormatError:
        return FormatError(f"{self.path}:{self.line(row)}: column {column!r}: {message}")


def _count_lines(data: bytes) -> int:
    # bytes.splitlines breaks on \n, \r\n and \r only, like the csv module's line counting.
    return len(data.splitlines())


def _split_cells(path: str | Path, kind: str, required: Sequence[str]) -> _Cells:
    """Read ``path`` into cells, checking the header and the cell count of every row."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(
            f"{path}: cannot read the {kind} file ({exc.strerror or exc}); check the path"
        ) from exc

    # A writer that crashed mid-line leaves an unterminated last line: drop it (with a warning)
    # unless it is the only line, which can then only be the header.
    if data and not data.endswith((b"\n", b"\r")):
        cut = max(data.rfind(b"\n"), data.rfind(b"\r")) + 1
        if data[:cut].strip():
            if data[cut:].strip():
                warnings.warn(
                    f"{path}:{_count_lines(data[:cut]) + 1}: the last line has no line ending "
                    "(its writer probably stopped mid-write), so it was ignored; if the file is "
                    "complete, end it with a newline",
                    TruncatedFileWarning,
                    stacklevel=3,
                )
            data = data[:cut]

    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = _count_lines(data[: exc.start + 1])
        raise FormatError(
            f"{path}:{max(line, 1)}: not UTF-8 text (byte {exc.start}); save the file as UTF-8"
        ) from None

    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        # One C-level pass; line numbers are recovered later only if a message needs one.
        with _gc_paused():
            rows = [row for row in reader if not _is_blank(row)]
    except csv.Error as exc:
        raise FormatError(
            f"{path}:{reader.line_num}: not readable as CSV ({exc}); {_HOW_TO_FIX}"
        ) from None
    if not rows:
        raise FormatError(
            f"{path}:1: the {kind} file is empty; expected a header line "
            f"{','.join(required)} (the file may be from a run that stopped before writing)"
        )
    header = tuple(name.strip() for name in rows[0])
    body = rows[1:]
    cells = _Cells(path=path, text=text, header=header, columns={})

    width = len(header)
    bad = next((i for i, row in enumerate(body) if len(row) != width), None)
    if bad is not None:
        raise FormatError(
            f"{path}:{cells.line(bad)}: the row has {len(body[bad])} cells but the header has "
            f"{width} columns; give every row one cell per header column (an empty cell for a "
            f"missing value), {_HOW_TO_FIX}"
        )
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise FormatError(
                f"{path}:{cells.line(-1)}: column {name!r} appears twice in the header; keep one"
            )
        seen.add(name)
    for name in required:
        if name not in seen:
            # Suggest only names that are not already a proper column: "Z_mm" for z_mm, but
            # never y_mm for z_mm.
            unknown = {h.lower(): h for h in header if h not in required}
            close = difflib.get_close_matches(name.lower(), list(unknown), n=1)
            close = [unknown[c] for c in close]
            hint = f" (is {close[0]!r} meant to be {name!r}?)" if close else ""
            raise FormatError(
                f"{path}:{cells.line(-1)}: missing column {name!r}{hint}; a {kind} header needs "
                f"the columns {','.join(required)} in any order, {_HOW_TO_FIX}"
            )
    with _gc_paused():
        for index, name in enumerate(header):
            cells.columns[name] = list(map(operator.itemgetter(index), body))
    return cells


def _parse_one_float(cell: str, *, blank_is_nan: bool) -> float:
    # float() itself, as on the fast path: str.strip() also strips \x1c..\x1f, which float()
    # refuses, so "100\x1c" would parse here and fail there.
    if blank_is_nan and not cell.strip():
        return math.nan
    return float(cell)


def _floats(cells: _Cells, name: str, *, allow_nan: bool, blank_is_nan: bool = False) -> np.ndarray:
    """Column ``name`` as (N,) float64; FormatError at the first cell that is not a number."""
    column = cells.columns[name]
    try:
        # The fast path: float() strips whitespace itself; blanks raise unless allowed.
        if blank_is_nan:
            values = [float(c) if c.strip() else math.nan for c in column]
        else:
            values = list(map(float, column))
    except ValueError:
        expected = "a decimal number" + (", nan or blank" if blank_is_nan else "")
        if allow_nan and not blank_is_nan:
            expected += " or nan"
        for row, cell in enumerate(column):
            try:
                _parse_one_float(cell, blank_is_nan=blank_is_nan)
            except ValueError:
                what = "is blank" if not cell.strip() else f"{_quote(cell)} is not a number"
                raise cells.error(row, name, f"{what}; expected {expected}") from None
        raise  # unreachable: the loop finds the cell the fast path failed on
    array = np.array(values, dtype=np.float64)
    bad = np.isinf(array) if allow_nan else ~np.isfinite(array)
    if bad.any():
        row = int(np.argmax(bad))
        expected = "a finite number or nan" if allow_nan else "a finite number"
        raise cells.error(row, name, f"{_quote(column[row])} is not allowed; expected {expected}")
    return array


def _parse_one_int(cell: str) -> int:
    try:
        return int(cell)
    except ValueError:
        # Other tools (spreadsheets, pandas with missing values) write whole numbers as "12.0".
        value = float(cell)
        if not value.is_integer():
            raise
        return int(value)


def _ints(cells: _Cells, name: str) -> np.ndarray:
    """Column ``name`` as (N,) int64; FormatError at the first cell that is not an integer."""
    column = cells.columns[name]
    try:
        values = list(map(int, column))
    except ValueError:
        values = []
        for row, cell in enumerate(column):
            try:
                values.append(_parse_one_int(cell))
            except (ValueError, OverflowError):
                what = "is blank" if not cell.strip() else f"{_quote(cell)} is not an integer"
                raise cells.error(
                    row, name, f"{what}; expected a whole number such as 12"
                ) from None
    for row, value in enumerate(values):
        if not _INT64_MIN <= value <= _INT64_MAX:
            raise cells.error(
                row, name, f"{value} is out of range; expected a frame index that fits in int64"
            )
    return np.array(values, dtype=np.int64)


def _names(cells: _Cells, name: str) -> np.ndarray:
    """Column ``name`` as (N,) str, stripped; FormatError at the first blank cell."""
    values = [c.strip() for c in cells.columns[name]]
    for row, value in enumerate(values):
        if not value:
            raise cells.error(row, name, "is blank; expected a name such as left or right")
        if "\x00" in value:  # numpy's str arrays would drop it (a trailing one)
            raise cells.error(
                row, name, f"{_quote(value)} holds a NUL character; expected a name such as left"
            )
    return np.array(values, dtype=str)


def _choices(cells: _Cells, name: str, allowed: tuple[str, ...]) -> np.ndarray:
    """Column ``name`` as (N,) str; FormatError at the first value not in ``allowed``."""
    values = np.array([c.strip() for c in cells.columns[name]], dtype=str)
    bad = ~np.isin(values, allowed)
    if bad.any():
        row = int(np.argmax(bad))
        raise cells.error(
            row,
            name,
            f"{_quote(cells.columns[name][row])} is not valid; expected one of "
            f"{', '.join(allowed)}",
        )
    return values


def _corners(cells: _Cells) -> np.ndarray:
    """The corner columns as (N, 4, 2) float64, NaN where blank; a corner needs both or neither."""
    n = len(cells)
    flat = np.stack(
        [_floats(cells, name, allow_nan=True, blank_is_nan=True) for name in CORNER_COLUMNS],
        axis=1,
    ).reshape(n, 4, 2)
    half = np.isnan(flat[:, :, 0]) != np.isnan(flat[:, :, 1])
    if half.any():
        row, corner = (int(i) for i in np.argwhere(half)[0])
        missing = f"c{corner}_v" if np.isnan(flat[row, corner, 1]) else f"c{corner}_u"
        raise cells.error(
            row,
            missing,
            f"is blank but the other coordinate of corner c{corner} is not; give both or leave "
            "both blank",
        )
    return flat


def _xyz(cells: _Cells, *, allow_nan: bool, blank_is_nan: bool = False) -> np.ndarray:
    return np.stack(
        [
            _floats(cells, name, allow_nan=allow_nan, blank_is_nan=blank_is_nan)
            for name in ("x_mm", "y_mm", "z_mm")
        ],
        axis=1,
    ).reshape(-1, 3)


def read_truth(path: str | Path) -> TruthTable:
    """Read a ``truth.csv`` (columns by header name; extra columns are ignored).

    Raises FormatError naming the file, line and column of anything that does not follow
    docs/formats.md; warns (TruncatedFileWarning) and drops an unterminated last line.
    """
    cells = _split_cells(path, "truth.csv", TRUTH_COLUMNS)
    return TruthTable(
        frame=_ints(cells, "frame"),
        time_s=_floats(cells, "time_s", allow_nan=False),
        instrument=_names(cells, "instrument"),
        tip_mm=_xyz(cells, allow_nan=False),
        visibility=_choices(cells, "visibility", VISIBILITY),
        corners_px=_corners(cells),
    )


def read_robot(path: str | Path) -> RobotTable:
    """Read a ``robot.csv`` (columns by header name; extra columns are ignored).

    Raises FormatError as :func:`read_truth` does.
    """
    cells = _split_cells(path, "robot.csv", ROBOT_COLUMNS)
    return RobotTable(
        time_s=_floats(cells, "time_s", allow_nan=False),
        instrument=_names(cells, "instrument"),
        xyz_mm=_xyz(cells, allow_nan=False),
    )


def read_trajectory(path: str | Path) -> TrajectoryTable:
    """Read a trajectory, lapsight's or another tracker's (columns by header name).

    ``x_mm``..``v_px`` may be ``nan`` (or blank) where unknown. Corner columns are optional but
    all eight or none; other columns are returned as strings in ``extra``. Raises FormatError as
    :func:`read_truth` does.
    """
    cells = _split_cells(path, "trajectory", TRAJECTORY_COLUMNS)
    present = [name for name in CORNER_COLUMNS if name in cells.columns]
    if present and len(present) != len(CORNER_COLUMNS):
        missing = [name for name in CORNER_COLUMNS if name not in cells.columns]
        raise FormatError(
            f"{cells.path}:{cells.line(-1)}: missing column {missing[0]!r}: the header has "
            f"corner column(s) {','.join(present)} but not {','.join(missing)}; give all eight "
            f"corner columns c0_u..c3_v or none, {_HOW_TO_FIX}"
        )
    known = set(TRAJECTORY_COLUMNS) | set(CORNER_COLUMNS)
    extra = {
        name: np.array([c.strip() for c in cells.columns[name]], dtype=str)
        for name in cells.header
        if name not in known
    }
    uv = np.stack(
        [_floats(cells, name, allow_nan=True, blank_is_nan=True) for name in ("u_px", "v_px")],
        axis=1,
    ).reshape(-1, 2)
    return TrajectoryTable(
        frame=_ints(cells, "frame"),
        time_s=_floats(cells, "time_s", allow_nan=False),
        instrument=_names(cells, "instrument"),
        status=_choices(cells, "status", STATUS),
        xyz_mm=_xyz(cells, allow_nan=True, blank_is_nan=True),
        uv_px=uv,
        corners_px=_corners(cells) if present else None,
        extra=extra,
    )
