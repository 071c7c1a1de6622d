"""lapsight.assessment: the metrics library fixed by analytic paths and the reference values.

Tiers: the smoothness functions against the reference implementation's published example;
metrics of analytic paths (line, circle, minimum-jerk reach, still tip) and constructed
bimanual scenes; bad input; and, on a short rendered session, tracked-versus-truth agreement.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import warnings

import numpy as np
import pytest

from lapsight.assessment.agreement import (
    AGREEMENT_TARGETS,
    agreement,
    truth_as_trajectory,
    truth_in_view,
)
from lapsight.assessment.kinematics import AssessmentWarning
from lapsight.assessment.metrics import (
    FilterSpec,
    MetricsReport,
    MotionThresholds,
    compute_metrics,
    points_in_polygon,
    shafts_crossed,
)
from lapsight.assessment.smoothness import (
    dimensionless_jerk,
    log_dimensionless_jerk,
    sparc,
)
from lapsight.errors import AssessmentError, LapsightError
from lapsight.formats import TrajectoryTable, TrajectoryWriter, read_truth
from lapsight.rig import parse_rig

from .conftest import cli

# Named tolerances, in one place.
REFERENCE_TOL = 1e-5  # the published example is printed with 5 decimals
EXACT_REL = 1e-9  # quantities the maths gives exactly (floating-point noise only)
SAMPLED_REL = 1e-3  # a polyline through samples of a smooth curve
FILTERED_REL = 0.015  # the same after the default 2 Hz low-pass (edge effects included)
LDLJ_MINJERK_TOL = 0.03  # the discrete reference formula vs the continuous value
SPARC_MINJERK_TOL = 5e-3
# Agreement measured on the 6 s 960x540 box-edges session (tracked with --smooth 0.5): path
# length +1.1 %, SPARC -0.1 %, LDLJ +0.5 %; asserted with margin for other machines' codecs.
AGREEMENT_MARGIN = {"path_length_mm": 0.03, "sparc": 0.03, "ldlj": 0.05}

NO_FILTER = FilterSpec(method="none")

RIG_TOML = """
[camera]
model = "fisheye"
width = 640
height = 360
K = [[300.0, 0.0, 320.0], [0.0, 300.0, 180.0], [0.0, 0.0, 1.0]]
D = [0.0, 0.0, 0.0, 0.0]
rvec = [2.4, 0.0, 0.0]
tvec = [0.0, 0.0, 260.0]

[pad]
width_mm = 160
depth_mm = 120

[[instruments]]
name = "left"
trocar_mm = [-110.0, -120.0, 160.0]
region = [[-80, -60], [0, -60], [0, 60], [-80, 60]]

[instruments.marker]
color = "blue"
length_mm = 20
diameter_mm = 5
tip_offset_mm = 15

[[instruments]]
name = "right"
trocar_mm = [110.0, -120.0, 160.0]
region = [[0, -60], [80, -60], [80, 60], [0, 60]]

[instruments.marker]
color = "green"
length_mm = 20
diameter_mm = 5
tip_offset_mm = 15
"""


@pytest.fixture(scope="module")
def rig():
    return parse_rig(RIG_TOML, "test-rig.toml")


def table(*tracks: tuple[str, np.ndarray, np.ndarray], status=None) -> TrajectoryTable:
    """A trajectory of ``(name, time_s (N,), xyz_mm (N, 3))`` tracks, every row detected
    unless ``status`` (a list of (N,) arrays, one per track) says otherwise."""
    names, times, xyz, stat = [], [], [], []
    for k, (name, t, p) in enumerate(tracks):
        t = np.asarray(t, dtype=float)
        names.append(np.full(t.size, name))
        times.append(t)
        xyz.append(np.asarray(p, dtype=float).reshape(-1, 3))
        stat.append(np.full(t.size, "detected") if status is None else np.asarray(status[k]))
    n = sum(t.size for t in times)
    return TrajectoryTable(
        frame=np.zeros(n, dtype=int),
        time_s=np.concatenate(times),
        instrument=np.concatenate(names),
        status=np.concatenate(stat),
        xyz_mm=np.concatenate(xyz),
        uv_px=np.full((n, 2), np.nan),
    )


def grid(seconds: float, fs: float) -> np.ndarray:
    return np.arange(round(seconds * fs) + 1) / fs


def min_jerk(t: np.ndarray, T: float, A: float) -> np.ndarray:
    """Flash & Hogan's minimum-jerk reach of amplitude A (mm) along x over [0, T]."""
    tau = np.clip(t / T, 0.0, 1.0)
    x = A * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    return np.stack([x, np.zeros_like(x), np.full_like(x, 5.0)], axis=1)


# --------------------------------------------------------------------------------------------
# The reference implementation's published example
# --------------------------------------------------------------------------------------------


def gaussian_profile() -> np.ndarray:
    t = np.arange(-1, 1, 0.01)
    return np.exp(-5 * t**2)


def test_sparc_reference_example():
    assert sparc(gaussian_profile(), 100.0) == pytest.approx(-1.41403, abs=REFERENCE_TOL)
    # The defaults are the reference's: padding level 4, 10 Hz, threshold 0.05.
    assert sparc(gaussian_profile(), 100.0, padlevel=4, fc=10.0, amp_th=0.05) == sparc(
        gaussian_profile(), 100.0
    )


def test_dimensionless_jerk_reference_example():
    assert dimensionless_jerk(gaussian_profile(), 100.0) == pytest.approx(
        -335.74684, abs=REFERENCE_TOL
    )
    assert log_dimensionless_jerk(gaussian_profile(), 100.0) == pytest.approx(
        -5.81636, abs=REFERENCE_TOL
    )


@pytest.mark.parametrize(
    "profile",
    [np.zeros(200), np.array([1.0]), np.array([1.0, np.nan, 2.0, 3.0])],
    ids=["still", "one sample", "nan"],
)
def test_smoothness_undefined_is_nan(profile):
    assert math.isnan(sparc(profile, 100.0))
    assert math.isnan(log_dimensionless_jerk(profile, 100.0))


def test_sparc_amplitude_and_rate_free():
    v = gaussian_profile()
    assert sparc(3.7 * v, 100.0) == pytest.approx(sparc(v, 100.0), abs=1e-12)
    # The same movement twice as slow, sampled at half the rate: the same samples, a spectrum
    # scaled in frequency, which SPARC normalises away (fc does not bind here).
    assert sparc(v, 50.0) == pytest.approx(sparc(v, 100.0), abs=1e-12)


# --------------------------------------------------------------------------------------------
# Analytic paths
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("spec", [NO_FILTER, FilterSpec()], ids=["raw", "filtered"])
def test_straight_line_constant_speed(spec):
    t = grid(5.0, 100.0)
    velocity = np.array([20.0, 10.0, 0.0])  # mm/s
    p = np.outer(t, velocity) + [-30.0, 0.0, 5.0]
    m = compute_metrics(table(("left", t, p)), filter=spec)
    left = m.instruments["left"]
    speed = float(np.linalg.norm(velocity))
    assert left["path_length_mm"] == pytest.approx(5.0 * speed, rel=EXACT_REL)
    assert left["mean_speed_mm_s"] == pytest.approx(speed, rel=EXACT_REL)
    assert left["peak_speed_mm_s"] == pytest.approx(speed, rel=1e-9)
    assert left["mean_acceleration_mm_s2"] == pytest.approx(0.0, abs=1e-8)
    assert left["jerk_mean_squared_mm2_s6"] == pytest.approx(0.0, abs=1e-12)
    assert left["normalised_jerk"] == pytest.approx(0.0, abs=1e-12)
    assert left["economy_of_motion"] == pytest.approx(1.0, rel=EXACT_REL)
    assert left["idle_time_s"] == 0.0
    assert left["movements"] == 0.0  # one plateau, no peak
    assert left["working_volume_hull_mm3"] == 0.0  # a line spans no volume
    assert left["working_area_bbox_mm2"] == pytest.approx(100.0 * 50.0, rel=EXACT_REL)
    # A constant speed has no jerk in its speed profile: LDLJ would be +inf.
    assert "constant" in m.missing["left.ldlj"]
    assert "ldlj" not in left


@pytest.mark.parametrize(
    ("spec", "rel"), [(NO_FILTER, SAMPLED_REL), (FilterSpec(), FILTERED_REL)], ids=["raw", "2Hz"]
)
def test_circle(spec, rel):
    fs, R, period, turns = 25.0, 40.0, 4.0, 3
    t = grid(period * turns, fs)
    w = 2 * np.pi / period
    p = np.stack([R * np.cos(w * t), R * np.sin(w * t), np.full_like(t, 10.0)], axis=1)
    left = compute_metrics(table(("left", t, p)), filter=spec).instruments["left"]
    speed = R * w
    assert left["path_length_mm"] == pytest.approx(turns * 2 * np.pi * R, rel=rel)
    assert left["mean_speed_mm_s"] == pytest.approx(speed, rel=rel)
    assert left["peak_speed_mm_s"] == pytest.approx(speed, rel=rel)
    assert left["mean_acceleration_mm_s2"] == pytest.approx(speed * w, rel=rel)  # v^2 / R
    assert left["working_area_hull_mm2"] == pytest.approx(np.pi * R * R, rel=2e-3)
    assert left["working_area_bbox_mm2"] == pytest.approx((2 * R) ** 2, rel=rel)
    # Whole turns end where they start: no straight-line progress.
    assert left["economy_of_motion"] == pytest.approx(0.0, abs=1e-3)
    if spec is NO_FILTER:
        assert left["jerk_mean_squared_mm2_s6"] == pytest.approx((R * w**3) ** 2, rel=rel)


def test_half_circle_economy_of_motion():
    fs, R = 50.0, 30.0
    t = grid(2.0, fs)
    theta = np.pi * t / 2.0  # half a turn in 2 s
    p = np.stack([R * np.cos(theta), R * np.sin(theta), np.zeros_like(t)], axis=1)
    left = compute_metrics(table(("left", t, p)), filter=NO_FILTER).instruments["left"]
    # Diameter over half the perimeter: 2 / pi.
    assert left["economy_of_motion"] == pytest.approx(2 / np.pi, rel=SAMPLED_REL)


LDLJ_MINJERK = -math.log(720 / 1.875**2)  # -ln(T^3 / v_peak^2 · ∫ v''^2) = -5.3220
NJ_MINJERK = 720.0  # (T^5 / A^2) ∫ j^2 dt of a minimum-jerk reach


@functools.cache
def continuous_sparc_minjerk() -> float:
    """SPARC of the minimum-jerk speed profile from its continuous Fourier transform.

    The transform by Gauss-Legendre quadrature (exact for this polynomial times a slowly
    turning exponential), on a 1e-4 Hz grid; the normalised spectrum stays below 0.05 from
    1.67 Hz to 10 Hz, so the grid stops at 2 Hz.
    """
    x, w = np.polynomial.legendre.leggauss(64)
    tt, ww = 0.5 * (x + 1.0), 0.5 * w
    v = 30 * tt**2 - 60 * tt**3 + 30 * tt**4
    f = np.linspace(0.0, 2.0, 20001)
    V = np.abs(np.exp(-2j * np.pi * np.outer(f, tt)) @ (ww * v))
    V /= V[0]
    last = np.flatnonzero(V >= 0.05)[-1]
    f, V = f[: last + 1], V[: last + 1]
    return float(-np.sum(np.hypot(np.diff(f) / (f[-1] - f[0]), np.diff(V))))


@pytest.mark.parametrize(
    ("T", "fs", "spec", "nj_rel"),
    [
        (2.0, 100.0, NO_FILTER, 0.01),
        (2.0, 100.0, FilterSpec(), 0.03),
        (1.0, 100.0, NO_FILTER, 0.01),
    ],
    ids=["2s-raw", "2s-filtered", "1s-raw"],
)
def test_minimum_jerk_reach(T, fs, spec, nj_rel):
    A = 100.0
    t = grid(T, fs)
    m = compute_metrics(table(("left", t, min_jerk(t, T, A))), filter=spec)
    left = m.instruments["left"]
    assert left["path_length_mm"] == pytest.approx(A, rel=SAMPLED_REL * 2)
    assert left["peak_speed_mm_s"] == pytest.approx(1.875 * A / T, rel=SAMPLED_REL)
    assert left["ldlj"] == pytest.approx(LDLJ_MINJERK, abs=LDLJ_MINJERK_TOL)
    assert left["sparc"] == pytest.approx(continuous_sparc_minjerk(), abs=SPARC_MINJERK_TOL)
    assert left["normalised_jerk"] == pytest.approx(NJ_MINJERK, rel=nj_rel)
    assert left["movements"] == 1.0
    assert left["economy_of_motion"] == pytest.approx(1.0, rel=EXACT_REL)


def test_sparc_converges_to_the_continuous_value_with_padding():
    # The discrete formula samples the spectrum 2 ** padlevel times finer than the FFT's own
    # resolution; with more padding it tends to the arc length of the continuous spectrum.
    t = np.arange(0.0, 1.0 + 1e-9, 0.01)
    v = 30 * t**2 - 60 * t**3 + 30 * t**4
    assert continuous_sparc_minjerk() == pytest.approx(-1.408, abs=1e-3)
    assert sparc(v, 100.0, padlevel=10) == pytest.approx(continuous_sparc_minjerk(), abs=3e-4)
    assert sparc(v, 100.0) == pytest.approx(continuous_sparc_minjerk(), abs=SPARC_MINJERK_TOL)


def test_still_tip():
    t = grid(3.0, 25.0)
    p = np.tile([10.0, -20.0, 5.0], (t.size, 1))
    m = compute_metrics(table(("left", t, p)))
    left = m.instruments["left"]
    assert left["idle_time_s"] == pytest.approx(3.0, rel=EXACT_REL)
    assert left["path_length_mm"] == 0.0
    assert left["movements"] == 0.0
    assert left["working_volume_bbox_mm3"] == 0.0
    for key in ("sparc", "ldlj"):
        assert key not in left
        assert "still" in m.missing[f"left.{key}"]
    assert "did not move" in m.missing["left.normalised_jerk"]


def test_jitter_gate_keeps_a_noisy_still_tip_at_zero_path():
    # 0.2 mm per axis per frame: the jitter of lapsight's tracker on a still tip.
    rng = np.random.default_rng(5)
    t = grid(20.0, 25.0)
    p = np.tile([10.0, -20.0, 5.0], (t.size, 1)) + rng.normal(0.0, 0.2, (t.size, 3))
    gated = compute_metrics(table(("left", t, p))).instruments["left"]
    ungated = compute_metrics(
        table(("left", t, p)), thresholds=MotionThresholds(path_gate_mm_s=0.0)
    ).instruments["left"]
    assert gated["path_length_mm"] < 0.05 * ungated["path_length_mm"]
    assert ungated["path_length_mm"] > 10.0  # the noise the gate removes is real
    assert gated["idle_time_s"] == pytest.approx(20.0, rel=EXACT_REL)


def test_movements_are_counted_peaks():
    fs, T, rest = 50.0, 0.8, 0.6
    t = grid(5 * (T + rest), fs)
    leg = np.floor(t / (T + rest))
    phase = t - leg * (T + rest)
    x = 40.0 * (leg + min_jerk(phase, T, 1.0)[:, 0])  # five 40 mm reaches, rests between
    p = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    left = compute_metrics(table(("left", t, p))).instruments["left"]
    assert left["movements"] == 5.0
    assert left["path_length_mm"] == pytest.approx(200.0, rel=FILTERED_REL)
    # Rests of 0.6 s, less the filter's smearing of the moves' ends.
    assert 0.5 * 5 * rest < left["idle_time_s"] < 5 * rest + 0.1


def test_working_volume_of_a_box_path():
    # A tip along the 12 edges of a 10 x 20 x 30 mm box, raw: hull and bounding box = box.
    corners = np.array(
        [[0, 0, 0], [10, 0, 0], [10, 20, 0], [0, 20, 0], [0, 0, 0], [0, 0, 30], [10, 0, 30],
         [10, 0, 0], [10, 0, 30], [10, 20, 30], [10, 20, 0], [10, 20, 30], [0, 20, 30],
         [0, 20, 0], [0, 20, 30], [0, 0, 30]],
        dtype=float,
    )  # fmt: skip
    steps = 20
    p = np.concatenate(
        [a + (b - a) * np.linspace(0, 1, steps, endpoint=False)[:, None] for a, b in
         itertools.pairwise(corners)] + [corners[-1:]]
    )  # fmt: skip
    t = np.arange(p.shape[0]) / 25.0
    left = compute_metrics(table(("left", t, p)), filter=NO_FILTER).instruments["left"]
    assert left["working_volume_hull_mm3"] == pytest.approx(6000.0, rel=EXACT_REL)
    assert left["working_volume_bbox_mm3"] == pytest.approx(6000.0, rel=EXACT_REL)
    assert left["working_area_bbox_mm2"] == pytest.approx(200.0, rel=EXACT_REL)
    path = left["path_length_mm"]
    walked = np.linalg.norm(np.diff(corners, axis=0), axis=1).sum()
    assert path == pytest.approx(walked, rel=EXACT_REL)
    assert left["economy_of_volume"] == pytest.approx(6000.0 ** (1 / 3) / path, rel=EXACT_REL)
    assert left["economy_of_area"] == pytest.approx(math.sqrt(200.0) / path, rel=EXACT_REL)


# --------------------------------------------------------------------------------------------
# Rig metrics: depth along the shaft, regions, crossings
# --------------------------------------------------------------------------------------------


def test_depth_path_along_the_shaft(rig):
    trocar = np.array(rig.instrument("left").trocar_mm)
    home = np.array([-40.0, 0.0, 5.0])
    axis = (home - trocar) / np.linalg.norm(home - trocar)
    t = grid(4.0, 50.0)
    # In 30 mm along the shaft and out again (a minimum-jerk each way), tip in its region.
    depth = np.where(t < 2.0, min_jerk(t, 2.0, 30.0)[:, 0], 30.0 - min_jerk(t - 2, 2.0, 30.0)[:, 0])
    p = home - np.outer(depth, axis)
    ungated = MotionThresholds(path_gate_mm_s=0.0)
    m = compute_metrics(table(("left", t, p)), rig, filter=NO_FILTER, thresholds=ungated)
    assert m.instruments["left"]["depth_path_mm"] == pytest.approx(60.0, rel=SAMPLED_REL)
    assert m.instruments["left"]["path_length_mm"] == pytest.approx(60.0, rel=SAMPLED_REL)
    # The jitter gate leaves out the slowest ends of each move: 4 x 0.09 mm here.
    m = compute_metrics(table(("left", t, p)), rig, filter=NO_FILTER)
    assert m.instruments["left"]["depth_path_mm"] == pytest.approx(60.0 - 0.36, abs=0.02)

    # Round the trocar on a sphere: the path is all sideways, no depth.
    r = np.linalg.norm(home - trocar)
    ang = 0.3 * np.sin(2 * np.pi * t / 4.0)
    p = trocar + r * np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], axis=1)
    p[:, 1] = trocar[1] + 0.0  # keep in the x-z plane through the trocar
    m = compute_metrics(table(("left", t, p)), rig, filter=NO_FILTER, thresholds=ungated)
    assert m.instruments["left"]["depth_path_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m.instruments["left"]["path_length_mm"] > 50.0


def test_region_share_and_excursions_exact(rig):
    # 10 Hz, 10 s. The left tip is in its region (x < 0) except 2.0 <= t < 3.5 (1.5 s out)
    # and 6.0 <= t < 6.3 (0.3 s: shorter than the 0.5 s an excursion needs to count).
    t = grid(10.0, 10.0)
    out = ((t >= 2.0 - 1e-9) & (t < 3.5 - 1e-9)) | ((t >= 6.0 - 1e-9) & (t < 6.3 - 1e-9))
    p = np.stack([np.where(out, 20.0, -20.0), np.zeros_like(t), np.full_like(t, 5.0)], axis=1)
    left = compute_metrics(table(("left", t, p)), rig).instruments["left"]
    assert left["region_share"] == pytest.approx(1.0 - 1.8 / 10.0, rel=EXACT_REL)
    assert left["region_excursions"] == 1.0
    assert left["region_excursion_time_s"] == pytest.approx(1.5, rel=EXACT_REL)
    assert left["region_excursion_max_s"] == pytest.approx(1.5, rel=EXACT_REL)


def test_region_excursion_bridges_a_lost_stretch(rig):
    t = grid(10.0, 10.0)
    out = (t >= 2.0 - 1e-9) & (t < 4.0 - 1e-9)
    p = np.stack([np.where(out, 20.0, -20.0), np.zeros_like(t), np.full_like(t, 5.0)], axis=1)
    status = np.full(t.size, "detected")
    status[(t > 2.5) & (t < 3.0)] = "lost"  # 4 lost rows in the middle of the excursion
    p[status == "lost"] = np.nan
    m = compute_metrics(table(("left", t, p), status=[status]), rig)
    left = m.instruments["left"]
    assert left["region_excursions"] == 1.0  # one excursion, not two
    assert left["region_excursion_time_s"] == pytest.approx(2.0 - 0.4, rel=EXACT_REL)
    assert left["time_out_of_view_s"] == pytest.approx(0.4, rel=EXACT_REL)
    # The share is over the time the tip is known.
    assert left["region_share"] == pytest.approx(8.0 / 9.6, rel=EXACT_REL)


def test_points_in_polygon():
    square = ((0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0))
    pts = np.array([[5, 5], [-1, 5], [11, 5], [5, 11], [9.9, 0.1], [np.nan, 5]])
    assert points_in_polygon(pts, square).tolist() == [True, False, False, False, True, False]
    concave = ((0, 0), (10, 0), (10, 10), (5, 3), (0, 10))  # a notch from the top
    assert points_in_polygon(np.array([[5, 8], [5, 1], [1, 8]]), concave).tolist() == [
        False,
        True,
        True,
    ]


def test_shafts_crossed():
    ta, tb = np.array([-100.0, -100.0]), np.array([100.0, -100.0])
    tips_a = np.array([[-20.0, 0.0], [50.0, 0.0]])
    tips_b = np.array([[20.0, 0.0], [0.0, 0.0]])
    assert shafts_crossed(ta, tips_a, tb, tips_b).tolist() == [False, True]


def bimanual_scene(seconds=10.0, fs=25.0):
    """Left tip reaches across the right shaft for 1 s (2.0..3.0 s), else both in place."""
    t = grid(seconds, fs)
    left = np.tile([-30.0, 0.0, 5.0], (t.size, 1))
    right = np.tile([30.0, 0.0, 5.0], (t.size, 1))
    across = (t >= 2.0 - 1e-9) & (t < 3.0 - 1e-9)
    left[across, 0] = 60.0
    return t, left, right


def test_crossings_and_tip_distance(rig):
    t, left, right = bimanual_scene()
    m = compute_metrics(table(("left", t, left), ("right", t, right)), rig, filter=NO_FILTER)
    assert m.bimanual["crossings"] == 1.0
    assert m.bimanual["crossed_time_s"] == pytest.approx(1.0, rel=0.05)
    assert m.bimanual["tip_distance_min_mm"] == pytest.approx(30.0, rel=EXACT_REL)
    # The mean over the common grid: 251 samples, 25 of them at 30 mm, the others at 60 mm.
    assert m.bimanual["tip_distance_mean_mm"] == pytest.approx((226 * 60 + 25 * 30) / 251)


def test_bimanual_dexterity_and_handedness():
    t = grid(20.0, 50.0)
    wave = np.sin(2 * np.pi * 0.2 * t)

    def line(speed, y):
        x = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])
        return np.stack([x - 40, np.full_like(x, y), np.full_like(x, 5.0)], axis=1)

    left = line(30.0 + 10.0 * wave, -20.0)  # mean 30 mm/s
    same = line(10.0 + 5.0 * wave, 20.0)  # mean 10 mm/s, same rhythm
    opposite = line(10.0 - 5.0 * wave, 20.0)
    m = compute_metrics(table(("left", t, left), ("right", t, same)))
    assert m.bimanual["bimanual_dexterity"] == pytest.approx(1.0, abs=1e-3)
    assert m.bimanual["handedness_left"] == pytest.approx(0.75, rel=FILTERED_REL)
    assert m.bimanual["handedness_right"] == pytest.approx(0.25, rel=FILTERED_REL)
    assert m.bimanual["handedness_left"] + m.bimanual["handedness_right"] == pytest.approx(1.0)
    m = compute_metrics(table(("left", t, left), ("right", t, opposite)))
    assert m.bimanual["bimanual_dexterity"] == pytest.approx(-1.0, abs=1e-3)


# --------------------------------------------------------------------------------------------
# Missing metrics, the report's form
# --------------------------------------------------------------------------------------------


RIG_KEYS = (
    "depth_path_mm",
    "region_share",
    "region_excursions",
    "region_excursion_time_s",
    "region_excursion_max_s",
)


def test_without_rig_the_rig_metrics_are_missing():
    t, left, right = bimanual_scene()
    m = compute_metrics(table(("left", t, left), ("right", t, right)), filter=NO_FILTER)
    for name in ("left", "right"):
        for key in RIG_KEYS:
            assert key not in m.instruments[name]
            assert "rig" in m.missing[f"{name}.{key}"]
    for key in ("crossings", "crossed_time_s"):
        assert key not in m.bimanual
        assert "rig" in m.missing[f"bimanual.{key}"]
    # What needs no rig is there.
    assert m.bimanual["tip_distance_min_mm"] == pytest.approx(30.0, rel=1e-3)
    assert "path_length_mm" in m.instruments["left"]


def test_one_instrument_has_no_bimanual_metrics(rig):
    t = grid(5.0, 25.0)
    m = compute_metrics(table(("left", t, min_jerk(t, 5.0, 50.0))), rig)
    for key in (
        "bimanual_dexterity",
        "tip_distance_mean_mm",
        "crossings",
        "handedness_left",
        "handedness_right",
    ):
        assert "two instruments" in m.missing[f"bimanual.{key}"]
    # The rig's right instrument has no rows: each of its metrics says so.
    assert "no rows for instrument 'right'" in m.missing["right.path_length_mm"]
    assert m.instruments["right"] == {}


def test_instrument_not_in_the_rig(rig):
    t = grid(4.0, 25.0)
    p = min_jerk(t, 4.0, 40.0)
    m = compute_metrics(table(("left", t, p), ("third", t, p + [0.0, 30.0, 0.0])), rig)
    assert list(m.instruments) == ["left", "right", "third"]  # the rig's order, then others
    assert "not in the rig" in m.missing["third.region_share"]
    # The jitter gate drops each end of a minimum-jerk reach where its speed 30 (A/T) tau^2
    # is below g: 20 (g T / (30 A))^1.5 of the path (docs/metrics.md), 1.1 % here.
    lost = 20 * (2.0 * 4.0 / (30 * 40.0)) ** 1.5
    assert m.instruments["third"]["path_length_mm"] == pytest.approx(40.0 * (1 - lost), rel=5e-3)
    # Exactly two instruments have rows: the bimanual metrics are theirs.
    assert m.bimanual["bimanual_dexterity"] == pytest.approx(1.0)


def test_target_time(rig):
    t = grid(50.0, 10.0)
    p = min_jerk(t, 50.0, 50.0)
    m = compute_metrics(table(("left", t, p)), target_time_s=40.0)
    assert m.bimanual["task_time_s"] == 50.0
    assert m.bimanual["task_time_ratio"] == pytest.approx(1.25)
    assert m.bimanual["time_over_target_s"] == pytest.approx(10.0)
    assert "target" in compute_metrics(table(("left", t, p))).missing["bimanual.target_time_s"]


def test_report_form_flat_units_json(rig):
    t, left, right = bimanual_scene()
    m = compute_metrics(table(("left", t, left), ("right", t, right)), rig)
    assert isinstance(m, MetricsReport)
    flat = m.flat()
    assert flat["left.path_length_mm"] == m.instruments["left"]["path_length_mm"]
    assert flat["bimanual.crossings"] == m.bimanual["crossings"]
    assert all(math.isfinite(v) for v in flat.values())
    for key in flat:
        assert key.split(".", 1)[1] in m.units
    assert m.units["path_length_mm"] == "mm" and m.units["handedness_left"] == ""
    # Nothing is both computed and missing.
    assert not set(flat) & set(m.missing)
    text = json.dumps(m.to_dict(), allow_nan=False)
    back = json.loads(text)
    assert back["instruments"]["left"]["path_length_mm"] == pytest.approx(
        flat["left.path_length_mm"]
    )
    assert back["filter"]["cutoff_hz"] == 2.0


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_empty_trajectory_is_refused(tmp_path):
    path = tmp_path / "empty.csv"
    with TrajectoryWriter(path):
        pass
    with pytest.raises(AssessmentError, match="no rows"):
        compute_metrics(path)
    assert issubclass(AssessmentError, LapsightError) and AssessmentError.exit_code == 2


def test_one_row():
    m = compute_metrics(table(("left", [1.5], [[0.0, 0.0, 5.0]])))
    assert m.duration_s == 0.0
    assert m.instruments["left"]["task_time_s"] == 0.0
    assert "fewer than 2 samples" in m.missing["left.path_length_mm"]
    assert "fewer than 2 samples" in m.missing["left.sparc"]
    json.dumps(m.to_dict(), allow_nan=False)


def test_all_lost():
    t = grid(2.0, 25.0)
    p = np.full((t.size, 3), np.nan)
    m = compute_metrics(table(("left", t, p), status=[np.full(t.size, "lost")]))
    assert m.instruments["left"]["time_out_of_view_s"] == pytest.approx(2.0)
    assert "no sample with a known position" in m.missing["left.path_length_mm"]


def test_nan_gap_short_is_bridged_long_splits():
    fs = 25.0
    t = grid(10.0, fs)
    p = np.outer(t, [10.0, 0.0, 0.0])  # 10 mm/s along x: 100 mm in 10 s
    short = p.copy()
    short[(t > 4.0) & (t < 4.5)] = np.nan  # 0.5 s: bridged by the chord (a straight line)
    m = compute_metrics(table(("left", t, short)))
    assert m.instruments["left"]["path_length_mm"] == pytest.approx(100.0, rel=EXACT_REL)
    assert m.instruments["left"]["time_out_of_view_s"] == pytest.approx(0.48, rel=1e-6)

    long = p.copy()
    gap = (t > 4.0) & (t < 7.0)  # 2.96 s unknown (over the 2 s bridge): two segments
    long[gap] = np.nan
    m = compute_metrics(table(("left", t, long)))
    assert m.instruments["left"]["path_length_mm"] == pytest.approx(100.0 - 30.0, rel=EXACT_REL)
    assert m.instruments["left"]["time_out_of_view_s"] == pytest.approx(gap.sum() / fs)


def test_holes_in_the_time_stamps_count_as_out_of_view():
    t = np.concatenate([grid(4.0, 25.0), 7.0 + grid(3.0, 25.0)])  # no rows for 3 s
    p = np.outer(t, [10.0, 0.0, 0.0])
    left = compute_metrics(table(("left", t, p))).instruments["left"]
    assert left["task_time_s"] == pytest.approx(10.0)
    assert left["time_out_of_view_s"] == pytest.approx(3.0)
    assert left["time_detected_s"] == pytest.approx(7.0)
    assert left["path_length_mm"] == pytest.approx(70.0, rel=EXACT_REL)


def test_unsorted_rows_are_sorted_with_a_warning():
    t = grid(5.0, 25.0)
    p = min_jerk(t, 5.0, 80.0)
    rng = np.random.default_rng(1)
    order = rng.permutation(t.size)
    with pytest.warns(AssessmentWarning, match="not in time order"):
        shuffled = compute_metrics(table(("left", t[order], p[order])))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sorted_ = compute_metrics(table(("left", t, p)))
    assert shuffled.flat() == sorted_.flat()


def test_repeated_rows():
    t = grid(3.0, 25.0)
    p = min_jerk(t, 3.0, 60.0)
    t2, p2 = np.insert(t, 10, t[10]), np.insert(p, 10, p[10], axis=0)
    with pytest.warns(AssessmentWarning, match="repeated"):
        m = compute_metrics(table(("left", t2, p2)))
    assert m.flat() == compute_metrics(table(("left", t, p))).flat()
    p2[10] += 1.0
    with pytest.raises(AssessmentError, match="disagree"):
        compute_metrics(table(("left", t2, p2)))


def test_non_uniform_sampling_is_resampled():
    rng = np.random.default_rng(2)
    t = np.sort(np.concatenate([[0.0, 12.0], rng.uniform(0.0, 12.0, 600)]))
    w, R = 2 * np.pi / 4.0, 40.0
    p = np.stack([R * np.cos(w * t), R * np.sin(w * t), np.zeros_like(t)], axis=1)
    left = compute_metrics(table(("left", t, p))).instruments["left"]
    assert left["path_length_mm"] == pytest.approx(3 * 2 * np.pi * R, rel=0.01)
    assert left["mean_speed_mm_s"] == pytest.approx(R * w, rel=0.01)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "kalman"}, "method"),
        ({"cutoff_hz": 0.0}, "cutoff_hz"),
        ({"order": 0}, "order"),
        ({"savgol_polyorder": 2}, "savgol_polyorder"),
        ({"resample_hz": -1.0}, "resample_hz"),
    ],
)
def test_bad_filter_spec(kwargs, match):
    with pytest.raises(AssessmentError, match=match):
        FilterSpec(**kwargs)


def test_bad_settings():
    with pytest.raises(AssessmentError, match="idle_speed_mm_s"):
        MotionThresholds(idle_speed_mm_s=-1.0)
    t = grid(2.0, 25.0)
    with pytest.raises(AssessmentError, match="target time"):
        compute_metrics(table(("left", t, min_jerk(t, 2.0, 10.0))), target_time_s=0.0)


def test_savgol_filter_runs():
    t = grid(4.0, 25.0)
    left = compute_metrics(
        table(("left", t, min_jerk(t, 4.0, 80.0))), filter=FilterSpec(method="savgol")
    ).instruments["left"]
    assert left["path_length_mm"] == pytest.approx(80.0, rel=0.01)


# --------------------------------------------------------------------------------------------
# Agreement: a tracked rendered session against its truth
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tracked_session(tmp_path_factory):
    """A 6 s box-edges session at 960x540, rendered and tracked (about 10 s)."""
    out = tmp_path_factory.mktemp("agreement")
    session = out / "session"
    assert (
        cli(
            "synth",
            "--scenario",
            "box-edges",
            "--seconds",
            6,
            "--resolution",
            "960x540",
            "--no-preview",
            "--out",
            session,
        )
        == 0
    )
    traj = out / "traj.csv"
    rig = session / "rig.toml"
    # --smooth 0.5 (the tracker's default today) pinned: this measures the metrics, not a
    # change of the tracker's default.
    assert cli("track", session / "video.avi", "--rig", rig, "--out", traj, "--smooth", 0.5) == 0
    return traj, session / "truth.csv", rig


def test_agreement_on_a_rendered_session(tracked_session):
    traj, truth, rig = tracked_session
    result = agreement(traj, truth, rig)
    json.dumps(result, allow_nan=False)
    for key, tol in AGREEMENT_MARGIN.items():
        row = result["metrics"][f"left.{key}"]
        assert abs(row["relative_difference"]) <= tol, (key, row)
        assert row["target"] == AGREEMENT_TARGETS[key]
    # The right tip stays still: no relative difference to judge, no smoothness on the truth.
    right = result["metrics"]["right.path_length_mm"]
    assert right["truth"] == 0.0 and right["within_target"] is None
    assert result["missing"]["right.sparc"]["truth"] is not None
    # Region metrics agree as well (the left tip leaves its half once).
    share = result["metrics"]["left.region_share"]
    assert abs(share["difference"]) <= 0.02


def test_truth_as_trajectory_has_perfect_tracking(tracked_session):
    _, truth_path, rig = tracked_session
    truth = read_truth(truth_path)
    m = compute_metrics(truth_as_trajectory(truth), parse_rig(rig.read_text()))
    assert m.instruments["left"]["time_detected_s"] == pytest.approx(m.duration_s)
    assert m.instruments["left"]["time_out_of_view_s"] == 0.0


def test_truth_in_view_blanks_only_the_out_of_view_frames():
    """A tip moving at 10 mm/s out of the view for 1.5 s: blanked there (lost, NaN), the rest
    detected; bridged by the default 2 s, split (and so shorter) by a 1 s bridge."""
    from lapsight.assessment.metrics import MotionThresholds
    from lapsight.formats import TruthTable

    t = grid(10.0, 25.0)
    gone = (t > 4.0) & (t < 5.5)
    truth = TruthTable(
        frame=np.arange(t.size),
        time_s=t,
        instrument=["left"] * t.size,
        tip_mm=np.outer(t, [10.0, 0.0, 0.0]),
        visibility=np.where(gone, "out_of_view", "visible"),
        corners_px=np.full((t.size, 4, 2), np.nan),
    )
    seen = truth_in_view(truth)
    assert (seen.status == np.where(gone, "lost", "detected")).all()
    assert np.isnan(seen.xyz_mm[gone]).all() and np.isfinite(seen.xyz_mm[~gone]).all()
    bridged = compute_metrics(seen).instruments["left"]
    assert bridged["path_length_mm"] == pytest.approx(100.0, rel=EXACT_REL)
    split = compute_metrics(seen, thresholds=MotionThresholds(max_bridge_s=1.0))
    before, after = t[~gone & (t < 5.0)][-1], t[~gone & (t > 5.0)][0]
    expected = 10.0 * (before - t[0]) + 10.0 * (t[-1] - after)  # nothing across the gap
    assert split.instruments["left"]["path_length_mm"] == pytest.approx(expected, rel=EXACT_REL)
    assert expected < 90.0
