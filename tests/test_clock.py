"""Issue 13, point 1: a sender's clock that steps, and time spans that size memory.

The station's clock (:class:`lapsight.live.clock.SenderClock`) on its own, stepped by events; the
station end to end with a loopback sender whose stamps jump 1e9 s ahead for five frames; the
assessment and the evaluation of trajectories whose time stamps hold such a jump; the recovery
that meets a session failing in a way nobody foresaw.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from lapsight.assessment import metrics as metrics_mod
from lapsight.assessment.metrics import compute_metrics
from lapsight.evaluation.protocol import EvaluationError, evaluate_files
from lapsight.formats import TrajectoryWriter, read_trajectory
from lapsight.live import manifest as manifest_mod
from lapsight.live.clock import MIN_STEP_S, SenderClock
from lapsight.live.manifest import FINISHED, RECORDING, read_manifest, recover_all, write_manifest
from lapsight.live.station import Station, StationConfig
from lapsight.rig import load_rig
from lapsight.sources.live import LiveSource
from lapsight.sources.protocol import encode_frame, encode_jpeg
from lapsight.sources.video import FrameSource
from tests.conftest import cli
from tests.helpers import RawServer, Running, wait_for


class Local:
    """A local monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


# ------------------------------------------------------------------------ the clock alone -----
def test_sane_stamps_are_the_clock_jitter_and_all():
    local = Local()
    clock = SenderClock(2.0, local)
    times = []
    for k in range(50):
        local.t = 1000.0 + k * 0.04 + (0.03 if k % 3 else 0.0)  # arrivals jitter by 30 ms
        t, step = clock(5e8 + k * 0.04, k)
        assert step is None
        times.append(t)
    np.testing.assert_allclose(times, np.arange(50) * 0.04, atol=1e-6)  # the sender's, not 30 ms


def test_a_jump_ahead_and_back_is_two_steps_and_the_time_goes_on():
    local = Local()
    clock = SenderClock(2.0, local)
    out = []
    for k in range(30):
        local.t = 1000.0 + k * 0.04
        stamp = 5e8 + k * 0.04 + (1e9 if 10 <= k < 15 else 0.0)
        out.append(clock(stamp, k))
    times = np.array([t for t, _ in out])
    steps = [s for _, s in out if s is not None]
    assert [s.frame for s in steps] == [10, 15]
    assert steps[0].step_s == pytest.approx(1e9, rel=1e-9)
    assert steps[1].step_s == pytest.approx(-1e9, rel=1e-9)
    assert np.all(np.diff(times) > 0)
    # The local clock carried the session over both steps: it ran 0.04 s a frame throughout.
    np.testing.assert_allclose(times, np.arange(30) * 0.04, atol=1e-6)
    assert clock.steps == steps


@pytest.mark.parametrize("back_s", [0.5, 30.0])
def test_a_step_back_is_a_step_however_small_and_no_frame_is_lost(back_s):
    local = Local()
    clock = SenderClock(2.0, local)
    times = []
    for k in range(20):
        local.t = 1000.0 + k * 0.04
        t, _ = clock(5e8 + k * 0.04 - (back_s if k >= 8 else 0.0), k)
        times.append(t)
    assert [s.frame for s in clock.steps] == [8]
    np.testing.assert_allclose(times, np.arange(20) * 0.04, atol=1e-6)


def test_repeated_and_unreadable_stamps_never_take_the_time_back():
    local = Local()
    clock = SenderClock(2.0, local)
    assert clock(100.0, 0) == (0.0, None)
    local.t += 0.04
    assert clock(100.0, 1) == (pytest.approx(MIN_STEP_S), None)  # a repeated stamp
    local.t += 0.04
    t, step = clock(math.nan, 2)
    assert step is not None and t == pytest.approx(0.08)
    with pytest.raises(ValueError, match="max_step_s"):
        SenderClock(0.0)


# ------------------------------------------------------------------------ the station ---------
def test_the_station_rides_over_a_sender_clock_that_jumps_a_billion_seconds(rendered, tmp_path):
    """Five frames stamped 1e9 s ahead (a board that set its time from the network), then the
    right time again: every frame is processed, the session's time runs on, both steps are in
    its manifest, and the stop assesses and stores it."""
    with FrameSource(rendered / "video.avi") as src:
        jpegs = [encode_jpeg(fr.image, 85) for fr in src if fr.image is not None][:60]
    cam = load_rig(rendered / "rig.toml").camera
    h, w = cam.height, cam.width
    sent: list[int] = []
    go_on = {"more": True}
    recording = threading.Event()
    jump: list[int] = []  # the first jumped frame, once the session records

    def play(conn: socket.socket) -> None:
        k = 0
        while go_on["more"] and k < 100_000:
            if recording.is_set() and not jump:
                jump.append(k + 5)
            ahead = bool(jump) and jump[0] <= k < jump[0] + 5
            stamp = time.time() + (1e9 if ahead else 0.0)
            conn.sendall(encode_frame(jpegs[k % len(jpegs)], stamp, k, w, h))
            sent.append(k)
            k += 1
            time.sleep(0.04)  # the sender's pace (25 fps), not a synchronisation

    cfg = StationConfig(sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite")
    with RawServer(play) as peer:
        station = Station(LiveSource(peer.address), load_rig(rendered / "rig.toml"), cfg).start()
        try:
            wait_for(lambda: station.snapshot().get("state") == "live", timeout=60)
            sid = station.start_session("Clocky", task="suturing")
            recording.set()
            # Pace by events: until the sender has stepped its clock and come back, and the
            # station has processed 30 frames since.
            wait_for(lambda: jump and len(sent) > jump[0] + 6, timeout=60)
            at = station.frames
            wait_for(lambda: station.frames > at + 30, timeout=60)
            summary = station.stop_session()
            messages = "\n".join(station.messages)
        finally:
            go_on["more"] = False
            station.stop()
    folder = tmp_path / "sessions" / sid
    manifest = read_manifest(folder)
    assert manifest["state"] == FINISHED
    steps = manifest["clock_steps"]
    assert len(steps) == 2, steps
    assert steps[0]["step_s"] == pytest.approx(1e9, rel=1e-6)
    assert steps[1]["step_s"] == pytest.approx(-1e9, rel=1e-6)
    assert steps[1]["frame"] - steps[0]["frame"] == 5
    assert "the sender's clock jumped" in messages
    traj = read_trajectory(folder / "trajectory.csv")
    t = np.unique(traj.time_s)
    assert np.all(np.diff(t) > 0) and t[-1] < 600.0  # the session's own time, never 1e9 s
    assert summary.db_id is not None and summary.report is not None, summary.problems
    assert summary.frames == len(t)


# ------------------------------------------------------------------------ bounded spans -------
def _jumped_trajectory(path, jump_s: float, seconds: float = 8.0, fps: float = 25.0):
    """Two instruments moving for ``seconds``, the second half's stamps ``jump_s`` later."""
    n = round(seconds * fps)
    with TrajectoryWriter(path) as out:
        for k in range(n):
            t = k / fps + (jump_s if k >= n // 2 else 0.0)
            for name, side in (("left", -1.0), ("right", 1.0)):
                p = [side * 40 + 10 * math.sin(k / 10), 5 * math.cos(k / 7), 20 + k * 0.05]
                out.write(k, t, name, "detected", p, [100.0, 100.0])
    return path


def test_a_jump_of_a_billion_seconds_is_assessed_on_a_grid_the_size_of_the_samples(
    tmp_path, monkeypatch
):
    sizes = []
    real = metrics_mod._common_lattice

    def counted(*args):
        k = real(*args)
        sizes.append(k.size)
        return k

    monkeypatch.setattr(metrics_mod, "_common_lattice", counted)
    jumped = compute_metrics(_jumped_trajectory(tmp_path / "j.csv", 1e9))
    plain = compute_metrics(_jumped_trajectory(tmp_path / "p.csv", 0.0))
    assert sizes[0] <= 200 + 4  # 200 frames, a point of margin each side of each stretch
    # Where both tips are known, the same figures as without the jump.
    for key in ("tip_distance_mean_mm", "tip_distance_min_mm", "bimanual_dexterity"):
        assert jumped.bimanual[key] == pytest.approx(plain.bimanual[key], rel=0.02), key


def test_assess_and_evaluate_on_a_jumped_trajectory(tmp_path, capsys):
    traj = _jumped_trajectory(tmp_path / "j.csv", 1e9)
    assert cli("assess", traj, "--json", tmp_path / "m.json") == 0
    assert "tip_distance_mean_mm" in (tmp_path / "m.json").read_text()
    ref = _jumped_trajectory(tmp_path / "ref.csv", 0.0)
    capsys.readouterr()
    assert cli("evaluate", _jumped_trajectory(tmp_path / "e.csv", 1e6), "--truth", ref) == 1
    err = " ".join(capsys.readouterr().err.split())
    assert "the time stamps jump 1e+06 s" in err and "separately" in err
    with pytest.raises(EvaluationError, match="jump"):
        evaluate_files(tmp_path / "e.csv", ref)


# ------------------------------------------------------------------------ recovery ------------
def test_recover_reports_a_session_that_fails_unforeseen_and_goes_on(tmp_path, monkeypatch):
    sessions = tmp_path / "sessions"
    for sid in ("20260101-000000-Bad", "20260101-000100-Good"):
        folder = sessions / sid
        folder.mkdir(parents=True)
        _jumped_trajectory(folder / "trajectory.csv", 0.0)
        write_manifest(
            folder,
            {"sid": sid, "trainee": sid.rsplit("-", 1)[1], "role": "trainee", "task": "free",
             "instruments": ["left", "right"], "state": RECORDING, "pid": 1,
             "host": "another-host", "gaps": []},
        )  # fmt: skip
    from lapsight import scoring as job

    real = job.assess_trajectory

    def failing(trajectory, **kw):
        if "-Bad" in str(trajectory):
            raise MemoryError
        return real(trajectory, **kw)

    monkeypatch.setattr(job, "assess_trajectory", failing)
    said: list[str] = []
    done = recover_all(sessions, tmp_path / "db.sqlite", said.append)
    assert [r.sid for r in done] == ["20260101-000000-Bad", "20260101-000100-Good"]
    assert not done[0].stored and "MemoryError" in done[0].problems[0]
    assert done[1].stored
    assert any("could not recover 20260101-000000-Bad: MemoryError" in s for s in said)
    assert read_manifest(sessions / "20260101-000000-Bad")["state"] == RECORDING  # offered again
    assert manifest_mod.find_unfinished(sessions)[0].sid == "20260101-000000-Bad"


def test_an_assessment_that_fails_unforeseen_still_finishes_the_session(
    rendered,
    tmp_path,
    monkeypatch,
):
    from lapsight import scoring as job
    from lapsight.live.manifest import UNSAVED, find_unfinished

    def failing(trajectory, **kw):
        raise MemoryError

    monkeypatch.setattr(job, "assess_trajectory", failing)
    r = Running(rendered, tmp_path)
    try:
        wait_for(lambda: r.station.snapshot().get("state") == "live", timeout=60)
        sid = r.station.start_session("Mem")
        wait_for(lambda: (r.station.snapshot()["recording"] or {}).get("frames", 0) > 5)
        summary = r.station.stop_session()
    finally:
        r.close()
    assert any("the assessment failed (MemoryError)" in p for p in summary.problems)
    assert summary.db_id is None and summary.frames > 5
    folder = tmp_path / "sessions" / sid
    assert read_manifest(folder)["state"] == FINISHED
    (item,) = find_unfinished(tmp_path / "sessions")
    assert item.sid == sid and item.why == UNSAVED  # offered to --recover


def test_a_frame_that_waited_before_the_clock_saw_it_is_no_step():
    """The station's first frame waits for the pipeline's set-up (seconds, on a busy machine):
    the clock predicts from each frame's arrival, so the wait is not a step of the sender."""
    local = Local()
    clock = SenderClock(2.0, local)
    local.t = 1005.0  # the first frame arrived at 1000.0 and is seen 5 s later
    assert clock(5e8, 0, 1000.0) == (0.0, None)
    for k in range(1, 20):
        local.t = 1005.0 + k * 0.04
        t, step = clock(5e8 + k * 0.04, k, 1000.0 + k * 0.04 + 0.01)
        assert step is None and t == pytest.approx(k * 0.04, abs=1e-6)
    assert clock.now() == pytest.approx(5.0 + 19 * 0.04)  # the local clock, 5 s on
