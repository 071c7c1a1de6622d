"""Tests of lapsight.formats: the CSV files of docs/formats.md (truth, robot, trajectory)."""

from __future__ import annotations

import re
import time
import tomllib
import warnings
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lapsight.errors import FormatError, OutputError
from lapsight.formats import (
    CORNER_COLUMNS,
    FLUSH_INTERVAL_S,
    ROBOT_COLUMNS,
    STATUS,
    TRAJECTORY_COLUMNS,
    TRUTH_COLUMNS,
    VISIBILITY,
    RobotWriter,
    TrajectoryTable,
    TrajectoryWriter,
    TruncatedFileWarning,
    TruthTable,
    TruthWriter,
    csvfiles,
    read_robot,
    read_trajectory,
    read_truth,
)

DOCS = Path(__file__).resolve().parents[1] / "docs" / "formats.md"

# Half a unit in the last written decimal, plus room for binary rounding of the input.
MM_TOL = 0.5e-4 + 1e-9
PX_TOL = 0.5e-4 + 1e-9
TIME_TOL = 0.5e-6 + 1e-12


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def random_corners(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4, 2) corners in a 1280 x 720 image with some corners off the image (NaN)."""
    corners = rng.uniform([-0.5, -0.5], [1279.5, 719.5], size=(n, 4, 2))
    corners[rng.random((n, 4)) < 0.2] = np.nan
    return corners


def write_truth_table(path: Path, rng: np.random.Generator, n: int = 40) -> dict[str, np.ndarray]:
    rows = {
        "frame": np.arange(n, dtype=np.int64) // 2,
        "time_s": (np.arange(n) // 2) / 30.0,
        "instrument": np.array(["left", "right"] * (n // 2)),
        "tip_mm": rng.uniform(-150, 150, size=(n, 3)),
        "visibility": rng.choice(VISIBILITY, size=n),
        "corners_px": random_corners(rng, n),
    }
    with TruthWriter(path) as writer:
        for i in range(n):
            writer.write(
                int(rows["frame"][i]),
                float(rows["time_s"][i]),
                str(rows["instrument"][i]),
                rows["tip_mm"][i],
                str(rows["visibility"][i]),
                rows["corners_px"][i],
            )
    return rows


def write_trajectory_table(
    path: Path, rng: np.random.Generator, *, corners: bool, n: int = 40
) -> dict[str, np.ndarray | None]:
    status = rng.choice(STATUS, size=n)
    xyz = rng.uniform(-150, 150, size=(n, 3))
    uv = rng.uniform(0, 1280, size=(n, 2))
    xyz[status == "lost"] = np.nan
    uv[status == "lost"] = np.nan
    rows: dict[str, np.ndarray | None] = {
        "frame": np.arange(n, dtype=np.int64),
        "time_s": np.arange(n) / 60.0,
        "instrument": np.array(["right", "left"] * (n // 2)),
        "status": status,
        "xyz_mm": xyz,
        "uv_px": uv,
        "corners_px": random_corners(rng, n) if corners else None,
    }
    with TrajectoryWriter(path, corners=corners) as writer:
        for i in range(n):
            writer.write(
                int(rows["frame"][i]),
                float(rows["time_s"][i]),
                str(rows["instrument"][i]),
                str(status[i]),
                xyz[i],
                uv[i],
                None if rows["corners_px"] is None else rows["corners_px"][i],
            )
    return rows


TRUTH_HEADER = ",".join(TRUTH_COLUMNS)
ROBOT_HEADER = ",".join(ROBOT_COLUMNS)
TRAJ_HEADER = ",".join(TRAJECTORY_COLUMNS)
TRAJ_CORNER_HEADER = ",".join(TRAJECTORY_COLUMNS + CORNER_COLUMNS)
TRUTH_ROW = "0,0.000000,left,1.0000,2.0000,3.0000,visible," + ",".join(["10.0000"] * 8)
ROBOT_ROW = "0.000000,left,1.0000,2.0000,3.0000"
TRAJ_ROW = "0,0.000000,left,detected,1.0000,2.0000,3.0000,640.0000,360.0000"


def put(tmp_path: Path, text: str | bytes, name: str = "file.csv") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


# --------------------------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_truth_round_trip(tmp_path: Path, seed: int) -> None:
    rows = write_truth_table(tmp_path / "truth.csv", np.random.default_rng(seed))
    table = read_truth(tmp_path / "truth.csv")
    assert isinstance(table, TruthTable)
    assert len(table) == 40
    np.testing.assert_array_equal(table.frame, rows["frame"])
    assert table.frame.dtype == np.int64
    np.testing.assert_allclose(table.time_s, rows["time_s"], rtol=0, atol=TIME_TOL)
    np.testing.assert_array_equal(table.instrument, rows["instrument"])
    np.testing.assert_allclose(table.tip_mm, rows["tip_mm"], rtol=0, atol=MM_TOL)
    np.testing.assert_array_equal(table.visibility, rows["visibility"])
    assert table.corners_px.shape == (40, 4, 2)
    np.testing.assert_array_equal(np.isnan(table.corners_px), np.isnan(rows["corners_px"]))
    np.testing.assert_allclose(table.corners_px, rows["corners_px"], rtol=0, atol=PX_TOL)
    assert table.instruments == ("left", "right")


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("corners", [False, True])
def test_trajectory_round_trip(tmp_path: Path, seed: int, corners: bool) -> None:
    path = tmp_path / "out" / "trajectory.csv"
    rows = write_trajectory_table(path, np.random.default_rng(seed), corners=corners)
    table = read_trajectory(path)
    assert isinstance(table, TrajectoryTable)
    np.testing.assert_array_equal(table.frame, rows["frame"])
    np.testing.assert_allclose(table.time_s, rows["time_s"], rtol=0, atol=TIME_TOL)
    np.testing.assert_array_equal(table.instrument, rows["instrument"])
    np.testing.assert_array_equal(table.status, rows["status"])
    np.testing.assert_allclose(table.xyz_mm, rows["xyz_mm"], rtol=0, atol=MM_TOL)
    np.testing.assert_allclose(table.uv_px, rows["uv_px"], rtol=0, atol=PX_TOL)
    assert table.extra == {}
    if corners:
        assert table.corners_px is not None
        np.testing.assert_allclose(table.corners_px, rows["corners_px"], rtol=0, atol=PX_TOL)
    else:
        assert table.corners_px is None
    assert table.instruments == ("right", "left")


def test_robot_round_trip_and_sorting(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    t = np.arange(250) / 125.0
    left, right = rng.uniform(-100, 100, (250, 3)), rng.uniform(-100, 100, (250, 3))
    path = tmp_path / "robot.csv"
    with RobotWriter(path) as writer:
        # Two chunks of interleaved samples, given right-first: the writer sorts each batch.
        for chunk in (slice(0, 125), slice(125, 250)):
            times = np.concatenate([t[chunk], t[chunk]])
            names = ["right"] * 125 + ["left"] * 125
            writer.write_many(times, names, np.concatenate([right[chunk], left[chunk]]))
        writer.write(2.0, "left", [1.0, 2.0, 3.0])
    table = read_robot(path)
    assert len(table) == 501
    assert table.instruments == ("left", "right")
    keys = list(zip(np.round(table.time_s, 6), table.instrument, strict=True))
    assert keys == sorted(keys)
    np.testing.assert_allclose(table.for_instrument("left").time_s[:-1], t, atol=TIME_TOL)
    np.testing.assert_allclose(table.for_instrument("left").xyz_mm[:-1], left, atol=MM_TOL)
    np.testing.assert_allclose(table.for_instrument("right").xyz_mm, right, atol=MM_TOL)
    np.testing.assert_allclose(table.xyz_mm[-1], [1, 2, 3])


def test_robot_single_name_and_order_check(tmp_path: Path) -> None:
    with RobotWriter(tmp_path / "robot.csv") as writer:
        writer.write_many(np.array([0.0, 0.008]), "left", np.zeros((2, 3)))
        writer.write_many([], "left", [])  # an empty batch is fine
        with pytest.raises(ValueError, match="sorted by time"):
            writer.write_many(np.array([0.0]), "right", np.zeros((1, 3)))
        with pytest.raises(ValueError, match="shape"):
            writer.write_many(np.array([1.0]), "left", np.zeros((2, 3)))
        with pytest.raises(ValueError, match="names"):
            writer.write_many(np.array([1.0, 2.0]), ["left"], np.zeros((2, 3)))
    table = read_robot(tmp_path / "robot.csv")
    np.testing.assert_array_equal(table.instrument, ["left", "left"])


def test_table_helpers(tmp_path: Path) -> None:
    write_truth_table(tmp_path / "truth.csv", np.random.default_rng(5))
    table = read_truth(tmp_path / "truth.csv")
    left = table.for_instrument("left")
    assert len(left) == 20 and set(left.instrument) == {"left"}
    assert left.corners_px.shape == (20, 4, 2)
    assert len(table.for_instrument("nobody")) == 0
    with pytest.raises(ValueError, match="shape"):
        TruthTable(
            frame=[0],
            time_s=[0.0],
            instrument=["left"],
            tip_mm=[1.0, 2.0],
            visibility=["visible"],
            corners_px=np.zeros((1, 4, 2)),
        )


# --------------------------------------------------------------------------------------------
# Number formatting, blanks and NaN
# --------------------------------------------------------------------------------------------


def test_number_formatting(tmp_path: Path) -> None:
    path = tmp_path / "truth.csv"
    with TruthWriter(path) as writer:
        writer.write(
            7,
            1e-9,
            "left",
            [1e-7, -1e-7, 12345678901.23456],
            "partial",
            [[1e-9, -2e-5], [np.nan, 5.0], [3.0, np.nan], [1e6, 2.5]],
        )
    lines = path.read_text().splitlines()
    assert lines[0] == TRUTH_HEADER
    assert lines[1] == (
        "7,0.000000,left,0.0000,0.0000,12345678901.2346,partial,"
        "0.0000,0.0000,,,,,1000000.0000,2.5000"
    )
    assert "e" not in lines[1].replace("left", "").replace("partial", "")


def test_trajectory_nan_and_blank_cells(tmp_path: Path) -> None:
    path = tmp_path / "traj.csv"
    with TrajectoryWriter(path, corners=True) as writer:
        writer.write(0, 0.0, "left", "lost", [np.nan] * 3, [np.nan] * 2)
        writer.write(0, 0.0, "right", "predicted", [1, 2, np.nan], [np.nan, 4], None)
    lines = path.read_text().splitlines()
    assert lines[1] == "0,0.000000,left,lost,nan,nan,nan,nan,nan,,,,,,,,"
    assert lines[2] == "0,0.000000,right,predicted,1.0000,2.0000,nan,nan,4.0000,,,,,,,,"
    table = read_trajectory(path)
    assert np.isnan(table.xyz_mm[0]).all() and np.isnan(table.uv_px[0]).all()
    assert table.corners_px is not None and np.isnan(table.corners_px).all()


@pytest.mark.parametrize(
    ("cells", "expected"),
    [
        ("nan,nan,nan,nan,nan", [np.nan] * 5),
        ("NaN,-nan,,1e2,  2.5 ", [np.nan, np.nan, np.nan, 100.0, 2.5]),
    ],
)
def test_trajectory_reader_is_liberal_with_numbers(
    tmp_path: Path, cells: str, expected: list[float]
) -> None:
    path = put(tmp_path, f"{TRAJ_HEADER}\n3.0,0.5,left,predicted,{cells}\n")
    table = read_trajectory(path)
    assert table.frame.tolist() == [3]
    got = np.concatenate([table.xyz_mm[0], table.uv_px[0]])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got[~np.isnan(got)], np.array(expected)[~np.isnan(expected)])


# --------------------------------------------------------------------------------------------
# Columns by name
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("reader", "columns", "row"),
    [
        (read_truth, TRUTH_COLUMNS, TRUTH_ROW),
        (read_robot, ROBOT_COLUMNS, ROBOT_ROW),
        (read_trajectory, TRAJECTORY_COLUMNS, TRAJ_ROW),
    ],
)
def test_columns_in_another_order_with_an_extra_column(
    tmp_path: Path, reader, columns: tuple[str, ...], row: str
) -> None:
    standard = reader(put(tmp_path, ",".join(columns) + "\n" + row + "\n", "a.csv"))
    order = list(range(len(columns)))[::-1]
    cells = row.split(",")
    header = ["note", *(columns[i] for i in order[:2]), "score", *(columns[i] for i in order[2:])]
    body = ["hello, world", *(cells[i] for i in order[:2]), "0.9", *(cells[i] for i in order[2:])]
    text = ",".join(header) + "\n" + ",".join(f'"{c}"' if "," in c else c for c in body) + "\n"
    shuffled = reader(put(tmp_path, text, "b.csv"))
    for name in type(standard).__dataclass_fields__:
        a, b = getattr(standard, name), getattr(shuffled, name)
        if name == "extra":
            assert a == {}
            assert set(b) == {"note", "score"}
            assert b["note"].tolist() == ["hello, world"] and b["score"].tolist() == ["0.9"]
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            assert a is None and b is None


def test_extra_columns_follow_for_instrument(tmp_path: Path) -> None:
    text = f"{TRAJ_HEADER},quality\n{TRAJ_ROW},good\n{TRAJ_ROW.replace('left', 'right')},bad\n"
    table = read_trajectory(put(tmp_path, text))
    assert table.for_instrument("right").extra["quality"].tolist() == ["bad"]


def test_blank_lines_crlf_and_bom_are_fine(tmp_path: Path) -> None:
    text = (
        "\ufeff\r\n" + TRUTH_HEADER + "\r\n\r\n" + TRUTH_ROW + "\r\n   \r\n" + TRUTH_ROW + "\r\n\n"
    )
    table = read_truth(put(tmp_path, text))
    assert len(table) == 2


@pytest.mark.parametrize(
    ("reader", "header"),
    [(read_truth, TRUTH_HEADER), (read_robot, ROBOT_HEADER), (read_trajectory, TRAJ_HEADER)],
)
def test_header_only_gives_an_empty_table(tmp_path: Path, reader, header: str) -> None:
    table = reader(put(tmp_path, header + "\n"))
    assert len(table) == 0
    assert table.instruments == ()


# --------------------------------------------------------------------------------------------
# Malformed files
# --------------------------------------------------------------------------------------------

MALFORMED = [
    # id, reader, file text, line, words the message must contain
    ("empty", read_truth, "", 1, ["empty", "frame,time_s"]),
    ("blank lines only", read_robot, "\n\n  \n", 1, ["empty"]),
    ("missing column", read_truth, TRUTH_HEADER.replace(",z_mm", ",Z_mm") + "\n", 1, ["'z_mm'"]),
    ("missing after blank", read_robot, "\n\ntime_s,instrument,x_mm,y_mm\n", 3, ["'z_mm'"]),
    ("duplicate column", read_robot, ROBOT_HEADER + ",x_mm\n", 1, ["'x_mm'", "twice"]),
    (
        "partial corner columns",
        read_trajectory,
        TRAJ_HEADER + ",c0_u,c0_v\n",
        1,
        ["'c1_u'", "c0_u..c3_v"],
    ),
    (
        "bad number",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW}\n{TRUTH_ROW.replace('2.0000', '2,0')}\n",
        3,
        ["cells"],
    ),
    (
        "unparsable time",
        read_robot,
        f"{ROBOT_HEADER}\n{ROBOT_ROW}\n\n{ROBOT_ROW.replace('0.000000', '0:01')}\n",
        4,
        ["'time_s'", "'0:01'", "number"],
    ),
    (
        "unparsable x",
        read_trajectory,
        f"{TRAJ_HEADER}\n{TRAJ_ROW.replace('1.0000', 'one')}\n",
        2,
        ["'x_mm'", "'one'"],
    ),
    (
        "blank x in truth",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW.replace('1.0000', '')}\n",
        2,
        [
            "'x_mm'",
            "blank",
        ],
    ),
    ("inf", read_robot, f"{ROBOT_HEADER}\n{ROBOT_ROW.replace('2.0000', 'inf')}\n", 2, ["'y_mm'"]),
    (
        "nan time",
        read_robot,
        f"{ROBOT_HEADER}\n{ROBOT_ROW.replace('0.000000', 'nan')}\n",
        2,
        [
            "'time_s'",
            "finite",
        ],
    ),
    (
        "nan in robot",
        read_robot,
        f"{ROBOT_HEADER}\n{ROBOT_ROW.replace('3.0000', 'nan')}\n",
        2,
        ["'z_mm'"],
    ),
    (
        "fractional frame",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW.replace('0,', '1.5,', 1)}\n",
        2,
        [
            "'frame'",
            "integer",
        ],
    ),
    (
        "huge frame",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW.replace('0,', '1e30,', 1)}\n",
        2,
        [
            "'frame'",
            "range",
        ],
    ),
    (
        "unknown visibility",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW}\n{TRUTH_ROW.replace('visible', 'hidden')}\n",
        3,
        ["'visibility'", "'hidden'", "out_of_view"],
    ),
    (
        "unknown status",
        read_trajectory,
        f"{TRAJ_HEADER}\n{TRAJ_ROW.replace('detected', 'found')}\n",
        2,
        ["'status'", "'found'", "predicted"],
    ),
    (
        "blank instrument",
        read_robot,
        f"{ROBOT_HEADER}\n{ROBOT_ROW.replace('left', ' ')}\n",
        2,
        [
            "'instrument'",
            "blank",
        ],
    ),
    (
        "too few cells",
        read_robot,
        f"{ROBOT_HEADER}\n{ROBOT_ROW}\n0.1,left,1,2\n",
        3,
        [
            "4 cells",
            "5 columns",
        ],
    ),
    ("too many cells", read_trajectory, f"{TRAJ_HEADER}\n{TRAJ_ROW},extra\n", 2, ["10 cells"]),
    (
        "half a corner",
        read_truth,
        f"{TRUTH_HEADER}\n{TRUTH_ROW[: TRUTH_ROW.rindex(',')]},\n",
        2,
        ["'c3_v'", "both"],
    ),
    (
        "corner inf",
        read_trajectory,
        f"{TRAJ_CORNER_HEADER}\n{TRAJ_ROW},1,2,3,4,5,6,7,-inf\n",
        2,
        ["'c3_v'", "finite"],
    ),
    (
        "quoted cell spanning lines",
        read_robot,
        f'{ROBOT_HEADER}\n0.0,"le\nft",1,2,3\n0.1,left,1,2\n',
        4,
        ["4 cells"],
    ),
]


@pytest.mark.parametrize(
    ("reader", "text", "line", "words"),
    [case[1:] for case in MALFORMED],
    ids=[case[0] for case in MALFORMED],
)
def test_malformed_files_raise_format_error(
    tmp_path: Path, reader, text: str, line: int, words: list[str]
) -> None:
    path = put(tmp_path, text)
    with pytest.raises(FormatError) as info:
        reader(path)
    message = str(info.value)
    assert message.startswith(f"{path}:{line}: "), message
    for word in words:
        assert word in message, message
    assert "\n" not in message
    assert info.value.exit_code == 2


def test_not_utf8_and_missing_file(tmp_path: Path) -> None:
    path = put(tmp_path, (TRUTH_HEADER + "\n").encode() + b"0,0,l\xe9ft\n")
    with pytest.raises(FormatError, match=r":2: not UTF-8"):
        read_truth(path)
    with pytest.raises(FormatError, match="cannot read"):
        read_truth(tmp_path / "missing.csv")


# --------------------------------------------------------------------------------------------
# A crash mid-write
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "tail",
    [
        b"3,0.050000,le",
        b"3,0.050000,left,detected,1.0000,2.0000,3.0000,640.0000,360.00",  # looks whole
        "3,0.05,caf\u00e9".encode()[:-1],  # cut inside a multi-byte character
    ],
)
def test_truncated_last_line_warns_and_keeps_whole_rows(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "traj.csv"
    rows = write_trajectory_table(path, np.random.default_rng(7), corners=False, n=6)
    with path.open("ab") as f:
        f.write(tail)
    with pytest.warns(TruncatedFileWarning, match=r"traj\.csv:8: .*no line ending"):
        table = read_trajectory(path)
    assert len(table) == 6
    np.testing.assert_array_equal(table.frame, rows["frame"])


def test_unterminated_header_only_file_is_a_header(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_robot(put(tmp_path, ROBOT_HEADER))) == 0


# --------------------------------------------------------------------------------------------
# Writers: validation, paths and flushing
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda w: w.write(0, 0.0, "left", [0, 0, 0], "hidden", np.zeros((4, 2))), "visibility"),
        (lambda w: w.write(0, 0.0, "left", [0, 0], "visible", np.zeros((4, 2))), "shape"),
        (lambda w: w.write(0, 0.0, "left", [0, 0, np.nan], "visible", np.zeros((4, 2))), "finite"),
        (lambda w: w.write(0, 0.0, "left", [0, 0, 0], "visible", np.zeros((4, 3))), "shape"),
        (lambda w: w.write(0, np.inf, "left", [0, 0, 0], "visible", np.zeros((4, 2))), "time_s"),
        (lambda w: w.write(0.5, 0.0, "left", [0, 0, 0], "visible", np.zeros((4, 2))), "frame"),
        (lambda w: w.write(0, 0.0, "", [0, 0, 0], "visible", np.zeros((4, 2))), "instrument"),
        (lambda w: w.write(0, 0.0, "a\nb", [0, 0, 0], "visible", np.zeros((4, 2))), "line"),
    ],
)
def test_truth_writer_rejects_invalid_values(tmp_path: Path, call, match: str) -> None:
    with TruthWriter(tmp_path / "truth.csv") as writer, pytest.raises(ValueError, match=match):
        call(writer)
    assert read_truth(tmp_path / "truth.csv").frame.size == 0


@pytest.mark.parametrize(
    ("corners", "call", "match"),
    [
        (False, lambda w: w.write(0, 0.0, "left", "found", [0, 0, 0], [0, 0]), "status"),
        (False, lambda w: w.write(0, 0.0, "left", "lost", [0, 0, 0], [0, 0]), "lost"),
        (False, lambda w: w.write(0, 0.0, "left", "lost", [np.nan] * 3, [1, np.nan]), "lost"),
        (
            False,
            lambda w: w.write(0, 0.0, "l", "detected", [0, 0, 0], [0, 0], np.zeros((4, 2))),
            "corners=True",
        ),
        (True, lambda w: w.write(0, 0.0, "l", "detected", [0, 0, 0], [0, 0], [[1, 2]]), "shape"),
        (False, lambda w: w.write(0, 0.0, "l", "detected", [0, 0, np.inf], [0, 0]), "finite"),
    ],
)
def test_trajectory_writer_rejects_invalid_values(
    tmp_path: Path, corners: bool, call, match: str
) -> None:
    with (
        TrajectoryWriter(tmp_path / "t.csv", corners=corners) as writer,
        pytest.raises(ValueError, match=match),
    ):
        call(writer)


def test_writing_after_close_raises(tmp_path: Path) -> None:
    writer = TrajectoryWriter(tmp_path / "t.csv")
    writer.close()
    writer.close()  # twice is fine
    assert writer.closed
    with pytest.raises(ValueError, match="closed"):
        writer.write(0, 0.0, "left", "lost", [np.nan] * 3, [np.nan] * 2)


def test_a_dropped_writer_still_leaves_its_lines(tmp_path: Path) -> None:
    writer = RobotWriter(tmp_path / "robot.csv")
    writer.write(0.0, "left", [1.0, 2.0, 3.0])
    del writer  # CPython closes it at once: no reference cycle holds it
    assert len(read_robot(tmp_path / "robot.csv")) == 1


@pytest.mark.parametrize("make", [TruthWriter, RobotWriter, TrajectoryWriter])
def test_unwritable_path_raises_output_error(tmp_path: Path, make) -> None:
    blocker = put(tmp_path, "I am a file, not a folder")
    target = blocker / "sub" / "out.csv"
    with pytest.raises(OutputError) as info:
        make(target)
    assert str(target.parent.parent) in str(info.value)
    assert "writable" in str(info.value)


def test_writers_make_parent_folders(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "robot.csv"
    with RobotWriter(target):
        pass
    assert target.read_text() == ROBOT_HEADER + "\n"


class FakeClock:
    """A stand-in for time.monotonic that only moves when told to."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


def on_disk(path: Path) -> str:
    # A separate open, as another process (a live plot) would do.
    with path.open("rb") as f:
        return f.read().decode()


def test_flush_at_least_once_a_second(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    clock = FakeClock()
    monkeypatch.setattr(csvfiles, "time", SimpleNamespace(monotonic=clock.monotonic))
    path = tmp_path / "traj.csv"
    with TrajectoryWriter(path) as writer:
        assert on_disk(path) == TRAJ_HEADER + "\n"  # header on open
        writer.write(0, 0.0, "left", "lost", [np.nan] * 3, [np.nan] * 2)
        clock.now += FLUSH_INTERVAL_S / 2
        writer.write(1, 0.1, "left", "lost", [np.nan] * 3, [np.nan] * 2)
        assert on_disk(path).count("\n") == 1  # buffered: less than a second since the header
        clock.now += FLUSH_INTERVAL_S / 2
        writer.write(2, 0.2, "left", "lost", [np.nan] * 3, [np.nan] * 2)
        text = on_disk(path)
        assert text.count("\n") == 4 and text.endswith("\n")
        writer.write(3, 0.3, "left", "lost", [np.nan] * 3, [np.nan] * 2)
        assert on_disk(path).count("\n") == 4
        writer.flush()
        assert on_disk(path).count("\n") == 5
        writer.write(4, 0.4, "left", "lost", [np.nan] * 3, [np.nan] * 2)
    assert len(read_trajectory(path)) == 5  # close flushes


def test_flush_with_the_real_clock(tmp_path: Path) -> None:
    path = tmp_path / "truth.csv"
    with TruthWriter(path) as writer:
        writer.write(0, 0.0, "left", [1, 2, 3], "visible", np.zeros((4, 2)))
        time.sleep(FLUSH_INTERVAL_S * 1.05)
        writer.write(1, 0.1, "left", [1, 2, 3], "visible", np.zeros((4, 2)))
        assert len(read_truth(path)) == 2


def test_a_long_batch_is_flushed_in_whole_lines(tmp_path: Path) -> None:
    path = tmp_path / "robot.csv"
    n = 60_000  # several MB: more than the writer keeps pending
    with RobotWriter(path) as writer:
        writer.write_many(np.arange(n) / 125, "left", np.full((n, 3), -123.456789))
        text = on_disk(path)
        assert text.endswith("\n") and text.count("\n") > 1
    assert len(read_robot(path)) == n


# --------------------------------------------------------------------------------------------
# Robustness: any bytes give a table or a FormatError
# --------------------------------------------------------------------------------------------

CSV_ALPHABET = st.sampled_from(
    [*'0123456789.,-+e\n\r" \t', "nan", "inf", "left", "lost", "detected", "\x00", "\u00e9"]
)


def read_any(tmp_path: Path, data: bytes) -> None:
    path = tmp_path / "any.csv"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedFileWarning)
        try:
            table = read_trajectory(path)
        except FormatError:
            return
    assert isinstance(table, TrajectoryTable)
    assert table.xyz_mm.shape == (len(table), 3) and table.uv_px.shape == (len(table), 2)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.binary(max_size=400))
def test_arbitrary_bytes_never_crash(tmp_path: Path, data: bytes) -> None:
    read_any(tmp_path, data)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    header=st.sampled_from([TRAJ_HEADER, TRAJ_CORNER_HEADER, TRAJ_HEADER + ",c0_u"]),
    body=st.lists(CSV_ALPHABET, max_size=200).map("".join),
)
def test_nearly_valid_trajectories_never_crash(tmp_path: Path, header: str, body: str) -> None:
    read_any(tmp_path, (header + "\n" + TRAJ_ROW + "\n" + body).encode())


# --------------------------------------------------------------------------------------------
# The documentation's examples are real files
# --------------------------------------------------------------------------------------------


def doc_blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", DOCS.read_text(), flags=re.DOTALL)


def test_documented_csv_examples_read(tmp_path: Path) -> None:
    from lapsight.formats.labels import read_labels

    readers = {
        TRUTH_HEADER: read_truth,
        ROBOT_HEADER: read_robot,
        TRAJ_HEADER: read_trajectory,
        TRAJ_CORNER_HEADER: read_trajectory,
        "trajectory,skill,score": read_labels,
    }
    seen = set()
    for block in doc_blocks("csv"):
        header = block.splitlines()[0]
        table = readers[header](put(tmp_path, block))
        assert len(table) == 3
        seen.add(readers[header])
    assert seen == {read_truth, read_robot, read_trajectory, read_labels}


def test_documented_rig_example_is_valid() -> None:
    block, *fragments = doc_blocks("toml")  # the full example first, then table snippets
    for fragment in fragments:
        tomllib.loads(fragment)
    data = tomllib.loads(block)
    assert set(data) == {"camera", "pad", "instruments"}
    assert [i["name"] for i in data["instruments"]] == ["left", "right"]
    rig_module = pytest.importorskip("lapsight.rig")
    rig = rig_module.parse_rig(block, "docs/formats.md")
    assert rig.camera.has_pose and len(rig.instruments) == 2


def test_documented_truth_example_is_consistent_with_the_rig() -> None:
    """The truth example's corners are the rig example's camera projecting its band."""
    rig = tomllib.loads(doc_blocks("toml")[0])
    cam = rig["camera"]
    K, D = np.array(cam["K"]), np.array(cam["D"])
    rvec, tvec = np.array(cam["rvec"]), np.array(cam["tvec"])
    R, _ = cv2.Rodrigues(rvec)
    C = -R.T @ tvec
    block = next(b for b in doc_blocks("csv") if b.startswith(TRUTH_HEADER))
    rows = [line.split(",") for line in block.splitlines()[1:]]
    for row in rows:
        inst = next(i for i in rig["instruments"] if i["name"] == row[2])
        marker = inst["marker"]
        tip = np.array([float(c) for c in row[3:6]])
        d = tip - np.array(inst["trocar_mm"])
        d /= np.linalg.norm(d)
        r = marker["diameter_mm"] / 2
        e_distal = tip - marker["tip_offset_mm"] * d
        e_proximal = tip - (marker["tip_offset_mm"] + marker["length_mm"]) * d
        points = []
        for e, sign in ((e_distal, 1), (e_distal, -1), (e_proximal, -1), (e_proximal, 1)):
            n = np.cross(d, e - C)
            points.append(e + sign * r * n / np.linalg.norm(n))
        uv, _ = cv2.fisheye.projectPoints(np.array(points).reshape(-1, 1, 3), rvec, tvec, K, D)
        expected = uv.reshape(4, 2)
        got = np.array([float(c) for c in row[7:15]]).reshape(4, 2)
        np.testing.assert_allclose(got, expected, atol=0.01)


@pytest.mark.parametrize("fsync", [False, True])
def test_fsync_sends_every_flush_to_the_disk_and_nothing_else_changes(tmp_path, monkeypatch, fsync):
    """``fsync`` (``track --fsync``, ``live --fsync``): each flush also calls ``os.fsync`` on the
    file; the bytes are the same."""
    import os

    calls: list[int] = []
    real = os.fsync

    def counted(fd: int) -> None:
        calls.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", counted)
    path = tmp_path / f"t-{fsync}.csv"
    with TrajectoryWriter(path, fsync=fsync) as w:  # the header: one flush
        for k in range(3):
            w.write(k, k / 25, "left", "detected", [1.0, 2.0, 3.0], [4.0, 5.0])
            w.flush()
    # header + 3 flushes + the close's (nothing pending: the write is empty, fsync still asked)
    assert len(calls) == (5 if fsync else 0)
    assert len(read_trajectory(path)) == 3
