"""Live frames for the training station: a camera, a file played as a camera, a URL or the TCP
JPEG stream, read by a thread that never waits for processing.

One abstraction, :class:`LiveSource`, for every kind of ``spec``:

=====================  ========================================================================
``0``, ``/dev/video0``  a camera (V4L2 on Linux, MJPEG mode asked for)
``video.avi``, folder   a video file or image folder, at its own frame rate (``realtime=True``)
                        or as fast as the consumer takes frames, losing none
``http://...``          an HTTP MJPEG or RTSP (``rtsp://...``) URL, through OpenCV's FFmpeg
``tcp://HOST:PORT``     the lapsight JPEG stream (:mod:`lapsight.sources.stream`)
=====================  ========================================================================

A capture thread reads continuously and queues what it reads for :meth:`LiveSource.latest`, for
at most ``queue_s`` (0.05 s) each: processing that stalls for a few frames (a band searched for
again over the whole workspace) takes them all, in order, and catches up; processing that falls
further behind takes the newest, and the frames it skipped are counted as dropped (the trainee
never sees the past by more than ``queue_s``). A lost camera, URL or stream is
reopened with exponential back-off (0.2 s doubling to 5 s) and the gap is recorded; a frame that
cannot be decoded comes as a :class:`LiveFrame` whose ``image`` is None and whose ``error`` says
why, and the source goes on.
"""

from __future__ import annotations

import contextlib
import math
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import numpy as np

from lapsight.errors import SourceError
from lapsight.sources.jpeg import JpegError, RegionDecoder, RegionImage
from lapsight.sources.protocol import (
    DEFAULT_MAX_FRAME_BYTES,
    FrameDecoder,
    Pacer,
    StreamError,
    StreamFrame,
    decode_jpeg,
    jpeg_problem,
)
from lapsight.sources.video import FrameSource

_POLL_S = 0.2  # how often blocking reads look at the stop flag
QUEUE_S = 0.05
"""How long a frame may wait for the consumer while newer ones have come, s (the default of
:class:`LiveSource`'s ``queue_s``): a stall of a few frames loses none of them."""
QUEUE_FRAMES = 8
"""The most frames kept for the consumer (a stream's decoded in part each hold a full-size
image of the decoder's pool): the oldest goes first."""
WHOLE_SHARE = 0.5
"""Hinted regions covering this share of a frame's pixels or more: the reader decodes it all."""
DECODE_BEHIND = 4
"""Of the frames a stream's reader finds complete at once, how many it decodes (the newest);
the older ones are dropped unread."""
_RECV_BYTES = 1 << 20
# At most this many reads of what has arrived before the newest frame is decoded, so that a
# sender faster than the reader still gets frames through; every read is fed before the next.
_DRAIN_READS = 32
_FAILED_READS = 3  # consecutive failed reads after which a camera or URL counts as lost


def _area(boxes) -> int:
    """The pixels of (x0, y0, x1, y1) boxes (their overlaps counted twice)."""
    return sum(max(x1 - x0, 0) * max(y1 - y0, 0) for x0, y0, x1, y1 in boxes)


@dataclass(frozen=True, slots=True)
class LiveFrame:
    """One live frame.

    ``index``: the source's frame number (the sender's for a stream; gaps mean frames it did not
    send). ``capture_time_s``: wall-clock ``time.time()`` when it was captured (by the sender's
    clock for a stream), s. ``received_time_s``: wall clock when this process had it, s.
    ``image``: BGR uint8 (height, width, 3), or None when it could not be decoded, with
    ``error`` saying why. ``width``, ``height``: its size in px (0 if never known). ``jpeg``: the
    frame's JPEG bytes as they came over a stream (None from a camera or a file), kept so that a
    recorded session's video needs no encoding again."""

    index: int
    capture_time_s: float
    received_time_s: float
    image: np.ndarray | None
    error: str | None
    width: int
    height: int
    jpeg: bytes | None = None
    #: With :meth:`LiveSource.use_decode` "roi": the frame decoded in part (``image`` is exact
    #: only where ``region.need(...)`` was called; ``region.full()`` decodes the rest).
    region: RegionImage | None = None

    @property
    def latency_s(self) -> float:
        """Receipt minus capture, s (across computers only as good as their clock sync)."""
        return self.received_time_s - self.capture_time_s


@dataclass(frozen=True, slots=True)
class Gap:
    """A time without frames because the source stalled or disconnected: from ``start_s`` (wall
    clock of the last frame before it, or of the moment the loss was found if there was none)
    to ``end_s`` (the first frame after it; None while it lasts), s, and why it began."""

    start_s: float
    end_s: float | None
    reason: str

    @property
    def duration_s(self) -> float | None:
        return None if self.end_s is None else self.end_s - self.start_s


@dataclass(frozen=True, slots=True)
class LiveStats:
    """Counts since the start. ``received``: frames that arrived; ``decoded`` and ``corrupt``:
    those decoded, with an image or not; ``refused``: those given without decoding them because
    their header's size is not :attr:`LiveSource.expected_size` (image None, an ``error``);
    ``dropped``: those :meth:`LiveSource.latest` never
    gave because newer ones came and they had waited longer than ``queue_s`` (a stream's are
    not even decoded when newer ones had arrived with them);
    ``missing``: frame numbers the sender skipped (it dropped them for us, or had no image);
    ``reconnects``: connections re-established after a loss; ``gaps`` in time order;
    ``state``: connecting, live, reconnecting, ended, failed or closed; the last problem."""

    received: int
    decoded: int
    corrupt: int
    refused: int
    dropped: int
    missing: int
    reconnects: int
    gaps: tuple[Gap, ...]
    state: str
    last_error: str | None


def source_kind(spec: str) -> str:
    """What ``spec`` names: "camera", "tcp", "url", "folder" or "file"."""
    if spec.isdigit() or spec.startswith("/dev/video"):
        return "camera"
    if spec.lower().startswith("tcp://"):
        return "tcp"
    if "://" in spec:
        return "url"
    return "folder" if Path(spec).is_dir() else "file"


def _tcp_address(spec: str) -> tuple[str, int]:
    try:
        parts = urlsplit(spec)
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or port is None or parts.path not in ("", "/"):
        raise SourceError(f"{spec}: give the stream as tcp://HOST:PORT, e.g. tcp://127.0.0.1:5555")
    return host, port


class LiveSource:
    """Frames of ``spec`` (a camera index or /dev/video path, a video file, an image folder, an
    HTTP/RTSP URL or ``tcp://HOST:PORT``) from a capture thread that queues them briefly
    (``queue_s``) and then keeps only the newest.

    Opening fails at once with a :class:`SourceError` that says what to check (a camera that is
    not there, a URL or stream that does not answer); with ``wait=True`` it keeps trying in the
    background instead. Files and folders: ``realtime`` plays them at their frame rate (``fps``
    overrides it) and ``loop`` starts them again at the end; ``realtime=False`` hands over every
    frame, as fast as the consumer takes them. Streams and URLs: a connection silent for
    ``stall_timeout_s`` in the middle of a frame, or ``idle_timeout_s`` between frames (None:
    never), is dropped and opened again; frames over ``max_frame_bytes`` are refused.
    ``expected_size`` (width, height) px, also settable later as :attr:`expected_size` (the
    station sets its rig's camera size): a stream's frame whose header gives another size is
    refused before it is decoded (a frame of 8192 x 8192 px would cost 200 MB and a second).
    ``on_event(message)`` is called from the capture thread on each loss and reconnection.
    ``queue_s``: how long a frame may wait for :meth:`latest` while newer ones have come (at
    most :data:`QUEUE_FRAMES` are kept); 0: only the newest is ever given. ``start=False``: the
    capture thread waits for :meth:`start` (the station starts it once it has set the decoding
    up: :meth:`use_decode`)."""

    def __init__(
        self,
        spec: str | int | Path,
        *,
        realtime: bool = True,
        loop: bool = False,
        fps: float | None = None,
        wait: bool = False,
        stall_timeout_s: float = 2.0,
        idle_timeout_s: float | None = 10.0,
        open_timeout_s: float = 5.0,
        max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
        expected_size: tuple[int, int] | None = None,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        on_event: Callable[[str], None] | None = None,
        queue_s: float = QUEUE_S,
        start: bool = True,
    ) -> None:
        if not queue_s >= 0:
            raise ValueError(f"queue_s must be 0 or more, got {queue_s}")
        self.queue_s = float(queue_s)
        self.spec = str(spec)
        self.kind = source_kind(self.spec)
        self.realtime = realtime
        self.loop = loop
        self.stall_timeout_s = float(stall_timeout_s)
        self.idle_timeout_s = idle_timeout_s
        self.open_timeout_s = float(open_timeout_s)
        self.max_frame_bytes = int(max_frame_bytes)
        #: (width, height) px the consumer takes (the rig's camera), or None: any size. Read
        #: by the capture thread once per frame, so it may be set while frames come.
        self.expected_size: tuple[int, int] | None = expected_size
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.on_event = on_event
        self.fps: float | None = fps
        self._fps_override = fps
        self._address = _tcp_address(self.spec) if self.kind == "tcp" else None

        self._cond = threading.Condition()
        self._stop = threading.Event()
        # The frames read and not yet taken, oldest first, each with its monotonic receipt.
        self._queue: deque[tuple[float, LiveFrame]] = deque()
        self._received = self._decoded = self._corrupt = self._refused = self._dropped = 0
        self._missing = self._reconnects = 0
        self._gaps: list[Gap] = []
        self._gap_start: float | None = None
        self._gap_reason = ""
        self._last_frame_s: float | None = None
        self._state = "connecting"
        self._last_error: str | None = None
        self._failure: str | None = None
        self._finished = False
        self._next_index = 0
        self._size = (0, 0)
        self._sock: socket.socket | None = None
        self._roi = False  # use_decode("roi")
        self._whole_every_s = math.inf
        self._whole_at = -math.inf  # monotonic s of the last frame decoded whole
        self._hint: tuple[tuple[int, int, int, int], ...] = ()
        self._regions: RegionDecoder | None = None

        target: Callable[..., None]
        first: FrameSource | socket.socket | cv2.VideoCapture | None
        if self.kind in ("file", "folder"):
            target, first = self._run_file, FrameSource(self.spec, fps=fps)
            self.fps = first.fps
        else:
            target = self._run_reconnecting
            first = None
            if not wait:
                first = self._open()
        self._thread = threading.Thread(
            target=self._thread_main, args=(target, first), name="lapsight-live", daemon=True
        )
        self._first = first  # released by close() if the capture thread never started
        self._started = False
        if start:
            self.start()

    def start(self) -> None:
        """Start the capture thread: at once unless made with ``start=False``, then here, once
        the consumer has said how to decode (:meth:`use_decode`), so that the first frames too
        are decoded as it asked. Later calls do nothing."""
        with self._cond:
            if self._started or self._stop.is_set():
                return
            self._started = True
        self._first = None
        self._thread.start()

    # -- the consumer's side -----------------------------------------------------------------
    def use_decode(
        self, mode: str, note: Callable[[str], None] | None = None, whole_fps: float = 15.0
    ) -> None:
        """ "roi": a stream's JPEGs (and a Motion-JPEG file's frames) are decoded only in the
        regions :meth:`hint` names, on the capture thread, and handed over as frames with a
        :attr:`LiveFrame.region` that decodes the rest on demand (the station, whose tracker
        says what it reads); "full" (the default): every frame decoded whole. A camera or a
        URL read through OpenCV is always whole. ``whole_fps``: with "roi", a frame is decoded
        whole at most this often (for the consumer's view of it), on the capture thread too.
        Set before the first frame: make the source with ``start=False`` and :meth:`start` it
        after this."""
        if mode not in ("roi", "full"):
            raise ValueError(f"decode must be 'roi' or 'full', got {mode!r}")
        from lapsight.sources import jpeg

        self._roi = mode == "roi" and jpeg.available()
        self._whole_every_s = 1.0 / whole_fps if whole_fps > 0 else math.inf
        if self._roi and self._regions is None:
            self._regions = RegionDecoder(buffers=8, note=note)
        elif self._regions is not None and note is not None:
            self._regions.note = note

    def hint(self, boxes) -> None:
        """The regions (x0, y0, x1, y1) to decode of the next frames before they are handed
        over (:meth:`use_decode` "roi")."""
        self._hint = tuple(boxes)

    def latest(self, timeout: float | None = None) -> LiveFrame | None:
        """The next frame, waiting up to ``timeout`` s (None: until one comes or the source
        ends) for one: the oldest not returned before that has waited at most ``queue_s``, else
        the newest (the older ones are dropped); None if none came, the source ended or was
        closed. A capture thread that failed is raised here as a :class:`SourceError`."""
        with self._cond:
            queue = self._queue
            if not queue:
                self._cond.wait_for(
                    lambda: bool(queue) or self._finished or self._stop.is_set(), timeout
                )
            if queue:
                too_old = time.monotonic() - self.queue_s
                while len(queue) > 1 and queue[0][0] < too_old:
                    queue.popleft()
                    self._dropped += 1
                frame = queue.popleft()[1]
                self._cond.notify_all()  # a lossless file reader waits for the queue to empty
                return frame
            if self._failure is not None:
                raise SourceError(self._failure)
            return None

    def __iter__(self) -> Iterator[LiveFrame]:
        """Frames as :meth:`latest` gives them, until the source ends or is closed."""
        while True:
            frame = self.latest(timeout=0.5)
            if frame is not None:
                yield frame
            elif self.ended or self._stop.is_set():
                return

    @property
    def ended(self) -> bool:
        """True when the source has no more frames (a file played to its end; closed)."""
        with self._cond:
            return self._finished and not self._queue

    def stats(self) -> LiveStats:
        with self._cond:
            gaps = list(self._gaps)
            if self._gap_start is not None:
                gaps.append(Gap(self._gap_start, None, self._gap_reason))
            return LiveStats(
                self._received,
                self._decoded,
                self._corrupt,
                self._refused,
                self._dropped,
                self._missing,
                self._reconnects,
                tuple(gaps),
                self._state,
                self._last_error,
            )

    def close(self) -> None:
        """Stop the capture thread (within about 0.2 s, or a camera's frame time) and release
        the camera, file or connection."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
            sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        with self._cond:  # (a start() after this does nothing: the stop is set)
            started = self._started
        if not started:
            first, self._first = self._first, None
            if isinstance(first, FrameSource | socket.socket):
                first.close()
            elif first is not None:  # a cv2.VideoCapture
                first.release()
            with self._cond:
                self._finished = True
                self._cond.notify_all()
        elif self._thread.ident is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=max(2.0, self.stall_timeout_s))
        with self._cond:
            self._state = "closed"

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LiveSource({self.spec!r}, kind={self.kind!r})"

    # -- bookkeeping shared by every kind ----------------------------------------------------
    def _emit(self, message: str) -> None:
        if self.on_event is not None:
            self.on_event(message)

    def _publish(self, frame: LiveFrame, refused: bool = False) -> None:
        with self._cond:
            self._received += 1
            if refused:
                self._refused += 1
            elif frame.image is None:
                self._corrupt += 1
            else:
                self._decoded += 1
            queue = self._queue
            while queue and (self.queue_s <= 0.0 or len(queue) >= QUEUE_FRAMES):
                queue.popleft()  # only the newest (queue_s 0), or the queue full: the oldest
                self._dropped += 1
            queue.append((time.monotonic(), frame))
            if self._gap_start is not None:
                self._gaps.append(Gap(self._gap_start, frame.received_time_s, self._gap_reason))
                self._gap_start = None
            self._last_frame_s = frame.received_time_s
            self._state = "live"
            self._cond.notify_all()

    def _lost(self, reason: str) -> None:
        """The source stopped giving frames: open a gap (once per outage) and say so."""
        with self._cond:
            self._last_error = reason
            self._state = "reconnecting" if self._received else "connecting"
            opened = self._gap_start is None
            if opened:
                self._gap_start = self._last_frame_s or time.time()
                self._gap_reason = reason
        if opened:
            self._emit(f"{self.spec}: {reason}; reconnecting")

    def _thread_main(self, target: Callable, first: object) -> None:
        try:
            target(first)
            state = "closed" if self._stop.is_set() else "ended"
        except Exception as exc:  # a bug or an unexpected I/O error: never a silent hang
            state = "failed"
            with self._cond:
                self._failure = f"{self.spec}: the capture thread failed: {exc!r}"
                self._last_error = self._failure
            self._emit(self._failure)
        with self._cond:
            self._finished = True
            self._state = state
            self._cond.notify_all()

    # -- files and folders -------------------------------------------------------------------
    def _run_file(self, source: FrameSource) -> None:
        pacer = Pacer(source.fps) if self.realtime else None
        while True:
            try:
                for fr in source:
                    if pacer is not None:
                        if not pacer.wait(self._stop):
                            return
                    else:
                        with self._cond:  # lossless: wait for the consumer to take the last
                            self._cond.wait_for(lambda: not self._queue or self._stop.is_set())
                    if self._stop.is_set():
                        return
                    if fr.image is not None:
                        self._size = (fr.image.shape[1], fr.image.shape[0])
                    t = time.time()
                    self._publish(
                        LiveFrame(self._next_index, t, t, fr.image, fr.error, *self._size)
                    )
                    self._next_index += 1
            finally:
                source.close()
            if not self.loop or self._stop.is_set():
                return
            source = FrameSource(self.spec, fps=self._fps_override)

    # -- cameras, URLs and the TCP stream: reopened when lost --------------------------------
    def _open(self) -> socket.socket | cv2.VideoCapture:
        """A connected socket (tcp) or an opened VideoCapture that gave a first frame."""
        if self.kind == "tcp":
            return self._connect()
        return self._open_capture()

    def _run_reconnecting(self, conn: socket.socket | cv2.VideoCapture | None) -> None:
        backoff = self.backoff_initial_s
        connected_before = conn is not None
        while not self._stop.is_set():
            if conn is None:
                try:
                    conn = self._open()
                except SourceError as exc:
                    self._lost(str(exc))
                    if self._stop.wait(backoff):
                        return
                    backoff = min(2 * backoff, self.backoff_max_s)
                    continue
                if connected_before:
                    with self._cond:
                        self._reconnects += 1
                    self._emit(f"{self.spec}: reconnected")
                connected_before = True
            try:
                if isinstance(conn, socket.socket):
                    got_frame, reason = self._pump_tcp(conn)
                else:
                    got_frame, reason = self._pump_capture(conn)
            finally:
                self._release(conn)
                conn = None
            if reason is None:
                return
            self._lost(reason)
            if got_frame:
                backoff = self.backoff_initial_s
            if self._stop.wait(backoff):
                return
            backoff = min(2 * backoff, self.backoff_max_s)

    def _release(self, conn: object) -> None:
        if isinstance(conn, socket.socket):
            with self._cond:
                self._sock = None
            conn.close()
        elif isinstance(conn, cv2.VideoCapture):
            conn.release()

    # -- TCP ---------------------------------------------------------------------------------
    def _connect(self) -> socket.socket:
        assert self._address is not None
        try:
            sock = socket.create_connection(self._address, timeout=self.open_timeout_s)
        except OSError as exc:
            why = "no answer" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
            raise SourceError(
                f"{self.spec}: cannot connect ({why}); is `lapsight stream` running there, "
                "on that port?"
            ) from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(_POLL_S)
        with self._cond:
            self._sock = sock
        if self._stop.is_set():  # close() came while connecting
            sock.close()
            raise SourceError(f"{self.spec}: closed")
        return sock

    def _pump_tcp(self, sock: socket.socket) -> tuple[bool, str | None]:
        """Read frames until the connection is lost (the reason) or the source is closed."""
        decoder = FrameDecoder(self.max_frame_bytes)
        buf = bytearray(_RECV_BYTES)
        view = memoryview(buf)
        last_bytes = time.monotonic()
        last_index: int | None = None
        got_frame = False
        while not self._stop.is_set():
            try:
                n = sock.recv_into(buf)
            except TimeoutError:
                quiet = time.monotonic() - last_bytes
                if decoder.mid_frame and quiet >= self.stall_timeout_s:
                    return got_frame, (
                        f"stalled in the middle of a frame (no bytes for {quiet:.1f} s), "
                        "connection dropped"
                    )
                if self.idle_timeout_s is not None and quiet >= self.idle_timeout_s:
                    return got_frame, f"no frame for {quiet:.1f} s, connection dropped"
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return got_frame, None
                return got_frame, f"connection lost ({exc.strerror or exc})"
            if n == 0:
                if self._stop.is_set():
                    return got_frame, None
                where = " in the middle of a frame" if decoder.mid_frame else ""
                return got_frame, f"the sender closed the connection{where}"
            last_bytes = time.monotonic()
            # Take in all that has arrived and decode only the newest DECODE_BEHIND complete
            # frames: a reader that fell behind catches up at once instead of lagging by the
            # socket's buffer, and one that a scheduling hiccup left a frame behind loses none.
            newest: deque[StreamFrame] = deque(maxlen=DECODE_BEHIND)
            skipped, bad, closed = 0, None, False
            sock.settimeout(0.0)
            try:
                reads = 1
                while True:
                    try:
                        frames: tuple[StreamFrame, ...] | list[StreamFrame] = decoder.feed(view[:n])
                    except StreamError as exc:
                        frames, bad = exc.frames, str(exc)
                    for sf in frames:
                        if last_index is not None and sf.header.index > last_index + 1:
                            with self._cond:
                                self._missing += sf.header.index - last_index - 1
                        last_index = sf.header.index
                        skipped += len(newest) == DECODE_BEHIND
                        newest.append(sf)
                    # The limit is checked after a read's bytes are fed, never between a read and
                    # its feed: the next read reuses the buffer (ending there lost sync).
                    if bad is not None or reads == _DRAIN_READS:
                        break
                    try:
                        n = sock.recv_into(buf)
                    except OSError:  # nothing more yet (or an error the next read reports)
                        break
                    reads += 1
                    if n == 0:
                        closed = True
                        break
            finally:
                sock.settimeout(_POLL_S)
            if skipped:
                with self._cond:
                    self._received += skipped
                    self._dropped += skipped
            for sf in newest:
                h = sf.header
                expected = self.expected_size
                refused = expected is not None and (h.width, h.height) != expected
                error: str | None
                # The header's size is read first: no time or memory spent on a refused frame.
                region = None
                if refused and expected is not None:
                    image = None
                    error = (
                        f"frame {h.index} is {h.width}x{h.height} (its header) but the rig's "
                        f"camera is {expected[0]}x{expected[1]}; refused before decoding"
                    )
                elif self._roi:
                    image, error, region = self._open_region(sf.jpeg, h)
                else:
                    image, error = decode_jpeg(sf.jpeg, h.width, h.height)
                    error = None if error is None else f"frame {h.index}: {error}"
                jpeg = bytes(sf.jpeg) if image is not None else None
                self._publish(
                    LiveFrame(
                        h.index,
                        h.capture_time_s,
                        time.time(),
                        image,
                        error,
                        h.width,
                        h.height,
                        jpeg,
                        region if image is not None else None,
                    ),
                    refused,
                )
                got_frame = True
            if bad is not None:
                return got_frame, f"garbage on the stream, connection dropped: {bad}"
            if closed and not self._stop.is_set():
                where = " in the middle of a frame" if decoder.mid_frame else ""
                return got_frame, f"the sender closed the connection{where}"
        return got_frame, None

    def _open_region(self, data, h) -> tuple[np.ndarray | None, str | None, RegionImage | None]:
        """A stream's JPEG as a frame decoded in the hinted regions: (image, None, region), or
        (None, why, None). The checks of :func:`decode_jpeg` (the markers, the declared size
        against the header's) come first: a bomb or a truncated JPEG costs nothing."""
        data = bytes(data)
        why = jpeg_problem(data, h.width, h.height)
        if why is None:
            assert self._regions is not None
            try:
                region = self._regions.open(data, (h.width, h.height))
                now = time.monotonic()
                if self._whole_every_s < math.inf and now - self._whole_at >= self._whole_every_s:
                    self._whole_at = now
                    region.full()  # the consumer's view of it: here, beside the processing
                elif self._hint and _area(self._hint) >= WHOLE_SHARE * h.width * h.height:
                    # Most of the frame (a search of the workspace, after a band was lost): all
                    # of it, straight into the image (no scratch image, no copy; no miss later).
                    region.full()
                elif self._hint:
                    region.need_all(self._hint)
                return region.image, None, region
            except JpegError as exc:
                why = str(exc)
        return None, f"frame {h.index}: {why}", None

    # -- cameras and URLs through OpenCV ------------------------------------------------------
    def _open_capture(self) -> cv2.VideoCapture:
        if self.kind == "camera":
            what = f"camera {self.spec}"
            dev: int | str = int(self.spec) if self.spec.isdigit() else self.spec
            cap = cv2.VideoCapture(dev, cv2.CAP_V4L2 if sys.platform == "linux" else cv2.CAP_ANY)
            if not cap.isOpened():
                raise SourceError(
                    f"{what}: cannot be opened: not connected, or in use by another program "
                    "(list the cameras with `v4l2-ctl --list-devices`)"
                )
            # MJPEG mode: the camera compresses, so USB 2 carries full HD at 30 fps
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*"MJPG"))
        else:
            what = self.spec
            params = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                int(1000 * self.open_timeout_s),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                int(1000 * self.stall_timeout_s),
            ]
            cap = cv2.VideoCapture(self.spec, cv2.CAP_FFMPEG, params)
            if not cap.isOpened():
                raise SourceError(
                    f"{what}: does not answer (within {self.open_timeout_s:g} s) or is not a video "
                    "stream OpenCV can open; check the address, the port and "
                    "that the camera server is running"
                )
        if not self._read_capture(cap):
            cap.release()
            raise SourceError(f"{what}: opens but gives no frame")
        own = cap.get(cv2.CAP_PROP_FPS)
        self.fps = self._fps_override or (own if np.isfinite(own) and own > 0 else None)
        return cap

    def _read_capture(self, cap: cv2.VideoCapture) -> bool:
        """Read and publish one frame; False if none came."""
        if not cap.grab():
            return False
        t = time.time()  # capture time: the frame is taken off the device; decoding follows
        ok, image = cap.retrieve()
        if not ok or image is None:
            return False
        self._size = (image.shape[1], image.shape[0])
        self._publish(LiveFrame(self._next_index, t, time.time(), image, None, *self._size))
        self._next_index += 1
        return True

    def _pump_capture(self, cap: cv2.VideoCapture) -> tuple[bool, str | None]:
        failed = 0
        got_frame = False
        while not self._stop.is_set():
            if self._read_capture(cap):
                failed = 0
                got_frame = True
                continue
            failed += 1
            if failed >= _FAILED_READS:
                what = "the camera" if self.kind == "camera" else "the stream"
                return got_frame, f"{what} stopped giving frames ({failed} failed reads)"
            self._stop.wait(0.05)
        return got_frame, None
