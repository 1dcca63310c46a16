"""What the benchmarks' and the evaluation's reports share: a target check, markdown tables and the figures'
backend (files only: matplotlib's Agg, no display)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class TargetCheck:
    """One target of a report: what it is, what was measured against which limit, and whether it was met
    (``None``: not measured)."""

    target: str
    ok: bool | None
    measured: float | None = None
    limit: str = ""
    note: str = ""

    def to_dict(self) -> dict:
        return {"target": self.target, "measured": self.measured, "limit": self.limit, "ok": self.ok, "note": self.note}


def table(header: list[str], rows, align: str | None = None) -> list[str]:
    """A markdown table's lines: ``header``, the rule (``align``: one letter a column, ``l`` or ``r``; default
    plain ``---``) and one line per row of cells."""
    rule = ["---:" if a == "r" else "---" for a in (align or "l" * len(header))]
    return ["| " + " | ".join(header) + " |", "|" + "|".join(rule) + "|"] + [
        "| " + " | ".join(str(c) for c in row) + " |" for row in rows
    ]


def pyplot():
    """matplotlib's pyplot on the Agg backend: the reports write figures to files, never to a display."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path
