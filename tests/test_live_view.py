"""The dashboard's view of the live station: drawn when the dashboard asks for it, never in the
processing loop, from a stream's JPEG decoded again at a reduced scale (libjpeg's DCT-domain
1/2 for a 1920-wide frame and the 960-wide view), with the tracking where it is on the frame."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

import lapsight.live.station as station_mod
from lapsight.camera import camera_from_config
from lapsight.live.station import VIEW_WIDTH, Station, StationConfig
from lapsight.processing import FrameProcessor
from lapsight.rig import Rig, load_rig
from lapsight.sinks.overlay import draw
from lapsight.sources.live import LiveSource
from lapsight.sources.stream import StreamServer
from lapsight.sources.video import FrameSource
from tests.helpers import HANG_GUARD_S, wait_for

SCALE = 4  # the 480x270 test clip, resampled to 1920x1080
FRAMES = 20


def _frames(session: Path, n: int) -> list[np.ndarray]:
    with FrameSource(session / "video.avi") as src:
        images = [fr.image for fr in src if fr.image is not None][:n]
    return [
        cv2.resize(im, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_LINEAR) for im in images
    ]


def _scaled_rig(rig: Rig, width: int, height: int) -> Rig:
    cam = camera_from_config(rig.camera).scaled(width, height)
    K = tuple(tuple(float(v) for v in row) for row in cam.K)
    camera = dataclasses.replace(rig.camera, width=width, height=height, K=K)
    return dataclasses.replace(rig, camera=camera)


@pytest.fixture
def hd(rendered) -> tuple[list[np.ndarray], Rig]:
    rig = load_rig(rendered / "rig.toml")
    return _frames(rendered, FRAMES), _scaled_rig(
        rig, rig.camera.width * SCALE, rig.camera.height * SCALE
    )


def test_the_view_is_drawn_when_asked_at_half_scale_and_never_in_the_loop(
    hd, tmp_path, monkeypatch
):
    frames, rig = hd
    drawn: list[tuple[tuple[int, ...], float]] = []

    def counting_draw(image, *args, **kwargs):
        drawn.append((image.shape, kwargs.get("pixel_scale", 1.0)))
        return draw(image, *args, **kwargs)

    monkeypatch.setattr(station_mod, "draw", counting_draw)
    go = threading.Event()  # the frames wait for the station (its source set to decode in part)

    def paced():
        assert go.wait(HANG_GUARD_S)
        yield from frames

    server = StreamServer(paced(), port=0, fps=25.0, wait_for_client=True).start()
    source = LiveSource(f"tcp://127.0.0.1:{server.port}", idle_timeout_s=None, queue_s=3600.0)
    cfg = StationConfig(sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite")
    station = Station(source, rig, cfg).start()
    go.set()
    try:
        # Until the last frame is processed (on a busy machine the sender or the reader may
        # have dropped some before it; never the last, which each keeps as the newest).
        try:
            wait_for(lambda: station.snapshot().get("frame") == FRAMES - 1)
        except AssertionError:
            pytest.fail(f"frame {FRAMES - 1} never processed: {source.stats()}; the station "
                        f"said {list(station.messages)[-5:]}")  # fmt: skip
        assert drawn == []  # nobody watched: nothing drawn, nothing decoded whole
        got = station.view_jpeg()
        assert got is not None
        view = cv2.imdecode(np.frombuffer(got[1], np.uint8), cv2.IMREAD_COLOR)
        # Decoded at half size in the DCT domain: 960 px wide, no resize needed.
        assert view.shape == (1080 // 2, VIEW_WIDTH, 3)
        assert drawn == [((540, 960, 3), 0.5)]
        assert station.view_jpeg() == got and len(drawn) == 1  # once per frame, however many ask
        # The picture is the last frame's (the overlay's lines and text aside).
        shown = frames[FRAMES - 1]
        last = cv2.resize(shown, (VIEW_WIDTH, 540), interpolation=cv2.INTER_AREA)
        diff = np.abs(view.astype(np.int16) - last.astype(np.int16)).max(axis=2)
        assert np.median(diff) <= 4, np.median(diff)
    finally:
        station.stop()
        server.close()


def test_drawing_on_a_half_size_frame_puts_the_tracking_where_the_full_size_drawing_does(hd):
    frames, rig = hd
    proc = FrameProcessor.from_rig(rig, frames[0])
    result = None
    for i, im in enumerate(frames[:5]):
        result = proc.step(im, i / 25.0)
    assert result is not None
    obs, tips = result.observations, result.tips
    assert any(o.status == "detected" for o in obs)
    full = frames[4]
    half = cv2.resize(full, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    px = proc.tip_pixels(tips)
    a = cv2.resize(draw(full, obs, 4, 0.16, tips, px), None, fx=0.5, fy=0.5,
                   interpolation=cv2.INTER_AREA)  # fmt: skip
    b = draw(half, obs, 4, 0.16, tips, px, pixel_scale=0.5)

    def marks(img: np.ndarray) -> np.ndarray:  # where the overlay changed the frame
        return np.abs(img.astype(np.int16) - half.astype(np.int16)).max(axis=2) > 40

    ma, mb = marks(a), marks(b)
    # Every band corner and every tip marker at the same place in both: at half the frame's
    # pixel (within a pixel), drawn on the half-size frame as on the full-size one.
    points = [c * 0.5 for o in obs if o.status == "detected" for c in o.corners_px]
    points += [p * 0.5 for p in px if np.isfinite(p).all()]
    assert len(points) >= 4
    for m in (ma, mb):
        for x, y in points:
            xi, yi = round(float(x)), round(float(y))
            assert m[yi - 1 : yi + 2, xi - 1 : xi + 2].all(), (x, y)
    # And no more ink on the half-size drawing than on the full-size one (the same marks).
    assert 0.6 * ma.sum() <= mb.sum() <= 1.4 * ma.sum(), (ma.sum(), mb.sum())
