#!/usr/bin/env python
"""Where a frame's time goes, in process: the harness behind the README's per-frame figures of
`lapsight bench pipeline`'s section (whole-process figures come from ``bench pipeline`` and
``scripts/ab_track.py``; these are not whole processes).

    processor CLIP   the frame processor (2D and 3D) over the clip's frames decoded beforehand:
                     median ms a frame and median us of measure_band a band, --runs passes
    decode CLIP      libjpeg's cost of a whole frame against the entropy decoding down to the
                     last row (which ROI decoding cannot skip), and OpenCV's
    workers CLIP     lapsight track's own loop (pipeline.track_video) with --decode roi and
                     full on one and two decoding threads, the second pass timed apart
    live CLIP        the live station at --fps (one box, loopback sender): the processor's
                     median ms a frame there, against the same frames decoded beforehand
    boxes CLIP       --boxes stations of one process at --fps (25 by default here), each fed
                     by its own loopback sender for --seconds: the frames each lost, and which

CLIP is a folder of benchmarks/cache (video.avi, rig.toml). For an A/B, run it again with
``PYTHONPATH=<other tree>/src`` (scripts/ab_track.py's docstring builds one), in turn: a busy
machine moves every figure.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _jpegs(clip: Path) -> list[bytes]:
    from lapsight.bench.pipeline import _jpegs as jpegs

    return jpegs(clip)


def processor(clip: Path, runs: int, frames: int) -> None:
    import lapsight.tracking.tracker as tracker_mod
    from lapsight.processing import FrameProcessor
    from lapsight.rig import load_rig
    from lapsight.sources.jpeg import decode_full

    band = tracker_mod.measure_band
    bands: list[float] = []

    def timed(*a, **k):
        t = time.perf_counter()
        out = band(*a, **k)
        bands.append(time.perf_counter() - t)
        return out

    tracker_mod.measure_band = timed  # type: ignore[assignment]
    rig = load_rig(clip / "rig.toml")
    images = [decode_full(j) for j in _jpegs(clip)[:frames]]
    steps: list[float] = []
    for _ in range(runs):
        proc = FrameProcessor.from_rig(rig, images[0])
        for i, image in enumerate(images):
            t = time.perf_counter()
            proc.step(image, i / 25.0)
            steps.append(time.perf_counter() - t)
    print(
        f"{clip.name}: the frame processor {1e3 * np.median(steps):.3f} ms a frame (median of "
        f"{len(steps)}), measure_band {1e6 * np.median(bands):.1f} us a band ({len(bands)})"
    )


def decode(clip: Path, frames: int) -> None:
    import cv2

    from lapsight.sources import jpeg

    data = _jpegs(clip)[:frames]
    info = jpeg.jpeg_info(data[0])
    H, W = info.height, info.width
    out = np.empty((H, W, 3), np.uint8)

    def best(fn) -> float:
        times = []
        for _ in range(3):
            t = time.perf_counter()
            for j in data:
                fn(j)
            times.append((time.perf_counter() - t) / len(data))
        return 1e3 * min(times)

    print(f"{clip.name} ({W}x{H}, {len(data)} JPEGs, best of 3 passes, ms a frame):")
    print(
        f"  libjpeg, the whole frame     {best(lambda j: jpeg._decode(j, out, 0, W, [0, H])):.2f}"
    )
    last = best(lambda j: jpeg._decode(j, out, 0, 64, [H - 16, H]))
    print(f"  libjpeg, the last rows only  {last:.2f} (the entropy decoding of every row)")
    print(
        f"  libjpeg, the first rows only {best(lambda j: jpeg._decode(j, out, 0, W, [0, 16])):.2f}"
    )
    read = best(lambda j: cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR))
    print(f"  cv2.imdecode                 {read:.2f}")


def workers(clip: Path, runs: int) -> None:
    import lapsight.pipeline as pipeline
    from lapsight.rig import load_rig

    rig = load_rig(clip / "rig.toml")
    second = [0.0]
    solve = pipeline._second_pass

    def timed(*a, **k):
        t = time.perf_counter()
        solve(*a, **k)
        second[0] = time.perf_counter() - t

    pipeline._second_pass = timed  # type: ignore[assignment]
    saved = dict(pipeline._WORKERS)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(runs):
            for mode in ("roi", "full"):
                for n in (1, 2):
                    pipeline._WORKERS[mode] = n
                    t = time.perf_counter()
                    res = pipeline.track_video(clip / "video.avi", rig, Path(tmp) / "t.csv",
                                               decode=mode)  # fmt: skip
                    wall = time.perf_counter() - t
                    print(f"{clip.name} run {r + 1}: {mode}, {n} decoding thread(s): {wall:.2f} s "
                          f"(the second pass {second[0]:.2f} s), {res.frames} frames")  # fmt: skip
                    pipeline._WORKERS.update(saved)


def live(clip: Path, fps: float, seconds: float) -> None:
    import lapsight.processing as processing
    from lapsight.bench.pipeline import live_run
    from lapsight.sources.jpeg import decode_full

    step = processing.FrameProcessor.step
    there: list[float] = []

    def timed(self, image, t, need=None):
        t0 = time.perf_counter()
        out = step(self, image, t, need)
        there.append(time.perf_counter() - t0)
        return out

    processing.FrameProcessor.step = timed  # type: ignore[method-assign]
    data = _jpegs(clip)
    with tempfile.TemporaryDirectory() as tmp:
        run = live_run(data, clip / "rig.toml", "roi", fps, 1, seconds, Path(tmp))
    processing.FrameProcessor.step = step  # type: ignore[method-assign]
    print(f"{clip.name} live at {fps:g} fps: {run.processed[0]} of {run.sent[0]} processed, "
          f"{run.lost[0]} lost; the processor {1e3 * np.median(there):.2f} ms a frame there "
          "(median)")  # fmt: skip
    from lapsight.processing import FrameProcessor
    from lapsight.rig import load_rig

    images = [decode_full(j) for j in data]
    proc = FrameProcessor.from_rig(load_rig(clip / "rig.toml"), images[0])
    here = []
    for i, image in enumerate(images):
        t0 = time.perf_counter()
        proc.step(image, i / fps)
        here.append(time.perf_counter() - t0)
    print(f"  the same frames decoded beforehand, one thread: {1e3 * np.median(here):.2f} ms")


def boxes(clip: Path, n: int, fps: float, seconds: float) -> None:
    import lapsight.live.station as station_mod
    from lapsight.bench.pipeline import live_run

    seen: dict[int, list[int]] = {}
    process = station_mod.Station._process

    def spy(self, frame, t, t0):
        seen.setdefault(id(self), []).append(frame.index)
        return process(self, frame, t, t0)

    station_mod.Station._process = spy  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        run = live_run(_jpegs(clip), clip / "rig.toml", "roi", fps, n, seconds, Path(tmp))
    station_mod.Station._process = process  # type: ignore[method-assign]
    print(f"{clip.name}: {n} boxes at {fps:g} fps, {run.sent[0]} frames sent to each; lost "
          f"{list(run.lost)}")  # fmt: skip
    for got in seen.values():
        have = set(got)
        missing = [i for i in range(run.sent[0]) if i not in have]
        print(
            f"  a box's frames not processed: {missing[:20]}{' ...' if len(missing) > 20 else ''}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    for name in ("processor", "decode", "workers", "live", "boxes"):
        p = sub.add_parser(name)
        p.add_argument("clip", type=Path)
        p.add_argument("--runs", type=int, default=3)
        p.add_argument("--frames", type=int, default=600)
        p.add_argument("--fps", type=float, default=25.0 if name == "boxes" else 100.0)
        p.add_argument("--seconds", type=float, default=8.0 if name == "boxes" else 4.0)
        p.add_argument("--boxes", type=int, default=4)
    args = ap.parse_args(argv)
    if not (args.clip / "video.avi").is_file():
        ap.error(f"{args.clip}: no video.avi there (a folder of benchmarks/cache is expected)")
    if args.what == "processor":
        processor(args.clip, args.runs, args.frames)
    elif args.what == "decode":
        decode(args.clip, min(args.frames, 100))
    elif args.what == "workers":
        workers(args.clip, args.runs)
    elif args.what == "boxes":
        boxes(args.clip, args.boxes, args.fps, args.seconds)
    else:
        live(args.clip, args.fps, args.seconds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
