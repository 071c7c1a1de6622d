"""`lapsight calibrate camera|pose|trocars`: the set-up from video."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich.table import Table

from lapsight.cli._console import _label, _progress, console, err_console
from lapsight.cli._options import (
    _first_frames,
    _out_rig_option,
    _rig_option,
    _video_option,
)
from lapsight.cli.rig import colors

if TYPE_CHECKING:
    from lapsight.rig import CameraModelName


@click.group()
def calibrate() -> None:
    """Calibrate a set-up: camera intrinsics, the box's pose, the trocars, the colours.

    `calibrate colors` is `lapsight colors` under its other name."""


# All four set-up steps from video under one group; `lapsight colors` stays as it was.
calibrate.add_command(colors)


_CALIBRATE_CAMERA_EPILOG = """\b
Good views: 10 to 40 of them, the whole board (with its white border) in
sight and sharp, tilted up to about 45 degrees both ways, at several
distances, and spread over the whole image, its corners included (that is
where a fisheye's distortion shows). Print the board flat and rigid.

\b
Views it cannot use are dropped and listed with the reason: the board not
found; another image size; a view whose error is over 3 x the median and
over 1 px (then it calibrates again without it); a view OpenCV's calibration
fails with. Fewer than 3 usable views is an error (exit code 1).

\b
With --rig: writes model, width, height, K and D into the rig's [camera]
(docs/formats.md); the pad and the instruments stay. A camera pose (rvec,
tvec) made with the old intrinsics is removed.
Without --rig: writes a camera file (--out camera.toml), a rig's [camera]
table alone; 'lapsight rig init --camera camera.toml --out rig.toml' makes a
starting rig from it.
"""


def _board_size(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    from lapsight.calibration.camera import Board, CalibrationError

    try:
        board = Board.parse(value)
    except CalibrationError as exc:
        raise click.BadParameter(str(exc)) from None
    return board.pattern_size


@calibrate.command("camera", epilog=_CALIBRATE_CAMERA_EPILOG)
@click.argument("sources", nargs=-1, required=True, metavar="IMAGES... | FOLDER | VIDEO")
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The rig to write the camera into; it must exist (it also describes the pad and the "
    "instruments). Without it, --out gets a camera file.",
)
@click.option(
    "--board",
    default="9x6",
    show_default=True,
    metavar="COLSxROWS",
    callback=_board_size,
    help="The chessboard's inner corners (where four squares meet) COLSxROWS: a board of "
    "10 x 7 squares is 9x6.",
)
@click.option(
    "--square-mm",
    type=click.FloatRange(min=0, min_open=True),
    default=25.0,
    show_default=True,
    help="The side of one square in millimetres (the board's scale; K and D do not depend on it).",
)
@click.option(
    "--model",
    type=click.Choice(["fisheye", "pinhole"]),
    default=None,
    help="Camera model to fit: fisheye (cv2.fisheye, D = k1..k4) or pinhole (D = k1 k2 p1 p2 "
    "k3). Default: the rig's; without --rig, fisheye.",
)
@click.option(
    "--max-views",
    type=click.IntRange(3, 10000),
    default=40,
    show_default=True,
    help="Use at most N views, spread evenly over the video's frames (or the images).",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="With --rig: write the updated rig here instead of over --rig. Without --rig: the "
    "camera file to write (e.g. camera.toml).",
)
def calibrate_camera_cmd(
    sources: tuple[str, ...],
    rig_path: Path | None,
    board: tuple[int, int],
    square_mm: float,
    model: CameraModelName | None,
    max_views: int,
    out_path: Path | None,
) -> None:
    """Calibrate the camera's intrinsics K and distortion D from views of a chessboard, and
    write them into the rig (--rig), or into a camera file of their own (--out camera.toml).

    The views are image files, a folder of images or a video. It finds the board's corners to
    sub-pixel in each view, calibrates with OpenCV, and prints every view's RMS reprojection
    error (pixels), what it dropped and why, and the result.
    """
    from lapsight.calibration import camera as cc
    from lapsight.rig import save_camera, save_rig

    if rig_path is None:
        camera_out = _camera_file_target(out_path)
    elif not rig_path.exists():
        from lapsight.errors import RigError

        raise RigError(
            f"{rig_path}: no such rig file; to calibrate the camera alone leave --rig out and "
            "write a camera file (--out camera.toml), then make a starting rig from it with "
            "'lapsight rig init --camera camera.toml --out rig.toml'; or start from the rig.toml "
            "that 'lapsight synth --out DIR' writes (or write one as docs/formats.md describes)"
        )
    rig_ = cc.open_rig_for_update(rig_path) if rig_path is not None else None
    board_ = cc.Board(board[0], board[1], square_mm)
    images = cc.CalibrationImages(sources, max_views)
    console.print(f"calibration views: {images.description}", highlight=False)
    views = _detect_boards(images, board_)
    default_model: CameraModelName = rig_.camera.model if rig_ is not None else "fisheye"
    result = cc.calibrate_camera(views, board_, model or default_model)
    _print_camera_calibration(result)
    if rig_ is None:
        save_camera(result.camera_config(), camera_out)
        console.print(f"[camera] written to {camera_out} (a camera file)", highlight=False)
        console.print(
            f"next: lapsight rig init --camera {camera_out} --out rig.toml (a starting rig to "
            "fill in)",
            highlight=False,
        )
        return
    assert rig_path is not None  # a rig was read from it
    update = cc.update_rig_camera(rig_, result)
    target = out_path or rig_path
    save_rig(update.rig, target)
    for note in update.notes:
        console.print(f"note: {note}", highlight=False)
    console.print(f"[camera] written to {target}", highlight=False)


def _camera_file_target(out_path: Path | None) -> Path:
    """Where ``calibrate camera`` without --rig writes its camera file: --out, which must be
    given, and must not be a rig (its pad and instruments would be lost), checked before the
    views are read."""
    import tomllib

    if out_path is None:
        raise click.UsageError(
            "give --out camera.toml to write the camera file, or --rig rig.toml to write the "
            "camera into an existing rig"
        )
    if out_path.is_file():
        try:
            tables = set(tomllib.loads(out_path.read_text(encoding="utf-8-sig")))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            tables = set()
        if tables - {"camera"}:
            from lapsight.errors import RigError

            raise RigError(
                f"{out_path}: this is a rig (it has more than a [camera] table), which a camera "
                f"file would replace: to write the camera into it give --rig {out_path}; for a "
                "camera file choose another --out"
            )
    return out_path


def _detect_boards(images, board_):
    from lapsight.calibration.camera import detect_boards

    if len(images) < 8:  # a handful of images is quick: no bar
        return detect_boards(images, board_)
    with _progress() as bar:
        task = bar.add_task("finding the board", total=len(images))

        def on_view(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return detect_boards(images, board_, on_view)


def _print_camera_calibration(result) -> None:
    import numpy as np

    table = Table(title="reprojection error per view", title_justify="left")
    table.add_column("view", overflow="fold")
    table.add_column("used")
    table.add_column("RMS px", justify="right")
    table.add_column("why dropped", overflow="fold")
    for v in result.views:
        table.add_row(
            v.name,
            "yes" if v.used else "no",
            "-" if np.isnan(v.rms_px) else f"{v.rms_px:.3f}",
            v.reason or "",
        )
    console.print(table)
    K, D = result.K, result.D
    names = (
        ("k1", "k2", "k3", "k4") if result.model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    )
    console.print(
        f"{result.model} {result.width}x{result.height} from {len(result.used_views)} of "
        f"{len(result.views)} views: RMS {result.rms_px:.3f} px\n"
        f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f} px\n"
        f"  D  " + "  ".join(f"{n} {d:.5g}" for n, d in zip(names, D, strict=True)),
        highlight=False,
    )
    for note in result.notes:
        console.print(f"note: {note}", highlight=False)


@calibrate.command("pose")
@_rig_option("The rig to find the camera pose for (its intrinsics and pad size are used).")
@_video_option
@click.option(
    "--frame",
    type=click.IntRange(min=0),
    default=None,
    help="The frame to use, from 0. Default: frame 0, or the first of frames 0-4 where the "
    "pad is found.",
)
@_out_rig_option
def calibrate_pose(rig_path: Path, video: str, frame: int | None, out_path: Path | None) -> None:
    """Find the box frame's pose from the pad's four corners and write rvec/tvec into the rig.

    The pad is found by colour (pad.hsv_low/high), its corners to a small fraction of a pixel
    on its edges, and the pose by IPPE refined on the corners' reprojection error. The camera
    must see the whole pad, from the trainee's side (the pad's near side at the bottom of the
    image). Method and conventions: docs/pose.md.
    """
    from lapsight.calibration.pad_pose import pose_from_video
    from lapsight.camera import pose_from_config
    from lapsight.pipeline import check_source_size
    from lapsight.pose import pad
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    check_source_size(video, rig_, "no pose was written")
    index, found = pose_from_video(video, rig_, frame)
    where = f"frame {index} of {video}"
    if frame is None and index > 0:
        where += f" (not in frames 0-{index - 1})" if index > 1 else " (not in frame 0)"
    _print_pad_pose(found, where)
    previous = pose_from_config(rig_.camera)
    if previous is not None:
        dc, da = pad.pose_difference(found.pose, previous)
        console.print(
            f"the rig's previous pose: camera centre {dc:.2f} mm away, rotation {da:.3f} deg apart"
        )
    if found.rms_px > pad.WARN_RMS_PX:
        err_console.print(
            _label(
                "warning:",
                "yellow",
                f"the corners fit a {rig_.pad.width_mm:g} x {rig_.pad.depth_mm:g} mm pad poorly "
                f"(RMS {found.rms_px:.2f} px): check pad.width_mm, pad.depth_mm and the camera's "
                "intrinsics",
            )
        )
    target = out_path or rig_path
    save_rig(pad.rig_with_pose(rig_, found.pose), target)
    console.print(f"pose written to {target}")


def _print_pad_pose(found, where: str) -> None:
    from lapsight.pose.pad import CORNER_NAMES

    def vec(v, digits: int) -> str:
        return "[" + ", ".join(f"{x:.{digits}f}" for x in v) + "]"

    console.print(f"pad found in {where}")
    table = Table(title="pad corners (raw image px)", title_justify="left")
    for col in ("corner", "u", "v", "reprojection error"):
        table.add_column(col, justify="left" if col == "corner" else "right")
    for name, (u, v), e in zip(CORNER_NAMES, found.corners_px, found.reprojection_px, strict=True):
        table.add_row(name, f"{u:.3f}", f"{v:.3f}", f"{e:.3f} px")
    console.print(table)
    console.print(
        f"reprojection error of the corners: RMS {found.rms_px:.3f} px, max "
        f"{found.reprojection_px.max():.3f} px"
    )
    console.print(f"rvec = {vec(found.pose.rvec, 6)} rad")
    console.print(f"tvec = {vec(found.pose.t, 3)} mm")
    console.print(
        f"camera centre {vec(found.centre_mm, 2)} mm (box frame): {found.height_mm:.2f} mm above "
        f"the pad, optical axis {found.tilt_deg:.2f} deg from vertical"
    )
    console.print(
        f"Euler angles {vec(found.euler_deg, 3)} deg: about box x, y, z from looking straight "
        "down (docs/pose.md)"
    )


@calibrate.command("trocars")
@_rig_option("The rig: camera with its pose (or the pad in view), instruments with rough trocars.")
@click.option("--video", required=True, help="A clip in which each instrument is swept around.")
@_out_rig_option
@click.option(
    "--max-frames",
    type=click.IntRange(min=1),
    default=None,
    help="Use only the first N frames of the clip.",
)
def calibrate_trocars(
    rig_path: Path, video: str, out_path: Path | None, max_frames: int | None
) -> None:
    """Estimate each instrument's insertion point (trocar_mm) and its band's effective diameter
    (band_diameter_mm: the tape over the shaft) from a sweep clip.

    Neither hangs on the band's width: in every frame the plane through the camera and the
    band's image axis contains the trocar, and the planes meet in the camera-trocar line; the
    trocar's depth on it and the band's diameter are then fitted to every frame's corners,
    the band's length (marker.length_mm, measure it with a ruler) fixing the scale, and the
    touches of the pad fixing the depth.

    \b
    Record the clip so (about 15 s; `lapsight synth --scenario sweep` renders one):
      - sweep each instrument around its half of the box, near and far, high and low;
      - on the way, touch the pad with the tip at three places or more, and hold it still
        there for a second each (the pad's plane is known from its pose: where the tip rests
        on it pins how far along its line of sight the trocar lies);
      - hold still only on the pad.
    The rig's own trocars tell the band's ends apart and start the fit: guessed within about
    2 cm is enough (measured on `bench robustness`'s variant 16: 20 mm off, its band found in
    97 % of the frames; 30 mm off, in 54-83 %).
    """
    from lapsight.calibration.trocars import trocars_from_video
    from lapsight.camera import camera_from_config, pose_from_config
    from lapsight.pipeline import check_source_size
    from lapsight.rig import load_rig, save_rig

    rig_ = load_rig(rig_path)
    check_source_size(video, rig_, "no trocar was calibrated")
    cam = camera_from_config(rig_.camera)
    pose = pose_from_config(rig_.camera)
    if pose is None:
        from lapsight.pose.pad import ensure_pose

        first = _first_frames(video, 1)
        rig_, _ = ensure_pose(rig_, first[0], cam)
        pose = pose_from_config(rig_.camera)
    assert pose is not None  # ensure_pose gave the rig a pose (or raised)
    with _progress() as bar:
        task = bar.add_task("tracking the sweep", total=None)
        found = trocars_from_video(
            video,
            rig_,
            cam,
            pose,
            progress=lambda i, n: bar.update(task, completed=i, total=n),
            max_frames=max_frames,
        )
    table = Table(title="trocars (box frame, mm)", title_justify="left")
    cols = ("instrument", "trocar x y z", "sd x y z", "was", "band mm", "frames", "touches")
    for col in (*cols, "rms px"):
        table.add_column(col, justify="right")
    new = []
    notes = []
    for est, ins in zip(found, rig_.instruments, strict=True):
        m = ins.marker
        table.add_row(
            ins.name,
            " ".join(f"{v:.1f}" for v in est.trocar_mm),
            " ".join(f"{v:.2f}" for v in est.sd_mm),
            " ".join(f"{v:.1f}" for v in ins.trocar_mm),
            f"{est.band_diameter_mm:.3f} +- {est.band_diameter_sd_mm:.3f}",
            str(est.frames),
            f"{est.touches} of {est.still_spells}",
            f"{est.rms_px:.2f}",
        )
        if est.touches < 2:
            notes.append(
                f"{ins.name}: {est.touches} touch(es) of the pad found (still spells: "
                f"{est.still_spells}); the trocar's depth along the camera's line of sight then "
                "rests on the band's width and can be centimetres off. Record the sweep again, "
                "touching the pad with the tip and holding it still for a second at three "
                "places (see --help)"
            )
        fitted = est.band_diameter_mm
        band: float | None = fitted
        if est.band_diameter_bound:
            side = "thinner than" if est.band_diameter_bound == "low" else "much thicker than"
            notes.append(
                f"{ins.name}: the band's outline asks for a band {side} tape over the rig's "
                f"{m.diameter_mm:g} mm shaft allows; the fit was held at {fitted:.2f} mm (not "
                "written), and the trocar may be millimetres off along the line of sight (check "
                "diameter_mm, length_mm and tip_offset_mm with a ruler, and the camera "
                "calibration)"
            )
            band = m.band_diameter_mm
        elif not 0.9 * m.diameter_mm <= fitted <= 1.5 * m.diameter_mm:
            notes.append(
                f"{ins.name}: the band's fitted diameter {fitted:.2f} mm is not a tape over the "
                f"rig's {m.diameter_mm:g} mm shaft; not written (check diameter_mm and "
                "length_mm: measure the band with a ruler)"
            )
            band = m.band_diameter_mm
        marker = dataclasses.replace(m, band_diameter_mm=band)
        trocar = (float(est.trocar_mm[0]), float(est.trocar_mm[1]), float(est.trocar_mm[2]))
        new.append(dataclasses.replace(ins, trocar_mm=trocar, marker=marker))
    console.print(table)
    for note in notes:
        console.print(_label("warning:", "yellow", note))
    target = out_path or rig_path
    save_rig(dataclasses.replace(rig_, instruments=tuple(new)), target)
    console.print(f"trocar_mm and band_diameter_mm written to {target}")
