"""Running the station: ``lapsight live`` (a camera, a file or a stream) and ``lapsight demo``
(a synthetic session streamed in real time through the TCP JPEG path into the station).

The web server (uvicorn) runs in the calling thread; the station and the sources run in their
own threads. Ctrl-C, SIGTERM or the ``seconds`` limit stop everything cleanly: a session being
recorded is closed, assessed and saved first.
"""

from __future__ import annotations

import os
import threading
import time
import webbrowser
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import uvicorn

from lapsight.errors import LapsightError
from lapsight.live.station import Station, StationConfig
from lapsight.live.web import LOCAL_HOSTS, create_app, new_token
from lapsight.rig import Rig
from lapsight.sources.live import LiveSource

#: The demo's session length when neither ``--seconds`` nor LAPSIGHT_DEMO_SECONDS is given.
DEMO_SECONDS_ENV = "LAPSIGHT_DEMO_SECONDS"


def default_sessions_dir() -> Path:
    """Where recorded sessions go unless told: LAPSIGHT_SESSIONS or the user's data folder."""
    env = os.environ.get("LAPSIGHT_SESSIONS")
    if env:
        return Path(env)
    from platformdirs import user_data_dir

    return Path(user_data_dir("lapsight")) / "sessions"


@dataclass(frozen=True, slots=True)
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    seconds: float | None = None
    open_browser: bool = False
    token: str | None = None


def _has_display() -> bool:
    return bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ) and not os.environ.get("CI")


def serve(
    station: Station,
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    rig_path: Path | None = None,
    on_stop: Callable[[], None] | None = None,
) -> None:
    """Run the dashboard for ``station`` until Ctrl-C, SIGTERM or ``opts.seconds``."""
    token = opts.token
    if opts.host not in LOCAL_HOSTS and token is None:
        token = new_token()
    app = create_app(station, token=token, rig_path=rig_path)
    config = uvicorn.Config(
        app, host=opts.host, port=opts.port, log_level="warning", access_log=False, lifespan="off"
    )
    server = uvicorn.Server(config)
    url = f"http://{'127.0.0.1' if opts.host in ('0.0.0.0', '::') else opts.host}:{opts.port}/"
    if token:
        url += f"?token={token}"
        say(f"access token: {token} (every request needs it; the link below carries it)")

    def stopper() -> None:
        deadline = time.monotonic() + opts.seconds
        while time.monotonic() < deadline and not server.should_exit:
            time.sleep(0.1)
        server.should_exit = True

    if opts.seconds is not None:
        threading.Thread(target=stopper, name="lapsight-stopper", daemon=True).start()
    say(f"dashboard: {url}")
    if opts.open_browser and _has_display():
        threading.Timer(1.0, lambda: webbrowser.open(url)).start()
    try:
        server.run()
    finally:
        summary = station.stop()
        if on_stop is not None:
            on_stop()
        if summary is not None:
            say(f"session {summary.sid} saved in {summary.folder}")
        say(
            f"station stopped: {station.frames} frames processed, "
            f"{station.source.stats().dropped} dropped"
        )
    if not server.started:
        raise LapsightError(
            f"the dashboard could not listen on {opts.host}:{opts.port}; is the port taken? "
            "choose another --port"
        )


def run_live(
    source: str,
    rig: Rig,
    cfg: StationConfig,
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    rig_path: Path | None = None,
    wait: bool = False,
) -> None:
    """``lapsight live``: the station on ``source``."""
    src = LiveSource(source, realtime=True, wait=wait, on_event=lambda m: say(f"source: {m}"))
    station = Station(src, rig, cfg).start()
    serve(station, opts, say, rig_path)


def demo_seconds(seconds: float | None) -> float | None:
    """``--seconds``, else LAPSIGHT_DEMO_SECONDS, else None (run until stopped)."""
    if seconds is not None:
        return seconds
    env = os.environ.get(DEMO_SECONDS_ENV)
    if env:
        try:
            value = float(env)
        except ValueError:
            raise LapsightError(f"{DEMO_SECONDS_ENV}={env!r} is not a number of seconds") from None
        if value <= 0:
            raise LapsightError(f"{DEMO_SECONDS_ENV} must be positive, got {env}")
        return value
    return None


def run_demo(
    session_dir: Path,
    cfg: StationConfig,
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    stream_port: int = 0,
    jpeg_quality: int = 85,
) -> None:
    """Stream the rendered session in ``session_dir`` (video.avi, rig.toml) in real time,
    looping, through the TCP JPEG path into the station, and serve the dashboard."""
    from lapsight.rig import load_rig
    from lapsight.sources.stream import StreamServer

    rig = load_rig(session_dir / "rig.toml")
    server = StreamServer.for_source(
        str(session_dir / "video.avi"), loop=True, port=stream_port, jpeg_quality=jpeg_quality
    ).start()
    say(
        f"streaming {session_dir / 'video.avi'} as JPEG {jpeg_quality} on tcp://127.0.0.1:{server.port}"
    )
    src = LiveSource(f"tcp://127.0.0.1:{server.port}", on_event=lambda m: say(f"source: {m}"))
    station = Station(src, rig, cfg).start()
    serve(station, opts, say, on_stop=server.close)
