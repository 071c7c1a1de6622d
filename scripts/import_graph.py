#!/usr/bin/env python
"""The import graph between lapsight's packages, as docs/architecture.md shows it::

    .venv/bin/python scripts/import_graph.py            # a Markdown table
    .venv/bin/python scripts/import_graph.py --mermaid  # a Mermaid flowchart

A package (or top-level module) imports another when any of its modules does, at the top of a
file or inside a function (grimp, the graph behind import-linter). Cycles between packages are
listed below the table; there should be none (tests/test_architecture.py).
"""

from __future__ import annotations

import argparse
import collections
import sys

import grimp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components


def package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "(lapsight)"


def edges() -> dict[str, set[str]]:
    g = grimp.build_graph("lapsight", cache_dir=None)
    out: dict[str, set[str]] = collections.defaultdict(set)
    for m in g.modules:
        out[package(m)]  # every package, even one that imports nothing
        for i in g.find_modules_directly_imported_by(m):
            if i.startswith("lapsight") and package(i) != package(m):
                out[package(m)].add(package(i))
    return out


def cycles(e: dict[str, set[str]]) -> list[list[str]]:
    names = sorted(e)
    at = {n: k for k, n in enumerate(names)}
    pairs = [(at[a], at[b]) for a in names for b in e[a] if b in at]
    rows, cols = zip(*pairs, strict=True) if pairs else ((), ())
    adj = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
    n, label = connected_components(adj, directed=True, connection="strong")
    return [
        [x for x, lab in zip(names, label, strict=True) if lab == k]
        for k in range(n)
        if (label == k).sum() > 1
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mermaid", action="store_true", help="a Mermaid flowchart, not a table")
    args = ap.parse_args(argv)
    e = edges()
    if args.mermaid:
        print("flowchart TD")
        for a in sorted(e):
            for b in sorted(e[a]):
                print(f"    {a.strip('()')} --> {b.strip('()')}")
    else:
        print("| package | imports from |")
        print("|---|---|")
        for a in sorted(e):
            print(f"| {a} | {', '.join(sorted(e[a])) or '-'} |")
    found = cycles(e)
    print()
    print("cycles: " + ("; ".join(" <-> ".join(c) for c in found) if found else "none"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
