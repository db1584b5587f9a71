"""The evaluation protocol of the online stage: how a policy's value is estimated and what it costs.

A policy is evaluated by ``eval_steps`` transitions (its value: the mean return of the episodes
completed within them) or by ``eval_episodes`` whole episodes; every transition is charged to the
budget, and :meth:`EvaluationProtocol.cost_bound` is what the budget plans per evaluation.
:func:`measure_pseudo_value` measures ``v_R``, the uniformly random policy's value (docs/selection.md, "The algorithm").

Where "every transition goes to one budget" stops: ``v_R`` is a property of the environment, not
of any candidate (the paper: "known a priori"; measured once per environment), so its measurement
is *not* charged to the budget: charging it would make N depend on whether ``v_R`` was given or
measured, and a curve bank would no longer replay the live run's budget. Its transitions are
counted instead (:func:`pseudo_value_record`), persisted once in the run dir
(``pseudo_value.json``) and never measured again on a restart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy

from sb3_active.errors import LineageError
from sb3_active.numbers import is_whole_number
from sb3_active.online.deterministic_head import deterministic_head
from sb3_active.online.rng import isolated_rng

__all__ = [
    "Evaluation",
    "EvaluationProtocol",
    "has_fixed_reset",
    "max_episode_steps",
    "measure_pseudo_value",
    "policy_actor",
    "pseudo_value_record",
    "run_evaluation",
]


def has_fixed_reset(env: gym.Env) -> bool:
    """Whether ``env`` (or a wrapper inside it) is a ``FixedResetSeed``: then it picks its own reset seed."""
    from sb3_active.data.envs import FixedResetSeed

    while env is not None:
        if isinstance(env, FixedResetSeed):
            return True
        env = getattr(env, "env", None)
    return False


def max_episode_steps(env: gym.Env) -> int | None:
    """The env's time limit in steps, if it has one (``TimeLimit`` wrapper or its spec)."""
    probe: Any = env
    while probe is not None:
        if isinstance(probe, gym.wrappers.TimeLimit):
            return int(probe._max_episode_steps)
        probe = getattr(probe, "env", None)
    spec = getattr(env, "spec", None)
    return None if spec is None or spec.max_episode_steps is None else int(spec.max_episode_steps)



@dataclass(frozen=True)
class EvaluationProtocol:
    """How a policy's value is estimated: by ``eval_steps`` transitions or by ``eval_episodes`` episodes.

    :param eval_steps: evaluation transitions (exactly this many are stepped and charged)
    :param eval_episodes: if given, evaluate on this many complete episodes instead
    :param deterministic: deterministic actions (``model.predict(deterministic=True)``)
    """

    eval_steps: int = 1000
    eval_episodes: int | None = None
    deterministic: bool = True

    def __post_init__(self) -> None:
        if self.eval_episodes is not None and (not is_whole_number(self.eval_episodes) or self.eval_episodes < 1):
            raise LineageError(f"eval_episodes must be an integer >= 1 or None, got {self.eval_episodes!r}.")
        if not is_whole_number(self.eval_steps) or (self.eval_episodes is None and self.eval_steps < 1):
            raise LineageError(f"eval_steps must be an integer >= 1, got {self.eval_steps!r}.")

    def cost_bound(self, env: gym.Env) -> int:
        """Most transitions one evaluation can take (``eval_steps``, or episodes × time limit)."""
        if self.eval_episodes is None:
            return int(self.eval_steps)
        limit = max_episode_steps(env)
        if limit is None:
            raise LineageError(
                "eval_episodes needs an eval env with a time limit (to bound an evaluation's cost in the budget). "
                "Fix: wrap the eval env in gymnasium.wrappers.TimeLimit, or evaluate by eval_steps."
            )
        return int(self.eval_episodes) * limit


@dataclass
class Evaluation:
    """Result of one evaluation.

    :param value: mean return of the completed episodes (undiscounted, env reward units); if
        no episode completed within ``eval_steps``, the partial episode's return
    :param returns: returns of the completed episodes
    :param transitions: transitions stepped (and charged)
    :param partial: ``True`` when no episode completed (``value`` is a partial return)
    """

    value: float
    returns: list[float]
    transitions: int
    partial: bool = False


def policy_actor(model: BaseAlgorithm, deterministic: bool) -> Callable[[np.ndarray], np.ndarray]:
    """``obs -> action`` for one unbatched observation, the same action ``model.predict(obs, deterministic)`` gives,
    bit for bit, at a fraction of its per-call overhead.

    ``predict`` re-enters eval mode, re-validates the observation's shape and type and rebuilds its checks at every
    call; an evaluation makes thousands of calls to the same policy, so this sets eval mode once and keeps only the
    operations that make the action: the observation as a tensor (``obs_as_tensor``'s dtype, so the policy's own
    preprocessing casts it as before), ``policy._predict`` under ``torch.inference_mode`` (``predict`` uses
    ``no_grad``: the same arithmetic), as the flat chain of torch functions of
    :func:`~sb3_active.online.deterministic_head.deterministic_head` where the policy class is one it knows, then
    ``predict``'s unscaling or clipping. It applies where ``predict`` would
    do just that: a stock SB3 ``predict`` / ``obs_to_tensor`` (not overridden) and a deterministic policy on
    ``Box`` observation and action spaces; otherwise (a stochastic evaluation draws from torch's RNG, a ``Dict``
    observation, a custom ``predict``) it is ``model.predict`` itself.

    :param model: the SB3 model evaluated
    :param deterministic: as ``model.predict``'s ``deterministic``
    :return: a function of one observation, shape ``observation_space.shape``, to one action, shape
        ``action_space.shape`` (the env's units)
    """
    policy = model.policy
    fast = (
        deterministic
        and type(model).predict is BaseAlgorithm.predict
        and type(policy).predict is BasePolicy.predict
        and type(policy).obs_to_tensor is BasePolicy.obs_to_tensor
        and isinstance(policy.observation_space, spaces.Box)
        and isinstance(policy.action_space, spaces.Box)
    )
    if not fast:
        return lambda obs: model.predict(obs, deterministic=deterministic)[0]
    obs_shape, action_shape = policy.observation_space.shape, policy.action_space.shape
    low, high, squash, device = policy.action_space.low, policy.action_space.high, policy.squash_output, policy.device
    policy.set_training_mode(False)
    head = deterministic_head(policy) or (lambda x: policy._predict(x, deterministic=True))

    def act(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.shape != obs_shape:  # predict's own check and message (a batch would be acted on as one)
            return model.predict(obs, deterministic=True)[0]
        with th.inference_mode():
            action = head(th.as_tensor(obs.reshape((1, *obs_shape)), device=device))
        action = action.cpu().numpy().reshape((-1, *action_shape))
        action = policy.unscale_action(action) if squash else np.clip(action, low, high)
        return action.squeeze(axis=0)

    return act


def run_evaluation(
    model: BaseAlgorithm,
    env: gym.Env,
    protocol: EvaluationProtocol,
    reset_seed: int | None,
    charge: Callable[[int], None] | None = None,
) -> Evaluation:
    """Roll ``model`` out on ``env`` by ``protocol``, charging each transition with ``charge(1)``.

    The first reset is seeded with ``reset_seed`` unless the env is a ``FixedResetSeed`` (it then
    resets to its fixed start every time); later resets continue the env's RNG.
    """
    act = policy_actor(model, protocol.deterministic)
    obs, _ = env.reset(seed=None if has_fixed_reset(env) else reset_seed)
    returns: list[float] = []
    episode_return = 0.0
    steps = 0
    while protocol.eval_episodes is not None or steps < protocol.eval_steps:
        action = act(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        steps += 1
        if charge is not None:
            charge(1)
        episode_return += float(reward)
        if terminated or truncated:
            returns.append(episode_return)
            episode_return = 0.0
            if protocol.eval_episodes is not None and len(returns) >= protocol.eval_episodes:
                break
            obs, _ = env.reset()
    if returns:
        return Evaluation(float(np.mean(returns)), returns, steps)
    return Evaluation(episode_return, [], steps, partial=True)


def measure_pseudo_value(eval_env: Callable[[], gym.Env], n_episodes: int = 10, seed: int = 0) -> float:
    """``v_R``: mean return of a uniformly random policy on the eval env (``random_policy_value``)."""
    from sb3_active.data import random_policy_value

    with isolated_rng():
        return float(random_policy_value(eval_env, n_episodes=n_episodes, seed=seed))


class _StepCounter(gym.Wrapper):
    def __init__(self, env: gym.Env, counter: list[int]) -> None:
        super().__init__(env)
        self._counter = counter

    def step(self, action: Any) -> Any:
        self._counter[0] += 1
        return self.env.step(action)


def pseudo_value_record(eval_env: Callable[[], gym.Env], n_episodes: int = 10, seed: int = 0) -> dict[str, Any]:
    """:func:`measure_pseudo_value` plus what it cost: ``{"value", "transitions", "episodes", "seed"}``.

    ``transitions`` are real env steps outside the budget (see the module docstring).
    """
    counter = [0]
    value = measure_pseudo_value(lambda: _StepCounter(eval_env(), counter), n_episodes, seed)
    return {"value": float(value), "transitions": int(counter[0]), "episodes": int(n_episodes), "seed": int(seed)}
