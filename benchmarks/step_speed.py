"""One lineage's online step, today's code against a reference commit (issue 22's per-lineage targets).

For each algorithm (SB3's own SAC beside them, unmodified, as the yardstick) this times the CPU cost of one
online transition of a fine-tuning lineage: an ``ActiveO2O`` run with one candidate and rule ``fta`` (collection,
gradient steps on the offline + online mix, evaluation, ledger and persistence), Hopper-v5, 1 torch thread. The
cost of ``k`` iterations is the CPU time of a ``1 + k``-iteration run less that of a 1-iteration run from the same
weights and seed, so start-up and the first iteration's one-off work are left out; per transition it is that
difference over ``k × (train_steps + eval_steps)``.

Each code version runs in its own process, with its package first on ``PYTHONPATH`` (the reference is a git
worktree under ``--work``); the versions alternate for ``--repeats`` rounds and each keeps its fastest round.
Writes ``RESULTS/step_speed.{json,md}`` with the command, the machine and its load. Measure on an otherwise idle
machine.

    OMP_NUM_THREADS=1 python benchmarks/step_speed.py [--reference 7d0c677] [--algos sac td3bc ...] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ALGOS = ("sac", "td3bc", "rebrac", "iql", "calql", "awac")


# ------------------------------------------------------------------------------------------ the worker
def _build(algo: str, env_id: str, data: Any, net_arch: list[int]) -> Any:
    import gymnasium as gym
    from stable_baselines3 import SAC

    import sb3_active

    kwargs = {"policy_kwargs": {"net_arch": net_arch}, "seed": 0, "learning_starts": 0, "device": "cpu"}
    if algo == "sac":
        model = SAC("MlpPolicy", gym.make(env_id), **kwargs)
        sb3_active.offline.set_offline_data(model, data)
        return model
    cls = {"td3bc": sb3_active.TD3BC, "rebrac": sb3_active.ReBRAC, "iql": sb3_active.IQL,
           "calql": sb3_active.CalQL, "awac": sb3_active.AWAC}[algo]
    model = cls("MlpPolicy", gym.make(env_id), **kwargs)
    model.set_offline_data(data)
    return model


def _cpu_seconds(algo: str, params: Any, data: Any, args: argparse.Namespace, iterations: int) -> float:
    from sb3_active import ActiveO2O

    model = _build(algo, args.env, data, args.net_arch)
    model.set_parameters(params)
    with tempfile.TemporaryDirectory() as tmp:
        selector = ActiveO2O({algo: model}, env=args.env, rule="fta", train_steps=args.train_steps,
                             eval_steps=args.eval_steps, run_dir=Path(tmp) / "run", seed=0, pseudo_value=0.0)
        c0 = time.process_time()
        selector.learn(iterations * (args.train_steps + args.eval_steps))
        return time.process_time() - c0


def worker(args: argparse.Namespace) -> dict[str, Any]:
    """Time every algorithm with the ``sb3_active`` first on ``sys.path`` (the code under test)."""
    import torch as th

    import sb3_active
    from sb3_active.offline import pretrain

    package = Path(sb3_active.__file__).resolve().parent
    if package != Path(os.environ["STEP_SPEED_PACKAGE"]):  # before any timing: the code under test or nothing
        raise SystemExit(f"the worker imported {package}, not {os.environ['STEP_SPEED_PACKAGE']}")
    th.set_num_threads(1)
    sys.path.insert(0, str(Path(sb3_active.__file__).resolve().parents[1] / "benchmarks"))
    from manager_overhead import random_dataset  # the code tree's own copy (the same function in both)

    data = random_dataset(args.env, args.dataset_size)
    rows = {}
    for algo in args.algos:
        model = _build(algo, args.env, data, args.net_arch)
        pretrain(model, data, args.pretrain_steps, progress_bar=False)
        params = model.get_parameters()
        one = _cpu_seconds(algo, params, data, args, 1)
        more = _cpu_seconds(algo, params, data, args, 1 + args.iterations)
        transitions = args.iterations * (args.train_steps + args.eval_steps)
        rows[algo] = {"cpu_ms_per_transition": 1e3 * (more - one) / transitions,
                      "cpu_s_1_iteration": one, f"cpu_s_{1 + args.iterations}_iterations": more}
    return {"package": str(package), "rows": rows}


# ------------------------------------------------------------------------------------------ the driver
def run_worker(tree: Path, argv: list[str]) -> dict[str, Any]:
    """Run :func:`worker` in a process with ``tree``'s package first on the path; it refuses to time another one."""
    expected = str((tree / "sb3_active").resolve())
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "STEP_SPEED_PACKAGE": expected}
    done = subprocess.run([sys.executable, "-P", str(Path(__file__).resolve()), "--worker", *argv], env=env,
                          cwd=tree, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"the worker on {tree} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def markdown(result: dict[str, Any]) -> str:
    ref, now = result["reference_commit"][:7], result["commit"]
    lines = [
        "# One lineage's online step: today's code against a reference commit", "",
        f"Command: `{result['command']}`", "",
        (f"Date {result['date']}; code {now} against {ref}; {result['cpus']} logical CPUs; load average before "
         f"{result['load_before']}, after {result['load_after']}; 1 torch thread. {result['env']}, networks "
         f"{'x'.join(map(str, result['net_arch']))}, {result['iterations']} iterations of {result['train_steps']} + "
         f"{result['eval_steps']} transitions timed (a {1 + result['iterations']}-iteration run less a 1-iteration "
         f"one, each candidate pretrained {result['pretrain_steps']} steps on {result['dataset_size']} random "
         f"transitions); CPU ms per online transition, the fastest of {result['repeats']} alternating rounds."), "",
        (f"| algorithm | {ref} (ms) | {ref} / SB3 SAC | {now} (ms) | {now} / SB3 SAC | {now} / {ref} | "
         "issue 22's target |"),
        "|---|---|---|---|---|---|---|",
    ]
    for algo, row in result["rows"].items():
        target = "yardstick" if algo == "sac" else ("≤ 0.70×" if algo == "calql" else "≤ 0.85×")
        lines.append(
            f"| {algo} | {row['reference_ms']:.3f} | {row['reference_vs_sac']:.2f} | {row['ms']:.3f} | "
            f"{row['vs_sac']:.2f} | {row['vs_reference']:.2f}× | {target} |")
    if result["notes"]:
        lines += ["", "## Notes", "", result["notes"]]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reference", default="7d0c677", help="the commit to compare with (issue 22: 7d0c677)")
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--net-arch", type=lambda s: [int(x) for x in s.split(",")], default=[64, 64])
    p.add_argument("--iterations", type=int, default=2, help="iterations timed after the first")
    p.add_argument("--train-steps", type=int, default=500)
    p.add_argument("--eval-steps", type=int, default=500)
    p.add_argument("--pretrain-steps", type=int, default=200)
    p.add_argument("--dataset-size", type=int, default=20_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "work" / "step_speed"))
    p.add_argument("--out", default=str(RESULTS / "step_speed"))
    p.add_argument("--notes", default="", help="text for a Notes section (e.g. what else ran)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if "sac" not in args.algos:  # the yardstick is always timed
        args.algos = ["sac", *args.algos]
    if args.worker:
        out = worker(args)
        print(json.dumps(out))
        return out
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # not in the worker: it imports the code under test
    from _code_versions import reference_worktree
    from mini_suite import portable

    tree, full = reference_worktree(Path(args.work), args.reference)
    worker_argv = [a for a in argv if a not in ("--worker",)]
    load_before = "/".join(f"{x:.1f}" for x in os.getloadavg())
    best: dict[str, dict[str, float]] = {"reference": {}, "now": {}}
    for round_ in range(args.repeats):
        for label, code in (("reference", tree), ("now", ROOT)):
            print(f"[step_speed] round {round_ + 1}/{args.repeats}: {label} ({code.name})", flush=True)
            for algo, row in run_worker(code, worker_argv)["rows"].items():
                best[label][algo] = min(best[label].get(algo, float("inf")), row["cpu_ms_per_transition"])
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                            check=False).stdout.strip()
    if subprocess.run(["git", "status", "--porcelain", "sb3_active"], cwd=ROOT, capture_output=True, text=True,
                      check=False).stdout.strip():
        commit += "+uncommitted"  # the package measured is not the commit's
    rows = {}
    for algo in args.algos:
        ref, now = best["reference"][algo], best["now"][algo]
        rows[algo] = {"reference_ms": ref, "ms": now, "vs_reference": now / ref,
                      "reference_vs_sac": ref / best["reference"]["sac"], "vs_sac": now / best["now"]["sac"]}
    result = {
        "command": "OMP_NUM_THREADS=1 python benchmarks/step_speed.py " + shlex.join(portable(argv)),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit, "reference_commit": full,
        "cpus": os.cpu_count(), "load_before": load_before,
        "load_after": "/".join(f"{x:.1f}" for x in os.getloadavg()),
        **{k: getattr(args, k) for k in ("env", "net_arch", "iterations", "train_steps", "eval_steps",
                                          "pretrain_steps", "dataset_size", "repeats", "notes")},
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
