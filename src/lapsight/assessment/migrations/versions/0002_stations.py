"""Many stations on one store: which station stored a session, an idempotency key that makes a
second store of the same session a no-op, the batch's source key, and the metrics' order.

* ``sessions.station``: the station id (rig or config; default host name + source); NULL for
  sessions stored before this revision.
* ``sessions.idempotency_key``: UNIQUE; SHA-256 of the trajectory's SHA-256 and the station
  (:func:`lapsight.assessment.sessions.session_key`); NULL where a copy was stored on purpose.
* ``sessions.source_key``: the batch's key of the video, the rig and the method's version.
* ``sessions.source_id``: the video alone (SHA-256 of its SHA-256, whatever the rig and the
  method), and ``sessions.superseded_by``: the session that re-scored this one (a batch
  run with a newer method), which then replaces it in every history; NULL: current.
* ``metrics.seq``: a metric's place in its report (SQLite's rowid order before; PostgreSQL has
  no rowid).

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("sessions", sa.Column("station", sa.Text))
    op.add_column("sessions", sa.Column("idempotency_key", sa.Text))
    op.add_column("sessions", sa.Column("source_key", sa.Text))
    op.add_column("sessions", sa.Column("source_id", sa.Text))
    op.add_column("sessions", sa.Column("superseded_by", sa.Integer))
    op.create_index("sessions_by_key", "sessions", ["idempotency_key"], unique=True)
    op.create_index("sessions_by_source", "sessions", ["source_key"])
    op.create_index("sessions_by_source_id", "sessions", ["source_id"])
    op.create_index("sessions_by_sha256", "sessions", ["trajectory_sha256"])
    op.add_column("metrics", sa.Column("seq", sa.Integer))
    if op.get_bind().dialect.name == "sqlite":
        op.execute("UPDATE metrics SET seq = rowid")
    else:  # a PostgreSQL store made at 0001 by this lapsight: the physical order
        op.execute(
            "UPDATE metrics m SET seq = o.n FROM (SELECT ctid, ROW_NUMBER() OVER () AS n "
            "FROM metrics) o WHERE m.ctid = o.ctid"
        )
    op.execute("INSERT INTO schema_version (version) VALUES (2)")


def downgrade() -> None:
    op.execute("DELETE FROM schema_version WHERE version = 2")
    op.drop_column("metrics", "seq")
    op.drop_index("sessions_by_sha256", "sessions")
    op.drop_index("sessions_by_source_id", "sessions")
    op.drop_index("sessions_by_source", "sessions")
    op.drop_index("sessions_by_key", "sessions")
    op.drop_column("sessions", "superseded_by")
    op.drop_column("sessions", "source_id")
    op.drop_column("sessions", "source_key")
    op.drop_column("sessions", "idempotency_key")
    op.drop_column("sessions", "station")
