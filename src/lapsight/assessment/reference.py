"""Expert references, scores against them, and the proficiency verdict.

**Reference.** :func:`build_reference` takes every session of a task recorded with the
``expert`` role (:func:`lapsight.assessment.sessions.expert_sessions`) and, per flat metric key
(``left.path_length_mm``), keeps the mean, the sample standard deviation (ddof = 1; 0 for a
single session) and the count of the experts' values. As FLS did to set its proficiency levels
(Fraser et al. 2003; Scott et al. 2008), outliers are trimmed first: one pass drops the values
more than :data:`TRIM_SD` standard deviations from the mean (only with 3 or more values). The
reference is stored in the database (table ``task_references``), one per task, replaced by each
build.

**Which direction is better** (:data:`BETTER`, by metric name, the part after ``left.``,
``right.`` or ``bimanual.``; the names are those of :mod:`lapsight.assessment.metrics`):

=============================================== ====== ==========================================
metric                                          better why
=============================================== ====== ==========================================
task_time_s, task_time_ratio, time_over_target_s lower FLS scores speed first
path_length_mm, path_length_total_mm,           lower  economy of motion: no wasted travel
depth_path_mm
economy_of_motion                               higher straight-line / travelled distance (1 is
                                                       ideal)
idle_time_s                                     lower  hesitation
movements                                       lower  fewer, purposeful movements
mean_acceleration_mm_s2                         lower  calmer handling
jerk_mean_squared_mm2_s6, normalised_jerk       lower  jerk is the opposite of smoothness
sparc, ldlj                                     higher both are < 0 and closer to 0 when smoother
working_area_*_mm2, working_volume_*_mm3        lower  compact work (convex hull, bounding box)
time_out_of_view_s                              lower  instruments kept in sight
region_share                                    higher the spatial criterion: each tip in its
                                                       own region
region_excursions, region_excursion_time_s,     lower  the spatial criterion's violations
region_excursion_max_s
crossings, crossed_time_s                       lower  the instruments should not cross
bimanual_dexterity                              higher correlated speed profiles of both hands
=============================================== ====== ==========================================

The others (mean and peak speed, economy of area and volume, handedness, tip distance, the
target time, the times detected and predicted by the tracker) have no better direction: they are
shown against the reference but never judged.

**Score.** For a metric with value x and an expert reference (mean m, sd s, n values), with
sign σ = +1 when higher is better and -1 when lower is better:

* z = σ · (x - m) / s, so **positive z is better** than the expert mean (None when s = 0);
* percent of expert: 100 · (x / m)^e with e = +1 when the better direction moves away from zero
  (higher-better positive metrics, lower-better negative ones) and e = -1 otherwise (e.g. path
  length: expert 800 mm, trainee 1000 mm -> 80 %; SPARC: expert -1.5, trainee -2.0 -> 75 %), so
  100 % is the expert mean and more is better; None when x or m is 0 or their signs differ,
  and for a correlation (:data:`NO_PERCENT`: no ratio scale);
* at expert level: σ · (x - m) >= -k · s, i.e. z >= -k (k = :data:`K_SD`, default 1), or, with
  s = 0 (one expert session), at or better than the expert's value.

**The old rule (FLS-style)**, kept as each metric's comparison and run beside the composite
score in ``reference evaluate``; the verdict itself is the composite skill score's
(:mod:`lapsight.assessment.skill`: on real kinematics this rule failed most experts). By this
rule a session is *at expert level* when every **key metric**
(:func:`is_key_metric`: ``bimanual.task_time_s`` and, per instrument, ``path_length_mm``,
``sparc``, ``idle_time_s`` and ``region_share``) that the reference holds is at expert level;
a key metric the reference holds but the session lacks (missing, with its reason) counts as not
at expert level. A trainee is **proficient** on a task once
:data:`N_CONSECUTIVE` (2, as FLS requires two consecutive) consecutive sessions are at expert
level (:func:`proficiency`, fed with the composite verdicts).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any, Literal, TypedDict

import numpy as np

from lapsight.assessment.sessions import (
    SessionRow,
    SessionsDB,
    expert_sessions,
    load_reference_json,
    save_reference_json,
)
from lapsight.errors import LapsightError

__all__ = [
    "BETTER",
    "KEY_BIMANUAL_METRICS",
    "KEY_METRICS",
    "K_SD",
    "NO_PERCENT",
    "N_CONSECUTIVE",
    "TRIM_SD",
    "MetricScore",
    "NoExpertSessionsError",
    "Proficiency",
    "Reference",
    "ReferenceValue",
    "Score",
    "build_reference",
    "is_key_metric",
    "load_reference",
    "metric_name",
    "proficiency",
    "reference_from",
    "score",
    "score_sessions",
]

Better = Literal["lower", "higher"]

#: Metric name -> which value is better (see the module docstring for the reasons).
BETTER: dict[str, Better] = {
    "task_time_s": "lower",
    "task_time_ratio": "lower",
    "time_over_target_s": "lower",
    "path_length_mm": "lower",
    "path_length_total_mm": "lower",
    "depth_path_mm": "lower",
    "economy_of_motion": "higher",
    "idle_time_s": "lower",
    "movements": "lower",
    "mean_acceleration_mm_s2": "lower",
    "jerk_mean_squared_mm2_s6": "lower",
    "normalised_jerk": "lower",
    "sparc": "higher",
    "ldlj": "higher",
    "working_area_hull_mm2": "lower",
    "working_area_bbox_mm2": "lower",
    "working_volume_hull_mm3": "lower",
    "working_volume_bbox_mm3": "lower",
    "time_out_of_view_s": "lower",
    "region_share": "higher",
    "region_excursions": "lower",
    "region_excursion_time_s": "lower",
    "region_excursion_max_s": "lower",
    "crossings": "lower",
    "crossed_time_s": "lower",
    "bimanual_dexterity": "higher",
}
#: Metrics without a percent of expert: a correlation has no ratio scale.
NO_PERCENT: frozenset[str] = frozenset({"bimanual_dexterity"})
#: The per-instrument metrics the verdict rests on (``left.path_length_mm``, ...).
KEY_METRICS: frozenset[str] = frozenset({"path_length_mm", "sparc", "idle_time_s", "region_share"})
#: The bimanual metrics the verdict rests on (``bimanual.task_time_s``).
KEY_BIMANUAL_METRICS: frozenset[str] = frozenset({"task_time_s"})
#: At expert level: z >= -K_SD (oriented z, positive = better).
K_SD = 1.0
#: Proficient after this many consecutive sessions at expert level (FLS: two).
N_CONSECUTIVE = 2
#: Expert values further than this many sd from the experts' mean are trimmed (FLS: 2).
TRIM_SD = 2.0

# Relative tolerance when comparing with an expert value that has no spread (s = 0).
_REL_TOL = 1e-9


class NoExpertSessionsError(LapsightError):
    """A reference was asked for a task without any expert session in the database."""

    exit_code = 1


def metric_name(key: str) -> str:
    """The metric name of a flat key: ``"left.path_length_mm"`` -> ``"path_length_mm"``."""
    return key.rsplit(".", 1)[-1]


def is_key_metric(key: str) -> bool:
    """True for the flat keys the verdict rests on: ``bimanual.`` + :data:`KEY_BIMANUAL_METRICS`
    and any instrument's :data:`KEY_METRICS` (the per-instrument task time is the bimanual one
    again, so it is not a key of its own)."""
    owner, _, name = key.rpartition(".")
    if owner == "bimanual":
        return name in KEY_BIMANUAL_METRICS
    return name in KEY_METRICS


@dataclass(frozen=True, slots=True)
class ReferenceValue:
    """The experts' figure for one flat metric key: ``mean`` and ``sd`` (sample, ddof = 1; 0 with
    one value) in ``unit``, over ``n`` values after ``trimmed`` outliers were dropped;
    ``better`` "lower", "higher" or None (not judged); ``key``: a key metric of the verdict."""

    mean: float
    sd: float
    n: int
    trimmed: int
    unit: str
    better: Better | None
    key: bool


@dataclass(frozen=True, slots=True)
class Reference:
    """The expert reference of a task: per flat metric key, a :class:`ReferenceValue`, from the
    sessions ``session_ids`` of ``experts`` (names), built at ``built_utc`` (ISO 8601)."""

    task: str
    values: dict[str, ReferenceValue]
    session_ids: tuple[int, ...]
    experts: tuple[str, ...]
    built_utc: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "task": self.task,
            "built_utc": self.built_utc,
            "session_ids": list(self.session_ids),
            "experts": list(self.experts),
            "values": {k: asdict(v) for k, v in self.values.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Reference:
        """The inverse of :meth:`to_dict`."""
        return cls(
            task=str(data["task"]),
            values={k: ReferenceValue(**v) for k, v in data["values"].items()},
            session_ids=tuple(int(i) for i in data["session_ids"]),
            experts=tuple(str(e) for e in data["experts"]),
            built_utc=str(data["built_utc"]),
        )


def _task_name(task: str) -> str:
    """The canonical name of ``task``; the tasks module's error for an unknown one."""
    from lapsight.assessment.tasks import get_task

    return get_task(task).name


def _trimmed(values: np.ndarray) -> tuple[np.ndarray, int]:
    """``values`` without those more than TRIM_SD sample sd from the mean (one pass, n >= 3)."""
    if values.size < 3:
        return values, 0
    sd = float(np.std(values, ddof=1))
    if sd == 0.0:
        return values, 0
    keep = np.abs(values - values.mean()) <= TRIM_SD * sd
    return values[keep], int(values.size - keep.sum())


def build_reference(db: SessionsDB, task: str, *, save: bool = True) -> Reference:
    """The expert reference of ``task`` from the database's expert sessions of it, stored in the
    database (replacing the previous one) unless ``save`` is False.

    Raises the tasks module's error for an unknown task and :class:`NoExpertSessionsError` when
    no expert session of the task is stored.
    """
    task = _task_name(task)
    sessions = expert_sessions(db, task)
    if not sessions:
        raise NoExpertSessionsError(
            f"{db.path}: no expert sessions of task {task!r} to build a reference from; record "
            f"some with 'lapsight assess TRAJ --task {task} --trainee NAME --role expert', then "
            f"run 'lapsight reference build --task {task}'"
        )
    reference = reference_from(
        task,
        [(s.metrics, s.units) for s in sessions],
        session_ids=tuple(s.id for s in sessions),
        experts=tuple(dict.fromkeys(s.trainee for s in sessions)),
    )
    if save:
        save_reference_json(db, task, reference.to_dict())
    return reference


def reference_from(
    task: str,
    sessions: Sequence[tuple[Mapping[str, float], Mapping[str, str]]],
    *,
    session_ids: tuple[int, ...] = (),
    experts: tuple[str, ...] = (),
) -> Reference:
    """The reference of expert sessions given as (flat metrics, units) pairs: what
    :func:`build_reference` stores, and what ``reference evaluate`` builds in each fold."""
    keys: list[str] = []
    for metrics, _ in sessions:
        keys += [k for k in metrics if k not in keys]
    values: dict[str, ReferenceValue] = {}
    for key in keys:
        found = np.array([m[key] for m, _ in sessions if key in m], dtype=np.float64)
        kept, trimmed = _trimmed(found)
        unit = next((u[key] for _, u in sessions if key in u), "")
        values[key] = ReferenceValue(
            mean=float(kept.mean()),
            sd=float(np.std(kept, ddof=1)) if kept.size > 1 else 0.0,
            n=int(kept.size),
            trimmed=trimmed,
            unit=unit,
            better=BETTER.get(metric_name(key)),
            key=is_key_metric(key),
        )
    return Reference(
        task=task,
        values=values,
        session_ids=session_ids,
        experts=experts,
        built_utc=datetime.now(UTC).isoformat(timespec="seconds"),
    )


def load_reference(db: SessionsDB, task: str) -> Reference | None:
    """The stored reference of ``task``, or None when none was built (the tasks module's error
    for an unknown task)."""
    data = load_reference_json(db, _task_name(task))
    return None if data is None else Reference.from_dict(data)


@dataclass(frozen=True, slots=True)
class MetricScore:
    """One metric against the reference.

    ``value`` the session's (None: missing, ``note`` says why); ``z`` oriented z-score (positive
    = better; None when the reference has no spread or the value is missing); ``percent`` percent
    of expert (100 = the expert mean, more = better; None where undefined); ``at_expert_level``
    None for a metric without a better direction.
    """

    key: str
    value: float | None
    unit: str
    mean: float
    sd: float
    n: int
    better: Better | None
    key_metric: bool
    z: float | None
    percent: float | None
    at_expert_level: bool | None
    note: str = ""


@dataclass(frozen=True, slots=True)
class Score:
    """A session against a task's reference: ``metrics`` per flat key (the reference's keys, in
    its order); ``at_expert_level`` the verdict; ``failing`` the key metrics that stop it, each
    with why; ``k_sd`` the k of the rule."""

    task: str
    metrics: tuple[MetricScore, ...]
    at_expert_level: bool
    failing: tuple[str, ...]
    k_sd: float

    def get(self, key: str) -> MetricScore | None:
        """The score of flat key ``key``, None if the reference does not hold it."""
        return next((m for m in self.metrics if m.key == key), None)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (keys snake_case)."""
        return {
            "task": self.task,
            "k_sd": self.k_sd,
            "at_expert_level": self.at_expert_level,
            "failing": list(self.failing),
            "metrics": {
                m.key: {k: v for k, v in asdict(m).items() if k != "key"} for m in self.metrics
            },
        }


def _percent(x: float, m: float, better: Better | None) -> float | None:
    """100 · (x / m)^e (see the module docstring); None where it means nothing."""
    if better is None or x == 0.0 or m == 0.0 or (x > 0) != (m > 0):
        return None
    away_from_zero = (better == "higher") == (m > 0)
    ratio = x / m if away_from_zero else m / x
    return 100.0 * ratio


class _OfReference(TypedDict):
    """The fields of a MetricScore that describe the reference, whatever the value."""

    key: str
    unit: str
    mean: float
    sd: float
    n: int
    better: Better | None
    key_metric: bool


def _score_one(
    key: str, value: float | None, ref: ReferenceValue, k_sd: float, why_missing: str
) -> MetricScore:
    # What the score says of the reference, whatever the value.
    of_ref: _OfReference = {
        "key": key,
        "unit": ref.unit,
        "mean": ref.mean,
        "sd": ref.sd,
        "n": ref.n,
        "better": ref.better,
        "key_metric": ref.key,
    }
    if value is None or not math.isfinite(value):
        return MetricScore(
            **of_ref,
            value=None,
            z=None,
            percent=None,
            at_expert_level=False if ref.better is not None else None,
            note=f"missing: {why_missing}",
        )
    sigma = {"higher": 1.0, "lower": -1.0, None: 1.0}[ref.better]
    diff = sigma * (value - ref.mean)
    z = diff / ref.sd if ref.sd > 0 else None
    if ref.better is None:
        at_level = None
    elif z is not None:
        at_level = z >= -k_sd
    else:
        at_level = diff >= -_REL_TOL * max(abs(ref.mean), 1.0)
    return MetricScore(
        **of_ref,
        value=float(value),
        z=z,
        percent=None
        if metric_name(key) in NO_PERCENT
        else _percent(float(value), ref.mean, ref.better),
        at_expert_level=at_level,
    )


def score(
    metrics: Mapping[str, float],
    reference: Reference,
    *,
    missing: Mapping[str, str] | None = None,
    k_sd: float = K_SD,
) -> Score:
    """Score a session's flat ``metrics`` (``left.path_length_mm`` -> value; ``missing`` flat key
    -> why it is absent) against ``reference`` by the rule of the module docstring."""
    if not (math.isfinite(k_sd) and k_sd >= 0):
        raise ValueError(f"k_sd must be a number of standard deviations >= 0, got {k_sd!r}")
    missing = missing or {}
    rows = []
    failing = []
    for key, ref in reference.values.items():
        value = metrics.get(key)
        why = missing.get(key, "not in this session")
        row = _score_one(key, value, ref, k_sd, why)
        rows.append(row)
        if ref.key and row.at_expert_level is False:
            if row.value is None:
                failing.append(f"{key}: {row.note}")
            elif row.z is not None:
                failing.append(f"{key}: z = {row.z:+.2f} < -{k_sd:g}")
            else:
                failing.append(f"{key}: worse than the expert's {ref.mean:.4g} {ref.unit}".strip())
    if not any(r.key_metric and r.better is not None for r in rows):
        failing.append(
            f"the reference holds none of the key metrics {', '.join(sorted(KEY_METRICS))}"
        )
    return Score(
        task=reference.task,
        metrics=tuple(rows),
        at_expert_level=not failing,
        failing=tuple(failing),
        k_sd=k_sd,
    )


def score_sessions(
    sessions: Sequence[SessionRow], reference: Reference, *, k_sd: float = K_SD
) -> list[Score]:
    """:func:`score` of each stored session (e.g. a learning curve), in order."""
    return [score(s.metrics, reference, missing=s.missing, k_sd=k_sd) for s in sessions]


@dataclass(frozen=True, slots=True)
class Proficiency:
    """The FLS-style proficiency of a trainee on a task.

    ``levels`` per session, oldest first: at expert level or not; ``required`` the consecutive
    sessions needed; ``streak`` the consecutive sessions at expert level ending with the latest;
    ``reached_at`` the 1-based attempt at which ``required`` consecutive were first reached
    (None: not yet). Once reached, proficiency stays (as an FLS pass does).
    """

    levels: tuple[bool, ...]
    required: int
    streak: int
    reached_at: int | None

    @property
    def proficient(self) -> bool:
        """True once ``required`` consecutive sessions were at expert level."""
        return self.reached_at is not None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "proficient": self.proficient,
            "required_consecutive": self.required,
            "streak": self.streak,
            "reached_at_session": self.reached_at,
            "at_expert_level": list(self.levels),
        }


def proficiency(levels: Sequence[bool], required: int = N_CONSECUTIVE) -> Proficiency:
    """Proficiency from the sessions' verdicts, oldest first (see :class:`Proficiency`)."""
    if required < 1:
        raise ValueError(f"required must be at least 1 session, got {required}")
    run = 0
    reached_at = None
    for i, level in enumerate(levels, start=1):
        run = run + 1 if level else 0
        if reached_at is None and run >= required:
            reached_at = i
    return Proficiency(tuple(bool(v) for v in levels), required, run, reached_at)
