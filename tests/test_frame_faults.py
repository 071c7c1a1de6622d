"""The live station fed a faulty camera stream (issue 7, point 2: the TCP stream, frames and rig
files), end to end: a raw loopback sender plays good frames of the rendered session and, between
them, each fault in turn, while the station records a session. The source-level tests of the
same faults are in test_stream.py; here the point is that the *station* keeps running, goes on
recording, and says what happened.

Also: frames of a size the rig does not describe, unreadable video files, and malformed rig files
given to the commands that start a station or a tracking run.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import pytest

from lapsight.formats import read_trajectory
from lapsight.live.station import Station, StationConfig
from lapsight.rig import load_rig
from lapsight.sources.live import LiveSource
from lapsight.sources.protocol import HEADER, MAGIC, encode_frame, encode_jpeg
from lapsight.sources.video import FrameSource
from tests.conftest import cli
from tests.helpers import RawServer, besides_band_advice, wait_for

GOOD_RUN = 15  # good frames sent before each fault
PERIOD_S = 0.04  # 25 fps
STALL_S = 0.5  # the station's source drops a connection silent this long mid-frame


@pytest.fixture(scope="module")
def video_frames(rendered):
    with FrameSource(rendered / "video.avi") as src:
        return [fr.image for fr in src if fr.image is not None]


class Sender:
    """Packets of the rendered frames with an index counting on across connections."""

    def __init__(self, frames) -> None:
        self.jpegs = [encode_jpeg(f, 85) for f in frames]
        self.h, self.w = frames[0].shape[:2]
        self.index = 0

    def packet(self, jpeg: bytes | None = None, size: tuple[int, int] | None = None) -> bytes:
        jpeg = self.jpegs[self.index % len(self.jpegs)] if jpeg is None else jpeg
        w, h = size or (self.w, self.h)
        self.index += 1
        return encode_frame(jpeg, time.time(), self.index, w, h)

    def good(self, conn: socket.socket, n: int = GOOD_RUN, took=None) -> None:
        """``n`` good frames at 25 fps; then ``took(first)``, given, with the first one's index
        (it waits for the station to have processed one of them)."""
        first = self.index + 1
        for _ in range(n):
            conn.sendall(self.packet())
            time.sleep(PERIOD_S)
        if took is not None:
            took(first)

    def header(self, length: int, magic: bytes = MAGIC) -> bytes:
        return HEADER.pack(magic, length, time.time(), self.index, self.w, self.h)


def test_the_station_keeps_running_and_recording_through_every_stream_fault(
    rendered,
    video_frames,
    tmp_path,
):
    s = Sender(video_frames)
    jpeg = s.jpegs[0]
    bomb = bytearray(jpeg)
    sof = bomb.index(b"\xff\xc0")
    bomb[sof + 5 : sof + 9] = struct.pack(">HH", 30000, 30000)
    flooded: list[int] = []
    recording = threading.Event()
    all_said = threading.Event()  # the station has said why it skipped every bad frame

    # Paced by the station, never by its speed: the first fault comes once the session is
    # recorded, and every later one once the station has processed a frame of the good run
    # before it (the source keeps the newest frame only: a busy station skips some).
    def took(first):
        wait_for(lambda: station.snapshot().get("frame", -1) >= first, timeout=60)

    def garbage(conn):
        s.good(conn)
        recording.wait(timeout=60)
        conn.sendall(b"HTTP/1.1 200 OK\r\n\r\n" + bytes(100))  # not the protocol: bad magic

    def zero_length(conn):
        s.good(conn, took=took)
        conn.sendall(s.header(0))

    def oversize(conn):  # a length of 1 GiB, then a flood the reader must not keep
        s.good(conn, took=took)
        conn.sendall(s.header(1 << 30))
        chunk = bytes(1 << 20)
        for mib in range(256):
            try:
                conn.sendall(chunk)
            except OSError:
                flooded.append(mib)
                return
        flooded.append(256)

    def stall(conn):  # half a frame, then silence
        s.good(conn, took=took)
        conn.sendall(s.packet()[:2000])

    def bad_frames_then_good(conn):
        s.good(conn, took=took)
        for data, said in zip(BAD, SAID, strict=True):
            conn.sendall(s.packet(data))
            # One at a time: the next only once the station has said why it skipped this one
            # (paced by that event, not by time: the source keeps the newest frame only, so a
            # bad frame followed by another before the station took it would be dropped unsaid).
            wait_for(lambda said=said: any(said in m for m in list(station.messages)), timeout=60)
        all_said.set()
        for _ in range(1000):  # then good frames until the test hangs up
            conn.sendall(s.packet())
            time.sleep(PERIOD_S)

    small = encode_jpeg(video_frames[0][: s.h // 2, : s.w // 2])
    BAD = [
        jpeg[:2] + bytes(500) + b"\xff\xd9",  # corrupt
        jpeg[: len(jpeg) // 2],  # truncated
        b"\xff",  # one byte: not a JPEG
        bytes(bomb),  # claims 30000x30000: never decoded
        small,  # smaller than its header says
    ]
    SAID = [  # what the station says of each, skipping it
        "corrupt JPEG",
        "truncated JPEG",
        "not a JPEG",
        "is 30000x30000 but its header says 480x270",
        "is 240x135 but its header says 480x270",
    ]
    rig = load_rig(rendered / "rig.toml")
    cfg = StationConfig(sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite")
    with RawServer(garbage, zero_length, oversize, stall, bad_frames_then_good) as peer:
        source = LiveSource(peer.address, stall_timeout_s=STALL_S, max_frame_bytes=1 << 20)
        station = Station(source, rig, cfg).start()
        try:
            wait_for(lambda: station.snapshot().get("state") == "live", timeout=30)
            sid = station.start_session("Faults")
            recording.set()
            wait_for(lambda: peer.connections == 5, timeout=60)
            # The good frames after the bad ones, not the good run before them that the fifth
            # connection starts with: counted from its start, a busy machine stopped the
            # session before the station had said why it skipped the last bad frame.
            wait_for(all_said.is_set, timeout=120)
            at_last = station.frames
            wait_for(lambda: station.frames > at_last + 10, timeout=30)
            assert station._thread.is_alive()
            assert station.snapshot()["state"] == "live"
            summary = station.stop_session()
            stats = source.stats()
            messages = "\n".join(station.messages)
        finally:
            station.stop()
    # Each fault of the first four dropped the connection, and the station connected again.
    assert stats.reconnects == 4, stats
    reasons = [g.reason for g in stats.gaps]
    for expected in ("bad magic", "zero-length", "over the limit of 1048576", "stalled"):
        assert any(expected in r for r in reasons), (expected, reasons)
    assert flooded and flooded[0] < 64  # the reader hung up instead of buffering the flood
    # The bad frames of the last connection were skipped, each with its reason.
    for expected in SAID:
        assert expected in messages, (expected, messages)
    assert stats.corrupt == 5
    # The session went on through all of it: one row per instrument per recorded frame.
    table = read_trajectory(summary.trajectory)
    # At least a frame of each of the four good runs after the first fault, and the 11 after
    # the last one.
    assert summary.frames >= 3 + 11
    assert len(table) == 2 * summary.frames
    assert summary.report is not None and summary.report.is_file()
    assert summary.sid == sid and besides_band_advice(summary.problems) == []


def test_frames_of_a_size_the_rig_does_not_describe_are_refused_until_the_right_ones_come(
    rendered,
    video_frames,
    tmp_path,
):
    s = Sender(video_frames)
    wrong = [encode_jpeg(f[: s.h // 2, : s.w // 2]) for f in video_frames[:10]]

    def wrong_then_right(conn):
        for _ in range(40):  # 1.6 s of 240x135 frames to a 480x270 rig
            j = wrong[s.index % len(wrong)]
            conn.sendall(s.packet(j, (s.w // 2, s.h // 2)))
            time.sleep(PERIOD_S)
        for _ in range(500):
            conn.sendall(s.packet())
            time.sleep(PERIOD_S)

    rig = load_rig(rendered / "rig.toml")
    cfg = StationConfig(sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite")
    with RawServer(wrong_then_right) as peer:
        station = Station(LiveSource(peer.address), rig, cfg).start()
        try:
            state = wait_for(
                lambda: (x := station.snapshot()).get("state") == "error" and x, timeout=20
            )
            assert state["message"] == (
                "the source sends 240x135 frames but the rig's camera is 480x270; give the rig "
                "that matches the camera"
            )
            assert station.frames == 0
            wait_for(lambda: station.snapshot().get("state") == "live", timeout=30)
            assert station.frames > 0 and station._thread.is_alive()
        finally:
            station.stop()


def test_frames_that_change_size_mid_run_are_refused_and_the_station_goes_on(
    rendered,
    video_frames,
    tmp_path,
):
    s = Sender(video_frames)
    small = [encode_jpeg(f[: s.h // 2, : s.w // 2]) for f in video_frames[:10]]

    def right_wrong_right(conn):
        s.good(conn, 30)
        for k in range(30):  # the camera came back at another resolution
            conn.sendall(s.packet(small[k % len(small)], (s.w // 2, s.h // 2)))
            time.sleep(PERIOD_S)
        s.good(conn, 500)

    rig = load_rig(rendered / "rig.toml")
    cfg = StationConfig(sessions_dir=tmp_path / "sessions", db_path=tmp_path / "db.sqlite")
    with RawServer(right_wrong_right) as peer:
        station = Station(LiveSource(peer.address), rig, cfg).start()
        try:
            wait_for(lambda: station.frames >= 20, timeout=30)
            wait_for(lambda: any("240x135" in m for m in station.messages), timeout=5)
            assert any("480x270" in m for m in station.messages)
            at = station.frames
            wait_for(lambda: station.frames > at + 20, timeout=20)
            assert station._thread.is_alive() and station.snapshot()["state"] == "live"
        finally:
            station.stop()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "OpenCV cannot open it as a video"),
        (b"RIFF\x00\x00\x00\x00AVI LIST" + bytes(500), "OpenCV cannot open it as a video"),
        (bytes(range(256)) * 40, "OpenCV cannot open it as a video"),
    ],
    ids=["empty", "avi-header-only", "garbage"],
)
def test_an_unreadable_video_is_one_clear_line(rendered, tmp_path, capsys, content, message):
    video = tmp_path / "video.avi"
    video.write_bytes(content)
    code = cli("track", video, "--rig", rendered / "rig.toml", "--out", tmp_path / "t.csv")
    err = capsys.readouterr().err
    assert code == 1 and message in err and "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(video) in errors[0]
    assert not (tmp_path / "t.csv").exists() or (tmp_path / "t.csv").stat().st_size < 200


def _drop_height(text: str) -> str:
    return "\n".join(x for x in text.splitlines() if not x.startswith("height"))


BAD_RIGS = {
    "nan": (lambda t: t.replace("width_mm = ", "width_mm = nan #"), "pad.width_mm"),
    "inf": (
        lambda t: t.replace("length_mm = ", "length_mm = inf #", 1),
        "instruments[0].marker.length_mm",
    ),
    "missing": (_drop_height, "camera.height"),
    "trocar-below-the-pad": (
        lambda t: t.replace("trocar_mm = [", "trocar_mm = [0, 0, -5] #", 1),
        "instruments[0].trocar_mm",
    ),
    "wrong-type": (lambda t: t.replace("model = ", "model = 3 #"), "camera.model"),
    # Beyond what a box trainer can be (issue 13, item 6): the value and the range named.
    "width-1e20": (
        lambda t: t.replace("width = ", "width = 100000000000000000000 #", 1),
        "camera.width must be from 1 to 16384 pixels, got 100000000000000000000",
    ),
    "band-1e308-mm": (
        lambda t: t.replace("length_mm = ", "length_mm = 1e308 #", 1),
        "instruments[0].marker.length_mm must be from 0.1 to 1000 mm, got 1e+308",
    ),
    "diameter-1e-300-mm": (
        lambda t: t.replace("diameter_mm = ", "diameter_mm = 1e-300 #", 1),
        "instruments[0].marker.diameter_mm must be from 0.1 to 1000 mm, got 1e-300",
    ),
}


@pytest.mark.parametrize(("edit", "key"), BAD_RIGS.values(), ids=BAD_RIGS.keys())
@pytest.mark.parametrize("command", ["live", "track"])
def test_a_malformed_rig_stops_live_and_track_with_one_line_naming_the_key(
    rendered,
    tmp_path,
    capsys,
    edit,
    key,
    command,
):
    bad = tmp_path / "rig.toml"
    bad.write_text(edit((rendered / "rig.toml").read_text()))
    args = ["--rig", bad]
    if command == "live":
        args = ["live", "--source", rendered / "video.avi", *args, "--sessions", tmp_path / "s"]
    else:
        args = ["track", rendered / "video.avi", *args, "--out", tmp_path / "t.csv"]
    code = cli(*args)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert f"{lines[0]} ".startswith(f"error: {bad}: {key} "), lines  # the key, or all of it
