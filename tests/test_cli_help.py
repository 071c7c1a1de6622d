"""Every command's ``--help``, as a user reads it: the command line is a public contract, so a
change of any help text shows up here (tests/data/cli-help.txt; regenerate it with
``.venv/bin/python tests/test_cli_help.py > tests/data/cli-help.txt`` when the change is
meant)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

GOLDEN = Path(__file__).parent / "data" / "cli-help.txt"


def every_help() -> str:
    from lapsight.cli import cli

    out: list[str] = []

    def walk(cmd: click.Command, path: list[str]) -> None:
        ctx = click.Context(cmd, info_name=" ".join(path), terminal_width=100)
        out.append(f"=== {' '.join(path)}\n{cmd.get_help(ctx)}\n")
        if isinstance(cmd, click.Group):
            for name in sorted(cmd.list_commands(ctx)):
                sub = cmd.get_command(ctx, name)
                assert sub is not None
                walk(sub, [*path, name])

    walk(cli, ["lapsight"])
    return "".join(out)


def test_every_commands_help_is_as_recorded():
    assert every_help() == GOLDEN.read_text()


if __name__ == "__main__":
    sys.stdout.write(every_help())
