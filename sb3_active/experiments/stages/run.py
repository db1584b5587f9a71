"""The whole experiment, ``sb3-active run``: dataset -> pretraining -> online selection -> report, for every
experiment seed, each seed folder locked for the run."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

from sb3_active.errors import ConfigError
from sb3_active.experiments.build import validate_candidates
from sb3_active.experiments.config import ExperimentConfig
from sb3_active.experiments.layout import UNSMOOTHED_URL, RunPaths, lock_seed_dir, prepare_run_dir, run_paths
from sb3_active.experiments.stages.dataset import ensure_dataset
from sb3_active.experiments.stages.online import select
from sb3_active.experiments.stages.pretrain import pretrain_candidates
from sb3_active.experiments.stages.progress import say

__all__ = ["run_experiment"]


def run_experiment(
    config: ExperimentConfig,
    root: str | os.PathLike[str] = "runs",
    seeds: list[int] | None = None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    behavior_policy: str | None = None,
    stages: tuple[str, ...] = ("pretrain", "select", "report"),
    progress_bar: bool = True,
) -> list[RunPaths]:
    """Dataset -> pretraining -> online selection -> report, for every experiment seed.

    :param stages: which of ``"pretrain"``, ``"select"``, ``"report"`` to run
    :return: the run directories
    """
    seeds = list(config.seeds) if seeds is None else seeds
    unknown = [s for s in seeds if s not in config.seeds]
    if unknown:
        raise ConfigError(
            f"{config.path}: --seed {unknown[0]} is not in key '{config.name}.seeds'. "
            f"Allowed: {', '.join(map(str, config.seeds))}"
        )
    out: list[RunPaths] = [run_paths(config, seed, root) for seed in seeds]
    # folders the locks below create: removed again if the run stops before writing anything in them
    fresh = [p for p in (Path(root), Path(root) / config.name, *(paths.root for paths in out)) if not p.exists()]
    started = False
    try:
        with contextlib.ExitStack() as locks:
            # every seed folder's lock first: a second `run` fails at once, before any dataset is collected
            for paths in out:
                locks.enter_context(lock_seed_dir(paths, "sb3-active run"))
            data = ensure_dataset(
                config, behavior_policy=behavior_policy, behavior_dir=Path(root) / config.name,
                progress_bar=progress_bar,
            )
            if "pretrain" in stages:  # every candidate's values, before any candidate is trained
                validate_candidates(config, data)
            started = True
            for seed, paths in zip(seeds, out):
                _run_seed_stages(config, seed, paths, data, stages, backend, workers, address, progress_bar)
    finally:
        if not started:
            _remove_unused(fresh)
    if "report" in stages and len(seeds) > 1:
        from sb3_active.experiments.report import write_experiment_summary

        summary = write_experiment_summary(Path(root) / config.name)
        if summary is not None:
            print(f"Summary over seeds: {summary}")
    return out


def _remove_unused(folders: list[Path]) -> None:
    """Remove ``folders`` (made by this run's locks) again where they hold nothing but a released lock file."""
    from sb3_active.locking import LOCK_FILE

    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        lock = folder / LOCK_FILE
        try:
            if {p.name for p in folder.iterdir()} <= {LOCK_FILE}:
                if lock.exists() and lock.read_bytes():  # a holder's record: another process uses it
                    continue
                lock.unlink(missing_ok=True)
            folder.rmdir()
        except OSError:  # not empty (another process, a dataset's behaviour policy): kept
            continue


def _run_seed_stages(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    data: Any,
    stages: tuple[str, ...],
    backend: str,
    workers: int | None,
    address: str | None,
    progress_bar: bool,
) -> None:
    """The stages of ``run_experiment`` for one seed folder (its lock held by the caller)."""
    from sb3_active.experiments.report import write_report

    prepare_run_dir(config, paths, seed, data)
    say(f"== {config.name}, seed {seed}: {paths.root}")
    if "pretrain" in stages:
        pretrain_candidates(config, seed, paths, backend, workers, address, progress_bar, data=data)
    if "select" in stages:
        selector = select(config, seed, paths, data, progress_bar=progress_bar)
        best = selector.best
        selector.close()  # releases online/'s lock
        if best:
            say(
                f"Best policy: {best.get('name')} after {best.get('iteration')} fine-tuning iterations, "
                f"value estimate {best.get('value'):.3f}"
            )
    if "report" in stages:
        report = write_report(paths.root)
        tb = paths.tensorboard
        print(f"Report:       {report}")
        print(f"TensorBoard:  tensorboard --logdir {tb}, then open {UNSMOOTHED_URL}")
        best_path = _best_policy_path(paths)
        if best_path is not None:
            print(f"Chosen policy: {best_path}")


def _best_policy_path(paths: RunPaths) -> str | None:
    """Path of the chosen (best) policy saved by the online stage, if any."""
    from sb3_active.experiments.report import load_run

    run = load_run(paths.root)
    return run.best_path
