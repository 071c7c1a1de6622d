"""The labels CSV of ``lapsight reference evaluate``: which sessions are experts' and novices'.

Columns (docs/formats.md, "Labels"): ``trajectory`` (a trajectory CSV's path, relative to the
labels file unless absolute), ``skill`` (``expert``, ``intermediate`` or ``novice``) and,
optionally, ``score`` (a rating such as the global rating score, GRS; empty when not rated).
Other columns are allowed and ignored.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

from lapsight.errors import FormatError

SKILLS = ("expert", "intermediate", "novice")
LABEL_COLUMNS = ("trajectory", "skill")
MAX_LABEL_ROWS = 100_000


@dataclass(frozen=True, slots=True)
class Label:
    """One labelled session: the trajectory's resolved ``path``, its ``skill``, its ``score``
    (None: not rated) and the CSV ``line`` it came from (for messages)."""

    path: Path
    skill: str
    score: float | None
    line: int


def read_labels(path: str | os.PathLike[str]) -> tuple[Label, ...]:
    """The labelled sessions of a labels CSV, in file order. Raises FormatError naming the file
    and line for a missing column, an unknown skill, a score that is not a number, a
    trajectory named twice, or an empty file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FormatError(f"{path}: no such labels file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: cannot read the labels file ({exc})") from None
    reader = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (reader.fieldnames or [])]
    lacking = [c for c in LABEL_COLUMNS if c not in columns]
    if lacking:
        raise FormatError(
            f"{path}: the labels file needs the columns trajectory, skill (and optionally "
            f"score); it lacks {', '.join(lacking)} (its header: {', '.join(columns) or 'none'})"
        )
    out: list[Label] = []
    seen: dict[Path, int] = {}
    for i, raw in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        if not any(row.values()):
            continue  # a blank line
        if len(out) >= MAX_LABEL_ROWS:
            raise FormatError(f"{path}: more than {MAX_LABEL_ROWS} labelled sessions")
        where = f"{path}:{i}"
        name = row.get("trajectory", "")
        if not name:
            raise FormatError(f"{where}: the trajectory column is empty")
        skill = row.get("skill", "").lower()
        if skill not in SKILLS:
            raise FormatError(
                f"{where}: skill must be one of {', '.join(SKILLS)}, got {row.get('skill')!r}"
            )
        score = _score(row.get("score", ""), where)
        target = Path(name) if Path(name).is_absolute() else path.parent / name
        if target in seen:
            raise FormatError(f"{where}: {name} is labelled twice (first on line {seen[target]})")
        seen[target] = i
        out.append(Label(target, skill, score, i))
    if not out:
        raise FormatError(f"{path}: the labels file has no labelled sessions")
    return tuple(out)


def _score(text: str, where: str) -> float | None:
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise FormatError(f"{where}: score must be a number or empty, got {text!r}") from None
    if not math.isfinite(value):
        raise FormatError(f"{where}: score must be a finite number, got {text!r}")
    return value
