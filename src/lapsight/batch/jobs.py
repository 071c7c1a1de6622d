"""The sessions of a batch: one :class:`BatchJob` per recorded session of an archive.

Two ways to name them (:func:`find_jobs` tells them apart):

* a FOLDER of session folders: each sub-folder holds one video (``video.avi``, or any one file
  ending in :data:`VIDEO_SUFFIXES`), its ``rig.toml`` and, optionally, ``session.toml`` with
  the keys ``trainee``, ``task``, ``role``, ``date`` (ISO 8601, or a TOML date-time) and
  ``station``. Sub-folders whose name starts with ``.`` or ``_`` are left out, and so is the
  batch's own output folder;
* a MANIFEST CSV with the header ``video,rig,trainee,task,role,date`` (``station`` an optional
  extra column; only ``video`` and ``rig`` are required), one row per session, the paths
  relative to the CSV's folder. A blank cell takes the default.

The defaults (:class:`JobDefaults`: ``--trainee``, ``--task``, ``--role``) fill in what a
folder or row does not say. A row or folder that cannot be a job (no video, no rig, an
unreadable ``session.toml``, no trainee anywhere, an unknown task) is a :class:`JobProblem`
naming the row or folder and the reason; the others are jobs all the same.

A job's :attr:`BatchJob.key` (:func:`job_key`) is the SHA-256 over the video file's SHA-256,
the rig file's SHA-256 and the method's version (:data:`METHOD_VERSION`): the sessions store
keeps it as the session's ``source_key``, so a batch run again skips what is stored already,
and a new version of the method (a new key) scores the whole archive again.
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import io
import os
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from lapsight import __version__
from lapsight.errors import LapsightError

__all__ = [
    "MANIFEST_COLUMNS",
    "METHOD_VERSION",
    "SESSION_KEYS",
    "VIDEO_SUFFIXES",
    "BatchJob",
    "BatchSourceError",
    "JobDefaults",
    "JobList",
    "JobProblem",
    "default_out",
    "file_sha256",
    "find_jobs",
    "job_key",
    "jobs_from_folder",
    "jobs_from_manifest",
    "jobs_from_session_folders",
    "source_id",
]

#: The version of the method that turns a video into a stored session (tracking, 3D, metrics):
#: part of every job's key, so a new one re-scores the archive. Defaults to lapsight's version.
METHOD_VERSION: str = __version__

#: Endings of the files a session folder's video may have (case ignored).
VIDEO_SUFFIXES: tuple[str, ...] = (
    ".avi",
    ".mkv",
    ".mp4",
    ".mov",
    ".m4v",
    ".webm",
    ".mpg",
    ".mpeg",
    ".wmv",
)
#: The columns a manifest may have, in the documented order (``video`` and ``rig`` required).
MANIFEST_COLUMNS: tuple[str, ...] = ("video", "rig", "trainee", "task", "role", "date", "station")
#: The keys a session folder's ``session.toml`` may set.
SESSION_KEYS: tuple[str, ...] = ("trainee", "task", "role", "date", "station")

_ROLES = ("trainee", "expert")


class BatchSourceError(LapsightError):
    """The folder or manifest as a whole cannot be read (missing, no header, unknown columns):
    exit code 2. A single bad row or folder is a :class:`JobProblem` instead."""

    exit_code = 2


@dataclass(frozen=True, slots=True)
class JobDefaults:
    """What a session gets when its folder or row does not say: ``trainee`` (None: a session
    without one is a problem), ``task`` (a task profile's name) and ``role``."""

    trainee: str | None = None
    task: str = "free"
    role: str = "trainee"


@dataclass(frozen=True, slots=True)
class BatchJob:
    """One session to track and assess.

    ``name``: unique within the batch, the name of its output folder (``<out>/<name>/``);
    ``video``, ``rig``: absolute paths; ``task`` a task profile's canonical name; ``role``
    ``trainee`` or ``expert``; ``date`` ISO 8601 (None: the store's default, now);
    ``station`` None: the batch's own (``batch:<host>``); ``where`` the folder or manifest row
    it came from (for messages); ``key`` :func:`job_key`, 64 hex digits; ``source_id``
    :func:`source_id`, the video's alone (a re-score with a newer method or a corrected rig
    supersedes the session of the same video).
    """

    name: str
    video: Path
    rig: Path
    trainee: str
    task: str
    role: str
    date: str | None
    station: str | None
    where: str
    key: str
    source_id: str = ""


@dataclass(frozen=True, slots=True)
class JobProblem:
    """A folder or manifest row that is not a job: ``name`` its session name, ``where`` the
    folder or ``manifest.csv row N``, ``reason`` one line saying what to fix."""

    name: str
    where: str
    reason: str


@dataclass(frozen=True, slots=True)
class JobList:
    """The jobs and the problems of one folder or manifest (``source``), in its order."""

    source: Path
    kind: Literal["folder", "manifest", "sessions"]
    jobs: tuple[BatchJob, ...]
    problems: tuple[JobProblem, ...]


# ------------------------------------------------------------------------------ keys ----


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, as 64 lowercase hex digits; OSError when unreadable."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def job_key(video_sha256: str, rig_sha256: str, method: str = METHOD_VERSION) -> str:
    """The key of a session of the batch: SHA-256 of the video's SHA-256, the rig's SHA-256 and
    the method's version, one per line (64 hex digits)."""
    text = f"{video_sha256}\n{rig_sha256}\n{method}"
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def source_id(video_sha256: str) -> str:
    """What a session was made from, whatever the method and the rig: SHA-256 of the video's
    SHA-256. A newer method's session of the same video, or one tracked with a corrected rig,
    supersedes the older one in the store (the same recording is one session of its
    trainee)."""
    return hashlib.sha256(f"video\n{video_sha256}".encode()).hexdigest()


def default_out(source: str | os.PathLike[str]) -> Path:
    """The batch's output folder when none is given: ``NAME-batch`` beside the folder or
    manifest, NAME being the folder's name or the manifest's without its ending
    (``archive/`` -> ``archive-batch/``, ``lists/may.csv`` -> ``lists/may-batch/``): never
    inside the archive, and one per archive or manifest."""
    path = Path(os.path.abspath(Path(source).expanduser()))
    name = path.name if path.is_dir() else path.stem
    return path.with_name(f"{name or 'sessions'}-batch")


# --------------------------------------------------------------------------- entries ----


class _RowError(Exception):
    """One folder's or row's problem (becomes a JobProblem)."""


def find_jobs(
    source: str | os.PathLike[str],
    defaults: JobDefaults = JobDefaults(),
    *,
    out: Path | None = None,
    method: str = METHOD_VERSION,
) -> JobList:
    """The jobs of ``source``: a folder of session folders, or a manifest CSV (any file).
    ``out``: the batch's output folder, left out when it sits inside the folder. Raises
    :class:`BatchSourceError` when ``source`` is missing, or is a manifest without the
    ``video`` and ``rig`` columns."""
    path = Path(source).expanduser()
    if path.is_dir():
        return jobs_from_folder(path, defaults, out=out, method=method)
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        raise BatchSourceError(
            f"{path}: a video, not a folder or a manifest; give the folder of session folders "
            "it is in (each session's video beside its rig.toml), or a manifest CSV listing it"
        )
    if path.is_file():
        return jobs_from_manifest(path, defaults, method=method)
    raise BatchSourceError(
        f"{path}: no such folder or file; give a folder of session folders (each with its "
        "video and rig.toml) or a manifest CSV (video,rig,trainee,task,role,date)"
    )


def jobs_from_folder(
    folder: Path,
    defaults: JobDefaults = JobDefaults(),
    *,
    out: Path | None = None,
    method: str = METHOD_VERSION,
) -> JobList:
    """The jobs of a folder of session folders (sub-folders in name order; see the module
    docstring); ``out`` is left out if it is one of them. A folder without sub-folders that
    holds a rig.toml is one session's folder: its one job."""
    folder = Path(os.path.abspath(Path(folder).expanduser()))
    try:
        subs = sorted(p for p in folder.iterdir() if p.is_dir())
    except OSError as exc:
        raise BatchSourceError(
            f"{folder}: cannot list the folder ({exc.strerror or exc}); check its permissions"
        ) from exc
    skip = out.expanduser().resolve() if out is not None else None
    subs = [p for p in subs if not p.name.startswith((".", "_")) and p.resolve() != skip]
    if not subs and (folder / "rig.toml").is_file():
        # One session's own folder: that session.
        listed = jobs_from_session_folders([folder], defaults, method=method)
        return JobList(folder, "folder", listed.jobs, listed.problems)
    if not subs:
        raise BatchSourceError(
            f"{folder}: holds no session folders; put each session (its video and rig.toml) in "
            "a folder of its own inside it, or give a manifest CSV"
        )
    listed = jobs_from_session_folders(subs, defaults, method=method)
    return JobList(folder, "folder", listed.jobs, listed.problems)


def jobs_from_session_folders(
    folders: Iterable[str | os.PathLike[str]],
    defaults: JobDefaults = JobDefaults(),
    *,
    method: str = METHOD_VERSION,
) -> JobList:
    """One job (or problem) per session folder of ``folders``, named after the folder (a
    repeated name gets ``-2``, ``-3``, ...)."""
    jobs: list[BatchJob] = []
    problems: list[JobProblem] = []
    names: set[str] = set()
    # Absolute, links kept: a linked session folder is named after the link.
    paths = [Path(os.path.abspath(Path(f).expanduser())) for f in folders]
    for sub in paths:
        name = _unique(sub.name, names)
        where = f"folder {sub}"
        try:
            video = _folder_video(sub)
            rig = sub / "rig.toml"
            if not rig.is_file():
                raise _RowError(f"no rig.toml beside {video.name}; put the rig of its camera there")
            meta = _session_toml(sub / "session.toml")
            jobs.append(_job(name, where, video, rig, meta, defaults, method))
        except _RowError as exc:
            problems.append(JobProblem(name, where, str(exc)))
    source = paths[0].parent if paths else Path.cwd()
    return JobList(source, "sessions", tuple(_dedupe(jobs, problems)), tuple(problems))


def jobs_from_manifest(
    manifest: Path,
    defaults: JobDefaults = JobDefaults(),
    *,
    method: str = METHOD_VERSION,
) -> JobList:
    """The jobs of a manifest CSV (see the module docstring). Rows are counted from 1 after the
    header (``manifest.csv row 1`` is the file's second line); blank rows are left out."""
    manifest = Path(os.path.abspath(Path(manifest).expanduser()))
    try:
        text = manifest.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise BatchSourceError(f"{manifest}: cannot read the manifest ({why or exc})") from exc
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = [(h or "").strip().lower() for h in (reader.fieldnames or [])]
    missing = [c for c in ("video", "rig") if c not in header]
    unknown = [h for h in header if h not in MANIFEST_COLUMNS]
    if missing or unknown:
        what = (
            f"no {' and no '.join(missing)} column"
            if missing
            else f"unknown column {', '.join(repr(u) for u in unknown)}"
        )
        raise BatchSourceError(
            f"{manifest}: {what}; a manifest's header is {','.join(MANIFEST_COLUMNS[:6])} "
            "(and optionally station), video and rig required"
        )
    reader.fieldnames = header
    base = manifest.parent
    rows: list[tuple[int, dict[str, str]]] = []
    for n, raw in enumerate(reader, start=1):
        row = {k: (v or "").strip() for k, v in raw.items() if k is not None}
        if any(row.values()):
            rows.append((n, row))
    stems: dict[str, int] = {}
    for _, row in rows:
        stem = Path(row.get("video", "")).stem
        stems[stem] = stems.get(stem, 0) + 1
    jobs: list[BatchJob] = []
    problems: list[JobProblem] = []
    names: set[str] = set()
    for n, row in rows:
        name = _unique(_row_name(row.get("video", ""), n, stems), names)
        where = f"{manifest.name} row {n}"
        try:
            if not row.get("video"):
                raise _RowError(
                    "the video cell is empty; give the video's path (relative to the CSV)"
                )
            if not row.get("rig"):
                raise _RowError(
                    "the rig cell is empty; give the rig.toml's path (relative to the CSV)"
                )
            video = Path(os.path.normpath(base / row["video"]))
            rig = Path(os.path.normpath(base / row["rig"]))
            if not video.is_file():
                raise _RowError(f"video {row['video']}: no such file (looked for {video})")
            if not rig.is_file():
                raise _RowError(f"rig {row['rig']}: no such file (looked for {rig})")
            meta = {k: row[k] for k in SESSION_KEYS if row.get(k)}
            jobs.append(_job(name, where, video, rig, meta, defaults, method))
        except _RowError as exc:
            problems.append(JobProblem(name, where, str(exc)))
    return JobList(manifest, "manifest", tuple(_dedupe(jobs, problems)), tuple(problems))


# ------------------------------------------------------------------------------ parts ----


def _unique(name: str, taken: set[str]) -> str:
    name = name or "session"
    candidate, k = name, 2
    while candidate in taken:
        candidate, k = f"{name}-{k}", k + 1
    taken.add(candidate)
    return candidate


def _row_name(video: str, row: int, stems: Mapping[str, int]) -> str:
    """A manifest row's session name: the video's name without its ending, or, when other rows'
    videos share it (``a/video.avi``, ``b/video.avi``), its path with ``-`` for ``/``."""
    if not video:
        return f"row-{row}"
    p = Path(video)
    if stems.get(p.stem, 0) <= 1:
        return p.stem
    parts = [s for s in p.with_suffix("").parts if s not in ("..", ".", "/")]
    return "-".join(parts) or f"row-{row}"


def _folder_video(folder: Path) -> Path:
    """The one video in a session folder: ``video.*`` first, else the only file with a video
    ending."""
    videos = sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES
    )
    named = [p for p in videos if p.stem == "video"]
    if len(named) == 1:
        return named[0]
    if len(videos) == 1:
        return videos[0]
    if not videos:
        raise _RowError(
            f"no video (a file ending in {', '.join(VIDEO_SUFFIXES[:4])}, ...); put the "
            "session's recording in the folder"
        )
    raise _RowError(
        f"{len(videos)} videos ({', '.join(p.name for p in videos[:4])}); keep one per session "
        "folder, or name the one to track video.*"
    )


def _session_toml(path: Path) -> dict[str, str]:
    """``session.toml``'s keys as text (an absent file: none); a bad file is a _RowError."""
    if not path.exists():
        return {}
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise _RowError(f"session.toml: cannot read it ({exc.strerror or exc})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise _RowError(f"session.toml: not valid TOML ({exc}); fix the file or remove it") from exc
    unknown = [k for k in data if k not in SESSION_KEYS]
    if unknown:
        raise _RowError(
            f"session.toml: unknown key {', '.join(repr(k) for k in unknown)}; the keys are "
            f"{', '.join(SESSION_KEYS)}"
        )
    meta: dict[str, str] = {}
    for key, value in data.items():
        if isinstance(value, dt.datetime | dt.date):
            value = value.isoformat()
        if not isinstance(value, str):
            raise _RowError(f"session.toml: {key} must be text, got {value!r}")
        if value.strip():
            meta[key] = value.strip()
    return meta


def _job(
    name: str,
    where: str,
    video: Path,
    rig: Path,
    meta: Mapping[str, str],
    defaults: JobDefaults,
    method: str,
) -> BatchJob:
    """The job of one folder or row, its fields checked; a problem is a _RowError."""
    from lapsight.assessment.tasks import get_task

    trainee = meta.get("trainee") or (defaults.trainee or "").strip()
    if not trainee:
        raise _RowError(
            "no trainee: name one in its session.toml or the manifest's trainee column, or give "
            "--trainee for every session that does not say"
        )
    role = meta.get("role") or defaults.role
    if role not in _ROLES:
        raise _RowError(f"role must be trainee or expert, got {role!r}")
    try:
        task = get_task(meta.get("task") or defaults.task).name
    except LapsightError as exc:
        raise _RowError(str(exc)) from None
    date = meta.get("date")
    if date is not None:
        try:
            when = dt.datetime.fromisoformat(date)
        except ValueError:
            raise _RowError(
                f"date must be ISO 8601, e.g. 2024-05-01T10:00:00, got {date!r}"
            ) from None
        # A date without a zone is this computer's local time, here, once: never the zone of
        # whichever worker runs the task.
        date = when.astimezone(dt.UTC).isoformat(timespec="seconds")
    try:
        video_sha = file_sha256(video)
    except OSError as exc:
        raise _RowError(f"video {video.name}: cannot read it ({exc.strerror or exc})") from exc
    try:
        rig_sha = file_sha256(rig)
    except OSError as exc:
        raise _RowError(f"rig {rig.name}: cannot read it ({exc.strerror or exc})") from exc
    return BatchJob(
        name=name,
        video=video,
        rig=rig,
        trainee=trainee,
        task=task,
        role=role,
        date=date,
        station=meta.get("station"),
        where=where,
        key=job_key(video_sha, rig_sha, method),
        source_id=source_id(video_sha),
    )


def _dedupe(jobs: Sequence[BatchJob], problems: list[JobProblem]) -> list[BatchJob]:
    """The jobs with a key seen before (the same video and rig twice) turned into problems."""
    seen: dict[str, BatchJob] = {}
    kept: list[BatchJob] = []
    for job in jobs:
        first = seen.get(job.key)
        if first is None:
            seen[job.key] = job
            kept.append(job)
        else:
            problems.append(
                JobProblem(
                    job.name,
                    job.where,
                    f"the same video and rig as {first.where} ({first.name}); list each "
                    "recording once",
                )
            )
    return kept
