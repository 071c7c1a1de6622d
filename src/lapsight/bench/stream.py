"""``lapsight bench stream``: the TCP JPEG stream on loopback, sender and reader on this machine.

Per resolution, on frames of the synthetic suturing session: the JPEG size and the time to
encode and decode one frame; with the sender encoding as fast as it can, the frames per second
the reader receives and those it decodes (the newest each time) for a consumer that takes every
frame it can, the station's work left out; and, paced at ``fps``, the latency from the capture
timestamp to the decoded image in the reader (encode + send + receive + decode), with the
frames dropped or missing.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.bench.results import Summary
from lapsight.bench.stats import machine
from lapsight.sources.live import LiveSource
from lapsight.sources.protocol import encode_jpeg
from lapsight.sources.stream import StreamServer
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import build
from lapsight.synthetic.scene import default_rig

DISTINCT_FRAMES = 8  # rendered per resolution, spread over the session, then cycled


@dataclass(frozen=True, slots=True)
class StreamRun:
    """One run of the stream: what was sent, received and taken, and how fast and late."""

    frames_sent: int
    frames_received: int
    frames_taken: int  # by the reader, the newest each time
    dropped: int
    missing: int
    corrupt: int
    received_fps: float  # 0 when fewer than two frames came
    decoded_fps: float
    mbit_per_s: float
    latency: Summary  # capture timestamp to the decoded image, ms


@dataclass(frozen=True, slots=True)
class StreamRow:
    """One resolution: the JPEG's size and cost, and the two runs."""

    resolution: str  # "640x480"
    jpeg_kib_median: float
    encode: Summary  # ms per frame
    decode: Summary
    as_fast_as_possible: StreamRun  # the sender encoding flat out
    paced: StreamRun  # the sender paced at the bench's fps


@dataclass(frozen=True, slots=True)
class StreamBench:
    """What ``lapsight bench stream`` measured, one row per resolution."""

    benchmark: str  # "stream"
    scenario: str
    jpeg_quality: int
    seconds: float  # each run's length
    paced_fps: float
    machine: dict[str, object]
    results: tuple[StreamRow, ...]


def _frames(w: int, h: int, seed: int) -> list[np.ndarray]:
    rig = default_rig(w, h)
    renderer = Renderer(rig, seed=seed)
    scenario = build("suturing", rig, seed)
    rng = np.random.default_rng(seed)
    times = np.linspace(0.0, scenario.duration_s, DISTINCT_FRAMES, endpoint=False)
    return [renderer.render(scenario.poses_at(t), scenario.thread_at(t), rng)[0] for t in times]


def _for(images: list[np.ndarray], seconds: float, fps: float | None) -> Iterator[np.ndarray]:
    """The images cycled for ``seconds`` (at ``fps`` when given, else as fast as taken)."""
    if fps is not None:
        yield from itertools.islice(itertools.cycle(images), round(seconds * fps))
        return
    end = time.monotonic() + seconds
    for img in itertools.cycle(images):
        if time.monotonic() >= end:
            return
        yield img


def _run(images, quality: int, seconds: float, fps: float | None) -> StreamRun:
    server = StreamServer(
        _for(images, seconds, fps),
        port=0,
        jpeg_quality=quality,
        realtime=fps is not None,
        fps=fps,
        wait_for_client=True,
    )
    frames = []
    with server.start(), LiveSource(server.address, idle_timeout_s=None) as src:
        while not (server.wait(0) and src.stats().state != "live"):
            f = src.latest(timeout=0.5)
            if f is not None:
                frames.append(f)
        while (f := src.latest(timeout=0.1)) is not None:
            frames.append(f)
        stats = src.stats()
    sent = server.stats()
    good = [f for f in frames if f.image is not None]
    span = good[-1].received_time_s - good[0].received_time_s if len(good) > 1 else 0.0
    return StreamRun(
        frames_sent=sent.frames_captured,
        frames_received=stats.received,
        frames_taken=len(frames),
        dropped=stats.dropped,
        missing=stats.missing,
        corrupt=stats.corrupt,
        received_fps=(stats.received - 1) / span if span > 0 else 0.0,
        decoded_fps=(len(good) - 1) / span if span > 0 else 0.0,
        mbit_per_s=8e-6 * sent.bytes_encoded / seconds,
        latency=Summary.of([1e3 * f.latency_s for f in good]),
    )


def bench_stream(
    resolutions: Sequence[tuple[int, int]],
    jpeg_quality: int = 85,
    seconds: float = 4.0,
    fps: float = 25.0,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> StreamBench:
    """Measure, each resolution in turn."""
    rows: list[StreamRow] = []
    for w, h in resolutions:
        if progress:
            progress(f"{w}x{h}: rendering {DISTINCT_FRAMES} frames")
        images = _frames(w, h, seed)
        enc_ms, dec_ms, sizes = [], [], []
        for img in images * 3:
            t0 = time.perf_counter()
            jpeg = encode_jpeg(img, jpeg_quality)
            t1 = time.perf_counter()
            cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            t2 = time.perf_counter()
            enc_ms.append(1e3 * (t1 - t0))
            dec_ms.append(1e3 * (t2 - t1))
            sizes.append(len(jpeg) / 1024)
        if progress:
            progress(f"{w}x{h}: as fast as it goes, {seconds:g} s")
        fastest = _run(images, jpeg_quality, seconds, None)
        if progress:
            progress(f"{w}x{h}: paced at {fps:g} fps, {seconds:g} s")
        paced = _run(images, jpeg_quality, seconds, fps)
        rows.append(
            StreamRow(
                resolution=f"{w}x{h}",
                jpeg_kib_median=float(np.median(sizes)),
                encode=Summary.of(enc_ms),
                decode=Summary.of(dec_ms),
                as_fast_as_possible=fastest,
                paced=paced,
            )
        )
    return StreamBench(
        benchmark="stream",
        scenario="suturing",
        jpeg_quality=jpeg_quality,
        seconds=seconds,
        paced_fps=fps,
        machine=machine(),
        results=tuple(rows),
    )
