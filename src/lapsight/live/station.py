"""The live training station: capture -> 2D tracking -> 3D tips -> online feedback -> recording,
with a thread-safe snapshot of everything for the dashboard (:mod:`lapsight.live.web`).

One processing thread takes the frames of a :class:`~lapsight.sources.live.LiveSource` in turn
(those that arrive while it works wait at most the source's ``queue_s``, 0.05 s: a stall of a
few frames loses none, and a station further behind goes on from the newest, the older ones
dropped and counted: the trainee sees the present), tracks each, estimates the tips with the
causal model estimator, runs the online assessor on them (an event comes in the frame its
condition first holds), and smooths the tips over a sliding window
(:class:`~lapsight.pose.smoother.WindowSmoother`): the 3D readout, the map's trails and the live
trajectory are each frame's tip ``lag_frames`` (3: 120 ms at 25 fps) after it arrived, judged
by the second before it and the frames after. While a session is recorded it writes the
trajectory and the events as they come (flushed at least once a second: docs/formats.md). The
dashboard reads :meth:`Station.snapshot` and :meth:`Station.view_jpeg` (the view is drawn
there, when asked for, never in the processing loop), and waits for the next frame with
:meth:`Station.wait_update`.

The feedback banners speak whether or not a session is recorded; the running metrics run only
while one is (a session starts them anew; the last session's stay as they were at its stop),
and a stopped session is "saving" in the snapshot until it is assessed and stored
(docs/feedback.md, "On the live dashboard").
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lapsight.assessment.online import FeedbackEvent, OnlineAssessor
from lapsight.assessment.tasks import TASKS
from lapsight.detection.color import BandColor
from lapsight.errors import LapsightError, OutputError
from lapsight.formats import TrajectoryWriter
from lapsight.live.clock import ClockStep, SenderClock
from lapsight.live.manifest import (
    FINISHED,
    Unfinished,
    find_unfinished,
    new_manifest,
    now_utc,
    stored_session_id,
    trim_partial_line,
    write_manifest,
)
from lapsight.live.replay import SID, file_in
from lapsight.pose.estimators import ModelEstimator, PaperEstimator, TipEstimate
from lapsight.pose.lags import MAX_LAG_FRAMES
from lapsight.pose.smoother import LIVE_LAG_FRAMES, WindowSmoother
from lapsight.processing import FrameProcessor
from lapsight.rig import Rig, save_rig
from lapsight.sinks.outputs import SpaceLimits, check_output_folder, free_mb
from lapsight.sinks.overlay import draw
from lapsight.sinks.session_video import JPEG_QUALITY, VIDEO_NAME, SessionVideoWriter
from lapsight.sources.live import LiveFrame, LiveSource
from lapsight.sources.protocol import decode_jpeg
from lapsight.tracking.log import ObservationLog
from lapsight.tracking.tracker import DETECTED, LOST, MarkerTracker

#: How many recent frames the rates and latencies are computed over.
WINDOW = 100
#: The task profiles the dashboard offers (name, title), in the documented order.
_TASK_CHOICES = [{"name": p.name, "title": p.title} for p in TASKS.values()]


class StationError(LapsightError):
    """A station request that cannot be done now (e.g. stopping a session that is not running)."""

    exit_code = 1


VIEW_WIDTH = 960
"""The dashboard video's width, px (the frame is scaled down to it)."""
VIEW_QUALITY = 70
"""The dashboard video's JPEG quality."""
TRAIL_S = 4.0
"""How much of each tip's path the map shows, s."""
ESTIMATE_FRAMES = (10, 60)
"""The recorded frames the session video's size estimate is measured over (the first ten,
the pipeline's warm-up, left out): their JPEG bytes and their rate."""
VIDEO_CHECK_S = 2.0
"""How often, while a session is recorded, the station reads the sessions disk's free space:
its video stops (the session goes on) once less than ``cfg.space.warn_mb`` is free, s."""
CLOCK_STEP_S = 2.0
"""How far the sender's capture stamps may stray from the local clock before the station takes
them as a step of the sender's clock and uses its own there
(:class:`~lapsight.live.clock.SenderClock`), s."""


_REDUCED = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


@dataclass(frozen=True, slots=True)
class _ViewSource:
    """What the dashboard's view of a processed frame is drawn from: the state's ``version``
    after the frame, its ``index`` and time ``t`` (s), the frame decoded whole (``image``) or,
    decoded in part, its ``jpeg``, and its ``observations`` and ``tips``."""

    version: int
    index: int
    t: float
    image: np.ndarray | None
    jpeg: bytes | None
    observations: tuple
    tips: tuple


@dataclass(frozen=True, slots=True)
class StationConfig:
    """``sessions_dir``: where each recorded session gets its folder; ``db_path``: the sessions
    database (None: the default, :mod:`lapsight.assessment.sessions`); ``task``: the default
    task profile; ``space``: the free space under which the station warns, and refuses to start
    a session (:mod:`lapsight.sinks.outputs`); ``fsync``: every flush of a session's rows (once
    a second) also goes to the disk; ``lag_frames``: how many frames the 3D readout, the
    trails and the live trajectory wait for the frames after each one (0: the causal filter's
    tips, as the events use; at most 3); ``keep_video``: each session's video is kept in its
    folder (``video.mkv``, :mod:`lapsight.sinks.session_video`) for the dashboard's replay;
    ``station``: this station's id in a shared sessions store (None: the rig's ``station``,
    else the host name and the source, :func:`~lapsight.assessment.sessions.default_station`);
    ``decode``: "roi", a stream's JPEGs decoded only where the tracker looks (the dashboard's
    view decodes its own, at a reduced scale, when it is asked for: :meth:`Station.view_jpeg`),
    or "full" (:meth:`LiveSource.use_decode`)."""

    sessions_dir: Path
    db_path: Path | str | None = None
    task: str = "free"
    estimator: str = "model"
    space: SpaceLimits = field(default_factory=SpaceLimits.from_env)
    fsync: bool = False
    lag_frames: int = LIVE_LAG_FRAMES
    keep_video: bool = True
    station: str | None = None
    decode: str = "roi"

    def __post_init__(self) -> None:
        if not 0 <= self.lag_frames <= MAX_LAG_FRAMES:
            raise ValueError(f"lag_frames must be 0 to {MAX_LAG_FRAMES}, got {self.lag_frames}")


@dataclass
class _Recording:
    sid: str
    folder: Path
    trainee: str
    role: str
    task: str
    started_s: float
    traj: TrajectoryWriter
    events_file: Any
    events_csv: Any
    manifest: dict[str, Any]
    gaps_base: int = 0
    frames: int = 0
    #: the gaps' times in the session, s, by (gap number, "start" / "end"): reckoned once each
    gap_times: dict = field(default_factory=dict)
    #: every recorded frame's (index, time in the session, observations), compactly: the
    #: stored trajectory is solved again from them offline when the session stops.
    kept: ObservationLog = field(default_factory=lambda: ObservationLog(()))
    #: the number of the last frame whose row the live trajectory has (its tip final): a frame
    #: recorded as the session stops, before it reached the window smoother, has none
    last_row: int = -1
    #: rows may still be written: False once a stop closes its files or a write failed (a
    #: frame's rows in flight when the session stops are still written, before the last ones)
    writable: bool = True
    #: the session's video (None: not kept), closed at the stop; what stopped it early (no
    #: frame is handed to it then)
    video: SessionVideoWriter | None = None
    video_stop: str | None = None
    #: when the free space was last read (monotonic s), and the video's size as last read
    video_checked: float = 0.0
    video_bytes: tuple[float, int] = (0.0, 0)


@dataclass
class SessionSummary:
    """A finished session: its id and folder, the files written, the report (None if it could
    not be made, then ``problem`` says why), the database id (None if not saved) and the
    verdict of its skill score (:data:`VERDICTS`; None if it was not assessed)."""

    sid: str
    folder: Path
    trainee: str
    task: str
    frames: int
    duration_s: float
    trajectory: Path
    events: Path
    report: Path | None = None
    db_id: int | None = None
    problems: list[str] = field(default_factory=list)
    verdict: str | None = None


AT_EXPERT_LEVEL, NOT_YET, NO_REFERENCE = "at expert level", "not yet", "no reference"
PROVISIONAL_AT, PROVISIONAL_NOT = "provisionally at the level", "provisionally not yet"
VERDICTS = (AT_EXPERT_LEVEL, NOT_YET, PROVISIONAL_AT, PROVISIONAL_NOT, NO_REFERENCE)
"""A session's verdict as the dashboard shows it: its composite skill score at or above the
expert threshold, below it; without local experts, the provisional verdict of the task's
published target (the FLS time: :mod:`lapsight.assessment.coaching`), as the report's headline
says it; or no verdict (no reference for the task, or too few expert sessions in it: the reason
goes with it)."""


def verdict_of(skill: Any, coaching: Any = None) -> tuple[str, str]:
    """``(verdict, reason)`` of a :class:`~lapsight.assessment.skill.SkillScore` (None: no
    local reference) and, where it gives none, of the session's
    :class:`~lapsight.assessment.coaching.Coaching` (its provisional verdict); the reason is
    empty unless the verdict is withheld or provisional."""
    at = None if skill is None else skill.at_expert_level
    if at is not None:
        return (AT_EXPERT_LEVEL if at else NOT_YET), ""
    if coaching is not None and coaching.provisional and coaching.at_expert_level is not None:
        return (PROVISIONAL_AT if coaching.at_expert_level else PROVISIONAL_NOT), str(
            coaching.headline
        )
    if skill is None:
        return NO_REFERENCE, "no expert reference for this task yet"
    return NO_REFERENCE, str(skill.reason or "the verdict is withheld")


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")
    return s[:40] or "anonymous"


def _source_name(spec: str) -> str:
    """A source as a station id names it: a camera as given, a URL without its user part
    (an RTSP camera's password never goes into a shared store), a file by its name only (nor
    a folder of this computer)."""
    if spec.isdigit() or spec.startswith("/dev/"):
        return spec
    if "://" in spec:
        scheme, rest = spec.split("://", 1)
        if scheme.lower() == "file":
            return Path(rest).name or spec
        host = rest.split("/", 1)[0].rsplit("@", 1)[-1]
        path = rest.split("/", 1)[1].split("?", 1)[0] if "/" in rest else ""
        return f"{scheme}://{host}" + (f"/{path}" if path else "")
    return Path(spec).name or spec


def station_id(source: str, rig: Rig, name: str | None = None) -> str:
    """The id a station on ``source`` with ``rig`` stores its sessions under: ``name`` (``live
    --station``), else the rig's ``station`` key, else the host name and the source
    (:func:`~lapsight.assessment.sessions.default_station`)."""
    from lapsight.assessment.sessions import default_station

    return name or rig.station or default_station(_source_name(source))


def tab_state(station: str | None, source: str, frames: int) -> str:
    """A box's state in a word, as its dashboard tab shows it, from the station's state (the
    snapshot's ``state``), its source's (:class:`~lapsight.sources.live.LiveStats`) and the
    frames processed: ``live``; ``reconnecting`` (its camera or stream went away); ``no camera``
    (none has given a frame yet, or it ended before one); else the station's own (``starting``,
    ``error``, ``stopped``)."""
    if station == "live" and source == "live":
        return "live"
    if source == "reconnecting" or station == "reconnecting":
        return "reconnecting"
    if frames == 0 and source in ("connecting", "ended", "failed", "closed"):
        return "no camera"
    return station or "starting"


class Station:
    """Runs the pipeline on ``source`` with ``rig`` in a thread; see the module docstring."""

    def __init__(self, source: LiveSource, rig: Rig, cfg: StationConfig) -> None:
        self.source = source
        self.rig = rig
        # A stream's frames of another size are then refused before they are decoded.
        source.expected_size = (rig.camera.width, rig.camera.height)
        self.cfg = cfg
        #: The id under which this station's sessions are stored (StationConfig.station).
        self.station_id = station_id(source.spec, rig, cfg.station)
        self._lock = threading.Lock()
        self.messages: deque[str] = deque(maxlen=200)  # the page shows the last few
        # No frame decoded whole for the view on the capture thread: the view decodes its own
        # when the dashboard asks for it (view_jpeg), off the processing loop.
        source.use_decode(cfg.decode, note=self._say, whole_fps=0.0)
        source.start()  # a source made with start=False reads from here on, decoded as set
        # An unwritable sessions folder stops the station at its start; too little space only
        # warns here (a session is refused until there is room).
        low = check_output_folder(cfg.sessions_dir, cfg.space, what="sessions", refuse=False)
        if low:
            self._say(low)
        #: Sessions of earlier runs that are not in the database (``lapsight live --recover``).
        self.unfinished: list[Unfinished] = find_unfinished(cfg.sessions_dir)
        if self.unfinished:
            self._say(
                f"{len(self.unfinished)} unfinished session(s) from earlier runs are not in the "
                "database; restart the station with --recover to assess and store them"
            )
        # Held while a recording's files are written or closed (the processing thread writes,
        # a web request or a saver thread closes).
        self._rec_lock = threading.Lock()
        self._savers: list[threading.Thread] = []
        # Sessions stopped and being assessed and saved, by id (the page says "saving").
        self._saving: dict[str, dict[str, Any]] = {}
        # The running metrics of the last session as they stood when it stopped.
        self._last_running: dict[str, Any] | None = None
        self._alert: str | None = None
        self.clock = SenderClock(CLOCK_STEP_S)
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._version = 0
        self._state: dict[str, Any] = {"state": "starting", "message": "waiting for frames"}
        self._raw: np.ndarray | None = None
        self._raw_jpeg: bytes | None = None
        # What the dashboard's view is drawn from (the newest processed frame), and the view
        # drawn last, as JPEG with the version it is of.
        self._view_src: _ViewSource | None = None
        self._view_jpeg: tuple[int, bytes] | None = None
        self._view_lock = threading.Lock()  # one drawing at a time (several dashboards)
        self._latency_ms: deque[float] = deque(maxlen=WINDOW)
        self._readout_ms: deque[float] = deque(maxlen=WINDOW)
        self._proc_ms: deque[float] = deque(maxlen=WINDOW)
        self._times: deque[float] = deque(maxlen=WINDOW)
        self._trails: dict[str, deque] = {}
        self._banners: dict[tuple, FeedbackEvent] = {}
        self._recent: deque[FeedbackEvent] = deque(maxlen=20)
        self._recording: _Recording | None = None
        self.finished: list[SessionSummary] = []
        self.frames = 0
        # Benchmarks set this to a list to keep every frame's (latency ms, had an event).
        self.latency_log: list[tuple[float, bool]] | None = None
        # ... and this to keep every 3D readout's latency (capture to the lagged tip, ms).
        self.readout_log: list[float] | None = None
        # ... and this to keep every frame's (sender's index, {instrument: 2D status}).
        self.status_log: list[tuple[int, dict[str, str]]] | None = None
        self.processor: FrameProcessor | None = None
        self.tracker: MarkerTracker | None = None
        self.estimator: ModelEstimator | PaperEstimator | None = None
        self.smoother: WindowSmoother | None = None
        self._smooth_lock = threading.Lock()  # the processing thread's push, a stop's pending
        # The last 3D readout: per instrument the lagged tip, and the frame it is of.
        self._readout: dict[str, TipEstimate] = {}
        self._readout_frame: int | None = None
        self.assessor = OnlineAssessor(rig, cfg.task)
        # The session video's size estimate (ESTIMATE_FRAMES): the JPEG bytes of the frames
        # (a source that gives images: one frame encoded at the set-up) and their rate.
        self._jpeg_bytes_guess: int | None = None
        self._est_frames = 0
        self._est_bytes = 0
        self._est_t0 = 0.0
        #: the session video's estimated size, MB (10^6 bytes) a minute; None until measured
        self.video_mb_per_minute: float | None = None
        #: Where one-off notices also go (the terminal of ``lapsight live``): the estimate.
        self.announce: Callable[[str], None] | None = None
        self._thread = threading.Thread(target=self._run, name="lapsight-station", daemon=True)

    # -- life -------------------------------------------------------------------------------
    def start(self) -> Station:
        self._thread.start()
        return self

    def stop(self) -> SessionSummary | None:
        """Stop processing; a session being recorded is closed and saved first."""
        summary = None
        if self._recording is not None:
            with contextlib.suppress(StationError):  # stopped meanwhile by a request
                summary = self.stop_session()
        self._stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join(timeout=5.0)
        self.source.close()
        for saver in list(self._savers):  # a recording stopped by a write error is saving
            saver.join()
        return summary

    def _say(self, msg: str) -> None:
        with self._lock:
            self.messages.append(f"{time.strftime('%H:%M:%S')} {msg}")

    def prepare(self, image: np.ndarray) -> Station:
        """Set the pipeline up on ``image`` (a frame like the source's) before :meth:`start`,
        so the first live frame does not wait for it (the kernels' loading, the pad's pose)."""
        self._setup_image(image)
        return self

    def _setup(self, frame: LiveFrame) -> None:
        assert frame.image is not None  # _run skips the frames that could not be decoded
        self._setup_image(frame.region.full() if frame.region is not None else frame.image)

    def _setup_image(self, image: np.ndarray) -> None:
        """Tracker and estimator, once the first frame shows the image size (and the pad)."""
        rig = self.rig
        h, w = image.shape[:2]
        self._check_size(w, h)
        self.processor = FrameProcessor.from_rig(rig, image, self.cfg.estimator)
        if self.processor.pad_pose is not None:
            self._say(f"camera pose from the pad: {self.processor.pad_pose}")
            self.rig = self.processor.rig
        for msg in self.processor.warnings:
            self._say(f"warning: {msg}")
        self.tracker = self.processor.tracker
        self.estimator = self.processor.estimator
        self.smoother = (
            WindowSmoother(self.estimator, self.cfg.lag_frames)
            if isinstance(self.estimator, ModelEstimator) and self.cfg.lag_frames > 0
            else None
        )
        self.assessor = OnlineAssessor(rig, self.cfg.task)
        self._trails = {i.name: deque() for i in rig.instruments}
        if self.cfg.keep_video:  # once: a camera's frames are encoded as the video's are
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            self._jpeg_bytes_guess = int(buf.size) if ok else None
        # What the first frames' searches read (the workspace), decoded ahead on the capture
        # thread like every later frame's windows, not on demand here: with several boxes
        # starting at once, the first frames were the ones lost.
        self.source.hint(self.processor.regions_ahead(0.0, self.source.fps or 25.0, 1))

    def _estimate_video(self, frame: LiveFrame) -> None:
        """Measure the session video's size a minute over the frames ESTIMATE_FRAMES (the
        stream's JPEG bytes as they come, or the set-up frame's) and say it once."""
        first, last = ESTIMATE_FRAMES
        self._est_frames += 1
        n = self._est_frames
        if n == first:
            self._est_t0 = time.monotonic()
            return
        size = len(frame.jpeg) if frame.jpeg is not None else self._jpeg_bytes_guess
        if n < first or size is None:
            return
        self._est_bytes += size
        if n < last:
            return
        fps = (last - first) / max(time.monotonic() - self._est_t0, 1e-6)
        per_frame = self._est_bytes / (last - first)
        mb = per_frame * fps * 60.0 / 1e6
        self.video_mb_per_minute = mb
        try:
            fit = f"; {free_mb(self.cfg.sessions_dir) / mb:.0f} minutes of it fit on the disk"
        except (OSError, ZeroDivisionError):
            fit = ""
        notice = (
            f"session video: about {mb:.1f} MB a minute of recording ({per_frame / 1e3:.0f} kB "
            f"a frame at {fps:.1f} fps{fit}); --no-session-video turns it off"
        )
        self._say(notice)
        if self.announce is not None:
            with contextlib.suppress(Exception):  # the terminal must not stop the loop
                self.announce(notice)

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self.source.latest(timeout=0.5)
            if frame is None:
                stats = self.source.stats()
                self._idle_recording(stats)
                with self._cond:
                    self._state["source"] = stats.state
                    self._state["message"] = stats.last_error or "waiting for frames"
                    if stats.state == "reconnecting":
                        self._state["state"] = "reconnecting"
                        self._state["message"] = (
                            f"the camera is gone ({stats.last_error or 'no frames'}); reconnecting"
                        )
                    self._version += 1
                    self._cond.notify_all()
                if self.source.ended:
                    self._say("the source ended")
                    break
                continue
            if frame.image is None and frame.width and frame.height:
                try:  # refused by the source for its header's size: said as of a decoded frame
                    first = self.tracker is None
                    self._check_size(frame.width, frame.height, None if first else frame.index)
                except StationError as exc:
                    self._error(str(exc))
                    continue
            if frame.image is None:
                error = frame.error or "cannot be decoded"
                prefix = (
                    "" if error.startswith(f"frame {frame.index}") else f"frame {frame.index}: "
                )
                self._say(f"{prefix}{error}; skipped")
                continue
            t0 = time.perf_counter()
            try:
                if self.tracker is None:
                    self._setup(frame)
                else:
                    self._check_size(frame.image.shape[1], frame.image.shape[0], frame.index)
                # When the frame arrived, on the monotonic clock (its receipt is wall-clock).
                arrived = time.monotonic() - max(0.0, time.time() - frame.received_time_s)
                t, step = self.clock(frame.capture_time_s, frame.index, arrived)
                if step is not None:
                    self._clock_step(step)
                self._process(frame, t, t0)
            except LapsightError as exc:
                self._error(str(exc))
            except Exception as exc:  # the station must outlive any one frame
                self._error(
                    f"frame {frame.index} could not be processed ({type(exc).__name__}: {exc}); "
                    "skipped, the station goes on"
                )
        with self._cond:
            self._state["state"] = "stopped"
            self._version += 1
            self._cond.notify_all()

    def _error(self, msg: str) -> None:
        """Say ``msg`` in the terminal list and on the page; the loop goes on (the station is
        in error only until a frame has been processed: a bad frame later is just skipped)."""
        self._say(msg)
        with self._cond:
            self._state["message"] = msg
            if self.frames == 0:
                self._state["state"] = "error"
            self._version += 1
            self._cond.notify_all()

    def _check_size(self, w: int, h: int, index: int | None = None) -> None:
        """StationError unless ``w`` x ``h`` px is the rig camera's size: the source's (``index``
        None, before the pipeline is set up) or frame ``index``'s (a frame later)."""
        cam = self.rig.camera
        if (w, h) == (cam.width, cam.height):
            return
        if index is None:
            raise StationError(
                f"the source sends {w}x{h} frames but the rig's camera is "
                f"{cam.width}x{cam.height}; give the rig that matches the camera"
            )
        raise StationError(
            f"frame {index} is {w}x{h} but the rig's camera is {cam.width}x{cam.height}; "
            "skipped (did the camera change its resolution? give the rig that matches it)"
        )

    def _process(self, frame: LiveFrame, t: float, t0: float) -> None:
        # _run sets the pipeline up first and skips the frames that could not be decoded.
        assert self.processor is not None and frame.image is not None
        region = frame.region  # decoded in part (the source's "roi" decoding), or None: whole
        result = self.processor.step(frame.image, t, region.need if region is not None else None)
        obs, tips = result.observations, result.tips
        if region is not None:
            fps = self.source.fps or 25.0
            self.source.hint(self.processor.regions_ahead(t, fps, 1))
        # The observations carry the crossing flags and tell a band hidden by the other
        # instrument from one out of view.
        events = self.assessor.update(t, tips, observations=obs)
        rec = self._recording
        row = self._record(rec, t, obs, events, frame) if rec is not None else None
        if self.video_mb_per_minute is None and self.cfg.keep_video:
            self._estimate_video(frame)
        # The 3D readout: this frame's tips, or, smoothed, those of the frame lag_frames back.
        payload = (row, t, obs, frame.capture_time_s, frame.index)
        # The rows the window lets go are written under the same lock as it let them go: a stop
        # (:meth:`_finish`) then writes the rows it still holds after them, none in between lost.
        with self._smooth_lock:
            if self.smoother is not None:
                ready = self.smoother.push(payload, tips)
            else:
                ready = [(payload, tips)]
            for (row_k, _t, obs_k, _c, _i), tips_k in ready:
                if row_k is not None:
                    self._write_row(row_k, obs_k, tips_k)
        # (time, capture time, frame index, tips) of each frame the readout shows now
        readout = [(p[1], p[3], p[4], tips_k) for p, tips_k in ready]
        stats = self.source.stats()
        if rec is not None:
            self._note_gaps(rec, stats)
        done = time.time()
        proc_ms = (time.perf_counter() - t0) * 1e3
        with self._cond:
            self.frames += 1
            # The newest frame, for a colour calibration: whole, or, decoded in part, its JPEG
            # (decoded whole when a calibration asks for it).
            self._raw = frame.image if region is None else None
            self._raw_jpeg = frame.jpeg if region is not None else None
            self._latency_ms.append((done - frame.capture_time_s) * 1e3)
            if self.latency_log is not None:
                self.latency_log.append(((done - frame.capture_time_s) * 1e3, bool(events)))
            for t_k, capture_k, index_k, tips_k in readout:
                self._readout_frame = index_k
                self._readout_ms.append((done - capture_k) * 1e3)
                if self.readout_log is not None:
                    self.readout_log.append((done - capture_k) * 1e3)
                for tip in tips_k:
                    self._readout[tip.instrument] = tip
                    trail = self._trails[tip.instrument]
                    if tip.status != LOST:
                        trail.append((t_k, *(round(float(v), 2) for v in tip.tip_mm)))
                    while trail and trail[0][0] < t_k - TRAIL_S:
                        trail.popleft()
            if self.status_log is not None:
                self.status_log.append((frame.index, {o.instrument: o.status for o in obs}))
            self._proc_ms.append(proc_ms)
            self._times.append(done)
            for ev in events:
                key = (ev.kind, ev.instrument)
                if ev.state == "start":
                    self._banners[key] = ev
                else:
                    self._banners.pop(key, None)
                self._recent.append(ev)
            tips_state = {}
            for ob, now in zip(obs, tips, strict=True):
                tip = self._readout.get(ob.instrument, now)
                trail = self._trails[ob.instrument]
                tips_state[ob.instrument] = {
                    "status_2d": ob.status,
                    "status": tip.status,
                    "tip_mm": _finite(tip.tip_mm),
                    "sd_mm": _finite(tip.sd_mm),
                    "centroid_px": _finite(ob.centroid_px),
                    "crossing": ob.crossing,
                    "trail": [p[1:] for p in trail],
                }
            self._state = {
                "state": "live",
                "message": "",
                "frame": frame.index,
                # The frame whose tips the 3D readout shows (lag_frames processed frames back).
                "readout_frame": self._readout_frame,
                "t_s": round(t, 3),
                "tips": tips_state,
                "events": [_event(e) for e in events],
                "banners": [_event(e) for e in self._banners.values()],
                "recent": [_event(e) for e in self._recent],
                # The running metrics run only while a session is recorded.
                "running": _finite_tree(self.assessor.running()) if rec is not None else None,
                "recording": self._recording_state(),
                "source": stats.state,
            }
            self._version += 1
            # The dashboard's view is drawn from this when it is asked for (view_jpeg), never
            # here: a frame decoded in part keeps its JPEG, a whole one its image.
            self._view_src = _ViewSource(
                self._version,
                frame.index,
                t,
                frame.image if region is None else None,
                frame.jpeg if region is not None else None,
                tuple(obs),
                tuple(tips),
            )
            self._cond.notify_all()

    # -- the dashboard's side -------------------------------------------------------------
    def wait_update(self, version: int, timeout: float = 1.0) -> int:
        """Block until the state is newer than ``version`` (or ``timeout``); the new version."""
        with self._cond:
            if self._version <= version:
                self._cond.wait(timeout)
            return self._version

    def snapshot(self) -> dict[str, Any]:
        """The dashboard's state, JSON-ready."""
        with self._lock:
            s = dict(self._state)
            stats = self.source.stats()
            now = time.time()
            times = [x for x in self._times if x > now - 2.0]
            s.update(
                version=self._version,
                fps=round((len(times) - 1) / (times[-1] - times[0]), 1) if len(times) > 2 else 0,
                latency_ms=_percentiles(self._latency_ms),
                readout_latency_ms=_percentiles(self._readout_ms),
                lag_frames=self.cfg.lag_frames,
                processing_ms=_percentiles(self._proc_ms),
                frames=self.frames,
                dropped=stats.dropped,
                received=stats.received,
                reconnects=stats.reconnects,
                gaps=len(stats.gaps),
                alert=self._alert,
                # Now, not as of the last frame: a session stopped while no frame comes (the
                # camera gone) must not look recorded, nor its metrics run.
                recording=self._recording_state(),
                running=s.get("running") if self._recording is not None else None,
                last_running=self._last_running,
                saving=list(self._saving.values()),
                unfinished=[u.to_dict() for u in self.unfinished],
                messages=list(self.messages)[-20:],
                sessions=[_summary(x) for x in self.finished],
                task=self.assessor.task.name,
                tasks=_TASK_CHOICES,
                station=self.station_id,
                # Whether sessions keep their video, and its estimated size a minute (None
                # until the station has measured it on its first frames).
                video={
                    "keep": self.cfg.keep_video,
                    "mb_per_minute": None
                    if self.video_mb_per_minute is None
                    else round(self.video_mb_per_minute, 1),
                },
                pad_mm=[self.rig.pad.width_mm, self.rig.pad.depth_mm],
                regions={
                    i.name: [list(p) for p in _region(i, self.rig)] for i in self.rig.instruments
                },
            )
            return s

    def view_jpeg(self) -> tuple[int, bytes] | None:
        """The newest processed frame with its tracking drawn on it (the bands, and each tip
        where its 3D position projects), at most :data:`VIEW_WIDTH` px wide, as JPEG, with the
        version of the state it is of; None before the first frame. Drawn here, on the caller's
        thread (the dashboard's), once per frame however many ask, never in the processing
        loop: a stream's JPEG is decoded again at a reduced scale (libjpeg's DCT-domain 1/2,
        1/4 or 1/8, to the size nearest above the view's: 4.2 ms against 5.1 ms whole for a
        1080p frame here, the entropy decoding being the same, and no resize after it)."""
        with self._lock:
            src, cached = self._view_src, self._view_jpeg
        if src is None:
            return None
        if cached is not None and cached[0] == src.version:
            return cached
        with self._view_lock:
            with self._lock:  # drawn meanwhile by another dashboard?
                cached = self._view_jpeg
            if cached is not None and cached[0] == src.version:
                return cached
            got = self._draw_view(src)
            if got is None:
                return cached
            with self._lock:
                self._view_jpeg = got
            return got

    def _draw_view(self, src: _ViewSource) -> tuple[int, bytes] | None:
        cam = self.rig.camera
        k = 1.0
        if src.image is not None:
            image = src.image
        else:
            assert src.jpeg is not None
            # The largest DCT-domain reduction that leaves the frame at least the view's width.
            red = next((r for r in (8, 4, 2) if cam.width // r >= VIEW_WIDTH), 1)
            reduced = cv2.imdecode(np.frombuffer(src.jpeg, np.uint8), _REDUCED[red])
            if reduced is None:
                return None
            image = reduced
            k = image.shape[1] / cam.width
        assert self.processor is not None
        tips_px = self.processor.tip_pixels(src.tips)
        view = draw(image, src.observations, src.index, src.t, src.tips, tips_px, pixel_scale=k)
        scale = VIEW_WIDTH / view.shape[1]
        if scale < 1.0:
            view = cv2.resize(view, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", view, [cv2.IMWRITE_JPEG_QUALITY, VIEW_QUALITY])
        return (src.version, buf.tobytes()) if ok else None

    def status(self) -> dict[str, Any]:
        """What a dashboard's tab of this box says, cheaply (the tabs of every box follow each
        state pushed): ``station`` (its id), ``state`` (:func:`tab_state`) and ``recording``
        (the id of the session being recorded, or None)."""
        source = self.source.stats().state
        with self._lock:
            state = self._state.get("state")
            recording = None if self._recording is None else self._recording.sid
            frames = self.frames
        return {
            "station": self.station_id,
            "state": tab_state(state, source, frames),
            "recording": recording,
        }

    # -- sessions ----------------------------------------------------------------------------
    def _recording_state(self) -> dict[str, Any] | None:
        r = self._recording
        if r is None:
            return None
        return {
            "sid": r.sid,
            "trainee": r.trainee,
            "task": r.task,
            "frames": r.frames,
            # The session video's size so far, MB (None: no video kept).
            "video_mb": None if r.video is None else round(self._video_bytes(r) / 1e6, 1),
            "video_stopped": r.video_stop,
        }

    def _video_bytes(self, rec: _Recording) -> int:
        """The size of ``rec``'s video file so far, bytes: read at most twice a second (the
        state is made at every frame)."""
        now = time.monotonic()
        when, size = rec.video_bytes
        if now - when >= 0.5:
            with contextlib.suppress(OSError):
                size = (rec.folder / VIDEO_NAME).stat().st_size
            rec.video_bytes = (now, size)
        return size

    def _stopped(self, rec: _Recording) -> None:
        """``rec`` has just stopped recording (under ``self._lock``): it is being saved, and
        its running metrics stay as they were."""
        self._saving[rec.sid] = {"sid": rec.sid, "trainee": rec.trainee, "task": rec.task}
        running = self._state.get("running")
        self._last_running = (
            {"sid": rec.sid, "task": rec.task, "running": running} if running else None
        )

    def start_session(self, trainee: str, task: str | None = None, role: str = "trainee") -> str:
        """Start recording a session (the online assessor starts anew); returns its id.

        Refused (StationError) when the sessions folder cannot be written or has less free
        space than ``cfg.space.refuse_mb``; warns in the messages under ``warn_mb``."""
        from lapsight.assessment.tasks import get_task

        trainee = (trainee or "").strip()
        if not trainee:
            raise StationError("give the trainee's name to start a session")
        task_name = get_task(task or self.cfg.task).name
        try:
            low = check_output_folder(self.cfg.sessions_dir, self.cfg.space, what="sessions")
        except OutputError as exc:
            raise StationError(f"cannot record a session: {exc}") from exc
        if low:
            self._say(low)
        with self._lock:
            if self._recording is not None:
                raise StationError(
                    f"session {self._recording.sid} is being recorded; stop it first"
                )
            sid = time.strftime("%Y%m%d-%H%M%S") + "-" + _slug(trainee)
            folder = self.cfg.sessions_dir / sid
            try:
                folder.mkdir(parents=True, exist_ok=False)
            except FileExistsError:
                raise StationError(
                    f"session {sid} exists already; wait a second and start again"
                ) from None
            manifest = new_manifest(
                sid,
                trainee,
                role,
                task_name,
                [i.name for i in self.rig.instruments],
                station=self.station_id,
            )
            video, video_note = self._open_video(folder)
            if self.cfg.keep_video:
                manifest["video"] = {"file": VIDEO_NAME if video is not None else None}
                if video is None:
                    manifest["video"]["error"] = video_note
            try:
                write_manifest(folder, manifest)
                save_rig(self.rig, folder / "rig.toml")
                ev_file = open(folder / "events.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
                ev_csv = csv.writer(ev_file)
                ev_csv.writerow(["t_s", "instrument", "kind", "state", "message"])
                ev_file.flush()
                traj = TrajectoryWriter(
                    folder / "trajectory.csv", corners=True, uncertainty=True, fsync=self.cfg.fsync
                )
            except (OSError, LapsightError) as exc:
                if video is not None:
                    with contextlib.suppress(Exception):
                        video.close()
                raise StationError(f"cannot record a session in {folder}: {exc}") from exc
            self.assessor = OnlineAssessor(self.rig, task_name)
            t_now = float(self._state.get("t_s", 0.0) or 0.0)
            stats = self.source.stats()
            self._alert = None
            self._recording = _Recording(
                sid=sid,
                folder=folder,
                trainee=trainee,
                role=role,
                task=task_name,
                started_s=t_now,
                traj=traj,
                events_file=ev_file,
                events_csv=ev_csv,
                manifest=manifest,
                gaps_base=sum(g.end_s is not None for g in stats.gaps),
                kept=ObservationLog([i.name for i in self.rig.instruments]),
                video=video,
                video_checked=time.monotonic(),
            )
        self._say(f"session {sid} started ({trainee}, {task_name})")
        if video_note is not None:
            self._say(f"session {sid}: {video_note}")
        return sid

    def _open_video(self, folder: Path) -> tuple[SessionVideoWriter | None, str | None]:
        """The session video's writer in ``folder`` (None: not kept) and what to say about it:
        why there is none (too little free space, the file cannot be made), or how little
        room it has. A session is never refused for its video."""
        if not self.cfg.keep_video:
            return None, None
        cam = self.rig.camera
        warn = self.cfg.space.warn_mb
        try:
            free = free_mb(folder)
        except OSError as exc:
            return None, f"no session video: cannot read the free space ({exc})"
        if free < warn:
            return None, (
                f"no session video: only {free:.0f} MB free (under {warn:g} MB), kept for the "
                "session's rows and report"
            )
        try:
            video = SessionVideoWriter(folder / VIDEO_NAME, cam.width, cam.height)
        except OutputError as exc:
            return None, f"no session video: {exc}"
        mb = self.video_mb_per_minute
        if mb and (free - warn) / mb < 30:
            return video, (
                f"the session video has room for about {(free - warn) / mb:.0f} minutes "
                f"({mb:.0f} MB a minute, {free:.0f} MB free); it stops, and the session goes "
                f"on, under {warn:g} MB"
            )
        return video, None

    def _record(
        self, rec: _Recording, t: float, obs, events, frame: LiveFrame
    ) -> tuple[_Recording, int, float] | None:
        """Keep one frame's observations, hand the frame to the session video and write its
        events; a write error stops the recording cleanly (a video error only the video).
        Returns (the recording, the frame's number and time in it) for its trajectory row,
        written when its tip is final (:meth:`_write_row`)."""
        failed = None
        row = None
        said = None
        with self._rec_lock:
            if self._recording is not rec:  # stopped meanwhile
                return None
            ts = t - rec.started_s
            if rec.video is not None and rec.video_stop is None:
                said = self._record_video(rec, ts, frame)
            try:
                rec.kept.append(rec.frames, ts, obs)
                for ev in events:
                    rec.events_csv.writerow(
                        [f"{ev.t_s - rec.started_s:.3f}", ev.instrument or "", ev.kind, ev.state,
                         ev.message]
                    )  # fmt: skip
                if events:
                    rec.events_file.flush()
                    if self.cfg.fsync:
                        os.fsync(rec.events_file.fileno())
                row = (rec, rec.frames, ts)
                rec.frames += 1
            except (OSError, OutputError) as exc:
                failed = exc
        if said is not None:
            self._say(said)
        if failed is not None:
            self._write_failed(rec, failed)
        return row

    def _record_video(self, rec: _Recording, ts: float, frame: LiveFrame) -> str | None:
        """Hand ``frame`` to ``rec``'s video at ``ts`` s (under ``_rec_lock``): its JPEG bytes
        as they came, else its image as the camera gave it (the overlay is drawn on a copy).
        Never waits: the writer drops a frame it has no room for. Every VIDEO_CHECK_S the
        disk's free space is read; under ``cfg.space.warn_mb`` the video stops, and so it does
        when the writer failed: the message to say, once."""
        video = rec.video
        assert video is not None
        video.add(ts, jpeg=frame.jpeg, image=None if frame.jpeg is not None else frame.image)
        if video.error is not None:
            rec.video_stop = video.error
        now = time.monotonic()
        if rec.video_stop is None and now - rec.video_checked >= VIDEO_CHECK_S:
            rec.video_checked = now
            with contextlib.suppress(OSError):
                free = free_mb(rec.folder)
                if free < self.cfg.space.warn_mb:
                    rec.video_stop = (
                        f"the session video stopped at {ts:.1f} s: only {free:.0f} MB free "
                        f"(under {self.cfg.space.warn_mb:g} MB), kept for the session's rows"
                    )
        if rec.video_stop is None:
            return None
        return f"session {rec.sid}: {rec.video_stop}; the session goes on without it"

    def _pending(self, rec: _Recording) -> list[tuple]:
        """``rec``'s frames the smoother still holds, with their tips as the window has them
        (the caller holds ``_smooth_lock``)."""
        if self.smoother is None:
            return []
        waiting = self.smoother.pending()
        return [w for w in waiting if w[0][0] is not None and w[0][0][0] is rec]

    def _write_row(self, row: tuple[_Recording, int, float], obs, tips) -> None:
        """A recorded frame's trajectory row, with its final (lagged) tips; nothing if its
        recording has stopped meanwhile (:meth:`_finish` writes a stopped recording's last
        rows from the window as it stands; the stored trajectory is solved again offline from
        every kept frame either way)."""
        rec, index, ts = row
        failed = None
        with self._rec_lock:
            if not rec.writable:
                return
            try:
                rec.traj.write_frame(index, ts, obs, tips)
                rec.last_row = index
            except (OSError, OutputError) as exc:
                failed = exc
        if failed is not None:
            self._write_failed(rec, failed)

    def _idle_recording(self, stats) -> None:
        """No frame came: hand the buffered rows to the OS anyway (the once-a-second promise
        holds while the camera is away) and note the gap."""
        rec = self._recording
        if rec is None:
            return
        failed = None
        with self._rec_lock:
            if self._recording is not rec:
                return
            try:
                rec.traj.flush()
            except OutputError as exc:
                failed = exc
        if failed is not None:
            self._write_failed(rec, failed)
            return
        self._note_gaps(rec, stats)

    def _clock_step(self, step: ClockStep) -> None:
        """The sender's clock stepped: say so, and keep it in the recording's manifest."""
        self._say(step.describe())
        rec = self._recording
        if rec is None:
            return
        with self._rec_lock:
            if self._recording is not rec:
                return
            rec.manifest.setdefault("clock_steps", []).append(
                dict(step.to_dict(), t_s=round(step.t_s - rec.started_s, 3))
            )
            try:
                write_manifest(rec.folder, rec.manifest)
            except OSError as exc:
                self._say(f"session {rec.sid}: cannot update session.json ({exc})")

    def _note_gaps(self, rec: _Recording, stats) -> None:
        """Keep the session's gaps (the camera gone, then back) in its manifest, in seconds from
        the session start; rewritten only when a gap opens or closes. The gaps' wall-clock times
        are this computer's: they count back from now on the station's clock (never from the
        sender's stamps, whose clock may have stepped)."""
        wall_now, t_now = time.time(), self.clock.now()

        def rel(key: tuple[int, str], wall: float | None) -> float | None:
            if wall is None:
                return None
            if key not in rec.gap_times:
                rec.gap_times[key] = round(max(0.0, t_now - (wall_now - wall) - rec.started_s), 3)
            return rec.gap_times[key]

        gaps = [
            {
                "start_s": rel((k, "start"), g.start_s),
                "end_s": rel((k, "end"), g.end_s),
                "duration_s": None if g.duration_s is None else round(g.duration_s, 3),
                "reason": g.reason,
            }
            for k, g in enumerate(stats.gaps[rec.gaps_base :])
        ]
        if gaps == rec.manifest["gaps"]:
            return
        with self._rec_lock:
            if self._recording is not rec:
                return
            rec.manifest["gaps"] = gaps
            try:
                write_manifest(rec.folder, rec.manifest)
            except OSError as exc:
                self._say(f"session {rec.sid}: cannot update session.json ({exc})")
                return
        last = gaps[-1]
        if last["end_s"] is None:
            self._say(f"session {rec.sid}: the camera is gone at {last['start_s']} s; reconnecting")
        else:
            self._say(f"session {rec.sid}: the camera is back after {last['duration_s']} s")

    def _write_failed(self, rec: _Recording, exc: Exception) -> None:
        """A write failed (a full disk, a removed drive): stop recording, keep what was written
        and save the session in a thread of its own (the processing goes on)."""
        rec.writable = False
        with self._lock:
            if self._recording is not rec:
                return
            self._recording = None
            self._stopped(rec)
            duration = float(self._state.get("t_s", 0.0) or 0.0) - rec.started_s
            self._alert = (
                f"recording stopped: {exc}; the {rec.frames} frames written before are kept in "
                f"{rec.folder}"
            )
        self._say(self._alert)
        saver = threading.Thread(
            target=self._save,
            args=(rec, duration, [f"recording stopped by a write error: {exc}"], True),
            name="lapsight-saver",
        )
        self._savers.append(saver)
        saver.start()

    def stop_session(self) -> SessionSummary:
        """Stop recording: close the files, assess the session, write its report and save it in
        the database. A failure to assess or save is reported in the summary (and the manifest,
        so the next start offers to store it); the session's files are kept whatever happens."""
        with self._lock:
            rec = self._recording
            if rec is None:
                raise StationError("no session is being recorded")
            self._recording = None
            self._stopped(rec)
            duration = float(self._state.get("t_s", 0.0) or 0.0) - rec.started_s
        return self._save(rec, duration, [], False)

    def _save(
        self, rec: _Recording, duration: float, problems: list[str], write_failed: bool
    ) -> SessionSummary:
        """:meth:`_finish` ``rec``; it is "saving" in the snapshot until then, whatever
        happens."""
        try:
            return self._finish(rec, duration, problems, write_failed)
        finally:
            with self._lock:
                self._saving.pop(rec.sid, None)

    def _finish(
        self, rec: _Recording, duration: float, problems: list[str], write_failed: bool
    ) -> SessionSummary:
        """Close ``rec``'s files, assess it, save it, and mark its manifest finished."""
        # _smooth_lock first, as the processing thread takes them: the rows it is writing are
        # written before the last ones below.
        with self._smooth_lock, self._rec_lock:
            video, rec.video = rec.video, None  # no frame is handed to it any more
            if not write_failed and rec.writable:
                try:  # the last frames' rows, their tips waiting for frames that will not come
                    for (row, _t, obs, _c, _i), tips in self._pending(rec):
                        rec.traj.write_frame(row[1], row[2], obs, tips)
                        rec.last_row = row[1]
                except (OSError, LapsightError) as exc:
                    write_failed = True
                    problems.append(f"writing the last rows failed: {exc}")
            rec.writable = False
            for close in (rec.traj.close, rec.events_file.close):
                try:
                    close()
                except (OSError, LapsightError) as exc:
                    write_failed = True
                    problems.append(f"closing a file failed: {exc}")
            if write_failed:  # a write cut short leaves a partial last line: whole lines only
                for name in ("trajectory.csv", "events.csv"):
                    with contextlib.suppress(OSError):
                        trim_partial_line(rec.folder / name)
        if video is not None:
            self._close_video(rec, video, problems)
        if not write_failed and rec.kept:
            self._offline_trajectory(rec, problems)
        summary = SessionSummary(
            sid=rec.sid,
            folder=rec.folder,
            trainee=rec.trainee,
            task=rec.task,
            frames=rec.frames,
            duration_s=duration,
            trajectory=rec.folder / "trajectory.csv",
            events=rec.folder / "events.csv",
            problems=problems,
        )
        db_error = None
        if rec.frames >= 2:
            try:
                import json

                from lapsight.scoring import assess_trajectory

                res = assess_trajectory(
                    summary.trajectory,
                    rig=self.rig,
                    rig_path=rec.folder / "rig.toml",
                    task=rec.task,
                    trainee=rec.trainee,
                    role=rec.role,
                    db_path=self.cfg.db_path,
                    out_html=rec.folder / "report.html",
                    station=self.station_id,
                    date=rec.manifest.get("started_utc"),
                )
                summary.report = res.report
                summary.db_id = res.session_id
                summary.verdict = verdict_of(res.skill, res.coaching)[0]
                if res.db_error is not None:
                    db_error = str(res.db_error)
                    summary.problems.append(
                        f"not stored in the database: {res.db_error}; the session is kept in "
                        f"{rec.folder} (restart with --recover to store it)"
                    )
                (rec.folder / "metrics.json").write_text(json.dumps(res.summary, indent=2))
            except Exception as exc:  # the manifest must leave "recording"
                if isinstance(exc, OSError):
                    what = f"{rec.folder}: cannot write the report ({exc.strerror or exc})"
                elif isinstance(exc, LapsightError):
                    what = str(exc)
                else:
                    what = (
                        f"the assessment failed ({_unexpected(exc)}); the session's files are "
                        f"kept in {rec.folder}: `lapsight assess` its trajectory.csv once fixed"
                    )
                summary.problems.append(what)
                # The database save comes before the report: it may have been stored.
                with contextlib.suppress(Exception):
                    summary.db_id = stored_session_id(self.cfg.db_path, summary.trajectory)
        else:
            summary.problems.append("fewer than two frames were recorded: nothing to assess")
        rec.manifest.update(
            state=FINISHED,
            stopped_utc=now_utc(),
            frames=rec.frames,
            duration_s=round(duration, 3),
            db_id=summary.db_id,
            db_error=db_error,
            report=None if summary.report is None else summary.report.name,
            problems=list(summary.problems),
        )
        try:
            with self._rec_lock:
                write_manifest(rec.folder, rec.manifest)
        except OSError as exc:
            summary.problems.append(f"cannot write {rec.folder / 'session.json'} ({exc})")
        with self._lock:
            self.finished.append(summary)
            self._saving.pop(rec.sid, None)
        self._say(
            f"session {rec.sid} stopped: {rec.frames} frames"
            + (f"; {'; '.join(summary.problems)}" if summary.problems else "")
        )
        return summary

    def _close_video(self, rec: _Recording, video: SessionVideoWriter, problems: list[str]) -> None:
        """Close ``rec``'s video and keep what it holds in the manifest's ``video``; whatever
        fails, the rest of the session is saved (its failure is one of the ``problems``)."""
        info: dict[str, Any] = {"file": VIDEO_NAME}
        try:
            info.update(video.close().to_dict())
        except Exception as exc:  # the session's other results come first
            video.error = video.error or f"the session video could not be closed: {exc}"
        if rec.video_stop is not None and rec.video_stop != video.error:
            info["stopped"] = rec.video_stop
        if video.error is not None:
            info["error"] = video.error
            problems.append(video.error)
        rec.manifest["video"] = info

    def _offline_trajectory(self, rec: _Recording, problems: list[str]) -> None:
        """The session's stored trajectory at offline quality: what the station wrote live (its
        3D readout: the causal filter through the window smoother) is kept as
        ``trajectory-live.csv``, and ``trajectory.csv`` is solved again from the recorded
        observations as ``lapsight track`` solves a video (the bands' diameters from the whole
        session, smoothed), the same frames: those the live trajectory has rows for (a frame
        recorded as the session stopped, before the window smoother had it, has none). If that
        fails the live one stays ``trajectory.csv``."""
        from lapsight.pipeline import DEFAULT_SMOOTH_S, resolve_offline, write_bands

        rec.kept.keep_until(rec.last_row)
        if self.cfg.estimator != "model" or len(rec.kept) < 2:
            return
        processor = self.processor
        assert processor is not None  # the recorded frames went through it
        live = rec.folder / "trajectory-live.csv"
        path = rec.folder / "trajectory.csv"
        span = rec.kept[-1][1] - rec.kept[0][1]
        fps = (len(rec.kept) - 1) / span if span > 0 else 25.0
        try:
            os.replace(path, live)
            with TrajectoryWriter(
                path, corners=True, uncertainty=True, fsync=self.cfg.fsync
            ) as traj:
                for (index, ts, obs), tips in resolve_offline(
                    processor, rec.kept, max(1, round(DEFAULT_SMOOTH_S * fps))
                ):
                    traj.write_frame(index, ts, obs, tips)
            est = processor.estimator
            if isinstance(est, ModelEstimator):
                _, warnings = write_bands(path, est.diameters(session=True), self._say)
                problems.extend(warnings)
        except Exception as exc:  # whatever fails, the live trajectory stays
            what = str(exc) if isinstance(exc, OSError | LapsightError) else _unexpected(exc)
            problems.append(f"the offline trajectory failed ({what}); the live one is kept")
            with contextlib.suppress(OSError):
                os.replace(live, path)
        rec.kept.clear()

    def busy_sessions(self) -> set[str]:
        """The ids of the sessions being recorded or saved now (their files are changing)."""
        with self._lock:
            busy = set(self._saving)
            if self._recording is not None:
                busy.add(self._recording.sid)
            return busy

    def session(self, sid: str) -> SessionSummary | None:
        """A finished session of this run by id (ids come from the station, never from paths)."""
        for s in self.finished:
            if s.sid == sid:
                return s
        return None

    def history(self, trainee: str) -> list[dict[str, Any]]:
        """``trainee``'s sessions in the database, oldest first, as the dashboard's history
        table shows them, from every station of a shared store: id, ``date_utc``, task, role,
        ``station`` (which station stored it), ``duration_s``, the ``verdict`` (:data:`VERDICTS`,
        from the task's stored reference, with ``verdict_reason`` when it is withheld),
        ``session``, the session's folder relative to the sessions folder (None when the
        trajectory is not in it), and for a session folder of the sessions folder its
        ``replay_url`` (its trajectory or video is there) and ``report_url`` (its report is
        there), relative URLs of the dashboard, else None. No file paths: they are the
        station's business. Raises the database's LapsightError."""
        from lapsight.assessment import sessions as db
        from lapsight.assessment.coaching import coach
        from lapsight.assessment.skill import load_skill_model

        root = self.cfg.sessions_dir.resolve()
        out = []
        with db.open_db(self.cfg.db_path) as conn:
            models: dict[str, Any] = {}
            for row in db.sessions_of(conn, trainee):
                if row.task not in models:
                    try:
                        models[row.task] = load_skill_model(conn, row.task)[1]
                    except LapsightError:  # a task name lapsight does not know (an import)
                        models[row.task] = None
                model = models[row.task]
                verdict, reason = verdict_of(
                    model.score(row.metrics) if model else None,
                    coach(row.metrics, row.units, task=row.task),
                )
                folder = Path(row.trajectory_path).parent
                try:
                    session = folder.resolve().relative_to(root).as_posix()
                except (ValueError, OSError):
                    session = None
                session = session if session not in (None, ".") else None
                replay_url = report_url = None
                if session is not None and SID.fullmatch(session):
                    folder = root / session
                    if file_in(folder, "trajectory.csv") or file_in(folder, VIDEO_NAME):
                        replay_url = f"/replay/{session}"
                    if file_in(folder, "report.html"):
                        report_url = f"/sessions/{session}/report"
                out.append(
                    {
                        "id": row.id,
                        "date_utc": row.date_utc,
                        "task": row.task,
                        "role": row.role,
                        "station": row.station,
                        "duration_s": None
                        if row.duration_s is None
                        else round(float(row.duration_s), 2),
                        "verdict": verdict,
                        "verdict_reason": reason,
                        "session": session,
                        "replay_url": replay_url,
                        "report_url": report_url,
                    }
                )
        return out

    # -- colour calibration -------------------------------------------------------------------
    def calibrate_color(self, instrument: str, u: float, v: float, save_to: Path | None = None):
        """Set ``instrument``'s band colour from the pixels around the view point (u, v) in
        0..1 of the image: the HSV statistics of a small patch (:mod:`calibration.color`).
        Returns the new (hsv_low, hsv_high)."""
        from lapsight.calibration.color import hsv_stats

        with self._lock:
            raw, jpeg = self._raw, self._raw_jpeg
            tracker = self.tracker
        if raw is None and jpeg is not None:
            raw, _ = decode_jpeg(jpeg)
        if raw is None or tracker is None:
            raise StationError("no frame yet: wait for the video before calibrating")
        names = [i.name for i in self.rig.instruments]
        if instrument not in names:
            raise StationError(f"unknown instrument {instrument!r}; the rig has {names}")
        if not (0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
            raise StationError("the point must be inside the video")
        H, W = raw.shape[:2]
        x, y = round(u * (W - 1)), round(v * (H - 1))
        # The band is the region of the clicked colour connected to the click: pixels whose hue
        # is within 12 steps of the click's and whose saturation is at least half of it (its
        # shading changes V, not hue), the connected component holding the click, in a window
        # about it. A click anywhere on the band measures the band and none of the pad.
        R = max(8, W // 12)
        x0, y0 = max(0, x - R), max(0, y - R)
        win = cv2.cvtColor(
            np.ascontiguousarray(raw[y0 : y + R + 1, x0 : x + R + 1]), cv2.COLOR_BGR2HSV
        )
        seed = win[max(0, y - y0 - 1) : y - y0 + 2, max(0, x - x0 - 1) : x - x0 + 2].reshape(-1, 3)
        h0, s0 = float(np.median(seed[:, 0])), float(np.median(seed[:, 1]))
        dh = np.abs((win[..., 0].astype(np.int16) - h0 + 90) % 180 - 90)
        similar = ((dh <= 12) & (win[..., 1] >= 0.5 * s0) & (win[..., 2] >= 30)).astype(np.uint8)
        _, labels = cv2.connectedComponents(similar, connectivity=4)
        label = labels[y - y0, x - x0]
        picked = win[(labels == label) & (similar > 0)] if label > 0 else win[:0]
        if len(picked) < 20 or s0 < 40:
            raise StationError(
                f"only {len(picked)} pixels of that colour around the click: click the middle "
                "of the band, where it is largest"
            )
        stats = hsv_stats(picked.reshape(-1, 3))
        low, high = stats.low, stats.high
        for tr in tracker.trackers:
            if tr.name == instrument:
                tr.color = BandColor.from_hsv(low, high)
        ins = tuple(
            replace(i, marker=replace(i.marker, hsv_low=low, hsv_high=high, color=None))
            if i.name == instrument
            else i
            for i in self.rig.instruments
        )
        self.rig = replace(self.rig, instruments=ins)
        if save_to is not None:
            save_rig(self.rig, save_to)
        self._say(f"{instrument}: colour set to HSV {low}..{high}")
        return low, high


def _region(ins, rig: Rig):
    from lapsight.rig import default_region

    return ins.region if ins.region is not None else default_region(rig.pad, ins.trocar_mm[0])


def _finite(a) -> list[float | None]:
    return [round(float(x), 3) if math.isfinite(x) else None for x in np.asarray(a).ravel()]


def _finite_tree(d):
    if isinstance(d, dict):
        return {k: _finite_tree(v) for k, v in d.items()}
    if isinstance(d, float):
        return round(d, 3) if math.isfinite(d) else None
    return d


def _percentiles(values) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p99": None}
    a = np.asarray(values)
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2)}


def _unexpected(exc: BaseException) -> str:
    """An exception no stage raises on purpose, named for the message (a MemoryError has no
    text of its own)."""
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _event(e: FeedbackEvent) -> dict[str, Any]:
    return {
        "t_s": round(e.t_s, 3),
        "instrument": e.instrument,
        "kind": e.kind,
        "state": e.state,
        "message": e.message,
    }


def _summary(s: SessionSummary) -> dict[str, Any]:
    return {
        "sid": s.sid,
        "trainee": s.trainee,
        "task": s.task,
        "frames": s.frames,
        "duration_s": round(s.duration_s, 2),
        "report": s.report is not None,
        "report_url": f"/sessions/{s.sid}/report" if s.report is not None else None,
        "replay_url": f"/replay/{s.sid}" if s.frames else None,
        "verdict": s.verdict,
        "db_id": s.db_id,
        "problems": s.problems,
    }


__all__ = [
    "AT_EXPERT_LEVEL",
    "DETECTED",
    "NOT_YET",
    "NO_REFERENCE",
    "VERDICTS",
    "SessionSummary",
    "Station",
    "StationConfig",
    "StationError",
    "verdict_of",
]
