#!/usr/bin/env python
"""``lapsight track`` of one source tree against another's, whole processes, in turn: the A/B
behind the README's "Against the previous commit" figures of `lapsight bench pipeline`.

Check the other tree out and build its kernels once (its own numba build, so that neither side
pays numba's import), then run::

    git clone -q . /tmp/base && git -C /tmp/base checkout -q <commit>
    cp src/lapsight/sources/_libjpeg* /tmp/base/src/lapsight/sources/
    PYTHONPATH=/tmp/base/src .venv/bin/python -c \\
        "from lapsight._kernels_build import main; main()"
    .venv/bin/python -m compileall -q /tmp/base/src/lapsight
    .venv/bin/python scripts/ab_track.py /tmp/base/src --rounds 5 \\
        benchmarks/cache/suturing-1280x720-q85-v2 benchmarks/cache/box-edges-1280x720-q85-60s-v2

Each round runs, one after the other, the plain OpenCV read loop over the clip (the floor of
``lapsight bench pipeline``), then ``lapsight track`` from the other tree and from this one,
with ``--decode full`` and ``--decode roi``; the medians over the rounds, the floor's time over
each command's (above 1.0 the command is faster than decoding alone), and the JSON
(``--json``). A busy machine moves every figure, so compare within a round, not across days.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLOOR = "import sys, cv2\ncap = cv2.VideoCapture(sys.argv[1])\nwhile cap.read()[0]:\n    pass\n"


def _wall(cmd: list[str], env: dict[str, str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base_src", type=Path, help="the other tree's src folder (built kernels)")
    ap.add_argument("sessions", nargs="+", type=Path, help="rendered sessions (video.avi, rig)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--modes", default="full,roi")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    here = os.environ.copy()
    here.pop("PYTHONPATH", None)
    base = dict(here, PYTHONPATH=str(args.base_src.resolve()))
    lapsight = [sys.executable, "-c", "import sys; from lapsight.cli import main; sys.exit(main())"]
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for session in args.sessions:
            video, rig = session / "video.avi", session / "rig.toml"
            runs: dict[str, list[float]] = {"floor": []}
            for r in range(args.rounds):
                runs["floor"].append(_wall([sys.executable, "-c", FLOOR, str(video)], here))
                for mode in args.modes.split(","):
                    for side, env in (("base", base), ("this", here)):
                        cmd = [*lapsight, "track", str(video), "--rig", str(rig), "--out",
                               str(Path(tmp) / "t.csv"), "--decode", mode]  # fmt: skip
                        runs.setdefault(f"{side} {mode}", []).append(_wall(cmd, env))
                print(f"{session.name}: round {r + 1} of {args.rounds}", file=sys.stderr)
            med = {k: statistics.median(v) for k, v in runs.items()}
            floor = med["floor"]
            out[session.name] = {
                "runs_s": runs,
                "median_s": med,
                "ratio": {k: floor / v for k, v in med.items() if k != "floor"},
            }
            each = [f"{k} {v:.2f} s ({floor / v:.2f}x)" for k, v in med.items() if k != "floor"]
            print(f"{session.name}: floor {floor:.2f} s | " + " | ".join(each))
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
