#!/usr/bin/env python
"""Coverage-guided fuzzing of the parsers that read outside bytes (issue 7, point 3).

Targets, each a function of one input's bytes that checks the parser's contract and raises on
any breach (an exception of another type, a result that breaks its invariants):

* ``frame-decoder``: the TCP stream reader's path without the socket: ``FrameDecoder.feed`` in
  chunks (StreamError or frames, bounded memory, refused until reset after an error), then
  ``decode_jpeg`` of every frame against its header's size;
* ``rig-parser``: ``parse_rig`` of the bytes as UTF-8 text (a Rig, or a one-line RigError);
* ``trajectory-reader``: ``read_trajectory`` of the bytes as a file (a consistent table, or
  FormatError; no warning but TruncatedFileWarning);
* ``jpeg-decoder``: ``decode_jpeg`` (an image of the expected size, or a reason).

Engines: ``atheris`` (libFuzzer driving Python with coverage of lapsight's bytecode; ``pip
install -e '.[fuzz]'``) runs each target in its own process for ``--seconds`` or ``--runs``,
from a seed corpus of valid inputs, keeping the inputs that reach new code in ``--corpus`` and
a crashing input in ``--crashes``; ``hypothesis`` (no coverage) draws random bytes and random
mutations of the same seeds instead, for machines without atheris. ``auto`` picks atheris when
it imports. Prints a table and writes JSON::

    .venv/bin/python scripts/fuzz.py --seconds 60            # every target, 60 s each
    .venv/bin/python scripts/fuzz.py --engine hypothesis --runs 2000 --targets rig-parser
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = ("frame-decoder", "rig-parser", "trajectory-reader", "jpeg-decoder")
FRAME_LIMIT = 4096  # the decoder's max_frame_bytes in the fuzz target (small: reach the limit)
JPEG_W, JPEG_H = 32, 24  # the seed JPEG's size: small, so decoding stays fast


# ----------------------------------------------------------------------------- targets -------
def make_targets() -> dict:
    """The target functions, built after the (instrumented) import of lapsight."""
    import numpy as np

    from lapsight.errors import FormatError, RigError
    from lapsight.formats import STATUS, TrajectoryTable, TruncatedFileWarning, read_trajectory
    from lapsight.rig import Rig, parse_rig
    from lapsight.sources.protocol import HEADER_SIZE, FrameDecoder, StreamError, decode_jpeg

    def frame_decoder(data: bytes) -> None:
        if not data:
            return
        chunk = 1 + (data[0] % 97)  # the first byte picks the chunk size: splits anywhere
        stream = data[1:]
        dec = FrameDecoder(max_frame_bytes=FRAME_LIMIT)
        for pos in range(0, len(stream), chunk):
            lost_sync = False
            try:
                frames = dec.feed(stream[pos : pos + chunk])
            except StreamError as exc:
                frames, lost_sync = list(exc.frames), True
            for f in frames:
                assert 1 <= len(f.jpeg) == f.header.length <= FRAME_LIMIT
                image, error = decode_jpeg(f.jpeg, f.header.width, f.header.height)
                assert (image is None) != (error is None)
                if image is not None:
                    assert image.shape == (f.header.height, f.header.width, 3)
            assert dec.buffered_bytes <= HEADER_SIZE + FRAME_LIMIT
            if lost_sync:
                try:
                    dec.feed(b"x")
                except StreamError:
                    return
                raise AssertionError("the decoder took bytes after losing sync")

    def rig_parser(data: bytes) -> None:
        text = data.decode("utf-8", "replace")
        try:
            rig = parse_rig(text)
        except RigError as exc:
            message = str(exc)
            assert "\n" not in message and message.startswith("rig.toml: "), message
            return
        assert isinstance(rig, Rig)

    scratch = Path(tempfile.mkdtemp(prefix="lapsight-fuzz-")) / "t.csv"

    def trajectory_reader(data: bytes) -> None:
        scratch.write_bytes(data)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                t = read_trajectory(scratch)
            except FormatError as exc:
                assert "\n" not in str(exc), str(exc)
                t = None
        assert all(issubclass(w.category, TruncatedFileWarning) for w in caught), caught
        if t is None:
            return
        assert isinstance(t, TrajectoryTable)
        n = len(t)
        assert t.frame.shape == (n,) and t.frame.dtype == np.int64
        assert np.isfinite(t.time_s).all()
        assert t.xyz_mm.shape == (n, 3) and not np.isinf(t.xyz_mm).any()
        assert t.uv_px.shape == (n, 2) and not np.isinf(t.uv_px).any()
        assert set(t.status.tolist()) <= set(STATUS)
        assert all(name and name == name.strip() for name in t.instrument.tolist())
        if t.corners_px is not None:
            assert t.corners_px.shape == (n, 4, 2)

    def jpeg_decoder(data: bytes) -> None:
        image, error = decode_jpeg(data, JPEG_W, JPEG_H)
        assert (image is None) != (error is None)
        if image is not None:
            assert image.shape == (JPEG_H, JPEG_W, 3) and image.dtype == np.uint8
        else:
            assert isinstance(error, str) and "\n" not in error

    return {
        "frame-decoder": frame_decoder,
        "rig-parser": rig_parser,
        "trajectory-reader": trajectory_reader,
        "jpeg-decoder": jpeg_decoder,
    }


def seeds(target: str) -> list[bytes]:
    """Valid inputs to start from, so mutation begins past the first checks."""
    import numpy as np

    from lapsight.formats import TrajectoryWriter
    from lapsight.rig import rig_to_toml
    from lapsight.sources.protocol import encode_frame, encode_jpeg
    from lapsight.synthetic.scene import default_rig

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (JPEG_H, JPEG_W, 3), dtype=np.uint8)
    jpeg = encode_jpeg(image, 80)
    if target == "jpeg-decoder":
        return [jpeg, encode_jpeg(image[:, :, 0], 30)]
    if target == "frame-decoder":
        frame = encode_frame(jpeg, 1.0, 7, JPEG_W, JPEG_H)
        return [b"\x10" + frame, b"\x00" + frame * 3, b"\x05" + frame + frame[:40]]
    if target == "rig-parser":
        return [rig_to_toml(default_rig(320, 240)).encode()]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.csv"
        with TrajectoryWriter(path, corners=True, uncertainty=True) as w:
            w.write(0, 0.0, "left", "detected", [1, 2, 3], [10, 20], np.ones((4, 2)), [1, 1, 1])
            w.write(0, 0.0, "right", "lost", [np.nan] * 3, [np.nan] * 2, None, None)
            w.write(1, 0.04, "left", "predicted", [1, 2, 3.5], [10, 21], None, [2, 2, 2])
        return [path.read_bytes()]


def dictionary(target: str) -> list[bytes]:
    """Tokens libFuzzer splices into inputs (its -dict): the format's own words, so mutations
    reach the checks behind the syntax."""
    if target == "rig-parser":
        from lapsight.rig import (
            _CAMERA_KEYS,
            _FEEDBACK_KEYS,
            _INSTRUMENT_KEYS,
            _MARKER_KEYS,
            _PAD_KEYS,
            _TRACKING_KEYS,
        )

        keys = {*_CAMERA_KEYS, *_PAD_KEYS, *_INSTRUMENT_KEYS, *_MARKER_KEYS, *_TRACKING_KEYS}
        keys |= set(_FEEDBACK_KEYS)
        words = [f"{k} = " for k in sorted(keys)]
        words += ["[camera]", "[pad]", "[[instruments]]", "[instruments.marker]", "[tracking]"]
        words += ["[feedback]", "nan", "inf", "-inf", "1e999", "true", '"fisheye"', '"pinhole"']
        words += ['"blue"', "[0, 0, 1]", "[]", "{}", "\n"]
        return [w.encode() for w in words]
    if target == "trajectory-reader":
        from lapsight.formats import CORNER_COLUMNS, SD_COLUMNS, STATUS, TRAJECTORY_COLUMNS

        words = [*TRAJECTORY_COLUMNS, *CORNER_COLUMNS, *SD_COLUMNS, *STATUS]
        words += ["nan", "inf", "1e999", '"', ",", "\r\n", "\ufeff", "9223372036854775808"]
        return [w.encode() for w in words]
    if target in ("frame-decoder", "jpeg-decoder"):
        return [b"LSJ1", b"\xff\xd8", b"\xff\xd9", b"\xff\xc0\x00\x11\x08", b"\xff\xda"]
    return []


def _dict_file(target: str, folder: Path) -> Path | None:
    words = dictionary(target)
    if not words:
        return None
    path = folder / f"{target}.dict"
    # libFuzzer's format: one "quoted" token a line, bytes as \xNN.
    path.write_text("".join('"' + "".join(f"\\x{b:02x}" for b in w) + '"\n' for w in words))
    return path


# ----------------------------------------------------------------------------- atheris -------
def atheris_worker(target: str, args: argparse.Namespace) -> None:
    """Run one target under libFuzzer in this process (it exits when done)."""
    import atheris

    with atheris.instrument_imports(include=["lapsight"]):
        import lapsight.formats.csvfiles
        import lapsight.rig
        import lapsight.sources.stream  # noqa: F401
    fn = make_targets()[target]

    def one_input(data: bytes) -> None:
        fn(data)

    corpus = Path(args.corpus) / target
    corpus.mkdir(parents=True, exist_ok=True)
    for seed in seeds(target):
        (corpus / hashlib.sha1(seed).hexdigest()).write_bytes(seed)
    crashes = Path(args.crashes) / target
    crashes.mkdir(parents=True, exist_ok=True)
    lf = [
        sys.argv[0],
        str(corpus),
        f"-artifact_prefix={crashes}/",
        "-timeout=10",
        "-rss_limit_mb=2048",
        "-print_final_stats=1",
        "-max_len=8192",
    ]
    lf += [f"-runs={args.runs}"] if args.runs else [f"-max_total_time={int(args.seconds)}"]
    words = _dict_file(target, crashes.parent)
    if words is not None:
        lf.append(f"-dict={words}")
    atheris.Setup(lf, one_input)
    atheris.Fuzz()


def run_atheris(target: str, args: argparse.Namespace) -> dict:
    command = [sys.executable, __file__, "--worker", target, "--corpus", args.corpus]
    command += ["--crashes", args.crashes]
    command += ["--runs", str(args.runs)] if args.runs else ["--seconds", str(args.seconds)]
    t0 = time.monotonic()
    proc = subprocess.run(command, capture_output=True, text=True, errors="replace")
    elapsed = time.monotonic() - t0
    log = proc.stderr + proc.stdout
    crash_dir = Path(args.crashes) / target
    crash_files = sorted(str(p) for p in crash_dir.glob("*")) if crash_dir.exists() else []
    runs = re.findall(r"Done (\d+) runs in", log) or re.findall(
        r"stat::number_of_executed_units: (\d+)", log
    )
    progress = re.findall(r"#(\d+)\s+\w+\s+cov: (\d+) ft: (\d+) corp: (\d+)", log)
    result = {
        "target": target,
        "engine": "atheris",
        "runs": int(runs[-1]) if runs else (int(progress[-1][0]) if progress else 0),
        "seconds": round(elapsed, 1),
        "crashes": len(crash_files),
        "crash_files": crash_files,
        "coverage_edges": int(progress[-1][1]) if progress else None,
        "features": int(progress[-1][2]) if progress else None,
        "corpus_size": int(progress[-1][3]) if progress else None,
        "exit_code": proc.returncode,
    }
    if proc.returncode != 0 and not crash_files:
        result["error"] = log[-2000:]
    elif crash_files:
        result["report"] = "\n".join(
            line for line in log.splitlines() if "Error" in line or "Traceback" in line
        )[-2000:]
    return result


# ----------------------------------------------------------------------------- hypothesis ----
def run_hypothesis(target: str, args: argparse.Namespace) -> dict:
    """Random bytes and random mutations of the seeds through the target, with hypothesis;
    a failing input (shrunk) is saved like a libFuzzer crash."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import strategies as st

    fn = make_targets()[target]
    base = seeds(target)

    @st.composite
    def mutant(draw) -> bytes:
        data = bytearray(draw(st.sampled_from(base)))
        for _ in range(draw(st.integers(1, 8))):
            how = draw(st.sampled_from(["flip", "delete", "insert", "cut", "dup"]))
            pos = draw(st.integers(0, max(0, len(data) - 1)))
            if how == "flip" and data:
                data[pos] ^= 1 << draw(st.integers(0, 7))
            elif how == "delete":
                del data[pos : pos + draw(st.integers(1, 16))]
            elif how == "insert":
                data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
            elif how == "cut":
                del data[pos:]
            else:
                data[pos:pos] = data[pos : pos + draw(st.integers(1, 64))]
        return bytes(data)

    runs = 0
    failing: list[bytes] = []
    deadline = None if args.runs else time.monotonic() + args.seconds
    batch = args.runs or 1000

    @settings(
        max_examples=batch,
        deadline=None,
        database=None,
        phases=[Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )
    @given(st.binary(max_size=2048) | mutant())
    def fuzz(data: bytes) -> None:
        nonlocal runs
        runs += 1
        try:
            fn(data)
        except BaseException:
            failing.append(data)
            raise

    t0 = time.monotonic()
    error = None
    while True:
        try:
            fuzz()
        except Exception as exc:  # a contract breach: the last failing input is the shrunk one
            error = f"{type(exc).__name__}: {exc}"[:2000]
            break
        if deadline is None or time.monotonic() >= deadline:
            break
    crash_files = []
    if failing:
        crash_dir = Path(args.crashes) / target
        crash_dir.mkdir(parents=True, exist_ok=True)
        data = failing[-1]
        path = crash_dir / f"crash-{hashlib.sha1(data).hexdigest()}"
        path.write_bytes(data)
        crash_files.append(str(path))
    result = {
        "target": target,
        "engine": "hypothesis",
        "runs": runs,
        "seconds": round(time.monotonic() - t0, 1),
        "crashes": len(crash_files),
        "crash_files": crash_files,
        "coverage_edges": None,
        "features": None,
        "corpus_size": None,
    }
    if error:
        result["report"] = error
    return result


# ----------------------------------------------------------------------------- main ----------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=["auto", "atheris", "hypothesis"], default="auto")
    parser.add_argument("--targets", default=",".join(TARGETS), help="comma-separated")
    parser.add_argument("--seconds", type=float, default=60.0, help="per target")
    parser.add_argument("--runs", type=int, default=None, help="per target (instead of seconds)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "fuzz.json"))
    parser.add_argument("--corpus", default=str(ROOT / "benchmarks" / "cache" / "fuzz-corpus"))
    parser.add_argument("--crashes", default=str(ROOT / "benchmarks" / "cache" / "fuzz-crashes"))
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        atheris_worker(args.worker, args)
        return 0
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    unknown = sorted(set(targets) - set(TARGETS))
    if unknown:
        parser.error(f"unknown target(s) {', '.join(unknown)}; choose from {', '.join(TARGETS)}")
    engine = args.engine
    if engine == "auto":
        try:
            import atheris  # noqa: F401

            engine = "atheris"
        except ImportError:
            engine = "hypothesis"
            print("atheris is not installed (pip install -e '.[fuzz]'): using hypothesis")
    t0 = time.monotonic()
    results = []
    for target in targets:
        run = run_atheris if engine == "atheris" else run_hypothesis
        results.append(run(target, args))
        r = results[-1]
        print(
            f"{target}: {r['runs']} runs in {r['seconds']} s, {r['crashes']} crash(es)", flush=True
        )
    report = {
        "benchmark": "fuzz",
        "engine": engine,
        "limit": {"runs": args.runs} if args.runs else {"seconds_per_target": args.seconds},
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
        "seconds": round(time.monotonic() - t0, 1),
        "targets": results,
    }
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print()
    print(f"{'target':18s} {'engine':10s} {'runs':>10s} {'s':>6s} {'runs/s':>8s} {'cov':>6s} "
          f"{'corpus':>6s} {'crashes':>7s}")  # fmt: skip
    for r in results:
        rate = r["runs"] / r["seconds"] if r["seconds"] else 0.0
        cov = "-" if r["coverage_edges"] is None else str(r["coverage_edges"])
        corp = "-" if r["corpus_size"] is None else str(r["corpus_size"])
        print(f"{r['target']:18s} {r['engine']:10s} {r['runs']:10d} {r['seconds']:6.1f} "
              f"{rate:8.0f} {cov:>6s} {corp:>6s} {r['crashes']:7d}")  # fmt: skip
        for path in r["crash_files"]:
            print(f"  crashing input: {path}")
        if r.get("error"):
            print(f"  the fuzzer failed:\n{r['error']}")
    print(f"\nwritten: {out}")
    bad = any(r["crashes"] or r.get("error") for r in results)
    return 1 if bad else 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
