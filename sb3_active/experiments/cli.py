"""The ``sb3-active`` command line.

::

    sb3-active run zoo_configs/demo.yml                 # dataset -> pretrain -> select -> report
    sb3-active pretrain CONFIG   /   sb3-active select CONFIG   /   sb3-active report RUN_DIR
    sb3-active bank CONFIG       /   sb3-active replay BANK --rules active fta fts best random
    sb3-active collect ENV ...   /   sb3-active datasets           # the data commands
    sb3-active configs --out DIR                                    # write out the example configs

Every command prints one clear error (no traceback) for a mistake a user can make.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from sb3_active.arguments import CommandParser, add_no_progress, directory, nonnegative_int, positive_int

__all__ = ["build_parser", "main"]

#: commands that run torch in this process (``--torch-threads`` applies to them)
_TORCH_COMMANDS = ("run", "pretrain", "select", "bank", "collect", "train-behavior")
_TORCH_THREADS_HELP = (
    "torch CPU threads of this process (default 1: small RL networks run fastest on one thread, and many "
    "times slower when threads compete for shared cores); every parallel job uses 1. Accepted before or "
    "after the command"
)

_EPILOG = (
    "Config format: rl-baselines3-zoo-style YAML (a zoo hyperparams entry pastes as a candidate); "
    "`sb3-active configs --out DIR` writes the annotated demo.yml and the paper's grids (zoo_configs/ in a clone)."
)


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="experiment YAML file (rl-zoo style: top-level key = experiment name)")
    p.add_argument("-n", "--name", default=None, help="experiment to run when the file holds several")
    p.add_argument(
        "--run-dir",
        type=directory,
        default="runs",
        help="root of the run directories; seed s of experiment NAME goes to RUN_DIR/NAME/seed_s (default: runs)",
    )
    p.add_argument(
        "--seed",
        type=int,
        action="append",
        default=None,
        help="run only this experiment seed (repeatable; default: every seed of the config)",
    )
    add_no_progress(p, help="hide the progress bars")


def _add_parallel_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="where independent jobs (one per candidate) run: local worker processes (default) or a Ray cluster",
    )
    p.add_argument(
        "--workers",
        type=nonnegative_int,
        default=None,
        help="parallel jobs (local: worker processes, 0 = in this process; ray: CPUs of a local instance); "
        "default: one per CPU core",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="Ray cluster to connect to (e.g. 'auto' or 'ray://head:10001'); default: start a local instance",
    )


def _parallel_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The parallel flags (``_add_parallel_args``) as the experiment functions' ``backend``/``workers``/``address``."""
    return {"backend": args.backend, "workers": args.workers, "address": args.ray_address}


def _add_dataset_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--behavior-policy",
        default=None,
        metavar="PATH",
        help="SB3 checkpoint (.zip) to collect the dataset with when it is missing "
        "(overrides the config's dataset.collect.policy)",
    )


def _add_experiment_args(p: argparse.ArgumentParser) -> None:
    """The arguments of the commands that may pretrain (run, pretrain, bank): config, parallel and dataset."""
    _add_config_args(p)
    _add_parallel_args(p)
    _add_dataset_args(p)


def build_parser() -> argparse.ArgumentParser:
    """The ``sb3-active`` argument parser with every subcommand."""
    parser = CommandParser(
        prog="sb3-active",
        description=(
            "Offline-to-online RL with active policy selection for stable-baselines3: pretrain K candidate "
            "policies on a Minari dataset, then spend a budget of online transitions fine-tuning the "
            "candidates a selection rule picks, and return the best policy found."
        ),
        epilog=_EPILOG,
    )
    from sb3_active import __version__

    parser.add_argument("--version", action="version", version=f"sb3-active {__version__}")
    parser.add_argument("--torch-threads", type=positive_int, default=1, metavar="N", help=_TORCH_THREADS_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "run",
        help="the whole experiment: dataset, pretraining, online selection, report",
        description=(
            "Make or load the dataset (collecting it with the config's recipe when missing), pretrain every "
            "candidate (skipping those already pretrained in the run directory), run the online stage with "
            "ActiveO2O (resuming it if it was interrupted; nothing is trained again once the budget is "
            "spent), and write the report. Prints where the report, the TensorBoard logs and the chosen "
            "policy are."
        ),
        epilog=_EPILOG,
    )
    _add_experiment_args(p)
    p.set_defaults(func=_run, stages=("pretrain", "select", "report"))

    p = sub.add_parser(
        "pretrain",
        help="make/load the dataset and pretrain every candidate (offline stage only)",
        description=(
            "Offline stage only: make or load the dataset and pretrain every candidate not yet pretrained "
            "in the run directory, one parallel job per candidate."
        ),
        epilog=_EPILOG,
    )
    _add_experiment_args(p)
    p.set_defaults(func=_run, stages=("pretrain",))

    p = sub.add_parser(
        "select",
        help="online stage on already-pretrained candidates, then the report",
        description=(
            "Online stage only: load the candidates pretrained by `sb3-active pretrain` in the run "
            "directory and run (or resume) ActiveO2O with the config's rule and budget, then write the report."
        ),
        epilog=_EPILOG,
    )
    _add_config_args(p)
    p.set_defaults(func=_run, stages=("select", "report"), backend="local", workers=None, ray_address=None,
                   behavior_policy=None)

    p = sub.add_parser(
        "report",
        help="write report.md and PNG plots of a run directory and print its summary table",
        description=(
            "Read a run directory (RUN_DIR/NAME/seed_s, or RUN_DIR/NAME to report every seed plus a "
            "summary.md over the seeds) and write report.md with the plots lineage_values.png (value vs "
            "transitions spent, switch points), budget_per_candidate.png and best_value.png; print the "
            "candidate table."
        ),
    )
    p.add_argument("run_dir", help="a seed folder written by `sb3-active run`, or the experiment folder above it")
    p.set_defaults(func=_report)

    p = sub.add_parser(
        "bank",
        help="record a curve bank: fine-tune every candidate alone for the whole budget (resumable, parallel)",
        description=(
            "Pretrain the candidates if needed, then fine-tune each one alone for N = budget // (train_steps + "
            "eval_steps) iterations, recording its value after every iteration: one parallel job per "
            "candidate, each saved as soon as it finishes (re-running resumes; a candidate whose lineage is "
            "recorded is not pretrained). The bank is written to RUN_DIR/NAME/seed_s/bank/bank.json; replay "
            "rules on it with `sb3-active replay`."
        ),
        epilog=_EPILOG,
    )
    _add_experiment_args(p)
    p.add_argument("--n-iterations", type=positive_int, default=None, help="iterations per lineage (default: the budget's N)")
    p.add_argument(
        "--true-eval-episodes",
        type=positive_int,
        default=None,
        metavar="E",
        help="also record a more accurate value of every policy over E episodes (the bank's true values, used "
        "for scoring; for stochastic starts, fixed_reset_seed: null)",
    )
    p.add_argument(
        "--allow-other-datasets",
        action="store_true",
        help="keep lineage records made on another dataset than the run dir's (records copied in from another "
        "machine's run dir, whose collection gave other numbers); the bank says so in its metadata "
        "(mixed_datasets). Without it such records are recorded again",
    )
    p.add_argument(
        "--pipeline",
        action="store_true",
        help="one job per candidate pretrains it (where needed) and then records its lineage, instead of "
        "pretraining every candidate first: a bank stopped midway keeps whole lineages and loses only the jobs "
        "in flight (same results)",
    )
    p.add_argument(
        "--engine",
        choices=["sequential", "stacked"],
        default="sequential",
        help="sequential (default): each lineage fine-tuned alone, as a live run does (live == replay bit for bit); "
        "stacked: the candidates that differ only in their learning rates fine-tuned in lockstep by one job, their "
        "gradient steps stacked into batched matrix products (values equal to the sequential engine's to rounding, "
        "not bit for bit; each record and the bank say which engine made them)",
    )
    p.add_argument(
        "--lineages",
        type=int,
        nargs="+",
        default=None,
        metavar="I",
        help="record only these lineages: candidate indices 0..K-1 in the config's order, the <i> of "
        "bank/lineage_<i>.json (e.g. to share a bank between machines); bank.json is written once every lineage is "
        "recorded",
    )
    p.set_defaults(func=_bank)

    p = sub.add_parser(
        "replay",
        help="replay selection rules on a recorded curve bank and report their normalized scores",
        description=(
            "Replay each rule exactly on a curve bank (no training: the lineages are independent) and write "
            "bank_report.md, bank_scores.png, bank_curves.png and replay.json next to the bank (or in --out)."
        ),
    )
    p.add_argument("bank", help="bank.json written by `sb3-active bank`")
    from sb3_active.selection.rules import RULES

    p.add_argument(
        "--rules",
        nargs="+",
        default=list(RULES),
        choices=list(RULES),
        metavar="RULE",
        help=f"rules to replay (default: all of them: {' '.join(RULES)})",
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="replay seeds of the rules' RNG (default: 0 1 2 3 4)")
    p.add_argument("--out", type=directory, default=None, help="output folder (default: the bank's folder)")
    p.set_defaults(func=_replay)

    from sb3_active.data.cli import add_data_commands

    p = sub.add_parser(
        "configs",
        help="list the example configs shipped with sb3-active, or write them to a folder",
        description=(
            "The example experiment configs that ship with the package: demo.yml (annotated; what `make demo` "
            "runs) and the paper's grid on each mini-suite dataset (zoo_configs/ in a clone). Without --out, "
            "list them with their installed paths; with --out DIR, copy them into DIR (existing files are kept "
            "unless --overwrite)."
        ),
    )
    p.add_argument(
        "--out", type=directory, default=None, metavar="DIR", help="folder to write the configs to (created if missing)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace files of the same name in DIR")
    p.set_defaults(func=_configs)

    add_data_commands(sub)
    for name in _TORCH_COMMANDS:  # `sb3-active run --torch-threads 2 CONFIG` as well as before the command
        sub.choices[name].add_argument(
            "--torch-threads", type=positive_int, default=argparse.SUPPRESS, metavar="N", help=_TORCH_THREADS_HELP
        )
    return parser


# ---------------------------------------------------------------------------- commands
def _load(args: argparse.Namespace):
    from sb3_active.experiments.config import load_config

    return load_config(args.config, args.name)


def _run(args: argparse.Namespace) -> int:
    from sb3_active.experiments.stages import run_experiment

    config = _load(args)
    run_experiment(
        config,
        root=args.run_dir,
        seeds=args.seed,
        behavior_policy=args.behavior_policy,
        stages=args.stages,
        progress_bar=not args.no_progress,
        **_parallel_kwargs(args),
    )
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sb3_active.errors import ExperimentError
    from sb3_active.experiments.report import write_report

    root = Path(args.run_dir)
    if (root / "experiment.json").is_file():
        dirs = [root]
    else:
        dirs = sorted(p for p in root.glob("seed_*") if (p / "experiment.json").is_file())
        if not dirs:
            raise ExperimentError(
                f"{root} is not an sb3-active run directory (no experiment.json, no seed_* folders). "
                "Fix: pass RUN_DIR/NAME/seed_s as written by `sb3-active run`."
            )
    from sb3_active.experiments.layout import UNSMOOTHED_URL

    for d in dirs:
        path = write_report(d)
        print(f"Report:       {path}")
        print(f"TensorBoard:  tensorboard --logdir {d / 'tb'}, then open {UNSMOOTHED_URL}")
    if len(dirs) > 1:
        from sb3_active.experiments.report import write_experiment_summary

        summary = write_experiment_summary(root)
        if summary is not None:
            print(f"Summary over seeds: {summary}")
    return 0


def _bank(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sb3_active.experiments.build import validate_candidates
    from sb3_active.experiments.layout import lock_seed_dir, prepare_run_dir, run_paths
    from sb3_active.experiments.stages import ensure_dataset, online_plan, pretrain_candidates, record_bank
    from sb3_active.experiments.stages.bank import recorded_lineages
    from sb3_active.online.fingerprints import dataset_fingerprint

    config = _load(args)
    if args.lineages is not None:
        from sb3_active.errors import ConfigError

        bad = sorted({i for i in args.lineages if not 0 <= i < len(config.candidates)})
        if bad:
            raise ConfigError(f"--lineages {' '.join(map(str, bad))}: no such lineage; the experiment has "
                              f"{len(config.candidates)} candidates. Fix: give indices 0..{len(config.candidates) - 1}.")
    seeds = args.seed or list(config.seeds)
    # one process per seed folder, locked before the dataset is collected (the kernel drops a lock on exit)
    locks = {seed: lock_seed_dir(run_paths(config, seed, args.run_dir), "sb3-active bank") for seed in seeds}
    # a trained behaviour policy goes where `run` puts it: RUN_DIR/NAME/behavior_policy.zip
    data = ensure_dataset(config, behavior_policy=args.behavior_policy, behavior_dir=Path(args.run_dir) / config.name,
                          progress_bar=not args.no_progress)
    validate_candidates(config, data)  # every candidate's values, before any candidate is trained
    for seed in seeds:
        paths = run_paths(config, seed, args.run_dir)
        lock = locks[seed]
        prepare_run_dir(config, paths, seed, data)
        if not args.pipeline:  # with --pipeline, each lineage's job pretrains its candidate itself
            n = args.n_iterations or online_plan(config, data).n_iterations
            done = recorded_lineages(config, seed, paths, n, args.true_eval_episodes,
                                     dataset_fingerprint(data)["sha256"], args.allow_other_datasets, report=False)
            wanted = set(range(len(config.candidates))) if args.lineages is None else set(args.lineages)
            pretrain_candidates(
                config, seed, paths, progress_bar=not args.no_progress, data=data,
                skip=[c.name for i, c in enumerate(config.candidates) if i in done or i not in wanted],
                **_parallel_kwargs(args)
            )
        bank = record_bank(
            config,
            seed,
            paths,
            data,
            n_iterations=args.n_iterations,
            true_eval_episodes=args.true_eval_episodes,
            progress_bar=not args.no_progress,
            allow_other_datasets=args.allow_other_datasets,
            pipeline=args.pipeline,
            engine=args.engine,
            lineages=args.lineages,
            **_parallel_kwargs(args),
        )
        lock.release()
        if bank is None:
            print(f"Curve bank:   not complete yet in {paths.bank} (run without --lineages to record the rest)")
            continue
        print(f"Curve bank:   {bank}")
        print(f"Replay it:    sb3-active replay {bank}")
    return 0


def _configs(args: argparse.Namespace) -> int:
    import shutil
    from pathlib import Path

    from sb3_active.configs import config_files

    files = config_files()
    if args.out is None:
        for name, path in files.items():
            print(f"{name:40s} {path}")
        print("Write them out: sb3-active configs --out DIR; run one: sb3-active run DIR/demo.yml")
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, path in files.items():
        target = out / name
        if target.exists() and not args.overwrite:
            print(f"kept     {target} (exists; --overwrite to replace it)")
            continue
        shutil.copyfile(path, target)
        print(f"wrote    {target}")
    print(f"Run the demo: sb3-active run {out / 'demo.yml'}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from sb3_active.experiments.report import write_bank_report

    if not os.path.isfile(args.bank):
        raise FileNotFoundError(f"no curve bank at {args.bank}. Fix: record one with `sb3-active bank CONFIG`.")
    path = write_bank_report(args.bank, args.rules, args.seeds, args.out)
    print(f"Report:       {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    if getattr(args, "ray_address", None) is not None and args.backend != "ray":
        CommandParser(prog=f"{parser.prog} {args.command}").error(
            f"argument --ray-address: only used with --backend ray, got --backend {args.backend}; "
            "add --backend ray, or drop --ray-address"
        )
    if args.command in _TORCH_COMMANDS:
        from sb3_active.threads import set_torch_threads

        set_torch_threads(args.torch_threads)
    from sb3_active.errors import SB3ActiveError

    try:
        return int(args.func(args) or 0)
    except (SB3ActiveError, FileNotFoundError) as exc:  # a JobError carries the worker's own traceback
        print(f"sb3-active {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sb3-active: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
