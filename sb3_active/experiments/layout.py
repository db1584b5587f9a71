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

The experiment stages (``sb3_active.experiments.stages``) write it and the report
(``sb3_active.experiments.report``) reads it, both through :class:`RunPaths`. The run directory's
identity is kept here too: ``experiment.json`` (:func:`prepare_run_dir`) and the seed folder's lock.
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
    "ONLINE_KEYS",
    "PRETRAIN_KEYS",
    "UNSMOOTHED_URL",
    "RunPaths",
    "lock_seed_dir",
    "prepare_run_dir",
    "read_candidate",
    "read_experiment",
    "read_online_settings",
    "read_online_state",
    "read_run_json",
    "relative_to_file",
    "run_paths",
    "write_json",
]

#: the TensorBoard address that opens the custom-scalars tab without smoothing, so a late jump of a lineage's
#: value stays on the chart (TensorBoard scales charts to the smoothed points; ``callbacks/tensorboard.py``)
UNSMOOTHED_URL = "http://localhost:6006/#custom_scalars&_smoothingWeight=0"

#: config keys that decide what pretraining produces (a run dir with other values is refused)
PRETRAIN_KEYS = ("env_id", "dataset", "env_wrappers", "candidates", "device")
#: config keys that decide the online stage (a finished stage with other values is refused)
ONLINE_KEYS = (
    "budget", "train_steps", "eval_steps", "eval_episodes", "rule", "rule_kwargs", "fixed_reset_seed", "pseudo_value",
    "evaluate_pretrained",
)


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


def relative_to_file(path: str | os.PathLike[str] | None, holder: Path) -> str | None:
    """``path`` as a file of a run dir records it: relative to the folder of ``holder`` (the file that records
    it), POSIX style, so that a run dir names no absolute path of the machine it was made on."""
    if path is None:
        return None
    return Path(os.path.relpath(os.path.abspath(path), os.path.abspath(holder.parent))).as_posix()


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


# ---------------------------------------------------------------------------- run-dir identity
def lock_seed_dir(paths: RunPaths, what: str = "sb3-active") -> Any:
    """Take the seed folder's exclusive lock (``sb3_active.locking``): one process per run directory.

    Held while a command works on the folder (``with lock_seed_dir(paths): ...``); a second process fails at
    once naming the holder's PID. The online stage's ``online/`` folder has its own lock (``ActiveO2O``'s).

    :raises RunDirLockedError: another live process holds it
    """
    from sb3_active.locking import lock_run_dir

    return lock_run_dir(paths.root, what)


def pretrain_view(spec: Any) -> Any:
    """What of a candidate's spec decides its pretraining: all but its zoo ``callbacks`` (they run online only)."""
    if not isinstance(spec, dict):
        return spec
    return {k: v for k, v in spec.items() if k != "callbacks"}


def _started_candidates(config: ExperimentConfig, paths: RunPaths) -> list[str]:
    """Candidates of ``config`` with files in the run dir (pretrained, or pretraining when a run stopped)."""
    started = []
    for candidate in config.candidates:
        folder = paths.candidate_dir(candidate.name)
        if folder.is_dir() and any(p.name in ("model.zip", "candidate.json") for p in folder.iterdir()):
            started.append(candidate.name)
    return started


def prepare_run_dir(config: ExperimentConfig, paths: RunPaths, seed: int, data: Any = None) -> None:
    """Create the run directory, or check that an existing one was made by the same config.

    A config whose candidates changed is accepted as long as every changed candidate never started
    (no files in ``candidates/<name>/``: e.g. a typo fixed after the run was refused) and env, dataset
    and device are the same; with ``data``, the dataset's fingerprint (transitions, episodes, content
    hash) is recorded on the first call and must match on every later one.

    :raises ExperimentError: when the run dir holds candidates of another config, or another dataset
    """
    from sb3_active.online.fingerprints import dataset_fingerprint, fingerprint_differences
    from sb3_active.storage import read_json_file

    record = {
        "version": 1,
        "config_file": relative_to_file(config.path, paths.experiment_file),
        "experiment": config.name,
        "seed": int(seed),
        "pretrain_fingerprint": config.fingerprint(PRETRAIN_KEYS),
        "online_fingerprint": config.fingerprint(ONLINE_KEYS),
        "config": config.to_dict(),
        "dataset_fingerprint": None if data is None else dataset_fingerprint(data),
    }
    if paths.experiment_file.is_file():
        old = read_json_file(
            paths.experiment_file,
            "the run directory's experiment record",
            f"delete it to adopt the run dir for '{config.name}' again (its candidates are checked one by one).",
            error=ExperimentError,
        )
        if not isinstance(old, dict):
            old = {}
        if old.get("pretrain_fingerprint") != record["pretrain_fingerprint"]:
            before, now = old.get("config") or {}, record["config"]
            shared = [k for k in ("env_id", "dataset", "env_wrappers", "device") if before.get(k) != now.get(k)]
            old_specs = {c.get("name"): c for c in before.get("candidates") or [] if isinstance(c, dict)}
            started = _started_candidates(config, paths)
            changed = [
                c.name for c in config.candidates
                if c.name in started and pretrain_view(old_specs.get(c.name)) != pretrain_view(c.to_dict())
            ]
            online_started = (paths.online / "config.json").exists()
            if (shared and started) or changed or online_started:
                if shared and started:
                    what = f"key(s) {', '.join(shared)}"
                elif changed:
                    what = f"candidate(s) {', '.join(changed)}"
                else:
                    what = "its candidates (its online stage has started with the old ones)"
                raise ExperimentError(
                    f"Run directory {paths.root} was made by another config: {what} differ from '{config.name}' "
                    f"in {config.path}, and already pretrained there. Fix: restore them, use another --run-dir "
                    "or experiment name, or delete that directory."
                )
        saved_data = old.get("dataset_fingerprint")
        if data is not None and saved_data:
            diff = fingerprint_differences(saved_data, record["dataset_fingerprint"])
            if diff:
                raise ExperimentError(
                    f"Run directory {paths.root} was started on another dataset under the id '{config.dataset.id}' "
                    f"({diff}): its candidates and online stage would mix two datasets. Fix: restore that dataset, "
                    "or use another --run-dir (or delete that directory)."
                )
        if data is None:
            record["dataset_fingerprint"] = saved_data
    paths.root.mkdir(parents=True, exist_ok=True)
    write_json(paths.experiment_file, record)
