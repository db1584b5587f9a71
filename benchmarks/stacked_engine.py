"""Recording one curve bank of the mini grid with each engine, side by side (issue 22, the batched bank engine).

The bank of the mini suite's 16-candidate grid on one dataset (default InvertedDoublePendulum-medium), a few
iterations per lineage, is recorded twice from the same pretrained candidates: by ``sb3-active bank --engine
sequential`` (each lineage alone, as a live run) and by ``--engine stacked`` (the candidates that differ only in
their learning rates fine-tuned in lockstep, their gradient steps stacked). Both run as one process each (``--workers
0``: in the driver, one torch thread), one after the other, so that their wall and CPU times compare. Reported:

* wall and CPU seconds of each engine's whole bank command (pretraining excluded: it runs once, before);
* per algorithm, the seconds its lineages took (a stacked job's seconds count once for its whole stack);
* how far apart the two engines' values are (the stacked engine equals the sequential one to rounding, which the
  environment amplifies over the iterations).

The pretraining steps only decide the weights the lineages start from, not the cost of a fine-tuning step, so the
benchmark pretrains briefly (``--pretrain-steps``, default 500). Measure on a quiet machine and say its load
(``--load-note``); the load average is recorded. A rerun reuses the pretrained candidates and re-times both banks.

Usage::

    python benchmarks/stacked_engine.py --behavior-dir ../shared/behavior --load-note "nothing else ran"
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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
import mini_suite  # the mini grid's config

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ENGINES = ("sequential", "stacked")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="inverted-double-pendulum-medium", help="a mini-suite dataset")
    p.add_argument("--behavior-dir", default=str(ROOT.parent / "shared" / "behavior"))
    p.add_argument("--pretrain-steps", type=int, default=500)
    p.add_argument("--n-iterations", type=int, default=1, help="iterations per lineage")
    p.add_argument("--train-steps", type=int, default=None, help="default: the mini scale's")
    p.add_argument("--eval-steps", type=int, default=None, help="default: the mini scale's")
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "work" / "stacked_engine"))
    p.add_argument("--results", default=str(RESULTS))
    p.add_argument("--tag", default="stacked_engine")
    p.add_argument("--device", default="cpu", help="torch device of every model (cuda on a GPU machine)")
    p.add_argument("--load-note", default="", help="what else ran (measure on a quiet machine)")
    return p.parse_args(argv)


def write_config(args: argparse.Namespace, work: Path) -> tuple[Path, str]:
    spec = mini_suite.DatasetSpec.parse(args.dataset)
    suite_args = mini_suite.parse_args(["--datasets", args.dataset, "--behavior-dir", args.behavior_dir,
                                        "--pretrain-steps", str(args.pretrain_steps),
                                        *(["--train-steps", str(args.train_steps)] if args.train_steps else []),
                                        *(["--eval-steps", str(args.eval_steps)] if args.eval_steps else [])])
    config = mini_suite.study_config(spec, suite_args)
    config[spec.name]["device"] = args.device
    path = work / "config.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path, spec.name


def run(argv: list[str], log: Path) -> tuple[float, float]:
    """Run a CLI command; return its wall and CPU (children's user + system) seconds."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    with open(log, "w") as fh:
        subprocess.run(argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, check=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def records(seed_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((seed_dir / "bank").glob("lineage_*.json"))]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    work, results = Path(args.work).resolve(), Path(args.results).resolve()
    work.mkdir(parents=True, exist_ok=True)
    config, name = write_config(args, work)
    cli = mini_suite.cli()
    pretrained = work / "pretrained"
    print(f"[stacked_engine] pretraining into {pretrained}", flush=True)
    run([*cli, "pretrain", str(config), "--run-dir", str(pretrained), "--workers", "1", "--no-progress"],
        work / "pretrain.log")
    source = pretrained / name / "seed_0"
    out: dict[str, Any] = {"engines": {}}
    for engine in ENGINES:
        run_dir = work / engine
        if run_dir.exists():
            shutil.rmtree(run_dir)  # every timing is of a whole bank, never of a resume
        target = run_dir / name / "seed_0"
        shutil.copytree(source, target)
        for stale in ("bank", "online", ".lock"):
            path = target / stale
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
        print(f"[stacked_engine] recording the bank with engine {engine}", flush=True)
        wall, cpu = run([*cli, "bank", str(config), "--run-dir", str(run_dir), "--workers", "0", "--no-progress",
                         "--n-iterations", str(args.n_iterations), "--engine", engine], work / f"bank_{engine}.log")
        recs = records(target)
        per_algo: dict[str, float] = {}
        seen_stacks: set[tuple[str, ...]] = set()
        for r in recs:
            algo = r["name"].split("-")[0]
            stack = tuple(r.get("stack") or [r["name"]])
            if stack in seen_stacks:
                continue
            seen_stacks.add(stack)
            per_algo[algo] = per_algo.get(algo, 0.0) + float(r["seconds"])
        out["engines"][engine] = {"wall_s": wall, "cpu_s": cpu, "per_algorithm_s": per_algo,
                                  "jobs": len(seen_stacks),
                                  "values": {r["name"]: r["values"] for r in recs}}
    seq, stk = out["engines"]["sequential"], out["engines"]["stacked"]
    diffs = {n: float(np.max(np.abs(np.array(stk["values"][n]) - np.array(v)) / np.maximum(np.abs(v), 1.0)))
             for n, v in seq["values"].items()}
    out["value_relative_difference"] = diffs
    out["speedup_wall"] = seq["wall_s"] / stk["wall_s"]
    out["speedup_cpu"] = seq["cpu_s"] / stk["cpu_s"]
    out["meta"] = {**mini_suite.machine_meta(), "load_note": args.load_note, "dataset": args.dataset,
                   "device": args.device,
                   "pretrain_steps": args.pretrain_steps, "n_iterations": args.n_iterations,
                   "command": "python benchmarks/stacked_engine.py " + shlex.join(
                       mini_suite.portable(argv if argv is not None else sys.argv[1:]))}
    results.mkdir(parents=True, exist_ok=True)
    (results / f"{args.tag}.json").write_text(json.dumps(out, indent=1) + "\n")
    (results / f"{args.tag}.md").write_text(markdown(out, yaml.safe_load(config.read_text())[name]))
    print(f"[stacked_engine] wrote {results / (args.tag + '.md')}", flush=True)
    return out


def markdown(out: dict[str, Any], config: dict[str, Any]) -> str:
    meta = out["meta"]
    seq, stk = out["engines"]["sequential"], out["engines"]["stacked"]
    lines = [
        "# Recording a bank with the stacked engine against the sequential one",
        "",
        f"Command: `{meta['command']}`",
        "",
        (f"Machine: {meta['machine']}, load average {meta['load']} at the end; {meta['load_note'] or 'load not noted'}. "
        f"Code: {meta['git']}, {meta['date']}. Device: {meta.get('device', 'cpu')}."),
        "",
        (f"Bank: {meta['dataset']}, the mini grid ({len(seq['values'])} candidates, 2x64 networks), "
        f"{meta['n_iterations']} iteration(s) of {config['train_steps']} training + {config['eval_steps']} evaluation "
        f"transitions per lineage, from candidates pretrained for {meta['pretrain_steps']} steps. Each engine's bank "
        "command ran alone, in one process (`--workers 0`), one torch thread."),
        "",
        "| engine | jobs | wall s | CPU s |",
        "|---|---|---|---|",
        f"| sequential | {seq['jobs']} | {seq['wall_s']:.0f} | {seq['cpu_s']:.0f} |",
        f"| stacked | {stk['jobs']} | {stk['wall_s']:.0f} | {stk['cpu_s']:.0f} |",
        "",
        f"Speed-up of the stacked engine: {out['speedup_wall']:.2f}x wall, {out['speedup_cpu']:.2f}x CPU.",
        "",
        "Per algorithm (seconds its lineages' jobs took; a stack counts once):",
        "",
        "| algorithm | sequential s | stacked s | stacked / sequential |",
        "|---|---|---|---|",
    ]
    for algo, s in seq["per_algorithm_s"].items():
        t = stk["per_algorithm_s"].get(algo, float("nan"))
        lines.append(f"| {algo} | {s:.0f} | {t:.0f} | {t / s:.2f} |")
    worst = max(out["value_relative_difference"].values())
    lines += ["", (f"Largest relative difference between the engines' values of one lineage: {worst:.2g} "
              "(rounding of the batched products, amplified by the environment over the iterations)."), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
