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
    """``lapsight ... --help`` of the group and of every command, as a user's terminal 100
    columns wide shows it (click's test runner: the real command line, in-process)."""
    from click.testing import CliRunner

    from lapsight.cli import cli

    runner = CliRunner()
    out: list[str] = []

    def walk(cmd: click.Command, path: list[str]) -> None:
        result = runner.invoke(cli, [*path, "--help"], terminal_width=100, prog_name="lapsight")
        assert result.exit_code == 0, result.output
        out.append(f"=== lapsight {' '.join(path)}\n{result.output}\n")
        if isinstance(cmd, click.Group):
            ctx = click.Context(cmd)
            for name in sorted(cmd.list_commands(ctx)):
                sub = cmd.get_command(ctx, name)
                assert sub is not None
                walk(sub, [*path, name])

    walk(cli, [])
    return "".join(out)


def test_every_commands_help_is_as_recorded():
    assert every_help() == GOLDEN.read_text()


if __name__ == "__main__":
    sys.stdout.write(every_help())
