"""`lapsight assess` and `lapsight reference build`: score a session; build a task's expert
reference."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click
from rich import box
from rich.table import Table
from rich.text import Text

from lapsight.assessment.design import DESIGN_CHOICES
from lapsight.cli._console import _label, _progress, console, err_console
from lapsight.cli._options import (
    _db_option,
    _import_options,
    _write_json,
)

if TYPE_CHECKING:
    from lapsight.assessment.validation import Evaluation, LabelledSession
    from lapsight.formats.imports import ImportSpec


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
     --no-save), once: a trajectory file already stored there (the same
     SHA-256) is said so and not stored again, unless --again;
  5. writes the HTML report (--out) and, with --json, the same figures.

\b
Verdict: the skill score (a weighted mean of the metrics' distances
from the experts, in their sd; 0 is the experts' typical session) at or
above the threshold of its operating point, with fewer than 3 expert
sessions withheld; a trainee is proficient after 2 consecutive sessions
at expert level (lapsight.assessment.skill). The table still shows each
metric against the expert mean and sd.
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
    help="suturing, peg-transfer, pattern-cutting, knot-tying, needle-passing or free.",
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
@click.option(
    "--again",
    is_flag=True,
    help="Store the session even if the same trajectory file (its SHA-256) is stored already.",
)
@_import_options
def assess(
    trajectory: Path,
    rig_path: Path | None,
    task: str,
    trainee: str | None,
    role: str,
    db_path: str | None,
    out_path: Path | None,
    json_path: Path | None,
    no_save: bool,
    again: bool,
    importer: ImportSpec | None,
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
            importer=importer,
            again=again,
        )
    finally:
        bar.stop()
    for step_name, secs in res.timings_s.items():
        console.print(f"{step_name}: {secs:.2f} s")
    for doubt in res.warnings:  # implausible units: said here and in the report
        err_console.print(_label("warning:", "bold yellow", doubt))
    console.print(f"report: {res.report}")
    if json_path is not None:
        _write_json(json_path, res.summary)
    stored_now = res.session_id if res.already_stored is None else None
    _print_assessment(res.metrics, res.score, res.proficiency, stored_now, res.skill)
    if res.coaching is not None:
        _print_coaching(res.coaching)
    if res.already_stored is not None:
        row = res.already_stored
        console.print(
            f"already stored as session {row.id} ({row.trainee}, {row.task}, {row.date_utc}): "
            "the same trajectory file (SHA-256); not stored again (--again stores it once more)",
            highlight=False,
        )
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


def _print_assessment(metrics, sc, prof, session_id, skill=None) -> None:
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
    if sc is None or skill is None:
        console.print("no expert reference for this task: no verdict")
    elif skill.at_expert_level is None:
        console.print(f"no verdict: {skill.reason}", highlight=False)
    else:
        line = Text.assemble(
            ("at expert level", "green")
            if skill.at_expert_level
            else ("not at expert level", "red"),
            f": skill score {skill.score:+.2f} ± {skill.sd:.2f}, threshold {skill.threshold:+.2f}",
        )
        console.print(line)
        if skill.operating is not None:
            console.print(f"operating point: {skill.operating.how}", highlight=False)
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


def _print_coaching(c) -> None:
    """The report's top in the terminal: the headline, what to improve first (with the tip)
    and what went well (lapsight.assessment.coaching)."""
    console.print()
    style = "dim" if c.at_expert_level is None else ("green" if c.at_expert_level else "red")
    console.print(
        Text.assemble((c.headline, style), " (provisional)" if c.provisional else ""),
        highlight=False,
    )
    if c.improve:
        console.print("what to improve first:")
        for i, a in enumerate(c.improve, start=1):
            console.print(f"  {i}. {a.text}", highlight=False)
            if a.tip:
                console.print(Text(f"     {a.tip}", style="italic"), highlight=False)
    if c.went_well:
        console.print("what went well:")
        for a in c.went_well:
            console.print(f"  - {a.text}", highlight=False)
    for t in c.trends:
        if t.direction != "steady":
            console.print(f"  trend: {t.text}", highlight=False)
    for note in c.notes:
        console.print(Text(note, style="dim"), highlight=False)


@click.group("reference")
def reference_group() -> None:
    """Expert references: per-metric values derived from the experts' sessions of a task."""


@reference_group.command("build")
@click.option("--task", required=True, help="The task whose expert sessions to use.")
@_db_option
@click.option(
    "--from",
    "folder",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Build from this folder of expert trajectories instead of the database's expert "
    "sessions (every *.csv; every file with --columns).",
)
@click.option(
    "--labels",
    "labels_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Build from labelled sessions (the CSV of 'reference evaluate'): the experts are the "
    "reference, and with 3 or more novices the score's directions and weights are learned.",
)
@_import_options
def reference_build(
    task: str,
    db_path: str | None,
    folder: Path | None,
    labels_path: Path | None,
    importer: ImportSpec | None,
) -> None:
    """Build (or rebuild) a task's reference from its expert sessions in the database (or a
    folder of expert trajectories, or labelled sessions), and store it there: per metric the
    experts' mean, sd and count, and the skill score's model (its metrics, directions and
    threshold)."""
    from lapsight.assessment.sessions import open_db
    from lapsight.assessment.skill import build_skill_model, store_skill_model
    from lapsight.assessment.tasks import get_task
    from lapsight.assessment.validation import folder_sessions, labelled_sessions

    if folder is not None and labels_path is not None:
        raise click.UsageError("give --from or --labels, not both")
    if importer is not None and folder is None and labels_path is None:
        raise click.UsageError("--columns reads files: give --from DIR or --labels FILE too")
    name = get_task(task).name
    skipped: list[str] = []
    sessions: list[LabelledSession] = []
    if folder is not None or labels_path is not None:
        with _progress() as bar:
            job = bar.add_task("metrics", total=None)

            def step(i: int, n: int) -> None:
                bar.update(job, completed=i, total=n)

            if folder is not None:
                sessions, skipped = folder_sessions(folder, name, step, importer)
            else:
                assert labels_path is not None
                sessions, skipped = labelled_sessions(labels_path, name, step, importer)
        for line in skipped:
            err_console.print(_label("skipped:", "bold yellow", line))
        experts = [(s.name, s.metrics, s.units) for s in sessions if s.skill == "expert"]
        if not experts:
            from lapsight.errors import LapsightError

            raise LapsightError(f"no expert session could be read to build the {name} reference")
        others = [s.metrics for s in sessions if s.skill == "novice"]
    with open_db(db_path) as db:
        if sessions:
            ref, model = store_skill_model(db, name, experts, others)
        else:
            ref, model = build_skill_model(db, name)
        where = db.path
    table = Table(
        title=f"{ref.task}: reference from {len(ref.experts) if sessions else len(ref.session_ids)}"
        f" expert sessions ({', '.join(ref.experts)})",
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
    if model.withheld:
        console.print(f"skill score: no verdict yet: {model.withheld}", highlight=False)
    else:
        used = ", ".join(f"{m.key} ({'higher' if m.direction > 0 else 'lower'} better)"
                         for m in model.metrics if m.weight > 0)  # fmt: skip
        console.print(f"skill score: the mean of {used}; {model.describe()}", highlight=False)
        if model.operating is not None:
            console.print(
                f"verdict: score >= {model.operating.threshold:+.2f}, {model.operating.how}",
                highlight=False,
            )
    console.print(f"stored in {where}")


_EVALUATE_EPILOG = """\b
LABELS is a CSV with the columns trajectory (a path relative to the
CSV), skill (expert, intermediate or novice) and, optionally, score (a
rating such as GRS). Each session is held out in turn; the score is fitted
on the others (experts: the reference; novices: what its directions,
weights and threshold are learned from; intermediates train nothing) and
the held-out session scored. The old rule (every key metric within 1 sd)
runs on the same folds. The sessions database is not touched.

\b
Example, on the shared JIGSAWS needle-passing trials:
  lapsight reference evaluate --task needle-passing \\
      --labels jigsaws-needle-passing/labels.csv --json loo.json
"""


@reference_group.command("evaluate", epilog=_EVALUATE_EPILOG)
@click.option("--task", required=True, help="The task the sessions are of (its target time).")
@click.option(
    "--labels",
    "labels_path",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="The labels CSV: trajectory, skill and optionally score.",
)
@click.option(
    "--specificity",
    type=click.FloatRange(0.5, 1.0),
    default=0.85,
    show_default=True,
    help="The specificity the verdict's threshold is set for, on the training sessions.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the figures, every fold and the metric table as JSON.",
)
@click.option(  # hidden: a design study's, docs/metrics.md "On real hands"; not for users
    "--duration-adjust",
    hidden=True,
    is_flag=True,
    help="Design study: partial the log task time out of the whole-trial totals, in-fold.",
)
@click.option(  # hidden: a design study's, docs/metrics.md "On real hands"; not for users
    "--max-corr",
    hidden=True,
    type=click.FloatRange(0.0, 1.0, min_open=True),
    default=None,
    help="Design study: pass over a metric whose within-class |r| with a chosen one exceeds this.",
)
@click.option(  # hidden: a design study's, docs/metrics.md "On real hands"; not for users
    "--threshold-rule",
    hidden=True,
    type=click.Choice(DESIGN_CHOICES["threshold"]),
    default=DESIGN_CHOICES["threshold"][0],
    show_default=True,
    help="Design study: the operating point from the others' inner scores, or a normal fitted "
    "to them.",
)
@click.option(  # hidden: a design study's, docs/metrics.md "On real hands"; not for users
    "--k-rule",
    hidden=True,
    type=click.Choice(DESIGN_CHOICES["k_rule"]),
    default=DESIGN_CHOICES["k_rule"][0],
    show_default=True,
    help="Design study: how many metrics: the inner leave-one-out's best, the smallest within "
    "one standard error of it, or the weights averaged over every choice.",
)
@click.option(  # hidden: a design study's, docs/metrics.md "On real hands"; not for users
    "--weighting",
    hidden=True,
    type=click.Choice(DESIGN_CHOICES["weighting"]),
    default=DESIGN_CHOICES["weighting"][0],
    show_default=True,
    help="Design study: equal weights, or weights from soft-thresholded t statistics "
    "(nearest shrunken centroids).",
)
def reference_evaluate(
    task: str,
    labels_path: Path,
    specificity: float,
    json_path: Path | None,
    duration_adjust: bool,
    max_corr: float | None,
    threshold_rule: str,
    k_rule: str,
    weighting: str,
) -> None:
    """Leave-one-out validation of the skill verdict on labelled sessions: AUC, balanced
    accuracy, sensitivity and specificity at the operating point, Spearman's rho against the
    score column, every fold, the old rule beside the new, and each metric's separation."""
    from lapsight.assessment.design import ScoreDesign
    from lapsight.assessment.tasks import get_task
    from lapsight.assessment.validation import labelled_sessions, leave_one_out
    from lapsight.errors import LapsightError

    name = get_task(task).name
    with _progress() as bar:
        reading = bar.add_task("metrics", total=None)
        sessions, skipped = labelled_sessions(
            labels_path, name, lambda i, n: bar.update(reading, completed=i, total=n)
        )
        folds = bar.add_task("folds", total=len(sessions))
        ev = leave_one_out(
            sessions,
            name,
            specificity=specificity,
            progress=lambda i, n: bar.update(folds, completed=i),
            design=ScoreDesign(
                duration=duration_adjust,
                max_corr=max_corr,
                threshold=threshold_rule,
                k_rule=k_rule,
                weighting=weighting,
            ),
        )
    _print_evaluation(ev)
    if json_path is not None:
        _write_json(json_path, ev.to_json())
    if skipped:
        for line in skipped:
            err_console.print(line, highlight=False)
        raise LapsightError(
            f"{len(skipped)} of the labelled sessions could not be read (above); the figures "
            "are of the others"
        )


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _print_evaluation(ev: Evaluation) -> None:
    """The tables of ``reference evaluate``."""
    verdict: dict[bool | None, Text | str] = {
        True: Text("expert", style="green"),
        False: Text("below", style="red"),
        None: "withheld",
    }
    n = ev.n
    head = Table(
        title=f"{ev.task}: leave-one-out over {n['expert']} experts, {n['novice']} novices "
        f"({n['intermediate']} intermediates scored apart)",
        title_justify="left",
        box=box.SIMPLE_HEAD,
    )
    for col in ("verdict", "AUC", "balanced acc.", "sensitivity", "specificity", "rho"):
        head.add_column(col, justify="right")
    head.add_row(
        f"score (spec. target {ev.specificity_target:.0%})",
        _fmt(ev.auc),
        _fmt(ev.rates.balanced_accuracy),
        _fmt(ev.rates.sensitivity),
        _fmt(ev.rates.specificity),
        _fmt(ev.spearman_rho),
    )
    head.add_row(
        "old rule (every key metric within 1 sd)",
        "-",
        _fmt(ev.old_rates.balanced_accuracy),
        _fmt(ev.old_rates.sensitivity),
        _fmt(ev.old_rates.specificity),
        "-",
    )
    console.print(head)
    from lapsight.assessment.design import DESIGN

    if ev.design != DESIGN:
        console.print(f"score design (a study, not the default): {ev.design}", highlight=False)
    folds = Table(title="folds: each session held out", title_justify="left", box=box.SIMPLE_HEAD)
    for col in ("session", "skill", "rating", "score ± sd", "threshold", "verdict", "old rule",
                "pulls the score down most"):  # fmt: skip
        folds.add_column(
            col,
            justify="left" if col in ("session", "skill") else "right",
            no_wrap=col != "pulls the score down most",
        )
    order = {"expert": 0, "novice": 1, "intermediate": 2}
    for f in sorted(ev.folds, key=lambda f: (order[f.skill], f.name)):
        r = f.result
        worst = r.to_improve(1)
        folds.add_row(
            f.name,
            f.skill,
            _fmt(f.rating, "g"),
            "-" if r.score is None else f"{r.score:+.2f} ± {_fmt(r.sd)}",
            _fmt(r.threshold, "+.2f"),
            verdict[r.at_expert_level],
            verdict[f.old_at_expert_level],
            worst[0].key if worst else (r.reason or "-"),
        )
    console.print(folds)
    wrong = ev.failing()
    console.print(
        "folds the verdict gets wrong: "
        + (", ".join(f"{f.name} ({f.skill})" for f in wrong) if wrong else "none"),
        highlight=False,
    )
    at, of = ev.intermediates()
    if of:
        console.print(f"intermediates (neither class) at expert level: {at} of {of}")
    if not ev.metrics:
        console.print("no experts and novices both labelled: no metric's separation to show")
        return
    m = Table(
        title="each metric over every session (descriptive): AUC = P(expert > novice), rho "
        "against the rating",
        title_justify="left",
        box=box.SIMPLE_HEAD,
    )
    for col in ("metric", "AUC", "rho", "old rule assumes", "data agree"):
        m.add_column(col, justify="left" if col == "metric" else "right")
    agree: dict[bool | None, Text | str] = {True: "yes", False: Text("NO", style="red"), None: "-"}
    for s in ev.metrics:
        m.add_row(
            s.key,
            f"{s.auc:.2f}",
            _fmt(s.rho, "+.2f"),
            s.better or "-",
            agree[s.agrees],
        )
    console.print(m)
