"""`lapsight synth`: render a synthetic box-trainer session (or one of the seeded variants)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.console import Console
from rich.table import Table

from lapsight.cli._console import _progress, console
from lapsight.cli._options import (
    _resolution,
)

if TYPE_CHECKING:
    pass


_SYNTH_EPILOG = """\b
Scenarios:
  box-edges  the seed paper's robot validation: one tip at a time follows the 12
             edges of four boxes (small, thin, large, large-thin), left then right
             hand, at robot-like speed; robot.csv holds the path at 125 Hz
  suturing   both hands, minimum-jerk moves with tremor, a crossing that hides
             the left band, a thread wound over it, and an exit from the view
  static     both instruments still (calibration and noise tests)
  sweep      both tips swept around their halves of the box, near and far, high
             and low, touching the pad three times (held still 1 s each), 16 s:
             the clip `lapsight calibrate trocars` needs

\b
Variants (--variant N, any N >= 0; the benchmark uses 0-23, --list-variants
shows them): seeded box trainers that vary what real ones vary: fisheye or
pinhole lens with real-looking distortion, 640x480 to 1920x1080, 70-150 deg
field of view, camera height and tilt, trocars in the side walls, the front
wall or the lid, band length and tip offset, tape 0-0.3 mm thick over the
shaft, pad and tape colours, one or two lights with shadows, optical blur,
exposure, gamma, white balance, noise, JPEG, and in a third of them a peg and
a ring of each band's colour on the pad. A variant has its own image size,
JPEG quality and seed; its box-edges (the default scenario) traces boxes
scaled to its pad, for at least 60 s.

\b
Writes DIR/video.avi (Motion-JPEG), DIR/rig.toml (with the true camera pose),
DIR/truth.csv, DIR/robot.csv and DIR/preview.png. With --variant, rig.toml is
the rig a careful user would write (no camera pose, the shaft's diameter, the
true trocars and band sizes, measured colours) and DIR/truth.toml holds the
exact truth (pose, trocars, band diameter, light, optics, distractors).
Formats: docs/formats.md.
"""


@click.command(epilog=_SYNTH_EPILOG)
@click.option(
    "--scenario",
    type=click.Choice(["box-edges", "suturing", "static", "sweep"]),
    default=None,
    help="Which session to render.  [default: suturing; box-edges with --variant]",
)
@click.option(
    "--variant",
    type=click.IntRange(min=0),
    default=None,
    help="Render seeded variant N of the box trainer (camera, lens, trocars, tape, light, "
    "optics, distractors) instead of the default one; see --list-variants.",
)
@click.option(
    "--list-variants",
    is_flag=True,
    help="Print the table of variants 0-23 (what each one draws) and exit.",
)
@click.option(
    "--distractors/--no-distractors",
    default=None,
    help="With --variant: put a peg and a ring of each band's colour on the pad, or none "
    "(default: the variant's own choice).",
)
@click.option(
    "--resolution",
    default="1920x1080",
    show_default=True,
    callback=_resolution,
    help="Image size WIDTHxHEIGHT in pixels; the lens (field of view) stays the same.",
)
@click.option(
    "--fps",
    type=click.FloatRange(1, 240),
    default=25.0,
    show_default=True,
    help="Frames per second of the camera.",
)
@click.option(
    "--jpeg-quality",
    type=click.IntRange(1, 100),
    default=85,
    show_default=True,
    help="JPEG quality of each frame (1 smallest .. 100 best), as a camera stream.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of every random choice (targets, tremor, texture, noise): same seed, same bytes.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Render only the first N seconds of the scenario.",
)
@click.option(
    "--motion-blur",
    type=click.FloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="Exposure time as a share of the frame period (0 = no motion blur).",
)
@click.option(
    "--preview/--no-preview",
    default=True,
    show_default=True,
    help="Write preview.png, a contact sheet of frames with the truth corners.",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder to write the session into (created if missing).  [required]",
)
@click.pass_context
def synth(
    ctx: click.Context,
    scenario: str | None,
    variant: int | None,
    list_variants: bool,
    distractors: bool | None,
    resolution: tuple[int, int],
    fps: float,
    jpeg_quality: int,
    seed: int,
    seconds: float | None,
    motion_blur: float,
    preview: bool,
    out_dir: Path | None,
) -> None:
    """Render a synthetic box-trainer session with exact ground truth.

    A ray-casting renderer un-projects every pixel through the rig's camera model and
    intersects it with the box, the textured pad and both instruments (shaft, tape band,
    jaws), with shading, shadows, vignetting, sensor noise, optional motion blur, a suture
    thread, and JPEG compression. --variant N renders one of the seeded variants instead.
    """
    from click.core import ParameterSource

    from lapsight.synthetic.session import SynthOptions, variant_options

    if list_variants:
        _print_variant_table()
        return
    if out_dir is None:
        raise click.UsageError("Missing option '--out': the folder to write the session into.")
    if variant is None:
        if distractors is not None:
            raise click.UsageError(
                "--distractors/--no-distractors go with --variant N (the default box trainer "
                "has none)"
            )
        opts = SynthOptions(
            scenario=scenario or "suturing",
            width=resolution[0],
            height=resolution[1],
            fps=fps,
            jpeg_quality=jpeg_quality,
            seed=seed,
            seconds=seconds,
            motion_blur=motion_blur,
            preview=preview,
        )
        result = _run_synth(out_dir, opts)
        _print_synth_summary(result)
        return
    from lapsight.synthetic.variants import draw_variant

    v = draw_variant(variant, distractors=distractors)
    own = {
        "resolution": f"{v.resolution[0]}x{v.resolution[1]}",
        "jpeg_quality": str(v.jpeg_quality),
        "seed": str(v.seed),
    }
    for name, value in own.items():
        if ctx.get_parameter_source(name) not in (ParameterSource.DEFAULT, None):
            flag = "--" + name.replace("_", "-")
            raise click.UsageError(
                f"{flag} cannot be used with --variant: variant {variant} has its own "
                f"({flag.lstrip('-')} {value}); leave {flag} out, or render the default box "
                "trainer without --variant"
            )
    opts = variant_options(
        v,
        scenario or "box-edges",
        fps=fps,
        seconds=seconds,
        motion_blur=motion_blur,
        preview=preview,
    )
    console.print(v.description, highlight=False)
    result = _run_synth(out_dir, opts, v)
    _print_synth_summary(result)


def _print_variant_table() -> None:
    from lapsight.synthetic.variants import (
        BENCHMARK_VARIANTS,
        draw_variant,
        variant_summary,
    )

    rows = [variant_summary(draw_variant(n)) for n in range(BENCHMARK_VARIANTS)]
    table = Table(
        title="lapsight synth --variant N: the benchmark's variants (trocars: where, how far "
        "from the pad's centre and how high; bands: colour, length + tip offset, on the shaft's "
        "diameter, mm)",
        title_justify="left",
        box=box.SIMPLE,
    )
    for col in rows[0]:
        left = col in ("camera", "trocars", "bands")
        table.add_column(col, justify="left" if left else "right", no_wrap=True)
    for row in rows:
        table.add_row(*row.values())
    # The table is wide: never wrap it to an 80-column pipe.
    Console(width=max(console.width, 240), markup=False).print(table)


def _run_synth(out_dir: Path, opts, variant=None):
    from lapsight.synthetic.session import write_session

    with _progress() as bar:
        what = opts.scenario if variant is None else f"variant {variant.number} {opts.scenario}"
        task = bar.add_task(f"rendering {what}", total=None)

        def on_frame(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        return write_session(out_dir, opts, progress=on_frame, variant=variant)


def _print_synth_summary(result) -> None:
    import numpy as np

    table = Table(title=f"{result.frames} frames, {result.duration_s:.1f} s", title_justify="left")
    table.add_column("instrument")
    states = ("visible", "partial", "occluded", "out_of_view")
    for s in states:
        table.add_column(s, justify="right")
    for name, counts in result.visibility.items():
        table.add_row(name, *(str(counts.get(s, 0)) for s in states))
    console.print(table)
    ms = np.asarray(result.render_ms)
    console.print(
        f"render: median {np.median(ms):.1f} ms/frame, p95 "
        f"{np.percentile(ms, 95):.1f} ms (one core, JPEG encoding excluded)"
    )
    for key, path in result.files.items():
        console.print(f"  {key:10s} {path}")
