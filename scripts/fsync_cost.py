#!/usr/bin/env python
"""What ``--fsync`` costs (issue 13, point 8): a session's trajectory writer flushed as lapsight
flushes it, with and without ``os.fsync`` at each flush, on the disk of ``--dir``.

Each of ``--flushes`` rounds writes one second of rows (25 frames x 2 instruments, with corners
and standard deviations, as the station writes them), then times ``flush()`` alone. The two
settings alternate round by round (the same disk, the same load). Reported per setting: median,
p95, p99 and max of the flush time in ms, as a table and as JSON (``--json``). Only the flush
is timed, not the process.

    .venv/bin/python scripts/fsync_cost.py                 # 200 flushes each, in a temp folder
    .venv/bin/python scripts/fsync_cost.py --dir /mnt/usb  # the disk a station would write to
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lapsight.formats import TrajectoryWriter


def one_second(writer: TrajectoryWriter, frame0: int) -> None:
    corners = np.array([[100.0, 100.0], [110.0, 104.0], [130.0, 90.0], [120.0, 86.0]])
    for k in range(25):
        for name in ("left", "right"):
            writer.write(
                frame0 + k,
                (frame0 + k) / 25.0,
                name,
                "detected",
                [-40.0 + k * 0.1, 12.5, 30.25],
                [115.0, 95.0],
                corners + k,
                [0.1, 0.1, 0.3],
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp dir)")
    ap.add_argument("--flushes", type=int, default=200, help="timed flushes per setting")
    ap.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/fsync.json"), help="JSON output"
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        writers = {
            name: TrajectoryWriter(
                Path(tmp) / f"{name}.csv", corners=True, uncertainty=True, fsync=name == "fsync"
            )
            for name in ("flush", "fsync")
        }
        times: dict[str, list[float]] = {name: [] for name in writers}
        try:
            for r in range(args.flushes):
                for name, w in writers.items():
                    one_second(w, r * 25)
                    t0 = time.perf_counter()
                    w.flush()
                    times[name].append((time.perf_counter() - t0) * 1e3)
        finally:
            for w in writers.values():
                w.close()
    out = {
        "benchmark": "fsync",
        "what": "TrajectoryWriter.flush() of one second of a session's rows (50 rows), ms; "
        "the flush alone, not the process",
        "flushes": args.flushes,
        "disk": "the --dir given" if args.dir else "the system temporary folder",
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "ms": {
            name: {
                "median": float(np.median(v)),
                "p95": float(np.percentile(v, 95)),
                "p99": float(np.percentile(v, 99)),
                "max": float(np.max(v)),
            }
            for name, v in times.items()
        },
    }
    print(f"{'setting':8} {'median ms':>10} {'p95':>8} {'p99':>8} {'max':>8}")
    for name, s in out["ms"].items():
        print(f"{name:8} {s['median']:10.3f} {s['p95']:8.3f} {s['p99']:8.3f} {s['max']:8.3f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"JSON: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
