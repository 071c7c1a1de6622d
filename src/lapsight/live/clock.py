"""The station's clock: a session's time from the sender's capture stamps, checked against the
local monotonic clock.

The sender's capture time is the clock while it is sane (docs/stream.md): arrival times carry
the network's jitter into jerk and SPARC, capture stamps do not. But a sender's clock can step:
a board without a clock battery sets its time from the network after streaming has begun, an
operator fixes the time by hand, a sender restarts with another clock. Every frame, the local
monotonic clock predicts the session time from the last anchor,

    t_pred = t_a + (m - m_a),                 m: local monotonic time of the frame's arrival,

and the sender's stamp gives ``t_s = t_a + (c - c_a)`` (c: its capture time). While
``|t_s - t_pred| <= max_step_s`` the sender's ``t_s`` is the frame's time. A step beyond it
(either way) is a :class:`ClockStep`: that frame takes ``t_pred`` (the local arrival time),
the anchor moves to it, and from there the sender's stamps count again. A stamp before the
previous frame's is a step too, however small. The session never breaks, and its time never
goes back: a repeated stamp moves :data:`MIN_STEP_S` past the previous one.

Hand-written: it is a dozen lines of state, and no library keeps a clock this way.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

#: A frame's time never repeats: a stamp at or before the previous one moves this far past it.
MIN_STEP_S = 1e-3


@dataclass(frozen=True, slots=True)
class ClockStep:
    """The sender's clock stepped by ``step_s`` (s; positive: forward) at session time ``t_s``
    (frame ``frame``): the station took the local arrival time there and anchored again."""

    t_s: float
    step_s: float
    frame: int

    def to_dict(self) -> dict[str, float | int]:
        return {"t_s": round(self.t_s, 3), "step_s": round(self.step_s, 3), "frame": self.frame}

    def describe(self) -> str:
        way = "ahead" if self.step_s > 0 else "back"
        return (
            f"the sender's clock jumped {abs(self.step_s):.3g} s {way} at frame {self.frame} "
            f"(t = {self.t_s:.3f} s): the station uses its own clock there and goes on"
        )


class SenderClock:
    """``clock(capture_s, frame)`` -> the frame's session time, s (0 at the first frame).

    ``max_step_s``: how far the sender's stamps may stray from what the local clock predicts
    before they count as a step; ``local``: the local monotonic clock (``time.monotonic``;
    tests pass their own to step it by events). The steps found so far are in ``steps``."""

    def __init__(
        self, max_step_s: float = 2.0, local: Callable[[], float] = time.monotonic
    ) -> None:
        if not max_step_s > 0:
            raise ValueError(f"max_step_s must be > 0 s, got {max_step_s}")
        self.max_step_s = float(max_step_s)
        self._local = local
        self._anchor: tuple[float, float, float] | None = None  # (capture, local, t)
        self._t = -math.inf
        self.steps: list[ClockStep] = []

    @property
    def started(self) -> bool:
        return self._anchor is not None

    def now(self) -> float:
        """The session time now by the local clock (0 before the first frame)."""
        if self._anchor is None:
            return 0.0
        _, m_a, t_a = self._anchor
        return t_a + (self._local() - m_a)

    def __call__(
        self, capture_s: float, frame: int, local_s: float | None = None
    ) -> tuple[float, ClockStep | None]:
        """The session time of a frame stamped ``capture_s`` by the sender (s), and the
        :class:`ClockStep` it made, if it made one. ``local_s``: when the frame arrived, on
        the local monotonic clock (default: now). Give it when the frame waited before this
        call (the station's first frame waits for the pipeline's set-up): the prediction is
        of the arrival, and a wait would look like a step."""
        m = self._local() if local_s is None else float(local_s)
        if self._anchor is None:
            self._anchor = (capture_s if math.isfinite(capture_s) else 0.0, m, 0.0)
            self._t = 0.0
            return 0.0, None
        c_a, m_a, t_a = self._anchor
        t_pred = t_a + (m - m_a)
        t_send = t_a + (capture_s - c_a) if math.isfinite(capture_s) else math.nan
        step = None
        # A stamp before the previous frame's is a step however small (the sender's stamps never
        # go back); NaN counts as a step too.
        if not (abs(t_send - t_pred) <= self.max_step_s and t_send >= self._t):
            t = max(t_pred, self._t + MIN_STEP_S)
            step = ClockStep(t, (t_send - t_pred) if math.isfinite(t_send) else math.nan, frame)
            self.steps.append(step)
            self._anchor = (capture_s if math.isfinite(capture_s) else c_a, m, t)
        else:
            t = max(t_send, self._t + MIN_STEP_S)
        self._t = t
        return t, step


__all__ = ["MIN_STEP_S", "ClockStep", "SenderClock"]
