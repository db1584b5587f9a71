"""Every rule replayed on a curve bank, and the bank's ``report.md`` with its plots (``sb3-active replay``)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.experiments.report.plots import plot_bank_curves, plot_bank_scores
from sb3_active.experiments.report.tables import markdown_table, rich_table

__all__ = ["replay_rules", "write_bank_report"]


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
        markdown_table(table),
        "![scores](bank_scores.png)",
        "",
        "![curves](bank_curves.png)",
        "",
    ]
    path = out / "bank_report.md"
    path.write_text("\n".join(lines))
    if print_table:
        rich_table(f"Replay on {bank_path}", table)
    return path
