"""The batch engine: a whole archive of recorded sessions tracked, assessed and stored, one
Dask task per session, on this computer's cores or on an existing Dask cluster.

Each task (:func:`run_session`) does what ``lapsight track`` then ``lapsight assess`` do for
one video, end to end: the trajectory to ``<out>/<name>/trajectory.csv`` (the default
tracking: model estimator, the offline smoother), the report beside it, and the session into
the sessions store with the job's key as its ``source_key``. It returns a small frozen
:class:`SessionOutcome`; every error inside it (a lapsight error or any other) is caught there,
so one bad video is one failure and the rest go on.

Why sessions, not frames: a session is tracked by one causal pass (the 2D Kalman filters and
the 3D filter carry their state from frame to frame) and then smoothed over all its frames, so
the frames of one video are a chain, while the sessions of an archive share nothing but the
store. One session per core keeps every core busy with no coordination, gives byte-identical
trajectories to ``lapsight track`` and makes a retried task simply the same task again. Cutting
a long video by time would pay off only when the archive has fewer videos than cores (or one
video far longer than the rest, which then alone sets the wall time): each piece would start
its filters cold (the first frames of a piece have no prior, the dynamic ROI searches the whole
image, and the smoother's backward pass would stop at the cut), so the pieces would need an
overlap of a few seconds before each cut whose rows are dropped, the filter state at the cut
being re-learned rather than passed on, and a final pass to join them. At one session per task
that is not needed; an archive is many sessions.

Workers: ``engine="local"`` starts a :class:`distributed.LocalCluster` of ``workers`` processes
(default: the cores, at most one per session) of one thread each, ``scheduler="tcp://host:8786"``
connects to a running cluster instead. Inside a worker OpenCV is asked for one thread
(``cv2.setNumThreads(1)``): the engine spreads sessions over the cores, so a task's own threads
would only compete. On a cluster of several computers the videos, rigs and ``out`` must be on a
shared file system under the same paths, and the store should be PostgreSQL.

Resilience: a worker process that dies mid-task (killed, out of memory) has its task run again
elsewhere, up to the scheduler's allowed failures (``distributed.scheduler.allowed-failures``,
3 by default); a task Dask then gives up on (``KilledWorker``) is one failure, and the next run
of the batch redoes it. A session is never stored twice: the store's idempotency key is the
trajectory's SHA-256 and the station, and the station is fixed by the client (``batch:<this
host>`` unless the job names one), not by the worker that happens to run the task; a retried
task also looks up its ``source_key`` first.

Stopping (Ctrl-C, or ``stop``): the tasks not finished are cancelled and counted unfinished,
but those whose task had stored the session already count as stored. On an existing cluster a
task already running goes on to its end in its worker (Dask cannot stop a thread), and may
store its session after the report is made; the next run skips it then, as any stored session.

At the end (also after Ctrl-C, with what was done so far): a :class:`BatchReport`, and
``<out>/batch-summary.csv`` (one row per session) and ``<out>/batch-failures.csv`` (only the
failures, with the reasons).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from distributed.diagnostics.plugin import WorkerPlugin

from lapsight.batch.jobs import BatchJob, JobList, JobProblem
from lapsight.errors import LapsightError

if TYPE_CHECKING:
    from distributed import Client, Future

    from lapsight.assessment.sessions import DbTarget

__all__ = [
    "CONNECT_TIMEOUT_S",
    "ENGINES",
    "FAILURES_COLUMNS",
    "SUMMARY_COLUMNS",
    "BatchEngineError",
    "BatchFailedError",
    "BatchReport",
    "Progress",
    "SchedulerUnreachableError",
    "SessionOutcome",
    "batch_station",
    "run_batch",
    "run_session",
]

#: The engines that start their own workers (``scheduler`` uses an existing cluster instead).
ENGINES: tuple[str, ...] = ("local",)
#: Seconds to wait for an existing scheduler to answer, and for it to have a worker.
CONNECT_TIMEOUT_S = 10.0
#: ``batch-summary.csv``'s columns, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "name",
    "status",
    "session_id",
    "frames",
    "seconds",
    "error",
    "where",
    "source_key",
)
#: ``batch-failures.csv``'s columns, in order.
FAILURES_COLUMNS: tuple[str, ...] = ("name", "where", "reason")

#: ``progress(done, total, frames, elapsed_s)``: tasks finished of those submitted, the frames
#: they tracked, seconds since the batch started.
Progress = Callable[[int, int, int, float], None]

Status = Literal["stored", "already", "skipped", "failed", "interrupted"]


class BatchEngineError(LapsightError):
    """The engine cannot run (an unknown engine, a cluster without workers): exit code 1."""

    exit_code = 1


class SchedulerUnreachableError(BatchEngineError):
    """No Dask scheduler answered at the address given (exit code 1)."""


class BatchFailedError(LapsightError):
    """A batch ran to its end with failed sessions (exit code 1; the rest were stored)."""

    exit_code = 1


@dataclass(frozen=True, slots=True)
class SessionOutcome:
    """What became of one session.

    ``status``: ``stored`` (stored by this batch), ``already`` (tracked and assessed, and the
    store had it: a rescore, a retried task or the same recording stored before), ``skipped``
    (its key was stored already: not run), ``failed`` (``error`` says why), ``interrupted``
    (not finished when the batch was stopped). ``session_id``: the stored session's id (None
    unless stored, already or skipped); ``frames``: frames tracked; ``seconds``: wall seconds
    of its task (0 when not run); ``where``: the folder or manifest row; ``source_key``: the
    job's key (None for a folder or row that was not a job).
    """

    name: str
    status: Status
    session_id: int | None = None
    frames: int = 0
    seconds: float = 0.0
    error: str | None = None
    where: str = ""
    source_key: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in SUMMARY_COLUMNS}


@dataclass(frozen=True, slots=True)
class BatchReport:
    """A batch's result.

    ``outcomes``: every session, jobs in their order then the folders or rows that were not
    jobs; ``stored``, ``already``, ``skipped``, ``failed``, ``unfinished`` the same split by
    status. ``frames``: frames tracked by the tasks that ran; ``wall_s``: seconds from the call
    to the last task's result (store look-up, cluster start-up and the workers' imports
    included; writing the summaries and closing the cluster not); ``sessions_per_hour``:
    sessions tracked and assessed (stored or already) per hour of ``wall_s``; ``frames_per_s``:
    ``frames`` / ``wall_s`` (both 0 when nothing ran); ``workers``: worker processes (0 when
    nothing ran); ``interrupted``: stopped before the end; ``summary_csv``, ``failures_csv``:
    the files written.
    """

    outcomes: tuple[SessionOutcome, ...]
    stored: tuple[SessionOutcome, ...]
    already: tuple[SessionOutcome, ...]
    skipped: tuple[SessionOutcome, ...]
    failed: tuple[SessionOutcome, ...]
    unfinished: tuple[SessionOutcome, ...]
    frames: int
    wall_s: float
    sessions_per_hour: float
    frames_per_s: float
    workers: int
    interrupted: bool
    summary_csv: Path
    failures_csv: Path

    @property
    def ok(self) -> bool:
        """Every session stored, found stored or skipped (the CLI's exit code 0)."""
        return not self.failed and not self.unfinished

    def to_json(self) -> dict[str, Any]:
        return {
            "sessions": len(self.outcomes),
            "stored": len(self.stored),
            "already": len(self.already),
            "skipped": len(self.skipped),
            "failed": len(self.failed),
            "unfinished": len(self.unfinished),
            "frames": self.frames,
            "wall_s": self.wall_s,
            "sessions_per_hour": self.sessions_per_hour,
            "frames_per_s": self.frames_per_s,
            "workers": self.workers,
            "interrupted": self.interrupted,
            "summary_csv": str(self.summary_csv),
            "failures_csv": str(self.failures_csv),
            "outcomes": [o.to_json() for o in self.outcomes],
        }


# ------------------------------------------------------------------------------ task ----


def batch_station() -> str:
    """The station a batch stores its sessions as, unless a job names one: ``batch:<host>``."""
    from lapsight.assessment.sessions import default_station

    return f"batch:{default_station()}"


def _one_thread() -> None:
    """OpenCV on one thread, its warnings off (the engine spreads sessions over the cores;
    a failure's message says what OpenCV would)."""
    import cv2

    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)
    with contextlib.suppress(AttributeError):
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _SessionFailedError(Exception):
    """A session that cannot be stored, with the reason (inside :func:`run_session`)."""


def run_session(
    job: BatchJob, out_dir: str, db_url: str, station: str, rescore: bool = False
) -> SessionOutcome:
    """One session end to end, in a worker: track ``job.video`` to
    ``out_dir/<name>/trajectory.csv``, assess it (report ``report.html`` beside it) and store
    it in the store at ``db_url`` as ``station`` with ``source_key`` = the job's key. Unless
    ``rescore``, a key stored already (by an earlier attempt of this task) is not run again.
    Never raises: a failure is an outcome with its reason."""
    start = time.perf_counter()
    frames = 0

    def outcome(status: Status, session_id: int | None = None, error: str | None = None):
        return SessionOutcome(
            name=job.name,
            status=status,
            session_id=session_id,
            frames=frames,
            seconds=time.perf_counter() - start,
            error=None if error is None else _one_line(error),
            where=job.where,
            source_key=job.key,
        )

    try:
        _one_thread()
        from lapsight.assessment.sessions import open_db, sessions_with_source_key
        from lapsight.pipeline import track_video
        from lapsight.rig import load_rig
        from lapsight.scoring import assess_trajectory

        if not rescore:
            with open_db(db_url) as db:
                earlier = sessions_with_source_key(db, [job.key]).get(job.key)
            if earlier is not None:
                return outcome("already", earlier)
        rig = load_rig(job.rig)
        folder = Path(out_dir) / job.name
        trajectory = folder / "trajectory.csv"
        problems: list[str] = []
        tracked = track_video(job.video, rig, trajectory, warn=problems.append)
        frames = tracked.frames
        if tracked.frames_written == 0:
            first = f": {problems[0]}" if problems else ""
            raise _SessionFailedError(f"{job.video.name}: no frame could be tracked{first}")
        if tracked.impossible:
            raise _SessionFailedError(
                f"no 3D positions for {', '.join(tracked.impossible)}: the rig's band geometry "
                f"does not fit the video ({problems[0] if problems else 'see lapsight track'})"
            )
        assessed = assess_trajectory(
            trajectory,
            rig=tracked.rig or rig,
            rig_path=job.rig,
            task=job.task,
            trainee=job.trainee,
            role=job.role,
            db_path=db_url,
            out_html=folder / "report.html",
            station=job.station or station,
            source_key=job.key,
            source_id=job.source_id,
            date=job.date,
        )
        if assessed.db_error is not None:
            raise _SessionFailedError(f"not stored: {assessed.db_error}")
        if assessed.session_id is None:
            raise _SessionFailedError("not stored: the assessment gave no session id")
        if assessed.already_stored is not None:
            return outcome("already", assessed.session_id)
        return outcome("stored", assessed.session_id)
    except (_SessionFailedError, LapsightError) as exc:
        return outcome("failed", error=str(exc))
    except Exception as exc:  # any other bug or I/O error is this session's failure alone
        return outcome("failed", error=f"{type(exc).__name__}: {exc}")


# ----------------------------------------------------------------------------- engine ----


class _LocalWorker(WorkerPlugin):
    """Set up each worker process of the local cluster (a Dask worker plugin: it runs on the
    workers started later too, as the nanny's restarts): Ctrl-C is ignored there, since the
    terminal sends it to every process of the command, and the batch stops its workers
    itself after writing what was done (a worker's own KeyboardInterrupt would only print
    its traceback); OpenCV on one thread."""

    def setup(self, worker: Any) -> None:
        import signal

        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        _one_thread()


@contextlib.contextmanager
def _cluster(
    engine: str,
    workers: int | None,
    scheduler: str | None,
    n_jobs: int,
    connect_timeout_s: float,
    allowed_failures: int | None,
) -> Iterator[tuple[Client, int]]:
    """A client of the cluster to run on, and its number of workers; closed at the end (a
    cluster started here with it)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerUnreachableError(
                f"{scheduler}: no Dask scheduler answered within {connect_timeout_s:g} s "
                f"({_one_line(str(exc))}); start one there (dask scheduler) or leave out "
                "--scheduler to run on this computer's cores"
            ) from None
        try:
            try:
                client.wait_for_workers(1, timeout=connect_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise BatchEngineError(
                    f"{scheduler}: the scheduler has no workers after {connect_timeout_s:g} s; "
                    f"start some (dask worker {scheduler})"
                ) from exc
            yield client, len(client.scheduler_info(n_workers=-1)["workers"])
        finally:
            client.close()
        return
    if engine not in ENGINES:
        raise BatchEngineError(
            f"unknown engine {engine!r}; the engines are {', '.join(ENGINES)}, or give the "
            "address of a running Dask scheduler"
        )
    n = max(1, min(workers or os.cpu_count() or 1, n_jobs))
    config: dict[str, int] = {}
    if allowed_failures is not None:
        config["distributed.scheduler.allowed-failures"] = allowed_failures
    with dask.config.set(config), warnings.catch_warnings():
        # Without a dashboard the scheduler still serves its health check over HTTP, on 8787
        # or, when that is taken (another cluster on this computer), on any port: not news.
        warnings.filterwarnings("ignore", "Port .* is already in use", UserWarning)
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
        )
    try:
        client = Client(cluster, set_as_default=False)
        try:
            client.register_plugin(_LocalWorker(), name="lapsight-batch-local-worker")
            yield client, n
        finally:
            client.close()
    finally:
        cluster.close()


def _task_outcome(future: Future, job: BatchJob) -> SessionOutcome:
    """A finished future's outcome: its result, or a failure when Dask gave up on the task."""
    from distributed import KilledWorker

    def failed(reason: str) -> SessionOutcome:
        return SessionOutcome(job.name, "failed", error=reason, where=job.where, source_key=job.key)

    if future.status == "cancelled":
        return failed("cancelled by the cluster; run the batch again to redo it")
    if future.status == "error":
        exc = future.exception()
        if isinstance(exc, KilledWorker):
            tries = exc.allowed_failures + 1
            return failed(
                f"the worker running it died ({tries} tr{'y' if tries == 1 else 'ies'}: killed, "
                "or out of memory) and Dask gave up on it; run the batch again to redo it"
            )
        return failed(_one_line(f"{type(exc).__name__}: {exc}"))
    result = future.result()
    if not isinstance(result, SessionOutcome):
        return failed(f"the task returned {type(result).__name__}, not an outcome")
    return result


def _problem_outcome(problem: JobProblem) -> SessionOutcome:
    return SessionOutcome(problem.name, "failed", error=problem.reason, where=problem.where)


def _on_this_computer(address: str) -> bool:
    """Whether a scheduler's address (``tcp://host:port``) is on this computer's loopback."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]").lower()
    return host in ("localhost", "::1") or host.startswith("127.")


def _db_target(db: str | os.PathLike[str] | DbTarget | None) -> DbTarget:
    """Where the store is, an SQLite file made absolute (the workers' working folder may be
    another)."""
    from lapsight.assessment.sessions import locate

    target = locate(db)
    if target.path is not None and not target.path.is_absolute():
        target = locate(target.path.resolve())
    return target


def run_batch(
    jobs: JobList | Sequence[BatchJob],
    *,
    out: str | os.PathLike[str],
    db: str | os.PathLike[str] | DbTarget | None = None,
    engine: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    rescore: bool = False,
    progress: Progress | None = None,
    stop: threading.Event | None = None,
    connect_timeout_s: float | None = None,
    allowed_failures: int | None = None,
) -> BatchReport:
    """Track, assess and store every job (see the module docstring); the folders or rows of
    ``jobs`` that were not jobs are failures of the report.

    ``out``: the output folder (a folder per session, and the two summaries); ``db``: the
    sessions store (a file, a URL or None: its default); ``engine``/``workers``: the local
    cluster, or ``scheduler``: a running one's address (``tcp://host:8786``). Jobs whose key is
    stored already are skipped, unless ``rescore``. ``progress`` is called as tasks finish;
    ``stop`` set ends the batch early (the rest cancelled, the summaries written, the report's
    ``interrupted`` True); so does Ctrl-C (KeyboardInterrupt is raised again after the
    summaries are written). ``connect_timeout_s``: how long an existing scheduler has to answer
    (None: :data:`CONNECT_TIMEOUT_S`); ``allowed_failures``: the local cluster's deaths of
    workers a task survives (None: Dask's setting, 3).

    With the local engine the workers are new processes started by ``multiprocessing``'s
    spawn: a script that calls this must do so under ``if __name__ == "__main__":``.

    Raises :class:`SchedulerUnreachableError` when the scheduler does not answer,
    :class:`~lapsight.assessment.sessions.DatabaseError` when the store cannot be read,
    :class:`~lapsight.errors.OutputError` when ``out`` cannot be written."""
    from lapsight.assessment.sessions import open_db, sessions_with_source_key
    from lapsight.sinks.outputs import check_output_folder

    start = time.perf_counter()
    if isinstance(jobs, JobList):
        todo_jobs, problems = list(jobs.jobs), list(jobs.problems)
    else:
        todo_jobs, problems = list(jobs), []
    out_dir = Path(out).expanduser().resolve()
    check_output_folder(out_dir, what="batch output")
    target = _db_target(db)
    if scheduler and target.path is not None and not _on_this_computer(scheduler):
        raise BatchEngineError(
            f"{scheduler}: the workers of another computer's cluster cannot write the SQLite "
            f"file {target.path} of this one (each would write a file of its own): give --db "
            "postgresql://user:password@host/db, the centre's shared store, or leave out "
            "--scheduler"
        )
    # Opened here first: a new store is made (and an old one migrated) once, before the workers.
    with open_db(target) as store:
        stored = {} if rescore else sessions_with_source_key(store, [j.key for j in todo_jobs])
    outcomes: dict[str, SessionOutcome] = {}
    for job in todo_jobs:
        if job.key in stored:
            outcomes[job.name] = SessionOutcome(
                job.name, "skipped", stored[job.key], where=job.where, source_key=job.key
            )
    run = [j for j in todo_jobs if j.name not in outcomes]
    frames = 0
    n_workers = 0
    interrupted = False
    keyboard = False
    wall_s = time.perf_counter() - start
    try:
        if run:
            station = batch_station()
            timeout_s = CONNECT_TIMEOUT_S if connect_timeout_s is None else connect_timeout_s
            cluster = _cluster(engine, workers, scheduler, len(run), timeout_s, allowed_failures)
            with cluster as (client, n_workers):
                futures: dict[Future, BatchJob] = {}
                for job in run:
                    fut = client.submit(
                        run_session,
                        job,
                        str(out_dir),
                        target.url,
                        station,
                        rescore,
                        key=f"lapsight-batch-{job.name}-{uuid.uuid4().hex[:8]}",
                        pure=False,
                    )
                    futures[fut] = job
                try:
                    frames, interrupted = _collect(client, futures, outcomes, progress, stop, start)
                except KeyboardInterrupt:
                    interrupted = keyboard = True
                    client.cancel([f for f, j in futures.items() if j.name not in outcomes])
                wall_s = time.perf_counter() - start
                if interrupted and not rescore:
                    _stored_meanwhile(target, run, outcomes)
                report = _report(
                    todo_jobs, problems, outcomes, frames, wall_s, n_workers, interrupted, out_dir
                )
        else:
            report = _report(
                todo_jobs, problems, outcomes, frames, wall_s, n_workers, interrupted, out_dir
            )
    except KeyboardInterrupt:
        # Ctrl-C while the cluster was starting or closing: what is done is still written.
        _report(
            todo_jobs, problems, outcomes, frames, time.perf_counter() - start, n_workers,
            True, out_dir,
        )  # fmt: skip
        raise
    if keyboard:
        raise KeyboardInterrupt
    return report


def _collect(
    client: Client,
    futures: dict[Future, BatchJob],
    outcomes: dict[str, SessionOutcome],
    progress: Progress | None,
    stop: threading.Event | None,
    start: float,
) -> tuple[int, bool]:
    """Wait for the futures, putting each outcome in ``outcomes`` as it comes; the frames
    tracked and whether ``stop`` ended it early (the rest then cancelled)."""
    from distributed import as_completed

    total = len(futures)
    done = frames = 0
    pause = stop if stop is not None else threading.Event()
    if progress is not None:
        progress(0, total, 0, time.perf_counter() - start)
    ac = as_completed(list(futures), loop=client.loop)
    while not ac.is_empty():
        while ac.has_ready():
            future = next(ac)
            job = futures[future]
            result = _task_outcome(future, job)
            outcomes[job.name] = result
            done += 1
            frames += result.frames
            if progress is not None:
                progress(done, total, frames, time.perf_counter() - start)
        if pause.is_set() and not ac.is_empty():
            client.cancel([f for f, j in futures.items() if j.name not in outcomes])
            return frames, True
        pause.wait(0.1)  # the stop request, or the next look at the finished tasks
    return frames, False


def _stored_meanwhile(
    target: DbTarget, jobs: Sequence[BatchJob], outcomes: dict[str, SessionOutcome]
) -> None:
    """After a stop: the unfinished jobs whose task had stored the session before it was
    stopped (it stores, then writes the report) count as stored. A store that cannot be read
    now leaves them unfinished."""
    from lapsight.assessment.sessions import DatabaseError, open_db, sessions_with_source_key

    left = [j for j in jobs if j.name not in outcomes]
    if not left:
        return
    try:
        with open_db(target) as store:
            found = sessions_with_source_key(store, [j.key for j in left])
    except DatabaseError:
        return
    for job in left:
        if job.key in found:
            outcomes[job.name] = SessionOutcome(
                job.name, "stored", found[job.key], where=job.where, source_key=job.key
            )


def _report(
    jobs: Sequence[BatchJob],
    problems: Sequence[JobProblem],
    outcomes: dict[str, SessionOutcome],
    frames: int,
    wall_s: float,
    workers: int,
    interrupted: bool,
    out_dir: Path,
) -> BatchReport:
    """The report of what is in ``outcomes`` (jobs without one: unfinished), its summaries
    written."""
    every: list[SessionOutcome] = []
    for job in jobs:
        o = outcomes.get(job.name)
        if o is None:
            o = SessionOutcome(
                job.name,
                "interrupted",
                error="not finished: the batch was stopped; run it again to do it",
                where=job.where,
                source_key=job.key,
            )
        every.append(o)
    every.extend(_problem_outcome(p) for p in problems)

    def having(status: str) -> tuple[SessionOutcome, ...]:
        return tuple(o for o in every if o.status == status)

    done = len(having("stored")) + len(having("already"))
    summary, failures = _write_summaries(out_dir, every)
    return BatchReport(
        outcomes=tuple(every),
        stored=having("stored"),
        already=having("already"),
        skipped=having("skipped"),
        failed=having("failed"),
        unfinished=having("interrupted"),
        frames=frames,
        wall_s=wall_s,
        sessions_per_hour=3600.0 * done / wall_s if wall_s > 0 and done else 0.0,
        frames_per_s=frames / wall_s if wall_s > 0 and frames else 0.0,
        workers=workers,
        interrupted=interrupted,
        summary_csv=summary,
        failures_csv=failures,
    )


def _write_summaries(out_dir: Path, outcomes: Sequence[SessionOutcome]) -> tuple[Path, Path]:
    """``batch-summary.csv`` and ``batch-failures.csv`` in ``out_dir``, each written whole to a
    temporary file first, then moved into place (a reader never sees half a file)."""
    from lapsight.sinks.outputs import writing

    summary = io.StringIO(newline="")
    w = csv.writer(summary, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for o in outcomes:
        w.writerow(
            [
                o.name,
                o.status,
                "" if o.session_id is None else o.session_id,
                o.frames,
                f"{o.seconds:.3f}",
                o.error or "",
                o.where,
                o.source_key or "",
            ]
        )
    failures = io.StringIO(newline="")
    w = csv.writer(failures, lineterminator="\n")
    w.writerow(FAILURES_COLUMNS)
    for o in outcomes:
        if o.status == "failed":
            w.writerow([o.name, o.where, o.error or ""])
    paths = (out_dir / "batch-summary.csv", out_dir / "batch-failures.csv")
    for path, text in zip(paths, (summary.getvalue(), failures.getvalue()), strict=True):
        with writing(path, "batch summary", "--out"):
            part = path.with_name(f".{path.name}.part")
            part.write_text(text, encoding="utf-8")
            part.replace(path)
    return paths
