"""The sessions database as lapsight's own migrations left it (schema_version 1).

A file made before the Alembic migrations is at this revision already: ``open_db`` stamps it
0001 and goes on from here.

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table("schema_version", sa.Column("version", sa.Integer, nullable=False))
    op.create_table(
        "trainees",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.Text, nullable=False, unique=True),
        sa.Column("role", sa.Text, nullable=False),
        sa.Column("created_utc", sa.Text, nullable=False),
        sa.CheckConstraint("role IN ('trainee', 'expert', 'educator')", name="trainees_role"),
    )
    op.create_table(
        "sessions",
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
        sa.CheckConstraint("role IN ('trainee', 'expert')", name="sessions_role"),
    )
    op.create_index("sessions_by_trainee", "sessions", ["trainee_id", "task", "date_utc"])
    op.create_index("sessions_by_task", "sessions", ["task", "role"])
    op.create_table(
        "metrics",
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
        sa.CheckConstraint("(value IS NULL) <> (missing_reason IS NULL)", name="metrics_value"),
    )
    op.create_table(
        "events",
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
    op.create_index("events_by_session", "events", ["session_id", "t_s"])
    op.create_table(
        "task_references",
        sa.Column("task", sa.Text, primary_key=True),
        sa.Column("built_utc", sa.Text, nullable=False),
        sa.Column("reference_json", sa.Text, nullable=False),
    )
    op.execute("INSERT INTO schema_version (version) VALUES (1)")


def downgrade() -> None:
    for table in ("task_references", "events", "metrics", "sessions", "trainees"):
        op.drop_table(table)
    op.drop_table("schema_version")
