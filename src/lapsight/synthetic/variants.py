"""Seeded variants of the synthetic box trainer: what real box trainers vary.

``draw_variant(n)`` returns variant ``n`` (any integer >= 0): the same ``n`` gives the same
variant on any machine (numpy's PCG64 seeded by ``SeedSequence([SALT, n, attempt])``, and every
number that goes into a rig or the scene rounded well above floating-point noise).

The numbering scheme
--------------------
The benchmark uses variants 0..23 (:data:`BENCHMARK_VARIANTS`). Slot ``n % 24`` of a fixed table
(:data:`SLOTS`) gives the image size, the camera model, where the trocars are and whether
distractors stand on the pad, so that those 24 cover the range evenly:

* resolution: 7 at 1920x1080, 8 at 1280x720, one each at 1600x900 and 1280x960 (17 at 1280x720
  or above), 4 at 640x480, one each at 960x540, 800x600 and 1024x768;
* camera: 12 fisheye (cv2.fisheye, equidistant, k1..k4), 12 pinhole (k1 k2 p1 p2 k3), both
  models at every common resolution;
* trocars: 8 in the side walls, 8 in the front wall, 8 in the lid;
* distractors (a peg and a ring of each band's colour near the pad's corners): 8 of them.

Variants n >= 24 reuse slot ``n % 24`` with their own random draws. Everything else is drawn
from the seeded generator:

* the lens: horizontal field of view 100-150 degrees (fisheye) or 70-110 (pinhole); a physical
  lens mapping r(theta) (pinhole: tan(beta theta) / beta, barrel distortion growing with the
  field of view; fisheye: between equisolid sin and stereographic tan) fitted, as a calibration
  would, by the model's polynomial over the image; the principal point a little off centre; a
  pinhole's tangential p1, p2 up to 8e-4. The model must be monotonic over the whole image
  (``CameraModel.covers_image``); beyond it a pinhole's polynomial often folds back, as real
  calibrations do;
* the camera 180-320 mm above the pad, tilted 0-15 degrees (mostly toward the far wall), rolled
  up to 4 degrees, with the whole pad in view;
* the pad 140-200 x 100-150 mm; the trocars 150-260 mm from the pad's centre horizontally
  (left x < 0, right x > 0, roughly mirror images), 10-220 mm high in a side wall, 40-220 mm in
  the front wall, 150-220 mm in the lid (the box's walls and top are placed around them);
* each band 10-25 mm long, 10-25 mm from the tip, taped 0-0.3 mm thick over a shaft of 5 mm
  (60 %), 3 or 10 mm (20 %) or anything in 3-10 mm (20 %), the same shaft for both;
* colours: a magenta-pink to salmon pad; two tape colours from blue, cyan, green, yellow, orange and
  purple, at least 20 hue steps (OpenCV's 0..179) from the pad's and 25 from each other;
* light: an ambient term and a key light 50-80 degrees high, and in half the variants a second
  light 35-70 degrees high with hard shadows; each light casts the shafts' shadows;
* optics and sensor: Gaussian blur sigma 0-1.2 px (in linear light), exposure -1..+1 stop about a
  level where the lit pad's brightest channel is 0.55 of full scale, white-balance gains 0.89-1.13
  on blue and red, a tone gamma of 1.9-2.5, vignetting, sensor noise 0.8-3 levels, JPEG 50-95.

Draws that a real set-up would not have are rejected and drawn again (``attempt`` + 1), in a
fixed order, so the result is still a function of ``n``: a camera model not valid over its image
or a lens fit off by more than 2 px; the pad not wholly in view (4 % margin) or smaller than 8 %
of the image; the camera outside the box; over the box-edges scenario
(:func:`~lapsight.synthetic.scenarios.fitted_box_edges`, seeded with ``n``) or the sweep:
a band within 30 mm of its trocar, a shaft within 30 mm of the camera centre, the two shafts
touching, a shaft through a distractor (its places are checked whether or not it is shown), and
on box-edges a band out of view (a corner off the image) in more than 15 % of the samples (4 per
second) or seen within 20 degrees of end-on in more than 30 % of them; and last, colour ranges
that do not tell the bands, the pad and the grey parts (shafts, jaws, floor, walls) apart.

The user's rig (``Variant.user_rig``, written as ``rig.toml``) is what a careful user would write:
the intrinsics exactly, no camera pose (it comes from the pad at run time), the true trocars, the
shaft's diameter (not the tape's), the band's true length and tip offset, the pad's size, and HSV
ranges that detect the bands and the pad (measured as ``lapsight colors sample`` would, on the
colours this variant's light, optics and sensor give them). The true rig (``Variant.true_rig``,
used to render) adds the camera pose and the band's true outer diameter
(``band_diameter_mm``); ``truth.toml`` (:func:`truth_toml`) holds that and everything else.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import tomlkit

from lapsight.camera import CameraModel, camera_from_config, look_at_pose, pose_from_config
from lapsight.rig import (
    CameraConfig,
    CameraModelName,
    InstrumentConfig,
    MarkerConfig,
    PadConfig,
    Rig,
    default_region,
)
from lapsight.synthetic.scenarios import fitted_box_edges, sweep
from lapsight.synthetic.scene import BGR, Distractor, Light, SceneConfig

__all__ = [
    "BENCHMARK_VARIANTS",
    "SLOTS",
    "Slot",
    "Variant",
    "draw_variant",
    "truth_toml",
    "variant_summary",
]

#: Any fixed number: changing it changes every variant.
SALT = 0x1A95_2012
#: The variants the benchmark uses: 0..23.
BENCHMARK_VARIANTS = 24
MAX_ATTEMPTS = 500


@dataclass(frozen=True, slots=True)
class Slot:
    """What slot ``n % 24`` fixes: the image size (px), the camera model, where the trocars are
    (``sides``, ``front`` or ``lid``) and whether distractors stand on the pad."""

    width: int
    height: int
    model: CameraModelName
    placement: str
    distractors: bool


def _slot(res: str, model: str, placement: str, distractors: bool = False) -> Slot:
    w, h = (int(v) for v in res.split("x"))
    name: CameraModelName = "fisheye" if model == "F" else "pinhole"
    return Slot(w, h, name, placement, distractors)


#: The fixed table of the benchmark's 24 slots (see the module docstring).
SLOTS: tuple[Slot, ...] = (
    _slot("1920x1080", "F", "sides"),
    _slot("1280x720", "P", "front"),
    _slot("640x480", "F", "lid"),
    _slot("1920x1080", "P", "sides", True),
    _slot("1280x720", "F", "front"),
    _slot("1600x900", "P", "lid", True),
    _slot("1920x1080", "F", "front"),
    _slot("640x480", "P", "sides", True),
    _slot("1280x720", "P", "lid"),
    _slot("1920x1080", "F", "lid"),
    _slot("1280x720", "F", "sides", True),
    _slot("960x540", "P", "front"),
    _slot("1920x1080", "P", "front"),
    _slot("1280x720", "F", "lid"),
    _slot("640x480", "F", "front", True),
    _slot("1920x1080", "F", "sides"),
    _slot("1280x720", "P", "sides"),
    _slot("1280x960", "F", "lid"),
    _slot("1920x1080", "P", "lid", True),
    _slot("640x480", "P", "front"),
    _slot("1280x720", "F", "front", True),
    _slot("800x600", "F", "sides"),
    _slot("1280x720", "P", "lid", True),
    _slot("1024x768", "P", "sides"),
)

#: Tape colours: name -> (hue, hue spread, S range, V range) of the tape's own (albedo) colour,
#: OpenCV HSV.
TAPES: dict[str, tuple[float, float, tuple[float, float], tuple[float, float]]] = {
    "blue": (110.0, 6.0, (190.0, 245.0), (150.0, 215.0)),
    "cyan": (92.0, 4.0, (180.0, 235.0), (150.0, 210.0)),
    "green": (62.0, 8.0, (170.0, 230.0), (130.0, 195.0)),
    "yellow": (27.0, 2.0, (190.0, 240.0), (190.0, 235.0)),
    "orange": (14.0, 2.0, (200.0, 245.0), (200.0, 240.0)),
    "purple": (140.0, 5.0, (140.0, 200.0), (120.0, 180.0)),
}
PAD_HUE_GAP = 20.0  #: least hue distance (OpenCV steps) between the pad and a tape
TAPE_HUE_GAP = 25.0  #: and between the two tapes
PAD_LEVEL = 0.55  #: the lit pad's brightest linear channel at exposure 0
# The user's HSV ranges: percentiles of the simulated colours, widened like `colors sample`.
_HSV_PCT = (1.0, 99.0)
_HUE_MARGIN = 5
_SV_MARGIN = 25
# Rejection thresholds (module docstring).
_LENS_FIT_PX = 2.0
_PAD_MARGIN = 0.04
_PAD_MIN_SHARE = 0.08
_BAND_MIN_INSERT_MM = 30.0
_OUT_OF_VIEW_MAX = 0.15
_END_ON_DEG = 20.0
_END_ON_MAX = 0.30
_CAMERA_CLEARANCE_MM = 30.0


@dataclass(frozen=True, slots=True)
class Variant:
    """One drawn box trainer.

    ``true_rig`` renders it (true camera pose, trocars and band diameters); ``user_rig`` is what
    a careful user would write (no pose, the shaft's diameter, measured colours); ``scene`` the
    box, materials, lights, distractors and sensor; ``jpeg_quality`` the video's. Derived
    figures: ``hfov_deg`` the horizontal field of view through the principal point, ``height_mm``
    the camera centre above the pad, ``tilt_deg`` the optical axis off the vertical,
    ``trocar_off_axis_deg`` each trocar's angle off the optical axis, ``tape_mm`` each tape's
    thickness, ``band_colors`` the tapes' names, ``attempts`` the draws made (rejected + 1),
    ``rejected`` why the rejected ones were. ``seed`` seeds the scenario and the renderer."""

    number: int
    description: str
    true_rig: Rig
    user_rig: Rig
    scene: SceneConfig
    jpeg_quality: int
    placement: str
    hfov_deg: float
    height_mm: float
    tilt_deg: float
    trocar_off_axis_deg: tuple[float, ...]
    tape_mm: tuple[float, ...]
    band_colors: tuple[str, ...]
    attempts: int
    rejected: tuple[str, ...]
    seed: int

    @property
    def has_distractors(self) -> bool:
        return bool(self.scene.distractors)

    @property
    def model(self) -> str:
        return self.true_rig.camera.model

    @property
    def resolution(self) -> tuple[int, int]:
        return self.true_rig.camera.width, self.true_rig.camera.height

    def resized(self, width: int, height: int) -> Variant:
        """The same box trainer and lens on a sensor resampled to ``width`` x ``height`` (for
        quick looks and tests; the benchmark uses the variant's own size)."""
        cam = camera_from_config(self.true_rig.camera).scaled(width, height)
        K = (_floats3(cam.K[0]), _floats3(cam.K[1]), _floats3(cam.K[2]))

        def rescale(rig: Rig) -> Rig:
            c = dataclasses.replace(rig.camera, width=width, height=height, K=K)
            return dataclasses.replace(rig, camera=c)

        return dataclasses.replace(
            self, true_rig=rescale(self.true_rig), user_rig=rescale(self.user_rig)
        )


def draw_variant(n: int, distractors: bool | None = None) -> Variant:
    """Variant ``n`` (>= 0): seeded and deterministic, see the module docstring.

    ``distractors`` overrides the slot's choice (True: pegs and rings on the pad, False: none);
    the rest of the variant does not change with it (their places are always drawn)."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"a variant number is an integer >= 0, got {n!r}")
    n = int(n)
    slot = SLOTS[n % len(SLOTS)]
    rejected: list[str] = []
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([SALT, n, attempt])
        draft = _draw(rng, n, slot)
        problem = _check(draft, n)
        if problem is None:
            user_rig = _user_rig(draft)
            problem = _color_problem(draft, user_rig)
        if problem is None:
            break
        rejected.append(problem)
    else:  # pragma: no cover - the ranges above make this practically impossible
        raise RuntimeError(f"variant {n}: no acceptable draw in {MAX_ATTEMPTS} attempts")
    keep = slot.distractors if distractors is None else bool(distractors)
    scene = draft.scene if keep else dataclasses.replace(draft.scene, distractors=())
    v = Variant(
        number=n,
        description="",
        true_rig=_true_rig_colors(draft, user_rig),
        user_rig=user_rig,
        scene=scene,
        jpeg_quality=draft.jpeg,
        placement=slot.placement,
        hfov_deg=draft.hfov_deg,
        height_mm=draft.height_mm,
        tilt_deg=draft.tilt_deg,
        trocar_off_axis_deg=draft.trocar_deg,
        tape_mm=draft.tape_mm,
        band_colors=draft.tapes,
        attempts=attempt + 1,
        rejected=tuple(rejected),
        seed=n,
    )
    return dataclasses.replace(v, description=_describe(v))


# ------------------------------------------------------------------------- drawing ----------------
@dataclass(frozen=True, slots=True)
class _Draft:
    rig: Rig  # the true rig, its markers' HSV ranges not measured yet (the whole of HSV)
    scene: SceneConfig
    jpeg: int
    hfov_deg: float
    height_mm: float
    tilt_deg: float
    trocar_deg: tuple[float, ...]
    tape_mm: tuple[float, ...]
    tapes: tuple[str, ...]
    lens_fit_px: float


def _r(x: float, nd: int = 6) -> float:
    """Rounded well above floating-point noise, so that every machine writes the same rig."""
    return float(round(float(x), nd))


def _r3(v: Sequence[float] | np.ndarray, nd: int) -> tuple[float, float, float]:
    """:func:`_r` of each of three numbers."""
    return (_r(v[0], nd), _r(v[1], nd), _r(v[2], nd))


def _floats3(v: np.ndarray) -> tuple[float, float, float]:
    """Three numbers (an array's first three) as a triple of floats."""
    return (float(v[0]), float(v[1]), float(v[2]))


def _scaled_bgr(level: float, scales: tuple[float, float, float]) -> BGR:
    """``round(level * s)`` for each of the three ``scales``: a colour."""
    return (round(level * scales[0]), round(level * scales[1]), round(level * scales[2]))


def _draw(rng: np.random.Generator, n: int, slot: Slot) -> _Draft:
    W, H = slot.width, slot.height
    # --- the lens and the intrinsics
    if slot.model == "fisheye":
        hfov = rng.uniform(102.0, 148.0)
        alpha = rng.uniform(-1.0, 1.0)  # < 0 toward equisolid, > 0 toward stereographic
    else:
        hfov = rng.uniform(72.0, 108.0)
        alpha = 1.0 - min(0.5, rng.uniform(0.6, 1.4) * (0.10 + 0.30 * (hfov - 70.0) / 40.0))
    lens = _Lens(slot.model, alpha)
    cx = (W - 1) / 2 + float(np.clip(rng.normal(0, 0.006), -0.015, 0.015)) * W
    cy = (H - 1) / 2 + float(np.clip(rng.normal(0, 0.006), -0.015, 0.015)) * H
    f = lens.focal_for(hfov, W, cx)
    aspect = 1.0 + rng.uniform(-0.003, 0.003)
    r_corner = max(math.hypot(x - cx, y - cy) for x in (-0.5, W - 0.5) for y in (-0.5, H - 0.5))
    coeffs, fit_px = lens.fit(f, r_corner / f)
    if slot.model == "pinhole":
        p1, p2 = rng.uniform(-8e-4, 8e-4, 2)
        D: tuple[float, ...] = (coeffs[0], coeffs[1], p1, p2, coeffs[2])
    else:
        D = tuple(coeffs)
    K = ((_r(f, 4), 0.0, _r(cx, 4)), (0.0, _r(f * aspect, 4), _r(cy, 4)), (0.0, 0.0, 1.0))
    D = tuple(_r(v, 10) for v in D)
    # --- the pad and the camera pose
    pad_w = rng.uniform(140.0, 200.0)
    pad_d = rng.uniform(100.0, min(150.0, 0.85 * pad_w))
    height = rng.uniform(180.0, 320.0)
    tilt = math.radians(rng.uniform(0.0, 15.0))
    psi = math.radians(rng.uniform(-35.0, 35.0))  # the lean's azimuth about the -y direction
    target = np.array([rng.uniform(-8.0, 8.0), rng.uniform(-6.0, 12.0), 0.0])
    lean = height * math.tan(tilt)
    C = target + np.array([lean * math.sin(psi), -lean * math.cos(psi), height])
    roll = math.radians(rng.uniform(-4.0, 4.0))
    pose = look_at_pose(C, target, roll)
    rvec = _r3(pose.rvec, 10)
    tvec = _r3(pose.t, 6)
    # --- the trocars
    left = _trocar(rng, slot.placement)
    right = np.array([-left[0], left[1], left[2]]) + rng.uniform(-8.0, 8.0, 3) * [1, 1, 0.8]
    right[2] = float(np.clip(right[2], 10.0, 220.0))
    trocars = {"left": left, "right": right}
    # --- the bands
    u = rng.random()
    shaft = 5.0 if u < 0.6 else float(rng.choice([3.0, 10.0])) if u < 0.8 else rng.uniform(3, 10)
    shaft = _r(shaft, 2)
    lengths = rng.uniform(10.0, 25.0, 2)
    offsets = rng.uniform(10.0, 25.0, 2)
    tapes_mm = [_r(t, 4) for t in rng.uniform(0.0, 0.3, 2)]
    # --- colours
    pad_hsv = (
        float(rng.uniform(150.0, 185.0)) % 180.0,
        float(rng.uniform(70.0, 140.0)),
        float(rng.uniform(185.0, 235.0)),
    )
    names = [k for k, (h, *_) in TAPES.items() if _hue_gap(h, pad_hsv[0]) >= PAD_HUE_GAP]
    first = str(rng.choice(names))
    names = [k for k in names if _hue_gap(TAPES[k][0], TAPES[first][0]) >= TAPE_HUE_GAP]
    second = str(rng.choice(names))
    tapes = (first, second)
    tape_bgr = tuple(_tape_bgr(rng, t) for t in tapes)
    pad_bgr = _hsv_bgr(pad_hsv)
    # --- light
    ambient = rng.uniform(0.25, 0.45)
    key_el, key_az = math.radians(rng.uniform(50.0, 80.0)), rng.uniform(0, 2 * math.pi)
    key = (ambient, _dir(key_el, key_az), rng.uniform(0.5, 0.8), rng.uniform(0.5, 2.0))
    lights = [key[1:]]
    if rng.random() < 0.5:
        el2, az2 = math.radians(rng.uniform(35.0, 70.0)), key_az + rng.uniform(0.5, 1.5) * math.pi
        lights.append((_dir(el2, az2), key[2] * rng.uniform(0.35, 0.8), rng.uniform(0.15, 0.4)))
    # Scale the light so that the lit pad's brightest linear channel is PAD_LEVEL.
    on_pad = ambient + sum(k * d[2] for d, k, _ in lights)
    g = PAD_LEVEL / (on_pad * float(np.max(_lin(pad_bgr))))
    light_objs = [
        Light(
            direction=_r3(d, 6),
            diffuse=_r(k * g, 6),
            shadow_strength=_r(0.9 * k * d[2] / on_pad, 6),
            penumbra_mm=_r(pen, 4),
        )
        for d, k, pen in lights
    ]
    # --- optics and sensor
    blur = rng.uniform(0.0, 1.2)
    exposure = rng.uniform(-1.0, 1.0)
    gamma = rng.uniform(1.9, 2.5)
    wb = (math.exp(rng.uniform(-0.12, 0.12)), 1.0, math.exp(rng.uniform(-0.12, 0.12)))
    noise = rng.uniform(0.8, 3.0)
    jpeg = int(rng.integers(50, 96))
    vignetting = rng.uniform(0.15, 0.45)
    # --- distractors: a peg and a ring of each tape's colour near the pad's corners
    corners = rng.permutation(4)
    distractors = []
    kinds: tuple[tuple[Literal["peg", "ring"], int], ...] = (
        ("peg", 0),
        ("peg", 1),
        ("ring", 0),
        ("ring", 1),
    )
    for k, (kind, j) in enumerate(kinds):
        sx, sy = ((-1, -1), (1, -1), (1, 1), (-1, 1))[int(corners[k])]
        if kind == "peg":
            R, h, inner = rng.uniform(2.0, 3.0), rng.uniform(18.0, 30.0), 0.0
        else:
            R = rng.uniform(7.0, 10.0)
            inner, h = R - rng.uniform(2.5, 4.0), rng.uniform(2.5, 4.0)
        inset = rng.uniform(8.0, 14.0) + R
        centre = (_r(sx * (pad_w / 2 - inset), 3), _r(sy * (pad_d / 2 - inset), 3))
        bgr = _jitter_bgr(rng, tapes[j])
        distractors.append(
            Distractor(
                kind=kind,
                centre_mm=centre,
                radius_mm=_r(R, 3),
                height_mm=_r(h, 3),
                bgr=bgr,
                inner_radius_mm=_r(inner, 3),
                like=("left", "right")[j],
            )
        )
    # --- the box around it all: trocars in its walls or lid, the camera inside
    Tx = max(abs(trocars["left"][0]), abs(trocars["right"][0]))
    Ty = max(abs(trocars["left"][1]), abs(trocars["right"][1]))
    half_x = Tx if slot.placement == "sides" else max(pad_w / 2 + rng.uniform(50, 90), Tx + 10)
    half_y = Ty if slot.placement == "front" else max(pad_d / 2 + rng.uniform(50, 90), Ty + 10)
    top = max(C[2], trocars["left"][2], trocars["right"][2]) + rng.uniform(5.0, 25.0)
    grey = rng.uniform(32.0, 60.0)
    shaft_grey = rng.uniform(30.0, 70.0)
    scene = SceneConfig(
        box_half_x_mm=_r(half_x, 3),
        box_half_y_mm=_r(half_y, 3),
        box_top_z_mm=_r(top, 3),
        pad_bgr=pad_bgr,
        incision_bgr=_scaled_bgr(0.45, pad_bgr),
        floor_bgr=_scaled_bgr(grey, (1.0, 0.97, 0.93)),
        wall_bgr=_scaled_bgr(0.8 * grey, (1.0, 0.97, 0.93)),
        light_dir=light_objs[0].direction,
        ambient=_r(ambient * g, 6),
        diffuse=light_objs[0].diffuse,
        shadow_strength=light_objs[0].shadow_strength,
        shadow_penumbra_mm=light_objs[0].penumbra_mm,
        extra_lights=tuple(light_objs[1:]),
        shaft_bgr=_scaled_bgr(shaft_grey, (1.0, 0.97, 0.95)),
        metal_specular=_r(0.55 * g * rng.uniform(0.35, 0.9), 6),
        tape_specular=_r(0.10 * g, 6),
        vignetting=_r(vignetting, 4),
        noise_sigma=_r(noise, 4),
        band_bgr=tape_bgr,
        blur_sigma_px=_r(blur, 4),
        exposure_stops=_r(exposure, 4),
        white_balance=_r3(wb, 4),
        gamma=_r(gamma, 4),
        distractors=tuple(distractors),
    )
    # --- the true rig (the HSV ranges are measured later, on this scene)
    instruments = []
    for j, name in enumerate(("left", "right")):
        T = _r3(trocars[name], 3)
        marker = MarkerConfig(
            hsv_low=(0, 0, 0),
            hsv_high=(179, 255, 255),
            length_mm=_r(lengths[j], 3),
            diameter_mm=shaft,
            tip_offset_mm=_r(offsets[j], 3),
            band_diameter_mm=_r(shaft + 2 * tapes_mm[j], 4),
        )
        pad_cfg = PadConfig(_r(pad_w, 2), _r(pad_d, 2))
        instruments.append(
            InstrumentConfig(
                name=name,
                trocar_mm=T,
                marker=marker,
                region=default_region(pad_cfg, T[0]),
                region_is_default=True,
            )
        )
    camera = CameraConfig(slot.model, W, H, K, D, rvec, tvec)
    rig = Rig(
        camera=camera, pad=PadConfig(_r(pad_w, 2), _r(pad_d, 2)), instruments=tuple(instruments)
    )
    cam = camera_from_config(camera)
    true_pose = pose_from_config(camera)
    assert true_pose is not None  # the camera has its rvec and tvec
    X = true_pose.to_camera(np.array([instruments[0].trocar_mm, instruments[1].trocar_mm]))
    off_axis = tuple(_r(math.degrees(math.atan2(math.hypot(x, y), z)), 2) for x, y, z in X)
    return _Draft(
        rig=rig,
        scene=scene,
        jpeg=jpeg,
        hfov_deg=_r(_measured_hfov(cam), 2),
        height_mm=_r(C[2], 2),
        tilt_deg=_r(math.degrees(tilt), 2),
        trocar_deg=off_axis,
        tape_mm=tuple(tapes_mm),
        tapes=tapes,
        lens_fit_px=fit_px,
    )


def _trocar(rng: np.random.Generator, placement: str) -> np.ndarray:
    """The left trocar (x < 0), box frame mm: in the left wall (a little toward the trainee),
    the front wall, or the lid over the pad's front-left, 150-260 mm from the centre."""
    if placement == "sides":
        rho = rng.uniform(150.0, 260.0)
        a = math.radians(rng.uniform(-10.0, 35.0))
        return np.array([-rho * math.cos(a), -rho * math.sin(a), rng.uniform(10.0, 220.0)])
    if placement == "front":
        x = rng.uniform(40.0, 110.0)
        rho = rng.uniform(max(150.0, x + 60.0), 240.0)
        return np.array([-x, -math.sqrt(rho * rho - x * x), rng.uniform(40.0, 220.0)])
    rho = rng.uniform(150.0, 220.0)
    a = math.radians(rng.uniform(35.0, 75.0))  # from the -y axis toward -x
    return np.array([-rho * math.sin(a), -rho * math.cos(a), rng.uniform(150.0, 220.0)])


def _dir(elevation: float, azimuth: float) -> tuple[float, float, float]:
    ce = math.cos(elevation)
    return (ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation))


def _hue_gap(a: float, b: float) -> float:
    """Distance of two OpenCV hues (0..179) around the hue circle."""
    d = abs(a - b) % 180.0
    return min(d, 180.0 - d)


def _hsv_bgr(hsv: tuple[float, float, float]) -> BGR:
    px = np.array([[[round(hsv[0]) % 180, round(hsv[1]), round(hsv[2])]]], np.uint8)
    b, g, r = cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0]
    return (int(b), int(g), int(r))


def _tape_bgr(rng: np.random.Generator, name: str) -> BGR:
    h, dh, (s0, s1), (v0, v1) = TAPES[name]
    return _hsv_bgr((h + rng.uniform(-dh, dh), rng.uniform(s0, s1), rng.uniform(v0, v1)))


def _jitter_bgr(rng: np.random.Generator, name: str) -> BGR:
    """A plastic of the tape's colour (another draw from the same colour's ranges)."""
    return _tape_bgr(rng, name)


def _lin(bgr) -> np.ndarray:
    return (np.asarray(bgr, np.float64) / 255.0) ** 2.2


class _Lens:
    """A physical lens mapping r(theta) (normalised image radius of a ray theta off the axis)
    and its fit by the camera model's polynomial.

    Pinhole: r = tan(beta theta) / beta with beta = ``alpha`` in (0, 1] (1: no distortion;
    smaller: more barrel). Fisheye: ``alpha`` in -1..1, beta = |alpha| / 2: alpha > 0 gives
    tan(beta theta) / beta (toward stereographic), alpha < 0 sin(beta theta) / beta (toward
    equisolid), 0 equidistant."""

    def __init__(self, model: str, alpha: float) -> None:
        self.model = model
        self.alpha = float(alpha)

    def r(self, theta: np.ndarray | float) -> np.ndarray:
        theta = np.asarray(theta, np.float64)
        if self.model == "pinhole":
            b = self.alpha
            return np.tan(b * theta) / b
        b = abs(self.alpha) / 2
        if b < 1e-6:
            return theta
        return np.tan(b * theta) / b if self.alpha > 0 else np.sin(b * theta) / b

    def theta(self, r: float) -> float:
        """The inverse mapping, by bisection (r is increasing in theta over 0..pi/2 for the
        pinhole family and 0..pi for the fisheye one)."""
        lo, hi = (
            0.0,
            (math.pi / 2 / max(self.alpha, 1e-3)) * 0.999 if self.model == "pinhole" else 3.1,
        )
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if float(self.r(mid)) < r:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def focal_for(self, hfov_deg: float, width: int, cx: float) -> float:
        """The focal length (px) for which the rays through the image's left and right edges
        (u = -0.5 and u = width - 0.5, on the principal row) span ``hfov_deg``."""
        target = math.radians(hfov_deg)
        f = (width / 2) / float(self.r(target / 2))
        for _ in range(40):  # HFOV decreases with f: a secant-free fixed point converges
            span = self.theta((cx + 0.5) / f) + self.theta((width - 0.5 - cx) / f)
            f *= (span / target) ** 1.5
            if abs(span - target) < 1e-9:
                break
        return f

    def fit(self, f: float, r_max: float) -> tuple[tuple[float, ...], float]:
        """The model's radial coefficients fitted to this lens over the image (normalised
        radius up to ``r_max``, 2 % beyond), by linear least squares on the pixel error, as a
        calibration would: pinhole r_d = r (1 + k1 r^2 + k2 r^4 + k3 r^6), r = tan theta;
        fisheye theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8). Returns the coefficients
        and the fit's largest error in pixels."""
        th = np.linspace(1e-4, self.theta(r_max * 1.02), 400)
        target = self.r(th)
        if self.model == "pinhole":
            x = np.tan(th)
            A = np.stack([x**3, x**5, x**7], axis=1)
        else:
            x = th
            A = np.stack([x**3, x**5, x**7, x**9], axis=1)
        k, *_ = np.linalg.lstsq(A, target - x, rcond=None)
        err = float(np.abs(A @ k + x - target).max() * f)
        return tuple(float(v) for v in k), err


def _measured_hfov(cam: CameraModel) -> float:
    """Degrees between the rays through the left and right image edges on the principal row."""
    rays = cam.unproject(np.array([[-0.5, cam.cy], [cam.width - 0.5, cam.cy]]))
    return math.degrees(math.acos(float(np.clip(rays[0] @ rays[1], -1, 1))))


# ------------------------------------------------------------------------- checks -----------------
def _check(draft: _Draft, n: int) -> str | None:
    """Why this draw is not a set-up a real box would have, or None."""
    rig, sc = draft.rig, draft.scene
    cam = camera_from_config(rig.camera)
    pose = pose_from_config(rig.camera)
    assert pose is not None  # a draft's rig has the camera's pose
    if draft.lens_fit_px > _LENS_FIT_PX:
        return f"the lens fit is off by {draft.lens_fit_px:.2f} px"
    if not cam.covers_image():
        return "the camera model folds back inside the image"
    # The pad wholly in view, with a margin, and not tiny.
    hx, hy = rig.pad.width_mm / 2, rig.pad.depth_mm / 2
    s = np.linspace(-1.0, 1.0, 9)
    edge = np.concatenate(
        [np.stack([s * hx, np.full(9, sgn * hy)], 1) for sgn in (-1, 1)]
        + [np.stack([np.full(9, sgn * hx), s * hy], 1) for sgn in (-1, 1)]
    )
    uv = cam.project_box(np.column_stack([edge, np.zeros(len(edge))]), pose)
    margin = _PAD_MARGIN * min(cam.width, cam.height)
    if not cam.in_image(uv, margin).all():
        return "the pad is not wholly in view"
    quad = cam.project_box(np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]]), pose)
    if cv2.contourArea(quad.astype(np.float32)) < _PAD_MIN_SHARE * cam.width * cam.height:
        return "the pad is too small in the image"
    C = pose.centre_box
    if abs(C[0]) >= sc.box_half_x_mm - 5 or abs(C[1]) >= sc.box_half_y_mm - 5:
        return "the camera is outside the box"
    # The sweep as first drawn (no touches): a later revision of it leaves variant N as it was.
    for scenario in (fitted_box_edges(rig, n), sweep(rig, n, touches=False)):
        t = np.arange(0.0, scenario.duration_s, 0.25)
        tips = {i.name: scenario.tip_positions(i.name, t) for i in rig.instruments}
        shafts = {}
        for ins in rig.instruments:
            m = ins.marker
            T = np.asarray(ins.trocar_mm)
            tip = tips[ins.name]
            v = tip - T
            L = np.linalg.norm(v, axis=1)
            d = v / L[:, None]
            shafts[ins.name] = (T, tip, m.band_prior_mm / 2)
            if (L - m.tip_offset_mm - m.length_mm).min() < _BAND_MIN_INSERT_MM:
                return f"{scenario.name}: the {ins.name} band comes within 30 mm of its trocar"
            if _segment_distance(C[None, :], T[None, :], tip).min() < _CAMERA_CLEARANCE_MM:
                return f"{scenario.name}: the {ins.name} shaft passes by the camera"
            if scenario.name != "box-edges":
                continue
            Ed = tip - m.tip_offset_mm * d
            Ep = Ed - m.length_mm * d
            r = m.band_prior_mm / 2
            pts = []
            for E, signs in ((Ed, (1, -1)), (Ep, (-1, 1))):
                nn = np.cross(d, E - C)
                nn /= np.linalg.norm(nn, axis=1, keepdims=True)
                pts += [E + sg * r * nn for sg in signs]
            uv = cam.project_box(np.stack(pts, 1).reshape(-1, 3), pose).reshape(-1, 4, 2)
            seen = cam.in_image(uv.reshape(-1, 2), 2.0).reshape(-1, 4).all(axis=1)
            if 1.0 - seen.mean() > _OUT_OF_VIEW_MAX:
                share = 100 * (1 - seen.mean())
                return f"the {ins.name} band is out of view {share:.0f} % of the time"
            sight = 0.5 * (Ed + Ep) - C
            sight /= np.linalg.norm(sight, axis=1, keepdims=True)
            sin_a = np.linalg.norm(np.cross(d, sight), axis=1)
            end_on = sin_a < math.sin(math.radians(_END_ON_DEG))
            if end_on.mean() > _END_ON_MAX:
                return f"the {ins.name} band is seen end-on {100 * end_on.mean():.0f} % of the time"
        (T0, tip0, r0), (T1, tip1, r1) = shafts.values()
        if _segments_distance(T0, tip0, T1, tip1).min() < r0 + r1 + 1.0:
            return f"{scenario.name}: the shafts touch"
        for dsc in sc.distractors:
            for T, tip, r in shafts.values():
                if _hits_distractor(T, tip, r, dsc):
                    return f"{scenario.name}: a shaft passes through a {dsc.kind}"
    return None


def _segment_distance(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distances (N,) of points P from segments A-B (broadcast (N, 3))."""
    AB = B - A
    t = np.clip(np.einsum("ij,ij->i", P - A, AB) / np.einsum("ij,ij->i", AB, AB), 0.0, 1.0)
    return np.linalg.norm(P - (A + t[:, None] * AB), axis=1)


def _segments_distance(A0, B0, A1, B1) -> np.ndarray:
    """Least distances (N,) between segments A0-B0[k] and A1-B1[k] (A fixed (3,), B (N, 3)),
    by sampling the first one densely and measuring each sample's distance to the second."""
    s = np.linspace(0.0, 1.0, 41)
    P = A0[None, None, :] + s[None, :, None] * (B0 - A0)[:, None, :]  # (N, 41, 3)
    N = P.shape[0]
    A = np.broadcast_to(A1, (N, 41, 3)).reshape(-1, 3)
    B = np.repeat(B1, 41, axis=0)
    return _segment_distance(P.reshape(-1, 3), A, B).reshape(N, 41).min(axis=1)


def _hits_distractor(T: np.ndarray, tip: np.ndarray, r: float, dsc: Distractor) -> bool:
    """Does a shaft (trocar T (3,), tips (N, 3), radius r) pass within 1 mm of a distractor's
    bounding cylinder?"""
    s = np.linspace(0.0, 1.0, 61)
    P = T[None, None, :] + s[None, :, None] * (tip - T)[:, None, :]
    low = P[..., 2] <= dsc.height_mm + r + 1.0
    rho = np.hypot(P[..., 0] - dsc.centre_mm[0], P[..., 1] - dsc.centre_mm[1])
    return bool((low & (rho < dsc.radius_mm + r + 1.0)).any())


# ------------------------------------------------------------------------- the user's rig ---------
def _user_rig(draft: _Draft) -> Rig:
    """What a careful user writes: no pose, the shaft's diameter, measured colour ranges."""
    rig, scene = draft.rig, draft.scene
    cam = camera_from_config(rig.camera)
    samples = {
        ins.name: _band_colors(scene, scene.band_bgr[j], cam, seed=j)
        for j, ins in enumerate(rig.instruments)
    }
    pad = _pad_colors(scene, cam)
    ranges = {name: _hsv_range(px) for name, px in samples.items()}
    instruments = []
    for ins in rig.instruments:
        low, high = ranges[ins.name]
        m = dataclasses.replace(ins.marker, hsv_low=low, hsv_high=high, band_diameter_mm=None)
        instruments.append(dataclasses.replace(ins, marker=m))
    pad_low, pad_high = _hsv_range(pad)
    pad_cfg = dataclasses.replace(rig.pad, hsv_low=pad_low, hsv_high=pad_high)
    camera = dataclasses.replace(rig.camera, rvec=None, tvec=None)
    return Rig(camera=camera, pad=pad_cfg, instruments=tuple(instruments))


def _true_rig_colors(draft: _Draft, user: Rig) -> Rig:
    """The true rig with the user's (measured) colour ranges: the renderer ignores them (the
    scene's ``band_bgr`` is the tapes' true colour) but the true rig stays a rig that tracks."""
    instruments = tuple(
        dataclasses.replace(
            ins,
            marker=dataclasses.replace(
                ins.marker, hsv_low=u.marker.hsv_low, hsv_high=u.marker.hsv_high
            ),
        )
        for ins, u in zip(draft.rig.instruments, user.instruments, strict=True)
    )
    return dataclasses.replace(draft.rig, pad=user.pad, instruments=instruments)


def _sensor(scene: SceneConfig, lin: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Linear colours (N, 3) -> uint8 BGR (N, 3) as the renderer's sensor makes them: gain,
    tone curve, sensor noise."""
    gain = 2.0**scene.exposure_stops * np.asarray(scene.white_balance)
    v = np.clip(lin * gain, 0.0, 1.0) ** (1.0 / scene.gamma) * 255.0
    v += rng.normal(0.0, scene.noise_sigma, v.shape)
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)


def _shading(scene: SceneConfig, rng: np.random.Generator, N: int, up_only: bool) -> np.ndarray:
    """(N,) ambient + diffuse shading of random surface normals (facing up for the pad, any
    direction toward the camera's hemisphere for a band), with shadows now and then."""
    if up_only:
        n = np.tile([0.0, 0.0, 1.0], (N, 1))
    else:
        n = rng.normal(size=(N, 3))
        n[:, 2] = np.abs(n[:, 2])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    shade = np.full(N, scene.ambient)
    for li in scene.lights:
        L = np.asarray(li.direction) / np.linalg.norm(li.direction)
        shadowed = rng.random(N) < (0.25 if up_only else 0.0)
        # A full shadow removes 0.9 of that light (its shadow_strength is 0.9 of its share).
        shade += li.diffuse * np.clip(n @ L, 0, None) * np.where(shadowed, 0.1, 1.0)
    return shade


def _vignette(scene: SceneConfig, cam: CameraModel, rng: np.random.Generator, N: int) -> np.ndarray:
    sin2 = np.sin(rng.uniform(0.0, 0.85 * cam.image_angle_rad, N)) ** 2
    return 1.0 - scene.vignetting * sin2


def _band_colors(scene: SceneConfig, bgr: BGR, cam: CameraModel, seed: int) -> np.ndarray:
    """The colours (N, 3) uint8 BGR a tape of colour ``bgr`` takes in this scene's images."""
    rng = np.random.default_rng([SALT, 77, seed])
    N = 4000
    shade = _shading(scene, rng, N, up_only=False)
    spec = scene.tape_specular * rng.uniform(0.0, 0.35, N)
    lin = (_lin(bgr)[None, :] * shade[:, None] + spec[:, None]) * _vignette(scene, cam, rng, N)[
        :, None
    ]
    return _sensor(scene, lin, rng)


def _pad_colors(scene: SceneConfig, cam: CameraModel) -> np.ndarray:
    """The colours (N, 3) uint8 BGR of the pad in this scene's images (mottled, lit, shadowed
    now and then)."""
    rng = np.random.default_rng([SALT, 78])
    N = 4000
    shade = _shading(scene, rng, N, up_only=True)
    mottle = 1.0 + rng.normal(0.0, scene.pad_texture_contrast, N)
    lin = _lin(scene.pad_bgr)[None, :] * (shade * mottle)[:, None]
    lin += 0.04 * rng.uniform(0.0, 0.3, N)[:, None]
    lin *= _vignette(scene, cam, rng, N)[:, None]
    return _sensor(scene, lin, rng)


def _hsv_range(bgr: np.ndarray) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """A robust inclusive OpenCV HSV range of colours (N, 3) uint8 BGR: hue about its circular
    mean, the 1st-99th percentiles widened by 5 hue steps and 25 levels of S and V (as
    ``lapsight colors sample`` measures a band)."""
    hsv = cv2.cvtColor(bgr.reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3).astype(np.float64)
    ang = hsv[:, 0] * (2 * np.pi / 180.0)
    mean_h = (math.degrees(math.atan2(np.sin(ang).mean(), np.cos(ang).mean())) / 2.0) % 180.0
    dh = (hsv[:, 0] - mean_h + 90.0) % 180.0 - 90.0
    lo_h = mean_h + np.percentile(dh, _HSV_PCT[0]) - _HUE_MARGIN
    hi_h = mean_h + np.percentile(dh, _HSV_PCT[1]) + _HUE_MARGIN
    lo_s, hi_s = np.percentile(hsv[:, 1], _HSV_PCT)
    lo_v, hi_v = np.percentile(hsv[:, 2], _HSV_PCT)
    low = (
        math.floor(lo_h) % 180,
        int(max(0, lo_s - _SV_MARGIN)),
        int(max(0, lo_v - _SV_MARGIN)),
    )
    high = (
        math.ceil(hi_h) % 180,
        int(min(255, hi_s + _SV_MARGIN)),
        int(min(255, hi_v + _SV_MARGIN)),
    )
    return low, high


def _metal_colors(scene: SceneConfig, cam: CameraModel) -> np.ndarray:
    """Colours (N, 3) uint8 BGR of what is grey in the images: shafts, jaws (with highlights),
    the floor and the walls."""
    rng = np.random.default_rng([SALT, 79])
    N = 3000
    greys = [scene.shaft_bgr, scene.jaw_bgr, scene.floor_bgr, scene.wall_bgr]
    albedo = np.array([_lin(greys[k]) for k in rng.integers(0, 4, N)])
    shade = _shading(scene, rng, N, up_only=False)
    spec = scene.metal_specular * rng.uniform(0.0, 1.0, N) ** 4
    lin = (albedo * shade[:, None] + spec[:, None]) * _vignette(scene, cam, rng, N)[:, None]
    return _sensor(scene, lin, rng)


def _share_in(bgr: np.ndarray, low, high) -> float:
    """The share of colours (N, 3) uint8 BGR inside an inclusive HSV range (hue may wrap)."""
    hsv = cv2.cvtColor(bgr.reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)
    h, sat, val = hsv[:, 0].astype(int), hsv[:, 1].astype(int), hsv[:, 2].astype(int)
    hue = (h >= low[0]) | (h <= high[0]) if low[0] > high[0] else (h >= low[0]) & (h <= high[0])
    ok = hue & (sat >= low[1]) & (sat <= high[1]) & (val >= low[2]) & (val <= high[2])
    return float(ok.mean())


def _color_problem(draft: _Draft, user: Rig) -> str | None:
    """Do the measured ranges tell the bands, the pad and the grey parts apart?"""
    scene = draft.scene
    cam = camera_from_config(draft.rig.camera)
    bands = {
        ins.name: _band_colors(scene, scene.band_bgr[j], cam, seed=100 + j)
        for j, ins in enumerate(user.instruments)
    }
    pad = _pad_colors(scene, cam)
    grey = _metal_colors(scene, cam)
    for ins in user.instruments:
        lo, hi = ins.marker.hsv_low, ins.marker.hsv_high
        if _share_in(bands[ins.name], lo, hi) < 0.97:
            return f"the {ins.name} band's range misses its own colours"
        others = [px for name, px in bands.items() if name != ins.name] + [pad, grey]
        if max(_share_in(px, lo, hi) for px in others) > 0.002:
            return f"the {ins.name} band's colour range takes in other things"
    lo, hi = user.pad.hsv_range
    if max(_share_in(px, lo, hi) for px in [*bands.values(), grey]) > 0.005:
        return "the pad's colour range takes in other things"
    return None


# ------------------------------------------------------------------------- reporting --------------


def variant_summary(v: Variant) -> dict[str, str]:
    """One row of the variant table: short strings by column name (units in the names).

    ``trocars``: where, how far from the pad's centre horizontally and how high (mm), and the
    largest angle off the optical axis; ``bands``: each tape's colour, length + tip offset (mm),
    then the shaft's diameter; ``tape``: each tape's thickness (mm)."""
    sc = v.scene
    m = [ins.marker for ins in v.true_rig.instruments]
    T = [ins.trocar_mm for ins in v.true_rig.instruments]
    rho = [math.hypot(t[0], t[1]) for t in T]
    pegs = sum(d.kind == "peg" for d in sc.distractors)
    rings = sum(d.kind == "ring" for d in sc.distractors)
    return {
        "n": str(v.number),
        "camera": v.model,
        "size": f"{v.resolution[0]}x{v.resolution[1]}",
        "hfov deg": f"{v.hfov_deg:.0f}",
        "height mm": f"{v.height_mm:.0f}",
        "tilt deg": f"{v.tilt_deg:.1f}",
        "trocars": (
            f"{v.placement} {min(rho):.0f}-{max(rho):.0f} mm, "
            f"z {min(t[2] for t in T):.0f}-{max(t[2] for t in T):.0f}, "
            f"{max(v.trocar_off_axis_deg):.0f}° off axis"
        ),
        "bands": " / ".join(
            f"{c} {mk.length_mm:.0f}+{mk.tip_offset_mm:.0f}"
            for c, mk in zip(v.band_colors, m, strict=True)
        )
        + f" on {m[0].diameter_mm:g}",
        "tape mm": "/".join(f"{t:.2f}" for t in v.tape_mm),
        "blur px": f"{sc.blur_sigma_px:.2f}",
        "EV": f"{sc.exposure_stops + 0.0:+.1f}".replace("-0.0", "+0.0"),
        "jpeg": str(v.jpeg_quality),
        "lights": str(len(sc.lights)),
        "distractors": f"{pegs} pegs {rings} rings" if sc.distractors else "-",
    }


def _describe(v: Variant) -> str:
    r = variant_summary(v)
    places = {"sides": "the side walls", "front": "the front wall", "lid": "the lid"}
    T = [ins.trocar_mm for ins in v.true_rig.instruments]
    rho = [math.hypot(t[0], t[1]) for t in T]
    bands = " and ".join(
        f"{c} {ins.marker.length_mm:.1f} mm long {ins.marker.tip_offset_mm:.1f} mm from the tip"
        for c, ins in zip(v.band_colors, v.true_rig.instruments, strict=True)
    )
    return (
        f"variant {v.number}: {v.model} {r['size']}, HFOV {v.hfov_deg:.0f} deg, camera "
        f"{v.height_mm:.0f} mm above the pad, tilted {v.tilt_deg:.1f} deg; trocars in "
        f"{places[v.placement]}, {min(rho):.0f}-{max(rho):.0f} mm from the centre, "
        f"{min(t[2] for t in T):.0f}-{max(t[2] for t in T):.0f} mm high, up to "
        f"{max(v.trocar_off_axis_deg):.0f} deg off axis; pad {v.true_rig.pad.width_mm:.0f} x "
        f"{v.true_rig.pad.depth_mm:.0f} mm; bands {bands}, on a "
        f"{v.true_rig.instruments[0].marker.diameter_mm:g} mm shaft, tape {r['tape mm']} mm; "
        f"blur {r['blur px']} px, exposure {r['EV']} EV, gamma {v.scene.gamma:.2f}, JPEG "
        f"{r['jpeg']}; {r['lights']} light{'s' if r['lights'] != '1' else ''}; distractors: "
        f"{r['distractors'] if v.has_distractors else 'none'}"
    )


def truth_toml(v: Variant, session: dict[str, object] | None = None) -> str:
    """The exact truth of a variant that its user rig lacks, as TOML (docs/formats.md,
    truth.toml): the camera's true pose, each instrument's true trocar and band diameter, the
    light, optics and sensor, the distractors, and ``session`` (scenario, fps...) if given."""
    sc = v.scene
    cam = v.true_rig.camera
    pose = pose_from_config(cam)
    # A variant's true rig has the camera's pose.
    assert pose is not None and cam.rvec is not None and cam.tvec is not None
    doc = tomlkit.document()
    doc.add(tomlkit.comment(f"The exact truth of lapsight synth --variant {v.number}."))
    doc.add(tomlkit.comment("rig.toml holds what a user would know; this file the rest."))
    doc.add(tomlkit.nl())
    t = tomlkit.table()
    t.add("number", v.number)
    t.add("description", v.description)
    t.add("attempts", v.attempts)
    doc.add("variant", t)
    if session:
        t = tomlkit.table()
        for k, val in session.items():
            t.add(k, val)
        doc.add("session", t)
    t = tomlkit.table()
    t.add("model", cam.model)
    t.add("width", cam.width)
    t.add("height", cam.height)
    t.add("K", [list(row) for row in cam.K])
    t.add("D", list(cam.D))
    t.add("rvec", list(cam.rvec))
    t.add("tvec", list(cam.tvec))
    t.add("centre_mm", [_r(c, 4) for c in pose.centre_box])
    t.add("hfov_deg", v.hfov_deg)
    t.add("height_mm", v.height_mm)
    t.add("tilt_deg", v.tilt_deg)
    doc.add("camera", t)
    t = tomlkit.table()
    t.add("width_mm", v.true_rig.pad.width_mm)
    t.add("depth_mm", v.true_rig.pad.depth_mm)
    t.add("bgr", list(sc.pad_bgr))
    doc.add("pad", t)
    t = tomlkit.table()
    t.add("half_x_mm", sc.box_half_x_mm)
    t.add("half_y_mm", sc.box_half_y_mm)
    t.add("top_z_mm", sc.box_top_z_mm)
    doc.add("box", t)
    arr = tomlkit.aot()
    for j, ins in enumerate(v.true_rig.instruments):
        m = ins.marker
        it = tomlkit.table()
        it.add("name", ins.name)
        it.add("trocar_mm", list(ins.trocar_mm))
        it.add("trocar_off_axis_deg", v.trocar_off_axis_deg[j])
        it.add("shaft_diameter_mm", m.diameter_mm)
        it.add("band_diameter_mm", m.band_prior_mm)
        it.add("tape_thickness_mm", _r((m.band_prior_mm - m.diameter_mm) / 2, 4))
        it.add("length_mm", m.length_mm)
        it.add("tip_offset_mm", m.tip_offset_mm)
        it.add("tape_colour", v.band_colors[j])
        it.add("tape_bgr", list(sc.band_bgr[j]))
        arr.append(it)
    doc.add("instruments", arr)
    t = tomlkit.table()
    t.add("blur_sigma_px", sc.blur_sigma_px)
    t.add("exposure_stops", sc.exposure_stops)
    t.add("white_balance_bgr", list(sc.white_balance))
    t.add("gamma", sc.gamma)
    t.add("vignetting", sc.vignetting)
    t.add("noise_sigma", sc.noise_sigma)
    t.add("jpeg_quality", v.jpeg_quality)
    doc.add("optics", t)
    t = tomlkit.table()
    t.add("ambient", sc.ambient)
    t.add("metal_specular", sc.metal_specular)
    t.add("tape_specular", sc.tape_specular)
    doc.add("lighting", t)
    arr = tomlkit.aot()
    for li in sc.lights:
        it = tomlkit.table()
        it.add("direction", list(li.direction))
        it.add("diffuse", li.diffuse)
        it.add("shadow_strength", li.shadow_strength)
        it.add("penumbra_mm", li.penumbra_mm)
        arr.append(it)
    doc.add("lights", arr)
    if sc.distractors:
        arr = tomlkit.aot()
        for dsc in sc.distractors:
            it = tomlkit.table()
            it.add("kind", dsc.kind)
            it.add("like", dsc.like)
            it.add("bgr", list(dsc.bgr))
            it.add("centre_mm", [*dsc.centre_mm, 0.0])
            it.add("radius_mm", dsc.radius_mm)
            it.add("height_mm", dsc.height_mm)
            if dsc.kind == "ring":
                it.add("inner_radius_mm", dsc.inner_radius_mm)
            arr.append(it)
        doc.add("distractors", arr)
    return tomlkit.dumps(doc)
