"""``bench track`` and ``bench accuracy`` on small real runs (320x240, 1 s clips): their frozen
results reach the CLI's tables, every figure is printed as the table formats it, and the JSON
keeps the keys of the committed results (benchmarks/results/)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lapsight.bench.accuracy import AccuracyBench, bench_accuracy
from lapsight.bench.results import Summary, to_json
from lapsight.bench.track import TrackBench, bench_track
from lapsight.cli.bench import _print_accuracy_bench, _print_track_bench
from tests.helpers import json_shape_differences

RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"
SIZE = (320, 240)


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bench-cache")  # both benches share the box-edges clip


@pytest.fixture(scope="module")
def track(cache) -> TrackBench:
    return bench_track(
        cache, SIZE, (SIZE,), box_seconds=1.0, suturing_seconds=1.0, speed_seconds=1.0
    )


def _committed(name: str):
    return json.loads((RESULTS / f"{name}.json").read_text())


@pytest.fixture(autouse=True)
def wide(monkeypatch):
    """A wide terminal, so no table cell wraps a figure over two lines."""
    from lapsight.cli._console import console

    # The private attribute: undoing a set of the ``width`` property would pin the console at
    # the width it had then, for every later test (COLUMNS ignored).
    monkeypatch.setattr(console, "_width", 250)


def _row(out: str, first: str) -> list[str]:
    """The cells of the table row whose first cell is ``first``."""
    for line in out.splitlines():
        cells = [c.strip() for c in line.split("│")[1:-1]]
        if cells and cells[0] == first:
            return cells
    raise AssertionError(f"no row {first!r} in:\n{out}")


def _printed(capsys, printer, result) -> str:
    printer(result)
    return capsys.readouterr().out


def test_bench_track_tables_print_every_figure(track, capsys):
    out = _printed(capsys, _print_track_bench, track)
    assert set(track.accuracy) == set(track.peers) == {"box-edges", "suturing"}
    for sc, r in track.accuracy.items():
        assert r.corner_error_px is not None and r.detection_rate is not None  # bands in view
        assert r.corner_error_px.unit == "px" and r.track_ms.unit == "ms"
        expected = [
            sc,
            f"{r.corner_error_px.median:.3f}",
            f"{r.corner_error_px.p95:.3f}",
            f"{100 * r.detection_rate:.2f} %",
            f"{r.gap_frames_with_position}/{r.gap_frames}",
            f"{r.fps:.0f}",
            str(r.paper_hough_failed),
        ]
        if r.paper_hough_corner_error_px is not None:
            expected.append(f"{r.paper_hough_corner_error_px.median:.3f}")
        for text in expected:
            assert text in out, (sc, text)
        for method, p in track.peers[sc].items():
            assert method in out
            assert str(p.visible_frames_without_estimate) in out
            if p.centroid_error_px is not None:
                assert f"{p.centroid_error_px.median:.2f}" in out
    ((size, sp),) = track.speed.items()
    assert size == "320x240" and sp.passes == 3
    assert sp.track_ms.n == sp.track_ms_every_pass.n // 3  # best of 3: one time a frame
    row = next(line for line in out.splitlines() if "320x240" in line)
    for v in (sp.track_ms.median, sp.track_ms.p95, sp.track_ms.p99):
        assert f"{v:.2f}" in row
    assert f"{sp.throughput_ratio:.2f}" in row


def test_bench_track_json_keeps_the_committed_keys(track):
    new = to_json(track)
    assert list(new)[:1] == ["benchmark"] and new["benchmark"] == "track"
    assert new["accuracy"]["suturing"]["corner_error_px"].keys() == {
        "median_px", "p95_px", "p99_px", "max_px", "mean_px", "n"
    }  # fmt: skip
    json.dumps(new)  # plain data
    maps = ("accuracy", "peers", "peers.*", "speed")
    assert json_shape_differences(new, _committed("track"), maps) == []


def test_bench_accuracy_tables_print_every_figure_and_keep_the_json_keys(cache, capsys):
    res = bench_accuracy(
        cache, (SIZE,), box_seconds=1.0, suturing_seconds=1.0, realistic=False, speed_seconds=1.0
    )
    assert isinstance(res, AccuracyBench) and res.realistic is None
    out = _printed(capsys, _print_accuracy_bench, res)
    ((size, by),) = res.box_edges.items()
    assert size == "320x240" and set(by) == {"model", "model-causal", "model-live", "paper"}
    for name, ev in by.items():
        row = next(line for line in out.splitlines() if f" {name} " in line and size in line)
        for v in (*ev.detected.max_abs_mm, *ev.detected.rmse_mm):
            assert f"{v:.3g}" in row, (name, v)
        assert set(ev.instruments) == {"left", "right"}
    assert res.suturing_gaps is not None and res.suturing_gaps.gap_max_s == 0.5
    for name, g in res.suturing_gaps.by_estimator.items():
        assert _row(out, name)[1:3] == [str(g.gap_frames), str(g.gap_frames_without_position)]
    for name, sp in res.estimate_ms_per_instrument.items():
        assert isinstance(sp.best, Summary)
        assert f"{sp.best.median:.3f}" in out and f"{sp.every_pass.median:.3f}" in out, name
    new = to_json(res)
    assert new["realistic"] == {}  # not run: an empty object, as before
    assert new["suturing_gaps"]["gap_max_s"] == 0.5
    assert "every_pass" in new["estimate_ms_per_instrument"]["paper"]
    maps = ("box_edges", "box_edges.*.*.instruments", "realistic.*.*")
    assert json_shape_differences(new, _committed("accuracy"), maps) == []
    speed_only = bench_accuracy(cache, (SIZE,), speed_only=True, speed_seconds=1.0)
    assert to_json(speed_only)["box_edges"] == {} and speed_only.suturing_gaps is None
    assert "estimate_ms_beside_decoding" not in to_json(speed_only)
    _print_accuracy_bench(speed_only)
    assert "3D estimation" in capsys.readouterr().out


@pytest.mark.slow
def test_bench_accuracy_realistic_table(cache, capsys):
    """The realistic set-ups (pose from the pad, trocars from a sweep): a sweep clip and a
    trocar calibration, about 20 s more, so behind the slow marker."""
    res = bench_accuracy(cache, (SIZE,), box_seconds=1.0, suturing_seconds=1.0, speed_seconds=1.0)
    assert res.realistic is not None
    out = _printed(capsys, _print_accuracy_bench, res)
    p, q = res.realistic.pose_from_pad, res.realistic.pose_from_pad_and_trocars
    assert f"camera centre off by {p.camera_centre_error_mm:.2f} mm" in out
    for name, e in q.trocar_error_mm.items():
        assert f"{name} {e:.1f} mm" in out
    new = to_json(res)["realistic"]
    assert new["pose_from_pad_and_trocars"]["model"]["detected"]["n"] == q.model.detected.n
    maps = ("box_edges", "box_edges.*.*.instruments", "realistic.*.*", "realistic.*.*.*")
    assert json_shape_differences(to_json(res), _committed("accuracy"), maps) == []
