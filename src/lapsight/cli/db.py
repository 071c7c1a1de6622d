"""``lapsight db``: the sessions store itself (``migrate``, ``export``, ``info``)."""

from __future__ import annotations

from pathlib import Path

import click

from lapsight.cli._console import console
from lapsight.cli._options import _db_option

__all__ = ["db_group"]


@click.group("db")
def db_group() -> None:
    """The sessions store: one SQLite file (the default) or a PostgreSQL server that every
    station of a centre shares (--db postgresql://user:password@host/db, or LAPSIGHT_DB).

    Every command migrates the store when it opens it; `db migrate` does only that, for a
    server upgraded before the stations are.
    """


@db_group.command("migrate")
@_db_option
def migrate_cmd(db_path: str | None) -> None:
    """Bring the sessions store's tables to this lapsight's schema (Alembic's migrations; a
    file from an older lapsight is migrated with nothing lost), and say what was done."""
    from lapsight.assessment.sessions import locate, migrate, open_db

    where = locate(db_path)
    with open_db(where, migrate_to_head=False) as db:
        before, after = migrate(db)
    if before == after:
        console.print(f"{where.shown}: at revision {after}, nothing to do", highlight=False)
    else:
        was = {None: "empty", "legacy": "schema_version 1 (before Alembic)"}.get(before, before)
        console.print(f"{where.shown}: migrated from {was} to revision {after}", highlight=False)


@db_group.command("info")
@_db_option
def info_cmd(db_path: str | None) -> None:
    """Where the store is, its revision, and how many people, sessions and stations it
    holds."""
    from lapsight.assessment.sessions import existing_store, open_db, revision, store_counts

    where = existing_store(db_path)
    with open_db(where) as db:
        rev = revision(db)
        counts = store_counts(db)
    console.print(f"store: {where.shown}", highlight=False)
    console.print(f"revision: {rev}", highlight=False)
    for name, n in counts.items():
        console.print(f"{name}: {n}", highlight=False)


@db_group.command("export")
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["csv", "parquet"]),
    default="csv",
    show_default=True,
    help="CSV files, or Parquet files (typed columns, for pandas, R's arrow, DuckDB).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("lapsight-export"),
    show_default=True,
    help="The folder the tables are written into (created).",
)
@click.option("--task", default=None, help="Only this task's sessions (default: every task).")
@_db_option
def export_cmd(fmt: str, out_dir: Path, task: str | None, db_path: str | None) -> None:
    """Write the store as plain tables, one per metric set, for researchers without SQL:
    sessions, metrics-left, metrics-right, metrics-bimanual, ... (a row per session, a column
    per metric, its unit in its name), missing (why a metric could not be computed), units
    and events. docs/formats.md, "Exported tables", describes each column."""
    from lapsight.assessment.sessions import existing_store, open_db
    from lapsight.assessment.tasks import get_task
    from lapsight.sinks.export import export_store

    where = existing_store(db_path)
    name = get_task(task).name if task is not None else None
    with open_db(where) as db:
        result = export_store(db, out_dir, fmt, name)
    console.print(
        f"{result.sessions} sessions from {where.shown} written to {out_dir}:", highlight=False
    )
    for table, path in result.files.items():
        console.print(f"  {path.name}: {result.rows[table]} rows", highlight=False)
