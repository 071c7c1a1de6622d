"""`lapsight demo`, `lapsight live` and `lapsight stream`: the live station, its demo, and the
TCP JPEG stream's sender."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from lapsight.cli._console import console
from lapsight.cli._options import (
    _resolution,
)
from lapsight.cli.synth import _print_synth_summary, _run_synth
from lapsight.cli.track import _print_track_summary, _run_track
from lapsight.pose.lags import LIVE_LAG_FRAMES, MAX_LAG_FRAMES

if TYPE_CHECKING:
    pass


@click.command()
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


@click.command()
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
    type=click.IntRange(0, MAX_LAG_FRAMES),
    default=LIVE_LAG_FRAMES,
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


@click.command("stream")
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
