"""The sessions database (real SQLite files), expert references, scores and the proficiency rule.

The scoring numbers are worked by hand from constructed metrics, so each assert checks the
documented formula, not the code against itself.
"""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3

import pytest
import sqlalchemy as sa

from lapsight.assessment import reference as ref_mod
from lapsight.assessment.reference import (
    K_SD,
    NoExpertSessionsError,
    Reference,
    ReferenceValue,
    build_reference,
    load_reference,
    proficiency,
    score,
)
from lapsight.assessment.sessions import (
    SCHEMA_VERSION,
    DatabaseCorruptError,
    DatabaseError,
    DatabaseLockedError,
    default_db_path,
    expert_sessions,
    learning_curve,
    open_db,
    save_session,
    session,
    session_events,
    sessions_of,
    trainees,
)
from lapsight.assessment.tasks import UnknownTaskError

# Busy timeout used against a deliberately locked file: short, so the test stays quick.
LOCK_TIMEOUT_S = 0.2
EXACT = 1e-12


@pytest.fixture
def traj_file(tmp_path):
    path = tmp_path / "session.csv"
    path.write_text("frame,time_s,instrument,status,x_mm,y_mm,z_mm,u_px,v_px\n")
    return path


@pytest.fixture
def db(tmp_path):
    with open_db(tmp_path / "sessions.sqlite") as handle:
        yield handle


def _sql(db, text, **params):
    """One row of a raw SQL query (the tests look under the store's API)."""
    with db.reading("a test") as conn:
        return conn.execute(sa.text(text), params).one()


def _save(db, traj_file, trainee="ana", role="trainee", task="suturing", date=None, **metrics):
    values = metrics or {"left.path_length_mm": 1000.0}
    return save_session(
        db,
        trainee=trainee,
        role=role,
        task=task,
        trajectory_path=traj_file,
        metrics=values,
        units={"path_length_mm": "mm", "sparc": "", "task_time_s": "s"},
        date=date,
    )


# ------------------------------------------------------------------------------ database ----


def test_round_trip_keeps_every_field(db, traj_file, tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("# a rig\n")
    events = [
        {"t_s": 1.5, "instrument": "left", "kind": "region", "state": "start", "message": "out"},
        {"t_s": 2.5, "instrument": "left", "kind": "region", "state": "end", "message": "back"},
    ]
    sid = save_session(
        db,
        trainee="Ana Díaz",
        role="trainee",
        task="suturing",
        trajectory_path=traj_file,
        metrics={"left.path_length_mm": 812.5, "left.sparc": -1.7, "bimanual.crossings": 2.0},
        units={"path_length_mm": "mm", "sparc": "", "crossings": ""},
        missing={"right.sparc": "right: fewer than 2 positions"},
        events=events,
        duration_s=62.0,
        rig_path=rig,
        date="2024-05-01T10:00:00+02:00",
    )
    row = session(db, sid)
    assert row.trainee == "Ana Díaz"
    assert (row.role, row.task, row.duration_s) == ("trainee", "suturing", 62.0)
    assert row.date_utc == "2024-05-01T08:00:00+00:00"
    assert row.metrics == {
        "left.path_length_mm": 812.5,
        "left.sparc": -1.7,
        "bimanual.crossings": 2.0,
    }
    assert row.missing == {"right.sparc": "right: fewer than 2 positions"}
    assert row.units["left.path_length_mm"] == "mm"
    assert row.trajectory_sha256 == hashlib.sha256(traj_file.read_bytes()).hexdigest()
    assert row.rig_sha256 == hashlib.sha256(b"# a rig\n").hexdigest()
    stored = session_events(db, sid)
    assert [(e.t_s, e.kind, e.state, e.message) for e in stored] == [
        (1.5, "region", "start", "out"),
        (2.5, "region", "end", "back"),
    ]
    rig_text = _sql(db, "SELECT rig_toml FROM sessions WHERE id = :i", i=sid)
    assert rig_text == ("# a rig\n",)
    blob = _sql(db, "SELECT metrics_json FROM sessions WHERE id = :i", i=sid)
    assert json.loads(blob[0])["metrics"]["left.sparc"] == -1.7


def test_nan_metric_is_stored_as_missing_not_as_a_number(db, traj_file):
    sid = save_session(
        db,
        trainee="ana",
        role="trainee",
        task="free",
        trajectory_path=traj_file,
        metrics={"left.sparc": math.nan},
        missing={"left.sparc": "too short"},
    )
    row = session(db, sid)
    assert row.metrics == {}
    assert row.missing == {"left.sparc": "too short"}


def test_reopening_keeps_the_data_and_the_schema_version(tmp_path, traj_file):
    path = tmp_path / "db.sqlite"
    with open_db(path) as db:
        _save(db, traj_file)
    with open_db(path) as db:
        assert len(sessions_of(db, "ana")) == 1
        version = _sql(db, "SELECT MAX(version) FROM schema_version")[0]
        assert version == SCHEMA_VERSION


def test_sessions_learning_curve_and_experts_are_filtered_and_ordered(db, traj_file):
    _save(db, traj_file, "ana", date="2024-05-03T10:00:00+00:00")
    _save(db, traj_file, "ana", date="2024-05-01T10:00:00+00:00")
    _save(db, traj_file, "ana", task="peg-transfer", date="2024-05-02T10:00:00+00:00")
    _save(db, traj_file, "eve", role="expert", date="2024-04-01T10:00:00+00:00")
    _save(db, traj_file, "eve", role="expert", task="peg-transfer")
    dates = [s.date_utc[:10] for s in learning_curve(db, "ana", "suturing")]
    assert dates == ["2024-05-01", "2024-05-03"]
    assert len(sessions_of(db, "ana")) == 3
    assert [s.trainee for s in expert_sessions(db, "suturing")] == ["eve"]
    assert sessions_of(db, "nobody") == []
    assert trainees(db) == [("ana", "trainee"), ("eve", "expert")]


def test_a_failure_mid_save_leaves_no_partial_session(db, traj_file):
    _save(db, traj_file, "ana")
    # The session and metrics rows are inserted before the events; an event without a time
    # violates events.t_s NOT NULL, so the whole transaction must roll back.
    bad_events = [{"t_s": 1.0, "kind": "speed", "message": "fast"}, {"kind": "speed"}]
    with pytest.raises(DatabaseError, match="nothing was stored"):
        save_session(
            db,
            trainee="bob",
            role="trainee",
            task="suturing",
            trajectory_path=traj_file,
            metrics={"left.path_length_mm": 1.0},
            events=bad_events,
        )
    counts = {
        table: _sql(db, f"SELECT COUNT(*) FROM {table}")[0]
        for table in ("trainees", "sessions", "metrics", "events")
    }
    assert counts == {"trainees": 1, "sessions": 1, "metrics": 1, "events": 0}
    # The connection is usable again after the rollback.
    _save(db, traj_file, "bob")
    assert len(sessions_of(db, "bob")) == 1


def test_locked_database_gives_a_clear_message(tmp_path, traj_file):
    path = tmp_path / "db.sqlite"
    db = open_db(path, timeout_s=LOCK_TIMEOUT_S)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        with db, pytest.raises(DatabaseLockedError) as info:
            _save(db, traj_file)
        message = str(info.value)
        assert str(path) in message and "locked" in message and "--db" in message
        assert "\n" not in message
        # WAL: a reader is not held up by the writer's lock (a dashboard while a batch writes).
        with open_db(path, timeout_s=LOCK_TIMEOUT_S) as reader:
            assert sessions_of(reader, "ana") == []
    finally:
        other.execute("ROLLBACK")
        other.close()
    with open_db(path) as db:
        assert sessions_of(db, "ana") == []


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"this is not a database, it is a text file\n" * 200, "not a lapsight sessions database"),
        (b"SQLite format 3\x00" + b"\xff" * 4000, "not a lapsight sessions database"),
    ],
    ids=["text", "damaged-header"],
)
def test_corrupt_file_gives_a_clear_message(tmp_path, content, expected):
    path = tmp_path / "db.sqlite"
    path.write_bytes(content)
    with pytest.raises(DatabaseCorruptError, match=expected) as info:
        open_db(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_another_programs_sqlite_file_is_refused(tmp_path):
    path = tmp_path / "other.sqlite"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE photos (id INTEGER)")
    conn.close()
    with pytest.raises(DatabaseCorruptError, match="tables are photos"):
        open_db(path)


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "db.sqlite"
    with open_db(path) as db, db.transaction("a test"):
        db.conn.execute(sa.text("UPDATE lapsight_alembic_version SET version_num = '9999'"))
    with pytest.raises(DatabaseError, match="newer lapsight"):
        open_db(path)


def test_default_path_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("LAPSIGHT_DB", str(tmp_path / "x.sqlite"))
    assert default_db_path() == tmp_path / "x.sqlite"
    monkeypatch.delenv("LAPSIGHT_DB")
    assert default_db_path().name == "sessions.sqlite"


def test_folder_as_database_path_is_refused(tmp_path):
    with pytest.raises(DatabaseError, match="is a folder"):
        open_db(tmp_path)


# ----------------------------------------------------------------------------- reference ----


def test_reference_from_expert_sessions(db, traj_file):
    # Expert path lengths 800, 900, 1000 -> mean 900, sample sd 100; trainees never count.
    for value in (800.0, 900.0, 1000.0):
        _save(db, traj_file, "eve", role="expert", **{"left.path_length_mm": value})
    _save(db, traj_file, "ana", role="trainee", **{"left.path_length_mm": 5000.0})
    _save(db, traj_file, "eve", role="expert", task="peg-transfer", **{"left.sparc": -9.0})
    built = build_reference(db, "Suturing")  # task names are matched as the tasks module does
    value = built.values["left.path_length_mm"]
    assert value.mean == pytest.approx(900.0, abs=EXACT)
    assert value.sd == pytest.approx(100.0, abs=EXACT)
    assert (value.n, value.trimmed, value.unit, value.better, value.key) == (
        3,
        0,
        "mm",
        "lower",
        True,
    )
    assert "left.sparc" not in built.values
    assert built.experts == ("eve",)
    stored = load_reference(db, "suturing")
    assert stored == built
    assert load_reference(db, "pattern-cutting") is None


def test_reference_trims_outliers_beyond_two_sd(db, traj_file):
    # Nine experts at 100 and one at 1000: mean 190, sd 284.6; |1000 - 190| = 2.85 sd > 2.
    for value in [100.0] * 9 + [1000.0]:
        _save(db, traj_file, "eve", role="expert", **{"bimanual.task_time_s": value})
    value = build_reference(db, "suturing", save=False).values["bimanual.task_time_s"]
    assert (value.mean, value.sd, value.n, value.trimmed) == (100.0, 0.0, 9, 1)


def test_reference_without_expert_sessions_says_how_to_record_them(db, traj_file):
    _save(db, traj_file, "ana", role="trainee")
    with pytest.raises(NoExpertSessionsError, match="--role expert") as info:
        build_reference(db, "suturing")
    assert "lapsight assess" in str(info.value)


def test_reference_of_an_unknown_task_is_the_tasks_modules_error(db):
    with pytest.raises(UnknownTaskError, match="suturing"):
        build_reference(db, "sutring")


# -------------------------------------------------------------------------------- scoring ----


def _reference(**values: ReferenceValue) -> Reference:
    return Reference(
        task="suturing", values=values, session_ids=(1,), experts=("eve",), built_utc="now"
    )


PATH = ReferenceValue(mean=800.0, sd=100.0, n=5, trimmed=0, unit="mm", better="lower", key=True)
SPARC = ReferenceValue(mean=-1.5, sd=0.25, n=5, trimmed=0, unit="", better="higher", key=True)
SPEED = ReferenceValue(mean=50.0, sd=10.0, n=5, trimmed=0, unit="mm/s", better=None, key=False)
SHARE = ReferenceValue(mean=0.9, sd=0.05, n=5, trimmed=0, unit="", better="higher", key=True)


@pytest.mark.parametrize(
    ("ref", "value", "z", "percent", "at_level"),
    [
        # Lower is better: 1000 mm against 800 ± 100 -> z = -(1000 - 800) / 100 = -2, 80 %.
        (PATH, 1000.0, -2.0, 80.0, False),
        (PATH, 850.0, -0.5, 100 * 800 / 850, True),
        (PATH, 900.0, -1.0, 100 * 800 / 900, True),  # exactly mean - k sd: at level (>=)
        (PATH, 600.0, 2.0, 100 * 800 / 600, True),
        # SPARC is negative, higher is better: -2.0 against -1.5 ± 0.25 -> z = -2, 75 %.
        (SPARC, -2.0, -2.0, 75.0, False),
        (SPARC, -1.25, 1.0, 120.0, True),
        # Higher is better and positive: 0.81 against 0.9 ± 0.05 -> z = -1.8, 90 %.
        (SHARE, 0.81, -1.8, 90.0, False),
        # No better direction: z above the mean, no percent, never judged.
        (SPEED, 70.0, 2.0, None, None),
    ],
)
def test_score_of_one_metric(ref, value, z, percent, at_level):
    result = score({"left.m": value}, _reference(**{"left.m": ref})).get("left.m")
    assert result.z == pytest.approx(z, abs=1e-12)
    if percent is None:
        assert result.percent is None
    else:
        assert result.percent == pytest.approx(percent, rel=1e-12)
    assert result.at_expert_level is at_level


def test_a_correlation_has_no_percent_of_expert():
    key = "bimanual.bimanual_dexterity"
    dexterity = ReferenceValue(-0.1, 0.05, 5, 0, "", "higher", False)
    result = score({key: -0.05}, _reference(**{key: dexterity})).get(key)
    assert result.percent is None and result.z == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    ("key", "is_key"),
    [
        ("bimanual.task_time_s", True),
        ("left.task_time_s", False),  # the same time again: counted once, as the bimanual one
        ("left.path_length_mm", True),
        ("right.sparc", True),
        ("right.idle_time_s", True),
        ("left.region_share", True),
        ("left.ldlj", False),
        ("bimanual.path_length_total_mm", False),
    ],
)
def test_key_metrics(key, is_key):
    assert ref_mod.is_key_metric(key) is is_key


def test_verdict_needs_every_key_metric_at_expert_level():
    reference = _reference(**{"left.path_length_mm": PATH, "left.sparc": SPARC, "v": SPEED})
    good = score({"left.path_length_mm": 850.0, "left.sparc": -1.6, "v": 500.0}, reference)
    assert good.at_expert_level and good.failing == ()
    bad = score({"left.path_length_mm": 850.0, "left.sparc": -2.0, "v": 50.0}, reference)
    assert not bad.at_expert_level
    assert bad.failing == ("left.sparc: z = -2.00 < -1",)
    # A key metric the session lacks is not at expert level, and the reason is kept.
    lacking = score(
        {"left.path_length_mm": 850.0},
        reference,
        missing={"left.sparc": "left: too few positions"},
    )
    assert not lacking.at_expert_level
    assert lacking.failing == ("left.sparc: missing: left: too few positions",)
    # k = 0: the expert mean itself is the bar.
    strict = score({"left.path_length_mm": 850.0, "left.sparc": -1.5}, reference, k_sd=0.0)
    assert strict.failing == ("left.path_length_mm: z = -0.50 < -0",)


def test_single_expert_session_means_at_or_better_than_it():
    one = ReferenceValue(mean=800.0, sd=0.0, n=1, trimmed=0, unit="mm", better="lower", key=True)
    reference = _reference(**{"left.path_length_mm": one})
    assert score({"left.path_length_mm": 800.0}, reference).at_expert_level
    worse = score({"left.path_length_mm": 801.0}, reference)
    assert not worse.at_expert_level and worse.get("left.path_length_mm").z is None


def test_reference_without_key_metrics_gives_no_expert_level():
    result = score({"v": 50.0}, _reference(v=SPEED))
    assert not result.at_expert_level
    assert "none of the key metrics" in result.failing[0]


def test_default_rule_constants_are_the_documented_ones():
    assert (K_SD, ref_mod.N_CONSECUTIVE, ref_mod.TRIM_SD) == (1.0, 2, 2.0)
    assert ref_mod.BETTER["path_length_mm"] == "lower"
    assert ref_mod.BETTER["sparc"] == "higher"


@pytest.mark.parametrize(
    ("levels", "required", "proficient", "reached_at", "streak"),
    [
        ([], 2, False, None, 0),
        ([True], 2, False, None, 1),
        ([True, False, True], 2, False, None, 1),
        ([False, True, True], 2, True, 3, 2),
        ([True, True, False], 2, True, 2, 0),  # once reached, proficiency stays
        ([False, True, True, True], 3, True, 4, 3),
        ([True], 1, True, 1, 1),
    ],
)
def test_proficiency_after_n_consecutive_sessions(levels, required, proficient, reached_at, streak):
    p = proficiency(levels, required)
    assert (p.proficient, p.reached_at, p.streak) == (proficient, reached_at, streak)


def test_proficiency_needs_at_least_one_session():
    with pytest.raises(ValueError, match="at least 1"):
        proficiency([True], 0)
