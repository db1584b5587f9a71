"""What ``torch.compile`` buys one gradient step at the mini suite's width, against what it costs (issue 22).

For each algorithm, one process, 1 torch thread, Hopper-v5 random-policy transitions, 2x64 networks:

1. eager steps on a fixed list of batches (ms per step, the median of ``--blocks`` blocks);
2. two compiled variants: the networks' forward passes (every ``EnsembleMLP``: the critics and their targets,
   IQL's value net; the actor's MLP trunk), and the whole ``_gradient_step`` (losses, backward, optimizer
   steps; recorded: whether it runs at all). Compile time = the wall time of the first ``--warmup`` steps beyond
   their eager cost; then ms per step as above;
3. the numerical effect: two models built with the same seed, one eager and one compiled, take the same
   ``--check-steps`` steps on the same batches; the largest absolute difference of any parameter is reported
   (0 would mean compiling keeps results bit-identical);
4. the break-even: compile seconds / (eager - compiled ms per step), against the gradient steps of one
   mini-suite lineage (``--lineage-steps``, default 50 iterations x 1,000 transitions, one step each).

Measure only on a quiet machine; the load average is recorded. Usage::

    OMP_NUM_THREADS=1 python benchmarks/compile_gain.py
    OMP_NUM_THREADS=1 python benchmarks/compile_gain.py --algos calql --steps 100 --blocks 3
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from manager_overhead import random_dataset  # a Hopper random-policy OfflineData

from sb3_active.offline import AWAC, IQL, CalQL, ReBRAC
from sb3_active.offline.networks import EnsembleMLP

RESULTS = Path(__file__).resolve().parent / "results"
ALGOS = {"awac": AWAC, "iql": IQL, "calql": CalQL, "rebrac": ReBRAC}


def make_model(algo: str, data: Any, seed: int) -> Any:
    model = ALGOS[algo]("MlpPolicy", gym.make("Hopper-v5"), policy_kwargs={"net_arch": [64, 64]}, seed=seed)
    model.set_offline_data(data)
    model.pretrain(data, 20)  # optimizers and step counters past their first step
    return model


def batches(model: Any, n: int) -> list[Any]:
    return [model._sample(model.replay_buffer.sample, model.batch_size) for _ in range(n)]


def compile_networks(model: Any) -> int:
    """Compile the forward of every ``EnsembleMLP`` and of the actor's trunk in place; the count compiled."""
    count = 0
    for module in model.policy.modules():
        if isinstance(module, EnsembleMLP):
            module.forward = th.compile(module.forward, dynamic=False)
            count += 1
    trunk = getattr(model.actor, "latent_pi", None) or getattr(model.actor, "mu", None)
    if trunk is not None:
        trunk.forward = th.compile(trunk.forward, dynamic=False)
        count += 1
    return count


def ms_per_step(step: Any, work: list[Any], blocks: int) -> float:
    times = []
    for _ in range(blocks):
        t = time.process_time()
        for batch in work:
            step(batch)
        times.append((time.process_time() - t) / len(work) * 1e3)
    return statistics.median(times)


def max_param_difference(a: Any, b: Any) -> float:
    pairs = zip(a.policy.parameters(), b.policy.parameters(), strict=True)
    return max(float((p.detach() - q.detach()).abs().max()) for p, q in pairs)


def variant(base: Any, kind: str, work: list[Any], args: argparse.Namespace, eager_ms: float) -> dict[str, Any]:
    """``kind`` = ``"networks"`` (the forward passes compiled) or ``"step"`` (the whole ``_gradient_step``):
    compile seconds (the warm-up's wall time beyond its eager cost), ms per step, the numerical difference."""
    model = copy.deepcopy(base)
    if kind == "networks":
        compile_networks(model)
        step = model._gradient_step
    else:
        step = th.compile(model._gradient_step)
    t0 = time.time()
    try:
        for batch in work[: args.warmup]:  # the first calls compile (and recompile for the policy delay's branches)
            step(batch)
    except Exception as exc:  # noqa: BLE001 - the outcome is the result
        return {"runs": f"no: {type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}
    compile_s = max(0.0, time.time() - t0 - args.warmup * eager_ms / 1e3)
    ms = ms_per_step(step, work, args.blocks)
    # numerics: an eager copy and a compiled copy of the same state take the same steps, the same RNG draws
    check_eager, check = copy.deepcopy(base), copy.deepcopy(base)
    check_step = check._gradient_step
    if kind == "networks":
        compile_networks(check)
    else:
        check_step = th.compile(check._gradient_step)
    for model_step in (check_eager._gradient_step, check_step):
        th.manual_seed(1)
        for batch in work[: args.check_steps]:
            model_step(batch)
    saved = eager_ms - ms
    return {
        "runs": "yes",
        "ms": ms,
        "speedup": eager_ms / ms,
        "compile_seconds": compile_s,
        "break_even_steps": compile_s / (saved / 1e3) if saved > 0 else None,
        "lineage_net_saving": (saved / 1e3 * args.lineage_steps - compile_s) / (eager_ms / 1e3 * args.lineage_steps),
        "max_param_difference": max_param_difference(check_eager, check),
    }


def measure(algo: str, args: argparse.Namespace, data: Any) -> dict[str, Any]:
    th.manual_seed(0)
    base = make_model(algo, data, seed=0)
    work = batches(base, args.steps)
    eager = copy.deepcopy(base)
    eager_ms = ms_per_step(eager._gradient_step, work, args.blocks)
    return {"algo": algo, "eager_ms": eager_ms,
            **{kind: variant(base, kind, work, args, eager_ms) for kind in ("networks", "step")}}


def markdown(out: dict[str, Any]) -> str:
    m = out["meta"]
    lines = [
        "# `torch.compile` of the gradient step: gain against compile time (issue 22)",
        "",
        f"Command: `{m['command']}`",
        "",
        (f"Code {m['git']}, {m['date']}, torch {m['torch']}, 1 torch thread, load average {m['load_before']} before "
         f"and {m['load_after']} after. {m['notes']}"),
        "",
        (f"Hopper-v5, 2x64 networks, d3rlpy-default batch sizes; ms per step = CPU time, median of {m['blocks']} "
         f"blocks of {m['steps']} steps on the same batches. Net saving per lineage: over "
         f"{m['lineage_steps']:,} gradient steps (one mini-suite lineage), compile time included. All algorithms run "
         "in one process, in the order of the table: a later one's compile time can be small because Dynamo and "
         "Inductor reuse what the process compiled before (a lineage job is a fresh process and pays it in full). "
         "Max parameter difference: after the check steps, eager against compiled from the same state; nonzero "
         "means compiling changes the numbers."),
        "",
        ("| algorithm | eager ms | compiled | runs | ms | speed-up | compile s | break-even steps "
         "| net saving per lineage | max parameter difference |"),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in out["rows"]:
        for kind, label in (("networks", "forward passes"), ("step", "whole step")):
            v = r[kind]
            if v["runs"] != "yes":
                lines.append(f"| {r['algo']} | {r['eager_ms']:.2f} | {label} | {v['runs']} | | | | | | |")
                continue
            be = "never" if v["break_even_steps"] is None else f"{v['break_even_steps']:,.0f}"
            lines.append(
                f"| {r['algo']} | {r['eager_ms']:.2f} | {label} | yes | {v['ms']:.2f} | {v['speedup']:.2f}x | "
                f"{v['compile_seconds']:.0f} | {be} | {100 * v['lineage_net_saving']:+.0f} % | "
                f"{v['max_param_difference']:.2g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--steps", type=int, default=200, help="steps per timed block")
    p.add_argument("--blocks", type=int, default=3)
    p.add_argument("--check-steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=20, help="first steps of a compiled variant, counted as compiling")
    p.add_argument("--lineage-steps", type=int, default=50_000)
    p.add_argument("--notes", default="")
    p.add_argument("--out", default=str(RESULTS / "compile_gain"))
    args = p.parse_args(argv)
    th.set_num_threads(1)
    load_before = "/".join(f"{x:.1f}" for x in os.getloadavg())
    data = random_dataset("Hopper-v5", 20_000)
    rows = []
    for algo in args.algos:
        rows.append(measure(algo, args, data))
        print(json.dumps(rows[-1]), flush=True)
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent, check=False).stdout.strip()
    out = {
        "meta": {
            "command": "python benchmarks/compile_gain.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
            "git": git or "?", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "torch": th.__version__,
            "load_before": load_before, "load_after": "/".join(f"{x:.1f}" for x in os.getloadavg()),
            "steps": args.steps, "blocks": args.blocks, "lineage_steps": args.lineage_steps, "notes": args.notes,
        },
        "rows": rows,
    }
    Path(args.out).with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    Path(args.out).with_suffix(".md").write_text(markdown(out))
    return out


if __name__ == "__main__":
    main()
