"""One gradient step of the mini grid's lineages, alone and stacked (issue 22, the batched bank engine's lever).

Per algorithm of the grid (AWAC, IQL, Cal-QL, ReBRAC, 2x64 networks, their d3rlpy default batch sizes), the four
candidates of one bank seed — learning rate {default, x0.5} x batch size {default, x0.5} — take a gradient step on
random Hopper-shaped batches (11 observation, 3 action dimensions):

* **sequential**: each model's own ``_gradient_step``, one after the other (what the sequential engine runs);
* **pairs**: two stacks of the two candidates with equal batch sizes (what ``sb3-active bank --engine stacked``
  groups: no padded rows);
* **masked 4**: one stack of all four, the smaller batches padded and masked;
* **8 equal**: eight models of one batch size in one stack (two bank seeds' pairs of both learning rates: what
  stacking several seeds would give).

CPU time per step (``time.thread_time``, one torch thread), the median of ``--blocks`` blocks of ``--steps`` steps.
Measure on a quiet machine and say its load (``--load-note``).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/stacked_step.py --load-note "nothing else ran"
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_active.offline import AWAC, IQL, CalQL, ReBRAC
from sb3_active.offline.buffers import OfflineReplaySamples
from sb3_active.offline.stacked import stack_models

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
ALGOS = {"awac": AWAC, "iql": IQL, "calql": CalQL, "rebrac": ReBRAC}
OBS, ACT = 11, 3


class _Env(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (OBS,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (ACT,), np.float32)


def batch(rows: int, seed: int) -> OfflineReplaySamples:
    g = th.Generator().manual_seed(seed)
    return OfflineReplaySamples(
        observations=th.randn(rows, OBS, generator=g), actions=th.rand(rows, ACT, generator=g) * 2 - 1,
        next_observations=th.randn(rows, OBS, generator=g), dones=(th.rand(rows, 1, generator=g) < 0.05).float(),
        rewards=th.randn(rows, 1, generator=g), returns_to_go=th.randn(rows, 1, generator=g) * 10,
        next_actions=th.rand(rows, ACT, generator=g) * 2 - 1, next_action_mask=th.ones(rows, 1),
    )


def extras(cls: type, b: OfflineReplaySamples) -> OfflineReplaySamples:
    """Only the fields the algorithm's batches carry."""
    return b._replace(returns_to_go=b.returns_to_go if cls is CalQL else None,
                      next_actions=b.next_actions if cls is ReBRAC else None,
                      next_action_mask=b.next_action_mask if cls is ReBRAC else None)


def per_step(fn: Callable[[], Any], steps: int, blocks: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(blocks):
        start = time.thread_time()
        for _ in range(steps):
            fn()
        times.append((time.thread_time() - start) / steps)
    return statistics.median(times)


def measure(algo: str, steps: int, blocks: int) -> dict[str, Any]:
    cls = ALGOS[algo]
    full = int(cls("MlpPolicy", _Env(), device="cpu").batch_size)
    grid = [(lr, bs) for bs in (full, full // 2) for lr in (1.0, 0.5)]

    def models(points: list[tuple[float, int]]) -> list[Any]:
        out = []
        for i, (lr, bs) in enumerate(points):
            m = cls("MlpPolicy", _Env(), policy_kwargs={"net_arch": [64, 64]}, device="cpu", seed=i,
                    learning_rate=float(cls("MlpPolicy", _Env(), device="cpu").learning_rate) * lr, batch_size=bs)
            m.policy.set_training_mode(True)
            m._gradient_step(extras(cls, batch(bs, 100 + i)))  # optimizer moments exist
            out.append(m)
        return out

    four = models(grid)
    batches = [extras(cls, batch(bs, i)) for i, (_, bs) in enumerate(grid)]
    sequential = per_step(lambda: [m._gradient_step(b) for m, b in zip(four, batches, strict=True)], steps, blocks)
    pairs = [stack_models(four[:2]), stack_models(four[2:])]
    paired = per_step(lambda: (pairs[0].gradient_step(batches[:2]), pairs[1].gradient_step(batches[2:])), steps,
                      blocks)
    masked_stack = stack_models(models(grid))
    masked = per_step(lambda: masked_stack.gradient_step(batches), steps, blocks)
    eight = models([(1.0 if i % 2 else 0.5, full) for i in range(8)])
    eight_batches = [extras(cls, batch(full, 10 + i)) for i in range(8)]
    alone8 = per_step(lambda: [m._gradient_step(b) for m, b in zip(eight, eight_batches, strict=True)], steps, blocks)
    stack8 = stack_models(models([(1.0 if i % 2 else 0.5, full) for i in range(8)]))
    stacked8 = per_step(lambda: stack8.gradient_step(eight_batches), steps, blocks)
    return {"batch_sizes": [bs for _, bs in grid], "sequential_ms": 1e3 * sequential, "pairs_ms": 1e3 * paired,
            "masked4_ms": 1e3 * masked, "eight_alone_ms": 1e3 * alone8, "eight_stacked_ms": 1e3 * stacked8}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--blocks", type=int, default=3)
    p.add_argument("--load-note", default="")
    p.add_argument("--results", default=str(RESULTS))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    out: dict[str, Any] = {"algorithms": {}}
    for algo in args.algos:
        out["algorithms"][algo] = measure(algo, args.steps, args.blocks)
        print(f"[stacked_step] {algo}: {out['algorithms'][algo]}", flush=True)
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                         check=False).stdout.strip()
    out["meta"] = {"date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "git": git or "?",
                   "load": "/".join(f"{x:.1f}" for x in os.getloadavg()), "load_note": args.load_note,
                   "cpus": os.cpu_count(), "torch": th.__version__,
                   "command": "OMP_NUM_THREADS=1 python benchmarks/stacked_step.py " + shlex.join(
                       argv if argv is not None else sys.argv[1:])}
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    (results / "stacked_step.json").write_text(json.dumps(out, indent=1) + "\n")
    meta = out["meta"]
    lines = [
        "# One gradient step of the mini grid's lineages, alone and stacked", "",
        f"Command: `{meta['command']}`", "",
        (f"Date {meta['date']}, code {meta['git']}, {meta['cpus']} logical CPUs, torch {meta['torch']}, one thread; "
        f"load average {meta['load']} at the end; {meta['load_note'] or 'load not noted'}."), "",
        ("CPU ms for one step of every model of the group (2x64 networks, Hopper-shaped random batches); in brackets, "
        "against the same models stepped one after the other."), "",
        ("| algorithm | batch sizes | 4 alone | 2 stacks of equal batches | 1 masked stack of 4 | 8 alone (one batch size) "
        "| 1 stack of 8 |"),
        "|---|---|---|---|---|---|---|",
    ]
    for algo, r in out["algorithms"].items():
        s, e = r["sequential_ms"], r["eight_alone_ms"]
        lines.append(
            f"| {algo} | {', '.join(map(str, r['batch_sizes']))} | {s:.1f} | {r['pairs_ms']:.1f} "
            f"({r['pairs_ms'] / s:.2f}) | {r['masked4_ms']:.1f} ({r['masked4_ms'] / s:.2f}) | {e:.1f} | "
            f"{r['eight_stacked_ms']:.1f} ({r['eight_stacked_ms'] / e:.2f}) |")
    (results / "stacked_step.md").write_text("\n".join(lines) + "\n")
    return out


if __name__ == "__main__":
    main()
