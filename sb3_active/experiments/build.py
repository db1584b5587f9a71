"""Specs to SB3 objects: YAML-level hyperparameters resolved (``lin_`` schedules, action noise, replay buffer
classes, ``policy_kwargs`` strings) and ``build_model``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sb3_active.experiments.config.algorithms import _SPECIAL_HYPERPARAMS, algorithm_registry
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.experiments.config.schema import CandidateSpec
from sb3_active.experiments.config.validate import _LINEAR

__all__ = ["build_model", "resolve_hyperparams"]


def _resolve_replay_buffer_class(name: str) -> type:
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
    from stable_baselines3.her import HerReplayBuffer

    from sb3_active.offline.buffers import OfflineReplayBuffer

    table = {
        "ReplayBuffer": ReplayBuffer,
        "DictReplayBuffer": DictReplayBuffer,
        "HerReplayBuffer": HerReplayBuffer,
        "OfflineReplayBuffer": OfflineReplayBuffer,
    }
    return table[name.rsplit(".", 1)[-1]]


def resolve_hyperparams(hyperparams: Mapping[str, Any], action_dim: int | None = None) -> dict[str, Any]:
    """YAML-level hyperparameters -> SB3 constructor keyword arguments.

    ``policy_kwargs`` strings are parsed with :func:`parse_policy_kwargs`, ``lin_<v>`` becomes
    ``LinearSchedule(v, 0, 1)`` (rl-zoo's ``linear_schedule``), ``noise_type: normal`` /
    ``ornstein-uhlenbeck`` with ``noise_std`` becomes a ``NormalActionNoise`` /
    ``OrnsteinUhlenbeckActionNoise`` (needs ``action_dim``), ``train_freq: [1, "episode"]`` a tuple,
    ``replay_buffer_class: HerReplayBuffer`` the class and a ``replay_buffer_kwargs`` string a dict.
    """
    from stable_baselines3.common.utils import LinearSchedule

    out: dict[str, Any] = {}
    noise_type = hyperparams.get("noise_type")
    noise_std = hyperparams.get("noise_std")
    for key, value in hyperparams.items():
        if key in _SPECIAL_HYPERPARAMS:
            continue
        if key in ("policy_kwargs", "replay_buffer_kwargs") and isinstance(value, str):
            value = parse_policy_kwargs(value)
        elif key == "replay_buffer_class" and isinstance(value, str):
            value = _resolve_replay_buffer_class(value)
        elif key == "train_freq" and isinstance(value, list):
            value = tuple(value)  # SB3's (frequency, unit), e.g. (1, "episode"); the zoo writes a list
        elif isinstance(value, str) and (m := _LINEAR.match(value)):
            value = LinearSchedule(float(m.group(1)), 0.0, 1.0)
        out[key] = value
    if noise_type == "normal":
        import numpy as np
        from stable_baselines3.common.noise import NormalActionNoise

        if action_dim is None:
            raise ValueError("noise_type needs the action dimension")
        std = 0.1 if noise_std is None else float(noise_std)
        out["action_noise"] = NormalActionNoise(np.zeros(action_dim), std * np.ones(action_dim))
    elif noise_type == "ornstein-uhlenbeck":  # as rl-zoo builds it: mean 0, sigma noise_std on every dimension
        import numpy as np
        from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

        if action_dim is None:
            raise ValueError("noise_type needs the action dimension")
        std = 0.1 if noise_std is None else float(noise_std)
        out["action_noise"] = OrnsteinUhlenbeckActionNoise(np.zeros(action_dim), std * np.ones(action_dim))
    return out


def build_model(
    spec: CandidateSpec,
    env: Any,
    seed: int,
    tensorboard_log: str | None = None,
    device: str = "auto",
    verbose: int = 0,
) -> Any:
    """Instantiate the SB3 model of a candidate on ``env``."""
    cls = algorithm_registry()[spec.algo]
    action_dim = int(env.action_space.shape[0]) if getattr(env.action_space, "shape", None) else None
    kwargs = resolve_hyperparams(spec.hyperparams, action_dim)
    kwargs.setdefault("device", device)
    kwargs.setdefault("verbose", verbose)
    return cls(spec.policy, env, seed=seed, tensorboard_log=tensorboard_log, **kwargs)
