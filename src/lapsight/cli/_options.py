"""The options more than one command takes, each defined once."""

from __future__ import annotations

from pathlib import Path

import click

from lapsight.cli._console import console


def _resolution(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(
            f"expected WIDTHxHEIGHT in pixels, e.g. 1920x1080, got {value!r}"
        ) from None
    if w < 16 or h < 16:
        raise click.BadParameter(f"the image must be at least 16x16 pixels, got {value!r}")
    return w, h


_cache_option = click.option(
    "--cache",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("benchmarks/cache"),
    show_default=True,
    help="Where the rendered sessions are kept between runs.",
)


def _json_option(name: str):
    """``--json PATH``, by default benchmarks/results/NAME.json."""
    return click.option(
        "--json",
        "json_path",
        type=click.Path(dir_okay=False, path_type=Path),
        default=Path(f"benchmarks/results/{name}.json"),
        show_default=True,
        help="Where to write the results as JSON.",
    )


def _rig_option(help_: str):
    return click.option(
        "--rig",
        "rig_path",
        type=click.Path(dir_okay=False, path_type=Path),
        required=True,
        help=help_,
    )


def _db_option(f):
    return click.option(
        "--db",
        "db_path",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="The sessions database (default: $LAPSIGHT_DB, else sessions.sqlite in the user "
        "data folder).",
    )(f)


def _write_json(path: Path, result: dict) -> None:
    """Write a benchmark's result as JSON; an unwritable path is a clear error."""
    import json

    from lapsight.sinks.outputs import writing

    with writing(path, "results", "--json"):
        path.write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"JSON: {path}")


_video_option = click.option(
    "--video", required=True, help="A video, image folder or camera of the set-up."
)
_out_rig_option = click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the updated rig here instead of over --rig.",
)


def _first_frames(video: str, n: int) -> list:
    from lapsight.sources.video import FrameSource

    frames = []
    with FrameSource(video) as src:
        for fr in src:
            if fr.image is not None:
                frames.append(fr.image)
            if len(frames) >= n:
                break
    if not frames:
        from lapsight.errors import SourceError

        raise SourceError(f"{video}: no frame could be decoded")
    return frames
