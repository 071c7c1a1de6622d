"""Which blob of the band's colour is the band: candidates judged by a band's geometry about
its trocar.

A box holds other things of a band's colour: FLS pegs and rings, sponges, gloves, an instrument
whose whole shaft is coloured. The convex hull of every band-coloured part of a window
(:func:`lapsight.detection.corners.regroup`) would join them to the band. Here the window's
mask is split into its connected parts; the parts that belong together (a band split by a
thread or by the other shaft: parts along one line toward the trocar) are grouped; and each
group is judged by what a band pivoting about its trocar can look like where it is seen
(:class:`BandEnvelope`):

* **Axis.** A band on a shaft through its trocar T has its image axis pointing at T's image (the
  plane through the camera centre and the band's axis contains T): the blob's long axis must be
  within ``axis_deg + atan(axis_px / L)`` of the direction toward the trocar (L its length in
  px: a short blob's axis is known worse). A blob rounder than ``ROUND`` has no axis to judge.
* **Size and shape.** Along the ray of the blob's centre the band's centre is at some distance
  D from the camera, its axis from T through that point. Only the distances that keep the band
  in the box count: its tip inside the practical workspace and not below the pad. At each the
  band's image width w(D) and length l(D) follow, and the blob must match one distance in both
  (:class:`Tolerance`); the lower bound on its length holds only where the band cannot be partly
  hidden (crossing the other instrument, cut by the image's border, in several parts, lying on
  the band the Kalman filter predicts). A shaft is too long for its width, a ring or a peg seen
  from above too round, a sponge or a glove too wide, an upright peg too short for a band at its
  distance that stays above the pad.
* **Solid.** A band's mask has no hole; a ring's has one: each part of a group must fill at
  least ``FILL_MIN`` of its outline, and the pieces of one band are each about as wide as it.
* **On its shaft.** Beyond a band's proximal end its shaft runs on to the trocar; beyond a peg
  standing on the pad or a ring lying on it lies the pad (:func:`on_its_shaft`).

Two stages. :func:`select` judges the colour mask's hulls with the loose :data:`MASK` tolerance
(JPEG spreads the colour) and ranks the groups that pass (shape and axis misfit and, while
tracking, the distance from the Kalman prediction and the change of area);
:func:`judge_corners` then judges the band's measured corners (sub-pixel edges) with the tight
:data:`CORNERS` one, where the band's span (its length between the ends) pins its distance and
its width must then be the band's. A blob no band pose can explain is never taken for the
band. When nothing else is there, a group that is a band but for its width is offered too
(``Candidate.width_only``): its corners then say what diameter it has, for the message that
the rig's diameter is wrong.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.camera import CameraModel, Pose
from lapsight.detection import _scan
from lapsight.detection.color import BandColor
from lapsight.detection.corners import HullResult
from lapsight.detection.roi import Need


@dataclass(frozen=True, slots=True)
class Tolerance:
    """How far a colour mask's hull may be from a band's image and still be the band.

    ``axis_deg`` + atan(``axis_px`` / L): the angle between its long axis and the direction
    toward the trocar (L its length, px); at one distance of the band, its width within
    [``width_lo`` w - ``width_lo_px``, ``width_hi`` w + ``width_hi_px``] and its length within
    [``length_lo`` l - ``length_lo_px``, ``length_hi`` l + ``length_hi_px``] of the band's w
    and l there (the lower length bound only where the band cannot be partly hidden); pixel
    terms in image px."""

    axis_deg: float
    axis_px: float
    width_lo: float
    width_lo_px: float
    width_hi: float
    width_hi_px: float
    length_lo: float
    length_lo_px: float
    length_hi: float
    length_hi_px: float

    @property
    def log_length(self) -> float:
        """The length's tolerance as a log ratio: the unit of the length's misfit."""
        return math.log(self.length_hi / self.length_lo)

    @property
    def log_width(self) -> float:
        """The width's tolerance as a log ratio: the unit of the width's misfit."""
        return math.log(self.width_hi / self.width_lo)


#: The colour mask's hull, to rank the candidates and rule out the gross ones. JPEG's chroma (at
#: half resolution, 4:2:0) spreads a band's colour up to 2-4 px beyond its sides onto the pad,
#: never less than a pixel inside them (measured at 640x480 and 1280x720, JPEG 60-95: the mask's
#: rectangle -1 to +8 px wider than the band), while its ends, against dark metal, come out -6
#: to +4 px of the band's length; a hull's pixels put its axis a pixel or two off at each end;
#: the trocar itself is known to a few mm at 150-250 mm (1-2 degrees).
MASK = Tolerance(6.0, 3.0, 0.75, 2.0, 1.35, 7.0, 0.7, 8.0, 1.1, 6.0)


@dataclass(frozen=True, slots=True)
class CornerTolerance:
    """How far a band's measured corners may be from a band's image about its trocar.

    The distance between the ends' midpoints (the span) pins the band's distance along its ray
    (it does not hang on the diameter): between two neighbouring distance samples whose spans
    bracket it (``span_px`` either way). There, the band's width must be ``kappa_lo`` to
    ``kappa_hi`` times the envelope's (the tape over the shaft, the rig's diameter; judged on
    the ratio of span to width, interpolated between the two), with ``width_px`` of edge error;
    and its axis within ``axis_deg + atan(axis_px / span)`` of the direction toward the
    trocar."""

    axis_deg: float
    axis_px: float
    kappa_lo: float
    kappa_hi: float
    width_px: float
    span_px: float


#: The measured corners (sub-pixel edges), against the rig's diameter: tape 0-0.3 mm over the
#: shaft adds up to 12 % to a 5 mm shaft's diameter (20 % to a 3 mm one's), blur a few percent
#: more, and the rig's value may be off (docs/pose3d.md warns beyond 15 %); edges to a few
#: tenths of a pixel, ends to about a pixel.
CORNERS = CornerTolerance(4.0, 1.5, 0.8, 1.3, 0.5, 1.0)
#: The same once the 3D estimator has fitted the band's diameter (the 2D stage is told of it):
#: within 10-15 % of the fit.
CORNERS_FITTED = CornerTolerance(4.0, 1.5, 0.9, 1.15, 0.5, 1.0)
ROUND = 1.3  # a hull's length over its width below which its axis is not judged
#: How much wider than predicted a band taken as partly hidden may look (``Prediction.hides``):
#: the frame-to-frame change of a band's width (its depth changes by a few per cent a frame at
#: most) and the edges' error.
PARTLY_HIDDEN_WIDER = 1.1
PARTLY_HIDDEN_PX = 1.0
FILL_MIN = 0.8  # the least share of its outline a blob's mask fills (a ring's has a hole)
#: The widest gap along the axis between the pieces of one band, in the widths of its largest
#: piece (plus 2 px), unless the other instrument is over it: a thread's (measured: at most 0.18
#: on the suturing knot at 1920x1080, JPEG 85).
GAP = 0.35
TIP_BELOW_PAD_MM = 4.0  # how far below the pad's surface a tip may seem (pose error)
TIP_BELOW_FLOOR_MM = 30.0  # beside the pad: the floor (its depth below the pad is unknown)
TIP_ABOVE_MM = 30.0  # above the workspace's height
# Where a band's shaft is: 0.6, 1.0 and 1.4 band widths beyond its proximal end, at -0.25, 0
# and 0.25 widths across it (the nine pairs).
_SHAFT_K = np.repeat([0.6, 1.0, 1.4], 3)
_SHAFT_J = np.tile([-0.25, 0.0, 0.25], 3)
_N_DIST = 40  # distances sampled along each ray (about 7 % apart)
_SEEDS = 6  # the largest parts a group is built about
_GRID_COLS = 48  # grid nodes across the image (27 px apart at 1280 wide)


@dataclass(frozen=True, slots=True)
class BandEnvelope:
    """What one instrument's band can look like at each place in the image, from the camera,
    the box pose, the trocar and the band's size, on a grid of ``nx + 1`` by ``ny + 1`` nodes
    (node (i, j) at pixel (j W / nx - 0.5, i H / ny - 0.5)):

    ``toward`` (ny + 1, nx + 1, 2) float64: the raw-image unit direction toward the trocar (NaN
    where it cannot be worked out); with the band's centre at each of K distances along the
    node's ray, (ny + 1, nx + 1, K) float32, NaN where that pose leaves the box: ``width_px``
    its image width, ``span_px`` the image distance between its end circles' centres,
    ``cap_px`` how far the two end ellipses reach beyond them along the axis (together);
    ``ratio`` span over width; ``pair_lo_px`` and ``pair_hi_px`` (..., K - 1) the smaller and
    the larger span of each two neighbouring distances (NaN unless both are plausible); for a
    band ``diameter_mm`` across."""

    width: int
    height: int
    nx: int
    ny: int
    toward: np.ndarray
    width_px: np.ndarray
    span_px: np.ndarray
    cap_px: np.ndarray
    ratio: np.ndarray
    pair_lo_px: np.ndarray
    pair_hi_px: np.ndarray
    diameter_mm: float
    #: Degrees added to every judgement of a band's axis against the direction toward the
    #: trocar: the trocar is known only roughly (``TrackerConfig.trocar_slack_deg``).
    axis_slack_deg: float = 0.0

    @classmethod
    def build(
        cls,
        camera: CameraModel,
        pose: Pose,
        trocar_mm: np.ndarray,
        length_mm: float,
        diameter_mm: float,
        tip_offset_mm: float,
        pad_mm: tuple[float, float],
        margin_mm: float,
        height_mm: float,
        axis_slack_deg: float = 0.0,
    ) -> BandEnvelope:
        """The envelope of a band ``length_mm`` long, ``diameter_mm`` across, its distal edge
        ``tip_offset_mm`` from the tip, on a shaft through ``trocar_mm`` (box frame, mm), with
        its tip in the practical workspace: the pad ``pad_mm`` (width, depth) grown by
        ``margin_mm``, up to ``height_mm`` above it."""
        W, H = camera.width, camera.height
        nx = _GRID_COLS
        ny = max(2, round(nx * H / W))
        u = np.arange(nx + 1) * (W / nx) - 0.5
        v = np.arange(ny + 1) * (H / ny) - 0.5
        uv = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
        q = camera.unproject(uv)  # (N, 3) unit rays, camera frame
        T = pose.to_camera(np.asarray(trocar_mm, np.float64).reshape(1, 3))[0]
        toward = _toward(camera, uv, q, T)

        # The distances from the camera at which a band's centre can be: the workspace's box
        # grown by the band's reach from its tip.
        hx = pad_mm[0] / 2 + margin_mm
        hy = pad_mm[1] / 2 + margin_mm
        z0, z1 = -TIP_BELOW_FLOOR_MM, height_mm + TIP_ABOVE_MM
        reach = tip_offset_mm + length_mm + diameter_mm
        C = pose.centre_box
        lo = np.array([-hx, -hy, z0]) - reach
        hi = np.array([hx, hy, z1]) + reach
        d_min = max(float(np.linalg.norm(C - np.clip(C, lo, hi))), 5.0)
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])  # fmt: skip
        d_max = float(np.linalg.norm(box - C, axis=1).max())
        D = np.geomspace(d_min, d_max, _N_DIST)

        # Per ray and distance (N, K), one array per coordinate (cheaper than (N, K, 3) ones):
        # the band's centre P = D q, its axis a = (P - T) / |P - T|, its tip P + (l/2 + o) a.
        P = [np.multiply.outer(q[:, i], D) for i in range(3)]
        d = [P[i] - T[i] for i in range(3)]
        dist = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])  # trocar -> band centre
        half = 0.5 * length_mm
        reach_tip = (half + tip_offset_mm) / dist
        tip = [P[i] + reach_tip * d[i] - pose.t[i] for i in range(3)]
        R = pose.R  # X_box = R^T (X_cam - t)
        tx, ty, tz = (R[0, j] * tip[0] + R[1, j] * tip[1] + R[2, j] * tip[2] for j in range(3))
        # Plausible: the tip in the workspace and not below the pad (beside it, the floor).
        on_pad = (np.abs(tx) <= pad_mm[0] / 2) & (np.abs(ty) <= pad_mm[1] / 2)
        floor = np.where(on_pad, -TIP_BELOW_PAD_MM, z0)
        ok = (
            (np.abs(tx) <= hx)
            & (np.abs(ty) <= hy)
            & (tz >= floor)
            & (tz <= z1)
            & (dist > half + diameter_mm)
        )
        # One distance more either way: a pose at the edge of the box is as near to a node's
        # ray as to the pixel's a few pixels away (the grid is looked up at its nearest node).
        ok[:, 1:] |= ok[:, :-1].copy()
        ok[:, :-1] |= ok[:, 1:].copy()
        P3 = np.stack(P, axis=-1)
        a = np.stack(d, axis=-1) / dist[..., None]
        # Only the plausible poses are projected (about a quarter of them).
        idx = np.flatnonzero(ok.reshape(-1))
        Pk, ak = P3.reshape(-1, 3)[idx], a.reshape(-1, 3)[idx]
        qk = np.repeat(q, _N_DIST, axis=0)[idx]
        # Width: the silhouette's extent across the axis, r either side along n = q x a (normal
        # to the ray and the axis: the cylinder reaches exactly r along it).
        n = np.cross(qk, ak)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        r = 0.5 * diameter_mm
        pts = np.concatenate([Pk + half * ak, Pk - half * ak, Pk + r * n, Pk - r * n])
        valid = camera.valid(pts).reshape(4, -1).all(axis=0)
        img: np.ndarray = np.full((len(pts), 2), np.nan)
        good = np.tile(valid, 4)
        img[good] = camera.project(pts[good])
        img = img.reshape(4, -1, 2)
        w = np.linalg.norm(img[2] - img[3], axis=-1)
        span = np.linalg.norm(img[0] - img[1], axis=-1)
        # Each end ellipse reaches r |cos psi| beyond its centre along the axis (psi: the angle
        # between the axis and the ray): w |cos psi| for both.
        cap = w * np.abs(np.einsum("nc,nc->n", ak, qk))

        def grid(x: np.ndarray) -> np.ndarray:
            out = np.full(ok.size, np.nan, np.float32)
            out[idx] = np.where(valid & np.isfinite(w) & np.isfinite(span), x, np.nan)
            return out.reshape(ny + 1, nx + 1, _N_DIST)

        return cls(
            width=W,
            height=H,
            nx=nx,
            ny=ny,
            toward=toward.reshape(ny + 1, nx + 1, 2),
            width_px=(wg := grid(w)),
            span_px=(sg := grid(span)),
            cap_px=grid(cap),
            ratio=sg / wg,
            pair_lo_px=np.fmin(sg[..., :-1], sg[..., 1:])
            + np.where(np.isnan(sg[..., :-1] + sg[..., 1:]), np.nan, 0.0).astype(np.float32),
            pair_hi_px=np.fmax(sg[..., :-1], sg[..., 1:])
            + np.where(np.isnan(sg[..., :-1] + sg[..., 1:]), np.nan, 0.0).astype(np.float32),
            diameter_mm=float(diameter_mm),
            axis_slack_deg=float(axis_slack_deg),
        )

    def _node(self, uv: np.ndarray) -> tuple[int, int]:
        j = min(max(round((float(uv[0]) + 0.5) * self.nx / self.width), 0), self.nx)
        i = min(max(round((float(uv[1]) + 0.5) * self.ny / self.height), 0), self.ny)
        return i, j

    def toward_at(self, uv: np.ndarray) -> np.ndarray | None:
        """The unit direction (2,) toward the trocar at pixel ``uv`` (2,), interpolated
        bilinearly between the grid's nodes; None where a node has none, or where the nodes
        disagree (near the trocar's own image)."""
        x = min(max((float(uv[0]) + 0.5) * self.nx / self.width, 0.0), self.nx - 1e-9)
        y = min(max((float(uv[1]) + 0.5) * self.ny / self.height, 0.0), self.ny - 1e-9)
        j, i = int(x), int(y)
        fx, fy = x - j, y - i
        t = self.toward
        a, b, c, d = t[i, j], t[i, j + 1], t[i + 1, j], t[i + 1, j + 1]
        gx = (1 - fy) * ((1 - fx) * a[0] + fx * b[0]) + fy * ((1 - fx) * c[0] + fx * d[0])
        gy = (1 - fy) * ((1 - fx) * a[1] + fx * b[1]) + fy * ((1 - fx) * c[1] + fx * d[1])
        norm = math.hypot(gx, gy)
        # Unit vectors within a few degrees of each other average to a norm near 1 (NaN fails).
        if not norm > 0.995:
            return None
        return np.array([gx / norm, gy / norm])

    def at(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The band's image width, span and caps (K,) px at pixel ``uv`` (the nearest node),
        per distance (NaN: implausible), for this envelope's diameter."""
        i, j = self._node(uv)
        return self.width_px[i, j], self.span_px[i, j], self.cap_px[i, j]

    def max_length_at(self, uv: np.ndarray) -> float:
        """The longest the band can look at ``uv`` (px, caps included), 0 where no pose is
        plausible."""
        _, span, cap = self.at(uv)
        L = span + cap
        return float(np.nanmax(L)) if np.isfinite(L).any() else 0.0


def _toward(camera: CameraModel, uv: np.ndarray, q: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Vectorised :meth:`CameraModel.direction_toward`: the raw-image unit directions (N, 2) in
    which a 3D line from the points seen at ``uv`` (N, 2) (rays ``q`` (N, 3)) toward ``T`` (3,)
    starts out, with rays and the ideal projection (T is never pushed through the distortion)."""
    out = np.full((len(uv), 2), np.nan)
    front = q[:, 2] > 1e-3
    p = q[front, :2] / q[front, 2:3]
    d_ideal = T[:2] - p * T[2]
    norm = np.linalg.norm(d_ideal, axis=1)
    good = norm > 0
    step = 1.0 / max(camera.fx, camera.fy)
    p1 = p[good] + step * d_ideal[good] / norm[good, None]
    uv1 = camera.project(np.column_stack([p1, np.ones(len(p1))]))
    d = uv1 - uv[front][good]
    m = np.linalg.norm(d, axis=1)
    d = d / np.where(m > 0, m, np.nan)[:, None]
    idx = np.flatnonzero(front)[good]
    out[idx] = d
    return out


@dataclass(frozen=True, slots=True)
class BandShape:
    """What a band is without a camera pose to place it: the most elongated it can look (length
    over width, side on), ``elongation``: its length over its diameter."""

    elongation: float

    @classmethod
    def from_aspect(cls, aspect: float) -> BandShape:
        """``aspect``: the band's diameter over its length."""
        return cls(elongation=1.0 / aspect)


@dataclass(frozen=True, slots=True)
class Candidate:
    """A group of band-coloured parts that a band about its trocar explains: ``hull`` in the
    mask's pixels, its ``misfit`` (0 fits perfectly; the lower the better), ``pixels`` the mask
    area of its parts (mask px^2), ``partial``: it may be only part of the band (cut by the
    image's border, under the other instrument, or on the predicted band), ``mask``: a mask of
    its parts alone when the window held others (None: the window's mask is this group's), and
    ``others``: how many parts of the mask are not in it; ``width_only``: a band
    explains it but for its width (offered only when nothing else is there)."""

    hull: HullResult
    misfit: float
    pixels: float
    partial: bool
    mask: np.ndarray | None
    others: int = 0
    width_only: bool = False


@dataclass(frozen=True, slots=True)
class Prediction:
    """The band the Kalman filter expects: ``corners_px`` (4, 2) float64 raw px (c0, c1 distal,
    c2, c3 proximal), its ``length_px`` and hull ``area_px`` (px^2) at the last detection."""

    corners_px: np.ndarray
    length_px: float
    area_px: float

    @property
    def centre(self) -> np.ndarray:
        return np.add.reduce(self.corners_px, axis=0) * 0.25

    @property
    def width_px(self) -> float:
        """The predicted band's width: the mean of its two ends' (px)."""
        c = self.corners_px
        return 0.5 * (math.hypot(*(c[0] - c[1])) + math.hypot(*(c[2] - c[3])))

    def hides(self, corners_px: np.ndarray) -> bool:
        """Can measured corners (4, 2) raw px be this band partly hidden? Covered along or
        across, a band looks shorter or narrower, never wider: the measured width (the ends'
        mean, NaN rows left out) at most ``PARTLY_HIDDEN_WIDER`` times the predicted one and
        ``PARTLY_HIDDEN_PX`` more. A blob wider than that is the band joined to something of
        its colour beside it (variant 18 of ``lapsight bench robustness``, frames 36-37: a peg
        beside the band, 32 % wider, taken as the band partly hidden)."""
        ends = _seen_ends(corners_px)
        if not ends:
            return False
        w = _mean_width(corners_px, ends)
        return w <= PARTLY_HIDDEN_WIDER * self.width_px + PARTLY_HIDDEN_PX

    def covers(self, pts: np.ndarray) -> bool:
        """Do the image points (N, 2) all lie on the predicted band (its outline grown by a
        third of its width and 3 px)? A blob there that is shorter than a band is the band
        partly hidden (by something the tracker does not know of), not something else."""
        c = self.corners_px
        dm, pm = 0.5 * (c[0] + c[1]), 0.5 * (c[2] + c[3])
        u = dm - pm
        span = math.hypot(u[0], u[1])
        if not span > 0:
            return False
        u = u / span
        w = self.width_px
        m = w / 3.0 + 3.0
        q = pts - 0.5 * (dm + pm)
        along, across = q @ u, q @ np.array([-u[1], u[0]])
        return bool(
            (np.abs(along) <= 0.5 * (span + w) + m).all() and (np.abs(across) <= 0.5 * w + m).all()
        )


@dataclass(frozen=True, slots=True)
class _Part:
    points: np.ndarray  # (M, 2) float32 contour points, mask pixels
    area: float  # the part's mask area, px^2 (holes excluded)
    outline: float  # the mask area inside its outer contour, px^2
    centre: np.ndarray  # (2,) its rectangle's centre
    width: float
    index: tuple[int, ...]  # its contours' indices (two: the halves of a lengthwise split)


def select(
    mask: np.ndarray,
    min_part_px: float,
    origin: tuple[float, float],
    scale: float,
    envelope: BandEnvelope | None,
    shape: BandShape,
    toward: Callable[[np.ndarray], np.ndarray],
    *,
    image_size: tuple[int, int],
    diameter_factor: float = 1.0,
    partial: bool = False,
    prediction: Prediction | None = None,
    limit: int = 1,
) -> list[Candidate]:
    """The groups of ``mask``'s parts that a band about its trocar can explain, best first (at
    most ``limit``), each as a hull in ``mask``'s pixels; empty when none can.

    ``mask`` uint8 (h, w), its pixel (0, 0) at image pixel ``origin`` (x, y), each mask pixel
    ``scale`` image pixels (a coarse search samples every scale-th pixel). ``min_part_px``: the
    least area of a part that counts (mask px^2). ``envelope``: the band's geometry about its
    trocar (None without a camera pose: only ``shape`` is judged). ``toward(uv)``: the unit
    direction toward the trocar at image pixel uv. ``image_size`` (W, H): a group cut by the
    image's border may be part of a band. ``diameter_factor``: the band's current diameter
    estimate over the envelope's. ``partial``: the band may be partly hidden (the other
    instrument is over it). ``prediction``: the band the Kalman filter expects, to rank the
    groups by continuity (and a group on it may be the band partly hidden)."""
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return []
    hier = hierarchy[0]
    holes: dict[int, float] = {}
    parts = []
    for k, c in enumerate(contours):
        if hier[k][3] >= 0:  # a hole's contour: its area counts against its parent's
            holes[hier[k][3]] = holes.get(hier[k][3], 0.0) + cv2.contourArea(c)
    for k, c in enumerate(contours):
        if hier[k][3] >= 0:
            continue
        # Contour points are pixel centres: the mask's area is about half the perimeter more.
        outline = cv2.contourArea(c) + 0.5 * cv2.arcLength(c, True)
        area = outline - holes.get(k, 0.0)
        if area < min_part_px:
            continue
        pts = c.reshape(-1, 2).astype(np.float32)
        (cx, cy), (rw, rh), _ = cv2.minAreaRect(pts)
        parts.append(_Part(pts, area, outline, np.array([cx, cy]), min(rw, rh), (k,)))
    if not parts:
        return []
    parts.sort(key=lambda p: -p.area)
    ox, oy = origin
    if envelope is not None and len(parts) > 1:
        parts = _join_lengthwise(parts, envelope, toward, ox, oy, scale)
        parts.sort(key=lambda p: -p.area)
    # The image's edges in mask pixels (the last pixel centres).
    borders = (
        -ox / scale,
        -oy / scale,
        (image_size[0] - 1 - ox) / scale,
        (image_size[1] - 1 - oy) / scale,
    )

    def to_image(p: np.ndarray) -> np.ndarray:
        return np.array([ox + scale * p[0], oy + scale * p[1]])

    groups: list[tuple[int, ...]] = [(0,)] if len(parts) == 1 else _groups(
        parts, envelope, toward, to_image, scale, partial
    )  # fmt: skip
    out: list[Candidate] = []
    spare: list[Candidate] = []  # the band but for its width
    best_pixels = max(sum(parts[k].area for k in g) for g in groups)
    for g in groups:
        pixels = sum(parts[k].area for k in g)
        if any(parts[k].area < FILL_MIN * parts[k].outline for k in g):
            continue  # a hole in it: a ring, not a band
        pts = np.concatenate([parts[k].points for k in g]) if len(g) > 1 else parts[g[0]].points
        hull_pts = cv2.convexHull(pts).reshape(-1, 2)
        rect = cv2.minAreaRect(hull_pts)
        hull = HullResult(hull_pts, float(cv2.contourArea(hull_pts)), len(g), rect)
        (cx, cy), (rw, rh), ang = rect
        if rw >= rh:
            L, Wd, theta = rw, rh, math.radians(ang)
        else:
            L, Wd, theta = rh, rw, math.radians(ang + 90.0)
        if len(g) > 1 and any(
            parts[k].area >= 0.25 * pixels and parts[k].width < 0.6 * Wd - 2.0 for k in g
        ):
            continue  # the pieces of one band are each about as wide as it: not one band
        centre = to_image(np.array([cx, cy]))
        cut = _cut_lengthwise(hull_pts, borders, (math.cos(theta), math.sin(theta)), Wd)
        args = (
            MASK,
            envelope,
            shape,
            centre,
            L * scale,
            Wd * scale,
            (math.cos(theta), math.sin(theta)),
            toward,
            partial or cut or len(g) > 1,  # one piece of a band split by a thread or a shaft
            2.0 * (scale - 1.0),
            diameter_factor,
        )
        misfit = _misfit(*args)
        if misfit is None and not args[8] and prediction is not None:
            # Too short for a whole band: on the predicted band, a part of it, partly hidden.
            cut = prediction.covers(hull_pts * scale + (ox, oy))
            args = (*args[:8], cut, *args[9:])
            misfit = _misfit(*args) if cut else None
        width_only = False
        if misfit is None:
            # A band of another diameter than the rig's? Measured only if nothing else is
            # there, so that its corners can say what diameter it has (judge_corners).
            misfit = _misfit(*args, width=False) if envelope is not None and not out else None
            if misfit is None:
                continue
            width_only = True
        misfit += 1.0 - pixels / best_pixels
        if prediction is not None:
            pc = prediction.centre
            misfit += math.hypot(centre[0] - pc[0], centre[1] - pc[1]) / max(
                prediction.length_px, 1.0
            )
            if prediction.area_px > 0:
                misfit += abs(math.log(max(hull.area * scale * scale, 1.0) / prediction.area_px))
        sub = None
        if len(g) < len(parts):
            sub = np.zeros_like(mask)
            cv2.drawContours(
                sub, [contours[i] for k in g for i in parts[k].index], -1, 255, cv2.FILLED
            )
        cand = Candidate(hull, misfit, pixels, partial or cut, sub, len(parts) - len(g), width_only)
        (spare if width_only else out).append(cand)
    if not out:
        return sorted(spare, key=lambda c: c.misfit)[:1]
    out.sort(key=lambda c: c.misfit)
    return out[:limit]


def _join_lengthwise(
    parts: list[_Part],
    envelope: BandEnvelope,
    toward: Callable[[np.ndarray], np.ndarray],
    ox: float,
    oy: float,
    scale: float,
) -> list[_Part]:
    """``parts`` (largest first) with each pair that is one band split lengthwise joined into
    one part. A shiny tape's specular highlight runs along the band, paler than the rig's
    saturation range: the band's mask is then two strips side by side, each about half its
    width, and either one alone measures a band half as wide (variant 16 of ``lapsight bench
    robustness``: the left band lost in 30 % of its frames). Two parts are joined when both
    run toward the trocar (within ``MASK.axis_deg`` + atan(axis_px / length)), they overlap
    along it by at least half the shorter, the gap across between them is at most the narrower
    one's width, and together they are no wider than the band can look there."""
    out = list(parts)
    k = 0
    while k < len(out):
        a = out[k]
        at = np.array([ox + scale * a.centre[0], oy + scale * a.centre[1]])
        t = toward(at)
        nvec = np.array([-t[1], t[0]])
        w, _, _ = envelope.at(at)
        slack = envelope.axis_slack_deg
        span_a = _span_toward(a, t, nvec, scale, slack) if np.isfinite(w).any() else None
        if span_a is None:
            k += 1
            continue
        widest = (MASK.width_hi * float(np.nanmax(w)) + MASK.width_hi_px) / scale
        joined = False
        for j in range(k + 1, len(out)):
            b = out[j]
            span_b = _span_toward(b, t, nvec, scale, slack) if b.area >= 0.25 * a.area else None
            if span_b is None:
                continue
            (al, ah, ac0, ac1), (bl, bh, bc0, bc1) = span_a, span_b
            overlap = min(ah, bh) - max(al, bl)
            gap = max(bc0 - ac1, ac0 - bc1)
            if (
                overlap >= 0.5 * min(ah - al, bh - bl)
                and gap <= min(a.width, b.width)
                and max(ac1, bc1) - min(ac0, bc0) <= widest
            ):
                pts = np.concatenate([a.points, b.points])
                (cx, cy), (rw, rh), _ = cv2.minAreaRect(pts)
                out[k] = _Part(
                    pts, a.area + b.area, a.outline + b.outline, np.array([cx, cy]),
                    min(rw, rh), a.index + b.index,
                )  # fmt: skip
                del out[j]
                joined = True
                break
        if not joined:
            k += 1
    return out


def _span_toward(
    q: _Part, t: np.ndarray, nvec: np.ndarray, scale: float, slack_deg: float = 0.0
) -> tuple[float, float, float, float] | None:
    """Part ``q``'s extent (lo, hi) along the direction ``t`` toward the trocar and (lo, hi)
    across it (``nvec``), mask px; None unless it is elongated and runs along ``t`` (within
    ``MASK.axis_deg`` + ``slack_deg`` + atan(axis_px / length))."""
    along, across = q.points @ t, q.points @ nvec
    lo, hi = float(along.min()), float(along.max())
    if hi - lo < 1.5 * q.width:  # not elongated: no axis to judge
        return None
    rect = cv2.minAreaRect(q.points)
    ang = math.radians(rect[2] if rect[1][0] >= rect[1][1] else rect[2] + 90.0)
    cos = abs(math.cos(ang) * t[0] + math.sin(ang) * t[1])
    off = math.degrees(math.acos(min(cos, 1.0)))
    if off > MASK.axis_deg + slack_deg + math.degrees(math.atan2(MASK.axis_px, scale * (hi - lo))):
        return None
    return lo, hi, float(across.min()), float(across.max())


def _cut_lengthwise(
    hull: np.ndarray,
    borders: tuple[float, float, float, float],
    axis: tuple[float, float],
    W: float,
) -> bool:
    """Does the hull (K, 2) mask px run out of the image at one of its ends, so that it may be
    longer than it looks? ``borders``: the image's left, top, right and bottom edges in mask
    pixels (a window's own edges do not count: a window is made to hold the band). Cut along
    a side, its length is all there."""
    (lx, ly), (hx, hy) = hull.min(axis=0).tolist(), hull.max(axis=0).tolist()
    if lx > borders[0] + 1 and ly > borders[1] + 1 and hx < borders[2] - 2 and hy < borders[3] - 2:
        return False
    x, y = hull[:, 0], hull[:, 1]
    at_edge = (x <= borders[0] + 1) | (y <= borders[1] + 1) | (x >= borders[2] - 2)
    at_edge |= y >= borders[3] - 2
    along = x * axis[0] + y * axis[1]
    near_end = (along <= along.min() + 0.5 * W + 1.0) | (along >= along.max() - 0.5 * W - 1.0)
    return bool((at_edge & near_end).any())


def _groups(
    parts: list[_Part],
    envelope: BandEnvelope | None,
    toward: Callable[[np.ndarray], np.ndarray],
    to_image: Callable[[np.ndarray], np.ndarray],
    scale: float,
    crossing: bool,
) -> list[tuple[int, ...]]:
    """The groups of parts that could be one band (indices into ``parts``, largest first):
    about each of the largest parts (a seed), the parts that lie wholly inside the strip along
    the direction toward the trocar (as wide as the seed and a little more), each within
    ``GAP`` seed widths of the next along it (a thread's width), or, while the other instrument
    is over the band (``crossing``), any gap (its shaft's); no longer than a band can look
    there; and the seed alone (the strip may hold JPEG's specks of the band's colour on the
    shaft beside it). A part smaller than a tenth of the smallest band there seeds nothing."""
    groups: list[tuple[int, ...]] = []
    for s, seed in enumerate(parts[:_SEEDS]):
        at = to_image(seed.centre)
        if s > 0 and envelope is not None:
            w, span, _ = envelope.at(at)
            area = w * span
            if np.isfinite(area).any() and seed.area < 0.1 * np.nanmin(area) / (scale * scale):
                continue
        t = toward(at)
        nvec = np.array([-t[1], t[0]])
        half = 0.6 * seed.width + 2.0
        members = [s]
        for k, p in enumerate(parts):
            if (
                k != s
                and p.area >= 0.04 * seed.area
                and np.abs((p.points - seed.centre) @ nvec).max() <= half
            ):
                members.append(k)
        if len(members) > 1:
            # Along the line, from the seed outward: the parts each within the gap of the run
            # so far (any gap while crossing), and no longer than a band can look here.
            reach = np.inf
            if envelope is not None:
                reach = MASK.length_hi * envelope.max_length_at(at) / scale + MASK.length_hi_px
            gap = np.inf if crossing else GAP * seed.width + 2.0
            spans: dict[int, tuple[float, float]] = {}
            for k in members:
                a = (parts[k].points - seed.centre) @ t
                spans[k] = (float(a.min()), float(a.max()))
            lo, hi = spans[s]
            run = [s]
            for k in sorted(members[1:], key=lambda k: min(abs(spans[k][0]), abs(spans[k][1]))):
                a0, a1 = spans[k]
                if a0 - hi <= gap and lo - a1 <= gap and max(hi, a1) - min(lo, a0) <= reach:
                    run.append(k)
                    lo, hi = min(lo, a0), max(hi, a1)
            members = run
        for key in (tuple(sorted(members)), (s,)):
            if key not in groups:
                groups.append(key)
    return groups


@dataclass(frozen=True, slots=True)
class CornerJudgement:
    """What :func:`judge_corners` found: ``ok`` a band about its trocar has these corners;
    ``kappa`` the width they imply over the band's (the diameter ratio) where their span puts
    them, NaN when not worked out; ``width_only``: everything else fits (both ends, the axis,
    a span a band can have there), only the width does not (the rig's diameter may be wrong)."""

    ok: bool
    kappa: float = math.nan
    width_only: bool = False


def _seen_ends(corners_px: np.ndarray) -> list[int]:
    """The first corner (0: distal, 2: proximal) of each end whose two corners are measured."""
    return [k for k in (0, 2) if np.isfinite(corners_px[k : k + 2]).all()]


def _mean_width(corners_px: np.ndarray, ends: list[int]) -> float:
    """The mean of the widths (px) of the ends ``ends`` (:func:`_seen_ends`)."""
    c = corners_px
    return sum(math.hypot(*(c[k] - c[k + 1])) for k in ends) / len(ends)


def judge_corners(
    corners_px: np.ndarray,
    envelope: BandEnvelope | None,
    shape: BandShape,
    toward: Callable[[np.ndarray], np.ndarray],
    partial: bool,
    diameter_factor: float = 1.0,
    tol: CornerTolerance = CORNERS,
) -> CornerJudgement:
    """Can a band about its trocar have these measured corners (4, 2) raw px (c0, c1 distal,
    c2, c3 proximal; NaN rows for an end not seen)? With both ends: the axis between the ends'
    midpoints, and the band's width where their distance (the span) puts it (``tol``); with one
    end (or ``partial``: the band may be partly hidden), only that the width is the band's at
    some plausible distance. ``diameter_factor``: the band's current diameter estimate over the
    envelope's."""
    c = corners_px
    ends = _seen_ends(c)
    if not ends:
        return CornerJudgement(False)
    W = _mean_width(c, ends)
    both = len(ends) == 2
    if both:
        dm, pm = 0.5 * (c[0] + c[1]), 0.5 * (c[2] + c[3])
        span = math.hypot(*(dm - pm))
        centre = 0.5 * (dm + pm)
    else:
        centre, span = 0.5 * (c[ends[0]] + c[ends[0] + 1]), 0.0
    if envelope is None:
        # Without a pose, only the band's proportions: never longer than side on.
        longest = shape.elongation * tol.kappa_hi * (W + tol.width_px) + tol.span_px
        return CornerJudgement(span <= longest)
    if both and span >= 0.5 * W:
        t = toward(centre)
        cos = abs((dm[0] - pm[0]) * t[0] + (dm[1] - pm[1]) * t[1]) / span
        limit = tol.axis_deg + envelope.axis_slack_deg + math.degrees(math.atan2(tol.axis_px, span))
        if math.degrees(math.acos(min(cos, 1.0))) > limit:
            return CornerJudgement(False)
    i, j = envelope._node(centre)
    if not both or partial:
        w = envelope.width_px[i, j] * diameter_factor
        ok = (tol.kappa_lo * w - tol.width_px <= W) & (tol.kappa_hi * w + tol.width_px >= W)
        return CornerJudgement(bool(ok.any()))
    # The distance whose span is the measured one: between two neighbouring samples (the span
    # is not quite proportional to 1 / D: the foreshortening changes too) ...
    near = np.flatnonzero(
        (envelope.pair_lo_px[i, j] - tol.span_px <= span)
        & (envelope.pair_hi_px[i, j] + tol.span_px >= span)
    )
    if not near.size or not span > 0:
        return CornerJudgement(False)
    # ... and there, the diameter the width implies: kappa = (W / span) (span_k / w_k), with
    # span_k / w_k interpolated between the two (a handful of samples: plain floats).
    sk, ek = envelope.span_px[i, j], envelope.ratio[i, j]
    ok, kappas = False, []
    for k in near.tolist():
        s0, s1 = float(sk[k]), float(sk[k + 1])
        f = min(max((span - s0) / (s1 - s0), 0.0), 1.0) if s1 != s0 else 0.0
        e = (float(ek[k]) + f * (float(ek[k + 1]) - float(ek[k]))) / diameter_factor
        lo = (W - tol.width_px) / (span + tol.span_px) * e
        hi = (W + tol.width_px) / (span - tol.span_px) * e if span > tol.span_px else math.inf
        ok = ok or (lo <= tol.kappa_hi and hi >= tol.kappa_lo)
        kappas.append(W / span * e)
    kappas.sort()
    return CornerJudgement(ok, kappas[len(kappas) // 2], not ok)


def explains_corners(
    corners_px: np.ndarray,
    envelope: BandEnvelope | None,
    shape: BandShape,
    toward: Callable[[np.ndarray], np.ndarray],
    partial: bool,
    diameter_factor: float = 1.0,
    tol: CornerTolerance = CORNERS,
) -> bool:
    """:func:`judge_corners`' verdict: can a band about its trocar have these corners?"""
    return judge_corners(corners_px, envelope, shape, toward, partial, diameter_factor, tol).ok


def on_its_shaft(
    frame: np.ndarray, corners_px: np.ndarray, pad: BandColor, need: Need | None = None
) -> bool:
    """Does the band's shaft run on beyond its proximal end? ``corners_px`` (4, 2) raw px (c2,
    c3 proximal), ``frame`` (H, W, 3) BGR, ``pad`` the pad's colour. A band's shaft goes on from
    it to the trocar, as wide as it, and is not the pad's colour; a peg standing on the pad or a
    ring lying on it has the pad right beyond its ends. Nine pixels 0.6-1.4 band widths beyond
    the proximal end, across the middle half of its width: False when two thirds of those in
    the image are the pad's colour; True when the end was not seen, or too few are in the
    image to tell. ``need``: called with the samples' box before they are read."""
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = corners_px.tolist()
    if not math.isfinite(x0 + y0 + x1 + y1 + x2 + y2 + x3 + y3):
        return True
    px, py = 0.5 * (x2 + x3), 0.5 * (y2 + y3)
    ux, uy = 0.5 * (x0 + x1) - px, 0.5 * (y0 + y1) - py
    span = math.hypot(ux, uy)
    if not span > 0:
        return True
    W = 0.5 * (math.hypot(x0 - x1, y0 - y1) + math.hypot(x2 - x3, y2 - y3))
    ux, uy = ux / span * W, uy / span * W
    # The samples: back along the axis by _SHAFT_AT widths, across it by _SHAFT_ACROSS.
    xs = (px - _SHAFT_K * ux - _SHAFT_J * uy + 0.5).astype(np.intp)
    ys = (py - _SHAFT_K * uy + _SHAFT_J * ux + 0.5).astype(np.intp)
    H, Wi = frame.shape[:2]
    inside = (xs >= 0) & (xs < Wi) & (ys >= 0) & (ys < H)
    n = int(np.count_nonzero(inside))
    if n < 5:
        return True
    xs, ys = xs[inside], ys[inside]
    if need is not None:
        need(int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    samples = frame[ys, xs].reshape(1, -1, 3)
    on_pad = int(np.count_nonzero(pad.mask(samples)))
    return on_pad * 3 < 2 * n


def _misfit(
    tol: Tolerance,
    envelope: BandEnvelope | None,
    shape: BandShape,
    centre: np.ndarray,
    L: float,
    W: float,
    axis: tuple[float, float],
    toward: Callable[[np.ndarray], np.ndarray],
    partial: bool,
    extra_px: float,
    diameter_factor: float,
    width: bool = True,
) -> float | None:
    """How badly a band about its trocar explains a mask's hull centred at ``centre`` (image
    px), ``L`` long (the end ellipses included) and ``W`` wide (image px), its long axis
    ``axis``: 0 (perfectly) and up, None when no band pose can within ``tol``. ``partial``: it
    may be a part of the band (no lower bound on its length); ``extra_px``: slack added to every
    pixel term (a coarse mask's sampling); ``width`` False: its width is not judged (a band of
    another diameter than the rig's)."""
    misfit = 0.0
    if L >= ROUND * W and envelope is not None:
        t = toward(centre)
        cos = abs(axis[0] * t[0] + axis[1] * t[1])
        off = math.degrees(math.acos(min(cos, 1.0)))
        limit = tol.axis_deg + envelope.axis_slack_deg
        limit += math.degrees(math.atan2(tol.axis_px + extra_px, max(L, 1.0)))
        if off > limit:
            return None
        misfit += off / limit
    w_lo, w_hi = tol.width_lo_px + extra_px, tol.width_hi_px + extra_px
    l_lo, l_hi = tol.length_lo_px + extra_px, tol.length_hi_px + extra_px
    if envelope is None:
        # Without a pose, only the band's proportions: side on it is (l + d) / d times as long
        # as wide, caps included, and the mask is no narrower than the band's width w_lo px.
        longest = tol.length_hi * (shape.elongation + 1.0) * (W + w_lo) / tol.width_lo + l_hi
        return None if longest < L else misfit
    # The shape misfit at the best distance that can explain it: the width's and the length's
    # log ratios to the band's there, in units of their tolerances (_scan.shape_misfit).
    w, span, cap = envelope.at(centre)
    shape_term = _scan.shape_misfit(
        w, span, cap, float(diameter_factor), float(L), float(W), float(tol.length_lo),
        float(tol.length_hi), float(tol.width_lo), float(tol.width_hi), float(l_lo), float(l_hi),
        float(w_lo), float(w_hi), tol.log_length, tol.log_width, bool(width), bool(partial),
    )  # fmt: skip
    return None if math.isnan(shape_term) else misfit + shape_term
