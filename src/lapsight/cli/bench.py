"""`lapsight bench ...`: every benchmark, its tables and JSON."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.table import Table
from rich.text import Text

from lapsight.cli._console import _progress, console, err_console
from lapsight.cli._options import (
    _cache_option,
    _json_option,
    _resolution,
    _write_json,
)

if TYPE_CHECKING:
    from lapsight.bench.accuracy import AccuracyBench, Realistic, SuturingGaps
    from lapsight.bench.assess import AssessBench
    from lapsight.bench.centre import CentreBench
    from lapsight.bench.edges import EdgesBench
    from lapsight.bench.live import LiveBench
    from lapsight.bench.pipeline import Agreement, PipelineBench
    from lapsight.bench.render import RenderBench
    from lapsight.bench.robustness import RobustnessBench
    from lapsight.bench.stream import StreamBench
    from lapsight.bench.track import TrackBench


#: The frames' JPEG quality, for the benches that render frames.
_jpeg_quality_option = click.option(
    "--jpeg-quality",
    type=click.IntRange(1, 100),
    default=85,
    show_default=True,
    help="JPEG quality of the frames (1 smallest .. 100 best).",
)


@click.group()
def bench() -> None:
    """Benchmarks: tables on the terminal and JSON files (speed is never a timed test)."""


@bench.command("render")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [
        _resolution(c, p, x) for x in (v or ("640x480", "1280x720", "1920x1080"))
    ],
    help="Resolution to measure (repeat; default 640x480, 1280x720 and 1920x1080).",
)
@click.option(
    "--frames",
    type=click.IntRange(5, 10000),
    default=60,
    show_default=True,
    help="Frames rendered per resolution, spread over the suturing scenario.",
)
@_jpeg_quality_option
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=Path("benchmarks/results/render.json"),
    show_default=True,
    help="Where to write the results as JSON.",
)
def bench_render_cmd(
    resolutions: list[tuple[int, int]], frames: int, jpeg_quality: int, json_path: Path
) -> None:
    """Milliseconds per frame of the synthetic renderer (one core), with JPEG encoding and the
    baseline of ray-casting the whole frame."""

    from lapsight.bench.render import bench_render

    with err_console.status("measuring") as status:
        result = bench_render(
            resolutions, frames, jpeg_quality, progress=lambda msg: status.update(Text(msg))
        )
    _print_render_bench(result)
    _write_json(json_path, result)


def _print_render_bench(res: RenderBench) -> None:
    """The table of ``lapsight bench render`` from its result."""
    table = Table(title="renderer, suturing scenario, one core", title_justify="left")
    # naive = ray-casting every pixel each frame, the baseline the cached background avoids
    for col in ("size", "setup s", "median ms", "p95 ms", "p99 ms", "jpeg ms", "naive ms", "gain"):
        table.add_column(col, justify="right")
    for row in res.results:
        r = row.render
        table.add_row(
            row.resolution,
            f"{row.setup_s:.2f}",
            f"{r.median:.1f}",
            f"{r.p95:.1f}",
            f"{r.p99:.1f}",
            f"{row.jpeg_encode.median:.1f}",
            f"{row.full_frame_raycast_ms:.0f}",
            f"{row.speedup_vs_full_frame:.0f}x",
        )
    console.print(table)
    console.print(
        "median/p95/p99: render per frame; jpeg: encoding it; naive: ray-casting the "
        "whole frame (the baseline); gain: naive / median"
    )


@bench.command("track")
@_cache_option
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=60.0,
    show_default=True,
    help="How much of the ~344 s box-edges scenario to use.",
)
@click.option("--no-peers", is_flag=True, help="Skip the naive, CSRT and KCF baselines.")
@click.option("--speed-only", is_flag=True, help="Measure the speed part only.")
@_json_option("track")
def bench_track_cmd(
    cache: Path, box_seconds: float, no_peers: bool, speed_only: bool, json_path: Path
) -> None:
    """The 2D tracker against ground truth (box-edges and suturing at 1920x1080, JPEG 85) and
    against a naive full-frame detector and OpenCV's CSRT and KCF on the same frames; tracking
    speed at 640x480, 1280x720 and 1920x1080."""

    from lapsight.bench.track import bench_track

    with err_console.status("measuring") as status:
        res = bench_track(
            cache,
            box_seconds=box_seconds,
            peers=not no_peers,
            progress=lambda msg: status.update(Text(msg)),
            accuracy=not speed_only,
        )
    _print_track_bench(res)
    _write_json(json_path, res)


@bench.command("accuracy")
@_cache_option
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Use only the first N seconds of box-edges (default: all of it, ~344 s).",
)
@click.option("--no-realistic", is_flag=True, help="Skip the pose-from-pad and trocar runs.")
@click.option("--speed-only", is_flag=True, help="Measure the estimators' time only.")
@_json_option("accuracy")
def bench_accuracy_cmd(
    cache: Path, box_seconds: float | None, no_realistic: bool, speed_only: bool, json_path: Path
) -> None:
    """The tips in 3D against the robot through `lapsight evaluate`'s protocol: box-edges (all
    four boxes, both hands) at 1920x1080, 1280x720 and 640x480, JPEG 85, both estimators on the
    same frames; the suturing scenario's short gaps; the 3D estimation's time; and, at
    1920x1080, the camera pose from the pad and the trocars from `calibrate trocars`."""
    from lapsight.bench.accuracy import bench_accuracy

    with err_console.status("measuring") as status:
        res = bench_accuracy(
            cache,
            box_seconds=box_seconds,
            realistic=not no_realistic,
            progress=lambda msg: status.update(Text(msg)),
            speed_only=speed_only,
        )
    _write_json(json_path, res)
    _print_accuracy_bench(res)


def _xyz(v) -> str:
    return "/".join(f"{x:.2f}" for x in v) if v is not None else "-"


def _print_accuracy_bench(res: AccuracyBench) -> None:
    """The tables of ``lapsight bench accuracy`` from its result."""
    if res.box_edges:
        _print_box_edges(res)
    if res.suturing_gaps:
        _print_gaps(res.suturing_gaps)
    _print_estimate_speed(res)
    if res.realistic:
        _print_realistic(res.realistic)


def _print_box_edges(res: AccuracyBench) -> None:
    t = Table(
        title="box-edges vs robot.csv, evaluate's protocol, detected frames (mm)",
        title_justify="left",
    )
    for col in ("size", "estimator", "max x", "y", "z", "RMSE x", "y", "z"):
        t.add_column(col, justify="right", no_wrap=True)
    for size, by in res.box_edges.items():
        for name, r in by.items():
            d = r.detected
            t.add_row(
                size,
                name,
                *(f"{v:.3g}" for v in d.max_abs_mm),
                *(f"{v:.3g}" for v in d.rmse_mm),
            )
    console.print(t)


def _print_gaps(gaps: SuturingGaps) -> None:
    g = Table(title="suturing: gaps up to 0.5 s (crossings, exit), mm x/y/z", title_justify="left")
    for col in ("estimator", "gap frames", "without position", "max", "RMSE"):
        g.add_column(col, justify="right")
    for name, r in gaps.by_estimator.items():
        g.add_row(
            name,
            str(r.gap_frames),
            str(r.gap_frames_without_position),
            _xyz(r.max_abs_mm),
            _xyz(r.rmse_mm),
        )
    console.print(g)


def _print_estimate_speed(res: AccuracyBench) -> None:
    s = Table(
        title="3D estimation per instrument per frame (suturing 8 s, 1920x1080, best of 3)",
        title_justify="left",
    )
    for col in ("estimator", "median ms", "p99 ms", "every pass: median"):
        s.add_column(col, justify="right")
    for name, r in res.estimate_ms_per_instrument.items():
        s.add_row(
            name,
            f"{r.best.median:.3f}",
            f"{r.best.p99:.3f}",
            f"{r.every_pass.median:.3f}",
        )
    console.print(s)


def _print_realistic(r: Realistic) -> None:
    p, q = r.pose_from_pad, r.pose_from_pad_and_trocars
    x = Table(title="model estimator, realistic set-ups, detected frames", title_justify="left")
    for col in ("set-up", "max mm x/y/z", "RMSE mm x/y/z", "note"):
        x.add_column(col, justify="right")
    x.add_row(
        "pose from the pad",
        _xyz(p.model.detected.max_abs_mm),
        _xyz(p.model.detected.rmse_mm),
        f"camera centre off by {p.camera_centre_error_mm:.2f} mm, {p.rotation_error_deg:.3f} deg",
    )
    x.add_row(
        "+ trocars calibrated",
        _xyz(q.model.detected.max_abs_mm),
        _xyz(q.model.detected.rmse_mm),
        "trocars off by " + ", ".join(f"{k} {v:.1f} mm" for k, v in q.trocar_error_mm.items()),
    )
    console.print(x)


def _variant_list(ctx, param, value: str) -> list[int]:
    """``0-23`` or ``0,3,5-7`` -> [0, 1, ...]."""
    out: list[int] = []
    try:
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise click.BadParameter(
            f"{value!r}: give variant numbers like 0-23 or 0,3,5-7 (whole numbers >= 0)"
        ) from None
    if not out or min(out) < 0:
        raise click.BadParameter(f"{value!r}: give at least one variant number >= 0")
    return sorted(set(out))


@bench.command("robustness")
@_cache_option
@click.option(
    "--variants",
    default="0-23",
    show_default=True,
    callback=_variant_list,
    help="Which variants of `lapsight synth --variant N` to run: 0-23 or 0,3,5-7.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=5.0),
    default=60.0,
    show_default=True,
    help="How much of each variant's robot-like edge traces to render and track.",
)
@click.option("--no-b", "no_b", is_flag=True, help="Skip setting B (the calibrated trocars).")
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Variants rendered and tracked at once, one process (one core) each.",
)
@_json_option("robustness")
def bench_robustness_cmd(
    cache: Path, variants: list[int], seconds: float, no_b: bool, jobs: int, json_path: Path
) -> None:
    """The 3D on box trainers it was never tuned on: every variant of `lapsight synth
    --variant N` (camera model, optics, tape over the shaft, trocar placement, light, JPEG,
    distractors), tracked offline and live (the station's 3D readout, 3 frames late), with absolute
    errors against the truth.

    Setting A is the rig a careful user writes (the true trocars, the shaft's diameter, the
    camera pose from the pad); setting B takes the trocars and the bands' diameters from
    `calibrate trocars` on the variant's sweep clip. The seed paper's estimator runs on the
    same frames. Renders are cached (a first full run renders 24 x 72 s of video: allow an
    hour on one core, or use --jobs 2). A table per variant, the targets checked, the worst
    variant, and JSON."""
    from lapsight.bench.robustness import bench_robustness

    with _progress() as bar:
        task = bar.add_task("variants", total=len(variants))
        res = bench_robustness(
            cache,
            variants,
            seconds=seconds,
            setting_b=not no_b,
            jobs=jobs,
            progress=lambda msg: bar.update(task, description=msg),
            on_result=lambda r: bar.advance(task),
        )
    _write_json(json_path, res)
    _print_robustness_bench(res)
    if res.summary.failed:
        from lapsight.errors import LapsightError

        raise LapsightError(
            f"variants {list(res.summary.failed)} failed (their errors are in {json_path}); "
            "the others' results are kept"
        )


def _print_robustness_bench(res: RobustnessBench) -> None:
    """The tables of ``lapsight bench robustness`` from its result: per variant the worst axis
    of each figure (the JSON has every axis and each instrument)."""
    from lapsight.bench.robustness import FailedVariant

    def worst(v: tuple[float, float, float]) -> str:
        return f"{max(v):.2f}"

    a = Table(
        title="setting A: the user's rig (true trocars, shaft diameter, pose from the pad); "
        "mm, worst axis; live: the live station's max (3 frames late), diam: the band "
        "diameter's error, FD: false detections, miss: targets missed",
        title_justify="left",
        box=box.SIMPLE,
        padding=(0, 1),
        pad_edge=False,
    )
    # live: the live station's 3D readout's max; diam: the worst band diameter error; FD: false
    # detections; miss: how many of the variant's targets were missed.
    cols = ("n", "cam", "size", "det%", "RMSE", "max", "live", "ray%", "diam", "3D%", "FD",
            "miss")  # fmt: skip
    for col in cols:
        a.add_column(col, justify="right")
    b = Table(
        title="the seed paper's estimator (setting A) and setting B (trocars and band "
        "diameters from calibrate trocars); mm, worst axis",
        title_justify="left",
        box=box.SIMPLE,
        padding=(0, 1),
        pad_edge=False,
    )
    for col in ("n", "paper RMSE", "paper max", "B trocar", "B band", "B RMSE", "B max", "B ray%"):
        b.add_column(col, justify="right")
    for r in res.variants:
        if isinstance(r, FailedVariant):
            a.add_row(str(r.variant), Text("failed", style="red"), r.error[:60])
            continue
        m, c, p = (r.A.estimators[k].both for k in ("model", "model-live", "paper"))
        misses = sum(not ok for ok in r.checks.values())
        a.add_row(
            str(r.variant),
            "fish" if r.model == "fisheye" else "pin",
            f"{r.resolution[1]}p",
            f"{100 * m.detection:.1f}",
            worst(m.rmse_mm),
            worst(m.max_mm),
            worst(c.max_mm),
            f"{m.ray_bias_pct:+.2f}",
            f"{max(abs(d.error_mm) for d in r.A.diameter.values()):.3f}",
            f"{100 * m.coverage:.1f}",
            str(m.false_detections),
            "-" if not r.checks else ("ok" if not misses else str(misses)),
        )
        B = r.B
        bm = B.model.both if B else None
        b.add_row(
            str(r.variant),
            worst(p.rmse_mm),
            worst(p.max_mm),
            f"{max(B.trocar_error_mm.values()):.1f}" if B else "-",
            " ".join(f"{v:.2f}" for v in B.calibrated_diameter_mm.values()) if B else "-",
            worst(bm.rmse_mm) if bm else "-",
            worst(bm.max_mm) if bm else "-",
            f"{bm.ray_bias_pct:+.2f}" if bm else "-",
        )
    console.print(a)
    if b.row_count:
        console.print(b)
    s = res.summary
    verdict = (
        "every target met"
        if s.all_targets_met
        # the variants as a list, "[1, 3]", as the line has always shown them
        else "targets missed: " + "; ".join(f"{k} in {list(v)}" for k, v in s.misses.items())
    )
    worst_max = s.worst_offline_max_mm
    console.print(
        f"{s.variants} variants ({s.hd_variants} at 1280x720 or above); worst: variant "
        f"{s.worst_variant} (offline max {worst_max:.2f} mm); {verdict}"
        if worst_max is not None
        else f"{s.variants} variants; {verdict}",
        highlight=False,
    )


@bench.command("assess")
@_cache_option
@click.option(
    "--box-seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Use only the first N seconds of box-edges (default: all of it, ~344 s).",
)
@_json_option("assess")
def bench_assess_cmd(cache: Path, box_seconds: float | None, json_path: Path) -> None:
    """The online assessor's cost per frame (two instruments) and the metrics of tracked
    sessions against the truth's (box-edges and suturing at 1920x1080): path length within
    3 %, SPARC and LDLJ within 5 %."""
    from lapsight.bench.assess import bench_assess

    with err_console.status("measuring") as status:
        res = bench_assess(
            cache, box_seconds=box_seconds, progress=lambda m: status.update(Text(m))
        )
    _write_json(json_path, res)
    _print_assess_bench(res)


def _print_assess_bench(res: AssessBench) -> None:
    """The tables of ``lapsight bench assess`` from its result."""
    c = res.online_cost.per_frame
    t = Table(title="online assessor, two instruments, per frame", title_justify="left")
    for col in ("median ms", "p99 ms", "target", "offline metrics (baseline), ms/frame"):
        t.add_column(col, justify="right")
    box_edges = res.agreement.get("box-edges")
    base = box_edges.offline_metrics_ms_per_frame if box_edges is not None else None
    t.add_row(
        f"{c.median:.4f}",
        f"{c.p99:.4f}",
        f"<= {res.online_target_ms} ms",
        f"{base:.4f}" if base is not None else "-",
    )
    console.print(t)
    a = Table(title="tracked vs truth, 1920x1080", title_justify="left")
    for col in ("session", "metric", "tracked", "truth", "difference", "target", "ok"):
        a.add_column(col, justify="right")
    for sc, r in res.agreement.items():
        for key, m in r.metrics.items():
            rel = m.relative_difference
            a.add_row(
                sc,
                key,
                f"{m.tracked:.4g}" if m.tracked is not None else "-",
                f"{m.truth:.4g}" if m.truth is not None else "-",
                f"{100 * rel:+.1f} %" if rel is not None else "-",
                f"{100 * m.target:.0f} %",
                {True: "yes", False: "NO", None: "-"}[m.within_target],
            )
    console.print(a)
    b = Table(
        title="baseline: the truth blanked where the tip is out of view, vs the whole truth",
        title_justify="left",
    )
    for col in ("session", "metric", "default bridge", "1 s bridge"):
        b.add_column(col, justify="right")
    for sc, r in res.agreement.items():
        cells = {
            label: r.truth_in_view.get(label, {}) for label in ("default bridge", "1 s bridge")
        }
        for key in cells["default bridge"]:
            row = []
            for label in cells:
                seen = cells[label].get(key)
                rel = seen.relative_difference if seen is not None else None
                row.append(f"{100 * rel:+.1f} %" if rel is not None else "-")
            b.add_row(sc, key, *row)
    console.print(b)


@bench.command("edges")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [_resolution(c, p, x) for x in (v or ("1280x720", "1920x1080"))],
    help="Resolution (repeat; default 1280x720 and 1920x1080). The first gets every blur and "
    "lighting, the others the default lighting.",
)
@click.option(
    "--frames",
    type=click.IntRange(8, 10000),
    default=200,
    show_default=True,
    help="Frames per band at the first resolution, default lighting, every blur sigma.",
)
@click.option(
    "--lighting-frames",
    type=click.IntRange(8, 10000),
    default=80,
    show_default=True,
    help="Frames per band under each other lighting.",
)
@click.option(
    "--large-frames",
    type=click.IntRange(8, 10000),
    default=40,
    show_default=True,
    help="Frames per band at the other resolutions.",
)
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=None, help="JPEG, if any.")
@_json_option("edges")
def bench_edges_cmd(
    resolutions: list[tuple[int, int]],
    frames: int,
    lighting_frames: int,
    large_frames: int,
    jpeg_quality: int | None,
    json_path: Path,
) -> None:
    """The corner finder's bias under optical blur (sigma 0-1.2 px, in linear light) and
    lighting (light direction, ambient, exposure +-1 stop, band colours) on box-edges frames:
    per band the signed width and length bias and each corner's along and across bias."""
    from lapsight.bench.edges import bench_edges

    with err_console.status("measuring") as status:
        res = bench_edges(
            resolutions,
            frames=frames,
            lighting_frames=lighting_frames,
            large_frames=large_frames,
            jpeg_quality=jpeg_quality,
            progress=lambda msg: status.update(Text(msg)),
        )
    _print_edges_bench(res)
    _write_json(json_path, res)


def _print_edges_bench(res: EdgesBench) -> None:
    """The table of ``lapsight bench edges`` from its result: a row per set-up, blur and band
    (a band never measured shows 0 frames), then the worst biases."""
    table = Table(
        title="corner bias (measured - truth), px; along + toward the distal end, across + "
        "outward; c0 c1 distal, c2 c3 proximal",
        title_justify="left",
    )
    for col in ("size", "lighting", "blur", "band", "frames", "width", "length", "along c0..c3",
                "across c0..c3"):  # fmt: skip
        table.add_column(col, justify="right")
    for row in res.results:
        for sig, by in row.by_sigma.items():
            for band, r in by.items():
                if r is None:
                    table.add_row(row.resolution, row.lighting.name, sig, band, "0")
                    continue
                table.add_row(
                    row.resolution,
                    row.lighting.name,
                    sig,
                    band,
                    str(r.frames),
                    f"{r.width_bias_px:+.3f} ({r.width_bias_pct:+.2f} %)",
                    f"{r.length_bias_px:+.3f} ({r.length_bias_pct:+.2f} %)",
                    " ".join(f"{v:+.2f}" for v in r.along_bias_px),
                    " ".join(f"{v:+.2f}" for v in r.across_bias_px),
                )
    console.print(table)
    w = res.worst
    console.print(
        f"worst: width {w.width_bias_px:.3f} px ({w.width_bias_pct:.2f} %), length "
        f"{w.length_bias_px:.3f} px ({w.length_bias_pct:.2f} %), corner along "
        f"{w.along_bias_px:.3f} px, across {w.across_bias_px:.3f} px"
    )


@bench.command("batch")
@_cache_option
@click.option(
    "--sessions",
    type=click.IntRange(1, 1000),
    default=8,
    show_default=True,
    help="How many synthetic suturing sessions (seeds 0..N-1) the batch processes.",
)
@click.option(
    "--resolution",
    default="1280x720",
    show_default=True,
    callback=_resolution,
    help="The sessions' image size, WIDTHxHEIGHT.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Cut each session to N seconds (default: the scenario's own length, 20.5 s).",
)
@click.option(
    "--repeat",
    type=click.IntRange(1, 20),
    default=3,
    show_default=True,
    help="Runs per worker count (the figures are their median).",
)
@click.option(
    "--writers",
    type=click.IntRange(1, 64),
    default=4,
    show_default=True,
    help="Concurrent writer processes in the store's part.",
)
@click.option(
    "--per-writer",
    type=click.IntRange(1, 100000),
    default=200,
    show_default=True,
    help="Sessions each writer stores.",
)
@_json_option("batch")
def bench_batch_cmd(
    cache: Path,
    sessions: int,
    resolution: tuple[int, int],
    seconds: float | None,
    repeat: int,
    writers: int,
    per_writer: int,
    json_path: Path,
) -> None:
    """A skills centre's scale: `lapsight batch` over N synthetic sessions with 1 worker (the
    baseline) and 2 workers, whole-batch wall time (cluster start-up included), sessions an
    hour, frames a second and the speed-up; then the sessions store under concurrent writers,
    SQLite and a throwaway PostgreSQL cluster: rows stored against rows sent, p50/p99 of one
    store, errors. docs/scaling.md reads these figures."""
    from lapsight.bench.centre import bench_batch

    with err_console.status("measuring") as status:
        res = bench_batch(
            cache,
            sessions=sessions,
            width=resolution[0],
            height=resolution[1],
            seconds=seconds,
            repeat=repeat,
            writers=writers,
            per_writer=per_writer,
            progress=lambda m: status.update(Text(m)),
        )
    _write_json(json_path, res)
    _print_batch_bench(res)


def _print_batch_bench(res: CentreBench) -> None:
    """The tables of ``lapsight bench batch`` from its result."""
    t = Table(
        title=f"lapsight batch: {res.sessions} suturing sessions at {res.resolution}, "
        f"{res.frames} frames (whole batch, cluster start-up included)",
        title_justify="left",
    )
    for col in (
        "workers",
        "runs",
        "wall s (median)",
        "min..max s",
        "sessions/hour",
        "frames/s",
        "busy cores",
        "frames/core-s",
    ):
        t.add_column(col, justify="right")
    for f in res.by_workers.values():
        t.add_row(
            str(f.workers),
            str(f.runs),
            f"{f.wall_s_median:.1f}",
            f"{f.wall_s_min:.1f}..{f.wall_s_max:.1f}",
            f"{f.sessions_per_hour:.0f}",
            f"{f.frames_per_s:.1f}",
            f"{f.cores_busy:.2f}",
            f"{f.frames_per_core_s:.1f}",
        )
    console.print(t)
    one = res.by_workers[min(res.by_workers, key=int)]
    console.print(
        f"speed-up {res.speedup:.2f}x over 1 worker; one worker already keeps "
        f"{one.cores_busy:.2f} cores busy (a session decodes its video on a thread of its "
        f"own beside the tracker), so the efficiency per core, frames per busy core-second, is "
        f"{res.efficiency_per_core:.2f} of 1 worker's",
        highlight=False,
    )
    s = Table(title="The sessions store under concurrent writers", title_justify="left")
    for col in (
        "backend",
        "writers",
        "sent",
        "stored",
        "errors",
        "p50 ms",
        "p99 ms",
        "wall s",
        "KiB/session",
    ):
        s.add_column(col, justify="right")
    for r in res.store:
        s.add_row(
            r.backend,
            str(r.writers),
            str(r.sent),
            str(r.stored),
            str(len(r.errors)),
            f"{r.p50_ms:.1f}",
            f"{r.p99_ms:.1f}",
            f"{r.wall_s:.1f}",
            f"{r.kib_per_session:.1f}",
        )
    console.print(s)
    console.print(
        "  ".join(f"{r.backend}: {r.server}" for r in res.store)
        + " (each session the size of a real one: 64 metrics, 18 events, its rig and report)",
        highlight=False,
    )
    for r in res.store:
        for e in r.errors:
            err_console.print(_label_text(f"{r.backend}: {e}"))
    for what, why in res.skipped.items():
        console.print(f"{what}: not measured ({why})", highlight=False)


def _label_text(text: str) -> Text:
    return Text(text, style="red")


@bench.command("pipeline")
@_cache_option
@click.option(
    "--repeat",
    type=click.IntRange(1, 20),
    default=3,
    show_default=True,
    help="Runs of each command per clip (the figures are their median).",
)
@_json_option("pipeline")
def bench_pipeline_cmd(cache: Path, repeat: int, json_path: Path) -> None:
    """What a user waits for: `lapsight track` as a whole process (start-up, 3D, the smoother
    and the CSV included) against the plain OpenCV read loop over the same file (the
    decode-only floor), in the same run, on the suturing clip at 640x480, 1280x720 and
    1920x1080 and a 60 s box-edges clip, for each --decode (opencv, full, roi); whether roi
    gives the same trajectory as full; and the start-up on a 1-frame 1280x720 clip. Takes
    about 15 minutes on 2 cores (the clips are rendered once into the cache)."""
    from lapsight.bench.pipeline import bench_pipeline

    with err_console.status("measuring") as status:
        res = bench_pipeline(cache, repeat=repeat, progress=lambda m: status.update(Text(m)))
    _write_json(json_path, res)
    _print_pipeline_bench(res)


def _agree(a: Agreement) -> str:
    if a.identical:
        return "identical"
    return (
        f"{a.status_differs} statuses, corners {a.corner_max_px:.3g} px, tips {a.tip_max_mm:.3g} mm"
    )


def _print_pipeline_bench(res: PipelineBench) -> None:
    """The tables of ``lapsight bench pipeline`` from its result."""
    t = Table(
        title=f"lapsight track end to end, whole processes (median of {res.repeat}), against the "
        "decode-only floor (OpenCV's read loop)",
        title_justify="left",
    )
    for col in ("clip", "frames", "floor s", "opencv s", "full s", "roi s"):
        t.add_column(col, justify="right" if col != "clip" else "left")
    for c in res.clips:
        t.add_row(
            c.clip,
            str(c.frames),
            f"{c.decode_only.median_s:.2f}",
            *(f"{c.track[m].median_s:.2f}" for m in ("opencv", "full", "roi")),
        )
    console.print(t)
    r = Table(title="throughput against the floor (floor time / track time)", title_justify="left")
    for col in ("clip", "opencv", "full", "roi", "roi decoded", "roi misses"):
        r.add_column(col, justify="right" if col != "clip" else "left")
    for c in res.clips:
        r.add_row(
            c.clip,
            *(f"{c.ratio[m]:.2f}x" for m in ("opencv", "full", "roi")),
            f"{100 * c.roi_decoded_share:.0f} %",
            str(c.roi_misses),
        )
    console.print(r)
    a = Table(title="the same trajectory? (row by row; detection rates against the truth)",
              title_justify="left")  # fmt: skip
    for col in ("clip", "roi vs full", "opencv vs full", "detected full", "opencv"):
        a.add_column(col, justify="right" if col != "clip" else "left")
    for c in res.clips:
        a.add_row(
            c.clip,
            _agree(c.roi_vs_full),
            _agree(c.opencv_vs_full),
            f"{100 * c.roi_vs_full.detection_rate[1]:.2f} %",
            f"{100 * c.opencv_vs_full.detection_rate[0]:.2f} %",
        )
    console.print(a)
    s = res.startup
    console.print(
        f"start-up, lapsight track on a 1-frame {s.resolution} clip (whole process, the "
        f"kernels warm): median {s.track.median_s:.2f} s of {len(s.track.wall_s)} runs "
        f"(python -c 'import cv2' alone: {s.python_cv2.median_s:.2f} s)"
    )
    live = res.live
    if live is None:
        return
    lt = Table(
        title="the live station: the highest input rate with no frame lost, and boxes at 25 fps "
        "in one process",
        title_justify="left",
    )
    for col in ("size", "roi fps", "full fps", "boxes at 25 fps (roi)"):
        lt.add_column(col, justify="right")
    for size, by in live.highest_fps.items():
        lt.add_row(
            size,
            *(f"{by[m]:g}" if by.get(m) is not None else "< lowest" for m in ("roi", "full")),
            str(live.streams_at_25.get(size, 0)),
        )
    console.print(lt)
    console.print(f"sender: {live.sender}")


@bench.command("live")
@_cache_option
@_json_option("live")
def bench_live_cmd(cache: Path, json_path: Path) -> None:
    """The live station end to end on loopback (sender -> TCP JPEG -> station): the paper's
    Figure 9 (processed fps and detection rate against JPEG quality, 1920x1080), the latency
    from capture to result at 25 fps, and the highest input rate with no drops per size."""
    from lapsight.bench.live import bench_live

    with err_console.status("measuring") as status:
        res = bench_live(cache, progress=lambda m: status.update(Text(m)))
    _write_json(json_path, res)
    _print_live_bench(res)


def _print_live_bench(res: LiveBench) -> None:
    """The tables of ``lapsight bench live`` from its result."""
    f9 = Table(title="Figure 9 on loopback: suturing, 1920x1080", title_justify="left")
    for col in ("JPEG quality", "processed fps", "detection rate", "dropped", "latency median ms"):
        f9.add_column(col, justify="right")
    for q, r in res.figure9.items():
        lat = r.latency_ms
        f9.add_row(
            q,
            f"{r.fps_processed:.1f}" if r.fps_processed is not None else "-",
            f"{100 * r.detection_rate:.2f} %" if r.detection_rate is not None else "-",
            str(r.lost),
            f"{lat.median:.1f}" if lat else "-",
        )
    console.print(f9)
    lt = Table(title="latency at 25 fps, capture to result", title_justify="left")
    cols = ("size", "median ms", "p99 ms", "events: median", "p99", "3D readout: median", "p99",
            "dropped", "frames")  # fmt: skip
    for col in cols:
        lt.add_column(col, justify="right")
    for size, lr in res.latency.items():
        lat, ev, ro = lr.latency_ms, lr.event_latency_ms, lr.readout_latency_ms
        lt.add_row(
            size,
            f"{lat.median:.1f}" if lat else "-",
            f"{lat.p99:.1f}" if lat else "-",
            f"{ev.median:.1f}" if ev else "-",
            f"{ev.p99:.1f}" if ev else "-",
            f"{ro.median:.1f}" if ro else "-",
            f"{ro.p99:.1f}" if ro else "-",
            str(lr.lost),
            f"{lr.processed}/{lr.sent}",
        )
    console.print(lt)
    mr = Table(title="highest input rate with no drops", title_justify="left")
    for col in ("size", "fps"):
        mr.add_column(col, justify="right")
    for size, m in res.max_rate.items():
        mr.add_row(size, str(m.highest_fps_without_drops or "< 25"))
    console.print(mr)


def _print_track_bench(res: TrackBench) -> None:
    """The tables of ``lapsight bench track`` from its result."""
    acc = Table(title="accuracy, 1920x1080, JPEG 85", title_justify="left")
    for col in (
        "scenario",
        "corner err median px",
        "p95 px",
        "detection rate",
        "gaps <= 0.5 s: centroid err median px",
        "frames given",
        "every hidden frame: centroid err median px",
        "swaps",
    ):
        acc.add_column(col, justify="right")
    for sc, r in res.accuracy.items():
        ce, ge, he = r.corner_error_px, r.gap_centroid_error_px, r.hidden_centroid_error_px
        acc.add_row(
            sc,
            f"{ce.median:.3f}" if ce else "-",
            f"{ce.p95:.3f}" if ce else "-",
            f"{100 * r.detection_rate:.2f} %" if r.detection_rate is not None else "-",
            f"{ge.median:.2f}" if ge else "-",
            f"{r.gap_frames_with_position}/{r.gap_frames}",
            f"{he.median:.2f}" if he else "-",
            str(r.identity_swaps),
        )
    console.print(acc)
    if res.peers:
        peers = Table(
            title="side by side, same frames (centroid error on visible frames)",
            title_justify="left",
        )
        for col in (
            "scenario",
            "method",
            "centroid err median px",
            "p95 px",
            "frames without estimate",
            "fps (tracking only)",
        ):
            peers.add_column(col, justify="right")
        for sc, methods in res.peers.items():
            ours = res.accuracy[sc]
            peers.add_row(
                sc, "lapsight (corner mean)", "see corner error", "", "", f"{ours.fps:.0f}"
            )
            for name, p in methods.items():
                pe = p.centroid_error_px
                peers.add_row(
                    sc,
                    name,
                    f"{pe.median:.2f}" if pe else "-",
                    f"{pe.p95:.2f}" if pe else "-",
                    str(p.visible_frames_without_estimate),
                    f"{p.fps:.0f}",
                )
        console.print(peers)
    paper = Table(
        title="corner finding in the same windows: ours vs the paper's Canny + Hough",
        title_justify="left",
    )
    for col in ("scenario", "method", "corner err median px", "p95 px", "failed"):
        paper.add_column(col, justify="right")
    for sc, r in res.accuracy.items():
        ce, hc = r.corner_error_px, r.paper_hough_corner_error_px
        paper.add_row(
            sc,
            "lapsight sub-pixel edges",
            f"{ce.median:.3f}" if ce else "-",
            f"{ce.p95:.3f}" if ce else "-",
            "0",
        )
        paper.add_row(
            sc,
            "paper: Canny + Hough",
            f"{hc.median:.3f}" if hc else "-",
            f"{hc.p95:.3f}" if hc else "-",
            str(r.paper_hough_failed),
        )
    console.print(paper)
    speed = Table(
        title="speed, suturing, both instruments, one core (per frame: best of 3 passes)",
        title_justify="left",
    )
    for col in (
        "size",
        "median ms",
        "p95",
        "p99",
        "all: median",
        "all: p99",
        "decode fps",
        "+track fps",
        "ratio",
    ):
        speed.add_column(col, justify="right", no_wrap=col == "size")
    for size, sp in res.speed.items():
        speed.add_row(
            size,
            f"{sp.track_ms.median:.2f}",
            f"{sp.track_ms.p95:.2f}",
            f"{sp.track_ms.p99:.2f}",
            f"{sp.track_ms_every_pass.median:.2f}",
            f"{sp.track_ms_every_pass.p99:.2f}",
            f"{sp.decode_only_fps:.0f}",
            f"{sp.decode_and_track_fps:.0f}",
            f"{sp.throughput_ratio:.2f}",
        )
    console.print(speed)


@bench.command("stream")
@click.option(
    "--resolution",
    "resolutions",
    multiple=True,
    callback=lambda c, p, v: [
        _resolution(c, p, x) for x in (v or ("640x480", "1280x720", "1920x1080"))
    ],
    help="Resolution to measure (repeat; default 640x480, 1280x720 and 1920x1080).",
)
@_jpeg_quality_option
@click.option(
    "--seconds",
    type=click.FloatRange(0.5, 600),
    default=4.0,
    show_default=True,
    help="How long each of the two runs streams.",
)
@click.option(
    "--fps",
    type=click.FloatRange(1, 240),
    default=25.0,
    show_default=True,
    help="Frame rate of the paced run (latency).",
)
@_json_option("stream")
def bench_stream_cmd(
    resolutions: list[tuple[int, int]],
    jpeg_quality: int,
    seconds: float,
    fps: float,
    json_path: Path,
) -> None:
    """The TCP JPEG stream on loopback: JPEG size, encode and decode time, the most frames per
    second it carries (reader decoding every frame, no tracking), and the latency from capture
    to the decoded frame in the reader at --fps."""
    from lapsight.bench.stream import bench_stream

    with err_console.status("measuring") as status:
        res = bench_stream(
            resolutions, jpeg_quality, seconds, fps, progress=lambda msg: status.update(Text(msg))
        )
    _print_stream_bench(res)
    _write_json(json_path, res)


def _print_stream_bench(res: StreamBench) -> None:
    """The table of ``lapsight bench stream`` from its result."""
    table = Table(
        title=f"TCP JPEG stream on loopback, JPEG {res.jpeg_quality}",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        padding=(0, 0, 0, 1),
        pad_edge=False,
    )
    for col in (
        "size",
        "KiB",
        "encode\nms",
        "decode\nms",
        "max\nfps in",
        "max fps\ndecoded",
        "Mbit/s",
        "latency\nms",
        "p99\nms",
        "drop",
        "miss",
    ):
        table.add_column(col, justify="right", no_wrap=True)
    for r in res.results:
        fast, paced = r.as_fast_as_possible, r.paced
        table.add_row(
            r.resolution,
            f"{r.jpeg_kib_median:.0f}",
            f"{r.encode.median:.1f}",
            f"{r.decode.median:.1f}",
            f"{fast.received_fps:.0f}",
            f"{fast.decoded_fps:.0f}",
            f"{fast.mbit_per_s:.0f}",
            f"{paced.latency.median:.1f}",
            f"{paced.latency.p99:.1f}",
            str(paced.dropped),
            str(paced.missing),
        )
    console.print(table)
    console.print(
        "encode/decode: median per frame; max fps with the sender encoding flat out: frames "
        "the reader received, and decoded (the newest each time); latency, paced at "
        f"{res.paced_fps:g} fps: capture timestamp to the decoded frame in the reader (encode + "
        "send + receive + decode), median and p99, with the frames dropped and missing"
    )
