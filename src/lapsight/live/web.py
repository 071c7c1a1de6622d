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
  session's report (looked up by id among the station's sessions, never a path from the
  request);
* ``POST /api/calibrate`` ``{"instrument", "u", "v"}``: a band's colour from a point clicked in
  the video (0..1 of its width and height);
* ``GET /api/history?trainee=NAME``: the trainee's sessions in the database.

Request bodies are limited to :data:`MAX_BODY_BYTES`.
"""

from __future__ import annotations

import asyncio
import hmac
import secrets
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from lapsight.errors import LapsightError
from lapsight.live.station import Station

STATIC = Path(__file__).with_name("static")
MAX_BODY_BYTES = 16 * 1024
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}


def new_token() -> str:
    """A random access token for a dashboard bound beyond this machine."""
    return secrets.token_urlsafe(18)


class StartBody(BaseModel):
    trainee: str = Field(min_length=1, max_length=80)
    task: str | None = Field(default=None, max_length=40)
    role: str = Field(default="trainee", pattern="^(trainee|expert)$")


class CalibrateBody(BaseModel):
    instrument: str = Field(min_length=1, max_length=40)
    u: float = Field(ge=0.0, le=1.0)
    v: float = Field(ge=0.0, le=1.0)


def create_app(
    station: Station,
    token: str | None = None,
    max_rate_hz: float = 25.0,
    rig_path: Path | None = None,
) -> FastAPI:
    """The dashboard app for ``station``. With ``token``, every HTTP request needs it (as
    ``?token=``, an ``Authorization: Bearer`` header or the cookie the page sets) and every
    WebSocket the ``?token=`` query; without one the app must only be bound to loopback."""
    app = FastAPI(title="lapsight live station", docs_url=None, redoc_url=None)

    def authorised(req_token: str | None, header: str | None, cookie: str | None) -> bool:
        if token is None:
            return True
        given = (
            req_token or cookie or (header[7:] if header and header.startswith("Bearer ") else None)
        )
        return given is not None and hmac.compare_digest(given, token)

    @app.middleware("http")
    async def guard(request: Request, call_next):
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_BODY_BYTES):
            return JSONResponse({"error": "request body too large"}, status_code=413)
        if not authorised(
            request.query_params.get("token"),
            request.headers.get("authorization"),
            request.cookies.get("lapsight_token"),
        ):
            return JSONResponse(
                {"error": "this station needs its access token (printed at its start)"},
                status_code=401,
            )
        response = await call_next(request)
        if token is not None and request.query_params.get("token") == token:
            response.set_cookie("lapsight_token", token, httponly=True, samesite="strict")
        return response

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/")
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    @app.get("/api/state")
    async def state() -> dict[str, Any]:
        return station.snapshot()

    @app.get("/video.mjpg")
    async def video() -> StreamingResponse:
        async def frames():
            last = -1
            period = 1.0 / max_rate_hz
            while True:
                version = await asyncio.to_thread(station.wait_update, last, 1.0)
                got = station.view_jpeg()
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

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        if not authorised(
            websocket.query_params.get("token"), None, websocket.cookies.get("lapsight_token")
        ):
            await websocket.close(code=4401)
            return
        await websocket.accept()
        last = -1
        period = 1.0 / max_rate_hz
        try:
            while True:
                last = await asyncio.to_thread(station.wait_update, last, 1.0)
                await websocket.send_json(station.snapshot())
                await asyncio.sleep(period)
        except (WebSocketDisconnect, RuntimeError):
            return

    @app.post("/api/session/start")
    async def start(body: StartBody) -> dict[str, Any]:
        try:
            sid = station.start_session(body.trainee, body.task, body.role)
        except LapsightError as exc:
            raise HTTPException(409, str(exc)) from exc
        return {"sid": sid}

    @app.post("/api/session/stop")
    async def stop() -> dict[str, Any]:
        try:
            s = await asyncio.to_thread(station.stop_session)
        except LapsightError as exc:
            raise HTTPException(409, str(exc)) from exc
        return {
            "sid": s.sid,
            "frames": s.frames,
            "report_url": f"/sessions/{s.sid}/report" if s.report else None,
            "problems": s.problems,
        }

    @app.get("/api/sessions")
    async def sessions() -> list[dict[str, Any]]:
        return station.snapshot()["sessions"]

    @app.get("/sessions/{sid}/report")
    async def report(sid: str) -> FileResponse:
        s = station.session(sid)
        if s is None or s.report is None or not s.report.is_file():
            raise HTTPException(404, "no such session report")
        return FileResponse(s.report, media_type="text/html")

    @app.post("/api/calibrate")
    async def calibrate(body: CalibrateBody) -> dict[str, Any]:
        try:
            low, high = station.calibrate_colour(body.instrument, body.u, body.v, rig_path)
        except LapsightError as exc:
            raise HTTPException(409, str(exc)) from exc
        return {"instrument": body.instrument, "hsv_low": list(low), "hsv_high": list(high)}

    @app.get("/api/history")
    async def history(trainee: str) -> dict[str, Any]:
        if not trainee or len(trainee) > 80:
            raise HTTPException(422, "give a trainee's name")
        try:
            from lapsight.assessment import sessions as db

            with db.open_db(station.cfg.db_path) as conn:
                rows = db.sessions_of(conn, trainee)
        except LapsightError as exc:
            raise HTTPException(503, str(exc)) from exc
        return {"trainee": trainee, "sessions": [_row(r) for r in rows]}

    return app


def _row(r: Any) -> dict[str, Any]:
    if isinstance(r, dict):
        return r
    if hasattr(r, "_asdict"):
        return r._asdict()
    if hasattr(r, "__dataclass_fields__"):
        from dataclasses import asdict

        return asdict(r)
    return dict(r)
