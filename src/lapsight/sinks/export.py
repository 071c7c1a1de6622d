"""``lapsight db export``: the sessions store as plain tables for researchers, without SQL.

One table per metric set, each a row per session, so a spreadsheet or a data frame reads it
straight away:

* ``sessions``: ``session_id, trainee, role, task, date_utc, station, duration_s,
  trajectory_path, trajectory_sha256, rig_sha256``, one row per stored session, from every
  station;
* ``metrics-<set>``: ``session_id`` then one column per metric of the set, where the set is the
  flat key's prefix (``left``, ``right``, ``bimanual``, ...) and the column is the rest of the
  key (``path_length_mm``: the unit is in the name); a metric that could not be computed is
  empty (CSV) or null (Parquet), and its reason is in ``missing``;
* ``missing``: ``session_id, key, reason`` for every metric that could not be computed;
* ``units``: ``key, unit`` for every metric key;
* ``events``: ``session_id, t_s, instrument, kind, state, message``.

CSV files are UTF-8 with a header (``<table>.csv``), Parquet files (``<table>.parquet``) are
written by pyarrow with typed columns. Text is written as stored: a CSV cell that a
spreadsheet would run as a formula (``=``, ``+``, ``-``, ``@`` first) gets a leading ``'``, so
a trainee's name cannot run code in the educator's spreadsheet.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lapsight.assessment.sessions import SessionsDB, all_events, all_sessions
from lapsight.errors import OutputError

__all__ = ["FORMATS", "ExportResult", "export_store", "metric_set"]

FORMATS = ("csv", "parquet")
_SESSION_COLUMNS = (
    "session_id",
    "trainee",
    "role",
    "task",
    "date_utc",
    "station",
    "duration_s",
    "trajectory_path",
    "trajectory_sha256",
    "rig_sha256",
)
#: The columns that hold text (every other one holds numbers).
_TEXT_COLUMNS = frozenset(
    {*_SESSION_COLUMNS[1:6], *_SESSION_COLUMNS[7:], "key", "reason", "unit", "instrument"}
    | {"kind", "state", "message"}
)
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


@dataclass(frozen=True, slots=True)
class ExportResult:
    """What :func:`export_store` wrote: ``files`` table name -> file, ``rows`` table name ->
    rows written, ``sessions`` how many sessions."""

    files: dict[str, Path]
    rows: dict[str, int]
    sessions: int


def metric_set(key: str) -> tuple[str, str]:
    """A flat metric key as (set, column): ``left.path_length_mm`` -> (``left``,
    ``path_length_mm``); a key without a dot is in the set ``session``."""
    head, dot, rest = key.partition(".")
    return (head, rest) if dot else ("session", key)


def export_store(
    db: SessionsDB, out: Path, fmt: str = "csv", task: str | None = None
) -> ExportResult:
    """Write the store's tables into the folder ``out`` (created) as ``fmt`` (``csv`` or
    ``parquet``); ``task``: only that task's sessions. OutputError if the folder cannot be
    written (the files written before stay)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    rows = all_sessions(db, task)
    kept = {r.id for r in rows}
    tables: dict[str, tuple[Sequence[str], list[list[Any]]]] = {}
    tables["sessions"] = (
        _SESSION_COLUMNS,
        [
            [
                r.id,
                r.trainee,
                r.role,
                r.task,
                r.date_utc,
                r.station,
                r.duration_s,
                r.trajectory_path,
                r.trajectory_sha256,
                r.rig_sha256,
            ]
            for r in rows
        ],
    )
    # Every set's columns in the order the metrics first appear (the report's order).
    columns: dict[str, dict[str, str]] = {}  # set -> column -> flat key
    units: dict[str, str] = {}
    for r in rows:
        for key in (*r.metrics, *r.missing):
            name, column = metric_set(key)
            columns.setdefault(name, {}).setdefault(column, key)
        units.update(r.units)
    for name, cols in columns.items():
        body = [[r.id, *(r.metrics.get(k) for k in cols.values())] for r in rows]
        tables[f"metrics-{name}"] = (("session_id", *cols), body)
    tables["missing"] = (
        ("session_id", "key", "reason"),
        [[r.id, k, why] for r in rows for k, why in r.missing.items()],
    )
    tables["units"] = (("key", "unit"), [[k, u] for k, u in sorted(units.items())])
    tables["events"] = (
        ("session_id", "t_s", "instrument", "kind", "state", "message"),
        [
            [sid, e.t_s, e.instrument, e.kind, e.state, e.message]
            for sid, e in all_events(db)
            if sid in kept
        ],
    )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"{out}: cannot create the export folder ({exc.strerror or exc})"
        ) from exc
    files: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for name, (header, body) in tables.items():
        path = out / f"{name}.{fmt}"
        try:
            if fmt == "csv":
                _write_csv(path, header, body)
            else:
                _write_parquet(path, header, body)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write the table ({exc.strerror or exc})") from exc
        files[name] = path
        counts[name] = len(body)
    return ExportResult(files=files, rows=counts, sessions=len(rows))


def _cell(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return ""
    if isinstance(value, str) and value.startswith(_FORMULA_START):
        return "'" + value
    return "" if value is None else value


def _write_csv(path: Path, header: Sequence[str], body: Iterable[Sequence[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for row in body:
            writer.writerow([_cell(v) for v in row])


def _write_parquet(path: Path, header: Sequence[str], body: list[list[Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = list(zip(*body, strict=True)) if body else [() for _ in header]
    arrays = []
    for name, values in zip(header, columns, strict=True):
        if name == "session_id":
            arrays.append(pa.array(values, type=pa.int64()))
        elif name in _TEXT_COLUMNS:
            arrays.append(pa.array([None if v is None else str(v) for v in values], pa.string()))
        else:  # a number: a metric, duration_s, t_s
            floats = [None if v is None or not math.isfinite(v) else float(v) for v in values]
            arrays.append(pa.array(floats, type=pa.float64()))
    pq.write_table(pa.Table.from_arrays(arrays, names=list(header)), path)
