"""Which selection rule users should run: the contenders, the regimes and the decision criterion, as code.

This file is the executable half of ``benchmarks/results/rule_decision.md`` and was committed with it,
before any test bank existed (issue 20). Nothing here may be changed after the first test bank is
recorded, except to add a bank file that the plan below already names.

* **Development data** (``--split dev``): the four committed mini-suite banks of bank seed 0
  (Reacher, InvertedDoublePendulum, PointMaze, Hopper at 200 training transitions). Rules and their
  defaults may be designed here; its numbers are in-sample.
* **Test data** (``--split test``): the banks of :data:`TEST_BANKS`, recorded after this commit at the
  mini scale of ``benchmarks/mini_suite.py``. Nothing is tuned on them; the decision is
  :func:`decide` applied to them as written.

Every contender is replayed exactly on every problem of every regime (:data:`REGIMES`); a problem is
a candidate subset of one bank with a budget of N or N′ iterations. Scores are normalized scores
(100 = the oracle of the problem's own candidates over its own N).

Usage::

    python benchmarks/rule_decision.py --split dev     # design data (in-sample), writes rule_decision_dev.*
    python benchmarks/rule_decision.py --split test    # the decision, once the test banks exist
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mini_suite

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

#: The contenders (issue 20): six existing rules and one new rule, frozen with this file.
CONTENDERS: tuple[str, ...] = ("active", "ucb", "halving", "active_commit", "active_hedge", "active_halving",
                               "active_auto")
#: Shown beside them, never eligible: the paper's baselines.
BASELINES: tuple[str, ...] = ("random", "best", "fts", "fta")
STOCHASTIC = {"random", "fts"}
REFERENCE = "active"

#: Bank files (under benchmarks/results/) of each split, per dataset.
DEV_BANKS: dict[str, list[str]] = {
    "reacher-medium": ["mini_suite_bank_reacher-medium_seed0.json"],
    "inverted-double-pendulum-medium": ["mini_suite_bank_inverted-double-pendulum-medium_seed0.json"],
    "pointmaze-umaze-dense-medium": ["mini_suite_bank_pointmaze-umaze-dense-medium_seed0.json"],
    "hopper-medium (200 train)": ["mini_suite_bank_hopper-medium_seed0.json"],
}
TEST_BANKS: dict[str, list[str]] = {
    "hopper-medium": ["mini_suite_bank_hopper-medium_seed1.json"],
    "walker2d-medium": ["mini_suite_bank_walker2d-medium_seed0.json"],
    "swimmer-medium": ["mini_suite_bank_swimmer-medium_seed0.json"],
    "hopper-simple": ["mini_suite_bank_hopper-simple_seed0.json"],
    "inverted-double-pendulum-medium": ["mini_suite_bank_inverted-double-pendulum-medium_seed1.json",
                                        "mini_suite_bank_inverted-double-pendulum-medium_seed2.json"],
}
#: The decision is taken only when at least these test banks exist (compute may drop the others, in the
#: order hopper-simple, then IDP seed 2).
REQUIRED_TEST_BANKS = ("mini_suite_bank_hopper-medium_seed1.json", "mini_suite_bank_walker2d-medium_seed0.json",
                       "mini_suite_bank_swimmer-medium_seed0.json",
                       "mini_suite_bank_inverted-double-pendulum-medium_seed1.json")


@dataclass(frozen=True)
class Regime:
    """Problems of one kind: ``subsets`` random subsets of ``subset_size`` candidates per bank (``None``:
    the bank's whole candidate set, one problem), at ``budget_fraction`` of the bank's N iterations."""

    name: str
    subset_size: int | None
    budget_fraction: float
    subsets: int = 200

    def n_iterations(self, n: int) -> int:
        return n if self.budget_fraction == 1.0 else math.floor(self.budget_fraction * n)


#: The regimes scored. With the mini suite's K = 16 and N = 50: N/K = 6.25, 3.1, 4.7, 12.5 and 4.2.
REGIMES: tuple[Regime, ...] = (
    Regime("8 of 16, full budget", 8, 1.0),
    Regime("all 16, full budget", None, 1.0),
    Regime("8 of 16, 75 % budget", 8, 0.75),
    Regime("4 of 16, full budget", 4, 1.0),
    Regime("12 of 16, full budget", 12, 1.0),
)
#: The two pools of the decision: problems with at least / fewer than 6 iterations per candidate.
RATIO_SPLIT = 6.0


def regime_problems(bank: Any, regime: Regime, seed: int) -> tuple[list[tuple[np.ndarray, int]], int]:
    """The regime's problems on one bank (index arrays and replay seeds) and their iterations N."""
    k = bank.n_lineages
    if regime.subset_size is None or regime.subset_size >= k:
        probs = [(np.arange(k), 0)]
    else:
        probs = mini_suite.problems(bank, regime.subsets, regime.subset_size, seed)[1:]
    return probs, regime.n_iterations(bank.n_iterations)


def rule_table(specs: list[str]) -> dict[str, tuple[str, dict[str, float], bool]]:
    """``{spec: (rule name, parameters, stochastic)}`` for rules spelt ``name`` or ``name:param=value,...``."""
    table = {}
    for spec in specs:
        name, _, params = spec.partition(":")
        kwargs = {k: float(v) for k, v in (kv.split("=") for kv in params.split(",") if kv)}
        table[spec] = (name, kwargs, name in STOCHASTIC)
    return table


def score_split(banks: dict[str, list[str]], rules: list[str], replay_seeds: int) -> dict[str, Any]:
    """``scores[regime][dataset][rule]``: the per-problem scores (banks of one dataset concatenated), and
    each regime's iterations per candidate ``N/K`` per dataset."""
    from sb3_active.selection.bank import CurveBank

    table = rule_table(rules)
    scores: dict[str, dict[str, dict[str, np.ndarray]]] = {g.name: {} for g in REGIMES}
    ratio: dict[str, dict[str, float]] = {g.name: {} for g in REGIMES}
    for dataset, files in banks.items():
        for file in files:
            bank = CurveBank.load(RESULTS / file)
            seed = int(bank.metadata.get("seed", 0)) if isinstance(bank.metadata, dict) else 0
            for regime in REGIMES:
                probs, n = regime_problems(bank, regime, seed)
                k = len(probs[0][0])
                ratio[regime.name][dataset] = n / k
                res = mini_suite.score_rules(bank, table, probs, None if n == bank.n_iterations else n, replay_seeds)
                for rule, arr in res.items():
                    old = scores[regime.name].setdefault(dataset, {}).get(rule)
                    scores[regime.name][dataset][rule] = arr if old is None else np.concatenate([old, arr])
    return {"scores": scores, "ratio": ratio}


def pool(scored: dict[str, Any], below: bool) -> dict[str, dict[str, np.ndarray]]:
    """Per dataset and rule, the scores of every problem of the regimes with ``N/K < 6`` (``below``) or ``≥ 6``."""
    out: dict[str, dict[str, list[np.ndarray]]] = {}
    for regime, per_ds in scored["scores"].items():
        for dataset, per_rule in per_ds.items():
            if (scored["ratio"][regime][dataset] < RATIO_SPLIT) != below:
                continue
            for rule, arr in per_rule.items():
                out.setdefault(dataset, {}).setdefault(rule, []).append(arr)
    return {d: {r: np.concatenate(a) for r, a in per_rule.items()} for d, per_rule in out.items()}


def paired(per_ds: dict[str, dict[str, np.ndarray]], rule: str, ref: str = REFERENCE,
           n_boot: int = 10_000) -> tuple[float, float, float]:
    """Mean over datasets of the per-dataset mean paired difference ``rule − ref``, with a 95 % stratified
    percentile bootstrap CI (problems resampled within datasets, the same problems for both rules)."""
    diffs = [per_rule[rule] - per_rule[ref] for per_rule in per_ds.values()]
    return mini_suite.stratified_mean_ci(diffs, seed=0, n_boot=n_boot)


def overall(per_ds: dict[str, dict[str, np.ndarray]], rule: str) -> float:
    """Mean over datasets of the rule's per-dataset mean score."""
    return float(np.mean([float(np.nanmean(per_rule[rule])) for per_rule in per_ds.values()]))


def decide(scored: dict[str, Any]) -> dict[str, Any]:
    """The decision criterion of ``rule_decision.md``, applied as written.

    For each contender c other than ``active``, in each pool P (``N/K ≥ 6``, ``N/K < 6``):
      * ``diff_P(c)``: the paired difference c − active (mean over datasets of per-dataset means) and its
        95 % stratified bootstrap CI;
      * ``worst_P(c)``: the largest per-dataset deficit ``mean_d(active) − mean_d(c)`` over test datasets.

    c is **eligible** when in both pools the CI's lower end is ≥ −1 point and ``worst_P(c) ≤ 5`` points.
    c **passes** when it is eligible and ``diff_P(c)``'s CI lies above 0 in at least one pool.
    The **default** is the passing contender with the highest mean of ``diff_≥6`` and ``diff_<6``
    (ties within 0.1 point: the earlier in :data:`CONTENDERS`); if none passes, ``active`` stays.
    The **rule of thumb** per pool is the contender with the highest pool mean among those whose CI
    against ``active`` lies above 0 in that pool and whose per-dataset deficit there is ≤ 5 (``active``
    when none), reported beside the default.
    """
    pools = {"N/K >= 6": pool(scored, below=False), "N/K < 6": pool(scored, below=True)}
    rows: dict[str, Any] = {}
    for c in CONTENDERS:
        row: dict[str, Any] = {}
        for pname, per_ds in pools.items():
            if not per_ds:
                row[pname] = None
                continue
            mean = overall(per_ds, c)
            if c == REFERENCE:
                row[pname] = {"mean": mean}
                continue
            d, lo, hi = paired(per_ds, c)
            worst = max(float(np.nanmean(pr[REFERENCE]) - np.nanmean(pr[c])) for pr in per_ds.values())
            row[pname] = {"mean": mean, "diff": d, "ci": [lo, hi], "worst_dataset_deficit": worst}
        if c != REFERENCE:
            ok = [row[p] for p in pools if row[p] is not None]
            row["eligible"] = bool(ok) and all(r["ci"][0] >= -1.0 and r["worst_dataset_deficit"] <= 5.0 for r in ok)
            row["passes"] = row["eligible"] and any(r["ci"][0] > 0.0 for r in ok)
            row["pooled_diff"] = float(np.mean([r["diff"] for r in ok])) if ok else math.nan
        rows[c] = row
    passing = [c for c in CONTENDERS if c != REFERENCE and rows[c]["passes"]]
    default = REFERENCE
    if passing:
        best = max(rows[c]["pooled_diff"] for c in passing)
        default = next(c for c in passing if rows[c]["pooled_diff"] >= best - 0.1)
    thumb = {}
    for pname in pools:
        good = [c for c in CONTENDERS if c != REFERENCE and rows[c][pname] is not None
                and rows[c][pname]["ci"][0] > 0.0 and rows[c][pname]["worst_dataset_deficit"] <= 5.0]
        thumb[pname] = max(good, key=lambda c: (rows[c][pname]["mean"], -CONTENDERS.index(c))) if good else REFERENCE
    return {"contenders": rows, "default": default, "rule_of_thumb": thumb}


def regime_tables(scored: dict[str, Any], rules: list[str]) -> dict[str, Any]:
    out = {}
    for regime, per_ds in scored["scores"].items():
        rows = {}
        for rule in rules:
            per = {d: float(np.nanmean(pr[rule])) for d, pr in per_ds.items()}
            entry: dict[str, Any] = {"per_dataset": per, "overall": float(np.mean(list(per.values())))}
            if rule != REFERENCE:
                d, lo, hi = paired(per_ds, rule, n_boot=2000)
                entry["vs_active"] = [d, lo, hi]
            rows[rule] = entry
        out[regime] = {"ratio": scored["ratio"][regime], "rules": rows}
    return out


def markdown(split: str, tables: dict[str, Any], decision: dict[str, Any], command: str, banks: dict[str, list[str]],
             meta: dict[str, Any]) -> str:
    title = {"dev": "Selection rules on the development banks (in-sample: the new rule was designed here)",
             "test": "The rule decision on the test banks (recorded after the decision rule was committed)"}[split]
    out = [f"# {title}", "", f"Command: `{command}`", "",
           (f"Date {meta['date']}; code {meta['git']}; {meta['seconds']:.0f} s on {meta['machine']} "
           f"(load average {meta['load']})."), "",
           "Banks: " + "; ".join(f"{d}: " + ", ".join(f"`{f}`" for f in fs) for d, fs in banks.items()) + ".", "",
           "Decision criterion and contenders: `benchmarks/results/rule_decision.md`.", ""]
    for regime, t in tables.items():
        names = list(t["ratio"])
        out += [f"## {regime} (N/K: " + ", ".join(f"{t['ratio'][d]:.1f}" for d in names) + ")", "",
                "| rule | " + " | ".join(names) + " | overall | − active [95 % CI] |", "|---|" + "---|" * (len(names) + 2)]
        for rule, e in t["rules"].items():
            vs = e.get("vs_active")
            out.append(f"| {rule} | " + " | ".join(f"{e['per_dataset'][d]:.1f}" for d in names)
                       + f" | {e['overall']:.1f} | "
                       + ("-" if vs is None else f"{vs[0]:+.1f} [{vs[1]:+.1f}, {vs[2]:+.1f}]") + " |")
        out.append("")
    out += ["## The criterion applied", "",
            "| contender | N/K ≥ 6: mean, − active [CI], worst dataset deficit | N/K < 6: same | eligible | passes |",
            "|---|---|---|---|---|"]
    for c, row in decision["contenders"].items():
        cells = []
        for p in ("N/K >= 6", "N/K < 6"):
            r = row.get(p)
            if r is None:
                cells.append("-")
            elif "diff" not in r:
                cells.append(f"{r['mean']:.1f}")
            else:
                cells.append(f"{r['mean']:.1f}, {r['diff']:+.1f} [{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}], "
                             f"{r['worst_dataset_deficit']:.1f}")
        out.append(f"| {c} | " + " | ".join(cells) + f" | {row.get('eligible', '-')} | {row.get('passes', '-')} |")
    out += ["", f"**Default by the criterion: `{decision['default']}`.** Rule of thumb per pool: "
            + ", ".join(f"{p}: `{c}`" for p, c in decision["rule_of_thumb"].items()) + ".", ""]
    if split == "dev":
        out += [("These are development numbers: `active_auto`'s threshold was chosen on them, so they say nothing "
                "about how it does on new tasks. The test banks decide."), ""]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--split", choices=("dev", "test"), required=True)
    p.add_argument("--replay-seeds", type=int, default=10, help="replay seeds of random and fts per problem")
    p.add_argument("--extra-rules", nargs="*", default=[],
                   help="rules shown beside the contenders (dev only), e.g. active_auto:ratio=4")
    args = p.parse_args(argv)
    if args.extra_rules and args.split == "test":
        raise SystemExit("--extra-rules is for the development split only: nothing is tuned on the test banks")
    banks = DEV_BANKS if args.split == "dev" else TEST_BANKS
    present = {d: [f for f in fs if (RESULTS / f).is_file()] for d, fs in banks.items()}
    present = {d: fs for d, fs in present.items() if fs}
    if args.split == "test":
        missing = [f for f in REQUIRED_TEST_BANKS if not (RESULTS / f).is_file()]
        if missing:
            raise SystemExit("the decision needs these test banks first: " + ", ".join(missing))
    t0 = time.time()
    rules = list(BASELINES) + list(CONTENDERS) + list(args.extra_rules)
    scored = score_split(present, rules, args.replay_seeds)
    decision = decide(scored)
    tables = regime_tables(scored, rules)
    command = "python benchmarks/rule_decision.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    meta = mini_suite.machine_meta()
    meta["seconds"] = time.time() - t0
    tag = f"rule_decision_{args.split}"
    result = {"split": args.split, "banks": present, "regimes": [r.__dict__ for r in REGIMES], "tables": tables,
              "decision": decision, "command": command, "meta": meta}
    (RESULTS / f"{tag}.json").write_text(json.dumps(result, indent=1, default=mini_suite._json_default) + "\n")
    (RESULTS / f"{tag}.md").write_text(markdown(args.split, tables, decision, command, present, meta))
    mini_suite.say(f"wrote {RESULTS / (tag + '.md')}; default by the criterion: {decision['default']}")
    return result


if __name__ == "__main__":
    main()
