"""Running the station: ``lapsight live`` (a camera, a file or a stream) and ``lapsight demo``
(a synthetic session streamed in real time through the TCP JPEG path into the station).

The web server (uvicorn) runs in the calling thread; the station and the sources run in their
own threads. Ctrl-C, SIGTERM, SIGHUP or the ``seconds`` limit stop everything cleanly: a session
being recorded is closed, assessed and saved first (a signal then ends the run with
:class:`~lapsight.signals.StoppedBySignalError`, exit code 128 + its number).

With several boxes on one computer (:func:`run_boxes`) each box has its own station, source,
rig and sessions folder, and one dashboard serves them all, a tab per box
(:mod:`lapsight.live.boxes`).

At its start the station lists the sessions of earlier runs that are not in the database (a
station killed while recording, a database that refused a session: :mod:`lapsight.live.manifest`)
and, with ``recover``, assesses and stores them first.
"""

from __future__ import annotations

import os
import threading
import time
import webbrowser
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import uvicorn

from lapsight.errors import LapsightError
from lapsight.live.boxes import Box, BoxPlan
from lapsight.live.manifest import find_unfinished, recover_all
from lapsight.live.station import SessionSummary, Station, StationConfig
from lapsight.live.web import LOCAL_HOSTS, create_app, new_token
from lapsight.rig import Rig
from lapsight.signals import StoppedBySignalError, signal_name, stop_on_signals
from lapsight.sources.live import LiveSource

#: Seconds uvicorn lets open connections (a dashboard's video stream) finish when stopping.
GRACEFUL_SHUTDOWN_S = 2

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
    station: Station | Sequence[Box],
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    rig_path: Path | None = None,
    on_stop: Callable[[], None] | None = None,
) -> None:
    """Run the dashboard for ``station``, or for several boxes (``station`` a sequence of
    :class:`~lapsight.live.boxes.Box`, each started), until Ctrl-C, SIGTERM or
    ``opts.seconds``; then stop every station, saving the sessions being recorded."""
    token = opts.token
    if opts.host not in LOCAL_HOSTS and token is None:
        token = new_token()
    if isinstance(station, Station):
        boxes: list[Box] = []
        stations = [station]
    else:
        boxes = list(station)
        stations = [box.station for box in boxes]
    several = bool(boxes)
    app = create_app(station, token=token, rig_path=rig_path)
    for st in stations:  # the session video's size estimate, once measured
        st.announce = _told(say, st, several)
    config = uvicorn.Config(
        app,
        host=opts.host,
        port=opts.port,
        log_level="warning",
        access_log=False,
        lifespan="off",
        # An open dashboard's MJPEG stream never ends by itself: without a limit a stop would
        # wait for the browser to go away.
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
    )
    server = uvicorn.Server(config)
    root = f"http://{'127.0.0.1' if opts.host in ('0.0.0.0', '::') else opts.host}:{opts.port}"
    url = f"{root}/"
    query = ""
    if token:
        query = f"?token={token}"
        url += query
        say(f"access token: {token} (every request needs it; the link below carries it)")

    def stopper(seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and not server.should_exit:
            time.sleep(0.1)
        server.should_exit = True

    if opts.seconds is not None:
        threading.Thread(
            target=stopper, args=(opts.seconds,), name="lapsight-stopper", daemon=True
        ).start()
    say(f"dashboard: {url}")
    for number, box in enumerate(boxes, 1):
        say(f"  box {number}, station {box.station.station_id}: {root}{box.prefix}/{query}")
    if opts.open_browser and _has_display():
        threading.Timer(1.0, lambda: webbrowser.open(url)).start()

    # uvicorn takes SIGINT and SIGTERM while it runs, then raises the signal again once it has
    # stopped: these handlers (SIGHUP's all along) turn that into a clean stop, after which the
    # session is saved; a repeated signal does not cut the saving short.
    def asked_to_stop(signum: int) -> None:
        server.should_exit = True
        say(f"{signal_name(signum)}: stopping (a session being recorded is saved first)")

    def again(signum: int) -> None:
        say("still saving the session; its files are on disk (the next start can recover it)")

    saved: list[SessionSummary] = []
    with stop_on_signals(asked_to_stop, again, force_on_repeat=False) as stopping:
        try:
            server.run()
        finally:
            # One box after the other: each saves (assesses, stores) its own session.
            for st in stations:
                tell = _told(say, st, several)
                summary = st.stop()
                if summary is not None:
                    saved.append(summary)
                    tell(f"session {summary.sid} saved in {summary.folder}")
                    for problem in summary.problems:
                        tell(f"  {problem}")
                tell(
                    f"station stopped: {st.frames} frames processed, "
                    f"{st.source.stats().dropped} dropped"
                )
            if on_stop is not None:
                on_stop()
    if stopping.signum is not None:
        raise StoppedBySignalError(
            f"stopped by {stopping.name}"
            + "".join(f"; session {s.sid} saved in {s.folder}" for s in saved),
            stopping.signum,
        )
    if not server.started:
        raise LapsightError(
            f"the dashboard could not listen on {opts.host}:{opts.port}; is the port taken? "
            "choose another --port"
        )


def _told(say: Callable[[str], None], station: Station, several: bool) -> Callable[[str], None]:
    """``say``, with the box's station before each message when there are several boxes."""
    return _about(say, station.station_id) if several else say


def _about(say: Callable[[str], None], what: str) -> Callable[[str], None]:
    """``say`` with ``what: `` before each message."""
    return lambda message: say(f"{what}: {message}")


def check_store(cfg: StationConfig, say: Callable[[str], None]) -> bool:
    """Open the sessions store once at the start (its migrations run there) and say which it
    is; a store that cannot be opened is one line, and the station goes on: every session is
    kept in its folder, and ``--recover`` stores it once the store is back. True if it opened."""
    from lapsight.assessment.sessions import DatabaseError, locate, open_db

    try:
        where = locate(cfg.db_path)
        with open_db(where):
            pass
    except DatabaseError as exc:
        say(
            f"warning: {exc}. The station records anyway: each session stays in its folder "
            f"under {cfg.sessions_dir}, and `lapsight live --recover` stores it once the "
            "database is back."
        )
        return False
    say(f"sessions database: {where.shown}")
    return True


def _unfinished_first(cfg: StationConfig, recover: bool, say: Callable[[str], None]) -> None:
    """With ``recover``: assess and store the unfinished sessions of earlier runs."""
    if recover:
        done = recover_all(cfg.sessions_dir, cfg.db_path, say)
        if not done:
            say(f"no unfinished sessions in {cfg.sessions_dir}")


def _say_unfinished(station: Station, say: Callable[[str], None]) -> None:
    """Tell the terminal about the sessions left unfinished (the station's messages, which the
    dashboard shows, say it too)."""
    left = station.unfinished
    if not left:
        return
    head = (
        f"{len(left)} unfinished session(s) in {station.cfg.sessions_dir}, not in the database; "
        "restart with --recover to assess and store them"
    )
    say(head)
    for item in left:
        say(f"  {item.describe()}")


def run_live(
    source: str,
    rig: Rig,
    cfg: StationConfig,
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    rig_path: Path | None = None,
    wait: bool = False,
    recover: bool = False,
) -> None:
    """``lapsight live``: the station on ``source`` (``recover``: store the unfinished sessions
    of earlier runs first)."""
    check_store(cfg, say)
    _unfinished_first(cfg, recover, say)
    # Not started until the station has set its decoding up (its first frames decoded so too).
    src = LiveSource(
        source, realtime=True, wait=wait, on_event=lambda m: say(f"source: {m}"), start=False
    )
    try:
        station = Station(src, rig, cfg)
    except BaseException:
        src.close()
        raise
    _say_unfinished(station, say)
    serve(station.start(), opts, say, rig_path)


def run_boxes(
    plans: Sequence[BoxPlan],
    cfg: StationConfig,
    opts: ServeOptions,
    say: Callable[[str], None] = print,
    wait: bool = False,
    recover: bool = False,
) -> None:
    """``lapsight live`` with several boxes (:func:`~lapsight.live.boxes.plan_boxes`): a
    station per box, each on its own source, rig and sessions folder (``cfg`` with the box's
    ``sessions_dir`` and ``station``; ``cfg.sessions_dir`` is the folder of theirs), one
    dashboard with a tab per box. ``recover``: first the unfinished sessions of earlier runs,
    each box's in its folder (and those of an earlier run with one box, in ``cfg.sessions_dir``
    itself: their manifests name their station)."""
    check_store(cfg, say)
    configs = [replace(cfg, sessions_dir=p.sessions_dir, station=p.station) for p in plans]
    earlier = find_unfinished(cfg.sessions_dir)
    if recover:
        if earlier:
            recover_all(cfg.sessions_dir, cfg.db_path, say)
        for plan, box_cfg in zip(plans, configs, strict=True):
            _unfinished_first(box_cfg, recover, _about(say, plan.station))
    elif earlier:
        say(
            f"{len(earlier)} unfinished session(s) of an earlier run in {cfg.sessions_dir}, not "
            "in the database; restart with --recover to assess and store them"
        )
    boxes: list[Box] = []
    try:
        for plan, box_cfg in zip(plans, configs, strict=True):
            src = LiveSource(
                plan.source,
                realtime=True,
                wait=wait,
                on_event=_about(say, f"{plan.station}: source"),
                start=False,  # the station starts it
            )
            try:
                station = Station(src, plan.rig, box_cfg)
            except BaseException:
                src.close()
                raise
            boxes.append(Box(plan.id, station, plan.rig_path))
    except BaseException:
        for box in boxes:  # not started: this closes their sources
            box.station.stop()
        raise
    for box in boxes:
        _say_unfinished(box.station, _about(say, box.station.station_id))
    for box in boxes:
        box.station.start()
    serve(boxes, opts, say)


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
    recover: bool = False,
) -> None:
    """Stream the rendered session in ``session_dir`` (video.avi, rig.toml) in real time,
    looping, through the TCP JPEG path into the station, and serve the dashboard."""
    from lapsight.rig import load_rig
    from lapsight.sources.stream import StreamServer
    from lapsight.sources.video import FrameSource

    rig = load_rig(session_dir / "rig.toml")
    _unfinished_first(cfg, recover, say)
    with FrameSource(session_dir / "video.avi") as video:  # to set the pipeline up before
        first = next((fr.image for fr in video if fr.image is not None), None)
    server = StreamServer.for_source(
        str(session_dir / "video.avi"), loop=True, port=stream_port, jpeg_quality=jpeg_quality
    ).start()
    say(
        f"streaming {session_dir / 'video.avi'} as JPEG {jpeg_quality} on tcp://127.0.0.1:{server.port}"
    )
    src = LiveSource(
        f"tcp://127.0.0.1:{server.port}", on_event=lambda m: say(f"source: {m}"), start=False
    )
    try:
        station = Station(src, rig, cfg)
        if first is not None:
            station.prepare(first)  # the first streamed frame does not wait for the set-up
    except BaseException:
        src.close()
        server.close()
        raise
    _say_unfinished(station, say)
    serve(station.start(), opts, say, on_stop=server.close)
