"""The sessions store's tables as SQLAlchemy Core objects: the schema at Alembic's head.

:mod:`lapsight.assessment.sessions` reads and writes through these; the migrations in
``migrations/versions`` build them step by step (a new column is a new revision there *and* a
column here). The tables are described in :mod:`lapsight.assessment.sessions`.
"""

from __future__ import annotations

import sqlalchemy as sa

__all__ = [
    "HEAD",
    "METADATA",
    "events",
    "metrics",
    "schema_version",
    "sessions",
    "task_references",
    "trainees",
]

#: The Alembic revision these tables are at (``migrations/versions``).
HEAD = "0002"

METADATA = sa.MetaData()

#: The schema's version number, kept beside Alembic's own table so that a lapsight from before
#: the Alembic migrations (it reads only this) says "made by a newer lapsight" and stops.
schema_version = sa.Table(
    "schema_version", METADATA, sa.Column("version", sa.Integer, nullable=False)
)

trainees = sa.Table(
    "trainees",
    METADATA,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("name", sa.Text, nullable=False, unique=True),
    sa.Column("role", sa.Text, nullable=False),
    sa.Column("created_utc", sa.Text, nullable=False),
    sa.CheckConstraint("role IN ('trainee', 'expert', 'educator')", name="trainees_role"),
)

sessions = sa.Table(
    "sessions",
    METADATA,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("trainee_id", sa.Integer, sa.ForeignKey("trainees.id"), nullable=False),
    sa.Column("role", sa.Text, nullable=False),
    sa.Column("task", sa.Text, nullable=False),
    sa.Column("date_utc", sa.Text, nullable=False),
    sa.Column("recorded_utc", sa.Text, nullable=False),
    sa.Column("rig_toml", sa.Text),
    sa.Column("rig_path", sa.Text),
    sa.Column("rig_sha256", sa.Text),
    sa.Column("trajectory_path", sa.Text, nullable=False),
    sa.Column("trajectory_sha256", sa.Text, nullable=False),
    sa.Column("duration_s", sa.Float),
    sa.Column("metrics_json", sa.Text, nullable=False),
    sa.Column("lapsight_version", sa.Text, nullable=False),
    # Revision 0002: which station stored it, the idempotency key, the batch's source keys,
    # and the session that re-scored it (NULL: current).
    sa.Column("station", sa.Text),
    sa.Column("idempotency_key", sa.Text),  # UNIQUE (index sessions_by_key)
    sa.Column("source_key", sa.Text),
    sa.Column("source_id", sa.Text),
    sa.Column("superseded_by", sa.Integer),
    sa.CheckConstraint("role IN ('trainee', 'expert')", name="sessions_role"),
)

metrics = sa.Table(
    "metrics",
    METADATA,
    sa.Column(
        "session_id",
        sa.Integer,
        sa.ForeignKey("sessions.id", ondelete="CASCADE"),
        primary_key=True,
    ),
    sa.Column("key", sa.Text, primary_key=True),
    sa.Column("value", sa.Float),
    sa.Column("unit", sa.Text, nullable=False, server_default=""),
    sa.Column("missing_reason", sa.Text),
    # Revision 0002: the metric's place in its report (SQLite's rowid order before).
    sa.Column("seq", sa.Integer),
    sa.CheckConstraint("(value IS NULL) <> (missing_reason IS NULL)", name="metrics_value"),
)

events = sa.Table(
    "events",
    METADATA,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column(
        "session_id",
        sa.Integer,
        sa.ForeignKey("sessions.id", ondelete="CASCADE"),
        nullable=False,
    ),
    sa.Column("t_s", sa.Float, nullable=False),
    sa.Column("instrument", sa.Text),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("state", sa.Text),
    sa.Column("message", sa.Text, nullable=False),
)

task_references = sa.Table(
    "task_references",
    METADATA,
    sa.Column("task", sa.Text, primary_key=True),
    sa.Column("built_utc", sa.Text, nullable=False),
    sa.Column("reference_json", sa.Text, nullable=False),
)
