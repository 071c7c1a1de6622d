"""Other trackers' kinematics as a trajectory: an electromagnetic tracker's export, a robot log,
another video tracker's CSV (``--columns``, ``--units``, ``--rate`` of ``assess`` and
``reference build``; docs/formats.md, "Other trackers").

A column map names where each quantity is, by header name or by 1-based position (``#3``):

* long files, one row per sample and instrument: ``x``, ``y``, ``z`` and optionally ``time`` and
  ``instrument`` (without it, every row is one instrument, ``left`` unless named otherwise);
* wide files, one row per sample with every instrument: ``left.x``, ``left.y``, ``left.z``,
  ``right.x``, ... and optionally ``time``.

Without a ``time`` column the rows are ``rate`` Hz apart. Positions are scaled to millimetres
from ``units``. A row whose position is not a number counts as a lost sample; the trajectory's
status is ``detected`` elsewhere. The delimiter (comma, semicolon, tab or spaces) is found from
the first line; a file whose first line is all numbers has no header.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lapsight.errors import FormatError
from lapsight.formats.csvfiles import TrajectoryTable

#: Millimetres per unit.
UNITS: Mapping[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
_ROLE = re.compile(r"^(?:(?P<name>[A-Za-z0-9_-]+)\.)?(?P<what>x|y|z)$|^(?P<other>time|instrument)$")
MAX_IMPORT_BYTES = 1 << 30


@dataclass(frozen=True, slots=True)
class ImportSpec:
    """Where the quantities are (``columns``: role -> header name or ``#position``), the
    positions' ``units``, the sampling ``rate_hz`` when there is no time column, and the
    ``instrument`` name of a long file without an instrument column."""

    columns: Mapping[str, str]
    units: str = "mm"
    rate_hz: float | None = None
    instrument: str = "left"

    @classmethod
    def parse(
        cls, text: str, units: str = "mm", rate_hz: float | None = None, instrument: str = "left"
    ) -> ImportSpec:
        """``"time=t,x=X,y=Y,z=Z"`` (or ``left.x=#2,...``) checked: ValueError says what is
        wrong and what a valid map looks like."""
        columns: dict[str, str] = {}
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            role, sep, source = (s.strip() for s in part.partition("="))
            if not sep or not source or not _ROLE.match(role):
                raise ValueError(
                    f"{part!r}: give ROLE=COLUMN pairs, ROLE one of time, instrument, x, y, z "
                    "(or NAME.x, NAME.y, NAME.z for one column set per instrument), e.g. "
                    "'time=t,x=px,y=py,z=pz'"
                )
            if role in columns:
                raise ValueError(f"{role} is mapped twice")
            columns[role] = source
        names = _instruments(columns)
        if not names:
            raise ValueError("the map needs x, y and z (or NAME.x, NAME.y and NAME.z)")
        for name in names:
            axes = [f"{name}.{a}" if name else a for a in "xyz"]
            lacking = [a for a in axes if a not in columns]
            if lacking:
                raise ValueError(f"the map has no {', '.join(lacking)}")
        if "" in names and len(names) > 1:
            raise ValueError("give either x, y, z or NAME.x, NAME.y, NAME.z, not both")
        if "" not in names and "instrument" in columns:
            raise ValueError("an instrument column goes with x, y, z, not NAME.x, NAME.y, NAME.z")
        if units not in UNITS:
            raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
        if "time" not in columns and rate_hz is None:
            raise ValueError("the map has no time column: give the sampling rate (--rate HZ)")
        if rate_hz is not None and not (math.isfinite(rate_hz) and 0 < rate_hz <= 100_000):
            raise ValueError(f"the rate must be a number of Hz above 0, got {rate_hz}")
        return cls(columns, units, rate_hz, instrument)


def _instruments(columns: Mapping[str, str]) -> list[str]:
    """The instruments a map holds: [""] for a long file, the names for a wide one."""
    out: list[str] = []
    for role in columns:
        m = _ROLE.match(role)
        if m and m.group("what"):
            name = m.group("name") or ""
            if name not in out:
                out.append(name)
    return out


def _delimiter(line: str) -> str | None:
    for d in (",", ";", "\t"):
        if d in line:
            return d
    return None  # runs of spaces


def _split(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    return next(csv.reader([line], delimiter=delimiter))


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def read_foreign(path: str | os.PathLike[str], spec: ImportSpec) -> TrajectoryTable:
    """The file as a trajectory (module docstring). Raises FormatError naming the file, and the
    line, for a column the map names that the file lacks, a time or rate that is not a number,
    or a file with no samples."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_IMPORT_BYTES:
            raise FormatError(f"{path}: larger than 1 GiB: is this the right file?")
        lines = path.read_text(encoding="utf-8-sig", errors="replace").splitlines()
    except OSError as exc:
        raise FormatError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    lines = [ln for ln in lines if ln.strip()]
    if not lines:
        raise FormatError(f"{path}: the file is empty")
    delimiter = _delimiter(lines[0])
    first = [c.strip() for c in _split(lines[0], delimiter)]
    header = None if all(_is_number(c) for c in first) else first
    rows = lines[1:] if header is not None else lines
    start_line = 2 if header is not None else 1

    def index(source: str) -> int:
        if source.startswith("#") and source[1:].isdigit():
            if int(source[1:]) < 1:
                raise FormatError(f"{path}: column {source}: positions count from #1")
            return int(source[1:]) - 1
        if header is None:
            raise FormatError(
                f"{path}: the file has no header, so name its columns by position (#1, #2, ...)"
            )
        if source not in header:
            raise FormatError(
                f"{path}:1: no column {source!r}; the header has {', '.join(header[:20])}"
            )
        return header.index(source)

    where = {role: index(src) for role, src in spec.columns.items()}
    names = _instruments(spec.columns)
    scale = UNITS[spec.units]
    t_all: list[float] = []
    inst_all: list[str] = []
    xyz_all: list[tuple[float, float, float]] = []
    need = max(where.values())
    for k, line in enumerate(rows):
        cells = [c.strip() for c in _split(line, delimiter)]
        n = start_line + k
        if len(cells) <= need:
            raise FormatError(f"{path}:{n}: {len(cells)} columns, the map needs {need + 1}")
        if "time" in where:
            try:
                t = float(cells[where["time"]])
            except ValueError:
                raise FormatError(
                    f"{path}:{n}: time {cells[where['time']]!r} is not a number"
                ) from None
        else:
            assert spec.rate_hz is not None
            t = k / spec.rate_hz
        for name in names:
            label = name or (
                cells[where["instrument"]] if "instrument" in where else spec.instrument
            )
            xyz = []
            for a in "xyz":
                cell = cells[where[f"{name}.{a}" if name else a]]
                try:
                    v = float(cell) * scale
                except ValueError:
                    v = math.nan
                xyz.append(v if math.isfinite(v) else math.nan)
            t_all.append(t)
            inst_all.append(label)
            xyz_all.append((xyz[0], xyz[1], xyz[2]))
    if not t_all:
        raise FormatError(f"{path}: no samples after the header")
    time_s = np.asarray(t_all, np.float64)
    if not np.isfinite(time_s).all():
        raise FormatError(f"{path}: a time is not finite")
    xyz_mm = np.asarray(xyz_all, np.float64)
    instrument = np.asarray(inst_all, str)
    status = np.where(np.isfinite(xyz_mm).all(axis=1), "detected", "lost")
    frame = np.zeros(len(time_s), np.int64)
    for name in np.unique(instrument):
        sel = instrument == name
        frame[sel] = np.arange(int(sel.sum()))  # the sample's index, per instrument
    return TrajectoryTable(
        frame=frame,
        time_s=time_s,
        instrument=instrument,
        status=status,
        xyz_mm=xyz_mm,
        uv_px=np.full((len(time_s), 2), np.nan),
    )
