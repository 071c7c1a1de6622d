"""The typed contract between a benchmark and the CLI: frozen results, and their JSON.

Every ``bench_*`` function returns a frozen dataclass (its figures as typed fields, nested
results as dataclasses, maps keyed by size, scenario or estimator as plain dicts). The CLI's
tables read the fields; :func:`to_json` turns a result into the JSON the ``--json`` file holds,
with the keys the benchmarks have always written (a field's name is its key; a class whose JSON
differs from its fields, such as :class:`Summary`'s unit-suffixed keys, says so in its own
``to_json``).

Hand-written because no library does this one step: ``dataclasses.asdict`` cannot leave out
absent optional parts, nor spell a class's keys its own way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# Field metadata for a part that may not have run (its value None): leave the key out of the
# JSON, or write it as an empty object (what those benchmarks have always written).
OMIT_IF_NONE: Mapping[str, bool] = {"omit_if_none": True}
EMPTY_IF_NONE: Mapping[str, bool] = {"empty_if_none": True}


def to_json(value: Any) -> Any:
    """``value`` as plain JSON data: dataclasses by field (or their own ``to_json``), mappings
    with string keys, sequences as lists, numpy scalars and arrays as Python numbers."""
    own = getattr(value, "to_json", None)
    if own is not None and not isinstance(value, type):
        return own()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return fields_json(value)
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Sequence) and not isinstance(value, str | bytes):
        return [to_json(v) for v in value]
    return value


def fields_json(value: Any) -> dict[str, Any]:
    """A dataclass's fields as JSON (what :func:`to_json` does when it has no ``to_json``)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(value):
        v = getattr(value, f.name)
        if v is None and f.metadata.get("omit_if_none"):
            continue
        out[f.name] = {} if v is None and f.metadata.get("empty_if_none") else to_json(v)
    return out


@dataclasses.dataclass(frozen=True, slots=True)
class Summary:
    """Median, p95, p99, max, mean and count of measured values, in ``unit`` ("ms", "px").

    Its JSON keys carry the unit, as every benchmark has written them: ``median_ms``, ...,
    ``n``."""

    median: float
    p95: float
    p99: float
    max: float
    mean: float
    n: int
    unit: str = "ms"

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray, unit: str = "ms") -> Summary:
        """The summary of ``values`` (at least one)."""
        a = np.asarray(values, np.float64)
        if a.size == 0:
            raise ValueError("a summary needs at least one value")
        return cls(
            median=float(np.median(a)),
            p95=float(np.percentile(a, 95)),
            p99=float(np.percentile(a, 99)),
            max=float(a.max()),
            mean=float(a.mean()),
            n=int(a.size),
            unit=unit,
        )

    @classmethod
    def maybe(cls, values: Sequence[float] | np.ndarray, unit: str = "ms") -> Summary | None:
        """The summary, or None when there are no values."""
        return cls.of(values, unit) if len(values) else None

    def to_json(self) -> dict[str, float | int]:
        u = self.unit
        return {
            f"median_{u}": self.median,
            f"p95_{u}": self.p95,
            f"p99_{u}": self.p99,
            f"max_{u}": self.max,
            f"mean_{u}": self.mean,
            "n": self.n,
        }
