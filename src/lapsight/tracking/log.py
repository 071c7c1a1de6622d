"""Every frame's 2D observations, kept compactly for the offline 3D pass.

The offline 3D (:func:`lapsight.pipeline.resolve_offline`) solves the whole session again once
it has ended, from each frame's ``(index, time_s, observations)``. A live station records for
as long as a trainee trains, so those must not cost what objects cost: as
:class:`~lapsight.tracking.tracker.MarkerObservation` objects a frame of two instruments took
about 1.6 KB (24 MB over a 10-minute soak, growing with the session); here it is 456 bytes in
numpy arrays that grow by doubling, and each frame comes back as the same observations, value
for value, when it is read.

Hand-written: a columnar buffer of a dozen fields; pulling in a dataframe library for it would
cost more than it saves.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from lapsight.tracking.tracker import DETECTED, LOST, PREDICTED, MarkerObservation

#: The words a status or a search takes, coded as their place here (a new word gets the next).
_WORDS = [DETECTED, PREDICTED, LOST, "roi", "workspace", "none"]


def _code(word: str) -> int:
    try:
        return _WORDS.index(word)
    except ValueError:
        _WORDS.append(word)
        return len(_WORDS) - 1


_FIELDS = {
    "corners_px": (np.float64, (4, 2)),
    "corners_flat": (np.float64, (4, 2)),
    "centroid_px": (np.float64, (2,)),
    "roi": (np.int32, (4,)),
    "status": (np.uint8, ()),
    "search": (np.uint8, ()),
    "area_px": (np.float64, ()),
    "crossing": (np.bool_, ()),
    "exiting": (np.bool_, ()),
    "parts": (np.int32, ()),
    "others": (np.int32, ()),
    "apex_flat": (np.float64, (2, 2)),  # NaN: none (an observation's None)
    "bulge_cos": (np.float64, ()),
}


class ObservationLog:
    """``(index, time_s, observations)`` per frame, appended in order, read back as a sequence
    (``log[k]``, ``len(log)``, iteration). ``names``: the instruments, in the order every
    frame's observations come."""

    def __init__(self, names: Sequence[str], capacity: int = 1024) -> None:
        self.names = tuple(names)
        self._n = 0
        self._cap = max(int(capacity), 1)
        self._index = np.empty(self._cap, np.int64)
        self._time = np.empty(self._cap, np.float64)
        self._cols: list[dict[str, np.ndarray]] = [
            {k: np.empty((self._cap, *shape), dtype) for k, (dtype, shape) in _FIELDS.items()}
            for _ in self.names
        ]

    def __len__(self) -> int:
        return self._n

    def _grow(self) -> None:
        self._cap *= 2
        self._index = np.resize(self._index, self._cap)
        self._time = np.resize(self._time, self._cap)
        for cols in self._cols:
            for k, a in cols.items():
                cols[k] = np.resize(a, (self._cap, *a.shape[1:]))

    def append(self, index: int, time_s: float, obs: Sequence[MarkerObservation]) -> None:
        if len(obs) != len(self.names) or any(
            o.instrument != n for o, n in zip(obs, self.names, strict=True)
        ):
            got = [o.instrument for o in obs]
            raise ValueError(f"observations of {got}, the log keeps {list(self.names)}")
        if self._n == self._cap:
            self._grow()
        k = self._n
        self._index[k] = index
        self._time[k] = time_s
        for cols, o in zip(self._cols, obs, strict=True):
            cols["corners_px"][k] = o.corners_px
            cols["corners_flat"][k] = o.corners_flat
            cols["centroid_px"][k] = o.centroid_px
            cols["roi"][k] = o.roi
            cols["status"][k] = _code(o.status)
            cols["search"][k] = _code(o.search)
            cols["area_px"][k] = o.area_px
            cols["crossing"][k] = o.crossing
            cols["exiting"][k] = o.exiting
            cols["parts"][k] = o.parts
            cols["others"][k] = o.others
            cols["apex_flat"][k] = np.nan if o.apex_flat is None else o.apex_flat
            cols["bulge_cos"][k] = o.bulge_cos
        self._n += 1

    def __getitem__(self, k: int) -> tuple[int, float, tuple[MarkerObservation, ...]]:
        if k < 0:
            k += self._n
        if not 0 <= k < self._n:
            raise IndexError(f"frame {k} of a log of {self._n}")
        obs = []
        for name, c in zip(self.names, self._cols, strict=True):
            apex = c["apex_flat"][k]
            obs.append(
                MarkerObservation(
                    name,
                    _WORDS[c["status"][k]],
                    c["corners_px"][k].copy(),
                    c["corners_flat"][k].copy(),
                    c["centroid_px"][k].copy(),
                    tuple(c["roi"][k].tolist()),  # type: ignore[arg-type]
                    _WORDS[c["search"][k]],
                    c["area_px"][k].item(),
                    c["crossing"][k].item(),
                    c["exiting"][k].item(),
                    c["parts"][k].item(),
                    c["others"][k].item(),
                    None if np.isnan(apex).all() else apex.copy(),  # NaN: the observation's None
                    c["bulge_cos"][k].item(),
                )
            )
        return int(self._index[k]), float(self._time[k]), tuple(obs)

    def __iter__(self) -> Iterator[tuple[int, float, tuple[MarkerObservation, ...]]]:
        for k in range(self._n):
            yield self[k]

    @property
    def nbytes(self) -> int:
        """The bytes the log holds (its capacity, not only what is used)."""
        return (
            self._index.nbytes
            + self._time.nbytes
            + sum(a.nbytes for cols in self._cols for a in cols.values())
        )

    def keep_until(self, index: int) -> None:
        """Drop the frames appended after the one numbered ``index`` (all of them if none is
        numbered that or less): the log's frames are appended in order."""
        self._n = int(np.searchsorted(self._index[: self._n], index, side="right"))

    def clear(self) -> None:
        self.__init__(self.names)  # type: ignore[misc]


__all__ = ["ObservationLog"]
