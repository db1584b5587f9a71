"""Tables of a run: one row per candidate, written as markdown or printed in the terminal (rich)."""

from __future__ import annotations

from typing import Any

from sb3_active.experiments.report.records import RunRecord

__all__ = ["candidate_rows", "markdown_table", "print_run_table", "rich_table"]


# ---------------------------------------------------------------------------- tables
def candidate_rows(run: RunRecord) -> list[dict[str, Any]]:
    """One row per candidate: name, algorithm, pretraining time, iterations, transitions, last/best value."""
    spent = run.transitions_per_lineage
    rows = []
    for i, c in enumerate(run.candidates):
        values = [h.value for h in run.history if h.lineage == i]
        rows.append(
            {
                "candidate": c["name"],
                "algo": c["algo"],
                "pretrain s": f"{c['seconds']:.1f}" if "seconds" in c else "-",
                "iterations": len(values),
                "transitions": int(spent[i]),
                "last value": f"{values[-1]:.2f}" if values else "-",
                "best value": f"{max(values):.2f}" if values else "-",
            }
        )
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(none)\n"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def rich_table(title: str, rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    if rows:
        for k in rows[0]:
            table.add_column(k, justify="left" if k in ("candidate", "algo", "rule") else "right")
        for r in rows:
            table.add_row(*(str(v) for v in r.values()))
    import sys

    # a wide console when printing to a file or a pipe, so columns are not truncated
    Console(width=None if sys.stdout.isatty() else 160).print(table)


def print_run_table(run: RunRecord) -> None:
    """The candidate summary of a run as a rich table in the terminal."""
    best = run.best or {}
    title = f"{run.experiment['experiment']} (seed {run.experiment['seed']})"
    if best:
        lineage = best.get("lineage")
        name = run.names[lineage] if isinstance(lineage, int) and 0 <= lineage < len(run.names) else lineage
        title += f" — returned: {name}, iteration {best.get('iteration', '?')}, value {best.get('value')}"
    rich_table(title, candidate_rows(run))
