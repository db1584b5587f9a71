"""Offline-to-online fine-tuning with each algorithm's recipe (issue 9's evidence).

On ``sb3active/hopper/medium-v0``: pretrain AWAC, IQL, Cal-QL, ReBRAC and CQL with
their defaults (d3rlpy 2.x) and their online recipes (Cal-QL's online
returns-to-go, ReBRAC's BC decay, mixed batches after the first finished
episode), then fine-tune each for ``--online-steps`` environment transitions
(one gradient step per transition), evaluating the deterministic policy every
``--eval-every`` transitions on ``--episodes`` episodes with fixed reset seeds
(10000, 10001, ...). Networks are ``--net`` (2 x 64 by default, for CPU time),
float32.

``--recipe paper`` builds each model with ``recipe="paper"``; ReBRAC's then fine-tunes with
CORL's online settings and decays its BC weight over the ``--online-steps`` budget
(``model.fine_tune_horizon``, as a lineage of the online stage sets it; issue 23).

Resumable: one JSON per algorithm x seed (x recipe, x nets other than 2 x 64) in
``benchmarks/results/finetune_recipes/``, written after pretraining and after every
evaluation (``"finished": false`` until the end); finished ones with the same settings are
skipped, and an unfinished one restarts from its pretrained model when
``benchmarks/work/finetune_recipes/`` still holds it (fine-tuning starts over); a pretraining
stopped midway goes on from its last 5,000-step checkpoint there, to the same weights. After every
run the summary ``benchmarks/results/finetune_recipes.{json,md,png}`` is rebuilt from all
run files (``--table-only``: just rebuild it).

Usage::

    OMP_NUM_THREADS=1 nohup nice .venv/bin/python benchmarks/finetune_recipes.py \\
        > benchmarks/results/finetune_recipes/run.log 2>&1 &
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

import numpy as np
from offline_quality import EVAL_SEED, evaluate  # the same deterministic evaluation (reset seeds 10000 + e)

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
RESULTS = BENCH_DIR / "results"
RUNS = RESULTS / "finetune_recipes"
ALGOS = ("awac", "iql", "calql", "rebrac", "cql")
LABELS = {"awac": "AWAC", "iql": "IQL", "calql": "Cal-QL", "rebrac": "ReBRAC", "cql": "CQL"}
DEFAULT_COMMAND = "OMP_NUM_THREADS=1 nice .venv/bin/python benchmarks/finetune_recipes.py"


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()


def settings(args: argparse.Namespace, algo: str) -> dict[str, Any]:
    return {
        "algorithm": algo,
        "dataset": args.dataset,
        "seed": args.seed,
        "pretrain_steps": args.pretrain_steps,
        "online_steps": args.online_steps,
        "eval_every": args.eval_every,
        "episodes": args.episodes,
        "net_arch": args.net,
        "recipe": args.recipe,
    }


def model_kwargs(algo: str, args: argparse.Namespace) -> dict[str, Any]:
    """Defaults of each class, 2 x 64 networks; ReBRAC's BC decay spans the online phase (CORL)."""
    kwargs: dict[str, Any] = {
        "policy_kwargs": {"net_arch": list(args.net)},
        "seed": args.seed,
        "device": "cpu",
        "recipe": args.recipe,
        "buffer_size": args.online_steps + 1,
    }
    if algo == "rebrac" and args.recipe == "d3rlpy":
        # CORL's finetune script decays over num_online_updates: here the whole online phase
        # (the paper recipe does so itself: online_actor_bc_decay_steps="budget", see run_one)
        kwargs["online_actor_bc_decay_steps"] = args.online_steps
    return kwargs


def run_path(algo: str, args: argparse.Namespace) -> Path:
    suffix = "" if args.recipe == "d3rlpy" else f"_{args.recipe}"
    if list(args.net) != [64, 64]:
        suffix += "_net" + "x".join(map(str, args.net))
    if args.pretrain_steps != 20_000:
        suffix += f"_pre{args.pretrain_steps}"
    return RUNS / f"{algo}_seed{args.seed}{suffix}.json"


MODEL_SETTINGS = (
    "learning_rate",
    "batch_size",
    "normalize_observations",
    "beta_actor",
    "beta_critic",
    "online_learning_rate",
    "online_batch_size",
    "exploration_noise",
    "online_actor_bc_decay_steps",
)


def model_settings(model: Any) -> dict[str, Any]:
    """The hyperparameters a reader needs to tell recipes apart (those the model has)."""
    out = {k: getattr(model, k) for k in MODEL_SETTINGS if hasattr(model, k)}
    out["net_arch"] = list(model.policy_kwargs.get("net_arch", []))
    out["critic_layer_norm"] = bool(model.policy_kwargs.get("critic_layer_norm", False))
    if hasattr(model, "bc_decay_steps") and getattr(model, "fine_tune_horizon", None) is not None:
        out["bc_decay_steps"] = model.bc_decay_steps()
    return {
        k: (v if isinstance(v, (int, float, str, bool, list)) or v is None else repr(v))
        for k, v in out.items()
    }


def run_one(algo: str, args: argparse.Namespace, path: Path, command: str) -> dict[str, Any]:
    import torch as th

    from sb3_active.data import load_dataset
    from sb3_active.offline import ALGORITHMS

    th.set_num_threads(1)
    data = load_dataset(args.dataset)
    env = data.make_env(eval=False)
    eval_env = data.make_env(eval=True)
    record: dict[str, Any] = {
        **settings(args, algo),
        "command": command,
        "uptime_start": uptime(),
        "finished": False,
    }
    cls = ALGORITHMS[algo]
    saved = ROOT / "benchmarks" / "work" / "finetune_recipes" / f"{path.stem}_pretrained.zip"
    old = json.loads(path.read_text()) if path.exists() else {}
    if (
        saved.exists()
        and "pretrain_seconds" in old
        and all(old.get(k) == v for k, v in settings(args, algo).items())
    ):
        model = cls.load(saved, env=env, device="cpu")  # resume: the same pretraining, done already
        model.set_offline_data(data)
        record["pretrain_seconds"] = old["pretrain_seconds"]
        print(f"[{algo}] pretrained model reloaded from {saved.relative_to(ROOT)}", flush=True)
    else:
        from sb3_active.experiments.stages.pretrain_checkpoint import pretrain_resumable
        from sb3_active.online.recording_checkpoint import clear_checkpoint

        model = cls("MlpPolicy", env, **model_kwargs(algo, args))
        start = time.perf_counter()
        # a checkpoint every 5,000 steps: a long pretraining (100 K steps at 3 x 256) resumes where it stopped
        partial = saved.with_name(saved.stem + ".partial")
        model, resumed = pretrain_resumable(model, data, args.pretrain_steps, partial,
                                            fingerprint=settings(args, algo))
        record["pretrain_seconds"] = time.perf_counter() - start + resumed.seconds
        if resumed.steps:
            record["pretrain_resumed_at_step"] = resumed.steps
            print(f"[{algo}] pretraining resumed at step {resumed.steps}", flush=True)
        saved.parent.mkdir(parents=True, exist_ok=True)
        model.save(saved)
        clear_checkpoint(partial)
    if hasattr(model, "fine_tune_horizon"):
        model.fine_tune_horizon = args.online_steps  # the planned online budget, as a lineage sets it
    record["model_settings"] = model_settings(model)
    steps, returns = [0], [evaluate(model, eval_env, args.episodes)]

    def checkpoint(**more: Any) -> None:
        record.update(
            online_transitions=steps,
            returns=returns,
            mean_returns=[float(np.mean(r)) for r in returns],
            **more,
        )
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=1))
        tmp.replace(path)

    checkpoint(online_seconds=0.0)
    print(
        f"[{algo}] pretrained {args.pretrain_steps} steps in {record['pretrain_seconds']:.0f}s: "
        f"{np.mean(returns[0]):.1f}",
        flush=True,
    )
    start = time.perf_counter()
    done = 0
    while done < args.online_steps:
        chunk = min(args.eval_every, args.online_steps - done)
        model.learn(chunk, reset_num_timesteps=False)
        done += chunk
        steps.append(done)
        returns.append(evaluate(model, eval_env, args.episodes))
        print(f"[{algo}] online {done}: {np.mean(returns[-1]):.1f}", flush=True)
        checkpoint(online_seconds=time.perf_counter() - start, uptime_end=uptime())
    if algo == "rebrac":  # the coefficients the last online step used
        model._online_phase, model.n_online_steps = True, model.n_online_steps - 1
        record["final_online_bc_coefficients"] = list(model.bc_coefficients())
    checkpoint(online_seconds=time.perf_counter() - start, uptime_end=uptime(), finished=True)
    return record


def label(run: dict[str, Any]) -> str:
    name = LABELS.get(run["algorithm"], run["algorithm"])
    if run.get("recipe", "d3rlpy") == "d3rlpy":
        return name
    if run["algorithm"] == "rebrac" and "model_settings" not in run:  # recorded before issue 23
        return f"{name} ({run['recipe']} recipe of issue 9: LayerNorm critic only)"
    # issue 23's ReBRAC runs differ by their pretraining length
    length = f", {run['pretrain_steps'] // 1000}K pretraining steps" if run["algorithm"] == "rebrac" else ""
    text = f"{name} ({run['recipe']} recipe{length})"
    if not run.get("finished"):
        text += f" [unfinished: {run['online_transitions'][-1]} of {run['online_steps']} online transitions]"
    return text


def _first_half_min(run: dict[str, Any]) -> float:
    pts = zip(run["online_transitions"], run["mean_returns"], strict=True)
    half = [v for s, v in pts if 0 < s <= run["online_steps"] // 2]
    return min(half) if half else float("nan")


def reference_returns(dataset: str) -> dict[str, float]:
    """The dataset's mean episode return and a uniformly random policy's (10 episodes), computed once."""
    path = RUNS / "reference.json"
    if path.exists():
        return json.loads(path.read_text())
    from sb3_active.data import load_dataset
    from sb3_active.data.reference import random_policy_value

    data = load_dataset(dataset)
    ref = {
        "dataset": dataset,
        "dataset_return": float(data.episode_returns().mean()),
        "random_return": random_policy_value(data.make_env(eval=True), n_episodes=10, seed=EVAL_SEED),
    }
    path.write_text(json.dumps(ref, indent=1))
    return ref


def findings(runs: list[dict[str, Any]]) -> list[str]:
    """The two questions of issue 9, answered from the curves (one seed: read them as indications)."""
    by = {r["algorithm"]: r for r in runs if r.get("recipe", "d3rlpy") == "d3rlpy"}
    # the paper-recipe ReBRAC of issue 9 (LayerNorm critic only, 2 x 64); issue 23's runs are reported apart
    paper = {r["algorithm"]: r for r in runs if r.get("recipe") == "paper" and "model_settings" not in r}
    out = [
        (
            "Findings (computed from the curves above; one seed, 5 evaluation episodes per point: differences "
            "of a few hundred return are comparable to the swings between consecutive evaluations of one run):"
        ),
        "",
    ]
    ref = reference_returns(runs[0]["dataset"])
    out.append(
        f"- References: the dataset's mean episode return {ref['dataset_return']:.0f}, a uniformly random "
        f"policy {ref['random_return']:.0f}."
    )
    out.append(
        "- Scale: 20K pretraining steps with 2 x 64 networks leave every pretrained policy far below the "
        "dataset's return (published pretraining: 1M steps, 256-wide), so these curves test the online "
        "recipes from weak starting points, not the papers' well-pretrained setting."
    )
    if "cql" in by and "calql" in by:
        dips = {a: by[a]["mean_returns"][0] - _first_half_min(by[a]) for a in ("cql", "calql")}
        rel = {a: dips[a] / max(abs(by[a]["mean_returns"][0]), 1e-9) for a in dips}
        verdict = "smaller" if dips["calql"] < dips["cql"] else "not smaller"
        out.append(
            f"- Initial dip (pretrained return minus the lowest return in the first half of fine-tuning): "
            f"CQL {dips['cql']:.0f} ({100 * rel['cql']:.0f} % of its pretrained return), Cal-QL "
            f"{dips['calql']:.0f} ({100 * rel['calql']:.0f} %): Cal-QL's dip is {verdict} than CQL's here."
        )
    else:
        out.append("- Cal-QL vs CQL initial dip: pending (both runs needed).")
    if "rebrac" in by:
        m = by["rebrac"]["mean_returns"]
        last = float(np.mean(m[-3:]))
        verdict = "improves on" if last > m[0] else "does not improve on"
        out.append(
            f"- ReBRAC: pretrained {m[0]:.0f}, mean of the last three evaluations {last:.0f}, best {max(m):.0f}: "
            f"fine-tuning {verdict} the pretrained policy at the end of the 20K transitions "
            f"(online schedule: actor BC x max(0.5, 1 - k / {by['rebrac']['online_steps']}), i.e. half of "
            "beta_actor from the middle of fine-tuning on, critic BC off)."
        )
    else:
        out.append("- ReBRAC fine-tuning vs pretrained: pending.")
    if "rebrac" in paper:
        m = paper["rebrac"]["mean_returns"]
        out.append(
            f'- ReBRAC with `recipe="paper"` as of issue 9 (LayerNorm critic only; nets as above): pretrained '
            f"{m[0]:.0f}, mean of the last three evaluations {float(np.mean(m[-3:])):.0f}, best {max(m):.0f}."
        )
    out += rebrac_paper_findings(runs)
    return out


STUDY_SEEDS = (0, 1)
STUDY_COMMAND = (
    "OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/finetune_recipes.py --algos rebrac --recipe paper "
    "--net 256 256 256 --episodes 10 --eval-every 4000 --seed {seed}{more}"
)
REFERENCE_COMMAND = (
    "OMP_NUM_THREADS=1 nice -n 19 .venv/bin/python benchmarks/offline_quality.py sb3active/hopper/medium-v0 "
    "--algos rebrac --steps {steps} --evals 4 --episodes 10 --reference --only-reference "
    "--reference-settings reproduction --seed {seed}"
)


def d3rlpy_reproduction_runs() -> list[dict[str, Any]]:
    """offline_quality's runs of d3rlpy's ReBRAC with its reproduction settings (issue 23's reference)."""
    runs = []
    for path in sorted((RESULTS / "offline_quality_runs").glob("*__rebrac__reproduction*__d3rlpy.json")):
        run = json.loads(path.read_text())
        if run.get("settings") == "reproduction":
            runs.append(run)
    return runs


def rebrac_paper_findings(runs: list[dict[str, Any]]) -> list[str]:
    """Issue 23: ReBRAC's paper recipe (CORL's configuration) beside d3rlpy's reproduction settings."""
    ours = sorted(
        (
            r
            for r in runs
            if r["algorithm"] == "rebrac" and r.get("recipe") == "paper" and "model_settings" in r
        ),
        key=lambda r: r["seed"],
    )
    reference = d3rlpy_reproduction_runs()
    if not ours and not reference:
        return []
    out = [
        "",
        (
            'ReBRAC `recipe="paper"` (issue 23: CORL\'s configuration, 3 x 256, LayerNorm critic, BC 0.01 / 0.01, '
            "standardised states; online lr 3e-4, batch 256, no exploration noise, BC decay over the online "
            "budget) beside d3rlpy 2.8.1 run with its own `reproductions/offline/rebrac.py` settings (3 x 256, "
            "LayerNorm critic, BC 0.01 / 0.001, `StandardObservationScaler`), same dataset, same evaluation "
            "(deterministic, reset seeds 10000+):"
        ),
        "",
    ]
    for r in ours:
        m = r["mean_returns"]
        state = "" if r.get("finished") else " (unfinished)"
        out.append(
            f"- ours, seed {r['seed']}{state}: pretrained ({r['pretrain_steps']} steps) {m[0]:.0f}; after "
            f"{r['online_transitions'][-1]} online transitions {m[-1]:.0f} (best {max(m):.0f}; curve below); "
            f"settings {json.dumps(r['model_settings'])}"
        )
    for r in reference:
        curve = ", ".join(f"{c['steps']}: {c['mean_return']:.0f}" for c in r["curve"])
        out.append(
            f"- d3rlpy reproduction settings, seed {r['seed']}: {r['steps']} steps {r['mean_return']:.0f} "
            f"± {r['std_return']:.0f} ({r['episodes']} episodes); curve {curve} (offline only: d3rlpy has no "
            "ReBRAC fine-tuning recipe)"
        )
    for steps in sorted({r["pretrain_steps"] for r in ours} | {r["steps"] for r in reference}):
        mine = [r for r in ours if r["pretrain_steps"] == steps]
        theirs = [r["mean_return"] for r in reference if r["steps"] == steps]
        done = [r["mean_returns"][-1] for r in mine if r.get("finished")]
        parts = [f"- At {steps} pretraining steps"]
        if mine:
            parts.append(
                f"ours pretrained {np.mean([r['mean_returns'][0] for r in mine]):.0f} (mean of {len(mine)} seed(s))"
            )
        if theirs:
            parts.append(
                f"d3rlpy's reproduction settings {np.mean(theirs):.0f} (mean of {len(theirs)} seed(s))"
            )
        if done:
            parts.append(
                f"ours after {mine[0]['online_steps']} online transitions {np.mean(done):.0f} "
                f"(mean of {len(done)} finished seed(s))"
            )
        out.append(parts[0] + ": " + "; ".join(parts[1:]) + ".")
    if reference:
        ref = reference[0]
        older = {
            round(json.loads(f.read_text())["dataset_mean_return"], 1)
            for f in (RESULTS / "offline_quality_runs").glob(
                f"{ref['dataset_id'].replace('/', '__')}__*.json"
            )
        } - {round(ref["dataset_mean_return"], 1)}
        out.append(
            f"- Dataset: `{ref['dataset_id']}` rebuilt on this machine for these runs (`benchmarks/make_datasets.sh` "
            f"recipe): behaviour mean return {ref['dataset_mean_return']:.1f} over {ref['dataset_episodes']} episodes "
            f"(dataset metadata); the earlier runs (offline_quality's other rows, this file's other curves) had a "
            f"build with {', '.join(map(str, sorted(older))) or 'the same'}: compare these rows with each other."
        )
    done_ours = {(r["seed"], r["pretrain_steps"]) for r in ours if r.get("finished")}
    done_ref = {(r["seed"], r["steps"]) for r in reference}
    missing = []
    for steps, more in ((20_000, ""), (100_000, " --pretrain-steps 100000")):  # issue 23: both lengths, 2 seeds
        missing += [STUDY_COMMAND.format(seed=s, more=more) for s in STUDY_SEEDS if (s, steps) not in done_ours]
        missing += [
            REFERENCE_COMMAND.format(steps=steps, seed=s) for s in STUDY_SEEDS if (s, steps) not in done_ref
        ]
    out += rebrac_paper_verdict(ours, reference)
    if missing:
        # wall time per step of the runs trained in one go (a resumed run's seconds include its pauses and the
        # periods it shared a core)
        rates = [
            r["pretrain_seconds"] / r["pretrain_steps"]
            for r in ours
            if r["pretrain_steps"] >= 20_000 and not r.get("pretrain_resumed_at_step")
        ]
        rates += [
            r["pretrain_seconds"] / r["steps"]
            for r in reference
            if r["steps"] >= 20_000 and not r.get("resumed_at_step")
        ]
        cost = (
            f"at the {1000 * min(rates):.0f}-{1000 * max(rates):.0f} ms per 3 x 256 step at batch 1024 measured in "
            f"the runs of 20 K steps or more trained in one go, one core per run, a 100 K pretraining takes {100_000 * min(rates) / 3600:.1f}-"
            f"{100_000 * max(rates) / 3600:.1f} h"
            if rates
            else "about 0.1-0.2 s per 3 x 256 step at batch 1024 on a shared core"
        )
        out += [
            "",
            f"Not run yet ({cost}; each command resumes from its last checkpoint if the machine keeps "
            "`benchmarks/work/`): " + "; ".join(f"`{c}`" for c in missing),
        ]
        carried = sorted(p.name for p in (RESULTS / "carry").glob("issue23*") if p.is_dir())
        if carried:
            out.append("")
            out.append(
                "In flight, their training state carried across a session's end (how to go on: the README there): "
                + ", ".join(f"`benchmarks/results/carry/{name}/`" for name in carried)
            )
    return out


def rebrac_paper_verdict(ours: list[dict[str, Any]], reference: list[dict[str, Any]]) -> list[str]:
    """Does ``recipe="paper"`` work? Ours beside d3rlpy's reproduction at the same pretraining length, and the
    online phase's gain (mean of the last two evaluations minus the pretrained return), per seed."""
    out = []
    for steps in sorted({r["pretrain_steps"] for r in ours if r.get("finished")}):
        if steps < 20_000:
            continue
        mine = [r for r in ours if r.get("finished") and r["pretrain_steps"] == steps]
        theirs = {r["seed"]: r["mean_return"] for r in reference if r["steps"] == steps}
        pre = {r["seed"]: r["mean_returns"][0] for r in mine}
        late = {r["seed"]: float(np.mean(r["mean_returns"][-2:])) for r in mine}
        seeds = sorted(pre)
        gains = ", ".join(f"seed {s}: {pre[s]:.0f} -> {late[s]:.0f} ({late[s] - pre[s]:+.0f})" for s in seeds)
        text = (
            f"- **Verdict at {steps // 1000} K pretraining steps ({len(seeds)} seed(s), "
            f"{'/'.join(sorted({str(r['episodes']) for r in mine}))} episodes per point).** "
            f"Fine-tuning, pretrained -> mean of the last two evaluations: {gains}."
        )
        both = [s for s in seeds if s in theirs]
        if both:
            diffs = [pre[s] - theirs[s] for s in both]
            text += (
                " Pretrained, ours minus d3rlpy's reproduction at the same steps and seed: "
                + ", ".join(f"seed {s}: {d:+.0f}" for s, d in zip(both, diffs, strict=True))
                + f" (ours {np.mean([pre[s] for s in both]):.0f}, d3rlpy {np.mean([theirs[s] for s in both]):.0f})."
            )
        out.append(text)
    return out


def summarise(args: argparse.Namespace, command: str) -> None:
    runs = [json.loads(p.read_text()) for p in sorted(RUNS.glob("*.json"))]
    runs = [r for r in runs if r.get("mean_returns")]  # unfinished ones too, labelled
    if not runs:
        return
    # the command that produced the runs (each run records its own; the first ones predate that field)
    commands = sorted({r.get("command", DEFAULT_COMMAND) for r in runs})
    command = "; ".join(commands)
    (RESULTS / "finetune_recipes.json").write_text(json.dumps({"command": command, "runs": runs}, indent=1))
    lines = [
        "# Offline-to-online fine-tuning recipes (issue 9)",
        "",
        f"Command: `{command}`",
        "",
        (
            'Each run: pretrain with the class defaults (d3rlpy 2.x; `recipe="paper"` where the label says so) for '
            "`pretrain_steps`, then `learn()` for "
            "`online_steps` transitions (1 gradient step each); deterministic evaluation every `eval_every` "
            "transitions on `episodes` episodes (reset seeds 10000+). float32 networks. Machine load "
            "(`uptime`) at the start and end of each run below (2 shared cores, other jobs running)."
        ),
        "",
        (
            "| algorithm | seed | nets | pretrain steps | pretrained return | min over first half | final return | "
            "best | dip (pretrained - min first half) | pretrain s | online s |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        m = r["mean_returns"]
        half = [v for s, v in zip(r["online_transitions"], m, strict=True) if 0 < s <= r["online_steps"] // 2]
        low = min(half) if half else float("nan")
        lines.append(
            f"| {label(r)} | {r['seed']} | {'x'.join(map(str, r['net_arch']))} | "
            f"{r['pretrain_steps']} | {m[0]:.1f} | {low:.1f} | {m[-1]:.1f} | {max(m):.1f} | {m[0] - low:.1f} | "
            f"{r['pretrain_seconds']:.0f} | {r['online_seconds']:.0f} |"
        )
    lines += ["", *findings(runs)]
    lines += ["", "Curves (mean return per evaluation, x = online transitions):", ""]
    for r in runs:
        pts = ", ".join(
            f"{s}: {v:.0f}" for s, v in zip(r["online_transitions"], r["mean_returns"], strict=True)
        )
        lines.append(f"- {label(r)} (seed {r['seed']}): {pts}")
    lines += ["", "Machine load:", ""]
    for r in runs:
        resumed = r.get("pretrain_resumed_at_step")
        note = f" (the invocation that resumed pretraining at step {resumed}; earlier ones' load is in benchmarks/README.md)"
        lines.append(
            f"- {label(r)}: start `{r['uptime_start']}`; end `{r.get('uptime_end', 'n/a')}`" + (note if resumed else "")
        )
    (RESULTS / "finetune_recipes.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in runs:
        ax.plot(r["online_transitions"], r["mean_returns"], marker="o", label=label(r))
    ax.set_xlabel("online transitions")
    ax.set_ylabel(f"mean return ({runs[0]['episodes']} episodes)")
    ax.set_title(f"{runs[0]['dataset']}: fine-tuning after pretraining")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(RESULTS / "finetune_recipes.png", dpi=110)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", default="sb3active/hopper/medium-v0")
    parser.add_argument("--algos", default=",".join(ALGOS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pretrain-steps", type=int, default=20_000)
    parser.add_argument("--online-steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=2_000)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--net", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--recipe", default="d3rlpy", choices=("d3rlpy", "paper"))
    parser.add_argument("--table-only", action="store_true")
    args = parser.parse_args(argv)
    command = " ".join([DEFAULT_COMMAND, shlex.join(sys.argv[1:] if argv is None else argv)]).strip()
    RUNS.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    os.chdir(ROOT)
    if not args.table_only:
        for algo in args.algos.split(","):
            path = run_path(algo, args)
            if path.exists():
                old = json.loads(path.read_text())
                if old.get("finished") and all(old.get(k) == v for k, v in settings(args, algo).items()):
                    print(f"[{algo}] done already: {path}", flush=True)
                    continue
            run_one(algo, args, path, command)
            summarise(args, command)
    summarise(args, command)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
