"""Verdicts: PASS / WARN / FAIL / SKIP items and the report a person reads.

An :class:`Item` is one line of a report: what was checked, the figure, the
verdict and what to do about it; :func:`overall` is the report's verdict;
:func:`render` prints the table and the overall line, :func:`to_json` gives the
same as JSON. ``dadhil check`` reports with them.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"  # not measured (a previous step failed or was not asked for)


@dataclass(frozen=True)
class Item:
    """One line of the report: what was checked, the figure, the verdict, what to do."""

    name: str
    verdict: Verdict
    value: str
    advice: str = ""
    figures: dict[str, Any] = field(default_factory=dict)


def overall(items: Sequence[Item]) -> Verdict:
    """FAIL if any item fails, else PASS (WARN and SKIP items do not fail a check)."""
    return Verdict.FAIL if any(i.verdict is Verdict.FAIL for i in items) else Verdict.PASS


def render(items: Sequence[Item], verdict: Verdict, title: str = "dadhil check") -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=title)
    for col in ("item", "verdict", "value", "what to do"):
        table.add_column(col)
    colour = {
        Verdict.PASS: "green",
        Verdict.WARN: "yellow",
        Verdict.FAIL: "red",
        Verdict.SKIP: "dim",
    }
    for i in items:
        v = f"[{colour[i.verdict]}]{i.verdict.value}[/]"
        table.add_row(escape(i.name), v, escape(i.value), escape(i.advice))
    console = Console(width=160)
    console.print(table)
    failed = [i.name for i in items if i.verdict is Verdict.FAIL]
    tail = f" ({', '.join(failed)})" if failed else ""
    console.print(f"overall: {verdict.value}{tail}", markup=False, highlight=False)


def to_json(items: Sequence[Item], verdict: Verdict, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        "overall": verdict.value,
        "items": [{**dataclasses.asdict(i), "verdict": i.verdict.value} for i in items],
        **extra,
    }
