"""The live station's web dashboard (FastAPI): static files with no build step, the annotated
video as MJPEG, the state over a WebSocket, and a small JSON API.

Endpoints (all under the access token when one is set, see :func:`create_app`):

* ``GET /``: the dashboard (``static/index.html``); ``GET /static/...``: its script and style;
* ``GET /video.mjpg``: the annotated video, ``multipart/x-mixed-replace`` JPEG frames;
* ``WS /ws``: the station's state (JSON, :meth:`Station.snapshot`) at each new frame, at most
  ``max_rate_hz`` per second;
* ``GET /api/state``: the same state once;
* ``POST /api/session/start`` ``{"trainee", "task", "role"}``; ``POST /api/session/stop``;
* ``GET /api/sessions``: this run's finished sessions; ``GET /sessions/{sid}/report``: a
  session's report (looked up by id among the station's sessions, or the ``report.html`` of
  the session folder of that id: never a path from the request);
* ``GET /replay/{sid}``: the replay page of a recorded session (``static/replay.html``), this
  run's or an earlier one's; ``GET /api/sessions/{sid}/replay``: what it shows (both tips'
  paths, the feedback events, the pad and regions, the video's frame times, an expert's path
  of the same task: :func:`lapsight.live.replay.replay_data`);
  ``GET /api/sessions/{sid}/frame?t=SECONDS``: the JPEG of the session video's frame shown at
  that time (its time in ``X-Frame-Time``; 404 when the session kept no video). ``sid`` is a
  session folder's name in the sessions folder (:data:`lapsight.live.replay.SID`), 404
  otherwise; 409 while it is recorded or saved;
* ``POST /api/calibrate`` ``{"instrument", "u", "v"}``: a band's colour from a point clicked in
  the video (0..1 of its width and height);
* ``GET /api/history?trainee=NAME``: the trainee's sessions in the database, each with its
  date (``date_utc``) and verdict (:meth:`Station.history`).

Several boxes on one computer (:mod:`lapsight.live.boxes`): every path above is served for each
box under its own prefix, ``/box/ID`` (its page at ``/box/ID/``, its state at
``/box/ID/api/state``, its sessions' replays at ``/box/ID/replay/{sid}``, ...), and the first
box's also at the root, as with one box, so a bookmark of a one-box station goes on working.
Each page has a tab per box (its station's name and state: live, reconnecting, no camera, ...),
each state a ``boxes`` list of them, and every dashboard URL in a box's replies (``*_url``)
carries the box's prefix. The ``/static/...`` files are shared.

No JSON reply holds an absolute file path (:func:`without_paths`): a path in the sessions folder
is given relative to it, any other path by its file name alone; the station's terminal says
where things are.

Every request passes :class:`Guard` first (HTTP and WebSocket alike): a request from another
site's page (an ``Origin`` that is not this station's) is refused, so a web page open in the
station's browser can neither drive the station nor read it over a WebSocket; without a token,
a ``Host`` that is not a loopback name is refused (DNS rebinding); with one, the token is
checked; request bodies are limited to :data:`MAX_BODY_BYTES`, with or without a
Content-Length (a chunked body is read with a cap, never whole), and a JSON body holding a
number that is not finite (``NaN``, ``Infinity``, ``1e999``: Python's json reads them, no JSON
reply can repeat them) gets 422 with :data:`NOT_FINITE`. The WebSocket only sends: a client
that sends anything is disconnected, so nothing it sends piles up.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import html
import ipaddress
import json
import math
import os
import re
import secrets
from collections.abc import Sequence
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import (
    FileResponse,
    HTMLResponse,
    JSONResponse,
    Response,
    StreamingResponse,
)
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.datastructures import Headers, QueryParams
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocketClose

from lapsight.errors import LapsightError
from lapsight.live.boxes import Box
from lapsight.live.replay import VideoCache, file_in, replay_data, session_folder
from lapsight.live.station import Station
from lapsight.sinks.session_video import VIDEO_NAME

STATIC = Path(__file__).with_name("static")
MAX_BODY_BYTES = 16 * 1024
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}


COOKIE = "lapsight_token"
#: The 422 reply's message for a JSON body with a number that is not finite.
NOT_FINITE = "the request's JSON holds a number that is not finite (NaN, Infinity or too large)"


class _NotFiniteError(ValueError):
    pass


# An absolute path in a text, starting a word (at the start, after a space, a quote, a bracket
# or "="): POSIX of two levels at least (``/a/b``: not the ``/`` of ``mm/s``, ``tcp://`` or
# ``</b>``), Windows (``C:\\a``) or UNC (``\\\\server\\share``); it ends at a space, a quote or
# a bracket.
_STOP = r"""\s'"`<>()\[\]{},;"""
_ABSOLUTE = re.compile(
    rf"""(?:^|(?<=[\s'"(\[{{=]))"""
    rf"""(?:/[^/{_STOP}]+/[^{_STOP}]*|[A-Za-z]:[\\/][^{_STOP}]*|\\\\[^{_STOP}]+)"""
)


def _strip_paths(text: str, roots: tuple[tuple[str, str], ...]) -> str:
    """``text`` with every absolute path made relative to the first root that holds it, or
    cut to its last component (a trailing ``.`` or ``:`` of the sentence kept)."""
    for root, sep in roots:
        text = text.replace(root + sep, "")
    if "/" not in text and "\\" not in text:
        return text

    def cut(m: re.Match[str]) -> str:
        path = m.group(0)
        tail = ""
        while path and path[-1] in ".:":
            path, tail = path[:-1], path[-1] + tail
        name = re.split(r"[\\/]", path.rstrip("\\/"))[-1]
        return (name or "the file") + tail

    return _ABSOLUTE.sub(cut, text)


#: Keys whose values are people's words, never a path of the station: left as they are.
_AS_GIVEN = frozenset({"trainee"})


def without_paths(value: Any, roots: tuple[tuple[str, str], ...]) -> Any:
    """A JSON-ready ``value`` with :func:`_strip_paths` applied to every string in it but the
    values of ``*_url`` keys (the dashboard's own URLs, such as ``/sessions/{sid}/report``) and
    of :data:`_AS_GIVEN` (names people typed, shown as typed); ``roots`` are ``(folder,
    separator)`` pairs whose paths become relative (see :func:`path_roots`)."""
    if isinstance(value, str):
        return _strip_paths(value, roots)
    if isinstance(value, dict):
        return {
            k: v if k in _AS_GIVEN or k.endswith("_url") else without_paths(v, roots)
            for k, v in value.items()
        }
    if isinstance(value, list | tuple):
        return [without_paths(v, roots) for v in value]
    return value


def path_roots(*folders: Path | None) -> tuple[tuple[str, str], ...]:
    """The folders, as given and resolved, longest first, for :func:`without_paths`."""
    names: set[str] = set()
    for folder in folders:
        if folder is None:
            continue
        names.add(str(folder))
        with contextlib.suppress(OSError):
            names.add(str(folder.resolve()))
    return tuple((n.rstrip("/\\") or n, os.sep) for n in sorted(names, key=len, reverse=True))


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e999
        raise _NotFiniteError(text)
    return value


def _refuse_constant(text: str) -> float:
    raise _NotFiniteError(text)  # NaN, Infinity, -Infinity


def _holds_not_finite(body: bytes, content_type: str | None) -> bool:
    """Whether ``body``, read as JSON as FastAPI would (no Content-Type, ``application/json``
    or ``application/*+json``), holds a number that is not finite. Bodies that are not JSON
    at all are left to the route (its own 400 or 422)."""
    media = (content_type or "application/json").split(";")[0].strip().lower()
    if not body or not (
        media == "application/json"
        or (media.startswith("application/") and media.endswith("+json"))
    ):
        return False
    try:
        json.loads(body, parse_constant=_refuse_constant, parse_float=_finite_float)
    except _NotFiniteError:
        return True
    except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deeply
        return False
    return False


def new_token() -> str:
    """A random access token for a dashboard bound beyond this machine."""
    return secrets.token_urlsafe(18)


def _host_name(host_header: str) -> str:
    """The name in a ``Host`` header, without the port (``[::1]:8000`` -> ``::1``)."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def _is_loopback(name: str) -> bool:
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


class Guard:
    """ASGI middleware in front of every route, for HTTP and WebSocket requests alike.

    In order: a cross-site request (an ``Origin`` header whose host is not the request's
    ``Host``, or ``Origin: null``) gets 403; without ``token``, a ``Host`` that is not a loopback
    name gets 421 (a DNS-rebinding page reaching 127.0.0.1 under its own name); with ``token``, a
    request without it (``?token=``, ``Authorization: Bearer``, or the cookie set when a page
    was opened with ``?token=``) gets 401; an HTTP body over ``max_body`` bytes gets 413, from
    its Content-Length at once, else while it is read (a chunked body is read into memory only
    up to the cap); a JSON body with a number that is not finite gets 422 (:data:`NOT_FINITE`).
    A refused WebSocket is closed before it is accepted (HTTP 403)."""

    def __init__(self, app: ASGIApp, token: str | None, max_body: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.token = token
        self.max_body = int(max_body)

    def _refusal(self, scope: Scope) -> tuple[int, str] | None:
        headers = Headers(scope=scope)
        host = headers.get("host")
        origin = headers.get("origin")
        if origin is not None:
            netloc = urlsplit(origin).netloc.lower() if origin != "null" else ""
            if not netloc or host is None or netloc != host.strip().lower():
                return 403, "requests from another site's page are refused"
        if self.token is None:
            if host is not None and not _is_loopback(_host_name(host)):
                return 421, "this station only answers to a loopback address (127.0.0.1)"
            return None
        auth = headers.get("authorization", "")
        given = (
            QueryParams(scope.get("query_string", b"").decode("latin-1")).get("token")
            or _cookie(headers.get("cookie"))
            or (auth[7:] if auth.startswith("Bearer ") else None)
        )
        # Compared as bytes: compare_digest refuses str with non-ASCII characters.
        if given is None or not hmac.compare_digest(
            given.encode("utf-8", "replace"), self.token.encode("utf-8")
        ):
            return 401, "this station needs its access token (printed at its start)"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        refusal = self._refusal(scope)
        if refusal is not None:
            if scope["type"] == "websocket":
                await WebSocketClose(code=4000 + refusal[0])(scope, receive, send)
            else:
                await JSONResponse({"error": refusal[1]}, status_code=refusal[0])(
                    scope, receive, send
                )
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        too_large = JSONResponse({"error": "request body too large"}, status_code=413)
        size = Headers(scope=scope).get("content-length")
        if size is not None and (not size.isdigit() or int(size) > self.max_body):
            await too_large(scope, receive, send)
            return
        # Read the body here, with a cap, then hand it to the app as one message; later
        # receive() calls (a streaming response waiting for the disconnect) go through.
        body = bytearray()
        while True:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay([message], receive), send)
                return
            body += message.get("body", b"")
            if len(body) > self.max_body:
                await too_large(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        if _holds_not_finite(bytes(body), Headers(scope=scope).get("content-type")):
            await JSONResponse({"detail": NOT_FINITE}, status_code=422)(scope, receive, send)
            return
        first: Message = {"type": "http.request", "body": bytes(body), "more_body": False}
        await self.app(scope, _replay([first], receive), self._with_cookie(scope, send))

    def _with_cookie(self, scope: Scope, send: Send) -> Send:
        """``send`` that also sets the token cookie when the request carried ``?token=``, so a
        page opened with the link can make its own requests."""
        query = QueryParams(scope.get("query_string", b"").decode("latin-1"))
        if self.token is None or query.get("token") != self.token:
            return send
        cookie: SimpleCookie = SimpleCookie()
        cookie[COOKIE] = self.token
        cookie[COOKIE]["httponly"] = True
        cookie[COOKIE]["samesite"] = "strict"
        cookie[COOKIE]["path"] = "/"
        value = cookie.output(header="").strip().encode("latin-1")

        async def sender(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {
                    **message,
                    "headers": [*message.get("headers", []), (b"set-cookie", value)],
                }
            await send(message)

        return sender


def _cookie(header: str | None) -> str | None:
    if not header:
        return None
    jar: SimpleCookie = SimpleCookie()
    with contextlib.suppress(Exception):  # a malformed Cookie header is no token
        jar.load(header)
    morsel = jar.get(COOKIE)
    return morsel.value if morsel is not None else None


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replay() -> Message:
        return pending.pop(0) if pending else await receive()

    return replay


class StartBody(BaseModel):
    trainee: str = Field(min_length=1, max_length=80)
    task: str | None = Field(default=None, max_length=40)
    role: str = Field(default="trainee", pattern="^(trainee|expert)$")


class CalibrateBody(BaseModel):
    instrument: str = Field(min_length=1, max_length=40)
    u: float = Field(ge=0.0, le=1.0)
    v: float = Field(ge=0.0, le=1.0)


async def _invalid_request(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422 reply (the errors, each with its input), or, when an input cannot go into
    JSON (bytes that are not UTF-8), the errors without their inputs: never a 500."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    try:
        return JSONResponse({"detail": jsonable_encoder(errors)}, status_code=422)
    except (TypeError, ValueError):  # UnicodeDecodeError is a ValueError
        plain = [{k: e[k] for k in ("type", "loc", "msg") if k in e} for e in errors]
        return JSONResponse({"detail": jsonable_encoder(plain)}, status_code=422)


def create_app(
    station: Station | Sequence[Box],
    token: str | None = None,
    max_rate_hz: float = 25.0,
    rig_path: Path | None = None,
) -> FastAPI:
    """The dashboard app for ``station``, or for several boxes on one computer: ``station`` a
    sequence of :class:`~lapsight.live.boxes.Box` (each saves its colour calibration into its
    own rig file; ``rig_path`` is for one station). With several boxes every URL of the module
    docstring is served for each box under its prefix, ``/box/ID`` (its page ``/box/ID/``),
    the first box's also at the root as with one, each page shows a tab per box, and each
    state has the tabs' ``boxes`` (:meth:`Station.status`, with ``id`` and ``page_url``).
    With ``token``, every HTTP and WebSocket request needs it (as ``?token=``, an
    ``Authorization: Bearer`` header or the cookie the page sets); without one the app must
    only be bound to loopback. :class:`Guard` checks every request."""
    app = FastAPI(title="lapsight live station", docs_url=None, redoc_url=None, openapi_url=None)
    app.add_middleware(Guard, token=token, max_body=MAX_BODY_BYTES)
    app.add_exception_handler(RequestValidationError, _invalid_request)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    if station is None or isinstance(station, Station):  # one box: its URLs at the root
        _box_routes(app, station, "", max_rate_hz, rig_path)
        return app
    boxes = list(station)
    ids = [box.id for box in boxes]
    if not boxes or len(set(ids)) != len(ids):
        raise ValueError(f"the boxes need ids of their own, got {ids}")
    first = boxes[0]
    _box_routes(app, first.station, "", max_rate_hz, first.rig_path, boxes, first)
    for box in boxes:
        _box_routes(app, box.station, box.prefix, max_rate_hz, box.rig_path, boxes, box)
    return app


#: The markers of ``static/index.html`` a box's page fills in (:func:`_index_page`).
_TABS_MARK = '<nav id="boxes" class="tabs hidden" aria-label="box trainers"></nav>'
_TITLE_MARK = "<title>lapsight live station</title>"
_VIDEO_MARK = 'src="/video.mjpg"'


def _tabs(boxes: Sequence[Box], current: Box) -> str:
    """The page's tab bar: a link per box with its station's name and its state (escaped: a
    station's name is a user's text), the ``current`` box's marked as the page."""
    links = []
    for box in boxes:
        st = box.station.status()
        state = html.escape(str(st["state"]))
        here = ' aria-current="page"' if box is current else ""
        rec = " recording" if st["recording"] else ""
        # box.id and box.prefix are A-Z a-z 0-9 _ - only (Box checks it).
        links.append(
            f'<a class="tab" href="{box.prefix}/" data-box="{box.id}"{here}>'
            f'<span class="box-name">{html.escape(str(st["station"]))}</span> '
            f'<span class="box-status{rec}" data-status="{state}">{state}</span></a>'
        )
    return f'<nav id="boxes" class="tabs" aria-label="box trainers">{"".join(links)}</nav>'


def _index_page(boxes: Sequence[Box], current: Box, prefix: str) -> str:
    """``static/index.html`` for the ``current`` box's page at ``prefix``: with the tabs, the
    box's station in the title, and its own video."""
    page = (STATIC / "index.html").read_text(encoding="utf-8")
    for mark in (_TABS_MARK, _TITLE_MARK, _VIDEO_MARK):
        if page.count(mark) != 1:  # static/index.html changed: the page must not half-work
            raise RuntimeError(f"static/index.html must hold {mark!r} once")
    name = html.escape(current.station.station_id)
    return (
        page.replace(_TABS_MARK, _tabs(boxes, current))
        .replace(_TITLE_MARK, f"<title>lapsight: {name}</title>")
        .replace(_VIDEO_MARK, f'src="{prefix}/video.mjpg"')
    )


def _with_prefix(value: Any, prefix: str) -> Any:
    """A JSON-ready ``value`` with ``prefix`` put before every dashboard URL in it (the values
    of ``*_url`` keys that start with ``/``): a box's own URLs under ``/box/ID``."""
    if not prefix:
        return value
    if isinstance(value, dict):
        return {
            k: prefix + v
            if k.endswith("_url") and isinstance(v, str) and v.startswith("/")
            else _with_prefix(v, prefix)
            for k, v in value.items()
        }
    if isinstance(value, list | tuple):
        return [_with_prefix(v, prefix) for v in value]
    return value


def _box_routes(
    app: FastAPI,
    station: Station,
    prefix: str,
    max_rate_hz: float,
    rig_path: Path | None,
    boxes: Sequence[Box] = (),
    current: Box | None = None,
) -> None:
    """Every route of the module docstring for ``station``, added to ``app`` under ``prefix``
    ("" for the root, else ``/box/ID``); ``boxes``: every box of the dashboard (several: the page's
    tabs, and the state's ``boxes``), ``current`` the one of ``station``."""
    roots = path_roots(station.cfg.sessions_dir) if station is not None else ()

    def public(value: Any) -> Any:
        return _with_prefix(without_paths(value, roots), prefix)

    def refused(status: int, exc: Exception) -> HTTPException:
        return HTTPException(status, public(str(exc)))

    def state_now() -> dict[str, Any]:
        state = public(station.snapshot())
        if boxes:
            state["boxes"] = [
                {
                    "id": box.id,
                    "page_url": f"{box.prefix}/",
                    **without_paths(box.station.status(), ()),
                }
                for box in boxes
            ]
        return state

    @app.get(f"{prefix}/")
    async def index() -> Response:
        if current is None:
            return FileResponse(STATIC / "index.html", media_type="text/html")
        return HTMLResponse(_index_page(boxes, current, prefix))

    @app.get(f"{prefix}/api/state")
    async def state() -> dict[str, Any]:
        return state_now()

    @app.get(f"{prefix}/video.mjpg")
    async def video() -> StreamingResponse:
        async def frames():
            last = -1
            period = 1.0 / max_rate_hz
            while True:
                version = await asyncio.to_thread(station.wait_update, last, 1.0)
                # Drawn on demand (decoding and drawing): off the event loop.
                got = await asyncio.to_thread(station.view_jpeg)
                if got is not None and got[0] != last:
                    last = got[0]
                    yield (
                        b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                        + str(len(got[1])).encode()
                        + b"\r\n\r\n"
                        + got[1]
                        + b"\r\n"
                    )
                else:
                    last = max(last, version - 1) if got is None else last
                await asyncio.sleep(period)

        return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; boundary=frame")

    @app.websocket(f"{prefix}/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()

        async def push() -> None:
            last = -1
            period = 1.0 / max_rate_hz
            while True:
                last = await asyncio.to_thread(station.wait_update, last, 1.0)
                await websocket.send_json(state_now())
                await asyncio.sleep(period)

        async def listen() -> None:
            # The socket only sends: a message from the client ends it (nothing piles up).
            message = await websocket.receive()
            if message["type"] == "websocket.receive":
                await websocket.close(code=1008, reason="this socket only sends")

        tasks = [asyncio.create_task(push()), asyncio.create_task(listen())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(
                    asyncio.CancelledError, WebSocketDisconnect, RuntimeError, OSError
                ):
                    await task

    @app.post(f"{prefix}/api/session/start")
    async def start(body: StartBody) -> dict[str, Any]:
        try:
            sid = station.start_session(body.trainee, body.task, body.role)
        except LapsightError as exc:
            raise refused(409, exc) from exc
        return {"sid": sid}

    @app.post(f"{prefix}/api/session/stop")
    async def stop() -> dict[str, Any]:
        try:
            s = await asyncio.to_thread(station.stop_session)
        except LapsightError as exc:
            raise refused(409, exc) from exc
        return public(
            {
                "sid": s.sid,
                "frames": s.frames,
                "report_url": f"/sessions/{s.sid}/report" if s.report else None,
                "verdict": s.verdict,
                "problems": s.problems,
            }
        )

    @app.get(f"{prefix}/api/sessions")
    async def sessions() -> list[dict[str, Any]]:
        return public(station.snapshot()["sessions"])

    videos = VideoCache()

    def replayable(sid: str) -> Path:
        """The folder of session ``sid`` (404 if there is none, 409 while it is recorded or
        saved: its files are changing)."""
        folder = session_folder(station.cfg.sessions_dir, sid)
        if folder is None:
            raise HTTPException(404, "no such session")
        if sid in station.busy_sessions():
            raise HTTPException(
                409, f"session {sid} is being recorded or saved; replay it once it is saved"
            )
        return folder

    @app.get(f"{prefix}/sessions/{{sid}}/report")
    async def report(sid: str) -> FileResponse:
        s = station.session(sid)
        if s is not None and s.report is not None and s.report.is_file():
            return FileResponse(s.report, media_type="text/html")
        # A session of an earlier run: the report in its folder.
        folder = session_folder(station.cfg.sessions_dir, sid)
        path = file_in(folder, "report.html") if folder is not None else None
        if path is None or sid in station.busy_sessions():
            raise HTTPException(404, "no such session report")
        return FileResponse(path, media_type="text/html")

    @app.get(f"{prefix}/replay/{{sid}}")
    async def replay_page(sid: str) -> FileResponse:
        if session_folder(station.cfg.sessions_dir, sid) is None:
            raise HTTPException(404, "no such session")
        return FileResponse(STATIC / "replay.html", media_type="text/html")

    @app.get(f"{prefix}/api/sessions/{{sid}}/replay")
    async def replay(sid: str) -> dict[str, Any]:
        folder = replayable(sid)
        data = await asyncio.to_thread(
            replay_data,
            folder,
            station.rig,
            videos,
            station.cfg.db_path,
            station.cfg.sessions_dir,
        )
        return public(data)

    @app.get(f"{prefix}/api/sessions/{{sid}}/frame")
    async def frame(sid: str, t: float = 0.0) -> Response:
        if not math.isfinite(t):
            raise HTTPException(422, "t must be a finite number of seconds")
        folder = replayable(sid)
        path = file_in(folder, VIDEO_NAME)
        if path is None:
            raise HTTPException(
                404,
                f"session {sid} has no video (the station kept none: --no-session-video, too "
                "little free space, or it was recorded before videos were kept)",
            )
        try:
            shown, jpeg = await asyncio.to_thread(videos.jpeg_at, path, t)
        except (OSError, LapsightError) as exc:
            raise refused(404, exc) from exc
        return Response(
            jpeg,
            media_type="image/jpeg",
            # A saved session's video does not change: the browser may keep its frames.
            headers={"X-Frame-Time": f"{shown:.3f}", "Cache-Control": "private, max-age=3600"},
        )

    @app.post(f"{prefix}/api/calibrate")
    async def calibrate(body: CalibrateBody) -> dict[str, Any]:
        try:
            low, high = station.calibrate_color(body.instrument, body.u, body.v, rig_path)
        except LapsightError as exc:
            raise refused(409, exc) from exc
        return {"instrument": body.instrument, "hsv_low": list(low), "hsv_high": list(high)}

    @app.get(f"{prefix}/api/history")
    async def history(trainee: str) -> dict[str, Any]:
        if not trainee or len(trainee) > 80:
            raise HTTPException(422, "give a trainee's name")
        try:
            rows = await asyncio.to_thread(station.history, trainee)
        except LapsightError as exc:
            raise refused(503, exc) from exc
        return public({"trainee": trainee, "sessions": rows})
