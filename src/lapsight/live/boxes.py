"""Several box trainers on one computer: ``lapsight live`` with ``--source`` given once per box.

Each box has its own source, its own rig (its calibration and colours) and its own station
(:class:`~lapsight.live.station.Station`, in its own processing thread), and every box is
named apart three ways, all checked here before anything starts (:func:`plan_boxes`):

* its **station id** in the sessions store: ``--station`` (one per box, in the order of
  ``--source``), else its rig's ``station`` key, else the host name and its source
  (:func:`~lapsight.live.station.station_id`); two boxes may never share one;
* its **id** (:func:`box_id`: the station id with every character but ``A-Z a-z 0-9 _ -``
  made ``-``), which names its dashboard's URLs, ``/box/ID/...``
  (:data:`URL_PREFIX`; the first box's are also at the root, as with one box), and
* its **sessions folder**, ``SESSIONS/ID/`` (with one box: ``SESSIONS`` itself, as ever), where
  its sessions are recorded and where ``--recover`` finds its unfinished ones.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from lapsight.errors import LapsightError, RigError
from lapsight.live.station import Station, station_id
from lapsight.rig import Rig, load_rig
from lapsight.sources.live import source_kind

#: The URL prefix of a box's dashboard: ``/box/ID/``, its API ``/box/ID/api/...``.
URL_PREFIX = "/box"
#: A box id: what :func:`box_id` makes (the dashboard's scripts read it back from the URL).
BOX_ID = re.compile(r"[A-Za-z0-9_-]{1,60}")


class BoxesError(LapsightError):
    """The boxes of a command line that cannot run together (counts that do not match, one
    source or one station for two boxes): a usage error, said before anything starts."""

    exit_code = 2


@dataclass(frozen=True, slots=True)
class BoxPlan:
    """One box as the command line gives it, checked: ``number`` (1, 2, ... in the order of
    ``--source``), its ``source``, its ``rig`` and the file it came from (``rig_path``: where
    the dashboard's colour calibration is saved), the ``station`` id its sessions are stored
    under, its ``id`` (:func:`box_id`) and its ``sessions_dir``."""

    number: int
    source: str
    rig: Rig
    rig_path: Path | None
    station: str
    id: str
    sessions_dir: Path


@dataclass(frozen=True, slots=True)
class Box:
    """A running box of the dashboard: its ``id`` (the URLs under :attr:`prefix`), its station,
    and the rig file its colour calibration is saved into (None: not saved)."""

    id: str
    station: Station
    rig_path: Path | None = None

    def __post_init__(self) -> None:
        if not BOX_ID.fullmatch(self.id):
            raise ValueError(f"a box id is 1 to 60 of A-Z a-z 0-9 _ -, got {self.id!r}")

    @property
    def prefix(self) -> str:
        """The box's URL prefix, ``/box/ID`` (its page is ``/box/ID/``)."""
        return f"{URL_PREFIX}/{self.id}"


def box_id(station: str) -> str:
    """The name of a box's URLs and sessions folder: its station id with every run of other
    characters than ``A-Z a-z 0-9 _ -`` made one ``-`` (at most 60 characters), e.g.
    ``box-3`` for ``box-3``, ``pc-tcp-127-0-0-1-5555`` for ``pc:tcp://127.0.0.1:5555``."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", station).strip("-")[:60].strip("-") or "box"


def _same_source_key(spec: str) -> str:
    """What two sources have in common when they are the same camera, stream or file: a camera
    index as its /dev/video path, a stream or URL without case in its scheme and host, a file
    or folder as its resolved path."""
    kind = source_kind(spec)
    if kind == "camera":
        path = f"/dev/video{spec}" if spec.isdigit() else spec
        try:
            return str(Path(path).resolve())
        except OSError:
            return path
    if kind in ("tcp", "url"):
        scheme, rest = spec.split("://", 1)
        netloc, _, path = rest.partition("/")
        return f"{scheme.lower()}://{netloc.lower()}/{path}".rstrip("/")
    try:
        return str(Path(spec).resolve())
    except OSError:
        return spec


def plan_boxes(
    sources: Sequence[str],
    rig_paths: Sequence[Path],
    stations: Sequence[str | None] = (),
    sessions_dir: Path = Path("sessions"),
    check_sizes: bool = True,
) -> list[BoxPlan]:
    """The boxes of ``lapsight live``: one per source, with the rig of the same place in
    ``rig_paths`` (or its only one for every box) and the station name of the same place in
    ``stations`` (or none: see :func:`~lapsight.live.station.station_id`; empty names count
    as none). BoxesError, one line, when the counts do not match, when two boxes read one
    source, or when two would share a station id or a box id; with ``check_sizes``, the
    RigError of a video file or image folder whose frames are not its rig camera's size
    (:func:`~lapsight.pipeline.check_source_size`). Nothing is opened but the rigs and the
    first frames of files: no folder is made."""
    from lapsight.pipeline import check_source_size

    n = len(sources)
    if n == 0:
        raise BoxesError("give the box's source with --source")
    several = n > 1
    if len(rig_paths) not in (1, n):
        raise BoxesError(
            f"{n} --source but {len(rig_paths)} --rig: give one --rig for every --source, in "
            "the same order, or one --rig for them all"
        )
    if len(stations) not in (0, n):
        share = " (two boxes may never share a station)" if several and len(stations) == 1 else ""
        raise BoxesError(
            f"{n} --source but {len(stations)} --station{share}: give one --station for every "
            "--source, in the same order, or none (each box then takes its rig's `station` "
            "key, else the host name and its source)"
        )
    seen: dict[str, int] = {}
    for number, spec in enumerate(sources, 1):
        key = _same_source_key(spec)
        if key in seen:
            raise BoxesError(
                f"box {seen[key]} and box {number} both read {spec}: each box needs its own "
                "camera (a camera index, a file, a URL or tcp://HOST:PORT)"
            )
        seen[key] = number
    rigs: dict[Path, Rig] = {}
    paths = list(rig_paths) * n if len(rig_paths) == 1 else list(rig_paths)
    for path in paths:
        if path not in rigs:
            rigs[path] = load_rig(path)
    names = [(s or "").strip() or None for s in stations] or [None] * n
    plans: list[BoxPlan] = []
    by_station: dict[str, BoxPlan] = {}
    by_id: dict[str, BoxPlan] = {}
    for number, (spec, path, name) in enumerate(zip(sources, paths, names, strict=True), 1):
        rig = rigs[path]
        sid = station_id(spec, rig, name)
        plan = BoxPlan(
            number=number,
            source=spec,
            rig=rig,
            rig_path=path,
            station=sid,
            id=box_id(sid),
            sessions_dir=sessions_dir / box_id(sid) if several else sessions_dir,
        )
        if sid in by_station:
            first = by_station[sid]
            raise BoxesError(
                f"box {first.number} and box {number} would both be station {sid!r} "
                f"({_why(first, names)}): two boxes may never share a station; give each box "
                "its own --station, in the order of --source, or its own rig with its own "
                "`station` key"
            )
        if several and plan.id in by_id:
            first = by_id[plan.id]
            raise BoxesError(
                f"boxes {first.number} and {number}, stations {first.station!r} and {sid!r}, "
                f"would share the URL and folder name {plan.id!r} (only letters, digits, _ and "
                "- are kept): name them apart by more than punctuation"
            )
        by_station[sid], by_id[plan.id] = plan, plan
        plans.append(plan)
    if check_sizes:
        for plan in plans:
            try:
                check_source_size(plan.source, plan.rig, "the station was not started")
            except RigError as exc:
                if not several:
                    raise
                raise RigError(f"box {plan.number}: {exc}") from None
    return plans


def _why(plan: BoxPlan, names: Sequence[str | None]) -> str:
    """Where a box's station id came from, as a user gave it."""
    if names[plan.number - 1]:
        return "its --station"
    if plan.rig.station:
        return f"the `station` key of {plan.rig_path or 'its rig'}"
    return "the host name and its source"


__all__ = ["BOX_ID", "URL_PREFIX", "Box", "BoxPlan", "BoxesError", "box_id", "plan_boxes"]
