"""The soak's short versions (issue 7, point 4): ``scripts/soak.py`` for 15 s (the default suite)
or 30 s (``-m slow``) in its own process,
the station on the looping synthetic stream with a WebSocket reader, an MJPEG reader and an
``/api/state`` poller connected, one session recorded throughout. The 10-minute run and its
figures are in docs/reliability.md ("Long sessions")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import besides_band_advice

ROOT = Path(__file__).resolve().parents[1]
WARMUP_S = 10.0
MAX_GROWTH_MB = 20.0
INSTRUMENTS = 2


def _soak(tmp_path: Path, soak_s: float, warmup_s: float) -> None:
    out = tmp_path / "soak.json"
    command = [sys.executable, str(ROOT / "scripts" / "soak.py"), "--minutes", str(soak_s / 60)]
    command += ["--warmup-s", str(warmup_s), "--resolution", "480x270", "--clip-s", "4"]
    command += ["--sample-s", "2", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path)]
    command += ["--json", str(out), "--max-growth-mb", str(MAX_GROWTH_MB)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=600 + 2 * soak_s)
    assert out.exists(), proc.stdout + proc.stderr
    r = json.loads(out.read_text())
    assert proc.returncode == 0, proc.stdout + proc.stderr  # every check of the script passed
    assert r["duration_s"] >= soak_s - 1
    frames = r["frames"]
    assert frames["processed"] > 0 and frames["processed"] <= frames["sent"]
    assert frames["corrupt"] == 0 and frames["reconnects"] == 0
    memory = r["memory"]
    assert memory["rss_after_warmup_mb"] is not None
    assert memory["growth_after_warmup_mb"] < MAX_GROWTH_MB
    for kind, client in r["clients"].items():
        assert client["error"] is None and client["received"] > 0, kind
    session = r["session"]
    assert session["report_url"] and besides_band_advice(session["problems"]) == []
    files = session["files"]
    assert all(info["complete"] and info["bytes"] > 0 for info in files.values()), files
    assert files["trajectory.csv"]["rows"] == INSTRUMENTS * session["frames"]
    # The recording ran from the first live frame to the end: most processed frames are in it.
    assert session["frames"] >= 0.8 * frames["processed"]


def test_a_ci_sized_soak(tmp_path):
    """The default suite's soak: 15 s after a 6 s warm-up."""
    _soak(tmp_path, 15.0, 6.0)


@pytest.mark.slow
def test_a_30_second_soak(tmp_path):
    _soak(tmp_path, 30.0, WARMUP_S)
