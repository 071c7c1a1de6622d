"""``lapsight calibrate trocars``'s front-end: a sweep video tracked by the frame processor,
and each instrument's trocar estimated from it (the maths is :mod:`lapsight.pose.trocar`);
and the rig with the trocars found, or moved (a rough start for the benchmarks)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable

import numpy as np

from lapsight.camera import CameraModel, Pose
from lapsight.pose.estimators import ModelConfig
from lapsight.pose.trocar import TrocarEstimate, estimate_trocar
from lapsight.processing import FrameProcessor
from lapsight.sources.video import FrameSource
from lapsight.tracking.tracker import MarkerObservation, TrackerConfig

#: How much more loosely ``calibrate trocars`` judges a band's axis against the direction toward
#: the rig's rough trocar (degrees; a trocar 15 mm off seen from a band 150 mm from it: 6).
ROUGH_SLACK_DEG = 8.0

__all__ = ["offset_trocars", "sweep_observations", "trocars_from_video", "with_trocars"]


def sweep_observations(
    source,
    rig,
    camera: CameraModel,
    pose: Pose,
    progress: Callable[[int, int | None], None] | None = None,
    max_frames: int | None = None,
) -> tuple[dict[str, list[MarkerObservation]], dict[str, list[float]]]:
    """Track ``source`` with ``rig`` as ``calibrate trocars`` does: per instrument, its
    observations and their times (s). The rig's own trocars serve to tell the band's ends
    apart and, through the frame processor's 3D, to tell the 2D end fit how the band is seen
    (which way its ends bulge; ``bench robustness`` starts them 15 mm off), as in
    ``lapsight track``; on its own, the 2D guesses that from the ends' own bulge, which flips
    with the noise of a still scene and moves both ends by 2 b along the band."""
    # The rig's trocars are rough (that is why this runs): a fit that their error leaves with
    # residuals over the estimator's usual limit still tells the end fit the band's view, so
    # none is refused here (with the limit, a trocar 15 mm off left variant 10 of
    # ``bench robustness`` without any 3D, and its touches of the pad were not found).
    # For the same reason each band's axis is judged against the direction toward its trocar
    # more loosely (TrackerConfig.trocar_slack_deg).
    tracking = dataclasses.replace(TrackerConfig.from_rig(rig), trocar_slack_deg=ROUGH_SLACK_DEG)
    proc = FrameProcessor(
        rig, "model", model=ModelConfig(max_rms=math.inf), camera=camera, pose=pose,
        tracking=tracking,
    )  # fmt: skip
    per: dict[str, list[MarkerObservation]] = {ins.name: [] for ins in rig.instruments}
    times: dict[str, list[float]] = {ins.name: [] for ins in rig.instruments}
    with FrameSource(source) as frames:
        for fr in frames:
            if progress:
                progress(fr.index + 1, frames.frame_count)
            if fr.image is None:
                continue
            for ob in proc.step(fr.image, fr.time_s).observations:
                per[ob.instrument].append(ob)
                times[ob.instrument].append(fr.time_s)
            if max_frames is not None and fr.index + 1 >= max_frames:
                break
    return per, times


def trocars_from_video(
    source,
    rig,
    camera: CameraModel,
    pose: Pose,
    progress: Callable[[int, int | None], None] | None = None,
    max_frames: int | None = None,
) -> list[TrocarEstimate]:
    """Track ``source`` with ``rig`` (:func:`sweep_observations`) and estimate every
    instrument's trocar."""
    per, times = sweep_observations(source, rig, camera, pose, progress, max_frames)
    return [
        estimate_trocar(ins, camera, pose, per[ins.name], times_s=times[ins.name])
        for ins in rig.instruments
    ]


def with_trocars(rig, found: Iterable[TrocarEstimate]):
    """``rig`` with each instrument's trocar and band diameter as ``calibrate trocars``
    found them (``found`` in the rig's instrument order)."""
    return dataclasses.replace(
        rig,
        instruments=tuple(
            dataclasses.replace(
                i,
                trocar_mm=tuple(float(v) for v in e.trocar_mm),
                marker=dataclasses.replace(i.marker, band_diameter_mm=e.band_diameter_mm),
            )
            for i, e in zip(rig.instruments, found, strict=True)
        ),
    )


def offset_trocars(rig, offset_mm: tuple[float, float, float]):
    """``rig`` with every trocar moved by ``offset_mm`` (a rough start for the benchmarks)."""
    return dataclasses.replace(
        rig,
        instruments=tuple(
            dataclasses.replace(
                i, trocar_mm=tuple(float(v) for v in np.add(i.trocar_mm, offset_mm))
            )
            for i in rig.instruments
        ),
    )
