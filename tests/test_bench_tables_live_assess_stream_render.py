"""``bench live``, ``bench assess``, ``bench stream`` and ``bench render`` on small real runs
(320x240, clips of a few seconds, one rate and one JPEG quality): their frozen results reach
the CLI's tables, every figure is printed as the table formats it, and the JSON keeps the keys
of the committed results (benchmarks/results/).

Nothing here depends on the machine's speed: the figures are compared with what the result
holds, never with a threshold, and dropped frames (which vary with load) are only printed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from rich.console import Console

import lapsight.cli.bench as cli_bench
from lapsight.bench.assess import AssessBench, OnlineCost, bench_assess
from lapsight.bench.live import Figure9Run, LiveBench, LiveRun, bench_live
from lapsight.bench.render import RenderBench, bench_render
from lapsight.bench.results import Summary, to_json
from lapsight.bench.stream import StreamBench, bench_stream
from tests.conftest import cli
from tests.helpers import json_shape_differences

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"
SIZE = (320, 240)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bench-cache")


@pytest.fixture(autouse=True)
def wide_console(monkeypatch):
    """The tables at 200 columns, so that no cell is cut short ("320x2…") as at 80."""
    monkeypatch.setattr(cli_bench, "console", Console(markup=False, width=200))


@pytest.fixture(scope="module")
def render() -> RenderBench:
    return bench_render([SIZE], frames=5)


@pytest.fixture(scope="module")
def stream() -> StreamBench:
    return bench_stream([SIZE], seconds=0.5, fps=25.0)


@pytest.fixture(scope="module")
def live(cache) -> LiveBench:
    """One JPEG quality, one rate, one size, 1 s sessions: a few seconds of real loopback
    station. Each run waits for its sender to finish and the station to go quiet (the bench's
    own pacing); nothing here waits on a clock."""
    return bench_live(
        cache,
        qualities=(50,),
        rates=(25,),
        rate_seconds=1.0,
        latency_seconds=1.0,
        size=SIZE,
        session_seconds=1.0,
        rate_sizes=(SIZE,),
    )


@pytest.fixture(scope="module")
def assess(cache) -> AssessBench:
    # 3 s of each: long enough for SPARC's 1 s segments (box-edges' right hand is parked that
    # early, so its smoothness is missing there, as the agreement reports).
    return bench_assess(
        cache, box_seconds=2.0, suturing_seconds=2.0, resolution=SIZE, cost_frames=400
    )


def _committed(name: str):
    return json.loads((RESULTS / f"{name}.json").read_text())


def _printed(capsys, printer, result) -> str:
    printer(result)
    return capsys.readouterr().out


def _rows(out: str) -> list[list[str]]:
    """The cells of every body row of the boxed tables printed."""
    return [[c.strip() for c in line.split("│")[1:-1]] for line in out.splitlines() if "│" in line]


def _ms(s: Summary | None, attr: str = "median", fmt: str = ".1f") -> str:
    """A latency cell as the live tables print it: "-" for a run with none."""
    return format(getattr(s, attr), fmt) if s is not None else "-"


# ------------------------------------------------------------------------------------ render ---


def test_bench_render_table_prints_every_figure(render, capsys):
    out = _printed(capsys, cli_bench._print_render_bench, render)
    (row,) = render.results
    assert row.resolution == "320x240" and row.render.n == row.jpeg_encode.n == 5
    assert row.speedup_vs_full_frame == row.full_frame_raycast_ms / row.render.median
    assert [
        row.resolution,
        f"{row.setup_s:.2f}",
        f"{row.render.median:.1f}",
        f"{row.render.p95:.1f}",
        f"{row.render.p99:.1f}",
        f"{row.jpeg_encode.median:.1f}",
        f"{row.full_frame_raycast_ms:.0f}",
        f"{row.speedup_vs_full_frame:.0f}x",
    ] in _rows(out)
    assert "gain: naive / median" in out


def test_bench_render_json_keeps_the_committed_keys(render):
    new, old = to_json(render), _committed("render")
    assert list(new) == list(old) and new["frames_per_resolution"] == 5
    assert json_shape_differences(new, old) == []
    assert json_shape_differences(new["results"][0], old["results"][0]) == []
    assert list(new["results"][0]) == list(old["results"][0])
    json.dumps(new)  # plain data


def test_bench_render_command_prints_and_writes(tmp_path, capsys):
    path = tmp_path / "render.json"
    assert cli("bench", "render", "--resolution", "320x240", "--frames", 5, "--json", path) == 0
    out = capsys.readouterr().out
    assert "renderer, suturing scenario, one core" in out and "320x240" in out
    assert json_shape_differences(json.loads(path.read_text()), _committed("render")) == []


# ------------------------------------------------------------------------------------ stream ---


def test_bench_stream_table_prints_every_figure(stream, capsys):
    out = _printed(capsys, cli_bench._print_stream_bench, stream)
    (row,) = stream.results
    fast, paced = row.as_fast_as_possible, row.paced
    assert row.resolution == "320x240" and paced.frames_sent == 12  # 0.5 s at 25 fps
    assert row.encode.n == row.decode.n == 24  # 8 distinct frames, 3 times
    # No vertical rules in this table: a row is its cells split on spaces.
    assert [
        row.resolution,
        f"{row.jpeg_kib_median:.0f}",
        f"{row.encode.median:.1f}",
        f"{row.decode.median:.1f}",
        f"{fast.received_fps:.0f}",
        f"{fast.decoded_fps:.0f}",
        f"{fast.mbit_per_s:.0f}",
        f"{paced.latency.median:.1f}",
        f"{paced.latency.p99:.1f}",
        str(paced.dropped),
        str(paced.missing),
    ] in [line.split() for line in out.splitlines()]
    assert "TCP JPEG stream on loopback, JPEG 85" in out
    assert "paced at 25 fps: capture timestamp" in out


def test_bench_stream_json_keeps_the_committed_keys(stream):
    new, old = to_json(stream), _committed("stream")
    assert list(new) == list(old) and new["paced_fps"] == 25.0 and new["seconds"] == 0.5
    assert json_shape_differences(new, old) == []
    assert json_shape_differences(new["results"][0], old["results"][0]) == []
    assert list(new["results"][0]["paced"]) == list(old["results"][0]["paced"])
    json.dumps(new)


def test_bench_stream_command_prints_and_writes(tmp_path, capsys):
    path = tmp_path / "stream.json"
    args = ("--resolution", "320x240", "--seconds", 0.5, "--fps", 20, "--json", path)
    assert cli("bench", "stream", *args) == 0
    out = capsys.readouterr().out
    assert "paced at 20 fps" in out and "320x240" in out
    new = json.loads(path.read_text())
    assert new["paced_fps"] == 20.0
    assert json_shape_differences(new["results"][0], _committed("stream")["results"][0]) == []


# -------------------------------------------------------------------------------------- live ---


def test_bench_live_tables_print_every_figure(live, capsys):
    out = _printed(capsys, cli_bench._print_live_bench, live)
    rows = _rows(out)
    ((q, f9),) = live.figure9.items()
    assert q == "50" and isinstance(f9, Figure9Run)
    assert f9.sent == 25 and f9.processed <= f9.sent  # the 1 s clip (25 fps), sent once
    assert [
        q,
        f"{f9.fps_processed:.1f}" if f9.fps_processed is not None else "-",
        f"{100 * f9.detection_rate:.2f} %" if f9.detection_rate is not None else "-",
        str(f9.dropped + f9.missing),
        _ms(f9.latency_ms),
    ] in rows
    ((size, lat),) = live.latency.items()
    assert size == "320x240" and lat.sent == 25 and not isinstance(lat, Figure9Run)
    assert [
        size,
        _ms(lat.latency_ms),
        _ms(lat.latency_ms, "p99"),
        _ms(lat.event_latency_ms),
        _ms(lat.event_latency_ms, "p99"),
        _ms(lat.readout_latency_ms),
        _ms(lat.readout_latency_ms, "p99"),
        str(lat.lost),
        f"{lat.processed}/{lat.sent}",
    ] in rows
    ((size, mr),) = live.max_rate.items()
    assert size == "320x240" and list(mr.runs) == ["25"] and mr.runs["25"].sent == 25
    assert mr.highest_fps_without_drops in (None, 25)  # which one depends on the load
    assert [size, str(mr.highest_fps_without_drops or "< 25")] in rows
    for run in (f9, lat, mr.runs["25"]):
        for s in (run.latency_ms, run.event_latency_ms, run.readout_latency_ms):
            assert s is None or (s.unit == "ms" and s.n >= 1)


def test_bench_live_json_keeps_the_committed_keys(live):
    new = to_json(live)
    assert list(new) == ["benchmark", "machine", "figure9", "latency", "max_rate"]
    assert new["benchmark"] == "live" and new["machine"]["opencv_threads"] == 1
    # Only Figure 9 knows the truth: its runs alone carry a detection rate (null or not).
    assert "detection_rate" in new["figure9"]["50"]
    assert "detection_rate" not in new["latency"]["320x240"]
    maps = ("figure9", "latency", "max_rate", "max_rate.*.runs")
    assert json_shape_differences(new, _committed("live"), maps) == []
    json.dumps(new)


def test_bench_live_command_prints_and_writes(live, monkeypatch, tmp_path, capsys):
    """The command's wiring (its result to the tables and the JSON), with the small result."""
    import lapsight.bench.live

    monkeypatch.setattr(lapsight.bench.live, "bench_live", lambda cache, progress: live)
    path = tmp_path / "live.json"
    assert cli("bench", "live", "--cache", tmp_path, "--json", path) == 0
    out = capsys.readouterr().out
    # The title wraps at its table's width, which follows the measured rates: read it whole.
    words = " ".join(out.split())
    assert "highest input rate" in words and "320x240" in out
    assert json.loads(path.read_text()) == json.loads(json.dumps(to_json(live)))


# ------------------------------------------------------------------------------------ assess ---


def test_bench_assess_tables_print_every_figure(assess, capsys):
    out = _printed(capsys, cli_bench._print_assess_bench, assess)
    rows = _rows(out)
    c = assess.online_cost
    assert isinstance(c, OnlineCost) and c.per_frame.n == 400 and c.instruments == 2
    base = assess.agreement["box-edges"].offline_metrics_ms_per_frame
    assert [
        f"{c.per_frame.median:.4f}",
        f"{c.per_frame.p99:.4f}",
        "<= 0.05 ms",
        f"{base:.4f}",
    ] in rows
    assert list(assess.agreement) == ["box-edges", "suturing"]
    # Suturing moves both hands from the start: every judged metric of both is there.
    assert len(assess.agreement["suturing"].metrics) == 6
    for sc, r in assess.agreement.items():
        assert set(r.truth_in_view) == {"default bridge", "1 s bridge"}
        for key, m in r.metrics.items():
            rel = m.relative_difference
            assert [
                sc,
                key,
                f"{m.tracked:.4g}" if m.tracked is not None else "-",
                f"{m.truth:.4g}" if m.truth is not None else "-",
                f"{100 * rel:+.1f} %" if rel is not None else "-",
                f"{100 * m.target:.0f} %",
                {True: "yes", False: "NO", None: "-"}[m.within_target],
            ] in rows
        for key in r.truth_in_view["default bridge"]:
            cells = [sc, key]
            for label in ("default bridge", "1 s bridge"):
                seen = r.truth_in_view[label].get(key)
                rel = seen.relative_difference if seen is not None else None
                cells.append(f"{100 * rel:+.1f} %" if rel is not None else "-")
            assert cells in rows


def test_bench_assess_json_keeps_the_committed_keys(assess):
    new, old = to_json(assess), _committed("assess")
    assert list(new) == list(old) and list(new["online_cost"]) == list(old["online_cost"])
    for sc in ("box-edges", "suturing"):
        assert list(new["agreement"][sc]) == list(old["agreement"][sc])
        for key, m in new["agreement"][sc]["metrics"].items():
            assert list(m) == list(old["agreement"][sc]["metrics"][key])
            assert m == new["agreement"][sc]["full"]["metrics"][key]  # the same row
    maps = (
        "agreement.*.metrics",
        "agreement.*.truth_in_view.*",
        "agreement.*.full.metrics",
        "agreement.*.full.missing",
    )
    assert json_shape_differences(new, old, maps) == []
    json.dumps(new)


def test_bench_assess_command_prints_and_writes(assess, monkeypatch, tmp_path, capsys):
    import lapsight.bench.assess

    monkeypatch.setattr(
        lapsight.bench.assess, "bench_assess", lambda cache, box_seconds, progress: assess
    )
    path = tmp_path / "assess.json"
    assert cli("bench", "assess", "--cache", tmp_path, "--json", path) == 0
    out = capsys.readouterr().out
    assert "tracked vs truth, 1920x1080" in out and "suturing" in out
    assert json.loads(path.read_text()) == json.loads(json.dumps(to_json(assess)))


def test_a_run_without_figures_prints_dashes(capsys):
    """A run whose station processed nothing has no latencies: the tables say "-". Built by
    hand, as no real run can be made to process nothing on demand."""
    empty = LiveRun(0, 0, 0, 0, None, None, None, None)
    res = LiveBench(
        benchmark="live",
        machine={},
        figure9={"10": Figure9Run(0, 0, 0, 0, None, None, None, None, detection_rate=None)},
        latency={"1920x1080": empty},
        max_rate={},
    )
    rows = _rows(_printed(capsys, cli_bench._print_live_bench, res))
    assert ["10", "-", "-", "0", "-"] in rows
    assert ["1920x1080", "-", "-", "-", "-", "-", "-", "0", "0/0"] in rows
