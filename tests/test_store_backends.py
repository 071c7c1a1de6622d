"""The sessions store on both of its backends: an SQLite file and a PostgreSQL server (a
throwaway cluster, tests/conftest.py's ``pg_server``; a new database per test).

Every behaviour a station relies on is checked on each: a session comes back as stored, people
and their roles, references, the learning curve's order, idempotent stores, writer processes
racing on one store, and, on PostgreSQL, a server that is not there or dies mid-session.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from typing import Any

import pytest
import sqlalchemy as sa

from lapsight.assessment import schema
from lapsight.assessment.sessions import (
    SESSION_ROLES,
    DatabaseUnreachableError,
    EventRow,
    SessionRow,
    Stored,
    all_sessions,
    expert_sessions,
    latest_from_file,
    learning_curve,
    load_reference_json,
    open_db,
    revision,
    save_reference_json,
    session_events,
    session_key,
    sessions_of,
    sessions_with_sha256,
    sessions_with_source_key,
    set_role,
    store_session,
    trainees,
)
from lapsight.bench.pgserver import PostgresNotInstalledError, throwaway_postgres
from lapsight.bench.store import store_writers_benchmark
from tests.helpers import free_port

# The race: WRITERS processes, each storing PER_WRITER sessions and sending every RESEND_EVERY-th
# one a second time with the same key; all by the same NAMES.
WRITERS = 4
PER_WRITER = 25
RESEND_EVERY = 5
NAMES = ("ana", "bo", "chen", "dara", "eli")


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, tmp_path) -> str:
    """Where a test's store lives: a new SQLite file, or a new PostgreSQL database."""
    if request.param == "sqlite":
        return str(tmp_path / "sessions.sqlite")
    return request.getfixturevalue("pg_url")


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _store(db, n: int, **given: Any) -> Stored:
    """Store session number ``n`` (its own trajectory checksum) with one metric; ``given``
    overrides any argument."""
    args: dict[str, Any] = {
        "trainee": "ana",
        "role": "trainee",
        "task": "suturing",
        "trajectory_path": f"trajectories/{n}.csv",
        "trajectory_sha256": _sha(f"trajectory {n}"),
        "metrics": {"left.path_length_mm": 1000.0 - n},
        "units": {"path_length_mm": "mm"},
        "station": "box-1",
    }
    args.update(given)
    return store_session(db, **args)


def _rows(db, query: sa.Select) -> list[tuple]:
    """The rows of a query under the store's API (the tests look at its tables)."""
    with db.reading("a test") as conn:
        return [tuple(r) for r in conn.execute(query)]


# -------------------------------------------------------------------------- round trip ----


def test_a_session_comes_back_exactly_as_stored(store, tmp_path):
    traj = tmp_path / "ana-1.csv"
    traj.write_text("frame,time_s\n0,0.0\n")
    sha = hashlib.sha256(traj.read_bytes()).hexdigest()
    # Insertion order on purpose not alphabetical: the report's order must come back.
    metrics = {
        "session.task_time_s": 61.5,
        "left.path_length_mm": 812.5,
        "right.sparc": math.nan,  # stored as missing, with the reason given below
        "bimanual.crossings": 2.0,
        "left.idle_time_s": 3.25,
    }
    missing = {"right.sparc": "right: fewer than 2 positions", "right.ldlj": "right: still"}
    events = [
        {"t_s": 2.0, "instrument": None, "kind": "crossing", "state": None, "message": "crossed"},
        {"t_s": 1.5, "instrument": "left", "kind": "region", "state": "exited", "message": "out"},
        {"t_s": 2.0, "instrument": "left", "kind": "region", "state": "entered", "message": "in"},
    ]
    with open_db(store) as db:
        stored = store_session(
            db,
            trainee=" Ana Díaz ",
            role="trainee",
            task="suturing",
            trajectory_path=traj,
            metrics=metrics,
            units={"path_length_mm": "mm", "task_time_s": "s", "idle_time_s": "s"},
            missing=missing,
            events=events,
            duration_s=62.0,
            date="2024-05-01T10:00:00+02:00",
            station="box-1",
            idempotency_key=session_key(sha, "box-1"),
            source_key="source-1",
        )
    assert stored.created
    with open_db(store) as db:  # read back through a new connection: what is on disk
        (row,) = all_sessions(db)
        assert row == SessionRow(
            id=stored.id,
            trainee="Ana Díaz",
            role="trainee",
            task="suturing",
            date_utc="2024-05-01T08:00:00+00:00",
            duration_s=62.0,
            trajectory_path=str(traj.resolve()),
            trajectory_sha256=sha,
            rig_path=None,
            rig_sha256=None,
            metrics={
                "session.task_time_s": 61.5,
                "left.path_length_mm": 812.5,
                "bimanual.crossings": 2.0,
                "left.idle_time_s": 3.25,
            },
            units={
                "session.task_time_s": "s",
                "left.path_length_mm": "mm",
                "right.sparc": "",
                "bimanual.crossings": "",
                "left.idle_time_s": "s",
                "right.ldlj": "",
            },
            missing=missing,
            station="box-1",
        )
        assert list(row.metrics) == [
            "session.task_time_s",
            "left.path_length_mm",
            "bimanual.crossings",
            "left.idle_time_s",
        ]
        assert list(row.units) == [
            "session.task_time_s",
            "left.path_length_mm",
            "right.sparc",
            "bimanual.crossings",
            "left.idle_time_s",
            "right.ldlj",
        ]
        # In time order; the two at 2.0 s in the order they were given.
        assert session_events(db, stored.id) == [
            EventRow(1.5, "left", "region", "exited", "out"),
            EventRow(2.0, None, "crossing", None, "crossed"),
            EventRow(2.0, "left", "region", "entered", "in"),
        ]
        assert sessions_of(db, "Ana Díaz") == [row]
        assert sessions_with_sha256(db, sha) == [row]
        assert sessions_with_source_key(db, ["source-1", "source-2"]) == {"source-1": stored.id}
        assert latest_from_file(db, traj) == stored.id
        assert latest_from_file(db, tmp_path / "other.csv") is None


def test_people_keep_their_roles(store):
    with open_db(store) as db:
        set_role(db, "edu", "educator")
        _store(db, 1, trainee="ana", role="trainee", date="2024-05-01T10:00:00+00:00")
        _store(db, 2, trainee="bo", role="expert", date="2024-05-02T10:00:00+00:00")
        _store(db, 3, trainee="edu", role="expert", date="2024-05-03T10:00:00+00:00")
        _store(db, 4, trainee="O'Brien <b>", role="trainee", date="2024-05-04T10:00:00+00:00")
        _store(db, 5, trainee="ana", role="expert", date="2024-05-05T10:00:00+00:00")
        # An educator stays one; anyone else takes the role of their latest session.
        assert trainees(db) == [
            ("O'Brien <b>", "trainee"),
            ("ana", "expert"),
            ("bo", "expert"),
            ("edu", "educator"),
        ]
        # A session keeps the role its person had in it.
        assert [s.role for s in sessions_of(db, "ana")] == ["trainee", "expert"]
        assert [s.trainee for s in expert_sessions(db, "suturing")] == ["bo", "edu", "ana"]
        set_role(db, "bo", "trainee")
        assert ("bo", "trainee") in trainees(db)
        assert [s.role for s in sessions_of(db, "bo")] == ["expert"]


def test_references_are_saved_loaded_and_replaced(store):
    with open_db(store) as db:
        assert load_reference_json(db, "suturing") is None
        save_reference_json(
            db, "suturing", {"task": "suturing", "values": {"a": {"mean": 1.5, "sd": math.nan}}}
        )
        save_reference_json(db, "peg-transfer", {"task": "peg-transfer", "values": {}})
        # NaN is JSON's null.
        assert load_reference_json(db, "suturing") == {
            "task": "suturing",
            "values": {"a": {"mean": 1.5, "sd": None}},
        }
        save_reference_json(db, "suturing", {"task": "suturing", "values": {"b": 2.0}})
    with open_db(store) as db:
        assert load_reference_json(db, "suturing") == {"task": "suturing", "values": {"b": 2.0}}
        assert load_reference_json(db, "peg-transfer") == {"task": "peg-transfer", "values": {}}
        count = _rows(db, sa.select(sa.func.count()).select_from(schema.task_references))
        assert count == [(2,)]


def test_the_learning_curve_is_in_the_order_of_the_sessions_dates(store):
    with open_db(store) as db:
        _store(db, 1, date="2024-05-03T10:00:00+00:00")
        _store(db, 2, date="2024-05-01T10:00:00+00:00")
        _store(db, 3, task="peg-transfer", date="2024-05-02T10:00:00+00:00")
        _store(db, 4, date="2024-05-01T10:00:00+00:00")  # the same time: stored order
        _store(db, 5, trainee="bo", date="2024-04-01T10:00:00+00:00")
        curve = learning_curve(db, "ana", "suturing")
    assert [(s.date_utc, s.metrics["left.path_length_mm"]) for s in curve] == [
        ("2024-05-01T10:00:00+00:00", 998.0),
        ("2024-05-01T10:00:00+00:00", 996.0),
        ("2024-05-03T10:00:00+00:00", 999.0),
    ]


# ------------------------------------------------------------------------- idempotency ----


def test_a_session_stored_twice_with_its_key_is_one_session(store):
    sha = _sha("trajectory 1")
    key = session_key(sha, "box-1")
    with open_db(store) as db:
        first = _store(db, 1, idempotency_key=key)
        # A retry (here with other metrics: a re-run) stores nothing and returns the first.
        again = _store(db, 1, idempotency_key=key, metrics={"left.path_length_mm": 5.0})
        assert first.created
        assert again == Stored(first.id, created=False)
        (row,) = all_sessions(db)
        assert row.metrics == {"left.path_length_mm": 999.0}
        metric_rows = _rows(db, sa.select(schema.metrics.c.key, schema.metrics.c.session_id))
        assert metric_rows == [("left.path_length_mm", first.id)]
        # The same recording from another station is another session.
        other = _store(db, 1, station="box-2", idempotency_key=session_key(sha, "box-2"))
        assert other.created
        assert other.id != first.id
        assert [(s.id, s.station) for s in all_sessions(db)] == [
            (first.id, "box-1"),
            (other.id, "box-2"),
        ]


# ------------------------------------------------------------------------- concurrency ----

_BARRIER: Any = None


def _start_writer(barrier: Any) -> None:
    global _BARRIER
    _BARRIER = barrier


def _race_writer(url: str, writer: int) -> tuple[list[tuple[str, int, bool]], list[str]]:
    """One writer process of the race: (key, id, created) of every store, and its errors."""
    results: list[tuple[str, int, bool]] = []
    errors: list[str] = []
    _BARRIER.wait()  # every writer opens (and so migrates) the new store at the same moment
    try:
        db = open_db(url)
    except Exception as exc:
        return results, [f"writer {writer} opening: {type(exc).__name__}: {exc}"]
    station = f"box-{writer}"
    with db:
        for i in range(PER_WRITER):
            sha = _sha(f"writer {writer} session {i}")
            key = session_key(sha, station)
            sends = 2 if i % RESEND_EVERY == 0 else 1
            for _ in range(sends):
                try:
                    done = _store(
                        db,
                        i,
                        trainee=NAMES[i % len(NAMES)],
                        role=SESSION_ROLES[(writer + i) % 2],
                        trajectory_sha256=sha,
                        station=station,
                        idempotency_key=key,
                    )
                except Exception as exc:
                    errors.append(f"writer {writer} session {i}: {type(exc).__name__}: {exc}")
                else:
                    results.append((key, done.id, done.created))
    return results, errors


def test_writer_processes_racing_on_one_store_lose_nothing_and_copy_nothing(store):
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=WRITERS,
        mp_context=ctx,
        initializer=_start_writer,
        initargs=(ctx.Barrier(WRITERS),),
    ) as pool:
        outcomes = list(pool.map(_race_writer, [store] * WRITERS, range(WRITERS)))
    assert [errors for _, errors in outcomes] == [[]] * WRITERS
    resends = PER_WRITER // RESEND_EVERY
    for results, _ in outcomes:
        assert len(results) == PER_WRITER + resends
        first: dict[str, int] = {}
        for key, sid, created in results:
            if key in first:
                assert (sid, created) == (first[key], False)
            else:
                assert created
                first[key] = sid
        assert len(first) == PER_WRITER
    with open_db(store) as db:
        assert len(all_sessions(db)) == WRITERS * PER_WRITER
        keys = _rows(db, sa.select(schema.sessions.c.idempotency_key))
        expected = [
            session_key(_sha(f"writer {w} session {i}"), f"box-{w}")
            for w in range(WRITERS)
            for i in range(PER_WRITER)
        ]
        assert sorted(k for (k,) in keys) == sorted(expected)
        people = trainees(db)
        assert [name for name, _ in people] == sorted(NAMES)
        assert all(role in SESSION_ROLES for _, role in people)
        per_person = {name: len(sessions_of(db, name)) for name in NAMES}
        assert per_person == {name: WRITERS * PER_WRITER // len(NAMES) for name in NAMES}


def test_the_writers_benchmark_counts_every_session(store):
    result = store_writers_benchmark(store, writers=2, sessions=5)
    assert result.backend == ("sqlite" if "://" not in store else "postgresql")
    assert (result.writers, result.sent, result.stored, result.errors) == (2, 10, 10, [])
    assert 0.0 < result.p50_ms <= result.p99_ms
    assert result.wall_s > 0.0


# -------------------------------------------------------------------- PostgreSQL only ----


def test_a_server_that_is_not_there_is_named_without_its_password():
    port = free_port()  # a port of this machine that nothing listens on
    url = f"postgresql://u:secret@127.0.0.1:{port}/x"
    with pytest.raises(DatabaseUnreachableError) as caught:
        open_db(url, timeout_s=1)
    message = str(caught.value)
    assert message.startswith(f"postgresql://u:***@127.0.0.1:{port}/x: ")
    assert "does not answer" in message
    assert "secret" not in message
    assert "\n" not in message


def test_a_server_killed_mid_session_loses_nothing_that_was_stored():
    # A cluster of its own: the session's pg_server is shared by the other tests.
    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(throwaway_postgres())
        except PostgresNotInstalledError as exc:
            pytest.skip(str(exc))
        with open_db(server.url) as db:
            first = _store(db, 1, idempotency_key="key-1")
            pid = server.pid
            server.stop("immediate")  # as a crash: no checkpoint, no goodbye to the clients
            assert (server.pid, server.running()) == (None, False)
            with pytest.raises(DatabaseUnreachableError, match="nothing was stored"):
                _store(db, 2, idempotency_key="key-2")
        server.start()
        assert server.pid not in (None, pid)
        with open_db(server.url) as db:
            second = _store(db, 2, idempotency_key="key-2")
            assert second.created
            sessions = all_sessions(db)
        assert [(s.id, s.metrics) for s in sessions] == [
            (first.id, {"left.path_length_mm": 999.0}),
            (second.id, {"left.path_length_mm": 998.0}),
        ]
    assert not server.folder.exists()


def test_two_stations_opening_a_new_server_database_at_once_both_migrate_it(pg_url):
    both = threading.Barrier(2)

    def open_and_read() -> str | None:
        both.wait()
        with open_db(pg_url) as db:
            return revision(db)

    with ThreadPoolExecutor(max_workers=2) as pool:
        revisions = list(pool.map(lambda _: open_and_read(), range(2)))
    assert revisions == ["0002", "0002"]
    with open_db(pg_url) as db:
        versions = _rows(db, sa.select(schema.schema_version.c.version).order_by("version"))
        assert versions == [(1,), (2,)]
        alembic = _rows(db, sa.text("SELECT version_num FROM lapsight_alembic_version"))
        assert alembic == [("0002",)]


# -------------------------------------------------------------------------- re-scores ----


def test_a_rescore_supersedes_the_session_of_its_source_in_every_reader(store):
    from lapsight.assessment.sessions import store_counts

    with open_db(store) as db:
        old = _store(db, 1, source_key="key-v1", source_id="video+rig", role="expert")
        new = _store(db, 2, source_key="key-v2", source_id="video+rig", role="expert")
        other = _store(db, 3, source_key="key-x", source_id="another video")
        assert old.created and new.created and other.created
        # The learning curve, the experts, a lookup by key or checksum: only the new one.
        assert [s.id for s in sessions_of(db, "ana")] == [new.id, other.id]
        assert [s.id for s in expert_sessions(db, "suturing")] == [new.id]
        assert sessions_with_source_key(db, ["key-v1", "key-v2"]) == {"key-v2": new.id}
        assert sessions_with_sha256(db, _sha("trajectory 1")) == []
        counts = store_counts(db)
        assert (counts["sessions"], counts["superseded"]) == (2, 1)
        # The old row stays, pointing at its successor.
        superseded = _rows(
            db,
            sa.select(schema.sessions.c.id, schema.sessions.c.superseded_by).order_by(
                schema.sessions.c.id
            ),
        )
        assert superseded == [(old.id, new.id), (new.id, None), (other.id, None)]


def test_a_session_a_rescore_hid_is_current_again_when_its_trajectory_comes_back(store):
    # v1 tracked T1, v2 changed it to T2 (T1 superseded), v3 gives T1 again: T1's session is
    # the current one again (its idempotency key is T1's), and T2's is hidden.
    with open_db(store) as db:
        key1 = session_key(_sha("trajectory 1"), "box-1")
        key2 = session_key(_sha("trajectory 2"), "box-1")
        v1 = _store(db, 1, idempotency_key=key1, source_key="k-v1", source_id="video")
        v2 = _store(db, 2, idempotency_key=key2, source_key="k-v2", source_id="video")
        assert [s.id for s in sessions_of(db, "ana")] == [v2.id]
        v3 = _store(db, 1, idempotency_key=key1, source_key="k-v3", source_id="video")
        assert (v3.id, v3.created) == (v1.id, False)
        assert [s.id for s in sessions_of(db, "ana")] == [v1.id]
        assert sessions_with_source_key(db, ["k-v1", "k-v2", "k-v3"]) == {"k-v3": v1.id}


def test_the_same_session_found_again_takes_the_newer_keys(store):
    with open_db(store) as db:
        key = session_key(_sha("trajectory 7"), "box-1")
        first = _store(db, 7, idempotency_key=key, source_key="key-v1", source_id="src")
        again = _store(db, 7, idempotency_key=key, source_key="key-v2", source_id="src")
        assert (again.id, again.created) == (first.id, False)
        assert sessions_with_source_key(db, ["key-v1", "key-v2"]) == {"key-v2": first.id}
        assert [s.id for s in sessions_of(db, "ana")] == [first.id]
