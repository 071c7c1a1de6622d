"""One frame's journey through the stages: the 2D tracker's band corners, the 3D tips, and what
the 3D estimator learns of each band (its effective diameter, and which of its ends is the
farther from the camera) fed back to the 2D tracker's band shape. Every entry point that turns
frames into tips (``lapsight track``, the live station, the benchmarks) steps a
:class:`FrameProcessor`, so a stage is added in one place.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lapsight.camera import CameraModel, Pose, camera_from_config
from lapsight.pose.estimators import (
    ModelConfig,
    ModelEstimator,
    PaperEstimator,
    TipEstimate,
    band_view_cos,
    make_estimator,
)
from lapsight.pose.pad import PadPose, ensure_pose
from lapsight.rig import Rig
from lapsight.tracking.tracker import MarkerObservation, MarkerTracker, Need, TrackerConfig

__all__ = ["FrameProcessor", "FrameResult", "camera_warnings"]

#: A window decoded ahead (:meth:`FrameProcessor.regions_ahead`) is grown by this share of its
#: edge on every side: its prediction is a frame or two old.
AHEAD_GROWTH = 0.25


@dataclass(frozen=True, slots=True)
class FrameResult:
    """One frame through the stages: its time (s), each band's 2D observation and each
    instrument's 3D tip, in the rig's instrument order (``tips`` empty for a 2D-only
    processor)."""

    time_s: float
    observations: tuple[MarkerObservation, ...]
    tips: tuple[TipEstimate, ...]


def camera_warnings(cam: CameraModel, source: str) -> list[str]:
    """What is wrong with a camera model where the method needs it: a distortion polynomial
    that folds back inside the image (points there cannot be told apart from points further
    out, and the undistorted corners are wrong)."""
    if cam.covers_image():
        return []
    return [
        f"{source}: the camera's {cam.model} distortion (camera.D) stops growing "
        f"{np.degrees(cam.max_angle_rad):.0f} degrees off the axis, but the image reaches "
        f"{np.degrees(cam.image_angle_rad):.0f} degrees: the model is not valid in the image's "
        "outer part and tips seen there will be wrong; calibrate the camera again with the "
        "chessboard in the image's corners too (lapsight calibrate camera)"
    ]


class FrameProcessor:
    """The tracker and the estimator of one rig: ``processor.step(image, t)`` gives the frame's
    :class:`FrameResult`; ``track`` then ``estimate`` are its two halves, for a caller that
    times them apart. ``estimator``: "model", "paper", or None for the 2D stage alone (colour
    sampling, the 2D benchmarks), which needs no camera pose. The camera pose is ``pose``, else
    the rig's; :meth:`from_rig` finds it from the pad when the rig has none. ``tracking``: the
    2D stage's settings (None: the rig's, :meth:`TrackerConfig.from_rig`). This is the only
    place that builds a tracker or an estimator (tests/test_architecture.py)."""

    def __init__(
        self,
        rig: Rig,
        estimator: str | None = "model",
        model: ModelConfig | None = None,
        camera: CameraModel | None = None,
        pose: Pose | None = None,
        tracking: TrackerConfig | None = None,
    ) -> None:
        self.rig = rig
        self.kind = estimator
        self.model = model
        self.pad_pose: PadPose | None = None  # set by from_rig when it found the pose
        self.tracker = MarkerTracker(rig, tracking, camera=camera, pose=pose)
        self.estimator: ModelEstimator | PaperEstimator | None = None
        if estimator is not None:
            if self.tracker.pose is None:
                raise ValueError(f"{rig.source}: the rig has no camera pose (calibrate pose first)")
            self.estimator = make_estimator(
                estimator, rig, self.tracker.cam, self.tracker.pose, model
            )
        self.warnings = camera_warnings(self.tracker.cam, rig.source)
        # Per instrument: its trocar (box frame, mm) and the band centre's distance behind the
        # tip along the shaft, for the view of the band handed back to the 2D stage.
        self._shafts = {
            i.name: (tuple(float(v) for v in i.trocar_mm), i.marker.tip_offset_mm
                     + 0.5 * i.marker.length_mm)
            for i in rig.instruments
        }  # fmt: skip
        pose_ = self.tracker.pose
        self._centre = tuple(float(v) for v in pose_.centre_box) if pose_ is not None else ()

    @classmethod
    def from_rig(
        cls,
        rig: Rig,
        first_image: np.ndarray | None = None,
        estimator: str | None = "model",
        model: ModelConfig | None = None,
        where: str = "the first frame",
    ) -> FrameProcessor:
        """The processor of ``rig``; when the rig has no camera pose and a 3D estimator is
        asked for, the pose from the pad in ``first_image`` (``where`` names it in the
        PoseError if the pad is not found), kept in :attr:`pad_pose` and :attr:`rig`."""
        pad_pose = None
        if estimator is not None and not rig.camera.has_pose and first_image is not None:
            rig, pad_pose = ensure_pose(rig, first_image, camera_from_config(rig.camera), where)
        proc = cls(rig, estimator, model)
        proc.pad_pose = pad_pose
        return proc

    @property
    def camera(self) -> CameraModel:
        return self.tracker.cam

    @property
    def pose(self) -> Pose:
        assert self.tracker.pose is not None
        return self.tracker.pose

    def new_estimator(
        self, estimator: str | None = None, model: ModelConfig | None = None
    ) -> ModelEstimator | PaperEstimator:
        """A fresh estimator on this processor's camera and pose: of kind ``estimator`` (None:
        the processor's own) with ``model`` (None: the processor's). The offline smoother's
        second pass solves the kept 2D again with one; the estimator benchmark times one."""
        kind = estimator or self.kind or "model"
        return make_estimator(kind, self.rig, self.camera, self.pose, model or self.model)

    def windows_at(self, t: float) -> tuple[tuple[int, int, int, int], ...]:
        """The image windows (x0, y0, x1, y1), end-exclusive, one per band, that the next
        :meth:`step` at ``t`` s searches first, the processor left as it is: what a source
        that decodes only part of a frame must decode (a specific case may then want the
        whole frame: a lost band, the workspace search of the first frames)."""
        return self.tracker.windows_at(t)

    def regions_ahead(
        self, t: float, fps: float, lookahead: int
    ) -> list[tuple[int, int, int, int]]:
        """What a decoding thread decodes ahead of the frames after the one at ``t`` s (at
        ``fps``): each band's first search window one frame and ``lookahead`` frames on (the
        processor left as it is), grown by :data:`AHEAD_GROWTH` of its edge on every side.
        What a frame needs beyond them the tracker asks for on demand (``need``)."""
        out = []
        for k in sorted({1, max(int(lookahead), 1)}):
            for x0, y0, x1, y1 in self.windows_at(t + k / fps):
                gx = int(AHEAD_GROWTH * (x1 - x0)) + 8
                gy = int(AHEAD_GROWTH * (y1 - y0)) + 8
                out.append((x0 - gx, y0 - gy, x1 + gx, y1 + gy))
        return out

    def step(self, image: np.ndarray, t: float, need: Need | None = None) -> FrameResult:
        """One frame (BGR) at ``t`` s through both stages; ``need``: see :meth:`track`."""
        obs = self.track(image, t, need)
        return FrameResult(t, obs, self.estimate(obs, t) if self.estimator is not None else ())

    def track(
        self, image: np.ndarray, t: float, need: Need | None = None
    ) -> tuple[MarkerObservation, ...]:
        """The 2D stage: each band's corners in ``image`` (BGR) at time ``t`` s. ``need(x0, y0,
        x1, y1)``: called before a region of ``image`` is read, for an image decoded only in
        part (:meth:`lapsight.sources.jpeg.RegionImage.need`); None: ``image`` is whole."""
        return self.tracker(image, t, need)

    def estimate(
        self, observations: tuple[MarkerObservation, ...], t: float
    ) -> tuple[TipEstimate, ...]:
        """The 3D stage: each tip, and handed back to the 2D stage the bands' diameters and
        which of each band's ends is the farther from the camera (:meth:`view_cos`)."""
        est = self.estimator
        if est is None:
            raise ValueError("a 2D-only processor (estimator None) has no 3D stage")
        tips = est(observations, t)
        if isinstance(est, ModelEstimator):  # (the paper's tips are too rough to feed back)
            for name, g in est.geo.items():
                if est.radius[name].frames:
                    self.tracker.use_band_diameter(name, 2.0 * g.r)
                elif name in est.restarted:  # started anew with no measurement kept
                    self.tracker.use_band_diameter(name, 2.0 * g.r, fitted=False)
            for tip in tips:
                self.tracker.use_band_view(tip.instrument, self.view_cos(tip))
        return tips

    def tip_pixels(self, tips: Sequence[TipEstimate]) -> np.ndarray:
        """Each of ``tips``' 3D positions seen in the raw image: (N, 2) float64 pixels in
        ``tips``' order, NaN for a tip without a 3D position or outside the camera model's
        valid cone (where the overlay video draws the tip)."""
        X_cam = self.pose.to_camera(np.array([t.tip_mm for t in tips], np.float64).reshape(-1, 3))
        uv = np.full((len(X_cam), 2), np.nan)
        ok = self.camera.valid(X_cam)
        if ok.any():
            uv[ok] = self.camera.project(X_cam[ok])
        return uv

    def view_cos(self, tip: TipEstimate) -> float:
        """cos psi: the shaft's direction toward the tip against the viewing ray to the band's
        centre (positive: the tip end is the farther), from ``tip``'s 3D position; NaN without
        one. The 2D end fit reads the ends' bulge from it (docs/tracking.md)."""
        trocar, back = self._shafts[tip.instrument]
        return band_view_cos(trocar, tip.tip_mm, back, self._centre)
