"""Smoothers over the model estimator's 3D filter.

* :class:`LagSmoother`: fixed-lag Rauch-Tung-Striebel over the causal filter's own states, for
  what ``lapsight track`` writes as it goes (default lag 0.5 s).
* :class:`SessionSmoother`: the whole session at once, robustly (each fit judged by every other
  frame, before and after it, and down-weighted when they disagree), for the offline 3D solved
  again at the end (:func:`lapsight.pipeline.resolve_offline`). Its maths: :mod:`._rts`.
* :class:`WindowSmoother`: the same robust smoothing over a sliding window of the last second,
  each frame final ``lag`` frames (3: 120 ms at 25 fps) after it arrived: the live station's
  tips, a fit judged by the frames before it and the few after.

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
from lapsight.pose.lags import LIVE_LAG_FRAMES, LIVE_WINDOW_FRAMES
from lapsight.tracking.tracker import LOST


class _LagRing:
    """One instrument's filter states over the lag window, in preallocated arrays: a ring of
    slots (the frames waiting and the one being emitted) holding each frame's filtered state
    and covariance, its prediction from the frame before, and the gain that joins it to the
    next frame (``joined``)."""

    def __init__(self, cap: int) -> None:
        self.xf = np.zeros((cap, 6))
        self.Pf = np.zeros((cap, 6, 6))
        self.xp = np.zeros((cap, 6))
        self.G = np.zeros((cap, 6, 6))
        self.has = np.zeros(cap, np.bool_)  # the frame has a state (its tip not lost)
        self.joined = np.zeros(cap, np.bool_)


class LagSmoother:
    """Smooths a :class:`ModelEstimator`'s tips over ``lag_frames`` frames.

    ``push(payload, estimates)`` after each ``estimator(observations, t)`` call: returns the
    (payload, smoothed estimates) now final, oldest first; ``flush()`` at the end returns the
    rest. ``payload``: anything to hand back with the frame (e.g. its observations).

    The states wait in a ring per instrument (:class:`_LagRing`; the k-th estimate of every
    frame is the same instrument's), the gains and the backward pass in compiled kernels
    (:func:`._rts.lag_gain`, :func:`._rts.lag_back`): no allocation per frame but the tips."""

    def __init__(self, estimator: ModelEstimator, lag_frames: int) -> None:
        if lag_frames < 0:
            raise ValueError("lag_frames must be >= 0")
        self.est = estimator
        self.lag = int(lag_frames)
        self._buf: deque[tuple[Any, tuple[TipEstimate, ...]]] = deque()
        self._cap = self.lag + 2
        self._head = 0  # the ring slot of the oldest frame waiting
        self._rings: list[_LagRing] = []
        self._tmp66 = (np.empty((6, 6)), np.empty((6, 6)), np.empty((6, 6)))
        self._out6, self._tmp6 = np.empty(6), np.empty(6)
        _rts.warm_up()

    def push(self, payload: Any, estimates: tuple[TipEstimate, ...]) -> list[tuple]:
        n = len(self._buf)
        slot = (self._head + n) % self._cap
        prev = (slot - 1) % self._cap
        while len(self._rings) < len(estimates):
            self._rings.append(_LagRing(self._cap))
        for ring, e in zip(self._rings, estimates, strict=False):
            s_now = self.est.last_state.get(e.instrument)
            ring.joined[slot] = False
            ring.has[slot] = s_now is not None
            if s_now is None:
                continue
            ring.xf[slot] = s_now[0]
            ring.Pf[slot] = s_now[1]
            pred = s_now[2]
            if pred is None:
                continue
            ring.xp[slot] = pred[0]
            if n and ring.has[prev]:
                # C_k = P_k|k F_k+1^T P_k+1|k^-1 joins the frame before to this one.
                ring.joined[prev] = (
                    _rts.lag_gain(ring.Pf[prev], pred[2], pred[1], ring.G[prev], *self._tmp66)
                    != 0.0
                )
        self._buf.append((payload, tuple(estimates)))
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
        """Pop the oldest frame with its tips smoothed over the window: backward over each
        instrument's chain from its far end (where it is cut, or the newest frame)."""
        payload, estimates = self._buf.popleft()
        head, count = self._head, len(self._buf) + 1
        tips = []
        for ring, est in zip(self._rings, estimates, strict=False):
            if not ring.has[head]:
                tips.append(est)
                continue
            _rts.lag_back(ring.xf, ring.xp, ring.G, ring.joined, head, count, self._out6,
                          self._tmp6)  # fmt: skip
            tip = self._out6[:3].copy()
            d = tip - self.est.geo[est.instrument].T
            n = float(np.linalg.norm(d))
            a, b = pivot_of_direction(d / n)
            tips.append(
                dataclasses.replace(est, tip_mm=tip, alpha_rad=a, beta_rad=b, insertion_mm=n)
            )
        self._head = (head + 1) % self._cap
        return payload, tuple(tips)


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
            k, step, c, fit = _record(self.est, e.instrument, kind[-1] if kind else None)
            kind.append(k)
            dt.append(step)
            decay.append(c)
            if fit is not None:
                z.frombytes(np.ascontiguousarray(fit[0], np.float64).tobytes())
                R.frombytes(np.ascontiguousarray(fit[1], np.float64).tobytes())
            else:
                z.frombytes(_ZERO3)
                R.frombytes(_EYE3)
        return []

    def _solve(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(smoothed states (N, 6), position covariances (N, 3, 3)) of one instrument."""
        kind_b, dt_b, decay_b, z_b, R_b = self._rec[name]
        n = len(kind_b)
        kind = np.frombuffer(kind_b, np.int64)
        dt, decay = np.frombuffer(dt_b, np.float64), np.frombuffer(decay_b, np.float64)
        z = np.frombuffer(z_b, np.float64).reshape(n, 3)
        R = np.frombuffer(R_b, np.float64).reshape(n, 3, 3)
        lam = np.ones(n)
        xs, Ps, d2 = np.empty((n, 6)), np.empty((n, 3, 3)), np.empty(n)
        _rts.irls(kind, dt, decay, z, R, lam, self.q, self.chi2, self.iterations, xs, Ps, d2)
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
                tips.append(_smoothed(self.est, e, x, Ps[k]))
            out.append((payload, tuple(tips)))
        self._frames = []
        self._rec = {}
        return out


class WindowSmoother:
    """The live station's tips: :class:`SessionSmoother`'s robust smoothing over a sliding
    window, each frame final ``lag_frames`` after it arrived.

    Same calls as :class:`LagSmoother`. Each ``push`` solves the last ``window_frames``
    frames (about a second) through the estimator's own filter model and back, iteratively
    reweighted by each fit's deleted residual (:func:`._rts.smooth`), and hands back the frame
    ``lag_frames`` before the newest: its fit judged by the second before it and the
    ``lag_frames`` after. A fast move agrees with the frames after it; a burst of wrong fits
    does not, where the causal filter can only take a second fit off the same way as a
    manoeuvre. The window's first fit starts the chain (a diffuse prior), so nothing older than
    the window counts. ``flush()`` hands back the last ``lag_frames`` from the final window.

    Cost, per instrument and frame: one solve of ``window_frames`` frames per reweighting pass
    (``lapsight bench live`` measures it); the window's buffers are allocated once, the compiled
    kernel's forward states per solve."""

    def __init__(
        self,
        estimator: ModelEstimator,
        lag_frames: int = LIVE_LAG_FRAMES,
        window_frames: int = LIVE_WINDOW_FRAMES,
        chi2: float | None = None,
        iterations: int | None = None,
    ) -> None:
        if lag_frames < 0 or window_frames <= lag_frames:
            raise ValueError("need 0 <= lag_frames < window_frames")
        cfg = estimator.cfg
        self.est = estimator
        self.lag = int(lag_frames)
        self.window = int(window_frames)
        self.chi2 = cfg.offline_chi2 if chi2 is None else float(chi2)
        self.iterations = cfg.offline_iterations if iterations is None else int(iterations)
        self.q = cfg.accel_mm_s2**2
        self._frames: deque[tuple[Any, tuple[TipEstimate, ...]]] = deque()
        self._rings: dict[str, _Ring] = {}
        _rts.warm_up()

    def push(self, payload: Any, estimates: tuple[TipEstimate, ...]) -> list[tuple]:
        self._frames.append((payload, tuple(estimates)))
        for e in estimates:
            ring = self._rings.get(e.instrument)
            if ring is None:
                ring = self._rings[e.instrument] = _Ring(self.window)
            ring.append(*_record(self.est, e.instrument, ring.last_kind))
        if len(self._frames) <= self.lag:
            return []
        return [self._emit(self.lag)]

    def flush(self) -> list[tuple]:
        out = []
        while self._frames:
            out.append(self._emit(len(self._frames) - 1))
        return out

    def pending(self) -> list[tuple]:
        """The frames still waiting, solved over the window so far, as ``flush`` would give
        them, but left waiting (a recording that stops keeps its last frames' rows)."""
        out = []
        n = len(self._frames)
        for j, (payload, estimates) in enumerate(self._frames):
            out.append((payload, self._solved(estimates, n - 1 - j)))
        return out

    def _solved(self, estimates: tuple[TipEstimate, ...], back: int) -> tuple[TipEstimate, ...]:
        tips = []
        for e in estimates:
            x, P = self._rings[e.instrument].solve(back, self.q, self.chi2, self.iterations)
            tips.append(e if e.status == LOST or x is None else _smoothed(self.est, e, x, P))
        return tuple(tips)

    def _emit(self, back: int) -> tuple:
        """Pop the oldest waiting frame, ``back`` frames before the newest, solved over the
        window that ends at the newest."""
        payload, estimates = self._frames.popleft()
        return payload, self._solved(estimates, back)


class _Ring:
    """One instrument's last ``window`` filter records (kind, dt, decay, fit, covariance) in
    preallocated arrays (twice the window, shifted down when full: no allocation per frame),
    and the solve's buffers."""

    def __init__(self, window: int) -> None:
        self.window = window
        cap = 2 * window
        self.kind = np.zeros(cap, np.int64)
        self.dt = np.zeros(cap)
        self.decay = np.ones(cap)
        self.z = np.zeros((cap, 3))
        self.R = np.tile(np.eye(3), (cap, 1, 1))
        self.n = 0
        self._kind = np.zeros(window, np.int64)
        self._lam = np.ones(window)
        self._xs = np.empty((window, 6))
        self._Ps = np.empty((window, 3, 3))
        self._d2 = np.empty(window)

    @property
    def last_kind(self) -> int | None:
        return int(self.kind[self.n - 1]) if self.n else None

    def append(self, kind: int, dt: float, decay: float, fit) -> None:
        if self.n == len(self.kind):
            keep = self.window - 1
            for a in (self.kind, self.dt, self.decay, self.z, self.R):
                a[:keep] = a[self.n - keep : self.n]
            self.n = keep
        i = self.n
        self.kind[i], self.dt[i], self.decay[i] = kind, dt, decay
        if fit is not None:
            self.z[i] = fit[0]
            self.R[i] = fit[1]
        self.n += 1

    def solve(self, back: int, q: float, chi2: float, iterations: int):
        """(state (6,), position covariance (3, 3)) of the frame ``back`` before the newest,
        from the window ending at the newest; (None, None) where it has no tip."""
        a = max(0, self.n - self.window)
        m = self.n - a
        k = m - 1 - back
        if k < 0:
            return None, None
        kind = self._kind[:m]
        kind[:] = self.kind[a : self.n]
        # The window's first fit starts its chain; what comes before it is cut off.
        first = -1
        for j in range(k + 1):
            if kind[j] == _rts.START or kind[j] == _rts.FIT:
                first = j
                break
        if first < 0:
            return None, None
        kind[:first] = _rts.LOST
        kind[first] = _rts.START
        lam, xs, Ps, d2 = self._lam[:m], self._xs[:m], self._Ps[:m], self._d2[:m]
        lam[:] = 1.0
        _rts.irls(kind, self.dt[a : self.n], self.decay[a : self.n], self.z[a : self.n],
                  self.R[a : self.n], lam, q, chi2, iterations, xs, Ps, d2)  # fmt: skip
        x = xs[k]
        if kind[k] == _rts.LOST or not np.isfinite(x).all():
            return None, None
        return x, Ps[k]


def _record(est: ModelEstimator, name: str, last_kind: int | None):
    """What the estimator's last step was to its filter, for a smoother: (kind, dt, decay,
    the fit (z, R) or None)."""
    state = est.last_state.get(name)
    fit = est.last_fit.get(name)
    if state is None:
        return _rts.LOST, 0.0, 1.0, None
    if state[2] is None or last_kind == _rts.LOST:
        # The filter started anew on this frame's fit (a chain has none without one).
        if fit is None:
            return _rts.LOST, 0.0, 1.0, None
        return _rts.START, 0.0, 1.0, fit
    F = state[2][2]
    return (_rts.FIT if fit is not None else _rts.COAST), float(F[0, 3]), float(F[3, 3]), fit


def _smoothed(est: ModelEstimator, e: TipEstimate, x: np.ndarray, P: np.ndarray) -> TipEstimate:
    """``e`` with the smoothed state ``x``'s tip, its standard deviation from ``P``, and the
    pivot angles and insertion of that tip."""
    tip = x[:3].copy()
    sd = np.sqrt(np.maximum(np.diag(P), 0.0))
    d = tip - est.geo[e.instrument].T
    n = float(np.linalg.norm(d))
    a, b = pivot_of_direction(d / n)
    return dataclasses.replace(e, tip_mm=tip, sd_mm=sd, alpha_rad=a, beta_rad=b, insertion_mm=n)


_ZERO3 = np.zeros(3).tobytes()
_EYE3 = np.eye(3).tobytes()
