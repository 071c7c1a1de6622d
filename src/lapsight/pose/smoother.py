"""A fixed-lag Rauch-Tung-Striebel smoother over the model estimator's 3D filter, for offline
runs (``lapsight track``, default lag 0.5 s); the live station uses the filter alone.

A causal filter can only average the past; a frame's depth error is as large after a fast move as
before it. Offline, each frame may wait for the next ``lag`` frames: the RTS backward pass
(Rauch, Tung and Striebel 1965)

    C_k   = P_k|k F_k+1^T P_k+1|k^-1
    x_k|n = x_k|k + C_k (x_k+1|n - x_k+1|k)

run over the frames in the window gives each frame's tip from both sides, and a hidden band's
tip is interpolated between where it was last seen and where it reappears rather than
extrapolated. Measured on box-edges at 1920x1080 (``lapsight bench accuracy``): the max depth
error about halves. The smoother changes positions only; each frame keeps its filtered standard
deviation (an upper bound of the smoothed one). The chain is cut at a reset of the filter and at
a lost frame. Rows come out in frame order, ``lag`` frames late, and all of them on ``flush``.

Written here because the smoother must follow the estimator's own filter step by step (its
predictions with the coasting velocity decay, its resets); filterpy's ``rts_smoother`` runs a
whole batch after the fact.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any

import numpy as np

from lapsight.pose.estimators import ModelEstimator, TipEstimate, pivot_of_direction


@dataclasses.dataclass(slots=True)
class _Entry:
    payload: Any
    estimates: list[TipEstimate]
    states: list[tuple | None]  # per instrument: (x_f, P_f, prediction (x_p, P_p, F) or None)
    gains: list[np.ndarray | None]  # per instrument: C_k, set when the next step arrives


class LagSmoother:
    """Smooths a :class:`ModelEstimator`'s tips over ``lag_frames`` frames.

    ``push(payload, estimates)`` after each ``estimator(observations, t)`` call: returns the
    (payload, smoothed estimates) now final, oldest first; ``flush()`` at the end returns the
    rest. ``payload``: anything to hand back with the frame (e.g. its observations)."""

    def __init__(self, estimator: ModelEstimator, lag_frames: int) -> None:
        if lag_frames < 0:
            raise ValueError("lag_frames must be >= 0")
        self.est = estimator
        self.lag = int(lag_frames)
        self.names = list(estimator.geo)
        self._buf: deque[_Entry] = deque()

    def push(self, payload: Any, estimates: tuple[TipEstimate, ...]) -> list[tuple]:
        states = [self.est.last_state.get(e.instrument) for e in estimates]
        entry = _Entry(payload, list(estimates), states, [None] * len(estimates))
        if self._buf:
            prev = self._buf[-1]
            for i, (s_prev, s_now) in enumerate(zip(prev.states, states, strict=True)):
                if s_prev is not None and s_now is not None and s_now[2] is not None:
                    _, P_f, _ = s_prev
                    _, P_p, F = s_now[2]
                    prev.gains[i] = P_f @ F.T @ np.linalg.inv(P_p)
        self._buf.append(entry)
        out = []
        while len(self._buf) > self.lag:
            out.append(self._emit())
        return out

    def flush(self) -> list[tuple]:
        out = []
        while self._buf:
            out.append(self._emit())
        return out

    def _emit(self) -> tuple:
        """Pop the oldest frame with its tips smoothed over the window."""
        first = self._buf[0]
        tips = []
        for i, est in enumerate(first.estimates):
            if first.states[i] is None:
                tips.append(est)
                continue
            # Backward over the chain from its far end (where it is cut, or the newest frame).
            chain = []
            for e in self._buf:
                chain.append(e)
                if e.gains[i] is None:
                    break
            xs = chain[-1].states[i][0]
            for k in range(len(chain) - 2, -1, -1):
                x_f = chain[k].states[i][0]
                x_p = chain[k + 1].states[i][2][0]
                xs = x_f + chain[k].gains[i] @ (xs - x_p)
            tip = xs[:3].copy()
            d = tip - self.est.geo[est.instrument].T
            n = float(np.linalg.norm(d))
            a, b = pivot_of_direction(d / n)
            tips.append(
                dataclasses.replace(est, tip_mm=tip, alpha_rad=a, beta_rad=b, insertion_mm=n)
            )
        self._buf.popleft()
        return first.payload, tuple(tips)
