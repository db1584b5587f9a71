"""``report.md`` of a run directory (with its plots), and the summary of an experiment's seeds."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np

from sb3_active.experiments.layout import UNSMOOTHED_URL
from sb3_active.experiments.report.plots import plot_best_value, plot_budget, plot_lineage_values
from sb3_active.experiments.report.records import RunRecord, load_run
from sb3_active.experiments.report.tables import candidate_rows, markdown_table, print_run_table, rich_table

__all__ = ["write_experiment_summary", "write_report"]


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
        f"- config: `{run.experiment['config_file']}`{_from_here(run.experiment['config_file'])}; env `{cfg['env_id']}`, dataset `{cfg['dataset']['id']}`",
        f"- {len(run.names)} candidates; rule `{cfg['rule']}` {cfg['rule_kwargs'] or ''}",
        (f"- budget {cfg['budget']} transitions = {n_iter} iterations of {cfg['train_steps']} train + "
        f"{cfg['eval_steps']} eval; spent {spent} in {first}{len(tuned)} iterations, {switches} switches"),
        f"- TensorBoard: `tensorboard --logdir {root / 'tb'}`, then open {UNSMOOTHED_URL} (no smoothing)",
        "",
        _best_line(run),
        "",
        "## Candidates",
        "",
        markdown_table(candidate_rows(run)),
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
        markdown_table(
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
        markdown_table(table),
    ]
    path = root / "summary.md"
    path.write_text("\n".join(lines))
    if print_table:
        rich_table(f"{root.name}: returned policy per seed (mean {values.mean():.3f} ± {values.std():.3f})", table)
    return path


def _from_here(config_file: str | None) -> str:
    """How to read a relative ``config_file`` of ``experiment.json`` (recorded relative to the seed folder)."""
    return " (from the seed folder)" if config_file and not os.path.isabs(config_file) else ""
