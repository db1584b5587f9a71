"""The random-policy value v_R (docs/selection.md), measured with fixed seeds and cached on disk.

v_R is both the pseudo-estimate that starts every lineage's forecast and the
zero of the normalized score. It is the mean undiscounted episode return of a
policy that samples actions uniformly from the action space.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

EnvLike = str | EnvSpec | gym.Env | Callable[[], gym.Env]


def cache_dir() -> Path:
    """Where sb3-active caches small measured values (``$SB3_ACTIVE_CACHE`` or ``~/.cache/sb3-active``)."""
    return Path(os.environ.get("SB3_ACTIVE_CACHE", Path.home() / ".cache" / "sb3-active"))


def _has_fixed_reset(env: gym.Env) -> bool:
    try:
        env.get_wrapper_attr("fixed_seed")
    except AttributeError:
        return False
    return True


def rollout_random_policy(env: gym.Env, n_episodes: int, seed: int) -> np.ndarray:
    """Returns ``(n_episodes,)`` of a uniformly random policy on ``env``.

    The first reset is seeded with ``seed`` and later ones continue the env's RNG,
    so the starts are reproducible; an env wrapped in ``FixedResetSeed`` keeps its
    own fixed start instead. Actions come from ``env.action_space`` seeded with ``seed``.
    """
    env.action_space.seed(seed)
    fixed = _has_fixed_reset(env)
    returns = np.zeros(n_episodes)
    for episode in range(n_episodes):
        env.reset(seed=None if fixed or episode > 0 else seed)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            returns[episode] += float(reward)
            done = terminated or truncated
    return returns


def random_policy_value(env: EnvLike, n_episodes: int = 10, seed: int = 0, cache: bool = True) -> float:
    """Mean return v_R of a uniformly random policy.

    :param env: an env id (``"Hopper-v5"``), an ``EnvSpec``, a ``gym.Env`` or a
        zero-argument env factory. For ids and specs the value is cached on disk
        (keyed by the spec, ``n_episodes``, ``seed`` and the gymnasium version).
    :param n_episodes: episodes averaged
    :param seed: seed of the first reset and of the action sampler
    :return: v_R in the env's reward units (undiscounted episode return)
    """
    from sb3_active.data.errors import DatasetError
    from sb3_active.numbers import is_whole_number

    if not is_whole_number(n_episodes) or n_episodes < 1:
        raise DatasetError(f"random_policy_value: n_episodes must be an integer >= 1, got {n_episodes!r}.")
    key = None
    if isinstance(env, (str, EnvSpec)) and cache:
        spec = gym.spec(env) if isinstance(env, str) else env
        key = f"{spec.to_json()}|episodes={n_episodes}|seed={seed}|gymnasium={gym.__version__}"
        table = _read_cache()
        if key in table:
            return float(table[key])
    owned = not isinstance(env, gym.Env)
    if isinstance(env, (str, EnvSpec)):
        from sb3_active.data.envs import make_env

        instance = make_env(env)
    elif isinstance(env, gym.Env):
        instance = env
    elif callable(env):
        instance = env()
    else:
        raise TypeError(f"random_policy_value needs an env id, EnvSpec, gym.Env or factory, got {type(env)}")
    try:
        value = float(rollout_random_policy(instance, n_episodes, seed).mean())
    finally:
        if owned:
            instance.close()
    if key is not None:
        _write_cache(key, value)
    return value


def _cache_file() -> Path:
    return cache_dir() / "random_policy_values.json"


def _read_cache() -> dict[str, float]:
    try:
        return json.loads(_cache_file().read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _write_cache(key: str, value: float) -> None:
    path = _cache_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    table = _read_cache()
    table[key] = value
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(table, f, indent=1, sort_keys=True)
    os.replace(tmp, path)
