"""The tables of ``lapsight bench batch`` on the real result of a small run (two short sessions,
a real local Dask cluster, a real SQLite file and a throwaway PostgreSQL cluster): each figure
is in the printed table as the printer formats it, the result's JSON has the key paths of the
committed benchmarks/results/batch.json, and the store's rows stored equal the rows sent."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import pytest
from rich.console import Console

from lapsight.bench.centre import CentreBench, bench_batch
from lapsight.bench.results import to_json
from tests.test_bench_tables_robustness_edges import key_paths

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> CentreBench:
    return bench_batch(
        tmp_path_factory.mktemp("cache"),
        sessions=2,
        width=320,
        height=240,
        seconds=0.5,
        repeat=1,
        writers=2,
        per_writer=3,
    )


def has_row(text: str, cells: list[str]) -> bool:
    """Whether a printed table line holds exactly ``cells`` (its box rules left out)."""
    want = " ".join(cells).split()
    return any([w for w in line.split() if w not in "│┃"] == want for line in text.splitlines())


def _printed(result: CentreBench) -> str:
    from lapsight.cli import bench as bench_cli

    out = io.StringIO()
    saved = bench_cli.console
    bench_cli.console = Console(file=out, width=200, color_system=None)
    try:
        bench_cli._print_batch_bench(result)
    finally:
        bench_cli.console = saved
    return out.getvalue()


def test_the_batch_runs_count_every_session_and_frame(result):
    assert [r.workers for r in result.runs] == [1, 2]
    assert all(r.sessions == 2 for r in result.runs)
    assert result.frames == result.runs[0].frames == result.runs[1].frames > 0
    one, two = result.by_workers["1"], result.by_workers["2"]
    assert result.speedup == pytest.approx(one.wall_s_median / two.wall_s_median)
    assert one.frames_per_s == pytest.approx(result.frames / one.wall_s_median)
    # Busy cores: between nothing and the machine's cores; frames per busy core-second.
    assert all(0 < b <= (os.cpu_count() or 1) + 0.05 for b in result.cores_busy)
    assert one.frames_per_core_s == pytest.approx(one.frames_per_s / one.cores_busy)
    assert result.efficiency_per_core == pytest.approx(
        two.frames_per_core_s / one.frames_per_core_s
    )
    assert one.sessions_per_hour == pytest.approx(3600 * 2 / one.wall_s_median)


def test_the_store_keeps_every_row_sent_on_both_backends(result):
    backends = {s.backend: s for s in result.store}
    assert set(backends) | set(result.skipped) == {"sqlite", "postgresql"}
    for s in result.store:
        assert (s.sent, s.stored, s.errors) == (6, 6, [])
        assert 0 < s.p50_ms <= s.p99_ms
        assert s.kib_per_session > 0


def test_the_tables_show_the_figures(result):
    text = _printed(result)
    for f in result.by_workers.values():
        assert has_row(
            text,
            [
                str(f.workers),
                str(f.runs),
                f"{f.wall_s_median:.1f}",
                f"{f.wall_s_min:.1f}..{f.wall_s_max:.1f}",
                f"{f.sessions_per_hour:.0f}",
                f"{f.frames_per_s:.1f}",
                f"{f.cores_busy:.2f}",
                f"{f.frames_per_core_s:.1f}",
            ],
        ), text
    assert f"speed-up {result.speedup:.2f}x over 1 worker" in text
    for s in result.store:
        assert has_row(
            text,
            [
                s.backend,
                "2",
                "6",
                "6",
                "0",
                f"{s.p50_ms:.1f}",
                f"{s.p99_ms:.1f}",
                f"{s.wall_s:.1f}",
                f"{s.kib_per_session:.1f}",
            ],
        ), text
        assert s.server.split()[0] in ("SQLite", "PostgreSQL") and s.server in text


def test_the_json_has_the_committed_keys(result):
    if result.skipped:
        pytest.skip(f"not every part ran here: {result.skipped}")
    committed = json.loads((RESULTS / "batch.json").read_text())
    mine = to_json(result)
    assert key_paths(mine, any_key=("machine",)) == key_paths(committed, any_key=("machine",))
