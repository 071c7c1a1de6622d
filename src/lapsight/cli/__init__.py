"""The ``lapsight`` command line: a thin layer that parses options and wires the stages.

Every error a user can cause is a :class:`lapsight.errors.LapsightError`: it is printed on one
line (no traceback) and the process exits with its code (2 for a bad rig or file format).

The group and :func:`main` are here; each command group is a module beside this one, with its
tables (``synth``, ``track``, ``calibrate``, ``evaluate``, ``assess``, ``history``, ``live``
for live/demo/stream, ``bench``, ``rig`` for rig/colors), and the shared options are in
``_options``.
"""

from __future__ import annotations

import gc
import importlib
from collections.abc import Iterator, MutableMapping

import click

from lapsight import __version__
from lapsight.cli._console import _label, err_console
from lapsight.errors import LapsightError
from lapsight.signals import StoppedBySignalError

__all__ = ["cli", "main"]

#: Every command of the group: its name -> the module beside this one and the object in it.
#: A module is imported when its command is first looked up (``lapsight track`` imports
#: ``cli.track`` alone; ``lapsight --help`` all of them), so a command starts without the
#: others' imports.
COMMANDS = {
    "synth": ("synth", "synth"),
    "demo": ("live", "demo"),
    "live": ("live", "live"),
    "stream": ("live", "stream"),
    "track": ("track", "track"),
    "colors": ("rig", "colors"),
    "rig": ("rig", "rig"),
    "calibrate": ("calibrate", "calibrate"),
    "evaluate": ("evaluate", "evaluate"),
    "bench": ("bench", "bench"),
    "assess": ("assess", "assess"),
    "reference": ("assess", "reference_group"),
    "history": ("history", "history"),
    "db": ("db", "db_group"),
    "batch": ("batch", "batch"),
}


class _Commands(MutableMapping[str, click.Command]):
    """A group's commands by name (what ``click.Group.commands`` holds), each imported from
    its module (:data:`COMMANDS`) when first looked up."""

    def __init__(self, lazy: dict[str, tuple[str, str]]) -> None:
        self._lazy = dict(lazy)
        self._loaded: dict[str, click.Command] = {}

    def __getitem__(self, name: str) -> click.Command:
        if name not in self._loaded:
            module, attr = self._lazy[name]  # KeyError: no such command
            cmd = getattr(importlib.import_module(f"lapsight.cli.{module}"), attr)
            assert isinstance(cmd, click.Command) and cmd.name == name, (name, cmd)
            self._loaded[name] = cmd
        return self._loaded[name]

    def __setitem__(self, name: str, cmd: click.Command) -> None:
        self._loaded[name] = cmd

    def __delitem__(self, name: str) -> None:
        if name not in self._lazy and name not in self._loaded:
            raise KeyError(name)
        self._lazy.pop(name, None)
        self._loaded.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        yield from self._lazy
        yield from (name for name in self._loaded if name not in self._lazy)

    def __len__(self) -> int:
        return len(self._lazy.keys() | self._loaded.keys())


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


cli.commands = _Commands(COMMANDS)


def _quiet_opencv() -> None:
    """OpenCV's own warnings (a camera index that is not there, a codec probe) would print
    beside lapsight's one-line messages, which say the same in a user's terms."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except (ImportError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning lapsight's errors into one-line messages. Without
    ``argv`` (the process's own command line: the ``lapsight`` command) the process is about to
    end: see :func:`_before_exit`."""
    code = _main(argv)
    if argv is None:
        _before_exit()
    return code


def _before_exit() -> None:
    """Leave the objects still alive to the operating system: Python's teardown at exit would
    otherwise collect every one of numba's, LLVM's and scipy's, 0.3-0.4 s of a one-frame
    ``lapsight track`` on two cores. The garbage there is now is collected first, so an object
    already dropped is finalised as usual (a writer dropped without close() still writes its
    lines); only what the modules still hold is frozen. Atexit handlers still run and the
    standard streams are still flushed. An exception out of :func:`main` skips this."""
    gc.collect()
    gc.freeze()


def _main(argv: list[str] | None) -> int:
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
