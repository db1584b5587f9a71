"""The run-directory layout of ``sb3-active run``: where each stage writes, and how it is read back.

One experiment seed ``s`` lives in its own run directory ``<root>/<name>/seed_<s>/``::

    experiment.json          the resolved config and its fingerprints (a run dir made by
                             another config is refused)
    candidates/<name>/       model.zip (pretrained π⁰) + candidate.json (spec, seed, time)
    online_settings.json     budget, step counts, rule... the online stage was started with
    online/                  ActiveO2O's run dir (``sb3_active.online.rundir``): state.json is its
                             commit point (history, best policy, ledger), best/ the best policy
    tb/                      TensorBoard logs (pretraining and online, one folder per lineage)
    bank/                    curve-bank recording: one JSON per lineage (resumable), bank.json
    report.md, *.png         the report (``sb3-active report``)

The experiment stages (``sb3_active.experiments.experiment``) write it and the report
(``sb3_active.experiments.report``) reads it, both through :class:`RunPaths`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_active.errors import ExperimentError
from sb3_active.storage import atomic_write_json, json_schema_problem, read_json_file

if TYPE_CHECKING:
    from sb3_active.experiments.config import ExperimentConfig

__all__ = [
    "UNSMOOTHED_URL",
    "RunPaths",
    "read_candidate",
    "read_experiment",
    "read_online_settings",
    "read_online_state",
    "read_run_json",
    "run_paths",
    "write_json",
]

#: the TensorBoard address that opens the custom-scalars tab without smoothing, so a late jump of a lineage's
#: value stays on the chart (TensorBoard scales charts to the smoothed points; ``callbacks/tensorboard.py``)
UNSMOOTHED_URL = "http://localhost:6006/#custom_scalars&_smoothingWeight=0"


@dataclass(frozen=True)
class RunPaths:
    """Where one experiment seed keeps its files."""

    root: Path

    @property
    def experiment_file(self) -> Path:
        return self.root / "experiment.json"

    @property
    def candidates(self) -> Path:
        return self.root / "candidates"

    def candidate_dir(self, name: str) -> Path:
        return self.candidates / name

    def model_path(self, name: str) -> Path:
        return self.candidate_dir(name) / "model.zip"

    def candidate_file(self, name: str) -> Path:
        return self.candidate_dir(name) / "candidate.json"

    @property
    def online_settings(self) -> Path:
        return self.root / "online_settings.json"

    @property
    def online(self) -> Path:
        return self.root / "online"

    @property
    def online_state(self) -> Path:
        """The online stage's ``state.json``, as ``ActiveSelectionManager`` commits it."""
        return self.online / "state.json"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def bank(self) -> Path:
        return self.root / "bank"

    @property
    def bank_file(self) -> Path:
        return self.bank / "bank.json"

    @property
    def report(self) -> Path:
        return self.root / "report.md"


def run_paths(config: ExperimentConfig, seed: int, root: str | os.PathLike[str] = "runs") -> RunPaths:
    """The run directory of experiment seed ``seed``: ``<root>/<config.name>/seed_<seed>``."""
    return RunPaths(Path(root) / config.name / f"seed_{int(seed)}")


def write_json(path: Path, obj: Any) -> Path:
    """A run-dir JSON file, written atomically (``sb3_active.storage.atomic_write_json``)."""
    return atomic_write_json(path, obj, indent=2, allow_nan=True, default=str)


def read_run_json(
    path: Path, what: str, fix: str, keys: tuple[str, ...] = (), numbers: tuple[str, ...] = ()
) -> Any:
    """A JSON file of a run directory, or one :class:`ExperimentError` naming it and the fix
    (``sb3_active.storage.read_json_file``: missing, garbled, truncated, or without ``keys``)."""
    return read_json_file(path, what, fix, error=ExperimentError, keys=keys, numbers=numbers)


def _refuse(path: Path, what: str, problem: str, fix: str) -> ExperimentError:
    return ExperimentError(f"'{path}' ({what}) {problem}. Fix: {fix}")


def read_experiment(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``experiment.json`` of a run directory (checked for the keys its readers index).

    :raises ExperimentError: ``run_dir`` is not a run directory, or its ``experiment.json`` is unreadable
    """
    path = RunPaths(Path(run_dir)).experiment_file
    if not path.is_file():
        raise ExperimentError(
            f"{run_dir} is not an sb3-active run directory (no experiment.json). "
            "Fix: pass the seed folder written by `sb3-active run`, e.g. runs/<name>/seed_0."
        )
    what = "the run directory's experiment record"
    fix = (
        "restore it from a backup, or delete it and run `sb3-active run CONFIG` on this run directory again "
        "with the config that made it (it is rewritten; the pretrained candidates are checked one by one)."
    )
    record = read_run_json(path, what, fix, keys=("experiment", "seed", "config", "config_file"))
    config = record["config"]
    problem = json_schema_problem(
        config, ("candidates", "budget", "env_id", "dataset", "rule", "rule_kwargs", "train_steps", "eval_steps")
    )
    if problem is None and json_schema_problem(config["dataset"], ("id",)) is not None:
        problem = "has no dataset id"
    if problem is None and not (
        isinstance(config["candidates"], list)
        and all(json_schema_problem(c, ("name", "algo")) is None for c in config["candidates"])
    ):
        problem = "has no list of candidates with a name and an algo each"
    if problem is not None:
        raise _refuse(path, what, f"key 'config' {problem}", fix)
    return record


def read_candidate(paths: RunPaths, name: str) -> dict[str, Any]:
    """The ``candidate.json`` of pretrained candidate ``name``: ``{"spec", "summary"}`` (checked)."""
    fix = (
        f"delete {paths.candidate_dir(name)} and run `sb3-active pretrain CONFIG` (or `run`) again to pretrain "
        "that candidate again, or restore the file from a backup."
    )
    path = paths.candidate_file(name)
    record = read_run_json(path, f"record of candidate '{name}'", fix, keys=("spec", "summary"))
    if not isinstance(record["summary"], dict):
        raise _refuse(path, f"record of candidate '{name}'", "has a 'summary' that is not an object", fix)
    return record


def read_online_settings(paths: RunPaths) -> dict[str, Any]:
    """The settings the online stage was started with (``online_settings.json``)."""
    fix = (
        f"restore it from a backup, or delete {paths.online} to select again with the settings of the config "
        "(the pretrained candidates are kept)."
    )
    record = read_run_json(paths.online_settings, "the settings the online stage was started with", fix)
    if not isinstance(record, dict):
        raise _refuse(paths.online_settings, "the settings the online stage was started with", "is not an object",
                      fix)
    return record


def read_online_state(paths: RunPaths) -> dict[str, Any] | None:
    """The online stage's committed ``state.json`` (``None`` before the stage has started), checked for the
    keys the report indexes; its history records are checked by ``report.history_records``."""
    if not paths.online_state.is_file():
        return None
    fix = (
        "restore it from a backup (it is the online stage's commit point and cannot be rebuilt), or delete "
        f"{paths.online} to run the online stage again (its budget is then spent again)."
    )
    state = read_run_json(
        paths.online_state, "the online stage's commit point", fix, keys=("history", "best", "selection")
    )
    problem = None
    if not isinstance(state["history"], list):
        problem = "has a 'history' that is not a list"
    elif json_schema_problem(state["selection"], numbers=("n_iterations",)) is not None:
        problem = "has no numeric 'selection.n_iterations'"
    elif state["best"] is not None and json_schema_problem(state["best"], ("file",), ("value",)) is not None:
        problem = f"has a 'best' record without a file name or a numeric value: {str(state['best'])[:120]!r}"
    if problem is not None:
        raise _refuse(paths.online_state, "the online stage's commit point", problem, fix)
    return state
