"""The synthetic box trainer's fixed parts: the default rig, the box, materials and light.

Everything here is in the box frame (origin at the centre of the pad's top surface, x to the
trainee's right, y away from the trainee, z up, millimetres) and in sRGB 0..255 colours, BGR
order as OpenCV stores images.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from lapsight.camera import look_at_pose
from lapsight.colors import PAD_PRESET, PRESETS
from lapsight.rig import CameraConfig, InstrumentConfig, MarkerConfig, PadConfig, Rig

#: The default camera: a 1920x1080 fisheye about 250 mm above the pad, looking slightly forward.
DEFAULT_RESOLUTION = (1920, 1080)
DEFAULT_FOCAL_PX_AT_1920 = 900.0
DEFAULT_FISHEYE_D = (0.021, -0.0093, 0.0031, -0.00052)
DEFAULT_CAMERA_CENTRE_MM = (0.0, -35.0, 250.0)
DEFAULT_CAMERA_TARGET_MM = (0.0, 5.0, 0.0)
DEFAULT_CAMERA_ROLL_RAD = 0.02
DEFAULT_TROCAR_MM = {"left": (-120.0, -130.0, 170.0), "right": (120.0, -130.0, 170.0)}
DEFAULT_COLORS = {"left": "blue", "right": "green"}


BGR = tuple[int, int, int]


@dataclass(frozen=True, slots=True)
class Light:
    """A directional light. ``direction`` (3,) points from the scene toward the light (box
    frame, any length); ``diffuse`` is its Lambertian weight (a surface facing it is lit by
    ``diffuse`` on top of the scene's ambient); ``specular`` scales its highlights;
    ``shadow_strength`` is the share of the light on the pad that an instrument's shadow from this
    light removes (0..1), and ``penumbra_mm`` the width of that shadow's soft edge (small: hard)."""

    direction: tuple[float, float, float]
    diffuse: float
    shadow_strength: float
    penumbra_mm: float
    specular: float = 1.0

    def __post_init__(self) -> None:
        if not np.linalg.norm(self.direction) > 0:
            raise ValueError(f"a light's direction must not be zero, got {self.direction}")
        if self.direction[2] <= 0:
            raise ValueError(f"a light must shine from above the pad (z > 0), got {self.direction}")
        if self.diffuse < 0 or not 0 <= self.shadow_strength <= 1 or self.penumbra_mm <= 0:
            raise ValueError(
                "a light needs diffuse >= 0, shadow_strength in 0..1 and penumbra_mm > 0, got "
                f"{self.diffuse}, {self.shadow_strength}, {self.penumbra_mm}"
            )


@dataclass(frozen=True, slots=True)
class Distractor:
    """A static object on the pad that is not a band: an FLS peg (``kind`` "peg": an upright
    cylinder of ``radius_mm`` and ``height_mm`` standing on the pad, with a flat top) or a ring
    (``kind`` "ring": an annulus of outer ``radius_mm``, hole ``inner_radius_mm`` and thickness
    ``height_mm`` lying on the pad, shaded like a torus). ``centre_mm`` (x, y) is on the pad's
    top surface (z = 0), box frame mm; ``bgr`` its sRGB colour; ``like`` names the instrument
    whose band colour it copies (for the truth file)."""

    kind: Literal["peg", "ring"]
    centre_mm: tuple[float, float]
    radius_mm: float
    height_mm: float
    bgr: BGR
    inner_radius_mm: float = 0.0
    like: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("peg", "ring"):
            raise ValueError(f"a distractor is a 'peg' or a 'ring', got {self.kind!r}")
        if self.radius_mm <= 0 or self.height_mm <= 0:
            raise ValueError("a distractor needs a positive radius_mm and height_mm")
        if self.kind == "ring" and not 0 < self.inner_radius_mm < self.radius_mm:
            raise ValueError("a ring's inner_radius_mm must be between 0 and its radius_mm")


@dataclass(frozen=True, slots=True)
class SceneConfig:
    """What the renderer needs beyond the rig: the box, materials, light and sensor.

    Colours are sRGB BGR tuples; the light direction points from the scene toward the light.

    The key light is ``light_dir`` / ``diffuse`` / ``shadow_strength`` / ``shadow_penumbra_mm``;
    ``extra_lights`` adds more, each casting its own shadows (:attr:`lights` lists them all).
    ``band_bgr``: the tapes' true colours, one per instrument in the rig's order (empty: the
    centre of each marker's HSV range). The sensor: the image is formed in linear light, blurred
    by a Gaussian point-spread function of ``blur_sigma_px`` (0: none), scaled by
    ``2 ** exposure_stops`` and the per-channel ``white_balance`` gains (B, G, R), encoded with
    the tone curve ``v = lin ** (1 / gamma)``, then ``noise_sigma`` levels of sensor noise are
    added (JPEG comes after, in the video writer)."""

    box_half_x_mm: float = 200.0
    box_half_y_mm: float = 150.0
    box_top_z_mm: float = 270.0
    pad_thickness_mm: float = 10.0
    pad_bgr: BGR = (176, 150, 236)
    pad_texture_mm: float = 0.25  #: texel size of the pad's surface texture
    pad_texture_contrast: float = 0.07
    incision_bgr: BGR = (70, 40, 150)
    floor_bgr: BGR = (52, 50, 48)
    wall_bgr: BGR = (40, 38, 36)
    shaft_bgr: BGR = (62, 60, 58)
    jaw_bgr: BGR = (120, 120, 118)
    thread_bgr: BGR = (235, 235, 230)
    thread_diameter_mm: float = 0.45
    light_dir: tuple[float, float, float] = (0.25, -0.45, 0.86)
    ambient: float = 0.38
    diffuse: float = 0.62
    metal_specular: float = 0.55
    metal_shininess: float = 9.0
    tape_specular: float = 0.10
    tape_shininess: float = 12.0
    shadow_strength: float = 0.5  #: share of the light an instrument's shadow removes
    shadow_penumbra_mm: float = 0.8
    vignetting: float = 0.35  #: relative darkening at 90 degrees off axis (1 - v sin^2 theta)
    noise_sigma: float = 1.6  #: sensor noise, standard deviation in 8-bit levels
    jaw_length_mm: float = 10.0
    jaw_diameter_mm: float = 2.2
    extra_lights: tuple[Light, ...] = ()
    band_bgr: tuple[BGR, ...] = ()
    blur_sigma_px: float = 0.0
    exposure_stops: float = 0.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 2.2
    distractors: tuple[Distractor, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.blur_sigma_px <= 10.0:
            raise ValueError(f"blur_sigma_px must be in 0..10 px, got {self.blur_sigma_px}")
        if not 0.5 <= self.gamma <= 5.0:
            raise ValueError(f"gamma must be in 0.5..5, got {self.gamma}")
        if not all(g > 0 for g in self.white_balance) or len(self.white_balance) != 3:
            raise ValueError(f"white_balance must be 3 positive gains, got {self.white_balance}")
        if self.noise_sigma < 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma}")

    @property
    def lights(self) -> tuple[Light, ...]:
        """Every directional light: the key light first, then ``extra_lights``."""
        key = Light(self.light_dir, self.diffuse, self.shadow_strength, self.shadow_penumbra_mm)
        return (key, *self.extra_lights)


def default_camera(width: int = 1920, height: int = 1080) -> CameraConfig:
    """The default fisheye for a ``width`` x ``height`` sensor, posed above the pad: f = 900 px
    at 1920x1080, scaled with the sensor; a 4:3 sensor sees the 16:9 one's height."""
    if width <= 0 or height <= 0:
        raise ValueError(f"resolution must be positive, got {width}x{height}")
    # The same lens on any sensor: scaled so that the image never sees more than the 16:9
    # default in either direction (a 4:3 sensor crops the sides rather than showing the trocars).
    s = max(width / DEFAULT_RESOLUTION[0], height / DEFAULT_RESOLUTION[1])
    f = DEFAULT_FOCAL_PX_AT_1920 * s
    cx = (width - 1) / 2 + 3.2 * s
    cy = (height - 1) / 2 - 2.1 * s
    pose = look_at_pose(
        np.array(DEFAULT_CAMERA_CENTRE_MM),
        np.array(DEFAULT_CAMERA_TARGET_MM),
        DEFAULT_CAMERA_ROLL_RAD,
    )
    return CameraConfig(
        model="fisheye",
        width=width,
        height=height,
        K=((f, 0.0, cx), (0.0, f, cy), (0.0, 0.0, 1.0)),
        D=DEFAULT_FISHEYE_D,
        rvec=(float(pose.rvec[0]), float(pose.rvec[1]), float(pose.rvec[2])),
        tvec=(float(pose.t[0]), float(pose.t[1]), float(pose.t[2])),
    )


def default_rig(width: int = 1920, height: int = 1080, source: str = "rig.toml") -> Rig:
    """The built-in synthetic box trainer: a fisheye ~250 mm above a 160 x 120 mm pink pad, a
    blue band on the left instrument and a green one on the right (20 mm long, 5 mm shaft)."""
    instruments = []
    for name in ("left", "right"):
        low, high = PRESETS[DEFAULT_COLORS[name]]
        marker = MarkerConfig(
            hsv_low=low,
            hsv_high=high,
            length_mm=20.0,
            diameter_mm=5.0,
            tip_offset_mm=15.0,
            color=DEFAULT_COLORS[name],
        )
        half = (-80.0, 0.0) if name == "left" else (0.0, 80.0)
        region = ((half[0], -60.0), (half[1], -60.0), (half[1], 60.0), (half[0], 60.0))
        instruments.append(
            InstrumentConfig(
                name=name,
                trocar_mm=DEFAULT_TROCAR_MM[name],
                marker=marker,
                region=region,
                region_is_default=True,
            )
        )
    pad = PadConfig(width_mm=160.0, depth_mm=120.0, hsv_low=PAD_PRESET[0], hsv_high=PAD_PRESET[1])
    return Rig(
        camera=default_camera(width, height), pad=pad, instruments=tuple(instruments), source=source
    )
