"""The evaluation's action path (``online.evaluation.policy_actor``) gives ``model.predict``'s actions bit for bit,
for SB3's stock off-policy models and every offline algorithm, and falls back to ``predict`` where it cannot
(issue 22: an evaluation costs about 3× a bare env step through ``predict``)."""

from __future__ import annotations

import inspect
from unittest import mock

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG, SAC, TD3

from sb3_active.offline import AWAC, CQL, IQL, TD3BC, CalQL, ReBRAC
from sb3_active.online.deterministic_head import deterministic_head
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


TQC_CROSSQ = pytest.importorskip("sb3_contrib")
HEADED = [*ALGOS, TQC_CROSSQ.TQC]


def _with_statistics(model, seed: int = 0):
    """Offline policies normalise observations by their dataset's statistics: non-trivial ones here."""
    policy = model.policy
    if hasattr(policy, "set_observation_statistics"):
        rng = np.random.default_rng(seed)
        dim = model.observation_space.shape[0]
        policy.set_observation_statistics(rng.normal(size=dim), rng.uniform(0.5, 2.0, size=dim))
    return model


def _equal_on_observations(model, head, n: int = 200) -> None:
    policy = model.policy
    policy.set_training_mode(False)
    rng = np.random.default_rng(1)
    obs = th.as_tensor(rng.uniform(-3.0, 3.0, size=(n, *model.observation_space.shape)))  # float64, as envs give
    with th.inference_mode():
        assert th.equal(head(obs), policy._predict(obs, deterministic=True))  # a batch
        for row in obs:
            one = row.reshape(1, -1)
            fast, slow = head(one), policy._predict(one, deterministic=True)
            assert fast.dtype == slow.dtype and th.equal(fast, slow)


@pytest.mark.parametrize("activation", [th.nn.ReLU, th.nn.Tanh, th.nn.ELU, th.nn.LeakyReLU], ids=lambda a: a.__name__)
@pytest.mark.parametrize("cls", HEADED, ids=lambda c: c.__name__)
def test_the_deterministic_head_is_predicts_arithmetic_bit_for_bit(cls, activation) -> None:
    offline = "normalize_observations" in inspect.signature(cls).parameters  # TD3+BC's normalisation, on
    model = _with_statistics(cls("MlpPolicy", gym.make("Pendulum-v1"), seed=3,
                                 policy_kwargs={"net_arch": [16, 16], "activation_fn": activation},
                                 **({"normalize_observations": True} if offline else {})))
    assert getattr(model.policy, "normalize_observations", False) == offline
    head = deterministic_head(model.policy)
    assert head is not None, f"{cls.__name__} with {activation.__name__} should take the lean path"
    _equal_on_observations(model, head)


def test_the_head_follows_weights_loaded_in_place() -> None:
    model, other = _model(IQL), _with_statistics(_model(IQL), seed=5)
    head = deterministic_head(model.policy)
    model.policy.load_state_dict(other.policy.state_dict())  # copies into the same tensors, as set_parameters does
    _equal_on_observations(model, head)
    with th.inference_mode():
        x = th.zeros(1, 3)
        assert th.equal(head(x), other.policy._predict(x, deterministic=True))


def test_the_head_is_none_where_predict_may_do_something_else() -> None:
    from sb3_contrib import CrossQ

    class Subclassed(type(_model(SAC).policy)):
        pass

    assert deterministic_head(_model(SAC, "Pendulum-v1").policy) is not None
    assert deterministic_head(CrossQ("MlpPolicy", gym.make("Pendulum-v1"), seed=0).policy) is None  # batch renorm
    assert deterministic_head(SAC("MlpPolicy", gym.make("Pendulum-v1"), use_sde=True, seed=0).policy) is None
    assert deterministic_head(SAC(Subclassed, gym.make("Pendulum-v1"), seed=0).policy) is None
    silu = SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"activation_fn": th.nn.SiLU}, seed=0)
    assert deterministic_head(silu.policy) is None  # a layer the chain does not know
    hooked = _model(TD3BC)
    handle = hooked.policy.actor.mu[0].register_forward_hook(lambda module, args, out: out * 2)
    assert deterministic_head(hooked.policy) is None
    handle.remove()
    assert deterministic_head(hooked.policy) is not None
    handle = th.nn.modules.module.register_module_forward_hook(lambda module, args, out: None)
    try:
        assert deterministic_head(hooked.policy) is None
    finally:
        handle.remove()
    # and the evaluation then acts through _predict, with predict's actions
    model = SAC(Subclassed, gym.make("Pendulum-v1"), seed=0)
    obs = np.ones(3, dtype=np.float32)
    assert np.array_equal(policy_actor(model, True)(obs), model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("where", ["log_std", "mu", "latent_pi"])
@pytest.mark.parametrize("cls", [SAC, CalQL], ids=lambda c: c.__name__)
def test_a_nan_policy_gets_predicts_own_error(cls, where) -> None:
    """``predict`` of a SAC-style policy fails on NaN (``Normal``'s argument check); the lean path as well."""
    model = _model(cls)
    layer = getattr(model.policy.actor, where)
    with th.no_grad():
        (layer[0] if isinstance(layer, th.nn.Sequential) else layer).bias[0] = float("nan")
    obs = np.zeros(3, dtype=np.float32)
    with pytest.raises(ValueError) as slow:
        model.predict(obs, deterministic=True)
    with pytest.raises(ValueError) as fast:
        policy_actor(model, True)(obs)
    assert str(fast.value) == str(slow.value)


@pytest.mark.parametrize("name", ["iql", "awac", "calql", "td3bc"])
def test_a_recorded_lineage_is_the_same_with_and_without_the_head(name) -> None:
    """The values a lineage records (evaluations after fine-tuning, observation normalisation from the dataset)
    are those of the ``_predict`` path bit for bit: banks recorded before the head still reproduce."""
    from sb3_active.online.recording import record_lineage
    from tests.test_active_offline import random_dataset
    from tests.test_recording_checkpoint import ALGOS as RECORDED
    from tests.test_recording_checkpoint import pendulum

    data = random_dataset(5)
    cls, extra = RECORDED[name]

    def model():
        m = cls("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, buffer_size=2000, batch_size=16,
                learning_starts=5, seed=2, device="cpu", normalize_observations=True, **extra)
        m.pretrain(data, gradient_steps=5)
        assert deterministic_head(m.policy) is not None
        return m

    settings = {"n_iterations": 3, "train_steps": 30, "eval_steps": 120, "seed": 3}
    lean = record_lineage(model(), pendulum, **settings)
    with mock.patch("sb3_active.online.evaluation.deterministic_head", lambda policy: None):
        through_predict = record_lineage(model(), pendulum, **settings)
    np.testing.assert_array_equal(lean.values, through_predict.values)
    assert len(set(lean.values.tolist())) > 1  # the lineage moved: the comparison is not of constants
