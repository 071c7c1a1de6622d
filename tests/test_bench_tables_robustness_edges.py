"""The tables of ``lapsight bench robustness`` and ``lapsight bench edges`` on real results of
small runs: each figure of the result is in the printed table as the printer formats it, and the
result's JSON has the key paths of the committed files in benchmarks/results (the contract the
typed results of :mod:`lapsight.bench.results` keep)."""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import pytest
from rich.console import Console

from lapsight.bench.edges import LIGHTINGS, EdgesBench, bench_edges
from lapsight.bench.results import to_json
from lapsight.bench.robustness import (
    FailedVariant,
    RobustnessBench,
    VariantResult,
    bench_robustness,
)

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
HD_VARIANT = 1  # 1280x720 pinhole, no distractors: the cheapest variant whose targets apply
SECONDS = 2.0  # of box-edges per variant: enough for the pad's pose and both bands' figures
# Every target check a variant can have, as the committed run (all 24 variants) names them.
TARGET_CHECKS = {
    k
    for v in json.loads((RESULTS / "robustness.json").read_text())["variants"]
    for k in v["checks"]
}


def key_paths(value: object, at: str = "", any_key: tuple[str, ...] = ()) -> set[str]:
    """Every key path of JSON data ("/results/[]/by_sigma"; a list's items as "[]"). The keys of
    a map named in ``any_key`` vary with the run (blur sigmas): they are all spelt "*"."""
    out: set[str] = set()
    if isinstance(value, dict):
        wild = at.rsplit("/", 1)[-1] in any_key
        for k, v in value.items():
            p = f"{at}/{'*' if wild else k}"
            out |= {p} | key_paths(v, p, any_key)
    elif isinstance(value, list):
        for v in value:
            out |= key_paths(v, f"{at}/[]", any_key)
    return out


def rows(text: str) -> list[list[str]]:
    """The printed lines as whitespace-separated words."""
    return [line.split() for line in text.splitlines()]


def has_row(text: str, cells: list[str]) -> bool:
    """Whether a printed line of a table without column rules holds exactly ``cells``."""
    return " ".join(cells).split() in rows(text)


@pytest.fixture
def printed(monkeypatch):
    """The CLI's console swapped for one wide enough never to wrap a cell; call it for the text
    printed so far."""
    import lapsight.cli.bench as cli_bench

    con = Console(file=io.StringIO(), width=400, markup=False, color_system=None, record=True)
    monkeypatch.setattr(cli_bench, "console", con)
    return con.export_text


# --------------------------------------------------------------------------- robustness ------
@pytest.fixture(scope="module")
def robustness_cache(tmp_path_factory) -> Path:
    """The variants' renders, shared by this module's runs (setting B reuses setting A's)."""
    return tmp_path_factory.mktemp("robustness-cache")


@pytest.fixture(scope="module")
def robustness(robustness_cache) -> RobustnessBench:
    """A real run of one HD variant's setting A, and a variant that fails (no variant -1)."""
    return bench_robustness(robustness_cache, [-1, HD_VARIANT], seconds=SECONDS, setting_b=False)


def _committed_robustness() -> dict:
    data = json.loads((RESULTS / "robustness.json").read_text())
    for v in data["variants"]:
        # The committed run predates the two counts the writer added beside it (same commit).
        if "B" in v:
            v["B"].setdefault("still_spells", dict.fromkeys(v["B"]["trocar_error_mm"], 0))
            v["B"].setdefault("touches", dict.fromkeys(v["B"]["trocar_error_mm"], 0))
    return data


def _expected_rows(res: RobustnessBench) -> tuple[list[list[str]], list[list[str]]]:
    """Each variant's cells in tables A and B, formatted as the printer formats them."""
    a, b = [], []
    for r in res.variants:
        if isinstance(r, FailedVariant):
            a.append([str(r.variant), "failed", r.error[:60]])
            continue
        m, c, p = (r.A.estimators[k].both for k in ("model", "model-live", "paper"))
        misses = sum(not ok for ok in r.checks.values())
        a.append(
            [
                str(r.variant),
                "fish" if r.model == "fisheye" else "pin",
                f"{r.resolution[1]}p",
                f"{100 * m.detection:.1f}",
                f"{max(m.rmse_mm):.2f}",
                f"{max(m.max_mm):.2f}",
                f"{max(c.max_mm):.2f}",
                f"{m.ray_bias_pct:+.2f}",
                f"{max(abs(d.error_mm) for d in r.A.diameter.values()):.3f}",
                f"{100 * m.coverage:.1f}",
                str(m.false_detections),
                "-" if not r.checks else ("ok" if not misses else str(misses)),
            ]
        )
        B = r.B
        b.append(
            [
                str(r.variant),
                f"{max(p.rmse_mm):.2f}",
                f"{max(p.max_mm):.2f}",
                *(
                    [
                        f"{max(B.trocar_error_mm.values()):.1f}",
                        *(f"{v:.2f}" for v in B.calibrated_diameter_mm.values()),
                        f"{max(B.model.both.rmse_mm):.2f}",
                        f"{max(B.model.both.max_mm):.2f}",
                        f"{B.model.both.ray_bias_pct:+.2f}",
                    ]
                    if B
                    else ["-"] * 5
                ),
            ]
        )
    return a, b


def _check_robustness_table(res: RobustnessBench, text: str) -> None:
    table_a, table_b = _expected_rows(res)
    for cells in table_a + table_b:
        assert has_row(text, cells), (cells, text)
    s = res.summary
    if s.worst_offline_max_mm is not None:
        assert (
            f"{s.variants} variants ({s.hd_variants} at 1280x720 or above); worst: variant "
            f"{s.worst_variant} (offline max {s.worst_offline_max_mm:.2f} mm); "
        ) in text
    for name, variants in s.misses.items():
        assert f"{name} in {list(variants)}" in text
    assert ("every target met" in text) is s.all_targets_met


def _check_robustness_json(res: RobustnessBench, with_b: bool) -> None:
    committed = _committed_robustness()
    ours = to_json(res)
    json.dumps(ours)  # plain JSON data
    failed = [v for v in ours["variants"] if "error" in v]
    ours["variants"] = [v for v in ours["variants"] if "error" not in v]
    # Which targets apply, and which were missed, depends on the variant and the run: those two
    # maps are compared by their names, not key by key.
    names = set(TARGET_CHECKS)
    for v in ours["variants"]:
        assert v["checks"] and set(v["checks"]) <= names
    assert set(ours["summary"]["misses"]) <= names
    leaves = ("checks", "misses")
    want = {p for p in key_paths(committed) if not any(f"/{k}/" in p for k in leaves)}
    if not with_b:
        want = {p for p in want if not p.startswith("/variants/[]/B")}
    got = {p for p in key_paths(ours) if not any(f"/{k}/" in p for k in leaves)}
    assert got == want
    assert failed == [
        {"variant": r.variant, "error": r.error}
        for r in res.variants
        if isinstance(r, FailedVariant)
    ]


def test_the_robustness_tables_print_every_figure_of_a_real_run(robustness, printed):
    from lapsight.cli.bench import _print_robustness_bench

    ok = [r for r in robustness.variants if isinstance(r, VariantResult)]
    assert [r.variant for r in robustness.variants] == [-1, HD_VARIANT]
    assert len(ok) == 1 and ok[0].B is None and ok[0].checks  # HD: its targets checked
    assert robustness.summary.failed == (-1,)
    _print_robustness_bench(robustness)
    _check_robustness_table(robustness, printed())


def test_the_robustness_json_keeps_its_keys_and_crosses_processes(robustness):
    _check_robustness_json(robustness, with_b=False)
    # --jobs sends each variant's result back from its process: it pickles whole.
    back = pickle.loads(pickle.dumps(robustness))
    assert json.dumps(to_json(back)) == json.dumps(to_json(robustness))


@pytest.mark.slow
def test_the_robustness_tables_and_json_with_setting_b(robustness_cache, printed):
    """Setting B needs the variant's 12 s sweep rendered and calibrated (about a minute)."""
    from lapsight.cli.bench import _print_robustness_bench

    res = bench_robustness(robustness_cache, [HD_VARIANT], seconds=SECONDS, setting_b=True)
    (r,) = res.variants
    assert isinstance(r, VariantResult) and r.B is not None
    _print_robustness_bench(res)
    _check_robustness_table(res, printed())
    _check_robustness_json(res, with_b=True)


# --------------------------------------------------------------------------------- edges -----
@pytest.fixture(scope="module")
def edges() -> EdgesBench:
    """A real run, as small as it comes: two lightings at the first size (two blurs under the
    default, one under the other) and the default lighting at a second size, 8 frames a band."""
    return bench_edges(
        resolutions=((320, 240), (480, 270)),
        lightings=LIGHTINGS[:2],
        sigmas=(0.0, 0.6),
        frames=8,
        lighting_sigmas=(0.6,),
        lighting_frames=8,
        large_frames=8,
        segments=2,
    )


def test_the_edges_table_prints_every_figure_of_a_real_run(edges, printed):
    from lapsight.cli.bench import _print_edges_bench

    assert [(r.resolution, r.lighting.name, list(r.by_sigma)) for r in edges.results] == [
        ("320x240", "default", ["0", "0.6"]),
        ("320x240", LIGHTINGS[1].name, ["0.6"]),
        ("480x270", "default", ["0.6"]),
    ]
    _print_edges_bench(edges)
    text = printed()
    # The table has column rules: its rows are the lines cut at them.
    lines = [[c.strip() for c in ln.strip().strip("│┃").split("│")] for ln in text.splitlines()]
    for row in edges.results:
        for sig, by in row.by_sigma.items():
            for band, r in by.items():
                head = [row.resolution, row.lighting.name, sig, band]
                if r is None:
                    assert [*head, "0", "", "", "", ""] in lines
                    continue
                assert [
                    *head,
                    str(r.frames),
                    f"{r.width_bias_px:+.3f} ({r.width_bias_pct:+.2f} %)",
                    f"{r.length_bias_px:+.3f} ({r.length_bias_pct:+.2f} %)",
                    " ".join(f"{v:+.2f}" for v in r.along_bias_px),
                    " ".join(f"{v:+.2f}" for v in r.across_bias_px),
                ] in lines, (head, text)
    w = edges.worst
    assert (
        f"worst: width {w.width_bias_px:.3f} px ({w.width_bias_pct:.2f} %), length "
        f"{w.length_bias_px:.3f} px ({w.length_bias_pct:.2f} %), corner along "
        f"{w.along_bias_px:.3f} px, across {w.across_bias_px:.3f} px"
    ) in text


def test_the_edges_json_keeps_its_keys(edges):
    committed = json.loads((RESULTS / "edges.json").read_text())
    for row in committed["results"]:
        # A run committed before issue 14's one spelling (089b866) says "colours"; "colors"
        # since (benchmarks/results/edges.json was run again on 2026-12-24).
        if "colours" in row["lighting"]:
            row["lighting"]["colors"] = row["lighting"].pop("colours")
    ours = to_json(edges)
    json.dumps(ours)  # plain JSON data
    assert key_paths(ours, any_key=("by_sigma",)) == key_paths(committed, any_key=("by_sigma",))
    assert ours["results"][0]["lighting"] == {
        "name": "default",
        "light_dir": list(LIGHTINGS[0].light_dir),
        "ambient": LIGHTINGS[0].ambient,
        "diffuse": LIGHTINGS[0].diffuse,
        "stops": 0.0,
        "colors": ["blue", "green"],
    }
