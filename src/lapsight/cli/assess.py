"""`lapsight assess` and `lapsight reference build`: score a session; build a task's expert
reference."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.table import Table
from rich.text import Text

from lapsight.cli._console import _progress, console
from lapsight.cli._options import (
    _db_option,
    _write_json,
)

if TYPE_CHECKING:
    pass


# Skill assessment: `assess` (metrics, feedback replay, score, sessions database, report),
# `reference build` and `history`. The work is done in lapsight.assessment and
# lapsight.sinks.report; this block only wires it.

_ASSESS_EPILOG = """\b
What it does:
  1. the metrics of TRAJ (docs/metrics.md), against the task's target time;
  2. with --rig: replays TRAJ frame by frame through the online assessor
     for the feedback events (without a rig: no events, and the metrics
     that need one are reported missing with the reason);
  3. scores the session against the task's expert reference, if one was
     built ('lapsight reference build --task T');
  4. stores the session in the sessions database (with --trainee, unless
     --no-save);
  5. writes the HTML report (--out) and, with --json, the same figures.

\b
Verdict: a session is at expert level when every key metric is at or
better than the expert mean minus 1 sd; a trainee is proficient after 2
consecutive sessions at expert level (lapsight.assessment.reference).
If the database is locked or damaged the report and JSON are still
written, the session is not stored, and the exit code is 1.
"""


@click.command(epilog=_ASSESS_EPILOG)
@click.argument("trajectory", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--rig",
    "rig_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The rig (pad, regions, feedback thresholds). Optional: without it the metrics that "
    "need none are computed and there are no feedback events.",
)
@click.option(
    "--task",
    default="free",
    show_default=True,
    help="suturing, peg-transfer, pattern-cutting or free.",
)
@click.option(
    "--trainee", default=None, help="Who did the session; without it the session is not stored."
)
@click.option(
    "--role",
    type=click.Choice(["trainee", "expert"]),
    default="trainee",
    show_default=True,
    help="expert: the session counts towards the task's reference.",
)
@_db_option
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="The HTML report (default: TRAJECTORY's name + .report.html, beside it).",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the metrics, events, score and proficiency as JSON.",
)
@click.option("--no-save", is_flag=True, help="Do not store the session in the database.")
def assess(
    trajectory: Path,
    rig_path: Path | None,
    task: str,
    trainee: str | None,
    role: str,
    db_path: Path | None,
    out_path: Path | None,
    json_path: Path | None,
    no_save: bool,
) -> None:
    """Assess a session: metrics, feedback events, score against the experts, learning curve,
    and a self-contained HTML report."""
    from lapsight.scoring import assess_trajectory

    bar = _progress()  # shown from the replay's first step on (errors before it stay one line)
    job = None

    def step(i: int, n: int) -> None:
        nonlocal job
        if job is None:
            bar.start()
            job = bar.add_task("feedback replay", total=n)
        bar.update(job, completed=i, total=n)

    try:
        res = assess_trajectory(
            trajectory,
            rig_path=rig_path,
            task=task,
            trainee=trainee,
            role=role,
            db_path=db_path,
            out_html=out_path,
            save=not no_save,
            progress=step,
        )
    finally:
        bar.stop()
    for step_name, secs in res.timings_s.items():
        console.print(f"{step_name}: {secs:.2f} s")
    console.print(f"report: {res.report}")
    if json_path is not None:
        _write_json(json_path, res.summary)
    _print_assessment(res.metrics, res.score, res.proficiency, res.session_id)
    if res.db_error is not None:
        written = "the report and JSON were" if json_path is not None else "the report was"
        raise type(res.db_error)(f"{res.db_error} ({written} written; the session was not stored)")


def _by_owner(keys) -> dict[str, list[str]]:
    """Flat metric keys (``left.sparc``) grouped by instrument or ``bimanual``, in order."""
    groups: dict[str, list[str]] = {}
    for key in dict.fromkeys(keys):
        owner, _, name = key.rpartition(".")
        groups.setdefault(owner, []).append(name)
    return groups


def _print_assessment(metrics, sc, prof, session_id) -> None:
    """The metrics (against the reference when there is one) and the verdict."""
    table = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False)
    table.add_column("metric", no_wrap=True)
    table.add_column("value", justify="right", no_wrap=True)
    if sc is not None:
        table.add_column("expert mean ± sd", justify="right", no_wrap=True)
        table.add_column("% exp.", justify="right", no_wrap=True)
        table.add_column("z", justify="right", no_wrap=True)
        table.add_column("verdict", no_wrap=True)
    verdict: dict[bool | None, Text | str] = {
        True: Text("expert", style="green"),
        False: Text("below", style="red"),
        None: "-",
    }
    flat = metrics.flat()
    for owner, names in _by_owner([*flat, *metrics.missing]).items():
        table.add_row(Text(owner, style="bold"))
        for i, name in enumerate(names):
            key = f"{owner}.{name}"
            unit = metrics.units.get(name, "")
            value = f"{flat[key]:.4g} {unit}".strip() if key in flat else "missing"
            cells: list[Text | str] = [name, value]
            ms = sc.get(key) if sc is not None else None
            if ms is not None:
                cells += [
                    f"{ms.mean:.4g} ± {ms.sd:.2g}",
                    "-" if ms.percent is None else f"{ms.percent:.0f} %",
                    "-" if ms.z is None else f"{ms.z:+.2f}",
                    verdict[ms.at_expert_level],
                ]
            table.add_row(*cells, end_section=i == len(names) - 1)
    console.print(table)
    for key, reason in metrics.missing.items():
        console.print(f"missing {key}: {reason}", highlight=False)
    if sc is None:
        console.print("no expert reference for this task: no verdict")
    elif sc.at_expert_level:
        console.print(Text("at expert level", style="green"))
    else:
        console.print("not at expert level: " + "; ".join(sc.failing), highlight=False)
    if prof is not None and prof.proficient:
        console.print(
            f"proficient since session {prof.reached_at} (now {prof.streak} consecutive at "
            "expert level)"
        )
    elif prof is not None:
        console.print(
            f"not yet proficient: {prof.streak} of {prof.required} consecutive sessions at "
            "expert level"
        )
    if session_id is not None:
        console.print(f"stored as session {session_id}")


@click.group("reference")
def reference_group() -> None:
    """Expert references: per-metric values derived from the experts' sessions of a task."""


@reference_group.command("build")
@click.option("--task", required=True, help="The task whose expert sessions to use.")
@_db_option
def reference_build(task: str, db_path: Path | None) -> None:
    """Build (or rebuild) a task's reference from its expert sessions in the database, and
    store it there: per metric the experts' mean, sd and count."""
    from lapsight.assessment.reference import build_reference
    from lapsight.assessment.sessions import open_db

    with open_db(db_path) as db:
        ref = build_reference(db, task)
        where = db.path
    table = Table(
        title=f"{ref.task}: reference from {len(ref.session_ids)} expert sessions "
        f"({', '.join(ref.experts)})",
        title_justify="left",
        box=box.SIMPLE_HEAD,
    )
    table.add_column("metric", no_wrap=True)
    table.add_column("mean ± sd", justify="right", no_wrap=True)
    table.add_column("n", justify="right", no_wrap=True)
    for col in ("unit", "better", "key"):
        table.add_column(col, no_wrap=True)
    for owner, names in _by_owner(ref.values).items():
        table.add_row(Text(owner, style="bold"))
        for i, name in enumerate(names):
            v = ref.values[f"{owner}.{name}"]
            table.add_row(
                name,
                f"{v.mean:.4g} ± {v.sd:.2g}",
                f"{v.n} (-{v.trimmed})" if v.trimmed else str(v.n),
                v.unit,
                v.better or "-",
                "yes" if v.key else "",
                end_section=i == len(names) - 1,
            )
    console.print(table)
    console.print(f"stored in {where}")
