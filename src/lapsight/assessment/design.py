"""How a learned skill score is built (:mod:`lapsight.assessment.skill`, "Design"): a typed
choice of the score's options. Apart from the score's maths so that the CLI can offer the
choices without importing it (that module's imports take seconds)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DESIGN", "DESIGN_CHOICES", "ScoreDesign"]

#: The values each of :class:`ScoreDesign`'s choices takes (the first its default); the CLI's
#: options offer the same.
DESIGN_CHOICES: dict[str, tuple[str, ...]] = {
    "threshold": ("empirical", "gaussian"),
    "k_rule": ("inner", "one_se", "average"),
    "weighting": ("uniform", "shrunken_t"),
}


@dataclass(frozen=True, slots=True)
class ScoreDesign:
    """How a learned score is built (:mod:`lapsight.assessment.skill`, "Design"; the defaults are
    the product's, the others were studied on real trials, docs/metrics.md): ``duration``
    partials the log task time out of the whole-trial totals (Eq. D); ``max_corr`` (None: off)
    keeps a metric out of the score when its within-class |r| with one already chosen exceeds
    it; ``threshold`` is ``"empirical"`` (an order statistic of the others' inner scores) or
    ``"gaussian"`` (a normal fitted to them, Eq. T); ``k_rule`` is ``"inner"`` (the K of the
    best inner leave-one-out AUC), ``"one_se"`` (the smallest K within one standard error of it)
    or ``"average"`` (the top-K weights averaged over every K, Eq. K); ``weighting`` is
    ``"uniform"`` (1/K each) or ``"shrunken_t"`` (soft-thresholded t statistics, Eq. W)."""

    duration: bool = False
    max_corr: float | None = None
    threshold: str = "empirical"
    k_rule: str = "inner"
    weighting: str = "uniform"

    def __post_init__(self) -> None:
        for name, allowed in DESIGN_CHOICES.items():
            value = getattr(self, name)
            if value not in allowed:
                *first, last = (repr(v) for v in allowed)
                raise ValueError(f"ScoreDesign.{name}: {', '.join(first)} or {last}, got {value!r}")
        if self.max_corr is not None and not 0.0 < self.max_corr <= 1.0:
            raise ValueError(f"ScoreDesign.max_corr: in (0, 1], got {self.max_corr!r}")


#: The design every learned model uses unless told otherwise.
DESIGN = ScoreDesign()
