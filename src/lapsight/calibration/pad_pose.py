"""``lapsight calibrate pose``'s front-end: the camera's pose from the pad in a video's first
frames (the maths is :mod:`lapsight.pose.pad`)."""

from __future__ import annotations

import os

from lapsight.camera import camera_from_config
from lapsight.errors import SourceError
from lapsight.pose.pad import POSE_SEARCH_FRAMES, PadPose, PoseError, detect_pad, pose_from_pad
from lapsight.rig import Rig
from lapsight.sources.video import FrameSource

__all__ = ["pose_from_video"]


def pose_from_video(
    video: str | os.PathLike[str],
    rig: Rig,
    frame: int | None = None,
    search: int = POSE_SEARCH_FRAMES,
) -> tuple[int, PadPose]:
    """The pose from the pad in frame ``frame`` of ``video``, or, when ``frame`` is None, in the
    first of its first ``search`` frames where the pad is found. Returns (frame index, pose).

    Raises SourceError when the video cannot be read or is too short, PoseError (the first
    failing frame's reason) when the pad is found in none of the frames tried."""
    camera = camera_from_config(rig.camera)
    first_error: PoseError | None = None
    seen = 0
    with FrameSource(os.fspath(video)) as src:
        if frame is not None:
            last = frame
            where = f"frame {frame} of {video}"
        else:
            last = min(search, src.frame_count or search) - 1
            where = f"frames 0-{last} of {video}" if last > 0 else f"frame 0 of {video}"
        for fr in src:
            seen = fr.index + 1
            if frame is not None and fr.index < frame:
                continue
            if fr.image is None:
                if frame is not None:
                    raise SourceError(f"{video}: frame {frame} cannot be decoded ({fr.error})")
            else:
                try:
                    det = detect_pad(fr.image, rig, camera, where)
                    return fr.index, pose_from_pad(det, rig, camera)
                except PoseError as exc:
                    if frame is not None:
                        raise
                    first_error = first_error or exc
            if fr.index >= last:
                break
    if first_error is not None:
        raise first_error
    if frame is not None:
        raise SourceError(
            f"{video}: has {seen} frames, so there is no frame {frame} (--frame counts from 0)"
        )
    raise SourceError(f"{video}: no frame could be decoded")
