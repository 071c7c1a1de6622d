"""The tables of ``lapsight bench pipeline`` on the real result of a small run (a 1 s clip at
320x240, one run of each whole process, a 1-frame start-up clip): each figure is in the printed
table as the printer formats it, the ratios are the floor's time over the command's, --decode roi
wrote the very trajectory of --decode full, and the result's JSON has the key paths of the
committed benchmarks/results/pipeline.json."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from lapsight.bench.pipeline import MODES, PipelineBench, bench_live_pipeline, bench_pipeline
from lapsight.bench.results import to_json
from lapsight.sources import jpeg
from tests.test_bench_tables_batch import has_row
from tests.test_bench_tables_robustness_edges import key_paths

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
pytestmark = pytest.mark.skipif(not jpeg.available(), reason="the cropped decoder is not built")


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> PipelineBench:
    cache = tmp_path_factory.mktemp("cache")
    res = bench_pipeline(
        cache,
        repeat=1,
        clips=(("suturing", 320, 240, 1.0),),
        startup_repeat=1,
        startup_size=(320, 240),
        live=False,
    )
    live = bench_live_pipeline(cache, sizes=((320, 240),), rates=(10,), streams=(1, 2), seconds=1.0)
    return dataclasses.replace(res, live=live)


def _printed(result: PipelineBench, width: int = 160) -> str:
    from lapsight.cli import bench as bench_cli

    out = io.StringIO()
    saved = bench_cli.console
    bench_cli.console = Console(file=out, width=width, color_system=None)
    try:
        bench_cli._print_pipeline_bench(result)
    finally:
        bench_cli.console = saved
    return out.getvalue()


def test_every_command_ran_as_a_whole_process_and_the_ratios_follow(result):
    (clip,) = result.clips
    assert clip.frames == 25 and clip.resolution == "320x240"
    runs = [clip.decode_only, *clip.track.values()]
    assert all(len(r.wall_s) == 1 and r.median_s == r.wall_s[0] > 0 for r in runs)
    assert all(r.median_cpu_s > 0 for r in runs)
    for mode in MODES:
        assert clip.ratio[mode] == pytest.approx(
            clip.decode_only.median_s / clip.track[mode].median_s, abs=6e-4
        )
        assert clip.track[mode].fps == pytest.approx(25 / clip.track[mode].median_s, rel=1e-3)
    assert result.whole_process
    assert result.startup.track.median_s > 0 and len(result.startup.track.wall_s) == 1


def test_roi_decoding_wrote_the_trajectory_of_full_decoding(result):
    (clip,) = result.clips
    a = clip.roi_vs_full
    assert a.identical and a.status_differs == 0
    assert a.corner_max_px == 0.0 and a.tip_max_mm == 0.0
    assert a.detection_rate[0] == a.detection_rate[1]
    assert 0 < clip.roi_decoded_share < 1.0


def test_the_tables_show_the_figures(result):
    narrow = _printed(result, 80)  # a terminal's default width: nothing cut short
    assert "…" not in narrow, narrow
    text = _printed(result)
    (c,) = result.clips
    assert has_row(
        text,
        [
            c.clip,
            str(c.frames),
            f"{c.decode_only.median_s:.2f}",
            *(f"{c.track[m].median_s:.2f}" for m in ("opencv", "full", "roi")),
        ],
    ), text
    assert has_row(
        text,
        [
            c.clip,
            *(f"{c.ratio[m]:.2f}x" for m in ("opencv", "full", "roi")),
            f"{100 * c.roi_decoded_share:.0f} %",
            str(c.roi_misses),
        ],
    ), text
    assert has_row(
        text,
        [
            c.clip,
            "identical",
            *(
                ["identical"]
                if c.opencv_vs_full.identical
                else [
                    f"{c.opencv_vs_full.status_differs} statuses, corners "
                    f"{c.opencv_vs_full.corner_max_px:.3g} px, tips "
                    f"{c.opencv_vs_full.tip_max_mm:.3g} mm"
                ]
            ),
            f"{100 * c.roi_vs_full.detection_rate[1]:.2f} %",
            f"{100 * c.opencv_vs_full.detection_rate[0]:.2f} %",
        ],
    ), text
    assert f"median {result.startup.track.median_s:.2f} s of 1 runs" in " ".join(text.split())


def test_the_live_part_counts_every_frame_of_every_box(result):
    live = result.live
    assert live is not None and set(live.highest_fps) == {"320x240"}
    rated = {r.decode: r for r in live.runs if r.fps == 10.0}
    for decode in ("roi", "full"):
        run = rated[decode]
        assert run.sent == (10,) and run.fps == 10.0
        assert 0 < run.processed[0] <= 10 and run.lost[0] >= 0
        assert live.highest_fps["320x240"][decode] == (10.0 if run.kept_up else None)
    boxes = [r for r in live.runs if r.decode == "roi" and r.fps == 25.0]
    assert [r.streams for r in boxes][:1] == [1]
    assert all(len(r.sent) == r.streams and r.sent[0] == 50 for r in boxes)
    expected = 0  # the most boxes before the first count that lost a frame
    for r in boxes:
        if not r.kept_up:
            break
        expected = r.streams
    assert live.streams_at_25["320x240"] == expected
    text = " ".join(_printed(result).split())
    assert "sender: on the same machine" in text


def test_the_json_has_the_committed_keys(result):
    committed = json.loads((RESULTS / "pipeline.json").read_text())
    mine = to_json(result)
    any_key = ("machine", "highest_fps", "streams_at_25")  # keyed by the sizes run
    assert key_paths(mine, any_key=any_key) == key_paths(committed, any_key=any_key)
