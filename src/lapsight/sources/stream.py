"""The TCP JPEG stream: a camera beside the box trainer sends its frames to the tracking computer.

The seed paper streams the camera as JPEG over TCP/IP; this is that stream. The sender
(:class:`StreamServer`, ``lapsight stream``) listens; every client that connects receives the
frames captured from then on, each one a fixed 28-byte header followed by the JPEG bytes::

    offset size  type                  field
    0      4     bytes                 magic b"LSJ1" (lapsight JPEG, version 1)
    4      4     uint32 big-endian     length of the JPEG that follows, bytes (1 .. the limit)
    8      8     float64 big-endian    capture time: the sender's time.time() at capture, s
    16     8     uint64 big-endian     frame index (the source's; gaps mean frames not sent)
    24     2     uint16 big-endian     image width, px (>= 1)
    26     2     uint16 big-endian     image height, px (>= 1)
    28     len   bytes                 the JPEG (baseline or progressive, BGR colour)

Nothing is ever sent from the client to the server. A header with a bad magic, a zero length, a
length over the reader's limit (16 MiB by default), a capture time that is not a finite number
or a zero width or height is a :class:`StreamError`: the reader drops the connection and
resynchronises by connecting again (docs/stream.md). A slow client is given the newest frames;
older ones are dropped for it alone, and capture never waits for a client.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from lapsight.errors import SourceError

if TYPE_CHECKING:
    from lapsight.sources.live import LiveSource

MAGIC = b"LSJ1"
HEADER = struct.Struct(">4sIdQHH")
HEADER_SIZE = HEADER.size  # 28 bytes
DEFAULT_MAX_FRAME_BYTES = 16 * 1024 * 1024
_SOI = b"\xff\xd8"  # JPEG start-of-image marker
_EOI = b"\xff\xd9"  # JPEG end-of-image marker
_POLL_S = 0.2  # how often blocking loops look at their stop flag


class StreamError(SourceError):
    """Bytes that do not follow the stream protocol (a bad header), or a server that cannot
    start. ``frames`` holds the frames :meth:`FrameDecoder.feed` completed before the bad
    header, so that none is lost."""

    def __init__(self, message: str, frames: tuple[StreamFrame, ...] = ()) -> None:
        super().__init__(message)
        self.frames = frames


@dataclass(frozen=True, slots=True)
class Header:
    """One frame's header: JPEG ``length`` (bytes), ``capture_time_s`` (the sender's
    ``time.time()`` at capture, s since the epoch), frame ``index``, ``width`` and ``height``
    (px)."""

    length: int
    capture_time_s: float
    index: int
    width: int
    height: int


@dataclass(frozen=True, slots=True)
class StreamFrame:
    """A complete frame off the wire: its header and the JPEG bytes (not yet decoded)."""

    header: Header
    jpeg: bytes


def parse_header(
    data: bytes | bytearray | memoryview, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
) -> Header:
    """The header in the first :data:`HEADER_SIZE` bytes of ``data``.

    Raises :class:`StreamError` for too few bytes, a bad magic, a zero length or one over
    ``max_frame_bytes``, a capture time that is not finite, or a zero width or height."""
    if len(data) < HEADER_SIZE:
        raise StreamError(f"a frame header is {HEADER_SIZE} bytes, got {len(data)}")
    magic, length, t, index, width, height = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise StreamError(
            f"bad magic {bytes(magic)!r}, expected {MAGIC!r}: this is not a lapsight JPEG "
            "stream (is the port right?) or it lost sync"
        )
    if length == 0:
        raise StreamError(f"frame {index}: zero-length frame")
    if length > max_frame_bytes:
        raise StreamError(
            f"frame {index}: {length} bytes is over the limit of {max_frame_bytes} bytes "
            "(a bad length, or raise the limit)"
        )
    if not math.isfinite(t):
        raise StreamError(f"frame {index}: the capture time is {t}, not a finite number")
    if width == 0 or height == 0:
        raise StreamError(f"frame {index}: the image size is {width}x{height}")
    return Header(length, t, index, width, height)


def pack_header(header: Header) -> bytes:
    """The 28 bytes of ``header`` (ValueError for a field out of its type's range)."""
    try:
        return HEADER.pack(
            MAGIC, header.length, header.capture_time_s, header.index, header.width, header.height
        )
    except struct.error as exc:
        raise ValueError(f"{header}: a field does not fit the header ({exc})") from None


def encode_frame(jpeg: bytes, capture_time_s: float, index: int, width: int, height: int) -> bytes:
    """One frame as sent: the header for ``jpeg`` followed by it."""
    return pack_header(Header(len(jpeg), capture_time_s, index, width, height)) + jpeg


class FrameDecoder:
    """Incremental decoder: :meth:`feed` it bytes as they arrive, in chunks of any size, and it
    returns the frames they complete.

    Memory is bounded: it never holds more than one header and one frame of at most
    ``max_frame_bytes`` (a header is checked, and a bad length refused, before any of its
    payload is kept). After a :class:`StreamError` the decoder refuses every further feed with
    the same error until :meth:`reset` (on a new connection): the stream has lost sync."""

    def __init__(self, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES) -> None:
        if max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes must be at least 1, got {max_frame_bytes}")
        self.max_frame_bytes = int(max_frame_bytes)
        self.reset()

    def reset(self) -> None:
        """Forget any partial frame and error (a new connection starts on a header)."""
        self._buf = bytearray()
        self._header: Header | None = None
        self._error: str | None = None

    @property
    def buffered_bytes(self) -> int:
        """Bytes of a partial header or frame held, at most HEADER_SIZE + max_frame_bytes."""
        return len(self._buf)

    @property
    def mid_frame(self) -> bool:
        """True when part of a frame (or of its header) has arrived but not all of it."""
        return self._header is not None or bool(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[StreamFrame]:
        """The frames ``data`` completes, in order (StreamError on a bad header)."""
        if self._error is not None:
            raise StreamError(self._error)
        mv = memoryview(data).cast("B")
        out: list[StreamFrame] = []
        pos, n = 0, len(mv)
        while pos < n:
            if self._header is None:
                take = min(HEADER_SIZE - len(self._buf), n - pos)
                self._buf += mv[pos : pos + take]
                pos += take
                if len(self._buf) < HEADER_SIZE:
                    break
                try:
                    self._header = parse_header(self._buf, self.max_frame_bytes)
                except StreamError as exc:
                    self._error = str(exc)
                    self._buf = bytearray()
                    raise StreamError(self._error, tuple(out)) from None
                self._buf = bytearray()
            else:
                take = min(self._header.length - len(self._buf), n - pos)
                self._buf += mv[pos : pos + take]
                pos += take
                if len(self._buf) == self._header.length:
                    out.append(StreamFrame(self._header, bytes(self._buf)))
                    self._header = None
                    self._buf = bytearray()
        return out


def encode_jpeg(image: np.ndarray, quality: int = 85) -> bytes:
    """``image`` (BGR or grey uint8, (H, W[, 3])) as a JPEG of ``quality`` 1..100."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV cannot JPEG-encode an image of shape {image.shape}")
    return buf.tobytes()


# JPEG start-of-frame markers (they hold the image size): C0..CF but DHT, JPG and DAC.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM, RST0..7, SOI (EOI ends the scan).
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD9)])
#: The largest image :func:`decode_jpeg` decodes when not told the size to expect (pixels).
MAX_DECODE_PIXELS = 8192 * 8192


def jpeg_size(jpeg: bytes | bytearray) -> tuple[int, int] | None:
    """The (width, height) in px a JPEG's start-of-frame segment declares, read from the
    markers without decoding, or None if no start-of-frame comes before the image data."""
    pos, n = 2, len(jpeg)  # after the start-of-image marker
    while pos + 4 <= n:
        if jpeg[pos] != 0xFF:
            return None
        marker = jpeg[pos + 1]
        if marker == 0xFF:  # a fill byte before the marker
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before it
            return None
        length = (jpeg[pos + 2] << 8) | jpeg[pos + 3]
        if marker in _SOF_MARKERS:
            if length < 8 or pos + 9 > n:
                return None
            height = (jpeg[pos + 5] << 8) | jpeg[pos + 6]
            width = (jpeg[pos + 7] << 8) | jpeg[pos + 8]
            return width, height
        pos += 2 + length
    return None


def decode_jpeg(
    jpeg: bytes | bytearray, width: int | None = None, height: int | None = None
) -> tuple[np.ndarray | None, str | None]:
    """``(image, None)`` with the BGR uint8 (H, W, 3) image of ``jpeg``, or ``(None, reason)``
    for bytes that are not a JPEG, a truncated one (no end-of-image marker; libjpeg would fill
    the rest with grey), one OpenCV cannot decode, or one whose size is not the header's.

    The size the JPEG declares is checked before it is decoded, so a small frame that claims a
    huge image (a decompression bomb: 2 KB that would make 5 GB) costs nothing; without a
    size to expect, images over :data:`MAX_DECODE_PIXELS` are refused the same way."""
    if jpeg[:2] != _SOI:
        return None, "not a JPEG (no start-of-image marker)"
    if _EOI not in jpeg[-64:]:
        return None, "truncated JPEG (no end-of-image marker)"
    declared = jpeg_size(jpeg)
    if declared is None or 0 in declared:
        return None, "corrupt JPEG (no valid frame header)"
    w, h = declared
    if width is not None and height is not None and (w, h) != (width, height):
        return None, f"the JPEG is {w}x{h} but its header says {width}x{height}"
    if w * h > MAX_DECODE_PIXELS:
        return None, f"the JPEG is {w}x{h}, over the limit of {MAX_DECODE_PIXELS} pixels"
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        return None, "corrupt JPEG (OpenCV cannot decode it)"
    h, w = image.shape[:2]
    if width is not None and height is not None and (w, h) != (width, height):
        return None, f"the JPEG is {w}x{h} but its header says {width}x{height}"
    return image, None


class Pacer:
    """Releases frames at ``fps`` on the monotonic clock: :meth:`wait` sleeps until the next
    frame is due. When the caller falls more than a frame behind, the clock restarts from now
    instead of releasing a burst to catch up."""

    def __init__(self, fps: float) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.period_s = 1.0 / fps
        self._next: float | None = None

    def restart(self) -> None:
        self._next = None

    def wait(self, stop: threading.Event) -> bool:
        """Sleep until the next frame is due; False if ``stop`` was set meanwhile."""
        now = time.monotonic()
        if self._next is None or now - self._next > self.period_s:
            self._next = now
        elif self._next > now and stop.wait(self._next - now):
            return False
        self._next += self.period_s
        return not stop.is_set()


# ----------------------------------------------------------------------------- server ----------
@dataclass(frozen=True, slots=True)
class ClientEvent:
    """A client connected, disconnected or was refused (``max_clients``); with its address,
    frames sent to it and dropped for it (it was slow) so far, and the reason it left."""

    kind: Literal["connect", "disconnect", "refused"]
    peer: str
    frames_sent: int = 0
    frames_dropped: int = 0
    reason: str | None = None

    @property
    def message(self) -> str:
        if self.kind == "connect":
            return f"client {self.peer} connected"
        if self.kind == "refused":
            return f"client {self.peer} refused: {self.reason}"
        return (
            f"client {self.peer} disconnected ({self.reason}): {self.frames_sent} frames sent, "
            f"{self.frames_dropped} dropped for it"
        )


@dataclass(frozen=True, slots=True)
class ServerStats:
    """Frames taken from the source, skipped (no image: a decode error), encoded bytes (sum),
    clients served since the start and connected now; ``error`` if the source failed."""

    frames_captured: int
    frames_skipped: int
    bytes_encoded: int
    clients_served: int
    clients_connected: int
    error: str | None


class _Client:
    """One connected client: a queue of the newest ``depth`` packets and a thread that sends
    them. Packets pushed while the queue is full push out the oldest (dropped for it)."""

    def __init__(self, sock: socket.socket, peer: str, depth: int) -> None:
        self.sock = sock
        self.peer = peer
        self.queue: deque[bytes] = deque(maxlen=depth)
        self.cond = threading.Condition()
        self.sent = 0
        self.dropped = 0
        self.finishing = False  # the source ended: send what is queued, then hang up
        self.aborted = False  # the server closes: hang up now
        self.thread: threading.Thread | None = None

    def push(self, packet: bytes) -> None:
        with self.cond:
            if len(self.queue) == self.queue.maxlen:
                self.dropped += 1
            self.queue.append(packet)
            self.cond.notify()

    def run(self) -> str:
        """Send until told to stop or the client goes; the reason it ended."""
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.queue or self.finishing or self.aborted)
                if self.aborted:
                    return "server closed"
                if not self.queue:
                    return "end of the source"
                packet = self.queue.popleft()
            try:
                self.sock.sendall(packet)
            except TimeoutError:
                return "it stopped reading"
            except (BrokenPipeError, ConnectionResetError):
                return "server closed" if self.aborted else "it closed the connection"
            except OSError as exc:
                return "server closed" if self.aborted else f"gone: {exc.strerror or exc}"
            self.sent += 1


class StreamServer:
    """Serve the frames of ``frames`` as the TCP JPEG stream to every client that connects.

    ``frames`` is any iterable of images (BGR uint8 (H, W, 3) arrays) or of frames with an
    ``image`` (a :class:`~lapsight.sources.video.Frame`, a
    :class:`~lapsight.sources.live.LiveFrame`); items without an image are skipped. A frame's
    own ``index`` and ``capture_time_s`` are sent when it has them, else the server's count and
    ``time.time()`` when it took the frame. ``realtime=True`` paces the iterable at ``fps``
    (default: its ``fps`` attribute, else 25), for a file; a camera paces itself.

    Each frame is JPEG-encoded once at ``jpeg_quality`` in the capture thread and handed to
    every client's queue of the newest ``client_buffer`` frames; a thread per client sends them,
    so a slow client never holds up capture or the others. ``wait_for_client`` holds the first
    frame until someone connects. ``send_buffer_bytes`` caps the kernel's send buffer of each
    client (None: the system's, up to megabytes), so that a client on a slow link lags by a few
    frames, not seconds, before frames are dropped for it. ``on_event`` is called (from a
    server thread) for each :class:`ClientEvent`. Port 0 picks a free port (:attr:`port` after
    :meth:`start`)."""

    def __init__(
        self,
        frames: Iterable,
        *,
        host: str = "127.0.0.1",
        port: int = 5555,
        jpeg_quality: int = 85,
        realtime: bool = False,
        fps: float | None = None,
        wait_for_client: bool = False,
        client_buffer: int = 2,
        max_clients: int = 8,
        client_timeout_s: float = 10.0,
        send_buffer_bytes: int | None = 256 * 1024,
        on_event: Callable[[ClientEvent], None] | None = None,
    ) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"JPEG quality must be 1..100, got {jpeg_quality}")
        if client_buffer < 1:
            raise ValueError(f"client_buffer must be at least 1 frame, got {client_buffer}")
        self.frames = frames
        self.host = host
        self.port = int(port)
        self.jpeg_quality = int(jpeg_quality)
        self.fps = fps or float(getattr(frames, "fps", None) or 25.0)
        self.realtime = realtime
        self.wait_for_client = wait_for_client
        self.client_buffer = int(client_buffer)
        self.max_clients = int(max_clients)
        self.client_timeout_s = float(client_timeout_s)
        self.send_buffer_bytes = send_buffer_bytes
        self.on_event = on_event
        self._stop = threading.Event()
        self._done = threading.Event()
        self._has_client = threading.Event()
        self._lock = threading.Lock()
        self._clients: list[_Client] = []
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._captured = self._skipped = self._bytes = self._served = 0
        self._error: str | None = None
        self._source_ended = False  # under _lock: no more frames; no new clients either
        self._owned: LiveSource | None = None  # closed with the server

    @classmethod
    def for_source(
        cls,
        spec: str,
        *,
        loop: bool = False,
        on_source_event: Callable[[str], None] | None = None,
        **kwargs: object,
    ) -> StreamServer:
        """A server of ``spec`` as ``lapsight stream`` serves it (SourceError if it cannot be
        opened): a video file or image folder played at its own frame rate (from the start
        again at its end with ``loop``; frame numbers go on counting), anything else (a camera,
        a URL, another stream) through a :class:`~lapsight.sources.live.LiveSource`, which
        reconnects and reports to ``on_source_event``. The server closes the source."""
        from lapsight.sources.live import LiveSource, source_kind
        from lapsight.sources.video import Frame, FrameSource

        if source_kind(spec) in ("file", "folder"):
            first = FrameSource(spec)

            def played() -> Iterator[Frame]:
                source, k = first, 0
                while True:
                    try:
                        for fr in source:
                            yield Frame(k, k / source.fps, fr.image, fr.error)
                            k += 1
                    finally:
                        source.close()
                    if not loop:
                        return
                    source = FrameSource(spec)

            # the generator is closed by the capture thread, which alone reads the file
            return cls(played(), realtime=True, fps=first.fps, **kwargs)  # type: ignore[arg-type]
        live = LiveSource(spec, on_event=on_source_event)
        server = cls(live, realtime=False, **kwargs)  # type: ignore[arg-type]
        server._owned = live
        return server

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> StreamServer:
        """Listen and start capturing (StreamError if the address cannot be bound)."""
        try:
            lsock = socket.create_server((self.host, self.port), reuse_port=False, backlog=8)
        except OSError as exc:
            raise StreamError(
                f"cannot listen on {self.host}:{self.port} ({exc.strerror or exc}); "
                "check the address, or choose another --port if this one is taken"
            ) from None
        lsock.settimeout(_POLL_S)
        self._listener = lsock
        self.port = lsock.getsockname()[1]
        for target, name in ((self._accept_loop, "accept"), (self._capture_loop, "capture")):
            th = threading.Thread(target=target, name=f"lapsight-stream-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the source has ended and every client has been sent its frames (True),
        or ``timeout`` s passed (False)."""
        return self._done.wait(timeout)

    def close(self) -> None:
        """Stop capturing, hang up every client and stop listening, promptly."""
        self._stop.set()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            with c.cond:
                c.aborted = True
                c.cond.notify()
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)  # unblocks a sendall to a client not reading
        if self._owned is not None:
            self._owned.close()  # also ends a capture thread waiting for its next frame
        for th in [*self._threads, *(c.thread for c in clients if c.thread)]:
            if th is not threading.current_thread():
                th.join(timeout=1.0)
        self._done.set()

    def __enter__(self) -> StreamServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def address(self) -> str:
        """Where clients connect: ``tcp://HOST:PORT``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tcp://{host}:{self.port}"

    def stats(self) -> ServerStats:
        with self._lock:
            return ServerStats(
                self._captured,
                self._skipped,
                self._bytes,
                self._served,
                len(self._clients),
                self._error,
            )

    def client_drops(self) -> dict[str, int]:
        """Frames dropped so far for each connected client (it read slower than capture)."""
        with self._lock:
            return {c.peer: c.dropped for c in self._clients}

    # -- threads -----------------------------------------------------------------------------
    def _emit(self, event: ClientEvent) -> None:
        if self.on_event is not None:
            self.on_event(event)

    def _accept_loop(self) -> None:
        # Only this thread closes the listener: closing a socket another thread is blocked on
        # could hand its file descriptor to a new socket under it.
        assert self._listener is not None
        with self._listener as lsock:
            while not self._stop.is_set():
                with self._lock:
                    if self._source_ended:
                        return
                try:
                    conn, addr = lsock.accept()
                except TimeoutError:
                    continue
                self._admit(conn, addr)

    def _admit(self, conn: socket.socket, addr: tuple) -> None:
        peer = f"{addr[0]}:{addr[1]}"
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(self.client_timeout_s)
        if self.send_buffer_bytes:
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
        client = _Client(conn, peer, self.client_buffer)
        client.thread = threading.Thread(
            target=self._client_loop, args=(client,), name="lapsight-stream-client", daemon=True
        )
        with self._lock:
            refused = (
                "the source has ended"
                if self._source_ended
                else f"already {self.max_clients} clients"
                if len(self._clients) >= self.max_clients
                else None
            )
            if refused is None:
                self._clients.append(client)
                self._served += 1
        if refused is not None:
            conn.close()
            self._emit(ClientEvent("refused", peer, reason=refused))
            return
        self._emit(ClientEvent("connect", peer))
        client.thread.start()
        self._has_client.set()

    def _client_loop(self, client: _Client) -> None:
        reason = client.run()
        with self._lock:
            self._clients.remove(client)
            done = not self._clients and self._source_ended
        if reason == "end of the source":
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_WR)  # an orderly end after the last frame
        client.sock.close()
        self._emit(ClientEvent("disconnect", client.peer, client.sent, client.dropped, reason))
        if done:
            self._done.set()

    def _capture_loop(self) -> None:
        pacer = Pacer(self.fps) if self.realtime else None
        try:
            if self.wait_for_client:
                while not self._has_client.wait(_POLL_S):
                    if self._stop.is_set():
                        return
            for n, item in enumerate(self.frames):
                if self._stop.is_set():
                    break
                if pacer is not None and not pacer.wait(self._stop):
                    break
                self._publish(n, item)
        except Exception as exc:  # a source that fails mid-way: report it, end cleanly
            with self._lock:
                self._error = f"the source failed: {exc}"
        finally:
            if isinstance(self.frames, Generator):
                self.frames.close()  # runs its clean-up (closes a file) in the thread reading it
            with self._lock:  # the accept thread sees this and stops listening
                self._source_ended = True
                clients = list(self._clients)
            for c in clients:
                with c.cond:
                    c.finishing = True
                    c.cond.notify()
            if not clients:
                self._done.set()

    def _publish(self, n: int, item: object) -> None:
        if isinstance(item, np.ndarray):
            image, index, t = item, n, None
        else:
            image = getattr(item, "image", None)
            index = getattr(item, "index", n)
            t = getattr(item, "capture_time_s", None)
        if t is None:
            t = time.time()
        if image is None:
            with self._lock:
                self._captured += 1
                self._skipped += 1
            return
        jpeg = encode_jpeg(image, self.jpeg_quality)
        h, w = image.shape[:2]
        packet = encode_frame(jpeg, t, int(index), w, h)
        with self._lock:
            self._captured += 1
            self._bytes += len(jpeg)
            clients = list(self._clients)
        for c in clients:
            c.push(packet)
