"""What the online stage checks of the candidates before it spends anything.

:func:`lineage_names` and :func:`check_model`: each candidate is an SB3 off-policy model on one env, with
spaces, ``train_freq`` and ``learning_starts`` that an iteration of ``train_steps`` can use;
:func:`offline_data_of`: the offline data a candidate samples. The envs are checked in
``sb3_active.online.envs``, the candidates' identity in ``sb3_active.online.fingerprints``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit

from sb3_active.errors import LineageError

__all__ = ["check_model", "lineage_names", "offline_data_of"]


def offline_data_of(model: BaseAlgorithm) -> Any:
    """The ``OfflineData`` a model samples by reference (ours: ``model.offline_data``; a stock model
    given data by ``sb3_active.offline.set_offline_data``: its replay buffer's), else ``None``."""
    data = getattr(model, "offline_data", None)
    if data is None:
        data = getattr(getattr(model, "replay_buffer", None), "offline_data", None)
    return data


def lineage_names(
    models: Sequence[BaseAlgorithm] | Mapping[str, BaseAlgorithm],
) -> tuple[list[str], list[Any]]:
    """``(names, models)`` from a list (names ``"<i>_<algo>"``) or a dict name -> model."""
    if isinstance(models, Mapping):
        names, items = [str(k) for k in models], list(models.values())
    else:
        items = list(models)
        names = [f"{i}_{type(m).__name__.lower()}" for i, m in enumerate(items)]
    if not items:
        raise LineageError(
            "models is empty; give at least one SB3 off-policy model (a list or a dict name -> model)."
        )
    if len(set(names)) != len(names):
        raise LineageError(f"lineage names must be unique, got {names}.")
    if len({id(m) for m in items}) != len(items):
        raise LineageError(
            "the same model object is given twice; lineages never share weights or data. "
            "Fix: build (or load) one model per candidate."
        )
    return names, items


def check_model(model: Any, name: str, train_steps: int, env: gym.Env, warn: bool = True) -> None:
    """Refuse, with one clear error, a model the online stage cannot fine-tune on ``env``.

    :param warn: warn about settings that work but are unusual for a pretrained model (``learning_starts``);
        ``False`` when the same model is checked again (against the evaluation env)
    """
    if not isinstance(model, BaseAlgorithm):
        raise LineageError(f"lineage '{name}' is a {type(model).__name__}, not a stable-baselines3 model.")
    if not isinstance(model, OffPolicyAlgorithm):
        raise LineageError(
            f"lineage '{name}' is a {type(model).__name__}, an on-policy algorithm. ActiveO2O fine-tunes "
            "off-policy models (SAC, TD3, TQC, sb3_active.offline's algorithms ...), whose replay buffer carries "
            "over from one iteration to the next. Fix: use an off-policy algorithm."
        )
    if model.n_envs != 1:
        raise LineageError(
            f"lineage '{name}' was built with n_envs={model.n_envs}; ActiveO2O fine-tunes on one env so that "
            "every iteration takes exactly train_steps transitions. Fix: build the model on a single env."
        )
    for label, own, theirs in (
        ("observation", model.observation_space, env.observation_space),
        ("action", model.action_space, env.action_space),
    ):
        if own != theirs:
            raise LineageError(
                f"lineage '{name}': the model's {label} space {own} differs from the env's {theirs}. "
                "Fix: fine-tune on the env the model was trained for (the dataset's env, with the same wrappers)."
            )
    sampling = getattr(model, "offline_sampling", None)
    if sampling is not None and sampling != "online" and offline_data_of(model) is None:
        raise LineageError(
            f"lineage '{name}' is a {type(model).__name__} that fine-tunes with offline_sampling='{sampling}' but "
            "has no offline data attached; nothing was spent. Fix: pretrain it on the data "
            "(sb3_active.offline.pretrain), or attach it with sb3_active.offline.set_offline_data(model, data) "
            "(needed again after Model.load), or create it with offline_sampling='online'."
        )
    freq = model.train_freq
    if freq.unit == TrainFrequencyUnit.EPISODE:
        if freq.frequency != 1:
            raise LineageError(
                f"lineage '{name}' has train_freq=({freq.frequency}, 'episode'): an iteration ends after train_steps="
                f"{train_steps} transitions, which ends its episode, and SB3 would then go on collecting until "
                f"{freq.frequency} episodes end, past the iteration's slice. Fix: train_freq=(1, 'episode') (train "
                "after every episode, the iteration's last transition ending one), or (k, 'step') with k dividing "
                "train_steps."
            )
    elif train_steps % freq.frequency != 0:
        raise LineageError(
            f"lineage '{name}' has train_freq={freq.frequency} {freq.unit.value}(s); an iteration of train_steps="
            f"{train_steps} would overshoot its slice. Fix: use train_freq=(k, 'step') with k dividing train_steps, "
            "or (1, 'episode')."
        )
    if warn and model.learning_starts > model.num_timesteps:
        # SB3's meaning, over the lineage's online life (num_timesteps carries over from one iteration to the
        # next): the iterations before it collect with random actions and take no gradient step, charged
        warm_up = model.learning_starts - model.num_timesteps
        warnings.warn(
            f"lineage '{name}': learning_starts={model.learning_starts}, so its first {warm_up} online transitions "
            "take uniformly random actions and no gradient step (SB3's warm-up, counted over the lineage's whole "
            f"online life: its first {warm_up // train_steps} iteration(s) of train_steps={train_steps} leave its "
            "policy unchanged), all charged to the budget. For a pretrained model set learning_starts=0.",
            stacklevel=3,
        )
    if getattr(model, "_vec_normalize_env", None) is not None:
        raise LineageError(f"lineage '{name}' uses VecNormalize, which ActiveO2O does not support.")
