"""Nothing lost: faults injected into `lapsight track`, `lapsight live` and `lapsight demo` while
they write a trajectory or record a session, and what is kept (docs/reliability.md, "Sessions
and files").

Real processes, real signals, real SQLite: each run is a subprocess of the installed CLI,
stopped with SIGINT, SIGTERM or SIGKILL part way; the stream is the TCP JPEG path from this
process; a write error is a real one (the file size limit, RLIMIT_FSIZE, set on the running
station); a locked database is a second connection holding ``BEGIN EXCLUSIVE``.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import httpx
import pytest

from lapsight.assessment.sessions import open_db, sessions_of
from lapsight.formats import TruncatedFileWarning, read_trajectory
from lapsight.live.manifest import (
    FINISHED,
    INTERRUPTED,
    RECORDING,
    RECOVERED,
    UNSAVED,
    find_unfinished,
    read_manifest,
    recover,
)
from lapsight.live.station import Station, StationConfig, StationError
from lapsight.rig import load_rig
from lapsight.sinks.outputs import SpaceLimits, free_mb
from lapsight.sources.live import LiveSource
from lapsight.sources.stream import StreamServer
from tests.conftest import cli
from tests.helpers import Running, besides_band_advice, free_port, wait_for

#: The long video for `track` is the rendered clip this many times over (2500 frames at
#: 480x270: several seconds of tracking, so a signal lands mid-video).
LOOPS = 25
#: Seconds a stopped process has to exit (it assesses and saves the session first).
EXIT_S = 60.0
#: Rows per frame (two instruments).
ROWS_PER_FRAME = 2


# ------------------------------------------------------------------------------ helpers -------
def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.endswith("_FREE_MB")}
    env.update(COLUMNS="400", PYTHONUNBUFFERED="1", **extra)  # one message, one line
    return env


class Proc:
    """A lapsight subprocess with its output in files (no pipe to fill up)."""

    def __init__(self, tmp: Path, name: str, *args: object, env: dict | None = None) -> None:
        self.out = tmp / f"{name}.out"
        self.err = tmp / f"{name}.err"
        with open(self.out, "wb") as out, open(self.err, "wb") as err:
            self.p = subprocess.Popen(
                [sys.executable, "-m", "lapsight.cli", *(str(a) for a in args)],
                stdout=out,
                stderr=err,
                stdin=subprocess.DEVNULL,
                env=env or _env(),
            )

    @property
    def text(self) -> str:
        return self.out.read_text(errors="replace") + self.err.read_text(errors="replace")

    def signal(self, sig: int) -> None:
        self.p.send_signal(sig)

    def wait(self, timeout: float = EXIT_S) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise AssertionError(f"the process did not exit in {timeout} s:\n{self.text}") from None

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def _data_rows(path: Path) -> int:
    return max(0, path.read_bytes().count(b"\n") - 1)


@pytest.fixture(scope="module")
def long_video(rendered, tmp_path_factory) -> Path:
    """The rendered clip LOOPS times over, with its rig: a video long enough to stop part way."""
    out = tmp_path_factory.mktemp("long-video")
    cap = cv2.VideoCapture(str(rendered / "video.avi"))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(out / "video.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25, (w, h))
    for _ in range(LOOPS):
        for img in frames:
            writer.write(img)
    writer.release()
    shutil.copy(rendered / "rig.toml", out / "rig.toml")
    shutil.copy(rendered / "truth.csv", out / "truth.csv")
    return out


@pytest.fixture
def stream(rendered):
    server = StreamServer.for_source(str(rendered / "video.avi"), loop=True, port=0).start()
    yield server
    server.close()


def _track(tmp: Path, video: Path, out: Path, *extra: object) -> Proc:
    return Proc(
        tmp, "track", "track", video / "video.avi", "--rig", video / "rig.toml", "--out", out,
        *extra,
    )  # fmt: skip


def _wait_rows(path: Path, rows: int, proc: Proc, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and _data_rows(path) >= rows:
            return
        if proc.p.poll() is not None:
            raise AssertionError(f"the run ended before {rows} rows:\n{proc.text}")
        time.sleep(0.05)
    raise AssertionError(f"fewer than {rows} rows in {timeout} s:\n{proc.text}")


# ------------------------------------------------------------------------------ track ---------
@pytest.mark.parametrize(
    ("sig", "code"),
    [
        pytest.param(signal.SIGTERM, 143, id="SIGTERM"),
        pytest.param(signal.SIGINT, 130, id="SIGINT"),
    ],
)
def test_track_stopped_by_a_signal_writes_every_frame_tracked(long_video, tmp_path, sig, code):
    out = tmp_path / "traj.csv"
    proc = _track(tmp_path, long_video, out)
    try:
        _wait_rows(out, 100, proc)
        proc.signal(sig)
        assert proc.wait() == code, proc.text
    finally:
        proc.kill()
    lines = [line for line in proc.text.splitlines() if "stopped by" in line]
    assert len(lines) == 1, proc.text
    name = "SIGTERM" if sig == signal.SIGTERM else "Ctrl-C (SIGINT)"
    assert f"stopped by {name} after" in lines[0] and str(out) in lines[0]
    read = int(lines[0].split(" after ")[1].split()[0])
    written = int(lines[0].split(": ")[-1].split()[0])
    assert out.read_bytes().endswith(b"\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedFileWarning)
        t = read_trajectory(out)
    # Every frame read was tracked and written, the smoother's last half second included, and
    # the run did stop part way through the video.
    frames = sorted(set(t.frame.tolist()))
    assert read == written == len(frames), lines[0]
    assert frames == list(range(len(frames)))
    assert len(t) == ROWS_PER_FRAME * len(frames)
    assert 100 // ROWS_PER_FRAME <= len(frames) < LOOPS * 100


def test_track_killed_keeps_every_flushed_frame_readable_by_every_command(long_video, tmp_path):
    out = tmp_path / "traj.csv"
    proc = _track(tmp_path, long_video, out)
    try:
        _wait_rows(out, 200, proc)
        proc.p.kill()  # SIGKILL: nothing runs after it
        assert proc.wait() == -signal.SIGKILL
    finally:
        proc.kill()
    rows = _data_rows(out)
    assert rows >= 200
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedFileWarning)
        t = read_trajectory(out)  # whole lines only: the writer never writes part of one
    frames = t.frame.tolist()
    assert len(t) == rows and sorted(set(frames)) == list(range(max(frames) + 1))
    # Every frame but possibly the last has both instruments (a flush may fall between them).
    counts = {f: frames.count(f) for f in set(frames)}
    assert all(counts[f] == ROWS_PER_FRAME for f in counts if f != max(frames))
    # A writer killed mid-line on another system leaves a partial last line: readers drop it.
    torn = tmp_path / "torn.csv"
    torn.write_bytes(out.read_bytes() + b"9999,399.96,left,detec")
    with pytest.warns(TruncatedFileWarning):
        assert len(read_trajectory(torn)) == rows
    rig, db = long_video / "rig.toml", tmp_path / "db.sqlite"
    for path in (out, torn):
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always", TruncatedFileWarning)
            assert cli("evaluate", path, "--truth", long_video / "truth.csv", "--no-plot") == 0
            args = ["assess", path, "--rig", rig, "--task", "suturing", "--trainee", "Kim"]
            assert cli(*args, "--db", db) == 0
        assert len(seen) == (2 if path == torn else 0), [str(w.message) for w in seen]
        assert path.with_name(f"{path.stem}.report.html").stat().st_size > 0


def test_track_refuses_an_unwritable_output_at_the_start(long_video, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    for option, path, said in (
        ("--out", blocker / "sub" / "t.csv", "a part of the path is a file"),
        ("--overlay", blocker / "o.mp4", "the overlay folder is a file, not a folder"),
    ):
        args = ["track", long_video / "video.avi", "--rig", long_video / "rig.toml"]
        args += ["--out", tmp_path / "t.csv"] if option == "--overlay" else []
        started = time.monotonic()
        assert cli(*args, option, path) == 1
        err = capsys.readouterr().err
        assert said in err and str(blocker) in err, err
        assert time.monotonic() - started < 20  # at the start, not after the video
        assert not (tmp_path / "t.csv").exists()  # nothing was tracked


def test_track_checks_free_space_against_the_thresholds(rendered, tmp_path):
    free = free_mb(tmp_path)
    args = ["track", rendered / "video.avi", "--rig", rendered / "rig.toml"]
    proc = subprocess.run(
        [sys.executable, "-m", "lapsight.cli", *map(str, args), "--out", str(tmp_path / "t.csv")],
        env=_env(LAPSIGHT_MIN_FREE_MB=f"{free + 1e6:.0f}"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stderr
    assert "MB free on its disk, under the" in proc.stderr and "free some space" in proc.stderr
    assert not (tmp_path / "t.csv").exists()
    # Above the refusal threshold, under the warning one: a warning, and the run goes on.
    proc = subprocess.run(
        [
            sys.executable, "-m", "lapsight.cli", "track", str(rendered / "video.avi"),
            "--rig", str(rendered / "rig.toml"), "--out", str(tmp_path / "t.csv"),
        ],
        env=_env(LAPSIGHT_MIN_FREE_MB="0", LAPSIGHT_WARN_FREE_MB=f"{free + 1e6:.0f}"),
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "a long run may fill it" in proc.stderr
    assert _data_rows(tmp_path / "t.csv") == ROWS_PER_FRAME * 100


# ------------------------------------------------------------------------------ live ----------
class Live:
    """`lapsight live` (or `demo`) in a subprocess, with its dashboard's URL."""

    def __init__(self, tmp: Path, name: str, args: list, port: int, env=None) -> None:
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        self.proc = Proc(tmp, name, *args, "--port", port, env=env)
        self.client = httpx.Client(base_url=self.url, timeout=60)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.p.poll() is not None:
                raise AssertionError(f"{name} ended at its start:\n{self.proc.text}")
            try:
                if self.client.get("/api/state").json().get("state") == "live":
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.proc.kill()
        raise AssertionError(f"{name}'s dashboard did not come up:\n{self.proc.text}")

    def state(self) -> dict:
        return self.client.get("/api/state").json()

    def record(self, trainee: str, frames: int) -> str:
        r = self.client.post("/api/session/start", json={"trainee": trainee, "task": "suturing"})
        assert r.status_code == 200, r.text
        wait_for(lambda: (self.state()["recording"] or {}).get("frames", 0) >= frames, 30)
        return r.json()["sid"]

    def close(self) -> None:
        self.client.close()
        self.proc.kill()


def _live(tmp: Path, rendered: Path, stream, name: str = "live", *extra, env=None) -> Live:
    args = [
        "live", "--source", f"tcp://127.0.0.1:{stream.port}", "--rig", rendered / "rig.toml",
        "--sessions", tmp / "sessions", "--db", tmp / "db.sqlite", "--task", "suturing", *extra,
    ]  # fmt: skip
    return Live(tmp, name, args, free_port(), env)


def _stored(db_path: Path, trainee: str) -> list:
    with open_db(db_path) as db:
        return sessions_of(db, trainee)


@pytest.mark.parametrize(
    ("command", "sig", "code"),
    [
        pytest.param("live", signal.SIGTERM, 143, id="live-SIGTERM"),
        pytest.param("live", signal.SIGINT, 130, id="live-SIGINT"),
        pytest.param("demo", signal.SIGTERM, 143, id="demo-SIGTERM"),
    ],
)
def test_a_signal_closes_assesses_and_stores_the_session(
    rendered,
    stream,
    tmp_path,
    command,
    sig,
    code,
):
    if command == "live":
        live = _live(tmp_path, rendered, stream)
        sessions, db = tmp_path / "sessions", tmp_path / "db.sqlite"
    else:  # the demo streams its own rendered session: give it the small one
        demo_dir = tmp_path / "demo"
        demo_dir.mkdir()
        for name in ("video.avi", "rig.toml"):
            shutil.copy(rendered / name, demo_dir / name)
        # The demo keeps its own database beside its outputs (never the user's).
        sessions, db = demo_dir / "sessions", demo_dir / "sessions.sqlite"
        args = ["demo", "--out", demo_dir, "--resolution", "480x270", "--no-browser"]
        live = Live(tmp_path, "demo", args, free_port(), _env(LAPSIGHT_DB=str(tmp_path / "x.db")))
    try:
        sid = live.record("Ines", 40)
        manifest = read_manifest(sessions / sid)
        assert manifest["state"] == RECORDING and manifest["pid"] == live.proc.p.pid
        # An open dashboard video stream must not hold the stop up.
        with live.client.stream("GET", "/video.mjpg") as video:
            next(video.iter_bytes())
            live.proc.signal(sig)
            assert live.proc.wait() == code, live.proc.text
    finally:
        live.close()
    text = live.proc.text
    assert f"session {sid} saved in" in text, text
    folder = sessions / sid
    manifest = read_manifest(folder)
    assert manifest["state"] == FINISHED and manifest["db_id"] is not None, manifest
    assert manifest["frames"] >= 40 and besides_band_advice(manifest["problems"]) == []
    t = read_trajectory(folder / "trajectory.csv")
    assert len(t) == ROWS_PER_FRAME * manifest["frames"]  # every frame, closed whole
    for name in ("report.html", "metrics.json", "events.csv", "rig.toml"):
        assert (folder / name).stat().st_size > 0, name
    (row,) = _stored(db, "Ines")
    assert row.id == manifest["db_id"] and row.task == "suturing"
    assert Path(row.trajectory_path) == (folder / "trajectory.csv").resolve()


def test_killed_station_keeps_the_rows_and_the_next_start_recovers_them(
    rendered,
    stream,
    tmp_path,
):
    live = _live(tmp_path, rendered, stream, "live1")
    try:
        sid = live.record("Jon", 30)
        flushed = live.state()["recording"]["frames"]
        # Until the rows of `flushed` frames are in the file (they go out once a second): an
        # event, not a time, so a busy machine only makes it wait longer.
        traj = tmp_path / "sessions" / sid / "trajectory.csv"
        wait_for(lambda: _data_rows(traj) >= ROWS_PER_FRAME * flushed)
        live.proc.p.kill()
        assert live.proc.wait() == -signal.SIGKILL
    finally:
        live.close()
    folder = tmp_path / "sessions" / sid
    assert read_manifest(folder)["state"] == RECORDING
    traj = folder / "trajectory.csv"
    assert _data_rows(traj) >= ROWS_PER_FRAME * flushed
    t = read_trajectory(traj)
    assert len(t) >= ROWS_PER_FRAME * flushed
    report = tmp_path / "assessed.html"
    assert cli("assess", traj, "--rig", folder / "rig.toml", "--no-save", "--out", report) == 0
    # A torn last line, as a kill in the middle of a write on another system would leave.
    with open(traj, "ab") as f:
        f.write(b"99999,12.3,left,pred")
    rows = _data_rows(traj)

    # The next start lists it, in the terminal and on the dashboard, and stores nothing.
    live = _live(tmp_path, rendered, stream, "live2")
    try:
        state = live.state()
        assert [u["sid"] for u in state["unfinished"]] == [sid]
        assert state["unfinished"][0]["why"] == INTERRUPTED
        assert any("--recover" in m for m in state["messages"])
        live.proc.signal(signal.SIGTERM)
        assert live.proc.wait() == 143
    finally:
        live.close()
    assert "1 unfinished session(s)" in live.proc.text and sid in live.proc.text
    assert not (tmp_path / "db.sqlite").exists() or _stored(tmp_path / "db.sqlite", "Jon") == []

    # --recover: assessed, stored once, marked recovered; the dashboard lists nothing more.
    live = _live(tmp_path, rendered, stream, "live3", "--recover")
    try:
        assert live.state()["unfinished"] == []
        live.proc.signal(signal.SIGTERM)
        assert live.proc.wait() == 143
    finally:
        live.close()
    assert f"recovered {sid}" in live.proc.text, live.proc.text
    manifest = read_manifest(folder)
    assert manifest["state"] == RECOVERED and manifest["recovered_from"] == INTERRUPTED
    assert manifest["trimmed_bytes"] == len(b"99999,12.3,left,pred")
    (row,) = _stored(tmp_path / "db.sqlite", "Jon")
    assert row.id == manifest["db_id"] and row.task == "suturing"
    assert (folder / "report.html").stat().st_size > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedFileWarning)
        assert len(read_trajectory(traj)) == rows  # the torn line cut off, the rest kept
    assert find_unfinished(tmp_path / "sessions") == []


def test_a_write_error_stops_the_recording_cleanly_and_keeps_the_rows(
    rendered,
    stream,
    tmp_path,
):
    live = _live(tmp_path, rendered, stream)
    try:
        sid = live.record("Lea", 10)
        traj = tmp_path / "sessions" / sid / "trajectory.csv"
        # A real write error: from now on no file of the station may grow past the limit.
        limit = traj.stat().st_size + 24_000
        resource.prlimit(live.proc.p.pid, resource.RLIMIT_FSIZE, (limit, limit))
        state = wait_for(lambda: (s := live.state())["alert"] and s, timeout=60)
        assert "recording stopped" in state["alert"] and "File too large" in state["alert"]
        # Where the session is kept, relative to the sessions folder (no absolute path in the API).
        assert f"kept in {sid}" in state["alert"] and str(tmp_path) not in state["alert"]
        manifest = wait_for(
            lambda: (m := read_manifest(traj.parent))["state"] == FINISHED and m, timeout=60
        )
        # The station goes on: live, frames advancing, nothing recording.
        frame = live.state()["frame"]
        wait_for(lambda: (s := live.state())["frame"] != frame and s["state"] == "live")
        assert live.state()["recording"] is None
        assert any("recording stopped" in m for m in live.state()["messages"])
        live.proc.signal(signal.SIGTERM)
        assert live.proc.wait() == 143
    finally:
        live.close()
    assert any("write error" in p and "File too large" in p for p in manifest["problems"])
    data = traj.read_bytes()
    assert len(data) <= limit and data.endswith(b"\n")  # whole lines: the torn one was cut
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedFileWarning)
        t = read_trajectory(traj)
    assert len(t) >= ROWS_PER_FRAME * 10
    assert manifest["frames"] >= len(set(t.frame.tolist()))
    # The database and the report could not grow either; once there is room the session is
    # stored (once) from what was kept.
    for item in find_unfinished(tmp_path / "sessions"):
        assert item.sid == sid and item.why == UNSAVED
        assert recover(item, tmp_path / "db.sqlite").stored
    (row,) = _stored(tmp_path / "db.sqlite", "Lea")
    assert Path(row.trajectory_path) == traj.resolve()


def test_an_unwritable_sessions_folder_stops_live_at_its_start(rendered, stream, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x\n")
    code = cli(
        "live", "--source", f"tcp://127.0.0.1:{stream.port}", "--rig", rendered / "rig.toml",
        "--sessions", blocker / "sessions", "--db", tmp_path / "db.sqlite",
        "--port", free_port(), "--seconds", "5",
    )  # fmt: skip
    assert code == 1
    err = capsys.readouterr().err
    assert "cannot create the sessions folder" in err and "a part of the path is a file" in err


def _station(rendered: Path, tmp: Path, space: SpaceLimits) -> Station:
    source = LiveSource(str(rendered / "video.avi"), realtime=True)
    cfg = StationConfig(
        sessions_dir=tmp / "sessions", db_path=tmp / "db.sqlite", task="suturing", space=space
    )
    return Station(source, load_rig(rendered / "rig.toml"), cfg)


def test_a_session_is_refused_when_the_disk_is_nearly_full(rendered, tmp_path):
    free = free_mb(tmp_path)
    station = _station(rendered, tmp_path, SpaceLimits(warn_mb=free + 2e6, refuse_mb=free + 1e6))
    try:
        # The station starts (it warns), a session does not.
        assert any("MB free on its disk" in m for m in station.messages)
        with pytest.raises(StationError, match=r"cannot record a session: .* MB free on its disk"):
            station.start_session("Max")
        assert list((tmp_path / "sessions").iterdir()) == []
    finally:
        station.source.close()
    station = _station(rendered, tmp_path, SpaceLimits(warn_mb=free + 1e6, refuse_mb=0))
    try:
        sid = station.start_session("Max")
        assert any("a long run may fill it" in m for m in station.messages)
        assert read_manifest(tmp_path / "sessions" / sid)["state"] == RECORDING
    finally:
        station.stop()


def test_a_camera_gap_is_kept_in_the_session_and_the_dashboard_says_reconnecting(
    rendered,
    tmp_path,
):
    r = Running(rendered, tmp_path)
    try:
        with httpx.Client(base_url=r.url, timeout=30) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = c.post("/api/session/start", json={"trainee": "Noor"}).json()["sid"]
            folder = r.station.cfg.sessions_dir / sid
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 10)
            port = r.stream.port
            r.stream.close()
            state = wait_for(
                lambda: (s := c.get("/api/state").json())["state"] == "reconnecting" and s
            )
            assert "reconnecting" in state["message"]
            gap = wait_for(lambda: read_manifest(folder)["gaps"])
            assert gap[0]["end_s"] is None and gap[0]["start_s"] > 0
            time.sleep(1.0)
            r.stream = StreamServer.for_source(
                str(rendered / "video.avi"), loop=True, port=port
            ).start()
            wait_for(lambda: c.get("/api/state").json()["state"] == "live", timeout=20)
            (gap,) = wait_for(lambda: (g := read_manifest(folder)["gaps"])[0]["end_s"] and g)
            assert gap["duration_s"] >= 1.0 and gap["end_s"] > gap["start_s"]
            assert gap["end_s"] - gap["start_s"] == pytest.approx(gap["duration_s"], abs=0.01)
            wait_for(lambda: c.get("/api/state").json()["recording"]["frames"] > 40)
            stop = c.post("/api/session/stop", json={}).json()
            assert besides_band_advice(stop["problems"]) == []
    finally:
        r.close()
    manifest = read_manifest(folder)
    assert manifest["state"] == FINISHED and len(manifest["gaps"]) == 1
    assert manifest["gaps"][0] == gap


def test_a_session_stopped_while_the_camera_is_gone_no_longer_shows_as_recorded(
    rendered,
    tmp_path,
):
    """No frame comes to refresh the dashboard's state, yet the stop shows at once: the state's
    ``recording`` is the station's own, not a copy from the last frame."""
    r = Running(rendered, tmp_path)
    try:
        with httpx.Client(base_url=r.url, timeout=30) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = c.post("/api/session/start", json={"trainee": "Ines"}).json()["sid"]
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 5)
            r.stream.close()
            wait_for(lambda: c.get("/api/state").json()["state"] == "reconnecting")
            frame = c.get("/api/state").json()["frame"]
            stop = c.post("/api/session/stop", json={})
            assert stop.status_code == 200 and stop.json()["sid"] == sid
            state = c.get("/api/state").json()
            assert state["frame"] == frame  # no frame came meanwhile
            assert state["recording"] is None
            assert c.post("/api/session/stop", json={}).status_code == 409
    finally:
        r.close()


@pytest.mark.parametrize("fault", ["locked", "corrupt"])
def test_a_locked_or_corrupt_database_keeps_the_session_on_disk(rendered, tmp_path, fault):
    db_path = tmp_path / "db.sqlite"
    holder = None
    if fault == "locked":
        open_db(db_path).close()
        holder = sqlite3.connect(db_path, isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
    else:
        db_path.write_bytes(b"this is not an SQLite database\n" * 200)
    r = Running(rendered, tmp_path)
    try:
        with httpx.Client(base_url=r.url, timeout=60) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = c.post("/api/session/start", json={"trainee": "Omar"}).json()["sid"]
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 30)
            stop = c.post("/api/session/stop", json={}).json()
            state = c.get("/api/state").json()
    finally:
        r.close()
    expected = {
        "locked": "is locked by another program",
        "corrupt": "not a lapsight sessions database or damaged",
    }[fault]
    (problem,) = besides_band_advice(stop["problems"])
    assert problem.startswith("not stored in the database:") and expected in problem, problem
    # The database named by its file, never its absolute path (the API's rule).
    assert "--recover" in problem and "db.sqlite" in problem and str(db_path) not in problem
    assert any(problem in m for m in state["messages"])
    assert stop["report_url"] == f"/sessions/{sid}/report"  # the report is still made
    folder = tmp_path / "sessions" / sid
    for name in ("trajectory.csv", "events.csv", "report.html", "metrics.json", "rig.toml"):
        assert (folder / name).stat().st_size > 0, name
    manifest = read_manifest(folder)
    assert manifest["state"] == FINISHED and manifest["db_id"] is None and manifest["db_error"]
    # Once the database is usable again the session is stored, once.
    if holder is not None:
        holder.execute("ROLLBACK")
        holder.close()
    else:
        db_path.unlink()
    (item,) = find_unfinished(tmp_path / "sessions")
    assert item.sid == sid and item.why == UNSAVED and item.frames > 30
    res = recover(item, db_path)
    assert res.stored and res.problems == []
    assert find_unfinished(tmp_path / "sessions") == []
    (row,) = _stored(db_path, "Omar")
    assert row.id == res.db_id
    assert json.loads((folder / "session.json").read_text())["recovered_from"] == UNSAVED


def test_an_unfinished_session_of_a_trainee_named_with_markup_is_listed_and_recovered_as_text(
    rendered,
    tmp_path,
    capsys,
    monkeypatch,
):
    """Issue 13, item 3: a trainee named with Rich markup crashed `live` at its start while
    that session was unfinished (MarkupError, exit 1). The session is left unsaved by a
    damaged database; the next start lists it with the name as it is, --recover stores it."""
    name = "[/x] [bold]Z"
    db_path = tmp_path / "db.sqlite"
    db_path.write_bytes(b"this is not an SQLite database\n" * 200)
    r = Running(rendered, tmp_path)
    try:
        with httpx.Client(base_url=r.url, timeout=60) as c:
            wait_for(lambda: c.get("/api/state").json().get("state") == "live")
            sid = c.post("/api/session/start", json={"trainee": name}).json()["sid"]
            wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 30)
            assert c.post("/api/session/stop", json={}).json()["problems"]
    finally:
        r.close()
    (item,) = find_unfinished(tmp_path / "sessions")
    assert item.sid == sid and item.trainee == name and item.why == UNSAVED
    monkeypatch.setenv("COLUMNS", "400")  # one message, one line
    args = [
        "live", "--source", rendered / "video.avi", "--rig", rendered / "rig.toml",
        "--sessions", tmp_path / "sessions", "--db", db_path, "--seconds", "1",
    ]  # fmt: skip
    assert cli(*args, "--port", free_port()) == 0
    out = capsys.readouterr().out
    assert "1 unfinished session(s) in " in out, out
    assert (
        f"\n  {sid} ({name}, suturing, about {item.frames} frames): it could not be stored in "
        "the database\n"
    ) in out, out
    db_path.unlink()  # the database usable again
    assert cli(*args, "--port", free_port(), "--recover") == 0
    out = capsys.readouterr().out
    assert f"recovered {sid}: {item.frames} frames, stored as session 1\n" in out, out
    (row,) = _stored(db_path, name)
    assert row.trainee == name
    assert find_unfinished(tmp_path / "sessions") == []
