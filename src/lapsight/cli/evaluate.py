"""`lapsight evaluate`: a trajectory against a reference (robot or truth), by the paper's
protocol."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.table import Table

from lapsight.cli._console import console
from lapsight.cli._options import (
    _write_json,
)

if TYPE_CHECKING:
    pass


_EVALUATE_EPILOG = """\b
The protocol, per instrument (docs/evaluation.md):
  1. --register: rigid registration (Kabsch, no scale) of the tracked path
     into the reference frame, fitted on time-matched pairs; prints the
     rotation and translation found. Off: both are in the box frame already.
  2. synchronisation by time_s: the reference is interpolated to every
     tracked frame's time. --time-offset also searches a clock offset
     (cross-correlation of the tip speed, up to --max-offset either way).
  3. --align (on, as in the paper): one translation that aligns the start
     and end points; printed. --no-align gives the absolute error.
  4. zero-padding resampling (FFT) of the tracked path to the reference's
     rate: the 'resampled' rows, the paper's comparison.
  5. max |error| per axis (the paper's figure), RMSE and p95, for detected
     frames and for every frame with a position (detected + predicted).
     Lost frames, NaN positions and frames outside the reference's time
     range are excluded and counted.

\b
Exit codes: 2 for a malformed file, 1 for files that cannot be compared
(no 3D positions, instruments that differ, time ranges that do not overlap).
"""


@click.command(epilog=_EVALUATE_EPILOG)
@click.argument("trajectory", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--truth",
    "reference",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The reference: a robot.csv (125 Hz), a truth.csv or another trajectory (told apart "
    "by their columns).",
)
@click.option(
    "--register",
    is_flag=True,
    help="Step 1: fit a rotation and translation of the tracked path onto the reference.",
)
@click.option(
    "--time-offset",
    is_flag=True,
    help="Step 2: search the clock offset between the files from the tip speed.",
)
@click.option(
    "--max-offset",
    "max_offset_s",
    metavar="SECONDS",
    type=click.FloatRange(min=0, min_open=True),
    default=1.0,
    show_default=True,
    help="With --time-offset: the largest offset searched, seconds either way.",
)
@click.option(
    "--align/--no-align",
    default=True,
    show_default=True,
    help="Step 3: align the start and end points as the paper does.",
)
@click.option(
    "--plot",
    "plot_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The PNG of the paths and errors per axis (default: TRAJECTORY's name + "
    ".evaluate.png, beside it).",
)
@click.option("--no-plot", is_flag=True, help="Do not write the plot.")
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the metrics as JSON.",
)
def evaluate(
    trajectory: Path,
    reference: Path,
    register: bool,
    time_offset: bool,
    max_offset_s: float,
    align: bool,
    plot_path: Path | None,
    no_plot: bool,
    json_path: Path | None,
) -> None:
    """Compare a trajectory's 3D tip positions with a reference, by the seed paper's
    validation protocol (the robot comparison).

    Prints, per instrument and frame set, the count of samples and the max, RMSE and p95 of
    the absolute error per axis in millimetres, and writes a plot of both paths against time.
    """
    from lapsight.evaluation import EvaluationOptions, evaluate_files

    options = EvaluationOptions(
        register=register, time_offset=time_offset, max_offset_s=max_offset_s, align=align
    )
    result = evaluate_files(trajectory, reference, options)
    _print_evaluation(result)
    if not no_plot:
        from lapsight.sinks.plots import plot_evaluation

        plot_path = plot_path or trajectory.with_name(f"{trajectory.stem}.evaluate.png")
        console.print(f"plot: {plot_evaluation(result, plot_path)}")
    if json_path is not None:
        _write_json(json_path, result.to_dict())


_FRAME_SET_LABELS = {
    "detected": "detected",
    "positioned": "det+pred",
    "resampled": "resampled",
}


def _print_evaluation(result) -> None:
    """The notes and the metrics tables of ``lapsight evaluate``."""
    console.print(f"reference: {result.reference} ({result.reference_kind})")
    if result.time_offset_s is not None:
        console.print(
            f"time offset found: {result.time_offset_s:+.3f} s (trajectory time + offset = "
            "reference time)"
        )
    for r in result.instruments:
        c = r.counts
        console.print(
            f"{r.instrument}: {c.rows} rows ({c.detected} detected, {c.predicted} predicted, "
            f"{c.lost} lost); excluded {c.excluded}: {c.lost} lost, {c.nan_position} with a NaN "
            f"position, {c.outside_reference} outside the reference's time range"
        )
        if r.registration is not None:
            g = r.registration
            console.print(
                f"  registered: rotation {g.angle_deg:.3f} deg about "
                f"({', '.join(f'{v:.3f}' for v in g.axis)}), translation "
                f"({', '.join(f'{v:.2f}' for v in g.t_mm)}) mm, residual RMS {g.rms_mm:.2f} mm "
                f"over {g.pairs} pairs"
            )
        if r.alignment_mm is not None:
            console.print(
                f"  aligned on start and end: moved by "
                f"({', '.join(f'{v:.2f}' for v in r.alignment_mm)}) mm"
            )
    if result.reference_only:
        console.print(f"not in the trajectory (not evaluated): {', '.join(result.reference_only)}")
    for r in result.instruments:
        console.print(_metrics_table(r))
    console.print(
        "det+pred: every frame with a position (detected or predicted); resampled: those "
        "resampled by zero padding to the reference's rate and compared sample by sample, as "
        "in the paper"
    )


def _metrics_table(r) -> Table:
    """One instrument's metrics: a row per frame set. Compact (no vertical rules, one space
    between columns) so that the twelve columns fit 80."""
    from lapsight.evaluation import FRAME_SETS

    table = Table(
        title=f"{r.instrument}: error against the reference, mm",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        padding=(0, 0, 0, 1),
        pad_edge=False,
    )
    table.add_column("frames", no_wrap=True)
    table.add_column("n", justify="right")
    for head in ("max", "RMSE", "p95"):
        for axis in "xyz":
            table.add_column(f"{head}\n{axis}", justify="right")
    table.add_column("max\n3D", justify="right")
    for name in FRAME_SETS:
        st = r.stats(name)
        cells = [*st.max_abs_mm, *st.rmse_mm, *st.p95_abs_mm, st.max_distance_mm]
        table.add_row(
            _FRAME_SET_LABELS[name], str(st.n), *(f"{v:.2f}" if st.n else "-" for v in cells)
        )
    return table
