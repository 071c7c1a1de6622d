"""The camera pose from the pad: the box frame found from the pink pad's four corners.

The paper finds the camera's extrinsics at start-up from the pad's corners in the very first
frame. Here (docs/pose.md has the details and the measured accuracy):

1. **Mask and outline.** The pad's HSV range (the rig's, else ``colors.PAD_PRESET``), an opening
   and a closing, the outer contours of the largest region and of any piece at least 2 % of its
   size (an instrument lying across the pad cuts it in pieces).
2. **Coarse quadrilateral.** The contour's points are flattened (``camera.flatten``: the fisheye
   image of a straight side is curved, its flattened image is straight); the convex hull of the
   flattened points (it bridges the notches an instrument crossing a side cuts) is reduced to four
   vertices with ``cv2.approxPolyDP``; each side is then a robust line fit to the flattened
   contour points near it, and the corners are where consecutive lines meet.
3. **Which corner is which.** See :func:`_box_order`: the pad's aspect picks which image sides
   are the pad's width, and the camera looking from the trainee's side (the near side at the
   bottom of the image) picks between the two remaining, 180-degree apart, labellings.
4. **Sub-pixel edges.** Scan lines across each side, straight in the flattened image and
   un-flattened to the raw image, sample the raw image's linear-light luma; the edge along each
   is where the profile crosses halfway between the pad's level and the floor's. The edge points
   are flattened again (they are parameters along flattened scan lines), each side is a robust
   (Tukey) line fit with residuals in raw pixels, so an instrument or its shadow crossing a side
   does not bend it, and the corners are the lines' intersections, un-flattened. Where the
   camera sees a side's face (the slab's edge below the top), the top surface's edge is the
   innermost drop.
5. **Pose.** :func:`pose_from_pad`: IPPE on the flattened, normalised corners (identity K, no
   distortion), refined by least squares of the raw-pixel reprojection error through the camera
   model itself.

The corner order is the box frame's, counter-clockwise seen from above: near-left
``(-w/2, -d/2)``, near-right ``(+w/2, -d/2)``, far-right ``(+w/2, +d/2)``, far-left
``(-w/2, +d/2)``, with ``w = pad.width_mm`` along box x and ``d = pad.depth_mm`` along box y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from lapsight.camera import CameraModel, Pose
from lapsight.errors import LapsightError
from lapsight.rig import Rig

__all__ = [
    "CORNER_NAMES",
    "POSE_SEARCH_FRAMES",
    "SIDE_NAMES",
    "WARN_RMS_PX",
    "PadDetection",
    "PadPose",
    "PoseError",
    "detect_pad",
    "ensure_pose",
    "euler_deg",
    "pad_corners_box",
    "pose_difference",
    "pose_from_pad",
    "rig_with_pose",
]

CORNER_NAMES = ("near-left", "near-right", "far-right", "far-left")
"""The pad's corners in box-frame order (counter-clockwise seen from above)."""
SIDE_NAMES = ("near", "right", "far", "left")
"""Side k runs from corner k to corner k + 1."""
POSE_SEARCH_FRAMES = 5
"""Without a frame given, the pad is looked for in this many first frames."""
WARN_RMS_PX = 1.0
"""Corners reprojecting worse than this (RMS, px) fit the rig's pad size or intrinsics poorly."""

# Morphology: the kernel's edge as a share of the image's larger side (odd, >= 3 px).
_MORPH_SHARE = 0.004
# The largest blob must cover this share of the image to be the pad.
_MIN_AREA_SHARE = 0.005
# Mask pieces at least this share of the largest one's area are parts of the pad.
_PIECE_SHARE = 0.02
# A four-sided outline: the convex hull's area within this share of the quadrilateral's.
_MAX_AREA_MISMATCH = 0.04
# Contour points this close to the image's border (px) mean the pad runs off the image.
_BORDER_PX = 1.5
# Scan lines: half-length, sample step and station spacing, in raw pixels.
_SCAN_HALF_PX = 6.0
_SCAN_STEP_PX = 0.25
_STATION_PX = 1.0
# The plateaus each side of the edge start this far from the expected edge (raw px).
_PLATEAU_PX = 2.5
# Stations skip this share of a side (at least _CORNER_SKIP_PX) at each corner.
_CORNER_SKIP = 0.03
_CORNER_SKIP_PX = 6.0
# A profile is an edge when its step is at least this share of the sides' median step.
_MIN_CONTRAST_SHARE = 0.35
# A side needs this share of its stations (and at least _MIN_EDGE_POINTS) as inliers.
_MIN_INLIER_SHARE = 0.2
_MIN_EDGE_POINTS = 8
# Tukey's biweight constant (95 % efficiency on Gaussian residuals) and the scale's floor (px).
_TUKEY_C = 4.685
_MIN_SIGMA_PX = 0.05
_REFINE_PASSES = 2
# Where the camera may see a side face of the pad (its edge below the top surface): the thickest
# pad assumed (mm), the widest face scanned (px), and the drop over 1 px (a share of the whole
# step from the pad to the floor) that counts as the top surface's edge.
_MAX_THICKNESS_MM = 25.0
_MAX_FACE_PX = 60.0
_FACE_DROP = 0.2
# The aspect tells the sides apart when the pad is further than this from square, and when the
# wrong labelling's IPPE reprojection error is this many times the right one's.
_SQUARE_ASPECT = 0.05
_ASPECT_MARGIN = 3.0
# sRGB decoding for the edge profiles: the renderer and real sensors blur edges in linear light.
_GAMMA = 2.2
_LUMA_BGR = np.array([0.114, 0.587, 0.299], np.float32)


class PoseError(LapsightError):
    """The pad could not be found, or its outline is not the four-sided pad (exit code 1)."""

    exit_code = 1


@dataclass(frozen=True, slots=True)
class PadDetection:
    """The pad's four corners found in one image, in box-frame order (:data:`CORNER_NAMES`).

    ``corners_px`` (4, 2) float64: raw image pixels, sub-pixel, from the refined edges.
    ``corners_flat`` (4, 2) float64: the same corners flattened (ideal pinhole pixels with K).
    ``coarse_px`` (4, 2) float64: raw pixels of the corners from the mask's contour alone
    (before the edge refinement; for diagnostics).
    ``lines_flat`` (4, 3) float64: side k (corner k to k + 1, :data:`SIDE_NAMES`) as the line
    ``a u + b v = c`` in flattened pixels, ``(a, b)`` a unit normal pointing out of the pad.
    ``edge_points`` (4,) int: edge points each side's line was fitted to (the inliers).
    ``edge_rms_px`` (4,) float64: the inliers' RMS distance from their side's line, raw px.
    ``area_px`` float: the pad mask's area (its pieces' outer contours), px^2."""

    corners_px: np.ndarray
    corners_flat: np.ndarray
    coarse_px: np.ndarray
    lines_flat: np.ndarray
    edge_points: np.ndarray
    edge_rms_px: np.ndarray
    area_px: float


@dataclass(frozen=True, slots=True)
class PadPose:
    """The box frame's pose from the pad's corners.

    ``pose``: ``X_cam = R X_box + t`` (docs/formats.md). ``euler_deg`` (3,) float64 degrees: the
    camera's rotation away from looking straight down (see :func:`euler_deg`). ``corners_px``
    (4, 2) float64: the detected corners, raw px, box-frame order; ``projected_px`` (4, 2)
    float64: the pad's true corners projected with ``pose``; ``reprojection_px`` (4,) float64:
    their distances, px; ``rms_px``: the RMS of those."""

    pose: Pose
    euler_deg: np.ndarray
    corners_px: np.ndarray
    projected_px: np.ndarray
    reprojection_px: np.ndarray
    rms_px: float

    def __str__(self) -> str:
        c = self.centre_mm
        return (
            f"camera at ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm, {self.tilt_deg:.1f} deg from "
            f"vertical; pad corners reprojected to {self.rms_px:.2f} px RMS"
        )

    @property
    def centre_mm(self) -> np.ndarray:
        """The camera centre in the box frame, (3,) mm."""
        return self.pose.centre_box

    @property
    def height_mm(self) -> float:
        """The camera centre's height above the pad's top surface (box z), mm."""
        return float(self.pose.centre_box[2])

    @property
    def tilt_deg(self) -> float:
        """The angle between the optical axis and straight down, degrees."""
        axis = self.pose.R[2]  # the optical axis (camera z) in the box frame
        return math.degrees(math.acos(float(np.clip(-axis[2], -1.0, 1.0))))


def pad_corners_box(rig: Rig) -> np.ndarray:
    """The pad's corners in the box frame, (4, 3) float64 mm, in :data:`CORNER_NAMES` order."""
    hw, hd = rig.pad.width_mm / 2.0, rig.pad.depth_mm / 2.0
    return np.array([[-hw, -hd, 0.0], [hw, -hd, 0.0], [hw, hd, 0.0], [-hw, hd, 0.0]])


# --------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------


def _not_found(where: str) -> PoseError:
    return PoseError(
        f"the pad was not found in {where}: check that it is in view and not covered, or set "
        "pad.hsv_low/high (lapsight colors sample)"
    )


def _pad_mask(image: np.ndarray, rig: Rig) -> np.ndarray:
    """uint8 (H, W) mask of the pad's colour, opened and closed."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    low, high = rig.pad.hsv_range
    if low[0] <= high[0]:
        mask = cv2.inRange(hsv, np.array(low, np.uint8), np.array(high, np.uint8))
    else:  # the hue range wraps around 180: H >= low or H <= high
        mask = cv2.inRange(
            hsv, np.array(low, np.uint8), np.array([179, high[1], high[2]], np.uint8)
        )
        wrapped = cv2.inRange(
            hsv, np.array([0, low[1], low[2]], np.uint8), np.array(high, np.uint8)
        )
        np.bitwise_or(mask, wrapped, out=mask)
    k = max(3, round(_MORPH_SHARE * max(image.shape[:2])) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel, dst=mask)
    cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel, dst=mask)
    return mask


def _line_through(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The line ``a u + b v = c`` through p and q, (a, b) a unit normal."""
    d = q - p
    n = np.array([-d[1], d[0]]) / np.hypot(d[0], d[1])
    return np.array([n[0], n[1], n @ p])


def _intersect(l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """The point where two lines ``a u + b v = c`` meet, (2,)."""
    A = np.array([l1[:2], l2[:2]])
    return np.linalg.solve(A, np.array([l1[2], l2[2]]))


def _corners_of(lines: np.ndarray) -> np.ndarray:
    """Corner k is where side k - 1 meets side k: (4, 2)."""
    return np.array([_intersect(lines[k - 1], lines[k]) for k in range(4)])


def _fit_line(
    pts: np.ndarray, scale: np.ndarray, init: np.ndarray, iters: int = 12
) -> tuple[np.ndarray, np.ndarray, float]:
    """Tukey-biweight (IRLS) total-least-squares line through ``pts`` (N, 2), flattened px.

    ``scale`` (N,) converts each point's flattened-pixel distance to raw pixels (the fisheye
    compresses the periphery, so the same raw-pixel noise is larger there once flattened): the
    residuals are weighed in raw pixels. ``init`` is the starting line (a, b, c). Returns the line
    (unit normal as ``init``'s side), the inlier mask and the inliers' RMS in raw px.
    """
    line = init.copy()
    w = np.ones(len(pts))
    for _ in range(iters):
        r = (pts @ line[:2] - line[2]) * scale  # raw px
        sigma = max(1.4826 * float(np.median(np.abs(r[w > 0]))), _MIN_SIGMA_PX)
        u = r / (_TUKEY_C * sigma)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0) * scale * scale
        if np.count_nonzero(w) < 2:
            break
        # Weighted total least squares: the normal is the covariance's smallest eigenvector.
        m = (w[:, None] * pts).sum(0) / w.sum()
        d = pts - m
        cov = (w[:, None, None] * (d[:, :, None] * d[:, None, :])).sum(0)
        n = np.linalg.eigh(cov)[1][:, 0]
        if n @ line[:2] < 0:
            n = -n
        new = np.array([n[0], n[1], n @ m])
        done = np.abs(new - line).max() < 1e-9 * (1.0 + abs(line[2]))
        line = new
        if done:
            break
    r = (pts @ line[:2] - line[2]) * scale
    inliers = w > 0
    rms = float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else math.inf
    return line, inliers, rms


def _orient_out(line: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The line with its normal pointing away from ``centre`` (the pad's inside)."""
    return -line if line[:2] @ centre - line[2] > 0 else line


def _box_order(corners_flat: np.ndarray, rig: Rig, camera: CameraModel) -> np.ndarray:
    """Relabel four cyclically ordered flattened corners into box-frame order (CORNER_NAMES).

    Assumptions, documented in docs/pose.md: the camera is above the pad (so the box frame's
    counter-clockwise order is clockwise on screen: negative shoelace area in (u, v), v down),
    and it looks from the trainee's side: the pad's near side (box y = -d/2) is at the bottom of
    the image. The aspect picks which pair of opposite image sides is the pad's width (box x):
    of the two labellings 90 degrees apart, the one whose IPPE pose reprojects the corners
    better by a clear margin; for a pad within 5 % of square (or without a clear winner) the
    aspect says nothing and the near side is simply the side lowest in the image. The
    180-degree ambiguity is then settled by putting the near side below the far side.
    """
    q = corners_flat.copy()
    u, v = q[:, 0], q[:, 1]
    area = 0.5 * float(np.sum(u * np.roll(v, -1) - np.roll(u, -1) * v))
    if area > 0:
        q = q[::-1].copy()
    shifts = [np.roll(q, -k, axis=0) for k in range(4)]
    aspect = rig.pad.width_mm / rig.pad.depth_mm
    candidates = shifts
    if abs(aspect - 1.0) > _SQUARE_ASPECT:
        obj = pad_corners_box(rig)
        errs = [_ippe_rms(obj, s, camera) for s in shifts[:2]]
        first = int(np.argmin(errs))
        # Only a clear winner counts (measured: 0.05-0.08 px against 23-105 px).
        if errs[1 - first] > _ASPECT_MARGIN * errs[first]:
            candidates = [shifts[first], shifts[first + 2]]

    def near_side_drop(c: np.ndarray) -> float:
        # How far below the far side (corners 2, 3) the near side (corners 0, 1) lies, px.
        return float(c[0, 1] + c[1, 1] - c[2, 1] - c[3, 1]) / 2.0

    return max(candidates, key=near_side_drop)


def _normalised(corners_flat: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Flattened pixels (N, 2) -> normalised coordinates (x/z, y/z) through K^-1."""
    h = np.column_stack([corners_flat, np.ones(len(corners_flat))]) @ camera.K_inv.T
    return h[:, :2] / h[:, 2:3]


def _ippe(obj: np.ndarray, corners_flat: np.ndarray, camera: CameraModel) -> tuple[Pose, float]:
    """IPPE on the normalised corners: the pose and its RMS reprojection error in flattened px."""
    img = _normalised(corners_flat, camera).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(
        obj.reshape(-1, 1, 3), img, np.eye(3), np.zeros(5), flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        raise cv2.error("IPPE found no pose")
    pose = Pose.from_rvec_tvec(rvec, tvec)
    X = pose.to_camera(obj)
    xy = X[:, :2] / X[:, 2:3]
    f = math.sqrt(camera.fx * camera.fy)
    rms = float(np.sqrt(np.mean(np.sum((xy - img.reshape(-1, 2)) ** 2, axis=1)))) * f
    return pose, rms


def _ippe_rms(obj: np.ndarray, corners_flat: np.ndarray, camera: CameraModel) -> float:
    try:
        return _ippe(obj, corners_flat, camera)[1]
    except cv2.error:
        return math.inf


def _coarse_quad(flat: np.ndarray, where: str) -> np.ndarray:
    """Four cyclically ordered flattened corners of the contour ``flat`` (N, 2), from its convex
    hull reduced by approxPolyDP and each side's robust line fit to the contour points."""
    hull = cv2.convexHull(flat.astype(np.float32).reshape(-1, 1, 2))
    perimeter = cv2.arcLength(hull, True)
    quad = None
    for share in np.geomspace(0.005, 0.12, 24):
        approx = cv2.approxPolyDP(hull, float(share * perimeter), True)
        if len(approx) == 4:
            quad = approx.reshape(4, 2).astype(np.float64)
            break
        if len(approx) < 4:
            break
    hull_area = cv2.contourArea(hull)
    if quad is None or not cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2)):
        raise PoseError(
            f"the pad's outline in {where} is not four-sided: check that the whole pad is in "
            "view and not covered, or set pad.hsv_low/high (lapsight colors sample)"
        )
    centre = quad.mean(axis=0)
    lines = np.array(
        [_orient_out(_line_through(quad[k], quad[(k + 1) % 4]), centre) for k in range(4)]
    )
    ones = np.ones(len(flat))
    for tol_share in (0.03, 0.01):
        corners = _corners_of(lines)
        new = []
        for k in range(4):
            a, b = corners[k], corners[(k + 1) % 4]
            side = b - a
            length = float(np.hypot(*side))
            s = (flat - a) @ side / (length * length)
            dist = np.abs(flat @ lines[k, :2] - lines[k, 2])
            near = (s > 0.1) & (s < 0.9) & (dist < max(tol_share * length, 2.0))
            if np.count_nonzero(near) < _MIN_EDGE_POINTS:
                raise PoseError(
                    f"the pad's outline in {where} is not four-sided: check that the whole pad "
                    "is in view and not covered, or set pad.hsv_low/high (lapsight colors sample)"
                )
            line, _, _ = _fit_line(flat[near], ones[near], lines[k])
            new.append(line)
        lines = np.array(new)
    corners = _corners_of(lines)
    quad_area = abs(cv2.contourArea(corners.astype(np.float32).reshape(-1, 1, 2)))
    if quad_area <= 0 or abs(hull_area - quad_area) > _MAX_AREA_MISMATCH * quad_area:
        raise PoseError(
            f"the pad's outline in {where} is not four-sided (its hull and the best "
            f"quadrilateral differ by {abs(hull_area - quad_area) / max(quad_area, 1.0):.0%} of "
            "the area): check that the whole pad is in view and not covered, or set "
            "pad.hsv_low/high (lapsight colors sample)"
        )
    return corners


def _linear_luma(image: np.ndarray) -> np.ndarray:
    """float32 (H, W) linear-light luma in 0..1 of a BGR uint8 image (sRGB as gamma 2.2)."""
    lut = ((np.arange(256, dtype=np.float32) / 255.0) ** _GAMMA).astype(np.float32)
    return lut[image] @ _LUMA_BGR


def _scan_side(
    luma: np.ndarray,
    camera: CameraModel,
    a: np.ndarray,
    b: np.ndarray,
    line: np.ndarray,
    face_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Edge crossings along scan lines across one side, from flattened corner a to corner b.

    The scan lines are normal to ``line`` in the flattened image, un-flattened to sample the raw
    image. ``face_px`` > 0 says the camera may see the pad's side face below this side, up to
    that many raw pixels wide: the scan then reaches that much further in, and the edge is the
    innermost drop (the top surface's edge, not the face's bottom edge, which the colour mask
    also follows). Returns the edge points (N, 2) in flattened px, their flattened-to-raw scale
    (N,), the profiles' steps (N,) (inside level minus outside level, linear luma; NaN where no
    edge was found) and the number of stations N."""
    n = line[:2]
    a_raw, b_raw = camera.unflatten(np.array([a, b]))
    length_raw = float(np.hypot(*(b_raw - a_raw)))
    skip = max(_CORNER_SKIP, (_CORNER_SKIP_PX + face_px) / max(length_raw, 1.0))
    count = int(np.clip(round(length_raw * (1.0 - 2 * skip) / _STATION_PX), 2, 5000))
    s = np.linspace(skip, 1.0 - skip, count)
    # Stations on the line (the projection of a + s (b - a) onto it).
    st = a + np.outer(s, b - a)
    st -= np.outer(st @ n - line[2], n)
    # Raw pixels per flattened pixel across the side, at each station.
    pm = camera.unflatten(np.vstack([st + 0.5 * n, st - 0.5 * n]))
    g = np.hypot(*(pm[:count] - pm[count:]).T)
    reach = _SCAN_HALF_PX + face_px
    k_raw = np.arange(-round(reach / _SCAN_STEP_PX), round(_SCAN_HALF_PX / _SCAN_STEP_PX) + 1)
    t_raw = k_raw * _SCAN_STEP_PX
    t_flat = t_raw[None, :] / g[:, None]  # (count, M)
    pts = st[:, None, :] + t_flat[..., None] * n  # (count, M, 2)
    raw = camera.unflatten(pts.reshape(-1, 2)).reshape(count, -1, 2).astype(np.float32)
    prof = cv2.remap(
        luma, raw[..., 0], raw[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).astype(np.float64)
    rows = np.arange(count)
    # The normal points out of the pad: t < 0 is inside.
    inner_plateau = t_raw <= -(_PLATEAU_PX + face_px)
    inner = np.median(prof[:, inner_plateau], axis=1)
    outer = np.median(prof[:, t_raw >= _PLATEAU_PX], axis=1)
    step = inner - outer
    sgn = np.where(step >= 0, 1.0, -1.0)
    t_mid = t_raw[:-1] + 0.5 * _SCAN_STEP_PX
    if face_px > 0:
        # The innermost clear drop: a local maximum of the fall over 1 px, at least a fifth of
        # the whole step, between the inner plateau and the outer one.
        q = (prof - outer[:, None]) / np.where(step == 0, 1.0, step)[:, None]
        k = round(0.5 / _SCAN_STEP_PX)
        fall = np.full_like(q, -np.inf)
        fall[:, k:-k] = q[:, : -2 * k] - q[:, 2 * k :]
        peak = (fall >= np.roll(fall, 1, axis=1)) & (fall >= np.roll(fall, -1, axis=1))
        window = (t_raw > -(_PLATEAU_PX + face_px)) & (t_raw < _PLATEAU_PX)
        cand = peak & (fall > _FACE_DROP) & window[None, :]
        has = cand.any(axis=1)
        p = np.where(has, t_raw[np.argmax(cand, axis=1)], 0.0)  # the innermost candidate
        # Halfway between the levels just inside and just outside that drop.
        dt = t_raw[None, :] - p[:, None]
        near_in = (dt >= -2.25) & (dt <= -1.25)
        near_out = (dt >= 1.25) & (dt <= 2.25)
        lo = np.nanmedian(np.where(near_in, prof, np.nan), axis=1)
        hi = np.nanmedian(np.where(near_out, prof, np.nan), axis=1)
        level = 0.5 * (lo + hi)
        central = np.abs(t_mid[None, :] - p[:, None]) <= 1.0
    else:
        level = 0.5 * (inner + outer)
        has = np.ones(count, bool)
        central = np.broadcast_to(np.abs(t_mid) < _PLATEAU_PX, (count, len(t_mid)))
    z = (prof - level[:, None]) * sgn[:, None]  # > 0 inside, < 0 outside
    z0, z1 = z[:, :-1], z[:, 1:]
    cross = (z0 >= 0) & (z1 < 0) & central
    drop = np.where(cross, z0 - z1, -np.inf)
    j = np.argmax(drop, axis=1)
    found = has & np.isfinite(drop[rows, j])
    frac = z0[rows, j] / np.where(found, z0[rows, j] - z1[rows, j], 1.0)
    t_edge = (t_raw[j] + frac * _SCAN_STEP_PX) / g
    edge = st + t_edge[:, None] * n
    step = np.where(found, step, np.nan)
    return edge, g, step, count


def _face_widths(corners_flat: np.ndarray, rig: Rig, camera: CameraModel) -> np.ndarray:
    """(4,) raw px: how wide each side's face (the pad's edge below its top) may look, for a pad
    up to _MAX_THICKNESS_MM thick, from the pose of the coarse corners; 0 for a side whose face
    the camera cannot see (the camera is on the pad's side of that face's plane)."""
    obj = pad_corners_box(rig)
    try:
        pose, _ = _ippe(obj, corners_flat, camera)
    except cv2.error:
        return np.zeros(4)
    C = pose.centre_box
    out = np.zeros(4)
    for k in range(4):
        mid = 0.5 * (obj[k] + obj[(k + 1) % 4])
        normal = np.sign(mid[:2]) * (np.abs(mid[:2]) > 0)  # near (0, -1), right (1, 0), ...
        if (C[:2] - mid[:2]) @ normal > 0:
            ends = camera.project_box(np.array([mid, mid - [0.0, 0.0, _MAX_THICKNESS_MM]]), pose)
            out[k] = min(float(np.hypot(*(ends[1] - ends[0]))), _MAX_FACE_PX)
    return out


def _refine(
    image: np.ndarray,
    camera: CameraModel,
    corners_flat: np.ndarray,
    faces: np.ndarray,
    where: str,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel sides from scan-line edges; returns (lines (4, 3), inliers (4,), rms (4,))."""
    luma = _linear_luma(image)
    centre = corners_flat.mean(axis=0)
    lines = np.array(
        [
            _orient_out(_line_through(corners_flat[k], corners_flat[(k + 1) % 4]), centre)
            for k in range(4)
        ]
    )
    inl = np.zeros(4, np.int64)
    rms = np.zeros(4)
    for _ in range(_REFINE_PASSES):
        corners = _corners_of(lines)
        scans = [
            _scan_side(luma, camera, corners[k], corners[(k + 1) % 4], lines[k], faces[k])
            for k in range(4)
        ]
        steps = np.concatenate([sc[2] for sc in scans])
        typical = float(np.nanmedian(steps)) if np.isfinite(steps).any() else 0.0
        new = []
        for k, (edge, g, step, count) in enumerate(scans):
            ok = np.isfinite(step) & (step * np.sign(typical) > _MIN_CONTRAST_SHARE * abs(typical))
            need = max(_MIN_EDGE_POINTS, int(_MIN_INLIER_SHARE * count))
            if typical == 0.0 or np.count_nonzero(ok) < need:
                raise PoseError(
                    f"the pad's {SIDE_NAMES[k]} side in {where} is covered or too faint to "
                    f"measure ({np.count_nonzero(ok)} edge points of {count}): use a frame where "
                    "the pad's edges are clear (--frame N)"
                )
            line, inliers, r = _fit_line(edge[ok], g[ok], lines[k])
            if np.count_nonzero(inliers) < need:
                raise PoseError(
                    f"the pad's {SIDE_NAMES[k]} side in {where} is not straight enough to "
                    f"measure ({np.count_nonzero(inliers)} consistent edge points of {count}): "
                    "use a frame where the pad's edges are clear (--frame N)"
                )
            new.append(_orient_out(line, centre))
            inl[k] = np.count_nonzero(inliers)
            rms[k] = r
        lines = np.array(new)
    return lines, inl, rms


def detect_pad(
    image: np.ndarray, rig: Rig, camera: CameraModel, where: str = "the image"
) -> PadDetection:
    """Find the pad's four corners in a raw BGR uint8 (H, W, 3) image of the rig's camera.

    ``where`` names the image in messages ("frame 0 of video.avi"). Raises :class:`PoseError`
    when the pad is not found, runs off the image, is not four-sided or a side cannot be
    measured."""
    if image is None or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        shape = None if image is None else f"{image.dtype} {image.shape}"
        raise PoseError(f"{where} is not a colour (BGR, 8-bit) image, got {shape}")
    H, W = image.shape[:2]
    if (camera.width, camera.height) != (W, H):
        raise PoseError(
            f"{where} is {W}x{H} pixels but the rig's camera is {camera.width}x{camera.height}: "
            "use the rig made for this camera"
        )
    mask = _pad_mask(image, rig)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise _not_found(where)
    # An instrument lying across the pad cuts its mask in pieces: keep every sizeable piece.
    areas = np.array([cv2.contourArea(c) for c in contours])
    keep = areas >= _PIECE_SHARE * areas.max()
    area = float(areas[keep].sum())
    if area < _MIN_AREA_SHARE * W * H:
        raise _not_found(where)
    pts = np.vstack([c.reshape(-1, 2) for c, k in zip(contours, keep, strict=True) if k])
    pts = pts.astype(np.float64)
    on_border = (
        (pts[:, 0] < _BORDER_PX)
        | (pts[:, 1] < _BORDER_PX)
        | (pts[:, 0] > W - 1 - _BORDER_PX)
        | (pts[:, 1] > H - 1 - _BORDER_PX)
    )
    if np.count_nonzero(on_border) > 2:
        raise PoseError(
            f"the pad runs off the edge of {where}: the camera must see the whole pad (move it "
            "or the pad), or set pad.hsv_low/high if something else is taken for the pad"
        )
    flat = camera.flatten(pts)
    if not np.isfinite(flat).all():
        raise _not_found(where)
    coarse = _box_order(_coarse_quad(flat, where), rig, camera)
    faces = _face_widths(coarse, rig, camera)
    lines, inliers, rms = _refine(image, camera, coarse, faces, where)
    corners_flat = _corners_of(lines)
    return PadDetection(
        corners_px=camera.unflatten(corners_flat),
        corners_flat=corners_flat,
        coarse_px=camera.unflatten(coarse),
        lines_flat=lines,
        edge_points=inliers,
        edge_rms_px=rms,
        area_px=area,
    )


# --------------------------------------------------------------------------------------------
# Pose
# --------------------------------------------------------------------------------------------

# The reference orientation of euler_deg: looking straight down, image x along box +x, image up
# (camera -y) along box +y: the camera's axes in the box frame are the columns of diag(1, -1, -1).
_R_NADIR = np.diag([1.0, -1.0, -1.0])


def euler_deg(pose: Pose) -> np.ndarray:
    """The camera's orientation as Euler angles, (3,) float64 degrees ``(a, b, c)``.

    The rotation that takes a camera looking straight down (image x along box +x, image up along
    box +y) to the camera, as right-handed rotations about the box's fixed axes, first x by a,
    then y by b, then z by c::

        R_cam_in_box = R.T = Rz(c) Ry(b) Rx(a) diag(1, -1, -1)

    So a > 0 tilts the optical axis forward (towards box +y, away from the trainee), b > 0
    tilts it towards box -x (left), and c turns the view about the vertical. All three are 0
    for a camera looking straight down, far from the convention's gimbal lock (b = +-90).
    """
    from scipy.spatial.transform import Rotation  # scipy: only once a pose is found

    R_rel = pose.R.T @ _R_NADIR.T
    return Rotation.from_matrix(R_rel).as_euler("xyz", degrees=True)


def pose_difference(a: Pose, b: Pose) -> tuple[float, float]:
    """How far apart two poses are: camera centres (mm) and rotation angle (degrees)."""
    dc = float(np.linalg.norm(a.centre_box - b.centre_box))
    dR = a.R @ b.R.T
    angle = math.degrees(math.acos(float(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
    return dc, angle


def pose_from_pad(detection: PadDetection, rig: Rig, camera: CameraModel) -> PadPose:
    """The box frame's pose from the pad's detected corners.

    IPPE (``cv2.SOLVEPNP_IPPE``, the planar-target solver) on the corners flattened by the camera
    model and normalised (identity K, no distortion: cv2.solvePnP knows no fisheye model), then
    Levenberg-Marquardt on the raw-pixel reprojection error through ``camera.project``, so the
    error minimised is the one reported. Raises PoseError if no pose puts the pad in front of
    the camera."""
    # scipy.optimize takes ~0.2 s to import: only a run that finds the pose pays for it (a
    # rig with its pose never imports scipy).
    from scipy.optimize import least_squares

    obj = pad_corners_box(rig)
    try:
        pose0, _ = _ippe(obj, detection.corners_flat, camera)
    except cv2.error as exc:
        raise PoseError(f"no camera pose fits the pad's corners ({exc})") from None
    target = detection.corners_px

    def residuals(p: np.ndarray) -> np.ndarray:
        R, _ = cv2.Rodrigues(p[:3])
        return (camera.project(obj @ R.T + p[3:]) - target).ravel()

    fit = least_squares(residuals, np.concatenate([pose0.rvec, pose0.t]), method="lm", xtol=1e-12)
    pose = Pose.from_rvec_tvec(fit.x[:3], fit.x[3:])
    X = pose.to_camera(obj)
    if not (X[:, 2] > 0).all() or pose.centre_box[2] <= 0:
        raise PoseError(
            "no camera pose above the pad fits its corners: check the rig's pad size and camera "
            "intrinsics"
        )
    projected = camera.project(X)
    err = np.hypot(*(projected - target).T)
    return PadPose(
        pose=pose,
        euler_deg=euler_deg(pose),
        corners_px=target.copy(),
        projected_px=projected,
        reprojection_px=err,
        rms_px=float(np.sqrt(np.mean(err**2))),
    )


def rig_with_pose(rig: Rig, pose: Pose) -> Rig:
    """The rig with its camera's rvec/tvec set to ``pose`` (everything else kept)."""
    camera = replace(
        rig.camera,
        rvec=(float(pose.rvec[0]), float(pose.rvec[1]), float(pose.rvec[2])),
        tvec=(float(pose.t[0]), float(pose.t[1]), float(pose.t[2])),
    )
    return replace(rig, camera=camera)


def ensure_pose(
    rig: Rig, first_frame: np.ndarray, camera: CameraModel, where: str = "the first frame"
) -> tuple[Rig, PadPose | None]:
    """The rig with a camera pose: unchanged (and None) when it has one, else with the pose
    found from the pad in ``first_frame`` (and that PadPose). Raises PoseError if the pad cannot
    be found."""
    if rig.camera.has_pose:
        return rig, None
    found = pose_from_pad(detect_pad(first_frame, rig, camera, where), rig, camera)
    return rig_with_pose(rig, found.pose), found
