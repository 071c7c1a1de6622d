"""Shared fixtures: a small default rig and renderers of it (tests render 320x240 images), and
the rendered suturing session the live station's tests stream (once a session, read only)."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scene import SceneConfig, default_rig

SMALL = (320, 240)


@pytest.fixture(autouse=True)
def _wide_consoles(monkeypatch):
    """The in-process CLI prints at 250 columns in every test: what a message says must not
    hang on the width of whatever terminal (or none, under pytest-xdist's workers) the suite
    runs in. A test of wrapping sets its own width after this."""
    from lapsight.cli._console import console, err_console

    monkeypatch.setattr(console, "_width", 250)
    monkeypatch.setattr(err_console, "_width", 250)


@pytest.fixture(scope="session")
def small_rig():
    return default_rig(*SMALL)


@pytest.fixture(scope="session")
def renderer(small_rig):
    """The default renderer (noise, shadows and all) at 320x240."""
    return Renderer(small_rig, seed=0)


@pytest.fixture(scope="session")
def clean_renderer(small_rig):
    """A renderer without sensor noise or shadows, for sub-pixel geometry checks."""
    return Renderer(small_rig, SceneConfig(noise_sigma=0.0, shadow_strength=0.0), seed=0)


def cli(*args: object) -> int:
    """Run the lapsight command line in-process with ``args`` (converted to str)."""
    from lapsight.cli import main

    return main([str(a) for a in args])


@pytest.fixture(scope="session")
def rendered(tmp_path_factory) -> Path:
    """A 4 s suturing session at 480x270 (video.avi, rig.toml, truth.csv, ...), rendered once
    for every module that streams it: read only, a test that needs to change it copies it."""
    out = tmp_path_factory.mktemp("live-session")
    assert (
        cli(
            "synth",
            "--scenario",
            "suturing",
            "--resolution",
            "480x270",
            "--seconds",
            "4",
            "--no-preview",
            "--out",
            out,
        )
        == 0
    )
    return out


def synth_static(out, resolution: str = "640x360", seconds: float = 0.48, *extra: str) -> None:
    """Render the static scenario into ``out`` for a test (asserts that it worked)."""
    assert (
        cli(
            "synth",
            "--scenario",
            "static",
            "--resolution",
            resolution,
            "--seconds",
            seconds,
            "--out",
            out,
            *extra,
        )
        == 0
    )


# Hypothesis profiles (tests/test_fuzz.py): "ci", derandomised (the same examples every run,
# no example database: a failure on CI is a failure of this commit, reproducible from its
# seed) and "dev", hypothesis's defaults with its database. HYPOTHESIS_PROFILE chooses; CI=true
# (the CI runner) picks "ci". Neither has a deadline: a busy machine is slow, not wrong.
def _hypothesis_profiles() -> None:
    import os

    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, database=None, deadline=None)
    settings.register_profile("dev", deadline=None)
    default = "ci" if os.environ.get("CI") else "dev"
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", default))


_hypothesis_profiles()


@pytest.fixture(scope="module")
def browser():
    """Debian's chromium under Playwright, headless, one per test module (each test opens its
    own pages); the browser tests skip themselves when it is missing (tests/test_dashboard.py's
    CHROMIUM)."""
    from playwright.sync_api import sync_playwright

    from tests.test_dashboard import ARGS, CHROMIUM

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="session")
def pg_server():
    """A throwaway PostgreSQL cluster for the session (lapsight.bench.pgserver: each xdist
    worker starts its own), from the machine's server programs; skipped, with the reason, where
    they are not installed (`make test` installs Debian's postgresql when it can)."""
    import contextlib

    from lapsight.bench.pgserver import PostgresNotInstalledError, throwaway_postgres

    with contextlib.ExitStack() as stack:
        try:
            server = stack.enter_context(throwaway_postgres())
        except PostgresNotInstalledError as exc:
            pytest.skip(str(exc))
        yield server


_PG_DATABASES = itertools.count(1)


@pytest.fixture
def pg_url(pg_server):
    """The URL of a new, empty database on :func:`pg_server` (``test_<n>``), so a test sees no
    other test's rows; dropped after the test."""
    name = f"test_{next(_PG_DATABASES)}"
    url = pg_server.create_database(name)
    yield url
    pg_server.drop_database(name)
