"""What the command line prints with: the consoles and the progress bar.

Never markup: what lapsight prints holds trainee names, session ids, paths, rig keys and values
and messages quoting them, any of which may look like Rich markup ("[/x] [bold]Z" raised
MarkupError; "[bold]" vanished). What is styled is a Text made here (_label, Text(...)).
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.text import Text

console = Console(markup=False)
err_console = Console(stderr=True, markup=False)


def _label(label: str, style: str, text: str) -> Text:
    """``label`` in ``style`` (``error:`` in bold red), then ``text`` exactly as it is."""
    return Text.assemble((label, style), " ", text)


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )
