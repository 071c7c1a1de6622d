"""A recorded session's manifest, ``session.json``, and the recovery of the sessions a station
did not finish.

The station writes ``session.json`` in the session's folder when recording starts (``state``
``recording``), again each time the camera goes away or comes back (``gaps``), and when the
session stops (``finished``: the frames, the duration, the database id or why it was not
stored). Every write replaces the file atomically (a temporary file renamed over it), so a
reader finds the old manifest or the new one, never part of one.

A folder whose manifest still says ``recording`` once its station is gone (killed, a power cut)
holds an *interrupted* session; one ``finished`` without a database id (a locked or damaged
database, a full disk at the stop) an *unsaved* one. :func:`find_unfinished` lists both;
:func:`recover` assesses the trajectory as the station would have at the stop, writes the report
and the metrics, stores the session in the database and marks the manifest ``recovered``.

Manifest keys: ``sid``, ``trainee``, ``role``, ``task``, ``instruments`` (names), ``state``,
``started_utc``, ``pid`` and ``host`` (the recording station's), ``gaps`` (each ``start_s``,
``end_s`` (null while it lasts), ``duration_s``, ``reason``: seconds from the session start),
and once stopped ``stopped_utc``, ``frames``, ``duration_s``, ``db_id``, ``db_error``,
``report``, ``problems``; once recovered ``recovered_utc`` and ``recovered_from``
(``interrupted`` or ``unsaved``). ``clock_steps`` (only when the sender's clock stepped): each
``t_s`` (seconds from the session start), ``step_s`` (how far it jumped, positive: ahead) and
``frame``; the station took its own clock there (:mod:`lapsight.live.clock`). ``video`` (only
when the station keeps videos): ``file`` (``video.mkv``, or null when none could be kept, then
``error`` says why); once stopped also ``frames`` written, ``dropped`` (handed over but not
written: the writer's queue full), ``bytes``, ``duration_s``, ``mb_per_minute``, and
``stopped`` or ``error`` when it ended before the session (too little free space, a write
error) (:mod:`lapsight.sinks.session_video`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from lapsight.errors import LapsightError

MANIFEST = "session.json"
RECORDING = "recording"
FINISHED = "finished"
RECOVERED = "recovered"
#: A session whose trajectory cannot be assessed (no rows): kept on disk, not offered again.
UNRECOVERABLE = "unrecoverable"
#: How an unfinished session came to be: the station died while recording, or the database
#: refused the session when it stopped.
INTERRUPTED = "interrupted"
UNSAVED = "unsaved"


def now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def write_manifest(folder: Path, data: dict[str, Any]) -> None:
    """Replace ``folder/session.json`` with ``data`` atomically (write, fsync, rename)."""
    fd, tmp = tempfile.mkstemp(prefix=".session-", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, folder / MANIFEST)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """``folder/session.json`` as a dict, or None if there is none or it is not a JSON object."""
    try:
        data = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def new_manifest(
    sid: str,
    trainee: str,
    role: str,
    task: str,
    instruments: list[str],
    station: str | None = None,
) -> dict[str, Any]:
    """The manifest of a session that starts recording now in this process (``station``: the
    station id it is stored under, also when ``--recover`` stores it later)."""
    return {
        "sid": sid,
        "station": station,
        "trainee": trainee,
        "role": role,
        "task": task,
        "instruments": instruments,
        "state": RECORDING,
        "started_utc": now_utc(),
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "gaps": [],
    }


def _alive(manifest: dict[str, Any]) -> bool:
    """Whether the station that wrote ``manifest`` still runs (same host, its pid alive)."""
    pid = manifest.get("pid")
    if manifest.get("host") != socket.gethostname() or not isinstance(pid, int) or pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (killed, not yet reaped by its parent) is gone for our purpose.
    with contextlib.suppress(OSError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rsplit(")", 1)[-1].split()[0] == "Z":
            return False
    return True


@dataclass(frozen=True, slots=True)
class Unfinished:
    """A session folder the database does not have: ``why`` is :data:`INTERRUPTED` or
    :data:`UNSAVED`; ``frames`` as far as the trajectory's line count tells."""

    folder: Path
    sid: str
    trainee: str
    task: str
    why: str
    frames: int
    manifest: dict[str, Any] = field(repr=False)

    def describe(self) -> str:
        what = (
            "the station stopped while recording"
            if self.why == INTERRUPTED
            else "it could not be stored in the database"
        )
        return f"{self.sid} ({self.trainee}, {self.task}, about {self.frames} frames): {what}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "sid": self.sid,
            "trainee": self.trainee,
            "task": self.task,
            "why": self.why,
            "frames": self.frames,
        }


def _rows(path: Path) -> int:
    """Complete data lines of a CSV file (its header and a partial last line left out)."""
    try:
        with open(path, "rb") as f:
            lines = sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
    except OSError:
        return 0
    return max(0, lines - 1)


def _frames(manifest: dict[str, Any]) -> int:
    frames = manifest.get("frames")
    return frames if isinstance(frames, int) else 0


def find_unfinished(sessions_dir: Path) -> list[Unfinished]:
    """The interrupted and unsaved sessions under ``sessions_dir``, oldest first (unsaved: a
    finished session of at least two frames without a database id). Folders
    without a manifest (written before manifests existed, or not sessions) are left alone, and
    so are sessions a running station is still recording."""
    out: list[Unfinished] = []
    try:
        folders = sorted(p for p in Path(sessions_dir).iterdir() if p.is_dir())
    except OSError:
        return out
    for folder in folders:
        manifest = read_manifest(folder)
        if manifest is None or not (folder / "trajectory.csv").is_file():
            continue
        state = manifest.get("state")
        if state == RECORDING and not _alive(manifest):
            why = INTERRUPTED
        elif state == FINISHED and manifest.get("db_id") is None and _frames(manifest) >= 2:
            why = UNSAVED
        else:
            continue
        n_instruments = max(1, len(manifest.get("instruments") or []) or 1)
        out.append(
            Unfinished(
                folder=folder,
                sid=str(manifest.get("sid") or folder.name),
                trainee=str(manifest.get("trainee") or ""),
                task=str(manifest.get("task") or "free"),
                why=why,
                frames=_rows(folder / "trajectory.csv") // n_instruments,
                manifest=manifest,
            )
        )
    return out


def trim_partial_line(path: Path) -> int:
    """Cut a last line without its line ending (a writer killed mid-write) off ``path``; the
    bytes removed (0 if the file ends with a newline or is missing)."""
    try:
        with open(path, "r+b") as f:
            size = f.seek(0, os.SEEK_END)
            if size == 0:
                return 0
            f.seek(size - 1)
            if f.read(1) in (b"\n", b"\r"):
                return 0
            # Read back in blocks until the last line ending.
            end = size
            while end > 0:
                start = max(0, end - 65536)
                f.seek(start)
                block = f.read(end - start)
                cut = max(block.rfind(b"\n"), block.rfind(b"\r"))
                if cut >= 0:
                    keep = start + cut + 1
                    f.truncate(keep)
                    return size - keep
                end = start
            f.truncate(0)
            return size
    except FileNotFoundError:
        return 0


@dataclass
class Recovery:
    """What :func:`recover` did with one session: ``db_id`` (None if not stored), the report
    (None if not made), the problems met (one line each)."""

    sid: str
    folder: Path
    frames: int = 0
    db_id: int | None = None
    report: Path | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def stored(self) -> bool:
        return self.db_id is not None


def stored_session_id(db_path: Path | str | None, trajectory: Path) -> int | None:
    """The id of the latest session stored from ``trajectory`` (None if none, or if the
    database cannot be read): a station killed between the database save and the manifest's
    update, or a report that failed after the save, must not lead to a second copy."""
    from lapsight.assessment.sessions import DatabaseError, latest_from_file, locate, open_db

    try:
        where = locate(db_path)
        if not where.exists():
            return None
        with open_db(where) as db:
            return latest_from_file(db, trajectory)
    except DatabaseError:
        return None


def recover(item: Unfinished, db_path: Path | str | None = None) -> Recovery:
    """Assess ``item``'s trajectory (a partial last line cut off first), write its report and
    metrics, store it in the database and mark its manifest ``recovered``. A database failure
    leaves the session unfinished (offered again next time); a trajectory with too few rows to
    assess marks it :data:`UNRECOVERABLE`."""
    from lapsight.formats import TruncatedFileWarning
    from lapsight.scoring import assess_trajectory

    folder = item.folder
    manifest = dict(item.manifest)
    result = Recovery(sid=item.sid, folder=folder, frames=item.frames)
    trajectory = folder / "trajectory.csv"
    cut = trim_partial_line(trajectory)
    trim_partial_line(folder / "events.csv")
    if cut:
        manifest["trimmed_bytes"] = cut
    rig_path = folder / "rig.toml"
    existing = stored_session_id(db_path, trajectory)
    if existing is not None:
        result.db_id = existing
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TruncatedFileWarning)
                res = assess_trajectory(
                    trajectory,
                    rig_path=rig_path if rig_path.is_file() else None,
                    task=item.task,
                    trainee=item.trainee or None,
                    role=str(manifest.get("role") or "trainee"),
                    db_path=db_path,
                    out_html=folder / "report.html",
                    station=manifest.get("station") or None,
                    date=manifest.get("started_utc") or None,
                )
            (folder / "metrics.json").write_text(json.dumps(res.summary, indent=2))
            result.report = res.report
            result.db_id = res.session_id
            manifest["duration_s"] = res.summary["metrics"].get("duration_s")
            if res.db_error is not None:
                result.problems.append(f"not stored in the database: {res.db_error}")
            elif res.session_id is None:
                result.problems.append("not stored in the database: no trainee name")
        except LapsightError as exc:
            result.problems.append(str(exc))
            from lapsight.errors import AssessmentError, FormatError

            if isinstance(exc, AssessmentError | FormatError):
                manifest.update(state=UNRECOVERABLE, problems=[str(exc)])
                write_manifest(folder, manifest)
            return result
        except OSError as exc:
            result.problems.append(f"{folder}: cannot write the report ({exc.strerror or exc})")
            return result
    if result.db_id is not None:
        manifest.update(
            state=RECOVERED,
            recovered_from=item.why,
            recovered_utc=now_utc(),
            db_id=result.db_id,
            db_error=None,
            frames=item.frames,
        )
        if result.report is not None:
            manifest["report"] = result.report.name
        write_manifest(folder, manifest)
    return result


def recover_all(
    sessions_dir: Path,
    db_path: Path | str | None = None,
    say: Callable[[str], None] = print,
) -> list[Recovery]:
    """Recover every unfinished session under ``sessions_dir``, saying what happened to each;
    a session that fails in a way nobody foresaw is reported and the rest go on."""
    done = []
    for item in find_unfinished(sessions_dir):
        try:
            res = recover(item, db_path)
        except Exception as exc:  # one bad session must not stop the others
            what = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            res = Recovery(sid=item.sid, folder=item.folder, frames=item.frames)
            res.problems.append(
                f"{what}; its files stay in {item.folder} and it is offered again next time"
            )
        if res.stored:
            say(f"recovered {item.sid}: {item.frames} frames, stored as session {res.db_id}")
        else:
            say(f"could not recover {item.sid}: {'; '.join(res.problems)}")
        done.append(res)
    return done


__all__ = [
    "FINISHED",
    "INTERRUPTED",
    "MANIFEST",
    "RECORDING",
    "RECOVERED",
    "UNRECOVERABLE",
    "UNSAVED",
    "Recovery",
    "Unfinished",
    "find_unfinished",
    "new_manifest",
    "read_manifest",
    "recover",
    "recover_all",
    "stored_session_id",
    "trim_partial_line",
    "write_manifest",
]
