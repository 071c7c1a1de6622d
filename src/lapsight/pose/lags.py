"""How late the 3D comes out, in one place: the offline smoothing, and the live station's window
smoother (its lag, its longest lag and its window). Plain numbers, so that the command line can
show them as its defaults without importing the estimators."""

from __future__ import annotations

#: Offline runs smooth the model estimator's tips over this many seconds of later frames.
DEFAULT_SMOOTH_S = 0.5
#: The live station's window smoother: its lag (frames; 120 ms at 25 fps) and window (frames:
#: a second at 25 fps), :class:`~lapsight.live.station.StationConfig`'s defaults.
LIVE_LAG_FRAMES = 3
LIVE_WINDOW_FRAMES = 25
#: The longest lag of the live 3D readout (frames; issue 12's limit).
MAX_LAG_FRAMES = 3
