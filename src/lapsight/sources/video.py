"""Frames from a video file, a folder of images, a camera index or any source OpenCV can open.

A frame that cannot be decoded is data, not an exception: it comes as a :class:`Frame` whose
``image`` is None and whose ``error`` says what happened, so a run goes on and keeps what it has.

A Motion-JPEG file (the synthetic box trainer's, most USB cameras' recordings) can be read as
its JPEGs (PyAV's demuxer) and decoded by libjpeg-turbo (:mod:`lapsight.sources.jpeg`): whole
(``decode="full"``), or only where the consumer looks (``decode="roi"``: each frame's
:attr:`Frame.region` decodes a region on demand, and the regions :meth:`FrameSource.hint` names
are decoded ahead, on the decoding threads). Both give the same pixels wherever they are read.
``decode="opencv"`` (and every other source) reads through OpenCV's VideoCapture.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lapsight.errors import SourceError
from lapsight.sources import jpeg as _jpeg
from lapsight.sources.jpeg import JpegError, RegionDecoder, RegionImage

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
    #: For ``decode="roi"``: the frame decoded in part; ``image`` is exact only where
    #: ``region.need(...)`` was called (``region.full()`` decodes the rest). None: whole.
    region: RegionImage | None = None


#: The file name endings probed for Motion-JPEG (PyAV opens them; the codec decides).
_MJPEG_SUFFIXES = {".avi", ".mov", ".mkv", ".mjpg", ".mjpeg", ".mp4"}
DECODE_MODES = ("roi", "full", "opencv")


class FrameSource:
    """Iterate frames of ``spec``: a video file, a folder of images (sorted by name, at ``fps``),
    a camera index ("0") or a URL. ``fps`` overrides the source's own rate for the timestamps.

    ``prefetch`` > 0 decodes up to that many frames ahead in a thread (the decoders release
    the GIL), so decoding the next frame overlaps processing this one; a Motion-JPEG file read
    through libjpeg (``decode`` "roi" or "full") is decoded on ``workers`` threads at once.
    ``decode``: see the module; a source that is not a Motion-JPEG file, or a machine without
    the compiled decoder, reads through OpenCV whatever it says (:attr:`decode` tells which).
    ``note(message)`` is told once if the JPEGs must be decoded whole after all."""

    def __init__(
        self,
        spec: str | Path,
        fps: float | None = None,
        prefetch: int = 0,
        decode: str = "opencv",
        workers: int = 1,
        note: Callable[[str], None] | None = None,
    ) -> None:
        if decode not in DECODE_MODES:
            raise ValueError(f"decode must be one of {DECODE_MODES}, got {decode!r}")
        self.spec = str(spec)
        self.prefetch = int(prefetch)
        self.workers = max(int(workers), 1)
        self._stop = threading.Event()
        self._reader: tuple[threading.Thread, queue.Queue] | None = None
        path = Path(self.spec)
        self.files: list[Path] | None = None
        self.cap: cv2.VideoCapture | None = None
        #: How frames are decoded: "roi", "full" (libjpeg) or "opencv".
        self.decode = "opencv"
        self._av: Any = None  # the PyAV container of a Motion-JPEG file read as JPEGs
        self._hint: tuple[tuple[int, int, int, int], ...] = ()
        self._decoder: RegionDecoder | None = None
        if (
            decode != "opencv"
            and _jpeg.available()
            and path.suffix.lower() in _MJPEG_SUFFIXES
            and path.is_file()
            and self._open_mjpeg(path, fps, note)
        ):
            self.decode = decode
            return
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

    def _open_mjpeg(self, path: Path, fps: float | None, note) -> bool:
        """Open ``path`` with PyAV when its video is Motion-JPEG (False: it is not, or PyAV
        cannot open it; OpenCV then tries)."""
        import av  # only for a Motion-JPEG file: its import is a tenth of a second

        try:
            container = av.open(str(path))
        except (av.error.FFmpegError, OSError, UnicodeDecodeError):
            return False
        streams = container.streams.video
        if not streams or streams[0].codec_context.name != "mjpeg":
            container.close()
            return False
        st = streams[0]
        rate = float(st.average_rate) if st.average_rate else 0.0
        self.fps = fps or (rate if rate > 0 and np.isfinite(rate) else 25.0)
        self.frame_count = int(st.frames) if st.frames and st.frames > 0 else None
        self._av = container
        ring = self.prefetch + 2 * self.workers + 4  # the consumer's frame, the queue, the decoding
        self._decoder = RegionDecoder(ring, note)
        return True

    def hint(self, boxes: Sequence[tuple[int, int, int, int]]) -> None:
        """The regions (x0, y0, x1, y1) to decode of the frames decoded from now on, before
        they are handed over (``decode="roi"``); what else is needed is decoded on demand."""
        self._hint = tuple(boxes)

    def __iter__(self) -> Iterator[Frame]:
        if self._av is not None:
            yield from self._jpeg_frames()
            return
        if self.prefetch <= 0:
            yield from self._frames()
            return
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        done = object()

        def reader() -> None:
            try:
                for fr in self._frames():
                    if not self._put(q, fr):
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

    def _put(self, q: queue.Queue, item: object) -> bool:
        """Put ``item`` on the bounded queue, waiting for room; False once the source is
        closed (the reader then stops)."""
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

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

    # -- Motion-JPEG through libjpeg ---------------------------------------------------------
    def _packets(self) -> Iterator[tuple[int, bytes | None, str | None]]:
        """(index, the JPEG or None, why not) of each frame, then one error past the last if
        the file stops before the frames it announces."""
        import av

        st = self._av.streams.video[0]
        i = 0
        ended = None
        try:
            for pkt in self._av.demux(st):
                if pkt.size == 0:
                    if pkt.pts is None and pkt.dts is None:
                        continue  # the demuxer's flush packet
                    yield i, None, f"frame {i}: empty (no JPEG data)"
                else:
                    yield i, bytes(pkt), None
                i += 1
        except av.error.FFmpegError as exc:
            ended = f"the file cannot be read past frame {i} ({exc})"
        if self.frame_count is not None and i < self.frame_count:
            ended = (
                f"the video ends at frame {i} of the {self.frame_count} it announces (a "
                "truncated file?); the frames before it are kept"
            )
        if ended is not None:
            yield i, None, ended

    def _decode_one(self, i: int, data: bytes | None, why: str | None) -> Frame:
        t = i / self.fps
        if data is None:
            return Frame(i, t, None, why)
        assert self._decoder is not None
        try:
            region = self._decoder.open(data)
            if self.decode == "full" or region.whole:
                return Frame(i, t, region.full())
            if self._hint:
                region.need_all(self._hint)
        except JpegError as exc:
            return Frame(i, t, None, f"frame {i}: {exc}")
        return Frame(i, t, region.image, None, region)

    def _jpeg_frames(self) -> Iterator[Frame]:
        if self.prefetch <= 0:
            for item in self._packets():
                yield self._decode_one(*item)
            return
        # The demuxer (cheap) in one thread hands each JPEG to the decoding pool in order; the
        # futures queue up, bounded, so decoding runs ahead by at most ``prefetch`` frames.
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        done: Future = Future()
        pool = ThreadPoolExecutor(self.workers, thread_name_prefix="lapsight-jpeg")

        def reader() -> None:
            try:
                for item in self._packets():
                    if not self._put(q, pool.submit(self._decode_one, *item)):
                        return
            except BaseException as exc:  # handed to the consumer, raised there
                failed: Future = Future()
                failed.set_exception(exc)
                q.put(failed)
            finally:
                q.put(done)

        th = threading.Thread(target=reader, name="lapsight-demux", daemon=True)
        self._reader = (th, q)
        th.start()
        try:
            while (fut := q.get()) is not done:
                yield fut.result()
        finally:
            self._stop_reader()
            pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        # The decoding thread first: releasing the capture while it reads crashes OpenCV (a
        # caller that still holds the iterator has not run its clean-up yet).
        self._stop_reader()
        if self.cap is not None:
            self.cap.release()
        if self._av is not None:
            self._av.close()
            self._av = None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
