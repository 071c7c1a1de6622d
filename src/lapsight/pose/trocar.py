"""The trocar points (the shafts' insertion points) from a clip in which each instrument is swept
around: ``lapsight calibrate trocars``.

Users cannot measure a pivot inside a box to a millimetre; every tip position hangs on it. Two
steps, per instrument:

1. **Lines.** In every frame where the band is detected, the band's 3D axis is fitted to its four
   corners with no trocar: the band's centre P (3) and direction (alpha, beta), through the
   camera model (:func:`lapsight.pose._pivot.band_outline`, scipy's least_squares). The trocar is
   the least-squares intersection of those lines, minimising sum_i |(I - d_i d_i^T)(T - P_i)|^2
   (closed form), with outlying lines dropped.
2. **Refinement** (variable projection). Each line alone is poorly fixed along its viewing ray
   (depth from a band 18 px wide); the pivot model is not. T is refined by minimising the
   corners' reprojection error over all frames, each frame's pivot parameters (alpha, beta, s)
   refitted for every candidate T (the compiled per-frame fit makes one pass over a few hundred
   frames take milliseconds).

The uncertainty of T is the covariance of the refined estimate, sigma^2 (J^T J)^-1, from the
Jacobian of the stacked residuals with respect to T.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from lapsight.camera import CameraModel, Pose
from lapsight.errors import LapsightError
from lapsight.pose import _pivot
from lapsight.pose.estimators import (
    ModelConfig,
    _normalised,
    band_centre_from_width,
    pivot_of_direction,
)
from lapsight.rig import InstrumentConfig
from lapsight.tracking.tracker import DETECTED, MarkerObservation

#: Frames with a detected band needed per instrument.
MIN_FRAMES = 20


class TrocarError(LapsightError):
    """The trocar cannot be estimated from this clip."""

    exit_code = 1


@dataclass(frozen=True, slots=True)
class TrocarEstimate:
    """One instrument's insertion point: ``trocar_mm`` (3,) box frame, ``sd_mm`` (3,) its
    standard deviation per axis, ``lines_mm`` (3,) the line-intersection estimate before the
    refinement, ``frames`` used, ``lines_dropped`` as outliers, ``rms_px`` the corners'
    reprojection error (px) with the refined trocar, ``spread_deg`` the angular spread of the
    shaft directions seen (small spreads give poor estimates)."""

    instrument: str
    trocar_mm: np.ndarray
    sd_mm: np.ndarray
    lines_mm: np.ndarray
    frames: int
    lines_dropped: int
    rms_px: float
    spread_deg: float


def _band_line(meas, geo, R, t, C, f) -> tuple[np.ndarray, np.ndarray] | None:
    """The band's 3D axis fitted to its corners with no trocar: (centre P (3,), direction d)."""
    r, o, length = geo
    # A start: the band's centre from its width, along its centroid's ray.
    P0 = band_centre_from_width(meas, r, R, C)
    if P0 is None:
        return None
    # Direction starts: the image axis tilted 40 degrees toward and away from the camera. A
    # band's outline barely tells the two apart (only by the nearer end's slightly larger
    # width), so both are fitted and the better kept; where they are about as good, the one
    # whose shaft points down into the box (instruments enter from above) wins.
    img_axis = np.append(0.5 * (meas[0] + meas[1] - meas[2] - meas[3]), 0.0)
    img_axis /= np.linalg.norm(img_axis) + 1e-12
    out = np.empty((4, 2))
    half_len = o + length / 2.0

    def residuals(x):
        _pivot.band_outline(np.array([x[3], x[4], half_len]), x[:3], R, t, C, r, o, length, out)
        return ((out - meas) * f).ravel()

    fits = []
    for tilt in (-0.7, 0.7):
        d_cam = img_axis * math.cos(tilt) + np.array([0.0, 0.0, math.sin(tilt)])
        a0, b0 = pivot_of_direction(R.T @ d_cam)
        sol = least_squares(residuals, np.array([*P0, a0, b0]), method="lm", x_scale="jac")
        if sol.success:
            d = np.empty(3)
            _pivot.direction(sol.x[3], sol.x[4], d)
            fits.append((float(sol.fun @ sol.fun), sol.x[:3].copy(), d))
    if not fits:
        return None
    fits.sort(key=lambda x: x[0])
    if len(fits) == 2 and fits[1][0] < 1.5 * fits[0][0] + 0.5 and fits[1][2][2] < fits[0][2][2]:
        fits.reverse()  # about as good, and pointing down
    return fits[0][1], fits[0][2]


def intersect_lines(P: np.ndarray, d: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """The point nearest to the lines P_i + s d_i (N, 3) in least squares (weights ``w``)."""
    w = np.ones(len(P)) if w is None else w
    M = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (N, 3, 3) projectors
    A = np.einsum("n,nij->ij", w, M)
    b = np.einsum("n,nij,nj->i", w, M, P)
    return np.linalg.solve(A, b)


def line_distances(T: np.ndarray, P: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance (N,) of the point T from each line P_i + s d_i."""
    v = T - P
    return np.linalg.norm(v - (v * d).sum(axis=1, keepdims=True) * d, axis=1)


def estimate_trocar(
    ins: InstrumentConfig,
    camera: CameraModel,
    pose: Pose,
    observations: Iterable[MarkerObservation],
    cfg: ModelConfig | None = None,
) -> TrocarEstimate:
    """The trocar of ``ins`` from its observations (detected frames only)."""
    cfg = cfg or ModelConfig()
    R, t, C = pose.R, pose.t, pose.centre_box
    f = float(camera.K[0, 0])
    m = ins.marker
    geo = (m.diameter_mm / 2.0, m.tip_offset_mm, m.length_mm)
    meas_all = [
        _normalised(camera, ob.corners_flat)
        for ob in observations
        if ob.status == DETECTED and np.isfinite(ob.corners_flat).all()
    ]
    if len(meas_all) < MIN_FRAMES:
        raise TrocarError(
            f"{ins.name}: its band was detected in {len(meas_all)} frames, at least "
            f"{MIN_FRAMES} are needed; record a clip in which the instrument is swept around "
            "its half of the box, in view"
        )
    lines = [_band_line(mm, geo, R, t, C, f) for mm in meas_all]
    keep = [i for i, ln in enumerate(lines) if ln is not None]
    P = np.array([lines[i][0] for i in keep])
    d = np.array([lines[i][1] for i in keep])
    # Orient the directions alike (toward the tip) before measuring their spread.
    d *= np.sign(d @ d[0])[:, None]
    spread = float(
        np.degrees(np.arccos(np.clip(d @ (d.mean(0) / np.linalg.norm(d.mean(0))), -1, 1))).std() * 2
    )
    T = intersect_lines(P, d)
    inlier = np.ones(len(P), bool)
    for _ in range(3):  # drop the lines far from the estimate, robustly
        dist = line_distances(T, P, d)
        limit = max(3.0 * float(np.median(dist[inlier])) * 1.4826, 1.0)
        new = dist <= limit
        if new.sum() < MIN_FRAMES // 2 or (new == inlier).all():
            break
        inlier = new
        T = intersect_lines(P[inlier], d[inlier])
    T_lines = T.copy()
    meas = [meas_all[keep[i]] for i in np.flatnonzero(inlier)]
    T_ref, cov, rms = _refine(T, meas, geo, R, t, C, f, cfg)
    return TrocarEstimate(
        instrument=ins.name,
        trocar_mm=T_ref,
        sd_mm=np.sqrt(np.maximum(np.diag(cov), 0.0)),
        lines_mm=T_lines,
        frames=len(meas),
        lines_dropped=int((~inlier).sum()) + len(meas_all) - len(keep),
        rms_px=rms,
        spread_deg=spread,
    )


def _refine(T0, meas, geo, R, t, C, f, cfg: ModelConfig):
    """Variable projection: T minimising the corners' residuals over all frames, each frame's
    pivot parameters refitted for each T. Returns (T, covariance (3, 3), RMS px)."""
    r, o, length = geo
    w = np.full(4, f)  # unit weights in pixels
    out_p, out_cov = np.empty(3), np.empty((3, 3))
    outline = np.empty((4, 2))
    starts: list[np.ndarray | None] = [None] * len(meas)

    def residuals(T):
        res = np.empty((len(meas), 8))
        for i, mm in enumerate(meas):
            p0 = starts[i]
            if p0 is None:
                centre = band_centre_from_width(mm, r, R, C)
                if centre is None:
                    res[i] = 50.0  # no width to place the band: a frame no candidate explains
                    continue
                v = centre - T
                a, b = pivot_of_direction(v / np.linalg.norm(v))
                p0 = np.array([a, b, np.linalg.norm(v) + o + length / 2.0])
            rms = _pivot.fit_pivot(p0, T, R, t, C, r, o, length, mm, w, w, 20, out_p, out_cov)
            if np.isfinite(rms):
                starts[i] = out_p.copy()
                _pivot.band_outline(out_p, T, R, t, C, r, o, length, outline)
                res[i] = ((outline - mm) * f).ravel()
            else:
                res[i] = 50.0  # a frame the candidate cannot explain at all
        return res.ravel()

    sol = least_squares(residuals, T0, method="lm", x_scale=np.full(3, 10.0), diff_step=1e-4)
    J = sol.jac
    dof = max(len(sol.fun) - 3 * (len(meas) + 1), 1)
    sigma2 = float(sol.fun @ sol.fun) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.nan)
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    return sol.x, cov, rms


def trocars_from_video(
    source,
    rig,
    camera: CameraModel,
    pose: Pose,
    progress: Callable[[int, int | None], None] | None = None,
    max_frames: int | None = None,
) -> list[TrocarEstimate]:
    """Track ``source`` with ``rig`` (its trocars serve only to tell the band's ends apart)
    and estimate every instrument's trocar."""
    from lapsight.sources.video import FrameSource
    from lapsight.tracking.tracker import MarkerTracker

    tracker = MarkerTracker(rig, camera=camera, pose=pose)
    per: dict[str, list[MarkerObservation]] = {ins.name: [] for ins in rig.instruments}
    with FrameSource(source) as frames:
        for fr in frames:
            if progress:
                progress(fr.index + 1, frames.frame_count)
            if fr.image is None:
                continue
            for ob in tracker(fr.image, fr.time_s):
                per[ob.instrument].append(ob)
            if max_frames is not None and fr.index + 1 >= max_frames:
                break
    return [estimate_trocar(ins, camera, pose, per[ins.name]) for ins in rig.instruments]
