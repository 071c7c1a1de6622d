"""Helpers shared by the test modules (plain functions and classes, not fixtures: those are in
conftest.py): the live station on loopback, the wait for a condition, a raw TCP sender."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import uvicorn

from lapsight.live.station import Station, StationConfig
from lapsight.live.web import create_app
from lapsight.rig import load_rig
from lapsight.sources.live import LiveSource
from lapsight.sources.stream import StreamServer

#: ``wait_for``'s timeouts are hang guards, never paces: each wait returns as soon as its
#: condition holds, so none is shorter than this (a busy CI machine is slow, not broken).
HANG_GUARD_S = 120.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout=15.0, every=0.1):
    deadline = time.monotonic() + max(timeout, HANG_GUARD_S)
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError("condition not met in time")


class Running:
    """A station with its stream and its dashboard, stopped by close()."""

    def __init__(
        self,
        session: Path,
        tmp: Path,
        token: str | None = None,
        keep_video: bool = True,
        db: Path | str | None = None,
        station: str | None = None,
    ) -> None:
        self.stream = StreamServer.for_source(str(session / "video.avi"), loop=True, port=0).start()
        self.source = LiveSource(f"tcp://127.0.0.1:{self.stream.port}")
        cfg = StationConfig(
            sessions_dir=tmp / "sessions",
            db_path=tmp / "db.sqlite" if db is None else db,
            task="suturing",
            keep_video=keep_video,
            station=station,
        )
        self.station = Station(self.source, load_rig(session / "rig.toml"), cfg).start()
        self.port = free_port()
        app = create_app(self.station, token=token, rig_path=tmp / "rig.toml")
        self.server = uvicorn.Server(
            uvicorn.Config(
                app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="off"
            )
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + HANG_GUARD_S
        while not self.server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        assert self.server.started, "the dashboard's server did not start"
        self.url = f"http://127.0.0.1:{self.port}"

    def close(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5)
        self.station.stop()
        self.stream.close()


class RawServer:
    """A loopback TCP server that plays ``scripts[k]`` on its k-th connection (the last one
    again on later ones): each a function of the socket. After a script the connection is held
    open until the peer hangs up, as a stalled or silent sender would."""

    def __init__(self, *scripts) -> None:
        self.scripts = scripts
        self.connections = 0
        self.outcomes: list[object] = []
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.1)
        self.port = self.listener.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except TimeoutError:
                continue
            script = self.scripts[min(self.connections, len(self.scripts) - 1)]
            self.connections += 1
            threading.Thread(target=self._play, args=(script, conn), daemon=True).start()

    def _play(self, script, conn: socket.socket) -> None:
        with conn:
            try:
                self.outcomes.append(script(conn))
                conn.settimeout(0.1)
                while not self._stop.is_set():
                    try:
                        if not conn.recv(1):
                            return
                    except TimeoutError:
                        continue
            except OSError as exc:
                self.outcomes.append(exc)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.listener.close()

    def __enter__(self) -> RawServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def json_shape_differences(new, old, maps=(), path: str = "") -> list[str]:
    """Where two benchmark JSON results differ in their keys, as dotted paths (empty: none).

    ``maps`` names the objects keyed by data (a size, a scenario, an instrument), with ``*``
    for any key: each of their entries is compared with the other side's entry of the same key
    or, when it has none (two sizes), with its first (all of a map's entries have one shape);
    every other object is compared key by key. A part that is null on either side was not measured
    there: skipped, and so is an empty object (a part the run left out: ``"realistic": {}``)."""
    if new is None or old is None or new == {} or old == {}:
        return []
    if isinstance(new, dict) != isinstance(old, dict):
        return [path or "."]
    if not isinstance(new, dict):
        return []
    is_map = any(
        len(m.split(".")) == len(path.split(".")) - (path == "")
        and all(a in ("*", b) for a, b in zip(m.split("."), path.split("."), strict=False))
        for m in maps
    )
    if is_map:
        out: list[str] = []
        for k, v in new.items():
            like = old.get(k, next(iter(old.values())))
            out += json_shape_differences(v, like, maps, f"{path}.{k}" if path else k)
        return sorted(out)
    out = [f"{path}.{k}" if path else k for k in new.keys() ^ old.keys()]
    for k in new.keys() & old.keys():
        out += json_shape_differences(new[k], old[k], maps, f"{path}.{k}" if path else k)
    return sorted(out)


def two_mjpeg_frames(client, path: str) -> bytes:
    """The first bytes of the dashboard's MJPEG stream at ``path`` (an httpx client), up to two
    JPEGs, after checking it is a multipart stream."""
    with client.stream("GET", path) as r:
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        data = b""
        for chunk in r.iter_bytes():
            data += chunk
            if data.count(b"\xff\xd8") >= 2:
                break
    return data


def besides_band_advice(problems) -> list[str]:
    """A live session's problems but the band-diameter advice ("the band's fitted diameter is
    ...", "... thinner than the shaft ..."): on the tests' 480x270 clip a band is about 5 px
    wide, and its diameter fitted on the 2-3 s of frames a busy station kept may come out more
    than 15 % off, or below the shaft's, which depends on which frames those were (the
    machine's speed), not on what the test checks."""
    advice = ("the band's fitted diameter", "thinner than the shaft")
    return [p for p in problems if not any(a in p for a in advice)]
