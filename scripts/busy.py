#!/usr/bin/env python
"""Run a command while every core is kept busy: the test suite as a shared, loaded CI machine
runs it (issue 13, point 7).

    .venv/bin/python scripts/busy.py -- .venv/bin/python -m pytest -q tests/test_stream.py

One busy process per core (``--cores``, default all) spins at the command's own priority until
the command ends, and at most ``--max-s`` seconds (a bound, so a hung command cannot leave the
machine loaded). The load stops with the command; the exit code is the command's.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time


def spin(until: float) -> None:
    x = 0
    while time.monotonic() < until:
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--max-s", type=float, default=3600.0, help="the load's bound, s")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command to run")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        ap.error("give the command to run after --")
    until = time.monotonic() + args.max_s
    ctx = mp.get_context("spawn")
    load = [ctx.Process(target=spin, args=(until,), daemon=True) for _ in range(args.cores)]
    for p in load:
        p.start()
    print(f"busy.py: {args.cores} busy process(es) while: {' '.join(command)}", flush=True)
    try:
        return subprocess.call(command)
    finally:
        for p in load:
            p.terminate()
        for p in load:
            p.join(5)


if __name__ == "__main__":
    sys.exit(main())
