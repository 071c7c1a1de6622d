"""Session replay (issue 16, item 4): the station keeps each recorded session's video
(``video.mkv``) beside its trajectory, and the dashboard replays any session of its sessions
folder, this run's or an earlier one's: its video frame by frame, both tips' paths, its feedback
events and an expert's path of the same task. The browser side is in test_replay_browser.py.

The stations are real (the synthetic suturing clip streamed as TCP JPEG, or a video file),
driven over HTTP on loopback; every wait is for a state, never a fixed time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from click.testing import CliRunner

from lapsight.formats import read_trajectory
from lapsight.live.manifest import read_manifest
from lapsight.live.replay import SID, session_folder
from lapsight.live.station import Station, StationConfig
from lapsight.rig import load_rig
from lapsight.sinks.session_video import VIDEO_NAME, SessionVideo
from lapsight.sources.live import LiveSource
from lapsight.sources.video import FrameSource
from tests.helpers import Running, besides_band_advice, free_port, wait_for
from tests.test_live import paths_in
from tests.test_security import SECRET, raw_get

#: The recorded frames each session waits for before it is stopped (about 2.5 s of the clip).
FRAMES = 60
#: The rendered clip (4 s at 25 fps) once and a second more: whatever frame a recording starts
#: at (the stream loops, and how far it has got hangs on the machine), it holds every event of
#: the clip.
WHOLE_CLIP_FRAMES = 125
#: A tip in the replay against the trajectory: both rounded to 0.01 mm (the API's decimals).
READOUT_MM = 0.006
#: A JPEG of the clean camera image against the image itself: the mean absolute difference,
#: grey levels (JPEG 85 of the synthetic scene, its sensor noise included: 1.1 measured), and
#: the share of pixels off by over 60 levels (clean: under 2e-5 measured; the dashboard's
#: view, the tracking drawn on it: 1.4 %).
JPEG_DIFF = 2.5
OVERLAY_PIXELS = 0.002
#: A time rounded to the millisecond (the video's clock, the API's decimals) against the
#: trajectory's 0.1 ms: half a millisecond at most, and the doubles' own error on top (a
#: trajectory time of 2.2805 s shown as 2.280 s differs by 0.000500000000000167).
HALF_MS = 0.0005 + 1e-9


def record(c: httpx.Client, trainee: str, role: str = "trainee", frames: int = FRAMES) -> dict:
    """Record a session of ``frames`` frames from the dashboard's API; the stop's reply."""
    r = c.post("/api/session/start", json={"trainee": trainee, "task": "suturing", "role": role})
    assert r.status_code == 200, r.text
    sid = r.json()["sid"]
    wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) >= frames)
    stop = c.post("/api/session/stop", json={})
    assert stop.status_code == 200, stop.text
    assert stop.json()["sid"] == sid
    return stop.json()


@pytest.fixture(scope="module")
def sessions(rendered, tmp_path_factory):
    """Two sessions recorded by one run of the station (an expert's, then a trainee's), then a
    new run on the same sessions folder and database: every replay below is of an earlier
    run's session. Yields the new run with ``sids`` (expert, trainee) and ``messages`` (the
    first run's)."""
    tmp = tmp_path_factory.mktemp("replay")
    first = Running(rendered, tmp)
    try:
        with httpx.Client(base_url=first.url, timeout=60) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            expert = record(c, "Eli", role="expert")
            trainee = record(c, "Rosa", frames=WHOLE_CLIP_FRAMES)
            messages = c.get("/api/state").json()["messages"]
    finally:
        first.close()
    second = Running(rendered, tmp)
    second.sids = (expert["sid"], trainee["sid"])
    second.messages = messages
    second.tmp = tmp
    (tmp / "sessions" / "secret.txt").write_text(SECRET)
    (tmp / "secret.txt").write_text(SECRET)
    wait_for(lambda: second.station.snapshot().get("state") == "live")
    yield second
    second.close()


def _folder(sessions, sid: str) -> Path:
    return sessions.station.cfg.sessions_dir / sid


def test_each_session_keeps_its_video_every_frame_handed_over_on_the_trajectory_clock(sessions):
    for sid in sessions.sids:
        folder = _folder(sessions, sid)
        manifest = read_manifest(folder)
        info = manifest["video"]
        assert info["file"] == VIDEO_NAME and "error" not in info
        # Every recorded frame went to the video: written, or dropped by a full queue.
        assert info["frames"] + info["dropped"] == manifest["frames"] >= FRAMES
        assert info["bytes"] == (folder / VIDEO_NAME).stat().st_size > 0
        traj = read_trajectory(folder / "trajectory.csv")
        with SessionVideo(folder / VIDEO_NAME) as video:
            assert video.times_s.size == info["frames"]
            assert (video.width, video.height) == (480, 270)
            # The video's frames are the trajectory's, on the same clock (ms in the video).
            rows = np.unique(traj.time_s)
            assert len(rows) == manifest["frames"]
            nearest = np.abs(video.times_s[:, None] - rows[None, :]).min(axis=1)
            assert nearest.max() <= HALF_MS
            # The stream's JPEG bytes as they came: a frame at the stream's size decodes.
            _, jpeg = video.jpeg_at(video.times_s[len(video.times_s) // 2])
            img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (270, 480, 3)
        assert info["duration_s"] == pytest.approx(video.times_s[-1], abs=0.001)
        assert info["mb_per_minute"] > 0
    # The station measured the video's size at its start and said it.
    said = [m for m in sessions.messages if "session video: about" in m]
    assert len(said) == 1 and "MB a minute" in said[0] and "--no-session-video" in said[0]
    assert sessions.station.snapshot()["video"]["keep"] is True


def test_the_replay_api_gives_both_paths_the_events_the_pad_and_the_video(sessions):
    expert_sid, sid = sessions.sids
    folder = _folder(sessions, sid)
    with httpx.Client(base_url=sessions.url, timeout=60) as c:
        r = c.get(f"/api/sessions/{sid}/replay")
    assert r.status_code == 200, r.text
    data = r.json()
    assert paths_in(data, tmp=str(sessions.tmp)) == []  # no file paths
    assert data["sid"] == sid and data["trainee"] == "Rosa" and data["task"] == "suturing"
    # Both tips' paths: one entry per trajectory row of each instrument.
    traj = read_trajectory(folder / "trajectory.csv")
    assert set(data["paths"]) == {"left", "right"}
    for name, path in data["paths"].items():
        m = traj.instrument == name
        assert len(path["t"]) == len(path["x"]) == len(path["z"]) == int(m.sum()) >= FRAMES
        assert path["t"] == pytest.approx(traj.time_s[m].tolist(), abs=HALF_MS)
        for k, axis in enumerate("xyz"):
            want = traj.xyz_mm[m, k]
            got = np.array([np.nan if v is None else v for v in path[axis]])
            assert np.array_equal(np.isnan(got), np.isnan(want))  # unknown where unknown
            assert np.nanmax(np.abs(got - want), initial=0) <= READOUT_MM
        assert path["status"] == traj.status[m].tolist()
    # The feedback events, as events.csv has them.
    lines = (folder / "events.csv").read_text(encoding="utf-8").splitlines()[1:]
    assert len(data["events"]) == len(lines) > 0
    first = data["events"][0]
    assert set(first) == {"t_s", "kind", "state", "instrument", "message"}
    assert first["t_s"] == pytest.approx(float(lines[0].split(",")[0]))
    # The pad and the regions (as the dashboard's map has them), the video, the report.
    state = sessions.station.snapshot()
    assert data["pad_mm"] == state["pad_mm"] and data["regions"] == state["regions"]
    manifest = read_manifest(folder)
    assert data["video"] is True and data["frames"] == manifest["video"]["frames"]
    assert len(data["frame_times_s"]) == data["frames"]
    assert data["frame_url"] == f"/api/sessions/{sid}/frame"
    assert data["report_url"] == f"/sessions/{sid}/report"
    assert data["duration_s"] >= data["frame_times_s"][-1] > 0
    assert besides_band_advice(data["problems"]) == []
    # An expert's path of the same task: the expert session recorded before, from its start.
    expert = data["expert"]
    assert expert["trainee"] == "Eli" and expert["session"] == expert_sid
    expert_traj = read_trajectory(_folder(sessions, expert_sid) / "trajectory.csv")
    assert len(expert["paths"]["left"]["t"]) == int((expert_traj.instrument == "left").sum())
    assert expert["paths"]["left"]["t"][0] == 0.0
    # The expert's own replay offers no other expert (there is none), never itself.
    with httpx.Client(base_url=sessions.url, timeout=60) as c:
        assert c.get(f"/api/sessions/{expert_sid}/replay").json()["expert"] is None


def test_a_frame_is_the_jpeg_of_the_video_frame_shown_at_that_time(sessions):
    sid = sessions.sids[1]
    with SessionVideo(_folder(sessions, sid) / VIDEO_NAME) as video:
        times = video.times_s
        with httpx.Client(base_url=sessions.url, timeout=60) as c:
            for t in (0.0, float(times[len(times) // 2]) + 0.013, float(times[-1]) + 5.0):
                r = c.get(f"/api/sessions/{sid}/frame", params={"t": t})
                assert r.status_code == 200, r.text
                assert r.headers["content-type"] == "image/jpeg"
                shown, jpeg = video.jpeg_at(t)
                assert shown == pytest.approx(times[video.index_at(t)])
                assert r.content == jpeg and r.content[:2] == b"\xff\xd8"
                assert float(r.headers["x-frame-time"]) == pytest.approx(shown, abs=HALF_MS)
            for bad in ("nan", "inf", "-inf", "x"):
                r = c.get(f"/api/sessions/{sid}/frame", params={"t": bad})
                assert r.status_code == 422, bad


def test_the_replay_page_and_a_past_sessions_report_are_served(sessions):
    sid = sessions.sids[1]
    with httpx.Client(base_url=sessions.url, timeout=60) as c:
        page = c.get(f"/replay/{sid}")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert '<script src="/static/replay.js">' in page.text
        assert c.get("/static/replay.js").status_code == 200
        # An earlier run's report, from its session folder.
        assert sessions.station.session(sid) is None
        report = c.get(f"/sessions/{sid}/report")
        assert report.status_code == 200 and "Rosa" in report.text
        # The history rows link the replay and the report (relative URLs, no paths).
        rows = c.get("/api/history", params={"trainee": "Rosa"}).json()["sessions"]
    (row,) = rows
    assert row["session"] == sid
    assert row["replay_url"] == f"/replay/{sid}" and row["report_url"] == f"/sessions/{sid}/report"


# Ids that are not a session folder of the sessions folder: traversals, absolute paths, a file.
BAD_IDS = [
    "..",
    ".",
    "%2e%2e",
    "..%2f..%2fsecret.txt",
    "%2e%2e%2f%2e%2e%2fsecret.txt",
    "..%5c..%5csecret.txt",
    "%2fetc%2fpasswd",
    "%2F..%2F..%2Fsecret.txt",
    "C:%5CWindows%5Cwin.ini",
    "%5c%5cserver%5cshare",
    "secret.txt",
    "%00",
    "nobody",
]


def test_replay_ids_that_are_not_a_session_folder_are_refused(sessions):
    sid = sessions.sids[1]
    absolute = str(_folder(sessions, sid)).replace("/", "%2f")
    ids = [*BAD_IDS, absolute, f"{sid}%00", f"{sid}%2f..%2f..%2fsecret.txt", f"..%2f{sid}"]
    targets = []
    for bad in ids:
        targets += [
            f"/replay/{bad}",
            f"/api/sessions/{bad}/replay",
            f"/api/sessions/{bad}/frame?t=0",
            f"/sessions/{bad}/report",
        ]
    targets += [
        f"/replay/{sid}/../../secret.txt",
        f"/api/sessions/{sid}/../../../secret.txt",
        f"/api/sessions/{sid}/frame/../../../../secret.txt",
        "/replay/../../../../etc/passwd",
    ]
    for target in targets:
        status, body = raw_get(sessions.port, target)
        assert status in (400, 404), (target, status)
        assert SECRET.encode() not in body and b"root:" not in body, target
    # The check itself: names, not paths.
    root = sessions.station.cfg.sessions_dir
    assert session_folder(root, sid) == _folder(sessions, sid).resolve()
    for bad in ("..", "../" + sid, str(_folder(sessions, sid)), "secret.txt", sid + "/", ""):
        assert session_folder(root, bad) is None, bad
    assert SID.fullmatch(sid)


def test_a_session_being_recorded_is_not_replayed_until_it_is_saved(sessions):
    with httpx.Client(base_url=sessions.url, timeout=60) as c:
        sid = c.post("/api/session/start", json={"trainee": "Uma"}).json()["sid"]
        try:
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 5)
            state = c.get("/api/state").json()
            # While it records, the page shows the video's size so far.
            assert state["recording"]["video_mb"] is not None
            r = c.get(f"/api/sessions/{sid}/replay")
            assert r.status_code == 409 and "being recorded" in r.json()["detail"]
            assert c.get(f"/api/sessions/{sid}/frame", params={"t": 0}).status_code == 409
        finally:
            stop = c.post("/api/session/stop", json={}).json()
        assert stop["sid"] == sid
        assert c.get(f"/api/sessions/{sid}/replay").status_code == 200
        sessions_list = c.get("/api/sessions").json()
    assert sessions_list[-1]["replay_url"] == f"/replay/{sid}"


def test_without_the_video_the_replay_has_the_paths_and_the_events(rendered, tmp_path):
    r = Running(rendered, tmp_path, keep_video=False)  # from the start, never swapped in
    try:
        with httpx.Client(base_url=r.url, timeout=60) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = record(c, "Noa", frames=100)["sid"]
            folder = r.station.cfg.sessions_dir / sid
            assert not (folder / VIDEO_NAME).exists()
            assert "video" not in read_manifest(folder)
            data = c.get(f"/api/sessions/{sid}/replay").json()
            assert data["video"] is False and data["frames"] == 0 and data["frame_url"] is None
            assert (
                set(data["paths"]) == {"left", "right"} and len(data["paths"]["left"]["t"]) >= 100
            )
            assert len(data["events"]) > 0
            frame = c.get(f"/api/sessions/{sid}/frame", params={"t": 1.0})
            assert frame.status_code == 404 and "has no video" in frame.json()["detail"]
            assert c.get(f"/replay/{sid}").status_code == 200
            assert c.get("/api/state").json()["video"] == {"keep": False, "mb_per_minute": None}
    finally:
        r.close()


def _file_station(rendered, tmp_path) -> Station:
    """A started station on the rendered file played in real time (images, as a camera gives
    them, not a stream's JPEGs)."""
    source = LiveSource(str(rendered / "video.avi"), realtime=True)
    cfg = StationConfig(
        sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite", task="suturing"
    )
    return Station(source, load_rig(rendered / "rig.toml"), cfg).start()


def test_a_cameras_frames_are_kept_clean_without_the_overlay(rendered, tmp_path):
    """A source that gives images (a file here, as a camera does): the writer encodes the
    image as the camera gave it, not the dashboard's copy with the tracking drawn on it."""
    station = _file_station(rendered, tmp_path)
    try:
        wait_for(lambda: station.frames > 0)
        sid = station.start_session("Cam")
        wait_for(lambda: (station.snapshot()["recording"] or {}).get("frames", 0) >= 40)
        view = station.view_jpeg()
    finally:
        summary = station.stop()
    assert summary is not None and summary.sid == sid
    info = read_manifest(summary.folder)["video"]
    assert info["frames"] + info["dropped"] == summary.frames and info["frames"] > 0
    with FrameSource(rendered / "video.avi") as src:
        originals = np.stack([f.image for f in src if f.image is not None]).astype(np.int16)

    def nearest(jpeg: bytes) -> tuple[float, float]:
        """Against the camera's frame it is closest to: the mean difference, the share of
        pixels far off."""
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
        d = np.abs(originals - img[None])
        k = int(d.mean(axis=(1, 2, 3)).argmin())
        return float(d[k].mean()), float((d[k].max(axis=2) > 60).mean())

    with SessionVideo(summary.folder / VIDEO_NAME) as video:
        for t in video.times_s[:: max(1, len(video.times_s) // 5)]:
            mean, far = nearest(video.jpeg_at(float(t))[1])
            assert mean < JPEG_DIFF and far < OVERLAY_PIXELS, (t, mean, far)
    # ... while the dashboard's view of a frame, the tracking drawn on it, is far off.
    assert view is not None
    assert nearest(view[1])[1] > OVERLAY_PIXELS


def test_a_video_that_cannot_be_made_is_a_message_and_the_session_is_stored(
    rendered, tmp_path, monkeypatch
):
    """The video file cannot be created (a folder stands where it goes, as a real OS error):
    the session records and is stored all the same, and the station says why it has no
    video."""
    import lapsight.live.station as station_module

    made = station_module.SessionVideoWriter

    def blocked(path, width, height):
        Path(path).mkdir()
        return made(path, width, height)

    monkeypatch.setattr(station_module, "SessionVideoWriter", blocked)
    station = _file_station(rendered, tmp_path)
    try:
        wait_for(lambda: station.frames > 0)
        sid = station.start_session("Vic")
        wait_for(lambda: (station.snapshot()["recording"] or {}).get("frames", 0) >= 20)
    finally:
        summary = station.stop()
    assert summary is not None and summary.sid == sid and summary.db_id is not None
    manifest = read_manifest(summary.folder)
    assert manifest["state"] == "finished" and manifest["video"]["file"] is None
    assert "cannot write the session video" in manifest["video"]["error"]
    assert any("no session video" in m for m in station.messages)
    assert (summary.folder / "trajectory.csv").stat().st_size > 0 and summary.report is not None


@pytest.mark.parametrize("command", ["live", "demo"])
def test_the_session_video_options(command, rendered, tmp_path, monkeypatch):
    import lapsight.live.app as app
    from lapsight.cli import cli

    seen: list[StationConfig] = []

    def capture(*args, **kwargs):
        seen.append(next(a for a in args if isinstance(a, StationConfig)))

    monkeypatch.setattr(app, "run_live" if command == "live" else "run_demo", capture)
    if command == "live":
        base = [
            "live",
            "--source",
            str(rendered / "video.avi"),
            "--rig",
            str(rendered / "rig.toml"),
        ]
        base += ["--sessions", str(tmp_path / "s"), "--port", str(free_port())]
    else:
        base = ["demo", "--out", str(rendered), "--resolution", "480x270", "--no-browser"]
        base += ["--port", str(free_port())]
    runner = CliRunner()
    for extra, keep in (([], True), (["--no-session-video"], False), (["--session-video"], True)):
        result = runner.invoke(cli, [*base, *extra])
        assert result.exit_code == 0, result.output
        assert seen[-1].keep_video is keep
    help_text = " ".join(runner.invoke(cli, [command, "--help"], terminal_width=200).output.split())
    assert "--session-video / --no-session-video" in help_text and "MB a minute" in help_text


def test_replay_data_of_a_damaged_session_says_what_is_wrong(sessions, tmp_path):
    """A session folder with a torn trajectory and no events: the replay says so and still
    answers (never a 500)."""
    sid = "20000101-000000-Torn"
    folder = sessions.station.cfg.sessions_dir / sid
    folder.mkdir()
    (folder / "trajectory.csv").write_text("frame,time_s\n1,2,3\n")
    (folder / "session.json").write_text(json.dumps({"sid": sid, "task": "suturing"}))
    with httpx.Client(base_url=sessions.url, timeout=60) as c:
        r = c.get(f"/api/sessions/{sid}/replay")
        assert r.status_code == 200, r.text
        data = r.json()
        assert data["paths"] == {} and data["events"] == [] and data["video"] is False
        assert any("trajectory cannot be read" in p for p in data["problems"])
        assert paths_in(data, tmp=str(sessions.tmp)) == []
        assert c.get(f"/api/sessions/{sid}/frame", params={"t": 0}).status_code == 404
    assert math.isfinite(data["duration_s"])
