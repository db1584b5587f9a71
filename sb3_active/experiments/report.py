"""Reports of runs and curve banks: ``report.md``, PNG plots (matplotlib, Agg) and a terminal table (rich).

For a run directory (``sb3-active run``; read through ``sb3_active.experiments.layout``, the online
stage from its committed ``online/state.json`` exactly as ``ActiveSelectionManager`` writes it):

* ``lineage_values.png``: every lineage's value estimate after each of its fine-tuning
  iterations, against the transitions spent so far (training + evaluation), with the
  points where selection switched lineage marked;
* ``budget_per_candidate.png``: transitions allocated to each candidate;
* ``best_value.png``: the best value estimate found so far against transitions spent.

For a curve bank (``sb3-active replay``): ``bank_scores.png`` (every rule's normalized
score, mean ± std over replay seeds) and ``bank_curves.png`` (the recorded curves).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.errors import ExperimentError
from sb3_active.experiments.layout import (
    UNSMOOTHED_URL,
    RunPaths,
    read_candidate,
    read_experiment,
    read_online_state,
)
from sb3_active.storage import json_schema_problem

__all__ = [
    "IterationRecord",
    "RunRecord",
    "load_run",
    "print_run_table",
    "replay_rules",
    "write_bank_report",
    "write_report",
]


@dataclass(frozen=True)
class IterationRecord:
    """One online iteration, as the report needs it.

    :param lineage: index of the lineage that ran
    :param transitions: transitions spent by the whole run once this iteration finished
    :param cost: transitions this iteration cost (training + evaluation)
    :param value: the value estimate it produced
    :param chosen_by: why the rule chose it ("init", "score", "round-robin", ...)
    """

    lineage: int
    transitions: int
    cost: int
    value: float
    chosen_by: str = ""


@dataclass
class RunRecord:
    """What a run directory holds, in report form.

    :param best: the online stage's best-policy record (``state.json``'s ``best``: value, lineage,
        name, iteration, file), ``None`` before any iteration
    :param n_iterations: N, the iterations the online stage planned (``None``: not started)
    """

    run_dir: Path
    experiment: dict[str, Any]
    names: list[str]
    candidates: list[dict[str, Any]]
    history: list[IterationRecord] = field(default_factory=list)
    best: dict[str, Any] | None = None
    best_path: str | None = None
    budget: int | None = None
    n_iterations: int | None = None

    @property
    def transitions_per_lineage(self) -> np.ndarray:
        spent = np.zeros(len(self.names), dtype=np.int64)
        for rec in self.history:
            spent[rec.lineage] += rec.cost
        return spent


# ---------------------------------------------------------------------------- reading a run dir
#: the numeric keys of a history record the report reads
HISTORY_NUMBERS = ("lineage", "transitions_spent", "train_transitions", "eval_transitions", "value")


def history_records(
    raw: Sequence[dict[str, Any]], source: str | os.PathLike[str] = "state.json", n_lineages: int | None = None
) -> list[IterationRecord]:
    """The online stage's history records (``state.json``'s ``history``, one per iteration) for the report.

    :param source: the file they come from, for the message of a record that is not numeric where it must be
    :raises ExperimentError: a record without those keys, or with a non-numeric (or out-of-range lineage) value
    """
    out = []
    for n, r in enumerate(raw):
        problem = json_schema_problem(r, numbers=HISTORY_NUMBERS)
        if problem is None and n_lineages is not None and not 0 <= int(r["lineage"]) < n_lineages:
            problem = f"names lineage {r['lineage']!r} of {n_lineages}"
        if problem is not None:
            raise ExperimentError(
                f"'{source}' (the online stage's commit point): history record {n} {problem}. Fix: restore the "
                "file from a backup (it cannot be rebuilt), or delete the online/ folder to run the online stage "
                "again (its budget is then spent again)."
            )
        out.append(
            IterationRecord(
                lineage=int(r["lineage"]),
                transitions=int(r["transitions_spent"]),
                cost=int(r["train_transitions"]) + int(r["eval_transitions"]),
                value=float(r["value"]),
                chosen_by=str(r.get("chosen_by") or ""),
            )
        )
    return out


def load_run(run_dir: str | os.PathLike[str]) -> RunRecord:
    """Read a run directory written by ``sb3-active run`` (no model is loaded).

    :raises ExperimentError: ``run_dir`` is not a run directory
    """
    paths = RunPaths(Path(run_dir))
    experiment = read_experiment(paths.root)
    config = experiment["config"]
    names = [c["name"] for c in config["candidates"]]
    candidates: list[dict[str, Any]] = []
    for c in config["candidates"]:
        info_path = paths.candidate_file(c["name"])
        summary = read_candidate(paths, c["name"])["summary"] if info_path.is_file() else {}
        candidates.append({"name": c["name"], "algo": c["algo"], "grid_point": c.get("grid_point"), **summary})
    state = read_online_state(paths)
    best = None if state is None else state["best"]
    return RunRecord(
        run_dir=paths.root,
        experiment=experiment,
        names=names,
        candidates=candidates,
        history=[] if state is None else history_records(state["history"], paths.online_state, len(names)),
        best=best,
        best_path=None if best is None else str(paths.online / "best" / best["file"]),
        budget=config["budget"],
        n_iterations=None if state is None else int(state["selection"]["n_iterations"]),
    )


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


def _markdown_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(none)\n"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _rich_table(title: str, rows: list[dict[str, Any]]) -> None:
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
    _rich_table(title, candidate_rows(run))


def _best_line(run: RunRecord) -> str:
    if not run.best:
        return "No online iteration has run yet."
    lineage = run.best.get("lineage")
    name = run.names[lineage] if isinstance(lineage, int) and 0 <= lineage < len(run.names) else str(lineage)
    line = (
        f"Returned policy: **{name}** (lineage {lineage}) after {run.best.get('iteration', '?')} fine-tuning "
        f"iterations, value estimate **{float(run.best['value']):.3f}**."
    )
    if run.best_path:
        line += f" Saved at `{run.best_path}`."
    return line


def write_report(run_dir: str | os.PathLike[str], print_table: bool = True) -> Path:
    """Write ``report.md`` and the PNG plots of a run directory; returns the report's path."""
    run = load_run(run_dir)
    root = run.run_dir
    cfg = run.experiment["config"]
    plots = {
        "lineage_values.png": plot_lineage_values(run, root / "lineage_values.png"),
        "budget_per_candidate.png": plot_budget(run, root / "budget_per_candidate.png"),
        "best_value.png": plot_best_value(run, root / "best_value.png"),
    }
    spent = int(run.transitions_per_lineage.sum())
    n_iter = "?" if run.n_iterations is None else run.n_iterations
    pretrained = [h for h in run.history if h.chosen_by == "evaluate_pretrained"]  # π⁰ evaluations, not iterations
    tuned = [h for h in run.history if h.chosen_by != "evaluate_pretrained"]
    switches = sum(1 for a, b in itertools.pairwise(tuned) if a.lineage != b.lineage)
    first = f"{len(pretrained)} pretrained evaluations, then " if pretrained else ""
    lines = [
        f"# {run.experiment['experiment']} — seed {run.experiment['seed']}",
        "",
        f"- config: `{run.experiment['config_file']}`; env `{cfg['env_id']}`, dataset `{cfg['dataset']['id']}`",
        f"- {len(run.names)} candidates; rule `{cfg['rule']}` {cfg['rule_kwargs'] or ''}",
        (f"- budget {cfg['budget']} transitions = {n_iter} iterations of {cfg['train_steps']} train + "
        f"{cfg['eval_steps']} eval; spent {spent} in {first}{len(tuned)} iterations, {switches} switches"),
        f"- TensorBoard: `tensorboard --logdir {root / 'tb'}`, then open {UNSMOOTHED_URL} (no smoothing)",
        "",
        _best_line(run),
        "",
        "## Candidates",
        "",
        _markdown_table(candidate_rows(run)),
        "## Value of each lineage",
        "",
        "![lineage values](lineage_values.png)",
        "",
        ("Black rings mark the first iteration after the rule switched lineage (dotted lines: where the switch "
        "happened); the star is the returned policy."),
        "",
        "## Budget per candidate",
        "",
        "![budget](budget_per_candidate.png)",
        "",
        "## Best value over time",
        "",
        "![best value](best_value.png)",
        "",
        "## Iterations",
        "",
        _markdown_table(
            [
                {
                    "#": k + 1,
                    "lineage": run.names[h.lineage],
                    "chosen by": h.chosen_by,
                    "value": f"{h.value:.3f}",
                    "transitions spent": h.transitions,
                }
                for k, h in enumerate(run.history)
            ]
        ),
    ]
    path = root / "report.md"
    path.write_text("\n".join(lines))
    assert all(p.is_file() for p in plots.values())
    if print_table:
        print_run_table(run)
    return path


# ---------------------------------------------------------------------------- curve banks
def replay_rules(bank: Any, rules: Sequence[str], seeds: Sequence[int] = (0,), rule_kwargs: dict[str, dict] | None = None) -> list[dict[str, Any]]:
    """Replay every rule on a curve bank for every seed.

    A bank of an experiment whose live run evaluated every π⁰ first (``metadata["evaluate_pretrained"]``)
    is replayed that way for the rules that fine-tune (``replay(..., evaluate_pretrained=True)``).

    :return: one row per rule: mean and std over seeds of the normalized score, regret and value
    """
    from sb3_active.selection.bank import replay
    from sb3_active.selection.rules import make_rule

    pretrained_first = bool((getattr(bank, "metadata", None) or {}).get("evaluate_pretrained", False))
    rows = []
    for name in rules:
        params = (rule_kwargs or {}).get(name, {})
        first = pretrained_first and make_rule(name, **params).fine_tunes
        outcomes = [replay(make_rule(name, **params), bank, seed=int(s), evaluate_pretrained=first) for s in seeds]
        scores = np.array([o.normalized_score for o in outcomes], dtype=float)
        regrets = np.array([o.regret for o in outcomes], dtype=float)
        values = np.array([o.value for o in outcomes], dtype=float)
        rows.append(
            {
                "rule": name,
                "score mean": float(np.mean(scores)),
                "score std": float(np.std(scores)),
                "regret mean": float(np.mean(regrets)),
                "value mean": float(np.mean(values)),
                "transitions": int(np.mean([o.transitions_spent for o in outcomes])),
                "returned": [list(o.returned) for o in outcomes],
                "seeds": list(map(int, seeds)),
            }
        )
    return rows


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


def write_bank_report(
    bank_path: str | os.PathLike[str],
    rules: Sequence[str],
    seeds: Sequence[int] = (0,),
    out_dir: str | os.PathLike[str] | None = None,
    print_table: bool = True,
) -> Path:
    """Replay ``rules`` on a saved curve bank and write ``bank_report.md`` + plots + ``replay.json``."""
    from sb3_active.selection.bank import CurveBank

    bank = CurveBank.load(bank_path)
    out = Path(out_dir) if out_dir is not None else Path(bank_path).parent
    out.mkdir(parents=True, exist_ok=True)
    rows = replay_rules(bank, rules, seeds)
    (out / "replay.json").write_text(json.dumps(rows, indent=2))
    plot_bank_scores(rows, out / "bank_scores.png")
    plot_bank_curves(bank, out / "bank_curves.png")
    table = [
        {
            "rule": r["rule"],
            "normalized score": (
                f"{r['score mean']:.1f} ± {r['score std']:.1f}" if math.isfinite(r["score mean"]) else "n/a"
            ),
            "regret": f"{r['regret mean']:.3f}",
            "value": f"{r['value mean']:.3f}",
            "transitions": r["transitions"],
        }
        for r in rows
    ]
    lines = [
        f"# Curve bank `{bank_path}`",
        "",
        (f"- {bank.n_lineages} lineages × {bank.n_iterations} iterations of {bank.train_steps} train + "
        f"{bank.eval_steps} eval; env `{bank.env_id}`, dataset `{bank.dataset_id}`; v_R = {bank.pseudo_value}"),
        f"- oracle value {bank.oracle():.3f}; replay seeds {list(map(int, seeds))}",
        *(
            ["- normalized scores are n/a: no policy of the bank beats the random policy (oracle ≤ v_R)"]
            if bank.oracle() <= bank.pseudo_value
            else []
        ),
        "",
        _markdown_table(table),
        "![scores](bank_scores.png)",
        "",
        "![curves](bank_curves.png)",
        "",
    ]
    path = out / "bank_report.md"
    path.write_text("\n".join(lines))
    if print_table:
        _rich_table(f"Replay on {bank_path}", table)
    return path


# ---------------------------------------------------------------------------- several seeds
def write_experiment_summary(experiment_dir: str | os.PathLike[str], print_table: bool = True) -> Path | None:
    """``summary.md`` over the seeds of one experiment (``<root>/<name>/seed_*``): the policy each seed
    returned, its value estimate, and the mean ± std over seeds. ``None`` when no seed has run online."""
    root = Path(experiment_dir)
    runs = [load_run(d) for d in sorted(root.glob("seed_*")) if (d / "experiment.json").is_file()]
    rows = []
    for run in runs:
        if not run.best:
            continue
        lineage = run.best.get("lineage")
        name = run.names[lineage] if isinstance(lineage, int) and 0 <= lineage < len(run.names) else str(lineage)
        rows.append(
            {
                "seed": run.experiment["seed"],
                "returned": name,
                "iteration": run.best.get("iteration", "?"),
                "value": float(run.best["value"]),
                "iterations": sum(1 for h in run.history if h.chosen_by != "evaluate_pretrained"),
                "report": f"{run.run_dir.name}/report.md",
            }
        )
    if not rows:
        return None
    values = np.array([r["value"] for r in rows])
    table = [{**r, "value": f"{r['value']:.3f}"} for r in rows]
    lines = [
        f"# {root.name}: {len(rows)} seeds",
        "",
        f"Value estimate of the returned policy: **{values.mean():.3f} ± {values.std():.3f}** (mean ± std over seeds)",
        "",
        _markdown_table(table),
    ]
    path = root / "summary.md"
    path.write_text("\n".join(lines))
    if print_table:
        _rich_table(f"{root.name}: returned policy per seed (mean {values.mean():.3f} ± {values.std():.3f})", table)
    return path
