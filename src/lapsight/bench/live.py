"""``lapsight bench live``: the live station end to end on loopback, as a camera beside the box
would feed it: frames JPEG-encoded by a :class:`~lapsight.sources.stream.StreamServer`, sent
over TCP, read by a :class:`~lapsight.sources.live.LiveSource`, processed by the
:class:`~lapsight.live.station.Station` (tracking, 3D, feedback, the dashboard's view).

1. **The paper's Figure 9** (speed and detection rate against JPEG compression): the synthetic
   suturing session at 1920x1080 (its first 8 s, rendered at JPEG 100 and re-encoded by the
   sender at each quality), sent as fast as the sender encodes; the frames per second the
   station processes (it takes the newest frame each time) and the detection rate (``detected``
   among the processed band-frames whose band is ``visible`` in the truth).
2. **Latency** at 25 fps and 1920x1080, paced like a camera: capture timestamp to the frame's
   result (median, p99), the same for the frames that raised a feedback event, capture to the
   frame's 3D readout (the window smoother's tip, 3 frames later), and the frames dropped or
   missed.
3. **The highest input rate with no drops**, per resolution: the sender paced at increasing
   rates; a rate counts when the station processed every frame sent.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lapsight.bench.results import Summary
from lapsight.bench.stats import machine
from lapsight.bench.track import ensure_session

QUALITIES = (10, 20, 30, 40, 50, 60, 70, 80, 90, 100)
RATES = (25, 50, 75, 100, 150, 200, 300)
RATE_SIZES = ((640, 480), (1280, 720), (1920, 1080))


@dataclass(frozen=True, slots=True)
class LiveRun:
    """One run of the station on loopback: the frames sent, processed and lost, the rate and
    the latencies (None when no frame had one)."""

    sent: int
    processed: int
    dropped: int  # received but never taken (a newer frame came first)
    missing: int  # skipped by the sender (gaps in its numbering)
    fps_processed: float | None
    latency_ms: Summary | None  # capture to the frame's result
    event_latency_ms: Summary | None  # the same, for the frames that raised a feedback event
    # The 3D readout (tips, trails, the live trajectory): capture to the frame's smoothed tip,
    # StationConfig.lag_frames processed frames later.
    readout_latency_ms: Summary | None

    @property
    def lost(self) -> int:
        """The frames the station never saw, dropped or missing."""
        return self.dropped + self.missing


@dataclass(frozen=True, slots=True)
class Figure9Run(LiveRun):
    """A run of Figure 9, with its detection rate: ``detected`` among the processed
    band-frames whose band is ``visible`` in the truth (None when none is)."""

    detection_rate: float | None


@dataclass(frozen=True, slots=True)
class MaxRate:
    """The highest paced rate one size took with no frame lost, and every rate tried."""

    highest_fps_without_drops: int | None  # None: not even the first rate
    runs: dict[str, LiveRun]  # by rate, "25"


@dataclass(frozen=True, slots=True)
class LiveBench:
    """What ``lapsight bench live`` measured."""

    benchmark: str  # "live"
    machine: dict[str, object]
    figure9: dict[str, Figure9Run]  # by JPEG quality, "10" ... "100"
    latency: dict[str, LiveRun]  # by size, "1920x1080"
    max_rate: dict[str, MaxRate]  # by size


def _frames(session: Path) -> list[np.ndarray]:
    from lapsight.sources.video import FrameSource

    with FrameSource(session / "video.avi") as src:
        return [fr.image for fr in src if fr.image is not None]


def _cycled(frames: list[np.ndarray], n: int) -> Iterator[np.ndarray]:
    for i in range(n):
        yield frames[i % len(frames)]


def _station(frames, rig, quality: int, fps: float | None, n: int, sessions: Path):
    from lapsight.live.station import Station, StationConfig
    from lapsight.sources.live import LiveSource
    from lapsight.sources.stream import StreamServer

    server = StreamServer(
        _cycled(frames, n),
        port=0,
        jpeg_quality=quality,
        realtime=fps is not None,
        fps=fps,
        wait_for_client=True,
    ).start()
    source = LiveSource(f"tcp://127.0.0.1:{server.port}", idle_timeout_s=None)
    station = Station(source, rig, StationConfig(sessions_dir=sessions)).prepare(frames[0])
    station.latency_log = []
    station.readout_log = []
    station.status_log = []
    return server, source, station


def _run(frames, rig, quality, fps, n, sessions, status_log: list | None = None) -> LiveRun:
    """Send ``n`` frames; wait until the station has processed what it will; the figures.
    ``status_log``, when given, receives the station's (frame index, 2D statuses) of each
    processed frame."""
    server, source, station = _station(frames, rig, quality, fps, n, sessions)
    t0 = time.monotonic()
    station.start()
    server.wait(timeout=n / (fps or 50.0) + 60.0)
    # The last frames: wait until nothing new is processed for a moment.
    last, still = -1, 0
    while still < 5:
        time.sleep(0.1)
        still = still + 1 if station.frames == last else 0
        last = station.frames
    wall = time.monotonic() - t0 - 0.5
    stats = source.stats()
    station.stop()
    server.close()
    lat = [x[0] for x in station.latency_log]
    ev = [x[0] for x in station.latency_log if x[1]]
    if status_log is not None:
        status_log.extend(station.status_log)
    return LiveRun(
        sent=n,
        processed=station.frames,
        dropped=stats.dropped,
        missing=stats.missing,
        fps_processed=station.frames / wall if wall > 0 else None,
        latency_ms=Summary.maybe(lat),
        event_latency_ms=Summary.maybe(ev),
        readout_latency_ms=Summary.maybe(station.readout_log),
    )


def _figure9(
    run: LiveRun, status_log: list, truth: Mapping[tuple[int, str], str], n_frames: int
) -> Figure9Run:
    """The run with its detection rate, from the statuses of the frames it processed (the
    sender cycles ``n_frames`` frames, so its index modulo that is the truth's frame)."""
    visible = detected = 0
    for index, st in status_log:
        f = index % n_frames
        for name, status in st.items():
            if truth.get((f, name)) == "visible":
                visible += 1
                detected += status == "detected"
    figures: dict[str, Any] = {f.name: getattr(run, f.name) for f in dataclasses.fields(run)}
    return Figure9Run(**figures, detection_rate=detected / visible if visible else None)


def bench_live(
    cache: Path,
    qualities: Sequence[int] = QUALITIES,
    rates: Sequence[int] = RATES,
    rate_seconds: float = 4.0,
    latency_seconds: float = 30.0,
    progress: Callable[[str], None] = lambda s: None,
    *,
    size: tuple[int, int] = (1920, 1080),
    session_seconds: float = 8.0,
    rate_sizes: Sequence[tuple[int, int]] = RATE_SIZES,
) -> LiveBench:
    """Run the benchmark. ``size`` is Figure 9's and the latency's, ``session_seconds`` how
    much of the session is sent (cycled); with the other keywords they make it smaller (the
    tests' runs), the CLI keeps the defaults."""
    import cv2

    from lapsight.formats import read_truth
    from lapsight.rig import load_rig

    cv2.setNumThreads(1)
    measured_on = machine()
    figure9: dict[str, Figure9Run] = {}
    latency: dict[str, LiveRun] = {}
    max_rate: dict[str, MaxRate] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sessions = Path(tmp)
        session = ensure_session(cache, "suturing", *size, session_seconds, 100, progress)
        rig = load_rig(session / "rig.toml")
        frames = _frames(session)
        tt = read_truth(session / "truth.csv")
        truth = {
            (int(f), str(n)): str(v)
            for f, n, v in zip(tt.frame, tt.instrument, tt.visibility, strict=True)
        }
        for q in qualities:
            progress(f"figure 9: JPEG quality {q}")
            log: list = []
            run = _run(frames, rig, q, None, len(frames), sessions, status_log=log)
            figure9[str(q)] = _figure9(run, log, truth, len(frames))
        label = f"{size[0]}x{size[1]}"
        progress(f"latency at 25 fps, {label}")
        latency[label] = _run(frames, rig, 85, 25.0, round(25 * latency_seconds), sessions)
        for w, h in rate_sizes:
            s = ensure_session(cache, "suturing", w, h, session_seconds, 85, progress)
            r = load_rig(s / "rig.toml")
            fr = _frames(s)
            best, tried = None, {}
            # The rates in turn, up to the first with a frame lost or left unprocessed.
            for fps in rates:
                progress(f"max rate {w}x{h}: {fps} fps")
                res = _run(fr, r, 85, float(fps), round(fps * rate_seconds), sessions)
                tried[str(fps)] = res
                if res.lost or res.processed < res.sent:
                    break
                best = fps
            max_rate[f"{w}x{h}"] = MaxRate(highest_fps_without_drops=best, runs=tried)
    return LiveBench(
        benchmark="live",
        machine=measured_on,
        figure9=figure9,
        latency=latency,
        max_rate=max_rate,
    )
