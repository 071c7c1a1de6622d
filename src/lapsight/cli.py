"""The ``lapsight`` command line: a thin layer that parses options and wires the stages.

Every error a user can cause is a :class:`lapsight.errors.LapsightError`: it is printed on one
line (no traceback) and the process exits with its code (2 for a bad rig or file format).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click
import numpy as np
from rich import box
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from lapsight import __version__
from lapsight.errors import LapsightError

if TYPE_CHECKING:
    from lapsight.rig import CameraModelName

# Never markup: what lapsight prints holds trainee names, session ids, paths, rig keys and
# values and messages quoting them, any of which may look like Rich markup ("[/x] [bold]Z"
# raised MarkupError; "[bold]" vanished). What is styled is a Text made here (_label, Text(...)).
console = Console(markup=False)
err_console = Console(stderr=True, markup=False)


def _label(label: str, style: str, text: str) -> Text:
    """``label`` in ``style`` (``error:`` in bold red), then ``text`` exactly as it is."""
    return Text.assemble((label, style), " ", text)


def _resolution(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(
            f"expected WIDTHxHEIGHT in pixels, e.g. 1920x1080, got {value!r}"
        ) from None
    if w < 16 or h < 16:
        raise click.BadParameter(f"the image must be at least 16x16 pixels, got {value!r}")
    return w, h


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="lapsight")
def cli() -> None:
    """lapsight: 3D instrument tracking and skill coaching for laparoscopy box trainers, from
    the trainer's single camera.

    Start with `lapsight demo`: the live station and its dashboard on a synthetic suturing
    session streamed in real time. At the box: `lapsight calibrate camera|pose|trocars`, then
    `lapsight live --source 0 --rig rig.toml`. Offline: `lapsight track` a recording, `lapsight
    assess` the trajectory (metrics, feedback, report), `lapsight evaluate` it against a robot
    or the truth. Every command reads a rig file (rig.toml, see docs/formats.md) describing the
    camera, the pad and the instruments.
    """


# ----------------------------------------------------------------------------- synth -----------
_SYNTH_EPILOG = """\b
Scenarios:
  box-edges  the seed paper's robot validation: one tip at a time follows the 12
             edges of four boxes (small, thin, large, large-thin), left then right
             hand, at robot-like speed; robot.csv holds the path at 125 Hz
  suturing   both hands, minimum-jerk moves with tremor, a crossing that hides
             the left band, a thread wound over it, and an exit from the view
  static     both instruments still (calibration and noise tests)
  sweep      both tips swept around their halves of the box, near and far, high
             and low, touching the pad three times (held still 1 s each), 16 s:
             the clip `lapsight calibrate trocars` needs

\b
Variants (--variant N, any N >= 0; the benchmark uses 0-23, --list-variants
shows them): seeded box trainers that vary what real ones vary: fisheye or
pinhole lens with real-looking distortion, 640x480 to 1920x1080, 70-150 deg
field of view, camera height and tilt, trocars in the side walls, the front
wall or the lid, band length and tip offset, tape 0-0.3 mm thick over the
shaft, pad and tape colours, one or two lights with shadows, optical blur,
exposure, gamma, white balance, noise, JPEG, and in a third of them a peg and
a ring of each band's colour on the pad. A variant has its own image size,
JPEG quality and seed; its box-edges (the default scenario) traces boxes
scaled to its pad, for at least 60 s.

\b
Writes DIR/video.avi (Motion-JPEG), DIR/rig.toml (with the true camera pose),
DIR/truth.csv, DIR/robot.csv and DIR/preview.png. With --variant, rig.toml is
the rig a careful user would write (no camera pose, the shaft's diameter, the
true trocars and band sizes, measured colours) and DIR/truth.toml holds the
exact truth (pose, trocars, band diameter, light, optics, distractors).
Formats: docs/formats.md.
"""


@cli.command(epilog=_SYNTH_EPILOG)
@click.option(
    "--scenario",
    type=click.Choice(["box-edges", "suturing", "static", "sweep"]),
    default=None,
    help="Which session to render.  [default: suturing; box-edges with --variant]",
)
@click.option(
    "--variant",
    type=click.IntRange(min=0),
    default=None,
    help="Render seeded variant N of the box trainer (camera, lens, trocars, tape, light, "
    "optics, distractors) instead of the default one; see --list-variants.",
)
@click.option(
    "--list-variants",
    is_flag=True,
    help="Print the table of variants 0-23 (what each one draws) and exit.",
)
@click.option(
    "--distractors/--no-distractors",
    default=None,
    help="With --variant: put a peg and a ring of each band's colour on the pad, or none "
    "(default: the variant's own choice).",
)
@click.option(
    "--resolution",
    default="1920x1080",
    show_default=True,
    callback=_resolution,
    help="Image size WIDTHxHEIGHT in pixels; the lens (field of view) stays the same.",
)
@click.option(
    "--fps",
    type=click.FloatRange(1, 240),
    default=25.0,
    show_default=True,
    help="Frames per second of the camera.",
)
@click.option(
    "--jpeg-quality",
    type=click.IntRange(1, 100),
    default=85,
    show_default=True,
    help="JPEG quality of each frame (1 smallest .. 100 best), as a camera stream.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of every random choice (targets, tremor, texture, noise): same seed, same bytes.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Render only the first N seconds of the scenario.",
)
@click.option(
    "--motion-blur",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Exposure time as a share of the frame period (0 = no motion blur).",
)
@click.option(
    "--preview/--no-preview",
    default=True,
    show_default=True,
    help="Write preview.png, a contact sheet of frames with the truth corners.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder to write the session into (created if missing).  [required]",
)
@click.pass_context
def synth(
    ctx: click.Context,
    scenario: str | None,
    variant: int | None,
    list_variants: bool,
    distractors: bool | None,
    resolution: tuple[int, int],
    fps: float,
    jpeg_quality: int,
    seed: int,
    seconds: float | None,
    motion_blur: float,
    preview: bool,
    out_dir: Path | None,
) -> None:
    """Render a synthetic box-trainer session with exact ground truth.

    A ray-casting renderer un-projects every pixel through the rig's camera model and
    intersects it with the box, the textured pad and both instruments (shaft, tape band,
    jaws), with shading, shadows, vignetting, sensor noise, optional motion blur, a suture
    thread, and JPEG compression. --variant N renders one of the seeded variants instead.
    """
    from click.core import ParameterSource

    from lapsight.synthetic.session import SynthOptions, variant_options

    if list_variants:
        _print_variant_table()
        return
    if out_dir is None:
        raise click.UsageError("Missing option '--out': the folder to write the session into.")
    if variant is None:
        if distractors is not None:
            raise click.UsageError(
                "--distractors/--no-distractors go with --variant N (the default box trainer "
                "has none)"
            )
        opts = SynthOptions(
            scenario=scenario or "suturing",
            width=resolution[0],
            height=resolution[1],
            fps=fps,
            jpeg_quality=jpeg_quality,
            seed=seed,
            seconds=seconds,
            motion_blur=motion_blur,
            preview=preview,
        )
        result = _run_synth(out_dir, opts)
        _print_synth_summary(result)
        return
    from lapsight.synthetic.variants import draw_variant

    v = draw_variant(variant, distractors=distractors)
    own = {
        "resolution": f"{v.resolution[0]}x{v.resolution[1]}",
        "jpeg_quality": str(v.jpeg_quality),
        "seed": str(v.seed),
    }
    for name, value in own.items():
        if ctx.get_parameter_source(name) not in (ParameterSource.DEFAULT, None):
            flag = "--" + name.replace("_", "-")
            raise click.UsageError(
                f"{flag} cannot be used with --variant: variant {variant} has its own "
                f"({flag.lstrip('-')} {value}); leave {flag} out, or render the default box "
                "trainer without --variant"
            )
    opts = variant_options(
        v,
        scenario or "box-edges",
        fps=fps,
        seconds=seconds,
        motion_blur=motion_blur,
        preview=preview,
    )
    console.print(v.description, highlight=False)
    result = _run_synth(out_dir, opts, v)
    _print_synth_summary(result)


def _print_variant_table() -> None:
    from lapsight.synthetic.variants import (
        BENCHMARK_VARIANTS,
        draw_variant,
        variant_summary,
    )

    rows = [variant_summary(draw_variant(n)) for n in range(BENCHMARK_VARIANTS)]
    table = Table(
        title="lapsight synth --variant N: the benchmark's variants (trocars: where, how far "
        "from the pad's centre and how high; bands: colour, length + tip offset, on the shaft's "
        "diameter, mm)",
        title_justify="left",
        box=box.SIMPLE,
    )
    for col in rows[0]:
        left = col in ("camera", "trocars", "bands")
        table.add_column(col, justify="left" if left else "right", no_wrap=True)
    for row in rows:
        table.add_row(*row.values())
    # The table is wide: never wrap it to an 80-column pipe.
    Console(width=max(console.width, 240), markup=False).print(table)


def _run_synth(out_dir: Path, opts, variant=None):
    from lapsight.synthetic.session import write_session

    with _progress() as bar:
        what = opts.scenario if variant is None else f"variant {variant.number} {opts.scenario}"
        task = bar.add_task(f"rendering {what}", total=None)

        def on_frame(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return write_session(out_dir, opts, progress=on_frame, variant=variant)


def _print_synth_summary(result) -> None:
    table = Table(title=f"{result.frames} frames, {result.duration_s:.1f} s", title_justify="left")
    table.add_column("instrument")
    states = ("visible", "partial", "occluded", "out_of_view")
    for s in states:
        table.add_column(s, justify="right")
    for name, counts in result.visibility.items():
        table.add_row(name, *(str(counts.get(s, 0)) for s in states))
    console.print(table)
    ms = np.asarray(result.render_ms)
    console.print(
        f"render: median {np.median(ms):.1f} ms/frame, p95 "
        f"{np.percentile(ms, 95):.1f} ms (one core, JPEG encoding excluded)"
    )
    for key, path in result.files.items():
        console.print(f"  {key:10s} {path}")


# ----------------------------------------------------------------------------- demo ------------
@cli.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("runs/demo"),
    show_default=True,
    help="Folder for the demo's outputs.",
)
@click.option(
    "--resolution",
    default="1280x720",
    show_default=True,
    callback=_resolution,
    help="Image size WIDTHxHEIGHT.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Stop the live demo cleanly after N seconds (also LAPSIGHT_DEMO_SECONDS); with "
    "--offline, render only the first N seconds.",
)
@click.option(
    "--port",
    type=click.IntRange(1, 65535),
    default=8000,
    show_default=True,
    help="The dashboard's port (on 127.0.0.1).",
)
@click.option("--offline", is_flag=True, help="Render, track the file and compare with the truth.")
@click.option(
    "--no-browser", is_flag=True, help="Do not open a browser (none opens without a display)."
)
@click.option(
    "--recover",
    is_flag=True,
    help="First assess and store the sessions of earlier runs that are not in the database "
    "(the station was killed while recording, or the database refused them).",
)
def demo(
    out_dir: Path,
    resolution: tuple[int, int],
    seconds: float | None,
    port: int,
    offline: bool,
    no_browser: bool,
    recover: bool,
) -> None:
    """The whole system on the built-in synthetic box trainer, no camera needed.

    Renders the synthetic two-handed suturing session (once, into --out), streams it in real
    time as JPEG over TCP, as a camera beside the box would, into the live station, and serves
    the dashboard: the video with the tracking drawn on it, both tips in 3D, the map, the
    feedback banners, the running metrics, and sessions you can start, stop and open the report
    of. Ctrl-C stops it. --offline instead tracks the rendered file and compares the result
    with the ground truth.
    """
    from lapsight.synthetic.session import SynthOptions

    if offline:
        _demo_offline(out_dir, resolution, seconds)
        return
    from lapsight.live.app import ServeOptions, demo_seconds, run_demo
    from lapsight.live.station import StationConfig
    from lapsight.rig import load_rig

    seconds = demo_seconds(seconds)
    rig_file = out_dir / "rig.toml"
    fresh = not (out_dir / "video.avi").exists() or not rig_file.exists()
    if not fresh:
        cam = load_rig(rig_file).camera
        fresh = (cam.width, cam.height) != tuple(resolution)
    if fresh:
        opts = SynthOptions(scenario="suturing", width=resolution[0], height=resolution[1])
        _print_synth_summary(_run_synth(out_dir, opts))
    cfg = StationConfig(sessions_dir=out_dir / "sessions", task="suturing")
    run_demo(
        out_dir,
        cfg,
        ServeOptions(port=port, seconds=seconds, open_browser=not no_browser),
        say=lambda m: console.print(m, highlight=False),
        recover=recover,
    )


def _demo_offline(out_dir: Path, resolution: tuple[int, int], seconds: float | None) -> None:
    """Render the suturing session, track it, and compare with the truth."""
    from lapsight.pipeline import truth_agreement
    from lapsight.rig import load_rig
    from lapsight.synthetic.session import SynthOptions

    opts = SynthOptions(
        scenario="suturing", width=resolution[0], height=resolution[1], seconds=seconds
    )
    result = _run_synth(out_dir, opts)
    _print_synth_summary(result)
    console.print("\nEvents in this session:")
    for ev in result.events:
        console.print(f"  {ev.start_s:6.2f}-{ev.end_s:6.2f} s  {ev.label}")
    traj, overlay = out_dir / "traj.csv", out_dir / "overlay.mp4"
    console.print("\nTracking the video as a user's recording:")
    tracked = _run_track(
        str(result.files["video"]), load_rig(result.files["rig"]), traj, overlay, None
    )
    _print_track_summary(tracked, traj, overlay)
    agree = truth_agreement(traj, result.files["truth"])
    console.print(
        f"against the truth: {100 * agree['detection_rate']:.1f} % of visible band-frames "
        f"detected, corner error median {agree['corner_error_median_px']:.2f} px, p95 "
        f"{agree['corner_error_p95_px']:.2f} px"
    )
    rmse, mx = agree["tip_rmse_mm"], agree["tip_max_mm"]
    console.print(
        f"tips in 3D ({agree['tip_frames']} instrument-frames): RMSE x/y/z "
        f"{rmse[0]:.2f}/{rmse[1]:.2f}/{rmse[2]:.2f} mm, max {mx[0]:.2f}/{mx[1]:.2f}/{mx[2]:.2f} mm"
    )
    if "preview" in result.files:
        console.print(
            f"\nOpen {result.files['preview']} (frames with their truth corners) and "
            f"{overlay} (the tracking drawn on the video)."
        )


# ----------------------------------------------------------------------------- live ------------
@cli.command()
@click.option(
    "--source",
    required=True,
    help="A camera index (0), /dev/videoN, a video file or image folder (played at its own "
    "rate), an HTTP MJPEG or RTSP URL, or tcp://HOST:PORT (lapsight stream).",
)
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="The rig file (camera, pad, instruments and their colours).",
)
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve on.")
@click.option("--port", type=click.IntRange(1, 65535), default=8000, show_default=True)
@click.option(
    "--task",
    default="free",
    show_default=True,
    help="Default task profile: suturing, peg-transfer, pattern-cutting, free.",
)
@click.option(
    "--sessions",
    "sessions_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Where sessions are recorded (default: the user's data folder, or LAPSIGHT_SESSIONS).",
)
@click.option(
    "--db",
    "db_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The sessions database (default: the user's data folder, or LAPSIGHT_DB).",
)
@click.option("--seconds", type=click.FloatRange(min=0, min_open=True), default=None)
@click.option("--wait", is_flag=True, help="Keep trying to open the source instead of failing.")
@click.option("--open-browser", is_flag=True, help="Open the dashboard in a browser.")
@click.option(
    "--recover",
    is_flag=True,
    help="First assess and store the sessions of earlier runs that are not in the database "
    "(the station was killed while recording, or the database refused them).",
)
@click.option(
    "--fsync",
    is_flag=True,
    help="Ask the disk to keep the rows at every flush (once a second), so a power cut loses "
    "at most the last second; costs a disk round trip per second (docs/reliability.md).",
)
@click.option(
    "--lag",
    "lag_frames",
    type=click.IntRange(0, 3),
    default=3,
    show_default=True,
    help="Frames the 3D readout, the map's trails and the live trajectory wait for the frames "
    "after each one, to judge its fit from both sides (3: 120 ms at 25 fps, about half the "
    "worst error of the causal filter; 0: the causal filter's tips). The feedback events never "
    "wait: they come in the frame their condition first holds.",
)
def live(
    source: str,
    rig_path: Path,
    host: str,
    port: int,
    task: str,
    sessions_dir: Path | None,
    db_path: Path | None,
    seconds: float | None,
    wait: bool,
    open_browser: bool,
    recover: bool,
    fsync: bool,
    lag_frames: int,
) -> None:
    """Start the training station: capture, tracking, 3D, feedback and the web dashboard.

    The dashboard binds to 127.0.0.1 (this computer only) unless --host says otherwise; on any
    other address every request needs the access token printed at start. Colour calibration
    from the page is saved into the rig file.

    Ctrl-C or SIGTERM stop the station after saving the session being recorded (exit code 130
    or 143). Sessions of earlier runs left unfinished (the station killed while recording, a
    locked database) are listed at the start; --recover stores them (docs/reliability.md).
    """
    from lapsight.assessment.tasks import get_task
    from lapsight.live.app import ServeOptions, default_sessions_dir, run_live
    from lapsight.live.station import StationConfig
    from lapsight.rig import load_rig

    rig_ = load_rig(rig_path)
    cfg = StationConfig(
        sessions_dir=sessions_dir or default_sessions_dir(),
        db_path=db_path,
        task=get_task(task).name,
        fsync=fsync,
        lag_frames=lag_frames,
    )
    run_live(
        source,
        rig_,
        cfg,
        ServeOptions(host=host, port=port, seconds=seconds, open_browser=open_browser),
        say=lambda m: console.print(m, highlight=False),
        rig_path=rig_path,
        wait=wait,
        recover=recover,
    )


# ----------------------------------------------------------------------------- track -----------
@cli.command()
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
    help="Also write a video (.mp4 or .avi) with corners, windows and status drawn.",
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
    default=0.5,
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
def track(
    source: str,
    rig_path: Path,
    out_path: Path,
    overlay: Path | None,
    fps: float | None,
    estimator: str,
    smooth_s: float,
    fsync: bool,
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
            fsync=fsync,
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
    source, rig_, out_path, overlay, fps, estimator="model", smooth_s=0.5, stop=None, fsync=False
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
        )
    finally:
        bar.stop()


def _print_track_summary(result, out_path, overlay) -> None:
    table = Table(title=f"{result.frames} frames", title_justify="left")
    table.add_column("instrument")
    for s in ("detected", "predicted", "lost"):
        table.add_column(s, justify="right")
    for name, counts in result.status.items():
        table.add_row(name, *(str(counts.get(s, 0)) for s in ("detected", "predicted", "lost")))
    console.print(table)
    if result.track_ms:
        ms = np.asarray(result.track_ms)
        console.print(
            f"tracking: median {np.median(ms):.2f} ms/frame, p99 "
            f"{np.percentile(ms, 99):.2f} ms (both instruments, decoding excluded)"
        )
    if result.estimate_ms:
        ms = np.asarray(result.estimate_ms)
        console.print(f"3D tips: median {np.median(ms):.2f} ms/frame (both instruments)")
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


# ----------------------------------------------------------------------------- colors ----------
@cli.group()
def colors() -> None:
    """Colour set-up: measure the bands' and the pad's colours, keep and match profiles."""


def _first_frames(video: str, n: int) -> list:
    from lapsight.sources.video import FrameSource

    frames = []
    with FrameSource(video) as src:
        for fr in src:
            if fr.image is not None:
                frames.append(fr.image)
            if len(frames) >= n:
                break
    if not frames:
        from lapsight.errors import SourceError

        raise SourceError(f"{video}: no frame could be decoded")
    return frames


def _points(ctx: click.Context, param: click.Parameter, values: tuple[str, ...]) -> dict:
    out = {}
    for v in values:
        try:
            name, xy = v.split(":", 1)
            x, y = (float(c) for c in xy.split(","))
        except ValueError:
            raise click.BadParameter(f"expected NAME:X,Y (e.g. left:812,604), got {v!r}") from None
        out[name] = (x, y)
    return out


def _print_stats(stats: dict) -> None:
    table = Table(title="measured colours (OpenCV HSV)", title_justify="left")
    for col in ("what", "hsv_low", "hsv_high", "mean", "pixels"):
        table.add_column(col)
    for name, st in stats.items():
        table.add_row(
            name,
            str(list(st.low)),
            str(list(st.high)),
            "[" + ", ".join(f"{v:.0f}" for v in st.mean) + "]",
            str(st.n),
        )
    console.print(table)


_video_option = click.option(
    "--video", required=True, help="A video, image folder or camera of the set-up."
)
_out_rig_option = click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the updated rig here instead of over --rig.",
)
_profiles_option = click.option(
    "--profiles",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="The profile library folder (default: the user data folder).",
)


def _rig_option(help_: str):
    return click.option(
        "--rig",
        "rig_path",
        type=click.Path(dir_okay=False, path_type=Path),
        required=True,
        help=help_,
    )


@colors.command("sample")
@_video_option
@_rig_option("The rig to measure for (its colours are updated).")
@click.option(
    "--frames",
    type=click.IntRange(1, 500),
    default=10,
    show_default=True,
    help="How many first frames to measure.",
)
@click.option(
    "--at",
    "points",
    multiple=True,
    callback=_points,
    help="Sample a 50x50 px square about a point instead: NAME:X,Y with NAME an "
    "instrument or 'pad' (repeat).",
)
@_out_rig_option
@click.option(
    "--save-profile",
    default=None,
    help="Also keep the measured colours as a named profile in the library.",
)
@_profiles_option
def colors_sample(
    video: str,
    rig_path: Path,
    frames: int,
    points: dict,
    out_path: Path | None,
    save_profile: str | None,
    profiles: Path | None,
) -> None:
    """Measure each band's and the pad's HSV and write robust ranges into the rig.

    The bands are sampled inside their detected outlines (the rig's current colours must find
    them) or about the points given with --at; ranges are the 2nd-98th percentiles widened by
    a margin, with hue as an angle (so red wraps around 180).
    """
    from lapsight.calibration import color as cc
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    stats = cc.sample_colours(_first_frames(video, frames), rig_, points)
    _print_stats(stats)
    target = out_path or rig_path
    save_rig(cc.apply_to_rig(rig_, stats), target)
    console.print(f"ranges written to {target}")
    if save_profile:
        path = cc.save_profile(profiles or cc.default_profiles_dir(), save_profile, stats)
        console.print(f"profile saved: {path}")


@colors.command("match")
@_video_option
@_rig_option("The rig whose colours to set from the nearest profile.")
@_profiles_option
@_out_rig_option
def colors_match(video: str, rig_path: Path, profiles: Path | None, out_path: Path | None) -> None:
    """Pick the saved profile whose pad colour is nearest this set-up's (minimum distance) and
    write its ranges into the rig."""
    from lapsight.calibration import color as cc
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    pad_mean = cc.pad_colour(_first_frames(video, 3), rig_).mean
    library = cc.load_profiles(profiles or cc.default_profiles_dir())
    name, dist = cc.nearest_profile(library, pad_mean)
    names = {i.name for i in rig_.instruments} | {"pad"}
    stats = {k: v for k, v in library[name].items() if k in names}
    target = out_path or rig_path
    save_rig(cc.apply_to_rig(rig_, stats), target)
    console.print(
        f"pad colour {[round(v) for v in pad_mean]}: nearest profile {name!r} "
        f"(distance {dist:.1f}); its ranges written to {target}"
    )


# ----------------------------------------------------------------------------- rig -------------
@cli.group()
def rig() -> None:
    """Inspect rig files (rig.toml)."""


@rig.command("check")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
def rig_check(path: Path) -> None:
    """Check a rig file and summarise what it describes (exit code 2 if it is malformed)."""
    from lapsight.rig import load_rig

    r = load_rig(path)
    cam = r.camera
    console.print(f"{path}: ok")
    console.print(
        f"  camera  {cam.model} {cam.width}x{cam.height}, fx={cam.K[0][0]:.1f} "
        f"fy={cam.K[1][1]:.1f}, pose {'given' if cam.has_pose else 'from the pad'}"
    )
    console.print(f"  pad     {r.pad.width_mm:g} x {r.pad.depth_mm:g} mm")
    for ins in r.instruments:
        m = ins.marker
        colour = m.color or f"HSV {m.hsv_low}..{m.hsv_high}"
        console.print(
            f"  {ins.name:7s} trocar {ins.trocar_mm}, {colour} band {m.length_mm:g} mm, "
            f"shaft {m.diameter_mm:g} mm, tip {m.tip_offset_mm:g} mm beyond the band"
        )


# ----------------------------------------------------------------------------- calibrate -------
@cli.group()
def calibrate() -> None:
    """Calibrate a set-up: the camera's intrinsics, the box's pose, the trocar points."""


_CALIBRATE_CAMERA_EPILOG = """\b
Good views: 10 to 40 of them, the whole board (with its white border) in
sight and sharp, tilted up to about 45 degrees both ways, at several
distances, and spread over the whole image, its corners included (that is
where a fisheye's distortion shows). Print the board flat and rigid.

\b
Views it cannot use are dropped and listed with the reason: the board not
found; another image size; a view whose error is over 3 x the median and
over 1 px (then it calibrates again without it); a view OpenCV's calibration
fails with. Fewer than 3 usable views is an error (exit code 1).

\b
Writes model, width, height, K and D into the rig's [camera] (docs/formats.md);
the pad and the instruments stay. A camera pose (rvec, tvec) made with the old
intrinsics is removed.
"""


def _board_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    from lapsight.calibration.camera import Board, CalibrationError

    try:
        board = Board.parse(value)
    except CalibrationError as exc:
        raise click.BadParameter(str(exc)) from None
    return board.pattern_size


@calibrate.command("camera", epilog=_CALIBRATE_CAMERA_EPILOG)
@click.argument("sources", nargs=-1, required=True, metavar="IMAGES... | FOLDER | VIDEO")
@_rig_option(
    "The rig to write the camera into; it must exist (it also describes the pad and the "
    "instruments)."
)
@click.option(
    "--board",
    default="9x6",
    show_default=True,
    metavar="COLSxROWS",
    callback=_board_size,
    help="The chessboard's inner corners (where four squares meet) COLSxROWS: a board of "
    "10 x 7 squares is 9x6.",
)
@click.option(
    "--square-mm",
    type=click.FloatRange(min=0, min_open=True),
    default=25.0,
    show_default=True,
    help="The side of one square in millimetres (the board's scale; K and D do not depend on it).",
)
@click.option(
    "--model",
    type=click.Choice(["fisheye", "pinhole"]),
    default=None,
    help="Camera model to fit: fisheye (cv2.fisheye, D = k1..k4) or pinhole (D = k1 k2 p1 p2 "
    "k3). Default: the rig's.",
)
@click.option(
    "--max-views",
    type=click.IntRange(3, 10000),
    default=40,
    show_default=True,
    help="Use at most N views, spread evenly over the video's frames (or the images).",
)
@_out_rig_option
def calibrate_camera_cmd(
    sources: tuple[str, ...],
    rig_path: Path,
    board: tuple[int, int],
    square_mm: float,
    model: CameraModelName | None,
    max_views: int,
    out_path: Path | None,
) -> None:
    """Calibrate the camera's intrinsics K and distortion D from views of a chessboard, and
    write them into the rig.

    The views are image files, a folder of images or a video. It finds the board's corners to
    sub-pixel in each view, calibrates with OpenCV, and prints every view's RMS reprojection
    error (pixels), what it dropped and why, and the result.
    """
    from lapsight.calibration import camera as cc
    from lapsight.rig import save_rig

    rig_ = cc.open_rig_for_update(rig_path)
    board_ = cc.Board(board[0], board[1], square_mm)
    images = cc.CalibrationImages(sources, max_views)
    console.print(f"calibration views: {images.description}", highlight=False)
    views = _detect_boards(images, board_)
    result = cc.calibrate_camera(views, board_, model or rig_.camera.model)
    _print_camera_calibration(result)
    update = cc.update_rig_camera(rig_, result)
    target = out_path or rig_path
    save_rig(update.rig, target)
    for note in update.notes:
        console.print(f"note: {note}", highlight=False)
    console.print(f"[camera] written to {target}", highlight=False)


def _detect_boards(images, board_):
    from lapsight.calibration.camera import detect_boards

    if len(images) < 8:  # a handful of images is quick: no bar
        return detect_boards(images, board_)
    with _progress() as bar:
        task = bar.add_task("finding the board", total=len(images))

        def on_view(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return detect_boards(images, board_, on_view)


def _print_camera_calibration(result) -> None:
    table = Table(title="reprojection error per view", title_justify="left")
    table.add_column("view", overflow="fold")
    table.add_column("used")
    table.add_column("RMS px", justify="right")
    table.add_column("why dropped", overflow="fold")
    for v in result.views:
        table.add_row(
            v.name,
            "yes" if v.used else "no",
            "-" if np.isnan(v.rms_px) else f"{v.rms_px:.3f}",
            v.reason or "",
        )
    console.print(table)
    K, D = result.K, result.D
    names = (
        ("k1", "k2", "k3", "k4") if result.model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    )
    console.print(
        f"{result.model} {result.width}x{result.height} from {len(result.used_views)} of "
        f"{len(result.views)} views: RMS {result.rms_px:.3f} px\n"
        f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f} px\n"
        f"  D  " + "  ".join(f"{n} {d:.5g}" for n, d in zip(names, D, strict=True)),
        highlight=False,
    )
    for note in result.notes:
        console.print(f"note: {note}", highlight=False)


@calibrate.command("pose")
@_rig_option("The rig to find the camera pose for (its intrinsics and pad size are used).")
@_video_option
@click.option(
    "--frame",
    type=click.IntRange(min=0),
    default=None,
    help="The frame to use, from 0. Default: frame 0, or the first of frames 0-4 where the "
    "pad is found.",
)
@_out_rig_option
def calibrate_pose(rig_path: Path, video: str, frame: int | None, out_path: Path | None) -> None:
    """Find the box frame's pose from the pad's four corners and write rvec/tvec into the rig.

    The pad is found by colour (pad.hsv_low/high), its corners to a small fraction of a pixel
    on its edges, and the pose by IPPE refined on the corners' reprojection error. The camera
    must see the whole pad, from the trainee's side (the pad's near side at the bottom of the
    image). Method and conventions: docs/pose.md.
    """
    from lapsight.calibration.pad_pose import pose_from_video
    from lapsight.camera import pose_from_config
    from lapsight.pose import pad
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    index, found = pose_from_video(video, rig_, frame)
    where = f"frame {index} of {video}"
    if frame is None and index > 0:
        where += f" (not in frames 0-{index - 1})" if index > 1 else " (not in frame 0)"
    _print_pad_pose(found, where)
    previous = pose_from_config(rig_.camera)
    if previous is not None:
        dc, da = pad.pose_difference(found.pose, previous)
        console.print(
            f"the rig's previous pose: camera centre {dc:.2f} mm away, rotation {da:.3f} deg apart"
        )
    if found.rms_px > pad.WARN_RMS_PX:
        err_console.print(
            _label(
                "warning:",
                "yellow",
                f"the corners fit a {rig_.pad.width_mm:g} x {rig_.pad.depth_mm:g} mm pad poorly "
                f"(RMS {found.rms_px:.2f} px): check pad.width_mm, pad.depth_mm and the camera's "
                "intrinsics",
            )
        )
    target = out_path or rig_path
    save_rig(pad.rig_with_pose(rig_, found.pose), target)
    console.print(f"pose written to {target}")


def _print_pad_pose(found, where: str) -> None:
    from lapsight.pose.pad import CORNER_NAMES

    def vec(v, digits: int) -> str:
        return "[" + ", ".join(f"{x:.{digits}f}" for x in v) + "]"

    console.print(f"pad found in {where}")
    table = Table(title="pad corners (raw image px)", title_justify="left")
    for col in ("corner", "u", "v", "reprojection error"):
        table.add_column(col, justify="left" if col == "corner" else "right")
    for name, (u, v), e in zip(CORNER_NAMES, found.corners_px, found.reprojection_px, strict=True):
        table.add_row(name, f"{u:.3f}", f"{v:.3f}", f"{e:.3f} px")
    console.print(table)
    console.print(
        f"reprojection error of the corners: RMS {found.rms_px:.3f} px, max "
        f"{found.reprojection_px.max():.3f} px"
    )
    console.print(f"rvec = {vec(found.pose.rvec, 6)} rad")
    console.print(f"tvec = {vec(found.pose.t, 3)} mm")
    console.print(
        f"camera centre {vec(found.centre_mm, 2)} mm (box frame): {found.height_mm:.2f} mm above "
        f"the pad, optical axis {found.tilt_deg:.2f} deg from vertical"
    )
    console.print(
        f"Euler angles {vec(found.euler_deg, 3)} deg: about box x, y, z from looking straight "
        "down (docs/pose.md)"
    )


@calibrate.command("trocars")
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="The rig: camera with its pose (or the pad in view), instruments with rough trocars.",
)
@click.option("--video", required=True, help="A clip in which each instrument is swept around.")
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the updated rig here instead of over --rig.",
)
@click.option(
    "--max-frames",
    type=click.IntRange(min=1),
    default=None,
    help="Use only the first N frames of the clip.",
)
def calibrate_trocars(
    rig_path: Path, video: str, out_path: Path | None, max_frames: int | None
) -> None:
    """Estimate each instrument's insertion point (trocar_mm) and its band's effective diameter
    (band_diameter_mm: the tape over the shaft) from a sweep clip.

    Neither hangs on the band's width: in every frame the plane through the camera and the
    band's image axis contains the trocar, and the planes meet in the camera-trocar line; the
    trocar's depth on it and the band's diameter are then fitted to every frame's corners,
    the band's length (marker.length_mm, measure it with a ruler) fixing the scale, and the
    touches of the pad fixing the depth.

    \b
    Record the clip so (about 15 s; `lapsight synth --scenario sweep` renders one):
      - sweep each instrument around its half of the box, near and far, high and low;
      - on the way, touch the pad with the tip at three places or more, and hold it still
        there for a second each (the pad's plane is known from its pose: where the tip rests
        on it pins how far along its line of sight the trocar lies);
      - hold still only on the pad.
    The rig's own trocars only tell the band's ends apart; a few centimetres off is fine.
    """
    from lapsight.calibration.trocars import trocars_from_video
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    cam = camera_from_config(rig_.camera)
    pose = pose_from_config(rig_.camera)
    if pose is None:
        from lapsight.pose.pad import ensure_pose

        first = _first_frames(video, 1)
        rig_, _ = ensure_pose(rig_, first[0], cam)
        pose = pose_from_config(rig_.camera)
    assert pose is not None  # ensure_pose gave the rig a pose (or raised)
    with _progress() as bar:
        task = bar.add_task("tracking the sweep", total=None)
        found = trocars_from_video(
            video,
            rig_,
            cam,
            pose,
            progress=lambda i, n: bar.update(task, completed=i, total=n),
            max_frames=max_frames,
        )
    table = Table(title="trocars (box frame, mm)", title_justify="left")
    cols = ("instrument", "trocar x y z", "sd x y z", "was", "band mm", "frames", "touches")
    for col in (*cols, "rms px"):
        table.add_column(col, justify="right")
    new = []
    notes = []
    for est, ins in zip(found, rig_.instruments, strict=True):
        m = ins.marker
        table.add_row(
            ins.name,
            " ".join(f"{v:.1f}" for v in est.trocar_mm),
            " ".join(f"{v:.2f}" for v in est.sd_mm),
            " ".join(f"{v:.1f}" for v in ins.trocar_mm),
            f"{est.band_diameter_mm:.3f} +- {est.band_diameter_sd_mm:.3f}",
            str(est.frames),
            f"{est.touches} of {est.still_spells}",
            f"{est.rms_px:.2f}",
        )
        if est.touches < 2:
            notes.append(
                f"{ins.name}: {est.touches} touch(es) of the pad found (still spells: "
                f"{est.still_spells}); the trocar's depth along the camera's line of sight then "
                "rests on the band's width and can be centimetres off. Record the sweep again, "
                "touching the pad with the tip and holding it still for a second at three "
                "places (see --help)"
            )
        fitted = est.band_diameter_mm
        band: float | None = fitted
        if not 0.9 * m.diameter_mm <= fitted <= 1.5 * m.diameter_mm:
            notes.append(
                f"{ins.name}: the band's fitted diameter {fitted:.2f} mm is not a tape over the "
                f"rig's {m.diameter_mm:g} mm shaft; not written (check diameter_mm and "
                "length_mm: measure the band with a ruler)"
            )
            band = m.band_diameter_mm
        marker = dataclasses.replace(m, band_diameter_mm=band)
        trocar = (float(est.trocar_mm[0]), float(est.trocar_mm[1]), float(est.trocar_mm[2]))
        new.append(dataclasses.replace(ins, trocar_mm=trocar, marker=marker))
    console.print(table)
    for note in notes:
        console.print(_label("warning:", "yellow", note))
    target = out_path or rig_path
    save_rig(dataclasses.replace(rig_, instruments=tuple(new)), target)
    console.print(f"trocar_mm and band_diameter_mm written to {target}")


# ----------------------------------------------------------------------------- evaluate --------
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


@cli.command(epilog=_EVALUATE_EPILOG)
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


# ----------------------------------------------------------------------------- bench -----------
_cache_option = click.option(
    "--cache",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("benchmarks/cache"),
    show_default=True,
    help="Where the rendered sessions are kept between runs.",
)


def _json_option(name: str):
    """``--json PATH``, by default benchmarks/results/NAME.json."""
    return click.option(
        "--json",
        "json_path",
        type=click.Path(dir_okay=False, path_type=Path),
        default=Path(f"benchmarks/results/{name}.json"),
        show_default=True,
        help="Where to write the results as JSON.",
    )


@cli.group()
def bench() -> None:
    """Benchmarks: tables on the terminal and JSON files (speed is never a timed test)."""


@bench.command("render")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [
        _resolution(c, p, x) for x in (v or ("640x480", "1280x720", "1920x1080"))
    ],
    help="Resolution to measure (repeat; default 640x480, 1280x720 and 1920x1080).",
)
@click.option(
    "--frames",
    type=click.IntRange(5, 10000),
    default=60,
    show_default=True,
    help="Frames rendered per resolution, spread over the suturing scenario.",
)
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=85, show_default=True)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=Path("benchmarks/results/render.json"),
    show_default=True,
    help="Where to write the results as JSON.",
)
def bench_render_cmd(
    resolutions: list[tuple[int, int]], frames: int, jpeg_quality: int, json_path: Path
) -> None:
    """Milliseconds per frame of the synthetic renderer (one core), with JPEG encoding and the
    baseline of ray-casting the whole frame."""

    from lapsight.bench.render import bench_render

    with err_console.status("measuring") as status:
        result = bench_render(
            resolutions, frames, jpeg_quality, progress=lambda msg: status.update(Text(msg))
        )
    table = Table(title="renderer, suturing scenario, one core", title_justify="left")
    # naive = ray-casting every pixel each frame, the baseline the cached background avoids
    for col in ("size", "setup s", "median ms", "p95 ms", "p99 ms", "jpeg ms", "naive ms", "gain"):
        table.add_column(col, justify="right")
    for row in result["results"]:
        r = row["render"]
        table.add_row(
            row["resolution"],
            f"{row['setup_s']:.2f}",
            f"{r['median_ms']:.1f}",
            f"{r['p95_ms']:.1f}",
            f"{r['p99_ms']:.1f}",
            f"{row['jpeg_encode']['median_ms']:.1f}",
            f"{row['full_frame_raycast_ms']:.0f}",
            f"{row['speedup_vs_full_frame']:.0f}x",
        )
    console.print(table)
    console.print(
        "median/p95/p99: render per frame; jpeg: encoding it; naive: ray-casting the "
        "whole frame (the baseline); gain: naive / median"
    )
    _write_json(json_path, result)


@bench.command("track")
@click.option(
    "--cache",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("benchmarks/cache"),
    show_default=True,
    help="Folder where the rendered sessions are kept between runs.",
)
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=60.0,
    show_default=True,
    help="How much of the ~344 s box-edges scenario to use.",
)
@click.option("--no-peers", is_flag=True, help="Skip the naive, CSRT and KCF baselines.")
@click.option("--speed-only", is_flag=True, help="Measure the speed part only.")
@_json_option("track")
def bench_track_cmd(
    cache: Path, box_seconds: float, no_peers: bool, speed_only: bool, json_path: Path
) -> None:
    """The 2D tracker against ground truth (box-edges and suturing at 1920x1080, JPEG 85) and
    against a naive full-frame detector and OpenCV's CSRT and KCF on the same frames; tracking
    speed at 640x480, 1280x720 and 1920x1080."""

    from lapsight.bench.track import bench_track

    with err_console.status("measuring") as status:
        res = bench_track(
            cache,
            box_seconds=box_seconds,
            peers=not no_peers,
            progress=lambda msg: status.update(Text(msg)),
            accuracy=not speed_only,
        )
    _print_track_bench(res)
    _write_json(json_path, res)


@bench.command("accuracy")
@_cache_option
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Use only the first N seconds of box-edges (default: all of it, ~344 s).",
)
@click.option("--no-realistic", is_flag=True, help="Skip the pose-from-pad and trocar runs.")
@click.option("--speed-only", is_flag=True, help="Measure the estimators' time only.")
@_json_option("accuracy")
def bench_accuracy_cmd(
    cache: Path, box_seconds: float | None, no_realistic: bool, speed_only: bool, json_path: Path
) -> None:
    """The tips in 3D against the robot through `lapsight evaluate`'s protocol: box-edges (all
    four boxes, both hands) at 1920x1080, 1280x720 and 640x480, JPEG 85, both estimators on the
    same frames; the suturing scenario's short gaps; the 3D estimation's time; and, at
    1920x1080, the camera pose from the pad and the trocars from `calibrate trocars`."""
    from lapsight.bench.accuracy import bench_accuracy

    with err_console.status("measuring") as status:
        res = bench_accuracy(
            cache,
            box_seconds=box_seconds,
            realistic=not no_realistic,
            progress=lambda msg: status.update(Text(msg)),
            speed_only=speed_only,
        )
    _write_json(json_path, res)
    _print_accuracy_bench(res)


def _xyz(v) -> str:
    return "/".join(f"{x:.2f}" for x in v) if v is not None else "-"


def _print_accuracy_bench(res: dict) -> None:
    """The tables of ``lapsight bench accuracy`` from its result."""
    if res.get("box_edges"):
        _print_box_edges(res)
    if res.get("suturing_gaps"):
        _print_gaps(res)
    _print_estimate_speed(res)
    _print_realistic(res)


def _print_box_edges(res: dict) -> None:
    t = Table(
        title="box-edges vs robot.csv, evaluate's protocol, detected frames (mm)",
        title_justify="left",
    )
    for col in ("size", "estimator", "max x", "y", "z", "RMSE x", "y", "z"):
        t.add_column(col, justify="right", no_wrap=True)
    for size, by in res["box_edges"].items():
        for name, r in by.items():
            d = r["detected"]
            t.add_row(
                size,
                name,
                *(f"{v:.3g}" for v in d["max_abs_mm"]),
                *(f"{v:.3g}" for v in d["rmse_mm"]),
            )
    console.print(t)


def _print_gaps(res: dict) -> None:
    g = Table(title="suturing: gaps up to 0.5 s (crossings, exit), mm x/y/z", title_justify="left")
    for col in ("estimator", "gap frames", "without position", "max", "RMSE"):
        g.add_column(col, justify="right")
    for name in [k for k in res["suturing_gaps"] if k != "gap_max_s"]:
        r = res["suturing_gaps"][name]
        g.add_row(
            name,
            str(r["gap_frames"]),
            str(r["gap_frames_without_position"]),
            _xyz(r["max_abs_mm"]),
            _xyz(r["rmse_mm"]),
        )
    console.print(g)


def _print_estimate_speed(res: dict) -> None:
    s = Table(
        title="3D estimation per instrument per frame (suturing 8 s, 1920x1080, best of 3)",
        title_justify="left",
    )
    for col in ("estimator", "median ms", "p99 ms", "every pass: median"):
        s.add_column(col, justify="right")
    for name, r in res["estimate_ms_per_instrument"].items():
        every = r.get("every_pass")
        s.add_row(
            name,
            f"{r['median_ms']:.3f}",
            f"{r['p99_ms']:.3f}",
            f"{every['median_ms']:.3f}" if every else "-",
        )
    console.print(s)


def _print_realistic(res: dict) -> None:
    if res.get("realistic"):
        r = res["realistic"]
        p, q = r["pose_from_pad"], r["pose_from_pad_and_trocars"]
        x = Table(title="model estimator, realistic set-ups, detected frames", title_justify="left")
        for col in ("set-up", "max mm x/y/z", "RMSE mm x/y/z", "note"):
            x.add_column(col, justify="right")
        x.add_row(
            "pose from the pad",
            _xyz(p["model"]["detected"]["max_abs_mm"]),
            _xyz(p["model"]["detected"]["rmse_mm"]),
            f"camera centre off by {p['camera_centre_error_mm']:.2f} mm, "
            f"{p['rotation_error_deg']:.3f} deg",
        )
        x.add_row(
            "+ trocars calibrated",
            _xyz(q["model"]["detected"]["max_abs_mm"]),
            _xyz(q["model"]["detected"]["rmse_mm"]),
            "trocars off by "
            + ", ".join(f"{k} {v:.1f} mm" for k, v in q["trocar_error_mm"].items()),
        )
        console.print(x)


def _variant_list(ctx, param, value: str) -> list[int]:
    """``0-23`` or ``0,3,5-7`` -> [0, 1, ...]."""
    out: list[int] = []
    try:
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise click.BadParameter(
            f"{value!r}: give variant numbers like 0-23 or 0,3,5-7 (whole numbers >= 0)"
        ) from None
    if not out or min(out) < 0:
        raise click.BadParameter(f"{value!r}: give at least one variant number >= 0")
    return sorted(set(out))


@bench.command("robustness")
@_cache_option
@click.option(
    "--variants",
    default="0-23",
    show_default=True,
    callback=_variant_list,
    help="Which variants of `lapsight synth --variant N` to run: 0-23 or 0,3,5-7.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=5.0),
    default=60.0,
    show_default=True,
    help="How much of each variant's robot-like edge traces to render and track.",
)
@click.option("--no-b", "no_b", is_flag=True, help="Skip setting B (the calibrated trocars).")
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Variants rendered and tracked at once, one process (one core) each.",
)
@_json_option("robustness")
def bench_robustness_cmd(
    cache: Path, variants: list[int], seconds: float, no_b: bool, jobs: int, json_path: Path
) -> None:
    """The 3D on box trainers it was never tuned on: every variant of `lapsight synth
    --variant N` (camera model, optics, tape over the shaft, trocar placement, light, JPEG,
    distractors), tracked offline and live (the station's 3D readout, 3 frames late), with absolute
    errors against the truth.

    Setting A is the rig a careful user writes (the true trocars, the shaft's diameter, the
    camera pose from the pad); setting B takes the trocars and the bands' diameters from
    `calibrate trocars` on the variant's sweep clip. The seed paper's estimator runs on the
    same frames. Renders are cached (a first full run renders 24 x 72 s of video: allow an
    hour on one core, or use --jobs 2). A table per variant, the targets checked, the worst
    variant, and JSON."""
    from lapsight.bench.robustness import bench_robustness

    with _progress() as bar:
        task = bar.add_task("variants", total=len(variants))
        res = bench_robustness(
            cache,
            variants,
            seconds=seconds,
            setting_b=not no_b,
            jobs=jobs,
            progress=lambda msg: bar.update(task, description=msg),
            on_result=lambda r: bar.advance(task),
        )
    _write_json(json_path, res)
    _print_robustness_bench(res)
    if res["summary"]["failed"]:
        from lapsight.errors import LapsightError

        raise LapsightError(
            f"variants {res['summary']['failed']} failed (their errors are in {json_path}); "
            "the others' results are kept"
        )


def _print_robustness_bench(res: dict) -> None:
    """The tables of ``lapsight bench robustness`` from its result: per variant the worst axis
    of each figure (the JSON has every axis and each instrument)."""

    def worst(v) -> str:
        return f"{max(v):.2f}" if v is not None else "-"

    a = Table(
        title="setting A: the user's rig (true trocars, shaft diameter, pose from the pad); "
        "mm, worst axis; live: the live station's max (3 frames late), diam: the band "
        "diameter's error, FD: false detections, miss: targets missed",
        title_justify="left",
        box=box.SIMPLE,
        padding=(0, 1),
        pad_edge=False,
    )
    # live: the live station's 3D readout's max; diam: the worst band diameter error; FD: false
    # detections; miss: how many of the variant's targets were missed.
    cols = ("n", "cam", "size", "det%", "RMSE", "max", "live", "ray%", "diam", "3D%", "FD",
            "miss")  # fmt: skip
    for col in cols:
        a.add_column(col, justify="right")
    b = Table(
        title="the seed paper's estimator (setting A) and setting B (trocars and band "
        "diameters from calibrate trocars); mm, worst axis",
        title_justify="left",
        box=box.SIMPLE,
        padding=(0, 1),
        pad_edge=False,
    )
    for col in ("n", "paper RMSE", "paper max", "B trocar", "B band", "B RMSE", "B max", "B ray%"):
        b.add_column(col, justify="right")
    for r in res["variants"]:
        if "error" in r:
            a.add_row(str(r["variant"]), Text("failed", style="red"), r["error"][:60])
            continue
        m, c, p = (r["A"][k]["both"] for k in ("model", "model-live", "paper"))
        diam = r["A"]["diameter"].values()
        misses = sum(not ok for ok in r["checks"].values())
        a.add_row(
            str(r["variant"]),
            "fish" if r["model"] == "fisheye" else "pin",
            f"{r['resolution'][1]}p",
            f"{100 * m['detection']:.1f}",
            worst(m["rmse_mm"]),
            worst(m["max_mm"]),
            worst(c["max_mm"]),
            f"{m['ray_bias_pct']:+.2f}",
            f"{max(abs(d['error_mm']) for d in diam):.3f}",
            f"{100 * m['coverage']:.1f}",
            str(m["false_detections"]),
            "-" if not r["checks"] else ("ok" if not misses else str(misses)),
        )
        B = r.get("B")
        bm = B["model"]["both"] if B else None
        b.add_row(
            str(r["variant"]),
            worst(p["rmse_mm"]),
            worst(p["max_mm"]),
            f"{max(B['trocar_error_mm'].values()):.1f}" if B else "-",
            " ".join(f"{v:.2f}" for v in B["calibrated_diameter_mm"].values()) if B else "-",
            worst(bm["rmse_mm"]) if bm else "-",
            worst(bm["max_mm"]) if bm else "-",
            f"{bm['ray_bias_pct']:+.2f}" if bm else "-",
        )
    console.print(a)
    if b.row_count:
        console.print(b)
    s = res["summary"]
    verdict = (
        "every target met"
        if s["all_targets_met"]
        else "targets missed: " + "; ".join(f"{k} in {v}" for k, v in s["misses"].items())
    )
    worst_max = s["worst_offline_max_mm"]
    console.print(
        f"{s['variants']} variants ({s['hd_variants']} at 1280x720 or above); worst: variant "
        f"{s['worst_variant']} (offline max {worst_max:.2f} mm); {verdict}"
        if worst_max is not None
        else f"{s['variants']} variants; {verdict}",
        highlight=False,
    )


@bench.command("assess")
@_cache_option
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Use only the first N seconds of box-edges (default: all of it, ~344 s).",
)
@_json_option("assess")
def bench_assess_cmd(cache: Path, box_seconds: float | None, json_path: Path) -> None:
    """The online assessor's cost per frame (two instruments) and the metrics of tracked
    sessions against the truth's (box-edges and suturing at 1920x1080): path length within
    3 %, SPARC and LDLJ within 5 %."""
    from lapsight.bench.assess import bench_assess

    with err_console.status("measuring") as status:
        res = bench_assess(
            cache, box_seconds=box_seconds, progress=lambda m: status.update(Text(m))
        )
    _write_json(json_path, res)
    c = res["online_cost"]
    t = Table(title="online assessor, two instruments, per frame", title_justify="left")
    for col in ("median ms", "p99 ms", "target", "offline metrics (baseline), ms/frame"):
        t.add_column(col, justify="right")
    base = res["agreement"].get("box-edges", {}).get("offline_metrics_ms_per_frame")
    t.add_row(
        f"{c['median_ms']:.4f}",
        f"{c['p99_ms']:.4f}",
        f"<= {res['online_target_ms']} ms",
        f"{base:.4f}" if base is not None else "-",
    )
    console.print(t)
    a = Table(title="tracked vs truth, 1920x1080", title_justify="left")
    for col in ("session", "metric", "tracked", "truth", "difference", "target", "ok"):
        a.add_column(col, justify="right")
    for sc, r in res["agreement"].items():
        for key, m in r["metrics"].items():
            rel = m.get("relative_difference")
            a.add_row(
                sc,
                key,
                f"{m['tracked']:.4g}" if m.get("tracked") is not None else "-",
                f"{m['truth']:.4g}" if m.get("truth") is not None else "-",
                f"{100 * rel:+.1f} %" if rel is not None else "-",
                f"{100 * m['target']:.0f} %" if m.get("target") is not None else "",
                {True: "yes", False: "NO", None: "-"}[m.get("within_target")],
            )
    console.print(a)
    b = Table(
        title="baseline: the truth blanked where the tip is out of view, vs the whole truth",
        title_justify="left",
    )
    for col in ("session", "metric", "default bridge", "1 s bridge"):
        b.add_column(col, justify="right")
    for sc, r in res["agreement"].items():
        seen = r.get("truth_in_view", {})
        cells = {label: seen.get(label, {}) for label in ("default bridge", "1 s bridge")}
        for key in cells["default bridge"]:
            row = []
            for label in cells:
                rel = cells[label].get(key, {}).get("relative_difference")
                row.append(f"{100 * rel:+.1f} %" if rel is not None else "-")
            b.add_row(sc, key, *row)
    console.print(b)


@bench.command("edges")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [_resolution(c, p, x) for x in (v or ("1280x720", "1920x1080"))],
    help="Resolution (repeat; default 1280x720 and 1920x1080). The first gets every blur and "
    "lighting, the others the default lighting.",
)
@click.option(
    "--frames",
    type=click.IntRange(8, 10000),
    default=200,
    show_default=True,
    help="Frames per band at the first resolution, default lighting, every blur sigma.",
)
@click.option(
    "--lighting-frames",
    type=click.IntRange(8, 10000),
    default=80,
    show_default=True,
    help="Frames per band under each other lighting.",
)
@click.option(
    "--large-frames",
    type=click.IntRange(8, 10000),
    default=40,
    show_default=True,
    help="Frames per band at the other resolutions.",
)
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=None, help="JPEG, if any.")
@_json_option("edges")
def bench_edges_cmd(
    resolutions: list[tuple[int, int]],
    frames: int,
    lighting_frames: int,
    large_frames: int,
    jpeg_quality: int | None,
    json_path: Path,
) -> None:
    """The corner finder's bias under optical blur (sigma 0-1.2 px, in linear light) and
    lighting (light direction, ambient, exposure +-1 stop, band colours) on box-edges frames:
    per band the signed width and length bias and each corner's along and across bias."""
    from lapsight.bench.edges import bench_edges, worst

    with err_console.status("measuring") as status:
        res = bench_edges(
            resolutions,
            frames=frames,
            lighting_frames=lighting_frames,
            large_frames=large_frames,
            jpeg_quality=jpeg_quality,
            progress=lambda msg: status.update(Text(msg)),
        )
    table = Table(
        title="corner bias (measured - truth), px; along + toward the distal end, across + "
        "outward; c0 c1 distal, c2 c3 proximal",
        title_justify="left",
    )
    for col in ("size", "lighting", "blur", "band", "frames", "width", "length", "along c0..c3",
                "across c0..c3"):  # fmt: skip
        table.add_column(col, justify="right")
    for row in res["results"]:
        for sig, by in row["by_sigma"].items():
            for band, r in by.items():
                if r is None:
                    table.add_row(row["resolution"], row["lighting"]["name"], sig, band, "0")
                    continue
                table.add_row(
                    row["resolution"],
                    row["lighting"]["name"],
                    sig,
                    band,
                    str(r["frames"]),
                    f"{r['width_bias_px']:+.3f} ({r['width_bias_pct']:+.2f} %)",
                    f"{r['length_bias_px']:+.3f} ({r['length_bias_pct']:+.2f} %)",
                    " ".join(f"{v:+.2f}" for v in r["along_bias_px"]),
                    " ".join(f"{v:+.2f}" for v in r["across_bias_px"]),
                )
    console.print(table)
    w = worst(res)
    console.print(
        f"worst: width {w['width_bias_px']:.3f} px ({w['width_bias_pct']:.2f} %), length "
        f"{w['length_bias_px']:.3f} px ({w['length_bias_pct']:.2f} %), corner along "
        f"{w['along_bias_px']:.3f} px, across {w['across_bias_px']:.3f} px"
    )
    _write_json(json_path, res)


@bench.command("live")
@_cache_option
@_json_option("live")
def bench_live_cmd(cache: Path, json_path: Path) -> None:
    """The live station end to end on loopback (sender -> TCP JPEG -> station): the paper's
    Figure 9 (processed fps and detection rate against JPEG quality, 1920x1080), the latency
    from capture to result at 25 fps, and the highest input rate with no drops per size."""
    from lapsight.bench.live import bench_live

    with err_console.status("measuring") as status:
        res = bench_live(cache, progress=lambda m: status.update(Text(m)))
    _write_json(json_path, res)
    f9 = Table(title="Figure 9 on loopback: suturing, 1920x1080", title_justify="left")
    for col in ("JPEG quality", "processed fps", "detection rate", "dropped", "latency median ms"):
        f9.add_column(col, justify="right")
    for q, r in res["figure9"].items():
        lat = r["latency_ms"]
        f9.add_row(
            q,
            f"{r['fps_processed']:.1f}",
            f"{100 * r['detection_rate']:.2f} %" if r.get("detection_rate") is not None else "-",
            str(r["dropped"] + r["missing"]),
            f"{lat['median_ms']:.1f}" if lat else "-",
        )
    console.print(f9)
    lt = Table(title="latency at 25 fps, capture to result", title_justify="left")
    cols = ("size", "median ms", "p99 ms", "events: median", "p99", "3D readout: median", "p99",
            "dropped", "frames")  # fmt: skip
    for col in cols:
        lt.add_column(col, justify="right")
    for size, r in res["latency"].items():
        lat, ev, ro = r["latency_ms"], r["event_latency_ms"], r.get("readout_latency_ms")
        lt.add_row(
            size,
            f"{lat['median_ms']:.1f}",
            f"{lat['p99_ms']:.1f}",
            f"{ev['median_ms']:.1f}" if ev else "-",
            f"{ev['p99_ms']:.1f}" if ev else "-",
            f"{ro['median_ms']:.1f}" if ro else "-",
            f"{ro['p99_ms']:.1f}" if ro else "-",
            str(r["dropped"] + r["missing"]),
            f"{r['processed']}/{r['sent']}",
        )
    console.print(lt)
    mr = Table(title="highest input rate with no drops", title_justify="left")
    for col in ("size", "fps"):
        mr.add_column(col, justify="right")
    for size, r in res["max_rate"].items():
        mr.add_row(size, str(r["highest_fps_without_drops"] or "< 25"))
    console.print(mr)


def _write_json(path: Path, result: dict) -> None:
    """Write a benchmark's result as JSON; an unwritable path is a clear error."""
    import json

    from lapsight.sinks.outputs import writing

    with writing(path, "results", "--json"):
        path.write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"JSON: {path}")


def _print_track_bench(res: dict) -> None:
    """The tables of ``lapsight bench track`` from its result."""
    acc = Table(title="accuracy, 1920x1080, JPEG 85", title_justify="left")
    for col in (
        "scenario",
        "corner err median px",
        "p95 px",
        "detection rate",
        "gaps <= 0.5 s: centroid err median px",
        "frames given",
        "every hidden frame: centroid err median px",
        "swaps",
    ):
        acc.add_column(col, justify="right")
    for sc, r in res["accuracy"].items():
        ce, ge, he = (
            r["corner_error_px"],
            r["gap_centroid_error_px"],
            r["hidden_centroid_error_px"],
        )
        acc.add_row(
            sc,
            f"{ce['median_px']:.3f}" if ce else "-",
            f"{ce['p95_px']:.3f}" if ce else "-",
            f"{100 * r['detection_rate']:.2f} %",
            f"{ge['median_px']:.2f}" if ge else "-",
            f"{r['gap_frames_with_position']}/{r['gap_frames']}",
            f"{he['median_px']:.2f}" if he else "-",
            str(r["identity_swaps"]),
        )
    console.print(acc)
    if res["peers"]:
        peers = Table(
            title="side by side, same frames (centroid error on visible frames)",
            title_justify="left",
        )
        for col in (
            "scenario",
            "method",
            "centroid err median px",
            "p95 px",
            "frames without estimate",
            "fps (tracking only)",
        ):
            peers.add_column(col, justify="right")
        for sc, methods in res["peers"].items():
            ours = res["accuracy"][sc]
            peers.add_row(
                sc, "lapsight (corner mean)", "see corner error", "", "", f"{ours['fps']:.0f}"
            )
            for name, r in methods.items():
                ce = r["centroid_error_px"]
                peers.add_row(
                    sc,
                    name,
                    f"{ce['median_px']:.2f}" if ce else "-",
                    f"{ce['p95_px']:.2f}" if ce else "-",
                    str(r["visible_frames_without_estimate"]),
                    f"{r['fps']:.0f}",
                )
        console.print(peers)
    paper = Table(
        title="corner finding in the same windows: ours vs the paper's Canny + Hough",
        title_justify="left",
    )
    for col in ("scenario", "method", "corner err median px", "p95 px", "failed"):
        paper.add_column(col, justify="right")
    for sc, r in res["accuracy"].items():
        ce, he = r["corner_error_px"], r["paper_hough_corner_error_px"]
        paper.add_row(
            sc,
            "lapsight sub-pixel edges",
            f"{ce['median_px']:.3f}" if ce else "-",
            f"{ce['p95_px']:.3f}" if ce else "-",
            "0",
        )
        paper.add_row(
            sc,
            "paper: Canny + Hough",
            f"{he['median_px']:.3f}" if he else "-",
            f"{he['p95_px']:.3f}" if he else "-",
            str(r["paper_hough_failed"]),
        )
    console.print(paper)
    speed = Table(
        title="speed, suturing, both instruments, one core (per frame: best of 3 passes)",
        title_justify="left",
    )
    for col in (
        "size",
        "median ms",
        "p95",
        "p99",
        "all: median",
        "all: p99",
        "decode fps",
        "+track fps",
        "ratio",
    ):
        speed.add_column(col, justify="right", no_wrap=col == "size")
    for size, r in res["speed"].items():
        speed.add_row(
            size,
            f"{r['track_ms']['median_ms']:.2f}",
            f"{r['track_ms']['p95_ms']:.2f}",
            f"{r['track_ms']['p99_ms']:.2f}",
            f"{r['track_ms_every_pass']['median_ms']:.2f}",
            f"{r['track_ms_every_pass']['p99_ms']:.2f}",
            f"{r['decode_only_fps']:.0f}",
            f"{r['decode_and_track_fps']:.0f}",
            f"{r['throughput_ratio']:.2f}",
        )
    console.print(speed)


# ---- assess ----------------------------------------------------------------------------------
# Skill assessment: `assess` (metrics, feedback replay, score, sessions database, report),
# `reference build` and `history`. The work is done in lapsight.assessment and
# lapsight.sinks.report; this block only wires it.

_ASSESS_EPILOG = """\b
What it does:
  1. the metrics of TRAJ (docs/metrics.md), against the task's target time;
  2. with --rig: replays TRAJ frame by frame through the online assessor
     for the feedback events (without a rig: no events, and the metrics
     that need one are reported missing with the reason);
  3. scores the session against the task's expert reference, if one was
     built ('lapsight reference build --task T');
  4. stores the session in the sessions database (with --trainee, unless
     --no-save);
  5. writes the HTML report (--out) and, with --json, the same figures.

\b
Verdict: a session is at expert level when every key metric is at or
better than the expert mean minus 1 sd; a trainee is proficient after 2
consecutive sessions at expert level (lapsight.assessment.reference).
If the database is locked or damaged the report and JSON are still
written, the session is not stored, and the exit code is 1.
"""


def _db_option(f):
    return click.option(
        "--db",
        "db_path",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="The sessions database (default: $LAPSIGHT_DB, else sessions.sqlite in the user "
        "data folder).",
    )(f)


@cli.command(epilog=_ASSESS_EPILOG)
@click.argument("trajectory", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The rig (pad, regions, feedback thresholds). Optional: without it the metrics that "
    "need none are computed and there are no feedback events.",
)
@click.option(
    "--task",
    default="free",
    show_default=True,
    help="suturing, peg-transfer, pattern-cutting or free.",
)
@click.option(
    "--trainee", default=None, help="Who did the session; without it the session is not stored."
)
@click.option(
    "--role",
    type=click.Choice(["trainee", "expert"]),
    default="trainee",
    show_default=True,
    help="expert: the session counts towards the task's reference.",
)
@_db_option
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The HTML report (default: TRAJECTORY's name + .report.html, beside it).",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the metrics, events, score and proficiency as JSON.",
)
@click.option("--no-save", is_flag=True, help="Do not store the session in the database.")
def assess(
    trajectory: Path,
    rig_path: Path | None,
    task: str,
    trainee: str | None,
    role: str,
    db_path: Path | None,
    out_path: Path | None,
    json_path: Path | None,
    no_save: bool,
) -> None:
    """Assess a session: metrics, feedback events, score against the experts, learning curve,
    and a self-contained HTML report."""
    from lapsight.scoring import assess_trajectory

    bar = _progress()  # shown from the replay's first step on (errors before it stay one line)
    job = None

    def step(i: int, n: int) -> None:
        nonlocal job
        if job is None:
            bar.start()
            job = bar.add_task("feedback replay", total=n)
        bar.update(job, completed=i, total=n)

    try:
        res = assess_trajectory(
            trajectory,
            rig_path=rig_path,
            task=task,
            trainee=trainee,
            role=role,
            db_path=db_path,
            out_html=out_path,
            save=not no_save,
            progress=step,
        )
    finally:
        bar.stop()
    for step_name, secs in res.timings_s.items():
        console.print(f"{step_name}: {secs:.2f} s")
    console.print(f"report: {res.report}")
    if json_path is not None:
        _write_json(json_path, res.summary)
    _print_assessment(res.metrics, res.score, res.proficiency, res.session_id)
    if res.db_error is not None:
        written = "the report and JSON were" if json_path is not None else "the report was"
        raise type(res.db_error)(f"{res.db_error} ({written} written; the session was not stored)")


def _by_owner(keys) -> dict[str, list[str]]:
    """Flat metric keys (``left.sparc``) grouped by instrument or ``bimanual``, in order."""
    groups: dict[str, list[str]] = {}
    for key in dict.fromkeys(keys):
        owner, _, name = key.rpartition(".")
        groups.setdefault(owner, []).append(name)
    return groups


def _print_assessment(metrics, sc, prof, session_id) -> None:
    """The metrics (against the reference when there is one) and the verdict."""
    table = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False)
    table.add_column("metric", no_wrap=True)
    table.add_column("value", justify="right", no_wrap=True)
    if sc is not None:
        table.add_column("expert mean ± sd", justify="right", no_wrap=True)
        table.add_column("% exp.", justify="right", no_wrap=True)
        table.add_column("z", justify="right", no_wrap=True)
        table.add_column("verdict", no_wrap=True)
    verdict: dict[bool | None, Text | str] = {
        True: Text("expert", style="green"),
        False: Text("below", style="red"),
        None: "-",
    }
    flat = metrics.flat()
    for owner, names in _by_owner([*flat, *metrics.missing]).items():
        table.add_row(Text(owner, style="bold"))
        for i, name in enumerate(names):
            key = f"{owner}.{name}"
            unit = metrics.units.get(name, "")
            value = f"{flat[key]:.4g} {unit}".strip() if key in flat else "missing"
            cells: list[Text | str] = [name, value]
            ms = sc.get(key) if sc is not None else None
            if ms is not None:
                cells += [
                    f"{ms.mean:.4g} ± {ms.sd:.2g}",
                    "-" if ms.percent is None else f"{ms.percent:.0f} %",
                    "-" if ms.z is None else f"{ms.z:+.2f}",
                    verdict[ms.at_expert_level],
                ]
            table.add_row(*cells, end_section=i == len(names) - 1)
    console.print(table)
    for key, reason in metrics.missing.items():
        console.print(f"missing {key}: {reason}", highlight=False)
    if sc is None:
        console.print("no expert reference for this task: no verdict")
    elif sc.at_expert_level:
        console.print(Text("at expert level", style="green"))
    else:
        console.print("not at expert level: " + "; ".join(sc.failing), highlight=False)
    if prof is not None and prof.proficient:
        console.print(
            f"proficient since session {prof.reached_at} (now {prof.streak} consecutive at "
            "expert level)"
        )
    elif prof is not None:
        console.print(
            f"not yet proficient: {prof.streak} of {prof.required} consecutive sessions at "
            "expert level"
        )
    if session_id is not None:
        console.print(f"stored as session {session_id}")


@cli.group("reference")
def reference_group() -> None:
    """Expert references: per-metric values derived from the experts' sessions of a task."""


@reference_group.command("build")
@click.option("--task", required=True, help="The task whose expert sessions to use.")
@_db_option
def reference_build(task: str, db_path: Path | None) -> None:
    """Build (or rebuild) a task's reference from its expert sessions in the database, and
    store it there: per metric the experts' mean, sd and count."""
    from lapsight.assessment.reference import build_reference
    from lapsight.assessment.sessions import open_db

    with open_db(db_path) as db:
        ref = build_reference(db, task)
        where = db.path
    table = Table(
        title=f"{ref.task}: reference from {len(ref.session_ids)} expert sessions "
        f"({', '.join(ref.experts)})",
        title_justify="left",
        box=box.SIMPLE_HEAD,
    )
    table.add_column("metric", no_wrap=True)
    table.add_column("mean ± sd", justify="right", no_wrap=True)
    table.add_column("n", justify="right", no_wrap=True)
    for col in ("unit", "better", "key"):
        table.add_column(col, no_wrap=True)
    for owner, names in _by_owner(ref.values).items():
        table.add_row(Text(owner, style="bold"))
        for i, name in enumerate(names):
            v = ref.values[f"{owner}.{name}"]
            table.add_row(
                name,
                f"{v.mean:.4g} ± {v.sd:.2g}",
                f"{v.n} (-{v.trimmed})" if v.trimmed else str(v.n),
                v.unit,
                v.better or "-",
                "yes" if v.key else "",
                end_section=i == len(names) - 1,
            )
    console.print(table)
    console.print(f"stored in {where}")


@cli.command()
@click.option("--trainee", required=True, help="Whose sessions to list.")
@click.option("--task", default=None, help="Only this task (default: every task, one table each).")
@_db_option
def history(trainee: str, task: str | None, db_path: Path | None) -> None:
    """The learning curve: a trainee's sessions, oldest first, with the key metrics and, where
    the task has a reference, the verdict of each session and the proficiency."""
    from lapsight.assessment.reference import (
        is_key_metric,
        load_reference,
        proficiency,
        score_sessions,
    )
    from lapsight.assessment.sessions import (
        DatabaseError,
        default_db_path,
        learning_curve,
        open_db,
        sessions_of,
    )
    from lapsight.assessment.tasks import get_task

    task_name = get_task(task).name if task is not None else None
    db_file = db_path if db_path is not None else default_db_path()
    if not db_file.exists():
        raise DatabaseError(
            f"{db_file}: no sessions database yet; assess a session with 'lapsight assess TRAJ "
            "--trainee NAME' to start one, or pass --db"
        )
    with open_db(db_file) as db:
        if task_name is None:
            tasks = list(dict.fromkeys(s.task for s in sessions_of(db, trainee)))
        else:
            tasks = [task_name]
        curves = {t: learning_curve(db, trainee, t) for t in tasks}
        references = {t: load_reference(db, t) for t in tasks}
    if not any(curves.values()):
        where = f" on task {task_name}" if task_name else ""
        console.print(f"no sessions of {trainee!r}{where} in {db_file}")
        return
    for t, curve in curves.items():
        ref = references[t]
        scores = score_sessions(curve, ref) if ref is not None else []
        table = _history_table(f"{trainee}: {t}", curve, scores, is_key_metric)
        console.print(table)
        if ref is None:
            console.print(
                f"no reference for {t}: build one with 'lapsight reference build --task {t}'"
            )
        else:
            p = proficiency([sc.at_expert_level for sc in scores])
            if p.proficient:
                console.print(f"proficient since session {p.reached_at}")
            else:
                console.print(
                    f"not yet proficient: {p.streak} of {p.required} consecutive sessions at "
                    "expert level"
                )


def _history_table(title: str, curve, scores, is_key_metric) -> Table:
    """One row per session: date, then each key metric with the instruments' values stacked in
    one cell (one line each, in the order the caption says), and the verdict (the role too when
    some sessions were recorded as an expert's)."""
    keys = list(dict.fromkeys(k for s in curve for k in (*s.metrics, *s.missing)))
    keys = [k for k in keys if is_key_metric(k)]
    owners = list(dict.fromkeys(k.rpartition(".")[0] for k in keys))
    names = list(dict.fromkeys(k.rpartition(".")[2] for k in keys))
    columns = [(n, [o for o in owners if f"{o}.{n}" in keys]) for n in names]
    hands = [o for o in owners if o != "bimanual"]
    with_role = any(s.role != "trainee" for s in curve)
    table = Table(
        title=title,
        title_justify="left",
        caption=f"per-instrument values, one line each: {', '.join(hands)}"
        if len(hands) > 1
        else None,
        caption_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
    )
    table.add_column("#", justify="right", no_wrap=True)
    table.add_column("date (UTC)", no_wrap=True)
    if with_role:
        table.add_column("role", no_wrap=True)
    for name, _who in columns:
        table.add_column(name.replace("_", "\n"), justify="right", no_wrap=True)
    table.add_column("verdict", no_wrap=True)
    for i, s in enumerate(curve, start=1):
        verdict: Text | str = "-"
        if scores:
            verdict = Text("expert", style="green") if scores[i - 1].at_expert_level else "below"
        cells = [
            "\n".join(
                f"{s.metrics[f'{o}.{name}']:.3g}" if f"{o}.{name}" in s.metrics else "-"
                for o in who
            )
            for name, who in columns
        ]
        role = [s.role] if with_role else []
        table.add_row(str(i), s.date_utc[:16].replace("T", " "), *role, *cells, verdict)
    return table


# ---- end assess ------------------------------------------------------------------------------


# ---- stream ----------------------------------------------------------------------------------
@cli.command("stream")
@click.option(
    "--source",
    required=True,
    help="A camera index (0) or /dev/video path, a video file, an image folder, an HTTP MJPEG "
    "or RTSP URL, or tcp://HOST:PORT.",
)
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=5555,
    show_default=True,
    help="TCP port to serve on (0: any free port; the one chosen is printed).",
)
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to listen on: 127.0.0.1 for this computer only, 0.0.0.0 for every network.",
)
@click.option(
    "--jpeg-quality",
    type=click.IntRange(1, 100),
    default=85,
    show_default=True,
    help="JPEG quality of the frames sent (1 smallest .. 100 best).",
)
@click.option("--loop", is_flag=True, help="Play a video file or image folder again at its end.")
@click.option(
    "--wait-for-client", is_flag=True, help="Hold a file's first frame until a client connects."
)
def stream(
    source: str, port: int, host: str, jpeg_quality: int, loop: bool, wait_for_client: bool
) -> None:
    """Serve a camera or a file as the TCP JPEG stream the station reads with
    --source tcp://HOST:PORT.

    Runs beside the camera (on the box trainer's small computer). Each frame is a 28-byte
    header (magic LSJ1, JPEG length, capture time, frame index, width, height) and the JPEG
    (docs/stream.md). A file is played at its own frame rate; a client that reads too slowly
    is sent the newest frames and the others are dropped for it, never holding up capture.
    Prints a line per client that connects or leaves; Ctrl+C stops.
    """
    from lapsight.errors import SourceError
    from lapsight.sources.stream import StreamServer

    def say(message: str) -> None:
        console.print(message, highlight=False, soft_wrap=True)

    server = StreamServer.for_source(
        source,
        loop=loop,
        on_source_event=say,
        host=host,
        port=port,
        jpeg_quality=jpeg_quality,
        wait_for_client=wait_for_client,
        on_event=lambda event: say(event.message),
    )
    with server:
        server.start()
        say(
            f"serving {source} as JPEG (quality {jpeg_quality}) on {server.address}; "
            f"read it with --source {server.address}; Ctrl+C stops"
        )
        if host not in ("127.0.0.1", "localhost", "::1"):
            say(
                f"note: on {host} anyone who can reach this port can watch the stream (it has "
                "no access control); serve on a private network only"
            )
        server.wait()
        st = server.stats()
    if st.error:
        raise SourceError(f"{source}: {st.error}")
    say(
        f"the source ended: {st.frames_captured} frames, {st.frames_skipped} without an image, "
        f"{st.bytes_encoded / max(st.frames_captured - st.frames_skipped, 1) / 1024:.0f} KiB "
        f"a frame, {st.clients_served} clients served"
    )


@bench.command("stream")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [
        _resolution(c, p, x) for x in (v or ("640x480", "1280x720", "1920x1080"))
    ],
    help="Resolution to measure (repeat; default 640x480, 1280x720 and 1920x1080).",
)
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=85, show_default=True)
@click.option(
    "--seconds",
    type=click.FloatRange(0.5, 600),
    default=4.0,
    show_default=True,
    help="How long each of the two runs streams.",
)
@click.option(
    "--fps",
    type=click.FloatRange(1, 240),
    default=25.0,
    show_default=True,
    help="Frame rate of the paced run (latency).",
)
@_json_option("stream")
def bench_stream_cmd(
    resolutions: list[tuple[int, int]],
    jpeg_quality: int,
    seconds: float,
    fps: float,
    json_path: Path,
) -> None:
    """The TCP JPEG stream on loopback: JPEG size, encode and decode time, the most frames per
    second it carries (reader decoding every frame, no tracking), and the latency from capture
    to the decoded frame in the reader at --fps."""
    from lapsight.bench.stream import bench_stream

    with err_console.status("measuring") as status:
        res = bench_stream(
            resolutions, jpeg_quality, seconds, fps, progress=lambda msg: status.update(Text(msg))
        )
    table = Table(
        title=f"TCP JPEG stream on loopback, JPEG {jpeg_quality}",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        padding=(0, 0, 0, 1),
        pad_edge=False,
    )
    for col in (
        "size",
        "KiB",
        "encode\nms",
        "decode\nms",
        "max\nfps in",
        "max fps\ndecoded",
        "Mbit/s",
        "latency\nms",
        "p99\nms",
        "drop",
        "miss",
    ):
        table.add_column(col, justify="right", no_wrap=True)
    for r in res["results"]:
        fast, paced = r["as_fast_as_possible"], r["paced"]
        table.add_row(
            r["resolution"],
            f"{r['jpeg_kib_median']:.0f}",
            f"{r['encode']['median_ms']:.1f}",
            f"{r['decode']['median_ms']:.1f}",
            f"{fast['received_fps']:.0f}",
            f"{fast['decoded_fps']:.0f}",
            f"{fast['mbit_per_s']:.0f}",
            f"{paced['latency']['median_ms']:.1f}",
            f"{paced['latency']['p99_ms']:.1f}",
            str(paced["dropped"]),
            str(paced["missing"]),
        )
    console.print(table)
    console.print(
        "encode/decode: median per frame; max fps with the sender encoding flat out: frames "
        "the reader received, and decoded (the newest each time); latency, paced at "
        f"{fps:g} fps: capture timestamp to the decoded frame in the reader (encode + send + "
        "receive + decode), median and p99, with the frames dropped and missing"
    )
    _write_json(json_path, res)


# ---- end stream ------------------------------------------------------------------------------


def _quiet_opencv() -> None:
    """OpenCV's own warnings (a camera index that is not there, a codec probe) would print
    beside lapsight's one-line messages, which say the same in a user's terms."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except (ImportError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning lapsight's errors into one-line messages."""
    _quiet_opencv()
    try:
        cli.main(args=argv, prog_name="lapsight", standalone_mode=False)
    except click.exceptions.Abort:
        err_console.print("aborted")
        return 130
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except LapsightError as exc:
        err_console.print(_label("error:", "bold red", str(exc)), soft_wrap=True)
        return exc.exit_code
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
