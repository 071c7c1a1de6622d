"""The live station end to end on loopback: a synthetic session streamed as TCP JPEG into the
station, its dashboard served by uvicorn on a free port, driven over HTTP and WebSocket (the
browser tests are in test_dashboard.py)."""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import replace

import httpx
import pytest

from lapsight.live.station import (
    AT_EXPERT_LEVEL,
    NO_REFERENCE,
    NOT_YET,
    PROVISIONAL_AT,
    PROVISIONAL_NOT,
    StationConfig,
    verdict_of,
)
from lapsight.live.web import MAX_BODY_BYTES, path_roots, without_paths
from lapsight.sources.stream import StreamServer
from tests.conftest import cli
from tests.helpers import Running, two_mjpeg_frames, wait_for


@pytest.fixture
def running(rendered, tmp_path):
    r = Running(rendered, tmp_path)
    yield r
    r.close()


def test_state_advances_with_tips_and_video(running):
    with httpx.Client(base_url=running.url, timeout=60) as c:
        s1 = wait_for(lambda: (r := c.get("/api/state").json()).get("state") == "live" and r)
        s2 = wait_for(  # the video advances
            lambda: (r := c.get("/api/state").json())["frame"] > s1["frame"] and r
        )
        assert set(s2["tips"]) == {"left", "right"}
        assert any(t["tip_mm"][0] is not None for t in s2["tips"].values())
        assert s2["latency_ms"]["median"] is not None and s2["latency_ms"]["median"] > 0
        # The MJPEG stream: multipart JPEG frames.
        data = two_mjpeg_frames(c, "/video.mjpg")
        assert data.count(b"Content-Type: image/jpeg") >= 2


def test_the_3d_readout_is_three_processed_frames_behind_and_the_events_are_not(running):
    """The 3D readout (tips, trails, the live trajectory) shows the frame three processed
    frames back (the window smoother's lag); the frame's own result, with its events, is
    measured from the frame itself. Both latencies are reported."""
    st = running.station
    with st._lock:
        st.status_log = []
    wait_for(lambda: len(st.status_log) >= 12)
    with st._lock:  # the state and the log of processed frames, as of the same frame
        state, log = dict(st._state), [i for i, _ in st.status_log]
    assert state["frame"] == log[-1]
    assert state["readout_frame"] == log[-4]
    snap = st.snapshot()
    assert snap["lag_frames"] == 3
    assert snap["readout_latency_ms"]["median"] > snap["latency_ms"]["median"] > 0


def test_websocket_pushes_state(running):
    from websockets.sync.client import connect

    frames: list[int] = []
    with connect(f"ws://127.0.0.1:{running.port}/ws", open_timeout=60) as ws:
        # Paced by the station's own pushes: the first may come before any frame is processed
        # (no "frame" yet), so read until five frames have been pushed, 100 messages at most.
        for _ in range(100):
            f = json.loads(ws.recv(timeout=60)).get("frame")
            if f is not None:
                frames.append(f)
            if len(frames) >= 5:
                break
    assert len(frames) >= 3 and frames[-1] > frames[0]


def test_session_start_stop_report_and_history(running):
    with httpx.Client(base_url=running.url, timeout=30) as c:
        wait_for(lambda: c.get("/api/state").json().get("state") == "live")
        r = c.post("/api/session/start", json={"trainee": "Dana <script>", "task": "suturing"})
        assert r.status_code == 200, r.text
        sid = r.json()["sid"]
        assert "/" not in sid and "<" not in sid
        # A second start while recording is refused with the reason.
        again = c.post("/api/session/start", json={"trainee": "Eve"})
        assert again.status_code == 409 and "being recorded" in again.json()["detail"]
        wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 30)
        stop = c.post("/api/session/stop", json={})
        assert stop.status_code == 200, stop.text
        body = stop.json()
        assert body["frames"] > 30 and body["report_url"] == f"/sessions/{sid}/report"
        page = c.get(body["report_url"])
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert "Dana &lt;script&gt;" in page.text and "<script>" not in page.text
        folder = running.station.cfg.sessions_dir / sid
        for name in ("trajectory.csv", "events.csv", "rig.toml", "report.html", "metrics.json"):
            assert (folder / name).stat().st_size > 0, name
        # The stored trajectory is solved again offline; the live one is kept beside it.
        from lapsight.formats import read_trajectory

        live = read_trajectory(folder / "trajectory-live.csv")
        offline = read_trajectory(folder / "trajectory.csv")
        assert len(offline) == len(live) > 60
        assert offline.frame.tolist() == live.frame.tolist()
        assert offline.corners_px is not None and "sd_z_mm" in offline.extra
        bands = json.loads((folder / "trajectory.bands.json").read_text())
        assert {r["instrument"] for r in bands["instruments"]} == {"left", "right"}
        hist = c.get("/api/history", params={"trainee": "Dana <script>"}).json()
        assert len(hist["sessions"]) == 1 and hist["sessions"][0]["task"] == "suturing"
        # What the page's history table shows: the date and the verdict (no local experts for
        # suturing in a new database: the FLS time's provisional verdict, as the report's), the
        # session's folder relative to the sessions folder, and no file paths or metrics.
        row = hist["sessions"][0]
        assert set(row) == {
            "id", "date_utc", "task", "role", "station", "duration_s", "verdict", "verdict_reason",
            "session", "replay_url", "report_url",
        }  # fmt: skip
        # No station named: the host and the stream it reads.
        assert row["station"].endswith(f":tcp://127.0.0.1:{running.stream.port}")
        assert row["date_utc"].startswith("20") and row["date_utc"].endswith("+00:00")
        assert row["replay_url"] == f"/replay/{sid}" and row["report_url"].endswith("/report")
        assert row["verdict"] == "provisionally at the level"  # a few seconds against 112 s
        assert row["verdict_reason"].startswith("At the proficiency level: within the FLS")
        assert row["session"] == sid and row["role"] == "trainee" and row["duration_s"] > 0
        # Stopping again: nothing is recorded.
        assert c.post("/api/session/stop", json={}).status_code == 409


def test_a_row_in_flight_when_the_session_stops_is_written_before_the_last_ones(running):
    """The processing thread has a frame's row out of the window smoother, not yet written,
    when the session stops: it is written, before the rows the window still holds, and the
    live and offline trajectories have every recorded frame up to the last row, once and in
    order (before, that row was dropped and the offline one kept its frame: 62 rows against
    64 once on a loaded machine)."""
    st = running.station
    sid = st.start_session("Dana")
    wait_for(lambda: st._recording is not None and st._recording.frames > 20)
    write_row = st._write_row
    held, stopping = threading.Event(), threading.Event()

    def hooked(row, obs, tips):  # the first row after this: held until the stop has begun
        if not held.is_set():
            held.set()
            stopping.wait(timeout=120)  # a guard only: the test's thread sets it
        write_row(row, obs, tips)

    st._write_row = hooked
    try:
        assert held.wait(timeout=120)
        stopper = threading.Thread(target=st.stop_session)
        stopper.start()
        wait_for(lambda: st._recording is None)  # the stop has taken the recording away
        stopping.set()
        stopper.join(timeout=120)
        assert not stopper.is_alive()
    finally:
        del st._write_row
    from lapsight.formats import read_trajectory

    folder = st.cfg.sessions_dir / sid
    live = read_trajectory(folder / "trajectory-live.csv")
    offline = read_trajectory(folder / "trajectory.csv")
    frames = sorted(set(live.frame.tolist()))
    assert frames == list(range(len(frames))) and len(frames) > 20
    assert live.frame.tolist() == offline.frame.tolist()


def test_reports_cannot_leave_the_sessions_folder(running):
    with httpx.Client(base_url=running.url, timeout=60) as c:
        for path in (
            "/sessions/../../etc/passwd/report",
            "/sessions/%2e%2e%2f%2e%2e%2fetc%2fpasswd/report",
            "/sessions/..%2F..%2Fdb.sqlite/report",
            "/static/../web.py",
            "/static/%2e%2e/web.py",
        ):
            r = c.get(path)
            assert r.status_code == 404, (path, r.status_code)
            assert "root:" not in r.text and "def create_app" not in r.text


def test_request_bodies_are_limited(running):
    with httpx.Client(base_url=running.url, timeout=60) as c:
        r = c.post(
            "/api/session/start",
            content=b"{" + b" " * (MAX_BODY_BYTES + 10) + b"}",
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 413
        r = c.post("/api/session/start", json={"trainee": "x" * 500})
        assert r.status_code == 422


def test_color_calibration_from_a_click(running):
    with httpx.Client(base_url=running.url, timeout=60) as c:
        state = wait_for(
            lambda: (
                (s := c.get("/api/state").json())
                .get("tips", {})
                .get("left", {})
                .get("centroid_px", [None])[0]
                is not None
                and s
            )
        )
        u, v = state["tips"]["left"]["centroid_px"]
        r = c.post("/api/calibrate", json={"instrument": "left", "u": u / 479, "v": v / 269})
        assert r.status_code == 200, r.text
        low, high = r.json()["hsv_low"], r.json()["hsv_high"]
        # The left band is blue: hue about 100-125 in OpenCV's 0..179.
        assert 90 <= low[0] <= 125 and 95 <= high[0] <= 135
        bad = c.post("/api/calibrate", json={"instrument": "middle", "u": 0.5, "v": 0.5})
        assert bad.status_code == 409 and "unknown instrument" in bad.json()["detail"]


def test_token_is_required_when_set(rendered, tmp_path):
    r = Running(rendered, tmp_path, token="s3cret-token")
    try:
        wait_for(lambda: r.station.snapshot().get("state") == "live")  # a frame to send
        with httpx.Client(base_url=r.url, timeout=60) as c:
            assert c.get("/api/state").status_code == 401
            assert c.get("/").status_code == 401
            assert c.get("/api/state", params={"token": "wrong"}).status_code == 401
            ok = c.get("/", params={"token": "s3cret-token"})
            assert ok.status_code == 200
            # The page's cookie then carries the token for the page's own requests.
            assert c.get("/api/state").status_code == 200
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        with (
            pytest.raises((InvalidStatus, WebSocketException, ConnectionError)),
            connect(f"ws://127.0.0.1:{r.port}/ws", open_timeout=60) as ws,
        ):
            ws.recv(timeout=60)
        with connect(f"ws://127.0.0.1:{r.port}/ws?token=s3cret-token", open_timeout=60) as ws:
            assert "frame" in json.loads(ws.recv(timeout=60))
    finally:
        r.close()


def test_station_survives_the_stream_dropping(rendered, tmp_path):
    """The stream server goes away mid-session and comes back on the same port: the station
    keeps running, counts the gap, and the session's rows so far are kept."""
    r = Running(rendered, tmp_path)
    try:
        with httpx.Client(base_url=r.url, timeout=30) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = c.post("/api/session/start", json={"trainee": "Gus"}).json()["sid"]
            time.sleep(1.0)
            port = r.stream.port
            r.stream.close()
            time.sleep(1.0)
            before = c.get("/api/state").json()["frame"]
            r.stream = StreamServer.for_source(
                str(rendered / "video.avi"), loop=True, port=port
            ).start()
            wait_for(lambda: c.get("/api/state").json()["reconnects"] >= 1, timeout=20)
            wait_for(lambda: (c.get("/api/state").json()["frame"] or 0) != before, timeout=20)
            stop = c.post("/api/session/stop", json={}).json()
            assert stop["frames"] > 20
            rows = (r.station.cfg.sessions_dir / sid / "trajectory.csv").read_text().splitlines()
            assert len(rows) >= 2 * 20
    finally:
        r.close()


def test_the_readout_lag_is_bounded(tmp_path):
    """Issue 12 allows at most three frames of lag: more is refused, by the config and the CLI."""
    with pytest.raises(ValueError, match="lag_frames must be 0 to 3"):
        StationConfig(sessions_dir=tmp_path, lag_frames=4)
    assert StationConfig(sessions_dir=tmp_path).lag_frames == 3
    assert cli("live", "--source", "0", "--rig", tmp_path / "rig.toml", "--lag", "4") == 2


# ------------------------------------------------------ no absolute path in any JSON reply ----
# Any absolute path: POSIX (two levels at least, not a URL's or a unit's slash) or Windows.
ABSOLUTE = re.compile(r"(?<![\w.:/~-])/[^\s/'\"]+/|\b[A-Za-z]:\\")


def paths_in(value, where="", tmp: str = "") -> list[str]:
    """Every string in a JSON value that holds an absolute path (``*_url`` values are the
    dashboard's own URLs), with where it is."""
    if isinstance(value, dict):
        return [
            hit
            for k, v in value.items()
            if not k.endswith("_url")
            for hit in paths_in(v, f"{where}.{k}", tmp)
        ]
    if isinstance(value, list):
        return [hit for i, v in enumerate(value) for hit in paths_in(v, f"{where}[{i}]", tmp)]
    if isinstance(value, str) and (ABSOLUTE.search(value) or (tmp and tmp in value)):
        return [f"{where}: {value!r}"]
    return []


def test_no_json_reply_of_a_running_station_holds_an_absolute_path(running, tmp_path):
    """Every JSON endpoint, in every state a session goes through, and the errors: the
    sessions folder's paths come relative to it, every other path as its file name."""
    from websockets.sync.client import connect

    st = running.station
    sessions = st.cfg.sessions_dir
    replies: list[tuple[str, object]] = []
    with httpx.Client(base_url=running.url, timeout=60) as c:

        def get(path, **kw):
            r = c.get(path, **kw)
            replies.append((f"GET {path} {r.status_code}", r.json()))
            return r

        def post(path, body):
            r = c.post(path, json=body)
            replies.append((f"POST {path} {r.status_code}", r.json()))
            return r

        wait_for(lambda: c.get("/api/state").json().get("state") == "live")
        # The station says where things are in its messages: a folder in the sessions folder
        # (as a failed manifest update does) and a file elsewhere.
        st._say(f"session x: cannot update {sessions / 'x' / 'session.json'} (disk full)")
        st._say(f"warning: {tmp_path / 'rig.toml'}: the camera's distortion stops growing")
        get("/api/state")
        assert post("/api/session/start", {"trainee": "Ida"}).status_code == 200
        assert post("/api/session/start", {"trainee": "Jo"}).status_code == 409
        wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 10)
        get("/api/state")
        with connect(f"ws://127.0.0.1:{running.port}/ws", open_timeout=60) as ws:
            replies.append(("WS /ws", json.loads(ws.recv(timeout=60))))
        assert post("/api/session/stop", {}).status_code == 200
        assert post("/api/session/stop", {}).status_code == 409
        get("/api/sessions")
        get("/api/state")
        get("/api/history", params={"trainee": "Ida"})
        get("/api/history", params={"trainee": "nobody"})
        post("/api/calibrate", {"instrument": "middle", "u": 0.5, "v": 0.5})
        post("/api/calibrate", {"instrument": "left", "u": 0.5, "v": 0.5})
        # A session refused because its folder cannot be made: the error names the place.
        blocked = tmp_path / "not-a-folder"
        blocked.write_text("a file where the sessions folder should be")
        st.cfg = replace(st.cfg, sessions_dir=blocked)
        refused = post("/api/session/start", {"trainee": "Kim"})
        assert refused.status_code == 409 and "not-a-folder" in refused.json()["detail"]
        # The database refuses: its error names its file.
        st.cfg = replace(st.cfg, db_path=blocked / "db.sqlite")
        get("/api/history", params={"trainee": "Ida"})
    state = next(body for what, body in replies if what.startswith("GET /api/state"))
    said = [m.split(" ", 1)[1] for m in state["messages"]]  # without the time of day
    assert "session x: cannot update x/session.json (disk full)" in said  # relative
    assert "warning: rig.toml: the camera's distortion stops growing" in said  # its name
    assert {what.split()[-1] for what, _ in replies} >= {"200", "409", "503"}
    hits = [f"{what}: {hit}" for what, body in replies for hit in paths_in(body, tmp=str(tmp_path))]
    assert hits == []
    # The check itself sees a path.
    assert paths_in({"m": f"kept in {sessions}/a"}) and not paths_in({"m": "212 mm/s, tcp://x/y"})


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        ("kept in {s}/20261223-101010-Rosa", "kept in 20261223-101010-Rosa"),
        ("{s}/a/session.json: cannot write", "a/session.json: cannot write"),
        ("the sessions folder {s} is full", "the sessions folder sessions is full"),
        ("/home/ann/rig.toml: camera.K is missing", "rig.toml: camera.K is missing"),
        ("cannot open /var/lib/x.db.", "cannot open x.db."),
        ("C:\\Users\\ann\\rig.toml: bad", "rig.toml: bad"),
        ("moving fast (212 mm/s) — slow down", "moving fast (212 mm/s) — slow down"),
        ("source: tcp://127.0.0.1:8000 reconnecting", "source: tcp://127.0.0.1:8000 reconnecting"),
        ("1 / 2 of the frames", "1 / 2 of the frames"),
        ("session x started (<b>Ann</b>, free)", "session x started (<b>Ann</b>, free)"),
        ("a file (/etc/lapsight/rig.toml) is missing", "a file (rig.toml) is missing"),
    ],
)
def test_paths_in_replies_are_relative_or_names(tmp_path, text, shown):
    s = tmp_path / "sessions"
    assert without_paths(text.format(s=s), path_roots(s)) == shown.format(s=s)
    # The dashboard's URLs and the names people typed are given as they are.
    kept = {"report_url": "/sessions/x/report", "trainee": "/home/ann/x"}
    assert without_paths(kept, path_roots(s)) == kept


def test_the_verdict_of_a_skill_score():
    from types import SimpleNamespace as Score

    assert verdict_of(Score(at_expert_level=True, reason="")) == (AT_EXPERT_LEVEL, "")
    assert verdict_of(Score(at_expert_level=False, reason="")) == (NOT_YET, "")
    withheld = Score(at_expert_level=None, reason="the reference has 1 expert session")
    assert verdict_of(withheld) == (NO_REFERENCE, "the reference has 1 expert session")
    assert verdict_of(None)[0] == NO_REFERENCE
    # Without local experts, the published target's provisional verdict (the report's).
    from lapsight.assessment.coaching import coach

    slow = coach({"bimanual.task_time_s": 150.0}, {}, task="suturing")
    assert verdict_of(None, slow) == (PROVISIONAL_NOT, slow.headline)
    fast = coach({"bimanual.task_time_s": 90.0}, {}, task="suturing")
    assert verdict_of(withheld, fast)[0] == PROVISIONAL_AT
    assert verdict_of(None, coach({"bimanual.task_time_s": 90.0}, {}, task="free"))[0] == (
        NO_REFERENCE
    )


def test_running_metrics_run_only_while_recording_and_the_saving_is_said(running):
    """Before a session the state has no running metrics; while one is recorded it has them;
    while it is saved the state says so; after, the metrics stay as they were at the stop."""
    st = running.station
    wait_for(lambda: st.snapshot().get("state") == "live")
    snap = st.snapshot()
    assert snap["running"] is None and snap["last_running"] is None and snap["saving"] == []
    assert snap["task"] == "suturing"
    assert [t["name"] for t in snap["tasks"]] == [
        "suturing", "peg-transfer", "pattern-cutting", "knot-tying", "needle-passing", "free"
    ]  # fmt: skip
    sid = st.start_session("Lou")
    live = wait_for(lambda: (r := st.snapshot()["running"]) and r["task_time_s"] > 0.5 and r)
    assert live["target_time_s"] == 112.0 and set(live["instruments"]) == {"left", "right"}
    stopper = threading.Thread(target=st.stop_session)
    stopper.start()
    saving = wait_for(lambda: st.snapshot()["saving"])
    assert saving == [{"sid": sid, "trainee": "Lou", "task": "suturing"}]
    assert st.snapshot()["recording"] is None and st.snapshot()["running"] is None
    stopper.join()
    after = st.snapshot()
    assert after["saving"] == [] and after["running"] is None
    assert after["last_running"]["sid"] == sid
    assert after["last_running"]["running"]["task_time_s"] >= live["task_time_s"]
    done = after["sessions"][-1]
    assert done["sid"] == sid and done["report_url"] == f"/sessions/{sid}/report"
    assert done["verdict"] == PROVISIONAL_AT  # no local experts: the FLS time's, provisional


def test_the_first_frame_is_decoded_ahead_for_the_first_search(rendered, tmp_path, monkeypatch):
    """With "roi" decoding the station hints its first frames' search (the workspace) as soon
    as it is set up: the capture thread hands the first frame over decoded whole, and the
    station decodes nothing of it on demand (with several boxes starting at once, the first
    frames' decoding on the stations' threads was what lost frames)."""
    from lapsight.bench.pipeline import _jpegs
    from lapsight.live.station import Station
    from lapsight.rig import load_rig
    from lapsight.sources import jpeg
    from lapsight.sources.live import LiveSource

    if not jpeg.available():
        pytest.skip("the cropped JPEG decoder is not built")
    entry: list[tuple[bool, int]] = []
    after: list[int] = []
    process = Station._process

    def spy(self, frame, t, t0):
        region = frame.region
        entry.append((region.whole, region.decodes))
        process(self, frame, t, t0)
        after.append(region.decodes)

    monkeypatch.setattr(Station, "_process", spy)
    frames = _jpegs(rendered)[:3]
    go = threading.Event()  # the sender's first frame waits for the station to be set up

    def sent():
        assert go.wait(60)
        yield from frames

    server = StreamServer(sent(), port=0, realtime=True, fps=25.0, wait_for_client=True)
    server.start()
    source = LiveSource(f"tcp://127.0.0.1:{server.port}", idle_timeout_s=None)
    rig = load_rig(rendered / "rig.toml")
    cfg = StationConfig(sessions_dir=tmp_path, decode="roi", station="first-frame")
    station = Station(source, rig, cfg).prepare(jpeg.decode_full(frames[0]))
    try:
        station.start()
        go.set()
        wait_for(lambda: len(after) >= 1, timeout=60)
    finally:
        station.stop()
        server.close()
        source.close()
    assert entry[0] == (True, 1)  # decoded whole, once, before the station had it
    assert after[0] == 1  # and nothing more for it on demand
