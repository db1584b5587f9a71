"""Where one fine-tuning iteration's CPU time goes, per algorithm and width (issue 22, step 1).

For each algorithm (ours, and SB3's own SAC as the yardstick) and each network width, one process:

1. a random-policy dataset of the env (``manager_overhead.random_dataset``) and the model on it;
2. ``--pretrain-steps`` offline gradient steps, the last half timed (``offline step``: ms per step), then the
   same number again under ``cProfile`` (the offline step's split into the ``train:`` categories) and one step
   under ``torch.utils.flop_counter.FlopCounterMode`` (the step's matmul FLOPs, forward and backward: with the
   timed step and this machine's single-thread ``sgemm`` rate, whether a step is bound by arithmetic or by
   per-op overhead);
3. ``ActiveO2O`` with that one candidate, rule ``fta``, ``--iterations`` iterations of ``--train-steps``
   + ``--eval-steps`` transitions, in a temporary run dir, under ``cProfile``; the first iteration is a
   warm-up and is not counted when ``--iterations`` > 1 (its share is subtracted using the history's
   per-iteration ``timing``).

The profile's cumulative times are split into the categories of the issue: environment stepping (the
simulator's own ``step``; the wrapper and VecEnv layers are counted apart), action selection during
collection, replay sampling, backward, optimizer steps, target updates, the rest of the gradient step
(forward passes and loss arithmetic), callbacks and the ledger, evaluation, persistence. cProfile adds a
cost per Python call, so the split is a guide to *where* the time goes; the unprofiled seconds per
transition are measured in a second, unprofiled run of the same iteration count and reported beside it.

Measure only on a quiet machine (the load average is recorded). Usage::

    OMP_NUM_THREADS=1 python benchmarks/iteration_profile.py                      # Hopper-v5, 2x64 and 2x256
    OMP_NUM_THREADS=1 python benchmarks/iteration_profile.py --algos sac td3bc --net-archs 64,64 --quick
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

RESULTS = Path(__file__).resolve().parent / "results"
ALGOS = ("sac", "td3bc", "rebrac", "iql", "cql", "calql", "awac")

#: category -> list of (path fragment, function name); the category's time is the largest cumulative time among
#: its matches (the outermost call), so nested matches are not counted twice.
CATEGORIES: dict[str, list[tuple[str, str]]] = {
    "env: simulator step": [("gymnasium/envs/mujoco", "step")],
    "env: wrappers and VecEnv": [("stable_baselines3/common/vec_env/dummy_vec_env.py", "step_wait")],
    "collection: action selection": [("off_policy_algorithm.py", "_sample_action")],
    "collection: total": [("off_policy_algorithm.py", "collect_rollouts")],
    "train: total": [("sb3_active/offline/", "train"), ("stable_baselines3/sac/sac.py", "train")],
    "train: replay sampling": [("sb3_active/offline/buffers.py", "sample"), ("sb3_active/offline/common.py", "_sample"),
                               ("stable_baselines3/common/buffers.py", "sample")],
    "train: backward": [("torch/_tensor.py", "backward")],
    "train: optimizer step": [("torch/optim/optimizer.py", "wrapper")],
    "train: zero_grad": [("torch/optim/optimizer.py", "zero_grad")],
    "train: target update": [("sb3_active/offline/", "polyak_lerp"), ("stable_baselines3/common/utils.py", "polyak_update")],
    "train: logger": [("stable_baselines3/common/logger.py", "record")],
    "callbacks and ledger": [("stable_baselines3/common/callbacks.py", "on_step")],
    "evaluation": [("sb3_active/online/lineage.py", "evaluate")],
    "persistence": [("sb3_active/online/lineage.py", "save"), ("sb3_active/storage.py", "atomic_write")],
    "iteration total": [("sb3_active/online/manager.py", "run")],
}


def cumulative(stats: pstats.Stats, path_part: str, func: str) -> float:
    best = 0.0
    for (file, _line, name), (_cc, _nc, _tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        if name == func and path_part in file.replace(os.sep, "/"):
            best = max(best, ct)
    return best


def split(stats: pstats.Stats) -> dict[str, float]:
    out = {cat: max(cumulative(stats, p, f) for p, f in pairs) for cat, pairs in CATEGORIES.items()}
    inner = sum(out[k] for k in ("train: replay sampling", "train: backward", "train: optimizer step",
                                 "train: zero_grad", "train: target update", "train: logger"))
    out["train: forward and loss (rest)"] = max(0.0, out["train: total"] - inner)
    return out


def sgemm_gflops(n: int = 1024, repeats: int = 5) -> float:
    """This machine's single-thread float32 matmul rate (GFLOP/s, best of ``repeats`` ``n``×``n`` products): the
    arithmetic bound a gradient step's FLOPs are compared with."""
    import torch as th

    a, b = th.randn(n, n), th.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def build(algo: str, env_id: str, data: Any, net_arch: list[int], seed: int = 0) -> Any:
    import gymnasium as gym
    from stable_baselines3 import SAC

    import sb3_active

    kwargs = {"policy_kwargs": {"net_arch": net_arch}, "seed": seed, "learning_starts": 0, "device": "cpu"}
    if algo == "sac":
        model = SAC("MlpPolicy", gym.make(env_id), **kwargs)
        sb3_active.offline.set_offline_data(model, data)
        return model
    cls = {"td3bc": sb3_active.TD3BC, "rebrac": sb3_active.ReBRAC, "iql": sb3_active.IQL, "cql": sb3_active.CQL,
           "calql": sb3_active.CalQL, "awac": sb3_active.AWAC}[algo]
    model = cls("MlpPolicy", gym.make(env_id), **kwargs)
    model.set_offline_data(data)
    return model


def one(algo: str, net_arch: list[int], args: argparse.Namespace, data: Any) -> dict[str, Any]:
    from sb3_active import ActiveO2O
    from sb3_active.offline import pretrain

    model = build(algo, args.env, data, net_arch)
    half = max(1, args.pretrain_steps // 2)
    pretrain(model, data, args.pretrain_steps - half, progress_bar=False)
    t0, c0 = time.perf_counter(), time.process_time()
    pretrain(model, data, half, progress_bar=False)
    offline = {"wall_ms_per_step": 1e3 * (time.perf_counter() - t0) / half,
               "cpu_ms_per_step": 1e3 * (time.process_time() - c0) / half}
    prof = cProfile.Profile()
    c0 = time.process_time()
    prof.enable()
    pretrain(model, data, half, progress_bar=False)
    prof.disable()
    profiled_s = time.process_time() - c0
    parts = split(pstats.Stats(prof))
    inner = ("train: replay sampling", "train: backward", "train: optimizer step", "train: zero_grad",
             "train: target update", "train: logger")
    offline["shares"] = {k: parts[k] / profiled_s for k in inner}
    offline["shares"]["train: forward and loss (rest)"] = max(0.0, 1.0 - sum(offline["shares"].values()))
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        pretrain(model, data, 1, progress_bar=False)
    offline["gflop_per_step"] = counter.get_total_flops() / 1e9
    offline["achieved_gflops"] = offline["gflop_per_step"] / (offline["cpu_ms_per_step"] / 1e3)
    budget = args.iterations * (args.train_steps + args.eval_steps)
    runs = {}
    for mode in ("plain", "profiled"):
        with tempfile.TemporaryDirectory() as tmp:
            fresh = build(algo, args.env, data, net_arch)
            fresh.set_parameters(model.get_parameters())
            selector = ActiveO2O({algo: fresh}, env=args.env, rule="fta", train_steps=args.train_steps,
                                 eval_steps=args.eval_steps, run_dir=Path(tmp) / "run", seed=0, pseudo_value=0.0)
            prof = cProfile.Profile() if mode == "profiled" else None
            c0, t0 = time.process_time(), time.perf_counter()
            if prof is not None:
                prof.enable()
            selector.learn(budget)
            if prof is not None:
                prof.disable()
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            timing = [h.get("timing", {}) for h in selector.history]
            runs[mode] = {"cpu_s": cpu, "wall_s": wall, "timing": timing}
            if prof is not None:
                runs[mode]["split_s"] = split(pstats.Stats(prof))
    counted = args.iterations - 1 if args.iterations > 1 else 1
    first = sum(v for v in (runs["plain"]["timing"][0] or {}).values() if isinstance(v, (int, float)))
    per_transition_ms = 1e3 * (runs["plain"]["wall_s"] - (first if args.iterations > 1 else 0.0)) / (
        counted * (args.train_steps + args.eval_steps))
    total = runs["profiled"]["split_s"]["iteration total"] or runs["profiled"]["cpu_s"]
    shares = {k: v / total for k, v in runs["profiled"]["split_s"].items() if k != "iteration total"}
    top = sorted(((k, v) for k, v in shares.items() if not k.endswith("total")), key=lambda kv: -kv[1])[:5]
    return {"algo": algo, "net_arch": net_arch, "offline": offline, "runs": runs,
            "wall_ms_per_transition_unprofiled": per_transition_ms, "shares": shares, "top5": top}


def markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    cats = [c for c in list(CATEGORIES) + ["train: forward and loss (rest)"] if c != "iteration total"]
    out = ["# One fine-tuning iteration's CPU time, by category", "", f"Command: `{meta['command']}`", "",
           (f"Date {meta['date']}; code {meta['git']}; {meta['machine']}; load average before {meta['load_before']}, "
            f"after {meta['load_after']}; torch threads {meta['torch_threads']}."), "",
           (f"Env {meta['env']}; {meta['iterations']} iterations of {meta['train_steps']} + {meta['eval_steps']} "
            "transitions (the first a warm-up when there are several), rule fta, one candidate, a temporary run dir; "
            "shares are of the profiled iteration time (cProfile inflates Python-heavy parts)."), "",
           "| algo | net | offline ms/step | online ms/transition (unprofiled) | " + " | ".join(cats) + " |",
           "|---|---|---|---|" + "---|" * len(cats)]
    for r in rows:
        out.append(f"| {r['algo']} | {'x'.join(map(str, r['net_arch']))} | {r['offline']['wall_ms_per_step']:.2f} | "
                   f"{r['wall_ms_per_transition_unprofiled']:.2f} | "
                   + " | ".join(f"{100 * r['shares'].get(c, 0.0):.0f} %" for c in cats) + " |")
    off_cats = [c for c in cats if c.startswith("train: ") and c != "train: total"]
    out += ["", "## One offline pretraining step", "",
            (f"CPU ms per step (timed unprofiled), its matmul GFLOP (forward + backward, `FlopCounterMode`), the rate it "
             f"achieves and that rate as a share of this machine's single-thread sgemm rate "
             f"({meta.get('sgemm_gflops_1thread', float('nan')):.0f} GFLOP/s, 1024³): a step far below it is bound by "
             "per-op overhead, not arithmetic. Then the step's split (shares of the profiled steps)."), "",
            "| algo | net | ms/step | GFLOP/step | GFLOP/s | % of sgemm | " + " | ".join(off_cats) + " |",
            "|---|---|---|---|---|---|" + "---|" * len(off_cats)]
    for r in rows:
        o = r["offline"]
        if "gflop_per_step" not in o:
            continue
        peak = meta.get("sgemm_gflops_1thread") or float("nan")
        out.append(f"| {r['algo']} | {'x'.join(map(str, r['net_arch']))} | {o['cpu_ms_per_step']:.2f} | "
                   f"{o['gflop_per_step']:.3f} | {o['achieved_gflops']:.1f} | {100 * o['achieved_gflops'] / peak:.0f} % | "
                   + " | ".join(f"{100 * o['shares'].get(c, 0.0):.0f} %" for c in off_cats) + " |")
    out += ["", "## Top five costs per run", ""]
    for r in rows:
        out.append(f"- {r['algo']} {'x'.join(map(str, r['net_arch']))}: "
                   + ", ".join(f"{k} {100 * v:.0f} %" for k, v in r["top5"]))
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    import mini_suite
    import torch as th
    from manager_overhead import random_dataset

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    p.add_argument("--net-archs", nargs="+", default=["64,64", "256,256"])
    p.add_argument("--pretrain-steps", type=int, default=400)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--train-steps", type=int, default=1000)
    p.add_argument("--eval-steps", type=int, default=1000)
    p.add_argument("--dataset-size", type=int, default=20_000)
    p.add_argument("--quick", action="store_true", help="2 iterations of 200 + 200, 100 pretraining steps")
    p.add_argument("--out", default=str(RESULTS / "iteration_profile"))
    args = p.parse_args(argv)
    if args.quick:
        args.iterations, args.train_steps, args.eval_steps, args.pretrain_steps = 2, 200, 200, 100
    th.set_num_threads(1)
    load_before = "/".join(f"{x:.1f}" for x in os.getloadavg())
    data = random_dataset(args.env, args.dataset_size)
    rows = []
    for arch in args.net_archs:
        for algo in args.algos:
            mini_suite.say(f"{algo} {arch}")
            rows.append(one(algo, [int(x) for x in arch.split(",")], args, data))
    meta = mini_suite.machine_meta()
    meta["sgemm_gflops_1thread"] = sgemm_gflops()
    meta.update({"command": "python benchmarks/iteration_profile.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
                 "load_before": load_before, "load_after": meta["load"], "torch_threads": th.get_num_threads(),
                 "env": args.env, "iterations": args.iterations, "train_steps": args.train_steps,
                 "eval_steps": args.eval_steps})
    Path(args.out + ".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    Path(args.out + ".md").write_text(markdown(rows, meta))
    mini_suite.say(f"wrote {args.out}.md")


if __name__ == "__main__":
    main()
