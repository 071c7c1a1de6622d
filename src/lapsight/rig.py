"""The rig file (``rig.toml``): one box-trainer set-up, camera, pad and instruments.

The box frame: origin at the centre of the pad's top surface, x to the trainee's right, y away
from the trainee, z up, millimetres. The camera's optional ``rvec``/``tvec`` give the box frame's
pose in the camera frame, ``X_cam = R(rvec) @ X_box + tvec``, as ``cv2.solvePnP`` returns it.

Files are read with :mod:`tomllib` and written with :mod:`tomlkit`. Reading validates everything
and every problem raises :class:`~lapsight.errors.RigError` with a one-line message that names
the file, the key path (``instruments[1].marker.length_mm``, 0-based) and what was expected::

    rig.toml: instruments[1].marker.length_mm must be a positive number of millimetres, got -3

Every number must also be one a box trainer can have (docs/formats.md, "Ranges": image sizes
up to 16384 px, lengths 0.1 to 1000 mm, positions within 5 m, ...), every string at most 1000
characters, and the file at most 1 MB (refused on its size, before it is read).

The schema (optional keys marked)::

    [camera]
    model = "fisheye"                  # or "pinhole"
    width = 1920                       # pixels
    height = 1080
    K = [[900.0, 0.0, 960.0], [0.0, 900.0, 540.0], [0.0, 0.0, 1.0]]
    D = [0.02, -0.01, 0.003, -0.0005]  # fisheye: k1 k2 k3 k4; pinhole: k1 k2 p1 p2 k3
    rvec = [3.1, 0.0, 0.0]             # optional, radians, with tvec (both or neither)
    tvec = [0.0, 0.0, 250.0]           # optional, millimetres, z > 0
    [pad]
    width_mm = 160                     # along box x
    depth_mm = 120                     # along box y
    hsv_low = [140, 30, 90]            # optional, with hsv_high (default: colors.PAD_PRESET)
    hsv_high = [179, 190, 255]
    [[instruments]]                    # one or two
    name = "left"
    trocar_mm = [-120.0, -130.0, 170.0]
    region = [[-80, -60], [0, -60], [0, 60], [-80, 60]]   # optional: default is its pad half
    [instruments.marker]
    color = "blue"                     # a colors.PRESETS name, or hsv_low + hsv_high
    length_mm = 20
    diameter_mm = 5
    tip_offset_mm = 15
"""

from __future__ import annotations

import contextlib
import difflib
import json
import math
import numbers
import os
import re
import stat
import tempfile
import tomllib
import unicodedata
from dataclasses import dataclass
from typing import Any, Literal, NoReturn, cast

from lapsight.colors import HSV, PAD_PRESET, PRESETS
from lapsight.errors import OutputError, RigError

__all__ = [
    "CameraConfig",
    "CameraModelName",
    "InstrumentConfig",
    "MarkerConfig",
    "PadConfig",
    "Rig",
    "camera_to_toml",
    "default_region",
    "load_camera",
    "load_rig",
    "parse_camera",
    "parse_rig",
    "rig_to_toml",
    "save_camera",
    "save_rig",
]

CameraModelName = Literal["fisheye", "pinhole"]

Vec3 = tuple[float, float, float]
Matrix3 = tuple[Vec3, Vec3, Vec3]
Polygon = tuple[tuple[float, float], ...]

# Number of distortion coefficients per model, and what they are, for messages.
_D_LENGTH: dict[str, int] = {"fisheye": 4, "pinhole": 5}
_D_NAMES: dict[str, str] = {"fisheye": "k1 k2 k3 k4", "pinhole": "k1 k2 p1 p2 k3"}
_D_EXAMPLE: dict[str, str] = {
    "fisheye": "D = [0.0, 0.0, 0.0, 0.0]",
    "pinhole": "D = [0.0, 0.0, 0.0, 0.0, 0.0]",
}

_MAX_INSTRUMENTS = 2
# Polygons with less area than this (mm^2) are degenerate: collinear points up to float rounding.
_MIN_REGION_AREA_MM2 = 1e-9
# Values echoed in messages are cut so a message stays one readable line.
_MAX_SHOWN = 80

#: The largest rig file (bytes; a rig is a few kilobytes): a larger one is refused before it is
#: read whole or parsed.
MAX_RIG_BYTES = 1 << 20
#: The longest string (key or value) a rig may hold, characters.
MAX_STRING_CHARS = 1000
# Plausible ranges (docs/formats.md, "Ranges"): beyond them a value is a typo or a unit mix-up,
# and the geometry downstream overflows or divides by almost nothing, frame after frame.
MAX_IMAGE_PX = 16384
FOCAL_PX = (1.0, 1e6)
MAX_DISTORTION = 100.0
MAX_ROTATION_RAD = 2 * math.pi
MAX_POSITION_MM = 5000.0
LENGTH_MM = (0.1, 1000.0)
MAX_SECONDS = 3600.0
MAX_SPEED_MM_S = 10000.0


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """The camera: its model, image size in pixels, intrinsics and (optionally) the box's pose.

    ``model`` "fisheye" is ``cv2.fisheye``'s equidistant model with ``D`` = (k1, k2, k3, k4);
    "pinhole" is cv2's standard model with ``D`` = (k1, k2, p1, p2, k3). ``K`` is the 3x3 camera
    matrix in pixels, as rows. ``rvec`` (radians, Rodrigues) and ``tvec`` (mm) are the box frame's
    pose in the camera frame, ``X_cam = R(rvec) X_box + tvec``; both None when not calibrated.
    """

    model: CameraModelName
    width: int
    height: int
    K: Matrix3
    D: tuple[float, ...]
    rvec: Vec3 | None = None
    tvec: Vec3 | None = None

    @property
    def has_pose(self) -> bool:
        """True when the rig gives the box frame's pose (both ``rvec`` and ``tvec``)."""
        return self.rvec is not None and self.tvec is not None


@dataclass(frozen=True, slots=True)
class PadConfig:
    """The practice pad: a ``width_mm`` (box x) by ``depth_mm`` (box y) rectangle centred on the
    box origin, and optionally its HSV colour range (None: use :data:`colors.PAD_PRESET`)."""

    width_mm: float
    depth_mm: float
    hsv_low: HSV | None = None
    hsv_high: HSV | None = None

    @property
    def hsv_range(self) -> tuple[HSV, HSV]:
        """The pad's ``(low, high)`` OpenCV HSV range: the rig's, else ``colors.PAD_PRESET``."""
        if self.hsv_low is None or self.hsv_high is None:
            return PAD_PRESET
        return (self.hsv_low, self.hsv_high)


@dataclass(frozen=True, slots=True)
class MarkerConfig:
    """The coloured tape band on an instrument's shaft.

    ``hsv_low``/``hsv_high`` is always the resolved OpenCV HSV range (from the preset when the
    file named ``color``, which is then kept in ``color``). Lengths in millimetres: the band's
    length along the shaft, the shaft diameter under it, and the distance from the band's distal
    edge to the instrument tip along the shaft (>= 0).
    """

    hsv_low: HSV
    hsv_high: HSV
    length_mm: float
    diameter_mm: float
    tip_offset_mm: float
    color: str | None = None
    #: The band's effective outer diameter (the tape over the shaft), mm, when it has been
    #: measured (``lapsight calibrate trocars`` writes it); None: unknown, the estimator starts
    #: from ``diameter_mm`` and estimates it online (docs/pose3d.md).
    band_diameter_mm: float | None = None

    @property
    def band_prior_mm(self) -> float:
        """The best prior for the band's outer diameter: the measured one, else the shaft's."""
        return self.band_diameter_mm if self.band_diameter_mm is not None else self.diameter_mm


@dataclass(frozen=True, slots=True)
class InstrumentConfig:
    """One instrument: its name, trocar (insertion point and centre of rotation, box frame, mm),
    marker, and the box-frame (x, y) polygon in mm where its tip is expected to work.

    ``region`` is always resolved; ``region_is_default`` says it was not in the file but is the
    instrument's own half of the pad (see :func:`default_region`).
    """

    name: str
    trocar_mm: Vec3
    marker: MarkerConfig
    region: Polygon
    region_is_default: bool = False


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    """The optional ``[tracking]`` table: 2D tracking parameters.

    Eq. 1's constants of the paper's dynamic ROI, in pixels for an image ``reference_width_px``
    wide (scaled to the camera's width): ``a_max_px2`` (a marker's largest image area),
    ``omega_max_px`` / ``omega_min_px`` (the window edge's range), ``cg_vmax_px`` (the largest
    centroid speed, px per frame). ``roi_cover``: also make the window cover the band's last
    length (lapsight's addition to Eq. 1). ``workspace_margin_mm``: the practical workspace is
    the volume over the pad grown by this margin. ``max_predict_s``: how long the Kalman filter
    may stand in for a hidden band before it counts as lost."""

    a_max_px2: float = 18000.0
    omega_max_px: float = 400.0
    omega_min_px: float = 100.0
    cg_vmax_px: float = 30.0
    reference_width_px: float = 1920.0
    roi_cover: bool = True
    workspace_margin_mm: float = 30.0
    max_predict_s: float = 1.0


@dataclass(frozen=True, slots=True)
class FeedbackConfig:
    """The optional ``[feedback]`` table: overrides of the real-time feedback thresholds.

    Every field is None unless the file sets it; None means "the task profile's value"
    (:mod:`lapsight.assessment.tasks`, docs/feedback.md has the rules). ``region_delay_s``: how
    long a tip stays outside its region before the excursion event, s; ``region_margin_mm``: how
    far back inside it counts as back at once, mm; ``region_reentry_s``: or how long back inside,
    s. ``speed_limit_mm_s``: the smoothed tip speed above which a movement is rushed, mm/s;
    ``speed_hysteresis``: the fraction of the limit the speed must drop below it to end the
    event (0 <= h < 1); ``speed_smoothing_s``: the speed's smoothing time constant, s.
    ``out_of_view_delay_s``: how long an instrument goes unseen before the event, s;
    ``crossing_delay_s``: how long a crossing (or its end) lasts before the event, s;
    ``idle_speed_mm_s``: the running path's rate below which a tip counts as idle, mm/s.
    The ``*_hold_s`` keys debounce the end of each event: ``region_hold_s``,
    ``speed_hold_s``, ``out_of_view_hold_s`` (also the ``hidden`` event's) and
    ``crossing_hold_s``: how long its condition must have been false before the event ends,
    s (its start is never delayed by them)."""

    region_delay_s: float | None = None
    region_hold_s: float | None = None
    region_margin_mm: float | None = None
    region_reentry_s: float | None = None
    speed_limit_mm_s: float | None = None
    speed_hysteresis: float | None = None
    speed_smoothing_s: float | None = None
    speed_hold_s: float | None = None
    out_of_view_delay_s: float | None = None
    out_of_view_hold_s: float | None = None
    crossing_delay_s: float | None = None
    crossing_hold_s: float | None = None
    idle_speed_mm_s: float | None = None


@dataclass(frozen=True, slots=True)
class Rig:
    """A whole box-trainer set-up: camera, pad and one or two instruments (and, optionally,
    tracking parameters and feedback thresholds).

    ``source`` names the file the rig came from; it is only used in messages. ``station``
    (optional top-level key) names the box-trainer station in a shared sessions store; None:
    the host name plus the source (:func:`lapsight.assessment.sessions.default_station`).
    """

    camera: CameraConfig
    pad: PadConfig
    instruments: tuple[InstrumentConfig, ...]
    source: str = "rig.toml"
    tracking: TrackingConfig = TrackingConfig()
    feedback: FeedbackConfig = FeedbackConfig()
    station: str | None = None

    def instrument(self, name: str) -> InstrumentConfig:
        """The instrument called ``name``; RigError naming the known instruments if none is."""
        for inst in self.instruments:
            if inst.name == name:
                return inst
        known = ", ".join(repr(inst.name) for inst in self.instruments)
        raise RigError(f"{self.source}: no instrument named {name!r}; the rig has {known}")


def default_region(pad: PadConfig, trocar_x_mm: float) -> Polygon:
    """An instrument's default working region: its own half of the pad, in box-frame mm.

    The half with x <= 0 when the trocar's x is negative, else the half with x >= 0, as a
    counter-clockwise (seen from above, z up) rectangle of 4 (x, y) points.
    """
    half_w = pad.width_mm / 2.0
    half_d = pad.depth_mm / 2.0
    x0, x1 = (-half_w, 0.0) if trocar_x_mm < 0 else (0.0, half_w)
    return ((x0, -half_d), (x1, -half_d), (x1, half_d), (x0, half_d))


def _polygon_area(points: Polygon) -> float:
    """Signed shoelace area in mm^2 (positive when counter-clockwise)."""
    total = 0.0
    for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1], strict=True):
        total += x0 * y1 - x1 * y0
    return total / 2.0


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

# Every key the schema knows, per table, with (what it is, an example) for "is missing" messages.
_Help = dict[str, tuple[str, str]]

_TOP_KEYS: _Help = {
    "camera": (
        "the [camera] table with the camera model, image size and intrinsics",
        '[camera] with model = "fisheye", width, height, K and D',
    ),
    "pad": (
        "the [pad] table with the practice pad's size in millimetres",
        "[pad] with width_mm = 160 and depth_mm = 120",
    ),
    "instruments": (
        "one or two [[instruments]] tables, one per instrument",
        '[[instruments]] with name = "left", trocar_mm and an [instruments.marker] table',
    ),
    "tracking": ("the optional [tracking] table of 2D tracking parameters", "[tracking]"),
    "feedback": ("the optional [feedback] table of real-time feedback thresholds", "[feedback]"),
    "station": (
        "the optional name of this box-trainer station in a shared sessions store",
        'station = "skills-lab-box-3"',
    ),
}


def _num(x: float) -> str:
    """A range's end for a message: ``1000``, ``0.1``, ``6.28319``."""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


@dataclass(frozen=True, slots=True)
class _Scalar:
    """One key of a table of plain values (``[tracking]``, ``[feedback]``), in the one table
    per section below that the check, its messages, the help of a missing or unknown key, the
    writer and the defaults all read (the defaults are the config dataclass's own).

    ``rule``: what the value must be, the first check's message. ``zero_ok``: 0 is allowed
    (else the value must be positive). ``below``: the value must stay under this (a fraction).
    ``low``..``high``: the plausible range beyond the rule, with its ``unit`` (``low`` None: from
    0 when 0 is allowed, else "over 0"; ``high`` None: no bound beyond the rule). ``flag``: the
    value is true or false. ``example``: for the help; empty means ``key = <the default>``."""

    what: str
    rule: str = "a positive number"
    zero_ok: bool = False
    below: float | None = None
    low: float | None = None
    high: float | None = None
    unit: str = ""
    flag: bool = False
    example: str = ""


def _example(key: str, spec: _Scalar, defaults: Any) -> str:
    if spec.example:
        return spec.example
    value = getattr(defaults, key)
    return f"{key} = {str(value).lower() if isinstance(value, bool) else _num(value)}"


def _help(specs: dict[str, _Scalar], defaults: Any) -> _Help:
    """The (what, example) help of each key, for "is missing" and "not a known key"."""
    return {k: (spec.what, _example(k, spec, defaults)) for k, spec in specs.items()}


_TRACKING: dict[str, _Scalar] = {
    "a_max_px2": _Scalar(
        "Eq. 1's largest marker area, px^2 at the reference width",
        low=1.0, high=float(MAX_IMAGE_PX**2), unit="px^2",
    ),
    "omega_max_px": _Scalar("Eq. 1's largest window edge, px", low=1.0, high=MAX_IMAGE_PX,
                            unit="px"),
    "omega_min_px": _Scalar("Eq. 1's smallest window edge, px", low=1.0, high=MAX_IMAGE_PX,
                            unit="px"),
    "cg_vmax_px": _Scalar("Eq. 1's largest centroid speed, px per frame", low=1.0,
                          high=MAX_IMAGE_PX, unit="px per frame"),
    "reference_width_px": _Scalar("the image width the pixel values are for", low=1.0,
                                  high=MAX_IMAGE_PX, unit="px"),
    "roi_cover": _Scalar("whether the window also covers the band's last length",
                         rule="true or false", flag=True),
    "workspace_margin_mm": _Scalar("the practical workspace's margin, mm", high=LENGTH_MM[1],
                                   unit="mm"),
    "max_predict_s": _Scalar("how long prediction may stand in, s", high=MAX_SECONDS, unit="s"),
}  # fmt: skip
_SECONDS, _POSITIVE_SECONDS = "a number of seconds >= 0", "a positive number of seconds"
_SPEED = "a positive speed in mm/s"
_FEEDBACK: dict[str, _Scalar] = {
    "region_delay_s": _Scalar(
        "how long a tip may be outside its region, s", _SECONDS, zero_ok=True,
        high=MAX_SECONDS, unit="s", example="region_delay_s = 0.5",
    ),
    "region_hold_s": _Scalar(
        "how long back in its region before the excursion ends, s", _SECONDS, zero_ok=True,
        high=MAX_SECONDS, unit="s", example="region_hold_s = 0.5",
    ),
    "region_margin_mm": _Scalar(
        "how far inside counts as back in the region, mm", "a number of millimetres >= 0",
        zero_ok=True, high=LENGTH_MM[1], unit="mm", example="region_margin_mm = 3",
    ),
    "region_reentry_s": _Scalar(
        "how long back inside counts as back, s", _SECONDS, zero_ok=True, high=MAX_SECONDS,
        unit="s", example="region_reentry_s = 0.3",
    ),
    "speed_limit_mm_s": _Scalar(
        "the rushed-movement speed, mm/s", _SPEED, high=MAX_SPEED_MM_S, unit="mm/s",
        example="speed_limit_mm_s = 150",
    ),
    "speed_hysteresis": _Scalar(
        "the fraction below the limit that ends it",
        "a fraction of the speed limit from 0 up to (not including) 1", zero_ok=True, below=1.0,
        example="speed_hysteresis = 0.2",
    ),
    "speed_smoothing_s": _Scalar(
        "the speed's smoothing time constant, s", _POSITIVE_SECONDS, high=MAX_SECONDS,
        unit="s", example="speed_smoothing_s = 0.1",
    ),
    "speed_hold_s": _Scalar(
        "how long at a steady pace before the rushed movement ends, s", _SECONDS,
        zero_ok=True, high=MAX_SECONDS, unit="s", example="speed_hold_s = 0.5",
    ),
    "out_of_view_delay_s": _Scalar(
        "how long unseen before telling, s", _SECONDS, zero_ok=True, high=MAX_SECONDS,
        unit="s", example="out_of_view_delay_s = 1.0",
    ),
    "out_of_view_hold_s": _Scalar(
        "how long seen again before telling, s", _SECONDS, zero_ok=True, high=MAX_SECONDS,
        unit="s", example="out_of_view_hold_s = 0.5",
    ),
    "crossing_delay_s": _Scalar(
        "how long a crossing lasts before telling, s", _SECONDS, zero_ok=True,
        high=MAX_SECONDS, unit="s", example="crossing_delay_s = 0.2",
    ),
    "crossing_hold_s": _Scalar(
        "how long uncrossed before telling, s", _SECONDS, zero_ok=True, high=MAX_SECONDS,
        unit="s", example="crossing_hold_s = 0.5",
    ),
    "idle_speed_mm_s": _Scalar(
        "the speed below which a tip is idle, mm/s", _SPEED, high=MAX_SPEED_MM_S, unit="mm/s",
        example="idle_speed_mm_s = 5",
    ),
}  # fmt: skip
_TRACKING_KEYS: _Help = _help(_TRACKING, TrackingConfig())
_FEEDBACK_KEYS: _Help = _help(_FEEDBACK, FeedbackConfig())
_CAMERA_KEYS: _Help = {
    "model": ("the camera model, fisheye or pinhole", 'model = "fisheye"'),
    "width": ("the camera image width in pixels", "width = 1920"),
    "height": ("the camera image height in pixels", "height = 1080"),
    "K": (
        "the 3x3 camera matrix in pixels (lapsight calibrate camera measures it)",
        "K = [[900.0, 0.0, 960.0], [0.0, 900.0, 540.0], [0.0, 0.0, 1.0]]",
    ),
    "D": (
        "the distortion coefficients (lapsight calibrate camera measures them)",
        _D_EXAMPLE["fisheye"],
    ),
    "rvec": (
        "the box frame's rotation in the camera frame, a Rodrigues vector in radians, which "
        "goes with tvec",
        "rvec = [3.1, 0.0, 0.0]",
    ),
    "tvec": (
        "the box frame's origin in the camera frame in millimetres, which goes with rvec",
        "tvec = [0.0, 0.0, 250.0]",
    ),
}
_PAD_KEYS: _Help = {
    "width_mm": ("the pad's width along box x in millimetres", "width_mm = 160"),
    "depth_mm": ("the pad's depth along box y in millimetres", "depth_mm = 120"),
    "hsv_low": (
        "the low end of the pad's HSV range, which goes with hsv_high",
        "hsv_low = [140, 30, 90]",
    ),
    "hsv_high": (
        "the high end of the pad's HSV range, which goes with hsv_low",
        "hsv_high = [179, 190, 255]",
    ),
}
_INSTRUMENT_KEYS: _Help = {
    "name": ("the instrument's name", 'name = "left"'),
    "trocar_mm": (
        "the trocar (insertion point) in box-frame millimetres, above the pad",
        "trocar_mm = [-120.0, -130.0, 170.0]",
    ),
    "region": (
        "the box-frame (x, y) polygon in millimetres where the tip works",
        "region = [[-80, -60], [0, -60], [0, 60], [-80, 60]]",
    ),
    "marker": (
        "the instrument's tape marker table",
        '[instruments.marker] with color = "blue", length_mm, diameter_mm and tip_offset_mm',
    ),
}
_MARKER_KEYS: _Help = {
    "color": (
        "the tape colour, one of " + ", ".join(PRESETS) + " (or give hsv_low and hsv_high)",
        'color = "blue"',
    ),
    "hsv_low": (
        "the low end of the tape's HSV range, which goes with hsv_high",
        "hsv_low = [95, 80, 40]",
    ),
    "hsv_high": (
        "the high end of the tape's HSV range, which goes with hsv_low",
        "hsv_high = [130, 255, 255]",
    ),
    "length_mm": ("the tape band's length along the shaft in millimetres", "length_mm = 20"),
    "diameter_mm": ("the shaft diameter under the tape in millimetres", "diameter_mm = 5"),
    "band_diameter_mm": (
        "optional: the band's outer diameter, the tape over the shaft, in millimetres "
        "(lapsight calibrate trocars measures it)",
        "band_diameter_mm = 5.2",
    ),
    "tip_offset_mm": (
        "the distance from the band's distal edge to the instrument tip in millimetres",
        "tip_offset_mm = 15",
    ),
}

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key_text(key: str) -> str:
    """A key as TOML would spell it: bare when possible, else quoted (keeps messages one line)."""
    return key if _BARE_KEY.fullmatch(key) else json.dumps(key)


def _join(path: str, key: str) -> str:
    return f"{path}.{_key_text(key)}" if path else _key_text(key)


def _show(value: Any) -> str:
    """``repr`` of a value for a message, shortened so the message stays one readable line."""
    try:
        text = repr(value)
    except RecursionError:
        return "<a deeply nested value>"
    return text if len(text) <= _MAX_SHOWN else text[: _MAX_SHOWN - 3] + "..."


def _as_float(value: Any) -> float | None:
    """``value`` as a finite float, or None if it is not a finite number (bools are not)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:  # a TOML integer beyond float range
        return None
    return number if math.isfinite(number) else None


def _as_int(value: Any) -> int | None:
    """``value`` if it is an integer (not a bool, not a float), else None."""
    if isinstance(value, bool) or not isinstance(value, int):
        return None
    return value


def _is_name(value: Any) -> bool:
    """A usable instrument name: non-blank text without control characters."""
    if not isinstance(value, str) or not value.strip():
        return False
    try:
        value.encode("utf-8")  # rejects lone surrogates, which no file could hold
    except UnicodeEncodeError:
        return False
    return not any(unicodedata.category(ch) == "Cc" for ch in value)


class _Reader:
    """Validates the plain data tomllib returns and builds the dataclasses; raises RigError."""

    def __init__(self, source: str) -> None:
        self.source = source

    # -- errors -------------------------------------------------------------------------------

    def fail(self, key: str, what: str, value: Any) -> NoReturn:
        raise RigError(f"{self.source}: {key} must be {what}, got {_show(value)}")

    def missing(self, key: str, help_: tuple[str, str]) -> NoReturn:
        what, example = help_
        raise RigError(f"{self.source}: {key} is missing: {what}, e.g. {example}")

    def check_keys(self, table: dict[str, Any], path: str, known: _Help) -> None:
        for key in table:
            if key in known:
                continue
            # Compare case-insensitively so that "k" suggests "K" and "Width" suggests "width".
            lowered = {k.lower(): k for k in known}
            close = difflib.get_close_matches(key.lower(), list(lowered), n=1, cutoff=0.6)
            hint = (
                f"did you mean {lowered[close[0]]}?" if close else "known keys: " + ", ".join(known)
            )
            raise RigError(f"{self.source}: {_join(path, key)} is not a known key ({hint})")

    # -- generic getters ----------------------------------------------------------------------

    def get(self, table: dict[str, Any], path: str, key: str, known: _Help) -> Any:
        if key not in table:
            self.missing(_join(path, key), known[key])
        return table[key]

    def table(self, parent: dict[str, Any], path: str, key: str, known: _Help, header: str) -> dict:
        value = self.get(parent, path, key, known)
        if not isinstance(value, dict):
            self.fail(_join(path, key), f"a table ({header})", value)
        return value

    def positive_mm(self, value: Any, key: str) -> float:
        """A length or diameter: positive, then within :data:`LENGTH_MM`."""
        number = _as_float(value)
        if number is None or number <= 0:
            self.fail(key, "a positive number of millimetres", value)
        self.within(key, number, *LENGTH_MM, "mm", value)
        return number

    def within(
        self, key: str, number: float, low: float, high: float, unit: str, value: Any
    ) -> None:
        """``number`` (read from ``value``) in ``low..high``, ends included."""
        if not low <= number <= high:
            self.fail(key, f"from {_num(low)} to {_num(high)} {unit}", value)

    def up_to(self, key: str, number: float, high: float, unit: str, value: Any) -> None:
        """A positive ``number`` (the caller refused 0 and below) no greater than ``high``."""
        if number > high:
            self.fail(key, f"over 0 and up to {_num(high)} {unit}", value)

    def bounded(
        self, key: str, numbers: tuple[float, ...], bound: float, what: str, value: Any
    ) -> None:
        """Every one of ``numbers`` in ``-bound..bound``; ``what`` says what they are, with
        ``{span}`` where the range goes."""
        if any(abs(v) > bound for v in numbers):
            self.fail(key, what.format(span=f"from -{_num(bound)} to {_num(bound)}"), value)

    def strings(self, data: dict[str, Any]) -> None:
        """Every key and string value at most :data:`MAX_STRING_CHARS` long (walked without
        recursion: the arrays may nest deeply)."""
        stack: list[tuple[str, Any]] = [("", data)]
        while stack:
            path, node = stack.pop()
            if isinstance(node, dict):
                for key, value in node.items():
                    if len(key) > MAX_STRING_CHARS:
                        raise RigError(
                            f"{self.source}: {path or 'the file'} holds a key of {len(key)} "
                            f"characters, over the limit of {MAX_STRING_CHARS}: {_show(key)}"
                        )
                    stack.append((_join(path, key), value))
            elif isinstance(node, list):
                stack.extend((f"{path}[{i}]", v) for i, v in enumerate(node))
            elif isinstance(node, str) and len(node) > MAX_STRING_CHARS:
                self.fail(
                    path,
                    f"a string of at most {MAX_STRING_CHARS} characters (this one has {len(node)})",
                    node,
                )

    def vector(self, value: Any, key: str, n: int, what: str) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            self.fail(key, what, value)
        numbers_ = [_as_float(v) for v in value]
        if any(v is None for v in numbers_):
            self.fail(key, what, value)
        return tuple(numbers_)  # type: ignore[arg-type]  # None excluded just above

    def vec3(self, value: Any, key: str, what: str) -> Vec3:
        """:meth:`vector` of 3 numbers, as a triple."""
        x, y, z = self.vector(value, key, 3, what)
        return (x, y, z)

    def hsv(self, value: Any, key: str) -> HSV:
        what = "an [H, S, V] triple of whole numbers with H in 0..179 and S, V in 0..255"
        if not isinstance(value, list) or len(value) != 3:
            self.fail(key, what, value)
        h, s, v = [_as_int(x) for x in value]
        if h is None or s is None or v is None:
            self.fail(key, what, value)
        if not (0 <= h <= 179 and 0 <= s <= 255 and 0 <= v <= 255):
            self.fail(key, what, value)
        return (h, s, v)

    def hsv_pair(self, table: dict[str, Any], path: str, known: _Help) -> tuple[HSV, HSV] | None:
        """The optional hsv_low + hsv_high pair of a table: both or neither."""
        has_low, has_high = "hsv_low" in table, "hsv_high" in table
        if not has_low and not has_high:
            return None
        if not has_high:
            self.missing(_join(path, "hsv_high"), known["hsv_high"])
        if not has_low:
            self.missing(_join(path, "hsv_low"), known["hsv_low"])
        low = self.hsv(table["hsv_low"], _join(path, "hsv_low"))
        high = self.hsv(table["hsv_high"], _join(path, "hsv_high"))
        # Hue may wrap (low H > high H, e.g. red); saturation and value may not.
        if low[1] > high[1] or low[2] > high[2]:
            self.fail(
                _join(path, "hsv_low"),
                f"no greater than hsv_high = {list(high)} in S and V (only H may wrap around)",
                table["hsv_low"],
            )
        return low, high

    # -- the tables ---------------------------------------------------------------------------

    def camera_file(self, data: dict[str, Any]) -> CameraConfig:
        """A camera file's ``[camera]`` (a whole rig is a camera file too: its other tables
        are not read)."""
        self.strings(data)
        self.check_keys(data, "", _TOP_KEYS)
        return self.camera(self.table(data, "", "camera", _TOP_KEYS, "[camera]"))

    def rig(self, data: dict[str, Any]) -> Rig:
        self.strings(data)
        self.check_keys(data, "", _TOP_KEYS)
        camera = self.camera(self.table(data, "", "camera", _TOP_KEYS, "[camera]"))
        pad = self.pad(self.table(data, "", "pad", _TOP_KEYS, "[pad]"))
        instruments = self.instruments(self.get(data, "", "instruments", _TOP_KEYS), pad)
        tracking = TrackingConfig()
        if "tracking" in data:
            tracking = self.tracking(self.table(data, "", "tracking", _TOP_KEYS, "[tracking]"))
        feedback = FeedbackConfig()
        if "feedback" in data:
            feedback = self.feedback(self.table(data, "", "feedback", _TOP_KEYS, "[feedback]"))
        station = data.get("station")
        if station is not None and not _is_name(station):
            self.fail("station", "a non-empty string without control characters", station)
        return Rig(
            camera=camera,
            pad=pad,
            instruments=instruments,
            source=self.source,
            tracking=tracking,
            feedback=feedback,
            station=None if station is None else station.strip(),
        )

    def scalars(self, t: dict[str, Any], path: str, specs: dict[str, _Scalar]) -> dict:
        """The keys of a ``[tracking]`` or ``[feedback]`` table, each checked by its entry."""
        self.check_keys(t, path, dict.fromkeys(specs, ("", "")))  # only the names are read
        values: dict[str, Any] = {}
        for key, spec in specs.items():
            if key in t:
                values[key] = self.scalar(t[key], f"{path}.{key}", spec)
        return values

    def scalar(self, value: Any, key: str, spec: _Scalar) -> Any:
        if spec.flag:
            if not isinstance(value, bool):
                self.fail(key, spec.rule, value)
            return value
        number = _as_float(value)
        if (
            number is None
            or number < 0
            or (number == 0 and not spec.zero_ok)
            or (spec.below is not None and number >= spec.below)
        ):
            self.fail(key, spec.rule, value)
        if spec.high is not None:
            if spec.low is None and not spec.zero_ok:
                self.up_to(key, number, spec.high, spec.unit, value)
            else:
                low = 0.0 if spec.low is None else spec.low
                self.within(key, number, low, spec.high, spec.unit, value)
        return number

    def tracking(self, t: dict[str, Any]) -> TrackingConfig:
        cfg = TrackingConfig(**self.scalars(t, "tracking", _TRACKING))
        if cfg.omega_min_px > cfg.omega_max_px:
            self.fail(
                "tracking.omega_min_px",
                f"at most omega_max_px ({cfg.omega_max_px:g})",
                cfg.omega_min_px,
            )
        return cfg

    def feedback(self, t: dict[str, Any]) -> FeedbackConfig:
        return FeedbackConfig(**self.scalars(t, "feedback", _FEEDBACK))

    def camera(self, t: dict[str, Any]) -> CameraConfig:
        p = "camera"
        self.check_keys(t, p, _CAMERA_KEYS)

        model = self.get(t, p, "model", _CAMERA_KEYS)
        if not isinstance(model, str) or model not in _D_LENGTH:
            self.fail(f"{p}.model", '"fisheye" or "pinhole"', model)

        width = _as_int(self.get(t, p, "width", _CAMERA_KEYS))
        if width is None or width <= 0:
            self.fail(f"{p}.width", "a positive whole number of pixels", t["width"])
        self.within(f"{p}.width", width, 1, MAX_IMAGE_PX, "pixels", t["width"])
        height = _as_int(self.get(t, p, "height", _CAMERA_KEYS))
        if height is None or height <= 0:
            self.fail(f"{p}.height", "a positive whole number of pixels", t["height"])
        self.within(f"{p}.height", height, 1, MAX_IMAGE_PX, "pixels", t["height"])

        K = self.camera_matrix(self.get(t, p, "K", _CAMERA_KEYS), width, height)

        if "D" not in t:
            # The example that fits the model the file chose is the helpful one.
            self.missing(f"{p}.D", (_CAMERA_KEYS["D"][0], _D_EXAMPLE[model]))
        n = _D_LENGTH[model]
        D = self.vector(
            t["D"], f"{p}.D", n, f"{n} finite numbers ({_D_NAMES[model]}) for model = {model!r}"
        )
        self.bounded(
            f"{p}.D", D, MAX_DISTORTION, f"{n} numbers ({_D_NAMES[model]}) {{span}} each", t["D"]
        )

        rvec = tvec = None
        if "rvec" in t or "tvec" in t:
            for key in ("rvec", "tvec"):
                if key not in t:
                    self.missing(f"{p}.{key}", _CAMERA_KEYS[key])
            rvec = self.vec3(
                t["rvec"], f"{p}.rvec", "3 finite numbers (a Rodrigues vector in radians)"
            )
            tvec = self.vec3(t["tvec"], f"{p}.tvec", "3 finite numbers in millimetres")
            if tvec[2] <= 0:
                self.fail(
                    f"{p}.tvec",
                    "a translation with z > 0 (the pad in front of the camera)",
                    t["tvec"],
                )
            self.bounded(
                f"{p}.rvec",
                rvec,
                MAX_ROTATION_RAD,
                "3 numbers {span} rad each (a Rodrigues vector)",
                t["rvec"],
            )
            self.bounded(f"{p}.tvec", tvec, MAX_POSITION_MM, "3 numbers {span} mm each", t["tvec"])
        # One of _D_LENGTH's keys, checked above: a CameraModelName (mypy cannot narrow by `in`).
        name = cast(CameraModelName, model)
        return CameraConfig(model=name, width=width, height=height, K=K, D=D, rvec=rvec, tvec=tvec)

    def camera_matrix(self, value: Any, width: int, height: int) -> Matrix3:
        key = "camera.K"
        what = "3 rows of 3 finite numbers, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels"
        if not isinstance(value, list) or len(value) != 3:
            self.fail(key, what, value)
        r0, r1, r2 = (self.vec3(row, key, what) for row in value)
        K: Matrix3 = (r0, r1, r2)
        if K[0][0] <= 0 or K[1][1] <= 0:
            self.fail(
                key, "a camera matrix with positive focal lengths fx = K[0][0], fy = K[1][1]", value
            )
        if K[1][0] != 0:
            self.fail(key, "a camera matrix with K[1][0] = 0", value)
        if K[2] != (0.0, 0.0, 1.0):
            self.fail(key, "a camera matrix whose last row is exactly [0, 0, 1]", value)
        low, high = FOCAL_PX
        if not (low <= K[0][0] <= high and low <= K[1][1] <= high):
            self.fail(
                key,
                f"a camera matrix with focal lengths fx = K[0][0], fy = K[1][1] from {_num(low)} "
                f"to {_num(high)} px",
                value,
            )
        if abs(K[0][1]) > K[0][0]:
            self.fail(
                key,
                f"a camera matrix whose skew K[0][1] is at most fx ({_num(K[0][0])}) either way",
                value,
            )
        cx, cy = K[0][2], K[1][2]
        if not (0 <= cx < width and 0 <= cy < height):
            self.fail(
                key,
                f"a camera matrix whose principal point (cx, cy) = (K[0][2], K[1][2]) lies inside "
                f"the {width}x{height} image",
                (cx, cy),
            )
        return K

    def pad(self, t: dict[str, Any]) -> PadConfig:
        p = "pad"
        self.check_keys(t, p, _PAD_KEYS)
        width = self.positive_mm(self.get(t, p, "width_mm", _PAD_KEYS), f"{p}.width_mm")
        depth = self.positive_mm(self.get(t, p, "depth_mm", _PAD_KEYS), f"{p}.depth_mm")
        pair = self.hsv_pair(t, p, _PAD_KEYS)
        low, high = pair if pair is not None else (None, None)
        return PadConfig(width_mm=width, depth_mm=depth, hsv_low=low, hsv_high=high)

    def instruments(self, value: Any, pad: PadConfig) -> tuple[InstrumentConfig, ...]:
        what = "one or two [[instruments]] tables"
        if not isinstance(value, list):
            self.fail("instruments", what, value)
        if not 1 <= len(value) <= _MAX_INSTRUMENTS:
            raise RigError(f"{self.source}: instruments must be {what}, got {len(value)}")
        result: list[InstrumentConfig] = []
        for i, item in enumerate(value):
            path = f"instruments[{i}]"
            if not isinstance(item, dict):
                self.fail(path, "a table ([[instruments]])", item)
            inst = self.instrument(item, path, pad)
            for j, other in enumerate(result):
                if other.name == inst.name:
                    self.fail(
                        f"{path}.name", f"unique (instruments[{j}] has the same name)", item["name"]
                    )
            result.append(inst)
        return tuple(result)

    def instrument(self, t: dict[str, Any], path: str, pad: PadConfig) -> InstrumentConfig:
        self.check_keys(t, path, _INSTRUMENT_KEYS)
        name = self.get(t, path, "name", _INSTRUMENT_KEYS)
        if not _is_name(name):
            self.fail(f"{path}.name", "a non-empty string without control characters", name)

        trocar_value = self.get(t, path, "trocar_mm", _INSTRUMENT_KEYS)
        trocar = self.vec3(
            trocar_value, f"{path}.trocar_mm", "3 finite numbers [x, y, z] in millimetres"
        )
        if trocar[2] <= 0:
            self.fail(f"{path}.trocar_mm", "a point above the pad (z > 0)", trocar_value)
        self.bounded(
            f"{path}.trocar_mm",
            trocar,
            MAX_POSITION_MM,
            "3 numbers [x, y, z] {span} mm each",
            trocar_value,
        )

        marker_path = f"{path}.marker"
        marker_t = self.get(t, path, "marker", _INSTRUMENT_KEYS)
        if not isinstance(marker_t, dict):
            self.fail(marker_path, "a table ([instruments.marker])", marker_t)
        marker = self.marker(marker_t, marker_path)

        if "region" in t:
            region = self.region(t["region"], f"{path}.region")
            is_default = False
        else:
            region = default_region(pad, trocar[0])
            is_default = True
        return InstrumentConfig(
            name=name, trocar_mm=trocar, marker=marker, region=region, region_is_default=is_default
        )

    def region(self, value: Any, key: str) -> Polygon:
        if not isinstance(value, list) or len(value) < 3:
            self.fail(key, "a list of at least 3 [x, y] points in millimetres", value)
        points = tuple(
            self.vector(pt, f"{key}[{i}]", 2, "an [x, y] pair of finite numbers in millimetres")
            for i, pt in enumerate(value)
        )
        area = _polygon_area(points)  # type: ignore[arg-type]
        # Non-finite area: coordinates so large their products overflow.
        if not math.isfinite(area) or abs(area) < _MIN_REGION_AREA_MM2:
            self.fail(key, "a polygon with a finite, non-zero area", value)
        for i, pt in enumerate(points):
            self.bounded(
                f"{key}[{i}]", pt, MAX_POSITION_MM, "an [x, y] pair {span} mm each", value[i]
            )
        return points  # type: ignore[return-value]

    def marker(self, t: dict[str, Any], path: str) -> MarkerConfig:
        self.check_keys(t, path, _MARKER_KEYS)
        color: str | None = None
        if "color" in t:
            given = [k for k in ("hsv_low", "hsv_high") if k in t]
            if given:
                raise RigError(
                    f"{self.source}: {path} must have either color or hsv_low + hsv_high, "
                    f"not both, got color = {_show(t['color'])} and {' + '.join(given)}"
                )
            color = t["color"]
            if not isinstance(color, str) or color not in PRESETS:
                self.fail(
                    f"{path}.color",
                    "one of " + ", ".join(PRESETS) + " (or give hsv_low and hsv_high instead)",
                    color,
                )
            low, high = PRESETS[color]
        else:
            pair = self.hsv_pair(t, path, _MARKER_KEYS)
            if pair is None:
                self.missing(f"{path}.color", _MARKER_KEYS["color"])
            low, high = pair
        length = self.positive_mm(self.get(t, path, "length_mm", _MARKER_KEYS), f"{path}.length_mm")
        diameter = self.positive_mm(
            self.get(t, path, "diameter_mm", _MARKER_KEYS), f"{path}.diameter_mm"
        )
        offset_value = self.get(t, path, "tip_offset_mm", _MARKER_KEYS)
        offset = _as_float(offset_value)
        if offset is None or offset < 0:
            self.fail(f"{path}.tip_offset_mm", "a number of millimetres >= 0", offset_value)
        self.within(f"{path}.tip_offset_mm", offset, 0.0, LENGTH_MM[1], "mm", offset_value)
        band = None
        if "band_diameter_mm" in t:
            band = self.positive_mm(t["band_diameter_mm"], f"{path}.band_diameter_mm")
            if not diameter * 0.9 <= band <= diameter * 1.5:
                self.fail(
                    f"{path}.band_diameter_mm",
                    f"the band's outer diameter, between 0.9 and 1.5 times diameter_mm "
                    f"({diameter:g} mm: the shaft under the tape)",
                    t["band_diameter_mm"],
                )
        return MarkerConfig(
            hsv_low=low,
            hsv_high=high,
            length_mm=length,
            diameter_mm=diameter,
            tip_offset_mm=offset,
            color=color,
            band_diameter_mm=band,
        )


def _toml_data(text: str, source: str, what: str = "rig") -> dict[str, Any]:
    """The plain data of a rig's (or camera file's) text; RigError for a text over
    :data:`MAX_RIG_BYTES` characters or one that is not TOML."""
    if len(text) > MAX_RIG_BYTES:
        raise RigError(
            f"{source}: the {what} is {len(text)} characters long, over the limit of "
            f"{MAX_RIG_BYTES} (1 MB); {_TOO_BIG_HINT}"
        )
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = " ".join(str(exc).split())
        raise RigError(f"{source}: not valid TOML: {message}") from None
    except RecursionError:
        # tomllib recurses per nesting level; absurdly nested arrays exhaust the stack.
        raise RigError(f"{source}: not valid TOML: arrays nested too deeply") from None


def parse_rig(text: str, source: str = "rig.toml") -> Rig:
    """Parse and validate the text of a rig file; ``source`` names it in messages.

    Raises RigError (one line, naming ``source`` and the key) for TOML syntax errors, unknown
    keys, missing keys and invalid values. Numbers are stored as floats (ints accepted) except
    pixel sizes and HSV values, which must be integers. A text over :data:`MAX_RIG_BYTES`
    characters is refused before it is parsed.
    """
    return _Reader(source).rig(_toml_data(text, source))


def parse_camera(text: str, source: str = "camera.toml") -> CameraConfig:
    """Parse and validate the text of a camera file: a rig's ``[camera]`` table alone, with
    the same keys and checks as in a rig (``lapsight calibrate camera --out`` writes one). A
    whole rig is read as a camera file too (its ``[camera]``; the other tables are not read)."""
    return _Reader(source).camera_file(_toml_data(text, source, "camera file"))


_TOO_BIG_HINT = "a rig file is a few kilobytes: is this the right file?"


def _read_text(path: str | os.PathLike[str], what: str, hint: str) -> str:
    """The UTF-8 text of the rig (or camera) file at ``path``, refused on its size over
    :data:`MAX_RIG_BYTES`; ``what`` names the file and ``hint`` says what to do when it cannot
    be read."""
    source = str(path)
    try:
        with open(path, "rb") as f:
            info = os.fstat(f.fileno())
            if stat.S_ISREG(info.st_mode) and info.st_size > MAX_RIG_BYTES:
                raise RigError(
                    f"{source}: the {what} is {info.st_size} bytes, over the limit of "
                    f"{MAX_RIG_BYTES} (1 MB); {_TOO_BIG_HINT}"
                )
            raw = f.read(MAX_RIG_BYTES + 1)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise RigError(f"{source}: cannot read the {what} ({reason}); {hint}") from None
    if len(raw) > MAX_RIG_BYTES:
        raise RigError(
            f"{source}: the {what} is over the limit of {MAX_RIG_BYTES} bytes (1 MB); "
            f"{_TOO_BIG_HINT}"
        )
    try:
        # utf-8-sig: editors on Windows like to start files with a byte-order mark.
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RigError(
            f"{source}: not valid TOML: the file is not UTF-8 text (bad byte at offset {exc.start})"
        ) from None


def load_rig(path: str | os.PathLike[str]) -> Rig:
    """Read and validate the rig file at ``path`` (UTF-8 TOML); its messages name ``str(path)``.

    A file over :data:`MAX_RIG_BYTES` is refused on its size, before it is read; one whose size
    the system does not tell (a device, a pipe) once that many bytes have been read."""
    hint = "pass --rig with the path of an existing rig, or make one with 'lapsight synth'"
    return parse_rig(_read_text(path, "rig file", hint), str(path))


def load_camera(path: str | os.PathLike[str]) -> CameraConfig:
    """Read and validate the camera file at ``path`` (:func:`parse_camera`; a rig file is one
    too), with :func:`load_rig`'s limits."""
    hint = "make one with 'lapsight calibrate camera VIEWS --out camera.toml', or pass a rig file"
    return parse_camera(_read_text(path, "camera file", hint), str(path))


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

_HEADER = (
    "lapsight rig: one box-trainer set-up (camera, pad, instruments).",
    "Box frame: origin at the centre of the pad's top surface, x to the trainee's right,",
    "y away from the trainee, z up; lengths in millimetres, pixels for the image.",
)


def _f(value: Any) -> Any:
    # float() also turns numpy scalars into plain floats whose repr round-trips exactly.
    return (
        float(value) if isinstance(value, numbers.Real) and not isinstance(value, bool) else value
    )


def _i(value: Any) -> Any:
    return (
        int(value) if isinstance(value, numbers.Integral) and not isinstance(value, bool) else value
    )


def _floats(values: Any) -> list[Any]:
    return [_f(v) for v in values]


def _ints(values: Any) -> list[Any]:
    return [_i(v) for v in values]


def _region_array(region: Polygon) -> Any:
    import tomlkit  # the writer's library, imported by the writers only (a reader: tomllib)

    arr = tomlkit.array()
    for x, y in region:
        arr.append([_f(x), _f(y)])
    # Long polygons one point a line; the usual rectangle stays on one line.
    arr.multiline(len(region) > 4)
    return arr


_CAMERA_HEADER = (
    "lapsight camera: one camera's intrinsics at one image size, a rig's [camera] table alone",
    "(docs/formats.md). Make a starting rig from it:",
    "lapsight rig init --camera <this file> --out rig.toml",
)


def _camera_table(cam: CameraConfig) -> Any:
    """The ``[camera]`` table, as a rig and a camera file both write it."""
    import tomlkit

    camera = tomlkit.table()
    camera.add("model", cam.model)
    camera.add("width", _i(cam.width))
    camera.add("height", _i(cam.height))
    K = tomlkit.array()
    for row in cam.K:
        K.append(_floats(row))
    K.multiline(True)
    camera.add("K", K)
    camera.add("D", _floats(cam.D))
    if cam.rvec is not None or cam.tvec is not None:
        camera.add(
            tomlkit.comment("box frame pose in the camera frame: X_cam = R(rvec) X_box + tvec")
        )
        if cam.rvec is not None:
            camera.add("rvec", _floats(cam.rvec))
        if cam.tvec is not None:
            camera.add("tvec", _floats(cam.tvec))
    return camera


def camera_to_toml(camera: CameraConfig, source: str = "camera.toml") -> str:
    """The camera file's text: a comment, then the ``[camera]`` table exactly as a rig writes
    it, which :func:`parse_camera` reads back to an equal CameraConfig (checked: RigError if
    it is not valid; ``source`` names it)."""
    import tomlkit

    doc = tomlkit.document()
    for line in _CAMERA_HEADER:
        doc.add(tomlkit.comment(line))
    doc.add(tomlkit.nl())
    doc.add("camera", _camera_table(camera))
    text = tomlkit.dumps(doc)
    parse_camera(text, source)
    return text


def rig_to_toml(rig: Rig, notes: dict[str, str] | None = None, header: tuple[str, ...] = ()) -> str:
    """The rig as readable TOML text that :func:`parse_rig` reads back to an equal Rig.

    Floats are written with ``repr`` digits, so they round-trip exactly. A marker whose range is
    its preset's is written as ``color = "..."``, otherwise as hsv_low/hsv_high. A default region
    is written as a comment only, so it keeps following the pad. ``notes``: a comment after a
    key's value, by its path as messages name it (``pad.width_mm``,
    ``instruments[0].marker.length_mm``); ``header``: comment lines after the usual ones.
    Raises RigError if the rig is not valid (the text is checked by parsing it back).
    """
    import tomlkit

    doc = tomlkit.document()
    for line in (*_HEADER, *header):
        doc.add(tomlkit.comment(line))
    doc.add(tomlkit.nl())

    if rig.station is not None:  # a top-level key goes before the first table
        doc.add("station", rig.station)
    doc.add("camera", _camera_table(rig.camera))

    pad = tomlkit.table()
    pad.add("width_mm", _f(rig.pad.width_mm))
    pad.add("depth_mm", _f(rig.pad.depth_mm))
    if rig.pad.hsv_low is not None:
        pad.add("hsv_low", _ints(rig.pad.hsv_low))
    if rig.pad.hsv_high is not None:
        pad.add("hsv_high", _ints(rig.pad.hsv_high))
    doc.add("pad", pad)

    instruments = tomlkit.aot()
    for inst in rig.instruments:
        t = tomlkit.table()
        t.add("name", inst.name)
        t.add("trocar_mm", _floats(inst.trocar_mm))
        if inst.region_is_default:
            shown = tomlkit.dumps({"region": _region_array(inst.region)}).strip()
            t.add(tomlkit.comment("region: the default, this instrument's half of the pad"))
            t.add(tomlkit.comment(shown))
        else:
            t.add("region", _region_array(inst.region))
        m = inst.marker
        marker = tomlkit.table()
        if m.color is not None and PRESETS.get(m.color) == (m.hsv_low, m.hsv_high):
            marker.add("color", m.color)
        else:
            marker.add("hsv_low", _ints(m.hsv_low))
            marker.add("hsv_high", _ints(m.hsv_high))
        marker.add("length_mm", _f(m.length_mm))
        marker.add("diameter_mm", _f(m.diameter_mm))
        marker.add("tip_offset_mm", _f(m.tip_offset_mm))
        if m.band_diameter_mm is not None:
            marker.add("band_diameter_mm", _f(m.band_diameter_mm))
        t.add("marker", marker)
        instruments.append(t)
    doc.add("instruments", instruments)

    if rig.tracking != TrackingConfig():
        tracking = tomlkit.table()
        for key in _TRACKING:
            value = getattr(rig.tracking, key)
            tracking.add(key, value if isinstance(value, bool) else _f(value))
        doc.add("tracking", tracking)

    if rig.feedback != FeedbackConfig():
        feedback = tomlkit.table()
        for key in _FEEDBACK:
            value = getattr(rig.feedback, key)
            if value is not None:  # None: the task profile's value, not written
                feedback.add(key, _f(value))
        doc.add("feedback", feedback)

    for key, note in (notes or {}).items():
        item = _item_at(doc, key)
        item.comment(note)
        item.trivia.comment_ws = "  "

    text = tomlkit.dumps(doc)
    # Never hand out a file load_rig would refuse: check it the way a reader will.
    parse_rig(text, rig.source)
    return text


def _item_at(doc: Any, key: str) -> Any:
    """The tomlkit item at ``key`` (``instruments[1].marker.color``); KeyError if none."""
    node = doc
    for part in key.split("."):
        name, _, index = part.partition("[")
        node = node[name]
        if index:
            node = node[int(index.rstrip("]"))]
    return node


def save_rig(
    rig: Rig,
    path: str | os.PathLike[str],
    notes: dict[str, str] | None = None,
    header: tuple[str, ...] = (),
) -> None:
    """Write the rig to ``path`` as TOML, atomically: readers see the old file or the new one.

    The text goes to a temporary file in the same folder, then replaces ``path``. ``notes`` and
    ``header``: comments, as :func:`rig_to_toml` writes them. Raises OutputError when the file
    cannot be written, RigError when the rig is not valid.
    """
    _write_atomically(rig_to_toml(rig, notes, header), path, "rig file")


def save_camera(camera: CameraConfig, path: str | os.PathLike[str]) -> None:
    """Write the camera file (:func:`camera_to_toml`) to ``path``, atomically as
    :func:`save_rig`."""
    _write_atomically(camera_to_toml(camera, os.fspath(path)), path, "camera file")


def _write_atomically(text: str, path: str | os.PathLike[str], what: str) -> None:
    target = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(target))
    try:
        # Keep an existing file's permissions; new files get the usual rw-r--r--.
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        mode = 0o644
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(
            prefix=f".{os.path.basename(target)}.", suffix=".tmp", dir=folder
        )
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except OSError as exc:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        reason = exc.strerror or str(exc)
        raise OutputError(
            f"{target}: cannot write the {what} ({reason}); choose a path in an existing folder "
            "you can write to"
        ) from None
