"""Frames from a video file, a folder of images, a camera index or any source OpenCV can open.

A frame that cannot be decoded is data, not an exception: it comes as a :class:`Frame` whose
``image`` is None and whose ``error`` says what happened, so a run goes on and keeps what it has.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lapsight.errors import SourceError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}
_MAX_FAILED_READS = 25


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame: its index from 0, its time (s), the BGR uint8 (H, W, 3) image or None when it
    could not be decoded, and then the reason."""

    index: int
    time_s: float
    image: np.ndarray | None
    error: str | None = None


class FrameSource:
    """Iterate frames of ``spec``: a video file, a folder of images (sorted by name, at ``fps``),
    a camera index ("0") or a URL. ``fps`` overrides the source's own rate for the timestamps.

    ``prefetch`` > 0 decodes up to that many frames ahead in a thread (OpenCV releases the GIL
    while decoding), so decoding the next frame overlaps processing this one."""

    def __init__(self, spec: str | Path, fps: float | None = None, prefetch: int = 0) -> None:
        self.spec = str(spec)
        self.prefetch = int(prefetch)
        self._stop = threading.Event()
        self._reader: tuple[threading.Thread, queue.Queue] | None = None
        path = Path(self.spec)
        self.files: list[Path] | None = None
        self.cap: cv2.VideoCapture | None = None
        if path.is_dir():
            self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise SourceError(
                    f"{self.spec}: the folder holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})"
                )
            self.fps = fps or 25.0
            self.frame_count: int | None = len(self.files)
            return
        if self.spec.isdigit():
            self.cap = cv2.VideoCapture(int(self.spec))
            what = f"camera {self.spec}"
        else:
            looks_like_url = "://" in self.spec
            if not looks_like_url and not path.exists():
                raise SourceError(
                    f"{self.spec}: no such file; give a video, a folder of images, "
                    "a camera index or a URL"
                )
            if not looks_like_url and not path.is_file():
                raise SourceError(f"{self.spec}: not a file")
            self.cap = cv2.VideoCapture(self.spec)
            what = self.spec
        if not self.cap.isOpened():
            raise SourceError(
                f"{what}: OpenCV cannot open it as a video (unreadable, empty or of "
                "an unknown format)"
            )
        own = self.cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps or (own if own and np.isfinite(own) and own > 0 else 25.0)
        n = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = n if n > 0 else None
        if self.frame_count == 0:
            raise SourceError(f"{what}: the video has no frames")

    def __iter__(self) -> Iterator[Frame]:
        if self.prefetch <= 0:
            yield from self._frames()
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        done = object()

        def reader() -> None:
            try:
                for fr in self._frames():
                    while not self._stop.is_set():
                        try:
                            q.put(fr, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if self._stop.is_set():
                        return
            finally:
                q.put(done)

        th = threading.Thread(target=reader, name="lapsight-decode", daemon=True)
        self._reader = (th, q)
        th.start()
        try:
            while (item := q.get()) is not done:
                yield item
        finally:
            self._stop_reader()

    def _stop_reader(self) -> None:
        """Stop the decoding thread and wait for it (it may be inside ``cap.read()``)."""
        self._stop.set()
        if self._reader is None:
            return
        th, q = self._reader
        while th.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                th.join(timeout=0.05)
        self._reader = None

    def _frames(self) -> Iterator[Frame]:
        if self.files is not None:
            for i, p in enumerate(self.files):
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                err = None if img is not None else f"{p.name}: cannot decode the image"
                yield Frame(i, i / self.fps, img, err)
            return
        assert self.cap is not None
        i = 0
        pending: list[Frame] = []  # failed reads not yet known to be corrupt frames or the end
        while True:
            ok, img = self.cap.read()
            if ok and img is not None:
                yield from pending  # the stream went on: those were corrupt frames
                pending = []
                yield Frame(i, i / self.fps, img)
                i += 1
                continue
            # A read that fails before the announced end is a corrupt frame, or a truncated file.
            if (
                self.frame_count is not None
                and i < self.frame_count
                and len(pending) < _MAX_FAILED_READS
            ):
                pending.append(Frame(i, i / self.fps, None, f"frame {i}: cannot be decoded"))
                i += 1
                continue
            if pending:  # nothing decoded after them: the file stops early
                first = pending[0].index
                yield Frame(
                    first,
                    first / self.fps,
                    None,
                    f"the video ends at frame {first} of the {self.frame_count} it "
                    "announces (a truncated file?); the frames before it are kept",
                )
            break

    def close(self) -> None:
        # The decoding thread first: releasing the capture while it reads crashes OpenCV (a
        # caller that still holds the iterator has not run its clean-up yet).
        self._stop_reader()
        if self.cap is not None:
            self.cap.release()

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
