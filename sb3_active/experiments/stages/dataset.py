"""The dataset stage: the experiment's dataset, collected first with the config's recipe when missing, and
seen through the experiment's env wrappers (as every job sees it)."""

from __future__ import annotations

import json
import os
import weakref
from pathlib import Path
from typing import Any

from sb3_active.errors import ExperimentError
from sb3_active.experiments.config import ExperimentConfig, resolve_env_wrappers
from sb3_active.experiments.stages.progress import say

__all__ = ["ensure_dataset", "wrapped_data"]


def _train_behavior_policy(config: ExperimentConfig, path: Path, progress_bar: bool) -> Path:
    """Train the behaviour policy of a ``policy: train`` recipe (SB3 online RL), saved at ``path``."""
    from sb3_active.data import make_env
    from sb3_active.data.behavior import train_behavior_policy
    from sb3_active.experiments.build import resolve_hyperparams
    from sb3_active.experiments.config import stock_algorithms

    recipe = config.dataset.collect
    assert recipe is not None and recipe.train is not None
    if path.is_file():
        return path
    env = make_env(config.env_id)
    act_dim = int(env.action_space.shape[0])
    env.close()
    kwargs = resolve_hyperparams(recipe.train["hyperparams"], act_dim)
    say(f"Training a {recipe.train['algo']} behaviour policy on {config.env_id} for {recipe.train['steps']} steps")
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
        with lock_dataset(spec.id, get_dataset_path(), on_wait=lambda holder: say(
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
    say(f"Dataset '{spec.id}' is missing: collecting {n_steps} transitions on {config.env_id} with {policy}")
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


def load_job_data(dataset_id: str, env_wrappers: Any) -> Any:
    """What a job (a worker process) learns from: the dataset, through the experiment's env wrappers."""
    from sb3_active.data import load_dataset

    return wrapped_data(load_dataset(dataset_id), env_wrappers)


def dataset_ref(config: ExperimentConfig) -> str:
    """The dataset id a job loads: a Minari id as is, a local path made absolute (jobs may run elsewhere)."""
    return os.path.abspath(config.dataset.id) if os.path.exists(config.dataset.id) else config.dataset.id
