"""Quality of the pretrained policies: return after ``pretrain`` vs the dataset's and a random policy's.

Issue 3, "Benchmarks / Quality": pretrain each algorithm of ``sb3_active.offline``
on the mini-suite datasets (``sb3active/inverted-double-pendulum/medium-v0``,
``sb3active/hopper/medium-v0``, built by ``make datasets``) for a fixed number of
gradient steps, with each class's own defaults, and report the pretrained policy's
mean return (deterministic actions, ``--episodes`` episodes with reset seeds
10000, 10001, ...) next to the dataset's mean episode return (its behaviour policy)
and the random-policy return. A return far below the dataset's average means a
bug, not bad luck. The return is also measured at ``--evals`` evenly spaced points
during pretraining (the learning curve).

``--recipe paper`` builds ours with ``recipe="paper"``; ``--reference-settings reproduction``
trains d3rlpy's side with the settings of its own reproduction script
(``reproductions/offline/<algo>.py``, ReBRAC only) instead of its config defaults; ``--seed``
seeds both sides. Each of these gets its own run file.

Resumable: one JSON per algorithm × dataset in
``benchmarks/results/offline_quality_runs/``; finished ones (same steps, episodes,
seed) are skipped. The table ``benchmarks/results/offline_quality.{md,json}`` is
rebuilt from all run files after every run (``--table-only``: just rebuild it). d3rlpy's side
also resumes mid-run: its training state at every ``--evals`` checkpoint and every 5,000 steps is kept in
``benchmarks/work/`` (``_offline_d3rlpy_quality.py``), so the same command, started again, goes on
from the last checkpoint to the same weights; a longer run of the same settings continues a shorter
one (100 K after 20 K).

Usage::

    .venv/bin/python benchmarks/offline_quality.py sb3active/inverted-double-pendulum/medium-v0 \\
        sb3active/hopper/medium-v0 --steps 20000
    nohup nice .venv/bin/python benchmarks/offline_quality.py ... > benchmarks/work/quality.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
RESULTS = BENCH_DIR / "results"
RUNS = RESULTS / "offline_quality_runs"
ALGOS = ("iql", "cql", "calql", "rebrac", "awac", "td3bc")
LABELS = {
    "iql": "IQL",
    "cql": "CQL",
    "calql": "Cal-QL",
    "rebrac": "ReBRAC",
    "awac": "AWAC",
    "td3bc": "TD3+BC",
}
EVAL_SEED = 10_000


def evaluate(model: Any, env: Any, episodes: int, seed: int = EVAL_SEED) -> list[float]:
    """Undiscounted returns of ``episodes`` deterministic episodes, reset seeds ``seed + e``."""
    returns = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def code_version() -> str:
    """``<git HEAD>`` of the checkout plus a hash of ``sb3_active/offline/*.py`` as imported (they may be uncommitted)."""
    import hashlib
    import subprocess

    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False
    ).stdout.strip()
    digest = hashlib.sha1()
    for path in sorted((ROOT / "sb3_active" / "offline").glob("*.py")):
        digest.update(path.read_bytes())
    return f"{head or '?'}+offline-src-{digest.hexdigest()[:10]}"


CODE_VERSION = code_version()


def command_line() -> str:
    """This run's command, from the checkout's root (no absolute path of the machine)."""
    script = Path(sys.argv[0]).resolve()
    name = str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else script.name
    return shlex.join([".venv/bin/python", name, *sys.argv[1:]])


def run_file(
    dataset_id: str,
    algo: str,
    library: str = "ours",
    net_arch: list[int] | None = None,
    variant: str = "",
    seed: int = 0,
    steps: int = 0,
) -> Path:
    """``<dataset>__<algo>[__net..][__<variant>_<steps>][__seed<n>][__d3rlpy].json``; ``variant``: a recipe
    or d3rlpy settings other than the defaults (``paper``, ``reproduction``); seed 0 keeps the old names."""
    suffix = "" if library == "ours" else f"__{library}"
    net = "" if not net_arch else "__net" + "x".join(map(str, net_arch))
    var = f"__{variant}_{steps}" if variant else ""
    seeded = f"__seed{seed}" if seed else ""
    return RUNS / f"{dataset_id.replace('/', '__')}__{algo}{net}{var}{seeded}{suffix}.json"


def variant_of(args: argparse.Namespace, library: str) -> str:
    """The run's non-default setting: ours' ``--recipe``, d3rlpy's ``--reference-settings`` ('' = defaults)."""
    if library == "ours":
        return "" if args.recipe == "d3rlpy" else args.recipe
    return "" if args.reference_settings == "defaults" else args.reference_settings


def parse_net_arch(text: str | None) -> list[int] | None:
    """``"64,64"`` -> ``[64, 64]``; ``None``/empty: each library's default (2 x 256 for both)."""
    if not text:
        return None
    return [int(x) for x in text.split(",") if x.strip()]


class TorchScriptPolicy:
    """A d3rlpy policy saved with ``save_policy`` (TorchScript), with SB3's ``predict`` signature."""

    def __init__(self, path: str) -> None:
        import torch

        self._torch = torch
        self._policy = torch.jit.load(path)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        with self._torch.no_grad():
            x = self._torch.as_tensor(np.asarray(obs, dtype=np.float32)[None])
            return self._policy(x)[0].numpy(), None


def _reference_values(data: Any, env: Any) -> tuple[float, float]:
    """(dataset mean episode return, random-policy return) of ``data``."""
    from sb3_active.data import random_policy_value

    meta = data.metadata
    dataset_mean = float(meta.get("behavior_mean_return", np.mean(data.episode_returns())))
    random_return = meta.get("ref_min_score")
    if random_return is None:
        random_return = random_policy_value(
            data.env_spec.id if data.env_spec is not None else env, n_episodes=10
        )
    return dataset_mean, float(random_return)


def run_reference(dataset_id: str, algo: str, args: argparse.Namespace) -> dict[str, Any]:
    """The same measurement for d3rlpy 2.8.1's implementation (trained in its venv, evaluated here)."""
    import subprocess

    from offline_speed import ensure_d3rlpy_venv

    from sb3_active.data import load_dataset

    data = load_dataset(dataset_id)
    env = data.make_env(eval=True)
    work = BENCH_DIR / "work"
    work.mkdir(parents=True, exist_ok=True)
    slug = dataset_id.replace("/", "__")
    npz = work / f"quality_{slug}.npz"
    if not npz.exists():
        fields = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")
        np.savez(npz, **{k: getattr(data, k) for k in fields}, episode_ids=data.episode_ids)
    checkpoints = sorted({round(args.steps * (k + 1) / args.evals) for k in range(args.evals)})
    python = ensure_d3rlpy_venv()
    proc = subprocess.run(
        [
            str(python),
            str(BENCH_DIR / "_offline_d3rlpy_quality.py"),
            str(npz),
            algo,
            str(args.steps),
            # one stem per run's settings: its checkpoints' policies and resumable state (a longer run of the same
            # settings continues a shorter one's training; concurrent seeds do not overwrite each other)
            str(work / f"quality_{slug}_{algo}{'_net' + args.net_arch.replace(',', 'x') if args.net_arch else ''}"
                f"_{args.reference_settings}_seed{args.seed}_d3rlpy"),
            ",".join(map(str, checkpoints)),
            args.net_arch or "",
            args.reference_settings,
            str(args.seed),
        ],
        capture_output=True,
        text=True,
        check=False,
        cwd=str(BENCH_DIR),
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("@@RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"d3rlpy {algo} failed (rc={proc.returncode}): {proc.stderr[-2000:]}")
    reply = json.loads(lines[-1][len("@@RESULT ") :])
    curve = []
    for saved in reply["policies"]:
        returns = evaluate(TorchScriptPolicy(saved["path"]), env, args.episodes)
        curve.append({"steps": saved["steps"], "mean_return": float(np.mean(returns)), "returns": returns})
        print(
            f"  d3rlpy {LABELS[algo]} {dataset_id} step {saved['steps']}: return {np.mean(returns):.1f}",
            flush=True,
        )
    dataset_mean, random_return = _reference_values(data, env)
    final = curve[-1]
    denominator = dataset_mean - random_return
    return {
        "dataset_id": dataset_id,
        "algo": algo,
        "library": "d3rlpy 2.8.1",
        "settings": args.reference_settings,
        "steps": args.steps,
        "episodes": args.episodes,
        "seed": args.seed,
        # the reproduction script's encoders are 3 x 256 (_offline_d3rlpy_quality.reproduction_options)
        "net_arch": [256, 256, 256]
        if args.reference_settings == "reproduction"
        else parse_net_arch(args.net_arch),
        "mean_return": final["mean_return"],
        "std_return": float(np.std(final["returns"])),
        "returns": final["returns"],
        "curve": curve,
        "dataset_mean_return": dataset_mean,
        "dataset_episodes": len(data.episode_returns()),
        "dataset_transitions": data.n_transitions,
        "random_return": random_return,
        "normalized_vs_dataset": 100.0 * (final["mean_return"] - random_return) / denominator
        if denominator
        else None,
        "pretrain_seconds": reply["seconds"],  # with a resumed run's earlier seconds
        "resumed_at_step": reply.get("resumed_at_step", 0),  # 0: trained in one go
        "steps_per_second": args.steps / reply["seconds"] if reply["seconds"] else None,
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": command_line(),
    }


def run_one(dataset_id: str, algo: str, args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from sb3_active.data import load_dataset
    from sb3_active.offline import ALGORITHMS

    torch.manual_seed(args.seed)
    data = load_dataset(dataset_id)
    env = data.make_env(eval=True)
    net_arch = parse_net_arch(args.net_arch)
    extra: dict[str, Any] = {} if net_arch is None else {"policy_kwargs": {"net_arch": net_arch}}
    if args.recipe != "d3rlpy":
        extra["recipe"] = args.recipe
    model = ALGORITHMS[algo]("MlpPolicy", env, seed=args.seed, verbose=0, device="cpu", **extra)
    curve = []
    done_steps = 0
    t0 = time.perf_counter()
    train_seconds = 0.0
    checkpoints = sorted({round(args.steps * (k + 1) / args.evals) for k in range(args.evals)})
    for target in checkpoints:
        t1 = time.perf_counter()
        model.pretrain(data, gradient_steps=target - done_steps, log_interval=10**9)
        train_seconds += time.perf_counter() - t1
        done_steps = target
        returns = evaluate(model, env, args.episodes)
        curve.append({"steps": done_steps, "mean_return": float(np.mean(returns)), "returns": returns})
        print(f"  {LABELS[algo]} {dataset_id} step {done_steps}: return {np.mean(returns):.1f}", flush=True)
    returns_all = data.episode_returns()
    dataset_mean, random_return = _reference_values(data, env)
    final = curve[-1]
    denominator = dataset_mean - float(random_return)
    return {
        "dataset_id": dataset_id,
        "algo": algo,
        "library": "sb3_active",
        "recipe": args.recipe,
        "steps": args.steps,
        "episodes": args.episodes,
        "seed": args.seed,
        "net_arch": parse_net_arch(args.net_arch),
        "mean_return": final["mean_return"],
        "std_return": float(np.std(final["returns"])),
        "returns": final["returns"],
        "curve": curve,
        "dataset_mean_return": dataset_mean,
        "dataset_episodes": len(returns_all),
        "dataset_transitions": data.n_transitions,
        "random_return": float(random_return),
        "normalized_vs_dataset": 100.0 * (final["mean_return"] - float(random_return)) / denominator
        if denominator
        else None,
        "pretrain_seconds": train_seconds,
        "steps_per_second": args.steps / train_seconds if train_seconds else None,
        "total_seconds": time.perf_counter() - t0,
        "batch_size": getattr(model, "batch_size", None),
        "model_class": type(model).__name__,
        "torch_threads": torch.get_num_threads(),
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "code_version": CODE_VERSION,
        "command": command_line(),
    }


def build_table(runs: list[dict[str, Any]]) -> str:
    lines = [
        "# Quality of the pretrained policies (offline only, no online fine-tuning)",
        "",
        (
            "Each algorithm of `sb3_active.offline` with its own defaults, pretrained for the stated number of "
            "gradient steps on the dataset; return = mean over deterministic episodes with reset seeds "
            f"{EVAL_SEED}, {EVAL_SEED + 1}, ...; dataset return = its behaviour policy's mean episode return "
            "(complete episodes, from the dataset metadata); random = uniformly random policy. "
            "normalized = 100 · (return − random) / (dataset − random): 100 = as good as the data."
        ),
        "",
    ]
    commands = sorted({r["command"] for r in runs})
    lines += ["Command(s): " + "; ".join(f"`{c}`" for c in commands), ""]
    lines += [
        (
            "| dataset | algorithm | nets | steps | return (mean ± std, episodes) | dataset return | random return "
            "| normalized | curve (steps: return) | pretrain steps/s |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def order(r: dict[str, Any]) -> tuple:
        ours = r.get("library", "sb3_active") == "sb3_active"
        nets = tuple(r.get("net_arch") or (256, 256))
        variant = r.get("recipe", "d3rlpy") != "d3rlpy" or r.get("settings", "defaults") != "defaults"
        return (
            r["dataset_id"],
            ALGOS.index(r["algo"]) if r["algo"] in ALGOS else 99,
            nets,
            variant,
            r.get("seed", 0),
            not ours,
        )

    for r in sorted(runs, key=order):
        label = LABELS.get(r["algo"], r["algo"])
        if r.get("recipe", "d3rlpy") != "d3rlpy":
            label += f' recipe="{r["recipe"]}"'
        if r.get("library", "sb3_active") != "sb3_active":
            label += f" ({r['library']}" + (
                f", {r['settings']} settings)" if r.get("settings", "defaults") != "defaults" else ")"
            )
        if r.get("seed", 0):
            label += f", seed {r['seed']}"
        curve = ", ".join(f"{c['steps']:,}: {c['mean_return']:.0f}" for c in r["curve"])
        norm = r.get("normalized_vs_dataset")
        sps = r.get("steps_per_second")
        nets = "x".join(map(str, r.get("net_arch") or (256, 256)))
        lines.append(
            f"| {r['dataset_id']} | {label} | {nets} | {r['steps']:,} "
            f"| {r['mean_return']:.1f} ± {r['std_return']:.1f} ({r['episodes']}) | {r['dataset_mean_return']:.1f} "
            f"| {r['random_return']:.1f} | {'n/a' if norm is None else f'{norm:.0f}'} | {curve} "
            f"| {'n/a' if sps is None else f'{sps:.1f}'} |"
        )
    return "\n".join(lines) + "\n"


def write_table(notes: str = "") -> None:
    runs = [json.loads(p.read_text()) for p in sorted(RUNS.glob("*.json"))]
    table = build_table(runs)
    md = RESULTS / "offline_quality.md"
    if not notes and md.exists() and "\n## Notes\n\n" in md.read_text():  # keep the notes written before
        notes = md.read_text().split("\n## Notes\n\n", 1)[1].rstrip("\n")
    if notes:
        table += "\n## Notes\n\n" + notes + "\n"
    md.write_text(table)
    (RESULTS / "offline_quality.json").write_text(json.dumps(runs, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="*", help="Minari dataset ids or paths")
    parser.add_argument("--steps", type=int, default=20_000, help="pretraining gradient steps per algorithm")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument(
        "--evals", type=int, default=4, help="evaluations during pretraining (the last at --steps)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--recipe", default="d3rlpy", choices=("d3rlpy", "paper"), help="our models' recipe= (default d3rlpy)"
    )
    parser.add_argument(
        "--only-reference", action="store_true", help="with --reference: run d3rlpy's side only (not ours)"
    )
    parser.add_argument(
        "--reference-settings",
        default="defaults",
        choices=("defaults", "reproduction"),
        help="d3rlpy's side: its config defaults, or its reproductions/offline/<algo>.py settings (rebrac)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    parser.add_argument("--force", action="store_true", help="re-run finished algorithm x dataset pairs")
    parser.add_argument(
        "--reference",
        action="store_true",
        help="also train d3rlpy 2.8.1's version (its venv) and evaluate it here",
    )
    parser.add_argument(
        "--net-arch",
        default=None,
        help="hidden layers of every network, e.g. 64,64 (both libraries; default: their own, 256,256); "
        "runs are kept apart per net size",
    )
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument("--notes", default="", help="text for the Notes section of the table")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    RUNS.mkdir(parents=True, exist_ok=True)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    if not args.table_only:
        libraries = (
            (["d3rlpy"] if args.only_reference else ["ours", "d3rlpy"]) if args.reference else ["ours"]
        )
        for dataset_id, algo, library in [
            (d, a, lib) for d in args.datasets for a in algos for lib in libraries
        ]:
            path = run_file(
                dataset_id,
                algo,
                library,
                parse_net_arch(args.net_arch),
                variant_of(args, library),
                args.seed,
                args.steps,
            )
            if path.exists() and not args.force:
                old = json.loads(path.read_text())
                if (old["steps"], old["episodes"], old["seed"]) == (args.steps, args.episodes, args.seed):
                    print(f"skip {dataset_id} {algo} {library}: done ({old['mean_return']:.1f})", flush=True)
                    continue
            print(f"run {dataset_id} {algo} {library} ({args.steps} steps)", flush=True)
            try:
                result = (run_one if library == "ours" else run_reference)(dataset_id, algo, args)
            except Exception as exc:  # noqa: BLE001 (one failing algorithm must not stop the others)
                print(f"FAILED {dataset_id} {algo} {library}: {type(exc).__name__}: {exc}", flush=True)
                continue
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(result, indent=1) + "\n")
            tmp.replace(path)
            write_table(args.notes)
    write_table(args.notes)
    print((RESULTS / "offline_quality.md").read_text())


if __name__ == "__main__":
    main()
