"""Leave-one-out validation of the skill verdict on labelled sessions (``lapsight reference
evaluate``).

Each session is held out in turn. The model of :mod:`lapsight.assessment.skill` is fitted on
the others (the experts as the reference; the novices as the labelled non-experts its
directions, weights and threshold are learned from; intermediates are neither class, so they
train nothing), and the held-out session is scored with it. The old rule
(:func:`lapsight.assessment.reference.score`: every key metric within one expert sd) is run on
the same folds, its reference built from the same training experts.

Figures, over the held-out scores: the AUC of expert against novice; sensitivity (experts at
expert level), specificity (novices not) and their mean, the balanced accuracy, at each fold's
own operating point; Spearman's rho of the score against the rating column where there is one
(every session with a rating, intermediates included); and, per metric, its AUC and rho over
all the sessions (descriptive: a metric's separation, not a validated figure).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.stats import spearmanr

from lapsight.assessment.reference import BETTER, metric_name, reference_from, score
from lapsight.assessment.skill import (
    DESIGN,
    SPECIFICITY,
    ScoreDesign,
    SkillScore,
    auc,
    fit_skill_model,
)

if TYPE_CHECKING:
    from lapsight.formats.imports import ImportSpec

__all__ = [
    "Evaluation",
    "Fold",
    "LabelledSession",
    "MetricSeparation",
    "labelled_sessions",
    "leave_one_out",
]


@dataclass(frozen=True, slots=True)
class LabelledSession:
    """A session's ``name``, ``skill`` label, ``rating`` (e.g. GRS; None: not rated) and flat
    ``metrics`` with their ``units`` and the ``missing`` ones' reasons."""

    name: str
    skill: str
    rating: float | None
    metrics: Mapping[str, float]
    units: Mapping[str, str]
    missing: Mapping[str, str]


@dataclass(frozen=True, slots=True)
class Fold:
    """One held-out session: its label and rating, the new score (``result``) and the old
    rule's verdict with what failed it."""

    name: str
    skill: str
    rating: float | None
    result: SkillScore
    old_at_expert_level: bool
    old_failing: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class MetricSeparation:
    """One metric over every labelled session: ``auc`` = P(expert > novice), ``rho`` against
    the rating (None: no ratings), the direction the old rule assumes (``better``) and whether
    the data agree with it (``agrees``: None when it assumes none or the AUC is 0.5)."""

    key: str
    auc: float
    rho: float | None
    better: str | None
    agrees: bool | None


@dataclass(frozen=True, slots=True)
class Rates:
    """A verdict's rates over the held-out experts and novices."""

    sensitivity: float | None
    specificity: float | None

    @property
    def balanced_accuracy(self) -> float | None:
        if self.sensitivity is None or self.specificity is None:
            return None
        return (self.sensitivity + self.specificity) / 2.0


@dataclass(frozen=True, slots=True)
class Evaluation:
    """The leave-one-out result (module docstring): the folds, the class counts ``n``, the new
    score's ``auc``, its ``rates`` and rho, the old rule's ``old_rates``, the stated
    ``specificity_target``, the per-metric separation and the score's ``design``."""

    task: str
    folds: tuple[Fold, ...]
    n: dict[str, int]
    auc: float | None
    rates: Rates
    spearman_rho: float | None
    old_rates: Rates
    specificity_target: float
    metrics: tuple[MetricSeparation, ...]
    design: ScoreDesign = DESIGN

    def failing(self) -> list[Fold]:
        """The folds the new verdict gets wrong: experts below, novices at expert level (and
        withheld verdicts of either)."""
        return [
            f
            for f in self.folds
            if (f.skill == "expert" and f.result.at_expert_level is not True)
            or (f.skill == "novice" and f.result.at_expert_level is not False)
        ]

    def intermediates(self) -> tuple[int, int]:
        """How many intermediates the verdict calls at expert level, of how many (neither
        class: reported apart)."""
        mid = [f for f in self.folds if f.skill == "intermediate"]
        return sum(f.result.at_expert_level is True for f in mid), len(mid)

    def to_json(self) -> dict[str, object]:
        """JSON-ready: the figures at the top (``auc``, ``balanced_accuracy``, ``sensitivity``,
        ``specificity``, ``spearman_rho``, ``n``), then the folds and the metric table."""
        return {
            "task": self.task,
            "auc": self.auc,
            "balanced_accuracy": self.rates.balanced_accuracy,
            "sensitivity": self.rates.sensitivity,
            "specificity": self.rates.specificity,
            "spearman_rho": self.spearman_rho,
            "n": dict(self.n),
            "specificity_target": self.specificity_target,
            "design": asdict(self.design),
            "old_rule": {
                "balanced_accuracy": self.old_rates.balanced_accuracy,
                "sensitivity": self.old_rates.sensitivity,
                "specificity": self.old_rates.specificity,
            },
            "failing_folds": [f.name for f in self.failing()],
            "intermediates_at_expert_level": self.intermediates()[0],
            "folds": [
                {
                    "session": f.name,
                    "skill": f.skill,
                    "rating": f.rating,
                    "score": f.result.score,
                    "score_sd": f.result.sd,
                    "threshold": f.result.threshold,
                    "at_expert_level": f.result.at_expert_level,
                    "reason": f.result.reason,
                    "metrics_used": [c.key for c in f.result.contributions],
                    "old_rule_at_expert_level": f.old_at_expert_level,
                    "old_rule_failing": list(f.old_failing),
                }
                for f in self.folds
            ],
            "metrics": [
                {
                    "key": m.key,
                    "auc": m.auc,
                    "spearman_rho": m.rho,
                    "assumed_better": m.better,
                    "data_agree": m.agrees,
                }
                for m in self.metrics
            ],
        }


def session_of(
    path: Path,
    skill: str,
    rating: float | None,
    target_time_s: float | None,
    importer: ImportSpec | None = None,
) -> LabelledSession:
    """One trajectory's metrics as a labelled session (``importer``: another tracker's file).
    Raises the reader's FormatError or the metrics' AssessmentError."""
    from lapsight.assessment.metrics import compute_metrics
    from lapsight.formats.imports import read_foreign

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sorted rows: the metrics are still right
        source = read_foreign(path, importer) if importer is not None else path
        report = compute_metrics(source, target_time_s=target_time_s)
    owners = [*report.instruments.items(), ("bimanual", report.bimanual)]
    return LabelledSession(
        name=path.stem,
        skill=skill,
        rating=rating,
        metrics=report.flat(),
        units={f"{o}.{k}": report.units.get(k, "") for o, vals in owners for k in vals},
        missing=dict(report.missing),
    )


def labelled_sessions(
    labels_path: str | os.PathLike[str],
    task: str,
    progress: Callable[[int, int], None] | None = None,
    importer: ImportSpec | None = None,
) -> tuple[list[LabelledSession], list[str]]:
    """The metrics of every session a labels CSV names (:mod:`lapsight.formats.labels`), with
    the task's target time, and the sessions that could not be read, each with why (the others
    are kept). Raises FormatError for a labels file that cannot be used."""
    from lapsight.assessment.tasks import get_task
    from lapsight.errors import LapsightError
    from lapsight.formats.labels import read_labels

    target = get_task(task).target_time_s
    labels = read_labels(labels_path)
    sessions: list[LabelledSession] = []
    skipped: list[str] = []
    for i, label in enumerate(labels):
        try:
            sessions.append(session_of(label.path, label.skill, label.score, target, importer))
        except (LapsightError, OSError) as exc:
            skipped.append(f"{labels_path}:{label.line}: {label.path}: {exc}")
        if progress is not None:
            progress(i + 1, len(labels))
    return sessions, skipped


def folder_sessions(
    folder: Path,
    task: str,
    progress: Callable[[int, int], None] | None = None,
    importer: ImportSpec | None = None,
) -> tuple[list[LabelledSession], list[str]]:
    """Every trajectory in ``folder`` (``*.csv``, or every file with an importer) as an expert
    session, and those that could not be read, each with why."""
    from lapsight.assessment.tasks import get_task
    from lapsight.errors import FormatError, LapsightError

    if not folder.is_dir():
        raise FormatError(f"{folder}: not a folder of expert trajectories")
    files = sorted(p for p in folder.iterdir() if p.is_file() and (importer or p.suffix == ".csv"))
    if not files:
        raise FormatError(f"{folder}: no trajectory files (*.csv) in it")
    target = get_task(task).target_time_s
    sessions: list[LabelledSession] = []
    skipped: list[str] = []
    for i, path in enumerate(files):
        try:
            sessions.append(session_of(path, "expert", None, target, importer))
        except (LapsightError, OSError) as exc:
            skipped.append(f"{path}: {exc}")
        if progress is not None:
            progress(i + 1, len(files))
    return sessions, skipped


def _rates(folds: Sequence[Fold], verdict: Callable[[Fold], bool | None]) -> Rates:
    e = [verdict(f) is True for f in folds if f.skill == "expert"]
    n = [verdict(f) is False for f in folds if f.skill == "novice"]
    return Rates(float(np.mean(e)) if e else None, float(np.mean(n)) if n else None)


def _rho(x: Sequence[float], y: Sequence[float]) -> float | None:
    if len(x) < 3 or len(set(x)) < 2 or len(set(y)) < 2:
        return None
    value = float(spearmanr(x, y).statistic)
    return value if math.isfinite(value) else None


def metric_separation(sessions: Sequence[LabelledSession]) -> tuple[MetricSeparation, ...]:
    """Every metric's AUC (expert against novice) and rho against the rating, over all the
    sessions that have it."""
    keys = sorted({k for s in sessions for k in s.metrics})
    out = []
    for key in keys:
        e = np.array([s.metrics[key] for s in sessions if s.skill == "expert" and key in s.metrics])
        n = np.array([s.metrics[key] for s in sessions if s.skill == "novice" and key in s.metrics])
        if e.size == 0 or n.size == 0:
            continue
        a = float(auc(e[:, None], n[:, None])[0])
        rated = [
            (s.metrics[key], s.rating)
            for s in sessions
            if key in s.metrics and s.rating is not None
        ]
        rho = _rho([r[0] for r in rated], [r[1] for r in rated]) if rated else None
        better = BETTER.get(metric_name(key))
        agrees = None if better is None or a == 0.5 else (a > 0.5) == (better == "higher")
        out.append(MetricSeparation(key, a, rho, better, agrees))
    return tuple(out)


def leave_one_out(
    sessions: Sequence[LabelledSession],
    task: str,
    *,
    specificity: float = SPECIFICITY,
    progress: Callable[[int, int], None] | None = None,
    design: ScoreDesign = DESIGN,
) -> Evaluation:
    """Hold out each session in turn (module docstring)."""
    folds: list[Fold] = []
    for i, held in enumerate(sessions):
        train = [s for j, s in enumerate(sessions) if j != i and s.skill != "intermediate"]
        experts = [s for s in train if s.skill == "expert"]
        novices = [s for s in train if s.skill == "novice"]
        model = fit_skill_model(
            [s.metrics for s in experts],
            [s.metrics for s in novices],
            task=task,
            specificity=specificity,
            design=design,
        )
        result = model.score(held.metrics)
        old_ok = False
        old_failing: tuple[str, ...] = ("no expert session to build the old rule's reference",)
        if experts:
            ref = reference_from(task, [(s.metrics, s.units) for s in experts])
            old = score(held.metrics, ref, missing=held.missing)
            old_ok, old_failing = old.at_expert_level, old.failing
        folds.append(Fold(held.name, held.skill, held.rating, result, old_ok, old_failing))
        if progress is not None:
            progress(i + 1, len(sessions))
    scores_e = [f.result.score for f in folds if f.skill == "expert" and f.result.score is not None]
    scores_n = [f.result.score for f in folds if f.skill == "novice" and f.result.score is not None]
    a = (
        float(auc(np.array(scores_e)[:, None], np.array(scores_n)[:, None])[0])
        if scores_e and scores_n
        else None
    )
    rated = [
        (f.result.score, f.rating)
        for f in folds
        if f.result.score is not None and f.rating is not None
    ]
    return Evaluation(
        task=task,
        folds=tuple(folds),
        n={k: sum(s.skill == k for s in sessions) for k in ("expert", "intermediate", "novice")},
        auc=a,
        rates=_rates(folds, lambda f: f.result.at_expert_level),
        spearman_rho=_rho([r[0] for r in rated], [r[1] for r in rated]),
        old_rates=_rates(folds, lambda f: f.old_at_expert_level),
        specificity_target=specificity,
        metrics=metric_separation(sessions),
        design=design,
    )
