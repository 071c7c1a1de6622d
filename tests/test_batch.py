"""``lapsight batch``: the jobs of a folder or manifest, and the engine on a real Dask cluster.

The jobs' tests are small and table-driven (fake videos: only their bytes' SHA-256 counts
there). The engine's run against one :class:`distributed.LocalCluster` of 2 single-threaded
worker processes shared by the module (``scheduler=`` its address), on four 1 s suturing
sessions at 640x480 rendered once; the CLI's end-to-end test starts its own local cluster
(``--engine local``). A worker is killed only once a task is seen executing on it (the
workers' own state), never after a fixed sleep.
"""

from __future__ import annotations

import csv
import os
import signal
import sqlite3
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from lapsight.batch import (
    METHOD_VERSION,
    BatchSourceError,
    JobDefaults,
    batch_station,
    default_out,
    find_jobs,
    job_key,
    jobs_from_session_folders,
    run_batch,
)
from lapsight.batch.engine import BatchEngineError
from lapsight.batch.jobs import file_sha256, source_id
from tests.conftest import cli
from tests.helpers import free_port

SESSIONS = ("s0", "s1", "s2", "s3")
FPS = 25.0
SECONDS = 1.0
FRAMES = 25  # per session: SECONDS * FPS
DEFAULTS = JobDefaults(trainee="ann", task="suturing")
#: s1's session.toml (the others take DEFAULTS).
S1_TOML = 'trainee = "zoe"\ntask = "peg-transfer"\nrole = "expert"\ndate = 2024-05-01T10:00:00\n'
#: How long a test waits for an event (a task starting, a batch ending) before it fails.
EVENT_TIMEOUT_S = 120.0


# ------------------------------------------------------------------------- fixtures ----


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """Four session folders (video.avi, rig.toml, ...), s1 with a session.toml: read only."""
    from lapsight.synthetic.session import SynthOptions, write_session

    root = tmp_path_factory.mktemp("archive")
    for seed, name in enumerate(SESSIONS):
        opts = SynthOptions(
            scenario="suturing", width=640, height=480, fps=FPS, seconds=SECONDS, seed=seed,
            preview=False,
        )  # fmt: skip
        write_session(root / name, opts)
    (root / "s1" / "session.toml").write_text(S1_TOML)
    return root


@pytest.fixture(scope="module")
def cluster():
    """A real local Dask cluster: 2 worker processes of one thread each."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    yield c
    c.close()


def _rows(db: Path) -> list[tuple]:
    """(source_key, trainee, role, task, date_utc, station) of every stored session, by id."""
    with sqlite3.connect(db) as conn:
        return conn.execute(
            "SELECT s.source_key, t.name, s.role, s.task, s.date_utc, s.station FROM sessions s "
            "JOIN trainees t ON t.id = s.trainee_id ORDER BY s.id"
        ).fetchall()


def _per_key(db: Path) -> dict[str, int]:
    with sqlite3.connect(db) as conn:
        return dict(conn.execute("SELECT source_key, COUNT(*) FROM sessions GROUP BY source_key"))


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _names(outcomes) -> list[str]:
    return sorted(o.name for o in outcomes)


def _keys(archive: Path) -> dict[str, str]:
    return {j.name: j.key for j in find_jobs(archive, DEFAULTS).jobs}


# ----------------------------------------------------------------------------- jobs ----


def _fake_session(folder: Path, toml: str | None = None, *, rig: bool = True) -> Path:
    folder.mkdir(parents=True)
    (folder / "video.avi").write_bytes(b"not decoded when listing jobs " + folder.name.encode())
    if rig:
        (folder / "rig.toml").write_text("# hashed, not read, when listing jobs\n")
    if toml is not None:
        (folder / "session.toml").write_text(toml)
    return folder


@pytest.mark.parametrize(
    ("toml", "defaults", "reason"),
    [
        ("trainee = ", DEFAULTS, "session.toml: not valid TOML"),
        ('coach = "x"\n', DEFAULTS, "session.toml: unknown key 'coach'"),
        ("trainee = 3\n", DEFAULTS, "session.toml: trainee must be text, got 3"),
        ('role = "boss"\n', DEFAULTS, "role must be trainee or expert, got 'boss'"),
        ('task = "juggling"\n', DEFAULTS, "unknown task 'juggling'"),
        ('date = "yesterday"\n', DEFAULTS, "date must be ISO 8601"),
        (None, JobDefaults(), "no trainee: name one in its session.toml"),
        ('task = "suturing"\n', JobDefaults(), "no trainee: name one in its session.toml"),
    ],
)
def test_a_bad_session_folder_is_a_problem_and_the_rest_are_jobs(tmp_path, toml, defaults, reason):
    _fake_session(tmp_path / "a-good", 'trainee = "kim"\n')
    _fake_session(tmp_path / "b-bad", toml)
    jobs = find_jobs(tmp_path, defaults)
    assert [j.name for j in jobs.jobs] == ["a-good"]
    assert jobs.jobs[0].trainee == "kim"
    assert [(p.name, p.where) for p in jobs.problems] == [("b-bad", f"folder {tmp_path / 'b-bad'}")]
    assert jobs.problems[0].reason.startswith(reason), jobs.problems[0].reason


def test_folders_without_a_video_or_a_rig_are_problems(tmp_path):
    _fake_session(tmp_path / "no-rig", rig=False)
    (tmp_path / "no-video").mkdir()
    (tmp_path / ".hidden").mkdir()  # left out, as is the output folder
    (tmp_path / "out").mkdir()
    jobs = find_jobs(tmp_path, DEFAULTS, out=tmp_path / "out")
    assert jobs.jobs == ()
    reasons = {p.name: p.reason for p in jobs.problems}
    assert list(reasons) == ["no-rig", "no-video"]
    assert reasons["no-rig"].startswith("no rig.toml beside video.avi")
    assert reasons["no-video"].startswith("no video (a file ending in .avi, .mkv, .mp4, .mov")


def test_one_session_s_own_folder_is_its_one_job_and_a_video_is_not_a_source(tmp_path):
    folder = _fake_session(tmp_path / "ann-01", 'trainee = "kim"\n')
    jobs = find_jobs(folder, DEFAULTS)
    assert [(j.name, j.video, j.rig) for j in jobs.jobs] == [
        ("ann-01", folder / "video.avi", folder / "rig.toml")
    ]
    with pytest.raises(BatchSourceError, match="a video, not a folder or a manifest"):
        find_jobs(folder / "video.avi", DEFAULTS)


def test_the_key_is_the_video_the_rig_and_the_method(tmp_path):
    folder = _fake_session(tmp_path / "s", 'trainee = "kim"\n')
    (job,) = jobs_from_session_folders([folder], DEFAULTS).jobs
    video, rig = file_sha256(folder / "video.avi"), file_sha256(folder / "rig.toml")
    assert job.key == job_key(video, rig, METHOD_VERSION)
    (newer,) = jobs_from_session_folders([folder], DEFAULTS, method="99.0").jobs
    assert newer.key == job_key(video, rig, "99.0") != job.key
    (folder / "rig.toml").write_text("# another rig\n")
    (other_rig,) = jobs_from_session_folders([folder], DEFAULTS).jobs
    assert other_rig.key not in (job.key, newer.key)
    assert len({job.key, newer.key, other_rig.key}) == 3
    # The source is the video alone: a newer method or a corrected rig re-scores its session.
    assert job.source_id == newer.source_id == other_rig.source_id == source_id(video)
    assert job.source_id not in (job.key, video)


def test_an_sqlite_store_is_refused_with_another_computer_s_scheduler(tmp_path):
    folder = _fake_session(tmp_path / "s", 'trainee = "kim"\n')
    jobs = jobs_from_session_folders([folder], DEFAULTS)
    with pytest.raises(BatchEngineError, match="cannot write the SQLite file") as info:
        # Refused before any connection: no traffic goes to that address.
        run_batch(
            jobs,
            out=tmp_path / "out",
            db=tmp_path / "s.sqlite",
            scheduler="tcp://sched.example:8786",
        )
    assert "postgresql://" in str(info.value)
    assert not (tmp_path / "s.sqlite").exists()


@pytest.mark.parametrize(
    ("header", "message"),
    [
        ("video,trainee", "no rig column"),
        ("clip,rig", "no video column"),
        ("video,rig,coach", "unknown column 'coach'"),
    ],
)
def test_a_manifest_without_its_columns_is_an_error(tmp_path, header, message):
    manifest = tmp_path / "m.csv"
    manifest.write_text(header + "\n")
    with pytest.raises(BatchSourceError, match=message):
        find_jobs(manifest, DEFAULTS)


def test_the_default_output_folder_is_beside_the_archive(tmp_path):
    (tmp_path / "archive").mkdir()
    (tmp_path / "may.csv").write_text("video,rig\n")
    assert default_out(tmp_path / "archive") == tmp_path / "archive-batch"
    assert default_out(tmp_path / "may.csv") == tmp_path / "may-batch"


# --------------------------------------------------------------------------- engine ----


def test_a_folder_is_stored_once_then_skipped_then_rescored_without_copies(
    archive, cluster, tmp_path
):
    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    jobs = find_jobs(archive, DEFAULTS)
    seen: list[tuple[int, int, int]] = []

    def progress(done: int, total: int, frames: int, elapsed_s: float) -> None:
        seen.append((done, total, frames))

    first = run_batch(jobs, out=out, db=db, scheduler=cluster.scheduler_address, progress=progress)
    assert _names(first.stored) == list(SESSIONS)
    assert first.failed == first.skipped == first.already == first.unfinished == ()
    assert first.frames == len(SESSIONS) * FRAMES
    assert first.workers == 2
    assert first.frames_per_s == pytest.approx(first.frames / first.wall_s)
    assert first.sessions_per_hour == pytest.approx(3600 * len(SESSIONS) / first.wall_s)
    assert seen[0] == (0, 4, 0)
    assert [s[0] for s in seen] == [0, 1, 2, 3, 4]
    assert seen[-1] == (4, 4, len(SESSIONS) * FRAMES)
    # What each session says, and the defaults for the rest; the batch's station and key.
    keys = _keys(archive)
    rows = {r[0]: r[1:] for r in _rows(db)}
    station = batch_station()
    assert len(rows) == 4
    assert rows[keys["s1"]] == (
        "zoe",
        "expert",
        "peg-transfer",
        "2024-05-01T10:00:00+00:00",
        station,
    )
    for name in ("s0", "s2", "s3"):
        trainee, role, task, _, where = rows[keys[name]]
        assert (trainee, role, task, where) == ("ann", "trainee", "suturing", station)
    summary = _csv(out / "batch-summary.csv")
    assert [(r["name"], r["status"], r["frames"], r["error"]) for r in summary] == [
        (n, "stored", str(FRAMES), "") for n in SESSIONS
    ]
    ids = {o.name: o.session_id for o in first.stored}
    assert {r["name"]: int(r["session_id"]) for r in summary} == ids
    assert _csv(out / "batch-failures.csv") == []
    for name in SESSIONS:
        assert (out / name / "trajectory.csv").is_file()
        assert (out / name / "report.html").is_file()

    # Again: every key is stored, nothing is tracked (no cluster, the trajectories untouched).
    mtimes = {n: (out / n / "trajectory.csv").stat().st_mtime_ns for n in SESSIONS}
    nobody = "tcp://127.0.0.1:1"  # no scheduler there: this run must not need one
    second = run_batch(find_jobs(archive, DEFAULTS), out=out, db=db, scheduler=nobody)
    assert _names(second.skipped) == list(SESSIONS)
    assert {o.name: o.session_id for o in second.skipped} == ids
    assert second.stored == second.failed == second.already == ()
    assert (second.frames, second.workers) == (0, 0)
    assert {n: (out / n / "trajectory.csv").stat().st_mtime_ns for n in SESSIONS} == mtimes
    assert [r["status"] for r in _csv(out / "batch-summary.csv")] == ["skipped"] * 4

    # --rescore: all tracked again, the same trajectories, found stored: no copy.
    third = run_batch(jobs, out=out, db=db, scheduler=cluster.scheduler_address, rescore=True)
    assert _names(third.already) == list(SESSIONS)
    assert {o.name: o.session_id for o in third.already} == ids
    assert third.stored == third.failed == ()
    assert third.frames == len(SESSIONS) * FRAMES
    assert all((out / n / "trajectory.csv").stat().st_mtime_ns != mtimes[n] for n in SESSIONS)
    assert _per_key(db) == dict.fromkeys(keys.values(), 1)


def test_a_manifest_row_without_its_video_fails_and_the_rest_are_stored(archive, cluster, tmp_path):
    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    rel = Path(os.path.relpath(archive, tmp_path))
    manifest = tmp_path / "manifest.csv"
    manifest.write_text(
        "video,rig,trainee,task,role,date\n"
        f"{rel / 's0' / 'video.avi'},{rel / 's0' / 'rig.toml'},bob,suturing,trainee,2024-06-01\n"
        f"{rel / 'gone' / 'video.avi'},{rel / 's0' / 'rig.toml'},bob,suturing,,\n"
        f"{rel / 's2' / 'video.avi'},{rel / 's2' / 'rig.toml'},,,expert,\n"
    )
    report = run_batch(
        find_jobs(manifest, DEFAULTS), out=out, db=db, scheduler=cluster.scheduler_address
    )
    assert sorted(o.where for o in report.stored) == ["manifest.csv row 1", "manifest.csv row 3"]
    (failed,) = report.failed
    assert failed.where == "manifest.csv row 2"
    gone, looked = rel / "gone" / "video.avi", archive / "gone" / "video.avi"
    assert failed.error == f"video {gone}: no such file (looked for {looked})"
    assert not report.ok
    failures = _csv(out / "batch-failures.csv")
    assert failures == [
        {"name": failed.name, "where": "manifest.csv row 2", "reason": failed.error}
    ]
    keys = _keys(archive)
    rows = {r[0]: r[1:4] for r in _rows(db)}
    assert rows == {
        keys["s0"]: ("bob", "trainee", "suturing"),
        keys["s2"]: ("ann", "expert", "suturing"),
    }
    assert [r["status"] for r in _csv(out / "batch-summary.csv")] == ["stored", "stored", "failed"]


def test_a_corrupt_video_is_one_failure_and_the_rest_are_stored(archive, cluster, tmp_path):
    import numpy as np

    folder = tmp_path / "archive"
    (folder / "bad").mkdir(parents=True)
    video = folder / "bad" / "video.avi"
    video.write_bytes(np.random.default_rng(7).bytes(200_000))
    (folder / "bad" / "rig.toml").write_bytes((archive / "s3" / "rig.toml").read_bytes())
    (folder / "good").symlink_to(archive / "s3", target_is_directory=True)
    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    report = run_batch(
        find_jobs(folder, DEFAULTS), out=out, db=db, scheduler=cluster.scheduler_address
    )
    assert _names(report.stored) == ["good"]  # a linked session folder: the link's name
    (bad,) = report.failed
    assert bad.name == "bad"
    assert bad.error == (
        f"{video}: OpenCV cannot open it as a video (unreadable, empty or of an unknown format)"
    )
    assert report.frames == FRAMES  # the corrupt one decoded none
    assert [r["name"] for r in _csv(out / "batch-failures.csv")] == ["bad"]
    assert len(_rows(db)) == 1


def test_a_stopped_batch_writes_what_it_did_and_the_next_run_does_the_rest(
    archive, cluster, tmp_path
):
    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    stop = threading.Event()

    def progress(done: int, total: int, frames: int, elapsed_s: float) -> None:
        if done >= 1:
            stop.set()

    first = run_batch(
        find_jobs(archive, DEFAULTS), out=out, db=db, scheduler=cluster.scheduler_address,
        progress=progress, stop=stop,
    )  # fmt: skip
    assert first.interrupted
    done = _names(first.stored)
    assert len(done) >= 1
    assert sorted(done + _names(first.unfinished)) == list(SESSIONS)
    summary = {r["name"]: r["status"] for r in _csv(out / "batch-summary.csv")}
    assert summary == {o.name: o.status for o in first.outcomes}
    assert set(summary.values()) <= {"stored", "interrupted"}

    second = run_batch(
        find_jobs(archive, DEFAULTS), out=out, db=db, scheduler=cluster.scheduler_address
    )
    # A stopped task's thread runs on in its worker (Dask cannot stop a thread) and may store
    # its session after the first report was made, or while the second run tracks it again.
    assert set(_names(second.skipped)) >= set(done)
    assert _names(second.skipped + second.stored + second.already) == list(SESSIONS)
    assert second.failed == second.unfinished == ()
    assert _per_key(db) == dict.fromkeys(_keys(archive).values(), 1)


def _executing(dask_worker) -> list[str]:
    """The keys of the tasks running on a worker (called there by ``Client.run``)."""
    return [str(ts.key) for ts in dask_worker.state.executing]


def _wait_until_idle(client) -> None:
    """Wait until no worker runs a task (a stopped batch's task may run on: see above)."""
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while time.monotonic() < deadline:
        if not any(client.run(_executing).values()) and not any(client.processing().values()):
            return
        threading.Event().wait(0.05)  # the next look at the workers' state
    raise AssertionError("the cluster is still running tasks")


def _kill_a_worker_running_a_session(client) -> str:
    """Wait until a worker runs a batch task, SIGKILL its process; the task's key."""
    pids = client.run(os.getpid)
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while time.monotonic() < deadline:
        for address, keys in client.run(_executing).items():
            running = [k for k in keys if k.startswith("lapsight-batch-")]
            if running:
                os.kill(pids[address], signal.SIGKILL)
                return running[0]
        threading.Event().wait(0.02)  # the next look at the workers' state
    raise AssertionError("no batch task started on a worker")


def _in_thread(fn):
    box: dict = {}
    thread = threading.Thread(target=lambda: box.setdefault("result", fn()), daemon=True)
    thread.start()
    return thread, box


def test_a_killed_worker_s_session_runs_again_and_every_session_is_stored_once(
    archive, cluster, tmp_path
):
    from distributed import Client

    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    jobs = find_jobs(archive, DEFAULTS)
    with Client(cluster.scheduler_address, set_as_default=False) as watcher:
        _wait_until_idle(watcher)  # so the task killed is one of this batch's
        thread, box = _in_thread(
            lambda: run_batch(jobs, out=out, db=db, scheduler=cluster.scheduler_address)
        )
        killed = _kill_a_worker_running_a_session(watcher)
        thread.join(EVENT_TIMEOUT_S)
    assert not thread.is_alive()
    report = box["result"]
    assert report.failed == ()
    assert _names(report.stored + report.already) == list(SESSIONS)
    assert killed.startswith(tuple(f"lapsight-batch-{n}-" for n in SESSIONS))
    assert _per_key(db) == dict.fromkeys(_keys(archive).values(), 1)


def test_a_task_dask_gives_up_on_is_one_failure_and_the_next_run_redoes_it(
    archive, cluster, tmp_path, monkeypatch
):
    from distributed import Client

    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    jobs = jobs_from_session_folders([archive / "s0"], DEFAULTS)
    # The module's cluster's scheduler runs in this process: no retry after a worker's death.
    monkeypatch.setattr(cluster.scheduler, "allowed_failures", 0)
    with Client(cluster.scheduler_address, set_as_default=False) as watcher:
        _wait_until_idle(watcher)  # so the task killed is one of this batch's
        thread, box = _in_thread(
            lambda: run_batch(jobs, out=out, db=db, scheduler=cluster.scheduler_address)
        )
        _kill_a_worker_running_a_session(watcher)
        thread.join(EVENT_TIMEOUT_S)
    assert not thread.is_alive()
    (failed,) = box["result"].failed
    assert failed.name == "s0"
    assert failed.error == (
        "the worker running it died (1 try: killed, or out of memory) and Dask gave up on it; "
        "run the batch again to redo it"
    )
    assert [r["name"] for r in _csv(out / "batch-failures.csv")] == ["s0"]
    monkeypatch.undo()
    again = run_batch(jobs, out=out, db=db, scheduler=cluster.scheduler_address)
    assert _names(again.stored + again.skipped) == ["s0"]
    assert again.failed == ()
    assert _per_key(db) == {jobs.jobs[0].key: 1}


# ------------------------------------------------------------------------------ CLI ----


def test_an_unreachable_scheduler_is_one_line_naming_it_and_exit_1(
    archive, tmp_path, capsys, monkeypatch
):
    import lapsight.batch.engine as engine

    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{free_port()}"
    rc = cli(
        "batch", archive, "--db", tmp_path / "s.sqlite", "--out", tmp_path / "out",
        "--trainee", "ann", "--scheduler", address,
    )  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"error: {address}: no Dask scheduler answered within 1 s")


def test_the_command_tracks_a_folder_on_its_own_local_cluster(archive, tmp_path):
    from lapsight.cli import cli as group

    folder = tmp_path / "two"
    folder.mkdir()
    for name in ("s0", "s1"):
        (folder / name).symlink_to(archive / name, target_is_directory=True)
    out, db, js = tmp_path / "out", tmp_path / "s.sqlite", tmp_path / "batch.json"
    result = CliRunner().invoke(
        group,
        ["batch", str(folder), "--db", str(db), "--out", str(out), "--trainee", "ann",
         "--task", "suturing", "--engine", "local", "--workers", "2", "--json", str(js)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    lines = [" ".join(line.split()) for line in result.stdout.splitlines()]
    assert "stored 2" in lines
    assert "failed 0" in lines
    assert "total 2" in lines
    assert any(line.startswith(f"{2 * FRAMES} frames in ") for line in lines)
    assert any(" s on 2 workers: " in line for line in lines)
    assert [r["status"] for r in _csv(out / "batch-summary.csv")] == ["stored", "stored"]
    assert len(_rows(db)) == 2
    import json

    data = json.loads(js.read_text())
    assert (data["stored"], data["failed"], data["frames"], data["workers"]) == (2, 0, 50, 2)


def test_a_newer_method_keeps_unchanged_sessions_and_a_session_assess_stored_is_found(
    archive, cluster, tmp_path
):
    from lapsight.scoring import assess_trajectory

    db, out = tmp_path / "sessions.sqlite", tmp_path / "out"
    # s0 was tracked and stored by hand first (`lapsight track` + `lapsight assess`).
    first = run_batch(
        [j for j in find_jobs(archive, DEFAULTS).jobs if j.name == "s0"],
        out=tmp_path / "by-hand",
        db=tmp_path / "scratch.sqlite",
        scheduler=cluster.scheduler_address,
    )
    (done,) = first.stored
    by_hand = assess_trajectory(
        tmp_path / "by-hand" / "s0" / "trajectory.csv",
        rig_path=archive / "s0" / "rig.toml",
        task="suturing",
        trainee="ann",
        db_path=db,
    )
    assert by_hand.session_id is not None and done.session_id is not None
    # The batch tracks s0 again, finds the same trajectory stored, and gives it its key.
    report = run_batch(
        find_jobs(archive, DEFAULTS), out=out, db=db, scheduler=cluster.scheduler_address
    )
    assert _names(report.already) == ["s0"] and len(report.stored) == 3
    assert {o.name: o.session_id for o in report.already} == {"s0": by_hand.session_id}
    again = run_batch(find_jobs(archive, DEFAULTS), out=out, db=db, scheduler="tcp://127.0.0.1:1")
    assert _names(again.skipped) == list(SESSIONS)
    # A newer method whose trajectories come out the same: every session kept, with the new
    # keys, so the run after it skips them all.
    newer = find_jobs(archive, DEFAULTS, method="next-method")
    rescored = run_batch(newer, out=out, db=db, scheduler=cluster.scheduler_address)
    assert _names(rescored.already) == list(SESSIONS) and rescored.stored == ()
    after = run_batch(
        find_jobs(archive, DEFAULTS, method="next-method"),
        out=out,
        db=db,
        scheduler="tcp://127.0.0.1:1",
    )
    assert _names(after.skipped) == list(SESSIONS)
    assert len(_rows(db)) == 4
