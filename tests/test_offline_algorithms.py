"""The six offline algorithms for real: a contextual bandit they must solve from data,
pretrain -> save -> load -> learn -> save, one shared copy of the offline data,
observation normalisation, logging, callbacks, stock SB3 models through ``pretrain``.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active.data import DatasetError, OfflineData
from sb3_active.offline import (
    ALGORITHMS,
    AWAC,
    CQL,
    IQL,
    TD3BC,
    CalQL,
    OfflineReplayBuffer,
    ReBRAC,
    pretrain,
    set_offline_data,
)

OURS = ["td3bc", "rebrac", "iql", "cql", "calql", "awac"]
TINY = {"net_arch": [32, 32]}


def best_action(obs: np.ndarray) -> np.ndarray:
    """The bandit's optimal action ``a*(s) = 0.3 s_0`` (inside the data's support)."""
    return 0.3 * obs[..., :1]


class ContextualBandit(gym.Env):
    """One-step task: context ``s ~ U[-1, 1]^2``, reward ``1 - 4 (a - 0.3 s_0)^2``, then done."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs, {}

    def step(self, action):
        reward = 1.0 - 4.0 * float((np.asarray(action).reshape(-1)[0] - best_action(self._obs)[0]) ** 2)
        return self._obs, reward, True, False, {}


def bandit_data(n: int = 2000, seed: int = 0) -> OfflineData:
    """Half the rows near the best action, half uniform in [-1, -0.4]; actions above 0.4 never appear,
    so a critic that extrapolates could believe in them."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    good = rng.random(n) < 0.5
    actions = np.where(
        good[:, None],
        np.clip(best_action(obs) + rng.normal(0, 0.05, (n, 1)), -1, 1),
        rng.uniform(-1.0, -0.4, (n, 1)),
    ).astype(np.float32)
    rewards = 1.0 - 4.0 * (actions[:, 0] - best_action(obs)[:, 0]) ** 2
    return OfflineData(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=obs,
        terminations=np.ones(n),
        truncations=np.zeros(n),
        episode_ids=np.arange(n),
        observation_space=ContextualBandit.observation_space,
        action_space=ContextualBandit.action_space,
        dataset_id="test/bandit-v0",
    )


def chain_data(n_episodes: int = 20, length: int = 10, seed: int = 0) -> OfflineData:
    """Multi-step episodes with distinctive observations (for sharing / next-action / rtg tests)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    obs = rng.uniform(-1, 1, (n + 1, 2)).astype(np.float32)
    term = np.zeros(n)
    term[length - 1 :: length] = 1.0
    return OfflineData(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, 1)),
        rewards=rng.uniform(0, 1, n),
        next_observations=obs[1:],
        terminations=term,
        truncations=np.zeros(n),
        episode_ids=np.repeat(np.arange(n_episodes), length),
        observation_space=ContextualBandit.observation_space,
        action_space=ContextualBandit.action_space,
        dataset_id="test/chain-v0",
    )


# per-algorithm settings of the bandit test: small nets, few steps, larger lr
BANDIT_KWARGS: dict[str, dict] = {
    "td3bc": {"learning_rate": 1e-3, "batch_size": 128},
    # ReBRAC's default beta_actor (0.001) is tuned for D4RL-size data; this 2000-row bandit needs more BC
    "rebrac": {"learning_rate": 1e-3, "batch_size": 256, "beta_actor": 1.0},
    "iql": {"learning_rate": 1e-3, "batch_size": 128},
    "cql": {"learning_rate": 1e-3, "actor_learning_rate": 1e-3, "batch_size": 128, "n_action_samples": 4},
    "calql": {"learning_rate": 1e-3, "actor_learning_rate": 1e-3, "batch_size": 128, "n_action_samples": 4},
    "awac": {"learning_rate": 1e-3, "batch_size": 256},
}


# CQL's 3K extra actions per state make its steps the slowest: fewer of them
BANDIT_STEPS = {"cql": 800, "calql": 800}


def make(name: str, env: gym.Env | None = None, **kwargs):
    kwargs = {"policy_kwargs": dict(TINY), "seed": 0, "device": "cpu", "buffer_size": 1000, **kwargs}
    return ALGORITHMS[name]("MlpPolicy", env or ContextualBandit(), **kwargs)


@pytest.fixture(scope="module")
def data() -> OfflineData:
    return bandit_data()


# ---------------------------------------------------------------------- the bandit
@pytest.mark.parametrize("name", OURS)
def test_pretrained_policy_picks_the_best_in_data_action(name, data):
    model = make(name, **BANDIT_KWARGS[name])
    model.pretrain(data, gradient_steps=BANDIT_STEPS.get(name, 1500))
    contexts = np.random.default_rng(1).uniform(-1, 1, (200, 2)).astype(np.float32)
    actions, _ = model.predict(contexts, deterministic=True)
    error = np.abs(actions - best_action(contexts))
    # the data's best action is within 0.05; out-of-data actions (> 0.4) are far worse
    assert error.mean() < 0.15, f"{name}: mean |a - a*| = {error.mean():.3f}"
    assert actions.max() < 0.6, f"{name} chose an out-of-data action {actions.max():.2f}"


# ---------------------------------------------------------------------- persistence and fine-tuning
@pytest.mark.parametrize("name", OURS)
def test_pretrain_save_load_learn_save(name, data, tmp_path):
    model = make(name, normalize_observations=True)
    model.pretrain(data, gradient_steps=30)
    contexts = np.random.default_rng(2).uniform(-1, 1, (8, 2)).astype(np.float32)
    before, _ = model.predict(contexts, deterministic=True)
    model.save(tmp_path / "model.zip")

    loaded = ALGORITHMS[name].load(tmp_path / "model.zip", env=ContextualBandit(), device="cpu")
    after, _ = loaded.predict(contexts, deterministic=True)
    np.testing.assert_allclose(before, after, atol=1e-6)
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key
    opt_before = model.critic.optimizer.state_dict()["state"]
    opt_after = loaded.critic.optimizer.state_dict()["state"]
    assert opt_before.keys() == opt_after.keys() and len(opt_after) > 0
    for k in opt_before:
        assert th.equal(opt_before[k]["exp_avg"], opt_after[k]["exp_avg"])
    assert loaded.batch_size == model.batch_size and loaded.offline_sampling == model.offline_sampling
    assert loaded.n_pretrain_steps == 30
    assert bool(loaded.policy.obs_stats_set) and th.equal(loaded.policy.obs_mean, model.policy.obs_mean)

    # the offline data is not saved: fine-tuning asks for it, by name, before spending anything
    assert loaded.offline_data is None
    with pytest.raises(ValueError, match="set_offline_data"):
        loaded.learn(10)
    loaded.set_offline_data(data)
    loaded.learn(40)
    assert loaded.num_timesteps == 40 and loaded.replay_buffer.online_size == 40
    loaded.save(tmp_path / "tuned.zip")
    again = ALGORITHMS[name].load(tmp_path / "tuned.zip", device="cpu")
    np.testing.assert_allclose(
        loaded.predict(contexts, deterministic=True)[0],
        again.predict(contexts, deterministic=True)[0],
        atol=1e-6,
    )


def test_exploration_noise_only_for_the_deterministic_policies():
    for name in OURS:
        model = make(name)
        has_noise = model.action_noise is not None
        assert has_noise == (name in ("td3bc", "rebrac")), name


def test_fine_tuning_data_follows_each_method():
    expected = {
        "td3bc": "union",
        "rebrac": "mixed",
        "iql": "union",
        "cql": "union",
        "calql": "mixed",
        "awac": "union",
    }
    for name, mode in expected.items():
        model = make(name)
        assert model.offline_sampling == mode and model.replay_buffer.sampling == mode, name


def test_defaults_are_d3rlpys():
    env = ContextualBandit()
    assert (TD3BC("MlpPolicy", env).batch_size, TD3BC("MlpPolicy", env).learning_rate) == (256, 3e-4)
    rebrac = ReBRAC("MlpPolicy", env)
    assert (rebrac.batch_size, rebrac.learning_rate, rebrac.beta_actor, rebrac.beta_critic) == (
        1024,
        1e-3,
        0.001,
        0.01,
    )
    # d3rlpy's ReBRAC uses its default encoder: 2 x 256, no LayerNorm (the paper's LN is recipe="paper")
    assert not rebrac.critic.q_net.layer_norm
    paper = ReBRAC("MlpPolicy", env, recipe="paper")
    assert paper.critic.q_net.layer_norm and paper.policy.net_arch == [256, 256, 256]
    iql = IQL("MlpPolicy", env)
    assert (iql.batch_size, iql.learning_rate, iql.expectile, iql.beta, iql.max_weight) == (
        256,
        3e-4,
        0.7,
        3.0,
        100.0,
    )
    for cls in (CQL, CalQL):
        m = cls("MlpPolicy", env)
        assert (m.batch_size, m.learning_rate, m.actor_learning_rate, m.conservative_weight) == (
            256,
            3e-4,
            1e-4,
            5.0,
        )
        assert (
            m.n_action_samples == 10 and m.actor.optimizer.param_groups[0]["lr"] == 3e-4
        )  # set at train time
    awac = AWAC("MlpPolicy", env)
    assert (awac.batch_size, awac.learning_rate, awac.lam) == (1024, 3e-4, 1.0)
    for m in (rebrac, iql, awac):
        assert m.policy.net_arch == [256, 256]


def test_actor_learning_rate_is_applied_separately(data):
    model = make("cql", learning_rate=3e-4, actor_learning_rate=1e-4)
    model.pretrain(data, gradient_steps=2)
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)


# ---------------------------------------------------------------------- one shared copy of the data
def test_offline_data_is_shared_by_reference_and_never_saved(tmp_path):
    data = chain_data()
    models = [make(name) for name in OURS]
    for m in models:
        m.set_offline_data(data)
    views = [m.replay_buffer.offline for m in models]
    assert all(v is views[0] for v in views)  # one set of views for every model
    assert np.shares_memory(views[0].observations.numpy(), data.observations)
    assert np.shares_memory(views[0].actions.numpy(), data.actions)
    assert all(m.offline_data is data for m in models)
    # the model's own buffer holds no offline transition
    assert models[0].replay_buffer.online_size == 0

    marker = data.observations[:8].tobytes()
    for m in models[:2]:
        m.pretrain(data, gradient_steps=2)
        m.save(tmp_path / "m.zip")
        m.save_replay_buffer(tmp_path / "rb.pkl")
        with zipfile.ZipFile(tmp_path / "m.zip") as archive:
            for member in archive.namelist():
                assert marker not in archive.read(member), member
        assert marker not in (tmp_path / "rb.pkl").read_bytes()


def test_replay_buffer_round_trip_keeps_online_transitions_and_offline_reference(tmp_path, data):
    model = make("iql")
    model.pretrain(data, 2)
    model.learn(25)
    model.save_replay_buffer(tmp_path / "rb.pkl")
    other = make("iql")
    other.set_offline_data(data)
    other.load_replay_buffer(tmp_path / "rb.pkl")
    assert other.replay_buffer.online_size == 25 and other.offline_data is data
    np.testing.assert_array_equal(
        other.replay_buffer.observations[:25], model.replay_buffer.observations[:25]
    )


# ---------------------------------------------------------------------- the buffer's sampling modes
def _filled_buffer(sampling: str) -> OfflineReplayBuffer:
    data = chain_data()
    buffer = OfflineReplayBuffer(
        100, data.observation_space, data.action_space, device="cpu", sampling=sampling, mixed_min_online=100
    )
    buffer.attach(data)
    for _ in range(100):  # online observations are all 5.0, offline ones lie in [-1, 1]
        obs = np.full((1, 2), 5.0, np.float32)
        buffer.add(obs, obs, np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    return buffer


def test_sampling_modes_mix_offline_and_online_as_documented():
    n_offline = 200
    online_rows = {}
    for mode in ("union", "mixed", "online"):
        buffer = _filled_buffer(mode)
        batch = buffer.sample(1000)
        online_rows[mode] = int((batch.observations[:, 0] == 5.0).sum())
    assert online_rows["online"] == 1000
    assert online_rows["mixed"] == 500
    expected = 1000 * 100 / (100 + n_offline)
    assert abs(online_rows["union"] - expected) < 60


def test_next_actions_and_returns_to_go_of_offline_rows():
    data = chain_data(n_episodes=3, length=4)
    buffer = OfflineReplayBuffer(10, data.observation_space, data.action_space, device="cpu")
    buffer.attach(data)
    batch = buffer.sample_offline(200, returns_to_go_gamma=0.9, next_actions=True)
    rtg = data.returns_to_go(0.9)
    for row in range(200):
        k = int(np.flatnonzero((data.observations == batch.observations[row].numpy()).all(1))[0])
        assert batch.returns_to_go[row, 0].item() == pytest.approx(rtg[k])
        last = k % 4 == 3
        assert batch.next_action_mask[row, 0].item() == (0.0 if last else 1.0)
        if not last:
            assert batch.next_actions[row, 0].item() == pytest.approx(data.actions[k + 1, 0])
    # online rows of an episode still running carry no Monte-Carlo return yet (no bound)
    buffer = _filled_buffer("online")
    buffer.set_returns_to_go_gamma(0.9)
    online = buffer.sample(10, returns_to_go_gamma=0.9, next_actions=True)
    assert th.isneginf(online.returns_to_go).all()


# ---------------------------------------------------------------------- the return-to-go bound
def test_return_to_go_bound_only_in_calql():
    assert CalQL._needs_returns_to_go and not CQL._needs_returns_to_go
    assert not any(ALGORITHMS[n]._needs_returns_to_go for n in ("td3bc", "rebrac", "iql", "awac"))
    # rewards of 50 per step: G >> Q of a fresh critic, so the bound dominates Cal-QL's log-sum-exp only
    base = chain_data()
    rich = OfflineData(
        **{
            k: getattr(base, k)
            for k in ("observations", "actions", "next_observations", "terminations", "truncations")
        },
        rewards=np.full(base.n_transitions, 50.0),
        episode_ids=base.episode_ids,
        observation_space=base.observation_space,
        action_space=base.action_space,
    )
    gaps = {}
    for cls in (CQL, CalQL):
        model = cls(
            "MlpPolicy",
            ContextualBandit(),
            policy_kwargs=dict(TINY),
            seed=0,
            device="cpu",
            alpha_learning_rate=0,
        )
        model.set_offline_data(rich)
        batch = model._sample(model.replay_buffer.sample_offline, 64)
        assert (batch.returns_to_go is not None) == (cls is CalQL)
        gaps[cls] = model._gradient_step(batch)["conservative_loss"].item()
    # without the bound the gap is around 0 - alpha_threshold; with it, around G (>= 50)
    assert gaps[CQL] < 0
    assert gaps[CalQL] > 100


def test_calql_fine_tuning_bounds_online_rows_of_finished_episodes(data):
    model = make("calql")
    model.pretrain(data, 2)
    model.learn(20)  # one-step bandit episodes: every online episode has ended
    batch = model._sample(model.replay_buffer.sample, 64)
    assert th.isfinite(batch.returns_to_go).all()
    online = batch.observations[32:]  # the online half of the 50/50 batch: G = r (one step)
    rows = [
        int(np.flatnonzero((model.replay_buffer.observations[:20, 0] == o.numpy()).all(1))[0]) for o in online
    ]
    np.testing.assert_allclose(
        batch.returns_to_go[32:, 0].numpy(), model.replay_buffer.rewards[rows, 0], rtol=1e-6
    )


# ---------------------------------------------------------------------- normalisation, logging, callbacks
def test_observation_normalisation_is_applied_in_predict(data):
    model = make("td3bc", normalize_observations=True)
    model.pretrain(data, 5)
    mean, std = data.observation_statistics()
    np.testing.assert_allclose(model.policy.obs_mean.numpy(), mean)
    np.testing.assert_allclose(model.policy.obs_std.numpy(), std)
    obs = data.observations[:4]
    with th.no_grad():
        expected = model.actor.mu((th.as_tensor(obs) - model.policy.obs_mean) / model.policy.obs_std).numpy()
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], expected, atol=1e-6)
    plain = make("td3bc")
    plain.pretrain(data, 1)
    assert not plain.policy.normalize_observations and not bool(plain.policy.obs_stats_set)


def test_pretrain_logs_losses_to_tensorboard(tmp_path, data):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = make("iql", tensorboard_log=str(tmp_path))
    model.pretrain(data, gradient_steps=20, log_interval=10)
    runs = list(tmp_path.glob("IQL_pretrain_*"))
    assert len(runs) == 1
    events = EventAccumulator(str(runs[0]))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"pretrain/critic_loss", "pretrain/value_loss", "pretrain/actor_loss"} <= tags
    assert [e.step for e in events.Scalars("pretrain/critic_loss")] == [10, 20]


def test_pretrain_callback_can_stop_early(data):
    class StopAfter(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 7

    model = make("awac")
    model.pretrain(data, gradient_steps=100, callback=StopAfter())
    assert model.n_pretrain_steps == 7


def test_pretrain_accepts_a_dataset_id(monkeypatch, data):
    import sb3_active.data as data_layer

    monkeypatch.setattr(data_layer, "load_dataset", lambda dataset_id, **_: data, raising=False)
    model = make("td3bc")
    model.pretrain("test/bandit-v0", gradient_steps=2)
    assert model.offline_data is data


def test_space_mismatch_is_one_clear_error(data):
    class Wide(ContextualBandit):
        observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)

    with pytest.raises(DatasetError, match="make_env"):
        make("iql", env=Wide()).pretrain(data, 1)


# ---------------------------------------------------------------------- stock SB3 / sb3-contrib models
@pytest.mark.parametrize("name", ["sac", "td3", "tqc", "crossq"])
def test_stock_models_pretrain_through_the_shared_buffer(name, data, tmp_path):
    model = ALGORITHMS[name](
        "MlpPolicy",
        ContextualBandit(),
        policy_kwargs=dict(TINY),
        buffer_size=500,
        seed=0,
        device="cpu",
        learning_starts=0,
        batch_size=32,
    )
    before = [p.detach().clone() for p in model.policy.parameters()]
    pretrain(model, data, gradient_steps=20)
    assert isinstance(model.replay_buffer, OfflineReplayBuffer) and model.replay_buffer.offline_data is data
    assert model.replay_buffer.online_size == 0  # nothing copied
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    model.learn(10)
    assert model.replay_buffer.online_size == 10
    model.save(tmp_path / "stock.zip")
    loaded = ALGORITHMS[name].load(tmp_path / "stock.zip", env=ContextualBandit(), device="cpu")
    assert isinstance(loaded.replay_buffer, OfflineReplayBuffer) and loaded.replay_buffer.offline_data is None
    set_offline_data(loaded, data)
    loaded.learn(5)


def test_pretrain_refuses_non_off_policy_models(data):
    from stable_baselines3 import PPO

    with pytest.raises(TypeError, match="off-policy"):
        pretrain(PPO("MlpPolicy", ContextualBandit(), device="cpu"), data, 1)


def test_model_file_is_small(tmp_path, data):
    model = make("cql")
    model.pretrain(data, 1)
    model.save(tmp_path / "cql.zip")
    with zipfile.ZipFile(tmp_path / "cql.zip") as archive:
        names = set(archive.namelist())
    assert {"policy.pth", "actor.optimizer.pth", "critic.optimizer.pth", "alpha_optimizer.pth"} <= names
    assert "pytorch_variables.pth" in names
    buf = io.BytesIO(Path(tmp_path / "cql.zip").read_bytes())
    assert len(buf.getvalue()) < 200_000


def test_a_model_keeps_the_dataset_it_was_pretrained_from_by_id_alive():
    """Pretraining from a dataset id that nobody else holds: the model's buffer keeps the loaded
    data alive (the shared tensors hold it only weakly), so it stays usable after garbage collection."""
    import gc

    from sb3_active.data import collect

    collect("Pendulum-v1", "random", 300, "test/pendulum/keepalive-v0", seed=0, max_episode_steps=100,
            overwrite=True)
    model = CalQL("MlpPolicy", gym.make("Pendulum-v1", max_episode_steps=100), batch_size=16,
                  policy_kwargs={"net_arch": [8, 8]}, learning_starts=0, seed=0)
    model.pretrain("test/pendulum/keepalive-v0", gradient_steps=2)
    gc.collect()
    data = model.replay_buffer.offline_data
    assert data is not None and data.n_transitions == 300
    model.learn(20)
