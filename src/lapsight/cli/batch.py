"""`lapsight batch`: an archive of recorded sessions tracked, assessed and stored in one go."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from lapsight.cli._console import console, err_console
from lapsight.cli._options import _db_option, _write_json

if TYPE_CHECKING:
    from lapsight.batch import BatchReport

#: Failures listed in the table at the end (all of them are in batch-failures.csv).
_SHOWN_FAILURES = 20

_BATCH_EPILOG = """\b
FOLDER_OR_MANIFEST is either
  a folder of session folders, each with one video (video.avi, or one .avi
  .mkv .mp4 .mov ... file), its rig.toml and optionally session.toml:
      trainee = "ann"
      task = "suturing"
      role = "trainee"            # or "expert"
      date = 2024-05-01T10:00:00  # ISO 8601: when the session took place
      station = "box-3"           # default: batch:<this host>
  or a manifest CSV, one row per session, paths relative to the CSV:
      video,rig,trainee,task,role,date
      ann/may-01.avi,rigs/box3.toml,ann,suturing,trainee,2024-05-01T10:00
  (an extra station column is allowed; a blank cell takes the default).
--trainee, --task and --role are the defaults for what they do not say.

\b
Writes, in --out (default: NAME-batch beside the folder or manifest):
  NAME/trajectory.csv, NAME/report.html  per session (NAME: its folder,
                                         or its video's name)
  batch-summary.csv   one row per session: name, status, session_id,
                      frames, seconds, error, where, source_key
  batch-failures.csv  only the failures, with the reasons
Both are written at the end, and also after Ctrl-C with what was done.

\b
Statuses: stored (by this run), already (the store had it: the same
trajectory, or a retried task that found its session stored), skipped
(stored by an earlier run: not tracked again), failed, interrupted (not
done before a stop).
Run the same command again after a failure or a stop: what is stored is
skipped (the key: the video's and the rig's SHA-256 and lapsight's
version), the rest is done. --rescore tracks everything again; the store
still keeps each session once.

\b
Exit code: 0 when every session was stored or skipped, 1 when any failed
(or the store or the scheduler could not be reached), 2 for an unreadable
manifest or a bad option, 130 after Ctrl-C.
"""


class _Bar:
    """The rich progress bar of the sessions: done of total, frames per second, ETA."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("{task.description}", style="bold", markup=False),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("sessions  {task.fields[fps]}", markup=False),
            TimeElapsedColumn(),
            TextColumn("ETA", markup=False),
            TimeRemainingColumn(),
            console=err_console,
            transient=False,
        )
        self.task: TaskID | None = None

    def __call__(self, done: int, total: int, frames: int, elapsed_s: float) -> None:
        fps = f"{frames / elapsed_s:.0f} frames/s" if elapsed_s > 0 and frames else "- frames/s"
        if self.task is None:
            self.bar.start()
            self.task = self.bar.add_task("batch", total=total, fps=fps)
        self.bar.update(self.task, completed=done, total=total, fps=fps)

    def stop(self) -> None:
        self.bar.stop()


@click.command(epilog=_BATCH_EPILOG)
@click.argument(
    "source", metavar="FOLDER_OR_MANIFEST", type=click.Path(path_type=Path), required=True
)
@_db_option
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The output folder: a folder per session and the two summaries (default: NAME-batch "
    "beside the folder or manifest).",
)
@click.option("--trainee", default=None, help="Who did the sessions that do not say.")
@click.option(
    "--task",
    default="free",
    show_default=True,
    help="The task of the sessions that do not say (suturing, peg-transfer, ...).",
)
@click.option(
    "--role",
    type=click.Choice(["trainee", "expert"]),
    default="trainee",
    show_default=True,
    help="The role of the sessions that do not say (expert sessions build the reference).",
)
@click.option(
    "--engine",
    type=click.Choice(["local"]),
    default="local",
    show_default=True,
    help="local: a Dask cluster on this computer, one single-threaded worker process per core "
    "(a session per worker at a time).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes of the local cluster (default: one per core, at most one per session).",
)
@click.option(
    "--scheduler",
    metavar="tcp://HOST:PORT",
    default=None,
    help="Run on an existing Dask cluster instead (its workers need the videos, rigs and --out "
    "under the same paths, and the store: use PostgreSQL for several computers).",
)
@click.option(
    "--rescore",
    is_flag=True,
    help="Track and assess the sessions stored already too (each is still stored once).",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the counts, timings and every session's outcome as JSON.",
)
def batch(
    source: Path,
    db_path: str | None,
    out_dir: Path | None,
    trainee: str | None,
    task: str,
    role: str,
    engine: str,
    workers: int | None,
    scheduler: str | None,
    rescore: bool,
    json_path: Path | None,
) -> None:
    """Track, assess and store every session of an archive: a folder of session folders or a
    manifest CSV.

    Each session is one task of a Dask cluster: its video is tracked (as `lapsight track`),
    the trajectory assessed and stored in the sessions database (as `lapsight assess`), the
    sessions spread over the cores (or over the workers of --scheduler). One bad video is one
    failure; the rest go on. A worker that dies mid-session has its session run again
    elsewhere, and no session is ever stored twice.
    """
    from lapsight.assessment.tasks import get_task
    from lapsight.batch import (
        BatchFailedError,
        JobDefaults,
        default_out,
        find_jobs,
        run_batch,
    )
    from lapsight.signals import StoppedBySignalError, stop_on_signals

    if scheduler is not None and workers is not None:
        raise click.UsageError(
            "--workers sizes the local cluster; the cluster at --scheduler has its own workers: "
            "leave one of them out"
        )
    defaults = JobDefaults(trainee=trainee, task=get_task(task).name, role=role)
    out = out_dir if out_dir is not None else default_out(source)
    jobs = find_jobs(source, defaults, out=out)
    where = scheduler or f"{engine} cluster"
    console.print(
        f"{len(jobs.jobs) + len(jobs.problems)} sessions in {jobs.source} "
        f"({len(jobs.problems)} not usable), on the {where}; output in {out}",
        highlight=False,
    )
    bar = _Bar()
    with stop_on_signals() as stopping:
        try:
            report = run_batch(
                jobs,
                out=out,
                db=db_path,
                engine=engine,
                workers=workers,
                scheduler=scheduler,
                rescore=rescore,
                progress=bar,
                stop=stopping.event,
            )
        finally:
            bar.stop()
    _print_summary(report)
    if json_path is not None:
        _write_json(json_path, report)
    if report.interrupted:
        assert stopping.signum is not None  # only a stop signal sets the event
        raise StoppedBySignalError(
            f"stopped by {stopping.name}: {len(report.outcomes) - len(report.unfinished)} of "
            f"{len(report.outcomes)} sessions done (see {report.summary_csv}); run the same "
            "command again to do the rest",
            stopping.signum,
        )
    if report.failed:
        raise BatchFailedError(
            f"{len(report.failed)} of {len(report.outcomes)} sessions failed (reasons in "
            f"{report.failures_csv}); fix them and run the same command again: what is stored "
            "is skipped"
        )


def _print_summary(report: BatchReport) -> None:
    table = Table(title="batch", title_justify="left", box=box.SIMPLE)
    table.add_column("sessions", justify="left")
    table.add_column("count", justify="right")
    for label, part in (
        ("stored", report.stored),
        ("already stored", report.already),
        ("skipped (stored before)", report.skipped),
        ("failed", report.failed),
        ("not finished", report.unfinished),
    ):
        if part or label in ("stored", "failed"):
            table.add_row(label, str(len(part)))
    table.add_row("total", str(len(report.outcomes)))
    console.print(table)
    if report.workers:
        console.print(
            f"{report.frames} frames in {report.wall_s:.1f} s on {report.workers} "
            f"worker{'s' if report.workers != 1 else ''}: "
            f"{report.frames_per_s:.1f} frames/s, {report.sessions_per_hour:.0f} sessions/hour "
            "(cluster start-up included)",
            highlight=False,
        )
    if report.failed:
        fails = Table(title="failures", title_justify="left", box=box.SIMPLE)
        fails.add_column("session", no_wrap=True)
        fails.add_column("reason (where: batch-failures.csv)")
        for o in report.failed[:_SHOWN_FAILURES]:
            fails.add_row(o.name, o.error or "")
        console.print(fails)
        if len(report.failed) > _SHOWN_FAILURES:
            more = len(report.failed) - _SHOWN_FAILURES
            console.print(f"... and {more} more in {report.failures_csv}", highlight=False)
    console.print(f"  summary  {report.summary_csv}", highlight=False)
    console.print(f"  failures {report.failures_csv}", highlight=False)
