"""``lapsight bench render``: the synthetic renderer's cost per frame, against the baseline of
ray-casting the whole frame (what rendering the static background once avoids).

Per resolution: set-up time (ray fields and background), render time per frame over frames
spread across the suturing scenario (both instruments, shadows, thread), JPEG encoding time at
the chosen quality, and one full-frame ray cast of the static scene as the naive baseline.
All on one core (OpenCV's own threads set to 1).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.bench.results import Summary
from lapsight.bench.stats import machine
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import build
from lapsight.synthetic.scene import default_rig


@dataclass(frozen=True, slots=True)
class RenderRow:
    """One resolution: the renderer's set-up, its time per frame and JPEG's, and the baseline."""

    resolution: str  # "640x480"
    setup_s: float  # ray fields and the static background, once
    render: Summary  # per frame, ms
    jpeg_encode: Summary  # per frame at the bench's JPEG quality, ms
    full_frame_raycast_ms: float  # the naive baseline: every pixel ray-cast, best of three
    speedup_vs_full_frame: float  # the baseline over the median render


@dataclass(frozen=True, slots=True)
class RenderBench:
    """What ``lapsight bench render`` measured, one row per resolution."""

    benchmark: str  # "render"
    scenario: str
    frames_per_resolution: int
    jpeg_quality: int
    machine: dict[str, object]
    results: tuple[RenderRow, ...]


def bench_render(
    resolutions: Sequence[tuple[int, int]],
    frames: int = 60,
    jpeg_quality: int = 85,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> RenderBench:
    """Measure, each resolution in turn."""
    cv2.setNumThreads(1)
    rows: list[RenderRow] = []
    for w, h in resolutions:
        if progress:
            progress(f"{w}x{h}: preparing")
        rig = default_rig(w, h)
        t0 = time.perf_counter()
        renderer = Renderer(rig, seed=seed)
        setup_s = time.perf_counter() - t0
        scenario = build("suturing", rig, seed)
        times = np.linspace(0.0, scenario.duration_s, frames, endpoint=False)
        rng = np.random.default_rng(seed)
        render_ms, encode_ms = [], []
        for i, t in enumerate(times):
            t0 = time.perf_counter()
            frame, _ = renderer.render(scenario.poses_at(t), scenario.thread_at(t), rng)
            t1 = time.perf_counter()
            cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            t2 = time.perf_counter()
            render_ms.append((t1 - t0) * 1e3)
            encode_ms.append((t2 - t1) * 1e3)
            if progress and i % 10 == 0:
                progress(f"{w}x{h}: frame {i + 1}/{frames}")
        # Baseline: ray-cast every pixel of the static scene (a lower bound of a renderer
        # without the cached background), best of three.
        naive = []
        for _ in range(3):
            t0 = time.perf_counter()
            renderer._render_background()
            naive.append((time.perf_counter() - t0) * 1e3)
        r = Summary.of(render_ms)
        rows.append(
            RenderRow(
                resolution=f"{w}x{h}",
                setup_s=setup_s,
                render=r,
                jpeg_encode=Summary.of(encode_ms),
                full_frame_raycast_ms=min(naive),
                speedup_vs_full_frame=min(naive) / r.median,
            )
        )
    return RenderBench(
        benchmark="render",
        scenario="suturing",
        frames_per_resolution=frames,
        jpeg_quality=jpeg_quality,
        machine=machine(),
        results=tuple(rows),
    )
