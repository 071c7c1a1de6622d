"""`lapsight track`: a video to a trajectory."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich.table import Table

from lapsight.cli._console import _label, _progress, console
from lapsight.pose.lags import DEFAULT_SMOOTH_S

if TYPE_CHECKING:
    pass


def _overlay_path(ctx: click.Context, param: click.Parameter, value: Path | None) -> Path | None:
    """--overlay's extension checked before anything is read or written."""
    if value is not None:
        from lapsight.errors import OutputError
        from lapsight.sinks.overlay import overlay_encoder

        try:
            overlay_encoder(value)
        except OutputError as exc:
            raise click.BadParameter(str(exc)) from None
    return value


@click.command()
@click.argument("source")
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The rig file (camera, pad, instruments and their colours).",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="The trajectory CSV to write (docs/formats.md).",
)
@click.option(
    "--overlay",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    callback=_overlay_path,
    help="Also write a video of the tracking: corners, windows, status, and each tip with its "
    "x, y, z (mm). The extension picks the codec: .mp4 H.264 (plays in browsers, slide "
    "software and players), .webm VP9 (browsers), .avi Motion-JPEG (OpenCV, frame by frame).",
)
@click.option(
    "--fps",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Frame rate for the timestamps (default: the video's own; 25 for images).",
)
@click.option(
    "--estimator",
    type=click.Choice(["model", "paper"]),
    default="model",
    show_default=True,
    help="3D tips: 'model' fits the band's outline about its trocar and filters in 3D; "
    "'paper' is the seed paper's perimeter-ratio method (docs/pose3d.md).",
)
@click.option(
    "--smooth",
    "smooth_s",
    type=click.FloatRange(min=0),
    default=DEFAULT_SMOOTH_S,
    show_default=True,
    help="Smooth the model estimator's tips: rows are written this many seconds late (a "
    "fixed-lag RTS smoother), then the whole session is solved again and smoothed over all "
    "its frames, robustly; 0 for the causal filter alone, as the live station runs.",
)
@click.option(
    "--fsync",
    is_flag=True,
    help="Ask the disk to keep the rows at every flush (once a second), so a power cut loses "
    "at most the last second; costs a disk round trip per second (docs/reliability.md).",
)
@click.option(
    "--decode",
    type=click.Choice(["roi", "full", "opencv"]),
    default="roi",
    show_default=True,
    help="How a Motion-JPEG video's frames are decoded: 'roi' only where the tracker looks "
    "(its two windows, decoded ahead on a second core; the rest of a frame only when a search "
    "needs it), with the same trajectory as 'full', which decodes every pixel; 'opencv' reads "
    "through OpenCV's VideoCapture (FFmpeg's decoder: other pixels, so slightly other corners). "
    "Other sources always read through OpenCV (docs/decoding.md).",
)
def track(
    source: str,
    rig_path: Path,
    out_path: Path,
    overlay: Path | None,
    fps: float | None,
    estimator: str,
    smooth_s: float,
    fsync: bool,
    decode: str,
) -> None:
    """Track both instruments in SOURCE and write their trajectory: tips in 3D (mm, box frame).

    SOURCE is a video file, a folder of images, a camera index or anything OpenCV opens.
    Each frame gives, per instrument, the band's four corners and centroid in raw pixels, the
    tip in the box frame with its standard deviation per axis, and a status: detected,
    predicted (a filter stands in during a crossing or an exit) or lost. A rig without a
    camera pose gets it from the pad in the first frame (as `lapsight calibrate pose`).

    The output folders are checked for write access and free space before the first frame.
    Ctrl-C or SIGTERM stop the run after the frame in hand: the trajectory holds every frame
    tracked (the smoother's window flushed), and the exit code is 130 or 143.
    """
    from lapsight.rig import load_rig
    from lapsight.signals import StoppedBySignalError, stop_on_signals

    rig_ = load_rig(rig_path)
    with stop_on_signals() as stopping:
        result = _run_track(
            source, rig_, out_path, overlay, fps, estimator, smooth_s, stop=stopping.event,
            fsync=fsync, decode=decode,
        )  # fmt: skip
    if result.interrupted:
        assert stopping.signum is not None  # only a stop signal sets the event
        raise StoppedBySignalError(
            f"stopped by {stopping.name} after {result.frames} frames read: "
            f"{result.frames_written} frames written to {out_path} (every frame tracked, whole "
            "lines)",
            stopping.signum,
        )
    _print_track_summary(result, out_path, overlay)
    if result.impossible:
        from lapsight.errors import LapsightError

        raise LapsightError(
            f"no 3D positions for {', '.join(result.impossible)}: the rig's band geometry does "
            f"not fit the video (see the message above); every tracked frame is in {out_path}"
        )


def _run_track(
    source,
    rig_,
    out_path,
    overlay,
    fps,
    estimator="model",
    smooth_s=DEFAULT_SMOOTH_S,
    stop=None,
    fsync=False,
    decode="roi",
):
    from lapsight.pipeline import track_video

    bar = _progress()  # shown from the first frame on (errors before it stay one line)
    task = None

    def on_frame(done: int, total: int | None) -> None:
        nonlocal task
        if task is None:
            bar.start()
            task = bar.add_task("tracking", total=None)
        bar.update(task, completed=done, total=total)

    try:
        return track_video(
            source,
            rig_,
            out_path,
            overlay,
            fps,
            on_frame,
            warn=lambda msg: bar.console.print(_label("warning:", "yellow", msg)),
            estimator=estimator,
            smooth_s=smooth_s,
            stop=stop,
            fsync=fsync,
            decode=decode,
        )
    finally:
        bar.stop()


def _print_track_summary(result, out_path, overlay) -> None:
    import statistics

    table = Table(title=f"{result.frames} frames", title_justify="left")
    table.add_column("instrument")
    for s in ("detected", "predicted", "lost"):
        table.add_column(s, justify="right")
    for name, counts in result.status.items():
        table.add_row(name, *(str(counts.get(s, 0)) for s in ("detected", "predicted", "lost")))
    console.print(table)
    # statistics, not np.median and np.percentile: numpy's import numpy.ma on their first call
    # (13 ms of every run, whose start-up target is 0.5 s).
    if result.track_ms:
        ms = result.track_ms
        p99 = statistics.quantiles(ms, n=100, method="inclusive")[98] if len(ms) > 1 else ms[0]
        console.print(
            f"tracking: median {statistics.median(ms):.2f} ms/frame, p99 "
            f"{p99:.2f} ms (both instruments, decoding excluded)"
        )
    if result.estimate_ms:
        med = statistics.median(result.estimate_ms)
        console.print(f"3D tips: median {med:.2f} ms/frame (both instruments)")
    if result.pad_pose is not None:
        console.print(f"camera pose from the pad: {result.pad_pose}")
    for d in result.diameters.values():
        if d.frames:
            console.print(
                f"{d.instrument} band: effective diameter {d.diameter_mm:.3f} mm "
                f"(sd {d.sd_mm:.3f}, {d.frames} frames; rig {d.prior_mm:g} mm, "
                f"{100 * d.change:+.1f} %)",
                highlight=False,
            )
    console.print(f"  trajectory {out_path}")
    if result.bands_path is not None:
        console.print(f"  bands      {result.bands_path}")
    if overlay:
        console.print(f"  overlay    {overlay}")
    if result.problems:
        console.print(f"{len(result.problems)} problem(s): see the warnings above")
