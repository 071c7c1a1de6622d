"""Smoothers over the model estimator's 3D filter, for offline runs; the live station uses the
filter alone.

* :class:`LagSmoother`: fixed-lag Rauch-Tung-Striebel over the causal filter's own states, for
  what ``lapsight track`` writes as it goes (default lag 0.5 s).
* :class:`SessionSmoother`: the whole session at once, robustly (each fit judged by every other
  frame, before and after it, and down-weighted when they disagree), for the offline 3D solved
  again at the end (:func:`lapsight.pipeline.resolve_offline`). Its maths: :mod:`._rts`.

The fixed-lag smoother:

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
from array import array
from collections import deque
from typing import Any

import numpy as np

from lapsight.pose import _rts
from lapsight.pose.estimators import ModelEstimator, TipEstimate, pivot_of_direction
from lapsight.tracking.tracker import LOST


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


class SessionSmoother:
    """Robust offline smoothing of a :class:`ModelEstimator`'s tips over the whole session.

    Same calls as :class:`LagSmoother`: ``push(payload, estimates)`` after each
    ``estimator(observations, t)`` (it records the frame's fit and returns nothing),
    ``flush()`` at the end returns every frame's ``(payload, smoothed estimates)`` in order.

    Per instrument, the estimator's fits ``z_k`` with their covariances ``R_k`` (before its
    causal gate) run through its own filter model over the whole session and back (full RTS,
    :func:`._rts.smooth`), iteratively reweighted (IRLS): each fit's squared Mahalanobis
    distance ``d2_k`` from what all the *other* frames predict of it (the deleted residual)
    gives its weight for the next pass,

        lambda_k = min(1, chi2 / d2_k)          (R_k / lambda_k: the fit's distance becomes chi2)

    the estimator's own down-weighting (``gate_chi2``), but judged from both sides and without
    its causal rule that a second fit off the same way is a manoeuvre: a genuine fast move
    agrees with the frames after it, a burst of wrong fits does not. ``chi2`` is
    ``ModelConfig.offline_chi2`` (16: 0.1 % of good fits, chi-square with 3 degrees of freedom),
    the passes ``ModelConfig.offline_iterations``. Each tip's standard deviation is then the
    smoothed one, sqrt(diag P_k|n).

    Cost: per instrument and frame a kind, two floats and the fit (12 floats), 120 bytes in
    stdlib arrays (no per-frame objects), besides the estimates kept to hand back; the kernel
    holds the forward states (670 bytes a frame) while it runs, about 7 us a frame and pass
    (measured on 30,000 frames: 0.21 s a pass, 21 MB). A 20-minute session at 25 fps, two
    instruments, five passes: about 2 s."""

    def __init__(
        self, estimator: ModelEstimator, chi2: float | None = None, iterations: int | None = None
    ) -> None:
        cfg = estimator.cfg
        self.est = estimator
        self.chi2 = cfg.offline_chi2 if chi2 is None else float(chi2)
        self.iterations = cfg.offline_iterations if iterations is None else int(iterations)
        self.q = cfg.accel_mm_s2**2
        self._frames: list[tuple[Any, tuple[TipEstimate, ...]]] = []
        # Per instrument: kind, dt, decay, z (3 per frame), R (9 per frame).
        self._rec: dict[str, tuple[array, ...]] = {}
        #: After flush: per instrument and frame, the fits' final weights lambda_k (1 where
        #: there was no fit) and distances d2_k (NaN there), for tests and diagnostics.
        self.weights: dict[str, np.ndarray] = {}
        self.distances: dict[str, np.ndarray] = {}
        _rts.warm_up()

    def push(self, payload: Any, estimates: tuple[TipEstimate, ...]) -> list[tuple]:
        self._frames.append((payload, tuple(estimates)))
        for e in estimates:
            rec = self._rec.get(e.instrument)
            if rec is None:
                rec = self._rec[e.instrument] = (array("q"), *(array("d") for _ in range(4)))
            kind, dt, decay, z, R = rec
            state = self.est.last_state.get(e.instrument)
            fit = self.est.last_fit.get(e.instrument)
            if state is None:
                k, step, c = _rts.LOST, 0.0, 1.0
            elif state[2] is None or (kind and kind[-1] == _rts.LOST):
                # The filter started anew on this frame's fit (a chain has none without one).
                k, step, c = (_rts.START if fit is not None else _rts.LOST), 0.0, 1.0
            else:
                F = state[2][2]
                k = _rts.FIT if fit is not None else _rts.COAST
                step, c = float(F[0, 3]), float(F[3, 3])
            kind.append(k)
            dt.append(step)
            decay.append(c)
            if fit is not None and k != _rts.LOST:
                z.frombytes(np.ascontiguousarray(fit[0], np.float64).tobytes())
                R.frombytes(np.ascontiguousarray(fit[1], np.float64).tobytes())
            else:
                z.frombytes(_ZERO3)
                R.frombytes(_EYE3)
        return []

    def _solve(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(smoothed states (N, 6), position covariances (N, 3, 3)) of one instrument."""
        kind, dt, decay, z, R = self._rec[name]
        n = len(kind)
        kind = np.frombuffer(kind, np.int64)
        dt, decay = np.frombuffer(dt, np.float64), np.frombuffer(decay, np.float64)
        z = np.frombuffer(z, np.float64).reshape(n, 3)
        R = np.frombuffer(R, np.float64).reshape(n, 3, 3)
        lam = np.ones(n)
        xs, Ps, d2 = np.empty((n, 6)), np.empty((n, 3, 3)), np.empty(n)
        for it in range(self.iterations + 1):
            _rts.smooth(kind, dt, decay, z, R, lam, self.q, xs, Ps, d2)
            if it == self.iterations:
                break
            far = np.isfinite(d2) & (d2 > self.chi2)
            new = np.ones(n)
            new[far] = self.chi2 / d2[far]
            if np.abs(new - lam).max(initial=0.0) < 1e-3:
                break
            lam = new
        self.weights[name], self.distances[name] = lam, d2.copy()
        return xs, Ps

    def flush(self) -> list[tuple]:
        solved = {name: self._solve(name) for name in self._rec}
        at = dict.fromkeys(solved, 0)
        out = []
        for payload, estimates in self._frames:
            tips = []
            for e in estimates:
                k = at[e.instrument]
                at[e.instrument] += 1
                xs, Ps = solved[e.instrument]
                x = xs[k]
                if e.status == LOST or not np.isfinite(x).all():
                    tips.append(e)
                    continue
                tip = x[:3].copy()
                sd = np.sqrt(np.maximum(np.diag(Ps[k]), 0.0))
                d = tip - self.est.geo[e.instrument].T
                n = float(np.linalg.norm(d))
                a, b = pivot_of_direction(d / n)
                tips.append(
                    dataclasses.replace(
                        e, tip_mm=tip, sd_mm=sd, alpha_rad=a, beta_rad=b, insertion_mm=n
                    )
                )
            out.append((payload, tuple(tips)))
        self._frames = []
        self._rec = {}
        return out


_ZERO3 = np.zeros(3).tobytes()
_EYE3 = np.eye(3).tobytes()
