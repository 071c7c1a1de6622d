"""The house's plan (docs/architecture.md): the packages keep to their layers, no module imports
itself through others, and the per-frame stages are built in one place."""

from __future__ import annotations

import ast
from pathlib import Path

import grimp
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

SRC = Path(__file__).resolve().parents[1] / "src" / "lapsight"


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph("lapsight", cache_dir=None)


def test_the_packages_keep_to_their_layers():
    """pyproject.toml's import-linter contract: a package imports only from the layers below."""
    from importlinter.cli import lint_imports

    assert lint_imports(no_cache=True, no_logo=True) == 0  # its report says which import broke


def test_no_module_imports_itself_through_others(graph):
    """Strongly connected components of the module graph (lazy imports inside functions count
    too): every one a single module."""
    mods = sorted(graph.modules)
    at = {m: k for k, m in enumerate(mods)}
    rows, cols = [], []
    for m in mods:
        for i in graph.find_modules_directly_imported_by(m):
            if i in at and i != m:
                rows.append(at[m])
                cols.append(at[i])
    adj = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(mods), len(mods)))
    n, label = connected_components(adj, directed=True, connection="strong")
    cycles = [
        sorted(m for m, lab in zip(mods, label, strict=True) if lab == k)
        for k in range(n)
        if (label == k).sum() > 1
    ]
    assert cycles == []


def _calls(name: str) -> list[str]:
    """``module:line`` of every call of ``name(...)`` in the package's source."""
    found = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call):
                f = node.func
                called = f.id if isinstance(f, ast.Name) else getattr(f, "attr", None)
                if called == name:
                    found.append(f"{path.relative_to(SRC).as_posix()}:{node.lineno}")
    return found


def test_the_stages_are_built_in_one_place():
    """The 2D tracker and the 3D estimators are made by the frame processor alone (the
    estimators through pose/estimators.py's factory), so a stage is added in one place."""
    assert {c.split(":")[0] for c in _calls("MarkerTracker")} == {"processing.py"}
    assert {c.split(":")[0] for c in _calls("make_estimator")} == {"processing.py"}
    for kind in ("ModelEstimator", "PaperEstimator"):
        assert {c.split(":")[0] for c in _calls(kind)} == {"pose/estimators.py"}, kind


def test_a_new_package_is_placed_in_a_layer():
    """Every package and top-level module of lapsight is named in the layers contract, so a new
    one cannot slip in unchecked."""
    import tomllib

    cfg = tomllib.loads((SRC.parents[1] / "pyproject.toml").read_text())
    (contract,) = cfg["tool"]["importlinter"]["contracts"]
    named = {
        part.strip() for layer in contract["layers"] for part in layer.replace(":", "|").split("|")
    }
    present = {
        p.stem if p.is_file() else p.name
        for p in SRC.iterdir()
        if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()
    }
    assert present - named == set()
    assert named - present == set()


def test_the_architecture_page_shows_todays_import_graph():
    """docs/architecture.md's table is what scripts/import_graph.py prints now."""
    import subprocess
    import sys

    root = SRC.parents[1]
    out = subprocess.run(
        [sys.executable, str(root / "scripts" / "import_graph.py")],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    page = (root / "docs" / "architecture.md").read_text()
    rows = [
        line for line in out.splitlines() if line.startswith("| ") and "(lapsight) | -" not in line
    ]
    assert len(rows) > 20
    missing = [row for row in rows if row not in page.splitlines()]
    assert missing == [], "regenerate the table: .venv/bin/python scripts/import_graph.py"
    assert out.rstrip().endswith("cycles: none")
