"""JPEG frames decoded only where the tracker looks.

A :class:`RegionImage` is one frame's full-size BGR buffer of which only some regions are
decoded: :meth:`RegionImage.need` decodes a region on demand (grown to the JPEG's iMCU bounds,
with an iMCU of margin so that the upsampling sees the neighbours it sees in a whole decode:
the pixels are exactly the whole decode's) and remembers, per iMCU tile, what is decoded, so a
region asked for twice is decoded once. :meth:`RegionImage.full` decodes the rest.

The chroma is replicated, as FFmpeg's MJPEG decoder (OpenCV's VideoCapture of a file) does,
not interpolated: docs/decoding.md.

The decoder is libjpeg-turbo through ``lapsight.sources._libjpeg`` (hand-written,
``_jpeg_build.py``: no maintained binding decodes a cropped region). It releases the GIL, so a
decoding thread runs beside the tracker on another core. Without the extension, and for a
progressive or arithmetic-coded JPEG (their rows cannot be skipped cheaply), the whole frame is
decoded at once with OpenCV (a note says so, once per source): never a wrong frame.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

try:  # built at install time (setup.py); missing: whole frames through OpenCV
    from lapsight.sources._libjpeg import ffi as _ffi  # type: ignore[import-not-found]
    from lapsight.sources._libjpeg import lib as _lib  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - the build is part of every install here
    _ffi = _lib = None

__all__ = [
    "JpegError",
    "JpegInfo",
    "RegionDecoder",
    "RegionImage",
    "available",
    "decode_full",
    "jpeg_info",
]

_MSG = 200  # bytes for libjpeg's message

Box = tuple[int, int, int, int]  # (x0, y0, x1, y1), end-exclusive


class JpegError(ValueError):
    """A JPEG libjpeg cannot read (the message is libjpeg's), or one that decodes with
    corrupt data."""


def available() -> bool:
    """True when the cropped decoder is built (``setup.py``)."""
    return _lib is not None


@dataclass(frozen=True, slots=True)
class JpegInfo:
    """What a JPEG's header says: its size (px), whether it is progressive or arithmetic-coded
    (then it is decoded whole), its components and its iMCU's size (px: 16 x 16 for 4:2:0
    chroma, 8 x 8 without subsampling)."""

    width: int
    height: int
    progressive: bool
    arithmetic: bool
    components: int
    mcu_w: int
    mcu_h: int

    @property
    def croppable(self) -> bool:
        """Whether a region of it can be decoded alone (baseline Huffman, colour)."""
        return not (self.progressive or self.arithmetic) and self.components == 3


def jpeg_info(jpeg: bytes) -> JpegInfo:
    """The header of ``jpeg`` (JpegError if libjpeg cannot read it)."""
    if _lib is None:
        raise JpegError("the cropped JPEG decoder is not built (reinstall lapsight)")
    info = _ffi.new("int[8]")
    msg = _ffi.new("char[]", _MSG)
    if _lib.lj_header(jpeg, len(jpeg), info, msg, _MSG) != 0:
        raise JpegError(_ffi.string(msg).decode(errors="replace"))
    return JpegInfo(
        info[0], info[1], bool(info[2]), bool(info[3]), info[4], max(info[5], 8), max(info[6], 8)
    )


def _decode(jpeg: bytes, out: np.ndarray, x0: int, x1: int, rows: Sequence[int], ptr=None) -> None:
    """libjpeg's decode of columns [x0, x1) of the row ranges ``rows`` (flat, ascending pairs)
    into ``out`` (H, W, 3) uint8, C-contiguous; JpegError on an error or corrupt data."""
    msg = _ffi.new("char[]", _MSG)
    warnings = _ffi.new("int *")
    if ptr is None:
        ptr = _ffi.cast("unsigned char *", _ffi.from_buffer(out))
    ret = _lib.lj_decode(
        jpeg, len(jpeg), ptr, out.strides[0], x0, x1, rows, len(rows) // 2, warnings, msg, _MSG
    )
    if ret < 0:
        raise JpegError(f"corrupt JPEG ({_ffi.string(msg).decode(errors='replace')})")
    if warnings[0]:
        raise JpegError("corrupt JPEG (libjpeg met corrupt data in it)")


def decode_full(jpeg: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """The whole of ``jpeg`` as BGR uint8 (H, W, 3), into ``out`` when given (of its size);
    through libjpeg-turbo when the extension is built, else OpenCV. JpegError if it is not a
    JPEG both can read whole."""
    if _lib is None:
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise JpegError("corrupt JPEG (OpenCV cannot decode it)")
        if out is not None:
            out[...] = img
            return out
        return img
    info = jpeg_info(jpeg)
    if out is None:
        out = np.empty((info.height, info.width, 3), np.uint8)
    elif out.shape != (info.height, info.width, 3):
        raise JpegError(
            f"the JPEG is {info.width}x{info.height}, not {out.shape[1]}x{out.shape[0]}"
        )
    _decode(jpeg, out, 0, info.width, [0, info.height])
    return out


class RegionImage:
    """One JPEG frame, decoded where asked: :attr:`image` is the full-size BGR buffer, exact in
    every region :meth:`need` was called for, stale elsewhere (the pixels of an earlier frame).

    Made by :class:`RegionDecoder`; a frame that cannot be cropped (see the module) comes
    decoded whole. Not for two threads at once: the decoding thread calls :meth:`need` before
    it hands the frame over, the consumer after."""

    __slots__ = ("_cover", "_scratch", "decoded_px", "decodes", "image", "info", "jpeg")

    def __init__(
        self,
        jpeg: bytes,
        image: np.ndarray,
        info: JpegInfo | None,
        scratch: Callable[[], tuple[np.ndarray, object]] | None = None,
    ) -> None:
        self.jpeg = jpeg
        self.image = image
        self.info = info
        self._scratch = scratch
        H, W = image.shape[:2]
        #: Which iMCU tiles are decoded; None: the whole frame is.
        self._cover: np.ndarray | None = None
        if info is not None:
            self._cover = np.zeros((-(-H // info.mcu_h), -(-W // info.mcu_w)), bool)
        self.decodes = 0  # libjpeg passes over this frame
        self.decoded_px = 0  # pixels decoded (margins included)

    @property
    def whole(self) -> bool:
        """True once every pixel is decoded."""
        return self._cover is None

    def need(self, x0: int, y0: int, x1: int, y1: int) -> None:
        """Make the region (x0, y0, x1, y1), end-exclusive, exact (JpegError: corrupt data)."""
        self.need_all(((x0, y0, x1, y1),))

    def need_all(self, boxes: Sequence[Box]) -> None:
        """Make every region of ``boxes`` exact, in one pass of the decoder: the columns of all
        the missing tiles, their rows only."""
        cover = self._cover
        if cover is None:
            return
        info = self.info
        assert info is not None
        mw, mh = info.mcu_w, info.mcu_h
        th, tw = cover.shape
        tiles = []
        for x0, y0, x1, y1 in boxes:
            tx0, ty0 = max(x0, 0) // mw, max(y0, 0) // mh
            tx1, ty1 = min(-(-x1 // mw), tw), min(-(-y1 // mh), th)
            if tx1 > tx0 and ty1 > ty0 and not cover[ty0:ty1, tx0:tx1].all():
                tiles.append((tx0, ty0, tx1, ty1))
        if not tiles:  # all decoded already (the tracker's reads after the decoding thread's)
            return
        want = np.zeros_like(cover)
        for tx0, ty0, tx1, ty1 in tiles:
            want[ty0:ty1, tx0:tx1] = True
        if not cover.any() and want.all():  # the whole frame, nothing decoded yet: directly
            H, W = self.image.shape[:2]
            _decode(self.jpeg, self.image, 0, W, [0, H])
            self.decodes += 1
            self.decoded_px += W * H
            self._cover = None
            return
        want &= ~cover
        if not want.any():
            return
        rows_any = want.any(axis=1)
        cols = np.flatnonzero(want.any(axis=0))
        tx0, tx1 = int(cols[0]), int(cols[-1]) + 1
        # The row ranges of the missing tiles, each grown by a tile (the upsampling's
        # neighbours), merged where they touch.
        ranges: list[int] = []
        ty = np.flatnonzero(rows_any)
        start = prev = int(ty[0])
        for t in ty[1:].tolist() + [None]:
            if t is not None and t <= prev + 3:  # a gap of up to two tiles: one range
                prev = t
                continue
            r0, r1 = max(start - 1, 0) * mh, min(prev + 2, th) * mh
            if ranges and r0 <= ranges[-1]:
                ranges[-1] = r1
            else:
                ranges += [r0, r1]
            if t is not None:
                start = prev = t
        H, W = self.image.shape[:2]
        ranges = [min(r, H) for r in ranges]
        c0, c1 = max(tx0 - 1, 0) * mw, min((tx1 + 1) * mw, W)
        # Into a scratch image first: the margin's tiles are not exact (their neighbours were
        # not decoded) and must not overwrite exact ones; the rest is copied over.
        assert self._scratch is not None
        scratch, ptr = self._scratch()
        _decode(self.jpeg, scratch, c0, c1, ranges, ptr)
        self.decodes += 1
        self.decoded_px += (c1 - c0) * sum(
            b - a for a, b in zip(ranges[::2], ranges[1::2], strict=True)
        )
        lo_c, hi_c = c0 // mw + (c0 > 0), -(-c1 // mw) - (c1 < W)
        xa, xb = lo_c * mw, min(hi_c * mw, W)
        for a, b in zip(ranges[::2], ranges[1::2], strict=True):
            lo, hi = a // mh + (a > 0), -(-b // mh) - (b < H)
            ya, yb = lo * mh, min(hi * mh, H)
            self.image[ya:yb, xa:xb] = scratch[ya:yb, xa:xb]
            cover[lo:hi, lo_c:hi_c] = True
        if cover.all():
            self._cover = None

    def full(self) -> np.ndarray:
        """The whole frame decoded (the overlay, the dashboard's view, a pose from the pad)."""
        if self._cover is not None:
            H, W = self.image.shape[:2]
            self.need(0, 0, W, H)
        return self.image

    def covered(self, x0: int, y0: int, x1: int, y1: int) -> bool:
        """Whether the region is exact already (no decode)."""
        cover = self._cover
        if cover is None:
            return True
        info = self.info
        assert info is not None
        tx0, ty0 = max(x0, 0) // info.mcu_w, max(y0, 0) // info.mcu_h
        tx1, ty1 = -(-x1 // info.mcu_w), -(-y1 // info.mcu_h)
        return bool(cover[ty0:ty1, tx0:tx1].all())


class RegionDecoder:
    """Makes :class:`RegionImage` frames of one source's JPEGs, in a pool of up to ``buffers``
    full-size images, each used again once no frame refers to it (a frame kept is never
    written over). ``note(message)`` is told once when the source's frames are decoded whole
    instead (no extension, a progressive or arithmetic-coded JPEG)."""

    def __init__(self, buffers: int = 8, note: Callable[[str], None] | None = None) -> None:
        self.buffers = max(int(buffers), 2)
        self.note = note
        self._ring: list[np.ndarray] = []
        self._next = 0
        self._shape: tuple[int, int] | None = None
        self._noted = False
        self._lock = threading.Lock()
        self._local = threading.local()  # each thread's scratch image

    def _scratch_image(self) -> tuple[np.ndarray, object]:
        shape = self._shape
        assert shape is not None
        got = getattr(self._local, "scratch", None)
        if got is None or got[0].shape[:2] != (shape[1], shape[0]):
            img = np.zeros((shape[1], shape[0], 3), np.uint8)
            got = (img, _ffi.cast("unsigned char *", _ffi.from_buffer(img)))
            self._local.scratch = got
        return got

    def _buffer(self, w: int, h: int) -> np.ndarray:
        """A full-size image nobody holds: one of the pool's that only the pool refers to (a
        frame dropped by its consumer gives its image back), else a new one. Hand-written: no
        library keeps a pool of numpy buffers by their use; CPython's reference count says
        when one is free (the pool's list, the loop's name and getrefcount's argument)."""
        with self._lock:
            if self._shape != (w, h):
                self._ring, self._next, self._shape = [], 0, (w, h)
            n = len(self._ring)
            for k in range(n):
                img = self._ring[(self._next + k) % n]
                if sys.getrefcount(img) <= 3:
                    self._next = (self._next + k + 1) % n
                    return img
            img = np.zeros((h, w, 3), np.uint8)
            if n < self.buffers:  # kept for later frames; beyond the pool's size, one-off
                self._ring.append(img)
            return img

    def _whole(self, why: str) -> None:
        if not self._noted and self.note is not None:
            self.note(f"{why}: its frames are decoded whole (correct, only slower)")
        self._noted = True

    def open(self, jpeg: bytes, expected: tuple[int, int] | None = None) -> RegionImage:
        """The frame of ``jpeg``, nothing decoded yet (or all, when it cannot be cropped);
        JpegError if it is not a JPEG that can be read, or not of the ``expected`` (w, h)."""
        if _lib is None:
            self._whole("the cropped JPEG decoder is not built")
            img = decode_full(jpeg)
            return RegionImage(jpeg, img, None)
        info = jpeg_info(jpeg)
        if expected is not None and (info.width, info.height) != tuple(expected):
            raise JpegError(
                f"the JPEG is {info.width}x{info.height}, not {expected[0]}x{expected[1]}"
            )
        img = self._buffer(info.width, info.height)
        if not info.croppable:
            kind = "progressive" if info.progressive else "arithmetic-coded"
            if info.components != 3:
                kind = f"{info.components}-component"
            self._whole(f"the source's JPEGs are {kind}")
            out = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            if out is None or out.shape != img.shape:
                raise JpegError("corrupt JPEG (OpenCV cannot decode it)")
            img[...] = out
            return RegionImage(jpeg, img, None)
        return RegionImage(jpeg, img, info, self._scratch_image)
