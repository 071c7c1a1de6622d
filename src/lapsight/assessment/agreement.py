"""Tracked versus truth: every metric on a tracked trajectory and on the session's truth.

A synthetic session's ``truth.csv`` holds the true tips; read as a trajectory where every frame
is detected, it gives the metrics a perfect tracker would. :func:`agreement` computes both with
the same rig, filter and thresholds and reports each metric's difference, relative difference
and, for the metrics with a target (issue 5: path length within 3 %, SPARC and LDLJ within
5 %), whether it holds. See docs/metrics.md#agreement-with-the-truth.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from lapsight.assessment.metrics import FilterSpec, MotionThresholds, compute_metrics
from lapsight.formats import TrajectoryTable, TruthTable, read_trajectory, read_truth
from lapsight.rig import Rig, load_rig

AGREEMENT_TARGETS: dict[str, float] = {"path_length_mm": 0.03, "sparc": 0.05, "ldlj": 0.05}
"""Metric key -> largest relative difference |tracked - truth| / |truth| allowed (issue 5)."""


def truth_as_trajectory(truth: TruthTable) -> TrajectoryTable:
    """The truth's tips as a trajectory: every row ``detected``, no image centroid (NaN)."""
    n = len(truth)
    return TrajectoryTable(
        frame=truth.frame,
        time_s=truth.time_s,
        instrument=truth.instrument,
        status=np.full(n, "detected"),
        xyz_mm=truth.tip_mm,
        uv_px=np.full((n, 2), np.nan),
    )


def truth_in_view(truth: TruthTable) -> TrajectoryTable:
    """The truth as a perfect camera tracker would give it: every frame ``detected`` except where
    the tip is out of the camera's view (``visibility`` ``out_of_view``), which is ``lost``."""
    gone = truth.visibility == "out_of_view"
    traj = truth_as_trajectory(truth)
    return TrajectoryTable(
        frame=traj.frame,
        time_s=traj.time_s,
        instrument=traj.instrument,
        status=np.where(gone, "lost", "detected"),
        xyz_mm=np.where(gone[:, None], np.nan, traj.xyz_mm),
        uv_px=traj.uv_px,
    )


def _number(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def agreement(
    trajectory_path: str | Path | TrajectoryTable,
    truth_path: str | Path | TruthTable,
    rig: Rig | str | Path | None,
    *,
    filter: FilterSpec | None = None,
    thresholds: MotionThresholds | None = None,
) -> dict[str, Any]:
    """Every metric on the tracked trajectory and on the truth, and how far apart they are.

    ``rig``: a Rig, the path of a rig file, or None (then the rig metrics are missing on both
    sides). Returns a JSON-ready dict::

        {"metrics": {"left.path_length_mm": {"tracked": 1225.6, "truth": 1220.4,
                     "difference": 5.2, "relative_difference": 0.0043,
                     "target": 0.03, "within_target": true}, ...},
         "missing": {"left.sparc": {"tracked": "reason" | null, "truth": "reason" | null}},
         "targets": {"path_length_mm": 0.03, "sparc": 0.05, "ldlj": 0.05},
         "all_within_target": true,
         "filter": {...}, "thresholds": {...}}

    ``relative_difference`` is ``(tracked - truth) / |truth|``, null when the truth is 0;
    ``target`` and ``within_target`` only appear for the metrics of
    :data:`AGREEMENT_TARGETS` (``within_target`` null when the truth is 0);
    ``all_within_target`` is over the judged ones. A metric computed on one side only is in
    ``missing``.
    """
    if rig is not None and not isinstance(rig, Rig):
        rig = load_rig(rig)
    tracked_traj = (
        trajectory_path
        if isinstance(trajectory_path, TrajectoryTable)
        else read_trajectory(trajectory_path)
    )
    truth = truth_path if isinstance(truth_path, TruthTable) else read_truth(truth_path)
    tracked = compute_metrics(tracked_traj, rig, filter=filter, thresholds=thresholds)
    ideal = compute_metrics(truth_as_trajectory(truth), rig, filter=filter, thresholds=thresholds)

    a, b = tracked.flat(), ideal.flat()
    metrics: dict[str, dict[str, Any]] = {}
    for key in [k for k in b if k in a]:
        x, y = a[key], b[key]
        row: dict[str, Any] = {
            "tracked": _number(x),
            "truth": _number(y),
            "difference": _number(x - y),
            "relative_difference": _number((x - y) / abs(y)) if y != 0 else None,
        }
        target = AGREEMENT_TARGETS.get(key.split(".", 1)[1])
        if target is not None:
            rel = row["relative_difference"]
            row["target"] = target
            # A truth of 0 (a still tip's path) has no relative difference to judge.
            row["within_target"] = None if rel is None else abs(rel) <= target
        metrics[key] = row
    missing = {
        key: {"tracked": tracked.missing.get(key), "truth": ideal.missing.get(key)}
        for key in sorted(set(tracked.missing) | set(ideal.missing) | (set(a) ^ set(b)))
        if not (key in a and key in b)
    }
    checked = [
        row["within_target"] for row in metrics.values() if row.get("within_target") is not None
    ]
    return {
        "metrics": metrics,
        "missing": missing,
        "targets": dict(AGREEMENT_TARGETS),
        "all_within_target": bool(checked) and all(checked),
        "filter": tracked.to_dict()["filter"],
        "thresholds": tracked.to_dict()["thresholds"],
    }
