"""``lapsight bench edges``: the 2D corner finder's bias under optical blur, shading and exposure.

Depth comes from the bands' ends and width, so a bias of the corner finder turns directly into
millimetres. Per set-up this renders box-edges frames without sensor noise, then per blur sigma:

1. sRGB (gamma 2.2) to linear light, an exposure gain of ``2 ** stops``;
2. a Gaussian blur of ``sigma`` px (the lens's point-spread function), in linear light;
3. back to sRGB (clipped), Gaussian sensor noise of ``noise`` 8-bit levels, optional JPEG;

and tracks each blur level's clip with its own 2D tracker (a 2D-only frame processor). On
frames where a band is ``visible`` and ``detected``, against the renderer's truth corners, it
reports per band the signed biases (means over frames):

* ``width``: the mean of the two ends' corner distances |c0 c1| and |c3 c2|, px and % of it;
* ``length``: the distance between the two ends' midpoints, px and % of it;
* per corner, ``along``: the error along the band's true axis, positive toward the distal end
  (c2, c3 positive: the band looks shorter), and ``across``: positive outward (the band looks
  wider), px and % of the length and the width.

The result is an :class:`EdgesBench`, whose JSON (:func:`lapsight.bench.results.to_json`) has
the keys this benchmark has always written.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from lapsight.bench.stats import machine
from lapsight.colors import PRESETS
from lapsight.processing import FrameProcessor
from lapsight.rig import Rig
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import Scenario, build
from lapsight.synthetic.scene import SceneConfig, default_rig
from lapsight.tracking.tracker import DETECTED

SIGMAS_PX = (0.0, 0.3, 0.6, 0.9, 1.2)
GAMMA = 2.2
_SCENE = SceneConfig()
TAPE_DIAMETER_MM = 5.2  # the band's outer diameter in the rendered scene (tape over the shaft)


@dataclass(frozen=True, slots=True)
class Lighting:
    """One lighting of the scene: light direction (toward the light, box frame), ambient and
    diffuse shares, an exposure gain in stops, and the band colours (left, right; presets of
    :data:`lapsight.colors.PRESETS`)."""

    name: str
    light_dir: tuple[float, float, float] = _SCENE.light_dir
    ambient: float = _SCENE.ambient
    diffuse: float = _SCENE.diffuse
    stops: float = 0.0
    colors: tuple[str, str] = ("blue", "green")


Corners = tuple[float, float, float, float]  # one value per corner, c0..c3


@dataclass(frozen=True, slots=True)
class BandErrors:
    """One band's errors in one frame (:func:`band_errors`), raw pixels."""

    width: float  # measured minus true width
    length: float  # measured minus true length
    true_width: float
    true_length: float
    along: np.ndarray  # (4,) per corner, along the true axis (+ toward the distal end)
    across: np.ndarray  # (4,) per corner, across it (+ outward)


@dataclass(frozen=True, slots=True)
class BandBias:
    """The signed biases (means) of one band over its frames, px and % (of the true width for
    width and across, of the true length for length and along), with standard errors (the
    corners': the largest over corners and both directions; NaN from a single frame)."""

    frames: int
    true_width_px: float
    true_length_px: float
    width_bias_px: float
    width_bias_pct: float
    width_se_px: float
    length_bias_px: float
    length_bias_pct: float
    length_se_px: float
    along_bias_px: Corners
    along_bias_pct: Corners
    across_bias_px: Corners
    across_bias_pct: Corners
    corner_se_px: float
    corner_error_median_px: float


@dataclass(frozen=True, slots=True)
class EdgeSetup:
    """One set-up measured: its resolution ("1280x720") and lighting, and per blur sigma
    ("0.6") and band the biases (None: the band was never detected where visible)."""

    resolution: str
    lighting: Lighting
    by_sigma: dict[str, dict[str, BandBias | None]]


@dataclass(frozen=True, slots=True)
class WorstBias:
    """The largest absolute biases over every set-up, sigma and band (corners: over c0..c3)."""

    width_bias_px: float
    width_bias_pct: float
    length_bias_px: float
    length_bias_pct: float
    along_bias_px: float
    across_bias_px: float


@dataclass(frozen=True, slots=True)
class EdgesBench:
    """``lapsight bench edges``'s result: its settings, every set-up, and the worst biases."""

    benchmark: str
    scenario: str
    tape_diameter_mm: float
    noise_levels: float  # the sensor noise's standard deviation, 8-bit levels
    jpeg_quality: int | None  # None: no JPEG (written as null)
    conventions: dict[str, str]  # the signs and units, spelt out for the JSON's reader
    machine: dict[str, object]
    results: tuple[EdgeSetup, ...]
    worst: WorstBias


LIGHTINGS = (
    Lighting("default"),
    Lighting("light from the left", light_dir=(-0.7, -0.2, 0.68)),
    Lighting("light from the right", light_dir=(0.75, 0.1, 0.65)),
    Lighting("low light from the front", light_dir=(0.1, -0.85, 0.5)),
    Lighting("flat (ambient 0.7)", ambient=0.7, diffuse=0.3),
    Lighting("hard (ambient 0.15)", ambient=0.15, diffuse=0.85),
    Lighting("+1 stop", stops=1.0),
    Lighting("-1 stop", stops=-1.0),
    Lighting("yellow / red", colors=("yellow", "red")),
    Lighting("orange / purple", colors=("orange", "purple")),
)

_TO_LIN = ((np.arange(256, dtype=np.float32) / 255.0) ** GAMMA).astype(np.float32)
_LUT_N = 4096
_TO_SRGB = (np.linspace(0.0, 1.0, _LUT_N) ** (1.0 / GAMMA) * 255.0).astype(np.float32)


def optics(
    image: np.ndarray,
    sigma: float,
    stops: float,
    noise: float,
    rng: np.random.Generator,
    jpeg_quality: int | None = None,
) -> np.ndarray:
    """``image`` (H, W, 3) uint8 sRGB through the lens and sensor: exposure ``2 ** stops`` and a
    Gaussian blur of ``sigma`` px in linear light, back to sRGB, Gaussian noise of ``noise``
    8-bit levels, then JPEG at ``jpeg_quality`` (None: none). Returns uint8 (H, W, 3)."""
    lin = _TO_LIN[image]
    if stops:
        lin *= np.float32(2.0**stops)
    if sigma > 0:
        lin = cv2.GaussianBlur(lin, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    i = np.clip(lin * (_LUT_N - 1) + 0.5, 0, _LUT_N - 1).astype(np.int32)
    out = _TO_SRGB[i]
    if noise > 0:
        out += rng.normal(0.0, noise, out.shape).astype(np.float32)
    img = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    if jpeg_quality is not None:
        _ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img


def edge_rig(width: int, height: int, colors: tuple[str, str] = ("blue", "green")) -> Rig:
    """The default rig at ``width`` x ``height`` with a band of TAPE_DIAMETER_MM and the given
    colour presets (left, right)."""
    rig = default_rig(width, height)
    instruments = []
    for ins, color in zip(rig.instruments, colors, strict=True):
        low, high = PRESETS[color]
        marker = dataclasses.replace(
            ins.marker, hsv_low=low, hsv_high=high, color=color, diameter_mm=TAPE_DIAMETER_MM
        )
        instruments.append(dataclasses.replace(ins, marker=marker))
    return dataclasses.replace(rig, instruments=tuple(instruments))


def band_errors(measured: np.ndarray, truth: np.ndarray) -> BandErrors:
    """One band's errors, measured corners (4, 2) against the truth (4, 2), raw pixels: width
    and length differences (px) and the true width and length, and per corner the error along
    the true axis (toward the distal end) and across it (outward), (4,) px each."""
    mid_d, mid_p = 0.5 * (truth[0] + truth[1]), 0.5 * (truth[2] + truth[3])
    u = mid_d - mid_p
    length = float(np.linalg.norm(u))
    u /= length
    err = measured - truth
    along = err @ u
    out_dir = truth - np.array([mid_d, mid_d, mid_p, mid_p])
    out_dir -= np.outer(out_dir @ u, u)
    out_dir /= np.linalg.norm(out_dir, axis=1, keepdims=True)
    across = np.einsum("ij,ij->i", err, out_dir)

    def widths(c: np.ndarray) -> float:
        return 0.5 * float(np.linalg.norm(c[0] - c[1]) + np.linalg.norm(c[3] - c[2]))

    def lengths(c: np.ndarray) -> float:
        return float(np.linalg.norm(0.5 * (c[0] + c[1]) - 0.5 * (c[2] + c[3])))

    return BandErrors(
        width=widths(measured) - widths(truth),
        length=lengths(measured) - lengths(truth),
        true_width=widths(truth),
        true_length=length,
        along=along,
        across=across,
    )


def _corners(a: np.ndarray) -> Corners:
    return float(a[0]), float(a[1]), float(a[2]), float(a[3])


def _summary(rows: list[BandErrors]) -> BandBias | None:
    """The signed biases (means) over a band's frames, px and %, with their standard errors."""
    if not rows:
        return None
    w = np.array([r.width for r in rows])
    ln = np.array([r.length for r in rows])
    tw = np.array([r.true_width for r in rows])
    tl = np.array([r.true_length for r in rows])
    along = np.array([r.along for r in rows])
    across = np.array([r.across for r in rows])
    n = len(rows)

    def se(a: np.ndarray) -> float:
        return float(a.std(axis=0, ddof=1).max() / np.sqrt(n)) if n > 1 else float("nan")

    return BandBias(
        frames=n,
        true_width_px=float(tw.mean()),
        true_length_px=float(tl.mean()),
        width_bias_px=float(w.mean()),
        width_bias_pct=float(100 * (w / tw).mean()),
        width_se_px=se(w),
        length_bias_px=float(ln.mean()),
        length_bias_pct=float(100 * (ln / tl).mean()),
        length_se_px=se(ln),
        along_bias_px=_corners(along.mean(axis=0)),
        along_bias_pct=_corners(100 * (along / tl[:, None]).mean(axis=0)),
        across_bias_px=_corners(across.mean(axis=0)),
        across_bias_pct=_corners(100 * (across / tw[:, None]).mean(axis=0)),
        corner_se_px=max(se(along), se(across)),
        corner_error_median_px=float(
            np.median(np.hypot(along, across).ravel()) if n else float("nan")
        ),
    )


def frame_times(
    scenario: Scenario, name: str, frames: int, segments: int, fps: float
) -> list[np.ndarray]:
    """``segments`` runs of consecutive frames at ``fps``, ``frames`` in all, spread evenly over
    the time instrument ``name`` moves (its box-edges events; parked, it would repeat one pose,
    and one pose's background texture, in every frame of the run)."""
    spans = [(iv.start_s, iv.end_s) for iv in scenario.events if iv.label.startswith(f"{name}:")]
    if not spans:
        spans = [(0.0, scenario.duration_s)]
    per = max(frames // segments, 3)
    total = sum(b - a for a, b in spans)
    out = []
    for k in range(segments):
        at = (k + 0.5) * total / segments  # the k-th point of the moving time, in order
        for a, b in spans:
            if at <= b - a:
                start = min(a + at, max(b - per / fps, a))
                out.append(start + np.arange(per) / fps)
                break
            at -= b - a
    return out


def measure(
    width: int,
    height: int,
    lighting: Lighting,
    sigmas: Sequence[float] = SIGMAS_PX,
    frames: int = 200,
    segments: int = 8,
    noise: float = _SCENE.noise_sigma,
    jpeg_quality: int | None = None,
    seed: int = 0,
    progress: Callable[[str], None] = lambda s: None,
) -> dict[str, dict[str, BandBias | None]]:
    """Per blur sigma and band, the biases of one set-up: {"sigma": {band: summary}}, each band
    over ``frames`` frames of its own moves (:func:`frame_times`)."""
    rig = edge_rig(width, height, lighting.colors)
    scene = SceneConfig(
        light_dir=lighting.light_dir,
        ambient=lighting.ambient,
        diffuse=lighting.diffuse,
        noise_sigma=0.0,
    )
    renderer = Renderer(rig, scene, seed=seed)
    scenario = build("box-edges", rig, seed)
    fps = 25.0
    rng_render = np.random.default_rng(seed)
    rows: dict[float, dict[str, list[BandErrors]]] = {
        s: {i.name: [] for i in rig.instruments} for s in sigmas
    }
    for name in rows[sigmas[0]]:
        runs = frame_times(scenario, name, frames, segments, fps)
        for k, times in enumerate(runs):
            progress(f"{width}x{height} {lighting.name}, {name}: run {k + 1}/{len(runs)}")
            trackers = {s: FrameProcessor(rig, estimator=None).track for s in sigmas}
            rngs = {s: np.random.default_rng([seed, k, int(1000 * s)]) for s in sigmas}
            for t in times:
                clean, truths = renderer.render(scenario.poses_at(float(t)), rng=rng_render)
                tr = next(x for x in truths if x.name == name)
                for s in sigmas:
                    img = optics(clean, s, lighting.stops, noise, rngs[s], jpeg_quality)
                    ob = next(o for o in trackers[s](img, float(t)) if o.instrument == name)
                    if (
                        ob.status == DETECTED
                        and tr.visibility == "visible"
                        and np.isfinite(tr.corners_px).all()
                    ):
                        rows[s][name].append(band_errors(ob.corners_px, tr.corners_px))
    return {f"{s:g}": {name: _summary(r) for name, r in by.items()} for s, by in rows.items()}


def bench_edges(
    resolutions: Sequence[tuple[int, int]] = ((1280, 720),),
    lightings: Sequence[Lighting] = LIGHTINGS,
    sigmas: Sequence[float] = SIGMAS_PX,
    frames: int = 200,
    lighting_sigmas: Sequence[float] = (0.0, 0.6, 1.2),
    lighting_frames: int = 80,
    large_frames: int = 40,
    noise: float = _SCENE.noise_sigma,
    jpeg_quality: int | None = None,
    seed: int = 0,
    progress: Callable[[str], None] = lambda s: None,
    segments: int = 8,
) -> EdgesBench:
    """The whole benchmark: at the first resolution, every sigma under the default lighting
    (``frames`` frames) and ``lighting_sigmas`` under every other lighting (``lighting_frames``);
    at the other resolutions, ``lighting_sigmas`` under the default lighting (``large_frames``).
    Each band's frames come in ``segments`` runs (:func:`frame_times`; fewer make a small run
    cheaper: a 2D tracker per run and sigma)."""
    cv2.setNumThreads(1)
    results: list[EdgeSetup] = []
    for r, (w, h) in enumerate(resolutions):
        for j, lighting in enumerate(lightings):
            if r > 0 and j > 0:
                break
            first = j == 0
            if r == 0:
                sig, n = (sigmas, frames) if first else (lighting_sigmas, lighting_frames)
            else:
                sig, n = lighting_sigmas, large_frames
            res = measure(
                w, h, lighting, sig, n, segments, noise=noise, jpeg_quality=jpeg_quality,
                seed=seed, progress=progress,
            )  # fmt: skip
            results.append(EdgeSetup(resolution=f"{w}x{h}", lighting=lighting, by_sigma=res))
    return EdgesBench(
        benchmark="edges",
        scenario="box-edges",
        tape_diameter_mm=TAPE_DIAMETER_MM,
        noise_levels=noise,
        jpeg_quality=jpeg_quality,
        conventions={
            "width": "mean of |c0 c1| and |c3 c2| minus the truth's",
            "length": "distance between the ends' midpoints minus the truth's",
            "along": "per corner (c0..c3), error along the true axis, + toward the distal end",
            "across": "per corner, error across the axis, + outward",
            "pct": "of the true width (width, across) or length (length, along)",
        },
        machine=machine(),
        results=tuple(results),
        worst=worst(results),
    )


def worst(results: Sequence[EdgeSetup]) -> WorstBias:
    """The largest absolute biases over every set-up, sigma and band of a result."""
    biases = [
        s for row in results for by in row.by_sigma.values() for s in by.values() if s is not None
    ]

    def most(values: Sequence[float]) -> float:
        return max((0.0, *(abs(v) for v in values)))  # 0 when no band was measured

    return WorstBias(
        width_bias_px=most([s.width_bias_px for s in biases]),
        width_bias_pct=most([s.width_bias_pct for s in biases]),
        length_bias_px=most([s.length_bias_px for s in biases]),
        length_bias_pct=most([s.length_bias_pct for s in biases]),
        along_bias_px=most([v for s in biases for v in s.along_bias_px]),
        across_bias_px=most([v for s in biases for v in s.across_bias_px]),
    )
