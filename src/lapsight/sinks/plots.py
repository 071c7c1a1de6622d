"""Plots of an evaluation: the tracked and reference tip paths per axis against time, and the
error (PNG, matplotlib's Agg canvas, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lapsight.evaluation import Evaluation, InstrumentEvaluation
from lapsight.sinks.outputs import writing

_AXES = ("x", "y", "z")
_AXIS_COLORS = ("tab:red", "tab:green", "tab:blue")
_DPI = 100


def _draw_instrument(axes, result: InstrumentEvaluation, reference_label: str) -> None:
    """Four stacked axes for one instrument: x, y, z against time, then the error."""
    s = result.series
    detected = s.status == "detected"
    predicted = s.status == "predicted"
    for k, ax in enumerate(axes[:3]):
        ref = s.reference_xyz_mm[:, k]
        ax.plot(s.reference_time_s, ref, color="0.25", lw=1.0, label=reference_label)
        track = s.tracked_mm[:, k]
        ax.plot(
            s.time_s[detected],
            track[detected],
            ".",
            ms=3,
            color=_AXIS_COLORS[k],
            label="tracked, detected",
        )
        ax.plot(
            s.time_s[predicted],
            track[predicted],
            "x",
            ms=4,
            color="tab:orange",
            label="tracked, predicted",
        )
        ax.set_ylabel(f"{_AXES[k]} (mm)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")

    error = s.error_mm
    dist = np.linalg.norm(error, axis=1)
    ax = axes[3]
    for k in range(3):
        ax.plot(s.time_s, error[:, k], lw=0.8, color=_AXIS_COLORS[k], label=f"{_AXES[k]} error")
    ax.plot(s.time_s, dist, lw=1.2, color="black", label="3D distance")
    ax.plot(
        s.time_s[predicted],
        dist[predicted],
        "x",
        ms=4,
        color="tab:orange",
        label="predicted frames",
    )
    ax.set_ylabel("tracked - reference (mm)")
    ax.set_xlabel("time (s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", ncol=2)

    st = result.positioned
    summary = (
        f"{result.instrument}: {st.n} frames with a position, max |error| x {st.max_abs_mm[0]:.2f}"
        f"  y {st.max_abs_mm[1]:.2f}  z {st.max_abs_mm[2]:.2f}  3D {st.max_distance_mm:.2f} mm"
        if st.n
        else f"{result.instrument}: no frame to compare"
    )
    axes[0].set_title(summary, fontsize="medium")


def plot_evaluation(evaluation: Evaluation, path: str | Path) -> Path:
    """Write a PNG of ``evaluation`` to ``path``: one column per instrument, four stacked axes
    each (x, y, z in mm against time in s: the reference as a line, the tracked detected frames
    as dots and predicted ones as crosses; then the errors per axis and the 3D distance).
    Returns the path; OutputError if it cannot be written."""
    path = Path(path)
    results = evaluation.instruments
    columns = max(len(results), 1)
    fig = Figure(figsize=(7.0 * columns, 10.0), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(4, columns, sharex="col", squeeze=False)
    reference_label = f"reference ({evaluation.reference_kind})"
    for i, result in enumerate(results):
        _draw_instrument(grid[:, i], result, reference_label)
    steps = [
        "registered" if evaluation.options.register else None,
        f"time offset {evaluation.time_offset_s:+.3f} s"
        if evaluation.time_offset_s is not None
        else None,
        "aligned on start and end" if evaluation.options.align else "not aligned",
    ]
    fig.suptitle(
        f"{Path(evaluation.trajectory).name} against {Path(evaluation.reference).name}  ("
        + ", ".join(step for step in steps if step)
        + ")"
    )
    with writing(path, "plot", "--plot"):
        fig.savefig(path, format="png")
    return path
