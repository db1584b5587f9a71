"""The seed paper's Table 1 on real tasks: datasets -> pretraining -> curve banks -> replays -> tables -> plots.

For every dataset of the suite this driver

1. writes a study config (the paper's 16-candidate grid: AWAC, IQL, Cal-QL, ReBRAC x {default, half}
   batch size x {default, half} learning rate, taken from ``zoo_configs/<name>.yml`` when it exists),
   scaled by ``--scale`` and the overrides below;
2. records one curve bank per bank seed with ``sb3-active bank`` (the dataset is built on the spot
   when it is missing, from ``--behavior-dir`` or with a behaviour policy it trains itself; the
   candidates are pretrained once; every candidate is then fine-tuned alone for all N iterations);
3. runs ``sb3-active select`` with ``active`` live on the same pretrained candidates and checks that
   its choices and returned value equal the replay of ``active`` on the bank (``--no-live`` skips it);
4. copies each bank to ``RESULTS/<tag>_bank_<dataset>_seed<s>.json`` and replays every registered
   rule on it exactly: the Table 1 analogue on the full 16-candidate banks and on random
   8-candidate subsets (so the CIs cover candidate sets, not only datasets), the 75 %-budget table,
   the window ablation, the pretrained-policy quality per algorithm, and the plots.

Every stage resumes: finished lineages, candidates and live iterations are never redone (the bank
stage's unit of resumption is one lineage: a lineage cut mid-way restarts from its pretrained policy),
and the analysis is re-made from whatever banks exist, saying which are missing. Run it in the
background and re-run the same command after any interruption::

    python benchmarks/mini_suite.py                                   # the 4 medium datasets, mini scale
    python benchmarks/mini_suite.py --datasets reacher-medium --bank-seeds 0 1
    python benchmarks/mini_suite.py --scale paper --backend ray --ray-address auto   # the paper's scale
    python benchmarks/mini_suite.py --stages analysis                 # tables and plots only

``--scale mini`` (this project's 2-core machine): 2x64 networks, 20 K pretraining steps, N = 50
iterations of one full evaluation episode (the env's time limit) plus up to 4x that many training
transitions, at most 1,000. ``--scale paper``: 2x256 networks (d3rlpy's defaults), 200 K pretraining
steps, N = 200 iterations of 4,000 + 1,000 transitions (a 1 M budget), as in the paper.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]

# name -> (env id, dataset id, transitions); the paper's mini-suite, one dataset per quality level
SUITE_ENVS = {
    "hopper": ("Hopper-v5", "hopper", 100_000),
    "inverted-double-pendulum": ("InvertedDoublePendulum-v5", "inverted-double-pendulum", 50_000),
    "reacher": ("Reacher-v5", "reacher", 100_000),
    "pointmaze-umaze-dense": ("PointMaze_UMazeDense-v3", "pointmaze-umaze-dense", 100_000),
    # the rule decision's test datasets (benchmarks/results/rule_decision.md); no checkpoint in
    # ../shared/behavior: their behaviour policies are trained here (TRAIN_BEHAVIOR_STEPS)
    "walker2d": ("Walker2d-v5", "walker2d", 100_000),
    "swimmer": ("Swimmer-v5", "swimmer", 100_000),
}
LEVELS = ("simple", "medium", "expert")
# SAC steps for a self-trained behaviour policy of each level when no --behavior-dir is given
TRAIN_BEHAVIOR_STEPS = {"simple": 30_000, "medium": 90_000, "expert": 160_000}

# The paper's grid (its Experiments section), also in zoo_configs/<env>-<level>.yml.
PAPER_GRID: list[dict[str, Any]] = [
    {"algo": ["awac", "iql"], "grid": {"batch_size": ["default", "x0.5"], "learning_rate": ["default", "x0.5"]}},
    {
        "algo": "calql",
        "grid": {"batch_size": ["default", "x0.5"], "learning_rate+actor_learning_rate": ["default", "x0.5"]},
    },
    {"algo": "rebrac", "grid": {"batch_size": ["default", "x0.5"], "learning_rate": ["default", "x0.5"]}},
]

SCALES: dict[str, dict[str, Any]] = {
    # eval_steps None = one episode at the env's time limit; train_steps None = min(4 x eval, train_cap)
    "mini": {"net_arch": [64, 64], "pretrain_steps": 20_000, "n_iterations": 50, "train_steps": None,
             "eval_steps": None, "train_cap": 1000},
    "paper": {"net_arch": None, "pretrain_steps": 200_000, "n_iterations": 200, "train_steps": 4000,
              "eval_steps": 1000, "train_cap": None},
}

#: The paper's Table 1 (its "Main Results", 1 M budget, 200 iterations of 4 K + 1 K, its own candidates and
#: seeds): normalized score per dataset of this suite that the paper has, rule -> mean. "pen." is the paper's
#: InvertedDoublePendulum, "rea." Reacher, "swi." Swimmer, "walk." Walker2d; the maze rows are named by maze.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "pointmaze-umaze-dense-medium": {"random": -19.6, "best": 1.5, "fts": 66.2, "fta": 92.9, "active": 97.5},
    "inverted-double-pendulum-medium": {"random": 0.2, "best": 0.8, "fts": 83.1, "fta": 100.0, "active": 100.0},
    "inverted-double-pendulum-expert": {"random": 0.2, "best": 0.6, "fts": 95.4, "fta": 100.0, "active": 100.0},
    "swimmer-medium": {"random": 22.6, "best": 36.9, "fts": 46.6, "fta": 48.8, "active": 61.4},
    "swimmer-expert": {"random": -11.6, "best": 54.3, "fts": 51.2, "fta": 54.0, "active": 67.8},
    "reacher-medium": {"random": 60.3, "best": 81.4, "fts": 75.4, "fta": 98.8, "active": 99.9},
    "reacher-expert": {"random": 83.0, "best": 86.2, "fts": 97.0, "fta": 100.0, "active": 99.9},
    "hopper-simple": {"random": -0.3, "best": 0.5, "fts": 44.9, "fta": 36.1, "active": 96.5},
    "hopper-medium": {"random": -0.0, "best": 2.6, "fts": 58.9, "fta": 29.7, "active": 72.9},
    "hopper-expert": {"random": -0.2, "best": 0.1, "fts": 55.2, "fta": 35.5, "active": 92.3},
    "walker2d-simple": {"random": 2.6, "best": 7.5, "fts": 46.9, "fta": 35.1, "active": 70.9},
    "walker2d-medium": {"random": 2.5, "best": 8.7, "fts": 53.7, "fta": 22.9, "active": 74.3},
    "walker2d-expert": {"random": 5.0, "best": 7.9, "fts": 54.2, "fta": 31.0, "active": 60.9},
}
PAPER_RULES = ("random", "best", "fts", "fta", "active")

#: the rule of the study config, whose live run uses the study's own run dirs
STUDY_RULE = "active"
RULE_ORDER = ["random", "best", "fts", "fta", "halving", "d3rb", "ucb", "active"]
WINDOWS = (3, 4, 5, 6, 7)


def say(msg: str) -> None:
    print(f"[mini_suite {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ------------------------------------------------------------------------------------------ configs
@dataclass
class DatasetSpec:
    """One dataset of the study: ``name`` (short, used in file names), env and dataset ids."""

    name: str
    env_id: str
    dataset_id: str
    n_steps: int
    level: str | None = None
    base: str | None = None  # zoo_configs file the candidates come from

    @classmethod
    def parse(cls, text: str) -> DatasetSpec:
        """``reacher-medium`` (suite) or ``NAME=ENV_ID:DATASET_ID[:N_STEPS]`` (any Minari dataset)."""
        if "=" in text:
            name, rest = text.split("=", 1)
            parts = rest.split(":")
            if len(parts) not in (2, 3) or not all(parts):
                raise SystemExit(f"--datasets {text!r}: expected NAME=ENV_ID:DATASET_ID[:N_STEPS]")
            return cls(name, parts[0], parts[1], int(parts[2]) if len(parts) == 3 else 100_000)
        env_name, _, level = text.rpartition("-")
        if env_name not in SUITE_ENVS or level not in LEVELS:
            raise SystemExit(
                f"--datasets {text!r}: unknown; suite datasets are <env>-<level> with env in "
                f"{', '.join(SUITE_ENVS)} and level in {', '.join(LEVELS)}, or give NAME=ENV_ID:DATASET_ID"
            )
        env_id, short, n = SUITE_ENVS[env_name]
        base = ROOT / "zoo_configs" / f"{text}.yml"
        return cls(text, env_id, f"sb3active/{short}/{level}-v0", n, level, str(base) if base.is_file() else None)


def time_limit(env_id: str) -> int:
    import gymnasium as gym

    try:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    except ImportError:  # pragma: no cover - a dependency of sb3-active
        pass
    steps = gym.spec(env_id).max_episode_steps
    if not steps:
        raise SystemExit(f"{env_id} has no time limit: pass --eval-steps")
    return int(steps)


def _with_net_arch(entry: dict[str, Any], net_arch: list[int] | None) -> dict[str, Any]:
    entry = copy.deepcopy(entry)
    if net_arch is not None:
        hp = entry.setdefault("hyperparams", {})
        if "policy_kwargs" in hp:
            raise SystemExit(f"candidate {entry.get('algo')} already sets policy_kwargs: drop --net-arch")
        hp["policy_kwargs"] = f"dict(net_arch={list(net_arch)})"
    return entry


def behavior_policy_file(spec: DatasetSpec, args: argparse.Namespace) -> Path | None:
    """The checkpoint ``spec``'s dataset is collected with: ``--behavior-dir/<EnvId>/<level>.zip``, else the one
    this project trained for an earlier bank of it (``--kept-behavior/<EnvId>/<level>.zip``, see
    :func:`keep_behavior`); ``None``: the bank's CLI trains one (``policy: train``)."""
    if spec.level is None:
        return None
    for root in (args.behavior_dir, getattr(args, "kept_behavior", None)):
        if root is not None and (Path(root) / spec.env_id / f"{spec.level}.zip").is_file():
            return Path(root) / spec.env_id / f"{spec.level}.zip"
    return None


def study_config(spec: DatasetSpec, args: argparse.Namespace) -> dict[str, Any]:
    """The experiment config (zoo dialect, as a dict) of one dataset at the requested scale."""
    scale = dict(SCALES[args.scale])
    for key in ("net_arch", "pretrain_steps", "n_iterations", "train_steps", "eval_steps"):
        if getattr(args, key) is not None:
            scale[key] = getattr(args, key)
    candidates = PAPER_GRID
    if spec.base is not None:
        with open(spec.base) as fh:
            base = yaml.safe_load(fh)
        candidates = next(iter(base.values()))["candidates"]
    if args.algos:
        wanted = set(args.algos)
        picked = []
        for entry in candidates:
            algos = [entry["algo"]] if isinstance(entry["algo"], str) else list(entry["algo"])
            keep = [a for a in algos if a in wanted]
            if keep:
                picked.append({**entry, "algo": keep if len(keep) > 1 else keep[0]})
        candidates = picked
    if args.no_grid:
        candidates = [{k: v for k, v in e.items() if k != "grid"} for e in candidates]
    eval_steps = scale["eval_steps"] or time_limit(spec.env_id)
    train_steps = scale["train_steps"] or min(4 * eval_steps, scale["train_cap"])
    n = int(scale["n_iterations"])
    collect: dict[str, Any] = {"n_steps": spec.n_steps, "seed": 0}
    behavior = behavior_policy_file(spec, args)
    if behavior is not None:
        collect["policy"] = str(behavior.resolve())
    elif spec.level is not None:
        collect["policy"] = "train"
        collect["train"] = {"algo": "sac", "steps": TRAIN_BEHAVIOR_STEPS[spec.level]}
    else:  # a dataset of the user's: used as it is, or made with a random policy when missing
        collect["policy"] = "random"
    dataset: dict[str, Any] = {"id": spec.dataset_id, "collect": collect}
    return {
        spec.name: {
            "env_id": spec.env_id,
            "dataset": dataset,
            "candidates": [_with_net_arch(e, scale["net_arch"]) for e in candidates],
            "pretrain_steps": int(scale["pretrain_steps"]),
            "budget": n * (train_steps + eval_steps),
            "train_steps": int(train_steps),
            "eval_steps": int(eval_steps),
            "rule": STUDY_RULE,
            "rule_kwargs": {"window": 3},
            "seeds": list(args.bank_seeds),
            "fixed_reset_seed": 0,
        }
    }


# ------------------------------------------------------------------------------------------ stages
def cli() -> list[str]:
    script = Path(sys.executable).parent / "sb3-active"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "sb3_active.experiments.cli"]


def run_cli(argv: list[str], log: Path) -> None:
    cmd = cli() + argv
    say(f"$ {shlex.join(cmd)}  (log: {log})")
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as fh:
        fh.write(f"\n$ {shlex.join(cmd)}\n")
        fh.flush()
        rc = subprocess.call(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
    if rc != 0:
        tail = log.read_text().splitlines()[-15:]
        raise SystemExit(f"command failed (exit {rc}): {shlex.join(cmd)}\n" + "\n".join(tail))


def from_root(path: Path) -> str:
    """``path`` as the CLI (run from ``ROOT``) should be given it: relative to the repository root where it lies
    inside it, so that no absolute path of this machine reaches a bank's metadata (``config_file``) or a log."""
    try:
        return str(path.resolve().relative_to(ROOT.resolve()))
    except ValueError:
        return str(path)


def portable(argv: list[str]) -> list[str]:
    """The command's arguments with absolute paths made relative to the repository (``../shared/behavior``), so
    the results file names no path of the machine that ran it."""
    def one(arg: str) -> str:
        flag, eq, value = arg.partition("=")
        if eq and flag.startswith("--") and os.path.isabs(value):
            return f"{flag}={os.path.relpath(value, ROOT)}"
        return os.path.relpath(arg, ROOT) if os.path.isabs(arg) else arg

    return [one(a) for a in argv]


def compute_file(work: Path, name: str, seed: int) -> Path:
    return work / "logs" / f"{name}_bank_seed{seed}.compute.json"


def job_seconds(work: Path, name: str, seed: int) -> dict[str, float] | None:
    """Sum of every job's own wall time in the run dir, resumed runs included: each pretrained candidate's
    ``candidate.json`` and each recorded lineage's ``lineage_*.json`` keep theirs (a job redone after an
    interruption counts once, as finished; the part lost to the interruption is not counted)."""
    root = work / "runs" / name / f"seed_{seed}"
    pretraining = [json.loads(p.read_text()).get("summary", {}).get("seconds", 0.0)
                   for p in sorted((root / "candidates").glob("*/candidate.json"))]
    recording = [json.loads(p.read_text()).get("seconds", 0.0) for p in sorted((root / "bank").glob("lineage_*.json"))]
    if not pretraining and not recording:
        return None
    return {"pretraining": float(sum(pretraining)), "recording": float(sum(recording)),
            "pretraining_jobs": len(pretraining), "recording_jobs": len(recording)}


def timed_cli(argv: list[str], log: Path, record: Path) -> None:
    """``run_cli``, adding its wall time and the CPU time of its process tree to ``record`` (summed over
    resumed runs; a run cut by a kill is not counted)."""
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.time()
    run_cli(argv, log)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    total = json.loads(record.read_text()) if record.is_file() else {"wall_seconds": 0.0, "cpu_seconds": 0.0, "runs": 0}
    total["wall_seconds"] += time.time() - t0
    total["cpu_seconds"] += cpu
    total["runs"] += 1
    record.write_text(json.dumps(total) + "\n")


def parallel_args(args: argparse.Namespace) -> list[str]:
    out = ["--backend", args.backend]
    if args.workers is not None:
        out += ["--workers", str(args.workers)]
    if args.ray_address:
        out += ["--ray-address", args.ray_address]
    return out


def bank_path(work: Path, name: str, seed: int) -> Path:
    return work / "runs" / name / f"seed_{seed}" / "bank" / "bank.json"


def result_bank_path(results: Path, tag: str, name: str, seed: int) -> Path:
    return results / f"{tag}_bank_{name}_seed{seed}.json"


def facts_path(results: Path, tag: str, name: str, seed: int) -> Path:
    """``RESULTS/<tag>_facts_<name>_seed<s>.json``: what the analysis needs of a bank besides the bank itself and
    knows only from the work dir or the dataset (the dataset's return, job times, the live run's history), kept
    beside the bank so that the tables are re-made from committed files alone on a machine without them."""
    return results / f"{tag}_facts_{name}_seed{seed}.json"


def live_root(work: Path, rule: str) -> Path:
    """Root of the run dirs of the live runs with ``rule``: the study's own (``runs``, the config's rule
    ``active``), or ``runs_live_<rule>`` holding a copy of the pretrained candidates."""
    return work / ("runs" if rule == STUDY_RULE else f"runs_live_{rule}")


def live_history_key(rule: str) -> str:
    """The facts key of the live run with ``rule`` (``live_history`` for ``active``, as before other rules ran)."""
    return "live_history" if rule == STUDY_RULE else f"live_history_{rule}"


def live_history(work: Path, name: str, seed: int, rule: str = STUDY_RULE) -> list[dict[str, Any]] | None:
    """The live ``rule`` run's history (what the live == replay check reads), ``None`` while there is none."""
    state_file = live_root(work, rule) / name / f"seed_{seed}" / "online" / "state.json"
    if not state_file.is_file():
        return None
    keys = ("lineage", "iteration", "value", "transitions_spent", "best_value", "best_lineage", "best_iteration")
    return [{k: h.get(k) for k in keys} for h in json.loads(state_file.read_text()).get("history") or []]


#: packages whose versions can change a bank's numbers (kept with the facts of a bank recorded here): sb3-active,
#: what its candidates, envs and datasets run on (sb3_contrib: imported by sb3_active.offline; h5py: Minari's
#: storage). constraints.txt pins them all for `make venv`.
PACKAGES = (
    "sb3_active", "stable_baselines3", "sb3_contrib", "torch", "numpy", "gymnasium", "gymnasium_robotics",
    "mujoco", "minari", "h5py",
)


def package_versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def live_rules_in(work: Path) -> list[str]:
    """The rules with a live run root in ``work`` (``active``'s is the study's own ``runs``)."""
    return [STUDY_RULE] + sorted(p.name[len("runs_live_"):] for p in work.glob("runs_live_*") if p.is_dir())


def run_dir_dataset_fingerprint(work: Path, name: str, seed: int) -> dict[str, Any] | None:
    """The fingerprint of the dataset the bank's run dir was made with (its ``experiment.json``), if here."""
    record = work / "runs" / name / f"seed_{seed}" / "experiment.json"
    if not record.is_file():
        return None
    return json.loads(record.read_text()).get("dataset_fingerprint")


def gather_facts(
    work: Path, name: str, seed: int, dataset_id: str | None, kept_fingerprint: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The facts this machine holds now (``None`` for each it does not); ``packages``, the versions installed
    here, only where this machine holds the bank's run dir (so, most likely, recorded it). The dataset's return
    is read only from the very dataset the bank was made with: its fingerprint is the run dir's, or the one kept
    in the facts; with neither, the return is not read (a kept value stays). A work dir that does not hold the
    bank itself (one that only ran its live run, from kept candidates) gives no job times, packages or dataset
    fingerprint: those are the recording machine's."""
    holds_bank = bank_path(work, name, seed).is_file()
    jobs = job_seconds(work, name, seed) if holds_bank else None
    fingerprint = (run_dir_dataset_fingerprint(work, name, seed) if holds_bank else None) or kept_fingerprint
    return {
        "dataset_fingerprint": fingerprint,
        "dataset_return": dataset_return(dataset_id, fingerprint) if dataset_id and fingerprint else None,
        "compute": json.loads(c.read_text()) if (c := compute_file(work, name, seed)).is_file() else None,
        "job_seconds": jobs,
        **{live_history_key(r): live_history(work, name, seed, r) for r in live_rules_in(work)},
        "packages": package_versions() if jobs is not None else None,
    }


def update_facts(results: Path, tag: str, name: str, seed: int, work: Path, dataset_id: str | None) -> dict[str, Any]:
    """Merge the facts found now into the kept file (a fact found now wins; one not found keeps its kept value)
    and return them. Facts are only added or refreshed, never dropped because a work dir is gone; they are tied
    to the bank by its SHA-256, and dropped when the bank file is another one (recorded again)."""
    path = facts_path(results, tag, name, seed)
    kept = json.loads(path.read_text()) if path.is_file() else {}
    bank_file = result_bank_path(results, tag, name, seed)
    sha = hashlib.sha256(bank_file.read_bytes()).hexdigest() if bank_file.is_file() else None
    if kept.get("bank_sha256") not in (None, sha):  # the bank was recorded again: its old facts are not its own
        say(f"{bank_file.name} changed since {path.name} was written: its kept facts are dropped")
        kept = {}
    now = gather_facts(work, name, seed, dataset_id, kept.get("dataset_fingerprint"))
    merged = dict(kept)
    if sha is not None:
        merged["bank_sha256"] = sha
    for key, value in now.items():
        if value is not None and value != kept.get(key):
            merged[key] = value
            merged.setdefault("found", {})[key] = f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} in {from_root(work)}"
    if merged != kept:
        results.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(merged, indent=1) + "\n")
    return merged


# ------------------------------------------------------------------------------------------ carrying a bank
def carry_path(carry: Path, name: str, seed: int) -> Path:
    """``CARRY/<name>_seed<s>/``: what a bank recorded so far, committed so that a session on another machine
    goes on with it (this project's work dirs die with their machine)."""
    return carry / f"{name}_seed{seed}"


def behavior_checkpoint(work: Path, name: str) -> Path | None:
    """The behaviour policy the bank's CLI trained for dataset ``name`` (``policy: train``), if any: in the run
    dir's root (``sb3-active bank`` trains it there), or in ``./runs/<name>`` of this checkout (where the CLI put it
    before; a bank recorded from another checkout by such a version: copy it into ``WORK/runs/<name>/``)."""
    for path in (work / "runs" / name / "behavior_policy.zip", ROOT / "runs" / name / "behavior_policy.zip"):
        if path.is_file():
            return path
    return None


def carry_manifest(work: Path, name: str, seed: int, records: list[str], behavior: Path | None) -> dict[str, Any]:
    cpu = next((line.split(":", 1)[1].strip() for line in _read_lines(Path("/proc/cpuinfo"))
                if line.startswith("model name")), None)
    return {
        "dataset": name, "seed": seed, "lineages": records,
        "dataset_fingerprint": run_dir_dataset_fingerprint(work, name, seed),
        "behavior_policy": None if behavior is None else {
            "file": "behavior_policy.zip", "sha256": hashlib.sha256(behavior.read_bytes()).hexdigest()},
        "saved": {**machine_meta(), "cpu": cpu}, "packages": package_versions(),
    }


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except OSError:
        return []


def keep_behavior(carried: Path, spec: DatasetSpec, kept: Path, facts_file: Path) -> Path | None:
    """Keep the behaviour policy a finished bank's CLI trained (``carried/behavior_policy.zip``) as
    ``kept/<EnvId>/<level>.zip``, with its line in ``kept/<EnvId>/log.jsonl`` (``../shared/behavior``'s layout): a
    dataset rebuilt later (another bank seed, a live run, another session) comes from the same policy instead of a
    new training. Returns the kept file, or ``None`` when there is none to keep.

    :raises SystemExit: a different policy is kept there already (two banks of one dataset id from two policies)
    """
    behavior = carried / "behavior_policy.zip"
    if spec.level is None or not behavior.is_file():
        return None
    target = kept / spec.env_id / f"{spec.level}.zip"
    digest = hashlib.sha256(behavior.read_bytes()).hexdigest()
    if target.is_file() and hashlib.sha256(target.read_bytes()).hexdigest() != digest:
        raise SystemExit(f"{from_root(target)} holds another behaviour policy than {from_root(behavior)}: the "
                         f"banks of {spec.dataset_id} would come from two datasets. Fix: keep one of them.")
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(behavior, target)
    facts = json.loads(facts_file.read_text()) if facts_file.is_file() else {}
    record = {
        "level": spec.level, "file": target.name, "algorithm": "SAC", "training_steps": TRAIN_BEHAVIOR_STEPS[spec.level],
        "sha256": digest, "trained_by": f"sb3-active bank ({spec.name}'s study config, dataset.collect.policy: train)",
        "dataset_id": spec.dataset_id, "dataset_sha256": (facts.get("dataset_fingerprint") or {}).get("sha256"),
        "dataset_mean_return": facts.get("dataset_return"),
    }
    log = target.parent / "log.jsonl"
    lines = [line for line in _read_lines(log) if line.strip() and json.loads(line).get("level") != spec.level]
    log.write_text("\n".join([*lines, json.dumps(record)]) + "\n")
    return target


def pretrained_path(kept: Path, name: str, seed: int) -> Path:
    """``KEPT/<name>_seed<s>/``: a finished bank's pretrained candidates (``<candidate>/{model.zip,candidate.json}``),
    committed so that its live runs (the winning rule's check, issue 20) need no pretraining on another machine."""
    return kept / f"{name}_seed{seed}"


def keep_pretrained(sources: list[Path], dest: Path) -> int:
    """Copy each candidate folder's ``model.zip`` and ``candidate.json`` found in ``sources`` (candidates folders,
    the first that has a candidate wins) into ``dest/<candidate>/``, where ``dest`` lacks it; returns how many
    candidates ``dest`` holds."""
    for source in sources:
        for model in sorted(source.glob("*/model.zip")):
            info, target = model.with_name("candidate.json"), dest / model.parent.name
            if info.is_file() and not (target / "candidate.json").is_file():
                target.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(model, target / "model.zip")
                shutil.copyfile(info, target / "candidate.json")  # last: the folder's commit point
    return len(list(dest.glob("*/candidate.json")))


def restore_pretrained(kept: Path, seed_dir: Path) -> int:
    """Put a finished bank's kept candidates (:func:`keep_pretrained`) into run dir ``seed_dir`` where it has none;
    returns how many were restored. Their records' fingerprints decide whether a run uses them (another dataset:
    pretrained again)."""
    restored = 0
    for info in sorted(kept.glob("*/candidate.json")):
        target = seed_dir / "candidates" / info.parent.name
        if (target / "candidate.json").exists() or (target / "pretrain.partial").exists():
            continue
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(info.with_name("model.zip"), target / "model.zip")
        shutil.copyfile(info, target / "candidate.json")
        restored += 1
    return restored


def stage_carry(spec: DatasetSpec, args: argparse.Namespace, work: Path, results: Path) -> None:
    """Save what each bank of ``spec`` has recorded so far into ``--carry`` (its finished lineage records, each
    stamped with its dataset's SHA-256, with their candidates' pretraining records; a behaviour policy trained
    here; a manifest), to commit while a bank runs longer than a session; a bank already in ``results`` has its
    carried state removed."""
    carry = Path(args.carry)
    for seed in args.bank_seeds:
        dest = carry_path(carry, spec.name, seed)
        if result_bank_path(results, args.tag, spec.name, seed).is_file():
            models = keep_pretrained([work / "runs" / spec.name / f"seed_{seed}" / "candidates", dest / "candidates"],
                                     pretrained_path(Path(args.kept_pretrained), spec.name, seed))
            if models:
                say(f"bank {spec.name} seed {seed}: {models} pretrained candidate(s) kept in "
                    f"{from_root(pretrained_path(Path(args.kept_pretrained), spec.name, seed))} for its live runs")
            if dest.is_dir():
                kept = keep_behavior(dest, spec, Path(args.kept_behavior), facts_path(results, args.tag, spec.name, seed))
                if kept is not None:
                    say(f"bank {spec.name} seed {seed}: its behaviour policy is kept in {from_root(kept)}")
                shutil.rmtree(dest)
                say(f"bank {spec.name} seed {seed} is in {from_root(results)}: its carried state {from_root(dest)} is removed")
            continue
        bank_dir = work / "runs" / spec.name / f"seed_{seed}" / "bank"
        fingerprint = run_dir_dataset_fingerprint(work, spec.name, seed)
        behavior = behavior_checkpoint(work, spec.name)
        records = sorted(bank_dir.glob("lineage_*.json"))
        if not records and behavior is None:
            say(f"bank {spec.name} seed {seed}: nothing recorded yet to carry")
            continue
        dest.mkdir(parents=True, exist_ok=True)
        for path in records:
            rec = json.loads(path.read_text())
            if rec.get("dataset_sha256") is None and fingerprint is not None:  # recorded before records kept it
                rec["dataset_sha256"] = fingerprint["sha256"]
            (dest / path.name).write_text(json.dumps(rec, indent=1) + "\n")
        if behavior is not None:
            shutil.copyfile(behavior, dest / "behavior_policy.zip")
        # the pretraining records of the carried lineages' candidates (their job times: the compute accounting) and
        # their pretrained models where this work dir has them (the live runs start from them: no pretraining again)
        carried = {json.loads(p.read_text()).get("name") for p in records}
        for info in sorted((bank_dir.parent / "candidates").glob("*/candidate.json")):
            if info.parent.name in carried:
                (dest / "candidates" / info.parent.name).mkdir(parents=True, exist_ok=True)
                for item in (info, info.with_name("model.zip")):
                    if item.is_file():
                        shutil.copyfile(item, dest / "candidates" / info.parent.name / item.name)
        in_flight = carry_in_flight(bank_dir.parent, dest / IN_FLIGHT, carried)
        manifest = {**carry_manifest(work, spec.name, seed, [p.name for p in records], behavior),
                    "in_flight": in_flight}
        (dest / "carry.json").write_text(json.dumps(manifest, indent=1) + "\n")
        n_flight = len(in_flight["pretraining"]) + len(in_flight["lineages"]) + len(in_flight["pretrained"])
        say(f"bank {spec.name} seed {seed}: {len(records)} lineage(s)"
            + (" and the behaviour policy" if behavior is not None else "")
            + (f" and {n_flight} in-flight checkpoint(s)" if n_flight else "") + f" carried in {from_root(dest)}")


IN_FLIGHT = "in_flight"  # CARRY/<bank>/in_flight/: the checkpoints of the jobs a session's end would cut


def copy_live_checkpoint(src: Path, dest: Path, tries: int = 10) -> dict[str, Any] | None:
    """Copy checkpoint folder ``src`` (a ``pretrain.partial`` or ``lineage_<i>.partial``) to ``dest`` while its job
    may still be writing it: the copy is kept once ``progress.json``, the commit point, reads the same before and
    after it (files its job wrote meanwhile are uncommitted, and ignored on resume; one it removed makes the copy
    try again). Returns the committed progress, or ``None`` when the folder is gone (its job finished)."""
    tmp = dest.with_name(dest.name + ".copying")
    for _ in range(tries):
        try:
            before = (src / "progress.json").read_bytes()
        except FileNotFoundError:
            return None
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            shutil.copytree(src, tmp)
        except (FileNotFoundError, shutil.Error):
            time.sleep(0.5)
            continue
        try:
            after = (src / "progress.json").read_bytes()
        except FileNotFoundError:
            shutil.rmtree(tmp, ignore_errors=True)
            return None
        if after == before:
            (tmp / "progress.json").write_bytes(before)
            shutil.rmtree(dest, ignore_errors=True)
            tmp.rename(dest)
            return json.loads(before)
    shutil.rmtree(tmp, ignore_errors=True)
    raise RuntimeError(f"{src} changed during each of {tries} copies: run --stages carry again")


def carry_in_flight(seed_dir: Path, dest: Path, recorded: set[str]) -> dict[str, Any]:
    """Copy into ``dest`` (``CARRY/<bank>/in_flight/``) what the unfinished lineages of the bank in ``seed_dir`` have
    done so far: a candidate's pretraining checkpoint (``pretrain.partial``: the last 5,000-step one, or the finished
    pretraining a ``--pipeline`` job keeps while it records), a pretrained candidate (``model.zip`` and its
    ``candidate.json``), a lineage's checkpoint (``bank/lineage_<i>.partial``: its last finished iteration). Old
    in-flight state is replaced. Returns the manifest's ``in_flight`` entry."""
    shutil.rmtree(dest, ignore_errors=True)
    kept: dict[str, Any] = {"pretraining": {}, "pretrained": [], "lineages": {}}
    for folder in sorted((seed_dir / "candidates").glob("*")):
        if folder.name in recorded or not folder.is_dir():
            continue
        target = dest / "candidates" / folder.name
        if (folder / "model.zip").is_file() and (folder / "candidate.json").is_file():
            target.mkdir(parents=True, exist_ok=True)
            for file in ("model.zip", "candidate.json"):
                shutil.copyfile(folder / file, target / file)
            kept["pretrained"].append(folder.name)
        elif (folder / "pretrain.partial").is_dir():
            target.mkdir(parents=True, exist_ok=True)
            progress = copy_live_checkpoint(folder / "pretrain.partial", target / "pretrain.partial")
            if progress is not None:
                kept["pretraining"][folder.name] = progress["steps"]
    for folder in sorted((seed_dir / "bank").glob("lineage_*.partial")):
        if (folder.with_suffix(".json")).exists():
            continue
        progress = copy_live_checkpoint(folder, dest / "bank" / folder.name)
        if progress is not None:
            kept["lineages"][folder.name] = progress["iteration"]
    for what, items in (("pretraining", kept["pretraining"]), ("lineages", kept["lineages"])):
        for name, step in items.items():
            say(f"  in flight: {what} {name} at {'step' if what == 'pretraining' else 'iteration'} {step}")
    if not any(kept.values()):
        shutil.rmtree(dest, ignore_errors=True)
    return kept


def restore_in_flight(src: Path, seed_dir: Path) -> list[str]:
    """Put carried in-flight checkpoints (:func:`carry_in_flight`) into ``seed_dir`` where this work dir lacks both
    them and what they lead to (a lineage's record, a pretrained candidate): the bank's jobs then resume from them.
    Returns what was restored."""
    restored = []
    for folder in sorted(src.glob("candidates/*")):
        target = seed_dir / "candidates" / folder.name
        if (target / "candidate.json").exists() or (target / "pretrain.partial").exists():
            continue
        target.mkdir(parents=True, exist_ok=True)
        for item in folder.iterdir():
            (shutil.copytree if item.is_dir() else shutil.copyfile)(item, target / item.name)
        restored.append(f"candidate {folder.name}")
    for folder in sorted(src.glob("bank/lineage_*.partial")):
        target = seed_dir / "bank" / folder.name
        if target.exists() or target.with_suffix(".json").exists():
            continue
        shutil.copytree(folder, target)
        restored.append(folder.name)
    return restored


def restore_carry(carry: Path, name: str, seed: int, work: Path) -> bool:
    """Put a carried bank's state (:func:`stage_carry`) into ``work`` where it is missing: its lineage records
    into the bank's run dir, its behaviour policy where the CLI looks for it (before the dataset is built);
    ``True`` when lineage records were carried (the bank CLI then keeps them with ``--allow-other-datasets``: a
    dataset rebuilt on this machine may differ in its numbers, and the bank says so)."""
    src = carry_path(carry, name, seed)
    if not src.is_dir():
        return False
    bank_dir = work / "runs" / name / f"seed_{seed}" / "bank"
    bank_dir.mkdir(parents=True, exist_ok=True)
    records = sorted(src.glob("lineage_*.json"))
    restored = 0
    for path in records:
        if not (bank_dir / path.name).exists():
            shutil.copyfile(path, bank_dir / path.name)
            restored += 1
    for info in sorted(src.glob("candidates/*/candidate.json")):  # job times, and the model where it was carried
        target = bank_dir.parent / "candidates" / info.parent.name / "candidate.json"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            if info.with_name("model.zip").is_file():
                shutil.copyfile(info.with_name("model.zip"), target.with_name("model.zip"))
            shutil.copyfile(info, target)
    behavior, target = src / "behavior_policy.zip", work / "runs" / name / "behavior_policy.zip"
    if behavior.is_file() and not target.exists():
        shutil.copyfile(behavior, target)
    in_flight = restore_in_flight(src / IN_FLIGHT, bank_dir.parent)
    say(f"bank {name} seed {seed}: {restored} carried lineage record(s) restored from {from_root(src)}"
        + (" and its behaviour policy" if behavior.is_file() else "")
        + (f"; in-flight checkpoints restored: {', '.join(in_flight)}" if in_flight else ""))
    return bool(records) or bool(in_flight)


def stage_banks(spec: DatasetSpec, config_file: Path, args: argparse.Namespace, work: Path, results: Path) -> None:
    for seed in args.bank_seeds:
        target = result_bank_path(results, args.tag, spec.name, seed)
        if not bank_path(work, spec.name, seed).is_file():
            carried = restore_carry(Path(args.carry), spec.name, seed, work)
            # --pipeline: a job pretrains its candidate, then records its lineage, so that a bank cut by the end of
            # a session keeps whole lineages (to carry) and loses only the jobs in flight
            timed_cli(["bank", from_root(config_file), "--run-dir", from_root(work / "runs"), "--seed", str(seed), "--no-progress",
                       "--pipeline", *(["--allow-other-datasets"] if carried else []), *parallel_args(args)],
                      work / "logs" / f"{spec.name}_bank_seed{seed}.log", compute_file(work, spec.name, seed))
        results.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(bank_path(work, spec.name, seed), target)
        update_facts(results, args.tag, spec.name, seed, work, spec.dataset_id)
        say(f"bank {spec.name} seed {seed}: {target} ({target.stat().st_size / 1024:.0f} KiB)")


def live_config(config_file: Path, rule: str) -> Path:
    """The study config with ``rule`` (its registered defaults) in place of ``active``, beside the study's."""
    if rule == STUDY_RULE:
        return config_file
    study = yaml.safe_load(config_file.read_text())
    for entry in study.values():
        entry["rule"], entry["rule_kwargs"] = rule, {}
    path = config_file.with_name(f"{config_file.stem}.live-{rule}.yml")
    path.write_text(yaml.safe_dump(study, sort_keys=False))
    return path


def stage_live(spec: DatasetSpec, config_file: Path, args: argparse.Namespace, work: Path, results: Path) -> None:
    """For every bank seed and every rule of ``--live-rules``: ``sb3-active select`` with the rule on the bank's own
    pretrained candidates (copied into ``runs_live_<rule>`` for a rule other than the study's), resumable."""
    for rule in args.live_rules:
        config = live_config(config_file, rule)
        for seed in args.bank_seeds:
            bank_file = bank_path(work, spec.name, seed)
            if not bank_file.is_file():  # recorded on another machine: its bank and kept candidates are committed
                bank_file = result_bank_path(results, args.tag, spec.name, seed)
                if not bank_file.is_file():
                    continue
                restored = restore_pretrained(pretrained_path(Path(args.kept_pretrained), spec.name, seed),
                                              work / "runs" / spec.name / f"seed_{seed}")
                if restored:
                    say(f"bank {spec.name} seed {seed}: {restored} kept pretrained candidate(s) restored for its live run")
                # the candidates none were kept of are pretrained here, as the bank's own jobs did (same config, seed
                # and dataset: the same weights); pretrain skips those restored
                run_cli(["pretrain", from_root(config_file), "--run-dir", from_root(work / "runs"), "--seed", str(seed),
                         "--no-progress", *parallel_args(args)], work / "logs" / f"{spec.name}_pretrain_seed{seed}.log")
            if json.loads(bank_file.read_text())["metadata"].get("mixed_datasets"):
                say(f"bank {spec.name} seed {seed} mixes lineages of two datasets (carried from another machine): "
                    "no live run can equal its replay, so none is run")
                continue
            source = work / "runs" / spec.name / f"seed_{seed}" / "candidates"
            target = live_root(work, rule) / spec.name / f"seed_{seed}" / "candidates"
            if rule != STUDY_RULE and not target.is_dir() and source.is_dir():
                staging = target.with_name("candidates.copying")
                shutil.rmtree(staging, ignore_errors=True)
                shutil.copytree(source, staging)
                staging.rename(target)
            suffix = "" if rule == STUDY_RULE else f"_{rule}"
            run_cli(["select", from_root(config), "--run-dir", from_root(live_root(work, rule)), "--seed", str(seed),
                     "--no-progress"], work / "logs" / f"{spec.name}_live{suffix}_seed{seed}.log")
            update_facts(results, args.tag, spec.name, seed, work, spec.dataset_id)


def live_check(
    facts: dict[str, Any], name: str, seed: int, bank: Any, replayed: Any, rule: str = STUDY_RULE
) -> dict[str, Any] | None:
    """The live ``rule`` run of bank seed ``seed`` (its history kept in ``facts``) against ``replayed``, the replay
    of ``rule`` on its bank with the live run's seed, re-checked at every analysis; ``None`` while there is no live
    run. A facts file from before the history was kept holds only the check's outcome (``live``): that is returned
    as it was."""
    history = facts.get(live_history_key(rule))
    if history is None:
        return facts.get("live") if rule == STUDY_RULE else None
    out = replayed
    live_choices = [int(h["lineage"]) for h in history]
    live_values = [float(h["value"]) for h in history]
    replay_values = [float(v) for v in _replayed_values(bank, out.choices)]
    finished = len(live_choices) == len(out.choices)
    best = history[-1] if history else None
    live_returned = None if best is None else [int(best["best_lineage"]), int(best["best_iteration"])]
    return {
        "dataset": name,
        "seed": seed,
        "rule": rule,
        "finished": finished,
        "iterations_live": len(live_choices),
        "iterations_replay": len(out.choices),
        "choices_equal": live_choices == out.choices[: len(live_choices)],
        "values_equal": bool(np.allclose(live_values, replay_values[: len(live_values)], rtol=0, atol=1e-9)),
        "returned_live": live_returned,
        "returned_replay": list(out.returned),
        "value_live": None if best is None else float(best["best_value"]),
        "value_replay": out.estimate,
        "first_difference": next((k for k, (a, b) in enumerate(zip(live_choices, out.choices)) if a != b), None),
    }


def _replayed_values(bank: Any, choices: list[int]) -> list[float]:
    seen = [0] * bank.n_lineages
    values = []
    for i in choices:
        seen[i] += 1
        values.append(float(bank.values[i, seen[i]]))
    return values


# ---------------------------------------------------------------------------------------- analysis
def rule_names() -> list[str]:
    from sb3_active.selection.rules import RULES

    names = [r for r in RULE_ORDER if r in RULES]
    return names + sorted(r for r in RULES if r not in names)


def mean_ci(x: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Mean and 95 % BCa bootstrap CI (scipy, 2,000 resamples) over selection problems."""
    from scipy.stats import bootstrap

    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    if x.size < 3 or np.ptp(x) == 0.0:
        return float(x.mean()), float(x.mean()), float(x.mean())
    res = bootstrap((x,), np.mean, n_resamples=2000, confidence_level=0.95, method="BCa", random_state=seed)
    return float(x.mean()), float(res.confidence_interval.low), float(res.confidence_interval.high)


def stratified_mean_ci(per_dataset: list[np.ndarray], seed: int = 0, n_boot: int = 2000) -> tuple[float, float, float]:
    """Mean over datasets of the per-dataset means, with a stratified percentile bootstrap CI
    (rliable's protocol: resample problems within each dataset, datasets fixed)."""
    arrays = [np.asarray(a, dtype=np.float64)[np.isfinite(a)] for a in per_dataset]
    arrays = [a for a in arrays if a.size]
    if not arrays:
        return math.nan, math.nan, math.nan
    point = float(np.mean([a.mean() for a in arrays]))
    rng = np.random.default_rng(seed)
    boots = np.zeros(n_boot)
    for a in arrays:
        idx = rng.integers(0, a.size, size=(n_boot, a.size))
        boots += a[idx].mean(axis=1)
    boots /= len(arrays)
    return point, float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def subset_bank(bank: Any, idx: np.ndarray) -> Any:
    from sb3_active.selection.bank import CurveBank

    return CurveBank(
        values=bank.values[idx],
        true_values=None if bank.true_values is None else bank.true_values[idx],
        names=None if bank.names is None else [bank.names[i] for i in idx],
        configs=None if bank.configs is None else [bank.configs[i] for i in idx],
        train_steps=bank.train_steps,
        eval_steps=bank.eval_steps,
        pseudo_value=bank.pseudo_value,
        env_id=bank.env_id,
        dataset_id=bank.dataset_id,
        seeds=None if bank.seeds is None else [bank.seeds[i] for i in idx],
    )


def problems(bank: Any, n_subsets: int, subset_size: int, seed: int) -> list[tuple[np.ndarray, int]]:
    """Selection problems from one bank: the full candidate set, then random subsets (index arrays)
    with a replay seed each."""
    k = bank.n_lineages
    out = [(np.arange(k), 0)]
    if subset_size < k:
        rng = np.random.default_rng(seed)
        for s in range(n_subsets):
            out.append((np.sort(rng.choice(k, size=subset_size, replace=False)), s + 1))
    return out


def score_rules(bank: Any, rules: dict[str, Any], probs: list[tuple[np.ndarray, int]], n_iterations: int | None,
                replay_seeds: int) -> dict[str, np.ndarray]:
    """Normalized score of every rule on every problem: ``{rule: (n_problems,)}``; rules with an RNG
    (``random``, ``fts``) are averaged over ``replay_seeds`` seeds per problem."""
    from sb3_active.selection.bank import replay
    from sb3_active.selection.rules import make_rule

    scores = {name: np.zeros(len(probs)) for name in rules}
    for p, (idx, pseed) in enumerate(probs):
        sub = bank if idx.size == bank.n_lineages else subset_bank(bank, idx)
        for name, (rule_name, kwargs, stochastic) in rules.items():
            seeds = range(replay_seeds) if stochastic else (0,)
            try:
                vals = [replay(make_rule(rule_name, **kwargs), sub, n_iterations=n_iterations,
                               seed=1000 * pseed + s).normalized_score for s in seeds]
            except ValueError:  # the budget N' pays for fewer iterations than the rule needs (e.g. N' < K)
                vals = [math.nan]
            scores[name][p] = float(np.mean(vals))
    return scores


def rule_table(rule_list: list[str]) -> dict[str, Any]:
    stochastic = {"random", "fts"}
    return {r: (r, {}, r in stochastic) for r in rule_list}


def dataset_return(dataset_id: str, fingerprint: dict[str, Any] | None = None) -> float | None:
    """Mean return of the dataset's complete episodes (the behaviour policy's value).

    With ``fingerprint`` (``dataset_fingerprint`` of the dataset a bank was recorded on), ``None`` unless this
    machine's dataset of that id is that dataset: a dataset rebuilt elsewhere under the same id is another one
    (collection does not reproduce across machines), and its return is not the bank's.
    """
    try:
        from sb3_active.data import load_dataset

        data = load_dataset(dataset_id)
    except Exception:  # noqa: BLE001 - the dataset may not be on this machine: the column is left out
        return None
    if fingerprint is not None:
        from sb3_active.online.fingerprints import dataset_fingerprint

        if dataset_fingerprint(data).get("sha256") != fingerprint.get("sha256"):
            return None
    ep = np.asarray(data.episode_ids)
    ended = (np.asarray(data.terminations) > 0) | (np.asarray(data.truncations) > 0)
    totals = np.bincount(ep, weights=np.asarray(data.rewards, dtype=np.float64))
    complete = np.unique(ep[ended])  # the last episode of a dataset may be cut without a flag
    returns = totals[complete].tolist()
    return float(np.mean(returns)) if returns else None


def algo_of(bank: Any, i: int) -> str:
    cfg = (bank.configs or [{}] * bank.n_lineages)[i] or {}
    return str(cfg.get("algo") or (bank.names[i] if bank.names else f"lineage_{i}").split("_")[0])


def analyse(specs: list[DatasetSpec], args: argparse.Namespace, work: Path, results: Path) -> dict[str, Any]:
    from sb3_active.selection.bank import CurveBank, replay

    rule_list = rule_names()
    banks: dict[str, list[Any]] = {}
    missing = []
    for spec in specs:
        seeds = args.bank_seeds if args.analysis_banks is None else [s for n, s in args.analysis_banks if n == spec.name]
        for seed in seeds:
            path = result_bank_path(results, args.tag, spec.name, seed)
            if path.is_file():
                banks.setdefault(spec.name, []).append((seed, CurveBank.load(path)))
            else:
                missing.append(f"{spec.name} seed {seed}")
    summary: dict[str, Any] = {"datasets": {}, "missing_banks": missing, "rules": rule_list,
                               "subsets": args.subsets, "subset_size": args.subset_size}
    if not banks:
        say("no bank yet: nothing to analyse")
        return summary
    plots: list[str] = []
    tables: dict[str, dict[str, dict[str, list[np.ndarray]]]] = {"full": {}, "budget75": {}, "window": {},
                                                                 "full16": {}}
    window_rules = {f"active w={w}": ("active", {"window": w}, False) for w in WINDOWS}
    for name, seeded in banks.items():
        ds: dict[str, Any] = {"banks": []}
        for seed, bank in seeded:
            probs = problems(bank, args.subsets, min(args.subset_size, bank.n_lineages), seed)
            n75 = math.floor(0.75 * bank.n_iterations)
            full = score_rules(bank, rule_table(rule_list), probs, None, args.replay_seeds)
            b75 = score_rules(bank, rule_table(rule_list), probs, n75, args.replay_seeds)
            win = score_rules(bank, window_rules, probs, None, args.replay_seeds)
            for key, table in (("full", full), ("budget75", b75), ("window", win)):
                for rule, arr in table.items():
                    tables[key].setdefault(name, {}).setdefault(rule, []).append(arr[1:] if arr.size > 1 else arr)
            for rule, arr in full.items():
                tables["full16"].setdefault(name, {}).setdefault(rule, []).append(arr[:1])
            active = replay("active", bank, seed=seed)  # the live run's rule seed
            fta = replay("fta", bank)
            facts = update_facts(results, args.tag, name, seed, work, bank.dataset_id)
            v_d = facts.get("dataset_return")
            vr = bank.pseudo_value
            pre = {}
            for i in range(bank.n_lineages):
                algo = algo_of(bank, i)
                v0 = float(bank.scoring_values[i, 0])
                pre.setdefault(algo, []).append(
                    100.0 * (v0 - vr) / (v_d - vr) if (v_d is not None and vr is not None and v_d != vr) else v0
                )
            ds["banks"].append({
                "seed": seed,
                "file": result_bank_path(results, args.tag, name, seed).name,
                "n_lineages": bank.n_lineages,
                "n_iterations": bank.n_iterations,
                "train_steps": bank.train_steps,
                "eval_steps": bank.eval_steps,
                "pseudo_value": vr,
                "dataset_return": v_d,
                "oracle": bank.oracle(),
                "pretrained_best": float(np.max(bank.scoring_values[:, 0])),
                "pretrained_normalized_by_dataset": {a: float(np.mean(v)) for a, v in pre.items()},
                "pretrained_normalized_by_dataset_max": {a: float(np.max(v)) for a, v in pre.items()},
                "active": active.to_dict(),
                "fta": fta.to_dict(),
                "budget_per_lineage_active": np.bincount(active.choices, minlength=bank.n_lineages).tolist(),
                "budget_per_lineage_fta": np.bincount(fta.choices, minlength=bank.n_lineages).tolist(),
                "metadata": bank.metadata,
                "compute": facts.get("compute"),
                "job_seconds": facts.get("job_seconds"),
                "facts_file": facts_path(results, args.tag, name, seed).name,
                "packages": facts.get("packages"),
                "live": None if args.no_live else live_check(facts, name, seed, bank, active),
                "live_rules": {} if args.no_live else {
                    r: live_check(facts, name, seed, bank, replay(r, bank, seed=seed), r)
                    for r in args.live_rules if r != STUDY_RULE
                },
            })
            plot = results / f"{args.report}_curves_{name}_seed{seed}.png"
            plot_bank(bank, active, fta, plot, name, seed)
            plots.append(plot.name)
        summary["datasets"][name] = ds
    for key, table in tables.items():
        summary[key] = summarise(table)
    summary["paper_way"] = paper_way(tables, summary)
    plot_scores(summary["full"], results / f"{args.report}_scores.png",
                f"normalized score, {args.subset_size}-candidate subsets (mean, 95 % CI)")
    summary["plots"] = sorted([*plots, f"{args.report}_scores.png"])  # this analysis's own, not another report's
    return summary


def summarise(table: dict[str, dict[str, list[np.ndarray]]]) -> dict[str, Any]:
    out: dict[str, Any] = {"per_dataset": {}, "overall": {}, "paired_vs_active": {}}
    rules = list(next(iter(table.values())).keys())
    for name, per_rule in table.items():
        out["per_dataset"][name] = {}
        for rule, arrays in per_rule.items():
            x = np.concatenate(arrays)
            m, lo, hi = mean_ci(x)
            out["per_dataset"][name][rule] = {"mean": m, "std": float(np.nanstd(x)), "ci": [lo, hi], "n": int(x.size)}
    ref = "active" if "active" in rules else ("active w=3" if "active w=3" in rules else None)
    for rule in rules:
        per = [np.concatenate(table[name][rule]) for name in table]
        m, lo, hi = stratified_mean_ci(per)
        allx = np.concatenate(per)
        out["overall"][rule] = {"mean": m, "std": float(np.nanstd(allx)), "ci": [lo, hi], "n": int(allx.size)}
        if ref is not None and rule != ref:
            diffs = [np.concatenate(table[name][rule]) - np.concatenate(table[name][ref]) for name in table]
            m, lo, hi = stratified_mean_ci(diffs)
            out["paired_vs_active"][rule] = {"mean": m, "ci": [lo, hi]}
    return out


# ------------------------------------------------------------------------------------------- plots
def short_name(name: str) -> str:
    """``awac-batch_size=x0.5-learning_rate=default`` -> ``awac bs½ lr1`` (grid points: 1 = default, ½ = half)."""
    out = name.replace("learning_rate+actor_learning_rate=", "lr").replace("learning_rate=", "lr")
    out = out.replace("batch_size=", "bs").replace("default", "1").replace("x0.5", "½")
    return out.replace("-", " ")


def plot_bank(bank: Any, active: Any, fta: Any, path: Path, name: str, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(14, 6.5), gridspec_kw={"width_ratios": [2.2, 1]})
    cmap = plt.get_cmap("tab20")
    seen = [0] * bank.n_lineages
    chosen: dict[int, list[int]] = {}
    for i in active.choices:
        seen[i] += 1
        chosen.setdefault(i, []).append(seen[i])
    labels = [short_name(bank.names[i]) if bank.names else f"lineage {i}" for i in range(bank.n_lineages)]
    for i in range(bank.n_lineages):
        ax.plot(np.arange(bank.n_iterations + 1), bank.values[i], color=cmap(i % 20), lw=1.1, alpha=0.85,
                label=labels[i])
        if i in chosen:
            js = np.array(chosen[i])
            ax.scatter(js, bank.values[i, js], color=cmap(i % 20), s=18, edgecolor="k", linewidth=0.4, zorder=3)
    lin, it = active.returned
    ax.scatter([it], [bank.values[lin, it]], marker="*", s=240, color="gold", edgecolor="k", zorder=4,
               label="returned by active")
    finite = bank.values[np.isfinite(bank.values)]
    lo, hi = float(finite.min()), float(finite.max())
    pad = 0.05 * (hi - lo or 1.0)
    ax.set_ylim(lo - pad, hi + pad)
    vr = "" if bank.pseudo_value is None else f"; v_R = {bank.pseudo_value:.1f} (random policy)"
    ax.set_xlabel("fine-tuning iterations of the lineage")
    ax.set_ylabel("value estimate (return)")
    ax.set_title(f"{name}, bank seed {seed}: every lineage; dots = iterations active chose{vr}", fontsize=9)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    k = np.arange(bank.n_lineages)
    bx.barh(k - 0.2, np.bincount(active.choices, minlength=bank.n_lineages), height=0.4, label="active")
    bx.barh(k + 0.2, np.bincount(fta.choices, minlength=bank.n_lineages), height=0.4, label="fta")
    bx.set_yticks(k, labels, fontsize=7)
    bx.invert_yaxis()
    bx.set_xlabel("iterations (budget) per candidate")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scores(table: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(table["per_dataset"]) + ["overall"]
    rules = list(table["overall"])
    fig, ax = plt.subplots(figsize=(max(8, 1.2 * len(rules) * len(groups) / 2), 4.5))
    width = 0.8 / len(groups)
    for g, group in enumerate(groups):
        src = table["overall"] if group == "overall" else table["per_dataset"][group]
        means = np.array([src[r]["mean"] for r in rules])
        lo = means - np.array([src[r]["ci"][0] for r in rules])
        hi = np.array([src[r]["ci"][1] for r in rules]) - means
        ax.bar(np.arange(len(rules)) + (g - (len(groups) - 1) / 2) * width, means, width, yerr=[lo, hi],
               capsize=2, label=group)
    ax.set_xticks(np.arange(len(rules)), rules, rotation=30, ha="right")
    ax.set_ylabel("normalized score")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------- markdown
def fmt(entry: dict[str, Any], std: bool = True) -> str:
    if entry is None or not np.isfinite(entry["mean"]):
        return "-"
    s = f"{entry['mean']:.1f}"
    if std:
        s += f" ± {entry['std']:.1f}"
    return s + f" [{entry['ci'][0]:.1f}, {entry['ci'][1]:.1f}]"


def table_md(table: dict[str, Any], caption: str) -> list[str]:
    rules = list(table["overall"])
    names = list(table["per_dataset"])
    lines = [caption, "", "| rule | " + " | ".join(names) + " | overall | overall − active [95 % CI] |",
             "|---|" + "---|" * (len(names) + 2)]
    for r in rules:
        paired = table["paired_vs_active"].get(r)
        p = "-" if paired is None else f"{paired['mean']:+.1f} [{paired['ci'][0]:+.1f}, {paired['ci'][1]:+.1f}]"
        lines.append(f"| {r} | " + " | ".join(fmt(table["per_dataset"][n].get(r)) for n in names)
                     + f" | {fmt(table['overall'][r])} | {p} |")
    return lines + [""]


def per_seed_means(table: dict[str, dict[str, list[np.ndarray]]], name: str, rule: str) -> list[float]:
    """The mean score of ``rule`` on each bank seed of dataset ``name`` (one entry per bank)."""
    return [float(np.nanmean(a)) for a in table.get(name, {}).get(rule, [])]


def _carrier(best: float, fts: float) -> str:
    """What carries the score: choosing among the pretrained policies, or fine-tuning one of them."""
    return "choosing (best)" if best > fts else "fine-tuning (fts)"


def paper_way(tables: dict[str, Any], summary: dict[str, Any]) -> dict[str, Any]:
    """Table 1 the paper's way, per dataset: for each of the paper's rules, ours (mean over subsets, then mean ± std
    over bank seeds; the CI over subsets, bank seeds pooled) beside the paper's value where it has the dataset; and
    whether choosing (``best``) or fine-tuning one policy (``fts``) carries the score, here and in the paper."""
    out: dict[str, Any] = {}
    for name in summary["full"]["per_dataset"]:
        paper = PAPER_TABLE1.get(name)
        rows: dict[str, Any] = {}
        for rule in PAPER_RULES:
            seeds = per_seed_means(tables["full"], name, rule)
            pooled = summary["full"]["per_dataset"][name].get(rule)
            if not seeds or pooled is None:
                continue
            rows[rule] = {"mean_over_seeds": float(np.mean(seeds)),
                          "std_over_seeds": float(np.std(seeds, ddof=1)) if len(seeds) > 1 else None,
                          "n_seeds": len(seeds), "ci_over_subsets": pooled["ci"],
                          "paper": None if paper is None else paper.get(rule)}
        carries = None
        if "best" in rows and "fts" in rows:
            ours = _carrier(rows["best"]["mean_over_seeds"], rows["fts"]["mean_over_seeds"])
            theirs = None if paper is None else _carrier(paper["best"], paper["fts"])
            carries = {"ours": ours, "paper": theirs, "agree": None if theirs is None else ours == theirs,
                       "best_minus_fts": rows["best"]["mean_over_seeds"] - rows["fts"]["mean_over_seeds"],
                       "paper_best_minus_fts": None if paper is None else paper["best"] - paper["fts"]}
        out[name] = {"rules": rows, "carries": carries}
    return out


def paper_way_md(paper: dict[str, Any], subset_size: int) -> list[str]:
    lines = [f"## The paper's way: Table 1 beside ours ({subset_size}-candidate subsets)", "",
             ("Ours: the mean over subsets per bank seed, then mean ± std over bank seeds (std only with several "
              "seeds), and [the 95 % CI over subsets, seeds pooled]. Paper: its Table 1 value for the same environment "
              "and level (1 M budget, its own candidates; '–' where the paper has no such dataset). The last columns "
              "ask the paper's question: does choosing among the pretrained policies (`best`) or fine-tuning one "
              "(`fts`) carry the score?"), "",
             "| dataset | seeds | " + " | ".join(f"{r} ours | {r} paper" for r in PAPER_RULES)
             + " | best − fts ours | best − fts paper | carries ours | carries paper |",
             "|---|---|" + "---|---|" * len(PAPER_RULES) + "---|---|---|---|"]
    for name, entry in paper.items():
        cells = []
        n_seeds = max((r["n_seeds"] for r in entry["rules"].values()), default=0)
        for rule in PAPER_RULES:
            r = entry["rules"].get(rule)
            if r is None:
                cells += ["-", "-"]
                continue
            ours = f"{r['mean_over_seeds']:.1f}" + (f" ± {r['std_over_seeds']:.1f}" if r["std_over_seeds"] is not None
                                                    else "")
            ours += f" [{r['ci_over_subsets'][0]:.1f}, {r['ci_over_subsets'][1]:.1f}]"
            cells += [ours, "–" if r["paper"] is None else f"{r['paper']:.1f}"]
        c = entry["carries"] or {}
        cells += [
            "-" if c.get("best_minus_fts") is None else f"{c['best_minus_fts']:+.1f}",
            "–" if c.get("paper_best_minus_fts") is None else f"{c['paper_best_minus_fts']:+.1f}",
            c.get("ours") or "-",
            c.get("paper") or "–",
        ]
        lines.append(f"| {name} | {n_seeds} | " + " | ".join(cells) + " |")
    return lines + [""]


def markdown(summary: dict[str, Any], command: str, meta: dict[str, Any]) -> str:
    out = ["# The paper's Table 1 on the mini-suite: curve banks, every rule replayed", "",
           f"Command: `{command}`", "",
           (f"Date {meta['date']}; {meta['machine']}; load average at the analysis {meta['load']}; "
            f"code {meta['git']}."), ""]
    if summary["missing_banks"]:
        out += [f"**Banks not recorded yet** (re-run the command to record them): {', '.join(summary['missing_banks'])}.",
                ""]
    if not summary["datasets"]:
        return "\n".join(out + ["No bank recorded yet."]) + "\n"
    out += ["## Protocol and its departures from the paper", ""]
    for name, ds in summary["datasets"].items():
        for b in ds["banks"]:
            out.append(
                f"- **{name}**, bank seed {b['seed']} (`{b['file']}`): K = {b['n_lineages']} candidates, "
                f"N = {b['n_iterations']} iterations of {b['train_steps']} training + {b['eval_steps']} evaluation "
                f"transitions (budget {b['n_iterations'] * (b['train_steps'] + b['eval_steps']):,}); "
                f"v_R = {b['pseudo_value']:.1f}, dataset return {b['dataset_return'] or float('nan'):.1f}, "
                f"oracle {b['oracle']:.1f}, best pretrained {b['pretrained_best']:.1f}"
                + (f"; job time (each job's wall time, summed; 2 jobs at a time on 2 shared cores): pretraining "
                   f"{b['job_seconds']['pretraining'] / 3600:.2f} h, recording {b['job_seconds']['recording'] / 3600:.2f} h"
                   if b.get("job_seconds") else "")
                + (f"; the last `sb3-active bank` call took {b['compute']['wall_seconds'] / 60:.1f} min wall, "
                   f"{b['compute']['cpu_seconds'] / 3600:.2f} CPU-hours" if b.get("compute") else "")
                + ("; packages " + ", ".join(f"{k} {v}" for k, v in b["packages"].items() if v)
                   if b.get("packages") else "")
                + (f"; **its lineages come from {len(set(shas))} datasets** (carried across machines; dataset "
                   "SHA-256 prefix: lineages) "
                   + ", ".join(f"{sha[:12]}: {', '.join(str(i) for i, x in enumerate(shas) if x == sha)}"
                               for sha in dict.fromkeys(shas))
                   if (shas := (b.get("metadata") or {}).get("lineage_dataset_sha256")) else "") + "."
            )
    out += ["", summary.get("protocol_note", ""), ""]
    out += table_md(summary["full"], f"## Table 1 analogue: {summary['subset_size']}-candidate subsets "
                    f"({summary['subsets']} per bank), normalized score mean ± std [95 % bootstrap CI]")
    if summary.get("paper_way"):
        out += paper_way_md(summary["paper_way"], summary["subset_size"])
    out += table_md(summary["full16"], "## The full candidate set of each bank (one problem per bank; "
                    "deterministic rules have no spread here)")
    out += table_md(summary["budget75"], "## 75 % budget (N′ = ⌊0.75 N⌋), subsets")
    out += table_md(summary["window"], "## Window ablation of `active`, w = 3 … 7, subsets")
    out += ["## Pretrained-policy quality (column 0 of each bank)", "",
            "100 · (v(π⁰) − v_R) / (dataset return − v_R), mean (max) over the algorithm's 4 grid points.", "",
            "| dataset | bank seed | awac | iql | calql | rebrac |", "|---|---|---|---|---|---|"]
    for name, ds in summary["datasets"].items():
        for b in ds["banks"]:
            pre, mx = b["pretrained_normalized_by_dataset"], b["pretrained_normalized_by_dataset_max"]
            out.append(f"| {name} | {b['seed']} | " + " | ".join(
                f"{pre[a]:.1f} ({mx[a]:.1f})" if a in pre else "-" for a in ["awac", "iql", "calql", "rebrac"]) + " |")
    out += ["", "## Live run == replay", "",
            ("`sb3-active select` with the rule on the same pretrained candidates and seed, against the replay of "
             "the rule on the bank."), "",
            ("| dataset | seed | rule | finished | iterations (live / replay) | choices equal | values equal | "
             "returned live | returned replay |"), "|---|---|---|---|---|---|---|---|---|"]
    for name, ds in summary["datasets"].items():
        for b in ds["banks"]:
            checks = [(STUDY_RULE, b.get("live")), *sorted((b.get("live_rules") or {}).items())]
            for rule, lv in checks:
                if lv is None:
                    out.append(f"| {name} | {b['seed']} | `{rule}` | not run | | | | | |")
                else:
                    out.append(f"| {name} | {b['seed']} | `{rule}` | {lv['finished']} | {lv['iterations_live']} / "
                               f"{lv['iterations_replay']} | {lv['choices_equal']} | {lv['values_equal']} | "
                               f"{lv['returned_live']} ({lv['value_live']}) | {lv['returned_replay']} "
                               f"({lv['value_replay']}) |")
    out += ["", "Plots: `" + "`, `".join(sorted(summary.get("plots", []))) + "`.", ""]
    if summary.get("notes"):
        out += ["## Notes", "", summary["notes"], ""]
    return "\n".join(out) + "\n"


def machine_meta() -> dict[str, Any]:
    try:
        git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=False).stdout
    except OSError:
        git = "?"
    load = os.getloadavg()
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "machine": f"{os.cpu_count()} logical CPUs", "load": "/".join(f"{x:.1f}" for x in load),
            "git": git.strip() or "?"}


# -------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--datasets", nargs="+", default=[f"{e}-medium" for e in ("reacher", "inverted-double-pendulum",
                                                                                 "pointmaze-umaze-dense", "hopper")],
                   help="suite datasets <env>-<level>, or NAME=ENV_ID:DATASET_ID[:N_STEPS] (default: the four "
                   "medium datasets, cheapest first)")
    p.add_argument("--behavior-dir", default=str(ROOT.parent / "shared" / "behavior"),
                   help="folder of <EnvId>/<level>.zip SB3 checkpoints to build missing datasets with; without "
                   "one, a SAC behaviour policy is trained first (default: ../shared/behavior)")
    p.add_argument("--kept-behavior", default=None,
                   help="behaviour policies trained here for finished banks (<EnvId>/<level>.zip, kept by --stages "
                   "carry), used where --behavior-dir has none (default: RESULTS/behavior)")
    p.add_argument("--kept-pretrained", default=None,
                   help="finished banks' pretrained candidates (<dataset>_seed<s>/<candidate>/), kept by --stages carry "
                   "for their live runs on another machine (default: RESULTS/pretrained)")
    p.add_argument("--scale", choices=sorted(SCALES), default="mini")
    p.add_argument("--net-arch", type=lambda s: [int(x) for x in s.split(",")], default=None,
                   help="hidden layers, e.g. 64,64 (default: the scale's)")
    p.add_argument("--pretrain-steps", type=int, default=None)
    p.add_argument("--n-iterations", type=int, default=None, help="N, iterations per lineage")
    p.add_argument("--train-steps", type=int, default=None)
    p.add_argument("--eval-steps", type=int, default=None)
    p.add_argument("--algos", nargs="+", default=None, help="keep only these algorithms of the grid")
    p.add_argument("--no-grid", action="store_true", help="one candidate per algorithm (its defaults)")
    p.add_argument("--bank-seeds", type=int, nargs="+", default=[0])
    p.add_argument("--stages", nargs="+", default=["banks", "live", "analysis"],
                   choices=["banks", "live", "analysis", "carry"],
                   help="carry: save what unfinished banks recorded so far into --carry, to commit (default: banks live "
                   "analysis)")
    p.add_argument("--carry", default=str(ROOT / "benchmarks" / "results" / "carry"),
                   help="where carried bank states are kept and restored from (default: benchmarks/results/carry)")
    p.add_argument("--no-live", action="store_true", help="skip the live == replay check")
    p.add_argument("--live-rules", nargs="+", default=[STUDY_RULE], metavar="RULE",
                   help="rules whose live run is checked against their replay on each bank (default: active)")
    p.add_argument("--subsets", type=int, default=200, help="random candidate subsets per bank")
    p.add_argument("--subset-size", type=int, default=8)
    p.add_argument("--replay-seeds", type=int, default=10, help="replay seeds for rules with an RNG")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--ray-address", default=None)
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "work" / "mini_suite"),
                   help="run directories and logs (large; not committed)")
    p.add_argument("--results", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--tag", default="mini_suite", help="prefix of the result files")
    p.add_argument("--analysis-banks", nargs="+", default=None, metavar="DATASET:SEED",
                   help="analyse exactly these banks of --datasets (default: every dataset x --bank-seeds), e.g. the "
                   "rule decision's test banks, whose seeds differ per dataset")
    p.add_argument("--report", default=None, help="prefix of the analysis's files (.json, .md, plots; default "
                   "--tag), to report other banks without overwriting the study's tables")
    p.add_argument("--notes", default="", help="text for a Notes section of the markdown (e.g. compute not "
                   "recorded by the driver)")
    args = p.parse_args(argv)
    args.kept_pretrained = args.kept_pretrained or str(Path(args.results) / "pretrained")
    args.kept_behavior = args.kept_behavior or str(Path(args.results) / "behavior")
    if args.subset_size < 2:
        p.error("--subset-size must be at least 2")
    from sb3_active.selection.rules import RULES

    args.report = args.report or args.tag
    if args.analysis_banks is not None:
        names = {DatasetSpec.parse(t).name for t in args.datasets}
        pairs = []
        for item in args.analysis_banks:
            name, _, seed = item.rpartition(":")
            if name not in names or not seed.isdigit():
                p.error(f"--analysis-banks: {item!r} is not DATASET:SEED with DATASET one of --datasets "
                        f"({', '.join(sorted(names))})")
            pairs.append((name, int(seed)))
        args.analysis_banks = pairs
    unknown = [r for r in args.live_rules if r not in RULES]
    if unknown:
        p.error(f"--live-rules: unknown rule(s) {', '.join(unknown)}; valid: {', '.join(sorted(RULES))}")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.no_live:
        args.stages = [s for s in args.stages if s != "live"]
    specs = [DatasetSpec.parse(t) for t in args.datasets]
    work, results = Path(args.work).resolve(), Path(args.results).resolve()
    (work / "configs").mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    for spec in specs:
        config_file = work / "configs" / f"{spec.name}.yml"
        text = yaml.safe_dump(study_config(spec, args), sort_keys=False)
        if config_file.is_file() and config_file.read_text() != text and "banks" in args.stages:
            raise SystemExit(f"{config_file} differs from this command's config: the run directories under {work} "
                             "belong to another scale; pass another --work (or delete it)")
        config_file.write_text(text)
        if "banks" in args.stages:
            stage_banks(spec, config_file, args, work, results)
        if "live" in args.stages:
            stage_live(spec, config_file, args, work, results)
        if "carry" in args.stages:
            stage_carry(spec, args, work, results)
    summary: dict[str, Any] = {}
    if "analysis" in args.stages:
        summary = analyse(specs, args, work, results)
        summary["protocol_note"] = (
            f"Scale `{args.scale}`. Each iteration fine-tunes for `train_steps` transitions, then evaluates the "
            "policy deterministically from the fixed reset state (seed 0) for `eval_steps` transitions, at least one "
            "full episode at the env's time limit; the paper's 4 : 1 ratio where an episode allows it (training "
            f"capped at {SCALES[args.scale]['train_cap']} transitions at the mini scale). Normalized score = "
            "100 · (v(π̂) − v_R) / (v_oracle − v_R) with the oracle of the problem's own candidates. CIs: per "
            "dataset, BCa bootstrap over problems (scipy); overall, a stratified bootstrap over problems within "
            "datasets (rliable's protocol). Rules with an RNG (random, fts) are averaged over "
            f"{args.replay_seeds} replay seeds per problem.")
        summary["notes"] = args.notes
        command = "python benchmarks/mini_suite.py " + shlex.join(portable(argv if argv is not None else sys.argv[1:]))
        meta = machine_meta()
        summary["meta"] = {**meta, "command": command, "analysis_seconds": time.time() - t0}
        results.mkdir(parents=True, exist_ok=True)
        (results / f"{args.report}.json").write_text(json.dumps(summary, indent=1, default=_json_default) + "\n")
        (results / f"{args.report}.md").write_text(markdown(summary, command.strip(), meta))
        say(f"wrote {results / (args.report + '.md')}")
    return summary


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(type(obj).__name__)


if __name__ == "__main__":
    main()
