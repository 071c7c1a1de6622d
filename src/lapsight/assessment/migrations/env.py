"""Alembic's environment: always run from :mod:`lapsight.assessment.sessions` on a connection
it has opened (``config.attributes["connection"]``), inside its transaction."""

from __future__ import annotations

from alembic import context

from lapsight.assessment.sessions import VERSION_TABLE

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    version_table=VERSION_TABLE,
    target_metadata=None,
    # SQLite alters tables by copying them (Alembic's "batch" mode).
    render_as_batch=connection.dialect.name == "sqlite",
    transactional_ddl=True,
)
# The caller's transaction is open: Alembic joins it, and the caller commits or rolls back.
with context.begin_transaction():
    context.run_migrations()
