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


#: Both station commands keep each session's video unless told not to (the replay needs it).
_session_video_option = click.option(
    "--session-video/--no-session-video",
    "session_video",
    default=True,
    show_default=True,
    help="Keep each recorded session's video (video.mkv in its folder) for the dashboard's "
    "replay. It costs disk space: about 77 MB a minute for the demo's 1280x720 stream (the "
    "station says its own estimate at start); it stops, the session going on, when the disk "
    "has under 200 MB free (LAPSIGHT_WARN_FREE_MB).",
)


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
    "--browser/--no-browser",
    default=True,
    show_default=True,
    help="Open the dashboard in a browser (none opens without a display).",
)
@click.option(
    "--recover",
    is_flag=True,
    help="First assess and store the sessions of earlier runs that are not in the database "
    "(the station was killed while recording, or the database refused them).",
)
@_session_video_option
def demo(
    out_dir: Path,
    resolution: tuple[int, int],
    seconds: float | None,
    port: int,
    offline: bool,
    browser: bool,
    recover: bool,
    session_video: bool,
) -> None:
    """The whole system on the built-in synthetic box trainer, no camera needed.

    Renders the synthetic two-handed suturing session (once, into --out), streams it in real
    time as JPEG over TCP, as a camera beside the box would, into the live station, and serves
    the dashboard: the video with the tracking drawn on it, both tips in 3D, the map, the
    feedback banners, the running metrics, and sessions you can start, stop and open the report
    of. Ctrl-C stops it. --offline instead tracks the rendered file and compares the result
    with the ground truth.

    The demo keeps its sessions and their database in --out (OUT/sessions/ and
    OUT/sessions.sqlite), apart from a real station's.
    """
    from lapsight.synthetic.session import SynthOptions

    if offline:
        _demo_offline(out_dir, resolution, seconds)
        return
    from lapsight.live.app import ServeOptions, demo_seconds, run_demo
    from lapsight.live.station import StationConfig

    seconds = demo_seconds(seconds)
    check_port_free("127.0.0.1", port)
    if _demo_needs_render(out_dir, resolution):
        opts = SynthOptions(scenario="suturing", width=resolution[0], height=resolution[1])
        _print_synth_summary(_run_synth(out_dir, opts))
    cfg = StationConfig(
        sessions_dir=out_dir / "sessions",
        db_path=demo_db_path(out_dir),
        task="suturing",
        keep_video=session_video,
    )
    console.print(f"the demo's sessions database: {cfg.db_path}", highlight=False)
    run_demo(
        out_dir,
        cfg,
        ServeOptions(port=port, seconds=seconds, open_browser=browser),
        say=lambda m: console.print(m, highlight=False),
        recover=recover,
    )


def demo_db_path(out_dir: Path) -> Path:
    """The demo's own sessions database, beside its sessions in ``out_dir``: never the user's
    (neither the default one nor $LAPSIGHT_DB), so demo sessions are not mixed with real
    trainees'."""
    return out_dir / "sessions.sqlite"


def _demo_needs_render(out_dir: Path, resolution: tuple[int, int]) -> bool:
    """True unless ``out_dir`` holds a rendered session at ``resolution`` whose video is the
    size of its rig's camera (the shared check of :func:`lapsight.pipeline.check_frame_size`)."""
    from lapsight.errors import LapsightError
    from lapsight.pipeline import first_frame_size
    from lapsight.rig import load_rig

    rig_file, video = out_dir / "rig.toml", out_dir / "video.avi"
    if not video.exists() or not rig_file.exists():
        return True
    try:
        cam = load_rig(rig_file).camera
        found = first_frame_size(video)
    except LapsightError:  # a damaged earlier render: render it again
        return True
    if (cam.width, cam.height) != tuple(resolution):
        return True
    return found is None or (found[1], found[2]) != (cam.width, cam.height)


def check_port_free(host: str, port: int) -> None:
    """LapsightError, before the dashboard's URL is printed, when ``host``:``port`` cannot be
    listened on (in use, or not this computer's address): a socket is bound there and closed
    again, with SO_REUSEADDR as uvicorn binds, so only a port another program listens on
    counts as taken."""
    import errno
    import socket

    from lapsight.errors import LapsightError

    # The family uvicorn binds: IPv6 only for a host written with ':' (as its Config does).
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        infos = socket.getaddrinfo(
            host, port, family=family, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[:1]
    except socket.gaierror as exc:
        raise LapsightError(
            f"cannot serve the dashboard on {host}: not an address of this computer "
            f"({exc.strerror}); give --host 127.0.0.1 (this computer only) or 0.0.0.0"
        ) from None
    for family, kind, proto, _name, address in infos:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(address)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise LapsightError(
                        f"port {port} on {host} is in use (another lapsight live or demo, or "
                        f"another server, listens there): stop it, or choose another port with "
                        f"--port{_free_port_hint(host, port)}"
                    ) from None
                if exc.errno == errno.EACCES:
                    raise LapsightError(
                        f"port {port} on {host} needs administrator rights: choose a port "
                        "from 1024 up with --port, e.g. --port 8000"
                    ) from None
                raise LapsightError(
                    f"cannot serve the dashboard on {host}:{port} ({exc.strerror or exc}): "
                    "check --host and --port"
                ) from None


def _free_port_hint(host: str, port: int) -> str:
    """`` (e.g. --port N, free now)`` for the first of the next ports that binds, else ''."""
    import socket

    for candidate in range(port + 1, min(port + 20, 65535) + 1):
        try:
            infos = socket.getaddrinfo(host, candidate, type=socket.SOCK_STREAM)
            for family, kind, proto, _name, address in infos:
                with socket.socket(family, kind, proto) as sock:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    sock.bind(address)
        except OSError:
            continue
        return f" (e.g. --port {candidate}, free now)"
    return ""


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
    "sources",
    required=True,
    multiple=True,
    help="A camera index (0), /dev/videoN, a video file or image folder (played at its own "
    "rate), an HTTP MJPEG or RTSP URL, or tcp://HOST:PORT (lapsight stream). Once per box.",
)
@click.option(
    "--rig",
    "rig_paths",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    multiple=True,
    help="The rig file (camera, pad, instruments and their colours): one per --source, in "
    "the same order, or one for every box.",
)
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve on.")
@click.option(
    "--port",
    type=click.IntRange(1, 65535),
    default=8000,
    show_default=True,
    help="The dashboard's port; checked free before the station starts.",
)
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
    metavar="FILE|URL",
    default=None,
    help="The sessions database: an SQLite file, or a shared PostgreSQL server as "
    "postgresql://user:password@host/db (default: LAPSIGHT_DB, else the user's data folder). "
    "An unreachable server loses nothing: the sessions stay in their folders, and --recover "
    "stores them later.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Stop the station cleanly after N seconds (a session being recorded is saved).",
)
@click.option("--wait", is_flag=True, help="Keep trying to open the source instead of failing.")
@click.option(
    "--browser/--no-browser",
    default=False,
    show_default=True,
    help="Open the dashboard in a browser (none opens without a display).",
)
@click.option(
    "--open-browser",
    "open_browser_alias",
    is_flag=True,
    hidden=True,
    help="The old spelling of --browser, kept for scripts.",
)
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
@click.option(
    "--station",
    "stations",
    multiple=True,
    help="This station's name in a shared sessions store, e.g. box-3 (default: LAPSIGHT_STATION, "
    "else the rig's `station` key, else the host name and the source). With several boxes: one "
    "per --source, in the same order, or none; two boxes never share a station.",
)
@_session_video_option
def live(
    sources: tuple[str, ...],
    rig_paths: tuple[Path, ...],
    host: str,
    port: int,
    task: str,
    sessions_dir: Path | None,
    db_path: str | None,
    seconds: float | None,
    wait: bool,
    browser: bool,
    open_browser_alias: bool,
    recover: bool,
    fsync: bool,
    lag_frames: int,
    stations: tuple[str, ...],
    session_video: bool,
) -> None:
    """Start the training station: capture, tracking, 3D, feedback and the web dashboard.

    The dashboard binds to 127.0.0.1 (this computer only) unless --host says otherwise; on any
    other address every request needs the access token printed at start. Colour calibration
    from the page is saved into the rig file.

    Ctrl-C or SIGTERM stop the station after saving the session being recorded (exit code 130
    or 143). Sessions of earlier runs left unfinished (the station killed while recording, a
    locked database) are listed at the start; --recover stores them (docs/reliability.md).

    Several boxes on one computer: give --source once per box, each with its own --rig (its
    calibration and colours; in the same order, or one --rig for every box) and its own
    --station (in the same order, or none: each box then takes its rig's `station` key, else
    the host name and its source). Two boxes never read one source nor share a station. The
    dashboard has a tab per box: the first box at / (as with one box) and every box at
    /box/ID/, ID its station's name in letters, digits, _ and -; each box records into its own
    folder, SESSIONS/ID/, and --recover finds each box's unfinished sessions there:

    \b
      lapsight live --source 0 --rig box-1.toml --station box-1 \\
                    --source tcp://10.0.0.12:5555 --rig box-2.toml --station box-2
    """
    import os

    from lapsight.assessment.tasks import get_task
    from lapsight.live.app import ServeOptions, default_sessions_dir, run_boxes, run_live
    from lapsight.live.boxes import BoxesError, plan_boxes
    from lapsight.live.station import StationConfig

    names = [name.strip() or None for name in stations]
    env = os.environ.get("LAPSIGHT_STATION", "").strip()
    if not names and env:
        if len(sources) > 1:
            raise BoxesError(
                f"LAPSIGHT_STATION names one station ({env!r}) but {len(sources)} boxes need one "
                "each: give one --station for every --source, in the same order"
            )
        names = [env]
    root = sessions_dir or default_sessions_dir()
    # Counts, sources and station ids that cannot work together, and a video file or image
    # folder of another size than its rig's: one line each, before the dashboard's URL (a
    # camera's or a stream's frames are checked by the station as they come).
    plans = plan_boxes(sources, rig_paths, names, root)
    check_port_free(host, port)
    cfg = StationConfig(
        sessions_dir=root,
        db_path=db_path,
        task=get_task(task).name,
        fsync=fsync,
        lag_frames=lag_frames,
        keep_video=session_video,
        station=names[0] if len(plans) == 1 and names else None,
    )
    opts = ServeOptions(
        host=host, port=port, seconds=seconds, open_browser=browser or open_browser_alias
    )

    def say(message: str) -> None:
        console.print(message, highlight=False)

    if len(plans) == 1:
        run_live(
            plans[0].source,
            plans[0].rig,
            cfg,
            opts,
            say=say,
            rig_path=plans[0].rig_path,
            wait=wait,
            recover=recover,
        )
    else:
        run_boxes(plans, cfg, opts, say=say, wait=wait, recover=recover)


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
