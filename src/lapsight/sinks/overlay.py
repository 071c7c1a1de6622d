"""The overlay video: each frame with the bands' corners, the search windows, the status, and
each instrument's 3D tip (a marker at its projected pixel, its box-frame x, y, z beside it),
written through PyAV in a codec that browsers and slide software play.

The extension picks the codec (:data:`FORMATS`): ``.mp4`` H.264 (yuv420p, the index at the
front: ``+faststart``), ``.webm`` VP9, ``.avi`` Motion-JPEG. docs/formats.md says which plays
where.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Protocol

import cv2
import numpy as np

from lapsight.errors import OutputError
from lapsight.tracking.tracker import DETECTED, PREDICTED, MarkerObservation

#: BGR colours: detected green, predicted orange, search window grey (workspace: dark cyan).
COLORS = {DETECTED: (60, 220, 60), PREDICTED: (0, 160, 255)}
ROI_COLOR = (180, 180, 180)
WORKSPACE_COLOR = (140, 140, 0)
#: The tip marker's BGR colour by the tip's 3D status: yellow measured, orange predicted (neither
#: is a hue of the pink pad, the grey shafts or the bands' green).
TIP_COLORS = {DETECTED: (0, 255, 255), PREDICTED: (0, 160, 255)}
#: Label text (light) and its outline and the marker's ring (dark).
TEXT_COLOR = (255, 255, 255)
HALO_COLOR = (0, 0, 0)
#: The tip marker's radius and the label's font scale at 960 px wide (they grow with the image).
TIP_RADIUS_PX = 5
FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.45


class _Tip(Protocol):
    """What the overlay reads of a tip (:class:`lapsight.pose.estimators.TipEstimate`)."""

    @property
    def instrument(self) -> str: ...
    @property
    def status(self) -> str: ...
    @property
    def tip_mm(self) -> np.ndarray: ...


def _text(out: np.ndarray, text: str, org: tuple[int, int], color, scale: int) -> None:
    """``text`` legible on any background: a dark outline, then the text over it."""
    size = FONT_SCALE * scale
    cv2.putText(out, text, org, FONT, size, HALO_COLOR, scale + 3, cv2.LINE_AA)
    cv2.putText(out, text, org, FONT, size, color, scale, cv2.LINE_AA)


def _tip_label(
    out: np.ndarray,
    name: str,
    xyz: np.ndarray,
    at: tuple[int, int, int, int],
    color,
    scale: int,
) -> None:
    """Two lines beside the tip: the instrument in the marker's colour, then its x, y, z (mm, box
    frame), light text with a dark outline on a box that darkens what is under it to a quarter
    (in place: a view of ``out``, no copy). ``at``: the tip's pixel (u, v) and the box's side
    of it (sx, sy): -1 left or above, +1 right or below, 0 centred; kept inside the image."""
    lines = (name, f"x {xyz[0]:.1f}  y {xyz[1]:.1f}  z {xyz[2]:.1f} mm")
    size = FONT_SCALE * scale
    (w0, h0), base = cv2.getTextSize(lines[0], FONT, size, scale + 3)
    (w1, _), _ = cv2.getTextSize(lines[1], FONT, size, scale + 3)
    pad, gap = 3 * scale, (TIP_RADIUS_PX + 4) * scale
    bw, line_h = max(w0, w1) + 3 * pad, h0 + base + pad
    bh = 2 * line_h + pad
    H, W = out.shape[:2]
    u, v, sx, sy = at
    x0 = u + gap if sx > 0 else u - gap - bw
    y0 = v - bh // 2 if sy == 0 else (v + gap // 2 if sy > 0 else v - gap // 2 - bh)
    x0 = min(max(x0, 0), max(W - bw, 0))
    y0 = min(max(y0, 0), max(H - bh, 0))
    box = out[y0 : y0 + bh, x0 : x0 + bw]
    np.right_shift(box, 2, out=box)  # a semi-opaque dark box: the background at a quarter
    _text(out, lines[0], (x0 + pad, y0 + pad + h0), color, scale)
    _text(out, lines[1], (x0 + pad, y0 + pad + line_h + h0), TEXT_COLOR, scale)


def draw(
    image: np.ndarray,
    observations: Sequence[MarkerObservation],
    frame: int,
    time_s: float,
    tips: Sequence[_Tip] = (),
    tips_px: np.ndarray | None = None,
    pixel_scale: float = 1.0,
) -> np.ndarray:
    """A copy of ``image`` (BGR uint8) with the tracking drawn on it: each band's search window,
    corners and name, and for each of ``tips`` with a pixel in ``tips_px`` ((N, 2) float64 raw
    pixels in ``tips``' order, NaN for none: :meth:`lapsight.processing.FrameProcessor.tip_pixels`)
    a marker there and its x, y, z (mm, box frame) beside it. The markers are drawn last, so no
    label hides a tip. ``pixel_scale``: the image is the frame scaled by it (a JPEG decoded at
    half size: 0.5); the observations' and tips' pixels are the frame's."""
    out = image.copy()
    scale = max(1, image.shape[1] // 960)
    k = float(pixel_scale)
    for ob in observations:
        x0, y0, x1, y1 = (round(v * k) for v in ob.roi) if k != 1.0 else ob.roi
        if x1 > x0:
            color = ROI_COLOR if ob.search == "roi" else WORKSPACE_COLOR
            cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), color, scale)
        c = ob.corners_px * k if k != 1.0 else ob.corners_px
        if ob.status in COLORS and np.isfinite(c).all():
            col = COLORS[ob.status]
            pts = np.round(c * 16).astype(np.int32)
            cv2.polylines(out, [pts], True, col, scale, cv2.LINE_AA, shift=4)
            for p in c:
                cv2.circle(out, (round(p[0]), round(p[1])), 2 * scale, col, -1, cv2.LINE_AA)
            label = ob.instrument + (" crossing" if ob.crossing else "")
            _text(out, label, (int(c[0, 0]) + 6, int(c[0, 1]) - 6), col, scale)
    shown = []
    if tips_px is not None and len(tips):
        H, W = out.shape[:2]
        uv = np.asarray(tips_px, np.float64).reshape(len(tips), 2) * k
        u, v = uv[:, 0], uv[:, 1]
        inside = (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)  # NaN: False
        px = np.rint(np.where(inside[:, None], uv, 0.0)).astype(np.int64)
        shown = [
            (tip, int(px[k, 0]), int(px[k, 1]), TIP_COLORS[tip.status])
            for k, tip in enumerate(tips)
            if inside[k] and tip.status in TIP_COLORS
        ]
    if shown:
        # Each label away from the other tips (sideways), and on the side the tip points to
        # from its band (up or down): off both shafts when the tips face each other.
        bands = {ob.instrument: ob.corners_px * k for ob in observations}
        ref = np.mean([t[1] for t in shown]) if len(shown) > 1 else 0.5 * out.shape[1]
        for i, (tip, ui, vi, col) in enumerate(shown):
            sx = 1 if ui > ref or (ui == ref and i % 2) else -1
            band = bands.get(tip.instrument)
            ok = band is not None and bool(np.isfinite(band).all())
            dv = vi - float(band[:, 1].mean()) if band is not None and ok else 0.0
            sy = 0 if abs(dv) < 1.0 else (1 if dv > 0 else -1)
            _tip_label(out, tip.instrument, tip.tip_mm, (ui, vi, sx, sy), col, scale)
    r = TIP_RADIUS_PX * scale
    for _tip, ui, vi, col in shown:
        cv2.circle(out, (ui, vi), r + 2 * scale, HALO_COLOR, -1, cv2.LINE_AA)
        cv2.circle(out, (ui, vi), r, col, -1, cv2.LINE_AA)
    text = f"frame {frame}  t={time_s:.2f}s  " + "  ".join(
        f"{ob.instrument}: {ob.status}" for ob in observations
    )
    cv2.rectangle(out, (0, 0), (out.shape[1], 22 * scale), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 16 * scale), FONT, 0.5 * scale, TEXT_COLOR, scale, cv2.LINE_AA)
    return out


@dataclass(frozen=True, slots=True)
class VideoFormat:
    """How an overlay of one extension is written: ``container`` the FFmpeg muxer, ``encoders``
    tried in order (the first that this PyAV build has is used), ``pix_fmt`` the encoded pixel
    format, ``options`` each encoder's settings, ``container_options`` the muxer's."""

    container: str
    encoders: tuple[str, ...]
    pix_fmt: str
    options: dict[str, dict[str, str]]
    container_options: dict[str, str]


# Fast enough for the tracking loop, at a quality where the labels stay sharp: a 1080p frame
# (conversion and encoding) took a median 16 ms on two shared cores, OpenCV's MPEG-4 Part 2
# writer that this replaces 14 ms.
_H264 = {"preset": "veryfast", "crf": "23"}
# libvpx's default "good" deadline is several times slower than x264; realtime with constant
# quality (crf, bit rate 0) is comparable.
_VP9 = {"deadline": "realtime", "cpu-used": "8", "row-mt": "1", "crf": "32", "b": "0"}
# ffmpeg's `-q:v 3` (fixed quantiser 3 of 2-31, in lambda units: FF_QP2LAMBDA = 118).
_MJPEG = {"flags": "+qscale", "global_quality": str(3 * 118)}

#: The overlay's formats by extension. PyAV's wheels ship libx264 and libvpx; a build without an
#: H.264 encoder writes VP9 into the .mp4 (Chromium, Chrome, Edge and Firefox play VP9 in MP4).
FORMATS = {
    ".mp4": VideoFormat(
        "mp4",
        ("libx264", "libopenh264", "h264_videotoolbox", "h264_mf", "libvpx-vp9"),
        "yuv420p",
        {"libx264": _H264, "libvpx-vp9": _VP9},
        # The index (moov) at the front: a browser plays the file before it has all of it.
        {"movflags": "+faststart"},
    ),
    ".webm": VideoFormat("webm", ("libvpx-vp9",), "yuv420p", {"libvpx-vp9": _VP9}, {}),
    ".avi": VideoFormat("avi", ("mjpeg",), "yuvj420p", {"mjpeg": _MJPEG}, {}),
}
#: What each encoder writes, as a reader of the file names its codec.
CODEC_NAMES = {
    "libx264": "h264",
    "libopenh264": "h264",
    "h264_videotoolbox": "h264",
    "h264_mf": "h264",
    "libvpx-vp9": "vp9",
    "mjpeg": "mjpeg",
}


@functools.cache
def _has_encoder(name: str) -> bool:
    import av  # PyAV (FFmpeg) only once a video is written: a run without --overlay needs none

    try:
        av.Codec(name, "w")
    except (ValueError, av.FFmpegError):  # av.codec.codec.UnknownCodecError is a ValueError
        return False
    return True


def overlay_encoder(path: str | Path) -> str:
    """The encoder an overlay at ``path`` is written with (by its extension, :data:`FORMATS`);
    OutputError for an extension that has none, or none in this PyAV build."""
    path = Path(path)
    ext = path.suffix.lower()
    fmt = FORMATS.get(ext)
    if fmt is None:
        said = f"{ext!r}" if ext else "no extension"
        raise OutputError(
            f"{path}: an overlay video is .mp4 (H.264), .webm (VP9) or .avi (Motion-JPEG), "
            f"not {said}; give one of those extensions"
        )
    for name in fmt.encoders:
        if _has_encoder(name):
            return name
    import av

    raise OutputError(
        f"{path}: this PyAV build (av {av.__version__}) has none of the encoders "
        f"{', '.join(fmt.encoders)} for {ext}; write .avi (Motion-JPEG) or install the "
        "PyPI wheel of av"
    )


def _rate(fps: float) -> Fraction:
    """The stream's frame rate as FFmpeg wants it: 25.0 -> 25, 29.97002997 -> 30000/1001."""
    if not (math.isfinite(fps) and fps > 0):
        raise OutputError(f"an overlay video needs a positive frame rate, got {fps}")
    return Fraction(fps).limit_denominator(1001)


class OverlayWriter:
    """A video of overlay frames at ``path``, in the format of its extension (:data:`FORMATS`),
    at ``fps`` frames a second, of frames ``size`` (width, height) px, BGR uint8 (OpenCV's).

    yuv420p keeps one colour sample per 2 x 2 pixels, so its width and height must be even: an
    odd width or height is written one pixel smaller (the last column or row is cropped: a view,
    nothing copied). :meth:`close` (or leaving a ``with`` block, by an exception or Ctrl-C
    too) flushes the encoder's delayed frames and writes the file's index: every frame written
    until then plays. A process killed outright leaves an .mp4 without its index (unplayable);
    an .avi is then readable up to the kill."""

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int]) -> None:
        import av
        from av.video.stream import VideoStream

        self.path = Path(path)
        self.encoder = overlay_encoder(self.path)
        #: The codec the file holds, as a reader names it ("h264", "vp9", "mjpeg").
        self.codec = CODEC_NAMES.get(self.encoder, self.encoder)
        fmt = FORMATS[self.path.suffix.lower()]
        rate = _rate(fps)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot create its folder ({exc.strerror})") from exc
        self.size = (int(size[0]), int(size[1]))
        W, H = self.size[0] & ~1, self.size[1] & ~1
        if W < 2 or H < 2:
            raise OutputError(f"{self.path}: a {size[0]}x{size[1]} video cannot be encoded")
        self.frames = 0
        try:
            self._container = av.open(
                str(self.path), "w", format=fmt.container, container_options=fmt.container_options
            )
        except (av.FFmpegError, OSError) as exc:
            raise OutputError(f"{self.path}: cannot write a video there ({exc})") from exc
        try:
            stream = self._container.add_stream(
                self.encoder, rate=rate, options=fmt.options.get(self.encoder, {})
            )
            assert isinstance(stream, VideoStream)  # every encoder of FORMATS is a video one
            self._stream = stream
            self._stream.width, self._stream.height = W, H
            self._stream.pix_fmt = fmt.pix_fmt
            # yuv420p straight from OpenCV into a buffer made once: cv2's BGR -> I420 is
            # BT.601 limited range, as swscale's default (and the stream says so), at a fraction
            # of swscale's cost. Motion-JPEG's full-range yuvj420p is left to PyAV's reformatter.
            self._yuv: np.ndarray | None = None
            if fmt.pix_fmt == "yuv420p":
                self._yuv = np.empty((H * 3 // 2, W), np.uint8)
                cc = self._stream.codec_context
                cc.colorspace = cc.color_primaries = cc.color_trc = 6  # SMPTE 170M (BT.601)
                cc.color_range = 1  # MPEG (limited)
            # The file and the encoder opened now: a path or a setting that fails, fails here.
            self._container.start_encoding()
        except (av.FFmpegError, OSError, ValueError) as exc:
            self._container.close()
            raise OutputError(f"{self.path}: cannot write {self.codec} there ({exc})") from exc
        self._crop = (H, W)
        self._open = True

    def __enter__(self) -> OverlayWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write(self, image: np.ndarray) -> None:
        """Append one frame, BGR uint8 of the writer's ``size``."""
        if image.shape[:2] != (self.size[1], self.size[0]):
            raise ValueError(
                f"{self.path}: a {image.shape[1]}x{image.shape[0]} frame in a "
                f"{self.size[0]}x{self.size[1]} video"
            )
        import av

        H, W = self._crop
        view = image[:H, :W]
        if self._yuv is not None:
            cv2.cvtColor(view, cv2.COLOR_BGR2YUV_I420, dst=self._yuv)
            frame = av.VideoFrame.from_ndarray(self._yuv, format="yuv420p")
        else:
            frame = av.VideoFrame.from_ndarray(view, format="bgr24")
        frame.pts = self.frames
        try:
            self._container.mux(self._stream.encode(frame))
        except av.FFmpegError as exc:
            raise OutputError(f"{self.path}: cannot write frame {self.frames} ({exc})") from exc
        self.frames += 1

    def close(self) -> None:
        """Flush the encoder and write the file's index; a second call does nothing. A video
        that got no frame is removed (MP4 and WebM would not open)."""
        if not self._open:
            return
        import av

        self._open = False
        try:
            self._container.mux(self._stream.encode(None))
        except av.FFmpegError as exc:
            raise OutputError(f"{self.path}: cannot finish the video ({exc})") from exc
        finally:
            self._container.close()
            if self.frames == 0:
                self.path.unlink(missing_ok=True)
