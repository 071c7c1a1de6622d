"""The TCP JPEG stream's wire protocol: its header, the JPEG inside it, and a pacer. The sender is
:class:`lapsight.sources.stream.StreamServer`, the reader :class:`lapsight.sources.live.LiveSource`.

Every client that connects to the sender receives the frames captured from then on, each one a
fixed 28-byte header followed by the JPEG bytes::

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
resynchronises by connecting again (docs/stream.md).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.errors import SourceError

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


def jpeg_problem(
    jpeg: bytes | bytearray, width: int | None = None, height: int | None = None
) -> str | None:
    """What is wrong with ``jpeg`` before it is decoded (None: nothing seen): no start- or
    end-of-image marker, no valid frame header, another size than ``width`` x ``height``, or
    (without a size to expect) over :data:`MAX_DECODE_PIXELS`."""
    if jpeg[:2] != _SOI:
        return "not a JPEG (no start-of-image marker)"
    if _EOI not in jpeg[-64:]:
        return "truncated JPEG (no end-of-image marker)"
    declared = jpeg_size(jpeg)
    if declared is None or 0 in declared:
        return "corrupt JPEG (no valid frame header)"
    w, h = declared
    if width is not None and height is not None and (w, h) != (width, height):
        return f"the JPEG is {w}x{h} but its header says {width}x{height}"
    if w * h > MAX_DECODE_PIXELS:
        return f"the JPEG is {w}x{h}, over the limit of {MAX_DECODE_PIXELS} pixels"
    return None


def decode_jpeg(
    jpeg: bytes | bytearray, width: int | None = None, height: int | None = None
) -> tuple[np.ndarray | None, str | None]:
    """``(image, None)`` with the BGR uint8 (H, W, 3) image of ``jpeg``, or ``(None, reason)``
    for bytes that are not a JPEG, a truncated one (no end-of-image marker; libjpeg would fill
    the rest with grey), one that cannot be decoded (corrupt data), or one whose size is not
    the header's. Decoded by libjpeg-turbo as a Motion-JPEG file's frames are
    (:func:`lapsight.sources.jpeg.decode_full`), else OpenCV.

    The size the JPEG declares is checked before it is decoded, so a small frame that claims a
    huge image (a decompression bomb: 2 KB that would make 5 GB) costs nothing; without a
    size to expect, images over :data:`MAX_DECODE_PIXELS` are refused the same way."""
    why = jpeg_problem(jpeg, width, height)
    if why is not None:
        return None, why
    from lapsight.sources import jpeg as _jpeg

    try:  # libjpeg-turbo as a file's frames are decoded (docs/decoding.md), else OpenCV
        image = _jpeg.decode_full(bytes(jpeg))
    except _jpeg.JpegError as exc:
        return None, str(exc)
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
