"""The data commands of the CLI: ``sb3-active collect`` and ``sb3-active datasets``.

``add_data_commands(subparsers)`` registers them on the main parser
(``sb3_active.experiments.cli``); ``python -m sb3_active.data.cli`` runs them alone.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from sb3_active.arguments import (
    CommandParser,
    add_no_progress,
    env_id,
    nonnegative_float,
    nonnegative_int,
    positive_int,
    snapshot,
)


def add_data_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``collect`` and ``datasets`` on ``subparsers``; each sets ``func``."""
    p = subparsers.add_parser(
        "collect",
        help="roll out a behaviour policy and write a local Minari dataset",
        description=(
            "Roll out a behaviour policy in a Gymnasium env and write a real local Minari dataset "
            "(loadable with minari.load_dataset, listed by `minari list local`). Episode e is reset with "
            "seed SEED+e. The metadata records the behaviour policy, its mean return, ref_min_score "
            "(a uniformly random policy's mean return, fixed seeds) and ref_max_score, so minari.get_normalized_score works."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("env", type=env_id, help="Gymnasium env id, e.g. Hopper-v5 or PointMaze_UMazeDense-v3")
    p.add_argument("--policy", default="random",
                   help="'random' or the path of an SB3 checkpoint .zip (SAC, TD3, TQC, ...)")
    p.add_argument("--steps", type=positive_int, required=True, help="number of transitions to record")
    p.add_argument("--dataset-id", required=True, help="Minari id to write, e.g. sb3active/hopper/medium-v0")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode's reset and of the policy")
    p.add_argument("--deterministic", action="store_true",
                   help="deterministic checkpoint actions (default: stochastic, like Minari's own scripts)")
    p.add_argument("--action-noise", type=nonnegative_float, default=0.0,
                   help="std of Gaussian action noise, as a fraction of half the action range")
    p.add_argument("--eval-env", type=env_id, default=None, help="env id recorded as the dataset's evaluation env")
    p.add_argument("--max-episode-steps", type=positive_int, default=None, help="override the env's time limit")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset with the same id")
    p.add_argument("--if-missing", action="store_true",
                   help="do nothing (exit 0) if the dataset already exists: makes recipes resumable")
    p.add_argument("--ref-episodes", type=positive_int, default=10,
                   help="episodes averaged for ref_min_score (random policy) and for ref_max_score (--expert-policy)")
    ref = p.add_mutually_exclusive_group()
    ref.add_argument("--ref-max-score", type=float, default=None,
                     help="Minari's ref_max_score (normalized score 1, e.g. D4RL's expert return); default: the "
                     "behaviour policy's mean return in the data, or --expert-policy's")
    ref.add_argument("--expert-policy", default=None, metavar="CKPT",
                     help="SB3 checkpoint whose mean return over --ref-episodes episodes Minari measures as "
                     "ref_max_score (deterministic actions)")
    p.add_argument("--author", default=None, help="dataset author for Minari's metadata (default: sb3-active)")
    p.add_argument("--author-email", default=None, help="author e-mail for Minari's metadata")
    p.add_argument("--code-permalink", default=None, help="link to the code that made the dataset")
    add_no_progress(p)
    p.set_defaults(func=_collect)

    b = subparsers.add_parser(
        "train-behavior",
        help="train SAC behaviour policies (snapshots at given steps) to collect datasets from",
        description=(
            "Train SB3 SAC with default hyperparameters on ENV and save OUT/<level>.zip when training reaches "
            "each --snapshot LEVEL=STEPS, plus OUT/log.jsonl with their evaluation returns. The result is a "
            "behaviour folder for `collect --policy OUT/<level>.zip` and benchmarks/make_datasets.sh."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    b.add_argument("env", type=env_id, help="Gymnasium env id")
    b.add_argument("--out", required=True, help="folder for the checkpoints and log.jsonl")
    b.add_argument("--snapshot", action="append", required=True, metavar="LEVEL=STEPS", type=snapshot,
                   help="a level name and the SAC training steps to save it at (repeatable)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--eval-episodes", type=positive_int, default=10)
    b.add_argument("--learning-starts", type=nonnegative_int, default=None, help="override SAC's learning_starts")
    add_no_progress(b)
    b.set_defaults(func=_train_behavior)

    d = subparsers.add_parser(
        "datasets",
        help="list local Minari datasets with steps, episodes, mean return and reference scores",
        description="List the datasets in the local Minari root ($MINARI_DATASETS_PATH or ~/.minari/datasets).",
    )
    d.add_argument("--prefix", default=None, help="only ids starting with this prefix")
    d.set_defaults(func=_datasets)


def _collect(args: argparse.Namespace) -> int:
    from sb3_active.data import collect, dataset_exists, load_dataset

    if args.if_missing and not args.overwrite and dataset_exists(args.dataset_id):
        print(f"{args.dataset_id} exists already: skipped")
        return 0
    dataset_id = collect(
        args.env,
        policy=args.policy,
        n_steps=args.steps,
        dataset_id=args.dataset_id,
        seed=args.seed,
        deterministic=args.deterministic,
        action_noise=args.action_noise,
        overwrite=args.overwrite,
        progress_bar=not args.no_progress,
        eval_env_id=args.eval_env,
        max_episode_steps=args.max_episode_steps,
        ref_episodes=args.ref_episodes,
        ref_max_score=args.ref_max_score,
        expert_policy=args.expert_policy,
        author=args.author,
        author_email=args.author_email,
        code_permalink=args.code_permalink,
    )
    data = load_dataset(dataset_id)
    meta = data.metadata
    print(
        f"wrote {dataset_id}: {data.n_transitions} transitions, {data.n_episodes} episodes, "
        f"behaviour mean return {meta['behavior_mean_return']:.1f}, "
        f"random-policy return (ref_min_score) {meta['ref_min_score']:.1f}, "
        f"ref_max_score {_fmt(meta.get('ref_max_score'))} ({meta['ref_max_score_source']})"
    )
    return 0


def _train_behavior(args: argparse.Namespace) -> int:
    from sb3_active.data.behavior import train_behavior_policy

    snapshots = dict(args.snapshot)  # (level, steps) pairs, checked by the parser
    kwargs = {} if args.learning_starts is None else {"learning_starts": args.learning_starts}
    saved = train_behavior_policy(args.env, args.out, snapshots, seed=args.seed, eval_episodes=args.eval_episodes,
                                  progress_bar=not args.no_progress, **kwargs)
    for level, path in saved.items():
        print(f"{level}: {path}")
    return 0


def _fmt(value: Any, digits: int = 1) -> str:
    return "-" if value is None else f"{float(value):.{digits}f}"


def _datasets(args: argparse.Namespace) -> int:
    import minari
    from minari.storage.datasets_root_dir import get_dataset_path
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Local Minari datasets in {get_dataset_path()}")
    for column in ("id", "env", "steps", "episodes", "mean return", "ref min", "ref max", "behaviour policy"):
        table.add_column(column, justify="right" if column in ("steps", "episodes") else "left")
    found = minari.list_local_datasets(prefix=args.prefix)
    for dataset_id, meta in found.items():
        env_spec = meta.get("env_spec")
        env_id = getattr(env_spec, "id", None) or (str(env_spec).split('"id": "')[-1].split('"')[0] if env_spec else "-")
        table.add_row(
            dataset_id,
            env_id,
            str(meta.get("total_steps", "-")),
            str(meta.get("total_episodes", "-")),
            _fmt(meta.get("behavior_mean_return")),
            _fmt(meta.get("ref_min_score")),
            _fmt(meta.get("ref_max_score")),
            str(meta.get("behavior_policy", meta.get("algorithm_name", "-"))),
        )
    Console(width=200).print(table)
    if not found:
        print("no local datasets: create one with `sb3-active collect ENV --steps N --dataset-id ID`")
    return 0


def run_data_command(args: argparse.Namespace) -> int:
    """Run a parsed data command, turning user errors into one line on stderr and exit code 2."""
    from sb3_active.data.errors import DatasetError

    try:
        return int(args.func(args) or 0)
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    parser = CommandParser(prog="sb3-active", description="sb3-active data commands")
    add_data_commands(parser.add_subparsers(dest="command", required=True))
    return run_data_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
