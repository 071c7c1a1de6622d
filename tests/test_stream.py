"""The TCP JPEG stream and the live sources, through real loopback sockets (no mocks).

Unit rows for the header and the JPEG checks; hypothesis properties for the header parser and
the incremental decoder (any bytes: a StreamError or frames, never anything else; encoded frames
split anywhere come back whole); StreamServer -> LiveSource over tcp://127.0.0.1 with the faults
of issue 7 played by raw socket servers; files, folders, an HTTP MJPEG URL; the `lapsight
stream` command in a subprocess.
"""

from __future__ import annotations

import contextlib
import http.server
import itertools
import math
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lapsight.errors import SourceError
from lapsight.sources import jpeg
from lapsight.sources.live import DECODE_BEHIND, WHOLE_SHARE, LiveFrame, LiveSource, source_kind
from lapsight.sources.protocol import (
    HEADER,
    HEADER_SIZE,
    MAGIC,
    FrameDecoder,
    Header,
    StreamError,
    decode_jpeg,
    encode_frame,
    encode_jpeg,
    jpeg_size,
    pack_header,
    parse_header,
)
from lapsight.sources.stream import StreamServer
from tests.conftest import cli
from tests.helpers import RawServer

W, H = 320, 240
N_FRAMES = 12
VIDEO_FPS = 25.0
# JPEG at quality 90 on the smooth test images: mean absolute error per channel, grey levels
JPEG_MEAN_ABS_ERROR = 3.0
# A hang guard, never a pace: every wait below returns as soon as what it waits for has come,
# so a busy machine makes the tests slower, not failing (issue 13, point 7).
DEADLINE_S = 60.0


def assert_paced(frames: list[LiveFrame], fps: float) -> None:
    """A paced source never releases a frame early (its pacer sleeps until the frame is due):
    the median spacing of its capture stamps per frame (between two frames taken, divided by
    how many frames apart they are) is at least the period, less the stamps' rounding. A busy
    machine may release late, so the upper bound is only a sanity check that pacing happened
    at all (three periods)."""
    t = np.array([f.capture_time_s for f in frames])
    k = np.array([f.index for f in frames])
    assert len(frames) > 2, "too few frames to see the pace"
    spacing = float(np.median(np.diff(t) / np.diff(k)))
    assert 1 / fps - 0.001 <= spacing <= 3 / fps, (spacing, 1 / fps)


def assert_every_frame_accounted(frames: list[LiveFrame], stats, n: int) -> None:
    """A consumer that takes what comes from a real-time source: the frames in order, the last
    one among them, and every frame not taken counted as dropped (the reader keeps the newest
    only, so a consumer late by a frame period loses one: on a busy machine that is normal)."""
    indices = [f.index for f in frames]
    assert indices == sorted(set(indices)) and indices[-1] == n - 1, indices
    assert stats.received == n and stats.dropped == n - len(frames), stats


class Lockstep:
    """A raw sender that sends a frame only once the test took the one before: the consumer's
    ``took()`` after each frame, the sender's ``wait()`` before the next (paced by events, so
    the test sees every frame however busy the machine)."""

    def __init__(self) -> None:
        self._taken = threading.Semaphore(0)

    def took(self) -> None:
        self._taken.release()

    def wait(self) -> None:
        assert self._taken.acquire(timeout=DEADLINE_S), "the test never took the frame"


def make_image(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A smooth BGR image that says its number (0..11) in its top-left corner, grey level
    20 + 18 i, with a gradient and a seeded tint of 0..5 grey levels."""
    rng = np.random.default_rng(i)
    x = np.linspace(0, 1, w)[None, :, None]
    y = np.linspace(0, 1, h)[:, None, None]
    tint = rng.uniform(0, 5, 3)[None, None, :]
    img = 20 + 18 * i + 40 * x + 20 * y + tint
    return np.clip(img, 0, 255).astype(np.uint8)


def frame_number(image: np.ndarray) -> int:
    """The ``i`` of :func:`make_image` from the image's top-left corner."""
    return round((float(image[:8, :8, 0].mean()) - 20) / 18)


def packet(i: int, image: np.ndarray | None = None, jpeg: bytes | None = None) -> bytes:
    image = make_image(i) if image is None else image
    jpeg = encode_jpeg(image, 90) if jpeg is None else jpeg
    return encode_frame(jpeg, time.time(), i, image.shape[1], image.shape[0])


def collect(
    src: LiveSource, n: int, deadline_s: float = DEADLINE_S, step: Lockstep | None = None
) -> list[LiveFrame]:
    """Up to ``n`` frames from ``src`` taken as they come, within ``deadline_s`` (a hang
    guard); with ``step``, each one acknowledged to a :class:`Lockstep` sender."""
    out: list[LiveFrame] = []
    end = time.monotonic() + deadline_s
    while len(out) < n and time.monotonic() < end:
        f = src.latest(timeout=0.1)
        if f is not None:
            out.append(f)
            if step is not None:
                step.took()
    return out


def collect_until_last(src: LiveSource, n: int) -> list[LiveFrame]:
    """The frames a consumer takes from a source of ``n`` frames until it has the last one
    (index ``n - 1``: the reader always hands the newest over)."""
    out: list[LiveFrame] = []
    end = time.monotonic() + DEADLINE_S
    while (not out or out[-1].index < n - 1) and time.monotonic() < end:
        f = src.latest(timeout=0.1)
        if f is not None:
            out.append(f)
    return out


def queued(src: LiveSource) -> list[LiveFrame]:
    """The frames ``src`` holds now, taken without waiting for more (once its stats count a
    frame received, that frame is queued or dropped)."""
    out: list[LiveFrame] = []
    while (f := src.latest(timeout=0.0)) is not None:
        out.append(f)
    return out


def wait_until(predicate, deadline_s: float = DEADLINE_S) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def closed_port() -> int:
    """A loopback port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def good_frames(n: int = 3, gap_s: float = 0.0):
    def script(conn: socket.socket) -> str:
        for i in range(n):
            conn.sendall(packet(i))
            time.sleep(gap_s)
        return "sent"

    return script


# ----------------------------------------------------------------------------- header ----------
def test_header_is_28_bytes_and_round_trips():
    h = Header(length=1234, capture_time_s=1.7e9 + 0.125, index=2**40, width=1920, height=1080)
    raw = pack_header(h)
    assert HEADER_SIZE == 28 and len(raw) == 28 and raw[:4] == MAGIC
    assert struct.unpack(">I", raw[4:8])[0] == 1234  # big-endian length right after the magic
    assert parse_header(raw) == h
    assert parse_header(raw + b"trailing JPEG bytes") == h


def _raw(magic=MAGIC, length=100, t=1.0, index=7, w=W, h=H) -> bytes:
    return HEADER.pack(magic, length, t, index, w, h)


@pytest.mark.parametrize(
    ("data", "limit", "message"),
    [
        (_raw()[:27], 1000, "header is 28 bytes, got 27"),
        (b"", 1000, "got 0"),
        (_raw(magic=b"GET "), 1000, "bad magic b'GET '"),
        (_raw(magic=b"LSJ2"), 1000, "bad magic"),
        (_raw(length=0), 1000, "zero-length"),
        (_raw(length=1001), 1000, "1001 bytes is over the limit of 1000"),
        (_raw(length=2**32 - 1), 16 * 2**20, "over the limit"),
        (_raw(t=math.nan), 1000, "not a finite number"),
        (_raw(t=math.inf), 1000, "not a finite number"),
        (_raw(w=0), 1000, "0x240"),
        (_raw(h=0), 1000, "320x0"),
    ],
    ids=[
        "short",
        "empty",
        "http",
        "version2",
        "zero",
        "over",
        "huge",
        "nan",
        "inf",
        "no-width",
        "no-height",
    ],
)
def test_parse_header_rejects(data, limit, message):
    with pytest.raises(StreamError, match=re.escape(message)):
        parse_header(data, max_frame_bytes=limit)


def test_header_at_the_limit_is_accepted():
    assert parse_header(_raw(length=1000), max_frame_bytes=1000).length == 1000


# ----------------------------------------------------------------------------- decoder ---------
def test_decoder_refuses_an_oversize_frame_before_keeping_any_of_it():
    dec = FrameDecoder(max_frame_bytes=1 << 20)
    data = _raw(length=(1 << 20) + 1) + bytes(8 << 20)
    tracemalloc.start()
    try:
        with pytest.raises(StreamError, match="over the limit"):
            dec.feed(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024  # none of the 8 MiB behind the bad header was copied
    assert dec.buffered_bytes == 0
    with pytest.raises(StreamError, match="over the limit"):  # lost sync: refused until reset
        dec.feed(packet(0))
    dec.reset()
    assert [f.header.index for f in dec.feed(packet(0))] == [0]


def test_decoder_keeps_the_frames_before_a_bad_header():
    dec = FrameDecoder()
    with pytest.raises(StreamError, match="bad magic") as info:
        dec.feed(packet(0) + packet(1) + b"garbage" * 10)
    assert [f.header.index for f in info.value.frames] == [0, 1]


def test_decoder_reports_a_partial_frame():
    dec = FrameDecoder()
    data = packet(3)
    assert dec.feed(data[:10]) == [] and dec.mid_frame and dec.buffered_bytes == 10
    assert dec.feed(data[10:40]) == [] and dec.mid_frame and dec.buffered_bytes == 40 - 28
    (f,) = dec.feed(data[40:])
    assert not dec.mid_frame and dec.buffered_bytes == 0
    assert (f.header.index, f.header.width, f.header.height) == (3, W, H)
    assert f.jpeg == data[HEADER_SIZE:]


LIMIT = 4096
frame_st = st.tuples(
    st.binary(min_size=1, max_size=300),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(0, 2**64 - 1),
    st.integers(1, 2**16 - 1),
    st.integers(1, 2**16 - 1),
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(1, 2**32))
def test_parse_header_of_any_bytes_is_a_header_or_a_stream_error(data, limit):
    try:
        h = parse_header(data, max_frame_bytes=limit)
    except StreamError:
        return
    assert data[:4] == MAGIC
    assert 1 <= h.length <= limit and h.width >= 1 and h.height >= 1
    assert math.isfinite(h.capture_time_s)
    assert pack_header(h) == bytes(data[:HEADER_SIZE])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=12), st.booleans())
def test_decoder_fed_any_bytes_raises_only_stream_errors_and_stays_bounded(chunks, with_magic):
    dec = FrameDecoder(max_frame_bytes=LIMIT)
    if with_magic and chunks:  # make headers that get past the magic likelier
        chunks[0] = MAGIC + chunks[0]
    for chunk in chunks:
        try:
            frames = dec.feed(chunk)
        except StreamError:
            with pytest.raises(StreamError):  # and it stays refused until reset
                dec.feed(b"x")
            return
        for f in frames:
            assert 1 <= len(f.jpeg) == f.header.length <= LIMIT
        assert dec.buffered_bytes <= HEADER_SIZE + LIMIT


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame_st, max_size=6), st.data())
def test_encoded_frames_split_anywhere_come_back_whole(frames, data):
    stream = b"".join(encode_frame(*f) for f in frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    dec = FrameDecoder(max_frame_bytes=LIMIT)
    got = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += dec.feed(stream[a:b])
    assert [(f.jpeg, f.header.capture_time_s, f.header.index) for f in got] == [
        (j, t, i) for j, t, i, _, _ in frames
    ]
    assert [(f.header.width, f.header.height) for f in got] == [(w, h) for *_, w, h in frames]
    assert not dec.mid_frame


# ----------------------------------------------------------------------------- JPEG checks -----
GOOD_JPEG = encode_jpeg(make_image(1), 90)


@pytest.mark.parametrize(
    ("jpeg", "size", "message"),
    [
        (b"\x00" * 100, (W, H), "not a JPEG"),
        (GOOD_JPEG[: len(GOOD_JPEG) // 2], (W, H), "truncated JPEG"),
        (GOOD_JPEG[:2] + bytes(200) + b"\xff\xd9", (W, H), "corrupt JPEG"),
        (GOOD_JPEG, (640, 480), "the JPEG is 320x240 but its header says 640x480"),
    ],
    ids=["not-jpeg", "truncated", "corrupt", "wrong-size"],
)
def test_decode_jpeg_rejects(jpeg, size, message):
    image, error = decode_jpeg(jpeg, *size)
    assert image is None and error is not None and message in error


def test_decode_jpeg_decodes():
    image, error = decode_jpeg(GOOD_JPEG, W, H)
    assert error is None and image.shape == (H, W, 3)
    assert np.abs(image.astype(int) - make_image(1)).mean() < JPEG_MEAN_ABS_ERROR


# ----------------------------------------------------------------------------- specs -----------
@pytest.mark.parametrize(
    ("spec", "kind"),
    [
        ("0", "camera"),
        ("/dev/video2", "camera"),
        ("tcp://127.0.0.1:5555", "tcp"),
        ("TCP://box:5555", "tcp"),
        ("http://cam.local/video.mjpg", "url"),
        ("rtsp://cam.local/stream1", "url"),
        ("session/video.avi", "file"),
    ],
)
def test_source_kind(spec, kind):
    assert source_kind(spec) == kind


@pytest.mark.parametrize("spec", ["tcp://127.0.0.1", "tcp://:5555", "tcp://h:5555/x", "tcp://h:x"])
def test_bad_tcp_address_is_a_clear_error(spec):
    with pytest.raises(SourceError, match=r"give the stream as tcp://HOST:PORT"):
        LiveSource(spec)


# ----------------------------------------------------------------------------- server -> live --
def test_frames_arrive_in_order_with_timestamps_and_sizes():
    fps = 50.0
    images = [make_image(i) for i in range(N_FRAMES)]
    events = []
    server = StreamServer(
        images, port=0, jpeg_quality=90, realtime=True, fps=fps, wait_for_client=True,
        on_event=events.append,
    )  # fmt: skip
    with server.start(), LiveSource(server.address) as src:
        frames = collect_until_last(src, N_FRAMES)
        assert server.wait(DEADLINE_S)
        stats = src.stats()
    assert_every_frame_accounted(frames, stats, N_FRAMES)
    assert all((f.width, f.height, f.image.shape) == (W, H, (H, W, 3)) for f in frames)
    for f in frames:
        assert frame_number(f.image) == f.index
        assert np.abs(f.image.astype(int) - images[f.index]).mean() < JPEG_MEAN_ABS_ERROR
        assert f.error is None and f.latency_s >= 0
    assert_paced(frames, fps)
    assert (stats.received, stats.corrupt) == (N_FRAMES, 0)
    assert stats.decoded + stats.dropped >= N_FRAMES  # decoded, or skipped for a newer one
    assert server.stats().frames_captured == N_FRAMES
    assert [e.kind for e in events] == ["connect", "disconnect"]
    assert events[1].frames_sent == N_FRAMES and events[1].reason == "end of the source"


def test_slow_consumer_gets_the_newest_frames_and_drops_are_counted():
    n = 40
    server = StreamServer(
        (make_image(i % N_FRAMES) for i in range(n)), port=0, realtime=True, fps=100,
        wait_for_client=True,
    )  # fmt: skip
    with server.start(), LiveSource(server.address) as src:
        taken = []
        end = time.monotonic() + DEADLINE_S
        while (not taken or taken[-1].index < n - 1) and time.monotonic() < end:
            f = src.latest(timeout=0.1)
            if f is not None:
                taken.append(f)
                time.sleep(0.04)  # processing four times slower than the stream
        stats = src.stats()
    indices = [f.index for f in taken]
    assert indices == sorted(set(indices)) and indices[-1] == n - 1  # in order, the last one too
    assert stats.received == n and stats.dropped > 0
    assert stats.dropped == stats.received - len(taken)  # every frame not taken was dropped
    assert max(np.diff(indices)) > 1


def test_a_reader_behind_decodes_only_the_newest_of_what_has_arrived():
    burst = b"".join(packet(i, make_image(i % N_FRAMES)) for i in range(30))  # all at once

    # (A queue that never ages a frame out: what is taken is what the reader decoded.)
    with RawServer(_send(burst)) as peer, LiveSource(peer.address, queue_s=3600.0) as src:
        assert wait_until(lambda: src.stats().received == 30)
        frames = queued(src)
        stats = src.stats()
    # The newest DECODE_BEHIND of the burst, in order (the last one too); the rest dropped unread.
    indices = [f.index for f in frames]
    assert indices == sorted(indices) and indices[-DECODE_BEHIND:] == list(range(26, 30))
    assert all(frame_number(f.image) == f.index % N_FRAMES for f in frames)
    assert stats.received == 30 and stats.decoded == len(frames)
    assert stats.decoded + stats.dropped == 30
    assert stats.decoded < 30  # the burst was not decoded frame by frame


def test_a_consumer_stalled_briefly_loses_no_frame_and_one_far_behind_takes_the_newest():
    """The queue: frames wait for the consumer up to queue_s (a stall of a few frames costs
    none of them, handed over in order); older than that while newer ones wait, they are
    dropped and the consumer goes on from the newest (it never sees the past by more)."""
    step = Lockstep()
    n = 2 + DECODE_BEHIND  # two one at a time, then a burst the reader decodes whole
    sent = threading.Event()

    def talk(conn):
        for i in range(n):
            conn.sendall(packet(i, make_image(i % N_FRAMES)))
            if i < 2:
                step.wait()  # the first two one at a time: taken as they come
        sent.set()
        time.sleep(DEADLINE_S)

    with RawServer(talk) as peer, LiveSource(peer.address, queue_s=3600.0) as src:
        first = collect(src, 2, step=step)
        assert sent.wait(DEADLINE_S) and wait_until(lambda: src.stats().received == n)
        rest = queued(src)  # the consumer "stalled" while they came
        assert [f.index for f in first + rest] == list(range(n)) and src.stats().dropped == 0

    aged = threading.Event()

    def talk_again(conn):
        for i in range(n):
            conn.sendall(packet(i, make_image(i % N_FRAMES)))
        aged.wait(DEADLINE_S)
        time.sleep(DEADLINE_S)

    with RawServer(talk_again) as peer, LiveSource(peer.address, queue_s=0.05) as src:
        assert wait_until(lambda: src.stats().received == n)
        time.sleep(0.1)  # every queued frame is now older than queue_s
        (frame,) = collect(src, 1)
        aged.set()
        stats = src.stats()
        assert src.latest(timeout=0.2) is None
    assert frame.index == n - 1  # the newest; the others were dropped
    assert stats.dropped == n - 1


# A sender faster than the reader: everything the reader reports must be intact, however the
# bytes arrive. FLAT_OUT_* bound the sender alone (frames, or its own time); the assertions hold
# whichever ends it, so they do not depend on the machine's speed.
FLAT_OUT_FRAMES = 20_000
FLAT_OUT_BUDGET_S = 3.0
CHUNKED_FRAMES = 20_000
CHUNK_MAX_BYTES = 50_000
HANG_GUARD_S = 60.0  # only a guard against a hang: a passing run ends on events long before


def take_everything(src: LiveSource, sent: list[int]) -> list[tuple[int, str | None, bool]]:
    """(index, error, whether its image is :func:`make_image` of its index) of every frame
    ``src`` gives, taken as they come until the sender has finished (``sent`` holds its frame
    count) and the reader has received them all, or has lost the connection."""
    seen: list[tuple[int, str | None, bool]] = []
    images = [make_image(i).astype(np.int16) for i in range(N_FRAMES)]

    def take(timeout: float) -> bool:
        f = src.latest(timeout=timeout)
        if f is not None:
            intact = f.image is not None and (
                np.abs(f.image - images[f.index % N_FRAMES]).mean() < JPEG_MEAN_ABS_ERROR
            )
            seen.append((f.index, f.error, bool(intact)))
        return f is not None

    guard = time.monotonic() + HANG_GUARD_S
    while time.monotonic() < guard:
        stats = src.stats()  # before the take: a last frame published after it is still taken
        if sent and (stats.received >= sent[0] or stats.gaps):
            while take(0.0):
                pass
            break
        take(0.2)
    return seen


def assert_in_sync(seen, n: int, stats, messages: list[str]) -> None:
    """Every one of the ``n`` frames sent was received, none corrupt, none lost to a bad header:
    the frames taken are whole and in order, the newest one last."""
    assert stats.reconnects == 0 and stats.gaps == () and stats.last_error is None, stats
    assert messages == []
    assert [(i, err) for i, err, intact in seen if err is not None or not intact] == []
    assert stats.corrupt == 0 and stats.missing == 0
    indices = [i for i, _, _ in seen]
    assert indices == sorted(set(indices)) and indices[-1] == n - 1
    assert stats.received == n and stats.received - stats.dropped == len(seen)


def test_a_sender_flat_out_keeps_the_reader_in_sync():
    jpegs = [encode_jpeg(make_image(i), 90) for i in range(N_FRAMES)]
    sent: list[int] = []

    def flat_out(conn: socket.socket) -> int:
        end, k = time.monotonic() + FLAT_OUT_BUDGET_S, 0
        try:
            while k < FLAT_OUT_FRAMES and time.monotonic() < end:
                conn.sendall(encode_frame(jpegs[k % N_FRAMES], time.time(), k, W, H))
                k += 1
        finally:
            sent.append(k)
        return k

    messages: list[str] = []
    with (
        RawServer(flat_out, lambda conn: "silent") as peer,
        LiveSource(peer.address, on_event=messages.append) as src,
    ):
        seen = take_everything(src, sent)
        stats = src.stats()
    assert_in_sync(seen, sent[0], stats, messages)


def test_a_stream_in_random_chunks_keeps_the_reader_in_sync():
    jpegs = [encode_jpeg(make_image(i), 90) for i in range(N_FRAMES)]
    stream = b"".join(
        encode_frame(jpegs[k % N_FRAMES], 1.7e9 + k / 25, k, W, H) for k in range(CHUNKED_FRAMES)
    )
    rng = np.random.default_rng(13)
    # log-uniform sizes of 1 byte .. CHUNK_MAX_BYTES: as many tiny chunks as large ones, cut
    # anywhere (inside headers, across frames)
    sizes = np.exp(rng.uniform(0, np.log(CHUNK_MAX_BYTES), len(stream) // 100)).astype(int)
    cuts = np.cumsum(sizes)
    cuts = [0, *cuts[cuts < len(stream)].tolist(), len(stream)]
    assert min(np.diff(cuts)) == 1 and max(np.diff(cuts)) > 10_000
    sent: list[int] = []

    def chunked(conn: socket.socket) -> int:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # each chunk as it is
        view = memoryview(stream)
        try:
            for a, b in itertools.pairwise(cuts):
                conn.sendall(view[a:b])
        finally:
            sent.append(CHUNKED_FRAMES)
        return len(cuts) - 1

    messages: list[str] = []
    with (
        RawServer(chunked, lambda conn: "silent") as peer,
        LiveSource(peer.address, on_event=messages.append) as src,
    ):
        seen = take_everything(src, sent)
        stats = src.stats()
    assert_in_sync(seen, CHUNKED_FRAMES, stats, messages)


def test_a_slow_client_gets_frames_dropped_for_it_without_holding_up_capture():
    n = 60
    noisy = np.random.default_rng(0).integers(0, 256, (H, W, 3), np.uint8)  # ~90 KB JPEGs
    events = []
    server = StreamServer(
        (noisy for _ in range(n)), port=0, jpeg_quality=95, wait_for_client=True,
        client_timeout_s=0.5, on_event=events.append,
    )  # fmt: skip
    with server.start():
        slow = socket.socket()
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect(("127.0.0.1", server.port))  # and never reads
        with slow:
            assert wait_until(lambda: server.stats().frames_captured == n)
            drops = server.client_drops()
            assert server.wait(DEADLINE_S)
    (dropped,) = drops.values()
    assert dropped > 0
    gone = [e for e in events if e.kind == "disconnect"]
    assert gone and gone[0].reason == "it stopped reading"
    assert gone[0].frames_sent + gone[0].frames_dropped <= n


def test_reader_reconnects_when_the_server_comes_back_and_records_the_gap():
    def forever():
        i = 0
        while True:
            yield make_image(i % N_FRAMES)
            i += 1

    messages = []
    first = StreamServer(forever(), port=0, realtime=True, fps=50).start()
    port = first.port
    with LiveSource(first.address, on_event=messages.append) as src:
        assert len(collect(src, 5)) == 5
        first.close()
        down_at = time.time()
        time.sleep(0.5)
        with StreamServer(forever(), port=port, realtime=True, fps=50) as second:
            second.start()
            after = collect(src, 5)
            stats = src.stats()
    assert len(after) == 5 and after[0].received_time_s > down_at + 0.5
    assert stats.reconnects == 1
    (gap,) = stats.gaps
    assert "closed the connection" in gap.reason
    # The gap opened when the reader saw the close (after it, however late on a busy machine)
    # and lasted at least the 0.5 s the sender was away.
    assert gap.start_s <= after[0].received_time_s and gap.duration_s >= 0.5
    assert any("reconnected" in m for m in messages)


def test_server_on_a_taken_port_is_a_clear_error():
    with StreamServer([], port=0) as a:
        a.start()
        with pytest.raises(StreamError, match=f"cannot listen on 127.0.0.1:{a.port}"):
            StreamServer([], port=a.port).start()


# ----------------------------------------------------------------------------- faults ----------
def _send(data: bytes):
    def script(conn: socket.socket) -> str:
        conn.sendall(data)
        return "sent"

    return script


def _flood_after(header: bytes):
    def script(conn: socket.socket) -> int:
        conn.sendall(header)
        chunk = bytes(1 << 20)
        for mib in range(256):  # the reader must hang up long before 256 MiB
            try:
                conn.sendall(chunk)
            except OSError:
                return mib
        return 256

    return script


@pytest.mark.parametrize(
    ("fault", "before", "reason"),
    [
        (_send(b"HTTP/1.1 200 OK\r\n\r\n" + bytes(100)), 0, r"garbage on the stream.*bad magic"),
        (_send(packet(0) + b"\x00" * 64), 1, r"garbage on the stream.*bad magic"),
        (_send(_raw(length=0)), 0, r"garbage.*zero-length"),
        (_flood_after(_raw(length=1 << 30)), 0, r"garbage.*over the limit of 1048576"),
        (_send(packet(0)[:1000]), 0, r"stalled in the middle of a frame"),
        (_send(packet(0)[:20]), 0, r"stalled in the middle of a frame"),
    ],
    ids=["http-reply", "garbage-after-a-frame", "zero-length", "oversize", "stall", "stall-hdr"],
)
def test_reader_survives_a_faulty_sender_and_resynchronises(fault, before, reason):
    with (
        RawServer(fault, good_frames(3, gap_s=0.05)) as peer,
        LiveSource(peer.address, stall_timeout_s=0.3, max_frame_bytes=1 << 20) as src,
    ):
        frames = collect(src, before + 3)
        stats = src.stats()
    assert [f.index for f in frames] == [0] * before + [0, 1, 2]  # then the next connection's
    assert all(f.image is not None for f in frames)
    assert stats.reconnects == 1 and peer.connections == 2
    assert stats.gaps[0].end_s is not None and re.search(reason, stats.gaps[0].reason)
    assert stats.last_error is not None and re.search(reason, stats.last_error)
    if isinstance(peer.outcomes[0], int):  # the flood: the reader hung up instead of buffering
        assert peer.outcomes[0] < 256


def test_corrupt_and_truncated_jpegs_come_as_frames_with_errors_and_the_stream_goes_on():
    jpeg = encode_jpeg(make_image(1), 90)
    bad = [
        encode_frame(jpeg[:2] + bytes(500) + b"\xff\xd9", 1.0, 1, W, H),
        encode_frame(jpeg[: len(jpeg) // 2], 1.0, 2, W, H),
        encode_frame(encode_jpeg(make_image(3, 160, 120)), 1.0, 3, W, H),
    ]

    step = Lockstep()

    def script(conn: socket.socket) -> str:
        for data in [packet(0), *bad, packet(4), packet(8)]:
            conn.sendall(data)
            step.wait()  # one at a time, so the test sees every one
        return "sent"

    with RawServer(script) as peer, LiveSource(peer.address) as src:
        frames = collect(src, 6, step=step)
        stats = src.stats()
    assert [f.index for f in frames] == [0, 1, 2, 3, 4, 8]
    errors = {f.index: f.error for f in frames}
    assert "corrupt JPEG" in errors[1] and "truncated JPEG" in errors[2]
    assert "is 160x120 but its header says 320x240" in errors[3]
    assert all(frames[k].image is None for k in (1, 2, 3))
    assert [frame_number(frames[k].image) for k in (0, 4, 5)] == [0, 4, 8]
    assert (stats.received, stats.decoded, stats.corrupt) == (6, 3, 3)
    assert stats.missing == 3 and stats.reconnects == 0 and stats.gaps == ()


def test_frames_of_another_size_than_expected_are_refused_before_decoding(monkeypatch):
    """Headers that say 8192x8192 to a reader expecting 320x240 (the station sets its rig's
    camera size): refused from the header, the JPEG never handed to the decoder."""
    big = bytearray(encode_jpeg(make_image(1), 90))  # a small JPEG that declares 8192x8192,
    sof = big.index(b"\xff\xc0")  # so that the header and the JPEG agree
    big[sof + 5 : sof + 9] = struct.pack(">HH", 8192, 8192)
    small = encode_jpeg(make_image(5, 160, 120), 90)
    kinds = ["good", "big", "good", "big", "big", "small", "good"]
    packets = [
        encode_frame(bytes(big), 1.0, k, 8192, 8192)
        if kind == "big"
        else encode_frame(small, 1.0, k, W, H)  # smaller than its header says: still refused
        if kind == "small"
        else packet(k)
        for k, kind in enumerate(kinds)
    ]
    decoded_sizes: list[tuple[int, int] | None] = []
    imdecode = cv2.imdecode
    decode_full = jpeg.decode_full

    def counting_imdecode(buf, flags):
        size = jpeg_size(bytes(buf))
        decoded_sizes.append(size)
        if size != (W, H):  # the failure looked for: say so without making 200 MB of it
            return None
        return imdecode(buf, flags)

    def counting_decode_full(data, out=None):  # the decoder when it is built
        size = jpeg_size(bytes(data))
        decoded_sizes.append(size)
        if size != (W, H):
            raise jpeg.JpegError("corrupt JPEG (the size looked for)")
        return decode_full(data, out)

    monkeypatch.setattr(cv2, "imdecode", counting_imdecode)
    monkeypatch.setattr(jpeg, "decode_full", counting_decode_full)
    taken = threading.Semaphore(0)  # one frame at a time: the test sees, and counts, every one

    def one_by_one(conn: socket.socket) -> str:
        for data in packets:
            assert taken.acquire(timeout=HANG_GUARD_S)
            conn.sendall(data)
        return "sent"

    with RawServer(one_by_one) as peer, LiveSource(peer.address) as src:
        src.expected_size = (W, H)  # as the station does, before the first frame is sent
        frames = []
        for _ in packets:
            taken.release()
            frames.append(src.latest(timeout=HANG_GUARD_S))
        stats = src.stats()
    assert decoded_sizes == [(W, H)] * kinds.count("good")  # the big ones never decoded
    assert [f.index for f in frames] == list(range(len(kinds)))
    for f, kind in zip(frames, kinds, strict=True):
        if kind == "big":
            assert f.image is None and (f.width, f.height) == (8192, 8192)
            assert f.error == (
                f"frame {f.index} is 8192x8192 (its header) but the rig's camera is 320x240; "
                "refused before decoding"
            )
        elif kind == "small":
            assert f.image is None and "the JPEG is 160x120 but its header says 320x240" in f.error
        else:
            assert f.error is None and frame_number(f.image) == f.index % N_FRAMES
    assert (stats.received, stats.decoded, stats.corrupt, stats.refused) == (7, 3, 1, 3)
    assert stats.dropped == 0 and stats.reconnects == 0 and stats.gaps == ()


def test_a_stream_that_does_not_answer_is_a_clear_error_at_start():
    port = closed_port()
    with pytest.raises(SourceError, match=rf"tcp://127.0.0.1:{port}: cannot connect"):
        LiveSource(f"tcp://127.0.0.1:{port}")


def test_wait_keeps_trying_until_the_stream_is_there():
    port = closed_port()
    with LiveSource(f"tcp://127.0.0.1:{port}", wait=True) as src:
        time.sleep(0.3)
        waiting = src.stats()
        images = (make_image(i) for i in range(3))
        with StreamServer(images, port=port, realtime=True, fps=50, wait_for_client=True) as s:
            s.start()
            frames = collect_until_last(src, 3)
            stats = src.stats()
    assert waiting.state == "connecting" and waiting.gaps[0].end_s is None
    assert "cannot connect" in waiting.gaps[0].reason
    assert_every_frame_accounted(frames, stats, 3)
    assert stats.gaps[0].end_s is not None and stats.reconnects == 0


def test_close_stops_the_reader_promptly_on_a_silent_stream():
    with RawServer(lambda conn: "silent") as peer:
        src = LiveSource(peer.address, stall_timeout_s=600.0)
        assert wait_until(lambda: peer.connections == 1)
        t0 = time.monotonic()
        src.close()
        took = time.monotonic() - t0
        assert not src._thread.is_alive() and src.stats().state == "closed"
    # close() wakes the reader: it never waits out the 600 s stall timeout (a generous bound,
    # not a speed: a busy machine takes longer, never minutes).
    assert took < 60.0
    assert src.latest(timeout=0.01) is None


# ----------------------------------------------------------------------------- cameras, URLs ---
def test_a_camera_that_is_not_there_is_a_clear_error():
    if Path("/dev/video9").exists():
        pytest.skip("this machine has a /dev/video9")
    with pytest.raises(SourceError, match="camera 9: cannot be opened"):
        LiveSource("9")
    with LiveSource("9", wait=True, backoff_initial_s=0.05) as src:
        time.sleep(0.2)
        stats = src.stats()
    assert stats.state == "connecting" and "cannot be opened" in stats.gaps[0].reason
    assert src.stats().state == "closed"


def test_a_url_that_does_not_answer_is_a_clear_error():
    with pytest.raises(SourceError, match="does not answer"):
        LiveSource(f"http://127.0.0.1:{closed_port()}/video.mjpg", open_timeout_s=1.0)


@pytest.fixture
def mjpeg_url():
    """An HTTP MJPEG camera server (multipart/x-mixed-replace) that sends 8 frames per
    request at 50 fps and then ends the response, as a camera server that restarts."""
    jpegs = [encode_jpeg(make_image(i), 90) for i in range(8)]

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            with contextlib.suppress(OSError):
                for j in jpegs:
                    head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(j)}\r\n"
                    self.wfile.write(head.encode() + b"\r\n" + j + b"\r\n")
                    time.sleep(0.02)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/video.mjpg"
    server.shutdown()
    server.server_close()


def test_http_mjpeg_url_through_opencv_and_reconnect(mjpeg_url):
    with LiveSource(mjpeg_url, stall_timeout_s=0.5, backoff_initial_s=0.05) as src:
        frames = collect(src, 12)
        stats = src.stats()
    assert len(frames) == 12
    assert all(f.image.shape == (H, W, 3) and f.error is None for f in frames)
    numbers = [frame_number(f.image) for f in frames]
    # Each response's frames in order, none twice (a late consumer may miss some: the reader
    # keeps the newest), and the server's next response after the reconnect starts again.
    steps = np.diff(numbers)
    assert np.all(steps != 0) and np.any(steps < 0), numbers
    assert stats.reconnects >= 1 and stats.gaps and "stopped giving frames" in stats.gaps[0].reason


# ----------------------------------------------------------------------------- files -----------
@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stream") / "video.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), VIDEO_FPS, (W, H))
    for i in range(N_FRAMES):
        out.write(make_image(i))
    out.release()
    return path


def test_file_played_in_real_time_at_its_own_rate(video):
    with LiveSource(video) as src:
        frames = list(src)
        stats = src.stats()
    assert src.fps == VIDEO_FPS and stats.state == "ended"
    assert [frame_number(f.image) for f in frames] == [f.index for f in frames]
    assert frames[-1].index == N_FRAMES - 1 and stats.received == N_FRAMES
    assert_paced(frames, VIDEO_FPS)


def test_file_not_in_real_time_loses_no_frame_to_a_slow_consumer(video):
    with LiveSource(video, realtime=False, loop=True) as src:
        frames = []
        for f in src:
            frames.append(f)
            time.sleep(0.005)
            if len(frames) == N_FRAMES + 3:
                break
        stats = src.stats()
    assert [f.index for f in frames] == list(range(N_FRAMES + 3))  # looped, numbers go on
    assert [frame_number(f.image) for f in frames[N_FRAMES:]] == [0, 1, 2]
    assert stats.dropped == 0


def test_folder_with_a_corrupt_image_goes_on(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), make_image(i))
    (tmp_path / "001.png").write_bytes(b"not a png")
    with LiveSource(tmp_path, realtime=False) as src:
        frames = list(src)
        stats = src.stats()
    assert [f.image is None for f in frames] == [False, True, False]
    assert "cannot decode" in frames[1].error and (frames[1].width, frames[1].height) == (W, H)
    assert (stats.received, stats.decoded, stats.corrupt) == (3, 2, 1)


def test_server_for_a_file_plays_it_at_its_frame_rate(video):
    server = StreamServer.for_source(str(video), port=0, wait_for_client=True)
    with server.start(), LiveSource(server.address) as src:
        frames = collect_until_last(src, N_FRAMES)
        assert server.wait(DEADLINE_S)
        stats = src.stats()
    assert_every_frame_accounted(frames, stats, N_FRAMES)
    assert [frame_number(f.image) for f in frames] == [f.index for f in frames]
    assert_paced(frames, VIDEO_FPS)


# ----------------------------------------------------------------------------- CLI -------------
def test_stream_command_serves_a_file(video):
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    cmd = [sys.executable, "-m", "lapsight.cli", "stream", "--source", str(video), "--port", "0"]
    proc = subprocess.Popen(
        [*cmd, "--loop", "--jpeg-quality", "80"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        assert wait_until(lambda: any("serving" in ln for ln in lines), 20.0), lines
        address = re.search(r"on (tcp://127\.0\.0\.1:\d+)", " ".join(lines)).group(1)
        with LiveSource(address) as src:
            (frame,) = collect(src, 1)
        assert frame.image.shape == (H, W, 3) and frame.error is None
        assert wait_until(lambda: any("disconnected" in ln for ln in lines))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        reader.join(timeout=5)
    text = "".join(lines)
    assert re.search(r"client 127\.0\.0\.1:\d+ connected", text)
    assert re.search(r"client 127\.0\.0\.1:\d+ disconnected \(it closed the connection\)", text)


def test_stream_command_with_a_missing_source_is_one_line(tmp_path, capsys):
    assert cli("stream", "--source", tmp_path / "nothing.avi", "--port", "0") == 1
    err = capsys.readouterr().err
    assert "nothing.avi: no such file" in err and "Traceback" not in err


def test_closing_a_prefetching_file_source_stops_its_decoder_first(video):
    """A consumer that still holds the iterator (its clean-up not yet run) when the source is
    closed: the decoding thread is stopped and joined before the capture is released (released
    under a read, OpenCV crashed `lapsight track` stopped by a signal: exit -11)."""
    from lapsight.sources.video import FrameSource

    for _ in range(5):
        src = FrameSource(video, prefetch=4)
        frames = iter(src)
        assert next(frames).index == 0
        src.close()
        assert src._reader is None
        assert not any(t.name == "lapsight-decode" for t in threading.enumerate())
        del frames  # the generator's own clean-up, after the close: nothing left to do


@pytest.mark.skipif(not jpeg.available(), reason="the cropped JPEG decoder is not built")
def test_the_reader_decodes_the_hinted_regions_ahead_and_most_of_a_frame_whole():
    """With "roi" decoding the reader decodes the regions hinted for the next frame before it
    hands it over; hints covering at least WHOLE_SHARE of the frame (a search of the whole
    workspace) are decoded whole, straight into the image."""
    ready, step = threading.Event(), Lockstep()

    def talk(conn):
        assert ready.wait(DEADLINE_S)  # the source is set to decode in part first
        for i in range(2):
            conn.sendall(packet(i))
            step.wait()
        time.sleep(DEADLINE_S)

    small = (0, 0, W // 4, H // 4)
    with RawServer(talk) as peer, LiveSource(peer.address) as src:
        src.use_decode("roi", whole_fps=0.0)  # as the station sets it: no frame whole for a view
        src.hint([small])
        ready.set()
        (first,) = collect(src, 1)
        assert WHOLE_SHARE <= 0.75
        src.hint([(0, 0, W, H * 3 // 4)])  # three quarters of it (not all its tiles)
        step.took()
        (second,) = collect(src, 1)
        step.took()
    assert first.region is not None and second.region is not None
    assert first.region.covered(*small) and not first.region.whole
    assert second.region.whole
    whole = decode_jpeg(encode_jpeg(make_image(1), 90))[0]
    assert whole is not None and np.array_equal(second.image, whole)


@pytest.mark.skipif(not jpeg.available(), reason="the cropped JPEG decoder is not built")
def test_a_source_made_not_started_decodes_its_first_frame_as_the_consumer_set():
    """``start=False``: the capture thread reads nothing until :meth:`LiveSource.start`, so a
    sender that sends at once (no gate) has its first frame decoded in part, as set before the
    start (the station's order: ``lapsight live`` makes its sources so)."""
    done = threading.Event()

    def talk(conn):
        conn.sendall(packet(0))
        assert done.wait(DEADLINE_S)

    small = (0, 0, W // 4, H // 4)
    with RawServer(talk) as peer, LiveSource(peer.address, start=False) as src:
        src.use_decode("roi", whole_fps=0.0)
        src.hint([small])
        src.start()
        src.start()  # once only
        (first,) = collect(src, 1)
        done.set()
    assert first.index == 0
    assert first.region is not None and first.region.covered(*small) and not first.region.whole


def test_a_source_closed_before_it_started_lets_its_connection_go(video):
    """A source made with ``start=False`` and closed unstarted (a station that failed to set
    up) closes what it had opened: the sender sees the connection end, a file source ends, and
    a start after the close reads nothing."""

    def talk(conn):
        conn.settimeout(DEADLINE_S)
        return conn.recv(1)  # b"" once the peer has closed

    with RawServer(talk) as peer:
        src = LiveSource(peer.address, start=False)
        src.close()
        assert wait_until(lambda: bool(peer.outcomes))  # the script returns once we close
        assert peer.outcomes == [b""]
        src.start()
        assert src.latest(timeout=0.0) is None
    with LiveSource(video, realtime=False, start=False) as fsrc:
        fsrc.close()
        assert fsrc.latest(timeout=None) is None
        assert fsrc.stats().state == "closed"
