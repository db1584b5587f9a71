"""The online stage's own cost: manager overhead per iteration and peak memory, K = 16 SAC lineages.

What is measured (one process, CPU):

* **overhead** — per iteration, the wall time of the manager's own work: the rule's selection
  and forecasts, persistence (the lineage's model/RNG/replay rows, the best-policy snapshot,
  ``state.json``/``history.json``, the in-flight journal) and logging (TensorBoard), as a
  fraction of the iteration's time (fine-tuning + evaluation + that overhead). Read from the
  ``timing`` field the manager writes into every history record, plus a micro-benchmark of the
  per-transition ledger charge (BudgetCallback + journal listener) that runs inside ``learn``.
* **memory** — peak RSS of the process holding K SAC models (2×256 MLPs, SB3 defaults) that
  sample one shared ``OfflineData`` by reference (``sb3_active.offline.set_offline_data``),
  each with its own env copies and online replay buffer, after the run; against the dataset's
  size and against K private copies of it.

The run lives in ``--run-dir``, so an interrupted benchmark resumes where it stopped
(``ActiveO2O`` resumes its own run). Usage::

    .venv/bin/python benchmarks/manager_overhead.py            # K=16, Hopper-v5, 1000+1000 steps, 24 iterations
    .venv/bin/python benchmarks/manager_overhead.py --quick    # a 2-minute smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shlex
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import psutil
import torch as th

RESULTS = Path(__file__).resolve().parent / "results"


def rss_mib() -> float:
    return psutil.Process().memory_info().rss / 2**20


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def random_dataset(env_id: str, n_transitions: int, seed: int = 0):
    """Random-policy transitions of ``env_id`` as an ``OfflineData`` (stands in for a Minari dataset)."""
    from sb3_active.data import OfflineData

    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs = np.zeros((n_transitions, obs_dim), np.float32)
    nxt = np.zeros_like(obs)
    act = np.zeros((n_transitions, act_dim), np.float32)
    rew, term, trunc = (np.zeros(n_transitions, np.float32) for _ in range(3))
    ep = np.zeros(n_transitions, np.int64)
    o, _ = env.reset(seed=seed)
    episode = 0
    for k in range(n_transitions):
        a = env.action_space.sample()
        o2, r, te, tr, _ = env.step(a)
        obs[k], act[k], rew[k], nxt[k], term[k], trunc[k], ep[k] = o, a, r, o2, te, tr, episode
        o = o2
        if te or tr or k == n_transitions - 1:
            trunc[k] = 1.0 if not te else trunc[k]
            episode += 1
            o, _ = env.reset()
    return OfflineData(obs, act, rew, nxt, term, trunc, ep, env.observation_space, env.action_space,
                       dataset_id=f"random/{env_id}")


def ledger_charge_cost_us(n: int = 200_000) -> float:
    """Microseconds per transition of the ledger charge with a journal-like listener attached."""
    from sb3_active.callbacks import BudgetLedger

    ledger = BudgetLedger(10 * n, 1)
    counter = [0]

    def listener(lineage: int, kind: str, k: int) -> None:
        before = counter[0]
        counter[0] += k
        if counter[0] // 100 != before // 100:
            pass

    ledger.listeners.append(listener)
    t0 = time.perf_counter()
    for _ in range(n):
        ledger.charge(0, "train", 1)
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--train-steps", type=int, default=1000)
    parser.add_argument("--eval-steps", type=int, default=1000)
    parser.add_argument("--iterations", type=int, default=24, help="budget in iterations (>= k)")
    parser.add_argument("--dataset-size", type=int, default=200_000)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--net", type=int, default=256)
    parser.add_argument("--run-dir", default="benchmarks/work/manager_overhead_run")
    parser.add_argument("--out", default=str(RESULTS / "manager_overhead"))
    parser.add_argument("--quick", action="store_true", help="K=4, 200+200 steps, 6 iterations, small nets")
    args = parser.parse_args()
    if args.quick:
        args.k, args.train_steps, args.eval_steps, args.iterations = 4, 200, 200, 6
        args.dataset_size, args.net = 20_000, 64
        args.run_dir += "_quick"
        args.out += "_quick"
    command = " ".join([".venv/bin/python", "benchmarks/manager_overhead.py", *map(shlex.quote, sys.argv[1:])])

    from stable_baselines3 import SAC

    from sb3_active import ActiveO2O
    from sb3_active.offline import set_offline_data

    rss_start = rss_mib()
    data = random_dataset(args.env, args.dataset_size)
    rss_data = rss_mib()

    def make_models():
        models = {}
        for i in range(args.k):
            model = SAC("MlpPolicy", args.env, policy_kwargs={"net_arch": [args.net, args.net]},
                        learning_starts=0, buffer_size=args.buffer_size, seed=i,
                        learning_rate=3e-4 if i % 2 == 0 else 1.5e-4, batch_size=256 if i % 4 < 2 else 128)
            set_offline_data(model, data)  # by reference: K models, one copy of the data
            models[f"sac_{i:02d}"] = model
        return models

    models = make_models()
    rss_models = rss_mib()
    budget = args.iterations * (args.train_steps + args.eval_steps)
    selector = ActiveO2O(models, env=args.env, train_steps=args.train_steps, eval_steps=args.eval_steps,
                         run_dir=args.run_dir, tensorboard_log=os.path.join(args.run_dir, "tb"), seed=0)
    rss_selector = rss_mib()
    t0 = time.perf_counter()
    selector.learn(budget, progress_bar=False)
    wall = time.perf_counter() - t0

    rows = []
    for h in selector.history:
        t = h["timing"]
        own = t["select_s"] + t["persist_s"] + t["log_s"] + t["journal_s"]
        work = t["train_s"] + t["eval_s"]
        rows.append({"step": h["step"], "lineage": h["name"], "work_s": work, "overhead_s": own,
                     "select_s": t["select_s"], "persist_s": t["persist_s"], "log_s": t["log_s"],
                     "journal_s": t["journal_s"], "fraction": own / (own + work)})
    charge_us = ledger_charge_cost_us()
    overhead = np.array([r["overhead_s"] for r in rows])
    work = np.array([r["work_s"] for r in rows])
    charge_s = charge_us * 1e-6 * (args.train_steps + args.eval_steps)
    fraction = (overhead + charge_s) / (overhead + work)
    per_step = float(np.mean(work) / (args.train_steps + args.eval_steps))
    paper_work = per_step * 5000  # 4000 + 1000 transitions, same per-transition cost
    result = {
        "command": command,
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch_threads": th.get_num_threads(),
                    "load_average": os.getloadavg(), "python": platform.python_version(), "torch": th.__version__},
        "settings": {k: v for k, v in vars(args).items() if k not in ("out",)},
        "iterations_measured": len(rows),
        "wall_s": wall,
        "overhead": {
            "fraction_mean": float(fraction.mean()),
            "fraction_max": float(fraction.max()),
            "overhead_s_mean": float(overhead.mean()),
            "overhead_s_max": float(overhead.max()),
            "select_s_mean": float(np.mean([r["select_s"] for r in rows])),
            "persist_s_mean": float(np.mean([r["persist_s"] for r in rows])),
            "log_s_mean": float(np.mean([r["log_s"] for r in rows])),
            "journal_s_mean": float(np.mean([r["journal_s"] for r in rows])),
            "ledger_charge_us_per_transition": charge_us,
            "iteration_work_s_mean": float(work.mean()),
            "fraction_at_paper_iteration": float((overhead.mean() + charge_us * 5e-3) / (overhead.mean() + paper_work)),
            "target": 0.02,
        },
        "memory_mib": {
            "process_start_rss": rss_start,
            "after_dataset_rss": rss_data,
            "dataset_nbytes": data.nbytes / 2**20,
            "after_k_models_rss": rss_models,
            "after_selector_rss": rss_selector,
            "peak_rss": peak_rss_mib(),
            "k_private_copies_of_dataset": args.k * data.nbytes / 2**20,
        },
        "per_iteration": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    o, m = result["overhead"], result["memory_mib"]
    md = [
        f"# Manager overhead and memory, K = {args.k} SAC lineages ({args.env})",
        "",
        f"Command: `{command}`  ",
        (f"Machine: {result['machine']['platform']}, {result['machine']['cpu_count']} CPUs shared with other jobs "
        f"(load average at the end {result['machine']['load_average'][0]:.1f}), torch {th.__version__} CPU, "
        f"{result['machine']['torch_threads']} thread(s).  "),
        (f"Per iteration: {args.train_steps} training + {args.eval_steps} evaluation transitions, SAC "
        f"{args.net}x{args.net}, {len(rows)} iterations, rule `active`, TensorBoard on, run dir persisted every "
        "iteration."),
        "",
        "| quantity | value |",
        "|---|---|",
        (f"| manager overhead / iteration time (mean, incl. per-transition ledger charges) | "
        f"{100 * o['fraction_mean']:.2f} % (target < 2 %) |"),
        f"| same, worst iteration | {100 * o['fraction_max']:.2f} % |",
        (f"| same, extrapolated to the paper's 4000 + 1000-transition iteration | "
        f"{100 * o['fraction_at_paper_iteration']:.2f} % |"),
        f"| overhead per iteration (mean / max) | {o['overhead_s_mean'] * 1e3:.1f} / {o['overhead_s_max'] * 1e3:.1f} ms |",
        f"| of which selection + forecasts | {o['select_s_mean'] * 1e3:.2f} ms |",
        f"| of which persistence (model, RNG, replay rows, best, state) | {o['persist_s_mean'] * 1e3:.1f} ms |",
        f"| of which TensorBoard logging | {o['log_s_mean'] * 1e3:.1f} ms |",
        f"| of which in-flight journal | {o['journal_s_mean'] * 1e3:.2f} ms |",
        f"| ledger charge per transition | {o['ledger_charge_us_per_transition']:.2f} µs |",
        f"| iteration work (fine-tune + evaluate), mean | {o['iteration_work_s_mean']:.1f} s |",
        f"| offline dataset ({args.dataset_size} transitions) | {m['dataset_nbytes']:.1f} MiB |",
        (f"| RSS: start / +dataset / +{args.k} models / +selector | {m['process_start_rss']:.0f} / "
        f"{m['after_dataset_rss']:.0f} / {m['after_k_models_rss']:.0f} / {m['after_selector_rss']:.0f} MiB |"),
        f"| peak RSS of the whole run | {m['peak_rss']:.0f} MiB |",
        f"| what {args.k} private copies of the dataset would add | {m['k_private_copies_of_dataset']:.0f} MiB |",
        "",
    ]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
