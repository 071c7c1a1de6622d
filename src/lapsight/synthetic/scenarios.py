"""The synthetic sessions: what each instrument tip does over time, deterministic for a seed.

* ``box-edges`` - the seed paper's robot validation: one instrument at a time follows the 12
  edges of a hypothetical box (four boxes: small, thin, large, large and thin), left hand then
  right hand, with robot-like trapezoidal speed profiles; the other instrument is parked still.
* ``suturing`` - both hands, human-like minimum-jerk movements between stitch targets with a
  little tremor; the right instrument crosses over the left one (its band partly, then fully,
  then partly hidden), the thread is wound over the left band, and the right instrument is
  pulled out of the field of view for about a second.
* ``static`` - both instruments still, for calibration and noise tests.
* ``sweep`` - both tips swept around their halves of the pad (scaled to the rig's pad),
  touching the pad three times, for ``lapsight calibrate trocars``.

``build(name, rig, seed, fitted=True)`` gives the scenarios for any rig (``lapsight synth
--variant``): ``box-edges`` is then :func:`fitted_box_edges`, boxes scaled to the rig's pad.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lapsight.camera import pose_from_config
from lapsight.rig import Rig
from lapsight.synthetic.motion import Path, Tremor
from lapsight.synthetic.render import RENDERER_REVISION, InstrumentPose, ThreadWrap

SCENARIOS = ("box-edges", "suturing", "static", "sweep")
#: Each scenario's revision: a cached render of an older one is rendered again (the sweep's 2nd
#: touches the pad).
SCENARIO_REVISIONS = {"box-edges": 1, "suturing": 1, "static": 1, "sweep": 2}


def revision_tag(scenario: str) -> str:
    """A cache folder's suffix for ``scenario``'s revision and the renderer's ("" for both
    first)."""
    rev = SCENARIO_REVISIONS.get(scenario, 1)
    tag = f"-r{rev}" if rev > 1 else ""
    return tag + (f"-v{RENDERER_REVISION}" if RENDERER_REVISION > 1 else "")


#: Robot-like motion for box-edges: cruise speed (mm/s), acceleration (mm/s^2), dwell (s).
ROBOT_SPEED_MM_S = 25.0
ROBOT_ACCEL_MM_S2 = 150.0
ROBOT_DWELL_S = 0.25

#: The four hypothetical boxes of box-edges: name -> (size x, y, z) in mm.
BOXES = {
    "small": (60.0, 45.0, 30.0),
    "thin": (60.0, 15.0, 30.0),
    "large": (110.0, 80.0, 40.0),
    "large-thin": (110.0, 25.0, 40.0),
}
BOX_BOTTOM_Z_MM = 5.0
#: The default rig's pad, which the boxes above and the sweep's waypoints were made for (mm).
REFERENCE_PAD_MM = (160.0, 120.0)
#: The fitted box-edges scenario lasts at least this long (s).
FITTED_MIN_DURATION_S = 60.0


@dataclass(frozen=True, slots=True)
class Interval:
    """Something that holds from ``start_s`` to ``end_s`` (a labelled event of a scenario)."""

    start_s: float
    end_s: float
    label: str


@dataclass
class Scenario:
    """A synthetic session: per instrument a tip path, jaw opening and roll as functions of time
    (seconds), plus the thread wraps and the labelled events (crossing, exit, box edges...)."""

    name: str
    duration_s: float
    tips: dict[str, Callable[[np.ndarray], np.ndarray]]
    jaw: dict[str, Callable[[np.ndarray], np.ndarray]] = field(default_factory=dict)
    roll: dict[str, Callable[[np.ndarray], np.ndarray]] = field(default_factory=dict)
    threads: list[tuple[Interval, ThreadWrap]] = field(default_factory=list)
    events: list[Interval] = field(default_factory=list)

    def tip_positions(self, name: str, times: np.ndarray) -> np.ndarray:
        """Tip of instrument ``name`` at ``times`` (N,) s -> (N, 3) mm, box frame."""
        return self.tips[name](np.asarray(times, np.float64))

    def poses_at(self, t: float) -> list[InstrumentPose]:
        out = []
        for name, f in self.tips.items():
            jaw = float(self.jaw[name](np.array([t]))[0]) if name in self.jaw else 0.1
            roll = float(self.roll[name](np.array([t]))[0]) if name in self.roll else 0.0
            out.append(InstrumentPose(name, f(np.array([t]))[0], jaw, roll))
        return out

    def thread_at(self, t: float) -> ThreadWrap | None:
        for iv, wrap in self.threads:
            if iv.start_s <= t < iv.end_s:
                return wrap
        return None

    def truncated(self, seconds: float) -> Scenario:
        """The same session cut to its first ``seconds``."""
        return dataclasses.replace(self, duration_s=min(self.duration_s, seconds))


def _with_tremor(path: Path, tremor: Tremor | None) -> Callable[[np.ndarray], np.ndarray]:
    if tremor is None:
        return path
    return lambda t: path(t) + tremor(t)


def _slow_wave(rng: np.random.Generator, base: float, amp: float) -> Callable:
    f = rng.uniform(0.15, 0.4)
    ph = rng.uniform(0, 2 * np.pi)
    return lambda t: base + amp * np.sin(2 * np.pi * f * np.asarray(t) + ph)


def _names(rig: Rig) -> tuple[str, ...]:
    return tuple(ins.name for ins in rig.instruments)


def _side(rig: Rig, name: str) -> float:
    """-1 for an instrument entering from the left (trocar x < 0), +1 from the right."""
    return -1.0 if rig.instrument(name).trocar_mm[0] < 0 else 1.0


# ------------------------------------------------------------------------- box-edges ------------
def box_route(size: tuple[float, float, float], centre: tuple[float, float]) -> np.ndarray:
    """Vertices (K, 3) of a route over all 12 edges of a box (some retraced: a cube's graph has
    no Euler path): bottom loop, up, top loop, then the three other verticals."""
    sx, sy, sz = size
    cx, cy = centre
    z0, z1 = BOX_BOTTOM_Z_MM, BOX_BOTTOM_Z_MM + sz
    b = [
        (cx - sx / 2, cy - sy / 2),
        (cx + sx / 2, cy - sy / 2),
        (cx + sx / 2, cy + sy / 2),
        (cx - sx / 2, cy + sy / 2),
    ]
    v = [(x, y, z0) for x, y in b] + [(x, y, z1) for x, y in b]
    order = [0, 1, 2, 3, 0, 4, 5, 6, 7, 4, 5, 1, 2, 6, 7, 3]
    return np.array([v[i] for i in order], np.float64)


def box_edges(rig: Rig, seed: int = 0, speed_mm_s: float = ROBOT_SPEED_MM_S) -> Scenario:
    """The seed paper's robot validation: each hand in turn traces the four boxes' edges."""
    names = _names(rig)
    rng = np.random.default_rng(seed)
    park = {n: np.array([_side(rig, n) * 75.0, -35.0, 50.0]) for n in names}
    paths = {n: Path(park[n]) for n in names}
    events: list[Interval] = []
    t = 0.5
    for active in names:
        side = _side(rig, active)
        for box_name, size in BOXES.items():
            jitter = rng.uniform(-3, 3, 2)
            centre = (side * 20.0 + jitter[0], 5.0 + jitter[1])
            route = box_route(size, centre)
            p = paths[active].hold_until(t)
            p.minjerk(route[0], 1.5).hold(0.5)
            start = p.end_time
            for v in route[1:]:
                p.robot_line(v, speed_mm_s, ROBOT_ACCEL_MM_S2).hold(ROBOT_DWELL_S)
            events.append(Interval(start, p.end_time, f"{active}:{box_name}"))
            t = p.end_time
        paths[active].minjerk(park[active], 1.5)
        t = paths[active].end_time + 0.5
    duration = t
    for p in paths.values():
        p.hold_until(duration)
    return Scenario(
        "box-edges",
        duration,
        dict(paths),
        events=events,
        jaw={n: (lambda tt: np.full(np.shape(tt), 0.05)) for n in names},
    )


def _pad_scale(rig: Rig) -> tuple[float, float]:
    """The rig's pad size over the default pad's, along x and y (1, 1 for the default rig)."""
    return rig.pad.width_mm / REFERENCE_PAD_MM[0], rig.pad.depth_mm / REFERENCE_PAD_MM[1]


def fitted_boxes(rig: Rig) -> dict[str, tuple[float, float, float]]:
    """:data:`BOXES` with their x and y sizes scaled to the rig's pad (heights kept)."""
    sx, sy = _pad_scale(rig)
    return {k: (x * sx, y * sy, z) for k, (x, y, z) in BOXES.items()}


def fitted_box_edges(
    rig: Rig,
    seed: int = 0,
    speed_mm_s: float = ROBOT_SPEED_MM_S,
    min_duration_s: float = FITTED_MIN_DURATION_S,
) -> Scenario:
    """Box-edges for any rig: robot-like traces (``speed_mm_s`` cruise, 150 mm/s^2, a dwell at
    every vertex) of the four boxes scaled to the rig's pad, in phases until at least
    ``min_duration_s`` have passed.

    A phase is one hand tracing a box centred over its own side of the pad (x = +-W/8, as
    box-edges does on the default pad) while the other is parked, or both hands at once tracing
    mirror-image copies of a small or thin box, each over its own quarter (x = +-W/4), in step.
    The seed picks the boxes, the order of the phases and a few millimetres of jitter. Events:
    ``left:small``, ``right:large-thin``, ``both:thin``..."""
    names = _names(rig)
    rng = np.random.default_rng(seed)
    boxes = fitted_boxes(rig)
    W, D = rig.pad.width_mm, rig.pad.depth_mm
    park = {n: np.array([_side(rig, n) * 0.47 * W, -0.29 * D, 50.0]) for n in names}
    paths = {n: Path(park[n]) for n in names}
    hands = sorted(names, key=lambda n: _side(rig, n))
    singles = ("small", "thin", "large-thin")
    # The plan: each hand alone, then both; or both first; the seed picks the boxes.
    if rng.random() < 0.5 or len(hands) == 1:
        plan = [(h, str(rng.choice(singles))) for h in hands]
    else:
        solo = hands[int(rng.integers(len(hands)))]
        plan = [("both", str(rng.choice(("small", "thin")))), (solo, str(rng.choice(singles)))]
    events: list[Interval] = []
    t = 0.5
    k = 0
    while k < len(plan) or t < min_duration_s:
        if k < len(plan):
            who, box_name = plan[k]
        else:  # not long enough yet: both hands again, or the one hand
            who = "both" if len(hands) == 2 else hands[0]
            box_name = str(rng.choice(("small", "thin")))
        k += 1
        size = boxes[box_name]
        jitter = rng.uniform(-3, 3, 2)
        active = list(hands) if who == "both" else [who]
        span = []
        for n in active:
            side = _side(rig, n)
            if who == "both":
                centre = (side * 0.25 * W + side * jitter[0], 0.04 * D + jitter[1])
            else:
                centre = (side * W / 8.0 + jitter[0], 0.04 * D + jitter[1])
            route = box_route(size, centre)
            if who == "both" and side < 0:
                route[:, 0] = 2 * centre[0] - route[:, 0]  # the mirror image, in step
            p = paths[n].hold_until(t)
            p.minjerk(route[0], 1.5).hold(0.5)
            start = p.end_time
            for v in route[1:]:
                p.robot_line(v, speed_mm_s, ROBOT_ACCEL_MM_S2).hold(ROBOT_DWELL_S)
            span.append((start, p.end_time))
        end = max(e for _, e in span)
        events.append(Interval(min(b for b, _ in span), end, f"{who}:{box_name}"))
        for n in active:
            paths[n].hold_until(end).minjerk(park[n], 1.5)
        t = max(paths[n].end_time for n in active) + 0.5
    duration = t
    for p in paths.values():
        p.hold_until(duration)
    return Scenario(
        "box-edges",
        duration,
        dict(paths),
        events=events,
        jaw={n: (lambda tt: np.full(np.shape(tt), 0.05)) for n in names},
    )


# ------------------------------------------------------------------------- static ---------------
def static(rig: Rig, seed: int = 0, duration_s: float = 4.0) -> Scenario:
    """Both instruments still (no tremor): for calibration and noise tests."""
    rng = np.random.default_rng(seed)
    tips: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
    for n in _names(rig):
        p = np.array([_side(rig, n) * 30.0, 0.0, 12.0]) + rng.uniform(-5, 5, 3) * [1, 1, 0.4]
        tips[n] = Path(p).hold(duration_s)
    return Scenario("static", duration_s, tips)


#: Where each tip touches the pad in the sweep (x from the middle toward its own side, y; mm on
#: the default pad, scaled with the rig's): the touches that pin the trocars' depth
#: (:mod:`lapsight.pose.trocar`).
SWEEP_TOUCHES_MM = ((28.0, -32.0), (55.0, 12.0), (22.0, 36.0))
#: How long each touch holds the tip still on the pad (s).
SWEEP_TOUCH_S = 1.0


def sweep(
    rig: Rig, seed: int = 0, duration_s: float | None = None, touches: bool = True
) -> Scenario:
    """Each instrument swept around its half of the box at once, near and far, high and low,
    touching the pad three times on the way (held still :data:`SWEEP_TOUCH_S` each, the tip on
    the pad): the clip ``lapsight calibrate trocars`` needs (the shaft's lines through the
    trocar must span a wide range of directions, and the touches fix how far along its ray the
    trocar lies).

    ``touches=False``: the first revision's sweep (12 s, no touches), exactly as it was; the
    variant generator's checks keep using it, so that variant N stays the same draw."""
    duration_s = (16.0 if touches else 12.0) if duration_s is None else duration_s
    rng = np.random.default_rng(seed)
    tips: dict[str, Path] = {}
    events = []
    sx, sy = _pad_scale(rig)
    for n in _names(rig):
        side = _side(rig, n)
        # Waypoints over the instrument's own half: x 15-65 mm from the middle, y +-45 mm on
        # the default 160 x 120 mm pad (scaled with the rig's pad), z 4-55 mm above the pad,
        # and the touches at z = 0, visited in a shuffled order.
        pts = np.array(
            [
                [side * x, y, z]
                for x, y, z in (
                    (20, -40, 8),
                    (60, -35, 45),
                    (55, 40, 10),
                    (18, 35, 50),
                    (40, 0, 25),
                    (65, 5, 6),
                    (25, -10, 55),
                    (45, 42, 30),
                    (15, -42, 30),
                    *((x, y, 0.0) for x, y in (SWEEP_TOUCHES_MM if touches else ())),
                )
            ],
            np.float64,
        )
        pts[:, 0] *= sx
        pts[:, 1] *= sy
        order = rng.permutation(len(pts))
        # Start in the air: a first frame with the tips on the pad hides some of it from the
        # pad's pose (``calibrate trocars`` finds the pose there when the rig has none).
        first = int(np.flatnonzero(pts[order, 2] > 0)[0])
        order[[0, first]] = order[[first, 0]]
        if touches:
            n_touch = len(SWEEP_TOUCHES_MM)
            leg = max(0.5, (duration_s - n_touch * SWEEP_TOUCH_S) / (len(pts) - 1))
        else:
            leg = duration_s / len(pts)  # (the first revision's timing)
        path = Path(pts[order[0]])
        for j, k in enumerate(order):
            if j:
                jitter = rng.uniform(-3, 3, 3)
                if pts[k, 2] == 0.0:
                    jitter[2] = 0.0  # a touch: the tip exactly on the pad
                path.minjerk(pts[k] + jitter, leg)
            if pts[k, 2] == 0.0:
                start = path.end_time
                path.hold(SWEEP_TOUCH_S)
                events.append(Interval(start, path.end_time, f"{n}:touch"))
        path.hold(max(0.0, duration_s - path.end_time))
        tips[n] = path
    end = max(duration_s, max(p.end_time for p in tips.values()))
    return Scenario("sweep", end, dict(tips), events=events)


# ------------------------------------------------------------------------- suturing -------------
def suturing(rig: Rig, seed: int = 0) -> Scenario:
    """A two-handed suturing session of about 26 s with a crossing, a thread wrap and an exit."""
    names = _names(rig)
    if len(names) != 2:
        raise ValueError("the suturing scenario needs two instruments")
    left, right = sorted(names, key=lambda n: rig.instrument(n).trocar_mm[0])
    rng = np.random.default_rng(seed)

    def j(p, s=2.0):  # a little variation of each target, per seed
        return np.asarray(p, np.float64) + rng.uniform(-s, s, 3) * [1, 1, 0.3]

    L = Path(j([-40, -15, 25]))
    R = Path(j([40, -15, 25]))
    events: list[Interval] = []
    threads: list[tuple[Interval, ThreadWrap]] = []

    # Approach, first bite.
    grasp = np.array([-25.0, 0.0, 6.0])
    L.minjerk(grasp, 1.8)
    R.minjerk(j([15, 8, 12]), 1.8).minjerk(j([-5, 4, 3], 1.0), 1.2).hold(0.4)
    R.minjerk(j([12, -5, 14]), 1.0)
    # The crossing: the right shaft, lifted toward the camera, sweeps along the left band.
    sweep = _crossing_sweep(rig, left, right, grasp)
    R.minjerk(sweep[0], 1.3)
    c0 = R.end_time
    R.minjerk(sweep[1], 0.9).hold(0.35).minjerk(sweep[2], 0.9)
    events.append(Interval(c0, R.end_time, f"crossing:{right} over {left}"))
    R.minjerk(j([22, 2, 16]), 1.3)
    L.hold_until(R.end_time)
    # Knot tying: the thread wound over the left band while both hands move.
    tk = L.end_time
    L.minjerk(j([-20, 6, 16]), 1.2).minjerk(j([-12, 12, 20]), 1.2).minjerk(j([-22, 2, 12]), 1.3)
    R.minjerk(j([28, 16, 22]), 1.4).minjerk(j([35, -2, 14]), 1.4).minjerk(j([24, 4, 12]), 0.9)
    wrap = ThreadWrap(left, centre_frac=0.45, span_mm=6.0, turns=2.5, anchor_mm=(-8.0, 2.0, 0.0))
    threads.append((Interval(tk + 0.3, tk + 3.5, f"thread over {left}"), wrap))
    events.append(threads[-1][0])
    # Exit: the right instrument is pulled back out of the view for about a second.
    t_exit = max(L.end_time, R.end_time)
    R.hold_until(t_exit)
    m = rig.instrument(right).marker
    back = _retracted(rig, right, R.end_point, max(42.0, m.tip_offset_mm + m.length_mm + 5.0))
    R.minjerk(back, 0.9)
    e0 = R.end_time
    R.hold(1.1)
    events.append(Interval(e0, R.end_time, f"exit:{right}"))
    R.minjerk(j([20, 5, 10]), 1.0)
    L.hold_until(t_exit).minjerk(j([-14, -4, 8]), 1.6).minjerk(j([-18, 3, 5]), 1.4)
    # Second stitch and rest.
    R.minjerk(j([6, -8, 3], 1.0), 1.3).hold(0.3).minjerk(j([16, -2, 14]), 1.1)
    t_end = max(L.end_time, R.end_time)
    L.hold_until(t_end).minjerk(j([-40, -15, 25]), 1.6)
    R.hold_until(t_end).minjerk(j([40, -15, 25]), 1.6)
    duration = max(L.end_time, R.end_time) + 0.4
    L.hold_until(duration)
    R.hold_until(duration)
    tips = {
        left: _with_tremor(L, Tremor.draw(rng)),
        right: _with_tremor(R, Tremor.draw(rng)),
    }
    return Scenario(
        "suturing",
        duration,
        tips,
        jaw={n: _slow_wave(rng, 0.18, 0.14) for n in (left, right)},
        roll={n: _slow_wave(rng, 0.0, 0.6) for n in (left, right)},
        threads=threads,
        events=events,
    )


def _crossing_sweep(rig: Rig, left: str, right: str, left_tip: np.ndarray) -> list[np.ndarray]:
    """Three right-tip positions whose shaft, ~75 mm below the camera, lies across the left band
    ahead of its distal end, over its middle, and behind its proximal end (as seen from the
    camera): the paper's crossing stages, with the band fully hidden in the middle one."""
    pose = pose_from_config(rig.camera)
    if pose is None:
        raise ValueError("the suturing scenario needs a rig with a camera pose")
    C = pose.centre_box
    ins = rig.instrument(left)
    T_L = np.asarray(ins.trocar_mm)
    d = (left_tip - T_L) / np.linalg.norm(left_tip - T_L)
    s_mid = np.linalg.norm(left_tip - T_L) - ins.marker.tip_offset_mm - ins.marker.length_mm / 2
    T_R = np.asarray(rig.instrument(right).trocar_mm)
    z_cross = C[2] - 75.0
    out = []
    for off in (-26.0, 1.5, 26.0):
        B = T_L + (s_mid + off) * d
        X = C + (z_cross - C[2]) / (B[2] - C[2]) * (B - C)  # on the sight line to B
        u = (X - T_R) / np.linalg.norm(X - T_R)
        out.append(X + 30.0 * u)
    return out


def _retracted(rig: Rig, name: str, tip: np.ndarray, keep_mm: float) -> np.ndarray:
    """The tip pulled back toward its trocar so that only ``keep_mm`` of shaft is inserted."""
    T = np.asarray(rig.instrument(name).trocar_mm)
    return T + keep_mm * (tip - T) / np.linalg.norm(tip - T)


def build(name: str, rig: Rig, seed: int = 0, fitted: bool = False) -> Scenario:
    """The scenario called ``name`` (one of :data:`SCENARIOS`) for ``rig``. ``fitted``: fit
    box-edges to the rig's pad (:func:`fitted_box_edges`) instead of the default rig's boxes."""
    if name == "box-edges":
        return fitted_box_edges(rig, seed) if fitted else box_edges(rig, seed)
    if name == "suturing":
        return suturing(rig, seed)
    if name == "static":
        return static(rig, seed)
    if name == "sweep":
        return sweep(rig, seed)
    raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")


__all__ = [
    "BOXES",
    "SCENARIOS",
    "SCENARIO_REVISIONS",
    "Interval",
    "Scenario",
    "build",
    "fitted_box_edges",
    "fitted_boxes",
    "revision_tag",
]
