"""The overlay video: each frame with the bands' corners, the search windows and the status."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from lapsight.errors import OutputError
from lapsight.tracking.tracker import DETECTED, PREDICTED, MarkerObservation

#: BGR colours: detected green, predicted orange, search window grey (workspace: dark cyan).
COLORS = {DETECTED: (60, 220, 60), PREDICTED: (0, 160, 255)}
ROI_COLOR = (180, 180, 180)
WORKSPACE_COLOR = (140, 140, 0)


def draw(
    image: np.ndarray, observations: Sequence[MarkerObservation], frame: int, time_s: float
) -> np.ndarray:
    """A copy of ``image`` with the tracking drawn on it."""
    out = image.copy()
    scale = max(1, image.shape[1] // 960)
    for ob in observations:
        x0, y0, x1, y1 = ob.roi
        if x1 > x0:
            color = ROI_COLOR if ob.search == "roi" else WORKSPACE_COLOR
            cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), color, scale)
        c = ob.corners_px
        if ob.status in COLORS and np.isfinite(c).all():
            col = COLORS[ob.status]
            pts = np.round(c * 16).astype(np.int32)
            cv2.polylines(out, [pts], True, col, scale, cv2.LINE_AA, shift=4)
            for p in c:
                cv2.circle(out, (round(p[0]), round(p[1])), 2 * scale, col, -1, cv2.LINE_AA)
            label = ob.instrument + (" crossing" if ob.crossing else "")
            cv2.putText(
                out,
                label,
                (int(c[0, 0]) + 6, int(c[0, 1]) - 6),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * scale,
                col,
                scale,
                cv2.LINE_AA,
            )
    text = f"frame {frame}  t={time_s:.2f}s  " + "  ".join(
        f"{ob.instrument}: {ob.status}" for ob in observations
    )
    cv2.rectangle(out, (0, 0), (out.shape[1], 22 * scale), (0, 0, 0), -1)
    cv2.putText(
        out,
        text,
        (6, 16 * scale),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5 * scale,
        (255, 255, 255),
        scale,
        cv2.LINE_AA,
    )
    return out


class OverlayWriter:
    """An MP4 (or AVI: Motion-JPEG) video of overlay frames."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot create its folder ({exc.strerror})") from exc
        fourcc = "MJPG" if self.path.suffix.lower() == ".avi" else "mp4v"
        self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*fourcc), fps, size)
        if not self.writer.isOpened():
            raise OutputError(f"{self.path}: cannot write a video there (use .mp4 or .avi)")

    def write(self, image: np.ndarray) -> None:
        self.writer.write(image)

    def close(self) -> None:
        self.writer.release()
