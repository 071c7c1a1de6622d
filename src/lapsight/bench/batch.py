"""``lapsight bench batch``: how fast ``lapsight batch`` gets through an archive, for a number of
worker processes.

One measurement (:func:`batch_throughput`) is one whole batch as a user runs it, timed from
the call to the end: listing the sessions and hashing their videos and rigs, starting the
local Dask cluster (its worker processes spawned and importing lapsight, OpenCV, SciPy, ...),
tracking, assessing and storing every session, writing the summaries and closing the cluster.
Start-up is part of the figure on purpose: it is what an archive of a few sessions costs, and
what a large archive pays once. Not included: the calling process's own interpreter start and
imports. Compare worker counts on the same sessions in the same run (1 worker is the baseline:
the sessions one after the other, as ``lapsight track`` + ``lapsight assess`` in a loop, plus
the cluster's start-up).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from lapsight.batch import JobDefaults, find_jobs, jobs_from_session_folders, run_batch

__all__ = ["BatchThroughput", "batch_throughput"]


@dataclass(frozen=True, slots=True)
class BatchThroughput:
    """One batch's throughput: ``workers`` worker processes that ran (one thread each; at most
    one per session); ``sessions``
    tracked and assessed (stored, or found stored); ``frames`` tracked; ``wall_s`` seconds of
    the whole batch, cluster start-up included (the module docstring says what is in it);
    ``sessions_per_hour`` = 3600 * ``sessions`` / ``wall_s``; ``frames_per_s`` = ``frames`` /
    ``wall_s``."""

    workers: int
    sessions: int
    frames: int
    wall_s: float
    sessions_per_hour: float
    frames_per_s: float


def batch_throughput(
    folder_or_sessions: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    workers: int,
    db: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    trainee: str = "bench",
    task: str = "free",
) -> BatchThroughput:
    """Run one batch on a local cluster of ``workers`` processes and time it whole.

    ``folder_or_sessions``: a folder of session folders or a manifest CSV (as ``lapsight
    batch``), or a sequence of session folders (each with its video and rig.toml, as ``lapsight
    synth`` writes them). ``db``: the sessions store to write to (give a scratch one: the
    benchmark's sessions are stored there under ``trainee``); ``out``: the output folder. Every
    session is tracked and assessed even if ``db`` has it already (``rescore``), so repeated
    runs measure the same work. Raises :class:`~lapsight.batch.BatchFailedError` if any session
    failed (a figure with failures in it would not be the throughput of the archive)."""
    from lapsight.batch import BatchFailedError

    start = time.perf_counter()
    defaults = JobDefaults(trainee=trainee, task=task)
    if isinstance(folder_or_sessions, str | os.PathLike):
        jobs = find_jobs(folder_or_sessions, defaults, out=Path(out))
    else:
        jobs = jobs_from_session_folders(folder_or_sessions, defaults)
    report = run_batch(jobs, out=out, db=db, workers=workers, rescore=True)
    wall_s = time.perf_counter() - start  # the cluster is closed by now: all of it counted
    if report.failed or report.unfinished:
        first = (report.failed or report.unfinished)[0]
        raise BatchFailedError(
            f"{len(report.failed) + len(report.unfinished)} of {len(report.outcomes)} sessions "
            f"did not go through (first: {first.name}: {first.error}); see "
            f"{report.failures_csv}"
        )
    sessions = len(report.stored) + len(report.already)
    return BatchThroughput(
        workers=report.workers,
        sessions=sessions,
        frames=report.frames,
        wall_s=wall_s,
        sessions_per_hour=3600.0 * sessions / wall_s if wall_s > 0 else 0.0,
        frames_per_s=report.frames / wall_s if wall_s > 0 else 0.0,
    )
