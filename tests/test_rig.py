"""Tests of lapsight.rig: parsing, validation messages, writing and the round trip."""

import copy
import dataclasses
import datetime
import math
import os

import pytest
import tomlkit
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lapsight.colors import PAD_PRESET, PRESETS
from lapsight.errors import OutputError, RigError
from lapsight.rig import (
    CameraConfig,
    InstrumentConfig,
    MarkerConfig,
    PadConfig,
    Rig,
    default_region,
    load_rig,
    parse_rig,
    rig_to_toml,
    save_rig,
)

# A valid rig with every feature: a pose, a pad colour, one instrument with a preset colour and
# an explicit region, one with a wrapping HSV range and the default region.
VALID: dict = {
    "camera": {
        "model": "fisheye",
        "width": 1920,
        "height": 1080,
        "K": [[900.0, 0.0, 960.0], [0.0, 900.0, 540.0], [0.0, 0.0, 1.0]],
        "D": [0.02, -0.01, 0.003, -0.0005],
        "rvec": [3.1, 0.0, 0.0],
        "tvec": [0.0, 0.0, 250.0],
    },
    "pad": {
        "width_mm": 160,
        "depth_mm": 120,
        "hsv_low": [140, 30, 90],
        "hsv_high": [179, 190, 255],
    },
    "instruments": [
        {
            "name": "left",
            "trocar_mm": [-120.0, -130.0, 170.0],
            "region": [[-80, -60], [0, -60], [0, 60], [-80, 60]],
            "marker": {"color": "blue", "length_mm": 20, "diameter_mm": 5, "tip_offset_mm": 15},
        },
        {
            "name": "right",
            "trocar_mm": [120.0, -130.0, 170.0],
            "marker": {
                "hsv_low": [170, 120, 60],
                "hsv_high": [8, 255, 255],
                "length_mm": 25.5,
                "diameter_mm": 5,
                "tip_offset_mm": 0,
            },
        },
    ],
}

DELETE = object()


def _keys(path: str) -> list:
    """'instruments.1.marker.length_mm' -> ['instruments', 1, 'marker', 'length_mm']."""
    return [int(k) if k.isdigit() else k for k in path.split(".")]


def edited(changes: dict[str, object] | None = None) -> dict:
    """A deep copy of VALID with values set (or removed, with DELETE) at dotted paths."""
    data = copy.deepcopy(VALID)
    for path, value in (changes or {}).items():
        *parents, last = _keys(path)
        node = data
        for k in parents:
            node = node[k]
        if value is DELETE:
            del node[last]
        else:
            node[last] = value
    return data


def toml_text(data: dict) -> str:
    return tomlkit.dumps(data)


def parse_error(text: str) -> str:
    with pytest.raises(RigError) as info:
        parse_rig(text)
    message = str(info.value)
    assert "\n" not in message, message  # one line, always
    assert info.value.exit_code == 2
    return message


# ---------------------------------------------------------------------------------------------
# Valid rigs
# ---------------------------------------------------------------------------------------------


def test_valid_rig_parses_to_the_expected_values():
    rig = parse_rig(toml_text(VALID))
    assert rig.source == "rig.toml"
    assert rig.camera == CameraConfig(
        model="fisheye",
        width=1920,
        height=1080,
        K=((900.0, 0.0, 960.0), (0.0, 900.0, 540.0), (0.0, 0.0, 1.0)),
        D=(0.02, -0.01, 0.003, -0.0005),
        rvec=(3.1, 0.0, 0.0),
        tvec=(0.0, 0.0, 250.0),
    )
    assert rig.camera.has_pose
    assert rig.pad == PadConfig(160.0, 120.0, (140, 30, 90), (179, 190, 255))
    left, right = rig.instruments
    assert left == InstrumentConfig(
        name="left",
        trocar_mm=(-120.0, -130.0, 170.0),
        marker=MarkerConfig(
            hsv_low=PRESETS["blue"][0],
            hsv_high=PRESETS["blue"][1],
            length_mm=20.0,
            diameter_mm=5.0,
            tip_offset_mm=15.0,
            color="blue",
        ),
        region=((-80.0, -60.0), (0.0, -60.0), (0.0, 60.0), (-80.0, 60.0)),
        region_is_default=False,
    )
    assert right.marker == MarkerConfig((170, 120, 60), (8, 255, 255), 25.5, 5.0, 0.0, None)
    # The default region: the right half of the 160 x 120 pad, counter-clockwise.
    assert right.region == ((0.0, -60.0), (80.0, -60.0), (80.0, 60.0), (0.0, 60.0))
    assert right.region_is_default
    assert rig.instrument("right") is right
    hash(rig)  # all tuples: hashable


def test_values_have_plain_python_types():
    rig = parse_rig(toml_text(VALID))
    assert all(type(v) is float for row in rig.camera.K for v in row)
    assert type(rig.pad.width_mm) is float  # written as an integer in the file
    assert type(rig.camera.width) is int
    assert all(type(v) is int for v in rig.instruments[1].marker.hsv_low)


def test_minimal_rig_without_optional_keys():
    data = edited(
        {
            "camera.rvec": DELETE,
            "camera.tvec": DELETE,
            "pad.hsv_low": DELETE,
            "pad.hsv_high": DELETE,
            "instruments.0.region": DELETE,
        }
    )
    del data["instruments"][1]
    rig = parse_rig(toml_text(data))
    assert not rig.camera.has_pose
    assert rig.camera.rvec is None and rig.camera.tvec is None
    assert rig.pad.hsv_low is None and rig.pad.hsv_range == PAD_PRESET
    (left,) = rig.instruments
    assert left.region_is_default
    assert left.region == ((-80.0, -60.0), (0.0, -60.0), (0.0, 60.0), (-80.0, 60.0))


def test_pinhole_model_takes_five_coefficients():
    rig = parse_rig(toml_text(edited({"camera.model": "pinhole", "camera.D": [0.1, 0, 0, 0, 0]})))
    assert rig.camera.model == "pinhole"
    assert rig.camera.D == (0.1, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("trocar_x", "expected"),
    [
        (-120.0, ((-80.0, -60.0), (0.0, -60.0), (0.0, 60.0), (-80.0, 60.0))),
        (0.0, ((0.0, -60.0), (80.0, -60.0), (80.0, 60.0), (0.0, 60.0))),
        (5.0, ((0.0, -60.0), (80.0, -60.0), (80.0, 60.0), (0.0, 60.0))),
    ],
)
def test_default_region_is_the_instruments_half_of_the_pad(trocar_x, expected):
    region = default_region(PadConfig(160.0, 120.0), trocar_x)
    assert region == expected
    area = sum(
        x0 * y1 - x1 * y0
        for (x0, y0), (x1, y1) in zip(region, region[1:] + region[:1], strict=True)
    )
    assert area > 0  # counter-clockwise


def test_unknown_instrument_names_the_known_ones():
    rig = parse_rig(toml_text(VALID))
    with pytest.raises(RigError, match=r"^rig.toml: no instrument named 'middle'.*'left', 'right'"):
        rig.instrument("middle")


def test_windows_line_endings_and_comments_are_fine():
    text = "# a comment\r\n" + toml_text(VALID).replace("\n", "\r\n")
    assert parse_rig(text) == parse_rig(toml_text(VALID))


# ---------------------------------------------------------------------------------------------
# Writing and the round trip
# ---------------------------------------------------------------------------------------------


def test_round_trip():
    rig = parse_rig(toml_text(VALID))
    text = rig_to_toml(rig)
    assert parse_rig(text) == rig
    assert rig_to_toml(parse_rig(text)) == text  # stable


def test_written_file_is_readable():
    text = rig_to_toml(parse_rig(toml_text(VALID)))
    assert text.startswith("# lapsight rig")
    assert (
        "K = [\n    [900.0, 0.0, 960.0],\n    [0.0, 900.0, 540.0],\n    [0.0, 0.0, 1.0],\n]" in text
    )
    assert 'color = "blue"' in text
    assert "hsv_low = [170, 120, 60]" in text  # the marker without a preset name
    assert "region = [[-80.0, -60.0], [0.0, -60.0], [0.0, 60.0], [-80.0, 60.0]]" in text
    # The default region is shown, as a comment, so it keeps following the pad.
    assert "# region = [[0.0, -60.0], [80.0, -60.0], [80.0, 60.0], [0.0, 60.0]]" in text
    assert all(len(line) <= 100 for line in text.splitlines())


def test_rvec_tvec_only_written_when_present():
    data = edited({"camera.rvec": DELETE, "camera.tvec": DELETE})
    text = rig_to_toml(parse_rig(toml_text(data)))
    assert "rvec" not in text and "tvec" not in text


def test_floats_round_trip_exactly():
    data = edited(
        {
            # Digits that need every bit, a subnormal, the ends of the plausible ranges.
            "camera.D": [0.1 + 0.2, 1e-300, -99.99999999999999, 5e-324],
            "camera.rvec": [math.pi, -0.0, 1 / 3],
            "instruments.0.trocar_mm": [-120.00000000000001, 2.5e-7, 4999.999999999999],
        }
    )
    rig = parse_rig(toml_text(data))
    assert parse_rig(rig_to_toml(rig)) == rig
    assert math.copysign(1.0, parse_rig(rig_to_toml(rig)).camera.rvec[1]) == -1.0


def test_marker_with_a_preset_name_but_other_values_is_written_as_hsv():
    rig = parse_rig(toml_text(VALID))
    left = rig.instruments[0]
    odd = dataclasses.replace(left.marker, hsv_low=(100, 80, 40))
    rig2 = dataclasses.replace(
        rig, instruments=(dataclasses.replace(left, marker=odd), rig.instruments[1])
    )
    back = parse_rig(rig_to_toml(rig2))
    assert back.instruments[0].marker.hsv_low == (100, 80, 40)
    assert back.instruments[0].marker.color is None


def test_rig_to_toml_refuses_an_invalid_rig():
    rig = parse_rig(toml_text(VALID))
    bad = dataclasses.replace(rig, camera=dataclasses.replace(rig.camera, width=-5))
    with pytest.raises(RigError, match=r"^rig.toml: camera.width must be"):
        rig_to_toml(bad)


def test_save_and_load(tmp_path):
    rig = parse_rig(toml_text(VALID))
    path = tmp_path / "rig.toml"
    save_rig(rig, path)
    loaded = load_rig(path)
    assert loaded.source == str(path)
    assert loaded == dataclasses.replace(rig, source=str(path))
    assert os.listdir(tmp_path) == ["rig.toml"]  # no temporary file left behind
    # Overwriting keeps the file's permissions.
    os.chmod(path, 0o600)
    save_rig(rig, str(path))
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_rig(str(path)) == loaded


def test_load_accepts_a_byte_order_mark(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_bytes(b"\xef\xbb\xbf" + toml_text(VALID).encode())
    assert load_rig(path) == dataclasses.replace(parse_rig(toml_text(VALID)), source=str(path))


@pytest.mark.parametrize("where", ["missing-folder", "a-directory"])
def test_save_to_an_unwritable_path(tmp_path, where):
    rig = parse_rig(toml_text(VALID))
    if where == "missing-folder":
        path = tmp_path / "no" / "such" / "rig.toml"
    else:
        path = tmp_path / "adir"
        path.mkdir()
    with pytest.raises(OutputError) as info:
        save_rig(rig, path)
    assert str(info.value).startswith(f"{path}: cannot write the rig file (")
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == (
        [] if where == "missing-folder" else ["adir"]
    )


# ---------------------------------------------------------------------------------------------
# Missing keys
# ---------------------------------------------------------------------------------------------

REQUIRED = [
    ("camera", "camera"),
    ("camera.model", "camera.model"),
    ("camera.width", "camera.width"),
    ("camera.height", "camera.height"),
    ("camera.K", "camera.K"),
    ("camera.D", "camera.D"),
    ("pad", "pad"),
    ("pad.width_mm", "pad.width_mm"),
    ("pad.depth_mm", "pad.depth_mm"),
    ("instruments", "instruments"),
    ("instruments.0.name", "instruments[0].name"),
    ("instruments.0.trocar_mm", "instruments[0].trocar_mm"),
    ("instruments.0.marker", "instruments[0].marker"),
    ("instruments.0.marker.color", "instruments[0].marker.color"),
    ("instruments.0.marker.length_mm", "instruments[0].marker.length_mm"),
    ("instruments.0.marker.diameter_mm", "instruments[0].marker.diameter_mm"),
    ("instruments.0.marker.tip_offset_mm", "instruments[0].marker.tip_offset_mm"),
    ("instruments.1.name", "instruments[1].name"),
    ("instruments.1.marker.length_mm", "instruments[1].marker.length_mm"),
    # Keys that are optional alone but come in pairs.
    ("instruments.1.marker.hsv_low", "instruments[1].marker.hsv_low"),
    ("instruments.1.marker.hsv_high", "instruments[1].marker.hsv_high"),
    ("camera.rvec", "camera.rvec"),
    ("camera.tvec", "camera.tvec"),
    ("pad.hsv_low", "pad.hsv_low"),
    ("pad.hsv_high", "pad.hsv_high"),
]


@pytest.mark.parametrize(("path", "key"), REQUIRED, ids=[k for _, k in REQUIRED])
def test_missing_key(path, key):
    message = parse_error(toml_text(edited({path: DELETE})))
    assert message.startswith(f"rig.toml: {key} is missing: ")
    assert ", e.g. " in message


def test_missing_width_message_in_full():
    message = parse_error(toml_text(edited({"camera.width": DELETE})))
    assert message == (
        "rig.toml: camera.width is missing: the camera image width in pixels, e.g. width = 1920"
    )


def test_missing_d_example_fits_the_model():
    message = parse_error(toml_text(edited({"camera.model": "pinhole", "camera.D": DELETE})))
    assert message.endswith("e.g. D = [0.0, 0.0, 0.0, 0.0, 0.0]")


# ---------------------------------------------------------------------------------------------
# Malformed values
# ---------------------------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")
K_GOOD = VALID["camera"]["K"]

MALFORMED = [
    # camera
    ("camera", "fisheye", "camera must be a table ([camera])"),
    ("camera.model", "fish", 'camera.model must be "fisheye" or "pinhole", got \'fish\''),
    ("camera.model", 1, 'camera.model must be "fisheye" or "pinhole", got 1'),
    ("camera.width", "1920", "camera.width must be a positive whole number of pixels, got '1920'"),
    ("camera.width", 1920.0, "camera.width must be a positive whole number of pixels, got 1920.0"),
    ("camera.width", True, "camera.width must be a positive whole number of pixels, got True"),
    ("camera.width", 0, "camera.width must be a positive whole number of pixels, got 0"),
    ("camera.height", -1080, "camera.height must be a positive whole number of pixels, got -1080"),
    ("camera.K", [[1, 0, 1], [0, 1, 1]], "camera.K must be 3 rows of 3 finite numbers"),
    ("camera.K", "eye", "camera.K must be 3 rows of 3 finite numbers"),
    (
        "camera.K",
        [[900, 0], [0, 900, 540], [0, 0, 1]],
        "camera.K must be 3 rows of 3 finite numbers",
    ),
    ("camera.K", [[NAN, 0, 960], K_GOOD[1], K_GOOD[2]], "camera.K must be 3 rows of 3 finite"),
    ("camera.K", [[INF, 0, 960], K_GOOD[1], K_GOOD[2]], "camera.K must be 3 rows of 3 finite"),
    ("camera.K", [["900", 0, 960], K_GOOD[1], K_GOOD[2]], "camera.K must be 3 rows of 3 finite"),
    ("camera.K", [[True, 0, 960], K_GOOD[1], K_GOOD[2]], "camera.K must be 3 rows of 3 finite"),
    (
        "camera.K",
        [[-900, 0, 960], K_GOOD[1], K_GOOD[2]],
        "camera.K must be a camera matrix with pos",
    ),
    ("camera.K", [K_GOOD[0], [0, 0, 540], K_GOOD[2]], "camera.K must be a camera matrix with pos"),
    (
        "camera.K",
        [K_GOOD[0], [1, 900, 540], K_GOOD[2]],
        "camera.K must be a camera matrix with K[1]",
    ),
    ("camera.K", [K_GOOD[0], K_GOOD[1], [0, 0, 2]], "camera.K must be a camera matrix whose last"),
    (
        "camera.K",
        [K_GOOD[0], K_GOOD[1], [0.1, 0, 1]],
        "camera.K must be a camera matrix whose last",
    ),
    (
        "camera.K",
        [[900, 0, 2000], K_GOOD[1], K_GOOD[2]],
        "camera.K must be a camera matrix whose pr",
    ),
    ("camera.K", [K_GOOD[0], [0, 900, -1], K_GOOD[2]], "camera.K must be a camera matrix whose pr"),
    ("camera.D", [0.1, 0, 0, 0, 0], "camera.D must be 4 finite numbers (k1 k2 k3 k4) for model = "),
    ("camera.D", [0.1, 0, 0], "camera.D must be 4 finite numbers"),
    ("camera.D", [0.1, NAN, 0, 0], "camera.D must be 4 finite numbers"),
    ("camera.D", [0.1, -INF, 0, 0], "camera.D must be 4 finite numbers"),
    ("camera.D", 0.1, "camera.D must be 4 finite numbers"),
    ("camera.rvec", [3.1, 0.0], "camera.rvec must be 3 finite numbers"),
    ("camera.rvec", [3.1, 0.0, NAN], "camera.rvec must be 3 finite numbers"),
    ("camera.tvec", [0, 0, -250], "camera.tvec must be a translation with z > 0"),
    ("camera.tvec", [0, 0, 0], "camera.tvec must be a translation with z > 0"),
    ("camera.tvec", [0, 0, "far"], "camera.tvec must be 3 finite numbers in millimetres"),
    # pad
    ("pad.width_mm", -160, "pad.width_mm must be a positive number of millimetres, got -160"),
    ("pad.width_mm", 0, "pad.width_mm must be a positive number of millimetres, got 0"),
    ("pad.width_mm", NAN, "pad.width_mm must be a positive number of millimetres, got nan"),
    ("pad.depth_mm", INF, "pad.depth_mm must be a positive number of millimetres, got inf"),
    ("pad.depth_mm", "120", "pad.depth_mm must be a positive number of millimetres, got '120'"),
    ("pad.depth_mm", True, "pad.depth_mm must be a positive number of millimetres, got True"),
    ("pad.depth_mm", 10**400, "pad.depth_mm must be a positive number of millimetres, got 1000"),
    ("pad.depth_mm", datetime.date(2024, 1, 1), "pad.depth_mm must be a positive number of milli"),
    ("pad.hsv_low", [180, 30, 90], "pad.hsv_low must be an [H, S, V] triple of whole numbers"),
    ("pad.hsv_low", [140.0, 30, 90], "pad.hsv_low must be an [H, S, V] triple of whole numbers"),
    ("pad.hsv_low", [140, -1, 90], "pad.hsv_low must be an [H, S, V] triple of whole numbers"),
    ("pad.hsv_high", [179, 256, 255], "pad.hsv_high must be an [H, S, V] triple of whole numbers"),
    ("pad.hsv_high", [179, 190], "pad.hsv_high must be an [H, S, V] triple of whole numbers"),
    ("pad.hsv_low", [140, 200, 90], "pad.hsv_low must be no greater than hsv_high = [179, 190, 2"),
    # instruments
    ("instruments", [], "instruments must be one or two [[instruments]] tables, got 0"),
    ("instruments", "left", "instruments must be one or two [[instruments]] tables, got 'left'"),
    ("instruments", {"name": "left"}, "instruments must be one or two [[instruments]] tables"),
    ("instruments.1", 3, "instruments[1] must be a table ([[instruments]]), got 3"),
    ("instruments.1.name", "left", "instruments[1].name must be unique (instruments[0] has the"),
    ("instruments.0.name", "", "instruments[0].name must be a non-empty string"),
    ("instruments.0.name", "  ", "instruments[0].name must be a non-empty string"),
    ("instruments.0.name", "le\nft", "instruments[0].name must be a non-empty string"),
    ("instruments.0.name", 7, "instruments[0].name must be a non-empty string"),
    ("instruments.0.trocar_mm", [-120, -130], "instruments[0].trocar_mm must be 3 finite numbers"),
    ("instruments.0.trocar_mm", [NAN, -130, 170], "instruments[0].trocar_mm must be 3 finite num"),
    ("instruments.0.trocar_mm", [-120, -130, -1], "instruments[0].trocar_mm must be a point above"),
    ("instruments.0.trocar_mm", [-120, -130, 0], "instruments[0].trocar_mm must be a point above"),
    ("instruments.0.region", [[0, 0], [1, 1], [2, 2]], "instruments[0].region must be a polygon"),
    ("instruments.0.region", [[0, 0], [1, 0], [1, 0]], "instruments[0].region must be a polygon"),
    (
        "instruments.0.region",
        [[0, 0], [1, 0]],
        "instruments[0].region must be a list of at least 3",
    ),
    ("instruments.0.region", "left half", "instruments[0].region must be a list of at least 3"),
    (
        "instruments.0.region",
        [[0, 0], [1, "a"], [0, 1]],
        "instruments[0].region[1] must be an [x, y]",
    ),
    (
        "instruments.0.region",
        [[0, 0], [1, 0], [0, 1, 2]],
        "instruments[0].region[2] must be an [x, y]",
    ),
    (
        "instruments.0.region",
        [[0, 0], [1, 0], [INF, 1]],
        "instruments[0].region[2] must be an [x, y]",
    ),
    (
        "instruments.0.region",
        [[0, 0], [1e200, 0], [0, 1e200]],
        "instruments[0].region must be a po",
    ),
    # markers
    (
        "instruments.0.marker",
        "blue",
        "instruments[0].marker must be a table ([instruments.marker])",
    ),
    (
        "instruments.0.marker.color",
        "pink",
        "instruments[0].marker.color must be one of blue, green, ",
    ),
    (
        "instruments.0.marker.color",
        "Blue",
        "instruments[0].marker.color must be one of blue, green, ",
    ),
    ("instruments.0.marker.color", 3, "instruments[0].marker.color must be one of blue, green, "),
    ("instruments.0.marker.hsv_low", [1, 2, 3], "instruments[0].marker must have either color or "),
    (
        "instruments.1.marker.hsv_low",
        [180, 0, 0],
        "instruments[1].marker.hsv_low must be an [H, S,",
    ),
    (
        "instruments.1.marker.hsv_high",
        [8, 255, 256],
        "instruments[1].marker.hsv_high must be an [H,",
    ),
    (
        "instruments.1.marker.hsv_high",
        [8, 100, 255],
        "instruments[1].marker.hsv_low must be no grea",
    ),
    (
        "instruments.1.marker.length_mm",
        -3,
        "instruments[1].marker.length_mm must be a positive num",
    ),
    ("instruments.1.marker.length_mm", 0.0, "instruments[1].marker.length_mm must be a positive n"),
    ("instruments.1.marker.length_mm", NAN, "instruments[1].marker.length_mm must be a positive n"),
    ("instruments.0.marker.diameter_mm", 0, "instruments[0].marker.diameter_mm must be a positive"),
    (
        "instruments.0.marker.diameter_mm",
        INF,
        "instruments[0].marker.diameter_mm must be a positiv",
    ),
    (
        "instruments.0.marker.tip_offset_mm",
        -1,
        "instruments[0].marker.tip_offset_mm must be a numb",
    ),
    (
        "instruments.0.marker.tip_offset_mm",
        NAN,
        "instruments[0].marker.tip_offset_mm must be a num",
    ),
    (
        "instruments.0.marker.tip_offset_mm",
        [1],
        "instruments[0].marker.tip_offset_mm must be a num",
    ),
    # unknown keys
    ("camra", {"model": "fisheye"}, "camra is not a known key (did you mean camera?)"),
    (
        "instruments.0.marker.lenght_mm",
        20,
        "instruments[0].marker.lenght_mm is not a known key (di",
    ),
    (
        "camera.zzz",
        1,
        "camera.zzz is not a known key (known keys: model, width, height, K, D, rvec",
    ),
    ("camera.k", [1], "camera.k is not a known key (did you mean K?)"),
    ("pad.hsv_lo", [1, 2, 3], "pad.hsv_lo is not a known key (did you mean hsv_low?)"),
    ("instruments.1.trocar", [1, 2, 3], "instruments[1].trocar is not a known key (did you mean "),
    ("camera.my key", 1, 'camera."my key" is not a known key'),
]


@pytest.mark.parametrize(
    ("path", "value", "start"), MALFORMED, ids=[f"{p}={v!r}"[:60] for p, v, _ in MALFORMED]
)
def test_malformed(path, value, start):
    message = parse_error(toml_text(edited({path: value})))
    assert message.startswith(f"rig.toml: {start}"), message


def test_spec_example_message_in_full():
    message = parse_error(toml_text(edited({"instruments.1.marker.length_mm": -3})))
    assert message == (
        "rig.toml: instruments[1].marker.length_mm must be a positive number of millimetres, got -3"
    )


def test_typo_message_in_full():
    data = edited({"instruments.0.marker.lenght_mm": 20, "instruments.0.marker.length_mm": DELETE})
    assert parse_error(toml_text(data)) == (
        "rig.toml: instruments[0].marker.lenght_mm is not a known key (did you mean length_mm?)"
    )


def test_three_instruments():
    data = edited()
    data["instruments"].append({**copy.deepcopy(data["instruments"][1]), "name": "third"})
    message = parse_error(toml_text(data))
    assert message == "rig.toml: instruments must be one or two [[instruments]] tables, got 3"


def test_both_color_and_hsv_names_what_was_given():
    data = edited(
        {"instruments.0.marker.hsv_low": [1, 2, 3], "instruments.0.marker.hsv_high": [4, 5, 6]}
    )
    message = parse_error(toml_text(data))
    assert message == (
        "rig.toml: instruments[0].marker must have either color or hsv_low + hsv_high, not both, "
        "got color = 'blue' and hsv_low + hsv_high"
    )


def test_d_length_depends_on_the_model():
    message = parse_error(toml_text(edited({"camera.model": "pinhole"})))
    assert message.startswith(
        "rig.toml: camera.D must be 5 finite numbers (k1 k2 p1 p2 k3) for model = 'pinhole', got ["
    )


def test_long_values_are_shortened():
    message = parse_error(toml_text(edited({"camera.D": list(range(200))})))
    assert len(message) < 250
    assert message.endswith("...")


@pytest.mark.parametrize(
    ("text", "start"),
    [
        ("[camera\nmodel = 1", "rig.toml: not valid TOML: "),
        ("camera = ", "rig.toml: not valid TOML: "),
        ('[camera]\nmodel = "fisheye"\nmodel = "pinhole"', "rig.toml: not valid TOML: "),
        ("a = " + "[" * 5000 + "]" * 5000, "rig.toml: not valid TOML: "),
        ("", "rig.toml: camera is missing: "),
        ("# only a comment\n", "rig.toml: camera is missing: "),
        (
            "title = 'x'",
            "rig.toml: title is not a known key "
            "(known keys: camera, pad, instruments, tracking, feedback, station)",
        ),
        (toml_text(VALID).replace("width = 1920", "width = nan"), "rig.toml: camera.width must be"),
        (toml_text(VALID).replace("width_mm = 160", "width_mm = -inf"), "rig.toml: pad.width_mm"),
        (toml_text(VALID).replace("width_mm = 160", "width_mm = 1e999"), "rig.toml: pad.width_mm"),
    ],
)
def test_malformed_text(text, start):
    assert parse_error(text).startswith(start)


def test_source_names_the_file_in_messages():
    with pytest.raises(RigError, match=r"^boxes/rig2\.toml: camera is missing"):
        parse_rig("", source="boxes/rig2.toml")


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(RigError) as info:
        load_rig(path)
    assert str(info.value) == (
        f"{path}: cannot read the rig file (No such file or directory); pass --rig with the path "
        "of an existing rig, or make one with 'lapsight synth'"
    )


def test_a_directory_is_not_a_rig_file(tmp_path):
    with pytest.raises(RigError, match=r"cannot read the rig file \(Is a directory\)"):
        load_rig(str(tmp_path))


def test_a_binary_file_is_not_toml(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(RigError, match=r"^.*rig\.toml: not valid TOML: the file is not UTF-8"):
        load_rig(path)


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------


def _rig_or_rig_error(text: str) -> None:
    try:
        rig = parse_rig(text)
    except RigError as exc:
        assert "\n" not in str(exc)
        assert str(exc).startswith("rig.toml: ")
    else:
        assert isinstance(rig, Rig)


@settings(max_examples=300)
@given(st.text())
def test_arbitrary_text_gives_a_rig_or_a_rig_error(text):
    _rig_or_rig_error(text)


_LINES = toml_text(VALID).splitlines()


@settings(max_examples=300)
@given(
    st.integers(0, len(_LINES) - 1),
    st.sampled_from(["delete", "replace", "insert"]),
    st.text(max_size=30),
)
def test_edited_valid_text_gives_a_rig_or_a_rig_error(index, action, line):
    lines = list(_LINES)
    if action == "delete":
        del lines[index]
    elif action == "replace":
        lines[index] = line
    else:
        lines.insert(index, line)
    _rig_or_rig_error("\n".join(lines))


_SCALARS = (
    st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats()
    | st.booleans()
    | st.text(max_size=10)
    | st.dates()
    | st.sampled_from(list(PRESETS))
)
_VALUES = st.recursive(
    _SCALARS,
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=12,
)
_PATHS = sorted(
    {
        ".".join(str(k) for k in p)
        for p in [
            *[_keys(path) for path, _ in REQUIRED],
            *[_keys(path) for path, _, _ in MALFORMED],
            ["instruments", 0, "region"],
            ["instruments", 1, "region"],
            ["instruments", 0, "marker", "hsv_high"],
        ]
    }
)


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(_PATHS), _VALUES | st.just(DELETE), min_size=1, max_size=3))
def test_random_values_give_a_rig_or_a_rig_error(changes):
    try:
        data = edited(changes)
        text = toml_text(data)
    except (KeyError, IndexError, TypeError, ValueError, tomlkit.exceptions.TOMLKitError):
        assume(False)  # the change does not apply to this structure, or tomlkit cannot write it
        return
    _rig_or_rig_error(text)


# Numbers anywhere in their plausible ranges (docs/formats.md, "Ranges").
_position = st.floats(-5000, 5000)
_length = st.floats(0.1, 1000)
_focal = st.floats(1, 1e6)
_name = st.text(min_size=1, max_size=12).filter(
    lambda s: s.strip() and not any(ord(c) < 32 or 0x7F <= ord(c) < 0xA0 for c in s)
)


@st.composite
def _valid_rig_text(draw) -> str:
    model = draw(st.sampled_from(["fisheye", "pinhole"]))
    width, height = draw(st.integers(1, 16384)), draw(st.integers(1, 16384))
    fx = draw(_focal)
    camera = {
        "model": model,
        "width": width,
        "height": height,
        "K": [
            [fx, draw(st.floats(-fx, fx)), draw(st.floats(0, width - 1))],
            [0.0, draw(_focal), draw(st.floats(0, height - 1))],
            [0, 0, 1],
        ],
        "D": draw(
            st.lists(
                st.floats(-100, 100),
                min_size=4 if model == "fisheye" else 5,
                max_size=5 if model == "pinhole" else 4,
            )
        ),
    }
    if draw(st.booleans()):
        camera["rvec"] = draw(
            st.lists(st.floats(-2 * math.pi, 2 * math.pi), min_size=3, max_size=3)
        )
        camera["tvec"] = [draw(_position), draw(_position), draw(st.floats(1e-3, 5000))]
    pad = {"width_mm": draw(_length), "depth_mm": draw(_length)}
    # S and V of the low end below those of the high end; hue free (plain or wrapping).
    low = st.lists(st.integers(0, 127), min_size=2, max_size=2)
    high = st.lists(st.integers(128, 255), min_size=2, max_size=2)
    hue = st.integers(0, 179)
    if draw(st.booleans()):
        pad["hsv_low"], pad["hsv_high"] = [draw(hue), *draw(low)], [draw(hue), *draw(high)]
    names = draw(st.lists(_name, min_size=1, max_size=2, unique=True))
    instruments = []
    for name in names:
        marker = {
            "length_mm": draw(_length),
            "diameter_mm": draw(_length),
            "tip_offset_mm": draw(st.floats(0, 1000)),
        }
        if draw(st.booleans()):
            marker["color"] = draw(st.sampled_from(list(PRESETS)))
        else:
            marker["hsv_low"], marker["hsv_high"] = (
                [draw(hue), *draw(low)],
                [draw(hue), *draw(high)],
            )
        inst = {
            "name": name,
            "trocar_mm": [draw(_position), draw(_position), draw(st.floats(1e-3, 5000))],
            "marker": marker,
        }
        if draw(st.booleans()):
            x0, y0 = draw(st.floats(-5000, 4000)), draw(st.floats(-5000, 4000))
            w, d = draw(st.floats(1e-2, 1000)), draw(st.floats(1e-2, 1000))
            inst["region"] = [[x0, y0], [x0 + w, y0], [x0 + w, y0 + d], [x0, y0 + d]]
        instruments.append(inst)
    return toml_text({"camera": camera, "pad": pad, "instruments": instruments})


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(_valid_rig_text())
def test_round_trip_property(text):
    rig = parse_rig(text)
    written = rig_to_toml(rig)
    assert parse_rig(written) == rig
    assert rig_to_toml(parse_rig(written)) == written


# ------------------------------------------------------------------ [tracking] (optional) ------
@pytest.mark.parametrize(
    "body, key, start",
    [
        ("omega_min_px = -1", "tracking.omega_min_px", "must be a positive number"),
        ("cg_vmax_px = nan", "tracking.cg_vmax_px", "must be a positive number"),
        ('roi_cover = "yes"', "tracking.roi_cover", "must be true or false"),
        ("omega_min_px = 500", "tracking.omega_min_px", "must be at most omega_max_px"),
        ("a_max = 3", "tracking.a_max", "is not a known key (did you mean a_max_px2?)"),
    ],
)
def test_tracking_table_is_checked(body, key, start):
    from lapsight.synthetic.scene import default_rig

    text = rig_to_toml(default_rig(320, 240)) + f"\n[tracking]\n{body}\n"
    with pytest.raises(RigError) as err:
        parse_rig(text)
    assert f"rig.toml: {key} {start}" in str(err.value)


def test_tracking_table_round_trips_and_defaults():
    from dataclasses import replace

    from lapsight.rig import TrackingConfig
    from lapsight.synthetic.scene import default_rig
    from lapsight.tracking.tracker import TrackerConfig

    base = default_rig(320, 240)
    assert "[tracking]" not in rig_to_toml(base)  # defaults are not written
    tuned = replace(base, tracking=TrackingConfig(omega_min_px=80.0, roi_cover=False))
    back = parse_rig(rig_to_toml(tuned))
    assert back.tracking == tuned.tracking
    cfg = TrackerConfig.from_rig(back)
    assert cfg.roi.omega_min_px == 80.0 and cfg.roi_cover is False


def test_one_schema_table_per_section_drives_reading_help_writing_and_defaults():
    """[tracking] and [feedback] are each one table of keys (issue 14, item 5): its keys are the
    config's fields, each key's help example reads back to what it says (for [tracking], the
    default itself), and the writer writes exactly the keys set; the 2D stage's own defaults
    are the rig's."""
    from lapsight.detection.roi import RoiParams
    from lapsight.rig import (
        _FEEDBACK,
        _FEEDBACK_KEYS,
        _TRACKING,
        _TRACKING_KEYS,
        FeedbackConfig,
        TrackingConfig,
    )
    from lapsight.synthetic.scene import default_rig
    from lapsight.tracking.tracker import TrackerConfig

    base = rig_to_toml(default_rig(320, 240))
    for section, specs, examples, config in (
        ("tracking", _TRACKING, _TRACKING_KEYS, TrackingConfig),
        ("feedback", _FEEDBACK, _FEEDBACK_KEYS, FeedbackConfig),
    ):
        assert list(specs) == list(examples) == [f.name for f in dataclasses.fields(config)]
        for key, (what, example) in examples.items():
            assert what == specs[key].what and example.startswith(f"{key} = ")
            rig = parse_rig(base + f"\n[{section}]\n{example}\n")
            value = getattr(getattr(rig, section), key)
            if section == "tracking":
                assert value == getattr(TrackingConfig(), key), key  # the example is the default
                assert rig.tracking == TrackingConfig()
            else:
                assert value == tomlkit.parse(example)[key], key
                written = rig_to_toml(rig)  # the one key set, and no other
                assert written.endswith(f"[feedback]\n{example}\n") or written.endswith(
                    f"[feedback]\n{key} = {value!r}\n"
                ), written[-80:]
    roi, tracker, rig_defaults = RoiParams(), TrackerConfig(), TrackingConfig()
    for f in dataclasses.fields(RoiParams):
        assert getattr(roi, f.name) == getattr(rig_defaults, f.name), f.name
    assert tracker.roi_cover == rig_defaults.roi_cover
    assert tracker.max_predict_s == rig_defaults.max_predict_s


# ------------------------------------------------------------------ plausible ranges ----------
# Values beyond what a box trainer can be (issue 13, item 6): refused with one line naming the
# key, the value and the range (docs/formats.md, "Ranges").
OUT_OF_RANGE = [
    (
        "camera.width",
        10**20,
        "camera.width must be from 1 to 16384 pixels, got 100000000000000000000",
    ),
    ("camera.height", 16385, "camera.height must be from 1 to 16384 pixels, got 16385"),
    (
        "camera.K",
        [[1e20, 0, 960], [0, 900, 540], [0, 0, 1]],
        "camera.K must be a camera matrix with focal lengths fx = K[0][0], fy = K[1][1] from 1 "
        "to 1000000 px, got [[1e+20, 0, 960], [0, 900, 540], [0, 0, 1]]",
    ),
    (
        "camera.K",
        [[900, 0, 960], [0, 0.5, 540], [0, 0, 1]],
        "camera.K must be a camera matrix with focal lengths fx = K[0][0], fy = K[1][1] from 1 ",
    ),
    (
        "camera.K",
        [[900, 1e300, 960], [0, 900, 540], [0, 0, 1]],
        "camera.K must be a camera matrix whose skew K[0][1] is at most fx (900) either way, got",
    ),
    (
        "camera.D",
        [0.02, 1e300, 0, 0],
        "camera.D must be 4 numbers (k1 k2 k3 k4) from -100 to 100 each, got [0.02, 1e+300, 0, 0]",
    ),
    (
        "camera.rvec",
        [100, 0, 0],
        "camera.rvec must be 3 numbers from -6.28319 to 6.28319 rad each (a Rodrigues vector), "
        "got [100, 0, 0]",
    ),
    (
        "camera.tvec",
        [0, 0, 1e308],
        "camera.tvec must be 3 numbers from -5000 to 5000 mm each, got [0, 0, 1e+308]",
    ),
    ("pad.width_mm", 1e308, "pad.width_mm must be from 0.1 to 1000 mm, got 1e+308"),
    ("pad.depth_mm", 0.01, "pad.depth_mm must be from 0.1 to 1000 mm, got 0.01"),
    (
        "instruments.1.marker.length_mm",
        1e308,
        "instruments[1].marker.length_mm must be from 0.1 to 1000 mm, got 1e+308",
    ),
    (
        "instruments.0.marker.diameter_mm",
        1e-300,
        "instruments[0].marker.diameter_mm must be from 0.1 to 1000 mm, got 1e-300",
    ),
    (
        "instruments.0.marker.tip_offset_mm",
        1e6,
        "instruments[0].marker.tip_offset_mm must be from 0 to 1000 mm, got 1000000.0",
    ),
    (
        "instruments.0.trocar_mm",
        [-120, -130, 1e6],
        "instruments[0].trocar_mm must be 3 numbers [x, y, z] from -5000 to 5000 mm each, got "
        "[-120, -130, 1000000.0]",
    ),
    (
        "instruments.0.region",
        [[-80, -60], [0, -60], [0, 60], [-9000, 60]],
        "instruments[0].region[3] must be an [x, y] pair from -5000 to 5000 mm each, got "
        "[-9000, 60]",
    ),
    ("tracking.reference_width_px", 1e-300, "tracking.reference_width_px must be from 1 to 16384"),
    ("tracking.omega_max_px", 1e9, "tracking.omega_max_px must be from 1 to 16384 px, got"),
    ("tracking.a_max_px2", 1e300, "tracking.a_max_px2 must be from 1 to 268435456 px^2, got"),
    ("tracking.workspace_margin_mm", 5e3, "tracking.workspace_margin_mm must be over 0 and up"),
    ("tracking.max_predict_s", 1e9, "tracking.max_predict_s must be over 0 and up to 3600 s"),
    ("feedback.speed_limit_mm_s", 1e9, "feedback.speed_limit_mm_s must be over 0 and up to 10000"),
    ("feedback.region_delay_s", 1e300, "feedback.region_delay_s must be from 0 to 3600 s, got"),
    ("feedback.region_margin_mm", 2e3, "feedback.region_margin_mm must be from 0 to 1000 mm, got"),
]


@pytest.mark.parametrize(
    ("path", "value", "start"), OUT_OF_RANGE, ids=[f"{p}={v!r}"[:60] for p, v, _ in OUT_OF_RANGE]
)
def test_values_out_of_their_plausible_range_name_the_key_the_value_and_the_range(
    path, value, start
):
    data = edited()
    data.setdefault("tracking", {})
    data.setdefault("feedback", {})
    *parents, last = _keys(path)
    node = data
    for k in parents:
        node = node[k]
    node[last] = value
    message = parse_error(toml_text(data))
    assert message.startswith(f"rig.toml: {start}"), message


def test_the_ends_of_each_range_are_valid():
    data = edited(
        {
            "camera.width": 16384,
            "camera.height": 1,
            "camera.K": [[1e6, -1e6, 960], [0, 1, 0], [0, 0, 1]],
            "camera.D": [100, -100, 0, 0],
            "camera.rvec": [2 * math.pi, -2 * math.pi, 0],
            "camera.tvec": [-5000, 5000, 5000],
            "pad.width_mm": 1000,
            "pad.depth_mm": 0.1,
            "instruments.0.trocar_mm": [-5000, 5000, 5000],
            "instruments.0.region": [[-5000, -5000], [5000, -5000], [5000, 5000]],
            "instruments.0.marker.length_mm": 1000,
            "instruments.0.marker.diameter_mm": 0.1,
            "instruments.0.marker.tip_offset_mm": 1000,
            "instruments.1.marker.tip_offset_mm": 0,  # docs/formats.md: >= 0
        }
    )
    data["tracking"] = {"reference_width_px": 16384, "omega_min_px": 1, "a_max_px2": 16384**2}
    data["feedback"] = {"region_delay_s": 3600, "speed_limit_mm_s": 10000, "region_margin_mm": 0}
    rig = parse_rig(toml_text(data))
    assert rig.camera.width == 16384 and rig.instruments[1].marker.tip_offset_mm == 0.0
    assert rig.tracking.a_max_px2 == 16384**2 and rig.feedback.speed_limit_mm_s == 10000


def test_a_string_over_1000_characters_is_refused_naming_its_key():
    assert parse_rig(toml_text(edited({"instruments.0.name": "n" * 1000})))  # at the limit: fine
    message = parse_error(toml_text(edited({"instruments.0.name": "n" * 1001})))
    assert message == (
        "rig.toml: instruments[0].name must be a string of at most 1000 characters (this one has "
        f"1001), got {repr('n' * 1001)[:77]}..."
    )
    message = parse_error(toml_text(edited({"camera.model": "f" * 50_000})))
    assert message.startswith("rig.toml: camera.model must be a string of at most 1000 characters")
    assert len(message) < 250


def test_a_key_over_1000_characters_is_refused_and_shown_short():
    data = edited()
    data["pad"]["k" * 5000] = 1
    message = parse_error(toml_text(data))
    assert message == (
        "rig.toml: pad holds a key of 5000 characters, over the limit of 1000: "
        f"{repr('k' * 5000)[:77]}..."
    )


BIG = 1 << 20  # the largest rig file, bytes


class _Parses:
    """Counts the calls of tomllib.loads as lapsight.rig makes them (and lets them through)."""

    def __init__(self, monkeypatch) -> None:
        import lapsight.rig

        self.calls = 0
        real = lapsight.rig.tomllib.loads

        def loads(text, **kw):
            self.calls += 1
            return real(text, **kw)

        monkeypatch.setattr(lapsight.rig.tomllib, "loads", loads)


def test_a_rig_file_over_1_mb_is_refused_before_it_is_parsed(tmp_path, monkeypatch):
    parses = _Parses(monkeypatch)
    text = toml_text(VALID)
    path = tmp_path / "rig.toml"
    # Exactly 1 MB (a long comment): read and parsed as usual.
    path.write_text(text + "#" + " " * (BIG - len(text) - 2) + "\n")
    assert path.stat().st_size == BIG
    assert load_rig(path).camera.width == 1920 and parses.calls == 1
    # One byte more: refused on its size, the parser never called.
    path.write_text(text + "#" + " " * (BIG - len(text) - 1) + "\n")
    with pytest.raises(RigError) as info:
        load_rig(path)
    assert str(info.value) == (
        f"{path}: the rig file is 1048577 bytes, over the limit of 1048576 (1 MB); a rig file "
        "is a few kilobytes: is this the right file?"
    )
    assert info.value.exit_code == 2 and parses.calls == 1
    # A 100 MB string: the same, on the file's size alone.
    with open(path, "w") as f:
        f.write(text.replace('name = "left"', 'name = "' + "x" * 100_000_000 + '"'))
    with pytest.raises(RigError, match=r"the rig file is 10000\d{4} bytes, over the limit"):
        load_rig(path)
    assert parses.calls == 1


def test_a_rig_of_endless_bytes_is_refused_after_reading_one_mb(monkeypatch):
    parses = _Parses(monkeypatch)
    with pytest.raises(RigError) as info:
        load_rig("/dev/zero")  # no size to look at: read up to the limit, then refused
    assert str(info.value) == (
        "/dev/zero: the rig file is over the limit of 1048576 bytes (1 MB); a rig file is a few "
        "kilobytes: is this the right file?"
    )
    assert parses.calls == 0


def test_rig_text_over_1_mb_is_refused_before_it_is_parsed(monkeypatch):
    parses = _Parses(monkeypatch)
    message = parse_error(toml_text(VALID) + "#" * BIG)
    assert message == (
        f"rig.toml: the rig is {len(toml_text(VALID)) + BIG} characters long, over the limit of "
        "1048576 (1 MB); a rig file is a few kilobytes: is this the right file?"
    )
    assert parses.calls == 0
