"""The build of the run kernels ahead of time (:mod:`lapsight.kernels`), and numba's JIT cache
of every kernel: what ``make`` runs once after installing (:func:`main`).

Each kernel module is built in a process of its own (two at once): its ``warm_up()`` compiles,
with numba's JIT, the run kernels with the argument types a run passes (and so fills numba's
cache for them); numba's ahead-of-time compiler (``numba.pycc``) then builds those same
functions, with those same signatures, into ``src/lapsight/_aot_<key>.*.so`` for this machine's
CPU, and a stamp beside it records the source's SHA-256 and each kernel's array arguments
(their dtype and dimensions, which the built kernel cannot check itself). A failed build is
said and leaves the JIT in use: the runs are then the same, only their start-up about 1 s
longer.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing
import os
import sys
import time
import warnings
from typing import Any

from lapsight.kernels import _ROOT, ENV, MODULES, aot_name, source_hash, stamp_path


def _any_layout(t: Any) -> Any:
    """numba type ``t`` with every array in it of layout "A" (any strides)."""
    from numba.core import types

    if isinstance(t, types.Array):
        return t.copy(layout="A")
    if isinstance(t, types.BaseTuple):
        return types.Tuple([_any_layout(x) for x in t.types])  # type: ignore[attr-defined]
    return t


def build_one(key: str) -> tuple[str, float, str | None]:
    """Build kernel module ``key``: (key, seconds, None) or (key, seconds, why it failed)."""
    os.environ[ENV] = "jit"  # this process: numba's JIT, never the built kernels
    t0 = time.perf_counter()
    name, runs = MODULES[key]
    digest = source_hash(key)
    stamp_path(key).unlink(missing_ok=True)  # until the new build stands: the JIT
    try:
        module = importlib.import_module(name)
        module.warm_up()  # numba's cache, and the run's signatures
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numba.pycc's "pending deprecation"
            from numba.pycc import CC

            cc = CC(aot_name(key))
            cc.output_dir = str(_ROOT)
            cc.target_cpu = "host"  # what numba's JIT compiles for
            cc.verbose = False
            from numba.core import types
            from numba.core.typing import signature

            arrays: dict[str, list[tuple[int, str, int]]] = {}
            for fn in runs:
                dispatcher = getattr(module, fn)
                sigs = dispatcher.nopython_signatures
                if len(sigs) != 1:
                    raise RuntimeError(f"{name}.{fn}: warm_up() compiled {len(sigs)} signatures")
                # Every array argument of layout "A": a built kernel reads its strides, so a
                # view is read right (numba's "C" would take any array as contiguous).
                args = [_any_layout(a) for a in sigs[0].args]
                arrays[fn] = [
                    (i, str(a.dtype), a.ndim)
                    for i, a in enumerate(args)
                    if isinstance(a, types.Array)
                ]
                arrays[fn].insert(0, (-1, "", len(args)))  # the number of arguments
                cc.export(fn, signature(_any_layout(sigs[0].return_type), *args))(
                    dispatcher.py_func
                )
            cc.compile()
    except Exception as exc:  # the build is an optimisation: the JIT stays in use
        return key, time.perf_counter() - t0, f"{type(exc).__name__}: {exc}"
    import numpy as np

    stamp = {"sha256": digest, "numpy": np.__version__, "arrays": arrays}
    stamp_path(key).write_text(json.dumps(stamp) + "\n")
    return key, time.perf_counter() - t0, None


def build(processes: int = 2) -> list[tuple[str, float, str | None]]:
    """Every kernel module built (:func:`build_one`), ``processes`` at once, each in a fresh
    interpreter (spawned: nothing of this one's numba state)."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(max(1, processes)) as pool:
        return pool.map(build_one, list(MODULES))


def main() -> int:
    print("building the tracker's kernels ahead of time (numba.pycc; once, about a minute)")
    for key, seconds, why in build():
        if why is None:
            print(f"  {MODULES[key][0]}: built in {seconds:.0f} s")
        else:
            print(
                f"  {MODULES[key][0]}: not built ({why}); numba's JIT is used instead (the same "
                "results, a start-up about 1 s longer)"
            )
    return 0  # never fails the install: the JIT stands in (said above)


if __name__ == "__main__":
    sys.exit(main())
