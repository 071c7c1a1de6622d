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
        metavar="FILE|URL",
        default=None,
        help="The sessions database: an SQLite file, or a shared PostgreSQL server as "
        "postgresql://user:password@host/db (default: $LAPSIGHT_DB, else sessions.sqlite in "
        "the user data folder).",
    )(f)


def _write_json(path: Path, result: object) -> None:
    """Write a benchmark's result (a frozen result of :mod:`lapsight.bench.results`, or plain
    data) as JSON; an unwritable path is a clear error."""
    import json

    from lapsight.bench.results import to_json
    from lapsight.sinks.outputs import writing

    with writing(path, "results", "--json"):
        path.write_text(json.dumps(to_json(result), indent=2) + "\n")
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


def _import_options(f):
    """``--columns``, ``--units``, ``--rate``, ``--instrument``: read another tracker's
    kinematics (lapsight.formats.imports); the command gets ``importer`` (None: the file is a
    lapsight trajectory)."""

    def keep(ctx: click.Context, param: click.Parameter, value: object) -> None:
        ctx.meta[f"import.{param.name}"] = value  # read by build(), not passed to the command

    def build(ctx: click.Context, param: click.Parameter, value: str | None):
        units, rate, name = (ctx.meta.get(f"import.{k}") for k in ("units", "rate", "instrument"))
        if value is None:
            if units is not None or rate is not None or name is not None:
                raise click.UsageError(
                    "--units, --rate and --instrument describe another tracker's file: give "
                    "--columns too (e.g. --columns time=t,x=px,y=py,z=pz)"
                )
            return None
        from lapsight.formats.imports import ImportSpec

        try:
            return ImportSpec.parse(value, units or "mm", rate, name or "left")
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--columns") from None

    for opt in reversed(
        (
            click.option(
                "--units",
                type=click.Choice(["mm", "cm", "m", "in"]),
                default=None,
                is_eager=True,
                expose_value=False,
                callback=keep,
                help="The positions' unit in another tracker's file (default mm).",
            ),
            click.option(
                "--rate",
                type=click.FloatRange(min=0, min_open=True),
                default=None,
                is_eager=True,
                expose_value=False,
                callback=keep,
                help="Samples per second, for a file without a time column.",
            ),
            click.option(
                "--instrument",
                default=None,
                is_eager=True,
                expose_value=False,
                callback=keep,
                help="The instrument's name, for a file of one instrument (default left).",
            ),
            click.option(
                "--columns",
                "importer",
                default=None,
                callback=build,
                help="Read another tracker's CSV: ROLE=COLUMN pairs, roles time, instrument, "
                "x, y, z (or NAME.x, NAME.y, NAME.z per instrument); a column by header name or "
                "by position (#1). E.g. --columns time=t,x=px,y=py,z=pz --units m.",
            ),
        )
    ):
        f = opt(f)
    return f
