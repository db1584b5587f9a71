"""The PNG plots of a run (lineage values, budget per candidate, best value so far) and of a curve bank (rule
scores, recorded curves), drawn with matplotlib's Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.experiments.report.records import RunRecord

__all__ = [
    "plot_bank_curves",
    "plot_bank_scores",
    "plot_best_value",
    "plot_budget",
    "plot_lineage_values",
]


# ---------------------------------------------------------------------------- plots
def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _legend(ax: Any, outside: bool) -> None:
    """The legend: beside the axes when ``outside`` (many lines; it hides no point), else where it fits best."""
    if outside:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    else:
        ax.legend(fontsize=7, loc="best")


def _save(plt: Any, fig: Any, path: Path) -> Path:
    """Lay out ``fig``, write it to ``path`` as PNG (110 dpi) and close it; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_lineage_values(run: RunRecord, path: Path) -> Path:
    """Each lineage's value vs transitions spent, with the selection's switch points."""
    plt = _pyplot()
    many = len(run.names) > 6
    fig, ax = plt.subplots(figsize=(13 if many else 8, 4.5 if len(run.names) <= 16 else 6))
    colors = plt.get_cmap("tab20" if len(run.names) > 10 else "tab10")
    for i, name in enumerate(run.names):
        xs = [h.transitions for h in run.history if h.lineage == i]
        ys = [h.value for h in run.history if h.lineage == i]
        if xs:
            ax.plot(xs, ys, marker="o", ms=3, lw=1.2, color=colors(i % colors.N), label=name)
    switches = [
        h for prev, h in zip(run.history, run.history[1:]) if h.lineage != prev.lineage
    ]
    if switches:
        ax.scatter(
            [h.transitions for h in switches],
            [h.value for h in switches],
            marker="o",
            s=110,
            facecolors="none",
            edgecolors="black",
            linewidths=1.2,
            zorder=5,
            label="switched to this lineage",
        )
        for h in switches:
            ax.axvline(h.transitions - h.cost, color="grey", lw=0.5, ls=":", zorder=0)
    if run.best is not None and run.best.get("value") is not None and run.history:
        best_value = float(run.best["value"])
        found = [h for h in run.history if h.value == best_value]
        if found:
            ax.scatter([found[0].transitions], [best_value], marker="*", s=160, color="gold", edgecolor="black",
                       zorder=6, label="returned policy")
    ax.set_xlabel("transitions spent (training + evaluation)")
    ax.set_ylabel("value estimate (return)")
    ax.set_title("Value of each lineage during the online stage")
    ax.grid(alpha=0.3)
    if run.history:
        _legend(ax, outside=many)
    return _save(plt, fig, path)


def plot_budget(run: RunRecord, path: Path) -> Path:
    """Transitions allocated to each candidate (horizontal bars)."""
    plt = _pyplot()
    spent = run.transitions_per_lineage
    fig, ax = plt.subplots(figsize=(8, max(2.5, 0.35 * len(run.names) + 1)))
    y = np.arange(len(run.names))
    ax.barh(y, spent, color="tab:blue")
    ax.set_yticks(y, run.names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("transitions allocated")
    total = int(spent.sum())
    ax.set_title(f"Budget per candidate ({total} of {run.budget} transitions spent)")
    ax.grid(axis="x", alpha=0.3)
    return _save(plt, fig, path)


def plot_best_value(run: RunRecord, path: Path) -> Path:
    """Best value estimate found so far vs transitions spent."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    if run.history:
        xs = [h.transitions for h in run.history]
        best = np.maximum.accumulate([h.value for h in run.history])
        ax.step(xs, best, where="post", color="tab:green")
        ax.scatter(xs, best, s=8, color="tab:green")
    ax.set_xlabel("transitions spent (training + evaluation)")
    ax.set_ylabel("best value so far")
    ax.set_title("Best value found over time")
    ax.grid(alpha=0.3)
    return _save(plt, fig, path)


def plot_bank_scores(rows: list[dict[str, Any]], path: Path) -> Path:
    """Every rule's normalized score (mean ± std over replay seeds)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(5, 0.9 * len(rows) + 2), 4))
    x = np.arange(len(rows))
    means = [r["score mean"] for r in rows]
    stds = [r["score std"] for r in rows]
    ax.bar(x, means, yerr=stds, capsize=4, color="tab:purple")
    ax.set_xticks(x, [r["rule"] for r in rows])
    ax.axhline(100, color="grey", ls="--", lw=0.8)
    ax.set_ylabel("normalized score (100 = oracle)")
    ax.set_title("Rules replayed on the curve bank")
    ax.grid(axis="y", alpha=0.3)
    return _save(plt, fig, path)


def plot_bank_curves(bank: Any, path: Path) -> Path:
    """The recorded value curves of every lineage (iteration 0 = pretrained)."""
    plt = _pyplot()
    values = np.asarray(bank.values, dtype=float)
    names = bank.names or [f"lineage_{i}" for i in range(len(values))]
    fig, ax = plt.subplots(figsize=(13 if len(values) > 6 else 8, 4.5))
    for i, curve in enumerate(values):
        ax.plot(np.arange(len(curve)), curve, marker="o", ms=2, lw=1, label=names[i])
    if bank.pseudo_value is not None:
        ax.axhline(bank.pseudo_value, color="grey", ls=":", lw=0.8, label="random policy (v_R)")
    ax.set_xlabel("fine-tuning iteration j")
    ax.set_ylabel("value estimate")
    ax.set_title("Curve bank")
    ax.grid(alpha=0.3)
    _legend(ax, outside=len(values) > 6)
    return _save(plt, fig, path)
