"""Re-record lineage 0 of a committed mini-suite bank with today's code and compare its values bit for bit.

Issue 22's exactness check: the levers that made fine-tuning cheaper must leave a committed bank reproducible.
This script

1. writes the mini-suite study config of ``--dataset`` (``mini_suite.study_config``, same scale and options as
   the bank's own run) with one candidate: the bank's lineage 0, same algorithm, grid point, hyperparameters
   and candidate seed (``candidate_seed(seed, 0)``) as in the bank;
2. builds the dataset if it is missing (from ``--behavior-dir``, as the mini suite does), pretrains that
   candidate and records its lineage with ``sb3-active bank`` (lineage index 0, the bank's seed);
3. compares the new values with the committed ones: equal bit for bit, or the first iteration that differs
   (iteration 0 is the pretrained policy, so a difference there points to the dataset or the pretraining, a
   later one to fine-tuning), and writes ``RESULTS/lineage_repro_<dataset>_seed<s>.{json,md}``.

A dataset rebuilt on another machine can differ from the one the bank was recorded on (collection does not
reproduce across machines): the results give the dataset's return beside the committed facts' one, and its
fingerprint beside the one the facts kept, where they kept one. Where the dataset differs, the committed
values cannot decide whether the *code* still reproduces them; ``--reference-code REV`` then records the same
lineage a second time with the code of commit ``REV`` (a git worktree under ``--work``, the same venv, the
same dataset, this machine) and compares the two recordings bit for bit: the code check, free of the dataset.

    python benchmarks/lineage_repro.py --dataset reacher-medium --reference-code 00b7d55
    python benchmarks/lineage_repro.py --dataset inverted-double-pendulum-medium --bank-seed 1

Options this script does not know go to ``mini_suite.py`` (the bank's own scale options, e.g. ``--train-steps
200`` for Hopper's seed-0 bank). Re-running resumes (the run dirs are kept under ``--work``); ``--fresh`` starts
over.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mini_suite  # the study's config, CLI and facts helpers
from _code_versions import reference_worktree

ROOT = mini_suite.ROOT


def one_candidate_config(spec: mini_suite.DatasetSpec, bank: dict[str, Any], study: argparse.Namespace,
                         ) -> dict[str, Any]:
    """The study config of ``spec`` with the bank's lineage 0 as its only candidate (same name and settings)."""
    config = mini_suite.study_config(spec, study)
    body = next(iter(config.values()))
    first = bank["configs"][0]
    entry: dict[str, Any] = {"algo": first["algo"]}
    if first.get("grid_point"):
        entry["grid"] = {key: [value] for key, value in first["grid_point"].items()}
    if first.get("hyperparams"):
        entry["hyperparams"] = dict(first["hyperparams"])
    body["candidates"] = [entry]
    body["seeds"] = [int(bank["seeds"][0])]
    return config


def first_difference(a: np.ndarray, b: np.ndarray) -> int | None:
    """The first index where ``a`` and ``b`` differ (nan equal to nan), ``None`` when they are equal."""
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    bad = np.flatnonzero(~same)
    return int(bad[0]) if bad.size else None


def compare(committed: np.ndarray, new: np.ndarray) -> dict[str, Any]:
    if committed.shape != new.shape:
        return {"equal": False, "first_difference": 0, "reason": f"shapes {committed.shape} vs {new.shape}"}
    first = first_difference(committed, new)
    diff = np.abs(committed - new)
    return {
        "equal": first is None,
        "first_difference": first,
        "max_abs_difference": float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0,
        "n_different": int(np.sum(~((committed == new) | (np.isnan(committed) & np.isnan(new))))),
    }


def record_with_code(tree: Path, config_file: Path, runs: Path, seed: int, log: Path) -> None:
    """``sb3-active bank`` on ``config_file`` with the package of ``tree`` (first on ``PYTHONPATH``)."""
    program = ("import sb3_active; print('sb3_active from', sb3_active.__file__, flush=True); "
               "from sb3_active.experiments.cli import main; raise SystemExit(main())")
    cmd = [sys.executable, "-P", "-c", program, "bank",
           mini_suite.from_root(config_file), "--run-dir", mini_suite.from_root(runs), "--seed", str(seed),
           "--no-progress", "--workers", "0"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    mini_suite.say(f"$ PYTHONPATH={tree} {shlex.join(cmd)}  (log: {log})")
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
    if rc != 0:
        raise SystemExit(f"the reference code's bank failed (exit {rc}); see {log}")


def markdown(result: dict[str, Any]) -> str:
    c = result["comparison"]
    lines = [
        f"# Lineage 0 of `{result['bank_file']}` re-recorded",
        "",
        f"Command: `{result['command']}`",
        "",
        (f"Code: {result['meta']['git']} (the bank's own code is stated in `benchmarks/README.md`). "
         f"Date {result['meta']['date']}, {result['meta']['machine']}, load {result['meta']['load']} at the end. "
         f"Wall time {result['wall_seconds']:.0f} s."),
        "",
        (f"- Lineage: `{result['lineage']}`, seed {result['seed']}, {len(result['values_new'])} values "
         "(iteration 0 = the pretrained policy)."),
        (f"- Dataset return: {result['dataset_return_new']} here, {result['dataset_return_committed']} in the "
         f"committed facts. Fingerprint: {result['fingerprint_verdict']}."),
        f"- **Values equal bit for bit: {'yes' if c['equal'] else 'no'}.**"
        + ("" if c["equal"] else f" First difference at iteration {c['first_difference']}, "
           f"{c['n_different']} of {len(result['values_new'])} differ, max |diff| {c['max_abs_difference']:.3g}."),
        "",
        "| iteration | committed | re-recorded |",
        "|---|---|---|",
    ]
    for j, (a, b) in enumerate(zip(result["values_committed"], result["values_new"], strict=True)):
        if j < 5 or j == len(result["values_new"]) - 1 or (c["first_difference"] is not None and
                                                          abs(j - c["first_difference"]) <= 1):
            lines.append(f"| {j} | {a!r} | {b!r} |")
    ref = result.get("reference")
    if ref is not None:
        rc = ref["comparison"]
        lines += [
            "",
            f"## The code check: the same lineage recorded here by {ref['commit'][:7]}, same dataset",
            "",
            (f"- **{ref['commit'][:7]} and {result['meta']['git']} give equal values bit for bit: "
             f"{'yes' if rc['equal'] else 'no'}.**")
            + ("" if rc["equal"] else f" First difference at iteration {rc['first_difference']}, "
               f"{rc['n_different']} differ, max |diff| {rc['max_abs_difference']:.3g}."),
            ("- The reference recording beside the committed bank: "
             f"{'equal' if ref['vs_committed']['equal'] else 'not equal'} bit for bit "
             f"(first difference at iteration {ref['vs_committed']['first_difference']})."),
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--dataset", required=True, help="a mini-suite dataset name, e.g. reacher-medium")
    p.add_argument("--bank-seed", type=int, default=0)
    p.add_argument("--tag", default="mini_suite", help="prefix of the committed result files")
    p.add_argument("--behavior-dir", default=str(ROOT.parent / "shared" / "behavior"))
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "work" / "lineage_repro"))
    p.add_argument("--results", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--fresh", action="store_true", help="delete this dataset's run dirs first")
    p.add_argument("--reference-code", metavar="REV", default=None,
                   help="also record the lineage with the code of commit REV (same dataset) and compare")
    args, study_options = p.parse_known_args(argv)  # the rest: mini_suite's scale options, as the bank's run had
    results = Path(args.results)
    spec = mini_suite.DatasetSpec.parse(args.dataset)
    bank_file = mini_suite.result_bank_path(results, args.tag, spec.name, args.bank_seed)
    if not bank_file.is_file():
        raise SystemExit(f"{bank_file} does not exist: --dataset / --bank-seed must name a committed bank")
    bank = json.loads(bank_file.read_text())
    facts_file = mini_suite.facts_path(results, args.tag, spec.name, args.bank_seed)
    facts = json.loads(facts_file.read_text()) if facts_file.is_file() else {}

    study = mini_suite.parse_args(["--datasets", args.dataset, "--behavior-dir", args.behavior_dir, *study_options])
    config = one_candidate_config(spec, bank, study)
    body = next(iter(config.values()))
    if body["train_steps"] != bank["train_steps"] or body["eval_steps"] != bank["eval_steps"]:
        raise SystemExit(f"this config runs {body['train_steps']} + {body['eval_steps']} transitions per iteration, "
                         f"the bank {bank['train_steps']} + {bank['eval_steps']}: pass --train-steps "
                         f"{bank['train_steps']}")
    work = Path(args.work).resolve()
    runs = work / "runs"
    if args.fresh:
        for root in (runs, *work.glob("runs_code_*")):
            if (root / spec.name).exists():
                shutil.rmtree(root / spec.name)
    config_file = work / "configs" / f"{spec.name}.yml"
    config_file.parent.mkdir(parents=True, exist_ok=True)
    config_file.write_text(yaml.safe_dump(config, sort_keys=False))
    t0 = time.time()
    new_bank = mini_suite.bank_path(work, spec.name, args.bank_seed)
    if not new_bank.is_file():
        mini_suite.run_cli(["bank", mini_suite.from_root(config_file), "--run-dir", mini_suite.from_root(runs),
                            "--seed", str(args.bank_seed), "--no-progress", "--workers", "0"],
                           work / "logs" / f"{spec.name}_seed{args.bank_seed}.log")
    wall = time.time() - t0
    made = json.loads(new_bank.read_text())
    if made["names"][0] != bank["names"][0]:
        raise SystemExit(f"re-recorded lineage is {made['names'][0]!r}, the bank's lineage 0 {bank['names'][0]!r}")
    committed = np.asarray(bank["values"][0], dtype=float)
    new = np.asarray(made["values"][0], dtype=float)
    fingerprint = mini_suite.run_dir_dataset_fingerprint(work, spec.name, args.bank_seed)
    kept = facts.get("dataset_fingerprint")
    if kept is None:
        verdict = "the committed facts kept none (the bank predates that record)"
    else:
        verdict = "the same dataset" if (fingerprint or {}).get("sha256") == kept.get("sha256") else "another dataset"
    command = "python benchmarks/lineage_repro.py " + shlex.join(mini_suite.portable(argv if argv is not None else sys.argv[1:]))
    result = {
        "bank_file": mini_suite.from_root(bank_file),
        "lineage": bank["names"][0],
        "seed": int(bank["seeds"][0]),
        "command": command,
        "meta": mini_suite.machine_meta(),
        "wall_seconds": wall,
        "dataset_return_new": mini_suite.dataset_return(spec.dataset_id, fingerprint),
        "dataset_return_committed": facts.get("dataset_return"),
        "dataset_fingerprint_new": fingerprint,
        "fingerprint_verdict": verdict,
        "values_committed": committed.tolist(),
        "values_new": new.tolist(),
        "comparison": compare(committed, new),
        "packages": mini_suite.package_versions(),
        "reference": None,
    }
    if args.reference_code is not None:
        tree, full = reference_worktree(work, args.reference_code)
        ref_runs = work / f"runs_code_{full[:12]}"
        ref_bank = ref_runs / spec.name / f"seed_{args.bank_seed}" / "bank" / "bank.json"
        t1 = time.time()
        if not ref_bank.is_file():
            record_with_code(tree, config_file, ref_runs, args.bank_seed,
                             work / "logs" / f"{spec.name}_seed{args.bank_seed}_code_{full[:12]}.log")
        ref_values = np.asarray(json.loads(ref_bank.read_text())["values"][0], dtype=float)
        result["reference"] = {
            "commit": full,
            "wall_seconds": time.time() - t1,
            "values": ref_values.tolist(),
            "comparison": compare(ref_values, new),
            "vs_committed": compare(committed, ref_values),
        }
    stem = results / f"lineage_repro_{spec.name}_seed{args.bank_seed}"
    stem.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    stem.with_suffix(".md").write_text(markdown(result))
    mini_suite.say(f"equal bit for bit: {result['comparison']['equal']}; wrote {stem}.md")
    return result


if __name__ == "__main__":
    main()
