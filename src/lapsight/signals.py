"""Stopping a long run cleanly on SIGINT (Ctrl-C), SIGTERM and SIGHUP.

:func:`stop_on_signals` turns the first signal into a request to stop (an event the run checks
between frames, and an optional callback), so the run ends at a frame boundary and closes its
files as at a normal end: no frame half written, no buffered row lost. The run then raises
:class:`StoppedBySignalError`, whose exit code is the shell's for a death by that signal (128 + its
number: 130 for Ctrl-C, 143 for SIGTERM). A second signal either forces the stop at once
(KeyboardInterrupt; for a run blocked on its input) or is only reported (for a station that is
saving a session).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from lapsight.errors import LapsightError

#: The signals that ask a run to stop (SIGHUP: the terminal was closed).
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class StoppedBySignalError(LapsightError):
    """A run stopped by a signal after saving what it had; ``exit_code`` is 128 + the signal's
    number."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum


def signal_name(signum: int) -> str:
    """``SIGTERM``, or ``Ctrl-C (SIGINT)`` for the interrupt key."""
    name = signal.Signals(signum).name
    return "Ctrl-C (SIGINT)" if signum == signal.SIGINT else name


@dataclass
class StopRequest:
    """Set once a stop signal arrived: ``event`` is set and ``signum`` is its number."""

    event: threading.Event = field(default_factory=threading.Event)
    signum: int | None = None

    @property
    def name(self) -> str:
        return "" if self.signum is None else signal_name(self.signum)


@contextlib.contextmanager
def stop_on_signals(
    on_stop: Callable[[int], None] | None = None,
    on_repeat: Callable[[int], None] | None = None,
    *,
    force_on_repeat: bool = True,
) -> Iterator[StopRequest]:
    """Within the block, the first stop signal sets the request (and calls ``on_stop``); a
    later one calls ``on_repeat`` and, with ``force_on_repeat``, raises KeyboardInterrupt.
    The previous handlers come back at the end. Outside the main thread (where Python cannot
    take signals) the request is never set."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum: int, frame: object) -> None:
        if not request.event.is_set():
            request.signum = signum
            request.event.set()
            if on_stop is not None:
                on_stop(signum)
            return
        if on_repeat is not None:
            on_repeat(signum)
        if force_on_repeat:
            raise KeyboardInterrupt

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield request
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


__all__ = ["STOP_SIGNALS", "StopRequest", "StoppedBySignalError", "signal_name", "stop_on_signals"]
