"""The run kernels built ahead of time (src/lapsight/kernels.py, src/lapsight/_kernels_build.py):
a run never imports numba (nor scipy), the built kernels give numba's JIT results to the bit,
arguments they were not built for go to the JIT instead of crashing them, and a stale build is
not used.
``make test`` builds them (the Makefile's kernels step) before the suite runs."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lapsight import kernels as kern
from lapsight.detection import _scan
from lapsight.pose import _pivot, _rts
from lapsight.tracking import _kf

MODULES = {"scan": _scan, "pivot": _pivot, "rts": _rts, "track": _kf}


def test_every_kernel_module_runs_on_its_built_kernels():
    # Built by make from this source: a failure here means the build failed or is stale
    # (make builds again when a kernel's source changes).
    for key, module in MODULES.items():
        assert module._kernels.built is not None, key
        for name in kern.MODULES[key][1]:
            assert hasattr(getattr(module, name), "built"), (key, name)


def test_a_tracking_run_imports_no_numba_nor_scipy_nor_numpy_ma(rendered, tmp_path):
    # Nor scipy: numba's matrix products and np.linalg would call BLAS and LAPACK through it,
    # whose import costs a start-up 0.2 s; the kernels write their small algebra out instead
    # (the rig has its pose: the pad's pose fit, which uses scipy, does not run).
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "from lapsight.pipeline import track_video\n"
        "from lapsight.rig import load_rig\n"
        f"r = track_video(Path({str(rendered / 'video.avi')!r}), "
        f"load_rig(Path({str(rendered / 'rig.toml')!r})), Path({str(tmp_path / 't.csv')!r}))\n"
        "m = sys.modules\n"
        "print(r.frames, 'numba' in m, 'scipy' in m, 'numpy.ma' in m)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    frames, numba, scipy, ma = out.stdout.split()
    assert int(frames) == 100 and numba == "False" and scipy == "False", out.stderr
    # Nor numpy.ma (13 ms): np.median and np.percentile import it on their first call; the
    # command's summary too takes its medians from the statistics module.
    assert ma == "False"
    cmd = [sys.executable, "-X", "importtime", "-m", "lapsight.cli", "track",
           str(rendered / "video.avi"), "--rig", str(rendered / "rig.toml"),
           "--out", str(tmp_path / "cli.csv")]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, check=True)
    imported = [line.rsplit("|", 1)[-1].strip() for line in run.stderr.splitlines()]
    assert "numpy.ma" not in imported and "lapsight.pipeline" in imported


def _args_of_a_run(rendered, tmp_path):
    """Every run kernel's arguments in a real tracking run (the first 30 calls of each)."""
    from lapsight.pipeline import track_video
    from lapsight.rig import load_rig

    seen: dict[tuple[str, str], list[tuple]] = {}
    saved = {}
    for key, module in MODULES.items():
        for name in kern.MODULES[key][1]:
            fn = getattr(module, name)
            saved[module, name] = fn

            def spy(*args, _fn=fn, _k=(key, name)):
                calls = seen.setdefault(_k, [])
                if len(calls) < 30:
                    calls.append(tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args))
                return _fn(*args)

            setattr(module, name, spy)
    try:
        track_video(rendered / "video.avi", load_rig(rendered / "rig.toml"), tmp_path / "t.csv")
    finally:
        for (module, name), fn in saved.items():
            setattr(module, name, fn)
    return seen


def _same(a, b) -> bool:
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a == b or (a != a and b != b)


def _call(fn, args):
    """``fn(*args)`` on copies of the arrays (the kernels write their outputs in place), with
    what it wrote into them."""
    args = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
    return fn(*args), args


def test_built_kernels_give_the_jits_results_to_the_bit(rendered, tmp_path):
    seen = _args_of_a_run(rendered, tmp_path)
    assert {k for k, _ in seen} == set(MODULES)  # every module's run kernels were called
    for (key, name), calls in seen.items():
        module = MODULES[key]
        built = getattr(module, name).built
        jit = getattr(module._kernels.jit_module(), name)
        for args in calls:
            assert _same(_call(built, args), _call(jit, args)), (key, name)


def test_other_arguments_go_to_the_jit_and_views_are_read_by_their_strides():
    kind = np.array([_rts.START, _rts.FIT, _rts.COAST, _rts.FIT], np.int64)
    n = len(kind)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(n, 3))
    R = np.ascontiguousarray(np.tile(np.eye(3), (n, 1, 1)))

    def args(dt):
        return (kind, dt, np.ones(n), z, R, np.ones(n), 4e4, 16.0, 2,
                np.empty((n, 6)), np.empty((n, 3, 3)), np.empty(n))  # fmt: skip

    ref = _call(_rts._kernels.jit_module().irls, args(np.full(n, 0.04)))
    # A view (every other element of a longer array): its strides are read.
    view = np.full(2 * n, 0.04)[::2]
    assert _same(_call(_rts.irls, args(view)), ref)
    # Another dtype, a list, another dimension: numba's JIT takes them (and converts or
    # refuses them) where the built kernel would read wrong memory.
    f32 = _call(_rts.irls, args(np.full(n, 0.04, np.float32)))
    assert np.allclose(f32[1][9], ref[1][9], equal_nan=True)
    with pytest.raises(Exception, match=r"(?i)invalid|no matching|cannot|type"):
        _rts.irls(*args(np.full((n, 1), 0.04)))

    # The generated check's slow path: an ndarray subclass is still the built kernel's.
    class Sub(np.ndarray):
        pass

    assert _same(_call(_rts.irls, args(np.full(n, 0.04).view(Sub))), ref)
    # One argument short: numba's JIT says what is missing, no built kernel reads past the end.
    with pytest.raises(TypeError):
        _rts.irls(*args(np.full(n, 0.04))[:-1])


def test_a_stale_build_or_the_switch_leaves_numbas_jit(monkeypatch):
    assert kern.Kernels("rts").built is not None
    monkeypatch.setattr(kern, "source_hash", lambda key: "0" * 64)  # the source changed since
    assert kern.Kernels("rts").built is None
    monkeypatch.undo()
    monkeypatch.setattr(kern.np, "__version__", "0.0")  # built against another numpy
    assert kern.Kernels("rts").built is None
    monkeypatch.undo()
    monkeypatch.setenv(kern.ENV, "jit")
    k = kern.Kernels("rts")
    assert k.built is None and k.run(_rts.smooth) is _rts.smooth


def test_a_run_kernel_missing_from_its_module_is_an_error_not_a_silent_jit():
    # kernels.MODULES is the one list of run kernels: each module takes its built versions
    # from it (Kernels.run_all), and a name it does not define stops the import.
    with pytest.raises(RuntimeError, match="defines no run kernel 'irls'"):
        kern.Kernels("rts").run_all({})
    namespace = {name: getattr(_rts._kernels.jit_module(), name) for name in kern.MODULES["rts"][1]}
    kern.Kernels("rts").run_all(namespace)
    assert all(hasattr(namespace[n], "built") for n in kern.MODULES["rts"][1])
