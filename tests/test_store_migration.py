"""Opening a sessions file made by the lapsight from before the Alembic migrations.

``tests/data/sessions-v1.sqlite`` is a real file of that lapsight (``schema_version`` 1, no
``lapsight_alembic_version``): four sessions by ana, ana, bo and "O'Brien <b>", an educator
"edu", their metrics and feedback events, and a suturing reference. Its rows are read with
:mod:`sqlite3` itself, before and after, so the check does not lean on the store's own reading.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from lapsight.assessment.sessions import (
    DatabaseError,
    EventRow,
    all_sessions,
    learning_curve,
    load_reference_json,
    open_db,
    revision,
    session_events,
    session_key,
    sessions_of,
    store_session,
    trainees,
)

V1_FILE = Path(__file__).parent / "data" / "sessions-v1.sqlite"
V1_TABLES = ("schema_version", "trainees", "sessions", "metrics", "events", "task_references")
# What revision 0002 adds: columns (NULL in the rows from before) and indexes.
NEW_SESSION_COLUMNS = ("station", "idempotency_key", "source_key")
NEW_INDEXES = {"sessions_by_key", "sessions_by_source", "sessions_by_sha256"}

Table = tuple[list[str], list[tuple]]


def _columns(conn: sqlite3.Connection, table: str) -> list[str]:
    return [row[1] for row in conn.execute(f"PRAGMA table_info({table})")]


def _dump(path: Path, columns: dict[str, list[str]] | None = None) -> dict[str, Table]:
    """Every table of the file: its columns (all, or those ``columns`` names) and its rows in
    rowid order, each with its rowid first."""
    out: dict[str, Table] = {}
    with contextlib.closing(sqlite3.connect(path)) as conn:
        names = [
            name
            for (name,) in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name"
            )
        ]
        for table in names:
            chosen = columns[table] if columns is not None else _columns(conn, table)
            listed = ", ".join(f'"{c}"' for c in chosen)
            rows = conn.execute(f"SELECT rowid, {listed} FROM {table} ORDER BY rowid").fetchall()
            out[table] = (chosen, rows)
    return out


def _schema(path: Path) -> list[tuple]:
    with contextlib.closing(sqlite3.connect(path)) as conn:
        return conn.execute(
            "SELECT type, name, tbl_name, sql FROM sqlite_master ORDER BY type, name"
        ).fetchall()


@pytest.fixture
def v1_copy(tmp_path) -> Path:
    path = tmp_path / "sessions.sqlite"
    shutil.copyfile(V1_FILE, path)
    return path


def test_the_v1_file_is_what_the_tests_expect():
    before = _dump(V1_FILE)
    assert sorted(before) == sorted(V1_TABLES)
    counts = {table: len(rows) for table, (_, rows) in before.items()}
    assert counts == {
        "schema_version": 1,
        "trainees": 4,
        "sessions": 4,
        "metrics": 20,
        "events": 8,
        "task_references": 1,
    }
    assert before["schema_version"][1] == [(1, 1)]


def test_opening_a_v1_file_migrates_it_and_loses_nothing(v1_copy):
    before = _dump(v1_copy)
    with open_db(v1_copy) as db:
        assert revision(db) == "0002"
    old_columns = {table: columns for table, (columns, _) in before.items()}
    after = _dump(v1_copy, {**old_columns, "lapsight_alembic_version": ["version_num"]})
    assert sorted(after) == sorted([*V1_TABLES, "lapsight_alembic_version"])
    assert after["lapsight_alembic_version"][1] == [(1, "0002")]
    assert after["schema_version"][1] == [(1, 1), (2, 2)]
    for table in V1_TABLES:
        if table != "schema_version":
            assert after[table] == before[table], table  # every row, column by column
    whole = _dump(v1_copy)
    sessions_columns, sessions_rows = whole["sessions"]
    new = [sessions_columns.index(c) for c in NEW_SESSION_COLUMNS]
    assert [[row[1 + i] for i in new] for row in sessions_rows] == [[None, None, None]] * 4
    # A metric's place in its report is the row order it had (rowid), kept as `seq`.
    metrics_columns, metrics_rows = whole["metrics"]
    seq = metrics_columns.index("seq")
    assert [row[1 + seq] for row in metrics_rows] == [row[0] for row in metrics_rows]
    indexes = {name for kind, name, _, _ in _schema(v1_copy) if kind == "index"}
    assert indexes >= NEW_INDEXES | {"sessions_by_trainee", "sessions_by_task", "events_by_session"}


def test_the_migrated_file_reads_back_as_it_was(v1_copy):
    raw = _dump(v1_copy)
    raw_metrics = raw["metrics"][1]  # (rowid, session_id, key, value, unit, missing_reason)
    with open_db(v1_copy) as db:
        sessions = all_sessions(db)
        assert [(s.id, s.trainee, s.role, s.station) for s in sessions] == [
            (1, "ana", "trainee", None),
            (2, "ana", "trainee", None),
            (3, "bo", "expert", None),
            (4, "O'Brien <b>", "trainee", None),
        ]
        for s in sessions:
            mine = [r for r in raw_metrics if r[1] == s.id]
            # Every metric, in the file's old order, with its unit and reason.
            assert list(s.units.items()) == [(r[2], r[4]) for r in mine]
            assert list(s.metrics.items()) == [(r[2], r[3]) for r in mine if r[3] is not None]
            assert s.missing == {r[2]: r[5] for r in mine if r[3] is None}
        assert list(sessions[3].metrics) == [
            "left.path_length_mm",
            "right.sparc",
            "bimanual.crossings",
            "session.task_time_s",
        ]
        assert sessions[3].missing == {"left.idle_time_s": "too short"}
        assert [s.id for s in learning_curve(db, "ana", "suturing")] == [1, 2]
        assert trainees(db) == [
            ("O'Brien <b>", "trainee"),
            ("ana", "trainee"),
            ("bo", "expert"),
            ("edu", "educator"),
        ]
        assert session_events(db, 4) == [
            EventRow(1.5, "left", "region", "exited", "Left instrument left its region"),
            EventRow(2.0, None, "crossing", None, "crossed"),
        ]
        (reference_row,) = raw["task_references"][1]
        assert load_reference_json(db, "suturing") == json.loads(reference_row[3])


def test_a_new_session_is_stored_beside_the_old_ones(v1_copy):
    with open_db(v1_copy) as db:
        sha = "ab" * 32
        stored = store_session(
            db,
            trainee="ana",
            role="trainee",
            task="suturing",
            trajectory_path="trajectories/ana-3.csv",
            trajectory_sha256=sha,
            metrics={"left.path_length_mm": 650.0},
            units={"path_length_mm": "mm"},
            station="box-1",
            idempotency_key=session_key(sha, "box-1"),
            date="2026-05-01T10:00:00+00:00",
        )
        assert (stored.id, stored.created) == (5, True)
        assert [s.id for s in learning_curve(db, "ana", "suturing")] == [1, 2, 5]
        assert sessions_of(db, "ana")[-1].station == "box-1"
        assert len(trainees(db)) == 4  # ana was not created again


def test_opening_a_migrated_file_again_changes_nothing(v1_copy):
    with open_db(v1_copy):
        pass
    once, once_schema = _dump(v1_copy), _schema(v1_copy)
    with open_db(v1_copy) as db:
        assert revision(db) == "0002"
    assert _dump(v1_copy) == once
    assert _schema(v1_copy) == once_schema


def test_a_file_at_an_unknown_alembic_revision_is_refused_untouched(v1_copy):
    with open_db(v1_copy):
        pass
    with contextlib.closing(sqlite3.connect(v1_copy)) as conn, conn:
        conn.execute("UPDATE lapsight_alembic_version SET version_num = '0099'")
    content = v1_copy.read_bytes()
    with pytest.raises(DatabaseError, match=r"revision 0099, made by a newer lapsight"):
        open_db(v1_copy)
    assert v1_copy.read_bytes() == content


def test_a_file_at_a_newer_schema_version_is_refused_untouched(tmp_path):
    # Our v1 tables made by sqlite3 itself, at schema_version 3: a lapsight of the old
    # numbering, newer than this one.
    path = tmp_path / "newer.sqlite"
    made = sorted(_schema(V1_FILE), key=lambda row: row[0] != "table")  # tables, then indexes
    statements = [sql for (_, _, _, sql) in made if sql is not None]
    with contextlib.closing(sqlite3.connect(path)) as conn, conn:
        for sql in statements:
            conn.execute(sql)
        conn.execute("INSERT INTO schema_version (version) VALUES (3)")
    content = path.read_bytes()
    with pytest.raises(DatabaseError, match=r"schema version 3, made by a newer lapsight"):
        open_db(path)
    assert path.read_bytes() == content


def test_two_threads_migrating_two_stores_at_once_each_migrate_their_own(tmp_path):
    # Alembic's context is process-wide: without the store's lock around it, the two
    # migrations ran each other's steps (one failed with "table schema_version already
    # exists"). Three rounds, each of two new files opened at the same moment.
    def open_new(path: Path, both: threading.Barrier) -> str | None:
        both.wait()
        with open_db(path) as db:
            return revision(db)

    for round_ in range(3):
        both = threading.Barrier(2)
        paths = [tmp_path / f"{round_}-{i}.sqlite" for i in range(2)]
        with ThreadPoolExecutor(max_workers=2) as pool:
            assert list(pool.map(open_new, paths, [both, both])) == ["0002", "0002"]
    for path in sorted(tmp_path.glob("*.sqlite")):
        versions = _dump(path)["schema_version"][1]
        assert versions == [(1, 1), (2, 2)], path.name
