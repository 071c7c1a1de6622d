"""The 2D marker tracker: both instruments' band corners in every frame (the paper's overall
procedure, steps 1-10).

Per instrument and frame:

1. If a "specific case" held in the previous frame (area inconsistent with the one before, an
   unrealistic jump, no four corners) or the tracker is starting, search the practical workspace
   (the image of the box volume above the pad plus a margin; the full frame without a camera
   pose); otherwise
2. search a square ROI about the centroid predicted from the motion (Eq. 1's edge);
3-8. HSV mask; its parts grouped and judged by what a band about its trocar can look like there,
   so that things of the band's colour that are not the band (pegs, rings, a coloured shaft)
   are left out (:mod:`lapsight.detection.candidates`); convex-hull regrouping of the best
   group, sub-pixel corners (:mod:`lapsight.detection.corners`), which must be a band's too;
9. if the band crosses the other instrument (Eq. 2, 3) and looks cut, or leaves the view, or is
   not found, take the Kalman prediction of the missing corners (flattened like detected ones);
   a band seen at one end only keeps that end's measured corners;
10. output the corners: ``detected`` (measured), ``predicted`` (Kalman), or ``lost`` (NaN, after
    ``max_predict_s`` without a detection or once the prediction has left the image).

Identity cannot swap: each instrument is found by its own band colour, in its own window.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from lapsight.camera import CameraModel, Pose, camera_from_config, pose_from_config
from lapsight.detection import _scan
from lapsight.detection.candidates import (
    CORNERS,
    CORNERS_FITTED,
    BandEnvelope,
    BandShape,
    Candidate,
    CornerJudgement,
    Prediction,
    judge_corners,
    on_its_shaft,
    select,
)
from lapsight.detection.color import BandColor
from lapsight.detection.corners import BandMeasurement, measure_band
from lapsight.detection.roi import Need, RoiParams, square_window, window_edge
from lapsight.formats.csvfiles import DETECTED, LOST, PREDICTED
from lapsight.rig import InstrumentConfig, Rig, TrackingConfig
from lapsight.tracking import _kf, occlusion
from lapsight.tracking.kalman import CornerKalman

_NAN4 = np.full((4, 2), np.nan)
_COARSE_TRIES = 4  # places of a large search measured at full resolution, at most
_WINDOW_TRIES = 2  # candidate groups of one window measured, at most
_WIDTH_MISFITS_KEPT = 500


_RIG_DEFAULTS = TrackingConfig()


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Tracking parameters (pixel values are for a 1920-pixel-wide image and scale with it).

    ``roi``: Eq. 1's constants. ``roi_cover``: also make the window at least 1.3 x the band's last
    length plus twice its motion (our addition: Eq. 1 alone can be smaller than a band close to
    the camera). ``workspace_margin_mm`` and ``workspace_height_mm``: the practical workspace is
    the box volume over the pad grown by the margin, up to that height. ``area_ratio``: the
    largest change of the band's area from one detection to the next that is still consistent.
    ``max_jump``: the largest centroid jump from the prediction, in Eq. 1's c_g,vmax units.
    ``max_predict_s``: how long the Kalman filter may stand in before the band counts as lost.
    ``startup_frames``: full-frame detection on the first frames. What a rig's ``[tracking]``
    table can set takes its default from :class:`lapsight.rig.TrackingConfig` (the one
    schema); the rest is not the user's to tune."""

    roi: RoiParams = field(default_factory=RoiParams)
    roi_cover: bool = _RIG_DEFAULTS.roi_cover
    workspace_margin_mm: float = _RIG_DEFAULTS.workspace_margin_mm
    workspace_height_mm: float = 150.0
    min_part_px: float = 8.0
    area_ratio: float = 2.5
    max_jump: float = 3.0
    max_predict_s: float = _RIG_DEFAULTS.max_predict_s
    startup_frames: int = 2
    crossing_margin_px: float = 12.0
    #: Degrees added to every judgement of a band's axis against the direction toward its
    #: trocar, for rigs whose trocars are only guessed (``calibrate trocars``: 15 mm off at
    #: 150 mm is 6 degrees, more than a band's own 4-6, and variant 16's left band of
    #: ``bench robustness`` was refused in 70 % of its sweep's frames).
    trocar_slack_deg: float = 0.0

    @classmethod
    def from_rig(cls, rig: Rig) -> TrackerConfig:
        """The rig's ``[tracking]`` values (the defaults where it has none)."""
        t = rig.tracking
        roi = RoiParams(
            t.a_max_px2, t.omega_max_px, t.omega_min_px, t.cg_vmax_px, t.reference_width_px
        )
        return cls(
            roi=roi,
            roi_cover=t.roi_cover,
            workspace_margin_mm=t.workspace_margin_mm,
            max_predict_s=t.max_predict_s,
        )


@dataclass(frozen=True, slots=True)
class MarkerObservation:
    """One instrument's band in one frame.

    ``corners_px`` (4, 2) float64 raw pixels (c0, c1 distal, c2, c3 proximal; NaN when lost);
    ``corners_flat`` (4, 2) float64 the same corners flattened (undistorted pixels of the ideal
    pinhole camera with the rig's K); ``centroid_px`` (2,) the mean of the corners; ``status``
    detected, predicted or lost; ``roi`` the searched window (x0, y0, x1, y1), end-exclusive;
    ``search`` "roi", "workspace" or "none"; ``area_px`` the regrouped band area found (NaN if
    none); ``crossing`` the other instrument is over or next to this band; ``exiting`` it is
    near or past the image border; ``parts``: how many separate pieces of band colour the
    regrouping joined (more than one: a thread or a shaft lies across the band); ``others``: how
    many other parts of the band's colour the window held that were left out of the band
    (things of its colour that are not the band: pegs, rings, a coloured shaft); ``apex_flat``
    (2, 2) flattened pixels or None: each end's visible arc at its apex, distal then proximal
    (``BandMeasurement.apex_flat``; detected bands only); ``bulge_cos``: cos psi as the ends'
    own bulges say it (``BandMeasurement.bulge_cos``; NaN: not detected, or no end fitted)."""

    instrument: str
    status: str
    corners_px: np.ndarray
    corners_flat: np.ndarray
    centroid_px: np.ndarray
    roi: tuple[int, int, int, int]
    search: str
    area_px: float
    crossing: bool
    exiting: bool
    parts: int = 1
    others: int = 0
    apex_flat: np.ndarray | None = None
    bulge_cos: float = math.nan


def _median(values) -> float:
    """np.median of floats (NaN if one is NaN) without numpy.ma, which np.median imports on its
    first call (13 ms of a run)."""
    if any(math.isnan(v) for v in values):
        return math.nan
    return float(statistics.median(values))


VIEW_SIGN_MIN = 0.1
"""|cos psi| from the 3D below which the 3D does not say which end is the farther (the band
seen within 6 degrees of side-on, where the ends hardly bulge either way)."""


SPAN_VIEW_SIGN_MIN = 0.15
"""|cos psi| from :meth:`InstrumentTracker.span_view_cos` (no 3D pose) below which it does not
say which end is the farther. Measured on every tenth frame of the 24 robustness variants'
detected bands (7,176, against truth.toml's poses; ``scripts/offline3d.py viewsign``): 0.04
off (sd), and of the 6,014 with 0.15 or more (and truly 0.1 or more), none had the wrong sign
(none of 6,369 from 0.1)."""
_SPAN_DISTANCES = 200  # distances along the band's ray scanned for its span (geometric)


def _tip_sign(view_cos: float, least: float = VIEW_SIGN_MIN) -> float:
    """+1 when ``view_cos`` says the tip end is the farther, -1 the nearer, 0 when it cannot
    tell (below ``least``, or NaN)."""
    if not abs(view_cos) >= least:  # NaN too
        return 0.0
    return 1.0 if view_cos > 0 else -1.0


class InstrumentTracker:
    """Follows one instrument's band."""

    def __init__(
        self,
        ins: InstrumentConfig,
        camera: CameraModel,
        pose: Pose | None,
        workspace: tuple[int, int, int, int],
        cfg: TrackerConfig,
        envelope: BandEnvelope | None = None,
        pad: BandColor | None = None,
    ) -> None:
        self.name = ins.name
        self.cam = camera
        self.cfg = cfg
        self.s = camera.width / cfg.roi.reference_width_px
        self.roi = cfg.roi.scaled(camera.width)
        self.color = BandColor.from_hsv(ins.marker.hsv_low, ins.marker.hsv_high)
        self.band_length_mm = ins.marker.length_mm
        self.aspect = ins.marker.band_prior_mm / ins.marker.length_mm
        self.band_diameter_mm = ins.marker.band_prior_mm
        self.shaft_diameter_mm = ins.marker.diameter_mm
        # cos psi of the band's view from the 3D (MarkerTracker.use_band_view), NaN unknown.
        self.view_cos = math.nan
        self.diameter_fitted = False  # the 3D estimator's fit of it has come back
        # What the band can look like about its trocar, to tell it from other things of its
        # colour (detection/candidates.py); without a camera pose only its shape is known.
        self.envelope = envelope
        self.band_shape = BandShape.from_aspect(self.aspect)
        self.pad = pad  # the pad's colour: a band's shaft, not the pad, runs on beyond it
        # Blobs that were the band in every way but their width (the rig's diameter may be
        # wrong): the diameters they imply, mm, one per frame without a detection.
        self.width_misfits: deque[float] = deque(maxlen=_WIDTH_MISFITS_KEPT)
        self._width_kappa: float | None = None
        self.workspace = workspace
        self.kf = CornerKalman(accel_px_s2=1500.0 * self.s, meas_px=0.5, damping_per_s=5.0)
        # Which end is proximal: the one toward the trocar, which is usually off the image and
        # often far outside the cone where the camera's distortion model holds. So it is never
        # projected: the direction toward it is worked out from each band's position with rays
        # and the ideal projection (CameraModel.direction_toward).
        self.trocar_cam = (
            pose.to_camera(np.asarray(ins.trocar_mm, float)) if pose is not None else None
        )
        side = 0.0 if ins.trocar_mm[0] < 0 else camera.width - 1.0
        self._toward_default = np.array([side, camera.height * 1.5])
        self.frames = 0
        self.last_t: float | None = None
        self.t_detect = -np.inf
        self.area = np.nan
        self.length = np.nan
        self.band_length = np.nan
        self.shape = _NAN4  # the corners at the last full detection
        self._other: np.ndarray | None = None  # the other instrument's corners, this frame
        self.specific_case = True
        self.lost = True
        self.last = _NAN4

    def span_view_cos(self, corners_px: np.ndarray) -> float:
        """cos psi (:meth:`lapsight.processing.FrameProcessor.view_cos`) from measured corners
        (4, 2) raw px alone, before the 3D has a pose: the band's distance along the ray of
        its centre is where a band ``length_mm`` long about the trocar spans the measured
        distance between its ends' midpoints, and its shaft runs from the trocar through
        there. The span hangs on the length (a ruler's) and not on the tape or the width, and
        hardly on which end the end fit took for the farther (that moves both ends the same
        way). Where the span fits several distances of both signs, or none: NaN. Without a
        camera pose: NaN.

        Without it the end fit reads which end is the farther from the ends' own curvature,
        which a dark band's ends on a dark shaft can get wrong (variant 22 of ``lapsight bench
        robustness`` began 6.6 px off along its band so)."""
        if self.trocar_cam is None or not np.isfinite(corners_px).all():
            return math.nan
        c = corners_px
        dm, pm = 0.5 * (c[0] + c[1]), 0.5 * (c[2] + c[3])
        span = math.hypot(*(dm - pm))
        q = self.cam.unproject((0.5 * (dm + pm)).reshape(1, 2))[0]
        far = 3.0 * float(np.linalg.norm(self.trocar_cam)) + 100.0
        D = np.geomspace(5.0, far, _SPAN_DISTANCES)
        P = np.multiply.outer(D, q)
        a = P - self.trocar_cam
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        ends = np.concatenate(
            [P + (0.5 * self.band_length_mm) * a, P - (0.5 * self.band_length_mm) * a]
        )
        ok = self.cam.valid(ends).reshape(2, -1).all(axis=0)
        raw = np.full((len(ends), 2), np.nan)
        seen = np.tile(ok, 2)
        raw[seen] = self.cam.project(ends[seen])
        img = raw.reshape(2, -1, 2)
        f = np.linalg.norm(img[0] - img[1], axis=1) - span
        cos = a @ q
        k = np.flatnonzero(np.isfinite(f[:-1]) & np.isfinite(f[1:]) & ((f[:-1] > 0) != (f[1:] > 0)))
        if not k.size:
            return math.nan
        roots = cos[k] + (cos[k + 1] - cos[k]) * f[k] / (f[k] - f[k + 1])
        if (roots > 0).any() and (roots < 0).any():
            return math.nan
        return float(roots[np.argmin(np.abs(roots))])

    def toward_trocar(self, uv: np.ndarray) -> np.ndarray:
        """The raw-image unit direction (2,) from a band seen at ``uv`` toward its trocar
        (its proximal end): from the 3D trocar through the camera's rays, or, with no camera
        pose, toward the image's bottom corner on the trocar's side."""
        if self.trocar_cam is not None:
            d = self.cam.direction_toward(uv, self.trocar_cam)
            if np.isfinite(d).all() and (d != 0).any():
                return d
        toward = self._toward_default - uv
        return toward / (np.linalg.norm(toward) + 1e-12)

    def _toward_fast(self, uv: np.ndarray) -> np.ndarray:
        """:meth:`toward_trocar` from the envelope's grid (interpolated: a few microseconds
        instead of a ray's Newton solve), worked out exactly where the grid has none."""
        if self.envelope is not None:
            d = self.envelope.toward_at(uv)
            if d is not None:
                return d
        return self.toward_trocar(uv)

    def _diameter_factor(self) -> float:
        """The band's current diameter over the one its envelope was built for."""
        env = self.envelope
        return self.band_diameter_mm / env.diameter_mm if env is not None else 1.0

    def _select(
        self,
        mask: np.ndarray,
        origin: tuple[float, float],
        scale: float,
        crossing: bool,
        prediction: Prediction | None,
        limit: int = 1,
    ) -> list[Candidate]:
        """The groups of ``mask``'s band-coloured parts that this band about its trocar can
        explain, best first (:func:`lapsight.detection.candidates.select`)."""
        return select(
            mask,
            self.cfg.min_part_px * self.s * self.s / (scale * scale),
            origin,
            scale,
            self.envelope,
            self.band_shape,
            self._toward_fast,
            image_size=(self.cam.width, self.cam.height),
            diameter_factor=self._diameter_factor(),
            partial=crossing,
            prediction=prediction,
            limit=limit,
        )

    def window_at(self, t: float) -> tuple[int, int, int, int]:
        """The window (x0, y0, x1, y1), end-exclusive, that :meth:`step` at ``t`` s searches
        first, the tracker left as it is: what a source must decode of the next frame (a
        specific case may then ask for the whole view, docs/tracking.md)."""
        dt = (t - self.last_t) if self.last_t is not None else 1.0 / 25.0
        dt = dt if dt > 0 else 1.0 / 25.0
        pred, x = None, self.kf.x
        if self.kf.initialised and not self.lost:
            x = self.kf.predicted(dt, coasting=(t - self.t_detect) > 1.5 * dt)
            pred = x[:, 0].reshape(4, 2)
        return self._window(pred, dt, x)[0]

    def _window(
        self, pred: np.ndarray | None, dt: float, x: np.ndarray
    ) -> tuple[tuple[int, int, int, int], str, tuple[int, int, int, int] | None]:
        """The search window, its kind, and for an ROI search the focus: the predicted band's
        bounding box grown by a margin, thresholded first (a band close to the camera fills
        little of its square window). ``x``: the filter's state at this frame (8, 2)."""
        W, H = self.cam.width, self.cam.height
        if self.lost and self.frames >= self.cfg.startup_frames:
            return (0, 0, W, H), "full", None  # lost (e.g. after an exit): it may be anywhere
        if (
            self.frames < self.cfg.startup_frames
            or self.specific_case
            or pred is None
            or not np.isfinite(self.area)
        ):
            return self.workspace, "workspace", None
        # The corners' mean and extent, and the mean corner velocity, in scalars (the same sums
        # in the same order as numpy's over 4 rows; its calls cost more than the sums here).
        (u0, v0), (u1, v1), (u2, v2), (u3, v3) = pred.tolist()
        centre = (((u0 + u1) + u2) + u3) * 0.25, (((v0 + v1) + v2) + v3) * 0.25
        a0, b0, a1, b1, a2, b2, a3, b3 = x[:, 1].tolist()
        speed = math.hypot((((a0 + a1) + a2) + a3) * 0.25, (((b0 + b1) + b2) + b3) * 0.25) * dt
        edge = window_edge(self.area, speed, self.roi)  # Eq. 1 (speed: px / frame)
        if self.cfg.roi_cover:
            edge = max(edge, 1.3 * self.length + 2.0 * speed + 10.0 * self.s)
        win = square_window(centre, edge, W, H)
        m = 8.0 * self.s + 0.1 * self.length + 0.5 * speed
        focus = (
            max(win[0], int(min(u0, u1, u2, u3) - m)),
            max(win[1], int(min(v0, v1, v2, v3) - m)),
            min(win[2], int(max(u0, u1, u2, u3) + m) + 1),
            min(win[3], int(max(v0, v1, v2, v3) + m) + 1),
        )
        return win, "roi", focus

    def step(
        self, frame: np.ndarray, t: float, other: np.ndarray | None, need: Need | None = None
    ) -> MarkerObservation:
        """Track in ``frame`` (H, W, 3) BGR at time ``t`` s; ``other``: the other instrument's
        latest corners (4, 2) or None. ``need(x0, y0, x1, y1)``, when given, is called before
        any region of ``frame`` is read: a frame decoded only in part decodes it then
        (:class:`lapsight.sources.jpeg.RegionImage`)."""
        dt = (t - self.last_t) if self.last_t is not None else 1.0 / 25.0
        dt = dt if dt > 0 else 1.0 / 25.0
        self.last_t = t
        pred = None
        if self.kf.initialised and not self.lost:
            pred = self.kf.predict(dt, coasting=(t - self.t_detect) > 1.5 * dt)
        ref = pred if pred is not None else (self.last if np.isfinite(self.last).all() else None)
        crossing = bool(
            ref is not None
            and other is not None
            and np.isfinite(other).all()
            and occlusion.crossing(ref, other, self.cfg.crossing_margin_px * self.s)
        )
        (x0, y0, x1, y1), search, focus = self._window(pred, dt, self.kf.x)
        self.frames += 1
        prediction = None
        if pred is not None and np.isfinite(self.area) and np.isfinite(self.length):
            prediction = Prediction(pred, self.length, self.area)
        m, others = None, 0
        if search == "roi":
            m, (x0, y0, x1, y1), others = self._measure(
                frame, (x0, y0, x1, y1), focus, True, crossing, prediction, need
            )
        else:
            # The large search ranks the places where a band about its trocar could be; each is
            # measured at full resolution in turn, until one is the band.
            windows = self._coarse_search(frame, (x0, y0, x1, y1), crossing, prediction, need)
            if not windows:
                x1, y1 = x0, y0
            for win in windows:
                m, (x0, y0, x1, y1), others = self._measure(
                    frame, win, None, False, crossing, prediction, need
                )
                if m is not None:
                    break
        self._other = other
        if m is None and self._width_kappa is not None:
            self.width_misfits.append(self._width_kappa * self.band_diameter_mm)
        self._width_kappa = None
        status, corners = self._decide(m, pred, crossing, t)
        if status == LOST:
            corners = _NAN4
        centroid = np.add.reduce(corners, axis=0) * 0.25
        exiting = bool(
            status != LOST
            and occlusion.near_border(
                centroid, 0.25 * max(x1 - x0, 20), self.cam.width, self.cam.height
            )
        )
        self.last = corners
        if status == DETECTED:
            assert m is not None  # _decide detects only with a measurement
            flat = m.corners_flat  # measured in the flattened image already
        else:
            flat = np.full((4, 2), np.nan)
            ok = np.isfinite(corners).all(axis=1)
            if ok.any():
                flat[ok] = self.cam.flatten(corners[ok])
        return MarkerObservation(
            instrument=self.name,
            status=status,
            corners_px=corners,
            corners_flat=flat,
            centroid_px=centroid,
            roi=(x0, y0, x1, y1),
            search=search,
            area_px=float(m.area_px) if m is not None else np.nan,
            crossing=crossing,
            exiting=exiting,
            parts=int(m.parts) if m is not None else 0,
            others=others,
            apex_flat=m.apex_flat if status == DETECTED and m is not None else None,
            bulge_cos=m.bulge_cos if status == DETECTED and m is not None else math.nan,
        )

    def _measure_band(self, window, origin, hull, toward, mask, mask_origin, tip_sign: float):
        """:func:`measure_band` with this band's colour, camera, shape and shaft."""
        return measure_band(
            window,
            origin,
            hull,
            self.color,
            self.cam,
            toward,
            self.aspect,
            mask=mask,
            mask_origin=mask_origin,
            inner=min(self.shaft_diameter_mm / self.band_diameter_mm, 1.0),
            tip_sign=tip_sign,
        )

    def _judge(self, corners_px: np.ndarray, partial: bool) -> CornerJudgement:
        """:func:`judge_corners` with this band's envelope, shape and current diameter."""
        return judge_corners(
            corners_px,
            self.envelope,
            self.band_shape,
            self._toward_fast,
            partial,
            self._diameter_factor(),
            CORNERS_FITTED if self.diameter_fitted else CORNERS,
        )

    def _measure(
        self,
        frame: np.ndarray,
        win: tuple[int, int, int, int],
        focus: tuple[int, int, int, int] | None,
        roi: bool,
        crossing: bool,
        prediction: Prediction | None,
        need: Need | None = None,
    ) -> tuple[BandMeasurement | None, tuple[int, int, int, int], int]:
        """The band measured in ``win`` (an ``roi`` window thresholded first in ``focus``;
        a window grows when the band runs out of it): the measurement, or None, the window
        finally searched, and how many parts of the band's colour it left out of the band."""
        x0, y0, x1, y1 = win
        region = focus if focus is not None else win
        for _attempt in range(3):
            if x1 - x0 < 4 or y1 - y0 < 4 or region[2] - region[0] < 4 or region[3] - region[1] < 4:
                break
            rx0, ry0, rx1, ry1 = region
            if need is not None:
                need(rx0, ry0, rx1, ry1)
            mask = self.color.mask(frame[ry0:ry1, rx0:rx1])
            found = self._select(mask, (rx0, ry0), 1.0, crossing, prediction, _WINDOW_TRIES)
            hull = found[0].hull if found else None
            if (
                roi
                and region != (x0, y0, x1, y1)
                and (hull is None or _touches_edge(hull.hull, region, frame.shape))
            ):
                region = (x0, y0, x1, y1)  # not (all) in the focus: the whole window
                continue
            if hull is None:
                break
            if _touches_edge(hull.hull, region, frame.shape):
                # The band runs out of the window (it moved more than predicted, or a large
                # search's window is about something else beside it): look again in a window
                # about it half as large again.
                edge = 1.5 * max(x1 - x0, y1 - y0)
                centre = np.array(hull.rect[0]) + (rx0, ry0)
                x0, y0, x1, y1 = square_window(centre, edge, self.cam.width, self.cam.height)
                region = (x0, y0, x1, y1)
                continue
            if need is not None:
                need(x0, y0, x1, y1)
            window = frame[y0:y1, x0:x1]
            for cand in found:
                # The band's parts only (the ends look for its colour's outer reach).
                part_mask = cand.mask if cand.mask is not None else mask
                hull = cand.hull.shifted(rx0 - x0, ry0 - y0)  # into the window's pixels
                toward = self._toward_fast(np.array(hull.rect[0]) + (x0, y0))
                where = (window, (x0, y0), hull, toward, part_mask, (rx0 - x0, ry0 - y0))
                m = self._measure_band(*where, _tip_sign(self.view_cos))
                if m is None:
                    continue
                if self.lost and not math.isfinite(self.view_cos):
                    # Found anew and no 3D pose: which end is the farther, from the band's span
                    # and the trocar, and the ends fitted again with it (only then: a 2D-only
                    # tracker would pay for it in every frame).
                    sign = _tip_sign(self.span_view_cos(m.corners_px), SPAN_VIEW_SIGN_MIN)
                    if sign != 0.0:
                        m = self._measure_band(*where, sign) or m
                # The measured corners must be a band's about its trocar too (the hull's
                # judgement allows for JPEG's spread colour; the edges' does not need to),
                # with its shaft, not the pad, beyond its proximal end.
                verdict = self._judge(m.corners_px, cand.partial)
                if (
                    not verdict.ok
                    and not cand.partial
                    and prediction is not None
                    and prediction.covers(cand.hull.hull.astype(np.float64) + (rx0, ry0))
                    and prediction.hides(m.corners_px)
                ):
                    # Short on the predicted band, and no wider: the band, partly hidden.
                    verdict = self._judge(m.corners_px, True)
                if not (verdict.ok or verdict.width_only):
                    continue
                if self.pad is not None and not on_its_shaft(frame, m.corners_px, self.pad, need):
                    continue
                if verdict.ok:
                    return m, (x0, y0, x1, y1), cand.others
                if self._width_kappa is None:
                    self._width_kappa = verdict.kappa
            break
        return None, (x0, y0, x1, y1), 0

    def _coarse_search(
        self,
        frame: np.ndarray,
        win: tuple[int, int, int, int],
        crossing: bool,
        prediction: Prediction | None,
        need: Need | None = None,
    ) -> list[tuple[int, int, int, int]]:
        """Search a large region (the practical workspace, or the full frame) at a lower
        resolution and return windows about the places a band about its trocar could be, best
        first (none: no such place). The corners are then measured at full resolution."""
        x0, y0, x1, y1 = win
        if x1 - x0 < 8 or y1 - y0 < 8:
            return []
        # Every f-th pixel of every f-th row, f = 2, or 4 from 1280 px wide (a band is then still
        # ~20 px long); cv2.resize with INTER_NEAREST picks them into one contiguous image.
        f = 4 if self.cam.width >= 1280 else 2
        if need is not None:
            need(x0, y0, x1, y1)
        small = cv2.resize(
            frame[y0:y1, x0:x1], None, fx=1.0 / f, fy=1.0 / f, interpolation=cv2.INTER_NEAREST
        )
        found = self._select(
            self.color.mask(small), (x0, y0), f, crossing, prediction, limit=_COARSE_TRIES
        )
        windows = []
        for cand in found:
            (cx, cy), (w, h), _ = cand.hull.rect
            centre = np.array([x0 + f * cx, y0 + f * cy])
            edge = max(f * max(w, h) * 1.4 + 16.0 * self.s, self.roi.omega_min_px)
            windows.append(square_window(centre, edge, self.cam.width, self.cam.height))
        return windows

    def _decide(
        self, m, pred: np.ndarray | None, crossing: bool, t: float
    ) -> tuple[str, np.ndarray]:
        """Accept, partly accept or reject the measurement at ``t`` (this frame's time, s);
        update the filter."""
        gap = t - self.t_detect  # s since the last detection
        reacquire = gap > 3.5 / 25.0  # predicted for a few frames: a clean band is taken anew
        consistent = m is not None
        if consistent and pred is not None and np.isfinite(self.area):
            # The paper's specific cases: an area inconsistent with the previous detection, or
            # an unrealistic velocity (not checked when taking the band anew after a gap).
            ratio = m.area_px / self.area
            pc = np.add.reduce(pred, axis=0) * 0.25
            jump = math.hypot(m.centroid_px[0] - pc[0], m.centroid_px[1] - pc[1])
            limit = 1.3 if crossing else self.cfg.area_ratio
            consistent = reacquire or (
                1.0 / limit <= ratio <= limit and jump <= self.cfg.max_jump * self.roi.cg_vmax_px
            )
        found = m.ends_found.copy() if m is not None else np.zeros(2, bool)
        if crossing and m is not None and np.isfinite(self.area) and m.area_px < 0.9 * self.area:
            # This band is the one being covered (it shrank): an end on the other instrument's
            # shaft may be the shaft's edge, not the band's.
            assert self._other is not None  # crossing: the other instrument's corners are known
            on_other = occlusion.in_shaft(
                np.nan_to_num(m.corners_px, nan=-1e6),
                self._other,
                self.cfg.crossing_margin_px * self.s,
            )
            found &= ~np.array([on_other[:2].any(), on_other[2:].any()])
        if consistent and found.all() and np.isfinite(self.band_length) and not reacquire:
            # A thread or a shaft across the band makes a false end: the band's length then
            # disagrees with its length at the last detection; drop the end that moved more.
            tol = (0.08 if crossing else 0.12) * self.band_length + 2.0 * self.s
            if abs(_band_length(m.corners_px) - self.band_length) > tol:
                ref = pred if pred is not None else self.last
                dev = [
                    np.linalg.norm(m.corners_px[k] - ref[k], axis=1).max()
                    for k in (slice(0, 2), slice(2, 4))
                ]
                found[int(np.argmax(dev))] = False
        if consistent and found.all():
            if pred is None or not self.kf.initialised or reacquire:
                self.kf.reset(m.corners_px)
            else:
                self.kf.update(m.corners_px)
            self.t_detect, self.length = t, m.length_px
            self.shape = m.corners_px.copy()
            if not (crossing and m.area_px < 0.9 * self.area):
                # The references of the consistency checks: frozen while the other instrument
                # covers this band, so a slow occlusion cannot shrink them frame by frame.
                self.area = m.area_px
                self.band_length = _band_length(m.corners_px)
            self.specific_case, self.lost = False, False
            return DETECTED, m.corners_px.copy()
        self.specific_case = True
        if pred is None:
            return LOST, _NAN4
        if consistent and found.any() and not reacquire and crossing:
            # Next to the other shaft an "end" may be the shaft's edge: keep only one that the
            # prediction agrees with.
            for k, sl in enumerate((slice(0, 2), slice(2, 4))):
                if found[k] and np.linalg.norm(m.corners_px[sl] - pred[sl], axis=1).max() > (
                    4.0 * self.s + 1.0
                ):
                    found[k] = False
        if consistent and found.any() and not reacquire:
            # One end seen: keep its corners; place the other end as the band's shape at its
            # last full detection puts it (the band is rigid: a filter coordinate on its own
            # would drift with a velocity that the occlusion has corrupted).
            known = np.repeat(found, 2)
            corners = m.corners_px.copy()
            if np.isfinite(self.shape).all():
                # c0 <-> c3 and c1 <-> c2 run along the same side line.
                partner = {0: 3, 1: 2, 2: 1, 3: 0}
                for k in range(4):
                    if not known[k]:
                        j = partner[k]
                        corners[k] = m.corners_px[j] + (self.shape[k] - self.shape[j])
            else:
                corners[~known] = self.kf.corners[~known]
            self.kf.update(corners)
            return PREDICTED, corners
        if crossing and gap <= 1.5 / 25.0:
            # Hidden by the other instrument: hold the band where it was last seen rather than
            # extrapolate a velocity that the occlusion itself has corrupted.
            self.kf.x[:, 1] = 0.0
        margin = -0.5 * (self.length if np.isfinite(self.length) else 0.0)
        inside = self.cam.in_image(pred.mean(axis=0, keepdims=True), margin=margin)[0]
        if gap > self.cfg.max_predict_s or not inside:
            self.lost = True
            return LOST, _NAN4
        return PREDICTED, pred


def _touches_edge(hull: np.ndarray, win: tuple[int, int, int, int], shape: tuple) -> bool:
    """Does the hull (window pixels) reach a window edge that is not the image's edge?"""
    x0, y0, x1, y1 = win
    H, W = shape[:2]
    lo = hull.min(axis=0)
    hi = hull.max(axis=0)
    return bool(
        (lo[0] <= 1 and x0 > 0)
        or (lo[1] <= 1 and y0 > 0)
        or (hi[0] >= x1 - x0 - 2 and x1 < W)
        or (hi[1] >= y1 - y0 - 2 and y1 < H)
    )


def _band_length(c: np.ndarray) -> float:
    """Distance between the midpoints of the band's two ends (px)."""
    return 0.5 * math.hypot(
        c[0, 0] + c[1, 0] - c[2, 0] - c[3, 0], c[0, 1] + c[1, 1] - c[2, 1] - c[3, 1]
    )


class MarkerTracker:
    """Tracks every instrument of a rig: ``tracker(frame, t)`` -> one observation each."""

    def __init__(
        self,
        rig: Rig,
        cfg: TrackerConfig | None = None,
        camera: CameraModel | None = None,
        pose: Pose | None = None,
    ) -> None:
        self.rig = rig
        self.cfg = cfg or TrackerConfig.from_rig(rig)
        self.cam = camera or camera_from_config(rig.camera)
        self.pose = pose if pose is not None else pose_from_config(rig.camera)
        _scan.warm_up()  # the first frame should not wait for the kernels' compilation
        _kf.warm_up()
        ws = self.workspace()
        pad = BandColor.from_hsv(*rig.pad.hsv_range)
        self.trackers = [
            InstrumentTracker(ins, self.cam, self.pose, ws, self.cfg, self._envelope(ins), pad)
            for ins in rig.instruments
        ]

    def _envelope(self, ins: InstrumentConfig) -> BandEnvelope | None:
        """What ``ins``'s band can look like about its trocar with its tip in the practical
        workspace (None without a camera pose)."""
        if self.pose is None:
            return None
        m = ins.marker
        return BandEnvelope.build(
            self.cam,
            self.pose,
            np.asarray(ins.trocar_mm, np.float64),
            m.length_mm,
            m.band_prior_mm,
            m.tip_offset_mm,
            (self.rig.pad.width_mm, self.rig.pad.depth_mm),
            self.cfg.workspace_margin_mm,
            self.cfg.workspace_height_mm,
            self.cfg.trocar_slack_deg,
        )

    def width_misfits(self) -> dict[str, tuple[int, float]]:
        """Per instrument: in how many frames (of the last 500 without a detection) a blob of
        its band's colour was the band in every way but its width, and the median band diameter
        (mm) those widths imply; (0, NaN) if none. Many such frames and no detections: the
        rig's ``diameter_mm`` is wrong, not the video."""
        out = {}
        for tr in self.trackers:
            d = tr.width_misfits
            out[tr.name] = (len(d), _median(d)) if d else (0, math.nan)
        return out

    def use_band_diameter(self, name: str, diameter_mm: float, fitted: bool = True) -> None:
        """Fit ``name``'s band ends with the band shape of this diameter from now on (the 3D
        estimator's running estimate of the tape over the shaft; the rig's is only a guess).
        ``fitted`` False: the rig's guess again (the 3D started anew and kept no measurement)."""
        for tr in self.trackers:
            if tr.name == name:
                tr.aspect = diameter_mm / tr.band_length_mm
                tr.band_diameter_mm = diameter_mm
                tr.diameter_fitted = fitted
                tr.band_shape = BandShape.from_aspect(tr.aspect)

    def use_band_view(self, name: str, cos_psi: float) -> None:
        """``name``'s band as the 3D estimator last saw it: cos psi, its shaft's direction
        toward the tip against the viewing ray (positive: the tip end is the farther; NaN:
        unknown). The end fit takes from it which way the ends bulge (docs/tracking.md)."""
        for tr in self.trackers:
            if tr.name == name:
                tr.view_cos = cos_psi

    def workspace(self) -> tuple[int, int, int, int]:
        """The practical workspace's window: the image of the volume over the pad grown by the
        margin, up to the workspace height; the full frame without a camera pose."""
        W, H = self.cam.width, self.cam.height
        if self.pose is None:
            return 0, 0, W, H
        hx = self.rig.pad.width_mm / 2 + self.cfg.workspace_margin_mm
        hy = self.rig.pad.depth_mm / 2 + self.cfg.workspace_margin_mm
        pts = np.array(
            [
                [x, y, z]
                for x in (-hx, hx)
                for y in (-hy, hy)
                for z in (0.0, self.cfg.workspace_height_mm)
            ]
        )
        # Corners outside the camera model's valid cone are never pushed through it: they
        # widen the window to the image's border on their side (CameraModel.project_bounds).
        bounds = self.cam.project_bounds(self.pose.to_camera(pts))
        if bounds is None:
            return 0, 0, W, H
        x0, y0 = math.floor(bounds[0]), math.floor(bounds[1])
        x1, y1 = math.ceil(bounds[2]) + 1, math.ceil(bounds[3]) + 1
        return max(0, x0), max(0, y0), min(W, x1), min(H, y1)

    def windows_at(self, t: float) -> tuple[tuple[int, int, int, int], ...]:
        """Each band's first search window at ``t`` (:meth:`InstrumentTracker.window_at`)."""
        return tuple(tr.window_at(t) for tr in self.trackers)

    def __call__(
        self, frame: np.ndarray, t: float, need: Need | None = None
    ) -> tuple[MarkerObservation, ...]:
        """Every band in ``frame`` at ``t`` s; ``need``: see :meth:`InstrumentTracker.step`."""
        prev = [tr.last for tr in self.trackers]
        out = []
        for i, tr in enumerate(self.trackers):
            other = prev[1 - i] if len(self.trackers) == 2 else None
            out.append(tr.step(frame, t, other, need))
        return tuple(out)
