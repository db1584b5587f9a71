"""The evaluation's action path (``online.evaluation.policy_actor``) gives ``model.predict``'s actions bit for bit,
for SB3's stock off-policy models and every offline algorithm, and falls back to ``predict`` where it cannot
(issue 22: an evaluation costs about 3× a bare env step through ``predict``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DDPG, SAC, TD3

from sb3_active.offline import AWAC, CQL, IQL, TD3BC, CalQL, ReBRAC
from sb3_active.online.evaluation import EvaluationProtocol, policy_actor, run_evaluation

ALGOS = [SAC, TD3, DDPG, TD3BC, ReBRAC, IQL, CQL, CalQL, AWAC]


def _model(cls, env_id: str = "Pendulum-v1"):
    return cls("MlpPolicy", gym.make(env_id), policy_kwargs={"net_arch": [16, 16]}, seed=3)


@pytest.mark.parametrize("cls", ALGOS, ids=lambda c: c.__name__)
def test_the_actor_gives_predicts_actions_bit_for_bit(cls) -> None:
    model = _model(cls)
    act = policy_actor(model, deterministic=True)
    rng = np.random.default_rng(0)
    space = model.observation_space
    for obs in rng.uniform(-3.0, 3.0, size=(200, *space.shape)).astype(space.dtype):
        fast = act(obs)
        slow, _ = model.predict(obs, deterministic=True)
        assert fast.dtype == slow.dtype and fast.shape == slow.shape == model.action_space.shape
        assert np.array_equal(fast, slow)
    model.policy.set_training_mode(True)  # a training step leaves the policy in training mode
    assert np.array_equal(policy_actor(model, True)(obs), model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("cls", [SAC, TD3BC], ids=lambda c: c.__name__)
def test_an_evaluation_returns_what_the_predict_loop_returned(cls) -> None:
    """The whole rollout (InvertedPendulum: a float64 observation, a bounded action) is the old loop's."""
    model = _model(cls, "InvertedPendulum-v5")
    env = gym.make("InvertedPendulum-v5")
    got = run_evaluation(model, env, EvaluationProtocol(300, None, True), reset_seed=7)
    obs, _ = env.reset(seed=7)
    returns, total, steps = [], 0.0, 0
    while steps < 300:
        obs, reward, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
        steps, total = steps + 1, total + float(reward)
        if terminated or truncated:
            returns.append(total)
            total = 0.0
            obs, _ = env.reset()
    assert got.returns == returns and got.transitions == 300


def test_it_is_predict_itself_where_predict_does_more() -> None:
    model = _model(SAC)
    calls = []
    original = model.predict

    def counted(obs, *args, **kwargs):
        calls.append(obs)
        return original(obs, *args, **kwargs)

    obs = np.zeros(model.observation_space.shape, dtype=np.float32)
    stochastic = policy_actor(model, deterministic=False)  # torch's RNG draws: predict's own path
    model.predict = counted
    stochastic(obs)
    assert len(calls) == 1

    class Custom(SAC):
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            calls.append(observation)
            return super().predict(observation, state, episode_start, deterministic)

    custom = _model(Custom)
    policy_actor(custom, True)(obs)
    assert len(calls) == 2
    with pytest.raises(ValueError, match="Unexpected observation shape"):  # predict's own message for a bad shape
        policy_actor(_model(SAC), True)(np.zeros(5, dtype=np.float32))
