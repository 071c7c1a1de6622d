"""The ``lapsight`` command line: a thin layer that parses options and wires the stages.

Every error a user can cause is a :class:`lapsight.errors.LapsightError`: it is printed on one
line (no traceback) and the process exits with its code (2 for a bad rig or file format).

The group and :func:`main` are here; each command group is a module beside this one, with its
tables (``synth``, ``track``, ``calibrate``, ``evaluate``, ``assess``, ``history``, ``live``
for live/demo/stream, ``bench``, ``rig`` for rig/colors), and the shared options are in
``_options``.
"""

from __future__ import annotations

import click

from lapsight import __version__
from lapsight.cli import (
    assess,
    batch,
    bench,
    calibrate,
    db,
    evaluate,
    history,
    live,
    rig,
    synth,
    track,
)
from lapsight.cli._console import _label, err_console
from lapsight.errors import LapsightError
from lapsight.signals import StoppedBySignalError

__all__ = ["cli", "main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="lapsight")
def cli() -> None:
    """lapsight: 3D instrument tracking and skill coaching for laparoscopy box trainers, from
    the trainer's single camera.

    Start with `lapsight demo`: the live station and its dashboard on a synthetic suturing
    session streamed in real time. At the box: `lapsight calibrate camera|pose|trocars`, then
    `lapsight live --source 0 --rig rig.toml`. Offline: `lapsight track` a recording, `lapsight
    assess` the trajectory (metrics, feedback, report), `lapsight evaluate` it against a robot
    or the truth. Every command reads a rig file (rig.toml, see docs/formats.md) describing the
    camera, the pad and the instruments.
    """


for _command in (
    synth.synth,
    live.demo,
    live.live,
    live.stream,
    track.track,
    rig.colors,
    rig.rig,
    calibrate.calibrate,
    evaluate.evaluate,
    bench.bench,
    assess.assess,
    assess.reference_group,
    history.history,
    db.db_group,
    batch.batch,
):
    cli.add_command(_command)
# All four set-up steps from video under one group; `lapsight colors` stays as it was.
calibrate.calibrate.add_command(rig.colors)


def _quiet_opencv() -> None:
    """OpenCV's own warnings (a camera index that is not there, a codec probe) would print
    beside lapsight's one-line messages, which say the same in a user's terms."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except (ImportError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning lapsight's errors into one-line messages."""
    _quiet_opencv()
    try:
        cli.main(args=argv, prog_name="lapsight", standalone_mode=False)
    except click.exceptions.Abort as exc:
        # click turns a KeyboardInterrupt inside a command into Abort.
        ctrl_c = isinstance(exc.__cause__, KeyboardInterrupt)
        err_console.print("stopped (Ctrl-C)" if ctrl_c else "stopped")
        return 130
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except StoppedBySignalError as exc:
        # Asked to stop, and stopped cleanly with what it had saved: not an error (its exit
        # code is still the shell's for that signal, 130 for Ctrl-C).
        err_console.print(str(exc), soft_wrap=True, highlight=False)
        return exc.exit_code
    except LapsightError as exc:
        err_console.print(_label("error:", "bold red", str(exc)), soft_wrap=True)
        return exc.exit_code
    except KeyboardInterrupt:
        err_console.print("stopped (Ctrl-C)")
        return 130
    return 0
