"""Offline runs that wire the stages: frames -> 2D tracking -> trajectory CSV (+ overlay video).

The 3D columns of the trajectory stay NaN until the 3D estimator lands (see docs/formats.md).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapsight.formats import TrajectoryWriter, read_trajectory, read_truth
from lapsight.rig import Rig
from lapsight.sinks.overlay import OverlayWriter, draw
from lapsight.sources.video import FrameSource
from lapsight.tracking.tracker import DETECTED, MarkerTracker

#: If an instrument has not been detected once in this many first frames, say so.
NOTHING_FOUND_FRAMES = 25


@dataclass
class TrackResult:
    """What a tracking run did: frames read, per instrument the count of each status, the
    tracking time per frame (ms, decode excluded), and the problems met (one line each)."""

    frames: int = 0
    status: dict[str, Counter] = field(default_factory=dict)
    track_ms: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def track_video(
    source: str | Path,
    rig: Rig,
    out: str | Path,
    overlay: str | Path | None = None,
    fps: float | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> TrackResult:
    """Track every frame of ``source`` and write the trajectory to ``out``.

    Frames that cannot be decoded, or whose size is not the rig's, are reported through ``warn``
    and skipped (no rows); every frame tracked is written as it comes."""
    result = TrackResult()
    say = warn or (lambda msg: None)
    W, H = rig.camera.width, rig.camera.height
    tracker = MarkerTracker(rig)
    names = [ins.name for ins in rig.instruments]
    result.status = {n: Counter() for n in names}
    seen = dict.fromkeys(names, False)
    with (
        FrameSource(source, fps, prefetch=4) as frames,
        TrajectoryWriter(out, corners=True) as traj,
    ):
        ov = OverlayWriter(overlay, frames.fps, (W, H)) if overlay else None
        try:
            for fr in frames:
                result.frames += 1
                if progress:
                    progress(fr.index + 1, frames.frame_count)
                if fr.image is None:
                    msg = f"{source}: {fr.error}; skipped (the frame is left out of {out})"
                    result.problems.append(msg)
                    say(msg)
                    continue
                h, w = fr.image.shape[:2]
                if (w, h) != (W, H):
                    msg = (
                        f"{source}: frame {fr.index} is {w}x{h} but the rig's camera is "
                        f"{W}x{H}; skipped (calibrate for this resolution or give the rig "
                        "that matches the video)"
                    )
                    result.problems.append(msg)
                    say(msg)
                    continue
                t0 = time.perf_counter()
                obs = tracker(fr.image, fr.time_s)
                result.track_ms.append((time.perf_counter() - t0) * 1e3)
                for ob in obs:
                    result.status[ob.instrument][ob.status] += 1
                    seen[ob.instrument] |= ob.status == DETECTED
                    traj.write(
                        fr.index,
                        fr.time_s,
                        ob.instrument,
                        ob.status,
                        np.full(3, np.nan),
                        ob.centroid_px,
                        ob.corners_px,
                    )
                if ov is not None:
                    ov.write(draw(fr.image, obs, fr.index, fr.time_s))
                if fr.index + 1 == NOTHING_FOUND_FRAMES:
                    for n, ok in seen.items():
                        if not ok:
                            msg = (
                                f"{source}: the rig's colour for {n!r} found nothing in the "
                                f"first {NOTHING_FOUND_FRAMES} frames; check its marker "
                                "colour in the rig (hsv_low/hsv_high or color) and the "
                                "lighting; tracking goes on"
                            )
                            result.problems.append(msg)
                            say(msg)
        finally:
            if ov is not None:
                ov.close()
    return result


def truth_agreement(traj_path: str | Path, truth_path: str | Path) -> dict[str, float]:
    """How a trajectory's corners agree with a synthetic session's truth, frame by frame:
    the share of visible band-frames called detected, and the corner error (px) of those."""
    traj, truth = read_trajectory(traj_path), read_truth(truth_path)
    key = {
        (int(f), str(n)): i
        for i, (f, n) in enumerate(zip(truth.frame, truth.instrument, strict=True))
    }
    errs, visible, detected = [], 0, 0
    for i in range(len(traj)):
        j = key.get((int(traj.frame[i]), str(traj.instrument[i])))
        if j is None or truth.visibility[j] != "visible":
            continue
        visible += 1
        if traj.status[i] == DETECTED and traj.corners_px is not None:
            detected += 1
            errs.extend(np.linalg.norm(traj.corners_px[i] - truth.corners_px[j], axis=1))
    e = np.asarray(errs)
    return {
        "detection_rate": detected / visible if visible else float("nan"),
        "corner_error_median_px": float(np.median(e)) if e.size else float("nan"),
        "corner_error_p95_px": float(np.percentile(e, 95)) if e.size else float("nan"),
    }
