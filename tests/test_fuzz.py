"""Property-based fuzzing of the parsers that read bytes from outside: the rig parser, the
trajectory reader, the TCP frame decoder and the JPEG check behind it (issue 7, point 3).

test_rig.py, test_formats.py and test_stream.py already hold the first properties (arbitrary
text or bytes give a result or the parser's own error; edited valid rigs; encoded frames split
anywhere come back whole). This file adds what they lack:

* rig: TOML-ish text (real tables, keys and TOML values, so the validator, not only the TOML
  parser, is reached), character mutations of a valid rig, arbitrary bytes through
  ``load_rig``; and for *generated* valid rigs (optional tables too): every required key
  missing in turn is named, every number set to NaN or an infinity is refused naming its key,
  every value replaced by one of another type is refused naming its key;
* trajectories: CSV-shaped fuzz (real headers in any order, nasty cells, BOM, line endings),
  the writer -> reader round trip of any rows (names with commas, quotes, unicode), and a file
  cut at any byte (a crash mid-write) reading as exactly the whole rows before the cut;
* frames: the frames wholly before a corruption (overwrite, insertion, or the connection
  cut) come out unchanged whatever follows; any bytes or mutation of a real JPEG decode to an
  image of the header's size or a reason, never an exception; a frame that declares a huge
  image is refused before it is decoded (it used to allocate gigabytes).

The coverage-guided run of the same targets is ``scripts/fuzz.py`` (atheris); its smoke test is
at the end. Seeds: hypothesis's own database, derandomised in CI by its profile.
"""

from __future__ import annotations

import copy
import csv
import datetime
import io
import math
import resource
import struct
import subprocess
import sys
import tempfile
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lapsight.errors import FormatError, RigError
from lapsight.formats import (
    CORNER_COLUMNS,
    SD_COLUMNS,
    STATUS,
    TRAJECTORY_COLUMNS,
    TrajectoryTable,
    TrajectoryWriter,
    TruncatedFileWarning,
    read_trajectory,
)
from lapsight.rig import Rig, load_rig, parse_rig
from lapsight.sources.protocol import (
    FrameDecoder,
    StreamError,
    decode_jpeg,
    encode_frame,
    encode_jpeg,
    jpeg_size,
)
from tests.test_rig import VALID, _valid_rig_text
from tests.test_stream import LIMIT, frame_st, make_image

ROOT = Path(__file__).resolve().parents[1]
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NAN, INF = float("nan"), float("inf")
# Half a unit in the last written decimal (4 for mm and px, 6 for s), plus binary rounding.
MM_TOL = 0.5e-4 + 1e-9
TIME_TOL = 0.5e-6 + 1e-12


# ============================================================================ rig ===============
def rig_outcome(text: str) -> Rig | str:
    """The Rig, or the RigError's message (checked: one line, naming the file)."""
    try:
        return parse_rig(text)
    except RigError as exc:
        message = str(exc)
        assert "\n" not in message and message.startswith("rig.toml: "), message
        return message


def named(path: tuple) -> str:
    """The key a message names for the value at ``path``: ``instruments[1].marker.color``;
    indices inside arrays of numbers are not part of it (``camera.K``, ``instruments[0].region``
    and then ``[2]`` for a region's point)."""
    text = ""
    for i, key in enumerate(path):
        if isinstance(key, int):
            if path[i - 1] != "instruments":
                break
            text += f"[{key}]"
        else:
            text += f".{key}" if text else key
    return text


def nodes(node, path: tuple = ()):
    """Every (path, value) below ``node``: tables, arrays and scalars."""
    if path:
        yield path, node
    if isinstance(node, dict):
        for key, value in node.items():
            yield from nodes(value, (*path, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from nodes(value, (*path, i))


def set_at(data, path: tuple, value) -> None:
    for key in path[:-1]:
        data = data[key]
    data[path[-1]] = value


def delete_at(data, path: tuple) -> None:
    for key in path[:-1]:
        data = data[key]
    del data[path[-1]]


# Each in its plausible range (docs/formats.md, "Ranges").
_TRACKING = {
    "a_max_px2": st.floats(1, 16384**2),
    "cg_vmax_px": st.floats(1, 16384),
    "reference_width_px": st.floats(1, 16384),
    "workspace_margin_mm": st.floats(1e-3, 1000),
}
_FEEDBACK = {
    "region_delay_s": st.floats(0, 3600),
    "region_margin_mm": st.floats(0, 1000),
    "region_reentry_s": st.floats(0, 3600),
    "speed_limit_mm_s": st.floats(1e-3, 1e4),
    "speed_hysteresis": st.floats(0, 0.99),
    "speed_smoothing_s": st.floats(1e-3, 1e3),
    "out_of_view_delay_s": st.floats(0, 3600),
    "crossing_delay_s": st.floats(0, 3600),
    "idle_speed_mm_s": st.floats(1e-3, 1e4),
}


@st.composite
def rig_dicts(draw) -> dict:
    """A valid rig as plain data (test_rig's generator), sometimes with [tracking] and
    [feedback] tables."""
    data = tomllib.loads(draw(_valid_rig_text()))
    if draw(st.booleans()):
        tracking = {k: draw(_TRACKING[k]) for k in draw(st.sets(st.sampled_from(list(_TRACKING))))}
        if draw(st.booleans()):
            tracking["omega_min_px"] = draw(st.floats(1.0, 100.0))
        if draw(st.booleans()):
            tracking["omega_max_px"] = draw(st.floats(400.0, 1e4))
        if draw(st.booleans()):
            tracking["roi_cover"] = draw(st.booleans())
        if draw(st.booleans()):
            tracking["max_predict_s"] = draw(st.floats(1e-3, 60.0))
        data["tracking"] = tracking
    if draw(st.booleans()):
        keys = draw(st.sets(st.sampled_from(list(_FEEDBACK)), min_size=1))
        data["feedback"] = {k: draw(_FEEDBACK[k]) for k in keys}
    assert isinstance(parse_rig(tomlkit.dumps(data)), Rig)  # the generator makes valid rigs
    return data


def required(data: dict) -> list[tuple]:
    """The paths of every key that must be there, given which optional pairs ``data`` has."""
    paths: list[tuple] = [("camera",), ("pad",), ("instruments",)]
    cam = data["camera"]
    paths += [("camera", k) for k in ("model", "width", "height", "K", "D")]
    paths += [("camera", k) for k in ("rvec", "tvec") if k in cam]
    paths += [
        ("pad", k) for k in ("width_mm", "depth_mm", "hsv_low", "hsv_high") if k in data["pad"]
    ]
    for i, inst in enumerate(data["instruments"]):
        paths += [("instruments", i, k) for k in ("name", "trocar_mm", "marker")]
        marker = inst["marker"]
        keys = ["length_mm", "diameter_mm", "tip_offset_mm"]
        keys += ["color"] if "color" in marker else ["hsv_low", "hsv_high"]
        paths += [("instruments", i, "marker", k) for k in keys]
    return paths


@settings(FAST, max_examples=60)
@given(rig_dicts())
def test_every_required_key_missing_in_turn_is_named(data):
    for path in required(data):
        broken = copy.deepcopy(data)
        delete_at(broken, path)
        message = rig_outcome(tomlkit.dumps(broken))
        assert isinstance(message, str), path
        assert message.startswith(f"rig.toml: {named(path)} is missing: "), (path, message)
        assert ", e.g. " in message


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


@FAST
@given(rig_dicts(), st.data())
def test_nan_and_infinity_are_refused_wherever_they_are_naming_the_key(data, draw):
    numbers = [path for path, value in nodes(data) if _is_number(value)]
    path = draw.draw(st.sampled_from(numbers))
    bad = draw.draw(st.sampled_from([NAN, INF, -INF]))
    set_at(data, path, bad)
    message = rig_outcome(tomlkit.dumps(data))
    assert isinstance(message, str) and message.startswith(f"rig.toml: {named(path)}"), message
    assert " must be " in message


def _kind(value) -> str:
    if isinstance(value, bool):
        return "bool"
    if _is_number(value):
        return "number"
    return {str: "string", list: "array", dict: "table"}.get(type(value), "date")


_OF_KIND = {
    "number": st.sampled_from([0, 7, -3.5, 1e300]),
    "bool": st.booleans(),
    "string": st.sampled_from(["", "7", "fisheye", "blue", "left", "<b>x</b>"]),
    "array": st.sampled_from([[], [7], ["a", "b"], [[1, 2], [3, 4]], [{"x": 1}]]),
    "table": st.sampled_from([{}, {"x": 7}, {"model": "fisheye"}]),
    "date": st.sampled_from([datetime.date(2024, 1, 1), datetime.time(12, 0)]),
}


@FAST
@given(rig_dicts(), st.data())
def test_a_value_of_the_wrong_type_is_refused_wherever_it_is_naming_the_key(data, draw):
    path, value = draw.draw(st.sampled_from(list(nodes(data))))
    kind = draw.draw(st.sampled_from([k for k in _OF_KIND if k != _kind(value)]))
    set_at(data, path, draw.draw(_OF_KIND[kind]))
    message = rig_outcome(tomlkit.dumps(data))
    assert isinstance(message, str), (path, kind)
    assert message.startswith(f"rig.toml: {named(path)}"), (path, kind, message)


# TOML-ish text: the schema's own tables and keys with TOML values, good and bad, so that most
# examples are valid TOML and reach the validation behind the TOML parser.
_TABLES = [
    "[camera]",
    "[pad]",
    "[[instruments]]",
    "[instruments.marker]",
    "[tracking]",
    "[feedback]",
    "[[camera]]",
    "[camera.K]",
    "[instruments]",
    "[zzz]",
]
_KEYS = sorted(
    {
        *VALID["camera"],
        *VALID["pad"],
        *VALID["instruments"][1],
        *VALID["instruments"][1]["marker"],
        "color",
        "region",
        "a_max_px2",
        "omega_min_px",
        "omega_max_px",
        "roi_cover",
        "speed_hysteresis",
        "region_delay_s",
        "Width",
        "k",
        '"my key"',
        "camera.model",
    }
)
_ATOMS = st.sampled_from(
    [
        "0",
        "-1",
        "7",
        "1920",
        "1e999",
        "-1e999",
        "nan",
        "+inf",
        "-inf",
        "0x10",
        "1_000",
        "2.5",
        "-0.0",
        "9223372036854775807",
        "true",
        "false",
        '"fisheye"',
        '"pinhole"',
        '"blue"',
        "'left'",
        '""',
        "2024-01-01",
        "12:00:00",
        "{}",
        "{ a = 1 }",
    ]
)
_VALUES = st.recursive(
    _ATOMS,
    lambda inner: st.lists(inner, max_size=4).map(lambda v: f"[{', '.join(v)}]"),
    max_leaves=10,
)
_JUNK = st.sampled_from(
    ['"unterminated', "[1,", "= 3", "[camera", "key =", "a.b.c = 1", "\x00", "\ufeff"]
)
_LINE = st.one_of(
    st.sampled_from(_TABLES),
    st.tuples(st.sampled_from(_KEYS), _VALUES).map(lambda kv: f"{kv[0]} = {kv[1]}"),
    _JUNK,
    st.just("# a comment"),
    st.just(""),
)
_VALID_LINES = tomlkit.dumps(VALID).splitlines()


@settings(max_examples=300, deadline=None)
@given(st.lists(_LINE, max_size=30))
def test_tomlish_text_gives_a_rig_or_a_rig_error(lines):
    rig_outcome("\n".join(lines))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(_VALID_LINES)), st.booleans(), _LINE), max_size=6))
def test_tomlish_lines_in_a_valid_rig_give_a_rig_or_a_rig_error(edits):
    lines = list(_VALID_LINES)
    for index, replace, line in edits:
        if replace and index < len(lines):
            lines[index] = line
        else:
            lines.insert(index, line)
    rig_outcome("\n".join(lines))


_VALID_TEXT = tomlkit.dumps(VALID)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, len(_VALID_TEXT) - 1),
            st.sampled_from(["delete", "insert", "replace"]),
            st.characters(codec="utf-8") | st.sampled_from(list("[]{}=,.\"'#\n-+e0123456789")),
        ),
        min_size=1,
        max_size=8,
    )
)
def test_character_mutations_of_a_valid_rig_give_a_rig_or_a_rig_error(mutations):
    text = list(_VALID_TEXT)
    for pos, action, ch in mutations:
        pos = min(pos, len(text) - 1)
        if action == "delete" and len(text) > 1:
            del text[pos]
        elif action == "insert":
            text.insert(pos, ch)
        else:
            text[pos] = ch
    rig_outcome("".join(text))


@settings(max_examples=200, deadline=None)
@given(
    st.binary(max_size=300)
    | st.sampled_from([b"\xef\xbb\xbf", b"\xff\xfe", b"\x00" * 8]).map(
        lambda prefix: prefix + _VALID_TEXT.encode()
    )
)
def test_load_rig_of_any_bytes_gives_a_rig_or_a_rig_error(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig.toml"
        path.write_bytes(data)
        try:
            assert isinstance(load_rig(path), Rig)
        except RigError as exc:
            assert "\n" not in str(exc) and str(exc).startswith(str(path))


# ============================================================================ trajectories ======
_REAL_COLUMNS = [*TRAJECTORY_COLUMNS, *CORNER_COLUMNS, *SD_COLUMNS]
_CELLS = st.one_of(
    st.sampled_from(
        [
            "",
            " ",
            "nan",
            "NaN",
            "inf",
            "-inf",
            "1e999",
            "0",
            "-0",
            "12.0",
            "1.5",
            " 3 ",
            "9223372036854775807",
            "9223372036854775808",
            "-9223372036854775809",
            "0x10",
            "1_0",
            *STATUS,
            "left",
            "right",
            '"',
            "a,b",
            "\x00",
            "é",
            "\ufeff",
            "1\x1c",
            "\x1f2",
            "3\x85",
        ]
    ),
    st.text(max_size=8),
    st.floats().map(repr),
    st.integers(-(2**70), 2**70).map(str),
)


@st.composite
def csvish(draw) -> bytes:
    """Bytes shaped like a trajectory: a header of real columns (some dropped, some extra, in
    any order), rows of nasty cells (mostly of the header's width), BOM and line endings."""
    header = draw(
        st.permutations(
            [
                *TRAJECTORY_COLUMNS,
                *draw(st.sampled_from([(), CORNER_COLUMNS, CORNER_COLUMNS[:3], SD_COLUMNS])),
            ]
        )
    )
    header = [c for c in header if draw(st.integers(0, 30)) > 0]  # now and then one is missing
    header += draw(
        st.lists(st.sampled_from(["extra", "X_mm", "", "frame", *_REAL_COLUMNS]), max_size=2)
    )
    rows = []
    for _ in range(draw(st.integers(0, 6))):
        width = len(header) if draw(st.integers(0, 9)) else draw(st.integers(0, len(header) + 2))
        rows.append(draw(st.lists(_CELLS, min_size=width, max_size=width)))
    out = io.StringIO()
    if draw(st.booleans()):
        csv.writer(out, lineterminator="\n").writerows([header, *rows])
        text = out.getvalue()
    else:
        text = "".join(",".join(r) + "\n" for r in [header, *rows])
    text = text.replace("\n", draw(st.sampled_from(["\n", "\r\n", "\r"])))
    if draw(st.booleans()):
        text = text[: draw(st.integers(0, len(text)))]  # cut anywhere
    data = text.encode("utf-8", "surrogatepass")
    return (b"\xef\xbb\xbf" if draw(st.integers(0, 4)) == 0 else b"") + data


def read_or_error(path: Path) -> TrajectoryTable | str:
    """The table, or the FormatError's message; any warning but TruncatedFileWarning fails."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            table = read_trajectory(path)
        except FormatError as exc:
            message = str(exc)
            assert "\n" not in message and message.startswith(f"{path}:"), message
            table = message
    assert all(issubclass(w.category, TruncatedFileWarning) for w in caught), caught
    return table


def check_table(t: TrajectoryTable) -> None:
    n = len(t)
    assert t.frame.dtype == np.int64 and t.frame.shape == (n,)
    assert t.time_s.dtype == np.float64 and np.isfinite(t.time_s).all()
    assert t.xyz_mm.shape == (n, 3) and not np.isinf(t.xyz_mm).any()
    assert t.uv_px.shape == (n, 2) and not np.isinf(t.uv_px).any()
    assert set(t.status.tolist()) <= set(STATUS)
    assert all(name and name == name.strip() for name in t.instrument.tolist())
    if t.corners_px is not None:
        assert t.corners_px.shape == (n, 4, 2)
        assert (np.isnan(t.corners_px[..., 0]) == np.isnan(t.corners_px[..., 1])).all()
    assert all(v.shape == (n,) for v in t.extra.values())


@settings(max_examples=300, deadline=None)
@given(csvish())
def test_trajectory_shaped_bytes_give_a_table_or_a_format_error(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.csv"
        path.write_bytes(data)
        got = read_or_error(path)
    if isinstance(got, TrajectoryTable):
        check_table(got)


@pytest.mark.parametrize("column", ["time_s", "x_mm", "u_px", "c0_u", "c0_v"])
@pytest.mark.parametrize("cell", ["100\x1c", "\x1d7", "1.5\x1e", "\x1f2"])
def test_a_number_with_a_separator_character_is_a_format_error(tmp_path, column, cell):
    """Found by atheris: str.strip() strips \\x1c..\\x1f but float() refuses them, so the
    reader's second look at a bad cell parsed it and let float()'s ValueError escape."""
    header = [*TRAJECTORY_COLUMNS, *CORNER_COLUMNS]
    row = ["0", "0.5", "left", "detected", "1", "2", "3", "4", "5", *["6"] * 8]
    row[header.index(column)] = cell
    path = tmp_path / "t.csv"
    path.write_text(",".join(header) + "\n" + ",".join(row) + "\n")
    message = read_or_error(path)
    assert isinstance(message, str) and f"{path}:2: column {column!r}: " in message


_name = st.text(min_size=1, max_size=10).filter(
    lambda s: s == s.strip() and not {"\n", "\r", "\x00"} & set(s)
)


def test_instrument_names_with_nul_are_refused_by_the_writer_and_the_reader(tmp_path):
    """Found by the round trip below: numpy's str arrays drop trailing NULs, so "\\x00" read
    back as a blank name (which the reader promises never to return)."""
    with TrajectoryWriter(tmp_path / "w.csv") as w, pytest.raises(ValueError, match="NUL"):
        w.write(0, 0.0, "\x00", "detected", [0, 0, 0], [0, 0])
    path = tmp_path / "r.csv"
    path.write_text(",".join(TRAJECTORY_COLUMNS) + "\n0,0,left\x00,lost,,,,,\n")
    message = read_or_error(path)
    assert isinstance(message, str) and "column 'instrument': 'left\\x00' holds a NUL" in message


_coord = st.floats(allow_infinity=False)  # NaN allowed: unknown


@st.composite
def trajectory_rows(draw, corners: bool, uncertainty: bool) -> list[dict]:
    rows = []
    for _ in range(draw(st.integers(0, 12))):
        status = draw(st.sampled_from(STATUS))
        lost = status == "lost"
        row = {
            "frame": draw(st.integers(-(2**63), 2**63 - 1)),
            "time_s": draw(st.floats(allow_nan=False, allow_infinity=False)),
            "instrument": draw(_name),
            "status": status,
            "xyz": [NAN] * 3 if lost else draw(st.lists(_coord, min_size=3, max_size=3)),
            "uv": [NAN] * 2 if lost else draw(st.lists(_coord, min_size=2, max_size=2)),
            "corners": None,
            "sd": None,
        }
        if corners and draw(st.booleans()):
            row["corners"] = draw(st.lists(_coord, min_size=8, max_size=8))
        if uncertainty and draw(st.booleans()):
            row["sd"] = draw(st.lists(_coord, min_size=3, max_size=3))
        rows.append(row)
    return rows


def write_rows(path: Path, rows: list[dict], corners: bool, uncertainty: bool) -> None:
    with TrajectoryWriter(path, corners=corners, uncertainty=uncertainty) as w:
        for r in rows:
            w.write(
                r["frame"],
                r["time_s"],
                r["instrument"],
                r["status"],
                r["xyz"],
                r["uv"],
                None if r["corners"] is None else np.reshape(r["corners"], (4, 2)),
                r["sd"],
            )


def close(read: np.ndarray, wanted, atol: float) -> None:
    np.testing.assert_allclose(read, np.asarray(wanted, dtype=np.float64), rtol=1e-15, atol=atol)


@FAST
@given(st.booleans(), st.booleans(), st.data())
def test_any_written_trajectory_reads_back(corners, uncertainty, data):
    rows = data.draw(trajectory_rows(corners, uncertainty))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trajectory.csv"
        write_rows(path, rows, corners, uncertainty)
        t = read_or_error(path)
    assert isinstance(t, TrajectoryTable), t
    check_table(t)
    assert len(t) == len(rows)
    assert t.frame.tolist() == [r["frame"] for r in rows]
    assert t.instrument.tolist() == [r["instrument"] for r in rows]
    assert t.status.tolist() == [r["status"] for r in rows]
    close(t.time_s, [r["time_s"] for r in rows], TIME_TOL)
    close(t.xyz_mm, np.reshape([r["xyz"] for r in rows], (-1, 3)), MM_TOL)
    close(t.uv_px, np.reshape([r["uv"] for r in rows], (-1, 2)), MM_TOL)
    if corners:
        wanted = np.full((len(rows), 4, 2), NAN)
        for k, r in enumerate(rows):
            if r["corners"] is not None:
                c = np.reshape(r["corners"], (4, 2))
                c[np.isnan(c).any(axis=1)] = NAN  # a corner with one unknown is unknown
                wanted[k] = c
        close(t.corners_px, wanted, MM_TOL)
    else:
        assert t.corners_px is None
    if uncertainty:
        sd = np.stack([t.extra[c].astype(np.float64) for c in SD_COLUMNS], axis=1).reshape(-1, 3)
        wanted_sd = [r["sd"] if r["sd"] is not None else [NAN] * 3 for r in rows]
        close(sd, np.reshape(wanted_sd, (-1, 3)), MM_TOL)
    else:
        assert t.extra == {}


@FAST
@given(st.booleans(), st.data())
def test_a_trajectory_cut_at_any_byte_reads_as_its_whole_rows_before_the_cut(corners, data):
    """A writer killed mid-write (kill -9, power cut) leaves a prefix of its bytes: the reader
    gives exactly the whole rows in it and warns about the partial one."""
    rows = data.draw(trajectory_rows(corners, True))
    with tempfile.TemporaryDirectory() as tmp:
        full_path, cut_path = Path(tmp) / "full.csv", Path(tmp) / "cut.csv"
        write_rows(full_path, rows, corners, True)
        raw = full_path.read_bytes()
        full = read_or_error(full_path)
        cut = data.draw(st.integers(0, len(raw)))
        cut_path.write_bytes(raw[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                part = read_trajectory(cut_path)
            except FormatError as exc:
                part = str(exc)
    header_end = raw.index(b"\n") + 1
    if cut < header_end:  # the header itself is cut: an error, or a header of fewer columns
        assert isinstance(part, str) or len(part) == 0
        return
    assert isinstance(part, TrajectoryTable), part
    k = raw[header_end:cut].count(b"\n")
    partial = cut > 0 and raw[cut - 1 : cut] != b"\n"
    assert len(part) == k
    assert [issubclass(w.category, TruncatedFileWarning) for w in caught] == [True] * partial
    assert part.frame.tolist() == full.frame[:k].tolist()
    assert part.instrument.tolist() == full.instrument[:k].tolist()
    np.testing.assert_array_equal(part.time_s, full.time_s[:k])
    np.testing.assert_array_equal(part.xyz_mm, full.xyz_mm[:k])
    for c in SD_COLUMNS:
        assert part.extra[c].tolist() == full.extra[c][:k].tolist()


# ============================================================================ frames ============
def _decode_all(stream: bytes, cuts: list[int]) -> tuple[list, FrameDecoder, bool]:
    """The frames a decoder gives for ``stream`` fed in pieces at ``cuts`` (up to and with
    those a StreamError carries), the decoder, and whether it raised."""
    dec = FrameDecoder(max_frame_bytes=LIMIT)
    got: list = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        try:
            got += dec.feed(stream[a:b])
        except StreamError as exc:
            return got + list(exc.frames), dec, True
    return got, dec, False


def _as_tuples(frames) -> list[tuple]:
    return [
        (f.jpeg, f.header.capture_time_s, f.header.index, f.header.width, f.header.height)
        for f in frames
    ]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(frame_st, min_size=1, max_size=5),
    st.sampled_from(["overwrite", "insert", "cut"]),
    st.binary(min_size=1, max_size=64),
    st.data(),
)
def test_frames_before_a_corruption_come_out_whole_whatever_follows(frames, how, junk, data):
    packets = [encode_frame(*f) for f in frames]
    ends = list(np.cumsum([len(p) for p in packets]))
    stream = b"".join(packets)
    at = data.draw(st.integers(0, len(stream) - 1))
    if how == "overwrite":
        stream = stream[:at] + junk + stream[at + len(junk) :]
    elif how == "insert":
        stream = stream[:at] + junk + stream[at:]
    else:
        stream = stream[:at]
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    got, dec, _ = _decode_all(stream, cuts)
    before = [tuple(f) for f, end in zip(frames, ends, strict=True) if end <= at]
    assert _as_tuples(got)[: len(before)] == before
    for f in got:
        assert 1 <= len(f.jpeg) == f.header.length <= LIMIT
    assert dec.buffered_bytes <= 28 + LIMIT
    if how == "cut":  # the connection dropped at `at`: nothing invented, the rest is pending
        assert _as_tuples(got) == before
        assert dec.mid_frame == (at not in [0, *ends])


GOOD_JPEG = encode_jpeg(make_image(1), 90)
W, H = 320, 240
_SOF = GOOD_JPEG.index(b"\xff\xc0")


@st.composite
def jpeg_mutants(draw) -> bytes:
    data = bytearray(GOOD_JPEG)
    how = draw(st.sampled_from(["flip", "cut", "splice", "size", "junk", "header"]))
    if how == "flip":
        for pos in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8)):
            data[pos] ^= 1 << draw(st.integers(0, 7))
    elif how == "cut":
        data = data[: draw(st.integers(0, len(data)))] + draw(st.sampled_from([b"", b"\xff\xd9"]))
    elif how == "splice":
        a = draw(st.integers(0, len(data)))
        data = data[:a] + draw(st.binary(max_size=200)) + data[a:]
    elif how == "size":  # the JPEG's own frame header claims another size
        data[_SOF + 5 : _SOF + 9] = struct.pack(
            ">HH", *draw(st.tuples(st.integers(0, 65535), st.integers(0, 65535)))
        )
    elif how == "header":  # only the first segments survive, then the end marker
        data = data[: draw(st.integers(2, _SOF + 20))] + b"\xff\xd9"
    else:
        data = bytearray(draw(st.binary(max_size=300)))
    return bytes(data)


@settings(max_examples=300, deadline=None)
@given(jpeg_mutants())
def test_any_jpeg_bytes_decode_to_an_image_of_the_header_size_or_a_reason(jpeg):
    image, error = decode_jpeg(jpeg, W, H)
    assert (image is None) != (error is None)
    if image is not None:
        assert image.shape == (H, W, 3) and image.dtype == np.uint8
    else:
        assert isinstance(error, str) and error and "\n" not in error
    if error is not None and error.startswith(("not a JPEG", "truncated JPEG")):
        return  # refused before its frame header is read
    declared = jpeg_size(jpeg)
    if declared is not None and 0 in declared:
        assert image is None and "corrupt JPEG" in error
    elif declared is not None and declared != (W, H):
        assert image is None and f"is {declared[0]}x{declared[1]}" in error


@pytest.mark.parametrize("size", [(30000, 30000), (65535, 65535), (8193, 8193)])
def test_a_frame_claiming_a_huge_image_is_refused_before_it_is_decoded(size):
    """2 KB that declare a 30000 x 30000 image: OpenCV would allocate 2.7 GB and fill it (5 GB
    peak, 16 s here) before the size check; the frame header is read first instead."""
    bomb = bytearray(GOOD_JPEG)
    bomb[_SOF + 5 : _SOF + 9] = struct.pack(">HH", size[1], size[0])
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    image, error = decode_jpeg(bytes(bomb), W, H)
    assert image is None and f"is {size[0]}x{size[1]} but its header says 320x240" in error
    image, error = decode_jpeg(bytes(bomb), *size)  # a header that agrees: over the limit
    assert image is None and "over the limit" in error
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mib < 200


def test_jpeg_size_reads_the_frame_header():
    assert jpeg_size(GOOD_JPEG) == (W, H)
    assert jpeg_size(encode_jpeg(make_image(2, 17, 5))) == (17, 5)
    assert jpeg_size(b"\xff\xd8\xff\xd9") is None
    assert jpeg_size(b"\xff\xd8\xff\xda\x00\x02") is None  # image data before a frame header
    assert jpeg_size(GOOD_JPEG[: _SOF + 6]) is None  # cut inside the frame header


# ============================================================================ scripts/fuzz.py ===
@pytest.mark.parametrize(
    "runs", [pytest.param(50, id="ci-sized"), pytest.param(200, id="200", marks=pytest.mark.slow)]
)
def test_the_fuzz_script_runs_every_target(tmp_path, runs):
    """The coverage-guided script's smoke test: every target, ``runs`` inputs each (50 in the
    default suite, 200 with ``-m slow``), with hypothesis as the engine (atheris is an
    optional extra)."""
    out = tmp_path / "fuzz.json"
    command = [sys.executable, str(ROOT / "scripts" / "fuzz.py"), "--engine", "hypothesis"]
    command += ["--runs", str(runs), "--json", str(out), "--crashes", str(tmp_path / "crashes")]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    import json

    report = json.loads(out.read_text())
    assert {t["target"] for t in report["targets"]} == {
        "frame-decoder",
        "rig-parser",
        "trajectory-reader",
        "jpeg-decoder",
    }
    for t in report["targets"]:
        assert t["runs"] >= runs and t["crashes"] == 0, t
    crashes = tmp_path / "crashes"
    assert not crashes.exists() or not any(crashes.iterdir())  # no crashing input was saved
    assert math.isfinite(report["seconds"])
