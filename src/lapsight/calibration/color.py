"""Colour set-up: measure each band's and the pad's HSV in the first frames, write robust ranges
into the rig, and keep a library of colour profiles matched to a new set-up by its pad colour
(the paper's lighting database and minimum-distance selection).

A band is sampled inside its detected outline (the rig's current colours find it), or in a
50 x 50 px square about a point the user gives (``--at left:812,604``), as the paper sampled its
database; the pad in the pad's image (with a camera pose) away from the instruments, or in a
square about a given point.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import tomlkit

from lapsight.camera import camera_from_config, pose_from_config
from lapsight.colors import HSV
from lapsight.errors import LapsightError, OutputError
from lapsight.rig import Rig

SQUARE_PX = 50
HUE_MARGIN = 4
SV_MARGIN = 25
LOW_PCT, HIGH_PCT = 2.0, 98.0


class ColorError(LapsightError):
    """The colours could not be measured (nothing found, a point off the image...)."""

    exit_code = 1


@dataclass(frozen=True, slots=True)
class ColorStats:
    """HSV statistics of sampled pixels: the robust range (inclusive, hue may wrap) and the
    circular mean (H in 0..179, S, V in 0..255) and the pixel count."""

    low: HSV
    high: HSV
    mean: tuple[float, float, float]
    n: int


def hsv_stats(hsv_pixels: np.ndarray) -> ColorStats:
    """Robust range of (N, 3) uint8 HSV pixels: the 2nd-98th percentiles, widened by a margin
    (4 hue steps, 25 levels of S and V). Hue is treated as an angle: the range is centred on the
    circular mean, so a red tape across hue 0 gets a wrapping range."""
    px = np.asarray(hsv_pixels, np.float64).reshape(-1, 3)
    if len(px) < 20:
        raise ColorError(f"only {len(px)} pixels to measure; sample a larger region")
    ang = px[:, 0] * (2 * np.pi / 180.0)
    mean_h = (np.degrees(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean())) / 2.0) % 180.0
    dh = (px[:, 0] - mean_h + 90.0) % 180.0 - 90.0  # hue offsets from the mean, -90..90
    lo_h = mean_h + np.percentile(dh, LOW_PCT) - HUE_MARGIN
    hi_h = mean_h + np.percentile(dh, HIGH_PCT) + HUE_MARGIN
    lo_s, hi_s = np.percentile(px[:, 1], [LOW_PCT, HIGH_PCT])
    lo_v, hi_v = np.percentile(px[:, 2], [LOW_PCT, HIGH_PCT])
    low = (int(np.floor(lo_h)) % 180, int(max(0, lo_s - SV_MARGIN)), int(max(0, lo_v - SV_MARGIN)))
    high = (
        int(np.ceil(hi_h)) % 180,
        int(min(255, hi_s + SV_MARGIN)),
        int(min(255, hi_v + SV_MARGIN)),
    )
    if hi_h - lo_h >= 179:  # grey-ish: every hue
        low, high = (0, low[1], low[2]), (179, high[1], high[2])
    mean = (float(mean_h), float(px[:, 1].mean()), float(px[:, 2].mean()))
    return ColorStats(low=low, high=high, mean=mean, n=len(px))


def _square(image: np.ndarray, x: float, y: float, what: str) -> np.ndarray:
    h, w = image.shape[:2]
    if not (0 <= x < w and 0 <= y < h):
        raise ColorError(f"{what}: the point ({x:g}, {y:g}) is off the {w}x{h} image")
    r = SQUARE_PX // 2
    x0, y0 = max(0, int(x) - r), max(0, int(y) - r)
    return image[y0 : y0 + SQUARE_PX, x0 : x0 + SQUARE_PX]


def sample_colors(
    frames: list[np.ndarray], rig: Rig, points: dict[str, tuple[float, float]] | None = None
) -> dict[str, ColorStats]:
    """Measure every instrument's band and the pad ("pad") in ``frames`` (BGR)."""
    from lapsight.processing import FrameProcessor
    from lapsight.tracking.tracker import DETECTED

    points = points or {}
    unknown = set(points) - {i.name for i in rig.instruments} - {"pad"}
    if unknown:
        names = ", ".join([i.name for i in rig.instruments] + ["pad"])
        raise ColorError(f"--at names {', '.join(sorted(unknown))}, but the rig has {names}")
    band_px: dict[str, list[np.ndarray]] = {i.name: [] for i in rig.instruments}
    pad_px: list[np.ndarray] = []
    proc = FrameProcessor(rig, estimator=None)  # the 2D stage alone: no pose needed
    cam = camera_from_config(rig.camera)
    pose = pose_from_config(rig.camera)
    for k, img in enumerate(frames):
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        obs = proc.track(img, k / 25.0)
        covered = np.zeros(img.shape[:2], np.uint8)
        for ob in obs:
            if np.isfinite(ob.corners_px).all():
                # The instrument and its surroundings are not pad.
                c = ob.corners_px.mean(axis=0)
                cv2.circle(
                    covered,
                    (int(c[0]), int(c[1])),
                    int(np.ptp(ob.corners_px, axis=0).max() * 1.5) + 10,
                    1,
                    -1,
                )
            if ob.instrument in points:
                band_px[ob.instrument].append(
                    _square(hsv, *points[ob.instrument], ob.instrument).reshape(-1, 3)
                )
            elif ob.status == DETECTED:
                # The band's inner part: its outline shrunk to 60 % about its centre, clear of
                # the pixels its edges share with the pad and the shaft.
                c = ob.corners_px
                inner_quad = c.mean(axis=0) + 0.6 * (c - c.mean(axis=0))
                quad = np.zeros(img.shape[:2], np.uint8)
                cv2.fillConvexPoly(quad, np.round(inner_quad).astype(np.int32), 1)
                band_px[ob.instrument].append(hsv[quad.astype(bool)])
        if "pad" in points:
            pad_px.append(_square(hsv, *points["pad"], "pad").reshape(-1, 3))
        else:
            pad_px.append(_pad_pixels(hsv, rig, cam, pose, covered))
    out = {}
    for name, chunks in band_px.items():
        if not chunks or sum(len(c) for c in chunks) < 20:
            raise ColorError(
                f"the rig's colour for {name!r} finds no band in the first {len(frames)} frames; "
                f"point at it: --at {name}:X,Y (the band's pixel position in the first frame)"
            )
        out[name] = hsv_stats(np.vstack(chunks))
    out["pad"] = hsv_stats(np.vstack(pad_px))
    return out


def _pad_pixels(hsv: np.ndarray, rig: Rig, cam, pose, covered: np.ndarray) -> np.ndarray:
    """Pad pixels: inside the pad's image (shrunk by 10 %) without the instruments; the image's
    central square when the rig has no camera pose."""
    if pose is None:
        h, w = hsv.shape[:2]
        return _square(hsv, w / 2, h / 2, "pad").reshape(-1, 3)
    hx, hy = 0.45 * rig.pad.width_mm, 0.45 * rig.pad.depth_mm
    corners = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], float)
    poly = np.round(cam.project_box(corners, pose)).astype(np.int32)
    mask = np.zeros(hsv.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, poly, 1)
    mask[covered > 0] = 0
    return hsv[mask.astype(bool)]


def pad_color(frames: list[np.ndarray], rig: Rig) -> ColorStats:
    """The pad's colour statistics in ``frames`` (BGR): inside the pad's image with a camera pose,
    the central square without one."""
    cam = camera_from_config(rig.camera)
    pose = pose_from_config(rig.camera)
    px = [
        _pad_pixels(
            cv2.cvtColor(f, cv2.COLOR_BGR2HSV), rig, cam, pose, np.zeros(f.shape[:2], np.uint8)
        )
        for f in frames
    ]
    return hsv_stats(np.vstack(px))


def apply_to_rig(rig: Rig, stats: dict[str, ColorStats]) -> Rig:
    """The rig with the measured ranges (markers lose their preset name)."""
    ins = tuple(
        replace(
            i,
            marker=replace(
                i.marker, hsv_low=stats[i.name].low, hsv_high=stats[i.name].high, color=None
            ),
        )
        if i.name in stats
        else i
        for i in rig.instruments
    )
    pad = rig.pad
    if "pad" in stats:
        pad = replace(pad, hsv_low=stats["pad"].low, hsv_high=stats["pad"].high)
    return replace(rig, instruments=ins, pad=pad)


# ------------------------------------------------------------------------ profile library ------
def default_profiles_dir() -> Path:
    """Where colour profiles live unless --profiles says otherwise."""
    from platformdirs import user_data_dir

    return Path(
        os.environ.get("LAPSIGHT_PROFILES") or Path(user_data_dir("lapsight")) / "colour-profiles"
    )


def save_profile(folder: Path, name: str, stats: dict[str, ColorStats]) -> Path:
    """Write a profile (TOML) named ``name``: the pad's mean colour and every range."""
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ColorError(f"a profile name must be a plain file name, got {name!r}")
    doc = tomlkit.document()
    doc.add(tomlkit.comment("lapsight colour profile: measured by 'lapsight colors sample'"))
    doc["name"] = name
    for key, st in stats.items():
        t = tomlkit.table()
        t["hsv_low"] = list(st.low)
        t["hsv_high"] = list(st.high)
        t["mean"] = [round(v, 2) for v in st.mean]
        doc[key] = t
    path = folder / f"{name}.toml"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path.write_text(tomlkit.dumps(doc))
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the profile ({exc.strerror})") from exc
    return path


def load_profiles(folder: Path) -> dict[str, dict[str, ColorStats]]:
    """Every readable profile in ``folder`` (unreadable files are skipped by name)."""
    out = {}
    for p in sorted(folder.glob("*.toml")) if folder.is_dir() else []:
        try:
            data = tomllib.loads(p.read_text())
            out[p.stem] = {
                k: ColorStats(tuple(v["hsv_low"]), tuple(v["hsv_high"]), tuple(v["mean"]), 0)
                for k, v in data.items()
                if isinstance(v, dict)
            }
        except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError):
            continue
    return {k: v for k, v in out.items() if "pad" in v}


def hsv_distance(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """Distance between two HSV colours: hue as an angle (in the same 0..255-like scale as S and
    V: one hue step is 255 / 90 levels), Euclidean in S and V."""
    dh = abs((a[0] - b[0] + 90.0) % 180.0 - 90.0) * (255.0 / 90.0)
    return float(np.sqrt(dh * dh + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2))


def nearest_profile(
    profiles: dict[str, dict[str, ColorStats]], pad_mean: tuple[float, float, float]
) -> tuple[str, float]:
    """The paper's minimum-distance selection: the profile whose pad colour is nearest."""
    if not profiles:
        raise ColorError(
            "the profile library is empty; save one with "
            "'lapsight colors sample ... --save-profile NAME'"
        )
    name = min(profiles, key=lambda k: hsv_distance(profiles[k]["pad"].mean, pad_mean))
    return name, hsv_distance(profiles[name]["pad"].mean, pad_mean)
