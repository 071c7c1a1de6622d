"""Batch scoring of an archive: every recorded session of a folder or manifest tracked,
assessed and stored, one Dask task per session (``lapsight batch``).

:mod:`lapsight.batch.jobs` turns the folder or manifest into :class:`BatchJob` s (and the rows
that cannot be one into :class:`JobProblem` s), each with the key that makes a batch resumable;
:mod:`lapsight.batch.engine` runs them on a local or an existing Dask cluster and returns a
:class:`BatchReport`.
"""

from lapsight.batch.engine import (
    BatchEngineError,
    BatchFailedError,
    BatchReport,
    SchedulerUnreachableError,
    SessionOutcome,
    batch_station,
    run_batch,
    run_session,
)
from lapsight.batch.jobs import (
    METHOD_VERSION,
    BatchJob,
    BatchSourceError,
    JobDefaults,
    JobList,
    JobProblem,
    default_out,
    find_jobs,
    job_key,
    jobs_from_folder,
    jobs_from_manifest,
    jobs_from_session_folders,
)

__all__ = [
    "METHOD_VERSION",
    "BatchEngineError",
    "BatchFailedError",
    "BatchJob",
    "BatchReport",
    "BatchSourceError",
    "JobDefaults",
    "JobList",
    "JobProblem",
    "SchedulerUnreachableError",
    "SessionOutcome",
    "batch_station",
    "default_out",
    "find_jobs",
    "job_key",
    "jobs_from_folder",
    "jobs_from_manifest",
    "jobs_from_session_folders",
    "run_batch",
    "run_session",
]
