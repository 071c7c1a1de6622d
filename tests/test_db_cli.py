"""`lapsight db migrate|info|export`, where a store lives (`locate`), the station id, and the
history's station column, on real SQLite files (the PostgreSQL side: test_store_backends.py)."""

from __future__ import annotations

import csv
import shutil
import socket
from pathlib import Path

import pytest
from click.testing import CliRunner

from lapsight.assessment.sessions import (
    DatabaseError,
    default_station,
    locate,
    open_db,
    revision,
    session_key,
    sessions_of,
    store_session,
)
from lapsight.cli import cli, main
from lapsight.errors import RigError
from lapsight.rig import parse_rig, rig_to_toml
from lapsight.sinks.export import export_store, metric_set
from lapsight.synthetic.scene import default_rig

LEGACY = Path(__file__).parent / "data" / "sessions-v1.sqlite"


@pytest.fixture
def legacy(tmp_path):
    path = tmp_path / "sessions-v1.sqlite"
    shutil.copyfile(LEGACY, path)
    return path


@pytest.fixture
def traj(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,time_s,instrument,status,x_mm,y_mm,z_mm,u_px,v_px\n")
    return path


def _run(*args):
    result = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    return result.exit_code, result.output


# ------------------------------------------------------------------------------ locate ----


def test_locate_tells_files_from_servers_and_hides_the_password(tmp_path, monkeypatch):
    monkeypatch.delenv("LAPSIGHT_DB", raising=False)
    pg = locate("postgresql://ana:s3cret@db.example:5433/centre")
    assert pg.is_server and pg.path is None
    assert pg.url == "postgresql+psycopg://ana:s3cret@db.example:5433/centre"
    assert pg.shown == "postgresql://ana:***@db.example:5433/centre"
    assert "s3cret" not in str(pg)
    assert locate("postgres://u@h/d").url == "postgresql+psycopg://u@h/d"
    f = locate(tmp_path / "a.sqlite")
    assert f.path == tmp_path / "a.sqlite" and not f.is_server
    assert locate(f"sqlite:///{tmp_path}/b.sqlite").path == tmp_path / "b.sqlite"
    monkeypatch.setenv("LAPSIGHT_DB", "postgresql://x@y/z")
    assert locate(None).shown == "postgresql://x@y/z"
    with pytest.raises(DatabaseError, match="not 'mysql'"):
        locate("mysql://u:pw@h/d")


@pytest.mark.parametrize(
    ("url", "shown"),
    [
        ("postgresql://lap:pa/ss@db/x", "postgresql://lap:***@db/x"),
        ("postgresql://:secret@db/x", "postgresql://:***@db/x"),
        ("postgresql://u:p%40ss@db:5432/x", "postgresql://u:***@db:5432/x"),
    ],
)
def test_no_form_of_password_is_shown(url, shown):
    assert locate(url).shown == shown
    assert "secret" not in locate("postgresql://u@h/d?password=secret").shown


def test_a_file_name_with_url_characters_is_a_file_name(tmp_path, traj):
    folder = tmp_path / "a%20b?c#d"
    with open_db(folder / "s.sqlite") as db:
        store_session(
            db, trainee="ana", role="trainee", task="suturing", trajectory_path=traj, metrics={}
        )
    assert (folder / "s.sqlite").is_file()
    assert not (tmp_path / "a b").exists() and not (tmp_path / "a").exists()


@pytest.mark.parametrize(
    ("spec", "name"),
    [
        ("0", "0"),
        ("tcp://127.0.0.1:5000", "tcp://127.0.0.1:5000"),
        ("rtsp://admin:pw@cam.local:554/stream1?token=x", "rtsp://cam.local:554/stream1"),
        ("file:///srv/videos/box3.avi", "box3.avi"),
        ("/srv/videos/box3.avi", "box3.avi"),
    ],
)
def test_a_station_is_named_by_its_source_without_secrets_or_folders(spec, name):
    from lapsight.live.station import _source_name

    assert _source_name(spec) == name


def test_a_session_key_is_the_trajectory_and_the_station():
    a = session_key("ab" * 32, "box-1")
    assert a == session_key("ab" * 32, "box-1")
    assert a != session_key("ab" * 32, "box-2") != session_key("cd" * 32, "box-1")
    assert len(a) == 64
    host = socket.gethostname()
    assert default_station() == host
    assert default_station("tcp://127.0.0.1:5000") == f"{host}:tcp://127.0.0.1:5000"


def test_the_rig_may_name_its_station(tmp_path):
    text = rig_to_toml(default_rig(320, 240))
    assert parse_rig(text).station is None
    rig = parse_rig('station = "skills-lab box 3"\n' + text)
    assert rig.station == "skills-lab box 3"
    assert parse_rig(rig_to_toml(rig)).station == "skills-lab box 3"
    with pytest.raises(RigError, match="station must be a non-empty string"):
        parse_rig('station = "  "\n' + text)


# ----------------------------------------------------------------------------- migrate ----


def test_db_migrate_migrates_an_old_file_once(legacy):
    code, out = _run("db", "migrate", "--db", str(legacy))
    assert code == 0
    assert "migrated from schema_version 1 (before Alembic) to revision 0002" in out
    code, out = _run("db", "migrate", "--db", str(legacy))
    assert (code, "at revision 0002, nothing to do" in out) == (0, True)
    with open_db(legacy) as db:
        assert revision(db) == "0002"
        assert [s.id for s in sessions_of(db, "ana")] == [1, 2]


def test_db_info_counts_the_rows(legacy):
    code, out = _run("db", "info", "--db", str(legacy))
    assert code == 0
    lines = dict(line.split(": ", 1) for line in out.splitlines())
    assert lines["revision"] == "0002"
    assert (lines["people"], lines["sessions"], lines["events"]) == ("4", "4", "8")
    assert (lines["stations"], lines["references"]) == ("0", "1")


def test_db_info_on_a_missing_file_says_how_to_start_one(tmp_path, capsys):
    assert main(["db", "info", "--db", str(tmp_path / "none.sqlite")]) == 1
    assert "no sessions database yet" in capsys.readouterr().err
    assert not (tmp_path / "none.sqlite").exists()


# ------------------------------------------------------------------------------ export ----


def _rows(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def test_export_writes_one_table_per_metric_set(legacy, tmp_path):
    out = tmp_path / "export"
    code, text = _run("db", "export", "--db", str(legacy), "--out", str(out))
    assert code == 0 and "4 sessions" in text
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "events.csv",
        "metrics-bimanual.csv",
        "metrics-left.csv",
        "metrics-right.csv",
        "metrics-session.csv",
        "missing.csv",
        "sessions.csv",
        "units.csv",
    ]
    # The legacy file's sessions: left path 1000 - 100 n, right SPARC -2.5 + 0.1 n.
    assert _rows(out / "metrics-left.csv") == [
        ["session_id", "path_length_mm", "idle_time_s"],
        ["1", "1000.0", ""],
        ["2", "900.0", ""],
        ["3", "800.0", ""],
        ["4", "700.0", ""],
    ]
    assert _rows(out / "metrics-session.csv")[1:] == [
        ["1", "100.0"],
        ["2", "101.0"],
        ["3", "102.0"],
        ["4", "103.0"],
    ]
    sessions = _rows(out / "sessions.csv")
    assert sessions[0][:6] == ["session_id", "trainee", "role", "task", "date_utc", "station"]
    assert [r[1] for r in sessions[1:]] == ["ana", "ana", "bo", "O'Brien <b>"]
    assert _rows(out / "missing.csv")[1] == ["1", "left.idle_time_s", "too short"]
    assert len(_rows(out / "events.csv")) == 1 + 8
    assert ["left.path_length_mm", "mm"] in _rows(out / "units.csv")


def test_export_parquet_has_typed_columns(legacy, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "export"
    code, _ = _run("db", "export", "--db", str(legacy), "--out", str(out), "--format", "parquet")
    assert code == 0
    left = pq.read_table(out / "metrics-left.parquet")
    assert str(left.schema.field("session_id").type) == "int64"
    assert str(left.schema.field("path_length_mm").type) == "double"
    assert left.column("path_length_mm").to_pylist() == [1000.0, 900.0, 800.0, 700.0]
    assert left.column("idle_time_s").to_pylist() == [None] * 4
    sessions = pq.read_table(out / "sessions.parquet")
    assert str(sessions.schema.field("station").type) == "string"
    assert sessions.column("trainee").to_pylist()[3] == "O'Brien <b>"


def test_export_keeps_a_spreadsheet_from_running_a_name(tmp_path, traj):
    with open_db(tmp_path / "s.sqlite") as db:
        store_session(
            db,
            trainee="=HYPERLINK(1)",
            role="trainee",
            task="suturing",
            trajectory_path=traj,
            metrics={"left.path_length_mm": 5.0},
            station="@box",
        )
        result = export_store(db, tmp_path / "out", "csv", task="suturing")
    assert result.sessions == 1
    row = _rows(result.files["sessions"])[1]
    assert (row[1], row[5]) == ("'=HYPERLINK(1)", "'@box")


def test_metric_sets_split_at_the_first_dot():
    assert metric_set("left.path_length_mm") == ("left", "path_length_mm")
    assert metric_set("bimanual.crossings") == ("bimanual", "crossings")
    assert metric_set("duration_s") == ("session", "duration_s")


# ----------------------------------------------------------------------------- history ----


def test_history_shows_the_station_once_there_are_two(tmp_path, traj):
    db_file = tmp_path / "s.sqlite"
    with open_db(db_file) as db:
        for i, station in enumerate(("box-1", "box-2", "box-1")):
            traj.write_text(traj.read_text() + "\n" * (i + 1))  # another file's bytes
            store_session(
                db,
                trainee="ana",
                role="trainee",
                task="suturing",
                trajectory_path=traj,
                metrics={"left.path_length_mm": 100.0 + i},
                station=station,
                date=f"2026-01-0{i + 1}T10:00:00+00:00",
            )
    code, out = _run("history", "--trainee", "ana", "--db", str(db_file))
    assert code == 0
    assert "station" in out
    rows = [line for line in out.splitlines() if "2026-01-0" in line]
    assert [("box-2" in r, "box-1" in r) for r in rows] == [
        (False, True),
        (True, False),
        (False, True),
    ]
