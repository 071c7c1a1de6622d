#!/usr/bin/env python
"""Soak: the live station for a long session with its dashboard open (issue 7, point 4).

As ``lapsight demo`` runs it: the synthetic suturing session (rendered once, in a separate
process, and cached) streamed in real time and looping through the TCP JPEG path
(``StreamServer.for_source(video, loop=True)``) into a :class:`~lapsight.live.station.Station`,
its dashboard served by uvicorn on loopback. The dashboard is "open": three client threads do
what the page does, a WebSocket reader of the state, a reader of the MJPEG video and a poller
of ``/api/state``. One session is recorded from the first live frame to the end.

Sampled every ``--sample-s``: resident memory (psutil, else /proc/self/status VmRSS), frames
processed and dropped, open file descriptors, threads. Reported, as a table and as JSON: frames
sent, processed, dropped (the station took a newer one), missing (the sender dropped them for
this client); the clients' message and video-frame counts and their longest wait; RSS at the
start, at the end of the warm-up and at the end, its growth after the warm-up and its slope;
the recorded session's files, their sizes and whether they are complete (the trajectory reads
back with one row per instrument per recorded frame, events, report, metrics). Exits 1 if a
check fails (RSS growth over ``--max-growth-mb``, no frame, a file incomplete, a client
stalled or failed)::

    .venv/bin/python scripts/soak.py                      # 10 minutes at 1280x720
    .venv/bin/python scripts/soak.py --minutes 0.5 --warmup-s 10 --resolution 480x270
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_GROWTH_MB = 20.0
# A client that waits this long for the next message or video frame counts as stalled.
STALL_S = 5.0


def rss_mb() -> float:
    """This process's resident memory, MB (psutil if installed, else /proc/self/status)."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("cannot read the resident memory (no psutil, no /proc/self/status)")


def open_fds() -> int | None:
    with contextlib.suppress(OSError):
        return len(os.listdir("/proc/self/fd"))
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_session(folder: Path, resolution: str, seconds: float) -> Path:
    """The synthetic suturing session rendered into ``folder`` (once), in another process so
    that the renderer's memory is not part of the soak's."""
    if (folder / "video.avi").is_file() and (folder / "rig.toml").is_file():
        return folder
    command = [sys.executable, "-m", "lapsight.cli", "synth", "--scenario", "suturing"]
    command += ["--resolution", resolution, "--seconds", str(seconds), "--no-preview"]
    command += ["--out", str(folder)]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return folder


class Client(threading.Thread):
    """A dashboard client doing one of the page's reads in a loop until ``stop`` is set;
    counts what it got, its longest wait between two, and the error that ended it."""

    def __init__(self, kind: str, base: str, stop: threading.Event) -> None:
        super().__init__(name=f"soak-{kind}", daemon=True)
        self.kind, self.base, self.stop = kind, base, stop
        self.count = 0
        self.bytes = 0
        self.longest_wait_s = 0.0
        self.error: str | None = None
        self.last_frame: int | None = None
        self._last = time.monotonic()

    def _got(self, n: int = 1, size: int = 0) -> None:
        now = time.monotonic()
        if self.count:  # the wait before the first one is the start-up, not a stall
            self.longest_wait_s = max(self.longest_wait_s, now - self._last)
        self._last = now
        self.count += n
        self.bytes += size

    def run(self) -> None:
        try:
            getattr(self, f"_{self.kind}")()
        except Exception as exc:
            if not self.stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"

    def _ws(self) -> None:
        from websockets.sync.client import connect

        url = self.base.replace("http://", "ws://") + "/ws"
        with connect(url, open_timeout=10, max_size=None) as ws:
            while not self.stop.is_set():
                with contextlib.suppress(TimeoutError):
                    message = ws.recv(timeout=1.0)
                    self.last_frame = json.loads(message).get("frame")
                    self._got(size=len(message))

    def _mjpeg(self) -> None:
        import httpx

        marker = b"Content-Type: image/jpeg"
        tail = b""
        with (
            httpx.Client(base_url=self.base, timeout=10) as c,
            c.stream("GET", "/video.mjpg") as r,
        ):
            r.raise_for_status()
            for chunk in r.iter_bytes():
                data = tail + chunk
                n = data.count(marker)
                if n:
                    self._got(n, len(chunk))
                else:
                    self.bytes += len(chunk)
                tail = data[-len(marker) :]
                if self.stop.is_set():
                    return

    def _poll(self) -> None:
        import httpx

        with httpx.Client(base_url=self.base, timeout=10) as c:
            while not self.stop.wait(1.0):
                r = c.get("/api/state")
                r.raise_for_status()
                self._got(size=len(r.content))


def check_files(folder: Path, frames: int, instruments: int) -> dict:
    """Each file of a recorded session: its size and whether it is complete."""
    from lapsight.formats import TruncatedFileWarning, read_trajectory
    from lapsight.rig import load_rig

    files: dict[str, dict] = {}
    for name in ("trajectory.csv", "events.csv", "rig.toml", "report.html", "metrics.json"):
        path = folder / name
        files[name] = {"bytes": path.stat().st_size if path.is_file() else None}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            table = read_trajectory(folder / "trajectory.csv")
            rows, problem = len(table), None
        except Exception as exc:
            rows, problem = 0, str(exc)
    truncated = any(issubclass(w.category, TruncatedFileWarning) for w in caught)
    files["trajectory.csv"].update(
        rows=rows,
        complete=problem is None and not truncated and rows == frames * instruments,
        problem=problem
        or (f"{rows} rows for {frames} frames" if rows != frames * instruments else None),
    )
    try:
        with open(folder / "events.csv", newline="", encoding="utf-8") as f:
            events = list(csv.reader(f))
        ok = bool(events) and events[0][0] == "t_s" and all(len(r) == 5 for r in events)
        files["events.csv"].update(rows=len(events) - 1, complete=ok)
    except (OSError, IndexError) as exc:
        files["events.csv"].update(complete=False, problem=str(exc))
    try:
        load_rig(folder / "rig.toml")
        files["rig.toml"]["complete"] = True
    except Exception as exc:
        files["rig.toml"].update(complete=False, problem=str(exc))
    report = folder / "report.html"
    files["report.html"]["complete"] = report.is_file() and report.read_text().rstrip().endswith(
        "</html>"
    )
    try:
        json.loads((folder / "metrics.json").read_text())
        files["metrics.json"]["complete"] = True
    except (OSError, ValueError) as exc:
        files["metrics.json"].update(complete=False, problem=str(exc))
    return files


def soak(args: argparse.Namespace) -> dict:
    import httpx
    import uvicorn

    from lapsight.live.station import Station, StationConfig
    from lapsight.live.web import create_app
    from lapsight.rig import load_rig
    from lapsight.sources.live import LiveSource
    from lapsight.sources.stream import StreamServer

    cache = Path(args.cache) / f"soak-{args.resolution}"
    session = ensure_session(cache, args.resolution, args.clip_s)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="lapsight-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    duration_s = 60.0 * args.minutes
    warmup_s = min(args.warmup_s, duration_s / 2)

    rss_start = rss_mb()
    fds_start = open_fds()
    threads_start = threading.active_count()
    stream = StreamServer.for_source(str(session / "video.avi"), loop=True, port=0).start()
    source = LiveSource(f"tcp://127.0.0.1:{stream.port}")
    rig = load_rig(session / "rig.toml")
    cfg = StationConfig(
        sessions_dir=out / "sessions", db_path=out / "sessions.sqlite", task="suturing"
    )
    station = Station(source, rig, cfg).start()
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(station), host="127.0.0.1", port=port, log_level="warning", lifespan="off"
        )
    )
    web = threading.Thread(target=server.run, name="soak-uvicorn", daemon=True)
    web.start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    api = httpx.Client(base_url=base, timeout=120)
    while api.get("/api/state").json().get("state") != "live":
        if time.monotonic() > deadline + 30:
            raise RuntimeError("the station never went live")
        time.sleep(0.1)
    stop = threading.Event()
    clients = [Client(kind, base, stop) for kind in ("ws", "mjpeg", "poll")]
    for c in clients:
        c.start()
    started = api.post("/api/session/start", json={"trainee": "soak", "task": "suturing"})
    started.raise_for_status()
    sid = started.json()["sid"]

    t0 = time.monotonic()
    samples: list[dict] = []
    rss_warm = None

    def sample() -> dict:
        stats = source.stats()
        s = {
            "t_s": round(time.monotonic() - t0, 1),
            "rss_mb": round(rss_mb(), 2),
            "frames": station.frames,
            "dropped": stats.dropped,
            "missing": stats.missing,
            "fds": open_fds(),
            "threads": threading.active_count(),
            "ws": clients[0].count,
            "mjpeg": clients[1].count,
        }
        samples.append(s)
        if args.verbose:
            print(json.dumps(s), flush=True)
        return s

    warm: dict | None = None
    sample()
    while (elapsed := time.monotonic() - t0) < duration_s:
        time.sleep(min(args.sample_s, max(0.0, duration_s - elapsed)))
        s = sample()
        if warm is None and s["t_s"] >= warmup_s:
            warm = s
            rss_warm = s["rss_mb"]
    end = samples[-1]
    stats = source.stats()
    server_stats = stream.stats()
    client_drops = sum(stream.client_drops().values())

    stopped = api.post("/api/session/stop", json={})
    stopped.raise_for_status()
    summary = stopped.json()
    stop.set()
    api.close()
    server.should_exit = True
    web.join(timeout=10)
    for c in clients:
        c.join(timeout=10)
    station.stop()
    stream.close()

    folder = cfg.sessions_dir / sid
    files = check_files(folder, summary["frames"], len(rig.instruments))
    after_warm = [s for s in samples if s["t_s"] >= warmup_s]
    slope = None
    if len(after_warm) >= 3:
        import numpy as np

        t = np.array([s["t_s"] for s in after_warm]) / 60.0
        m = np.array([s["rss_mb"] for s in after_warm])
        slope = float(np.polyfit(t, m, 1)[0])
    growth = end["rss_mb"] - (rss_warm if rss_warm is not None else samples[0]["rss_mb"])
    result = {
        "benchmark": "soak",
        "machine": {"python": platform.python_version(), "cores": os.cpu_count()},
        "settings": {
            "minutes": args.minutes,
            "warmup_s": warmup_s,
            "resolution": args.resolution,
            "clip_s": args.clip_s,
            "sample_s": args.sample_s,
            "max_growth_mb": args.max_growth_mb,
        },
        "duration_s": end["t_s"],
        "frames": {
            "sent": server_stats.frames_captured,
            "processed": end["frames"],
            "dropped": stats.dropped,
            "missing": stats.missing,
            "dropped_by_sender": client_drops,
            "corrupt": stats.corrupt,
            "reconnects": stats.reconnects,
            "fps": round(end["frames"] / end["t_s"], 2) if end["t_s"] else 0.0,
        },
        "clients": {
            c.kind: {
                "received": c.count,
                "bytes": c.bytes,
                "longest_wait_s": round(c.longest_wait_s, 2),
                "error": c.error,
            }
            for c in clients
        },
        "memory": {
            "rss_before_start_mb": round(rss_start, 2),
            "rss_start_mb": samples[0]["rss_mb"],
            "rss_after_warmup_mb": rss_warm,
            "rss_end_mb": end["rss_mb"],
            "rss_max_mb": max(s["rss_mb"] for s in samples),
            "growth_after_warmup_mb": round(growth, 2),
            "slope_after_warmup_mb_per_min": None if slope is None else round(slope, 3),
            "source": "psutil" if _has_psutil() else "/proc/self/status VmRSS",
        },
        "resources": {
            "fds_start": fds_start,
            "fds_after_warmup": None if warm is None else warm["fds"],
            "fds_end": end["fds"],
            "threads_start": threads_start,
            "threads_after_warmup": None if warm is None else warm["threads"],
            "threads_end": end["threads"],
        },
        "session": {
            "sid": sid,
            # The session's folder under --out, not this machine's path to it.
            "folder": f"sessions/{folder.name}",
            "frames": summary["frames"],
            "report_url": summary["report_url"],
            "problems": summary["problems"],
            "files": files,
        },
        "samples": samples,
    }
    checks = {
        "frames processed": end["frames"] > 0,
        f"RSS growth after warm-up < {args.max_growth_mb:g} MB": growth < args.max_growth_mb,
        "session files complete": all(f.get("complete") for f in files.values()),
        "session stored (report, no problem)": bool(summary["report_url"])
        and not summary["problems"],
        "clients never failed": not any(c.error for c in clients),
        f"clients never waited {STALL_S:g} s": all(c.longest_wait_s < STALL_S for c in clients),
        "clients got data": all(c.count > 0 for c in clients),
        # The same connections all along: a leak of sockets or threads would show here.
        "no fd or thread growth after warm-up": warm is None
        or (
            (warm["fds"] is None or end["fds"] <= warm["fds"] + 2)
            and end["threads"] <= warm["threads"] + 2
        ),
    }
    result["checks"] = checks
    result["ok"] = all(checks.values())
    return result


def _has_psutil() -> bool:
    try:
        import psutil  # noqa: F401
    except ImportError:
        return False
    return True


def print_table(r: dict) -> None:
    f, m, s, res = r["frames"], r["memory"], r["session"], r["resources"]
    rows = [
        ("duration", f"{r['duration_s']:.0f} s at {r['settings']['resolution']}"),
        ("frames sent / processed", f"{f['sent']} / {f['processed']} ({f['fps']} fps)"),
        ("dropped (station busy)", str(f["dropped"])),
        ("missing (sender dropped)", f"{f['missing']} ({f['dropped_by_sender']} for this client)"),
        ("corrupt / reconnects", f"{f['corrupt']} / {f['reconnects']}"),
    ]
    for kind, c in r["clients"].items():
        text = f"{c['received']} received, longest wait {c['longest_wait_s']} s"
        rows.append((f"client {kind}", text + (f", error: {c['error']}" if c["error"] else "")))
    warm = f"{m['rss_start_mb']} / {m['rss_after_warmup_mb']} / {m['rss_end_mb']} MB"
    growth = f"{m['growth_after_warmup_mb']} MB (slope {m['slope_after_warmup_mb_per_min']} MB/min)"
    rows += [
        ("RSS start / warm / end", warm),
        ("RSS max", f"{m['rss_max_mb']} MB"),
        ("RSS growth after warm-up", growth),
        ("open fds", f"{res['fds_start']} -> {res['fds_after_warmup']} -> {res['fds_end']}"),
        (
            "threads",
            f"{res['threads_start']} -> {res['threads_after_warmup']} -> {res['threads_end']}",
        ),
        ("session", f"{s['sid']}: {s['frames']} frames"),
    ]
    for name, info in s["files"].items():
        text = f"{info['bytes']} bytes" + (f", {info['rows']} rows" if "rows" in info else "")
        if not info.get("complete"):
            text += f", INCOMPLETE {info.get('problem') or ''}"
        rows.append((f"  {name}", text))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    for name, ok in r["checks"].items():
        print(f"{'ok  ' if ok else 'FAIL'} {name}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--warmup-s", type=float, default=60.0, help="at most half the run")
    parser.add_argument("--resolution", default="1280x720", help="WIDTHxHEIGHT (the demo's)")
    parser.add_argument("--clip-s", type=float, default=10.0, help="the looped clip's length")
    parser.add_argument("--sample-s", type=float, default=5.0)
    parser.add_argument("--max-growth-mb", type=float, default=MAX_GROWTH_MB)
    parser.add_argument("--cache", default=str(ROOT / "benchmarks" / "cache"))
    parser.add_argument("--out", default=None, help="where the session goes (default: a temp dir)")
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "soak.json"))
    parser.add_argument("--verbose", action="store_true", help="print every sample")
    args = parser.parse_args(argv)
    result = soak(args)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    print(f"written: {path}")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
