"""The envs of the online stage: where a training and an evaluation env factory come from, and the check
of what one builds.

:func:`resolve_env_factories` is the one way the factories are found (given, or the env of the models'
offline data, :func:`dataset_env_factories`); :func:`make_checked_env` builds one and refuses a ``VecEnv``;
:func:`spec_json` is what ``config.json`` records of an env.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_active.errors import LineageError
from sb3_active.online.checks import offline_data_of

__all__ = ["EnvFactory", "dataset_env_factories", "make_checked_env", "resolve_env_factories", "spec_json"]

EnvFactory = Callable[[], gym.Env]


def dataset_env_factories(data: Any, fixed_reset_seed: int | None) -> tuple[EnvFactory, EnvFactory]:
    """The training and evaluation env factories of an ``OfflineData``: the env it was recorded on.

    Built from the dataset's env specs, as picklable ``functools.partial`` s with no dataset inside
    (factories are pickled into the run dir), with the data's ``env_wrappers`` (the wrappers its
    observations were replayed through): the training env starts episodes as the env does; the
    evaluation env (``data.eval_env_spec`` if the dataset records one, else its env spec) resets
    with ``fixed_reset_seed`` (``None``: stochastic starts).
    """
    from sb3_active.data.envs import make_env

    if data.env_spec is None:
        raise LineageError(
            f"env is required: dataset '{data.dataset_id}' records no env spec. "
            "Fix: pass env='<env id>' or env=<zero-argument factory>."
        )
    eval_spec = data.eval_env_spec if data.eval_env_spec is not None else data.env_spec
    wrappers = tuple(getattr(data, "env_wrappers", ()))  # the wrappers the data was replayed through
    train = functools.partial(make_env, data.env_spec, flatten=data.flatten_observations, wrappers=wrappers)
    evaluation = functools.partial(
        make_env, eval_spec, flatten=data.flatten_observations, fixed_reset_seed=fixed_reset_seed, wrappers=wrappers
    )
    return train, evaluation


def resolve_env_factories(
    env: str | EnvSpec | EnvFactory | None,
    eval_env: str | EnvSpec | EnvFactory | None,
    fixed_reset_seed: int | None,
    models: Sequence[BaseAlgorithm] = (),
) -> tuple[EnvFactory, EnvFactory]:
    """Zero-argument factories of the training and evaluation envs every lineage builds its copies with.

    :param env: env id, ``EnvSpec`` or factory; ``None``: the env of the models' offline data
        (:func:`dataset_env_factories` of the first model's)
    :param eval_env: same; ``None``: with ``env=None`` the dataset's evaluation env, else the training
        env wrapped in ``FixedResetSeed(fixed_reset_seed)`` (the paper's downstream task), or plain
        if ``fixed_reset_seed`` is ``None``
    :param fixed_reset_seed: reset seed of the default eval env (``None``: stochastic starts)
    """
    from sb3_active.data.envs import FixedResetSeed, make_env

    def as_factory(what: str, value: Any) -> EnvFactory:
        if isinstance(value, (str, EnvSpec)):
            return lambda: make_env(value)
        if isinstance(value, (gym.Env, VecEnv)):
            raise LineageError(
                f"{what} is an env instance ({type(value).__name__}); every lineage needs its own copy. "
                f"Fix: pass an env id (e.g. 'Pendulum-v1') or a zero-argument factory (lambda: gym.make(...))."
            )
        if callable(value):
            return value
        raise LineageError(
            f"{what} must be an env id, an EnvSpec or a zero-argument env factory, got {value!r}."
        )

    if env is None:
        data = [offline_data_of(m) for m in models]
        if not data or any(d is None for d in data):
            raise LineageError(
                "env is required: ActiveO2O fine-tunes online and builds one env per lineage. "
                "Fix: pass env='<env id>' or env=<zero-argument factory>."
            )
        env_factory, data_eval_factory = dataset_env_factories(data[0], fixed_reset_seed)
        if eval_env is None:
            return env_factory, data_eval_factory
    else:
        env_factory = as_factory("env", env)
    if eval_env is None:
        if fixed_reset_seed is None:
            eval_factory = env_factory
        else:
            seed = int(fixed_reset_seed)
            eval_factory = lambda: FixedResetSeed(env_factory(), seed)
    else:
        eval_factory = as_factory("eval_env", eval_env)
    return env_factory, eval_factory


def make_checked_env(factory: EnvFactory, what: str = "env") -> gym.Env:
    """``factory()``, refused with a clear error unless it is one plain ``gym.Env`` (``what``: its name in messages)."""
    try:
        made = factory()
    except gym.error.Error as exc:  # an unknown id, a missing dependency: Gymnasium's own errors
        raise LineageError(
            f"the {what} cannot be made ({type(exc).__name__}: {exc}). Fix: pass a registered env id (e.g. "
            "'Pendulum-v1') or a factory that builds one."
        ) from None
    if isinstance(made, VecEnv):
        n = made.num_envs
        made.close()
        raise LineageError(
            f"the {what} factory returned a VecEnv with {n} env(s); ActiveO2O needs a plain gym.Env and wraps "
            "it in a 1-env DummyVecEnv itself (n_envs > 1 is not supported: SB3's learn() may overshoot an "
            "iteration's slice by up to n_envs - 1 transitions). Fix: return gym.make(...) from the factory."
        )
    if not isinstance(made, gym.Env):
        raise LineageError(f"the {what} factory must return a gym.Env, got {type(made).__name__}.")
    return made



def spec_json(env: Any) -> str | None:
    """The env's ``EnvSpec`` as JSON (id, time limit, kwargs, wrappers), if it has a serialisable one."""
    try:
        return None if env.spec is None else env.spec.to_json()
    except (ValueError, TypeError):  # kwargs or wrappers that JSON cannot hold
        return None
