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
    return OfflineData(
        obs,
        act,
        rew,
        nxt,
        term,
        trunc,
        ep,
        env.observation_space,
        env.action_space,
        dataset_id=f"random/{env_id}",
    )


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


def paper_scale_components(
    data,
    env_id: str,
    k: int,
    n_iterations: int,
    history_record: dict,
    train_steps: int = 4000,
    eval_steps: int = 1000,
) -> dict:
    """Each part of a paper-scale iteration (SAC 2x256, batch 256, 4000 + 1000 transitions), measured alone.

    Fine-tuning cost = measured time of one gradient step + one env step with action selection,
    times 4000; evaluation = 1000 measured predict + env steps. Manager cost = a lineage save with
    4000 new replay rows, a best snapshot, state.json/history.json at N history records, a rule
    selection with K lineages at N, the in-flight journal updates.
    """
    import tempfile

    from stable_baselines3 import SAC

    from sb3_active.callbacks import BudgetLedger
    from sb3_active.offline import set_offline_data
    from sb3_active.online.envs import resolve_env_factories
    from sb3_active.online.evaluation import EvaluationProtocol
    from sb3_active.online.lineage import Lineage
    from sb3_active.selection.rules import make_rule
    from sb3_active.selection.state import SelectionState
    from sb3_active.storage import atomic_write_json

    model = SAC("MlpPolicy", env_id, learning_starts=0, buffer_size=1_000_000, seed=0)
    set_offline_data(model, data)
    env_factory, eval_factory = resolve_env_factories(env_id, None, 0)
    lineage = Lineage(model, 0, "sac", env_factory, eval_factory, EvaluationProtocol(eval_steps), seed=0)
    ledger = BudgetLedger(10**9, 1)
    lineage.fine_tune(200, ledger)  # warm-up: 200 transitions and gradient steps
    t0 = time.perf_counter()
    lineage.fine_tune(200, ledger)
    per_train_transition = (time.perf_counter() - t0) / 200
    t0 = time.perf_counter()
    lineage.evaluate(None)
    per_eval_transition = (time.perf_counter() - t0) / eval_steps
    buffer = model.replay_buffer
    for _ in range(train_steps):  # 4000 more rows, as one iteration adds
        buffer.add(
            buffer.observations[0],
            buffer.next_observations[0],
            buffer.actions[0],
            buffer.rewards[:1],
            buffer.dones[:1],
            [{}],
        )
    lineage.new_rows = train_steps
    rule = make_rule("active")
    state = SelectionState(k, n_iterations, -100.0, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(n_iterations - 1):
        state.record(int(rng.integers(k)), float(rng.normal()))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        manifest = lineage.save(folder / "lineage")
        os.link(folder / "lineage" / manifest["model"], folder / "best.zip")
        history = [dict(history_record, forecast_mean=[0.0] * k, forecast_scale=[1.0] * k)] * n_iterations
        atomic_write_json(folder / "state.json", {"selection": state.to_dict(), "history": history})
        atomic_write_json(folder / "history.json", history)
        persist = time.perf_counter() - t0
        model_mib = (folder / "lineage" / manifest["model"]).stat().st_size / 2**20
    t0 = time.perf_counter()
    for _ in range(10):
        rule.select(state)
    select = (time.perf_counter() - t0) / 10
    lineage.close()
    work = train_steps * per_train_transition + eval_steps * per_eval_transition
    return {
        "per_train_transition_s": per_train_transition,
        "per_eval_transition_s": per_eval_transition,
        "iteration_work_s": work,
        "persist_s": persist,
        "select_s": select,
        "model_file_mib": model_mib,
        "train_steps": train_steps,
        "eval_steps": eval_steps,
        "n_history_records": n_iterations,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--train-steps", type=int, default=400)
    parser.add_argument("--eval-steps", type=int, default=400)
    parser.add_argument("--iterations", type=int, default=20, help="budget in iterations (>= k)")
    parser.add_argument("--dataset-size", type=int, default=200_000)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--net", type=int, default=64, help="hidden width of the run's SAC models")
    parser.add_argument("--batch-size", type=int, default=64, help="batch size of the run's SAC models")
    parser.add_argument("--paper-iterations", type=int, default=200, help="N of the paper-scale estimate")
    parser.add_argument("--run-dir", default="benchmarks/work/manager_overhead_run")
    parser.add_argument("--out", default=str(RESULTS / "manager_overhead"))
    parser.add_argument("--quick", action="store_true", help="K=4, 100+100 steps, 5 iterations, 20k dataset")
    args = parser.parse_args()
    if args.quick:
        args.k, args.train_steps, args.eval_steps, args.iterations = 4, 100, 100, 5
        args.dataset_size = 20_000
        args.run_dir += "_quick"
        args.out += "_quick"
    command = " ".join(
        [".venv/bin/python", "benchmarks/manager_overhead.py", *map(shlex.quote, sys.argv[1:])]
    )

    from stable_baselines3 import SAC

    from sb3_active import ActiveO2O
    from sb3_active.offline import set_offline_data

    def make_models(net: int, batch_size: int) -> dict:
        models = {}
        for i in range(args.k):
            model = SAC(
                "MlpPolicy",
                args.env,
                policy_kwargs={"net_arch": [net, net]},
                learning_starts=0,
                buffer_size=args.buffer_size,
                seed=i,
                learning_rate=3e-4 if i % 2 == 0 else 1.5e-4,
                batch_size=batch_size if i % 4 < 2 else batch_size // 2,
            )
            set_offline_data(model, data)  # by reference: K models, one copy of the data
            models[f"sac_{i:02d}"] = model
        return models

    # -- memory: K paper-size SAC models (2x256, SB3 defaults, 1M-row online buffers) on one dataset
    rss_start = rss_mib()
    data = random_dataset(args.env, args.dataset_size)
    rss_data = rss_mib()
    big = make_models(256, 256)
    rss_models = rss_mib()
    big_selector = ActiveO2O(
        big,
        env=args.env,
        train_steps=args.train_steps,
        eval_steps=args.eval_steps,
        run_dir=os.path.join(args.run_dir, "memory_probe"),
        seed=0,
        pseudo_value=0.0,
    )
    rss_selector = rss_mib()
    shared = all(m.replay_buffer.offline_data is data for m in big.values())
    big_selector.close()
    del big, big_selector

    # -- overhead: a real run, K lineages, rule active, TensorBoard on, persisted every iteration
    models = make_models(args.net, args.batch_size)
    budget = args.iterations * (args.train_steps + args.eval_steps)
    selector = ActiveO2O(
        models,
        env=args.env,
        train_steps=args.train_steps,
        eval_steps=args.eval_steps,
        run_dir=os.path.join(args.run_dir, "run"),
        tensorboard_log=os.path.join(args.run_dir, "tb"),
        seed=0,
    )
    t0 = time.perf_counter()
    selector.learn(budget, progress_bar=False)
    wall = time.perf_counter() - t0
    peak_after_run = peak_rss_mib()

    rows = []
    for h in selector.history:
        t = h["timing"]
        own = t["select_s"] + t["persist_s"] + t["log_s"] + t["journal_s"]
        work = t["train_s"] + t["eval_s"]
        rows.append(
            {
                "step": h["step"],
                "lineage": h["name"],
                "work_s": work,
                "overhead_s": own,
                "select_s": t["select_s"],
                "persist_s": t["persist_s"],
                "log_s": t["log_s"],
                "journal_s": t["journal_s"],
                "fraction": own / (own + work),
            }
        )
    charge_us = ledger_charge_cost_us()
    overhead = np.array([r["overhead_s"] for r in rows])
    work = np.array([r["work_s"] for r in rows])
    charge_s = charge_us * 1e-6 * (args.train_steps + args.eval_steps)
    fraction = (overhead + charge_s) / (overhead + work)
    log_s = float(np.mean([r["log_s"] for r in rows]))
    journal_per_transition = float(np.mean([r["journal_s"] for r in rows])) / (
        args.train_steps + args.eval_steps
    )

    paper = paper_scale_components(data, args.env, args.k, args.paper_iterations, selector.history[-1])
    paper_transitions = paper["train_steps"] + paper["eval_steps"]
    paper_overhead = (
        paper["persist_s"]
        + paper["select_s"]
        + log_s
        + (journal_per_transition + charge_us * 1e-6) * paper_transitions
    )
    paper["log_s"] = log_s
    paper["journal_and_ledger_s"] = (journal_per_transition + charge_us * 1e-6) * paper_transitions
    paper["overhead_s"] = paper_overhead
    paper["fraction"] = paper_overhead / (paper_overhead + paper["iteration_work_s"])
    result = {
        "command": command,
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch_threads": th.get_num_threads(),
            "load_average": os.getloadavg(),
            "python": platform.python_version(),
            "torch": th.__version__,
        },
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
            "log_s_mean": log_s,
            "journal_s_mean": float(np.mean([r["journal_s"] for r in rows])),
            "ledger_charge_us_per_transition": charge_us,
            "iteration_work_s_mean": float(work.mean()),
            "target": 0.02,
        },
        "paper_scale": paper,
        "memory_mib": {
            "process_start_rss": rss_start,
            "after_dataset_rss": rss_data,
            "dataset_nbytes": data.nbytes / 2**20,
            "after_k_paper_size_models_rss": rss_models,
            "after_selector_rss": rss_selector,
            "models_share_one_dataset": shared,
            "peak_rss_after_run": peak_after_run,
            "k_private_copies_of_dataset": args.k * data.nbytes / 2**20,
        },
        "per_iteration": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    o, m, p = result["overhead"], result["memory_mib"], result["paper_scale"]
    mc = result["machine"]
    md = [
        f"# Manager overhead and memory, K = {args.k} SAC lineages ({args.env})",
        "",
        f"Command: `{command}`  ",
        (
            f"Machine: {mc['platform']}, {mc['cpu_count']} CPUs shared with other jobs (load average at the end "
            f"{mc['load_average'][0]:.1f}), torch {th.__version__} CPU, {mc['torch_threads']} thread(s)."
        ),
        "",
        (
            f"**Measured run**: {len(rows)} iterations of {args.train_steps} training + {args.eval_steps} evaluation "
            f"transitions, SAC {args.net}x{args.net} (batch {args.batch_size}/{args.batch_size // 2}), rule `active`, "
            f"TensorBoard on, run dir persisted after every iteration. Small networks and short iterations make "
            f"the iteration cheap, so the overhead fraction is an upper bound for real runs."
        ),
        "",
        "| quantity | value |",
        "|---|---|",
        (
            f"| manager overhead / iteration time, mean (incl. per-transition ledger charges) | "
            f"{100 * o['fraction_mean']:.2f} % (target < 2 %) |"
        ),
        f"| same, worst iteration | {100 * o['fraction_max']:.2f} % |",
        f"| overhead per iteration (mean / max) | {o['overhead_s_mean'] * 1e3:.1f} / {o['overhead_s_max'] * 1e3:.1f} ms |",
        f"| of which selection + forecasts | {o['select_s_mean'] * 1e3:.2f} ms |",
        f"| of which persistence (model, RNG, replay rows, best, state) | {o['persist_s_mean'] * 1e3:.1f} ms |",
        f"| of which TensorBoard logging | {o['log_s_mean'] * 1e3:.1f} ms |",
        f"| of which in-flight journal | {o['journal_s_mean'] * 1e3:.2f} ms |",
        f"| ledger charge per transition | {o['ledger_charge_us_per_transition']:.2f} µs |",
        f"| iteration work (fine-tune + evaluate), mean | {o['iteration_work_s_mean']:.2f} s |",
        "",
        (
            f"**Paper scale** (each part measured alone): SAC 2x256, batch 256, {p['train_steps']} + {p['eval_steps']} "
            f"transitions per iteration, K = {args.k}, N = {p['n_history_records']} history records."
        ),
        "",
        "| quantity | value |",
        "|---|---|",
        f"| manager overhead / iteration time | {100 * p['fraction']:.3f} % |",
        f"| iteration work (4000 x train step + 1000 x eval step) | {p['iteration_work_s']:.1f} s |",
        (
            f"| overhead: persistence ({p['model_file_mib']:.1f} MiB model, 4000 rows, state at N) / selection / "
            f"logging / journal + ledger | {p['persist_s'] * 1e3:.0f} / {p['select_s'] * 1e3:.2f} / "
            f"{p['log_s'] * 1e3:.1f} / {p['journal_and_ledger_s'] * 1e3:.1f} ms |"
        ),
        "",
        (
            f"**Memory**: {args.k} paper-size SAC models (2x256, 1M-row online buffers, allocated lazily) sampling one "
            f"shared dataset by reference (shared: {m['models_share_one_dataset']})."
        ),
        "",
        "| quantity | value |",
        "|---|---|",
        f"| offline dataset ({args.dataset_size} transitions) | {m['dataset_nbytes']:.1f} MiB |",
        (
            f"| RSS: start / +dataset / +{args.k} models / +ActiveO2O (2 envs per lineage) | "
            f"{m['process_start_rss']:.0f} / {m['after_dataset_rss']:.0f} / {m['after_k_paper_size_models_rss']:.0f} / "
            f"{m['after_selector_rss']:.0f} MiB |"
        ),
        f"| peak RSS of the process (after the measured run) | {m['peak_rss_after_run']:.0f} MiB |",
        f"| what {args.k} private copies of the dataset would add | {m['k_private_copies_of_dataset']:.0f} MiB |",
        "",
    ]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
