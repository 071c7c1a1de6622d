"""The cropped JPEG decoder (src/lapsight/sources/jpeg.py over libjpeg-turbo) and the Motion-JPEG
file source: a region decoded alone has exactly the whole decode's pixels, `lapsight track` with
--decode roi writes the very trajectory of --decode full, and bad input (progressive JPEGs,
corrupt data, a truncated file) is said and never a wrong frame."""

from __future__ import annotations

import av
import cv2
import numpy as np
import pytest

from lapsight.pipeline import track_video
from lapsight.rig import load_rig
from lapsight.sources import jpeg
from lapsight.sources.jpeg import JpegError, RegionDecoder, decode_full, jpeg_info
from lapsight.sources.video import FrameSource

pytestmark = pytest.mark.skipif(not jpeg.available(), reason="the cropped decoder is not built")


@pytest.fixture(scope="module")
def packets(rendered) -> list[bytes]:
    """The rendered session's JPEGs, as the AVI holds them."""
    with av.open(str(rendered / "video.avi")) as c:
        return [bytes(p) for p in c.demux(c.streams.video[0]) if p.size]


def test_the_header_is_read_without_decoding(packets):
    info = jpeg_info(packets[0])
    assert (info.width, info.height) == (480, 270)
    assert info.croppable and (info.mcu_w, info.mcu_h) == (16, 16)  # 4:2:0 chroma
    with pytest.raises(JpegError):
        jpeg_info(b"\xff\xd8 not a jpeg at all")


def test_a_region_decoded_alone_has_exactly_the_whole_decode_s_pixels(packets):
    rng = np.random.default_rng(0)
    dec = RegionDecoder(buffers=3)
    checked = 0
    for data in packets[::9]:
        whole = decode_full(data)
        H, W = whole.shape[:2]
        im = dec.open(data)
        boxes = []
        for _ in range(int(rng.integers(1, 4))):
            x0, y0 = int(rng.integers(-10, W)), int(rng.integers(-10, H))
            box = (x0, y0, x0 + int(rng.integers(1, 200)), y0 + int(rng.integers(1, 150)))
            boxes.append(box)
            if rng.random() < 0.5:  # some regions asked for on their own, before the others
                im.need(*box)
        im.need_all(boxes)
        for x0, y0, x1, y1 in boxes:
            assert im.covered(x0, y0, x1, y1)
            sl = (slice(max(y0, 0), y1), slice(max(x0, 0), x1))
            assert np.array_equal(im.image[sl], whole[sl]), (x0, y0, x1, y1)
            checked += 1
        assert not im.whole  # a few regions: far from every pixel
        assert np.array_equal(im.full(), whole) and im.whole
    assert checked > 20


def test_a_region_asked_for_again_is_not_decoded_again(packets):
    im = RegionDecoder().open(packets[0])
    im.need(100, 50, 200, 150)
    im.need(110, 60, 190, 140)  # inside what is decoded
    assert im.decodes == 1
    im.need(300, 50, 400, 150)
    assert im.decodes == 2


def test_the_decode_is_within_four_levels_of_ffmpeg_s(rendered, packets):
    # The chroma replicated as FFmpeg's MJPEG decoder does (OpenCV's VideoCapture of a file):
    # the colours the tracker was measured on; only the IDCTs' rounding differs.
    with FrameSource(rendered / "video.avi", decode="opencv") as src:
        ffmpeg = [fr.image for fr, _ in zip(src, range(10), strict=False)]
    worst = max(
        int(np.abs(decode_full(p).astype(int) - f).max())
        for p, f in zip(packets, ffmpeg, strict=False)
    )
    assert worst <= 4


def test_a_progressive_jpeg_is_decoded_whole_with_one_note(packets):
    img = decode_full(packets[0])
    ok, prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    notes: list[str] = []
    dec = RegionDecoder(note=notes.append)
    for _ in range(3):
        im = dec.open(prog.tobytes())
        assert im.whole
        ref = cv2.imdecode(prog, cv2.IMREAD_COLOR)
        assert np.array_equal(im.image, ref)
    assert len(notes) == 1 and "progressive" in notes[0] and "whole" in notes[0]


def test_corrupt_data_is_an_error_never_a_grey_frame(packets):
    data = bytearray(packets[0])
    cut = bytes(data[: len(data) // 3])  # the rest missing: libjpeg would fill it with grey
    im = RegionDecoder().open(cut)
    im.need(0, 0, 32, 32)  # the top is there
    with pytest.raises(JpegError, match="corrupt"):
        im.need(0, 200, 480, 270)
    with pytest.raises(JpegError, match="corrupt"):
        decode_full(cut)


def _copy_avi(src, dst, change=None) -> int:
    """Remux ``src`` into ``dst`` packet by packet, ``change(i, bytes)`` -> the new bytes (None:
    leave the packet out). Returns the packets written."""
    n = 0
    with av.open(str(src)) as a, av.open(str(dst), "w") as b:
        ist = a.streams.video[0]
        ost = b.add_stream_from_template(ist)
        for i, p in enumerate(a.demux(ist)):
            if not p.size:
                continue
            data = bytes(p) if change is None else change(i, bytes(p))
            if data is None:
                continue
            q = av.Packet(data)
            q.pts, q.dts, q.stream = p.pts, p.dts, ost
            b.mux(q)
            n += 1
    return n


def test_roi_decoding_tracks_exactly_as_full_decoding(rendered, tmp_path):
    rig = load_rig(rendered / "rig.toml")
    runs = {}
    for mode in ("full", "roi"):
        out = tmp_path / f"{mode}.csv"
        res = track_video(rendered / "video.avi", rig, out, decode=mode)
        assert res.decode == mode and res.frames == 100
        runs[mode] = (out.read_bytes(), res)
    assert runs["roi"][0] == runs["full"][0]  # byte for byte
    roi = runs["roi"][1]
    # Far less than every pixel: the two windows, grown, and the first frames' searches.
    assert 0 < roi.decoded_px < 0.8 * 480 * 270 * roi.frames


def test_a_corrupt_frame_in_the_file_is_skipped_with_its_reason(rendered, tmp_path):
    bad = tmp_path / "bad.avi"

    def damage(i, data):
        if i == 40:  # garbage in the middle of the entropy-coded data
            mid = len(data) // 2
            return data[:mid] + bytes(range(256)) * 8 + data[mid + 2048 :]
        return data

    _copy_avi(rendered / "video.avi", bad, damage)
    said: list[str] = []
    for mode in ("full", "roi"):
        rig = load_rig(rendered / "rig.toml")
        res = track_video(bad, rig, tmp_path / "t.csv", warn=said.append, decode=mode)
        assert res.frames == 100
        assert any("frame 40" in m and "corrupt" in m for m in res.problems), res.problems
        assert res.frames_written == 99


def test_a_truncated_file_keeps_the_frames_before_its_end(rendered, tmp_path):
    data = (rendered / "video.avi").read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    frames = list(FrameSource(cut, decode="full"))
    good = [f for f in frames if f.image is not None]
    assert 30 < len(good) < 70
    assert frames[-1].image is None and "ends at frame" in (frames[-1].error or "")


def test_sources_that_are_not_motion_jpeg_read_through_opencv(rendered, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    with FrameSource(rendered / "video.avi") as src:
        for fr in list(src)[:3]:
            cv2.imwrite(str(folder / f"{fr.index:03d}.png"), fr.image)
    with FrameSource(folder, decode="roi") as src:
        assert src.decode == "opencv"
        assert [f.region for f in src] == [None, None, None]
    with FrameSource(rendered / "video.avi", decode="roi") as src:
        assert src.decode == "roi"
        first = next(iter(src))
        assert first.region is not None and not first.region.whole
    with pytest.raises(ValueError, match="decode"):
        FrameSource(rendered / "video.avi", decode="fast")


def test_a_frame_kept_is_never_written_over(packets):
    # A consumer that holds a frame while newer ones are decoded (a live station busy with
    # one while the stream goes on) keeps its pixels: a pool buffer is reused only when free.
    dec = RegionDecoder(buffers=3)
    kept = dec.open(packets[0])
    kept.full()
    before = kept.image.copy()
    for data in packets[1:20]:
        im = dec.open(data)
        im.full()
        assert im.image is not kept.image
    assert np.array_equal(kept.image, before)
    assert len(dec._ring) <= 3
