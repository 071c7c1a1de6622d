"""`lapsight history`: a trainee's sessions and learning curve."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click
from rich import box
from rich.table import Table
from rich.text import Text

from lapsight.cli._console import console
from lapsight.cli._options import (
    _db_option,
)

if TYPE_CHECKING:
    pass


@click.command()
@click.option("--trainee", required=True, help="Whose sessions to list.")
@click.option("--task", default=None, help="Only this task (default: every task, one table each).")
@_db_option
def history(trainee: str, task: str | None, db_path: str | None) -> None:
    """The learning curve: a trainee's sessions, oldest first, with the key metrics and, where
    the task has a reference, the verdict of each session (the composite skill score against
    its threshold) and the proficiency."""
    from lapsight.assessment.reference import is_key_metric, proficiency
    from lapsight.assessment.sessions import (
        existing_store,
        learning_curve,
        open_db,
        sessions_of,
    )
    from lapsight.assessment.skill import load_skill_model
    from lapsight.assessment.tasks import get_task

    task_name = get_task(task).name if task is not None else None
    db_file = existing_store(db_path)
    with open_db(db_file) as db:
        if task_name is None:
            tasks = list(dict.fromkeys(s.task for s in sessions_of(db, trainee)))
        else:
            tasks = [task_name]
        curves = {t: learning_curve(db, trainee, t) for t in tasks}
        models = {t: load_skill_model(db, t)[1] for t in tasks}
    if not any(curves.values()):
        where = f" on task {task_name}" if task_name else ""
        console.print(f"no sessions of {trainee!r}{where} in {db_file}")
        return
    for t, curve in curves.items():
        model = models[t]
        scores = [model.score(s.metrics) for s in curve] if model is not None else []
        table = _history_table(f"{trainee}: {t}", curve, scores, is_key_metric)
        console.print(table)
        if model is None:
            console.print(
                f"no reference for {t}: build one with 'lapsight reference build --task {t}'"
            )
        else:
            p = proficiency([sc.at_expert_level is True for sc in scores])
            if p.proficient:
                console.print(f"proficient since session {p.reached_at}")
            else:
                console.print(
                    f"not yet proficient: {p.streak} of {p.required} consecutive sessions at "
                    "expert level"
                )


def _history_table(title: str, curve, scores, is_key_metric) -> Table:
    """One row per session: date, then each key metric with the instruments' values stacked in
    one cell (one line each, in the order the caption says), and the verdict (the role too when
    some sessions were recorded as an expert's, the station when they come from several)."""
    keys = list(dict.fromkeys(k for s in curve for k in (*s.metrics, *s.missing)))
    keys = [k for k in keys if is_key_metric(k)]
    owners = list(dict.fromkeys(k.rpartition(".")[0] for k in keys))
    names = list(dict.fromkeys(k.rpartition(".")[2] for k in keys))
    columns = [(n, [o for o in owners if f"{o}.{n}" in keys]) for n in names]
    hands = [o for o in owners if o != "bimanual"]
    with_role = any(s.role != "trainee" for s in curve)
    # A shared store: which station each session was recorded at, once there are two.
    with_station = len({s.station for s in curve}) > 1
    table = Table(
        title=title,
        title_justify="left",
        caption=f"per-instrument values, one line each: {', '.join(hands)}"
        if len(hands) > 1
        else None,
        caption_justify="left",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
    )
    table.add_column("#", justify="right", no_wrap=True)
    table.add_column("date (UTC)", no_wrap=True)
    if with_role:
        table.add_column("role", no_wrap=True)
    if with_station:
        table.add_column("station", no_wrap=True)
    for name, _who in columns:
        table.add_column(name.replace("_", "\n"), justify="right", no_wrap=True)
    table.add_column("verdict", no_wrap=True)
    for i, s in enumerate(curve, start=1):
        verdict: Text | str = "-"
        if scores:
            at = scores[i - 1].at_expert_level
            verdict = (
                Text("expert", style="green") if at else ("below" if at is False else "withheld")
            )
        cells = [
            "\n".join(
                f"{s.metrics[f'{o}.{name}']:.3g}" if f"{o}.{name}" in s.metrics else "-"
                for o in who
            )
            for name, who in columns
        ]
        role = [s.role] if with_role else []
        station = [Text(s.station or "-")] if with_station else []
        table.add_row(str(i), s.date_utc[:16].replace("T", " "), *role, *station, *cells, verdict)
    return table
