"""What one evaluation transition costs: a bare env step, against the step plus the action through
``model.predict`` (SB3's path, what evaluations used before issue 22), through
``sb3_active.online.evaluation.policy_actor`` with ``policy._predict`` inside (its first version) and through
``policy_actor`` as it is (the policy's deterministic head, ``online.deterministic_head``, where the class is known).
All three give the same actions bit for bit; the script checks it.

Writes ``benchmarks/results/eval_speed.{json,md}`` with the command, the machine's load before and after, and
the check that both paths gave the same actions. Measure on an otherwise idle machine (1 torch thread).

    python benchmarks/eval_speed.py [--envs Hopper-v5 InvertedDoublePendulum-v5] [--steps 3000] [--repeats 5]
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
from unittest import mock

import gymnasium as gym
import numpy as np
import torch as th

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def rollout(env: gym.Env, act: Any, steps: int) -> tuple[float, list[np.ndarray]]:
    """CPU seconds of ``steps`` env steps acting with ``act`` (``None``: a fixed zero action), and the actions."""
    obs, _ = env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    actions = []
    t0 = time.process_time()
    for _ in range(steps):
        action = zero if act is None else act(obs)
        actions.append(action)
        obs, _r, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return time.process_time() - t0, actions


def measure(env_id: str, algo: str, net_arch: list[int], steps: int, repeats: int) -> dict[str, Any]:
    from stable_baselines3 import SAC, TD3

    from sb3_active.offline import AWAC, IQL, TD3BC, CalQL
    from sb3_active.online.deterministic_head import deterministic_head
    from sb3_active.online.evaluation import policy_actor

    cls = {"sac": SAC, "td3": TD3, "iql": IQL, "td3bc": TD3BC, "awac": AWAC, "calql": CalQL}[algo]
    env = gym.make(env_id)
    model = cls("MlpPolicy", env, policy_kwargs={"net_arch": net_arch}, seed=0)
    with mock.patch("sb3_active.online.evaluation.deterministic_head", lambda policy: None):
        through_predict = policy_actor(model, deterministic=True)
    paths = {
        "bare env step": None,
        "model.predict": lambda obs: model.predict(obs, deterministic=True)[0],
        "policy_actor via _predict": through_predict,
        "policy_actor": policy_actor(model, deterministic=True),
    }
    best: dict[str, float] = {}
    actions: dict[str, list[np.ndarray]] = {}
    for _ in range(repeats):  # interleaved, the minimum of each: the least disturbed run
        for name, act in paths.items():
            seconds, acts = rollout(env, act, steps)
            best[name] = min(best.get(name, float("inf")), seconds)
            actions[name] = acts
    same = all(
        len(actions[name]) == len(actions["model.predict"])
        and all(np.array_equal(a, b) for a, b in zip(actions["model.predict"], actions[name]))
        for name in ("policy_actor via _predict", "policy_actor")
    )
    ms = {k: 1000.0 * v / steps for k, v in best.items()}
    return {
        "env": env_id, "algo": algo, "net_arch": net_arch, "steps": steps, "repeats": repeats,
        "ms_per_transition": ms,
        "ratio_to_bare_step": {k: v / ms["bare env step"] for k, v in ms.items()},
        "speedup_policy_actor_vs_predict": ms["model.predict"] / ms["policy_actor"],
        "speedup_head_vs_predict_path": ms["policy_actor via _predict"] / ms["policy_actor"],
        "lean_head": deterministic_head(model.policy) is not None,
        "same_actions": bool(same),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["Hopper-v5", "InvertedDoublePendulum-v5"])
    p.add_argument("--algos", nargs="+", default=["sac", "iql", "td3bc"])
    p.add_argument("--net-arch", default="64,64")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--notes", default="")
    args = p.parse_args(argv)
    th.set_num_threads(1)
    net_arch = [int(x) for x in args.net_arch.split(",")]
    load_before = os.getloadavg()
    rows = [measure(e, a, net_arch, args.steps, args.repeats) for e in args.envs for a in args.algos]
    load_after = os.getloadavg()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False).stdout
    out = {
        "command": "python benchmarks/eval_speed.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit.strip(),
        "cpus": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": load_after,
        "torch_threads": th.get_num_threads(),
        "rows": rows,
        "notes": args.notes,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "eval_speed.json").write_text(json.dumps(out, indent=1) + "\n")
    md = [
        "# One evaluation transition: bare env step, `model.predict`, `policy_actor`", "",
        ("`policy_actor via _predict` is the evaluation path's first version (`policy._predict` under inference "
         "mode); `policy_actor` is today's, with the policy's deterministic head (`online/deterministic_head.py`: "
         "the same torch functions without module dispatch or a distribution object). The head's gain is the ratio "
         "of the two."), "",
        f"Command: `{out['command']}`", "",
        (f"Date {out['date']}; code {out['commit']}; {out['cpus']} logical CPUs; load average before "
         f"{'/'.join(f'{x:.1f}' for x in load_before)}, after {'/'.join(f'{x:.1f}' for x in load_after)}; "
         f"torch threads {out['torch_threads']}. CPU time per transition, the minimum of {args.repeats} interleaved "
         f"runs of {args.steps} deterministic steps from reset seed 0; untrained networks (the cost of acting does "
         "not depend on the weights)."), "",
        ("| env | algo | net | bare env step (ms) | + `model.predict` (ms, × bare) | + `policy_actor via _predict` "
         "(ms, × bare) | + `policy_actor` (ms, × bare) | speed-up vs predict | head's gain | same actions |"),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ms, x = r["ms_per_transition"], r["ratio_to_bare_step"]
        md.append(
            f"| {r['env']} | {r['algo']} | {'x'.join(map(str, r['net_arch']))} | {ms['bare env step']:.3f} | "
            f"{ms['model.predict']:.3f} ({x['model.predict']:.2f}×) | {ms['policy_actor via _predict']:.3f} "
            f"({x['policy_actor via _predict']:.2f}×) | {ms['policy_actor']:.3f} ({x['policy_actor']:.2f}×) | "
            f"{r['speedup_policy_actor_vs_predict']:.2f}× | {r['speedup_head_vs_predict_path']:.2f}× | "
            f"{r['same_actions']} |"
        )
    if args.notes:
        md += ["", "## Notes", "", args.notes]
    (RESULTS / "eval_speed.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return out


if __name__ == "__main__":
    main()
