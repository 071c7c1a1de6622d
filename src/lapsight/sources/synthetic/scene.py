"""The synthetic box trainer's fixed parts: the default rig, the box, materials and light.

Everything here is in the box frame (origin at the centre of the pad's top surface, x to the
trainee's right, y away from the trainee, z up, millimetres) and in sRGB 0..255 colours, BGR
order as OpenCV stores images.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True, slots=True)
class SceneConfig:
    """What the renderer needs beyond the rig: the box, materials, light and sensor.

    Colours are sRGB BGR tuples; the light direction points from the scene toward the light."""

    box_half_x_mm: float = 200.0
    box_half_y_mm: float = 150.0
    box_top_z_mm: float = 270.0
    pad_thickness_mm: float = 10.0
    pad_bgr: tuple[int, int, int] = (176, 150, 236)
    pad_texture_mm: float = 0.25  #: texel size of the pad's surface texture
    pad_texture_contrast: float = 0.07
    floor_bgr: tuple[int, int, int] = (52, 50, 48)
    wall_bgr: tuple[int, int, int] = (40, 38, 36)
    shaft_bgr: tuple[int, int, int] = (62, 60, 58)
    jaw_bgr: tuple[int, int, int] = (120, 120, 118)
    thread_bgr: tuple[int, int, int] = (235, 235, 230)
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
        rvec=tuple(float(v) for v in pose.rvec),
        tvec=tuple(float(v) for v in pose.t),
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
