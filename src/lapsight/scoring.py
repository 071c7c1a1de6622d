"""Scoring one session end to end, for ``lapsight assess`` and the live station alike (the assess
job, as :mod:`lapsight.pipeline` is the track job):

1. the metrics of the trajectory (:mod:`lapsight.assessment.metrics`), against the task's
   target time;
2. with a rig: the trajectory replayed frame by frame through the online assessor for the
   feedback events (without a rig: none, and the metrics that need one are reported missing);
3. the score against the task's expert reference, if one was built: each metric against the
   experts (:mod:`lapsight.assessment.reference`) and the composite skill score whose
   threshold is the verdict (:mod:`lapsight.assessment.skill`); proficiency from the
   verdicts of the learning curve;
4. the session stored in the sessions database (with a trainee, unless ``save`` is False),
   once: a trajectory file already stored there (the same SHA-256 of its bytes: the database
   is one station's) is not stored again, unless ``again``;
5. the self-contained HTML report and the JSON-ready summary.

A database that is locked or damaged does not lose the session: the report and summary are
still made, and the error is returned in :attr:`AssessmentResult.db_error`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lapsight.errors import AssessmentError
from lapsight.rig import Rig

if TYPE_CHECKING:
    from lapsight.formats.imports import ImportSpec


@dataclasses.dataclass(frozen=True, slots=True)
class _ReplayTip:
    """One trajectory row as the online assessor reads a tip: ``tip_mm`` (3,) box-frame mm."""

    instrument: str
    status: str
    tip_mm: np.ndarray


@dataclasses.dataclass
class AssessmentResult:
    """What :func:`assess_trajectory` found and wrote. ``summary``: the JSON-ready figures
    (``--json``); ``timings_s``: seconds per step; ``db_error``: the database problem, if
    any (the session was then not stored)."""

    metrics: Any
    events: list
    score: Any
    reference: Any
    proficiency: Any
    session_id: int | None
    report: Path
    summary: dict[str, Any]
    notes: list[str]
    timings_s: dict[str, float]
    db_error: Exception | None = None
    skill: Any = None
    warnings: list[str] = dataclasses.field(default_factory=list)
    #: The session this trajectory file was already stored as (then ``session_id`` is its id
    #: and nothing was stored this time); None when it was stored now, or not at all.
    already_stored: Any = None
    coaching: Any = None


def check_assessable(traj, path: Path) -> None:
    """An empty or one-row trajectory cannot be assessed: a clear AssessmentError."""
    if len(traj) == 0:
        raise AssessmentError(
            f"{path}: the trajectory has no rows; a session needs at least two samples of an "
            "instrument's tip"
        )
    if len(traj) == 1:
        raise AssessmentError(
            f"{path}: the trajectory has only one row (t = {traj.time_s[0]:g} s); a session "
            "needs at least two samples of an instrument's tip"
        )


def replay(traj, rig: Rig, profile, progress: Callable[[int, int], None] | None = None) -> list:
    """The feedback events of ``traj``: its rows of the rig's instruments fed to the online
    assessor one frame (one time stamp) at a time, in time order."""
    from lapsight.assessment.online import OnlineAssessor

    assessor = OnlineAssessor(rig, profile)
    # Rows of instruments the rig does not have are left out (their metrics say so).
    known = np.isin(traj.instrument, [inst.name for inst in rig.instruments])
    order = np.flatnonzero(known)[np.argsort(traj.time_s[known], kind="stable")]
    if order.size == 0:
        return []
    times = traj.time_s[order]
    starts = np.flatnonzero(np.r_[True, np.diff(times) > 0])
    ends = np.r_[starts[1:], len(order)]
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        # A repeated instrument in one frame: its last row counts.
        tips = {
            str(traj.instrument[i]): _ReplayTip(
                str(traj.instrument[i]), str(traj.status[i]), traj.xyz_mm[i]
            )
            for i in order[a:b]
        }
        assessor.update(float(times[a]), list(tips.values()))
        if progress is not None and k % 500 == 0:
            progress(k + 1, len(starts))
    if progress is not None:
        progress(len(starts), len(starts))
    return list(assessor.events)


def _now_row(metrics, trainee: str, role: str, task: str, traj_path: Path, sha: str):
    """The session being assessed as a learning-curve row, when it is not stored."""
    from datetime import UTC, datetime

    from lapsight.assessment.sessions import SessionRow

    flat = metrics.flat()
    return SessionRow(
        id=-1,
        trainee=trainee,
        role=role,
        task=task,
        date_utc=datetime.now(UTC).isoformat(timespec="seconds"),
        duration_s=float(metrics.duration_s),
        trajectory_path=str(traj_path),
        trajectory_sha256=sha,
        rig_path=None,
        rig_sha256=None,
        metrics=dict(flat),
        units=metrics.flat_units(),
        missing=dict(metrics.missing),
    )


def assess_trajectory(
    trajectory: Path,
    *,
    rig: Rig | None = None,
    rig_path: Path | None = None,
    task: str = "free",
    trainee: str | None = None,
    role: str = "trainee",
    db_path: Path | str | None = None,
    out_html: Path | None = None,
    save: bool = True,
    progress: Callable[[int, int], None] | None = None,
    importer: ImportSpec | None = None,
    again: bool = False,
    station: str | None = None,
    source_key: str | None = None,
    source_id: str | None = None,
    date: str | None = None,
) -> AssessmentResult:
    """Assess the session in ``trajectory`` (see the module docstring). ``rig`` (or
    ``rig_path``, loaded) gives regions and thresholds; ``out_html`` defaults to the trajectory's
    name + ``.report.html`` beside it; ``importer`` reads another tracker's file
    (:mod:`lapsight.formats.imports`). A trajectory file whose SHA-256 is already in the database is
    not stored again (``result.already_stored`` is that session; the metrics, report and summary are
    made as always) unless ``again``. ``station`` names the station storing it (default: this host,
    :func:`~lapsight.assessment.sessions.default_station`); the idempotency key of the trajectory
    and the station makes a concurrent or repeated store of the same session one session.
    ``source_key``, ``source_id``: the batch's keys of the video and rig it was tracked from (with
    the rig and the method's version; the video alone; a session stored already takes them, so the
    next batch skips it); ``date``: when the session took place (ISO 8601; default now)."""
    from lapsight.assessment.coaching import coach
    from lapsight.assessment.metrics import compute_metrics, implausible_units
    from lapsight.assessment.reference import proficiency, score, score_sessions
    from lapsight.assessment.sessions import (
        DatabaseError,
        default_station,
        file_sha256,
        learning_curve,
        locate,
        mark_source,
        open_db,
        session_key,
        sessions_by_id,
        sessions_with_sha256,
        store_session,
    )
    from lapsight.assessment.skill import load_skill_model
    from lapsight.assessment.tasks import get_task
    from lapsight.formats import read_trajectory
    from lapsight.rig import load_rig
    from lapsight.sinks.report import ReportData, write_report

    trajectory = Path(trajectory)
    profile = get_task(task)
    trainee = trainee.strip() if trainee and trainee.strip() else None
    if importer is not None:
        from lapsight.formats.imports import read_foreign

        traj = read_foreign(trajectory, importer)
    else:
        traj = read_trajectory(trajectory)
    check_assessable(traj, trajectory)
    if rig is None and rig_path is not None:
        rig = load_rig(rig_path)
    sha = file_sha256(trajectory)
    timings: dict[str, float] = {}

    start = time.perf_counter()
    metrics = compute_metrics(traj, rig, target_time_s=profile.target_time_s)
    timings["metrics"] = time.perf_counter() - start
    doubts = implausible_units(metrics, str(trajectory))
    notes: list[str] = list(doubts)
    events: list = []
    if rig is not None:
        start = time.perf_counter()
        events = replay(traj, rig, profile, progress)
        timings["feedback"] = time.perf_counter() - start
    else:
        notes.append("No rig given: no feedback events (they need the rig's regions).")

    reference = None
    model = None
    curve: list = []
    session_id = None
    already = None
    db_error = None
    db_file = locate(db_path)
    saving = trainee is not None and save
    if trainee is None:
        notes.append("No trainee given: the session is not stored and there is no learning curve.")
    if saving or db_file.exists():
        try:
            with open_db(db_file) as db:
                reference, model = load_skill_model(db, profile.name)
                if saving and not again:
                    earlier = sessions_with_sha256(db, sha)
                    already = earlier[0] if earlier else None
                if already is not None:
                    session_id = already.id
                    mark_source(db, already.id, source_key, source_id)
                    notes.append(
                        f"This trajectory file was already stored as session {already.id} "
                        f"({already.trainee}, {already.task}, {already.date_utc}): not stored "
                        "again."
                    )
                elif saving and trainee is not None:
                    where = station or default_station()
                    stored = store_session(
                        db,
                        trainee=trainee,
                        role=role,
                        task=profile.name,
                        trajectory_path=trajectory,
                        trajectory_sha256=sha,
                        metrics=metrics.flat(),
                        units=metrics.units,
                        missing=metrics.missing,
                        events=events,
                        duration_s=float(metrics.duration_s),
                        metrics_json=metrics.to_dict(),
                        rig_path=rig_path,
                        station=where,
                        idempotency_key=None if again else session_key(sha, where),
                        source_key=source_key,
                        source_id=source_id,
                        date=date,
                    )
                    session_id = stored.id
                    if not stored.created:  # the same session, stored meanwhile by a retry
                        found = sessions_by_id(db, [stored.id], current_only=False)
                        already = found[0] if found else None
                        notes.append(
                            f"This session was already stored as session {stored.id} by "
                            f"station {where}: not stored again."
                        )
                if trainee is not None:
                    curve = learning_curve(db, trainee, profile.name)
        except DatabaseError as exc:
            db_error = exc
            notes.append(f"The sessions database could not be used: {exc}")
    if trainee is not None and all(row.id != session_id for row in curve):
        # Not stored (or stored before under another name or task): the curve ends with it.
        curve.append(_now_row(metrics, trainee, role, profile.name, trajectory, sha))

    sc = score(metrics.flat(), reference, missing=metrics.missing) if reference else None
    curve_scores = score_sessions(curve, reference) if reference else []
    skill = model.score(metrics.flat()) if model is not None else None
    curve_skill = [model.score(s.metrics) for s in curve] if model is not None else []
    # Proficiency: consecutive sessions whose composite verdict is "at expert level" (a
    # withheld verdict is not one).
    prof = proficiency([s.at_expert_level is True for s in curve_skill]) if curve_skill else None
    # The history is the curve's sessions before this one (a file stored before, assessed
    # again, sits where it was stored; otherwise this session is the curve's last).
    here = next(
        (i for i, row in enumerate(curve) if session_id is not None and row.id == session_id),
        len(curve) - 1,
    )
    coaching = coach(
        metrics.flat(),
        metrics.flat_units(),
        task=profile.name,
        skill=skill,
        history=[s.metrics for s in curve[: max(here, 0)]],
        events=events,
    )

    out_html = out_html or trajectory.with_name(f"{trajectory.stem}.report.html")
    start = time.perf_counter()
    write_report(
        ReportData(
            trainee=trainee or "(anonymous)",
            role=role,
            task=profile.name,
            trajectory_path=str(trajectory),
            trajectory_sha256=sha,
            trajectory=traj,
            metrics=metrics,
            events=events,
            rig=rig,
            score=sc,
            reference=reference,
            curve=curve,
            curve_scores=curve_scores,
            skill=skill,
            curve_skill=curve_skill,
            proficiency=prof,
            notes=notes,
            coaching=coaching,
        ),
        out_html,
    )
    timings["report"] = time.perf_counter() - start
    summary = {
        "trajectory": str(trajectory),
        "trajectory_sha256": sha,
        "trainee": trainee,
        "role": role,
        "task": profile.name,
        "session_id": session_id,
        "metrics": metrics.to_dict(),
        "events": [dataclasses.asdict(e) for e in events],
        "score": None if sc is None else sc.to_dict(),
        "skill_score": None if skill is None else skill.to_dict(),
        "reference": None
        if reference is None
        else {"built_utc": reference.built_utc, "session_ids": list(reference.session_ids)},
        "proficiency": None if prof is None else prof.to_dict(),
        "already_stored": None
        if already is None
        else {"session_id": already.id, "date_utc": already.date_utc},
        "coaching": coaching.to_dict(),
    }
    return AssessmentResult(
        metrics=metrics,
        events=events,
        score=sc,
        reference=reference,
        proficiency=prof,
        session_id=session_id,
        report=out_html,
        summary=summary,
        notes=notes,
        timings_s=timings,
        db_error=db_error,
        skill=skill,
        warnings=doubts,
        already_stored=already,
        coaching=coaching,
    )
