"""The trocar points (the shafts' insertion points) and the bands' effective diameters from a
clip in which each instrument is swept around: ``lapsight calibrate trocars``.

Users cannot measure a pivot inside a box to a millimetre, nor the tape's thickness on a shaft;
every tip position hangs on both. Neither step below takes the band's width as known:

1. **The trocar's direction, from the band's image axis alone.** The shaft's axis, its two
   silhouette lines and the camera centre C lie in one pencil of planes about the line through C
   parallel to the shaft; the plane through C and the axis bisects the two silhouette planes,
   so its normal is the sum of theirs,

       n_i = unit(h0 x h3) + unit(h1 x h2),     h_k = (x_k, y_k, 1) (corner k's ray),

   and it contains the trocar: n_i . (T - C) = 0 in every frame. The camera-trocar direction u
   is the unit vector most nearly orthogonal to all the n_i: the eigenvector of the smallest
   eigenvalue of sum_i n_i n_i^T (outlying frames dropped). Nothing here depends on the band's
   width, its length or the distortion of far-off points: only the rays of the corners.
2. **Its depth along that line, and the band's diameter** (variable projection). T = C + lam u
   and the band's radius r minimise the frames' residuals as the estimator takes them (the
   ends placed along the band by their apexes where the band is wide enough,
   :data:`APEX_MIN_WIDTH_PX`), each frame's pivot parameters (alpha, beta, s) refitted for
   every candidate (the compiled fit), r within the estimator's bounds (tape over the shaft);
   the band's length (measured with a ruler) is the metric anchor: with the diameter, the
   length and the trocar all free, scaling the instrument about the camera centre would change
   no pixel. Then T is freed from the line as well (all three coordinates and r), so an
   axis plane biased by the corner finder does not pin it. Start: the least-squares
   intersection of the bands' 3D lines (fitted with the rig's diameter) and the rig's own
   trocar, both projected on the line, span the depth scan.

3. **Touches of the pad: the depth's anchor.** The band's ends alone hardly tell how far along
   its ray the trocar lies: for every depth, each frame has a pose whose ends fall on their rays
   with the band's length, and only the width (r / depth, with r unknown) and the ends' slight
   perspective tell them apart, which tape, blur and shading bias. But the pad's plane is known
   (z = 0 of the box frame, from the pad's pose), and the sweep touches it: wherever the user
   holds the tip still on the pad, the tip's height
       h = T_z + s sin(beta)                 (tip = T + s d, Eq. 5)
   is zero. A touch is found in the image alone: both band ends still (within
   :data:`TOUCH_STILL_FRAC` of the band's width) for at least :data:`TOUCH_MIN_S`. A hold in the
   air is still too, so the depth is first scanned with a robust cost (each spell's height
   squared, capped at :data:`TOUCH_GATE_MM`): the depth where the most spells (two at least) sit
   on the pad; only the spells within the gate there take part in the refinement, each frame's
   height as one residual of :data:`TOUCH_SD_MM`, against :data:`CORNER_SD_PX` for a corner.
   Without two touches the depth rests on the width, and the estimate says so (``touches``).

The uncertainty of (T, r) is the covariance of the refined estimate, sigma^2 (J^T J)^-1.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter
from scipy.optimize import least_squares

from lapsight.camera import CameraModel, Pose
from lapsight.errors import LapsightError
from lapsight.pose import _pivot
from lapsight.pose.estimators import (
    ModelConfig,
    _normalised,
    band_centre_from_width,
    pivot_of_direction,
    radius_bounds,
)
from lapsight.rig import InstrumentConfig
from lapsight.tracking.tracker import DETECTED, MarkerObservation

#: Frames with a detected band needed per instrument.
MIN_FRAMES = 20
#: The rig's band radius as a prior of the refinement, in units of a pixel's residual: a
#: radius 1 mm off the rig's (tape alone adds up to 0.3 mm) weighs as one corner 1 px off.
#: Negligible against a few hundred frames; it keeps a short or narrow sweep from running off
#: along the ridge where trocar depth and band diameter trade off.
_PRIOR_SD_R = 1.0
#: A touch of the pad: both band ends still, within this share of the band's width (and within
#: :data:`TOUCH_STILL_MIN_PX`, whichever is larger), for at least :data:`TOUCH_MIN_S`.
TOUCH_STILL_FRAC = 0.06
#: (1 px: a narrow band's ends, 12 px wide at 1280x720, jitter by a pixel along it even after
#: the running median; with 0.75 px two of variant 10's left band's three holds were missed.)
TOUCH_STILL_MIN_PX = 1.0
TOUCH_MIN_S = 0.6
#: The ends are judged after a running median over this many frames: a still band's ends
#: jitter by a pixel or two from frame to frame at 1280x720 (JPEG, sensor noise, a narrow
#: band's ends toggling between two fits), which is more than :data:`TOUCH_STILL_FRAC` of its
#: width; a median over 0.28 s (at 25 fps) keeps the motion of a sweep, stilled for an instant
#: only at its waypoints.
TOUCH_MEDIAN_FRAMES = 7
#: A still spell whose tip comes out further than this from the pad's plane is not a touch.
TOUCH_GATE_MM = 3.0
#: A touching tip's height: its standard deviation (mm: the pad pose and the tip's shape), and a
#: corner's (px), which set the touches' weight against the corners.
TOUCH_SD_MM = 0.5
CORNER_SD_PX = 0.3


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
    band_diameter_mm: float = float("nan")
    band_diameter_sd_mm: float = float("nan")
    direction_cam: np.ndarray | None = None
    #: Spells of the tip held still found in the clip, and those taken as touches of the pad
    #: (the depth's anchor; 0: the depth rests on the band's width).
    still_spells: int = 0
    touches: int = 0
    #: The touches' tip heights above the pad with the estimate (mm), one per touch.
    touch_heights_mm: tuple[float, ...] = ()
    #: "low" or "high" when the band's outline asked for a diameter beyond what tape over
    #: the shaft allows (below ``band_min_over_shaft`` of the shaft's, or more than
    #: ``diameter_max_change`` over the rig's) and the estimate was held at that bound; "".
    band_diameter_bound: str = ""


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


def axis_plane_normal(meas: np.ndarray) -> np.ndarray | None:
    """The unit normal (3,) (camera frame) of the plane through the camera centre and the
    band's 3D axis, from its four corners (ideal normalised coordinates (4, 2)): the sum of the
    two silhouette planes' unit normals (they and the axis plane share the line through the
    camera centre parallel to the shaft, and the axis plane bisects them). None if a corner is
    missing or the band is degenerate."""
    if not np.isfinite(meas).all():
        return None
    h = np.column_stack([meas, np.ones(4)])
    n_pos = np.cross(h[0], h[3])
    n_neg = np.cross(h[1], h[2])
    a, b = np.linalg.norm(n_pos), np.linalg.norm(n_neg)
    if not (a > 0 and b > 0):
        return None
    n = n_pos / a + n_neg / b
    m = np.linalg.norm(n)
    return n / m if m > 0 else None


def trocar_direction(normals: np.ndarray, min_keep: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit direction u (3,) most nearly in every plane of ``normals`` (N, 3): the smallest
    eigenvector of sum n n^T, refitted without the planes that miss it by more than 3 robust
    standard deviations. Returns (u, the inlier mask (N,))."""
    keep = np.ones(len(normals), bool)
    u = np.zeros(3)
    for _ in range(4):
        M = normals[keep].T @ normals[keep]
        u = np.linalg.eigh(M)[1][:, 0]
        miss = np.abs(normals @ u)
        limit = max(3.0 * 1.4826 * float(np.median(miss[keep])), 1e-4)
        new = miss <= limit
        if new.sum() < min_keep or (new == keep).all():
            break
        keep = new
    return u, keep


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


def still_spells(flat: np.ndarray, times_s: np.ndarray) -> list[np.ndarray]:
    """Spells in which the band is held still: lists of frame indices (each array ascending)
    over which both band ends (the means of c0 c1 and of c2 c3, flattened pixels ``flat``
    (N, 4, 2), after a running median over :data:`TOUCH_MEDIAN_FRAMES`) stay within
    :data:`TOUCH_STILL_FRAC` of the band's width (or :data:`TOUCH_STILL_MIN_PX`) of the spell's
    running mean, for :data:`TOUCH_MIN_S` or more, with no gap over 0.2 s."""
    ends = np.stack([flat[:, :2].mean(1), flat[:, 2:].mean(1)], axis=1)  # (N, 2, 2)
    if len(ends) >= TOUCH_MEDIAN_FRAMES:
        ends = median_filter(ends, size=(TOUCH_MEDIAN_FRAMES, 1, 1), mode="nearest")
    width = np.linalg.norm(flat[:, 0] - flat[:, 1], axis=1)
    tol = np.maximum(TOUCH_STILL_FRAC * width, TOUCH_STILL_MIN_PX)
    spells = []
    i, n = 0, len(flat)
    while i < n:
        j, acc = i, ends[i].copy()
        while j + 1 < n and times_s[j + 1] - times_s[j] <= 0.2:
            mean = acc / (j - i + 1)
            if np.abs(ends[j + 1] - mean).max() > tol[j + 1]:
                break
            j += 1
            acc += ends[j]
        if times_s[j] - times_s[i] >= TOUCH_MIN_S:
            spells.append(np.arange(i, j + 1))
            i = j + 1
        else:
            i += 1
    return spells


def estimate_trocar(
    ins: InstrumentConfig,
    camera: CameraModel,
    pose: Pose,
    observations: Iterable[MarkerObservation],
    cfg: ModelConfig | None = None,
    times_s: Iterable[float] | None = None,
) -> TrocarEstimate:
    """The trocar of ``ins`` from its observations (detected frames only). ``times_s``: each
    observation's time (s), to find the touches of the pad; without them the depth rests on
    the band's width."""
    cfg = cfg or ModelConfig()
    R, t, C = pose.R, pose.t, pose.centre_box
    f = float(camera.K[0, 0])
    m = ins.marker
    geo = (m.band_prior_mm / 2.0, m.tip_offset_mm, m.length_mm)
    obs = list(observations)
    times = np.arange(len(obs), dtype=np.float64) if times_s is None else np.asarray(list(times_s))
    if len(times) != len(obs):
        raise ValueError("times_s must give one time per observation")
    use = [
        i
        for i, ob in enumerate(obs)
        if ob.status == DETECTED and np.isfinite(ob.corners_flat).all()
    ]
    meas_all = [_frame_meas(camera, obs[i]) for i in use]
    if len(meas_all) < MIN_FRAMES:
        raise TrocarError(
            f"{ins.name}: its band was detected in {len(meas_all)} frames, at least "
            f"{MIN_FRAMES} are needed; record a clip in which the instrument is swept around "
            "its half of the box, in view"
        )
    lines = [_band_line(mm[:4], geo, R, t, C, f) for mm in meas_all]
    found = [ln for ln in lines if ln is not None]
    P = np.array([ln[0] for ln in found])
    d = np.array([ln[1] for ln in found])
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
    # The trocar's direction from the axis planes alone (no width, no length).
    normals = [axis_plane_normal(mm[:4]) for mm in meas_all]
    ok = [i for i, n in enumerate(normals) if n is not None]
    u_cam, plane_in = trocar_direction(np.array([normals[i] for i in ok]), MIN_FRAMES // 2)
    u = R.T @ u_cam
    if u @ (T_lines - C) < 0:
        u = -u
    lam0 = float(u @ (T_lines - C))
    kept = [ok[i] for i in np.flatnonzero(plane_in)]
    meas = [meas_all[i] for i in kept]
    spells: list[np.ndarray] = []
    found_spells = 0
    if times_s is not None:
        # Found over every detected frame, then kept to the frames the fit uses (a frame whose
        # axis plane missed the trocar's line must not cut a touch in two).
        flat = np.array([obs[i].corners_flat for i in use])
        at = {i: j for j, i in enumerate(kept)}
        for sp in still_spells(flat, times[use]):
            found_spells += 1
            inside = np.array([at[i] for i in sp if i in at], np.intp)
            if len(inside) >= max(5, len(sp) // 2):
                spells.append(inside)
    r0 = m.band_prior_mm / 2.0
    ol = (m.tip_offset_mm, m.length_mm, m.diameter_mm / 2.0)
    # The band's radius stays where the estimator keeps it: the tape lies over the shaft, and
    # adds at most a third to the rig's value (``ModelConfig``); beyond, the depth-diameter
    # ridge runs off with the 2D's biases.
    rb = radius_bounds(r0, m.diameter_mm / 2.0, cfg)
    # The depth scan starts from the lines' intersection and from the rig's own (rough)
    # trocar, both projected on the line: either may be far off (a band's width places each
    # line; a trocar guessed by eye).
    lams = (lam0, float(u @ (np.asarray(ins.trocar_mm, np.float64) - C)))
    lam, r_line, _, touches = _refine_on_line(C, u, lams, r0, rb, meas, ol, R, t, f, spells)
    x, cov, rms, heights = _refine(C + lam * u, r_line, meas, ol, R, t, C, f, r0, rb, touches)
    if touches:
        # The touches judged again at the refined trocar: a spell off the pad there is a hold
        # in the air after all (or a touch the scan missed); refine once more if that changes.
        again = [
            sp
            for sp, h in zip(
                spells, _spell_heights(x[:3], spells, meas, ol, R, t, C, f, x[3]), strict=True
            )
            if abs(h) <= TOUCH_GATE_MM
        ]
        if len(again) != len(touches) and len(again) >= 2:
            touches = again
            x, cov, rms, heights = _refine(x[:3], x[3], meas, ol, R, t, C, f, r0, rb, touches)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return TrocarEstimate(
        instrument=ins.name,
        trocar_mm=x[:3],
        sd_mm=sd[:3],
        lines_mm=T_lines,
        frames=len(meas),
        lines_dropped=len(meas_all) - len(meas),
        rms_px=rms,
        spread_deg=spread,
        band_diameter_mm=2.0 * float(x[3]),
        band_diameter_sd_mm=2.0 * float(sd[3]),
        direction_cam=u_cam * np.sign(u_cam @ (R @ u)),
        still_spells=found_spells,
        touches=len(touches),
        touch_heights_mm=tuple(float(h) for h in heights),
        band_diameter_bound=(
            "low" if x[3] <= rb[0] * (1 + 1e-6) else "high" if x[3] >= rb[1] * (1 - 1e-6) else ""
        ),
    )


def _frame_meas(camera: CameraModel, ob: MarkerObservation) -> np.ndarray:
    """One frame's measurement (6, 2), ideal normalised coordinates: the four corners, then
    the apex of each end's visible arc where the band is at least :data:`APEX_MIN_WIDTH_PX`
    wide (NaN rows: none; :func:`lapsight.pose._pivot._residuals`)."""
    out = np.full((6, 2), np.nan)
    out[:4] = _normalised(camera, ob.corners_flat)
    flat = ob.corners_flat
    width = 0.5 * (math.dist(flat[0], flat[1]) + math.dist(flat[2], flat[3]))
    if ob.apex_flat is not None and width >= APEX_MIN_WIDTH_PX:
        out[4:] = _normalised(camera, ob.apex_flat)
    return out


#: A frame whose band is at least this wide (px) has its ends placed by their apexes, and its
#: residuals weighed as the estimator weighs them (``ModelConfig``'s sigmas): across the band
#: in corner units, along it :data:`_W_ALONG` of that, an end's width :data:`_W_WIDTH` of its
#: centre line (sqrt 2 sigma_across / sigma_width). Narrower, the apexes are noise (measured
#: on the default scene's sweep at 640x360, bands 6-8 px wide: the trocars 12.7 and 34 mm
#: off with them, 2.7 and 6.2 mm without), and the corners count as they are. ``math.inf``:
#: no apexes (the ablation).
APEX_MIN_WIDTH_PX = 8.0
_W_ALONG = 0.5
_W_WIDTH = 0.5


def _frame_residuals(T, r, meas, ol, R, t, C, f, starts) -> np.ndarray:
    """Every frame's residuals (px, (N * 8,)) with the trocar ``T`` and band radius ``r``, each
    frame's pivot parameters refitted (warm-started from ``starts``): the estimator's
    (:func:`lapsight.pose._pivot._residuals`), the ends' place along the band from their
    apexes where the 2D measured them."""
    o, length, r_in = ol
    wa = np.full(4, f)  # unit weights in pixels
    wl_apex, wl_corner = np.full(4, f * _W_ALONG), wa
    out_p, out_cov = np.empty(3), np.empty((3, 3))
    tmp, apx, axis = np.empty((4, 2)), np.empty((2, 2)), np.empty(2)
    one = np.empty(8)
    res = np.empty((len(meas), 8))
    for i, mm in enumerate(meas):
        p0 = starts[i]
        if p0 is None:
            centre = band_centre_from_width(mm[:4], r, R, C)
            if centre is None:
                res[i] = 50.0  # no width to place the band: a frame no candidate explains
                continue
            v = centre - T
            a, b = pivot_of_direction(v / np.linalg.norm(v))
            p0 = np.array([a, b, np.linalg.norm(v) + o + length / 2.0])
        apex = np.isfinite(mm[4:]).any()
        wl, wr = (wl_apex, _W_WIDTH) if apex else (wl_corner, 1.0)
        rms = _pivot.fit_pivot(
            p0, T, R, t, C, r, o, length, mm, wa, wl, 20, out_p, out_cov, wr, r_in
        )  # fmt: skip
        if np.isfinite(rms):
            starts[i] = out_p.copy()
            # The band's image axis as the fit takes it: proximal end centre -> distal's.
            axis[0] = mm[0, 0] + mm[1, 0] - mm[2, 0] - mm[3, 0]
            axis[1] = mm[0, 1] + mm[1, 1] - mm[2, 1] - mm[3, 1]
            axis /= math.hypot(axis[0], axis[1])
            _pivot._residuals(
                out_p, T, R, t, C, r, o, length, mm, wa, wl, axis, one, tmp, wr, r_in, apx
            )  # fmt: skip
            res[i] = one
        else:
            res[i] = 50.0  # a frame the candidate cannot explain at all
    return res.ravel()


def _tip_heights(T, starts, frames) -> np.ndarray:
    """The tip's height above the pad (mm, (len(frames),)) in ``frames`` from their fitted
    pivot parameters ``starts``: h = T_z + s sin(beta) (tip = T + s d, Eq. 5)."""
    return np.array(
        [
            T[2] + starts[i][2] * math.sin(starts[i][1]) if starts[i] is not None else math.nan
            for i in frames
        ]
    )


def _spell_heights(T, spells, meas, ol, R, t, C, f, r) -> np.ndarray:
    """Each spell's mean tip height (mm) with the trocar ``T`` and band radius ``r``."""
    if not spells:
        return np.empty(0)
    frames = np.concatenate(spells)
    starts: list[np.ndarray | None] = [None] * len(frames)
    _frame_residuals(T, r, [meas[i] for i in frames], ol, R, t, C, f, starts)
    return _spell_means(_tip_heights(T, starts, range(len(frames))), [len(sp) for sp in spells])


def _spell_means(h: np.ndarray, lengths) -> np.ndarray:
    """The means of ``h`` over consecutive runs of ``lengths`` (NaN frames left out; a run of
    NaN only gives +inf: a spell no pose fits is off the pad)."""
    bounds = np.cumsum([0, *lengths])
    return np.array(
        [
            np.nanmean(h[a:b]) if np.isfinite(h[a:b]).any() else np.inf
            for a, b in itertools.pairwise(bounds)
        ]
    )


def _touch_residuals(T, starts, touches) -> np.ndarray:
    """Every touching frame's tip height as a residual in the corners' units (px)."""
    if not touches:
        return np.empty(0)
    h = _tip_heights(T, starts, np.concatenate(touches))
    return np.nan_to_num(h, nan=TOUCH_GATE_MM) * (CORNER_SD_PX / TOUCH_SD_MM)


def _depth_scan(
    C, u, starts, r0, rb, meas, ol, R, t, f, spells=()
) -> tuple[float, list[np.ndarray]]:
    """A start for the trocar's depth along its line: a scan from a third of the least of
    ``starts`` (depths along the line: the lines' intersection, the rig's trocar) to three
    times the largest, or 40-600 mm without one (the line intersection alone can be tens of mm
    off along the camera's ray, each line being placed by the band's width), at the radii
    ``r0`` and 10 % either side within the bounds ``rb``. With still
    ``spells``, the depth that puts the most of them on the pad (within :data:`TOUCH_GATE_MM`,
    two at least: one still spell on the pad may be a hold in the air that happens to fit);
    among those, or without, the depth whose frames' pivot fits, at the radius best for it,
    leave the least residual, each spell's height counted as a residual too (capped at the
    gate). Returns (depth, the spells on the pad there)."""
    sub = meas[:: max(1, len(meas) // 60)]  # 60 frames are plenty to place the minimum
    # Up to 8 frames of each spell place its height; it weighs as all of its frames do.
    picks = [sp[:: max(1, len(sp) // 8)] for sp in spells]
    touch_meas = [meas[i] for p in picks for i in p]
    weight = np.array([len(sp) for sp in spells], np.float64) * (CORNER_SD_PX / TOUCH_SD_MM) ** 2
    good = [lam for lam in starts if lam > 0]
    lo, hi = (min(good) / 3.0, max(good) * 3.0) if good else (40.0, 600.0)
    lo = max(lo, 20.0)
    # (-spells on the pad (0 below two), cost), depth, spells' heights
    best: tuple[tuple[int, float], float, np.ndarray] = ((0, np.inf), lo, np.empty(0))
    # Steps of 2.3 %: a touch's height moves by about a fifth of the depth's change, so the
    # gate spans some 25 mm of depth, several steps even 400 mm away.
    n_steps = max(2, math.ceil(math.log(hi / lo) / math.log(1.023)) + 1)
    radii = sorted({min(max(r0 * k, rb[0]), rb[1]) for k in (1.0, 0.9, 1.1)})
    for lam in np.geomspace(lo, hi, n_steps):
        T = C + lam * u
        fits: list[np.ndarray | None] = [None] * len(sub)
        tstarts: list[np.ndarray | None] = [None] * len(touch_meas)
        for r in radii:
            res = _frame_residuals(T, r, sub, ol, R, t, C, f, fits)
            cost = float(res @ res)
            h = np.empty(0)
            on = 0
            if spells:
                _frame_residuals(T, r, touch_meas, ol, R, t, C, f, tstarts)
                hh = _tip_heights(T, tstarts, range(len(touch_meas)))
                h = _spell_means(hh, [len(p) for p in picks])
                cost += float(weight @ np.minimum(np.abs(h), TOUCH_GATE_MM) ** 2)
                on = int((np.abs(h) <= TOUCH_GATE_MM).sum())
            key = (-on if on >= 2 else 0, cost)
            if key < best[0]:
                best = (key, float(lam), h)
    on_pad = [sp for sp, h in zip(spells, best[2], strict=True) if abs(h) <= TOUCH_GATE_MM]
    return best[1], on_pad if len(on_pad) >= 2 else []


def _refine_on_line(C, u, lams, r0, rb, meas, ol, R, t, f, spells=()):
    """The trocar's depth ``lam`` along the camera-trocar line C + lam u and the band radius
    (within ``rb``): variable projection over every frame's pivot fit, and the touches of the
    pad among the still ``spells``, from the depth scan's best of ``lams``' range. Returns
    (lam, r, RMS px of the corners, the touches)."""
    lam0, touches = _depth_scan(C, u, lams, r0, rb, meas, ol, R, t, f, spells)
    starts: list[np.ndarray | None] = [None] * len(meas)

    w_prior = _prior_weight(meas)

    def residuals(x):
        T = C + x[0] * u
        res = _frame_residuals(T, x[1], meas, ol, R, t, C, f, starts)
        return np.concatenate([res, _touch_residuals(T, starts, touches), [(x[1] - r0) * w_prior]])

    sol = least_squares(
        residuals, np.array([lam0, _inside(r0, rb)]), x_scale=np.array([10.0, 0.1]),
        diff_step=1e-4, bounds=([-np.inf, rb[0]], [np.inf, rb[1]]),
    )  # fmt: skip
    corners = sol.fun[: 8 * len(meas)]
    return float(sol.x[0]), float(sol.x[1]), float(np.sqrt(np.mean(corners**2))), touches


def _prior_weight(meas) -> float:
    """The rig's radius as a prior (per mm): :data:`_PRIOR_SD_R` against a corner's unit
    residual, scaled as the ends' widths are on average over the frames ``meas``
    (:data:`_W_WIDTH` where the apexes place the ends), which alone inform the radius
    against the depth: the prior's pull on the ridge stays what it is with unit weights."""
    apex = sum(bool(np.isfinite(mm[4:]).any()) for mm in meas)
    return (1.0 + (_W_WIDTH - 1.0) * apex / max(len(meas), 1)) / _PRIOR_SD_R


def _inside(r: float, rb: tuple[float, float]) -> float:
    """``r`` moved strictly inside the bounds ``rb`` (a start of the bounded solver)."""
    span = rb[1] - rb[0]
    return min(max(r, rb[0] + 1e-3 * span), rb[1] - 1e-3 * span)


def _refine(T0, r0, meas, ol, R, t, C, f, r_prior, rb, touches=()):
    """Variable projection: the trocar T and the band radius r (within ``rb``) minimising the
    corners' residuals over all frames (and the touching tips' heights), each frame's pivot
    parameters refitted for each candidate. Returns ((T, r) (4,), covariance (4, 4), RMS px of the
    corners, each touch's mean tip height (mm))."""
    starts: list[np.ndarray | None] = [None] * len(meas)
    n_c = 8 * len(meas)

    w_prior = _prior_weight(meas)

    def residuals(x):
        res = _frame_residuals(x[:3], x[3], meas, ol, R, t, C, f, starts)
        touch = _touch_residuals(x[:3], starts, touches)
        return np.concatenate([res, touch, [(x[3] - r_prior) * w_prior]])

    inf = np.inf
    sol = least_squares(
        residuals, np.array([*T0, _inside(r0, rb)]), x_scale=np.array([10.0, 10.0, 10.0, 0.1]),
        diff_step=1e-4, bounds=([-inf, -inf, -inf, rb[0]], [inf, inf, inf, rb[1]]),
    )  # fmt: skip
    J = sol.jac
    dof = max(len(sol.fun) - 1 - 3 * len(meas) - 4, 1)
    sigma2 = float(sol.fun[:-1] @ sol.fun[:-1]) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((4, 4), np.nan)
    rms = float(np.sqrt(np.mean(sol.fun[:n_c] ** 2)))
    heights = _spell_heights(sol.x[:3], list(touches), meas, ol, R, t, C, f, sol.x[3])
    return sol.x, cov, rms, heights
