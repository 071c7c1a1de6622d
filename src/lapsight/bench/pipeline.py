"""``lapsight bench pipeline``: what a user waits for, whole processes against the decoding floor.

Every figure here is a **whole process**, started and waited for as a user runs it (Python's
start-up, the imports, the compiled kernels, the pad pose, the second pass and the CSV
included), timed by its wall clock, median of ``repeat`` runs taken in turn so that a busy
moment of the machine falls on every command alike:

1. **Throughput** on each clip (``synth --scenario suturing --seed 0`` at 640x480, 1280x720 and
   1920x1080, and a ``box-edges`` clip of at least 60 s): the plain OpenCV read loop
   (``cv2.VideoCapture(...).read()`` to the end, one Python thread: the *decode-only floor*),
   then ``lapsight track`` with its defaults (3D and the smoother included) for each
   ``--decode``: ``opencv`` (the old path), ``full`` and ``roi``. The ratio is the floor's
   time over the command's: above 1.0 the whole tracking run is faster than decoding alone.
2. **The same trajectory**: ``roi`` against ``full`` on every clip (the same decoder, so the
   corners must be equal), and ``opencv`` against ``full`` (another decoder: FFmpeg's pixels).
3. **Start-up**: ``lapsight track`` on a 1-frame 1280x720 clip, the kernels warm (built ahead of
   time, else in numba's cache; one run first, not counted).
4. **The live station** (in this process, as ``lapsight live`` runs it): the highest input
   rate with no frame lost at 1920x1080 and 1280x720, decoding ``roi`` and ``full``, and how
   many boxes at 25 fps one process keeps up with. The senders run on the same machine and
   send the clip's JPEGs as they are (encoding 1080p frames at 150 fps would take both cores).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lapsight.bench.results import OMIT_IF_NONE
from lapsight.bench.stats import machine
from lapsight.bench.track import ensure_session

#: (scenario, width, height, seconds): the clips of the throughput part.
CLIPS: tuple[tuple[str, int, int, float | None], ...] = (
    ("suturing", 640, 480, None),
    ("suturing", 1280, 720, None),
    ("suturing", 1920, 1080, None),
    ("box-edges", 1280, 720, 60.0),
)
MODES = ("opencv", "full", "roi")
QUALITY = 85  # lapsight synth's default

# The decode-only floor: OpenCV's read loop over the whole file, one Python thread.
_DECODE_ONLY = (
    "import sys, cv2\n"
    "cap = cv2.VideoCapture(sys.argv[1])\n"
    "n = 0\n"
    "while cap.read()[0]:\n"
    "    n += 1\n"
    "print(n)\n"
)


@dataclass(frozen=True, slots=True)
class ProcessRuns:
    """Whole-process runs of one command: each run's wall and CPU time (s, the process and
    its threads, user + system), their medians, and frames a second at the median wall."""

    wall_s: tuple[float, ...]
    cpu_s: tuple[float, ...]
    median_s: float
    median_cpu_s: float
    fps: float


@dataclass(frozen=True, slots=True)
class Agreement:
    """Two trajectories of one clip row by row: rows compared, rows whose status differs, the
    largest corner difference (px) and tip difference (mm) where both have one, and each
    one's detection rate against the truth (visible band-frames called detected)."""

    rows: int
    status_differs: int
    corner_max_px: float
    tip_max_mm: float
    detection_rate: tuple[float, float]
    identical: bool  # the two CSV files are byte for byte the same


@dataclass(frozen=True, slots=True)
class ClipPipeline:
    """One clip: its frames, the floor's runs, each decode mode's runs, the ratio (floor time
    over the mode's), the ``roi`` decoding's share of pixels decoded and the frames where the
    tracker needed more than was decoded ahead, and the agreements."""

    clip: str
    resolution: str
    frames: int
    seconds: float
    decode_only: ProcessRuns
    track: dict[str, ProcessRuns]
    ratio: dict[str, float]
    roi_decoded_share: float
    roi_misses: int
    roi_vs_full: Agreement
    opencv_vs_full: Agreement


@dataclass(frozen=True, slots=True)
class Startup:
    """``lapsight track`` on a 1-frame clip (the kernels warm), and ``python -c 'import
    cv2'`` beside it: the part of any OpenCV program's start."""

    resolution: str
    track: ProcessRuns
    python_cv2: ProcessRuns


@dataclass(frozen=True, slots=True)
class LiveRun:
    """Live stations on loopback for ``seconds``: ``streams`` boxes at ``fps`` each, frames of
    ``size`` decoded ``decode``; every box's frames sent, processed and lost (dropped for a
    newer one, or never sent), and whether none was lost."""

    size: str
    decode: str
    fps: float
    streams: int
    sent: tuple[int, ...]
    processed: tuple[int, ...]
    lost: tuple[int, ...]

    @property
    def kept_up(self) -> bool:
        return all(p >= s for p, s in zip(self.processed, self.sent, strict=True)) and not any(
            self.lost
        )


@dataclass(frozen=True, slots=True)
class LivePipeline:
    """The live part: per size and decode mode the highest input rate at which one station
    processed every frame (None: not even the lowest), and per size the most boxes at 25 fps
    that one process keeps up with (``lapsight live`` with several boxes), with every run.
    ``sender``: where the frames came from."""

    highest_fps: dict[str, dict[str, float | None]]
    streams_at_25: dict[str, int]
    runs: tuple[LiveRun, ...]
    sender: str = (
        "on the same machine: the clip's JPEGs (quality 85) sent as they are over loopback TCP, "
        "one sender thread per box, paced at the rate"
    )


@dataclass(frozen=True, slots=True)
class PipelineBench:
    """``lapsight bench pipeline``'s result (module docstring): ``repeat`` runs per figure."""

    repeat: int
    clips: tuple[ClipPipeline, ...]
    startup: Startup
    live: LivePipeline | None = field(default=None, metadata=OMIT_IF_NONE)
    whole_process: bool = True
    machine: dict[str, Any] = field(default_factory=machine)


def _lapsight() -> list[str]:
    """The command that runs this installation's CLI."""
    return [sys.executable, "-m", "lapsight.cli"]


def _run(cmd: Sequence[str]) -> tuple[float, float]:
    """Run ``cmd`` to its end: (wall s, CPU s of the child). A failure is raised with its
    output (a benchmark of a failing command measures nothing)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(list(cmd), capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} failed ({proc.returncode}):\n"
            f"{proc.stdout[-2000:]}{proc.stderr[-2000:]}"
        )
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _runs(walls: list[float], cpus: list[float], frames: int) -> ProcessRuns:
    med = float(np.median(walls))
    return ProcessRuns(
        tuple(round(w, 4) for w in walls),
        tuple(round(c, 4) for c in cpus),
        round(med, 4),
        round(float(np.median(cpus)), 4),
        round(frames / med, 2) if med > 0 else float("nan"),
    )


def agreement(a: Path, b: Path, truth: Path) -> Agreement:
    """:class:`Agreement` of the trajectories ``a`` and ``b`` of a session with ``truth``."""
    from lapsight.formats import read_trajectory
    from lapsight.pipeline import truth_agreement

    ta, tb = read_trajectory(a), read_trajectory(b)
    pairs = zip(tb.frame, tb.instrument, strict=True)
    key = {(int(f), str(n)): i for i, (f, n) in enumerate(pairs)}
    rows = differs = 0
    corner, tip = 0.0, 0.0
    for i in range(len(ta)):
        j = key.get((int(ta.frame[i]), str(ta.instrument[i])))
        if j is None:
            differs += 1
            continue
        rows += 1
        differs += ta.status[i] != tb.status[j]
        if ta.corners_px is not None and tb.corners_px is not None:
            d = np.abs(ta.corners_px[i] - tb.corners_px[j])
            if np.isfinite(d).any():
                corner = max(corner, float(np.nanmax(d)))
        d = np.abs(ta.xyz_mm[i] - tb.xyz_mm[j])
        if np.isfinite(d).any():
            tip = max(tip, float(np.nanmax(d)))
    differs += max(len(tb) - rows, 0)
    rate_a = truth_agreement(a, truth)["detection_rate"]
    rate_b = truth_agreement(b, truth)["detection_rate"]
    return Agreement(
        rows,
        int(differs),
        round(corner, 6),
        round(tip, 6),
        (round(float(rate_a), 6), round(float(rate_b), 6)),
        a.read_bytes() == b.read_bytes(),
    )


def _roi_stats(session: Path) -> tuple[float, int]:
    """The ``roi`` decoding's share of the pixels decoded and its misses, in this process."""
    from lapsight.pipeline import track_video
    from lapsight.rig import load_rig

    rig = load_rig(session / "rig.toml")
    with tempfile.TemporaryDirectory() as tmp:
        res = track_video(session / "video.avi", rig, Path(tmp) / "t.csv", decode="roi")
    px = rig.camera.width * rig.camera.height * max(res.frames, 1)
    return round(res.decoded_px / px, 4), res.decode_misses


def bench_clip(
    session: Path, label: str, repeat: int, work: Path, progress: Callable[[str], None]
) -> ClipPipeline:
    """:class:`ClipPipeline` of the rendered ``session``."""
    import cv2

    video, rig = session / "video.avi", session / "rig.toml"
    cap = cv2.VideoCapture(str(video))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    size = f"{int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))}x{int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}"
    cap.release()
    commands: dict[str, list[str]] = {
        "decode_only": [sys.executable, "-c", _DECODE_ONLY, str(video)]
    }
    for mode in MODES:
        out = work / f"{label}-{mode}.csv"
        commands[mode] = [
            *_lapsight(), "track", str(video), "--rig", str(rig), "--out", str(out),
            "--decode", mode,
        ]  # fmt: skip
    walls: dict[str, list[float]] = {k: [] for k in commands}
    cpus: dict[str, list[float]] = {k: [] for k in commands}
    for r in range(repeat):
        for name, cmd in commands.items():
            progress(f"{label}: run {r + 1} of {repeat}, {name}")
            w, c = _run(cmd)
            walls[name].append(w)
            cpus[name].append(c)
    floor = _runs(walls["decode_only"], cpus["decode_only"], frames)
    track = {m: _runs(walls[m], cpus[m], frames) for m in MODES}
    progress(f"{label}: comparing the trajectories")
    truth = session / "truth.csv"
    full = work / f"{label}-full.csv"
    share, misses = _roi_stats(session)
    return ClipPipeline(
        clip=label,
        resolution=size,
        frames=frames,
        seconds=round(frames / fps, 2),
        decode_only=floor,
        track=track,
        ratio={m: round(floor.median_s / track[m].median_s, 3) for m in MODES},
        roi_decoded_share=share,
        roi_misses=misses,
        roi_vs_full=agreement(work / f"{label}-roi.csv", full, truth),
        opencv_vs_full=agreement(work / f"{label}-opencv.csv", full, truth),
    )


def one_frame_clip(session: Path, out: Path) -> Path:
    """A copy of ``session``'s first frame as a 1-frame Motion-JPEG AVI (its JPEG as it is,
    remuxed by PyAV), with the session's rig beside it."""
    import av

    out.mkdir(parents=True, exist_ok=True)
    clip = out / "video.avi"
    with av.open(str(session / "video.avi")) as src:
        ist = src.streams.video[0]
        with av.open(str(clip), "w") as dst:
            ost = dst.add_stream_from_template(ist)
            for pkt in src.demux(ist):
                if pkt.size == 0:
                    continue
                pkt.stream = ost
                dst.mux(pkt)
                break
    (out / "rig.toml").write_bytes((session / "rig.toml").read_bytes())
    return clip


def bench_startup(
    session: Path, repeat: int, work: Path, progress: Callable[[str], None]
) -> Startup:
    """:class:`Startup` on the first frame of ``session``."""
    clip = one_frame_clip(session, work / "one-frame")
    track = [
        *_lapsight(), "track", str(clip), "--rig", str(clip.with_name("rig.toml")),
        "--out", str(work / "one-frame.csv"),
    ]  # fmt: skip
    cv2_only = [sys.executable, "-c", "import cv2"]
    progress("start-up: a first run (the kernels warmed, not counted)")
    _run(track)
    walls: dict[str, list[float]] = {"track": [], "cv2": []}
    cpus: dict[str, list[float]] = {"track": [], "cv2": []}
    for r in range(repeat):
        progress(f"start-up: run {r + 1} of {repeat}")
        for name, cmd in (("track", track), ("cv2", cv2_only)):
            w, c = _run(cmd)
            walls[name].append(w)
            cpus[name].append(c)
    import cv2

    cap = cv2.VideoCapture(str(clip))
    size = f"{int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))}x{int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}"
    cap.release()
    return Startup(
        size, _runs(walls["track"], cpus["track"], 1), _runs(walls["cv2"], cpus["cv2"], 1)
    )


#: The live part's input rates (fps) and box counts tried, in turn, up to the first that loses
#: a frame.
LIVE_RATES = (25, 50, 75, 100, 150, 200, 300)
LIVE_STREAMS = (1, 2, 3, 4, 6, 8)


def _jpegs(session: Path) -> list[bytes]:
    """The session's frames as the AVI holds them: JPEGs."""
    import av

    with av.open(str(session / "video.avi")) as c:
        return [bytes(p) for p in c.demux(c.streams.video[0]) if p.size]


def live_run(
    jpegs: Sequence[bytes],
    rig_path: Path,
    decode: str,
    fps: float,
    streams: int,
    seconds: float,
    sessions: Path,
) -> LiveRun:
    """``streams`` stations of one process, each fed ``jpegs`` (cycled) at ``fps`` for
    ``seconds`` by its own loopback sender; waits until the senders are done and the stations
    have processed what they will (nothing new for half a second: an event, not a deadline on
    the figures)."""
    from lapsight.live.station import Station, StationConfig
    from lapsight.rig import load_rig
    from lapsight.sources.jpeg import decode_full
    from lapsight.sources.live import LiveSource
    from lapsight.sources.stream import StreamServer

    rig = load_rig(rig_path)
    n = max(round(fps * seconds), 1)
    first = decode_full(jpegs[0])
    go = threading.Event()  # the senders' first frame waits for every station to be running

    def frames():
        go.wait()
        for i in range(n):
            yield jpegs[i % len(jpegs)]

    boxes = []
    for k in range(streams):
        server = StreamServer(frames(), port=0, realtime=True, fps=fps, wait_for_client=True)
        server.start()
        source = LiveSource(f"tcp://127.0.0.1:{server.port}", idle_timeout_s=None)
        cfg = StationConfig(
            sessions_dir=sessions / f"box{k}", decode=decode, station=f"bench-box-{k}"
        )
        station = Station(source, rig, cfg).prepare(first)
        boxes.append((server, source, station))
    try:
        for _server, _source, station in boxes:
            station.start()
        go.set()
        for server, _source, _station in boxes:
            server.wait(timeout=seconds + 120.0)
        last, still = -1, 0
        while still < 5:
            time.sleep(0.1)
            total = sum(st.frames for _, _, st in boxes)
            still = still + 1 if total == last else 0
            last = total
        stats = [src.stats() for _, src, _ in boxes]
        processed = tuple(st.frames for _, _, st in boxes)
    finally:
        for server, source, station in boxes:
            station.stop()
            server.close()
            source.close()
    W, H = rig.camera.width, rig.camera.height
    return LiveRun(
        f"{W}x{H}",
        decode,
        float(fps),
        streams,
        tuple(n for _ in boxes),
        processed,
        tuple(s.dropped + s.missing for s in stats),
    )


def bench_live_pipeline(
    cache: Path,
    sizes: Sequence[tuple[int, int]] = ((1920, 1080), (1280, 720)),
    rates: Sequence[float] = LIVE_RATES,
    streams: Sequence[int] = LIVE_STREAMS,
    seconds: float = 4.0,
    progress: Callable[[str], None] = lambda msg: None,
) -> LivePipeline:
    """:class:`LivePipeline`: the highest rate of one station at each of ``sizes`` (``roi`` and
    ``full``), and the most boxes at 25 fps (``roi``), ``seconds`` per run."""
    runs: list[LiveRun] = []
    highest: dict[str, dict[str, float | None]] = {}
    most: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="lapsight-bench-live-") as tmp:
        for w, h in sizes:
            session = ensure_session(cache, "suturing", w, h, 8.0, QUALITY, progress)
            jpegs = _jpegs(session)
            label = f"{w}x{h}"
            highest[label] = {}
            for decode in ("roi", "full"):
                best = None
                for fps in rates:
                    progress(f"live {label}, {decode}: {fps:g} fps")
                    run = live_run(jpegs, session / "rig.toml", decode, fps, 1, seconds, Path(tmp))
                    runs.append(run)
                    if not run.kept_up:
                        break
                    best = float(fps)
                highest[label][decode] = best
            kept = 0
            for k in streams:
                progress(f"live {label}: {k} boxes at 25 fps")
                run = live_run(jpegs, session / "rig.toml", "roi", 25.0, k, 2 * seconds, Path(tmp))
                runs.append(run)
                if not run.kept_up:
                    break
                kept = k
            most[label] = kept
    return LivePipeline(highest, most, tuple(runs))


def bench_pipeline(
    cache: Path,
    repeat: int = 3,
    clips: Sequence[tuple[str, int, int, float | None]] = CLIPS,
    startup_repeat: int = 5,
    startup_size: tuple[int, int] = (1280, 720),
    live: bool = True,
    progress: Callable[[str], None] = lambda msg: None,
) -> PipelineBench:
    """The figures of the module docstring, the clips rendered into ``cache`` when missing;
    the start-up on the first frame of a suturing clip of ``startup_size``."""
    results = []
    with tempfile.TemporaryDirectory(prefix="lapsight-bench-pipeline-") as tmp:
        work = Path(tmp)
        for scenario, w, h, seconds in clips:
            session = ensure_session(cache, scenario, w, h, seconds, QUALITY, progress)
            label = f"{scenario}-{w}x{h}"
            results.append(bench_clip(session, label, repeat, work, progress))
        sw, sh = startup_size
        first = ensure_session(cache, "suturing", sw, sh, 1.0, QUALITY, progress)
        startup = bench_startup(first, startup_repeat, work, progress)
    live_part = bench_live_pipeline(cache, progress=progress) if live else None
    env_threads = os.environ.get("OPENCV_FOR_THREADS_NUM")
    info = machine()
    if env_threads:
        info["opencv_for_threads_num"] = env_threads
    return PipelineBench(repeat, tuple(results), startup, live_part, machine=info)
