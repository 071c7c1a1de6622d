"""``lapsight bench batch``: what a skills centre's batch and shared store can carry, measured.

Two parts, each against its baseline in the same run:

* **Batch throughput.** ``sessions`` synthetic suturing sessions (``synth --scenario suturing
  --seed 0..N-1``, cached), each processed by ``lapsight batch`` as a user runs it (one Dask
  task per session: track, assess, store), with 1 worker (the baseline: one session after
  another) and with 2 workers, ``repeat`` times each, alternating. Every figure is whole-batch:
  the call to :func:`~lapsight.bench.batch.batch_throughput` from start to end, the local
  cluster's start-up and shutdown included (:mod:`lapsight.bench.batch`). The speed-up is the
  median wall time of 1 worker over that of the most workers. One session alone already keeps
  more than one core busy (its video is decoded on a thread of its own, ahead of the tracker),
  so the speed-up cannot reach the worker count: each run also records the machine's busy cores
  (``/proc/stat`` through psutil, every process of the machine counted: run it on a quiet
  machine), and the efficiency per core is the frames tracked per busy core-second with the most
  workers over that with 1.
* **The store under concurrent writers.** ``writers`` processes storing ``per_writer`` sessions
  each at once (:mod:`lapsight.bench.store`), into a new SQLite file and into a throwaway
  PostgreSQL cluster (:mod:`lapsight.bench.pgserver`; left out, with the reason, when its
  binaries are missing): rows stored against rows sent, the p50 and p99 of one store, errors.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lapsight.bench.batch import BatchThroughput, batch_throughput
from lapsight.bench.stats import machine
from lapsight.bench.store import StoreBench, store_writers_benchmark

__all__ = ["CentreBench", "WorkersFigure", "bench_batch", "ensure_sessions"]


@dataclass(frozen=True, slots=True)
class WorkersFigure:
    """The batch with ``workers`` workers over ``runs`` runs: the median whole-batch wall time
    (s, and the fastest and slowest), the sessions an hour and frames a second at the median,
    the machine's busy cores during the runs (their median: busy CPU seconds over wall
    seconds) and the frames tracked per busy core-second (at that median)."""

    workers: int
    runs: int
    wall_s_median: float
    wall_s_min: float
    wall_s_max: float
    sessions_per_hour: float
    frames_per_s: float
    cores_busy: float
    frames_per_core_s: float


@dataclass(frozen=True, slots=True)
class CentreBench:
    """``lapsight bench batch``'s result: the sessions (``sessions`` of ``resolution``, with
    ``frames`` in all), every run (``runs``, with the machine's busy cores of each in
    ``cores_busy``), each worker count's figure (``by_workers``, keyed by the count), the
    ``speedup`` of the most workers over 1, the ``efficiency_per_core`` (frames per busy
    core-second, the most workers over 1), the store's runs (``store``, one per backend) and
    what was left out (``skipped``)."""

    sessions: int
    resolution: str
    frames: int
    runs: tuple[BatchThroughput, ...]
    cores_busy: tuple[float, ...]
    by_workers: dict[str, WorkersFigure]
    speedup: float
    efficiency_per_core: float
    store: tuple[StoreBench, ...]
    skipped: dict[str, str] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=machine)


def ensure_sessions(
    cache: Path,
    n: int,
    width: int,
    height: int,
    seconds: float | None,
    progress: Callable[[str], None],
) -> list[Path]:
    """``n`` suturing sessions of seeds 0..n-1 at ``width`` x ``height`` (the scenario's own
    length unless ``seconds``), rendered into ``cache`` when missing (each in a ``.partial``
    folder renamed when complete)."""
    from lapsight.synthetic.scenarios import revision_tag
    from lapsight.synthetic.session import SynthOptions, write_session

    out = []
    for seed in range(n):
        tag = f"centre-suturing-{width}x{height}-seed{seed}" + (f"-{seconds:g}s" if seconds else "")
        folder = cache / (tag + revision_tag("suturing"))
        if not (folder / "rig.toml").exists():
            partial = folder.with_name(folder.name + ".partial")
            if partial.exists():
                shutil.rmtree(partial)
            progress(f"rendering session {seed + 1} of {n} (cached for later runs)")
            write_session(
                partial,
                SynthOptions(
                    scenario="suturing",
                    width=width,
                    height=height,
                    seed=seed,
                    seconds=seconds,
                    preview=False,
                ),
                progress=_frames_said(progress, seed, n),
            )
            partial.rename(folder)
        out.append(folder)
    return out


def _frames_said(progress: Callable[[str], None], seed: int, n: int) -> Callable[[int, int], None]:
    """The renderer's frame count as progress, every 50 frames."""

    def said(i: int, total: int) -> None:
        if i % 50 == 0:
            progress(f"rendering session {seed + 1} of {n}: frame {i}/{total}")

    return said


def _busy_s() -> float:
    """The machine's busy CPU seconds so far, every core and process (psutil, which Dask
    brings; ``/proc/stat`` on Linux)."""
    import psutil

    t = psutil.cpu_times()
    return float(sum(t) - t.idle - getattr(t, "iowait", 0.0))


def _figure(workers: int, runs: list[BatchThroughput], busy: list[float]) -> WorkersFigure:
    walls = [r.wall_s for r in runs]
    median = statistics.median(walls)
    sessions, frames = runs[0].sessions, runs[0].frames
    cores = statistics.median(busy)
    return WorkersFigure(
        workers=workers,
        runs=len(runs),
        wall_s_median=median,
        wall_s_min=min(walls),
        wall_s_max=max(walls),
        sessions_per_hour=3600.0 * sessions / median,
        frames_per_s=frames / median,
        cores_busy=cores,
        frames_per_core_s=frames / median / cores,
    )


def bench_batch(
    cache: Path,
    *,
    sessions: int = 8,
    width: int = 1280,
    height: int = 720,
    seconds: float | None = None,
    workers: tuple[int, ...] = (1, 2),
    repeat: int = 1,
    writers: int = 4,
    per_writer: int = 200,
    progress: Callable[[str], None] = lambda m: None,
) -> CentreBench:
    """Measure the batch and the store (the module docstring). Raises the batch's error if a
    session fails (a throughput with failures in it would be no archive's)."""
    folders = ensure_sessions(cache, sessions, width, height, seconds, progress)
    runs: dict[int, list[BatchThroughput]] = {w: [] for w in workers}
    busy: dict[int, list[float]] = {w: [] for w in workers}
    with tempfile.TemporaryDirectory(prefix="lapsight-bench-batch-") as tmp:
        scratch = Path(tmp)
        for k in range(repeat):
            for w in workers:  # alternating, so a slow spell of the machine hits both
                progress(f"batch with {w} worker(s), run {k + 1} of {repeat}")
                run_dir = scratch / f"w{w}-r{k}"
                before = _busy_s()
                run = batch_throughput(
                    folders, w, run_dir / "sessions.sqlite", run_dir / "out", task="suturing"
                )
                busy[w].append((_busy_s() - before) / run.wall_s)
                runs[w].append(run)
                shutil.rmtree(run_dir, ignore_errors=True)
        store: list[StoreBench] = []
        skipped: dict[str, str] = {}
        progress(f"store: {writers} writers x {per_writer} sessions into SQLite")
        store.append(store_writers_benchmark(str(scratch / "store.sqlite"), writers, per_writer))
        from lapsight.bench.pgserver import PostgresNotInstalledError, throwaway_postgres

        try:
            with throwaway_postgres() as server:
                progress(f"store: {writers} writers x {per_writer} sessions into PostgreSQL")
                store.append(store_writers_benchmark(server.url, writers, per_writer))
        except PostgresNotInstalledError as exc:
            skipped["postgresql"] = str(exc)
    figures = {str(w): _figure(w, r, busy[w]) for w, r in runs.items()}
    base, most = figures[str(min(workers))], figures[str(max(workers))]
    speedup = base.wall_s_median / most.wall_s_median
    all_runs = tuple(r for w in workers for r in runs[w])
    all_busy = tuple(b for w in workers for b in busy[w])
    return CentreBench(
        sessions=sessions,
        resolution=f"{width}x{height}",
        frames=all_runs[0].frames,
        runs=all_runs,
        cores_busy=all_busy,
        by_workers=figures,
        speedup=speedup,
        efficiency_per_core=most.frames_per_core_s / base.frames_per_core_s,
        store=tuple(store),
        skipped=skipped,
    )
