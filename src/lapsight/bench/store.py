"""The sessions store under concurrent writers: N processes storing sessions into one store at
once, as the stations and batch workers of a skills centre do (``lapsight bench batch``).

Each writer is its own process (``spawn``: nothing inherited from the caller), opens the store
once, waits for the others (a barrier, so they really overlap), then stores ``sessions``
sessions with distinct idempotency keys, timing each :func:`~lapsight.assessment.sessions.
store_session` call (the transaction, its waits for other writers' locks included). The
writers share five trainee names, so the creation of a person races too. Afterwards the rows
this run stored are counted. The store is opened (and migrated) once by the caller's process
first, so the timings are those of storing, never of a migration.
"""

from __future__ import annotations

import contextlib
import hashlib
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

import numpy as np
import sqlalchemy as sa

from lapsight.assessment import schema
from lapsight.assessment.sessions import open_db, session_key, store_session

__all__ = ["StoreBench", "store_writers_benchmark"]

#: The trainee names the writers share (each writer's session ``i`` is by ``NAMES[i % 5]``).
NAMES = ("ana", "bo", "chen", "dara", "eli")
#: Errors kept in :attr:`StoreBench.errors` (the first ones, in writer order).
ERRORS_KEPT = 10

# The writers' barrier, set in each writer process when it starts (a barrier reaches a spawned
# process only as an argument of its creation: the pool's initializer).
_BARRIER: Any = None


@dataclass(frozen=True, slots=True)
class StoreBench:
    """What the writers did: ``backend`` ``sqlite`` or ``postgresql``; ``writers`` processes;
    ``sent`` :func:`store_session` calls made; ``stored`` sessions of this run found in the
    store afterwards; ``errors`` the first :data:`ERRORS_KEPT` errors (``"writer 2, session
    17: DatabaseLockedError: ..."``); ``p50_ms``/``p99_ms`` the median and 99th percentile of
    one call, milliseconds (NaN when no call succeeded); ``wall_s`` seconds from the writers'
    start (after the barrier) to the last one's end; ``kib_per_session`` how much the store grew
    per session stored (the SQLite file with its WAL checkpointed, or ``pg_database_size``),
    KiB; ``server`` the backend's version (SQLite's library, PostgreSQL's server)."""

    backend: str
    writers: int
    sent: int
    stored: int
    errors: list[str]
    p50_ms: float
    p99_ms: float
    wall_s: float
    kib_per_session: float = float("nan")
    server: str = ""


def _start_writer(barrier: Any) -> None:
    global _BARRIER
    _BARRIER = barrier


def _write(url: str, run: str, writer: int, sessions: int) -> dict[str, Any]:
    """One writer's work (in its own process): open, wait for the others, store ``sessions``
    sessions; its timings (ms), errors, and start and end (``time.monotonic``, one clock for
    every process of the machine)."""
    timings: list[float] = []
    errors: list[str] = []
    db = None
    try:
        db = open_db(url)
    except Exception as exc:
        errors.append(f"writer {writer}, opening: {type(exc).__name__}: {exc}")
    _BARRIER.wait()  # reached by every writer, opened or not: none waits for ever
    start = time.monotonic()
    if db is not None:
        station = f"bench-{writer}"
        # Each session the size of a real one (the 8 suturing sessions of `lapsight bench
        # batch`: 64 metrics, 18 events, a 1.3 KB rig, a 3.8 KB metrics report).
        metrics = {f"left.metric_{k}_mm": float(k) for k in range(64)}
        events = [
            {"t_s": 0.5 * k, "kind": "speed", "message": "Left instrument: slow down"}
            for k in range(18)
        ]
        report = {"metrics": {k: v for k, v in metrics.items()}, "note": "x" * 1500}
        rig_text = "# rig\n" + "k = 1.0\n" * 160
        with db:
            for i in range(sessions):
                sha = hashlib.sha256(f"{run}/{writer}/{i}".encode()).hexdigest()
                t0 = time.perf_counter()
                try:
                    store_session(
                        db,
                        trainee=NAMES[i % len(NAMES)],
                        role="expert" if (writer + i) % 3 == 0 else "trainee",
                        task="suturing",
                        trajectory_path=f"bench/{writer}-{i}.csv",
                        trajectory_sha256=sha,
                        metrics=metrics,
                        units={f"metric_{k}_mm": "mm" for k in range(64)},
                        events=events,
                        metrics_json=report,
                        rig_toml=rig_text,
                        duration_s=60.0,
                        station=station,
                        idempotency_key=session_key(sha, station),
                        source_key=f"bench:{run}",
                    )
                except Exception as exc:
                    errors.append(f"writer {writer}, session {i}: {type(exc).__name__}: {exc}")
                else:
                    timings.append((time.perf_counter() - t0) * 1000.0)
    return {"timings": timings, "errors": errors, "start": start, "end": time.monotonic()}


def store_writers_benchmark(url: str, writers: int = 4, sessions: int = 200) -> StoreBench:
    """Store ``sessions`` sessions from each of ``writers`` processes at once into the store at
    ``url`` (an SQLite file path or a ``postgresql://`` URL, as
    :func:`~lapsight.assessment.sessions.open_db` takes), and measure each store and the whole.

    Run it on a store of its own (a new file, or a throwaway cluster: ``lapsight.bench.
    pgserver``): its sessions stay there, tagged with this run's ``source_key``
    (``bench:<uuid>``) so that a second run counts only its own.
    """
    if writers < 1 or sessions < 1:
        raise ValueError(f"writers and sessions must be at least 1, got {writers}, {sessions}")
    run = uuid.uuid4().hex
    with open_db(url) as db:  # migrated here, before the clock starts
        backend = db.dialect
        size_before, server = _size(db)
    ctx = get_context("spawn")
    barrier = ctx.Barrier(writers)
    with ProcessPoolExecutor(
        max_workers=writers, mp_context=ctx, initializer=_start_writer, initargs=(barrier,)
    ) as pool:
        futures = [pool.submit(_write, url, run, w, sessions) for w in range(writers)]
        done = [f.result() for f in futures]
    timings = np.array([ms for d in done for ms in d["timings"]], np.float64)
    errors = [e for d in done for e in d["errors"]]
    sessions_c = schema.sessions.c
    with open_db(url) as db:
        with db.reading("counting the stored sessions") as conn:
            stored = conn.execute(
                sa.select(sa.func.count())
                .select_from(schema.sessions)
                .where(sessions_c.source_key == f"bench:{run}")
            ).scalar_one()
        size_after, _ = _size(db)
    p50, p99 = np.percentile(timings, [50, 99]) if timings.size else (np.nan, np.nan)
    return StoreBench(
        backend=backend,
        writers=writers,
        sent=writers * sessions,
        stored=int(stored),
        errors=errors[:ERRORS_KEPT],
        p50_ms=float(p50),
        p99_ms=float(p99),
        wall_s=max(d["end"] for d in done) - min(d["start"] for d in done),
        kib_per_session=(size_after - size_before) / 1024 / stored if stored else float("nan"),
        server=server,
    )


def _size(db: Any) -> tuple[int, str]:
    """The store's size in bytes (an SQLite file with its WAL folded in first, or the
    PostgreSQL database's) and the backend's version."""
    if db.dialect == "postgresql":
        with db.reading("measuring its size") as conn:
            size = conn.execute(sa.text("SELECT pg_database_size(current_database())")).scalar()
            version = conn.execute(sa.text("SHOW server_version")).scalar()
        return int(size), f"PostgreSQL {version}"
    import sqlite3

    path = db.target.path
    # The WAL folded into the file first (on a connection of its own: the store's may hold a
    # statement), so the size is the data's, not the log's.
    with contextlib.closing(sqlite3.connect(path)) as conn:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    size = sum(p.stat().st_size for p in path.parent.glob(path.name + "*") if p.is_file())
    return size, f"SQLite {sqlite3.sqlite_version}"
