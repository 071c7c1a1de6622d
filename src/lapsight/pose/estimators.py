"""3D tip positions from the 2D band corners: the seed paper's estimator and lapsight's
model-based one (docs/pose3d.md has the equations and the frames).

Both take, per frame, the tracker's :class:`~lapsight.tracking.tracker.MarkerObservation` of
each instrument (corners flattened by the camera model) and return a :class:`TipEstimate`:

* ``"paper"`` (:class:`PaperEstimator`): depth from the ratio of the band's real perimeter to
  its image perimeter at its front (C) and rear (B) ends (Eq. 6), the inclination beta from the
  two depths' difference, alpha from the line between the two ends' centres, the insertion y0
  from the band's position along the shaft, and the tip by Eq. 4-5 about the trocar. The
  paper's 2D Kalman prediction stands in for hidden bands (the tracker's ``predicted`` corners);
  nothing is filtered in 3D.
* ``"model"`` (:class:`ModelEstimator`, the default): the pivot parameters (alpha, beta, s) of
  Eq. 4-5 fitted to all four corners at once through the camera model, with the band's length
  and diameter and the trocar constraint, each corner weighted by how well the tracker measures
  it along and across the band; then a 3D constant-velocity Kalman filter that takes each
  frame's fitted covariance, smooths, and carries the tip through occlusions and exits.
"""

from __future__ import annotations

import math
import statistics
from array import array
from dataclasses import dataclass

import numpy as np

from lapsight.camera import CameraModel, Pose
from lapsight.pose import _pivot
from lapsight.pose.kalman3d import TipKalman
from lapsight.rig import InstrumentConfig, Rig
from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerObservation

ESTIMATORS = ("model", "paper")
_NAN3 = np.full(3, np.nan)


@dataclass(frozen=True, slots=True)
class TipEstimate:
    """One instrument's tip in one frame.

    ``tip_mm`` (3,) box frame, NaN when ``status`` is ``lost``; ``sd_mm`` (3,) its standard
    deviation per axis (the estimator's own uncertainty; NaN if it has none); ``alpha_rad``,
    ``beta_rad``, ``insertion_mm``: the pivot parameters of Eq. 4-5 (the shaft's direction about
    the trocar and the tip's distance from it); ``residual_px``: RMS of the fitted outline's
    corner residuals this frame, in units of their expected noise (NaN if nothing was fitted).
    ``status``: ``detected`` (measured in this frame), ``predicted`` or ``lost``."""

    instrument: str
    status: str
    tip_mm: np.ndarray
    sd_mm: np.ndarray
    alpha_rad: float
    beta_rad: float
    insertion_mm: float
    residual_px: float


def _lost(name: str) -> TipEstimate:
    return TipEstimate(name, LOST, _NAN3, _NAN3, np.nan, np.nan, np.nan, np.nan)


def pivot_of_direction(d: np.ndarray) -> tuple[float, float]:
    """(alpha, beta) of a unit shaft direction: d = Rot(z, a) Rot(x, b) y (Eq. 4)."""
    return math.atan2(-d[0], d[1]), math.asin(max(-1.0, min(1.0, d[2])))


def tip_jacobian(p: np.ndarray) -> np.ndarray:
    """d tip / d (alpha, beta, s) (3, 3) for tip = T + s d(alpha, beta)."""
    a, b, s = p
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    return np.array(
        [
            [-s * ca * cb, s * sa * sb, -sa * cb],
            [-s * sa * cb, -s * ca * sb, ca * cb],
            [0.0, s * cb, sb],
        ]
    )


class _Geometry:
    """One instrument's geometry in the box frame. Its band's radius ``r`` is the running
    estimate of :class:`BandRadius` (the tape over the shaft, unknown to the user); everything
    else is fixed."""

    def __init__(self, ins: InstrumentConfig) -> None:
        self.name = ins.name
        self.T = np.asarray(ins.trocar_mm, np.float64)
        self.r = ins.marker.band_prior_mm / 2.0
        self.r_shaft = ins.marker.diameter_mm / 2.0  # under the tape (the end apex, _pivot)
        self.o = ins.marker.tip_offset_mm
        self.length = ins.marker.length_mm

    def tip(self, p: np.ndarray) -> np.ndarray:
        d = np.empty(3)
        _pivot.direction(p[0], p[1], d)
        return self.T + p[2] * d


@dataclass(frozen=True, slots=True)
class DiameterEstimate:
    """What the estimator found of one instrument's band: ``diameter_mm`` its effective outer
    diameter (the tape over the shaft, as the camera sees it), ``sd_mm`` its standard deviation
    (the frames' scatter, not a bias bound), ``frames`` how many frames pinned it, and the
    rig's values it started from: ``prior_mm`` (``band_diameter_mm``, else ``diameter_mm``)
    and ``shaft_mm`` (``diameter_mm``). ``held_mm``: the diameter the frames said where the
    estimate is held at its lower bound (``ModelConfig.band_min_over_shaft`` of the shaft's:
    a band thinner than its shaft is a rig or a pose gone wrong), else NaN. ``restarts_s``:
    the times (s) at which the band's 3D started anew, its ends' bulge saying the other pose
    (``ModelConfig.restart_frames``)."""

    instrument: str
    diameter_mm: float
    sd_mm: float
    frames: int
    prior_mm: float
    shaft_mm: float
    held_mm: float = float("nan")
    restarts_s: tuple[float, ...] = ()

    @property
    def held(self) -> bool:
        """The estimate is held at its lower bound: the widths said a thinner band."""
        return not math.isnan(self.held_mm)

    @property
    def change(self) -> float:
        """The fitted diameter's relative difference from the rig's starting value."""
        return self.diameter_mm / self.prior_mm - 1.0

    def as_dict(self) -> dict[str, float | int | str | list[float] | None]:
        return {
            "instrument": self.instrument,
            "band_diameter_mm": self.diameter_mm,
            "sd_mm": self.sd_mm,
            "frames": self.frames,
            "rig_band_diameter_mm": self.prior_mm,
            "rig_diameter_mm": self.shaft_mm,
            "relative_change": self.change,
            "thinner_than_shaft_mm": self.held_mm if self.held else None,
            "restarts_s": [round(t, 6) for t in self.restarts_s],
        }


SPLICE_RUN = 5
"""How many measurements of the same frames in a row two passes over a session must agree on
before the forward one is trusted (:meth:`BandRadius.splice`)."""
SPLICE_TOLERANCE = 0.02
"""Two passes' measurements of one frame's band radius agree within this share of it."""


class BandRadius:
    """The band's radius as a slowly varying nuisance parameter, estimated online.

    Why: depth from one camera rests on the band's apparent width, and a 0.1 mm layer of tape
    (or a little blur or shading that moves its edges) moves every tip by millimetres along the
    viewing ray. But the band's two ends, with the trocar and the band's known length (the
    metric anchor, measured with a ruler, with the pad's size), fix its pose without the width:
    so each clean frame also measures the radius (:func:`_pivot.radius_information`: the
    Gauss-Newton step of the joint fit, reduced to r, and its information S).

    The estimate is the information-weighted mean of the frames' measurements and the rig's
    prior, the frames' weights decaying with time constant ``memory_s`` (slowly varying):

        r = (I_0 r_0 + sum_k w_k S_k r_k) / (I_0 + sum_k w_k S_k),  w_k = exp(-(t - t_k) / tau)

    A frame whose measurement lies more than ``gate`` standard deviations from the estimate is
    left out (a thread, the other instrument's edge).

    Offline (:meth:`schedule`), every frame's measurement is known: the estimate at time t then
    weighs the frames on both sides of it, w_k = exp(-|t - t_k| / tau). The 2D edges' bias
    changes with the band's pose and light, and the radius that explains the frames changes
    with it: the final online value, applied to a whole session, puts the first minutes' tips
    millimetres off where the band spent its last half-minute in another light."""

    def __init__(self, prior_r: float, prior_sd: float, memory_s: float, gate: float = 4.0) -> None:
        self.prior_r = float(prior_r)
        self.I0 = 1.0 / (prior_sd * prior_sd)
        self.memory_s = memory_s
        self.gate = gate
        self._empty()

    def _empty(self) -> None:
        """No measurement yet: the estimate is the prior's."""
        self.num = 0.0
        self.den = 0.0
        self.frames = 0
        self.t_last = -np.inf
        # Every accepted measurement (time, radius, information, floor), for schedule():
        # stdlib arrays append without allocating per frame.
        self._log = (array("d"), array("d"), array("d"), array("d"))

    @property
    def r(self) -> float:
        return (self.I0 * self.prior_r + self.num) / (self.I0 + self.den)

    @property
    def sd(self) -> float:
        return 1.0 / math.sqrt(self.I0 + self.den)

    def update(self, r_meas: float, info: float, t: float, floor_sd: float = 0.0) -> bool:
        """Take one frame's measurement ``r_meas`` with information ``info`` (1 / variance) at
        time ``t``; returns False when it was gated out. ``floor_sd``: the systematic error of
        the frames' measurements (the 2D tracker's width bias, in mm of radius), which no number
        of frames averages away: the data's weight is capped at 1 / floor_sd^2, so that at a low
        resolution the rig's prior keeps its say."""
        if not (np.isfinite(r_meas) and info > 0):
            return False
        if abs(r_meas - self.r) > self.gate * math.sqrt(1.0 / info + self.sd**2):
            return False
        if np.isfinite(self.t_last) and t > self.t_last:
            w = math.exp(-(t - self.t_last) / self.memory_s)
            self.num *= w
            self.den *= w
        self.t_last = max(t, self.t_last)
        self.num += info * r_meas
        self.den += info
        for log, v in zip(self._log, (t, r_meas, info, floor_sd), strict=True):
            log.append(v)
        if floor_sd > 0 and self.den * floor_sd * floor_sd > 1.0:
            cap = 1.0 / (floor_sd * floor_sd)
            self.num *= cap / self.den
            self.den = cap
        self.frames += 1
        return True

    def schedule(self, memory_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The offline estimate at each accepted measurement's time: (times (K,), radii (K,)),
        empty without measurements. Each is the two-sided weighted mean with the prior,

            r(t_j) = (I_0 r_0 + N_j) / (I_0 + D_j),
            N_j = sum_k w_jk S_k r_k,  D_j = sum_k w_jk S_k,

        w_jk = exp(-|t_j - t_k| / tau) (``memory_s``, default the online memory), with D_j
        capped at 1 / floor^2 (the median floor) as online. The sums run as one forward and one
        backward exponential recursion over the irregular times (O(K); scipy's filters want a
        uniform step, so this one is written out)."""
        t, r, S, floor = (np.frombuffer(a, np.float64) for a in self._log)
        if not len(t):
            return t.copy(), r.copy()
        tau = self.memory_s if memory_s is None else memory_s
        decay = np.exp(-np.diff(t) / tau)
        sr = S * r
        fn, fd = sr.copy(), S.copy()
        for k in range(1, len(t)):  # forward: the frames up to t_k
            fn[k] += decay[k - 1] * fn[k - 1]
            fd[k] += decay[k - 1] * fd[k - 1]
        bn, bd = sr.copy(), S.copy()
        for k in range(len(t) - 2, -1, -1):  # backward: from t_k on
            bn[k] += decay[k] * bn[k + 1]
            bd[k] += decay[k] * bd[k + 1]
        num, den = fn + bn - sr, fd + bd - S
        fl = statistics.median(floor.tolist())  # (np.median would import numpy.ma)
        if fl > 0:
            scale = np.minimum(1.0, 1.0 / (fl * fl * np.maximum(den, 1e-300)))
            num, den = num * scale, den * scale
        return t.copy(), (self.I0 * self.prior_r + num) / (self.I0 + den)

    def splice(self, back: BandRadius, t_end: float) -> float:
        """Take the measurements of ``back`` (the same frames run backward in time, its times
        ``t_end - t``) where this estimate's own cannot be trusted; returns the time from which
        this one's are kept (NaN: the two never agreed, and nothing changed).

        Online, a fit that starts from the corners alone can take the second pose that fits
        them about as well (at 960x540 the band 70 mm nearer the camera); the young estimate
        follows it to a thinner band, and the offline schedule (:meth:`schedule`) then keeps
        the first seconds' tips there. Run backward, the estimate reaches those frames grown
        up on the rest of the session, and the fits take the pose it says. Two passes'
        measurements of one frame on the same pose agree to a few hundredths of a per cent
        (the frame's Gauss-Newton step from either estimate), on the two poses by 10-18 %
        (variant 11 of ``lapsight bench robustness``, right band): they agree within
        ``SPLICE_TOLERANCE``. This estimate is trusted from its first ``SPLICE_RUN``
        agreeing measurements in a row on, and ``back``'s measurements stand in for its own
        before them. (``back`` is likewise untrusted after its last such run, where this one
        is kept.)"""
        t_f, r_f, S_f, fl_f = (np.frombuffer(a, np.float64).copy() for a in self._log)
        t_b, r_b, S_b, fl_b = (np.frombuffer(a, np.float64)[::-1].copy() for a in back._log)
        t_b = t_end - t_b
        common, i_f, i_b = np.intersect1d(np.round(t_f, 6), np.round(t_b, 6), return_indices=True)
        if len(common) < SPLICE_RUN:
            return math.nan
        agree = np.abs(r_f[i_f] - r_b[i_b]) <= SPLICE_TOLERANCE * r_f[i_f]
        runs = np.convolve(agree.astype(np.int64), np.ones(SPLICE_RUN, np.int64), "valid")
        if not (runs == SPLICE_RUN).any():
            return math.nan
        t0 = float(common[np.flatnonzero(runs == SPLICE_RUN)[0]])
        keep_f, take_b = t_f >= t0 - 1e-6, t_b < t0 - 1e-6
        if keep_f.all() and not take_b.any():
            return t0
        order = np.argsort(np.concatenate([t_f[keep_f], t_b[take_b]]), kind="stable")
        for mine, f, b in zip(self._log, (t_f, r_f, S_f, fl_f), (t_b, r_b, S_b, fl_b), strict=True):
            merged = np.concatenate([f[keep_f], b[take_b]])[order]
            del mine[:]
            mine.frombytes(merged.tobytes())
        return t0

    def truncate(self, t_keep: float) -> None:
        """Forget the measurements after ``t_keep`` (s): the estimate, the log and the count
        become what they were then (the kept measurements taken again in order: each passes
        the gate it passed the first time). A restart of the 3D (:class:`ModelEstimator`)
        drops what the pose it found wrong measured."""
        t, r, S, fl = (np.frombuffer(a, np.float64).copy() for a in self._log)
        keep = t <= t_keep
        self._empty()
        for tk, rk, Sk, fk in zip(t[keep], r[keep], S[keep], fl[keep], strict=True):
            self.update(float(rk), float(Sk), float(tk), float(fk))

    def session_r(self) -> float:
        """One radius for the whole session: the information-weighted median of the accepted
        measurements (a pose or a light that biases the edges for a while does not carry it);
        the prior's without measurements."""
        r, S = np.frombuffer(self._log[1], np.float64), np.frombuffer(self._log[2], np.float64)
        if not len(r):
            return self.prior_r
        order = np.argsort(r)
        c = np.cumsum(S[order])
        return float(r[order][np.searchsorted(c, 0.5 * c[-1])])


def band_centre_from_width(
    meas: np.ndarray, r: float, R: np.ndarray, C: np.ndarray
) -> np.ndarray | None:
    """The band's centre (3,) box frame, mm, from its four corners alone (ideal normalised
    coordinates (4, 2)): its distance is r / tan of half the angle between the silhouettes,
    along the ray of the corners' mean; None if a corner is missing or the angle is 0."""
    if not np.isfinite(meas).all():
        return None
    rays = np.column_stack([meas, np.ones(4)])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    half = 0.25 * (math.acos(min(1.0, rays[0] @ rays[1])) + math.acos(min(1.0, rays[2] @ rays[3])))
    if not half > 0:
        return None
    ray_c = rays.sum(axis=0)
    return C + (r / math.tan(half)) * (R.T @ (ray_c / np.linalg.norm(ray_c)))


def _normalised(camera: CameraModel, flat: np.ndarray) -> np.ndarray:
    """Flattened pixels (N, 2) -> ideal normalised coordinates (N, 2) (NaN rows kept)."""
    out = np.empty((len(flat), 2))
    _pivot.normalise(camera.K_inv, np.ascontiguousarray(flat, np.float64), out)
    return out


def _norm3(v: np.ndarray) -> float:
    """|v| of a 3-vector (np.linalg.norm costs microseconds at this size)."""
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def band_view_cos(trocar, tip, back: float, centre) -> float:
    """cos psi: the shaft's direction toward the tip against the viewing ray to the band's
    centre, ``back`` mm behind the ``tip`` along the shaft from the ``trocar`` (box frame, mm),
    seen from the camera ``centre`` (positive: the tip end is the farther); NaN for a tip on
    its trocar or a NaN tip. What the 2D end fit takes its ends' bulge from (docs/tracking.md),
    and what a restart checks against the ends' own (:class:`ModelEstimator`). Plain floats:
    it runs per band per frame."""
    tx, ty, tz = (float(v) for v in trocar)
    x, y, z = (float(v) for v in tip)
    dx, dy, dz = x - tx, y - ty, z - tz
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not n > 0:  # NaN (no tip) or the tip on the trocar
        return math.nan
    dx, dy, dz = dx / n, dy / n, dz / n
    cx, cy, cz = (float(v) for v in centre)
    rx, ry, rz = x - back * dx - cx, y - back * dy - cy, z - back * dz - cz
    m = math.sqrt(rx * rx + ry * ry + rz * rz)
    return (dx * rx + dy * ry + dz * rz) / m if m > 0 else math.nan


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """Settings of the model-based estimator (docs/pose3d.md).

    ``sigma_across_px`` / ``sigma_along_px``: the corners' noise across and along the band's
    image axis (the sides are fitted over the whole band, the ends only across it; along it,
    the ends' place is taken from the apex of each end's visible arc, ``end_apex``:
    :func:`lapsight.pose._pivot._residuals`; False: from the corners as the 2D placed them);
    ``sigma_width_px``: the error of an end's width (its two corners' distance across), which
    is more than the two corners' noise (sqrt 2 ``sigma_across_px``): tape, blur and shading
    move the band's sides by up to a pixel with the pose, and the diameter estimate absorbs
    only what stays; an end's centre line keeps ``sigma_across_px``
    (:func:`lapsight.pose._pivot._residuals`);
    ``predicted_weight``: a ``predicted`` band's corners (the 2D filter's, or one end measured)
    enter the fit with their sigma multiplied by this (0: not at all); ``accel_mm_s2``: the 3D
    filter's process noise; ``max_predict_s``: how long the filter may carry a tip without a
    measurement; ``gate_chi2``: a fit whose squared Mahalanobis distance from the filter's
    prediction exceeds this is down-weighted to it; ``reacquire_s``: after a gap this long
    without a measurement the fit and the filter start anew from the image; ``refit_rms``: a fit
    from the previous pose whose RMS residual exceeds this is tried again from the corners alone;
    ``max_rms``: a fit worse than this is no measurement; ``box_margin_mm``: a tip fitted outside
    the pad grown by this margin (or below the pad by a quarter of it, or above the camera) is
    no measurement; ``false_end_px``: an end whose corners move this much more (px at 1920
    wide) than the other end's from the filter's predicted outline is taken as false;
    ``iterations``: at most this many Levenberg-Marquardt steps per frame;
    ``coast_damping_per_s``: while the filter only predicts, the tip's velocity decays at this
    rate (a hidden instrument mostly holds still: the velocity of the last frames is more
    noise than motion, and carried on it runs away); ``gate_run``: a fit gated (down-weighted)
    in more frames than this in a row, each time off the same way, is taken as it is (a
    manoeuvre, not a wrong corner);
    ``shaft_margin_mm``, ``jaw_reach``, ``hidden_sigma``: a corner whose viewing ray passes
    within ``shaft_margin_mm`` of the other instrument in front (its shaft, or its jaws opened
    up to ``jaw_reach`` of its tip offset either side) may be that instrument's edge: the fit
    then counts with its covariance times ``hidden_sigma`` squared.

    ``estimate_diameter``: estimate each band's effective diameter online
    (:class:`BandRadius`), from the rig's value (``band_diameter_mm``, else the shaft's
    ``diameter_mm``) with a prior standard deviation ``diameter_prior_sd_mm``, the frames'
    weights fading over ``diameter_memory_s``; the estimate stays within
    ``diameter_max_change`` (relative) of the rig's value, and at least ``band_min_over_shaft``
    times the shaft's ``diameter_mm``: the tape lies over the shaft, so only the width's own
    bias (blur, shading: a few per cent) can put a band below it. False: the rig's value, fixed.
    ``diameter_offline_memory_s``: offline (the second pass of ``lapsight track``, a live
    session's stored trajectory), each frame takes the radius of the frames within about this
    time on both sides (:meth:`BandRadius.schedule`).
    ``width_bias_px``: the 2D band width's systematic error, which caps how much the frames
    together may weigh against the prior (a few px wide, at a low resolution, the prior keeps
    a say; 20 px wide it hardly counts).

    Offline (:func:`lapsight.pipeline.resolve_offline`: ``lapsight track``'s second pass, a
    live session's stored trajectory): ``offline_session``: smooth the whole session at once,
    robustly (:class:`lapsight.pose.smoother.SessionSmoother`: every fit judged by all the other
    frames, before and after it), instead of the fixed-lag smoother over the causal filter
    (False: the previous offline path, the ablation); ``offline_chi2``: a fit whose squared
    Mahalanobis distance from what the other frames predict of it exceeds this is down-weighted
    to it; ``offline_iterations``: at most this many reweighting passes; ``offline_both_ways``:
    before that, run the session's 3D backward in time too, and take its diameter
    measurements for the first frames, up to where the two passes agree
    (:meth:`BandRadius.splice`: a start on the second pose otherwise keeps the first pass's
    diameter, and with it the offline tips, wrong for seconds).

    ``restart_frames``, ``restart_cos``: a band's fitted pose and its ends' own bulge
    (``MarkerObservation.bulge_cos``, the 2D end fits' free cos psi) that both say, by
    ``restart_cos`` or more, which of its ends is the farther and disagree in
    ``restart_frames`` such frames in a row (a frame where either cannot tell leaves the run as
    it is; one where they agree ends it): the 3D is on the other pose that fits the
    corners (taken through a side-on passage, where neither can tell, and held since by the
    filter, and by the 2D, which fits the ends with the 3D's sign). Its 3D then starts anew
    from the image: the pose and the filter, and the band's radius as it was when the two last
    agreed (:meth:`BandRadius.truncate`: the wrong pose's measurements of it dropped). 0:
    never.

    Tuned with ``lapsight bench accuracy`` (box-edges) and ``lapsight bench assess`` (suturing:
    the crossing, the thread and the exit)."""

    sigma_across_px: float = 0.25
    sigma_along_px: float = 0.5
    sigma_width_px: float = 0.7
    end_apex: bool = True
    predicted_weight: float = 0.0
    accel_mm_s2: float = 200.0
    max_predict_s: float = 0.5
    iterations: int = 8
    gate_chi2: float = 4.0
    reacquire_s: float = 0.6
    refit_rms: float = 3.0
    max_rms: float = 3.0
    box_margin_mm: float = 60.0
    false_end_px: float = 4.0
    coast_damping_per_s: float = 10.0
    gate_run: int = 1
    shaft_margin_mm: float = 1.0
    jaw_reach: float = 0.35
    hidden_sigma: float = 4.0
    estimate_diameter: bool = True
    diameter_prior_sd_mm: float = 0.5
    diameter_memory_s: float = 30.0
    diameter_offline_memory_s: float = 10.0
    diameter_max_change: float = 0.3
    band_min_over_shaft: float = 0.95
    width_bias_px: float = 0.3
    offline_session: bool = True
    offline_chi2: float = 16.0
    offline_iterations: int = 4
    offline_both_ways: bool = True
    restart_frames: int = 25
    restart_cos: float = 0.15


def radius_bounds(prior_r: float, r_shaft: float, cfg: ModelConfig) -> tuple[float, float]:
    """The band radius's bounds about the rig's value ``prior_r`` (mm): within
    ``cfg.diameter_max_change`` of it, and not below ``cfg.band_min_over_shaft`` of the shaft's
    radius ``r_shaft`` (the tape lies over the shaft). The estimator's, and
    ``calibrate trocars``'."""
    c = cfg.diameter_max_change
    lo = max(prior_r * (1.0 - c), cfg.band_min_over_shaft * r_shaft)
    return min(lo, prior_r), prior_r * (1.0 + c)


class ModelEstimator:
    """The model-based estimator: ``estimator(observations, t)`` -> one TipEstimate each."""

    name = "model"

    def __init__(
        self, rig: Rig, camera: CameraModel, pose: Pose, cfg: ModelConfig | None = None
    ) -> None:
        self.cfg = cfg or ModelConfig()
        self.cam = camera
        self.R, self.t, self.C = pose.R, pose.t, pose.centre_box
        self.geo = {ins.name: _Geometry(ins) for ins in rig.instruments}
        self._markers = {ins.name: ins.marker for ins in rig.instruments}
        self.radius = {
            n: BandRadius(g.r, self.cfg.diameter_prior_sd_mm / 2.0, self.cfg.diameter_memory_s)
            for n, g in self.geo.items()
        }
        self._info = np.empty(2)
        f = float(camera.K[0, 0])
        self._f = f
        self._s = camera.width / 1920.0  # pixel thresholds are for a 1920-pixel-wide image
        self._w_across = np.full(4, f / self.cfg.sigma_across_px)
        self._w_along = np.full(4, f / self.cfg.sigma_along_px)
        self._wr = min(math.sqrt(2.0) * self.cfg.sigma_across_px / self.cfg.sigma_width_px, 1.0)
        self._p: dict[str, np.ndarray | None] = dict.fromkeys(self.geo)
        self._kf = {
            n: TipKalman(self.cfg.accel_mm_s2, self.cfg.coast_damping_per_s) for n in self.geo
        }
        self._t_last: dict[str, float] = dict.fromkeys(self.geo, -np.inf)
        self._t_meas: dict[str, float] = dict.fromkeys(self.geo, -np.inf)
        self._gated: dict[str, int] = dict.fromkeys(self.geo, 0)
        self._last_innov: dict[str, np.ndarray | None] = dict.fromkeys(self.geo)
        self._exiting: dict[str, bool] = dict.fromkeys(self.geo, False)
        self._out_p = np.empty(3)
        self._out_cov = np.empty((3, 3))
        self._J = np.empty((3, 3))  # scratch of _pivot.fit_tip
        self._outline, self._shifts = np.empty((4, 2)), np.empty(2)  # of _pivot.end_shifts
        self._meas6 = np.full((6, 2), np.nan)  # corners and end apexes, for the kernels
        self._tip_o = np.empty(3)  # hidden_corners: the other instrument's tip
        self._d3 = np.empty(3)  # _other_pose: the shaft's direction
        self._apex: np.ndarray | None = None  # this frame's end apexes (2, 2), normalised
        self.last_state: dict[str, tuple | None] = dict.fromkeys(self.geo)
        # This step's fit as a measurement of the tip, (z (3,), R (3, 3)) before any gating,
        # None when nothing was fitted: what an offline smoother re-weighs (smoother.py).
        self.last_fit: dict[str, tuple | None] = dict.fromkeys(self.geo)
        self._fixed: set[str] = set() if self.cfg.estimate_diameter else set(self.geo)
        self._clean: dict[str, int] = dict.fromkeys(self.geo, 0)
        # Per band: how many radius measurements fell below the lower bound, and their sum.
        self._below: dict[str, tuple[int, float]] = dict.fromkeys(self.geo, (0, 0.0))
        # Restarts (restart_frames): per band, its detected frames in a row whose ends' bulge
        # says the other end is the farther, the last time the two agreed, and the times of
        # its restarts; ``restarted``: the bands restarted in the last call.
        self._disagree: dict[str, int] = dict.fromkeys(self.geo, 0)
        self._agreed_t: dict[str, float] = dict.fromkeys(self.geo, -np.inf)
        self.restarts: dict[str, list[float]] = {n: [] for n in self.geo}
        self.restarted: set[str] = set()
        m = self.cfg.box_margin_mm
        # A tip may rise above the trocars (they sit low in the box's front wall) but not
        # above the camera, which looks down from the lid.
        top = max(float(self.C[2]), *(float(ins.trocar_mm[2]) for ins in rig.instruments))
        self._box = (
            np.array([-rig.pad.width_mm / 2 - m, -rig.pad.depth_mm / 2 - m, -m / 4]),
            np.array([rig.pad.width_mm / 2 + m, rig.pad.depth_mm / 2 + m, top]),
        )
        _pivot.warm_up()

    def diameters(self, session: bool = False) -> dict[str, DiameterEstimate]:
        """Each band's effective diameter as estimated so far: the online estimate in use now,
        or with ``session`` the whole session's (:meth:`BandRadius.session_r`, what a report
        gives as the band's diameter)."""
        out = {}
        for n, rad in self.radius.items():
            m = self._markers[n]
            r = self._clamped(n, rad.session_r()) if session and rad.frames else self.geo[n].r
            below, total = self._below[n]
            held = below > 0 and n not in self._fixed and r <= self._bounds(n)[0] * (1 + 1e-9)
            out[n] = DiameterEstimate(
                n, 2.0 * r, 2.0 * rad.sd, rad.frames, m.band_prior_mm, m.diameter_mm,
                2.0 * total / below if held else float("nan"), tuple(self.restarts[n]),
            )  # fmt: skip
        return out

    def splice_backward(self, back: ModelEstimator, t_end: float) -> dict[str, float]:
        """Each band's diameter measurements spliced with those of ``back``, the same frames
        run backward in time (times ``t_end - t``): :meth:`BandRadius.splice`. Per band
        spliced, the time from which this estimator's own measurements are kept."""
        out = {}
        for n, rad in self.radius.items():
            if rad.frames and n not in self._fixed and n in back.radius:
                out[n] = rad.splice(back.radius[n], t_end)
        return out

    def diameter_schedules(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per band with measurements: (times (K,), diameters (K,) mm), the offline estimate
        at each measurement's time (:meth:`BandRadius.schedule` over
        ``diameter_offline_memory_s``), within the online estimate's bounds."""
        out = {}
        for n, rad in self.radius.items():
            if rad.frames and n not in self._fixed:
                t, r = rad.schedule(self.cfg.diameter_offline_memory_s)
                out[n] = (t, 2.0 * self._clamped(n, r))
        return out

    def _kmeas(self, meas: np.ndarray) -> np.ndarray:
        """``meas`` (4, 2) with this frame's end apexes as rows 4 and 5, for the kernels
        (:func:`lapsight.pose._pivot._residuals`); ``meas`` itself when there are none."""
        if self._apex is None:
            return meas
        self._meas6[:4] = meas
        self._meas6[4:] = self._apex
        return self._meas6

    def _bounds(self, name: str) -> tuple[float, float]:
        """The band radius's bounds (:func:`radius_bounds`)."""
        return radius_bounds(self.radius[name].prior_r, self.geo[name].r_shaft, self.cfg)

    def _clamped(self, name: str, r):
        """``r`` within :meth:`_bounds`."""
        lo, hi = self._bounds(name)
        return np.clip(r, lo, hi)

    def fix_diameter(self, name: str, diameter_mm: float) -> None:
        """Use ``diameter_mm`` for ``name``'s band from now on, no longer estimated (the
        second, offline pass of :func:`lapsight.pipeline.track_video` gives it the first
        pass's estimate)."""
        self.geo[name].r = diameter_mm / 2.0
        self._fixed.add(name)

    def _learn_radius(self, g: _Geometry, meas: np.ndarray, p: np.ndarray, rms: float, t: float):
        """Let a clean frame's fit (all four corners measured, nothing covering them) measure
        the band's radius (:class:`BandRadius`). While the estimate is still uncertain the
        frame is refitted at the radius it says (a few Gauss-Newton steps of the joint fit),
        so that a rig value far off (thick tape) does not stay wrong for long."""
        rad = self.radius[g.name]
        r = g.r
        lo, hi = self._bounds(g.name)
        steps = 3 if rad.frames < 10 else 1
        for _ in range(steps):
            if not _pivot.radius_information(
                p, g.T, self.R, self.t, self.C, r, g.o, g.length, self._kmeas(meas),
                self._w_across, self._w_along, self._info, 1.0, g.r_shaft,
            ):  # fmt: skip
                return
            raw = r + self._info[0]
            if raw < lo:  # the widths say a band thinner than its shaft: held (diameters())
                self._below[g.name] = (self._below[g.name][0] + 1, self._below[g.name][1] + raw)
            r_new = min(max(raw, lo), hi)
            if abs(r_new - r) < 1e-4 or steps == 1:
                r = r_new
                break
            refit = _pivot.fit_pivot(
                p, g.T, self.R, self.t, self.C, r_new, g.o, g.length, self._kmeas(meas),
                self._w_across, self._w_along, self.cfg.iterations, self._out_p, self._out_cov,
                self._wr, g.r_shaft,
            )  # fmt: skip
            r = r_new
            if not np.isfinite(refit):
                return
            p = self._out_p.copy()
            rms = refit
        info = self._info[1] / max(1.0, rms * rms)
        # The 2D width's systematic error, in mm of radius at this band's image width.
        width_px = (
            0.5 * self._f * (math.hypot(*(meas[0] - meas[1])) + math.hypot(*(meas[3] - meas[2])))
        )
        floor = self.cfg.width_bias_px * r / max(width_px, 1.0)
        if rad.update(r, info, t, floor):
            g.r = min(max(rad.r, lo), hi)

    def initial_guess(self, g: _Geometry, meas: np.ndarray) -> np.ndarray | None:
        """Pivot parameters from the corners alone: the shaft from the trocar through the band's
        centre placed by its image width (:func:`band_centre_from_width`)."""
        P = band_centre_from_width(meas, g.r, self.R, self.C)
        if P is None:
            return None
        d = P - g.T
        n = _norm3(d)
        a, b = pivot_of_direction(d / n)
        return np.array([a, b, n + g.o + g.length / 2.0])

    def _fit(self, g: _Geometry, meas: np.ndarray, p0: np.ndarray, scale: float, max_rms=None):
        rms = _pivot.fit_pivot(
            p0,
            g.T,
            self.R,
            self.t,
            self.C,
            g.r,
            g.o,
            g.length,
            self._kmeas(meas),
            self._w_across if scale == 1.0 else self._w_across / scale,
            self._w_along if scale == 1.0 else self._w_along / scale,
            self.cfg.iterations,
            self._out_p,
            self._out_cov,
            self._wr,
            g.r_shaft,
        )
        if not np.isfinite(rms) or rms > (self.cfg.max_rms if max_rms is None else max_rms):
            return None
        p = self._out_p.copy()
        if not self._plausible(g, p):
            return None
        return p, self._out_cov.copy(), float(rms)

    def _drop_false_end(self, g: _Geometry, meas: np.ndarray, pred_tip: np.ndarray) -> np.ndarray:
        """A thread wound over the band or the other shaft across it can make the tracker see
        an end where there is none, and the band shorter than it is, consistently over many
        frames. Against the outline the filter predicts, the two ends of a moving band shift
        alike; an end that shifts ``false_end_px`` more than the other is dropped (NaN)."""
        shifts = self._shifts
        _pivot.end_shifts(
            meas, pred_tip, g.T, self.R, self.t, self.C, g.r, g.o, g.length, self._outline, shifts
        )
        dist, prox = shifts[0] * self._f, shifts[1] * self._f
        if not (math.isfinite(dist) and math.isfinite(prox)):
            return meas
        if abs(dist - prox) <= self.cfg.false_end_px * self._s:
            return meas
        out = meas.copy()
        out[[0, 1] if dist > prox else [2, 3]] = np.nan
        return out

    def _plausible(self, g: _Geometry, p: np.ndarray) -> bool:
        """Is the fitted pose one the box allows: the whole band beyond the trocar, the tip
        inside the box (over the pad grown by the margin, above its surface, below the camera)?
        (:func:`~lapsight.pose._pivot.plausible`)"""
        lo, hi = self._box
        return bool(_pivot.plausible(p, g.T, g.o, g.length, lo, hi))

    def hidden_corners(
        self, ob: MarkerObservation, other: MarkerObservation, t: float
    ) -> np.ndarray:
        """Which corners (4,) of ``ob``'s band the other instrument may be covering at time
        ``t``: its viewing ray passes within ``shaft_margin_mm`` of the other instrument, in
        front of this band, as the two filters predict them. The other is a cylinder about its
        axis from the trocar to its tip: the shaft's radius up to the band's distal end, then
        its jaws, opened up to ``jaw_reach`` of the tip offset either side. The tracker's "end"
        there may be the other's edge: a pixel or two off, millimetres in depth."""
        out = np.zeros(4, bool)
        name, oname = ob.instrument, other.instrument
        kf, kf_o = self._kf[name], self._kf[oname]
        if ob.status != DETECTED or not kf_o.initialised:
            return out
        g, go = self.geo[name], self.geo[oname]
        last, last_o = self._t_last[name], self._t_last[oname]
        # Each filter's tip carried on its velocity to t; the compiled check (_pivot.hidden).
        _pivot.hidden(
            ob.corners_flat, self.cam.K_inv, self.R, self.C,
            kf.x, t - last if math.isfinite(last) else 0.0, g.T, g.o, g.length, kf.initialised,
            kf_o.x, t - last_o if math.isfinite(last_o) else 0.0, go.T, go.o, go.length, go.r,
            go.r + self.cfg.jaw_reach * go.o, self.cfg.shaft_margin_mm, self._tip_o, out,
        )  # fmt: skip
        return out

    def _other_pose(self, g: _Geometry, p: np.ndarray, bulge_cos: float, t: float) -> bool:
        """Has the pose ``p`` fitted at ``t`` s, with the ends' own ``bulge_cos`` of the frame,
        made the ``restart_frames``-th frame in a row in which the two say opposite ends are
        the farther, each by ``restart_cos`` or more? (A frame in which one of them cannot tell
        leaves the run as it is; one in which they agree ends it.)"""
        least = self.cfg.restart_cos
        if self.cfg.restart_frames <= 0 or not abs(bulge_cos) >= least:  # NaN too
            return False
        _pivot.direction(p[0], p[1], self._d3)  # the tip T + s d, without an array per frame
        s, (dx, dy, dz) = float(p[2]), self._d3
        tip = (g.T[0] + s * dx, g.T[1] + s * dy, g.T[2] + s * dz)
        c = band_view_cos(g.T, tip, g.o + 0.5 * g.length, self.C)
        if not abs(c) >= least:
            return False
        if (c > 0.0) == (bulge_cos > 0.0):
            self._disagree[g.name] = 0
            self._agreed_t[g.name] = t
            return False
        self._disagree[g.name] += 1
        return self._disagree[g.name] >= self.cfg.restart_frames

    def _restart(self, name: str, t: float) -> None:
        """``name``'s 3D anew from the next fit (:attr:`ModelConfig.restart_frames`): no pose,
        the filter uninitialised, and its band's radius as it was when its pose and the ends'
        bulge last agreed."""
        self.restarts[name].append(t)
        self.restarted.add(name)
        if name not in self._fixed:
            rad = self.radius[name]
            rad.truncate(self._agreed_t[name])
            self.geo[name].r = float(self._clamped(name, rad.r))
            self._clean[name] = 0
        self._p[name] = None
        self._kf[name].initialised = False
        self._t_meas[name] = -np.inf
        self._gated[name] = 0
        self._last_innov[name] = None
        self._disagree[name] = 0

    def step(
        self, ob: MarkerObservation, t: float, hidden: np.ndarray | None = None
    ) -> TipEstimate:
        """The tip of ``ob``'s instrument at time ``t``; also leaves the filter's state of this
        step in ``last_state[instrument]`` for a smoother (None when the tip is lost).
        ``hidden`` (4,) bool: corners the other instrument may cover (:meth:`hidden_corners`)."""
        est = self._step(ob, t, hidden)
        kf = self._kf[ob.instrument]
        self.last_state[ob.instrument] = (
            (kf.x.copy(), kf.P.copy(), kf.last_prediction)
            if est.status != LOST and kf.initialised
            else None
        )
        return est

    def _step(
        self, ob: MarkerObservation, t: float, hidden: np.ndarray | None, anew: bool = False
    ) -> TipEstimate:
        self.last_fit[ob.instrument] = None
        if ob.status != LOST:
            self._exiting[ob.instrument] = ob.exiting
        g = self.geo[ob.instrument]
        kf = self._kf[ob.instrument]
        name = ob.instrument
        dt = t - self._t_last[name] if np.isfinite(self._t_last[name]) else 0.04
        dt = dt if dt > 0 else 0.04
        self._t_last[name] = t
        coasting = (t - self._t_meas[name]) > 1.5 * dt
        pred = kf.predict(dt, coasting) if kf.initialised else None
        fit = None
        gap = t - self._t_meas[name]
        reacquire = gap > self.cfg.reacquire_s  # after a gap: start anew from the image alone
        clean = False  # may this frame measure the band's radius?
        self._apex = (
            _normalised(self.cam, ob.apex_flat)
            if self.cfg.end_apex and ob.apex_flat is not None  # (detected bands only)
            else None
        )
        if ob.status != LOST and np.isfinite(ob.corners_flat).any():
            scale = 1.0 if ob.status == DETECTED else self.cfg.predicted_weight
            if ob.status == DETECTED or (scale > 0 and not reacquire):
                meas = _normalised(self.cam, ob.corners_flat)
                clean = (
                    ob.status == DETECTED
                    and name not in self._fixed
                    and ob.parts == 1
                    and not ob.crossing
                    and (hidden is None or not hidden.any())
                    and bool(np.isfinite(meas).all())
                )
                if clean and self.radius[name].frames < 10:
                    # The radius is still the rig's guess, perhaps far off (thick tape): let
                    # this frame correct it before its fit is judged by its residual.
                    start = self._p[name] if not reacquire else None
                    start = start if start is not None else self.initial_guess(g, meas)
                    rough = self._fit(g, meas, start, 1.0, np.inf) if start is not None else None
                    if rough is not None:
                        self._learn_radius(g, meas, rough[0], rough[2], t)
                p0 = None if reacquire else self._p[name]
                if p0 is not None and pred is not None:
                    meas = self._drop_false_end(g, meas, pred)
                if p0 is not None:
                    fit = self._fit(g, meas, p0, scale)
                if fit is None or fit[2] > self.cfg.refit_rms:
                    # No previous pose, or the fit from it went wrong: start from the corners.
                    guess = self.initial_guess(g, meas)
                    again = self._fit(g, meas, guess, scale) if guess is not None else None
                    if again is not None and (fit is None or again[2] < fit[2]):
                        fit = again
                if (
                    fit is not None
                    and fit[2] > self.cfg.refit_rms
                    and (p_last := self._p[name]) is not None
                ):
                    # Still a poor fit: one end is probably false (a thread wound over the band,
                    # the other shaft across it). Fit each end alone and keep the better.
                    for drop in ((2, 3), (0, 1)):
                        part = meas.copy()
                        part[list(drop)] = np.nan
                        one = self._fit(g, part, p_last, scale)
                        if one is not None and one[2] < fit[2]:
                            fit = one
                            clean = False  # one end only: it pins no radius
        if (
            fit is not None
            and not anew
            and ob.status == DETECTED
            and self._other_pose(g, fit[0], ob.bulge_cos, t)
        ):
            # On the other pose for restart_frames frames: this frame again, from the image.
            self._restart(name, t)
            return self._step(ob, t, hidden, anew=True)
        if fit is not None and clean and self.radius[name].frames >= 10:
            full = np.isfinite(meas).all()  # the fit kept both ends (no false end dropped)
            # Settled after a hundred frames, the radius learns from every fourth (it hardly
            # moves, and the per-frame budget is tight).
            self._clean[name] += 1
            settled = self.radius[name].frames >= 100 and self._clean[name] % 4
            if full and not settled and fit[2] <= self.cfg.refit_rms:
                self._learn_radius(g, meas, fit[0], fit[2], t)
        if fit is not None:
            p, cov, rms = fit
            # The fit as a tip: z = T + s d, Rz = J cov J^T inflated by the residual, and where
            # corners on the other instrument's outline may be its edge, not the band's, the
            # fit is worth less than its residuals say (depth most).
            inflate = max(1.0, rms * rms)
            if hidden is not None and hidden.any():
                inflate *= self.cfg.hidden_sigma**2
            z, Rz = np.empty(3), np.empty((3, 3))
            _pivot.fit_tip(p, g.T, cov, inflate, z, Rz, self._J)
            self.last_fit[name] = (z, Rz)
            if not kf.initialised or reacquire:
                kf.reset(z, Rz)
            else:
                # A fit far from the prediction (a wrong corner) is down-weighted so that its
                # Mahalanobis distance is at most the gate: a Huber-like robust update.
                # A run of such fits off the same way is a manoeuvre the motion model did not
                # foresee (a quick pull back along the shaft), not a wrong corner: after
                # ``gate_run`` of them the fits are taken as they are, so the filter catches up.
                innov = z - kf.x[:3]
                d2 = kf.distance2(z, Rz)
                if d2 > self.cfg.gate_chi2:
                    # Gated again, the same way as last time: a manoeuvre; any other way: noise.
                    last = self._last_innov[name]
                    same = last is not None and float(innov @ last) > 0.0
                    self._gated[name] = self._gated[name] + 1 if same else 1
                    self._last_innov[name] = innov
                    if self._gated[name] <= self.cfg.gate_run:
                        Rz = Rz * (d2 / self.cfg.gate_chi2)
                else:
                    self._gated[name] = 0
                    self._last_innov[name] = None
                kf.update(z, Rz)
            self._p[name] = p
            self._t_meas[name] = t
            status = DETECTED if ob.status == DETECTED else PREDICTED
        else:
            rms = np.nan
            # A band that left the image (lost in 2D right after nearing its border) takes the
            # tip out of view: it is lost now, not extrapolated out there.
            gone = ob.status == LOST and self._exiting[name]
            if gone or pred is None or (t - self._t_meas[name]) > self.cfg.max_predict_s:
                self._p[name] = None
                if kf.initialised and (gone or (t - self._t_meas[name]) > self.cfg.max_predict_s):
                    kf.initialised = False
                return _lost(name)
            status = PREDICTED
        tip = kf.position
        P = kf.P
        sd = np.sqrt(np.maximum((P[0, 0], P[1, 1], P[2, 2]), 0.0))
        d = tip - g.T
        n = _norm3(d)
        a, b = pivot_of_direction(d / n)
        return TipEstimate(name, status, tip, sd, a, b, n, rms)

    def __call__(
        self, observations: tuple[MarkerObservation, ...], t: float
    ) -> tuple[TipEstimate, ...]:
        self.restarted = set()
        if len(observations) != 2:
            return tuple(self.step(ob, t) for ob in observations)
        a, b = observations
        # Both from the filters' predictions, before either filter takes this frame.
        hidden = (self.hidden_corners(a, b, t), self.hidden_corners(b, a, t))
        return (self.step(a, t, hidden[0]), self.step(b, t, hidden[1]))


class PaperEstimator:
    """The seed paper's estimator (its section "Tool Tip Position Tracking in 3D"), faithfully:

    1. Eq. 6 at the front edge C (c0-c1) and the rear edge B (c3-c2): the image perimeter of the
       band's rectangle at C is 2 (C + A_C), A_C = C A^/C^ (the known ratio of the band's length
       A^ to its width C^), and its real perimeter 2 (A^ + C^); their ratio d is mm per pixel,
       the edge's depth f d. (The ratio reduces to C^ / C: depth from the edge's image length.)
    2. The depth difference D_tape of the two edges gives the inclination out of the image plane,
       sin(beta_img) = D_tape / A^; the line between the two edges' centres gives the direction
       in it. Back in the box frame, the shaft's direction gives alpha and beta of Eq. 4.
    3. The insertion y0 places the band where it is seen: the band's centre (the two edge centres
       at their depths) projected on the shaft line through the trocar, plus the tip offset and
       half the band.
    4. The tip: Eq. 4-5, T + Rot(z, alpha) Rot(x, beta) Trans(y, y0) about the trocar T.

    Hidden bands: the 2D tracker's Kalman corners (``predicted``), as in the paper; no 3D filter.
    """

    name = "paper"

    def __init__(self, rig: Rig, camera: CameraModel, pose: Pose) -> None:
        self.cam = camera
        self.R, self.t = pose.R, pose.t
        self.f = float(camera.K[0, 0])
        self.geo = {ins.name: _Geometry(ins) for ins in rig.instruments}

    def step(self, ob: MarkerObservation, t: float) -> TipEstimate:
        g = self.geo[ob.instrument]
        c = ob.corners_flat
        if ob.status == LOST or not np.isfinite(c).all():
            return _lost(ob.instrument)
        width = 2.0 * g.r
        depths, centres = [], []
        for a, b in ((0, 1), (3, 2)):  # front edge C, rear edge B
            edge_px = float(np.hypot(*(c[a] - c[b])))
            if edge_px <= 0:
                return _lost(ob.instrument)
            A_C = edge_px * g.length / width  # the band's length at this edge's scale
            d = 2.0 * (g.length + width) / (2.0 * (edge_px + A_C))  # Eq. 6, mm per px
            depths.append(self.f * d)
            centres.append(0.5 * (c[a] + c[b]))
        # The two edge centres in the camera frame at their depths.
        P = []
        for Z, m in zip(depths, centres, strict=True):
            ray = self.cam.K_inv @ np.array([m[0], m[1], 1.0])
            P.append(Z * ray / ray[2])
        v_img = P[0] - P[1]  # rear -> front, camera frame
        D_tape = depths[1] - depths[0]  # the rear edge is this much deeper than the front
        sin_b = max(-1.0, min(1.0, D_tape / g.length))
        in_plane = v_img[:2] / (np.linalg.norm(v_img[:2]) + 1e-12)
        cos_b = math.sqrt(1.0 - sin_b * sin_b)
        d_cam = np.array([in_plane[0] * cos_b, in_plane[1] * cos_b, -sin_b])
        d_box = self.R.T @ d_cam
        alpha, beta = pivot_of_direction(d_box)
        mid_box = self.R.T @ (0.5 * (P[0] + P[1]) - self.t)
        y0 = float((mid_box - g.T) @ d_box) + g.length / 2.0 + g.o
        tip = g.T + y0 * d_box  # Eq. 4-5
        return TipEstimate(ob.instrument, ob.status, tip, _NAN3.copy(), alpha, beta, y0, np.nan)

    def __call__(
        self, observations: tuple[MarkerObservation, ...], t: float
    ) -> tuple[TipEstimate, ...]:
        return tuple(self.step(ob, t) for ob in observations)


def make_estimator(
    name: str, rig: Rig, camera: CameraModel, pose: Pose, model: ModelConfig | None = None
):
    """The estimator called ``name`` ("model" or "paper"); ``model``: the model estimator's
    settings (None: the defaults)."""
    if name == "model":
        return ModelEstimator(rig, camera, pose, model)
    if name == "paper":
        return PaperEstimator(rig, camera, pose)
    raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}")
