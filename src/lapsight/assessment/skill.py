"""The composite skill score: one number from many metrics, with its uncertainty and the
operating point of its verdict.

Why not "every key metric within one expert sd" (:mod:`lapsight.assessment.reference`'s rule):
with several key metrics an expert fails one by chance, a metric whose assumed direction is
wrong penalises experts, and on real kinematics (docs/metrics.md, "On real hands") most experts
failed it while some of the weakest novices passed. The score below follows the nearest
shrunken centroid and diagonal discriminant family (Tibshirani et al. 2002, PNAS 99:6567;
Dudoit et al. 2002, JASA 97:77): per metric a standardised difference from the experts, a
direction and weight learned from labelled sessions where there are some, and variances pooled
and shrunk because references hold few sessions.

For a session with flat metrics x (``left.path_length_mm`` -> value), against a model:

* **feature**: f_j = log x_j for the ratio-scale metrics (:data:`LOG_SCALE`: lengths, times,
  speeds, jerks, areas; a skill difference there is a factor, not an offset), else x_j;
* **centre and scale**: c_j = the median of the reference experts' f_j;
  s_j² = (ν0·s0_j² + df·v_j) / (ν0 + df), with v_j the within-class variance pooled over the
  experts and (when labelled) the other sessions, df its degrees of freedom, and a prior s0_j
  (:data:`PRIOR_SD_LOG` on the log scale, else :data:`PRIOR_SD_REL` of the centre's size) worth
  ν0 = :data:`PRIOR_WEIGHT` sessions: never 0, sensible with three experts;
* **oriented z**: z_j = d_j·(f_j - c_j) / s_j, with d_j = +1 when higher is better;
* **score**: S = Σ_j w_j·z_j with Σ_j w_j = 1: a weighted mean of oriented z-scores, 0 at the
  experts' centre, positive better. Metric j contributes w_j·z_j; the most negative
  contributions are what to improve first;
* **uncertainty**: the sd of S over :data:`BOOTSTRAP` resamples of the reference experts
  (the centres refitted, scales and weights kept): how much the score hangs on which experts
  happened to be recorded.

**Learned** (at least :data:`MIN_CLASS` experts and as many labelled non-experts): per
candidate metric A_j = P(f_expert > f_other) (the AUC, Mann-Whitney's U / (n_E·n_O));
d_j = sign(A_j - 1/2); the K metrics with the largest |2·A_j - 1| get w_j = 1/K, with K from
:data:`K_CHOICES` chosen by the inner leave-one-out AUC over the training sessions, and the
threshold τ set on those inner scores for a specificity of at least :data:`SPECIFICITY`.
Nothing is learned from a session that is then scored with the model.

**Assumed** (experts only): d_j from :data:`lapsight.assessment.reference.BETTER`, the key
metrics, equal weights; τ at the experts' own leave-one-out scores' (1 - :data:`SENSITIVITY`)
quantile. Its specificity is unknown, and the model says so.

**At expert level**: S >= τ. The verdict is withheld (None, with the reason) with fewer than
:data:`MIN_REFERENCE` reference experts, or when the session lacks most of the weight.

**Design** (:class:`ScoreDesign`; the defaults are the above, the alternatives were measured
leave-one-out on the real needle-passing trials and did worse there, docs/metrics.md):

* Eq. D, duration: for the whole-trial totals (:data:`DURATION_BOUND`) f'_j = f_j -
  b_j·(t - t0), t the log task time, t0 the experts' median, b_j the pooled within-class slope
  of f_j on t, fitted in-fold;
* redundancy: a metric whose pooled within-class |r| with one already chosen exceeds
  ``max_corr`` is passed over;
* Eq. T, threshold: τ = μ_O + Φ⁻¹(specificity)·σ_O over the others' inner scores;
* Eq. K, K: the smallest K whose inner AUC is within one Hanley-McNeil standard error of the
  best, or w_j = (1/|K|)·Σ_K [rank_j ≤ K]/K (no K chosen);
* Eq. W, weights: w_j ∝ max(|t_j| - Δ, 0), t_j the two-sample t on the shrunk scale, Δ the
  (K+1)-th largest |t| (nearest shrunken centroids' soft threshold).

Each is fitted inside the fold, and inside each inner fold, from training sessions only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from lapsight.assessment.design import DESIGN, DESIGN_CHOICES, ScoreDesign
from lapsight.assessment.reference import (
    BETTER,
    Reference,
    build_reference,
    is_key_metric,
    metric_name,
)
from lapsight.assessment.sessions import (
    SessionsDB,
    expert_sessions,
    load_reference_json,
    save_reference_json,
)

__all__ = [
    "BOOTSTRAP",
    "DESIGN",
    "DESIGN_CHOICES",
    "DURATION_BOUND",
    "DURATION_KEY",
    "K_CHOICES",
    "LOG_SCALE",
    "MIN_CLASS",
    "MIN_REFERENCE",
    "SENSITIVITY",
    "SPECIFICITY",
    "Contribution",
    "MetricWeight",
    "OperatingPoint",
    "ScoreDesign",
    "SkillModel",
    "SkillScore",
    "auc",
    "build_skill_model",
    "candidate_keys",
    "fit_skill_model",
    "load_skill_model",
    "store_skill_model",
]

#: The verdict needs at least this many reference expert sessions.
MIN_REFERENCE = 3
#: Directions and weights are learned with at least this many sessions of each class.
MIN_CLASS = 3
#: The stated specificity of a learned operating point (non-experts called below).
SPECIFICITY = 0.85
#: The stated sensitivity of an assumed operating point (experts called at expert level).
SENSITIVITY = 0.9
#: How many metrics a learned score may combine (chosen inside each fold).
K_CHOICES: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 8)
#: The prior sd of a log-scale feature (about 25 % between experts) and its weight, sessions.
PRIOR_SD_LOG = 0.25
PRIOR_WEIGHT = 2.0
#: The prior sd of a linear feature, as a share of the size of its centre (or of 1 for a
#: share or correlation near 0).
PRIOR_SD_REL = 0.25
#: Bootstrap resamples of the reference for the score's uncertainty (seeded: reproducible).
BOOTSTRAP = 200
#: Scored only with at least this share of the model's weight present.
MIN_WEIGHT_PRESENT = 0.5
#: The session's duration, the covariate of :data:`DURATION_BOUND` metrics (seconds).
DURATION_KEY = "bimanual.task_time_s"
#: Whole-trial totals that grow with the trial's length (by name): with
#: :attr:`ScoreDesign.duration` their dependence on log task time is partialled out in-fold.
DURATION_BOUND: frozenset[str] = frozenset(
    {
        "path_length_mm",
        "path_length_total_mm",
        "depth_path_mm",
        "movements",
        "idle_time_s",
        "ldlj",
        "normalised_jerk",
    }
)


#: Ratio-scale metrics (by name): compared on the log scale.
LOG_SCALE: frozenset[str] = frozenset(
    {
        "task_time_s",
        "path_length_mm",
        "path_length_total_mm",
        "depth_path_mm",
        "mean_speed_mm_s",
        "peak_speed_mm_s",
        "mean_acceleration_mm_s2",
        "jerk_mean_squared_mm2_s6",
        "normalised_jerk",
        "working_area_hull_mm2",
        "working_area_bbox_mm2",
        "working_volume_hull_mm3",
        "working_volume_bbox_mm3",
        "tip_distance_mean_mm",
        "tip_distance_min_mm",
    }
)
# Book-keeping, not skill: the tracker's own times, the target time and what repeats another
# metric (each instrument's task time is the session's; the ratio and overrun are the task
# time again; one hand's share is one minus the other's).
_NOT_SKILL: frozenset[str] = frozenset(
    {
        "time_detected_s",
        "time_predicted_s",
        "target_time_s",
        "task_time_ratio",
        "time_over_target_s",
    }
)


def candidate_keys(keys: Sequence[str], learned: bool) -> list[str]:
    """The flat keys a score may use: for a learned score every skill metric (a hand's
    share once), for an assumed one the key metrics with a known better direction."""
    out: list[str] = []
    for key in keys:
        owner, _, name = key.rpartition(".")
        if name in _NOT_SKILL or (owner != "bimanual" and name == "task_time_s"):
            continue
        if name.startswith("handedness_"):
            if not learned or any(k.rpartition(".")[2].startswith("handedness_") for k in out):
                continue
        elif not learned and not (is_key_metric(key) and name in BETTER):
            continue
        out.append(key)
    return out


def auc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """P(a > b) + P(a = b) / 2 per column: the AUC of a against b (Mann-Whitney's U over
    n_a·n_b), for arrays of shape (n_a, J) and (n_b, J)."""
    diff = a[:, None, :] - b[None, :, :]
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(0, 1))


@dataclass(frozen=True, slots=True)
class MetricWeight:
    """One metric of a model: its flat ``key``, whether it is compared on the ``log`` scale,
    the experts' ``centre`` and the shrunk ``scale`` (of the feature), ``direction`` (+1: higher
    is better), ``weight`` (0: not used) and, when learned, the training ``auc`` (expert
    against the others, in the raw direction)."""

    key: str
    log: bool
    centre: float
    scale: float
    direction: int
    weight: float
    auc: float | None
    duration_slope: float = 0.0


@dataclass(frozen=True, slots=True)
class OperatingPoint:
    """The verdict's threshold on the score, and what it was set for: ``specificity`` and
    ``sensitivity`` on the training sessions' leave-one-out scores (None: unknown, e.g. no
    labelled non-experts); ``how`` says it in words."""

    threshold: float
    specificity: float | None
    sensitivity: float | None
    how: str


@dataclass(frozen=True, slots=True)
class Contribution:
    """One metric's part in a score: its ``value`` (raw, None: missing), oriented ``z`` and
    ``weight``; ``contribution`` = weight·z; ``note`` says why it is missing; ``typical`` the
    reference experts' centre in the value's units (exp c_j on the log scale, else c_j)."""

    key: str
    value: float | None
    z: float | None
    weight: float
    contribution: float | None
    note: str = ""
    typical: float | None = None


@dataclass(frozen=True, slots=True)
class SkillScore:
    """A session against a :class:`SkillModel`: ``score`` ± ``sd`` (None: not scored),
    ``threshold``, ``at_expert_level`` (None: withheld, ``reason`` says why), the
    ``contributions`` of every weighted metric (largest weight first) and the model's
    ``learned`` flag and ``n_experts``."""

    task: str
    score: float | None
    sd: float | None
    threshold: float | None
    at_expert_level: bool | None
    contributions: tuple[Contribution, ...]
    learned: bool
    n_experts: int
    reason: str = ""
    operating: OperatingPoint | None = None
    basis: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the score, its verdict and operating point, what it rests on, and each
        metric's part."""
        return {
            "task": self.task,
            "score": self.score,
            "sd": self.sd,
            "threshold": self.threshold,
            "at_expert_level": self.at_expert_level,
            "reason": self.reason,
            "operating_point": None if self.operating is None else asdict(self.operating),
            "reference": self.basis,
            "contributions": [asdict(c) for c in self.contributions],
            "to_improve": [c.key for c in self.to_improve()],
        }

    def to_improve(self, n: int = 3) -> list[Contribution]:
        """The ``n`` metrics that pull the score down most (negative contributions only)."""
        worst = sorted(
            (c for c in self.contributions if c.contribution is not None and c.contribution < 0),
            key=lambda c: c.contribution if c.contribution is not None else 0.0,
        )
        return worst[:n]


@dataclass(frozen=True, slots=True)
class SkillModel:
    """A fitted score (see the module docstring): its ``metrics`` (weighted ones first), the
    ``operating`` point, the reference experts' features ``expert_features`` (n_E x J, the
    metrics' order; for the bootstrap), the counts, whether directions and weights were
    ``learned``, ``withheld``: why no verdict can be given ("" when one can), and
    ``duration_centre``: the reference experts' median log task time (log s) that a metric's
    ``duration_slope`` refers its feature to (0: no metric is adjusted)."""

    task: str
    metrics: tuple[MetricWeight, ...]
    operating: OperatingPoint | None
    expert_features: tuple[tuple[float, ...], ...]
    n_experts: int
    n_others: int
    learned: bool
    withheld: str = ""
    duration_centre: float = 0.0

    def describe(self) -> str:
        """What the model rests on, in words (for reports)."""
        n = f"{self.n_experts} expert session{'s' if self.n_experts != 1 else ''}"
        if self.learned:
            return (
                f"{n} and {self.n_others} labelled non-expert sessions (directions and weights "
                "learned from them)"
            )
        return f"{n} (directions assumed: lapsight.assessment.reference.BETTER)"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; :meth:`from_dict` reads it back. The duration keys are written only when
        a metric is adjusted: a model without them reads as before."""
        metrics = [asdict(m) for m in self.metrics]
        adjusted = any(m["duration_slope"] != 0.0 for m in metrics)
        if not adjusted:
            for m in metrics:
                del m["duration_slope"]
        out: dict[str, Any] = {
            "task": self.task,
            "metrics": metrics,
            "operating": None if self.operating is None else asdict(self.operating),
            "expert_features": [list(row) for row in self.expert_features],
            "n_experts": self.n_experts,
            "n_others": self.n_others,
            "learned": self.learned,
            "withheld": self.withheld,
        }
        if adjusted:
            out["duration_centre"] = self.duration_centre
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SkillModel:
        op = data.get("operating")
        return cls(
            task=str(data["task"]),
            metrics=tuple(MetricWeight(**m) for m in data["metrics"]),
            operating=None if op is None else OperatingPoint(**op),
            expert_features=tuple(tuple(float(v) for v in row) for row in data["expert_features"]),
            n_experts=int(data["n_experts"]),
            n_others=int(data["n_others"]),
            learned=bool(data["learned"]),
            withheld=str(data.get("withheld", "")),
            duration_centre=float(data.get("duration_centre", 0.0)),
        )

    def score(self, metrics: Mapping[str, float]) -> SkillScore:
        """The score of one session's flat metrics, its uncertainty and its verdict."""
        rows: list[Contribution] = []
        feats = np.full(len(self.metrics), np.nan)
        t = _feature(metrics.get(DURATION_KEY), True)  # log task time, for Eq. D
        for j, m in enumerate(self.metrics):
            if m.weight == 0.0:
                continue
            value = metrics.get(m.key)
            f = _feature(value, m.log)
            if f is not None and m.duration_slope != 0.0 and t is not None:
                f -= m.duration_slope * (t - self.duration_centre)  # Eq. D (module docstring)
            typical = math.exp(m.centre) if m.log else m.centre
            if value is None or f is None:
                why = "missing" if value is None else f"{value!r} cannot be compared"
                rows.append(Contribution(m.key, _finite(value), None, m.weight, None, why, typical))
                continue
            feats[j] = f
            z = m.direction * (f - m.centre) / m.scale
            rows.append(Contribution(m.key, float(value), z, m.weight, m.weight * z, "", typical))
        rows.sort(key=lambda c: -c.weight)
        present = sum(c.weight for c in rows if c.z is not None)
        total = sum(c.weight for c in rows)
        if self.withheld or self.operating is None:
            return self._result(None, None, None, rows, self.withheld or "no operating point")
        tau = self.operating.threshold
        if total == 0.0:
            return self._result(None, None, tau, rows, "no metric of the model has a weight")
        if present < MIN_WEIGHT_PRESENT * total:
            lacking = ", ".join(c.key for c in rows if c.z is None)
            why = f"the session lacks most of the score's metrics: {lacking}"
            return self._result(None, None, tau, rows, why)
        s = sum(c.contribution for c in rows if c.contribution is not None) / present
        return self._result(s, self._bootstrap_sd(feats), tau, rows, "")

    def _result(
        self,
        s: float | None,
        sd: float | None,
        tau: float | None,
        rows: list[Contribution],
        reason: str,
    ) -> SkillScore:
        return SkillScore(
            task=self.task,
            score=s,
            sd=sd,
            threshold=tau,
            at_expert_level=None if s is None or tau is None else s >= tau,
            contributions=tuple(rows),
            learned=self.learned,
            n_experts=self.n_experts,
            reason=reason,
            operating=self.operating,
            basis=self.describe(),
        )

    def _bootstrap_sd(self, feats: np.ndarray) -> float:
        """The score's sd over resamples of the reference experts: the centres refitted, the
        scales and weights kept."""
        E = np.asarray(self.expert_features, np.float64)
        use = np.array([m.weight > 0 for m in self.metrics]) & np.isfinite(feats)
        if E.shape[0] < 2 or not use.any():
            return 0.0
        w = np.array([m.weight for m in self.metrics])[use]
        d = np.array([m.direction for m in self.metrics])[use]
        scale = np.array([m.scale for m in self.metrics])[use]
        rng = np.random.default_rng(0)
        idx = rng.integers(0, E.shape[0], size=(BOOTSTRAP, E.shape[0]))
        centres = np.median(E[:, use][idx], axis=1)  # (BOOTSTRAP, J)
        scores = (w * d * (feats[use] - centres) / scale).sum(axis=1) / w.sum()
        return float(np.std(scores, ddof=1))


def _finite(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _feature(value: float | None, log: bool) -> float | None:
    """f(x): log x for a log-scale metric (None unless x > 0), else x; None if not finite."""
    if value is None or not math.isfinite(value):
        return None
    if log:
        return math.log(value) if value > 0 else None
    return float(value)


def _shrunk_scale(
    experts: np.ndarray, others: np.ndarray | None, centre: np.ndarray, log: np.ndarray
) -> np.ndarray:
    """s_j: the within-class variance pooled over the classes given, shrunk toward the prior
    (module docstring); never 0."""
    ss = ((experts - experts.mean(axis=0)) ** 2).sum(axis=0)
    df = experts.shape[0] - 1
    if others is not None and others.shape[0] > 1:
        ss = ss + ((others - others.mean(axis=0)) ** 2).sum(axis=0)
        df += others.shape[0] - 1
    prior = np.where(log, PRIOR_SD_LOG, PRIOR_SD_REL * np.maximum(np.abs(centre), 1e-3))
    prior = np.where(log | (np.abs(centre) > 1e-3), prior, PRIOR_SD_REL)
    return np.sqrt((PRIOR_WEIGHT * prior**2 + ss) / (PRIOR_WEIGHT + df))


@dataclass(frozen=True, slots=True)
class _Fit:
    """What a fold learns from its training rows: per metric the experts' ``centre``, the
    shrunk ``scale`` and the ``auc`` (of the duration-adjusted features), the duration
    ``slope`` b_j (0: not adjusted) about the experts' median log task time ``t0``, and the
    pooled within-class correlation ``corr`` (J x J)."""

    centre: np.ndarray
    scale: np.ndarray
    auc: np.ndarray
    slope: np.ndarray
    t0: float
    corr: np.ndarray
    t: np.ndarray


def _within(groups: Sequence[np.ndarray]) -> np.ndarray:
    """The deviations of each group's rows from their group's mean, stacked."""
    return np.concatenate([g - g.mean(axis=0) for g in groups if g.shape[0] > 0])


def _stats(
    E: np.ndarray,
    N: np.ndarray | None,
    log: np.ndarray,
    tE: np.ndarray,
    tN: np.ndarray | None,
    adjust: np.ndarray,
) -> _Fit:
    """A fold's fit from its experts E (n_E x J), others N and their log task times.

    Eq. D, the duration adjustment of the columns in ``adjust``: the pooled within-class slope
    b_j = Σ_c Σ_i (t_i - t̄_c)(f_ij - f̄_cj) / Σ_c Σ_i (t_i - t̄_c)² (within class, so that a
    skill difference in duration is not taken for a duration effect), and
    f'_ij = f_ij - b_j·(t_i - t0) with t0 the experts' median log task time."""
    J = E.shape[1]
    groups_t = [tE] + ([tN] if N is not None and tN is not None else [])
    groups_f = [E] + ([N] if N is not None else [])
    t0 = float(np.median(tE)) if adjust.any() else 0.0
    slope = np.zeros(J)
    if adjust.any():
        dt = _within([t[:, None] for t in groups_t])[:, 0]
        sxx = float(dt @ dt)
        if sxx > 0.0:
            slope = np.where(adjust, dt @ _within(groups_f) / sxx, 0.0)
        E = E - np.outer(tE - t0, slope)
        if N is not None and tN is not None:
            N = N - np.outer(tN - t0, slope)
    centre = np.median(E, axis=0)
    a = auc(E, N) if N is not None else np.full(J, np.nan)
    D = _within([E] + ([N] if N is not None else []))
    C = D.T @ D
    sd = np.sqrt(np.maximum(np.diag(C), 1e-300))
    scale = _shrunk_scale(E, N, centre, log)
    # The two-sample t of each metric on the shrunk pooled scale (Tibshirani et al. 2002, Eq. 1)
    if N is not None and N.shape[0] > 0:
        t = (E.mean(axis=0) - N.mean(axis=0)) / (scale * math.sqrt(1 / E.shape[0] + 1 / N.shape[0]))
    else:
        t = np.full(J, np.nan)
    return _Fit(centre, scale, a, slope, t0, C / np.outer(sd, sd), t)


def _redundant(j: int, chosen: list[int], corr: np.ndarray | None, max_corr: float | None) -> bool:
    """Whether metric j's |r| with one already chosen exceeds ``max_corr`` (None: never)."""
    if not chosen or corr is None or max_corr is None:
        return False
    return float(np.abs(corr[j, chosen]).max()) > max_corr


def _learned_weights(
    a: np.ndarray, k: int, corr: np.ndarray | None = None, max_corr: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Directions and weights from the training AUCs: the k most separating metrics, 1/k each
    (ties: the first in the metrics' order); with ``max_corr``, a metric whose |r| with one
    already chosen exceeds it is passed over (it would count the same signal twice)."""
    sep = np.abs(2.0 * a - 1.0)
    chosen: list[int] = []
    for j in map(int, np.argsort(-sep, kind="stable")):
        if len(chosen) == k or sep[j] <= 0:
            break
        if _redundant(j, chosen, corr, max_corr):
            continue
        chosen.append(j)
    w = np.zeros(a.size)
    if chosen:
        w[chosen] = 1.0 / len(chosen)
    return np.where(a >= 0.5, 1, -1), w


def _weights(fit: _Fit, k: int, design: ScoreDesign) -> tuple[np.ndarray, np.ndarray]:
    """Directions and weights of a fold: top-k (:func:`_learned_weights`), or with k = 0 their
    average over every K of :data:`K_CHOICES` (Eq. K: w_j = (1/|K|)·Σ_K [rank_j ≤ K]/K, a
    weight that falls with the metric's rank; no K is chosen)."""
    if design.weighting == "shrunken_t" and k:
        # Eq. W, soft threshold at the (k+1)-th largest |t| (Tibshirani et al. 2002, Eq. 5):
        # w_j ∝ max(|t_j| - Δ, 0), d_j = sign t_j; k metrics survive.
        a = np.abs(fit.t)
        delta = np.sort(a)[::-1][k] if k < a.size else 0.0
        w = np.maximum(a - delta, 0.0)
        return np.where(fit.t >= 0, 1, -1), w / w.sum() if w.sum() > 0 else w
    if k:
        return _learned_weights(fit.auc, k, fit.corr, design.max_corr)
    ws = [_learned_weights(fit.auc, kk, fit.corr, design.max_corr) for kk in K_CHOICES]
    return ws[0][0], np.mean([w for _, w in ws], axis=0)


def _scores(F: np.ndarray, t: np.ndarray, fit: _Fit, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """S of each row of F with log task times t (Eq. D; rows with a missing weighted feature:
    their present weight; a missing task time: no adjustment)."""
    dt = np.where(np.isfinite(t), t - fit.t0, 0.0)
    z = d * (F - np.outer(dt, fit.slope) - fit.centre) / fit.scale
    present = np.where(np.isfinite(z), w, 0.0)
    return np.nansum(np.where(np.isfinite(z), z, 0.0) * w, axis=1) / np.maximum(
        present.sum(axis=1), 1e-12
    )


def _features(sessions: Sequence[Mapping[str, float]], keys: Sequence[str]) -> np.ndarray:
    log = [metric_name(k) in LOG_SCALE for k in keys]
    F = np.full((len(sessions), len(keys)), np.nan)
    for i, s in enumerate(sessions):
        for j, k in enumerate(keys):
            f = _feature(s.get(k), log[j])
            if f is not None:
                F[i, j] = f
    return F


def _threshold_for_specificity(s_expert: np.ndarray, s_other: np.ndarray, spec: float) -> float:
    """A threshold at which at least ``spec`` of the others score below it: halfway between the
    highest other that must fail and the lowest expert above it (the most room on both
    sides)."""
    allowed = math.floor((1.0 - spec) * s_other.size + 1e-9)  # others that may pass
    ranked = np.sort(s_other)[::-1]
    if allowed >= ranked.size:  # every other may pass: below every score (finite, for JSON)
        return float(min(s_expert.min(), s_other.min()) - 1.0)
    bar = ranked[allowed]  # the highest other that must fail
    above = s_expert[s_expert > bar]
    return float((bar + above.min()) / 2.0) if above.size else float(bar + 1e-9)


def _gaussian_threshold(s_other: np.ndarray, spec: float) -> float:
    """Eq. T: τ = μ_O + Φ⁻¹(spec)·σ_O, the others' inner scores taken as normal (mean μ_O, sd
    σ_O with n - 1): with 6-7 others an order statistic is their maximum or next, and jumps with
    one session; a fitted normal moves smoothly (spec capped at 0.999: Φ⁻¹(1) is infinite)."""
    z = NormalDist().inv_cdf(min(spec, 0.999))
    return float(s_other.mean() + z * s_other.std(ddof=1))


def fit_skill_model(
    experts: Sequence[Mapping[str, float]],
    others: Sequence[Mapping[str, float]] = (),
    *,
    task: str,
    specificity: float = SPECIFICITY,
    sensitivity: float = SENSITIVITY,
    design: ScoreDesign = DESIGN,
) -> SkillModel:
    """The score's model from the reference experts' flat metrics and, when there are at
    least :data:`MIN_CLASS` of each, labelled non-experts' (their directions and weights are
    then learned, the way ``design`` says; see the module docstring)."""
    learned = len(experts) >= MIN_CLASS and len(others) >= MIN_CLASS
    keys = sorted({k for s in experts for k in s})
    keys = candidate_keys(keys, learned)
    group = list(experts) + (list(others) if learned else [])
    F = _features(group, keys)
    keep = np.isfinite(F).all(axis=0)  # a metric every session has (the data are complete)
    keys = [k for k, ok in zip(keys, keep, strict=True) if ok]
    F = F[:, keep]
    log = np.array([metric_name(k) in LOG_SCALE for k in keys], bool)
    T = _features(group, [DURATION_KEY])[:, 0]  # log task time (NaN: missing)
    adjust = np.array(
        [learned and design.duration and metric_name(k) in DURATION_BOUND for k in keys], bool
    )
    if not np.isfinite(T).all():
        adjust[:] = False
    nE = len(experts)
    E, N = F[:nE], (F[nE:] if learned else None)
    tE, tN = T[:nE], (T[nE:] if learned else None)
    withheld = ""
    if nE < MIN_REFERENCE:
        withheld = (
            f"the reference has {nE} expert session{'s' if nE != 1 else ''}; the verdict needs "
            f"at least {MIN_REFERENCE}: record more expert sessions of this task"
        )
    if not keys:
        withheld = withheld or "the reference's sessions share no metric the score can use"
    if not keys or nE == 0:
        return SkillModel(task, (), None, (), nE, len(others), learned, withheld)
    fit = _stats(E, N, log, tE, tN, adjust)
    operating: OperatingPoint | None = None
    if learned:
        assert N is not None and tN is not None
        k, inner_e, inner_o = _choose_k(E, N, log, tE, tN, adjust, design)
        d, w = _weights(fit, k, design)
        if w.sum() == 0.0:
            withheld = withheld or (
                "no metric separates the reference's experts from the labelled non-experts"
            )
        gaussian = design.threshold == "gaussian" and inner_o.size >= 2
        if gaussian:
            tau = _gaussian_threshold(inner_o, specificity)
        else:
            tau = _threshold_for_specificity(inner_e, inner_o, specificity)
        operating = OperatingPoint(
            threshold=tau,
            specificity=float((inner_o < tau).mean()),
            sensitivity=float((inner_e >= tau).mean()),
            how=(
                f"set for a specificity of at least {specificity:.0%} on the training sessions' "
                f"leave-one-out scores ({N.shape[0]} non-experts, {nE} experts"
                + ("; a normal fitted to the non-experts' scores" if gaussian else "")
                + (
                    f"); {k} metrics chosen the same way"
                    if k
                    else f"); weights averaged over the top {', '.join(map(str, K_CHOICES))}"
                )
            ),
        )
    else:
        d = np.array([1 if BETTER.get(metric_name(k)) == "higher" else -1 for k in keys])
        w = np.full(len(keys), 1.0 / len(keys))
        if nE >= MIN_REFERENCE:
            loo = np.array(
                [
                    _scores(
                        E[i : i + 1],
                        tE[i : i + 1],
                        _stats(np.delete(E, i, 0), None, log, np.delete(tE, i), None, adjust),
                        d,
                        w,
                    )[0]
                    for i in range(nE)
                ]
            )
            tau = float(np.quantile(loo, 1.0 - sensitivity))
            operating = OperatingPoint(
                threshold=tau,
                specificity=None,
                sensitivity=float((loo >= tau).mean()),
                how=(
                    f"set for a sensitivity of {sensitivity:.0%} on the {nE} experts' "
                    "leave-one-out scores; specificity unknown (no labelled non-expert "
                    "sessions: 'lapsight reference evaluate' measures it)"
                ),
            )
    metrics = tuple(
        MetricWeight(
            key=k,
            log=bool(log[j]),
            centre=float(fit.centre[j]),
            scale=float(fit.scale[j]),
            direction=int(d[j]),
            weight=float(w[j]),
            auc=float(fit.auc[j]) if learned else None,
            duration_slope=float(fit.slope[j]),
        )
        for j, k in enumerate(keys)
    )
    metrics = tuple(sorted(metrics, key=lambda m: -m.weight))
    order = [keys.index(m.key) for m in metrics]
    E_adj = E - np.outer(tE - fit.t0, fit.slope) if adjust.any() else E
    return SkillModel(
        task=task,
        metrics=metrics,
        operating=operating,
        expert_features=tuple(tuple(float(v) for v in row[order]) for row in E_adj),
        n_experts=nE,
        n_others=len(others),
        learned=learned,
        withheld=withheld,
        duration_centre=fit.t0,
    )


def _choose_k(
    E: np.ndarray,
    N: np.ndarray,
    log: np.ndarray,
    tE: np.ndarray,
    tN: np.ndarray,
    adjust: np.ndarray,
    design: ScoreDesign,
) -> tuple[int, np.ndarray, np.ndarray]:
    """K by the inner leave-one-out AUC over the training sessions (ties: the smaller K), and
    the inner scores of the experts and the others at that K. Each inner fold refits
    everything (centres, scales, AUCs, duration slopes, correlations) without its session."""
    F = np.concatenate([E, N])
    t = np.concatenate([tE, tN])
    nE = E.shape[0]
    best: tuple[float, int, np.ndarray] | None = None
    ks = (0,) if design.k_rule == "average" else K_CHOICES
    inner = {k: np.empty(F.shape[0]) for k in ks}
    for i in range(F.shape[0]):
        rest, t_rest = np.delete(F, i, 0), np.delete(t, i)
        e_n = nE - 1 if i < nE else nE
        fit = _stats(rest[:e_n], rest[e_n:], log, t_rest[:e_n], t_rest[e_n:], adjust)
        for k in ks:
            d, w = _weights(fit, k, design)
            inner[k][i] = _scores(F[i : i + 1], t[i : i + 1], fit, d, w)[0]
    aucs = {k: float(auc(inner[k][:nE, None], inner[k][nE:, None])[0]) for k in ks}
    for k in ks:
        if best is None or aucs[k] > best[0] + 1e-12:
            best = (aucs[k], k, inner[k])
    assert best is not None
    if design.k_rule == "one_se":  # the smallest K within one standard error of the best
        floor = best[0] - _auc_se(best[0], nE, N.shape[0])
        k0 = min(k for k in ks if aucs[k] >= floor - 1e-12)
        best = (aucs[k0], k0, inner[k0])
    _, k, s = best
    return k, s[:nE], s[nE:]


def _auc_se(A: float, n1: int, n2: int) -> float:
    """Hanley & McNeil (1982), Eq. 2: SE(A)² = [A(1-A) + (n1-1)(Q1-A²) + (n2-1)(Q2-A²)] /
    (n1·n2), with Q1 = A/(2-A) and Q2 = 2A²/(1+A)."""
    q1, q2 = A / (2.0 - A), 2.0 * A * A / (1.0 + A)
    v = (A * (1 - A) + (n1 - 1) * (q1 - A * A) + (n2 - 1) * (q2 - A * A)) / (n1 * n2)
    return math.sqrt(max(v, 0.0))


def build_skill_model(
    db: SessionsDB, task: str, *, save: bool = True
) -> tuple[Reference, SkillModel]:
    """The task's reference (:func:`lapsight.assessment.reference.build_reference`) and its
    score's model from the database's expert sessions of it, stored together (replacing the
    previous ones) unless ``save`` is False. The database holds no labelled non-experts, so
    the model's directions are assumed (module docstring)."""
    reference = build_reference(db, task, save=False)
    experts = expert_sessions(db, reference.task)
    model = fit_skill_model([s.metrics for s in experts], task=reference.task)
    if save:
        save_reference_json(
            db, reference.task, {**reference.to_dict(), "skill_model": model.to_dict()}
        )
    return reference, model


def store_skill_model(
    db: SessionsDB,
    task: str,
    experts: Sequence[tuple[str, Mapping[str, float], Mapping[str, str]]],
    others: Sequence[Mapping[str, float]] = (),
) -> tuple[Reference, SkillModel]:
    """The task's reference and score's model from sessions outside the database (a folder of
    expert trajectories, labelled sessions): ``experts`` as (name, flat metrics, units), and
    labelled non-experts' metrics for a learned model; stored as the task's reference."""
    from lapsight.assessment.reference import reference_from
    from lapsight.assessment.tasks import get_task

    name = get_task(task).name
    reference = reference_from(
        name, [(m, u) for _, m, u in experts], experts=tuple(n for n, _, _ in experts)
    )
    model = fit_skill_model([m for _, m, _ in experts], others, task=name)
    save_reference_json(db, name, {**reference.to_dict(), "skill_model": model.to_dict()})
    return reference, model


def load_skill_model(db: SessionsDB, task: str) -> tuple[Reference | None, SkillModel | None]:
    """The stored reference of ``task`` and its score's model (both None when none was built;
    a reference stored before the score existed gets its model fitted from the database's
    expert sessions)."""
    from lapsight.assessment.tasks import get_task

    name = get_task(task).name
    data = load_reference_json(db, name)
    if data is None:
        return None, None
    reference = Reference.from_dict(data)
    stored = data.get("skill_model")
    if isinstance(stored, dict):
        return reference, SkillModel.from_dict(stored)
    experts = expert_sessions(db, name)
    return reference, fit_skill_model([s.metrics for s in experts], task=name)
