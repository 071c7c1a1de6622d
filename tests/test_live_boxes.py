"""Several boxes on one computer (issue 18, part 3): `lapsight live` with a --source, --rig and
--station per box, each box its own station (its own processing thread, sessions folder and
station id in the store), one dashboard with a tab per box.

Real processes and servers: the command runs as a subprocess of the installed CLI on two
loopback TCP JPEG streams of the rendered session, and is driven over HTTP, its WebSockets and,
when Debian's chromium is there, a real browser. Every wait is for a state (a reply, a file's
rows, a line of output, a page's text), never for a time: the timeouts are hang guards only.
"""

from __future__ import annotations

import json
import signal
from dataclasses import replace
from pathlib import Path

import httpx
import pytest

from lapsight.assessment.sessions import open_db, sessions_of
from lapsight.live.boxes import BOX_ID, Box, box_id
from lapsight.live.manifest import RECORDING, RECOVERED, read_manifest
from lapsight.live.station import Station, StationConfig, tab_state
from lapsight.live.web import create_app
from lapsight.rig import load_rig, save_rig
from lapsight.sources.live import LiveSource
from lapsight.sources.stream import StreamServer
from tests.conftest import cli, synth_static
from tests.helpers import HANG_GUARD_S, free_port, two_mjpeg_frames, wait_for
from tests.test_dashboard import CHROMIUM, shot
from tests.test_reliability_sessions import Proc

#: The two boxes' stations: the second one's name is HTML to escape, and its URL and folder
#: name is what is left of it in letters, digits, _ and -.
BOX_A, BOX_B = "box-a", "box <b>&2"
ID_A, ID_B = "box-a", "box-b-2"
GUARD_MS = int(HANG_GUARD_S * 1000)  # a hang guard, never a pace
ROWS_PER_FRAME = 2  # two instruments
LIVE = "document.getElementById('conn').textContent === 'live'"


def _env() -> dict[str, str]:
    import os

    env = {k: v for k, v in os.environ.items() if k != "LAPSIGHT_STATION"}
    env.update(COLUMNS="400", PYTHONUNBUFFERED="1")  # one message, one line
    return env


class Boxes:
    """`lapsight live` on two boxes in a subprocess: box 1 and box 2 read their own looping
    stream of the rendered session, each with its own copy of the rig."""

    def __init__(self, tmp: Path, rendered: Path, streams, name: str, *extra: object) -> None:
        rigs = []
        for n in (1, 2):
            path = tmp / f"rig-{n}.toml"
            if not path.exists():
                path.write_bytes((rendered / "rig.toml").read_bytes())
            rigs.append(path)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.sessions = tmp / "sessions"
        self.db = tmp / "db.sqlite"
        self.proc = Proc(
            tmp, name, "live",
            "--source", f"tcp://127.0.0.1:{streams[0].port}", "--rig", rigs[0], "--station", BOX_A,
            "--source", f"tcp://127.0.0.1:{streams[1].port}", "--rig", rigs[1], "--station", BOX_B,
            "--sessions", self.sessions, "--db", self.db, "--task", "suturing",
            "--port", self.port, *extra,
            env=_env(),
        )  # fmt: skip
        self.client = httpx.Client(base_url=self.url, timeout=60, follow_redirects=True)

        def up() -> bool:
            if self.proc.p.poll() is not None:
                raise AssertionError(f"{name} ended at its start:\n{self.proc.text}")
            try:
                return all(self.state(box)["state"] == "live" for box in ("", ID_A, ID_B))
            except (httpx.TransportError, ValueError, KeyError):
                return False

        try:
            wait_for(up)
        except BaseException:
            self.close()
            raise

    def state(self, box: str = "") -> dict:
        return self.client.get(f"/box/{box}/api/state" if box else "/api/state").json()

    def record(self, box: str, trainee: str, frames: int) -> str:
        r = self.client.post(f"/box/{box}/api/session/start", json={"trainee": trainee})
        assert r.status_code == 200, r.text
        wait_for(lambda: (self.state(box)["recording"] or {}).get("frames", 0) >= frames)
        return r.json()["sid"]

    def stop(self, sig: int = signal.SIGINT) -> int:
        self.proc.signal(sig)
        return self.proc.wait()

    def close(self) -> None:
        self.client.close()
        self.proc.kill()


@pytest.fixture(scope="module")
def streams(rendered):
    servers = [
        StreamServer.for_source(str(rendered / "video.avi"), loop=True, port=0).start()
        for _ in range(2)
    ]
    yield servers
    for server in servers:
        server.close()


@pytest.fixture(scope="module")
def boxes(rendered, streams, tmp_path_factory):
    running = Boxes(tmp_path_factory.mktemp("boxes"), rendered, streams, "boxes")
    yield running
    running.close()


def _stored(db: Path, trainee: str) -> list:
    with open_db(db) as conn:
        return sessions_of(conn, trainee)


def _rows(path: Path) -> int:
    return max(0, path.read_bytes().count(b"\n") - 1) if path.exists() else 0


# ---------------------------------------------------------------------------- recovery -----
def test_recover_finds_each_boxs_own_sessions(rendered, streams, tmp_path):
    """Both boxes record; the station is killed; the next start with --recover stores each
    box's session under its own station, from its own folder."""
    first = Boxes(tmp_path, rendered, streams, "first")
    try:
        sid_a = first.record(ID_A, "Ann", 30)
        sid_b = first.record(ID_B, "Ben", 30)
        for box, sid in ((ID_A, sid_a), (ID_B, sid_b)):
            frames = first.state(box)["recording"]["frames"]
            traj = first.sessions / box / sid / "trajectory.csv"
            wait_for(lambda traj=traj, n=frames: _rows(traj) >= ROWS_PER_FRAME * n)
        first.proc.p.kill()
        assert first.proc.wait() == -signal.SIGKILL
    finally:
        first.close()
    for box, sid in ((ID_A, sid_a), (ID_B, sid_b)):
        assert read_manifest(first.sessions / box / sid)["state"] == RECORDING

    again = Boxes(tmp_path, rendered, streams, "again", "--recover")
    try:
        # Nothing is left unfinished on either box.
        assert again.state(ID_A)["unfinished"] == again.state(ID_B)["unfinished"] == []
        assert again.stop(signal.SIGTERM) == 143
    finally:
        again.close()
    out = again.proc.text
    assert f"{BOX_A}: recovered {sid_a}" in out and f"{BOX_B}: recovered {sid_b}" in out, out
    for box, sid, station, trainee in ((ID_A, sid_a, BOX_A, "Ann"), (ID_B, sid_b, BOX_B, "Ben")):
        folder = again.sessions / box / sid
        assert read_manifest(folder)["state"] == RECOVERED
        (row,) = _stored(again.db, trainee)
        assert row.station == station and Path(row.trajectory_path).parent == folder.resolve()
    # Each box said its own stop.
    assert f"{BOX_A}: station stopped" in out and f"{BOX_B}: station stopped" in out


# ------------------------------------------------------------------- the command's checks ----
@pytest.fixture(scope="module")
def other_size(tmp_path_factory) -> Path:
    """A rendered clip at 640x360 with its rig (the rendered session is 480x270)."""
    out = tmp_path_factory.mktemp("other-size")
    synth_static(out, "640x360", 0.24)
    return out


def _rig_with_station(rendered: Path, tmp: Path, station: str) -> Path:
    path = tmp / f"rig-{box_id(station)}.toml"
    save_rig(replace(load_rig(rendered / "rig.toml"), station=station), path)
    return path


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("rigs", "2 --source but 3 --rig: give one --rig for every --source"),
        ("stations", "2 --source but 1 --station (two boxes may never share a station)"),
        ("same-stream", "box 1 and box 2 both read TCP://127.0.0.1:5555: each box needs its own"),
        ("same-camera", "box 1 and box 2 both read /dev/video0: each box needs its own camera"),
        ("same-file", "box 1 and box 3 both read"),
        ("rig-station", "box 1 and box 2 would both be station 'lab-1' (the `station` key of"),
        ("default-station", "would both be station"),
        ("same-id", "would share the URL and folder name 'a-b'"),
        ("env", "LAPSIGHT_STATION names one station ('lab') but 2 boxes need one each"),
        ("size", "box 2: "),
    ],
)
def test_the_boxes_are_checked_before_anything_starts(
    rendered, other_size, tmp_path, capsys, monkeypatch, case, message
):
    rig = rendered / "rig.toml"
    video = str(rendered / "video.avi")
    copy = tmp_path / "copy"  # the same clip under another folder: another source
    copy.mkdir()
    (copy / "video.avi").write_bytes((rendered / "video.avi").read_bytes())
    tcp = ["--source", "tcp://127.0.0.1:5555", "--source", "tcp://127.0.0.1:5556"]
    args = {
        "rigs": [*tcp, "--rig", rig, "--rig", rig, "--rig", rig],
        "stations": [*tcp, "--rig", rig, "--station", "box-1"],
        "same-stream": ["--source", "tcp://127.0.0.1:5555", "--source", "TCP://127.0.0.1:5555",
                        "--rig", rig],
        "same-camera": ["--source", "0", "--source", "/dev/video0", "--rig", rig],
        "same-file": ["--source", video, "--source", copy / "video.avi",
                      "--source", rendered / ".." / rendered.name / "video.avi", "--rig", rig,
                      "--station", "a", "--station", "b", "--station", "c"],
        "rig-station": [*tcp, "--rig", _rig_with_station(rendered, tmp_path, "lab-1")],
        # Two files of one name in two folders: the host name and the file's name, twice.
        "default-station": ["--source", video, "--source", copy / "video.avi", "--rig", rig],
        "same-id": [*tcp, "--rig", rig, "--station", "a.b", "--station", "a:b"],
        "env": [*tcp, "--rig", rig],
        # Box 2's rig is for another camera than its file's frames.
        "size": ["--source", video, "--rig", rig, "--source", other_size / "video.avi",
                 "--rig", rig, "--station", "a", "--station", "b"],
    }[case]  # fmt: skip
    if case == "env":
        monkeypatch.setenv("LAPSIGHT_STATION", "lab")
    else:
        monkeypatch.delenv("LAPSIGHT_STATION", raising=False)
    sessions = tmp_path / "sessions"
    code = cli("live", *args, "--sessions", sessions, "--db", tmp_path / "db.sqlite")
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and err.startswith("error: "), err
    assert err.strip().count("\n") == 0, err  # one line
    if case == "size":
        assert "frame 0 is 640x360 but the rig's camera" in err
        assert "the station was not started" in err
    # Nothing started: no sessions folder, no database.
    assert not sessions.exists() and not (tmp_path / "db.sqlite").exists()


def test_one_box_keeps_its_sessions_folder_and_urls(rendered, streams, tmp_path):
    """One --source: the sessions folder itself and the root URLs, with no tabs, as ever."""
    port = free_port()
    proc = Proc(
        tmp_path, "one", "live", "--source", f"tcp://127.0.0.1:{streams[0].port}",
        "--rig", rendered / "rig.toml", "--station", BOX_B, "--sessions", tmp_path / "sessions",
        "--db", tmp_path / "db.sqlite", "--port", port, env=_env(),
    )  # fmt: skip
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:

            def live() -> dict | None:
                assert proc.p.poll() is None, proc.text
                try:
                    state = c.get("/api/state").json()
                except httpx.TransportError:
                    return None
                return state if state.get("state") == "live" else None

            state = wait_for(live)
            assert state["station"] == BOX_B and "boxes" not in state
            page = c.get("/")
            assert page.status_code == 200 and 'class="tabs hidden"' in page.text
            assert c.get(f"/box/{ID_B}/").status_code == 404
            sid = c.post("/api/session/start", json={"trainee": "Cy"}).json()["sid"]
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 5)
            assert c.post("/api/session/stop", json={}).status_code == 200
        assert (tmp_path / "sessions" / sid / "trajectory.csv").is_file()
        proc.signal(signal.SIGINT)
        assert proc.wait() == 130
    finally:
        proc.kill()
    assert "station stopped" in proc.text and f"{BOX_B}: station stopped" not in proc.text


# ------------------------------------------------------------------------- the dashboard ----
def test_each_box_has_its_tab_its_state_and_its_video(boxes):
    c = boxes.client
    # The first box at the root, as with one box, and every box under /box/ID/.
    root, page_a, page_b = (c.get(p) for p in ("/", f"/box/{ID_A}/", f"/box/{ID_B}/"))
    for page in (root, page_a, page_b):
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        # A tab per box, the station's name escaped (it is a user's text).
        assert f'href="/box/{ID_A}/"' in page.text and f'href="/box/{ID_B}/"' in page.text
        assert "box &lt;b&gt;&amp;2" in page.text and BOX_B not in page.text
    assert f'data-box="{ID_A}" aria-current="page"' in root.text
    assert f'data-box="{ID_A}" aria-current="page"' in page_a.text
    assert f'data-box="{ID_B}" aria-current="page"' in page_b.text
    assert 'src="/video.mjpg"' in root.text and f'src="/box/{ID_B}/video.mjpg"' in page_b.text
    assert "<title>lapsight: box &lt;b&gt;&amp;2</title>" in page_b.text
    assert c.get(f"/box/{ID_B}").url.path == f"/box/{ID_B}/"  # redirected to the page
    assert c.get("/box/nobody/").status_code == 404
    # Each box's state is its own station's, with every box's tab state.
    assert boxes.state()["station"] == boxes.state(ID_A)["station"] == BOX_A
    state_b = boxes.state(ID_B)
    assert state_b["station"] == BOX_B
    tabs = {t["id"]: t for t in state_b["boxes"]}
    assert list(tabs) == [ID_A, ID_B]
    assert tabs[ID_B]["station"] == BOX_B and tabs[ID_B]["page_url"] == f"/box/{ID_B}/"
    assert {t["state"] for t in tabs.values()} == {"live"}
    # Box 2's video and its WebSocket.
    data = two_mjpeg_frames(c, f"/box/{ID_B}/video.mjpg")
    assert data.count(b"Content-Type: image/jpeg") >= 2
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{boxes.port}/box/{ID_B}/ws", open_timeout=60) as ws:
        pushed = json.loads(ws.recv(timeout=60))
    assert pushed["station"] == BOX_B and [t["id"] for t in pushed["boxes"]] == [ID_A, ID_B]


def test_a_session_on_box_2_is_box_2s_alone(boxes):
    c = boxes.client
    trainee = "Dana <i>"
    sid = boxes.record(ID_B, trainee, 30)
    # Box 1 records nothing; the tabs say which box records.
    assert boxes.state(ID_A)["recording"] is None
    tabs = {t["id"]: t for t in boxes.state(ID_A)["boxes"]}
    assert tabs[ID_B]["recording"] == sid and tabs[ID_A]["recording"] is None
    # Box 1 cannot stop box 2's session.
    assert c.post(f"/box/{ID_A}/api/session/stop", json={}).status_code == 409
    stop = c.post(f"/box/{ID_B}/api/session/stop", json={})
    assert stop.status_code == 200, stop.text
    body = stop.json()
    assert body["sid"] == sid and body["frames"] >= 30
    assert body["report_url"] == f"/box/{ID_B}/sessions/{sid}/report"
    report = c.get(body["report_url"])
    assert report.status_code == 200 and "Dana &lt;i&gt;" in report.text
    assert c.get(f"/sessions/{sid}/report").status_code == 404  # not box 1's
    assert c.get(f"/box/{ID_A}/sessions/{sid}/report").status_code == 404
    # Its folder is in box 2's folder, and in no other.
    folder = boxes.sessions / ID_B / sid
    for name in ("trajectory.csv", "events.csv", "rig.toml", "report.html", "session.json"):
        assert (folder / name).stat().st_size > 0, name
    assert read_manifest(folder)["station"] == BOX_B
    assert not (boxes.sessions / sid).exists() and not (boxes.sessions / ID_A / sid).exists()
    # Stored under box 2's station.
    (row,) = _stored(boxes.db, trainee)
    assert row.station == BOX_B and Path(row.trajectory_path).parent == folder.resolve()
    # This run's sessions, each box its own: box 2 lists it, box 1 (at either URL) does not.
    assert [s["sid"] for s in c.get(f"/box/{ID_B}/api/sessions").json()] == [sid]
    assert c.get("/api/sessions").json() == c.get(f"/box/{ID_A}/api/sessions").json() == []
    # The history comes from the shared store: box 2 links the session's replay, box 1 shows
    # the row (another box's station) without links into a folder that is not its own.
    (hist_b,) = c.get(f"/box/{ID_B}/api/history", params={"trainee": trainee}).json()["sessions"]
    assert hist_b["station"] == BOX_B and hist_b["replay_url"] == f"/box/{ID_B}/replay/{sid}"
    (hist_a,) = c.get("/api/history", params={"trainee": trainee}).json()["sessions"]
    assert hist_a["station"] == BOX_B and hist_a["replay_url"] is None
    # Its replay, under box 2's prefix.
    assert c.get(hist_b["replay_url"]).status_code == 200
    assert c.get(f"/replay/{sid}").status_code == 404
    data = c.get(f"/box/{ID_B}/api/sessions/{sid}/replay").json()
    assert data["frame_url"] == f"/box/{ID_B}/api/sessions/{sid}/frame"
    frame = c.get(data["frame_url"], params={"t": 0.5})
    assert frame.status_code == 200 and frame.headers["content-type"] == "image/jpeg"


@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is missing")
def test_switching_tabs_in_a_browser(browser, boxes):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(boxes.url + "/")
    page.wait_for_function(LIVE, timeout=GUARD_MS)
    tabs = page.locator("#boxes a.tab")
    assert tabs.count() == 2
    assert tabs.nth(0).get_attribute("aria-current") == "page"
    assert page.inner_text(f"#boxes a[data-box='{ID_B}'] .box-name") == BOX_B  # as typed
    # Box 2's tab says its state as the station pushes it.
    page.wait_for_function(
        f"document.querySelector(\"#boxes a[data-box='{ID_B}'] .box-status\").dataset.status"
        " === 'live'",
        timeout=GUARD_MS,
    )
    shot(page, "dashboard-boxes")
    tabs.nth(1).click()
    page.wait_for_url(f"**/box/{ID_B}/", timeout=GUARD_MS)
    page.wait_for_function(LIVE, timeout=GUARD_MS)
    assert page.title() == f"lapsight: {BOX_B}"
    assert page.locator("#boxes a.tab").nth(1).get_attribute("aria-current") == "page"
    # The page is box 2's: its video plays and its frames advance.
    frame0 = int(page.get_attribute("#rate", "data-frame") or 0)
    page.wait_for_function(
        f"Number(document.getElementById('rate').dataset.frame) > {frame0 + 5}", timeout=GUARD_MS
    )
    assert page.evaluate("document.getElementById('video').naturalWidth") > 0
    assert page.evaluate("new URL(document.getElementById('video').src).pathname") == (
        f"/box/{ID_B}/video.mjpg"
    )
    page.close()


# ------------------------------------------------------------------------- a box's state ----
@pytest.mark.parametrize(
    ("station", "source", "frames", "shown"),
    [
        ("live", "live", 10, "live"),
        ("live", "reconnecting", 10, "reconnecting"),
        ("reconnecting", "reconnecting", 10, "reconnecting"),
        ("starting", "connecting", 0, "no camera"),  # --wait, the camera not there yet
        ("stopped", "ended", 0, "no camera"),  # a file without one frame
        ("starting", "live", 0, "starting"),  # frames come, the pipeline is set up
        ("error", "live", 0, "error"),  # the frames are not the rig camera's size
        ("stopped", "ended", 100, "stopped"),  # a file played to its end
    ],
)
def test_a_boxs_state_in_a_word(station, source, frames, shown):
    assert tab_state(station, source, frames) == shown


@pytest.mark.parametrize(
    ("station", "made"),
    [
        ("box-2", "box-2"),
        ("skills lab:2", "skills-lab-2"),
        ("box <b>&2", "box-b-2"),
        ("pc:tcp://127.0.0.1:5555", "pc-tcp-127-0-0-1-5555"),
        ("::", "box"),
        ("x" * 80, "x" * 60),
    ],
)
def test_a_boxs_id(station, made):
    assert box_id(station) == made and BOX_ID.fullmatch(made)


def test_a_box_without_its_camera_says_so_on_its_tab(rendered, streams, tmp_path):
    """A box whose camera is not there (``--wait``: its source keeps trying) is "no camera" on
    every page's tab while the other box is live."""
    import threading

    import uvicorn

    rig = load_rig(rendered / "rig.toml")
    made: list[Box] = []
    server = None
    try:
        for name, spec, wait in (
            ("box-a", f"tcp://127.0.0.1:{streams[0].port}", False),
            ("box-c", f"tcp://127.0.0.1:{free_port()}", True),  # nothing listens there
        ):
            cfg = StationConfig(
                sessions_dir=tmp_path / "sessions" / name, db_path=tmp_path / "db.sqlite",
                station=name,
            )  # fmt: skip
            made.append(Box(name, Station(LiveSource(spec, wait=wait), rig, cfg).start()))
        port = free_port()
        server = uvicorn.Server(
            uvicorn.Config(create_app(made), port=port, log_level="warning", lifespan="off")
        )
        threading.Thread(target=server.run, daemon=True).start()
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:

            def tabs() -> dict | None:
                try:
                    state = c.get("/api/state").json()
                except httpx.TransportError:
                    return None
                return (
                    {t["id"]: t["state"] for t in state["boxes"]}
                    if state["state"] == "live"
                    else None
                )

            assert wait_for(tabs) == {"box-a": "live", "box-c": "no camera"}
            assert (
                c.get("/box/box-c/api/state").json()["boxes"] == c.get("/api/state").json()["boxes"]
            )
            page = c.get("/box/box-a/").text
            assert 'data-box="box-c"><span class="box-name">box-c</span> ' in page
            assert '<span class="box-status" data-status="no camera">no camera</span>' in page
    finally:
        if server is not None:
            server.should_exit = True
        for box in made:
            box.station.stop()
