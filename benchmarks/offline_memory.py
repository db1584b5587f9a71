"""Resident memory of K = 16 offline-pretrained candidates sharing one 1 M-transition dataset.

Issue 3, deliverable 2: the offline transitions are stored once and shared
read-only by every model built on the same dataset; each model's own online
transitions live in its own buffer. Target: 16 models on one 1 M-transition
dataset in under 3 GB of resident memory (RSS) in one process.

What it does, in one process:

1. RSS after importing torch / SB3 / sb3_active (the interpreter's own floor).
2. Builds one synthetic Hopper-sized dataset (obs 11, act 3, ``--n-transitions``,
   default 1 M) as an ``OfflineData``; RSS and the bytes of its arrays.
3. Builds 16 models (``--grid paper``: AWAC, IQL, Cal-QL, ReBRAC × {default,
   half} batch size × {default, half} learning rate, the paper's K = 16;
   ``--grid six``: the six algorithms in turn with the same variants) on a real
   ``Hopper-v5`` env each (obs 11, act 3, like the data), each with an online
   replay buffer of ``--online-buffer-size`` transitions (default 800 K: the most
   one lineage can collect in the paper's run, a 1 M budget at 4 K training +
   1 K evaluation transitions per iteration); pretrains each for
   ``--pretrain-steps`` gradient steps on the shared data and then runs a short
   online ``learn(--online-steps)`` (``learning_starts`` set so that the last
   ``--online-updates`` steps train: the 2 shared cores cannot afford more) so that
   its own buffer, optimiser state and env exist. RSS after each model.
4. End-of-run projection: writes ``--fill-online-total`` transitions (default
   800 K, the training transitions of a whole 1 M-budget run, split evenly over
   the 16 buffers) into the online buffers' arrays, so that the pages a finished
   run has touched are resident, and measures RSS again. (numpy allocates the
   buffers lazily: an unfilled buffer costs address space, not RSS.)

Checks that every model holds *the same* ``OfflineData`` object (one copy).

Usage::

    .venv/bin/python benchmarks/offline_memory.py                  # paper grid, 1 M transitions
    .venv/bin/python benchmarks/offline_memory.py --grid six --suffix _six

Writes ``benchmarks/results/offline_memory[SUFFIX].json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
RESULTS = BENCH_DIR / "results"
sys.path.insert(0, str(BENCH_DIR))
from _offline_synthetic import ACT_DIM, OBS_DIM, synthetic_transitions

PAPER_ALGOS = ("awac", "iql", "calql", "rebrac")
SIX_ALGOS = ("iql", "cql", "calql", "rebrac", "awac", "td3bc")
VARIANTS = (("default", "default"), ("half", "default"), ("default", "half"), ("half", "half"))
TARGET_BYTES = 3 * 1024**3
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def rss() -> int:
    """Resident set size of this process, bytes."""
    return psutil.Process().memory_info().rss


def grid(name: str, k: int = 16) -> list[tuple[str, str, str]]:
    """``(algo, batch_variant, lr_variant)`` of the K candidates."""
    if name == "paper":
        return [(a, b, lr) for a in PAPER_ALGOS for b, lr in VARIANTS][:k]
    if name == "six":
        return [(SIX_ALGOS[i % 6], *VARIANTS[(i // 6) % 4]) for i in range(k)]
    raise SystemExit(f"unknown grid {name!r}: choose paper or six")


def _default(cls: type, name: str) -> Any:
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is not None:
            param = inspect.signature(init).parameters.get(name)
            if param is not None and param.default is not inspect.Parameter.empty:
                return param.default
    raise KeyError(f"{cls.__name__} has no default for {name}")


def _buffer_nbytes(buffer: Any) -> int:
    return sum(
        getattr(buffer, a).nbytes for a in _BUFFER_ARRAYS if isinstance(getattr(buffer, a, None), np.ndarray)
    )


def _fill_buffer(buffer: Any, n: int, rng: np.random.Generator) -> int:
    """Write ``n`` random transitions into the online buffer's arrays (what a run would leave there)."""
    n = min(n, buffer.buffer_size)
    for name in _BUFFER_ARRAYS:
        arr = getattr(buffer, name, None)
        if isinstance(arr, np.ndarray):
            arr[:n] = rng.standard_normal(arr[:n].shape).astype(arr.dtype)
    return n


def run(args: argparse.Namespace) -> dict[str, Any]:
    import gymnasium as gym
    import torch

    import sb3_active.data as sad
    from sb3_active.offline import ALGORITHMS

    torch.set_num_threads(args.threads)
    gc.collect()
    result: dict[str, Any] = {
        "command": shlex.join([".venv/bin/python", *sys.argv]),  # run from the repository root
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "settings": {k: v for k, v in vars(args).items()},
        "rss_after_imports": rss(),
    }
    arrays = synthetic_transitions(args.n_transitions, seed=0, obs_dim=OBS_DIM, act_dim=ACT_DIM)
    probe = gym.make("Hopper-v5")
    data = sad.OfflineData(
        **arrays,
        observation_space=probe.observation_space,
        action_space=gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32),
        dataset_id=f"synthetic-hopper-sized-{args.n_transitions}",
    )
    probe.close()
    del arrays
    gc.collect()
    result["dataset_nbytes"] = data.nbytes
    result["rss_after_dataset"] = rss()
    print(
        f"dataset {data.nbytes / 2**20:.0f} MiB, RSS {result['rss_after_dataset'] / 2**20:.0f} MiB",
        flush=True,
    )

    models, rows = [], []
    for i, (algo, batch_variant, lr_variant) in enumerate(grid(args.grid)):
        cls = ALGORITHMS[algo]
        kwargs: dict[str, Any] = {
            "buffer_size": args.online_buffer_size,
            "learning_starts": max(0, args.online_steps - args.online_updates),
            "seed": i,
            "verbose": 0,
            "device": "cpu",
        }
        batch = int(_default(cls, "batch_size"))
        kwargs["batch_size"] = batch // 2 if batch_variant == "half" else batch
        lr = _default(cls, "learning_rate")
        if lr_variant == "half" and isinstance(lr, float):
            kwargs["learning_rate"] = lr / 2
        before = rss()
        t0 = time.perf_counter()
        model = cls("MlpPolicy", gym.make("Hopper-v5"), **kwargs)
        model.pretrain(data, gradient_steps=args.pretrain_steps)
        model.learn(total_timesteps=args.online_steps)
        gc.collect()
        after = rss()
        buffer = model.replay_buffer
        row = {
            "index": i,
            "algo": algo,
            "batch_size": kwargs["batch_size"],
            "learning_rate": kwargs.get("learning_rate", lr if isinstance(lr, float) else str(lr)),
            "rss_delta": after - before,
            "rss_after": after,
            "seconds": time.perf_counter() - t0,
            "online_buffer_type": type(buffer).__name__,
            "online_buffer_capacity": getattr(buffer, "buffer_size", None),
            "online_buffer_nbytes_allocated": _buffer_nbytes(buffer),
            "shares_offline_data": getattr(model, "offline_data", None) is data,
            "parameters": sum(p.numel() for p in model.policy.parameters()),
        }
        rows.append(row)
        models.append(model)
        print(
            f"model {i:2d} {algo:7s} batch {row['batch_size']:4d}  +{row['rss_delta'] / 2**20:6.1f} MiB"
            f"  RSS {after / 2**20:7.0f} MiB  shares data: {row['shares_offline_data']}",
            flush=True,
        )
    result["models"] = rows
    result["rss_after_models"] = rss()
    per_model = args.fill_online_total // len(models)
    rng = np.random.default_rng(0)
    filled = sum(_fill_buffer(m.replay_buffer, per_model, rng) for m in models)
    gc.collect()
    result["online_transitions_filled"] = filled
    result["rss_after_filling_online"] = rss()
    result["peak_rss"] = max(result["rss_after_filling_online"], result["rss_after_models"])
    result["meets_target"] = result["peak_rss"] < TARGET_BYTES
    result["all_share_offline_data"] = all(r["shares_offline_data"] for r in rows)
    return result


def _mib(x: float) -> str:
    return f"{x / 2**20:,.0f} MiB"


def to_markdown(r: dict[str, Any]) -> str:
    s = r["settings"]
    lines = [
        "# Memory: 16 offline-pretrained candidates on one 1 M-transition dataset",
        "",
        f"Command: `{r['command']}`",
        "",
        (
            f"Date {r['date']}. Grid `{s['grid']}`; synthetic Hopper-sized dataset ({s['n_transitions']:,} transitions, "
            f"obs {OBS_DIM}, act {ACT_DIM}); per model: online buffer of {s['online_buffer_size']:,} transitions, "
            f"{s['pretrain_steps']} pretraining steps, `learn({s['online_steps']})` on its own Hopper-v5 env "
            f"(the last {s['online_updates']} steps with gradient updates); then "
            f"{r['online_transitions_filled']:,} online transitions written into the 16 buffers (the training "
            "transitions of a whole 1 M-budget run, 4 K train + 1 K eval per iteration)."
        ),
        "",
        "| stage | RSS |",
        "|---|---|",
        f"| after imports (torch, SB3, sb3_active) | {_mib(r['rss_after_imports'])} |",
        f"| + dataset ({_mib(r['dataset_nbytes'])} of arrays) | {_mib(r['rss_after_dataset'])} |",
        f"| + 16 models pretrained + short online learn | {_mib(r['rss_after_models'])} |",
        f"| + online buffers filled as at the end of a run | {_mib(r['rss_after_filling_online'])} |",
        "",
        (
            f"**Peak RSS {_mib(r['peak_rss'])}; target < 3 GiB: {'met' if r['meets_target'] else 'NOT met'}.** "
            f"Every model holds the same `OfflineData` object: {r['all_share_offline_data']}."
        ),
        "",
        "| # | algorithm | batch | lr | RSS added | online buffer | allocated (lazy) | shares data | params |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in r["models"]:
        lines.append(
            f"| {m['index']} | {m['algo']} | {m['batch_size']} | {m['learning_rate']} | {_mib(m['rss_delta'])} "
            f"| {m['online_buffer_type']} ({m['online_buffer_capacity']:,}) | {_mib(m['online_buffer_nbytes_allocated'])} "
            f"| {m['shares_offline_data']} | {m['parameters']:,} |"
        )
    if r.get("notes"):
        lines += ["", "## Notes", "", r["notes"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", default="paper", choices=("paper", "six"))
    parser.add_argument("--n-transitions", type=int, default=1_000_000)
    parser.add_argument("--online-buffer-size", type=int, default=800_000)
    parser.add_argument("--pretrain-steps", type=int, default=10)
    parser.add_argument("--online-steps", type=int, default=1000, help="environment steps of the short learn")
    parser.add_argument(
        "--online-updates",
        type=int,
        default=20,
        help="of which the last N train (learning_starts = steps - N)",
    )
    parser.add_argument("--fill-online-total", type=int, default=800_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--suffix", default="")
    parser.add_argument("--notes", default="")
    args = parser.parse_args(argv)
    result = run(args)
    result["notes"] = args.notes
    RESULTS.mkdir(parents=True, exist_ok=True)
    stem = RESULTS / f"offline_memory{args.suffix}"
    stem.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    stem.with_suffix(".md").write_text(to_markdown(result))
    print(to_markdown(result))


if __name__ == "__main__":
    main()
