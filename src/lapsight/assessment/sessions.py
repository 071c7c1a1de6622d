"""The sessions store: every assessed session, its metrics and feedback events, in SQLite or on
a shared PostgreSQL server, through SQLAlchemy Core with Alembic's migrations.

Where it lives (:func:`locate`): ``open_db(target)`` with a file path or a URL, else the
``LAPSIGHT_DB`` environment variable, else ``user_data_dir("lapsight")/sessions.sqlite``. A
URL ``postgresql://user:password@host:5432/db`` (or ``postgresql+psycopg://``) selects a
PostgreSQL server, so every station of a skills centre shares one history; anything else is an
SQLite file (``sqlite:///path`` is one too). Messages never show a URL's password.

Schema (Alembic revision :data:`~lapsight.assessment.schema.HEAD`; ``migrations/versions``
holds the steps, run when a store is opened: a file made before Alembic, at ``schema_version``
1, is stamped revision 0001 and migrated on, with nothing lost):

* ``trainees(id, name UNIQUE, role, created_utc)``: a person; ``role`` is ``trainee``,
  ``expert`` or ``educator`` (an educator keeps that role; otherwise the role of the person's
  latest session).
* ``sessions(id, trainee_id, role, task, date_utc, recorded_utc, rig_toml, rig_path, rig_sha256,
  trajectory_path, trajectory_sha256, duration_s, metrics_json, lapsight_version, station,
  idempotency_key, source_key, source_id, superseded_by)``: one assessed session. ``role`` is
  the role the person had in *this* session (``trainee`` or ``expert``; references are built
  from the ``expert`` ones). ``rig_toml`` is the rig file's text and ``rig_sha256`` its SHA-256
  (both NULL without a rig); ``trajectory_sha256`` is the SHA-256 of the trajectory file's
  bytes, so a later reader can tell the file was changed. ``metrics_json`` is the metrics
  library's whole report (``MetricsReport.to_dict()``). ``station`` names the station that
  stored it (NULL for sessions from before stations were recorded); ``idempotency_key`` (UNIQUE,
  :func:`session_key`: the trajectory's SHA-256 and the station) makes a second store of the
  same session return the first one's id instead of a copy; ``source_key`` is the batch's key of
  the video, the rig and the method's version (:mod:`lapsight.batch`), ``source_id`` the video's
  alone. A batch run with a newer method stores a new session of the same
  ``source_id`` and sets the old one's ``superseded_by`` to it: every reader here sees only
  current sessions (``superseded_by`` NULL), and the old rows stay for an audit.
* ``metrics(session_id, key, value, unit, missing_reason, seq)``: one row per metric, flat keys
  as ``left.path_length_mm`` or ``bimanual.crossings``, ``seq`` its place in the report; a
  metric that could not be computed has ``value`` NULL and the reason, never a number.
* ``events(id, session_id, t_s, instrument, kind, state, message)``: the online assessor's
  feedback events of the session, in time order.
* ``task_references(task, built_utc, reference_json)``: the expert reference of each task
  (written by :mod:`lapsight.assessment.reference`).
* ``schema_version(version)`` beside Alembic's ``lapsight_alembic_version`` (a name of its own,
  so another application's Alembic table in the same PostgreSQL database is no clash): a
  lapsight from before the
  Alembic migrations reads only this, and so refuses a newer store with a clear message.

Every save is one transaction: a failure part way leaves no partial session. On SQLite a
writer takes the file's lock at the start (``BEGIN IMMEDIATE``) and waits up to the busy
timeout (:data:`BUSY_TIMEOUT_S`) for another writer, so concurrent stations and batch workers
queue instead of failing; the file is in WAL mode, so readers never wait for a writer. A lock
held longer raises :class:`DatabaseLockedError`, a file that is not a sessions database
:class:`DatabaseCorruptError`, a server that does not answer :class:`DatabaseUnreachableError`;
each says which store and what to do, and leaves the session's own files (trajectory, report,
JSON) to the caller.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import socket
import sqlite3
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import sqlalchemy as sa

from lapsight.assessment import schema as t
from lapsight.assessment.metrics import unit_of
from lapsight.errors import LapsightError

__all__ = [
    "BUSY_TIMEOUT_S",
    "PERSON_ROLES",
    "SCHEMA_VERSION",
    "SESSION_ROLES",
    "VERSION_TABLE",
    "DatabaseCorruptError",
    "DatabaseError",
    "DatabaseLockedError",
    "DatabaseUnreachableError",
    "DbTarget",
    "EventRow",
    "SessionRow",
    "SessionsDB",
    "Stored",
    "all_events",
    "all_sessions",
    "default_db_path",
    "default_station",
    "existing_store",
    "expert_sessions",
    "file_sha256",
    "latest_from_file",
    "learning_curve",
    "load_reference_json",
    "locate",
    "mark_source",
    "migrate",
    "open_db",
    "save_reference_json",
    "save_session",
    "session",
    "session_events",
    "session_key",
    "sessions_by_id",
    "sessions_of",
    "sessions_with_sha256",
    "sessions_with_source_key",
    "set_role",
    "store_counts",
    "store_session",
    "trainees",
]

#: Seconds a statement waits for another process's lock (SQLite), or for the server to answer
#: a connection (PostgreSQL), before a :class:`DatabaseError`.
BUSY_TIMEOUT_S = 5.0
#: The role of a person in the ``trainees`` table.
PERSON_ROLES = ("trainee", "expert", "educator")
#: The role of a person in one session (references are built from ``expert`` sessions).
SESSION_ROLES = ("trainee", "expert")
#: The ``schema_version`` number of :data:`~lapsight.assessment.schema.HEAD` (revision 0002).
SCHEMA_VERSION = 2

# SQLite's primary result codes (sqlite3.Error.sqlite_errorcode holds the extended code).
_SQLITE_BUSY = 5
_SQLITE_LOCKED = 6
_SQLITE_CORRUPT = 11
_SQLITE_CANTOPEN = 14
_SQLITE_NOTADB = 26
_SQLITE_READONLY = 8
#: Alembic's table of the store's revision (not its default ``alembic_version``: a database
#: shared with another application that uses Alembic keeps both).
VERSION_TABLE = "lapsight_alembic_version"
#: The key of the PostgreSQL advisory lock that serialises migrations of one database.
_MIGRATION_LOCK = 7_411_170
#: Alembic keeps the migration it runs in process-wide proxies (``alembic.context``, ``op``):
#: two threads migrating two stores at once would run each other's steps on the wrong
#: connection. Taken before the store's own lock (never after), so no two locks cross.
_ALEMBIC_LOCK = threading.Lock()

_MIGRATIONS_DIR = Path(__file__).with_name("migrations")
_OUR_TABLES = {"schema_version", "trainees", "sessions", "metrics", "events", "task_references"}
_WHAT_TO_DO = "pass --db with another file or URL (or set LAPSIGHT_DB)"


class DatabaseError(LapsightError):
    """The sessions database cannot be opened, read or written (exit code 1)."""

    exit_code = 1


class DatabaseLockedError(DatabaseError):
    """Another process held the database's lock for longer than the busy timeout."""


class DatabaseCorruptError(DatabaseError):
    """The file is not a lapsight sessions database (not SQLite, damaged, or another schema)."""


class DatabaseUnreachableError(DatabaseError):
    """The database server does not answer (down, wrong address, refused the login)."""


# ------------------------------------------------------------------------------ where ----


@dataclass(frozen=True, slots=True)
class DbTarget:
    """Where a sessions store lives: ``url`` SQLAlchemy's URL (with its password), ``shown``
    the same for messages (the file's path, or the URL without its password), ``path`` the
    SQLite file (None for a server)."""

    url: str
    shown: str
    path: Path | None

    @property
    def is_server(self) -> bool:
        return self.path is None

    def exists(self) -> bool:
        """True if there is a store to read: the SQLite file exists (a server always counts:
        reading creates nothing there that was not meant to be)."""
        return self.path is None or self.path.exists()

    def __str__(self) -> str:
        return self.shown


_SERVER_SCHEMES = re.compile(r"^(postgres|postgresql)(\+\w+)?://", re.IGNORECASE)


def _hide_password(url: str) -> str:
    """``url`` with its password replaced by ``***``: the user part's (SQLAlchemy's own
    parser, so a password holding ``/`` or ``@`` is found as the driver finds it) and a
    ``password=`` query parameter's. Text that is not a URL at all keeps only its scheme."""
    try:
        parsed = sa.engine.make_url(url)
    except (sa.exc.ArgumentError, ValueError):
        return url.split("://", 1)[0] + "://***" if "://" in url else url
    if "password" in parsed.query:
        parsed = parsed.update_query_dict({"password": "***"})
    return parsed.render_as_string(hide_password=True)


def locate(target: str | os.PathLike[str] | DbTarget | None = None) -> DbTarget:
    """The store ``target`` names: a :class:`DbTarget` as it is; a PostgreSQL URL (its driver
    made ``psycopg``); ``sqlite:///path`` or a file path (``~`` expanded); None: the
    ``LAPSIGHT_DB`` environment variable, else :func:`default_db_path`."""
    if isinstance(target, DbTarget):
        return target
    if target is None:
        env = os.environ.get("LAPSIGHT_DB", "").strip()
        target = env or default_db_path()
    text = os.fspath(target)
    if isinstance(target, str) and _SERVER_SCHEMES.match(text):
        url = _SERVER_SCHEMES.sub("postgresql+psycopg://", text, count=1)
        return DbTarget(url=url, shown=_hide_password(text), path=None)
    if isinstance(target, str) and text.lower().startswith("sqlite:///"):
        text = text[len("sqlite:///") :]
    elif isinstance(target, str) and re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", text):
        scheme = text.split("://", 1)[0]
        raise DatabaseError(
            f"{_hide_password(text)}: lapsight stores sessions in SQLite files or on PostgreSQL "
            f"(postgresql://user@host/db), not {scheme!r}; {_WHAT_TO_DO}"
        )
    path = Path(text).expanduser()
    return DbTarget(url=f"sqlite:///{path}", shown=str(path), path=path)


def existing_store(target: str | os.PathLike[str] | DbTarget | None = None) -> DbTarget:
    """:func:`locate`'s store, for a command that only reads it: a DatabaseError saying how to
    start one when it is an SQLite file that does not exist (reading creates none)."""
    where = locate(target)
    if not where.exists():
        raise DatabaseError(
            f"{where.shown}: no sessions database yet; assess a session with 'lapsight assess "
            "TRAJ --trainee NAME' to start one, or pass --db"
        )
    return where


def default_db_path() -> Path:
    """The SQLite file used unless ``--db`` says otherwise: ``$LAPSIGHT_DB`` when it is a file
    path, else ``user_data_dir("lapsight")/sessions.sqlite`` (:func:`locate` also reads a URL
    there)."""
    from platformdirs import user_data_dir

    env = os.environ.get("LAPSIGHT_DB", "").strip()
    if env and not _SERVER_SCHEMES.match(env):
        return Path(env).expanduser()
    return Path(user_data_dir("lapsight")) / "sessions.sqlite"


def default_station(source: str | os.PathLike[str] | None = None) -> str:
    """The station id when neither the rig nor the config names one: the host name, plus the
    source it reads (one computer may run several boxes), e.g. ``box-pc-3:/dev/video0`` or
    ``box-pc-3:tcp://127.0.0.1:5000``."""
    host = socket.gethostname() or "localhost"
    return host if source is None or str(source) == "" else f"{host}:{source}"


def session_key(trajectory_sha256: str, station: str | None) -> str:
    """The idempotency key of a session: SHA-256 of the trajectory's SHA-256 and the station,
    so the same recording stored twice by one station (a retry, a re-run batch task, a
    ``--recover`` after a store that did go through) is one session."""
    text = f"{trajectory_sha256}\n{station or ''}"
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's bytes, as 64 lowercase hex digits (read in 1 MiB chunks)."""
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as exc:
        raise DatabaseError(
            f"{path}: cannot read the file to take its checksum ({exc.strerror or exc})"
        ) from exc
    return digest.hexdigest()


# ------------------------------------------------------------------------------- rows ----


@dataclass(frozen=True, slots=True)
class SessionRow:
    """One stored session, as read back.

    ``date_utc`` ISO 8601 with the UTC offset; ``duration_s`` seconds (None if unknown);
    ``metrics`` flat key (``left.path_length_mm``) -> value, only the computed ones; ``missing``
    flat key -> why it could not be computed; ``units`` flat key -> unit (``""`` dimensionless);
    ``station`` the station that stored it (None before stations were recorded).
    """

    id: int
    trainee: str
    role: str
    task: str
    date_utc: str
    duration_s: float | None
    trajectory_path: str
    trajectory_sha256: str
    rig_path: str | None
    rig_sha256: str | None
    metrics: dict[str, float] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    missing: dict[str, str] = field(default_factory=dict)
    station: str | None = None


@dataclass(frozen=True, slots=True)
class EventRow:
    """One stored feedback event: ``t_s`` seconds from the session start."""

    t_s: float
    instrument: str | None
    kind: str
    state: str | None
    message: str


@dataclass(frozen=True, slots=True)
class Stored:
    """What :func:`store_session` did: ``id`` the session's id; ``created`` False when the
    idempotency key was stored already (``id`` is then the earlier session's)."""

    id: int
    created: bool


# ----------------------------------------------------------------------------- handle ----


class SessionsDB:
    """An open sessions store (use :func:`open_db`); close it, or use it in a ``with``.
    ``conn`` is the SQLAlchemy connection, ``target`` where the store lives, ``path`` what
    messages call it (the SQLite file, or the URL without its password)."""

    def __init__(
        self, engine: sa.Engine, conn: sa.Connection, target: DbTarget, timeout_s: float
    ) -> None:
        self.engine = engine
        self.conn = conn
        self.target = target
        self.path: Path | str = target.path if target.path is not None else target.shown
        self.timeout_s = timeout_s

    @property
    def dialect(self) -> str:
        """``sqlite`` or ``postgresql``."""
        return self.conn.dialect.name

    def close(self) -> None:
        """Close the connection; closing twice is fine."""
        try:
            self.conn.close()
        finally:
            self.engine.dispose()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @contextmanager
    def guard(self, doing: str, *, wrote: bool = False) -> Iterator[None]:
        """Turn the driver's errors met while ``doing`` (e.g. "storing the session") into
        :class:`DatabaseError` subclasses naming this store and what to do (``wrote``: inside a
        rolled-back write transaction, which the message then says)."""
        try:
            yield
        except sa.exc.DBAPIError as exc:
            raise _translate(exc, self.target, doing, self.timeout_s, wrote) from exc
        except sa.exc.SQLAlchemyError as exc:
            kept = "; nothing was stored (the transaction was rolled back)" if wrote else ""
            raise DatabaseError(
                f"{self.path}: sessions database error while {doing}: {exc}{kept}"
            ) from exc

    @contextmanager
    def transaction(self, doing: str) -> Iterator[sa.Connection]:
        """One write transaction (on SQLite ``BEGIN IMMEDIATE``: it waits up to the busy
        timeout for other writers), committed on success and rolled back on any exception:
        nothing partial stays."""
        with self.guard(doing, wrote=True):
            self.conn.info["immediate"] = True
            try:
                with self.conn.begin():
                    yield self.conn
            finally:
                self.conn.info["immediate"] = False

    @contextmanager
    def reading(self, doing: str) -> Iterator[sa.Connection]:
        """One read transaction, ended at once (an open one would keep SQLite's snapshot)."""
        with self.guard(doing), self.conn.begin():
            yield self.conn


def _driver_error(exc: sa.exc.DBAPIError) -> BaseException:
    return exc.orig if exc.orig is not None else exc


def _translate(
    exc: sa.exc.DBAPIError, target: DbTarget, doing: str, timeout_s: float, wrote: bool = False
) -> DatabaseError:
    orig = _driver_error(exc)
    text = " ".join(str(orig).split())  # one line
    if target.is_server:
        return _translate_server(exc, target, doing, text, wrote)
    path = target.shown
    code = getattr(orig, "sqlite_errorcode", None)
    primary = None if code is None else code & 0xFF
    if primary in (_SQLITE_BUSY, _SQLITE_LOCKED) or "locked" in text:
        return DatabaseLockedError(
            f"{path}: the sessions database is locked by another program (waited "
            f"{timeout_s:g} s while {doing}); close the other lapsight or program using it "
            f"and try again, or {_WHAT_TO_DO}"
        )
    if primary in (_SQLITE_NOTADB, _SQLITE_CORRUPT) or "not a database" in text:
        return DatabaseCorruptError(
            f"{path}: not a lapsight sessions database or damaged ({text}) while {doing}; "
            f"move the file aside to start a new database, or {_WHAT_TO_DO}"
        )
    if primary == _SQLITE_CANTOPEN:
        return DatabaseError(
            f"{path}: cannot open the sessions database ({text}); check that its folder exists "
            f"and is writable, or {_WHAT_TO_DO}"
        )
    if primary == _SQLITE_READONLY:
        return DatabaseError(
            f"{path}: the sessions database is read-only ({text}); make it writable, or "
            f"{_WHAT_TO_DO}"
        )
    kept = "; nothing was stored (the transaction was rolled back)" if wrote else ""
    return DatabaseError(f"{path}: sessions database error while {doing}: {text}{kept}")


def _translate_server(
    exc: sa.exc.DBAPIError, target: DbTarget, doing: str, text: str, wrote: bool
) -> DatabaseError:
    url = target.shown
    # Never a password in a message: the driver's text may quote the connection string.
    parsed = sa.engine.make_url(target.url)
    for secret in (parsed.password, parsed.query.get("password")):
        if secret and isinstance(secret, str):
            text = text.replace(secret, "***")
    # SQLSTATE class 08 (connection exception), 57P (the server shutting down) or none at all
    # (the driver could not connect): the server is not there. Anything else (a constraint, a
    # serialisation failure) is an answer from it.
    state = getattr(_driver_error(exc), "sqlstate", None)
    unreachable = (
        exc.connection_invalidated
        or isinstance(exc, sa.exc.InterfaceError)
        or (
            isinstance(exc, sa.exc.OperationalError)
            and (state is None or str(state).startswith(("08", "57P")))
        )
    )
    if unreachable:
        kept = "; nothing was stored (the transaction was rolled back)" if wrote else ""
        return DatabaseUnreachableError(
            f"{url}: the sessions database server does not answer while {doing} ({text})"
            f"{kept}; check that PostgreSQL runs there and takes this user, or {_WHAT_TO_DO}"
        )
    kept = "; nothing was stored (the transaction was rolled back)" if wrote else ""
    return DatabaseError(f"{url}: sessions database error while {doing}: {text}{kept}")


def _engine(target: DbTarget, timeout_s: float) -> sa.Engine:
    """An engine of one connection at a time (NullPool: a handle's connection is its own, and
    closed with it)."""
    if target.path is None:
        return sa.create_engine(
            target.url,
            poolclass=sa.pool.NullPool,
            connect_args={"connect_timeout": max(1, math.ceil(timeout_s))},
        )
    # URL.create: a path holding "%", "?" or "#" is a file name, never URL syntax.
    engine = sa.create_engine(
        sa.engine.URL.create("sqlite", database=str(target.path)),
        poolclass=sa.pool.NullPool,
        connect_args={"timeout": timeout_s},
    )

    # SQLAlchemy's documented recipe for pysqlite: hand transactions to SQLite itself (the
    # driver's own would begin late and never IMMEDIATE), then begin each one ourselves.
    @sa.event.listens_for(engine, "connect")
    def _connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None
        cursor = dbapi_conn.cursor()
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.close()

    @sa.event.listens_for(engine, "begin")
    def _begin(conn: sa.Connection) -> None:
        immediate = conn.info.get("immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine


def open_db(
    target: str | os.PathLike[str] | DbTarget | None = None,
    *,
    timeout_s: float = BUSY_TIMEOUT_S,
    migrate_to_head: bool = True,
) -> SessionsDB:
    """Open (creating or migrating as needed) the sessions store at ``target`` (a file path, a
    URL or a :class:`DbTarget`; None: :func:`locate`'s default). ``timeout_s``: how long a
    statement waits for another process's lock, or the server to answer. Raises
    :class:`DatabaseLockedError`, :class:`DatabaseCorruptError`,
    :class:`DatabaseUnreachableError` or :class:`DatabaseError` with a one-line message."""
    where = locate(target)
    if where.path is not None:
        if where.path.is_dir():
            raise DatabaseError(
                f"{where.path}: is a folder; --db takes the path of a database file"
            )
        try:
            where.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DatabaseError(
                f"{where.path}: cannot create its folder ({exc.strerror or exc}); {_WHAT_TO_DO}"
            ) from exc
    try:
        engine = _engine(where, timeout_s)
    except (sa.exc.ArgumentError, ValueError) as exc:
        raise DatabaseError(f"{where.shown}: not a database URL ({exc}); {_WHAT_TO_DO}") from exc
    db: SessionsDB | None = None
    try:
        try:
            conn = engine.connect()
        except sa.exc.DBAPIError as exc:
            raise _translate(exc, where, "opening it", timeout_s) from exc
        db = SessionsDB(engine, conn, where, timeout_s)
        if migrate_to_head:
            migrate(db)
        if where.path is not None:
            _wal(db)
    except BaseException:
        if db is not None:
            db.close()
        else:
            engine.dispose()
        raise
    return db


# ------------------------------------------------------------------------- migrations ----


def _alembic_config(conn: sa.Connection) -> Any:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(_MIGRATIONS_DIR))
    cfg.attributes["connection"] = conn
    return cfg


def _revisions() -> set[str]:
    from alembic.script import ScriptDirectory

    script = ScriptDirectory(str(_MIGRATIONS_DIR))
    return {rev.revision for rev in script.walk_revisions()}


def _state(db: SessionsDB, conn: sa.Connection) -> str | None:
    """The store's revision: None for an empty store, "legacy" for a file at
    ``schema_version`` 1 from before Alembic; raises for a store that is not ours or newer."""
    tables = set(sa.inspect(conn).get_table_names())
    ours = tables & (_OUR_TABLES | {VERSION_TABLE})
    if not ours:
        if tables and db.target.path is not None:
            shown = ", ".join(sorted(tables)[:5])
            raise DatabaseCorruptError(
                f"{db.path}: is an SQLite file but not a lapsight sessions database (its tables "
                f"are {shown}); {_WHAT_TO_DO}"
            )
        return None  # an empty file, or a server database (other tables may share it)
    if VERSION_TABLE in tables:
        found = conn.execute(sa.text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar()
        if found is None:
            return None
        if found not in _revisions():
            raise DatabaseError(
                f"{db.path}: the sessions database is at revision {found}, made by a newer "
                f"lapsight (this one knows up to {t.HEAD}); upgrade lapsight, or {_WHAT_TO_DO}"
            )
        return str(found)
    if "schema_version" not in tables:
        shown = ", ".join(sorted(tables)[:5])
        raise DatabaseCorruptError(
            f"{db.path}: is not a lapsight sessions database (its tables are {shown}); "
            f"{_WHAT_TO_DO}"
        )
    version = conn.execute(sa.text("SELECT MAX(version) FROM schema_version")).scalar()
    version = int(version) if version is not None else 0
    if version > 1:
        raise DatabaseError(
            f"{db.path}: the sessions database has schema version {version}, made by a newer "
            f"lapsight (this one reads up to {SCHEMA_VERSION}); upgrade lapsight, or "
            f"{_WHAT_TO_DO}"
        )
    return "legacy"


def migrate(db: SessionsDB) -> tuple[str | None, str]:
    """Bring the store to :data:`~lapsight.assessment.schema.HEAD` in one transaction (another
    process migrating at the same moment waits: SQLite's write lock, PostgreSQL's advisory
    lock; so does another thread of this process migrating any store) and return (the revision
    it was at, the revision it is at). A file from before Alembic (``schema_version`` 1) is
    stamped revision 0001 first. Nothing changes when it is at head."""
    with db.reading("opening it") as conn:
        before = _state(db, conn)
    if before == t.HEAD:
        return before, before
    from alembic import command

    with _ALEMBIC_LOCK, db.transaction("migrating its tables") as conn:
        if db.dialect == "postgresql":
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _MIGRATION_LOCK})
        now = _state(db, conn)  # re-read under the lock: another process may have migrated
        if now != t.HEAD:
            cfg = _alembic_config(conn)
            if now == "legacy":
                command.stamp(cfg, "0001")
            command.upgrade(cfg, t.HEAD)
    return before, t.HEAD


def _wal(db: SessionsDB) -> None:
    """Put the SQLite file in WAL mode if it is not: readers (a dashboard, a report) never wait
    for a writer, nor writers for them. The mode stays with the file; it is set outside any
    transaction, as SQLite asks, and checked at every open (a change refused while another
    process held the file is tried again next time). A read-only folder keeps the old
    journal."""
    raw = db.conn.connection.dbapi_connection
    assert raw is not None
    with contextlib.suppress(sqlite3.Error):
        mode = raw.execute("PRAGMA journal_mode").fetchone()
        if not mode or str(mode[0]).lower() != "wal":
            raw.execute("PRAGMA journal_mode=WAL")


def revision(db: SessionsDB) -> str | None:
    """The store's Alembic revision (None for an empty store)."""
    with db.reading("reading its revision") as conn:
        state = _state(db, conn)
    return None if state == "legacy" else state


# ---------------------------------------------------------------------------- writing ----


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _iso_utc(date: datetime | str | None) -> str:
    """``date`` as ISO 8601 in UTC (naive datetimes are taken as local time); None: now."""
    if date is None:
        return _now_utc()
    if isinstance(date, str):
        try:
            date = datetime.fromisoformat(date)
        except ValueError:
            raise ValueError(
                f"date must be ISO 8601, e.g. 2024-05-01T10:00:00, got {date!r}"
            ) from None
    return date.astimezone(UTC).isoformat(timespec="seconds")


def _json_ready(value: Any) -> Any:
    """``value`` with NaN and infinities replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def _event_fields(event: Any) -> dict[str, Any]:
    """t_s, instrument, kind, state and message of an event object or mapping."""
    get: Callable[[str], Any]
    if isinstance(event, Mapping):
        get = event.get
    else:

        def get(name: str) -> Any:
            return getattr(event, name, None)

    time_s = get("t_s")
    return {
        "t_s": None if time_s is None else float(time_s),
        "instrument": get("instrument"),
        "kind": get("kind"),
        "state": get("state"),
        "message": get("message"),
    }


def _upsert(db: SessionsDB, table: sa.Table) -> Any:
    """The dialect's INSERT, which has ``on_conflict_do_nothing/do_update`` (SQLite and
    PostgreSQL spell ON CONFLICT alike; SQLAlchemy keeps one construct per dialect)."""
    if db.dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        return pg_insert(table)
    from sqlalchemy.dialects.sqlite import insert as sqlite_insert

    return sqlite_insert(table)


def save_session(db: SessionsDB, **kwargs: Any) -> int:
    """Store one assessed session in one transaction and return its id: :func:`store_session`
    (with the same arguments), for callers that need only the id."""
    return store_session(db, **kwargs).id


def store_session(
    db: SessionsDB,
    *,
    trainee: str,
    role: str,
    task: str,
    trajectory_path: str | os.PathLike[str],
    metrics: Mapping[str, float],
    units: Mapping[str, str] | None = None,
    missing: Mapping[str, str] | None = None,
    events: Iterable[Any] = (),
    duration_s: float | None = None,
    metrics_json: Mapping[str, Any] | None = None,
    rig_path: str | os.PathLike[str] | None = None,
    rig_toml: str | None = None,
    trajectory_sha256: str | None = None,
    date: datetime | str | None = None,
    station: str | None = None,
    idempotency_key: str | None = None,
    source_key: str | None = None,
    source_id: str | None = None,
) -> Stored:
    """Store one assessed session in one transaction.

    ``metrics`` flat key -> value (NaN values are stored as missing), ``units`` keyed by flat key or
    metric name, ``missing`` flat key -> reason; ``events`` objects (or mappings) with ``t_s,
    instrument, kind, state, message`` (the online assessor's ``FeedbackEvent``); ``metrics_json``
    the whole metrics report (default: built from the other arguments); ``rig_path``: the rig file,
    whose text is stored unless ``rig_toml`` is given; ``trajectory_sha256``: computed from the file
    when None; ``date``: when the session took place (default now); ``station``: which station
    stored it; ``idempotency_key`` (usually :func:`session_key`): if a session with this key is
    stored already, nothing is stored and that session's id comes back with ``created`` False (None:
    always a new session); ``source_key``, ``source_id``: the batch's keys of what the session was
    made from (the video, the rig and the method's version; the video alone): a new session
    supersedes the current one of the same ``source_id``, and a session found by its idempotency key
    takes these keys (the same trajectory from a newer method: the next batch skips it). The person
    is created on first use. Nothing is stored if anything fails (the error is a
    :class:`DatabaseError`).
    """
    name = trainee.strip() if isinstance(trainee, str) else ""
    if not name:
        raise ValueError(f"trainee must be a non-blank name, got {trainee!r}")
    if role not in SESSION_ROLES:
        raise ValueError(f"role must be one of {', '.join(SESSION_ROLES)}, got {role!r}")
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"task must be a non-blank name, got {task!r}")
    units = dict(units or {})
    missing = dict(missing or {})
    traj_path = Path(trajectory_path)
    traj_sha = trajectory_sha256 or file_sha256(traj_path)
    rig_sha = None
    if rig_toml is None and rig_path is not None:
        try:
            rig_toml = Path(rig_path).read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as exc:
            raise DatabaseError(f"{rig_path}: cannot read the rig to store it ({exc})") from exc
    if rig_toml is not None:
        rig_sha = hashlib.sha256(rig_toml.encode("utf-8")).hexdigest()
    rows: list[dict[str, Any]] = []
    for key, value in metrics.items():
        v = float(value)
        if math.isfinite(v):
            rows.append({"key": key, "value": v, "unit": unit_of(key, units), "why": None})
        else:
            reason = missing.get(key) or f"not a finite number ({v})"
            rows.append({"key": key, "value": None, "unit": unit_of(key, units), "why": reason})
    for key, reason in missing.items():
        if key not in metrics:
            why = str(reason) or "not computed"
            rows.append({"key": key, "value": None, "unit": unit_of(key, units), "why": why})
    if metrics_json is None:
        metrics_json = {"duration_s": duration_s, "metrics": dict(metrics), "missing": missing}
    blob = json.dumps(_json_ready(metrics_json), allow_nan=False)
    from lapsight import __version__

    now = _now_utc()
    head = {
        "role": role,
        "task": task.strip(),
        "date_utc": _iso_utc(date),
        "recorded_utc": now,
        "rig_toml": rig_toml,
        "rig_path": None if rig_path is None else str(Path(rig_path).resolve()),
        "rig_sha256": rig_sha,
        "trajectory_path": str(traj_path.resolve()),
        "trajectory_sha256": traj_sha,
        "duration_s": None if duration_s is None or not math.isfinite(duration_s) else duration_s,
        "metrics_json": blob,
        "lapsight_version": __version__,
        "station": station,
        "idempotency_key": idempotency_key,
        "source_key": source_key,
        "source_id": source_id,
    }
    with db.transaction("storing the session") as conn:
        if source_id is not None and db.dialect == "postgresql":
            # Two re-scores of one source at once (two batch hosts): one after the other, so
            # the second sees the first's row and supersedes it (SQLite's lock does this).
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(hashtext(:s))"), {"s": source_id})
        if idempotency_key is not None:
            earlier = conn.execute(
                sa.select(t.sessions.c.id).where(t.sessions.c.idempotency_key == idempotency_key)
            ).scalar()
            if earlier is not None:
                _take_source(conn, int(earlier), source_key, source_id)
                return Stored(int(earlier), created=False)
        person_id = _person(db, conn, name, role, now)
        insert = _upsert(db, t.sessions).values(trainee_id=person_id, **head)
        if idempotency_key is not None:
            # Another writer may store the same key between the look-up and here (PostgreSQL
            # lets both through to the insert): the unique index decides, and the loser reads
            # the winner's id.
            insert = insert.on_conflict_do_nothing(index_elements=["idempotency_key"])
        if conn.dialect.insert_returning:
            session_id = conn.execute(insert.returning(t.sessions.c.id)).scalar()
        else:  # SQLite before 3.35 has no RETURNING: the row's id, or no row on a conflict
            done = conn.execute(insert)
            pk = done.inserted_primary_key if done.rowcount else None
            session_id = None if pk is None else pk[0]
        if session_id is None:
            earlier = conn.execute(
                sa.select(t.sessions.c.id).where(t.sessions.c.idempotency_key == idempotency_key)
            ).scalar_one()
            _take_source(conn, int(earlier), source_key, source_id)
            return Stored(int(earlier), created=False)
        if source_id is not None:  # a re-score replaces the current session of its source
            _supersede(conn, source_id, int(session_id))
        if rows:
            conn.execute(
                sa.insert(t.metrics),
                [
                    {
                        "session_id": session_id,
                        "key": r["key"],
                        "value": r["value"],
                        "unit": r["unit"],
                        "missing_reason": r["why"],
                        "seq": i,
                    }
                    for i, r in enumerate(rows)
                ],
            )
        event_rows = [{"session_id": session_id, **_event_fields(e)} for e in events]
        if event_rows:
            conn.execute(sa.insert(t.events), event_rows)
    return Stored(int(session_id), created=True)


def _supersede(conn: sa.Connection, source_id: str, current: int) -> None:
    """Make ``current`` the session of ``source_id``: every other one superseded by it."""
    conn.execute(
        sa.update(t.sessions)
        .where(_S.source_id == source_id, _S.id != current)
        .values(superseded_by=current)
    )


def _take_source(
    conn: sa.Connection, session_id: int, source_key: str | None, source_id: str | None
) -> None:
    """Give a session found again (its trajectory unchanged) the batch's current keys; when a
    later re-score had superseded it (a method whose tracking came back to this trajectory),
    it is the current one of its source again."""
    values: dict[str, Any] = {
        k: v for k, v in (("source_key", source_key), ("source_id", source_id)) if v
    }
    if not values:
        return
    if source_id:
        values["superseded_by"] = None
    conn.execute(sa.update(t.sessions).where(_S.id == session_id).values(**values))
    if source_id:
        _supersede(conn, source_id, session_id)


def mark_source(
    db: SessionsDB, session_id: int, source_key: str | None, source_id: str | None = None
) -> None:
    """Give session ``session_id`` (the same trajectory, found by its SHA-256) the batch's keys,
    so the next batch run skips its video; a session of another source is left as it is."""
    if not (source_key or source_id):
        return
    with db.transaction("marking the session's source") as conn:
        found = conn.execute(sa.select(_S.source_id).where(_S.id == session_id)).one_or_none()
        # A session of another source whose trajectory has the same bytes (the same recording
        # filed twice) keeps its own keys: the batch then stores this one as a session of its
        # own.
        if found is not None and found[0] in (None, source_id):
            _take_source(conn, session_id, source_key, source_id)


def _person(db: SessionsDB, conn: sa.Connection, name: str, role: str, now: str) -> int:
    """The id of the person ``name``, created with ``role`` on first use (a concurrent
    creation by another station is no error); their role follows this session's unless they
    are an educator."""
    conn.execute(
        _upsert(db, t.trainees)
        .values(name=name, role=role, created_utc=now)
        .on_conflict_do_nothing(index_elements=["name"])
    )
    person_id, person_role = conn.execute(
        sa.select(t.trainees.c.id, t.trainees.c.role).where(t.trainees.c.name == name)
    ).one()
    if person_role != "educator" and person_role != role:
        conn.execute(sa.update(t.trainees).where(t.trainees.c.id == person_id).values(role=role))
    return int(person_id)


def set_role(db: SessionsDB, trainee: str, role: str) -> None:
    """Set a person's role (``trainee``, ``expert`` or ``educator``), creating the person."""
    if role not in PERSON_ROLES:
        raise ValueError(f"role must be one of {', '.join(PERSON_ROLES)}, got {role!r}")
    insert = _upsert(db, t.trainees).values(name=trainee.strip(), role=role, created_utc=_now_utc())
    with db.transaction("setting a role") as conn:
        conn.execute(
            insert.on_conflict_do_update(
                index_elements=["name"], set_={"role": insert.excluded.role}
            )
        )


# ---------------------------------------------------------------------------- reading ----

_S = t.sessions.c
_HEAD_COLUMNS = (
    _S.id,
    t.trainees.c.name,
    _S.role,
    _S.task,
    _S.date_utc,
    _S.duration_s,
    _S.trajectory_path,
    _S.trajectory_sha256,
    _S.rig_path,
    _S.rig_sha256,
    _S.station,
)


def _read_sessions(
    db: SessionsDB, *where: sa.ColumnElement[bool], current_only: bool = True
) -> list[SessionRow]:
    """The sessions matching ``where`` (all of them), oldest first, with their metrics; only
    the current ones (not superseded by a re-score) unless ``current_only`` is False."""
    joined = t.sessions.join(t.trainees, t.trainees.c.id == _S.trainee_id)
    if current_only:
        where = (*where, _S.superseded_by.is_(None))  # a re-scored session is its new one
    chosen = sa.select(*_HEAD_COLUMNS).select_from(joined).where(*where)
    names: tuple[str, ...] = ("id", "trainee", "role", "task", "date_utc", "duration_s")
    names += ("trajectory_path", "trajectory_sha256", "rig_path", "rig_sha256", "station")
    m = t.metrics.c
    by_id: dict[int, SessionRow] = {}
    out = []
    with db.reading("reading sessions") as conn:
        for head in conn.execute(chosen.order_by(_S.date_utc, _S.id)):
            row = SessionRow(**dict(zip(names, head, strict=True)))  # metrics filled below
            by_id[row.id] = row
            out.append(row)
        # The metrics of exactly the sessions read (a session another station stores
        # meanwhile is not among them: each statement may see a newer state of the store),
        # in bounded IN lists.
        ids = list(by_id)
        for start in range(0, len(ids), 500):
            for session_id, key, value, unit, reason in conn.execute(
                sa.select(m.session_id, m.key, m.value, m.unit, m.missing_reason)
                .where(m.session_id.in_(ids[start : start + 500]))
                .order_by(m.session_id, m.seq)
            ):
                row = by_id[session_id]
                row.units[key] = unit
                if value is None:
                    row.missing[key] = reason
                else:
                    row.metrics[key] = float(value)
    return out


def sessions_by_id(
    db: SessionsDB, ids: Sequence[int], *, current_only: bool = True
) -> list[SessionRow]:
    """The stored sessions of these ids, oldest first (``current_only`` False: also those a
    re-score superseded)."""
    found: list[SessionRow] = []
    for start in range(0, len(ids), 500):
        part = [int(i) for i in ids[start : start + 500]]
        found += _read_sessions(db, _S.id.in_(part), current_only=current_only)
    return sorted(found, key=lambda r: (r.date_utc, r.id))


def session(db: SessionsDB, session_id: int) -> SessionRow:
    """The stored session ``session_id``; DatabaseError if there is none."""
    rows = _read_sessions(db, _S.id == session_id)
    if not rows:
        raise DatabaseError(f"{db.path}: no session with id {session_id}")
    return rows[0]


def session_events(db: SessionsDB, session_id: int) -> list[EventRow]:
    """The feedback events of session ``session_id``, in time order."""
    e = t.events.c
    with db.reading("reading events") as conn:
        found = conn.execute(
            sa.select(e.t_s, e.instrument, e.kind, e.state, e.message)
            .where(e.session_id == session_id)
            .order_by(e.t_s, e.id)
        ).all()
    return [EventRow(*row) for row in found]


def store_counts(db: SessionsDB) -> dict[str, int]:
    """How many people, current sessions, sessions superseded by a re-score, stations
    (distinct; sessions stored before stations were recorded have none), events and task
    references the store holds."""
    with db.reading("counting its rows") as conn:
        return {
            "people": conn.execute(sa.select(sa.func.count()).select_from(t.trainees)).scalar_one(),
            "sessions": conn.execute(
                sa.select(sa.func.count()).where(_S.superseded_by.is_(None))
            ).scalar_one(),
            "superseded": conn.execute(
                sa.select(sa.func.count()).where(_S.superseded_by.is_not(None))
            ).scalar_one(),
            "stations": conn.execute(
                sa.select(sa.func.count(sa.distinct(_S.station)))
            ).scalar_one(),
            "events": conn.execute(sa.select(sa.func.count()).select_from(t.events)).scalar_one(),
            "references": conn.execute(
                sa.select(sa.func.count()).select_from(t.task_references)
            ).scalar_one(),
        }


def all_events(db: SessionsDB) -> list[tuple[int, EventRow]]:
    """Every stored feedback event as (session id, event), by session and time."""
    e = t.events.c
    with db.reading("reading events") as conn:
        found = conn.execute(
            sa.select(e.session_id, e.t_s, e.instrument, e.kind, e.state, e.message).order_by(
                e.session_id, e.t_s, e.id
            )
        ).all()
    return [(int(row[0]), EventRow(*row[1:])) for row in found]


def all_sessions(db: SessionsDB, task: str | None = None) -> list[SessionRow]:
    """Every stored session (of ``task`` if given), from every station, oldest first."""
    return _read_sessions(db) if task is None else _read_sessions(db, _S.task == task)


def sessions_of(db: SessionsDB, trainee: str, task: str | None = None) -> list[SessionRow]:
    """The sessions of ``trainee`` (of ``task`` if given), from every station, oldest first."""
    who = t.trainees.c.name == trainee.strip()
    if task is None:
        return _read_sessions(db, who)
    return _read_sessions(db, who, _S.task == task)


def sessions_with_sha256(db: SessionsDB, sha256: str) -> list[SessionRow]:
    """The stored sessions whose trajectory file had these bytes (``trajectory_sha256``, the
    file's SHA-256 in hex), from any station, oldest first (``lapsight assess`` stores a file
    once, unless ``--again``)."""
    return _read_sessions(db, _S.trajectory_sha256 == sha256)


def sessions_with_source_key(db: SessionsDB, keys: Sequence[str]) -> dict[str, int]:
    """Which of the batch's source ``keys`` are stored: key -> session id (the latest)."""
    if not keys:
        return {}
    found: dict[str, int] = {}
    with db.reading("looking up stored sessions") as conn:
        for start in range(0, len(keys), 500):  # bounded IN lists
            part = list(keys[start : start + 500])
            for key, sid in conn.execute(
                sa.select(_S.source_key, sa.func.max(_S.id))
                .where(_S.source_key.in_(part), _S.superseded_by.is_(None))
                .group_by(_S.source_key)
            ):
                found[str(key)] = int(sid)
    return found


def latest_from_file(db: SessionsDB, trajectory_path: str | os.PathLike[str]) -> int | None:
    """The id of the latest session stored from the trajectory file at this path (None if
    none)."""
    with db.reading("looking the session up") as conn:
        found = conn.execute(
            sa.select(sa.func.max(_S.id)).where(
                _S.trajectory_path == str(Path(trajectory_path).resolve())
            )
        ).scalar()
    return None if found is None else int(found)


def learning_curve(db: SessionsDB, trainee: str, task: str) -> list[SessionRow]:
    """The learning curve of ``trainee`` on ``task``: their sessions of it from every station,
    oldest first (the n-th row is attempt n), whatever role they had in each."""
    return sessions_of(db, trainee, task)


def expert_sessions(db: SessionsDB, task: str) -> list[SessionRow]:
    """Every session of ``task`` recorded with the ``expert`` role, from every station, oldest
    first."""
    return _read_sessions(db, _S.role == "expert", _S.task == task)


def trainees(db: SessionsDB) -> list[tuple[str, str]]:
    """Every person as (name, role), by name."""
    p = t.trainees.c
    with db.reading("reading trainees") as conn:
        return [
            (str(n), str(r)) for n, r in conn.execute(sa.select(p.name, p.role).order_by(p.name))
        ]


def save_reference_json(db: SessionsDB, task: str, reference: Mapping[str, Any]) -> None:
    """Store (replace) the reference of ``task``, a JSON-ready mapping, in one transaction."""
    blob = json.dumps(_json_ready(reference), allow_nan=False)
    insert = _upsert(db, t.task_references).values(
        task=task, built_utc=_now_utc(), reference_json=blob
    )
    with db.transaction("storing the reference") as conn:
        conn.execute(
            insert.on_conflict_do_update(
                index_elements=["task"],
                set_={
                    "built_utc": insert.excluded.built_utc,
                    "reference_json": insert.excluded.reference_json,
                },
            )
        )


def load_reference_json(db: SessionsDB, task: str) -> dict[str, Any] | None:
    """The stored reference of ``task`` (None if none was built)."""
    r = t.task_references.c
    with db.reading("reading the reference") as conn:
        blob = conn.execute(sa.select(r.reference_json).where(r.task == task)).scalar()
    if blob is None:
        return None
    try:
        return json.loads(blob)
    except json.JSONDecodeError as exc:
        raise DatabaseCorruptError(
            f"{db.path}: the stored reference of task {task!r} is damaged ({exc}); rebuild it "
            f"with 'lapsight reference build --task {task}'"
        ) from exc
