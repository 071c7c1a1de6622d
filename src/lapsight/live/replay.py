"""A recorded session read back for the dashboard's replay (``/replay/{sid}``): its folder found
from its id, never from a path in a request; both tips' paths from its ``trajectory.csv``; its
feedback events from ``events.csv``; its pad and regions from its ``rig.toml``; the JPEG of
its video (``video.mkv``, :mod:`lapsight.sinks.session_video`) shown at any time; and, for
comparison, the path of the most recent expert session of the same task in the sessions
database.

Any session folder in the sessions folder can be replayed, this run's or an earlier one's.
Nothing here writes.
"""

from __future__ import annotations

import csv
import math
import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from lapsight.errors import LapsightError
from lapsight.formats import TrajectoryTable, read_trajectory
from lapsight.live.manifest import read_manifest
from lapsight.rig import Rig, default_region, load_rig
from lapsight.sinks.session_video import VIDEO_NAME, SessionVideo

__all__ = [
    "SID",
    "VideoCache",
    "expert_path",
    "read_events",
    "replay_data",
    "session_folder",
    "tip_paths",
]

#: A session id: the name of a folder directly in the sessions folder, as the station makes
#: them (``20261223-100405-Dana``): letters, digits, ``-`` and ``_``; no dot, no separator.
SID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,99}")
#: Decimals kept in the replay's numbers: 0.01 mm, 1 ms.
MM_DECIMALS, S_DECIMALS = 2, 3


def session_folder(root: Path, sid: str) -> Path | None:
    """The folder of session ``sid`` in the sessions folder ``root``, resolved, or None when
    ``sid`` is not an id (:data:`SID`) or no such folder is there (a link that leads out of
    ``root`` does not count)."""
    if not SID.fullmatch(sid):
        return None
    try:
        base = root.resolve()
        folder = (base / sid).resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if folder.parent != base or not folder.is_dir():
        return None
    return folder


def file_in(folder: Path, name: str) -> Path | None:
    """``folder/name`` when it is a regular file in ``folder`` itself (not a link out)."""
    try:
        path = (folder / name).resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    return path if path.parent == folder and path.is_file() else None


def _numbers(a: np.ndarray, decimals: int) -> list[float | None]:
    """``a`` as a JSON-ready list: rounded, None where not finite."""
    return [round(v, decimals) if math.isfinite(v) else None for v in a.tolist()]


def tip_paths(table: TrajectoryTable, t0: float = 0.0) -> dict[str, dict[str, list[Any]]]:
    """Each instrument's tip path, in the file's order of instruments: its rows' ``t`` (s,
    minus ``t0``), ``x``, ``y``, ``z`` (mm, box frame; None where unknown) and ``status``."""
    out: dict[str, dict[str, list[Any]]] = {}
    names = list(dict.fromkeys(table.instrument.tolist()))
    for name in names:
        m = table.instrument == name
        xyz = table.xyz_mm[m]
        out[name] = {
            "t": _numbers(table.time_s[m] - t0, S_DECIMALS),
            "x": _numbers(xyz[:, 0], MM_DECIMALS),
            "y": _numbers(xyz[:, 1], MM_DECIMALS),
            "z": _numbers(xyz[:, 2], MM_DECIMALS),
            "status": table.status[m].tolist(),
        }
    return out


def read_events(path: Path) -> list[dict[str, Any]]:
    """The feedback events of an ``events.csv`` (``t_s, instrument, kind, state, message``) in
    its order; a row that cannot be read (a torn last line) is left out."""
    events: list[dict[str, Any]] = []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                try:
                    t = float(row["t_s"])
                except (KeyError, TypeError, ValueError):
                    continue
                if not math.isfinite(t) or not row.get("kind"):
                    continue
                events.append(
                    {
                        "t_s": round(t, S_DECIMALS),
                        "kind": row["kind"],
                        "state": row.get("state") or None,
                        "instrument": row.get("instrument") or None,
                        "message": row.get("message") or "",
                    }
                )
    except (OSError, UnicodeDecodeError, csv.Error):
        pass
    return events


def _pad_and_regions(rig: Rig) -> tuple[list[float], dict[str, list[list[float]]]]:
    pad = [rig.pad.width_mm, rig.pad.depth_mm]
    regions = {
        i.name: [list(p) for p in (i.region or default_region(rig.pad, i.trocar_mm[0]))]
        for i in rig.instruments
    }
    return pad, regions


def expert_path(
    db_path: Path | str | None, task: str, own: Path | None = None, root: Path | None = None
) -> dict[str, Any] | None:
    """The most recent expert session of ``task`` in the database whose trajectory file is
    still there (not ``own``): its trainee, date, session folder (relative to ``root``, None
    if not in it) and :func:`tip_paths` from its first row; None if there is none. Raises the
    database's LapsightError."""
    from lapsight.assessment import sessions as db

    if not db.locate(db_path).exists():
        return None  # no database yet: no expert (and none is created by reading)
    with db.open_db(db_path) as conn:
        rows = db.expert_sessions(conn, task)
    own_resolved = own.resolve() if own is not None else None
    for row in reversed(rows):
        path = Path(row.trajectory_path)
        try:
            if not path.is_file() or path.resolve() == own_resolved:
                continue
            table = read_trajectory(path)
        except (OSError, LapsightError):
            continue
        if not len(table):
            continue
        session = None
        if root is not None:
            try:
                rel = path.resolve().parent.relative_to(root.resolve()).as_posix()
                session = rel if SID.fullmatch(rel) else None
            except ValueError:
                pass
        return {
            "id": row.id,
            "trainee": row.trainee,
            "date_utc": row.date_utc,
            "session": session,
            "paths": tip_paths(table, float(np.nanmin(table.time_s))),
        }
    return None


class VideoCache:
    """The session videos opened for replay, the ``size`` most recently used kept open (each
    holds its index of frame times: opening one reads through its file once). A video whose
    file has changed since is opened again. Thread-safe."""

    def __init__(self, size: int = 4) -> None:
        self.size = int(size)
        self._lock = threading.Lock()
        self._open: OrderedDict[Path, tuple[tuple[int, int], SessionVideo]] = OrderedDict()

    def get(self, path: Path) -> SessionVideo:
        """The video at ``path``; OSError if there is none, OutputError if it is not one."""
        st = path.stat()
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            hit = self._open.get(path)
            if hit is not None and hit[0] == key:
                self._open.move_to_end(path)
                return hit[1]
        video = SessionVideo(path)
        with self._lock:
            self._open[path] = (key, video)
            self._open.move_to_end(path)
            while len(self._open) > self.size:
                # Closed when no request uses it any more (its last reference goes).
                self._open.popitem(last=False)
        return video

    def jpeg_at(self, path: Path, t_s: float) -> tuple[float, bytes]:
        """(its time, s; its JPEG) of the frame of the video at ``path`` shown at ``t_s``."""
        return self.get(path).jpeg_at(t_s)


def replay_data(
    folder: Path,
    rig: Rig,
    videos: VideoCache,
    db_path: Path | str | None = None,
    root: Path | None = None,
) -> dict[str, Any]:
    """Everything the replay page shows of the session in ``folder`` (``rig``: the pad and
    regions when the session has no ``rig.toml`` of its own), JSON-ready (no file paths but
    names): see docs/feedback.md, "Replay"."""
    sid = folder.name
    manifest = read_manifest(folder) or {}
    problems: list[str] = []
    paths: dict[str, dict[str, list[Any]]] = {}
    traj = file_in(folder, "trajectory.csv")
    if traj is not None:
        try:
            paths = tip_paths(read_trajectory(traj))
        except LapsightError as exc:
            problems.append(f"the trajectory cannot be read: {exc}")
    else:
        problems.append("the session has no trajectory.csv")
    ev_file = file_in(folder, "events.csv")
    events = read_events(ev_file) if ev_file is not None else []
    rig_file = file_in(folder, "rig.toml")
    if rig_file is not None:
        try:
            rig = load_rig(rig_file)
        except LapsightError as exc:
            problems.append(f"the session's rig cannot be read ({exc}); the station's is shown")
    pad, regions = _pad_and_regions(rig)
    times: list[float | None] = []
    video_file = file_in(folder, VIDEO_NAME)
    if video_file is not None:
        try:
            times = _numbers(videos.get(video_file).times_s, S_DECIMALS)
        except (OSError, LapsightError) as exc:
            problems.append(f"the session video cannot be read: {exc}")
            video_file = None
    task = str(manifest.get("task") or "")
    expert = None
    if task:
        try:
            expert = expert_path(db_path, task, traj, root)
        except LapsightError as exc:
            problems.append(f"no expert path: {exc}")
    last = [p["t"][-1] for p in paths.values() if p["t"] and p["t"][-1] is not None]
    duration = max([*last, (times[-1] or 0.0) if times else 0.0, 0.0])
    video_info = manifest.get("video") if isinstance(manifest.get("video"), dict) else None
    return {
        "sid": sid,
        "trainee": str(manifest.get("trainee") or ""),
        "task": task,
        "role": manifest.get("role"),
        "started_utc": manifest.get("started_utc"),
        "duration_s": round(float(duration), S_DECIMALS),
        "video": video_file is not None,
        "video_info": video_info,
        "frames": len(times),
        "frame_times_s": times,
        "frame_url": f"/api/sessions/{sid}/frame" if video_file is not None else None,
        "paths": paths,
        "events": events,
        "pad_mm": pad,
        "regions": regions,
        "expert": expert,
        "report_url": f"/sessions/{sid}/report" if file_in(folder, "report.html") else None,
        "problems": problems,
    }
