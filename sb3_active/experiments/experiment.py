"""The end-to-end experiment behind ``sb3-active run/pretrain/select/bank``: its stages.

Dataset (collected if missing) -> pretraining (parallel jobs) -> online selection (``ActiveO2O``)
-> report, for every experiment seed, each in its own run directory (the layout:
``sb3_active.experiments.layout``).

Steps are idempotent: a candidate already pretrained is skipped, an online stage that
has spent its budget does nothing, a recorded lineage is not recorded again.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_active.errors import ConfigError, ExperimentError
from sb3_active.experiments.layout import (
    UNSMOOTHED_URL,
    RunPaths,
    read_candidate,
    read_experiment,
    read_online_settings,
    run_paths,
    write_json,
)
from sb3_active.experiments.parallel import Job, run_jobs
from sb3_active.experiments.zoo import (
    CandidateSpec,
    ExperimentConfig,
    algorithm_registry,
    build_callbacks,
    build_model,
    device_problem,
    resolve_env_wrappers,
)

__all__ = [
    "ExperimentError",
    "RunPaths",
    "ensure_dataset",
    "load_pretrained",
    "online_iterations",
    "prepare_run_dir",
    "pretrain_candidate",
    "pretrain_candidates",
    "read_experiment",
    "record_bank",
    "run_experiment",
    "run_paths",
    "select",
]

#: config keys that decide what pretraining produces (a run dir with other values is refused)
PRETRAIN_KEYS = ("env_id", "dataset", "env_wrappers", "candidates", "device")
#: config keys that decide the online stage (a finished stage with other values is refused)
ONLINE_KEYS = (
    "budget", "train_steps", "eval_steps", "eval_episodes", "rule", "rule_kwargs", "fixed_reset_seed", "pseudo_value",
    "evaluate_pretrained",
)


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- run directory
def lock_seed_dir(paths: RunPaths, what: str = "sb3-active") -> Any:
    """Take the seed folder's exclusive lock (``sb3_active.locking``): one process per run directory.

    Held while a command works on the folder (``with lock_seed_dir(paths): ...``); a second process fails at
    once naming the holder's PID. The online stage's ``online/`` folder has its own lock (``ActiveO2O``'s).

    :raises RunDirLockedError: another live process holds it
    """
    from sb3_active.locking import lock_run_dir

    return lock_run_dir(paths.root, what)


def _pretrain_view(spec: Any) -> Any:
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
    from sb3_active.online.checks import dataset_fingerprint, fingerprint_differences
    from sb3_active.storage import read_json_file

    record = {
        "version": 1,
        "config_file": config.path,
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
                if c.name in started and _pretrain_view(old_specs.get(c.name)) != _pretrain_view(c.to_dict())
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


def validate_candidates(config: ExperimentConfig, data: Any) -> None:
    """Build every candidate's model once, cheaply, before anything is trained, and refuse bad values.

    Each candidate is built on the dataset's env on the CPU, takes one offline gradient step (a
    wrong batch size or learning rate fails there, not in a worker after the others trained), and
    passes the online stage's checks (``train_freq`` against ``train_steps``, offline data attached).
    A failure names the candidate and, when removing one hyperparameter makes it build, that key.

    :raises ConfigError: naming the config file, the candidate, the key and the cause
    """
    import warnings

    from sb3_active.errors import LineageError
    from sb3_active.offline import pretrain
    from sb3_active.online.checks import check_model
    from sb3_active.online.rng import isolated_rng

    problem = device_problem(config.device)  # load_config checked it; a config built in Python is checked here
    if problem is not None:
        raise ConfigError(
            f"{config.path}: key '{config.name}.device': {problem}. "
            "Allowed: auto, cpu, cuda, cuda:<n> of a device this machine has, mps"
        )
    env = data.make_env(eval=False)

    def attempt(candidate: CandidateSpec) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = build_model(candidate, env, seed=0, device="cpu")
            pretrain(model, data, 1, progress_bar=False)  # attaches the data the online checks look for
            check_model(model, candidate.name, config.train_steps, env)

    try:
        with isolated_rng():
            for candidate in config.candidates:
                try:
                    attempt(candidate)
                except Exception as exc:  # noqa: BLE001 - any failure here is a bad value of this candidate
                    if isinstance(exc, LineageError):  # the online stage's checks name the key already
                        raise ConfigError(
                            f"{config.path}: candidate '{candidate.name}': {exc} Nothing was trained."
                        ) from None
                    key = _culprit_key(candidate, attempt)
                    value = candidate.policy if key == "policy" else candidate.hyperparams.get(key)
                    where = f"key '{key}' = {value!r}" if key else f"hyperparameters {candidate.hyperparams}"
                    cause = (str(exc).strip().splitlines() or [""])[0]  # torch appends C++ frames on more lines
                    raise ConfigError(
                        f"{config.path}: experiment '{config.name}', candidate '{candidate.name}' ({candidate.algo}), "
                        f"{where}: the model cannot be built or trained ({type(exc).__name__}: {cause[:300]}). "
                        "Nothing was trained. Fix: correct that value."
                    ) from None
    finally:
        env.close()


def _culprit_key(candidate: CandidateSpec, attempt: Callable[[CandidateSpec], None]) -> str | None:
    """The one hyperparameter (or ``policy``) without which ``candidate`` builds, if there is one."""
    fields = candidate.to_dict()
    trials = [(k, {**fields, "hyperparams": {n: v for n, v in candidate.hyperparams.items() if n != k}})
              for k in candidate.hyperparams]
    if candidate.policy != "MlpPolicy":
        trials.append(("policy", {**fields, "policy": "MlpPolicy"}))
    for key, trial in trials:
        try:
            attempt(CandidateSpec.from_dict(trial))
        except Exception:  # noqa: BLE001, S112 - still failing: not this key
            continue
        return key
    return None


# ---------------------------------------------------------------------------- dataset
def _train_behavior_policy(config: ExperimentConfig, path: Path, progress_bar: bool) -> Path:
    """Train the behaviour policy of a ``policy: train`` recipe (SB3 online RL), saved at ``path``."""
    from sb3_active.data import make_env
    from sb3_active.data.behavior import train_behavior_policy
    from sb3_active.experiments.zoo import resolve_hyperparams, stock_algorithms

    recipe = config.dataset.collect
    assert recipe is not None and recipe.train is not None
    if path.is_file():
        return path
    env = make_env(config.env_id)
    act_dim = int(env.action_space.shape[0])
    env.close()
    kwargs = resolve_hyperparams(recipe.train["hyperparams"], act_dim)
    _say(f"Training a {recipe.train['algo']} behaviour policy on {config.env_id} for {recipe.train['steps']} steps")
    saved = train_behavior_policy(
        config.env_id,
        path.parent,
        {path.stem: int(recipe.train["steps"])},
        seed=recipe.seed,
        eval_episodes=0,
        progress_bar=progress_bar,
        algo=stock_algorithms()[recipe.train["algo"]],
        device="cpu",
        **kwargs,
    )
    return saved[path.stem]


def ensure_dataset(
    config: ExperimentConfig,
    behavior_policy: str | None = None,
    behavior_dir: str | os.PathLike[str] | None = None,
    progress_bar: bool = False,
) -> Any:
    """Load the experiment's dataset, collecting it first with the config's recipe when it is missing.

    :param behavior_policy: checkpoint path that overrides the recipe's ``policy``
    :param behavior_dir: where a ``policy: train`` recipe saves its trained behaviour policy
    :return: the ``OfflineData``
    :raises ExperimentError: dataset missing and no recipe, or a recipe whose checkpoint is missing
    """
    from minari.storage.datasets_root_dir import get_dataset_path

    from sb3_active.data import DatasetError, dataset_exists, load_dataset
    from sb3_active.locking import lock_dataset

    spec = config.dataset
    is_path = os.path.exists(spec.id)
    if not is_path and not dataset_exists(spec.id) and not spec.download:
        # one collector per dataset id: a second process (another seed folder, another experiment on the same
        # id) waits here, then finds the dataset the first one wrote
        with lock_dataset(spec.id, get_dataset_path(), on_wait=lambda holder: _say(
            f"Dataset '{spec.id}' is being collected by {holder}: waiting for it"
        )):
            if not dataset_exists(spec.id):
                _collect_dataset(config, behavior_policy, behavior_dir, progress_bar)
    try:
        data = load_dataset(spec.id, download=spec.download)
    except DatasetError as exc:
        raise ExperimentError(f"{config.path}: experiment '{config.name}': {exc}") from None
    recorded = getattr(data.env_spec, "id", None)
    if recorded is not None and recorded != config.env_id:
        raise ExperimentError(
            f"{config.path}: key '{config.name}.env_id' is {config.env_id!r} but dataset '{spec.id}' was "
            f"collected on {recorded!r}. Fix: set env_id: {recorded} or use a dataset of {config.env_id}."
        )
    try:
        return wrapped_data(data, config.env_wrappers)  # refused here, before anything is trained
    except DatasetError as exc:
        raise ExperimentError(f"{config.path}: key '{config.name}.env_wrapper': {exc}") from None


def _collect_dataset(
    config: ExperimentConfig,
    behavior_policy: str | None,
    behavior_dir: str | os.PathLike[str] | None,
    progress_bar: bool,
) -> None:
    """Collect the experiment's missing dataset with its recipe (the caller holds the dataset's lock)."""
    from sb3_active.data import collect

    spec = config.dataset
    recipe = spec.collect
    if recipe is None and behavior_policy is None:
        raise ExperimentError(
            f"{config.path}: dataset '{spec.id}' is not in the local Minari root "
            f"({os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')}) and experiment "
            f"'{config.name}' has no dataset.collect recipe. Fix: build it with `sb3-active collect`, "
            "add a collect: recipe, or set dataset.download: true for a remote Minari dataset."
        )
    policy: str = behavior_policy or (recipe.policy if recipe else "random")
    n_steps = recipe.n_steps if recipe else None
    if n_steps is None:
        raise ExperimentError(f"{config.path}: dataset '{spec.id}' is missing; add dataset.collect.n_steps.")
    if policy == "train":
        where = Path(behavior_dir or Path("runs") / config.name) / "behavior_policy.zip"
        policy = str(_train_behavior_policy(config, where, progress_bar))
    elif policy != "random":
        expanded = os.path.expanduser(os.path.expandvars(policy))
        if "$" in expanded or not os.path.isfile(expanded):
            raise ExperimentError(
                f"{config.path}: key '{config.name}.dataset.collect.policy': behaviour policy {policy!r} "
                f"not found (as {expanded!r}). Fix: set the environment variable it names, or pass "
                "--behavior-policy PATH to an SB3 checkpoint .zip."
            )
        policy = expanded
    _say(f"Dataset '{spec.id}' is missing: collecting {n_steps} transitions on {config.env_id} with {policy}")
    collect(
        config.env_id,
        policy=policy,
        n_steps=n_steps,
        dataset_id=spec.id,
        seed=recipe.seed if recipe else 0,
        deterministic=recipe.deterministic if recipe else False,
        action_noise=recipe.action_noise if recipe else 0.0,
        progress_bar=progress_bar,
    )


#: wrapped datasets of this process, by dataset object then wrappers: a job wraps once, not once per call;
#: weak on the dataset, as ``load_dataset``'s own cache, so a dataset no one holds is freed with its wrappings
_WRAPPED: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()


def wrapped_data(data: Any, env_wrappers: Any) -> Any:
    """``data`` as recorded through the experiment's ``env_wrappers`` (``ExperimentConfig.env_wrappers`` or its
    ``to_dict()`` list): ``sb3_active.data.wrap_offline_data``, whose result also wraps ``make_env``.
    ``data`` itself when there are none.

    :raises DatasetError: a wrapper that cannot be replayed on the data (it names the wrapper and the fix)
    """
    if not env_wrappers:
        return data
    from sb3_active.data import wrap_offline_data

    key = json.dumps(list(env_wrappers), sort_keys=True, default=str)
    wrappings = _WRAPPED.setdefault(data, {})
    if key not in wrappings:
        wrappings[key] = wrap_offline_data(data, resolve_env_wrappers(env_wrappers))
    return wrappings[key]


def _load_job_data(dataset_id: str, env_wrappers: Any) -> Any:
    """What a job (a worker process) learns from: the dataset, through the experiment's env wrappers."""
    from sb3_active.data import load_dataset

    return wrapped_data(load_dataset(dataset_id), env_wrappers)


def online_iterations(config: ExperimentConfig, data: Any) -> tuple[int, int]:
    """``(N, eval_cost)`` of the online stage, planned exactly as the live run plans them.

    The evaluation's cost bound is the live run's (``EvaluationProtocol.cost_bound`` on the
    dataset's evaluation env: ``eval_steps``, or ``eval_episodes ×`` its time limit), and N is the
    selection core's (``selection.budget.check_budget``), so a curve bank records the N the live run spends.

    :raises BudgetError: the budget cannot pay for what the rule needs
    """
    from sb3_active.online.checks import dataset_env_factories
    from sb3_active.online.evaluation import EvaluationProtocol
    from sb3_active.selection.budget import check_budget

    eval_env = dataset_env_factories(data, config.fixed_reset_seed)[1]()
    try:
        eval_cost = EvaluationProtocol(config.eval_steps, config.eval_episodes).cost_bound(eval_env)
    finally:
        eval_env.close()
    rule = config.selection_rule()
    n = check_budget(
        rule, len(config.candidates), config.budget, config.train_steps, eval_cost,
        evaluate_pretrained=config.evaluate_pretrained,
    )
    return n, eval_cost


# ---------------------------------------------------------------------------- pretraining
def _progress_callback(progress: Callable[[int], None] | None, total: int) -> Any:
    """An SB3 callback reporting ``on_step`` counts to ``progress`` (a ``ProgressReporter``) in ~100 reports."""
    if progress is None:
        return None
    from stable_baselines3.common.callbacks import BaseCallback

    every = max(1, total // 100)

    class _Report(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.pending = 0

        def _on_step(self) -> bool:
            self.pending += 1
            if self.pending >= every:
                progress(self.pending)
                self.pending = 0
            return True

        def _on_training_end(self) -> None:
            progress(self.pending)
            self.pending = 0

    return _Report()


def pretrain_candidate(
    spec: dict[str, Any],
    dataset_id: str,
    seed: int,
    model_path: str,
    tensorboard_log: str | None,
    device: str = "auto",
    progress: Callable[[int], None] | None = None,
    fine_tune_horizon: int = 0,
    env_wrappers: Any = (),
) -> dict[str, Any]:
    """Job: build candidate ``spec`` on the dataset's env, pretrain it offline, save it atomically.

    Runs in a worker process (local or Ray); the result depends only on the arguments.

    :param spec: ``CandidateSpec.to_dict()``
    :param model_path: where the pretrained model is saved (``.zip``)
    :param progress: called with the number of gradient steps done since the last call
    :param fine_tune_horizon: ``N · train_steps``, the most fine-tuning the online budget can give the
        lineage: a learning-rate schedule (``lin_...``) then spans the lineage's whole life, pretraining
        steps + this (``sb3_active.callbacks.schedule``), and the online stage continues it
    :param env_wrappers: the experiment's env wrappers (``ExperimentConfig.to_dict()["env_wrappers"]``)
    :return: summary ``{"name", "algo", "seed", "pretrain_steps", "seconds", "model_path"}``
    """
    from sb3_active.offline import pretrain
    from sb3_active.storage import atomic_write

    candidate = CandidateSpec.from_dict(spec)
    data = _load_job_data(dataset_id, env_wrappers)
    env = data.make_env(eval=False)
    model = build_model(candidate, env, seed=seed, tensorboard_log=tensorboard_log, device=device)
    start = time.perf_counter()
    callback = _progress_callback(progress, candidate.pretrain_steps)
    scheduled = any(callable(getattr(model, key, None)) for key in _LEARNING_RATE_KEYS)
    schedule_steps = candidate.pretrain_steps + int(fine_tune_horizon) if scheduled else None
    pretrain(model, data, candidate.pretrain_steps, callback=callback, progress_bar=False,
             schedule_steps=schedule_steps)
    seconds = time.perf_counter() - start
    # saved without its absolute tensorboard_log (SB3 keeps it in the zip): the online stage and the curve
    # bank point each model's logger at the run dir's own tb/ folder, wherever the run dir is then
    model.tensorboard_log = None
    path = atomic_write(model_path, model.save)
    env.close()
    return {
        "name": candidate.name,
        "algo": candidate.algo,
        "seed": seed,
        "pretrain_steps": candidate.pretrain_steps,
        "seconds": seconds,
        "model_path": str(path),
    }


# hyperparameters that may hold an SB3 schedule (a callable of the remaining progress)
_LEARNING_RATE_KEYS = ("learning_rate", "actor_learning_rate", "temperature_learning_rate", "alpha_learning_rate")


def _dataset_ref(config: ExperimentConfig) -> str:
    """The dataset id a job loads: a Minari id as is, a local path made absolute (jobs may run elsewhere)."""
    return os.path.abspath(config.dataset.id) if os.path.exists(config.dataset.id) else config.dataset.id


def _progress(total: int, desc: str, unit: str, enabled: bool):
    from sb3_active.progress import progress_bar

    return progress_bar(total, desc, unit, enabled=enabled, file=sys.stderr)


def _run_jobs_with_bar(
    jobs: list[Job],
    *,
    total: int,
    desc: str,
    progress_bar: bool,
    backend: str,
    workers: int | None,
    address: str | None,
    on_result: Callable[[int, dict[str, Any]], str],
) -> None:
    """Run ``jobs`` (``run_jobs``) under one progress bar of ``total`` steps.

    ``on_result(j, result)`` stores job ``j``'s result and returns the name the bar shows as the last one done.
    """
    bar = _progress(total, desc, "step", progress_bar)
    n_done = 0

    def finished(j: int, result: dict[str, Any]) -> None:
        nonlocal n_done
        name = on_result(j, result)
        n_done += 1
        bar.set_postfix_str(f"{n_done}/{len(jobs)} done, last {name} {result['seconds']:.0f}s")

    try:
        run_jobs(
            jobs,
            backend=backend,
            workers=workers,
            address=address,
            on_result=finished,
            on_progress=(lambda _j, n: bar.update(n)) if progress_bar else None,
        )
    finally:
        bar.close()


def _pretrained(paths: RunPaths, name: str) -> bool:
    """Whether candidate ``name`` finished pretraining: a valid ``model.zip`` and its ``candidate.json``.

    ``candidate.json`` is written by the driver only after the job returned (and the model was
    renamed into place), so a model.zip without it, or files that do not read back, are the partial
    output of a killed run: the candidate is pretrained again (its files are replaced atomically).
    """
    from sb3_active.errors import RunDirError
    from sb3_active.online.manager import SB3_ZIP
    from sb3_active.storage import check_zip_file, read_json_file

    model, info = paths.model_path(name), paths.candidate_file(name)
    if not (model.is_file() and info.is_file()):
        return False
    try:
        check_zip_file(model, f"pretrained model of candidate '{name}'", require=SB3_ZIP)
        record = read_json_file(info, f"record of candidate '{name}'")
        if not isinstance(record, dict) or "spec" not in record or "summary" not in record:
            raise RunDirError(f"'{info}' is not a candidate record")
    except RunDirError as exc:
        _say(f"Candidate '{name}': {exc} It is pretrained again.")
        return False
    return True


def pretrain_candidates(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress_bar: bool = True,
    data: Any = None,
) -> list[dict[str, Any]]:
    """Pretrain every candidate not yet pretrained in ``paths``, in parallel jobs.

    :param data: the experiment's data as :func:`ensure_dataset` returns it (wrapped), to plan the online
        stage's N with; ``None``: loaded (and wrapped) here when a candidate needs pretraining
    :return: one summary per candidate (config order), ``"skipped": True`` for those already done
    """
    summaries: list[dict[str, Any] | None] = [None] * len(config.candidates)
    jobs: list[Job] = []
    index_of_job: list[int] = []
    fine_tune_horizon: int | None = None  # N · train_steps, planned once for the jobs that need it
    for i, candidate in enumerate(config.candidates):
        info_path = paths.candidate_file(candidate.name)
        if _pretrained(paths, candidate.name):
            info = read_candidate(paths, candidate.name)
            if _pretrain_view(info.get("spec")) != _pretrain_view(candidate.to_dict()):
                raise ExperimentError(
                    f"{info_path} was pretrained with another spec than candidate '{candidate.name}' of "
                    f"{config.path}. Fix: use another --run-dir or delete {paths.candidate_dir(candidate.name)}."
                )
            summaries[i] = {**info["summary"], "skipped": True}
            continue
        if fine_tune_horizon is None:
            if data is None:
                data = _load_job_data(_dataset_ref(config), config.env_wrappers)
            fine_tune_horizon = online_iterations(config, data)[0] * config.train_steps
        jobs.append(
            Job(
                name=f"pretrain {candidate.name}",
                function=pretrain_candidate,
                kwargs={
                    "spec": candidate.to_dict(),
                    "dataset_id": _dataset_ref(config),
                    "seed": config.candidate_seed(seed, i),
                    "model_path": str(paths.model_path(candidate.name).resolve()),
                    "tensorboard_log": str((paths.tensorboard / "pretrain" / candidate.name).resolve()),
                    "device": config.device,
                    "fine_tune_horizon": fine_tune_horizon,
                    "env_wrappers": [dict(w) for w in config.env_wrappers],
                },
            )
        )
        index_of_job.append(i)
    done = len(config.candidates) - len(jobs)
    _say(
        f"Pretraining {len(jobs)} of {len(config.candidates)} candidates"
        + (f" ({done} already pretrained in {paths.candidates})" if done else "")
        + (f" on backend '{backend}'" if jobs else "")
    )
    if jobs:

        def finished(j: int, summary: dict[str, Any]) -> str:
            i = index_of_job[j]
            candidate = config.candidates[i]
            # relative to the seed folder, as every path a run dir stores (a moved run dir stays whole)
            summary = {**summary, "model_path": paths.model_path(candidate.name).relative_to(paths.root).as_posix()}
            write_json(paths.candidate_file(candidate.name), {"spec": candidate.to_dict(), "summary": summary})
            summaries[i] = {**summary, "skipped": False}
            return candidate.name

        _run_jobs_with_bar(
            jobs,
            total=sum(config.candidates[i].pretrain_steps for i in index_of_job),
            desc=f"pretraining {len(jobs)} candidates",
            progress_bar=progress_bar,
            backend=backend,
            workers=workers,
            address=address,
            on_result=finished,
        )
    return [s for s in summaries if s is not None]


def load_pretrained(config: ExperimentConfig, paths: RunPaths, data: Any, names: list[str] | None = None) -> dict[str, Any]:
    """Load the pretrained candidates of a run dir, ready to fine-tune (offline data attached).

    Every model gets its offline data back (``sb3_active.offline.set_offline_data``), as after pretraining.
    """
    from sb3_active.offline import set_offline_data

    registry = algorithm_registry()
    missing = [c.name for c in config.candidates if not paths.model_path(c.name).is_file()]
    if missing:
        raise ExperimentError(
            f"{paths.root}: candidates not pretrained yet: {', '.join(missing)}. "
            f"Fix: run `sb3-active pretrain {config.path}` (or `sb3-active run`) first."
        )
    env = data.make_env(eval=False, fixed_reset_seed=config.fixed_reset_seed)
    models: dict[str, Any] = {}
    for candidate in config.candidates:
        if names is not None and candidate.name not in names:
            continue
        cls = registry[candidate.algo]
        model = cls.load(paths.model_path(candidate.name), env=env, device=config.device)
        set_offline_data(model, data)
        models[candidate.name] = model
    return models


# ---------------------------------------------------------------------------- online stage
def _selector_kwargs(config: ExperimentConfig, seed: int, paths: RunPaths, data: Any) -> dict[str, Any]:
    from sb3_active.online.checks import dataset_env_factories

    train_env, eval_env = dataset_env_factories(data, config.fixed_reset_seed)
    return {
        "env": train_env,
        "eval_env": eval_env,
        "rule": config.selection_rule(),
        "train_steps": config.train_steps,
        "eval_steps": config.eval_steps,
        "eval_episodes": config.eval_episodes,
        "fixed_reset_seed": config.fixed_reset_seed,
        "run_dir": str(paths.online),
        "tensorboard_log": str(paths.tensorboard / "online"),
        "seed": int(seed),
        "pseudo_value": config.pseudo_value,
        "evaluate_pretrained": config.evaluate_pretrained,
    }


def select(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    data: Any,
    progress_bar: bool = True,
) -> Any:
    """Run (or resume) the online stage with ``ActiveO2O``; returns the selector."""
    from sb3_active.online.active import ActiveO2O

    described = config.to_dict()
    settings = {k: described[k] for k in ONLINE_KEYS if k in described}  # keys left out when unset stay out
    settings_file = paths.online_settings
    if paths.online_state.is_file():
        before = read_online_settings(paths) if settings_file.is_file() else settings
        changed = [
            f"{k}: {before.get(k)!r} -> {settings.get(k)!r}" for k in ONLINE_KEYS if before.get(k) != settings.get(k)
        ]
        if changed:
            raise ExperimentError(
                f"Run directory {paths.root} holds an online stage started with other settings ({'; '.join(changed)}); "
                "a started online stage cannot change them (the forecast horizons depend on the budget). "
                f"Fix: restore them in {config.path}, use another --run-dir, or delete {paths.online} to select "
                "again (the pretrained candidates are kept)."
            )
        # the envs come from the dataset, as when the stage started: nothing in the run dir is unpickled
        from sb3_active.online.checks import dataset_env_factories

        train_env, eval_env = dataset_env_factories(data, config.fixed_reset_seed)
        selector = ActiveO2O.load(
            str(paths.online), env=train_env, eval_env=eval_env, offline_data=data,
            tensorboard_log=str(paths.tensorboard / "online"),  # where the seed folder is now
        )
        _say(f"Resuming the online stage in {paths.online}")
    else:
        models = load_pretrained(config, paths, data)
        write_json(settings_file, settings)
        selector = ActiveO2O(models, **_selector_kwargs(config, seed, paths, data))
    n_iterations, eval_cost = online_iterations(config, data)
    _say(
        f"Online stage: rule '{config.rule}', budget {config.budget} transitions = "
        + (f"{len(config.candidates)} pretrained evaluations of {eval_cost} + " if config.evaluate_pretrained else "")
        + f"{n_iterations} iterations of {config.train_steps} train + {eval_cost} eval"
    )
    # the candidates' zoo callbacks (``callback:``), one fresh set per lineage (save paths moved per lineage)
    zoo_callbacks = {c.name: build_callbacks(c) for c in config.candidates if c.callbacks}
    selector.learn(config.budget, progress_bar=progress_bar, callback=zoo_callbacks or None)
    return selector


# ---------------------------------------------------------------------------- curve bank
def record_lineage_job(
    spec: dict[str, Any],
    index: int,
    model_path: str,
    config: dict[str, Any],
    seed: int,
    n_iterations: int,
    out_path: str,
    tensorboard_log: str | None = None,
    true_eval_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Job: fine-tune one pretrained candidate alone for ``n_iterations`` and record its values.

    :return: ``{"name", "index", "values": [v_0..v_N], ...}`` also written to ``out_path``
    """
    from sb3_active.callbacks.user import copy_for_lineage
    from sb3_active.offline import set_offline_data
    from sb3_active.online.checks import dataset_env_factories
    from sb3_active.online.lineage import safe_dirname
    from sb3_active.online.recording import record_lineage

    candidate = CandidateSpec.from_dict(spec)
    data = _load_job_data(config["dataset"]["id"], config.get("env_wrappers"))
    cls = algorithm_registry()[candidate.algo]
    env = data.make_env(eval=False, fixed_reset_seed=config["fixed_reset_seed"])
    model = cls.load(model_path, env=env, device=config["device"])
    set_offline_data(model, data)
    callback = _progress_callback(progress, n_iterations * config["train_steps"])
    # the candidate's zoo callbacks, one fresh set for its lineage, as live; save paths under
    # <path>/bank/<lineage>, so a curve bank never overwrites the live run's files (<path>/<lineage>)
    where = os.path.join("bank", safe_dirname(index, candidate.name))
    callbacks = [copy_for_lineage(c, where) for c in build_callbacks(candidate)]
    train_env, eval_env = dataset_env_factories(data, config["fixed_reset_seed"])
    start = time.perf_counter()
    result = record_lineage(
        model,
        env=train_env,
        eval_env=eval_env,
        n_iterations=n_iterations,
        train_steps=config["train_steps"],
        eval_steps=config["eval_steps"],
        eval_episodes=config["eval_episodes"],
        fixed_reset_seed=config["fixed_reset_seed"],
        seed=seed,
        lineage_index=index,
        name=candidate.name,
        tensorboard_log=tensorboard_log,
        callbacks=[*callbacks, *(() if callback is None else (callback,))],
        true_eval_episodes=true_eval_episodes,
    )
    record = {
        "name": candidate.name,
        "index": index,
        "seed": seed,
        "n_iterations": n_iterations,
        "true_eval_episodes": true_eval_episodes,
        "seconds": time.perf_counter() - start,
        "values": [float(x) for x in result.values],
        "true_values": None if result.true_values is None else [float(x) for x in result.true_values],
    }
    write_json(Path(out_path), record)
    return record


def record_bank(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    data: Any,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    n_iterations: int | None = None,
    true_eval_episodes: int | None = None,
    progress_bar: bool = True,
) -> Path:
    """Record a curve bank: every candidate fine-tuned alone for N iterations (resumable, parallel).

    :param true_eval_episodes: also record, for every policy, a more accurate value over this many
        episodes (the bank's ``true_values``, used for scoring; SPEC §6 stochastic mode). These
        evaluations are not charged to any budget.

    :return: path of ``bank.json``
    """
    from sb3_active.selection.bank import CurveBank

    live_n, eval_cost = online_iterations(config, data)
    n = live_n if n_iterations is None else int(n_iterations)
    load_pretrained(config, paths, data, names=[])  # checks every candidate is pretrained
    records: list[dict[str, Any] | None] = [None] * len(config.candidates)
    jobs: list[Job] = []
    index_of_job: list[int] = []
    for i, candidate in enumerate(config.candidates):
        out = paths.bank / f"lineage_{i:03d}.json"
        if out.is_file():
            from sb3_active.errors import RunDirError
            from sb3_active.storage import read_json_file

            try:  # a record that does not read back (a kill, a full disk, an edit) is recorded again
                rec = read_json_file(out, f"curve-bank record of lineage '{candidate.name}'", keys=("values",))
                if not isinstance(rec["values"], list) or not all(isinstance(v, int | float) for v in rec["values"]):
                    raise RunDirError(f"'{out}' holds non-numeric values")
            except RunDirError as exc:
                _say(f"{exc} It is recorded again.")
                rec = {}
            same = (rec.get("name"), rec.get("n_iterations"), rec.get("seed"), rec.get("true_eval_episodes"))
            if same == (candidate.name, n, seed, true_eval_episodes):
                records[i] = rec
                continue
        jobs.append(
            Job(
                name=f"record {candidate.name}",
                function=record_lineage_job,
                kwargs={
                    "spec": candidate.to_dict(),
                    "index": i,
                    "model_path": str(paths.model_path(candidate.name).resolve()),
                    "config": {**config.to_dict(), "dataset": {**config.dataset.to_dict(), "id": _dataset_ref(config)}},
                    "seed": int(seed),
                    "n_iterations": n,
                    "out_path": str(out.resolve()),
                    "tensorboard_log": str((paths.tensorboard / "bank").resolve()),
                    "true_eval_episodes": true_eval_episodes,
                },
            )
        )
        index_of_job.append(i)
    _say(f"Recording {len(jobs)} of {len(config.candidates)} lineages for {n} iterations on backend '{backend}'")
    if jobs:

        def finished(j: int, rec: dict[str, Any]) -> str:
            records[index_of_job[j]] = rec
            return rec["name"]

        _run_jobs_with_bar(
            jobs,
            total=len(jobs) * n * config.train_steps,
            desc=f"curve bank, {len(jobs)} lineages",
            progress_bar=progress_bar,
            backend=backend,
            workers=workers,
            address=address,
            on_result=finished,
        )
    assert all(r is not None for r in records)
    pseudo_value = config.pseudo_value
    if pseudo_value is None:  # measured exactly as the live ActiveO2O run measures it, once per run dir
        pseudo_value = _bank_pseudo_value(config, int(seed), paths, data)
    has_true = all(r.get("true_values") is not None for r in records)  # type: ignore[union-attr]
    bank = CurveBank(
        values=[r["values"] for r in records],  # type: ignore[index]
        true_values=[r["true_values"] for r in records] if has_true else None,  # type: ignore[index]
        names=config.candidate_names,
        configs=[c.to_dict() for c in config.candidates],
        train_steps=config.train_steps,
        eval_steps=eval_cost,  # what the live run plans per evaluation, so replay budgets as it does
        pseudo_value=pseudo_value,
        env_id=config.env_id,
        dataset_id=config.dataset.id,
        seeds=[int(seed)] * len(config.candidates),
        metadata={
            "experiment": config.name,
            "config_file": config.path,
            "seed": int(seed),
            **({} if config.eval_episodes is None else {"eval_episodes": config.eval_episodes}),
            # the live run evaluated every π⁰ first: replay it with replay(..., evaluate_pretrained=True)
            **({"evaluate_pretrained": True} if config.evaluate_pretrained else {}),
        },
    )
    bank.save(str(paths.bank_file))
    return paths.bank_file


def _bank_pseudo_value(config: ExperimentConfig, seed: int, paths: RunPaths, data: Any) -> float:
    """v_R for a curve bank: the online stage's measurement if it made one, else measured once and kept
    in ``bank/pseudo_value.json`` (its transitions are outside the budget, as the live run's)."""
    from sb3_active.errors import RunDirError
    from sb3_active.online.checks import dataset_env_factories
    from sb3_active.online.evaluation import pseudo_value_record
    from sb3_active.storage import read_json_file

    for path in (paths.online / "pseudo_value.json", paths.bank / "pseudo_value.json"):
        if not path.is_file():
            continue
        try:  # an unreadable record is measured again (outside the budget)
            record = read_json_file(path, "the measured v_R", numbers=("value",))
        except RunDirError as exc:
            _say(f"{exc} v_R is measured again.")
            continue
        if isinstance(record, dict) and record.get("episodes") == 10 and record.get("seed") == seed:
            return float(record["value"])
    record = pseudo_value_record(dataset_env_factories(data, config.fixed_reset_seed)[1], 10, seed)
    write_json(paths.bank / "pseudo_value.json", {**record, "charged_to_budget": False})
    return float(record["value"])


# ---------------------------------------------------------------------------- everything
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
    _say(f"== {config.name}, seed {seed}: {paths.root}")
    if "pretrain" in stages:
        pretrain_candidates(config, seed, paths, backend, workers, address, progress_bar, data=data)
    if "select" in stages:
        selector = select(config, seed, paths, data, progress_bar=progress_bar)
        best = selector.best
        selector.close()  # releases online/'s lock
        if best:
            _say(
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
