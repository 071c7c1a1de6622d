"""A skills centre on one real PostgreSQL server (a throwaway cluster, tests/conftest.py): two
live stations and a batch write into it, one trainee's history spans them, and a server killed
mid-session loses nothing (the station keeps the session in its folder; --recover stores it)."""

from __future__ import annotations

import httpx

from lapsight.assessment.sessions import open_db, sessions_of
from lapsight.bench.pgserver import throwaway_postgres
from lapsight.live.manifest import FINISHED, UNSAVED, find_unfinished, read_manifest, recover
from tests.conftest import cli
from tests.helpers import Running, besides_band_advice, wait_for


def _record(r: Running, trainee: str, frames: int = 30) -> dict:
    """One session of ``trainee`` on station ``r`` through its dashboard's API: its stop
    reply."""
    with httpx.Client(base_url=r.url, timeout=60) as c:
        wait_for(lambda: c.get("/api/state").json().get("state") == "live")
        start = c.post("/api/session/start", json={"trainee": trainee, "task": "suturing"})
        assert start.status_code == 200, start.text
        wait_for(lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > frames)
        stop = c.post("/api/session/stop", json={})
        assert stop.status_code == 200, stop.text
        return stop.json()


def test_two_stations_and_a_batch_share_one_history(rendered, tmp_path, pg_url, capsys):
    stations = [
        Running(rendered, tmp_path / name, db=pg_url, station=name) for name in ("box-1", "box-2")
    ]
    try:
        stops = [_record(r, "Ana Ortiz") for r in stations]
        assert [besides_band_advice(s["problems"]) for s in stops] == [[], []]
        # The dashboard of either station lists both stations' sessions of the trainee.
        with httpx.Client(base_url=stations[0].url, timeout=60) as c:
            hist = c.get("/api/history", params={"trainee": "Ana Ortiz"}).json()["sessions"]
        assert [h["station"] for h in hist] == ["box-1", "box-2"]
        # Only this station's own session folder has a replay here; the other's is elsewhere.
        assert [h["replay_url"] is not None for h in hist] == [True, False]
    finally:
        for r in stations:
            r.close()
    # A batch of the archive into the same server (the session folder as `synth` wrote it).
    folder = tmp_path / "archive" / "ana-archived"
    folder.mkdir(parents=True)
    for name in ("video.avi", "rig.toml"):
        (folder / name).write_bytes((rendered / name).read_bytes())
    (folder / "session.toml").write_text(
        'trainee = "Ana Ortiz"\ntask = "suturing"\ndate = "2026-01-05T09:00:00+00:00"\n'
    )
    assert (
        cli("batch", tmp_path / "archive", "--db", pg_url, "--workers", 1, "--out", tmp_path / "o")
        == 0
    )
    with open_db(pg_url) as db:
        rows = sessions_of(db, "Ana Ortiz")
    assert len(rows) == 3
    assert rows[0].date_utc == "2026-01-05T09:00:00+00:00"  # oldest first: the archived one
    assert rows[0].station is not None and rows[0].station.startswith("batch:")
    assert [r.station for r in rows[1:]] == ["box-1", "box-2"]
    capsys.readouterr()
    assert cli("history", "--trainee", "Ana Ortiz", "--db", pg_url) == 0
    out = capsys.readouterr().out
    assert "station" in out and "box-1" in out and "box-2" in out and "batch:" in out


def test_a_server_killed_mid_session_loses_nothing(rendered, tmp_path, pg_server):
    # pg_server: skipped, with the reason, where PostgreSQL's programs are missing; this test
    # kills a cluster of its own.
    with throwaway_postgres() as server:
        r = Running(rendered, tmp_path, db=server.url, station="box-9")
        try:
            with httpx.Client(base_url=r.url, timeout=60) as c:
                wait_for(lambda: c.get("/api/state").json().get("state") == "live")
                sid = c.post("/api/session/start", json={"trainee": "Omar"}).json()["sid"]
                wait_for(
                    lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 30
                )
                server.stop()  # PostgreSQL dies while the session is recorded
                wait_for(
                    lambda: (c.get("/api/state").json()["recording"] or {}).get("frames", 0) > 60
                )  # the station records on
                stop = c.post("/api/session/stop", json={}).json()
        finally:
            r.close()
        (problem,) = besides_band_advice(stop["problems"])
        assert problem.startswith("not stored in the database:"), problem
        assert "does not answer" in problem and "--recover" in problem
        assert stop["frames"] > 60
        folder = tmp_path / "sessions" / sid
        manifest = read_manifest(folder)
        assert manifest["state"] == FINISHED and manifest["db_id"] is None
        assert manifest["station"] == "box-9"
        # The server is back: the session is stored once, under its station and start date.
        server.start()
        (item,) = find_unfinished(tmp_path / "sessions")
        assert item.sid == sid and item.why == UNSAVED
        res = recover(item, server.url)
        assert res.stored and res.problems == []
        assert find_unfinished(tmp_path / "sessions") == []
        again = recover(item, server.url)  # a second recovery finds it stored
        assert again.db_id == res.db_id
        with open_db(server.url) as db:
            (row,) = sessions_of(db, "Omar")
        assert row.id == res.db_id and row.station == "box-9"
        assert row.date_utc[:16] == manifest["started_utc"][:16]
