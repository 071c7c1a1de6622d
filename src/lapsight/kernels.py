"""numba's kernels compiled ahead of time, so that a run's start-up never imports numba.

The kernel modules (``detection/_scan.py``, ``pose/_pivot.py``, ``pose/_rts.py``) are written
for numba (``@njit(cache=True)``) and take their decorator from :func:`kernels`. Loading numba
and its cached kernels costs about 1 s of every process (numba's import, its typing registries,
the cache's LLVM objects): most of a short run, and twice the 0.5 s a start-up may take.

So ``make`` also builds each module's *run kernels* (:data:`MODULES`: what ``lapsight track``
and the live station call) into a plain extension module with numba's own ahead-of-time
compiler (``numba.pycc``; :mod:`lapsight._kernels_build`), for this machine's CPU (``host``, as
numba's JIT compiles), with the signatures the run passes (its ``warm_up()``'s). An extension
loads in milliseconds and needs no numba.

A module then uses the built kernels when they were built from its current source (a stamp
beside the extension holds the source's SHA-256, numpy's version and the kernels' array
arguments, which a built kernel does not check: they are checked before each call);
otherwise, or with ``LAPSIGHT_KERNELS=jit``, numba's JIT as before. With the built kernels in
use, every other kernel of the module (one the run does not call: a test's, a benchmark's),
and a run kernel called with other argument types, is compiled by numba's JIT on its first
call, from numba's cache: numba is imported then.

Hand-written: numba has no switch between its ahead-of-time and JIT builds of one module.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import threading
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

__all__ = ["ENV", "MODULES", "Kernels", "kernels", "source_hash", "stamp_path"]

#: The kernel modules: their key, their module, and their run kernels (built ahead of time).
MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "scan": (
        "lapsight.detection._scan",
        (
            "scan_edges",
            "fit_corners",
            "fit_band",
            "pack_edges",
            "side_samples",
            "end_sample_points",
            "end_contrast",
            "shape_misfit",
        ),
    ),
    "pivot": (
        "lapsight.pose._pivot",
        (
            "direction",
            "band_outline",
            "band_apex",
            "fit_pivot",
            "radius_information",
            "covered",
            "fit_tip",
            "normalise",
            "end_shifts",
            "hidden",
            "plausible",
        ),
    ),
    "rts": (
        "lapsight.pose._rts",
        ("irls", "kf_predict", "kf_distance", "kf_update", "lag_gain", "lag_back"),
    ),
    "track": ("lapsight.tracking._kf", ("ck_predict", "ck_update")),
}
#: ``LAPSIGHT_KERNELS=jit``: numba's JIT for every kernel, built ones or not.
ENV = "LAPSIGHT_KERNELS"
_ROOT = Path(__file__).resolve().parent


def source_path(key: str) -> Path:
    """The source file of kernel module ``key``."""
    return _ROOT.joinpath(*MODULES[key][0].split(".")[1:]).with_suffix(".py")


def source_hash(key: str) -> str:
    """SHA-256 of kernel module ``key``'s source (what its built kernels were built from)."""
    return hashlib.sha256(source_path(key).read_bytes()).hexdigest()


def aot_name(key: str) -> str:
    """The built extension's module name: ``lapsight._aot_scan``, ..."""
    return f"_aot_{key}"


def stamp_path(key: str) -> Path:
    """The stamp beside the built extension (JSON): the SHA-256 of the source it was built
    from, numpy's version, and each built kernel's array arguments."""
    return _ROOT / f"{aot_name(key)}.sha256"


#: A built kernel's arguments: their number, and each array's (position, dtype, dimensions).
Arrays = tuple[int, tuple[tuple[int, np.dtype, int], ...]]


def _built(key: str) -> tuple[ModuleType, dict[str, Arrays]] | None:
    """The built extension of ``key`` and its kernels' array arguments, when it was built from
    the current source."""
    if os.environ.get(ENV, "").strip().lower() == "jit" or key in _forced:
        return None
    try:
        stamp = json.loads(stamp_path(key).read_text())
        if stamp["sha256"] != source_hash(key):  # the source changed since: numba's JIT
            return None
        if stamp.get("numpy") != np.__version__:  # built against another numpy's C API
            return None
        arrays = {
            fn: (int(spec[0][2]), tuple((int(i), np.dtype(d), int(n)) for i, d, n in spec[1:]))
            for fn, spec in stamp["arrays"].items()
        }
        return importlib.import_module(f"lapsight.{aot_name(key)}"), arrays
    except (OSError, ValueError, KeyError, TypeError, IndexError, ImportError):
        return None


#: Keys whose module is being executed for numba's JIT (:meth:`Kernels.jit_module`).
_forced: set[str] = set()
_lock = threading.RLock()


class _Lazy:
    """A kernel numba compiles on its first call (from its cache), in the module's JIT copy."""

    def __init__(self, kernels: Kernels, fn: Callable[..., Any]) -> None:
        self._kernels = kernels
        self._fn: Callable[..., Any] | None = None
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__

    def __call__(self, *args: Any) -> Any:
        fn = self._fn
        if fn is None:
            fn = self._fn = getattr(self._kernels.jit_module(), self.__name__)
        return fn(*args)


#: A generated check's missing argument.
_NO = object()


def _checked(
    aot: Callable[..., Any],
    lazy: Callable[..., Any],
    count: int,
    arrays: tuple[tuple[int, np.dtype, int], ...],
) -> Callable[..., Any]:
    """``aot`` behind the check of its arguments: called with ``count`` arguments whose arrays
    (position, dtype, dimensions) are what it was built for; any other call goes to ``lazy``
    (numba's JIT, which checks). A built kernel trusts its arguments: another dtype or
    dimension crashes it.

    The check is a function generated for the kernel's own arguments (as :mod:`dataclasses`
    generates ``__init__``): the frame processor calls kernels 36 times a frame (the 720p
    suturing clip), the offline passes more, and a loop over the arrays cost 1-2 us a call.
    Its fast path asks for an exact ``ndarray`` and the dtype (compared by identity first:
    numpy's builtin dtypes are singletons, though an array a kernel made carries its own); a
    subclass is judged by the general check."""
    ndarray = np.ndarray

    def general(*args: Any) -> Any:
        if len(args) == count:
            for i, dtype, ndim in arrays:
                a = args[i]
                if not isinstance(a, ndarray) or a.dtype != dtype or a.ndim != ndim:
                    break
            else:
                return aot(*args)
        return lazy(*args)

    if count == 0:
        return general
    names = ", ".join(f"a{i}" for i in range(count))
    env: dict[str, Any] = {"aot": aot, "general": general, "ndarray": ndarray, "_NO": _NO}
    tests = []
    for i, dtype, ndim in arrays:
        env[f"d{i}"] = dtype
        tests.append(
            f"type(a{i}) is ndarray and (a{i}.dtype is d{i} or a{i}.dtype == d{i}) "
            f"and a{i}.ndim == {ndim}"
        )
    fast = " and ".join(tests) or "True"
    # Positional parameters, not *args: no tuple is packed on the fast path. A call with fewer
    # arguments leaves the last one _NO; with more, ``rest`` holds them.
    params = ", ".join(f"a{i}=_NO" for i in range(count))
    given = f"(a for a in ({names}{',' if count == 1 else ''}) if a is not _NO)"
    source = (
        f"def call({params}, *rest):\n"
        f"    if not rest and a{count - 1} is not _NO and {fast}:\n"
        f"        return aot({names})\n"
        f"    return general(*{given}, *rest)\n"
    )
    exec(compile(source, f"<kernel check {getattr(aot, '__name__', '?')}>", "exec"), env)
    return env["call"]


class Kernels:
    """One kernel module's compiled kernels: :attr:`built` (the extension, or None), the
    decorator its kernels take (:meth:`njit`), and :meth:`run`, which gives a run kernel its
    built version."""

    def __init__(self, key: str) -> None:
        self.key = key
        found = _built(key)
        self.built: ModuleType | None = found[0] if found is not None else None
        self._arrays: dict[str, Arrays] = found[1] if found is not None else {}
        self._jit: ModuleType | None = None

    def njit(self, *args: Any, **kwargs: Any) -> Any:
        """numba's ``njit`` (used as ``@njit`` or ``@njit(cache=True)``), or, with the built
        kernels in use, a stand-in that leaves numba unimported until the kernel is called."""
        if self.built is None:
            from numba import njit

            return njit(*args, **kwargs)
        if args and callable(args[0]):
            return _Lazy(self, args[0])
        return lambda fn: _Lazy(self, fn)

    def run_all(self, namespace: dict[str, Any]) -> None:
        """Every run kernel of this module (its names in :data:`MODULES`, the one list of them)
        in ``namespace`` (the module's ``globals()``) replaced by :meth:`run`'s version; a name
        the module does not define is an error at import, not a kernel silently left to the
        JIT."""
        for name in MODULES[self.key][1]:
            if name not in namespace:
                raise RuntimeError(f"{MODULES[self.key][0]} defines no run kernel {name!r}")
            namespace[name] = self.run(namespace[name])

    def run(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """The run kernel ``fn`` (a name of :data:`MODULES`): its built version when in use (for
        arguments of other types or dimensions, numba's JIT of it), else ``fn`` itself."""
        aot = getattr(self.built, fn.__name__, None)
        if aot is None or fn.__name__ not in self._arrays:  # not built (an older build): JIT
            return fn
        count, arrays = self._arrays[fn.__name__]
        call = _checked(aot, fn, count, arrays)
        call.__name__, call.__doc__ = fn.__name__, fn.__doc__
        call.built = aot  # type: ignore[attr-defined]
        return call

    def jit_module(self) -> ModuleType:
        """The module executed once more with numba's JIT (for the kernels not built ahead of
        time): a copy under the module's own name (numba's cache is keyed by it), not put in
        ``sys.modules``."""
        with _lock:
            if self._jit is None:
                name = MODULES[self.key][0]
                spec = importlib.util.spec_from_file_location(name, source_path(self.key))
                assert spec is not None and spec.loader is not None
                module = importlib.util.module_from_spec(spec)
                _forced.add(self.key)
                try:
                    spec.loader.exec_module(module)
                finally:
                    _forced.discard(self.key)
                self._jit = module
            return self._jit


def kernels(key: str) -> Kernels:
    """The :class:`Kernels` of kernel module ``key`` (:data:`MODULES`), called at its top."""
    return Kernels(key)
