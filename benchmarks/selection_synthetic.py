"""Every selection rule on synthetic curve banks, development and test split, with paired 95 % CIs.

Two splits, both fixed in ``sb3_active.selection.synthetic`` before any rule was tuned:

* **dev** (development; rules and their parameters may be tuned here, so its numbers are
  in-sample): generator seed 0, the default ``CurveParams``, mixes ``MIXES`` (``paper``,
  ``improving``, ``warmup``, ``volatile``), K in {4, 8, 16}, N in {50, 100, 200};
* **test** (report these): generator seed 1 (disjoint problem seeds), the shifted generator
  ``SHIFTED_PARAMS`` (every curve-family range moved), the mixes ``SHIFTED_MIXES`` (reweighted,
  plus ``duds``), K in {5, 10, 16}, N in {40, 80, 160}.

Problems cycle over every (mix, K, N) combination, each with its own seed. Every rule is
replayed on every problem with ``sb3_active.selection.bank.replay`` (the random baselines with
the problem's seed). Reported per split: the mean normalized score (docs/selection.md, "Scores") with a 95 % BCa
bootstrap CI over problems (``scipy.stats.bootstrap``, 2,000 resamples), per mix and overall,
and the paired per-problem difference of every rule against each reference rule (``active``,
``ucb``, ``halving``) with its bootstrap CI. The recommendation test of issue 10 is applied to
the test split: an own rule is recommended only if it beats every reference overall with a
paired CI that excludes 0 and loses to none of them by more than 1 point in any test mix.

A rule is named as ``name`` or ``name:param=value,param=value`` (e.g. ``d3rb:c=0.3``).

Resumable: per-problem scores are appended to ``<out>.<split>.partial.jsonl`` and skipped on a
rerun with the same arguments; the files are removed once the tables are written.

Usage::

    nice .venv/bin/python benchmarks/selection_synthetic.py                # both splits
    nice .venv/bin/python benchmarks/selection_synthetic.py --split dev    # tune here only
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import bootstrap

from sb3_active.selection.bank import replay
from sb3_active.selection.rules import SelectionRule, make_rule
from sb3_active.selection.synthetic import (
    MIXES,
    SHIFTED_MIXES,
    SHIFTED_PARAMS,
    CurveParams,
    synthetic_problems,
)

DEFAULT_RULES = (
    "random",
    "best",
    "fts",
    "fta",
    "ucb",
    "active",
    "halving",
    "d3rb",
    # the practitioners' baselines with parameters chosen on the development split (tuning log below)
    "ucb:c=2.0",
    "halving:eta=3",
    "d3rb:c=0.05,d_min=0.05",
    "active_commit",
    "active_hedge",
    "active_halving",
)
#: the rules every other rule is compared with, paired per problem (defaults and dev-tuned)
REFERENCES = ("active", "ucb", "ucb:c=2.0", "halving", "halving:eta=3")
#: the project's own rules (the recommendation test applies to these)
OUR_RULES = ("active_commit", "active_hedge", "active_halving")

#: What was tried on the development split (360 problems, seed 0) before the test split was
#: run once; mean normalized score overall / warmup mix. Written by hand from those runs.
TUNING_LOG = """\
Tried on the development split only (first 360 dev problems), before the test split was run:

* `ucb`: c = 0.5 / 1 / 2 -> 75.6 / 76.0 / 76.9 overall; c = 2 kept as `ucb:c=2.0`.
* `halving`: eta = 2 / 3 / 4 -> 76.1 / 77.5 / 74.8 overall; eta = 3 kept as `halving:eta=3`.
* `d3rb`: the paper's constants (c = 1, d_min = 1, delta = 0.05) never double a coefficient at these
  budgets, so `d3rb` is `fta` (69.5); c = d_min = 0.3 / 0.1 / 0.05 -> 71.1 / 75.6 / 76.4 (also tried
  c = 0.1, d_min = 0.03: 75.8; c = 0.03, d_min = 0.1: 76.4; c = 0.05, d_min = 0.2: 75.8; c = 0.3,
  d_min = 0.05: 71.6); c = d_min = 0.05 kept as `d3rb:c=0.05,d_min=0.05`.
* own ideas against the warm-up weakness (`active`: 77.6 overall, 65.8 warmup):
  * `active` with hysteresis (keep the last lineage unless another's score is better by a margin
    0.5 / 1 / 2): 77.6 / 77.4 / 77.4 overall, warmup unchanged (65.8) - dropped;
  * `halving` ranking by the best estimate instead of the latest (eta = 3): 78.6 overall, 68.0 warmup;
  * `active` among successive-halving survivors (cut by best estimate so far, eta = 3): 80.2 overall,
    70.2 warmup - kept as `active_halving`; variants: eta = 2: 79.9, eta = 4: 79.7, cut by the mean
    of the last 3 estimates: 78.9, by the forecast's upper bound: 77.6, by active's score: 78.0;
    `ucb` (c = 1 / 2) instead of `active` among the survivors: 78.3 / 78.4.
"""

SPLITS: dict[str, dict[str, Any]] = {
    "dev": {
        "seed": 0,
        "mixes": {name: MIXES[name] for name in MIXES},
        "params": CurveParams(),
        "K": (4, 8, 16),
        "N": (50, 100, 200),
        "problems": 720,
    },
    "test": {
        "seed": 1,
        "mixes": SHIFTED_MIXES,
        "params": SHIFTED_PARAMS,
        "K": (5, 10, 16),
        "N": (40, 80, 160),
        "problems": 1350,
    },
}


def parse_rule(spec: str) -> SelectionRule:
    """``name`` or ``name:param=value,...`` -> the rule (values parsed as JSON, else kept as strings)."""
    name, _, rest = spec.partition(":")
    params: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, _, raw = item.partition("=")
        try:
            params[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            params[key.strip()] = raw
    return make_rule(name, **params)


def mean_ci(x: np.ndarray, seed: int) -> tuple[float, float, float]:
    """Mean and 95 % BCa bootstrap CI over problems."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2 or np.ptp(x) == 0.0:
        return float(x.mean()), float(x.mean()), float(x.mean())
    res = bootstrap((x,), np.mean, n_resamples=2000, confidence_level=0.95, method="BCa", random_state=seed)
    return float(x.mean()), float(res.confidence_interval.low), float(res.confidence_interval.high)


def run_split(split: str, n_problems: int, rule_specs: list[str], eval_noise: float, out: Path) -> dict:
    settings = SPLITS[split]
    rules = {spec: parse_rule(spec) for spec in rule_specs}
    partial = Path(f"{out}.{split}.partial.jsonl")
    header = {"split": split, "problems": n_problems, "rules": rule_specs, "eval_noise": eval_noise}
    done: dict[int, dict] = {}
    if partial.exists():
        lines = partial.read_text().splitlines()
        if lines and json.loads(lines[0]) == header:
            for line in lines[1:]:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # a line cut short by an interruption
                    continue
                done[row["index"]] = row
        else:
            partial.unlink()
    if not partial.exists():
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text(json.dumps(header) + "\n")
    params = CurveParams(**{**vars(settings["params"]), "eval_noise": eval_noise})
    start, cpu_start = time.perf_counter(), time.process_time()
    with partial.open("a") as sink:
        problems = synthetic_problems(
            n_problems, settings["K"], settings["N"], settings["mixes"], settings["seed"], params
        )
        for index, (desc, bank) in enumerate(problems):
            if index in done:
                continue
            seed = int(desc["seed"])
            scores = {spec: replay(rule, bank, seed=seed).normalized_score for spec, rule in rules.items()}
            row = {"index": index, **desc, "scores": scores}
            sink.write(json.dumps(row) + "\n")
            done[index] = row
            if (index + 1) % 100 == 0:
                sink.flush()
                print(f"{split}: {index + 1}/{n_problems} problems, {time.perf_counter() - start:.0f} s", flush=True)
    rows = [done[i] for i in range(n_problems)]
    return {
        "rows": rows,
        "seconds": time.perf_counter() - start,
        "cpu_seconds": time.process_time() - cpu_start,
        "partial": partial,
    }


def summarize(rows: list[dict], rule_specs: list[str], seed: int) -> dict:
    scores = {r: np.array([row["scores"][r] for row in rows]) for r in rule_specs}
    mixes = list(dict.fromkeys(row["mix"] for row in rows))
    groups = {"overall": np.ones(len(rows), dtype=bool)}
    groups.update({mix: np.array([row["mix"] == mix for row in rows]) for mix in mixes})
    table = {
        group: {r: mean_ci(scores[r][mask], seed) for r in rule_specs} | {"n": int(mask.sum())}
        for group, mask in groups.items()
    }
    paired: dict[str, dict[str, dict[str, tuple[float, float, float]]]] = {}
    for ref in [r for r in REFERENCES if r in rule_specs]:
        paired[ref] = {
            r: {group: mean_ci(scores[r][mask] - scores[ref][mask], seed) for group, mask in groups.items()}
            for r in rule_specs
            if r != ref
        }
    return {"table": table, "paired": paired}


def verdict(summary: dict, own: list[str]) -> dict[str, dict[str, Any]]:
    """Issue 10's recommendation test, per own rule, on one split's summary."""
    out = {}
    for rule in own:
        refs = {ref: by[rule] for ref, by in summary["paired"].items() if rule in by}
        if len(refs) < len(REFERENCES):
            continue
        beats = {ref: by["overall"][1] > 0 for ref, by in refs.items()}
        worst = {ref: min((ci[0], group) for group, ci in by.items() if group != "overall") for ref, by in refs.items()}
        ok = all(beats.values()) and all(w[0] >= -1.0 for w in worst.values())
        out[rule] = {
            "recommended": ok,
            "beats_overall_ci_excludes_0": beats,
            "worst_mix": {ref: {"mix": w[1], "mean_difference": w[0]} for ref, w in worst.items()},
        }
    return out


def fmt(ci: tuple[float, float, float]) -> str:
    return f"{ci[0]:.1f} [{ci[1]:.1f}, {ci[2]:.1f}]"


def fmt_diff(ci: tuple[float, float, float]) -> str:
    mark = " ▲" if ci[1] > 0 else (" ▼" if ci[2] < 0 else "")
    return f"{ci[0]:+.1f} [{ci[1]:+.1f}, {ci[2]:+.1f}]{mark}"


def split_markdown(split: str, result: dict, rule_specs: list[str]) -> list[str]:
    s = SPLITS[split]
    title = {
        "test": "Test split (fixed before tuning; report these)",
        "dev": "Development split (rules were tuned here: in-sample, do not report as evidence)",
    }[split]
    lines = [
        f"## {title}",
        "",
        (
            f"{result['problems']} problems: generator seed {s['seed']}, mixes {list(s['mixes'])}, "
            f"K in {list(s['K'])}, N in {list(s['N'])}, "
            f"{'shifted generator SHIFTED_PARAMS' if split == 'test' else 'default CurveParams'}; "
            f"{result['seconds']:.0f} s wall, {result['cpu_seconds']:.0f} s CPU."
        ),
        "",
        "Mean normalized score (100 = the best policy any schedule could reach, 0 = random policy), 95 % BCa CI:",
        "",
        "| group | n | " + " | ".join(f"`{r}`" for r in rule_specs) + " |",
        "|---|---|" + "---|" * len(rule_specs),
    ]
    for group, row in result["table"].items():
        lines.append(f"| {group} | {row['n']} | " + " | ".join(fmt(row[r]) for r in rule_specs) + " |")
    for ref, by in result["paired"].items():
        others = list(by)
        groups = list(by[others[0]])
        lines += [
            "",
            f"### Every rule minus `{ref}`, paired per problem (▲/▼: the 95 % CI excludes 0)",
            "",
            "| group | " + " | ".join(f"`{r}`" for r in others) + " |",
            "|---|" + "---|" * len(others),
        ]
        lines += [f"| {g} | " + " | ".join(fmt_diff(by[r][g]) for r in others) + " |" for g in groups]
    if result.get("verdict"):
        lines += ["", "### Recommendation test (issue 10) on this split", ""]
        for rule, v in result["verdict"].items():
            beats = ", ".join(f"{ref}: {'yes' if b else 'no'}" for ref, b in v["beats_overall_ci_excludes_0"].items())
            worst = ", ".join(
                f"{ref}: {w['mean_difference']:+.1f} ({w['mix']})" for ref, w in v["worst_mix"].items()
            )
            lines.append(
                f"* `{rule}`: {'RECOMMENDED' if v['recommended'] else 'not recommended'} — beats overall with "
                f"CI > 0: {beats}; worst mix difference: {worst}."
            )
    return lines + [""]


def machine_load() -> str:
    """``uptime``'s line (load averages), or the load averages alone where there is no ``uptime``."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=("both", "dev", "test"), default="both")
    parser.add_argument("--dev-problems", type=int, default=SPLITS["dev"]["problems"])
    parser.add_argument("--test-problems", type=int, default=SPLITS["test"]["problems"])
    parser.add_argument("--rules", nargs="+", default=list(DEFAULT_RULES))
    parser.add_argument("--own", nargs="*", default=None, help="own rules for the recommendation test")
    parser.add_argument("--eval-noise", type=float, default=0.0, help="evaluation noise of the estimates")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/selection_synthetic"))
    args = parser.parse_args(argv)
    command = "nice .venv/bin/python benchmarks/selection_synthetic.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    own = [r for r in (OUR_RULES if args.own is None else args.own) if r in args.rules]
    uptime = machine_load()
    splits = ["test", "dev"] if args.split == "both" else [args.split]
    results: dict[str, dict] = {}
    partials = []
    for split in splits:
        n = args.test_problems if split == "test" else args.dev_problems
        result = run_split(split, n, args.rules, args.eval_noise, args.out)
        summary = summarize(result["rows"], args.rules, SPLITS[split]["seed"])
        results[split] = {
            "problems": n,
            "seed": SPLITS[split]["seed"],
            "mixes": SPLITS[split]["mixes"],
            "params": vars(SPLITS[split]["params"]),
            "K": list(SPLITS[split]["K"]),
            "N": list(SPLITS[split]["N"]),
            "seconds": result["seconds"],
            "cpu_seconds": result["cpu_seconds"],
            **summary,
            "verdict": verdict(summary, own),
            "per_problem": [{k: row[k] for k in ("mix", "K", "N", "seed", "scores")} for row in result["rows"]],
        }
        partials.append(result["partial"])
    uptime_after = machine_load()
    out = {
        "command": command.strip(),
        "uptime_before": uptime,
        "uptime_after": uptime_after,
        "eval_noise": args.eval_noise,
        "rules": args.rules,
        "own_rules": own,
        "seconds": sum(r["seconds"] for r in results.values()),
        "cpu_seconds": sum(r["cpu_seconds"] for r in results.values()),
        "splits": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Path(str(args.out) + ".json").write_text(json.dumps(out, indent=1) + "\n")
    lines = [
        "# Selection rules on synthetic curve banks",
        "",
        f"Command: `{command.strip()}`  ",
        f"Machine load (`uptime`) before: `{uptime}`; after: `{uptime_after}`  ",
        f"Compute: {out['seconds']:.0f} s wall, {out['cpu_seconds']:.0f} s CPU, one process.  ",
        f"Evaluation noise of the estimates: {args.eval_noise}. Rules are written `name` or `name:param=value`.",
        "",
    ]
    for split in splits:
        lines += split_markdown(split, results[split], args.rules)
        if split == "dev":
            lines += ["### Tuning log", "", TUNING_LOG]
    md = "\n".join(lines)
    Path(str(args.out) + ".md").write_text(md)
    for partial in partials:
        partial.unlink()
    print(md)


if __name__ == "__main__":
    main()
