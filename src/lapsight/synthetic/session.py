"""Render a whole synthetic session to a folder: video.avi, rig.toml, truth.csv, robot.csv and a
preview contact sheet (docs/formats.md, "The synthetic session folder"); for a variant
(:mod:`lapsight.synthetic.variants`) also truth.toml, and rig.toml is then the user's rig
(no camera pose, the shaft's diameter) rather than the rig the video was rendered with."""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lapsight.errors import OutputError
from lapsight.formats import RobotWriter, TruthWriter
from lapsight.rig import Rig, save_rig
from lapsight.synthetic.render import Renderer
from lapsight.synthetic.scenarios import Scenario, build
from lapsight.synthetic.scene import SceneConfig, default_rig
from lapsight.synthetic.variants import Variant, truth_toml

ROBOT_RATE_HZ = 125.0
BLUR_SAMPLES = 5
PREVIEW_TILES = 6


@dataclass(frozen=True, slots=True)
class SynthOptions:
    """What ``lapsight synth`` renders: scenario, image size (px), frame rate (Hz), JPEG quality
    (1..100), seed, optional cut (s), motion blur as the exposure's share of the frame period."""

    scenario: str = "suturing"
    width: int = 1920
    height: int = 1080
    fps: float = 25.0
    jpeg_quality: int = 85
    seed: int = 0
    seconds: float | None = None
    motion_blur: float = 0.0
    preview: bool = True

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"resolution must be at least 16x16, got {self.width}x{self.height}")
        if not 0 < self.fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000], got {self.fps}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"JPEG quality must be 1..100, got {self.jpeg_quality}")
        if self.seconds is not None and self.seconds <= 0:
            raise ValueError(f"seconds must be positive, got {self.seconds}")
        if not 0.0 <= self.motion_blur <= 1.0:
            raise ValueError(
                f"motion blur is a share of the frame period, 0..1, got {self.motion_blur}"
            )


@dataclass
class SynthResult:
    """What was written and what it contains."""

    out_dir: Path
    files: dict[str, Path]
    frames: int
    duration_s: float
    visibility: dict[str, Counter] = field(default_factory=dict)
    render_ms: list[float] = field(default_factory=list)
    events: list = field(default_factory=list)


def _check_writable(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"{out_dir}: cannot create the output folder ({exc.strerror}); choose another --out"
        ) from exc
    if not os.access(out_dir, os.W_OK):
        raise OutputError(f"{out_dir}: the output folder is not writable; choose another --out")


def variant_options(
    variant: Variant,
    scenario: str = "box-edges",
    fps: float = 25.0,
    seconds: float | None = None,
    motion_blur: float = 0.0,
    preview: bool = True,
) -> SynthOptions:
    """The options that render ``variant``: its image size, JPEG quality and seed."""
    w, h = variant.resolution
    return SynthOptions(
        scenario=scenario,
        width=w,
        height=h,
        fps=fps,
        jpeg_quality=variant.jpeg_quality,
        seed=variant.seed,
        seconds=seconds,
        motion_blur=motion_blur,
        preview=preview,
    )


def write_session(
    out_dir: str | os.PathLike,
    options: SynthOptions,
    rig: Rig | None = None,
    scene: SceneConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    variant: Variant | None = None,
) -> SynthResult:
    """Render ``options.scenario`` into ``out_dir``. ``progress(done, total)`` is called per frame.

    Frame i shows the scene at t = i / fps (mid-exposure when blurred). With ``variant`` (and no
    ``rig`` or ``scene``) the variant is rendered with its true rig and scene, the scenario
    fitted to its pad; rig.toml gets its user rig and truth.toml the rest (``options`` from
    :func:`variant_options`)."""
    out = Path(out_dir)
    _check_writable(out)
    files = {
        "video": out / "video.avi",
        "rig": out / "rig.toml",
        "truth": out / "truth.csv",
        "robot": out / "robot.csv",
    }
    user_rig = None
    if variant is not None:
        if rig is not None or scene is not None:
            raise ValueError("give a variant or a rig and scene, not both")
        if (options.width, options.height) != variant.resolution:
            w, h = variant.resolution
            raise ValueError(
                f"variant {variant.number} is {w}x{h} pixels, but the options ask for "
                f"{options.width}x{options.height}: use variant_options()"
            )
        rig, scene, user_rig = variant.true_rig, variant.scene, variant.user_rig
    rig = rig or default_rig(options.width, options.height, source=str(files["rig"]))
    save_rig(user_rig or rig, files["rig"])
    scenario = build(options.scenario, rig, options.seed, fitted=variant is not None)
    if options.seconds is not None:
        scenario = scenario.truncated(options.seconds)
    n_frames = max(1, int(np.floor(scenario.duration_s * options.fps + 1e-9)))
    renderer = Renderer(rig, scene, seed=options.seed)
    rng = np.random.default_rng(options.seed + 1)

    writer = cv2.VideoWriter(
        str(files["video"]),
        cv2.CAP_OPENCV_MJPEG,
        cv2.VideoWriter.fourcc(*"MJPG"),
        options.fps,
        (rig.camera.width, rig.camera.height),
    )
    if not writer.isOpened():
        raise OutputError(f"{files['video']}: cannot open the video for writing")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, options.jpeg_quality)

    preview_at = set(np.linspace(0, n_frames - 1, PREVIEW_TILES).round().astype(int).tolist())
    preview_at |= _event_frames(scenario, options.fps, n_frames)
    previews: list[tuple[int, np.ndarray, list]] = []
    result = SynthResult(out, files, n_frames, n_frames / options.fps)
    result.visibility = {ins.name: Counter() for ins in rig.instruments}
    result.events = [ev for ev in scenario.events if ev.start_s < result.duration_s]
    with TruthWriter(files["truth"]) as truth:
        try:
            for i in range(n_frames):
                t = i / options.fps
                t0 = time.perf_counter()
                blur = None
                if options.motion_blur > 0:
                    half = 0.5 * options.motion_blur / options.fps
                    blur = [
                        scenario.poses_at(t + dt) for dt in np.linspace(-half, half, BLUR_SAMPLES)
                    ]
                frame, truths = renderer.render(
                    scenario.poses_at(t), scenario.thread_at(t), rng, blur
                )
                result.render_ms.append((time.perf_counter() - t0) * 1e3)
                writer.write(frame)
                for tr in truths:
                    truth.write(i, t, tr.name, tr.tip_mm, tr.visibility, tr.corners_px)
                    result.visibility[tr.name][tr.visibility] += 1
                if options.preview and i in preview_at:
                    previews.append((i, frame.copy(), truths))
                if progress:
                    progress(i + 1, n_frames)
        finally:
            writer.release()

    with RobotWriter(files["robot"]) as robot:
        # Rows sorted by time, then by instrument in rig order.
        times = np.arange(0.0, result.duration_s, 1.0 / ROBOT_RATE_HZ)
        names = [ins.name for ins in rig.instruments]
        xyz = np.stack([scenario.tip_positions(n, times) for n in names], axis=1)
        robot.write_many(
            np.repeat(times, len(names)), np.tile(np.array(names), times.size), xyz.reshape(-1, 3)
        )
    if options.preview and previews:
        files["preview"] = out / "preview.png"
        cv2.imwrite(str(files["preview"]), contact_sheet(previews, options.fps))
    if variant is not None:
        files["truth_toml"] = out / "truth.toml"
        session = {
            "scenario": options.scenario,
            "fps": float(options.fps),
            "frames": n_frames,
            "duration_s": float(result.duration_s),
            "jpeg_quality": options.jpeg_quality,
            "motion_blur": float(options.motion_blur),
            "seed": options.seed,
        }
        _write_text(files["truth_toml"], truth_toml(variant, session))
    return result


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from exc


def _event_frames(scenario: Scenario, fps: float, n_frames: int) -> set[int]:
    """Frames in the middle of each labelled event (crossing, exit, thread) for the preview."""
    out = set()
    for ev in scenario.events:
        if ev.label.startswith(("crossing", "exit", "thread")):
            i = round(0.5 * (ev.start_s + ev.end_s) * fps)
            if 0 <= i < n_frames:
                out.add(i)
    return out


def contact_sheet(
    previews: list[tuple[int, np.ndarray, list]], fps: float, tile_width: int = 480
) -> np.ndarray:
    """Tiles of frames with the truth corners (c0 red ... c3 yellow), visibility and time."""
    colors = [(0, 0, 255), (0, 160, 255), (0, 255, 255), (255, 255, 0)]
    tiles = []
    for i, frame, truths in sorted(previews, key=lambda p: p[0]):
        img = frame.copy()
        for tr in truths:
            c = tr.corners_px
            ok = np.isfinite(c).all(axis=1)
            if ok.all():
                cv2.polylines(
                    img,
                    [np.round(c * 16).astype(np.int32)],
                    True,
                    (255, 255, 255),
                    1,
                    cv2.LINE_AA,
                    shift=4,
                )
            for k in np.flatnonzero(ok):
                cv2.circle(
                    img,
                    (round(c[k, 0]), round(c[k, 1])),
                    max(3, img.shape[1] // 400),
                    colors[k],
                    -1,
                    cv2.LINE_AA,
                )
        s = tile_width / img.shape[1]
        img = cv2.resize(img, (tile_width, round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)
        label = f"frame {i}  t={i / fps:.2f}s  " + "  ".join(
            f"{tr.name}: {tr.visibility}" for tr in truths
        )
        cv2.rectangle(img, (0, 0), (tile_width, 18), (0, 0, 0), -1)
        cv2.putText(
            img, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
        )
        tiles.append(img)
    cols = 3
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(len(tiles) // cols)]
    return np.vstack(rows)
