"""Online data of the fine-tuning phase: termination vs truncation, ReBRAC's next-action
mask, Cal-QL's Monte-Carlo returns-to-go of finished online episodes, the ``mixed``
minimum, ReBRAC's online BC schedule and learning-rate schedules during ``pretrain``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_active.data import OfflineData
from sb3_active.offline import ALGORITHMS, CalQL, OfflineReplayBuffer, ReBRAC

OBS = spaces.Box(-10.0, 10.0, (2,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)
TINY = {"net_arch": [16, 16]}


def offline_data(n: int = 40) -> OfflineData:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n + 1, 2)).astype(np.float32)
    term = np.zeros(n)
    term[4::5] = 1.0
    return OfflineData(
        observations=obs[:-1],
        actions=rng.uniform(-1, 1, (n, 1)),
        rewards=rng.uniform(0, 1, n),
        next_observations=obs[1:],
        terminations=term,
        truncations=np.zeros(n),
        episode_ids=np.repeat(np.arange(n // 5), 5),
        observation_space=OBS,
        action_space=ACT,
        dataset_id="test/online-v0",
    )


def add(
    buffer: OfflineReplayBuffer, k: int, reward: float, terminated: bool = False, truncated: bool = False
):
    """One online transition with observation ``(100 + k, 0)`` (distinct from offline rows), action ``k / 100``."""
    obs = np.array([[5.0 + k / 100, 0.0]], np.float32)
    buffer.add(
        obs,
        obs + 1,
        np.array([[k / 100]], np.float32),
        np.array([reward], np.float32),
        np.array([terminated or truncated]),
        [{"TimeLimit.truncated": truncated}],
    )


def rows_of(batch_obs: th.Tensor) -> np.ndarray:
    return np.rint((batch_obs[:, 0].numpy() - 5.0) * 100).astype(int)


def episodes_buffer(
    gamma: float | None = 0.9, size: int = 50
) -> tuple[OfflineReplayBuffer, dict[int, float]]:
    """Rows 0-2: episode A, terminated; rows 3-4: episode B, truncated; rows 5-6: episode C, running."""
    buffer = OfflineReplayBuffer(size, OBS, ACT, device="cpu", sampling="online")
    if gamma is not None:
        buffer.set_returns_to_go_gamma(gamma)
    rewards = {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0, 4: 5.0, 5: 6.0, 6: 7.0}
    for k, r in rewards.items():
        add(buffer, k, r, terminated=k == 2, truncated=k == 4)
    return buffer, rewards


# ---------------------------------------------------------------------- termination vs truncation
def test_online_done_flag_is_termination_only():
    buffer, _ = episodes_buffer()
    batch = buffer.sample(400)
    rows = rows_of(batch.observations)
    dones = batch.dones[:, 0].numpy()
    assert set(rows) == set(range(7))
    assert (dones[rows == 2] == 1.0).all()  # terminated: no bootstrap
    assert (dones[rows == 4] == 0.0).all()  # truncated by a time limit: bootstrap from s'
    assert (dones[(rows != 2)] == 0.0).all()


# ---------------------------------------------------------------------- ReBRAC's next action online
def test_online_next_action_is_the_logged_successor_and_masked_at_episode_ends():
    buffer, _ = episodes_buffer()
    batch = buffer.sample(400, next_actions=True)
    rows = rows_of(batch.observations)
    mask = batch.next_action_mask[:, 0].numpy()
    nxt = batch.next_actions[:, 0].numpy()
    # episode ends (terminated 2, truncated 4) and the last stored row (6) have no logged successor
    for k in (2, 4, 6):
        assert (mask[rows == k] == 0.0).all(), k
    for k in (0, 1, 3, 5):
        assert (mask[rows == k] == 1.0).all(), k
        np.testing.assert_allclose(nxt[rows == k], (k + 1) / 100, rtol=1e-6)


def test_rebrac_online_critic_penalty_uses_the_mask():
    model = ReBRAC(
        "MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), seed=0, device="cpu", online_critic_bc=True
    )
    buffer, _ = episodes_buffer(gamma=None)
    batch = buffer.sample(64, next_actions=True)
    model._online_phase = True
    target_actions = th.zeros_like(batch.actions)
    next_q = th.zeros_like(batch.rewards)
    value = model._next_value(batch, target_actions, next_q)
    expected = -model.beta_critic * batch.next_actions.square() * batch.next_action_mask
    np.testing.assert_allclose(value.numpy(), expected.numpy(), atol=1e-7)


# ---------------------------------------------------------------------- Cal-QL's online returns-to-go
def test_online_returns_to_go_of_finished_episodes_are_the_discounted_sums():
    buffer, r = episodes_buffer(gamma=0.9)
    batch = buffer.sample(400, returns_to_go_gamma=0.9)
    rows = rows_of(batch.observations)
    rtg = batch.returns_to_go[:, 0].numpy()
    by_hand = {
        0: 1.0 + 0.9 * 2.0 + 0.81 * 3.0,  # episode A (terminated)
        1: 2.0 + 0.9 * 3.0,
        2: 3.0,
        3: 4.0 + 0.9 * 5.0,  # episode B (truncated): the observed return, no bootstrap
        4: 5.0,
    }
    for k, g in by_hand.items():
        np.testing.assert_allclose(rtg[rows == k], g, rtol=1e-6)
    for k in (5, 6):  # episode C still running: no return yet, no bound
        assert np.isneginf(rtg[rows == k]).all()
    add(buffer, 7, 8.0, terminated=True)  # C ends
    np.testing.assert_allclose(
        buffer.returns_to_go[5:8, 0], [6 + 0.9 * 7 + 0.81 * 8, 7 + 0.9 * 8, 8], rtol=1e-6
    )
    assert buffer.n_finished_episodes == 3 and r[0] == 1.0


def test_online_returns_to_go_survive_the_ring_buffer_wrapping():
    buffer = OfflineReplayBuffer(4, OBS, ACT, device="cpu", sampling="online")
    buffer.set_returns_to_go_gamma(0.5)
    for k in range(6):  # one 6-step episode in a 4-row ring: rows hold steps 4, 5, 2, 3
        add(buffer, k, float(k + 1), terminated=k == 5)
    g = [0.0] * 7
    for k in reversed(range(6)):
        g[k] = (k + 1) + 0.5 * g[k + 1]
    np.testing.assert_allclose(buffer.returns_to_go[:, 0], [g[4], g[5], g[2], g[3]], rtol=1e-6)
    add(buffer, 6, 1.0)  # overwrites row 2 with a running episode: no bound there any more
    assert np.isneginf(buffer.returns_to_go[2, 0])


def test_online_returns_to_go_per_env():
    buffer = OfflineReplayBuffer(10, OBS, ACT, device="cpu", n_envs=2, sampling="online")
    buffer.set_returns_to_go_gamma(0.9)
    obs = np.zeros((2, 2), np.float32)
    act = np.zeros((2, 1), np.float32)
    for step, (rew, done) in enumerate([((1, 10), (0, 0)), ((2, 20), (1, 0)), ((3, 30), (0, 1))]):
        buffer.add(obs, obs, act, np.array(rew, np.float32), np.array(done, bool), [{}, {}])
        del step
    np.testing.assert_allclose(buffer.returns_to_go[:2, 0], [1 + 0.9 * 2, 2])
    assert np.isneginf(buffer.returns_to_go[2, 0])
    np.testing.assert_allclose(buffer.returns_to_go[:3, 1], [10 + 0.9 * 20 + 0.81 * 30, 20 + 0.9 * 30, 30])


def test_online_returns_to_go_need_the_discount_to_be_set():
    buffer, _ = episodes_buffer(gamma=None)
    with pytest.raises(ValueError, match="set_returns_to_go_gamma"):
        buffer.sample(4, returns_to_go_gamma=0.9)


class _StepEnv(gym.Env):
    """Five-step episodes (termination), observation = (step, 0), reward = 1 + step."""

    observation_space = OBS
    action_space = ACT

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, 0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        reward = float(self.t)
        return np.array([self.t, 0.0], np.float32), reward, self.t == 5, False, {}


def test_calql_fine_tuning_bounds_online_rows_by_their_returns_to_go():
    model = CalQL("MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), seed=0, device="cpu", n_action_samples=2)
    data = offline_data()  # the model holds the data by weak reference: keep it alive
    model.pretrain(data, 2)
    model.learn(12)  # two finished episodes (rows 0-9) and two rows of a running one
    buffer = model.replay_buffer
    assert buffer.returns_to_go_gamma == model.gamma
    g = [sum(model.gamma**j * (k + 1 + j) for j in range(5 - k)) for k in range(5)]
    np.testing.assert_allclose(buffer.returns_to_go[:10, 0], g + g, rtol=1e-5)
    assert np.isneginf(buffer.returns_to_go[10:12, 0]).all()
    batch = model._sample(buffer.sample, 200)
    online = batch.observations[100:]  # the online half of the mixed batch
    finite = th.isfinite(batch.returns_to_go[100:, 0])
    assert finite.any() and (~finite).any()
    # the bound acts on online rows: Q of the policy actions inside the log-sum-exp is max(Q, G)
    q = th.zeros(2, 200, 3)
    bounded = model._bound_policy_values(q, batch)
    np.testing.assert_allclose(bounded[:, 100:][:, finite].numpy().max(), max(g), rtol=1e-5)
    assert online.shape[0] == 100


# ---------------------------------------------------------------------- mixed minimum
def test_mixed_batches_hold_no_online_row_before_a_finished_episode_or_the_minimum():
    data = offline_data()
    buffer = OfflineReplayBuffer(100, OBS, ACT, device="cpu", sampling="mixed", mixed_min_online=20)
    buffer.attach(data)
    for k in range(5):
        add(buffer, k, 0.0)
        assert (buffer.sample(256).observations[:, 0] < 2.0).all(), "online rows before the minimum"
    add(buffer, 5, 0.0, truncated=True)  # a finished (truncated) episode
    assert (buffer.sample(256).observations[:, 0] > 2.0).sum() == 128
    by_count = OfflineReplayBuffer(100, OBS, ACT, device="cpu", sampling="mixed", mixed_min_online=20)
    by_count.attach(data)
    for k in range(19):
        add(by_count, k, 0.0)
    assert (by_count.sample(256).observations[:, 0] < 2.0).all()
    add(by_count, 19, 0.0)
    assert (by_count.sample(256).observations[:, 0] > 2.0).sum() == 128


def test_mixed_min_online_is_a_model_setting():
    model = ALGORITHMS["calql"](
        "MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), device="cpu", mixed_min_online=7
    )
    assert model.replay_buffer.mixed_min_online == 7
    with pytest.raises(ValueError, match="mixed_min_online"):
        OfflineReplayBuffer(10, OBS, ACT, device="cpu", mixed_min_online=0)


# ---------------------------------------------------------------------- ReBRAC's online schedule
def test_rebrac_online_schedule_decays_actor_bc_to_half_and_drops_critic_bc():
    model = ReBRAC(
        "MlpPolicy",
        _StepEnv(),
        policy_kwargs=dict(TINY),
        seed=0,
        device="cpu",
        online_actor_bc_decay_steps=10,
    )
    data = offline_data()
    model.pretrain(data, 3)
    assert model.n_online_steps == 0
    assert model.bc_coefficients() == (model.beta_actor, model.beta_critic)  # offline: unchanged
    seen = []
    original = model._actor_loss

    def spy(batch, pi):
        seen.append(model.bc_coefficients())
        return original(batch, pi)

    model._actor_loss = spy
    model.learn(12)
    assert model.n_online_steps == 12
    actor_scales = [a / model.beta_actor for a, _ in seen]
    expected = [max(0.5, 1 - k / 10) for k in range(12) if (k + 3 + 1) % 2 == 0]  # policy delay 2
    np.testing.assert_allclose(actor_scales, expected)
    assert all(c == 0.0 for _, c in seen)
    model._online_phase = False
    assert model.bc_coefficients() == (model.beta_actor, model.beta_critic)


# ---------------------------------------------------------------------- learning-rate schedules in pretrain
@pytest.mark.parametrize("name", ["td3bc", "iql", "cql", "awac"])
def test_learning_rate_schedules_move_per_pretraining_step(name):
    model = ALGORITHMS[name](
        "MlpPolicy",
        _StepEnv(),
        policy_kwargs=dict(TINY),
        seed=0,
        device="cpu",
        learning_rate=lambda p: 1e-3 * p,
    )
    lrs = []
    original = model._gradient_step

    def spy(batch):
        lrs.append(model.critic.optimizer.param_groups[0]["lr"])
        return original(batch)

    model._gradient_step = spy
    data = offline_data()
    model.pretrain(data, 4)
    np.testing.assert_allclose(lrs, [1e-3, 0.75e-3, 0.5e-3, 0.25e-3])


def test_iql_paper_recipe_decays_the_actor_rate_by_a_cosine_in_pretraining_only():
    model = ALGORITHMS["iql"](
        "MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), seed=0, device="cpu", recipe="paper"
    )
    lrs = []
    original = model._gradient_step

    def spy(batch):
        lrs.append(model.actor.optimizer.param_groups[0]["lr"])
        return original(batch)

    model._gradient_step = spy
    data = offline_data()
    model.pretrain(data, 4)
    np.testing.assert_allclose(lrs, [3e-4 * 0.5 * (1 + np.cos(np.pi * k / 4)) for k in range(4)])
    returns = data.episode_returns()
    assert model.reward_scale_value == pytest.approx(1000 / (returns.max() - returns.min()))
    lrs.clear()
    model.learn(2)
    np.testing.assert_allclose(lrs, [3e-4, 3e-4])


# ---------------------------------------------------------------------- ReBRAC's paper recipe online
def test_rebrac_paper_recipe_fine_tunes_with_corls_online_rate_and_batch():
    model = ReBRAC("MlpPolicy", _StepEnv(), recipe="paper", policy_kwargs=dict(TINY), seed=0, device="cpu")
    data = offline_data()
    seen: list[tuple[bool, int, float, float]] = []
    original = model._gradient_step

    def spy(batch):
        lrs = (model.critic.optimizer.param_groups[0]["lr"], model.actor.optimizer.param_groups[0]["lr"])
        seen.append((model._online_phase, batch.observations.shape[0], *lrs))
        return original(batch)

    model._gradient_step = spy
    model.pretrain(data, 2)
    model.learn(3)
    assert seen[:2] == [(False, 1024, 1e-3, 1e-3)] * 2  # offline: CORL's hopper-medium lr and batch
    assert seen[2:] == [(True, 256, 3e-4, 3e-4)] * 3  # online: CORL's finetune lr 3e-4, batch 256
    assert model.logger.name_to_value["train/learning_rate"] == 3e-4
    model._online_phase = False
    assert model._optimizer_schedules()[0][1](1.0) == 1e-3  # the offline schedule is untouched


def test_rebrac_budget_decay_spans_the_planned_fine_tuning():
    def decay(**kwargs):
        return ReBRAC("MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), device="cpu",
                      online_actor_bc_decay_steps="budget", **kwargs)

    model = decay()
    with pytest.raises(ValueError, match="fine_tune_horizon"):
        model.bc_decay_steps()
    model.fine_tune_horizon = 300  # planned online transitions
    assert model.bc_decay_steps() == 300
    model.n_online_steps, model._online_phase = 150, True
    np.testing.assert_allclose(model.bc_coefficients()[0], 0.5 * model.beta_actor)  # the floor from H / 2 on
    model.n_online_steps = 30
    np.testing.assert_allclose(model.bc_coefficients()[0], 0.9 * model.beta_actor)
    two_per_step = decay(gradient_steps=2)
    two_per_step.fine_tune_horizon = 300
    assert two_per_step.bc_decay_steps() == 600  # H counts gradient steps: 2 per transition
    every_other = decay(train_freq=2)
    every_other.fine_tune_horizon = 300
    assert every_other.bc_decay_steps() == 150
    first_call = decay(offline_sampling="online")
    first_call.learn(7)  # no planned budget: the first learn() call's
    assert first_call.fine_tune_horizon == 7 and first_call.bc_decay_steps() == 7
    with pytest.raises(ValueError, match="online_actor_bc_decay_steps"):
        ReBRAC("MlpPolicy", _StepEnv(), device="cpu", online_actor_bc_decay_steps="half")


def test_lineage_gives_rebrac_the_runs_planned_fine_tuning():
    from sb3_active.online.recording import record_lineage

    model = ReBRAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(TINY), device="cpu", seed=0, batch_size=16,
                   offline_sampling="online", online_actor_bc_decay_steps="budget")
    record_lineage(model, "Pendulum-v1", n_iterations=3, train_steps=10, eval_steps=200, seed=0)
    # N · train_steps of the run, not the 10 transitions of each learn() call
    assert model.fine_tune_horizon == 30 and model.bc_decay_steps() == 30 and model.n_online_steps == 30


# ---------------------------------------------------------------------- Cal-QL: rows of a running episode
def test_partial_returns_to_go_of_a_running_episode_are_the_sums_so_far():
    buffer = OfflineReplayBuffer(50, OBS, ACT, device="cpu", sampling="online")
    buffer.set_returns_to_go_gamma(0.9, running="partial")
    for k, r in {0: 1.0, 1: 2.0, 2: 3.0, 3: 4.0, 4: 5.0}.items():
        add(buffer, k, r, terminated=k == 2)
        if k == 1:  # episode A running: d3rlpy's partial sums
            np.testing.assert_allclose(buffer.returns_to_go[:2, 0], [1 + 0.9 * 2, 2], rtol=1e-6)
    np.testing.assert_allclose(buffer.returns_to_go[:3, 0], [1 + 0.9 * 2 + 0.81 * 3, 2 + 0.9 * 3, 3], rtol=1e-6)
    np.testing.assert_allclose(buffer.returns_to_go[3:5, 0], [4 + 0.9 * 5, 5], rtol=1e-6)  # B running
    batch = buffer.sample(200, returns_to_go_gamma=0.9)
    assert th.isfinite(batch.returns_to_go).all()  # every online row is bounded
    with pytest.raises(ValueError, match="running returns-to-go"):
        buffer.set_returns_to_go_gamma(0.9, running="bootstrap")


def test_calql_running_returns_to_go_switch():
    default = CalQL("MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), device="cpu", n_action_samples=2)
    assert default.replay_buffer.running_returns_to_go == "none"
    model = CalQL("MlpPolicy", _StepEnv(), policy_kwargs=dict(TINY), seed=0, device="cpu", n_action_samples=2,
                  running_returns_to_go="partial")
    data = offline_data()
    model.pretrain(data, 2)
    model.learn(12)  # two finished episodes (rows 0-9) and two rows (rewards 1, 2) of a running one
    np.testing.assert_allclose(model.replay_buffer.returns_to_go[10:12, 0], [1 + model.gamma * 2, 2], rtol=1e-6)
    with pytest.raises(ValueError, match="running_returns_to_go"):
        CalQL("MlpPolicy", _StepEnv(), device="cpu", running_returns_to_go="bootstrap")
