"""The ``recipe=`` switch: d3rlpy 2.x defaults, or each paper's own setting one argument away."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_active.offline import ALGORITHMS, AWAC, CQL, IQL, TD3BC, CalQL, ReBRAC
from sb3_active.offline.recipes import RECIPES


class _Env(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, True, False, {}


def test_default_recipe_is_d3rlpys():
    env = _Env()
    assert not TD3BC("MlpPolicy", env).normalize_observations
    rebrac = ReBRAC("MlpPolicy", env)
    assert not rebrac.critic.q_net.layer_norm and rebrac.policy.net_arch == [256, 256]
    assert (rebrac.online_actor_bc_min_scale, rebrac.online_critic_bc) == (0.5, False)
    assert not rebrac.normalize_observations and (rebrac.beta_actor, rebrac.beta_critic) == (0.001, 0.01)
    assert (rebrac.online_learning_rate, rebrac.online_batch_size, rebrac.exploration_noise) == (None, None, 0.1)
    assert rebrac.online_actor_bc_decay_steps == 1_000_000 and rebrac.bc_decay_steps() == 1_000_000
    assert CalQL("MlpPolicy", env).running_returns_to_go == "none"
    iql = IQL("MlpPolicy", env)
    assert (iql.reward_scale, iql.actor_lr_decay) == (1.0, "none")
    for cls in (CQL, CalQL):
        m = cls("MlpPolicy", env)
        assert (m.backup, m.alpha_learning_rate, m.alpha_threshold, m.initial_alpha) == (
            "deterministic",
            1e-4,
            10.0,
            1.0,
        )
    awac = AWAC("MlpPolicy", env)
    assert awac.soft_backup and awac.recipe == "d3rlpy"


def test_paper_recipe_changes_what_the_table_says():
    env = _Env()
    assert TD3BC("MlpPolicy", env, recipe="paper").normalize_observations
    rebrac = ReBRAC("MlpPolicy", env, recipe="paper")
    assert rebrac.critic.q_net.layer_norm and rebrac.policy.net_arch == [256, 256, 256]
    # CORL configs/offline/rebrac/hopper/medium_v2.yaml + d3rlpy's observation scaler
    assert rebrac.normalize_observations and (rebrac.beta_actor, rebrac.beta_critic) == (0.01, 0.01)
    assert (rebrac.learning_rate, rebrac.batch_size) == (1e-3, 1024)  # offline: unchanged
    # CORL algorithms/finetune/rebrac.py: lr 3e-4, batch 256, no exploration noise, decay over the budget
    assert (rebrac.online_learning_rate, rebrac.online_batch_size) == (3e-4, 256)
    assert rebrac.exploration_noise == 0.0 and rebrac.action_noise is None
    assert rebrac.online_actor_bc_decay_steps == "budget"
    iql = IQL("MlpPolicy", env, recipe="paper")
    assert (iql.reward_scale, iql.actor_lr_decay) == ("return_range", "cosine")
    for cls in (CQL, CalQL):
        m = cls("MlpPolicy", env, recipe="paper")
        assert (m.backup, m.alpha_optimizer) == ("sampled", None)
        assert m.recipe == "paper"
    assert not AWAC("MlpPolicy", env, recipe="paper").soft_backup
    assert set(RECIPES) == {"td3bc", "rebrac", "iql", "cql", "calql", "awac"}


def test_explicit_arguments_win_over_the_recipe():
    env = _Env()
    rebrac = ReBRAC("MlpPolicy", env, recipe="paper", policy_kwargs={"net_arch": [32, 32]})
    assert rebrac.policy.net_arch == [32, 32] and rebrac.critic.q_net.layer_norm  # merged key by key
    assert CQL("MlpPolicy", env, recipe="paper", backup="max").backup == "max"
    assert (
        TD3BC("MlpPolicy", env, recipe="paper", normalize_observations=False).normalize_observations is False
    )


def test_unknown_recipe_and_backup_are_clear_errors():
    with pytest.raises(ValueError, match="Unknown recipe 'cleanrl'"):
        IQL("MlpPolicy", _Env(), recipe="cleanrl")
    with pytest.raises(ValueError, match="Unknown backup"):
        CQL("MlpPolicy", _Env(), backup="soft")


@pytest.mark.parametrize("name", ["rebrac", "calql", "iql"])
def test_recipe_survives_save_and_load(name, tmp_path):
    model = ALGORITHMS[name](
        "MlpPolicy", _Env(), recipe="paper", policy_kwargs={"net_arch": [8, 8]}, device="cpu"
    )
    model.save(tmp_path / "m.zip")
    loaded = ALGORITHMS[name].load(tmp_path / "m.zip", device="cpu")
    assert loaded.recipe == "paper"
    for attr in ("backup", "actor_lr_decay", "reward_scale"):
        if hasattr(model, attr):
            assert getattr(loaded, attr) == getattr(model, attr)
    if name == "rebrac":
        assert loaded.critic.q_net.layer_norm
        assert (loaded.online_batch_size, loaded.online_lr_schedule(1.0)) == (256, 3e-4)
        assert loaded.online_actor_bc_decay_steps == "budget" and loaded.normalize_observations
