"""``lapsight bench assess``: the online assessor's cost per frame and the metrics' agreement
between tracked and true tips, in one table.

* Cost: :func:`measure_cost`, a synthetic stream of two tips with
  excursions, fast moves, occlusions and crossings, timed per ``update`` call (median, p99);
  target <= 0.05 ms per frame for two instruments. Baseline in the same run: the cost of one
  ``compute_metrics`` over the whole recording, divided by its frames (what recomputing the
  offline metrics would cost per frame, if done once at the end).
* Agreement: the synthetic box-edges (all four boxes, both hands) and suturing sessions at
  1920x1080, JPEG 85, tracked with ``lapsight track``'s defaults, their metrics against the
  truth's (:func:`lapsight.assessment.agreement.agreement`): path length within 3 %, SPARC and
  LDLJ within 5 %. Baseline in the same run: the truth blanked where the tip is out of the
  camera's view (:func:`lapsight.assessment.agreement.truth_in_view`, what a perfect camera
  tracker gives) against the whole truth, with the default bridge and with a 1 s one (why the
  default is 2 s: docs/metrics.md#input-and-gaps).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lapsight.bench.results import Summary
from lapsight.bench.stats import machine
from lapsight.bench.track import ensure_session

TARGET_MS = 0.05
# The metrics the agreement judges against a target (its AGREEMENT_TARGETS), the table's rows.
KEYS = ("path_length_mm", "sparc", "ldlj")


@dataclass(frozen=True, slots=True)
class OnlineCost:
    """The online assessor's time per ``update`` call, with what it was measured on.

    Its JSON is flat, as the benchmark has always written it: the summary's ``median_ms``, ...,
    ``n`` beside ``instruments``, ``events`` and ``target_ms``."""

    per_frame: Summary  # ms per update call
    instruments: int
    events: int  # raised over the whole stream (so every rule ran)
    target_ms: float

    def to_json(self) -> dict[str, Any]:
        return {
            **self.per_frame.to_json(),
            "instruments": self.instruments,
            "events": self.events,
            "target_ms": self.target_ms,
        }


@dataclass(frozen=True, slots=True)
class MetricAgreement:
    """One judged metric, tracked against the truth (a row of the agreement's ``metrics``)."""

    tracked: float | None  # None when not finite
    truth: float | None
    difference: float | None
    relative_difference: float | None  # None when the truth is 0
    target: float  # the largest relative difference allowed
    within_target: bool | None  # None when there is no relative difference to judge

    @classmethod
    def of(cls, row: Mapping[str, Any]) -> MetricAgreement:
        """From the agreement's row of a judged metric (one of :data:`KEYS`)."""
        return cls(
            tracked=row["tracked"],
            truth=row["truth"],
            difference=row["difference"],
            relative_difference=row["relative_difference"],
            target=row["target"],
            within_target=row["within_target"],
        )


def _judged(report: Mapping[str, Any]) -> dict[str, MetricAgreement]:
    """The judged metrics of an agreement report, by key ("left.sparc")."""
    return {
        key: MetricAgreement.of(row)
        for key, row in report["metrics"].items()
        if key.rpartition(".")[2] in KEYS
    }


@dataclass(frozen=True, slots=True)
class ScenarioAgreement:
    """One session's metrics, tracked against the truth, with the baselines."""

    metrics: dict[str, MetricAgreement]  # by key, "left.path_length_mm"
    all_within_target: bool
    offline_metrics_ms_per_frame: float  # one compute_metrics over the recording, per frame
    # The truth blanked out of view against the whole truth, by bridge ("default bridge",
    # "1 s bridge"), then by metric.
    truth_in_view: dict[str, dict[str, MetricAgreement]]
    # The agreement's whole report (every metric, the missing ones, filter and thresholds), as
    # lapsight.assessment.agreement writes it.
    full: dict[str, Any]


@dataclass(frozen=True, slots=True)
class AssessBench:
    """What ``lapsight bench assess`` measured."""

    benchmark: str  # "assess"
    machine: dict[str, object]
    online_cost: OnlineCost
    online_target_ms: float
    agreement: dict[str, ScenarioAgreement]  # by scenario, "box-edges", "suturing"


def measure_cost(n_frames: int = 10000, fps: float = 30.0, seed: int = 0) -> OnlineCost:
    """Time :meth:`OnlineAssessor.update` per frame on a synthetic two-instrument session.

    Both tips circle in their halves of the built-in synthetic rig's pad with 0.5 mm noise, the
    left one leaving its region now and then, the right one hidden (predicted, then lost) now
    and then, so every rule runs. The stream is built first; only ``update`` is timed. Returns
    the :class:`~lapsight.bench.results.Summary` of the per-frame times in ms with the number of
    instruments, the events raised and the target (the issue's 0.05 ms).
    """
    import numpy as np

    from lapsight.assessment.online import OnlineAssessor
    from lapsight.pose.estimators import TipEstimate
    from lapsight.synthetic.scene import default_rig
    from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED

    rig = default_rig(320, 240)
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / fps
    nan3 = np.full(3, np.nan)
    sd = np.full(3, 0.5)
    frames = []
    for k in range(n_frames):
        phase = 2 * math.pi * 0.2 * t[k]
        left = np.array([-40 + 30 * math.cos(phase), 25 * math.sin(phase), 10.0])
        if (k // 150) % 4 == 1:
            left[0] += 50.0  # out of its region for 5 s in every 20 s
        right = np.array([40 + 25 * math.cos(1.3 * phase), 30 * math.sin(phase), 12.0])
        left += rng.normal(0.0, 0.5, 3)
        right += rng.normal(0.0, 0.5, 3)
        hidden = (k // 100) % 5 == 3
        status = (PREDICTED if (k % 100) < 30 else LOST) if hidden else DETECTED
        frames.append(
            (
                TipEstimate("left", DETECTED, left, sd, 0.0, 0.0, 0.0, 0.0),
                TipEstimate(
                    "right", status, nan3 if status == LOST else right, sd, 0.0, 0.0, 0.0, 0.0
                ),
            )
        )
    assessor = OnlineAssessor(rig, "suturing")
    times_ms = []
    clock = time.perf_counter_ns
    n_events = 0
    for k in range(n_frames):
        tips = frames[k]
        t0 = clock()
        events = assessor.update(t[k].item(), tips)
        t1 = clock()
        times_ms.append((t1 - t0) * 1e-6)
        n_events += len(events)
    return OnlineCost(
        per_frame=Summary.of(times_ms, "ms"),
        instruments=len(rig.instruments),
        events=n_events,
        target_ms=TARGET_MS,
    )


def _tracked(session: Path, progress: Callable[[str], None]) -> Path:
    """``lapsight track``'s trajectory of the session, with its defaults (tracked anew)."""
    from lapsight.pipeline import track_video
    from lapsight.rig import load_rig

    out = session / "traj-assess.csv"
    track_video(
        session / "video.avi",
        load_rig(session / "rig.toml"),
        out,
        progress=lambda i, n: (
            progress(f"{session.name}: tracking {i}/{n}") if i % 250 == 0 else None
        ),
    )
    return out


def bench_assess(
    cache: Path,
    box_seconds: float | None = None,
    quality: int = 85,
    progress: Callable[[str], None] = lambda s: None,
    *,
    resolution: tuple[int, int] = (1920, 1080),
    suturing_seconds: float | None = None,
    cost_frames: int = 20000,
) -> AssessBench:
    """Run the benchmark. The keywords make it smaller (the tests' runs); the CLI keeps their
    defaults: the sessions at 1920x1080, all of suturing, 20000 frames timed."""
    from lapsight.assessment.agreement import agreement, truth_in_view
    from lapsight.assessment.metrics import MotionThresholds, compute_metrics
    from lapsight.formats import read_trajectory, read_truth

    progress("online assessor: cost per frame")
    cost = measure_cost(n_frames=cost_frames)
    scenarios: dict[str, ScenarioAgreement] = {}
    for scenario, secs in (("box-edges", box_seconds), ("suturing", suturing_seconds)):
        session = ensure_session(cache, scenario, *resolution, secs, quality, progress)
        traj = _tracked(session, progress)
        progress(f"{scenario}: metrics, tracked vs truth")
        res = agreement(traj, session / "truth.csv", session / "rig.toml")
        table = read_trajectory(traj)
        t0 = time.perf_counter()
        compute_metrics(table, None)
        offline_ms = (time.perf_counter() - t0) * 1e3
        truth = read_truth(session / "truth.csv")
        in_view = {}
        for label, bridge in (("default bridge", None), ("1 s bridge", 1.0)):
            th = MotionThresholds() if bridge is None else MotionThresholds(max_bridge_s=bridge)
            seen = agreement(truth_in_view(truth), truth, session / "rig.toml", thresholds=th)
            in_view[label] = _judged(seen)
        scenarios[scenario] = ScenarioAgreement(
            metrics=_judged(res),
            all_within_target=res["all_within_target"],
            offline_metrics_ms_per_frame=offline_ms / max(len(set(table.frame.tolist())), 1),
            truth_in_view=in_view,
            full=res,
        )
    return AssessBench(
        benchmark="assess",
        machine=machine(),
        online_cost=cost,
        online_target_ms=TARGET_MS,
        agreement=scenarios,
    )
