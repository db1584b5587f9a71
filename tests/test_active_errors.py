"""Bad inputs to ActiveO2O: one clear error each, before any budget is spent."""

from __future__ import annotations

import gymnasium as gym
import pytest
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.env_util import make_vec_env

from sb3_active import ActiveO2O
from sb3_active.errors import LineageError
from sb3_active.offline import TD3BC
from sb3_active.selection.forecasting import forecast
from sb3_active.selection.rules import DEFAULT_RULE, make_rule


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


def sac(**kwargs) -> SAC:
    params = {
        "policy_kwargs": {"net_arch": [8]},
        "learning_starts": 0,
        "batch_size": 16,
        "buffer_size": 500,
        "seed": 0,
    }
    params.update(kwargs)
    return SAC("MlpPolicy", pendulum(), **params)


def _nothing_spent(run_dir) -> None:
    assert not (run_dir / "state.json").exists()


def test_budget_smaller_than_one_iteration_per_candidate(tmp_path):
    selector = ActiveO2O(
        [sac(), sac(seed=1), sac(seed=2)],
        env=pendulum,
        train_steps=50,
        eval_steps=50,
        run_dir=tmp_path,
        pseudo_value=-1000.0,
    )
    with pytest.raises(ValueError, match=f"too small for rule '{DEFAULT_RULE}' with 3 candidates"):  # the default
        selector.learn(budget=250)
    _nothing_spent(tmp_path)
    assert all(lineage.model.num_timesteps == 0 for lineage in selector.lineages)


def test_spaces_differ_from_the_env(tmp_path):
    with pytest.raises(LineageError, match="observation space .* differs from the env's"):
        ActiveO2O([sac()], env="MountainCarContinuous-v0", run_dir=tmp_path)


def test_on_policy_model_is_refused(tmp_path):
    ppo = PPO("MlpPolicy", pendulum(), n_steps=64, policy_kwargs={"net_arch": [8]})
    with pytest.raises(LineageError, match="on-policy"):
        ActiveO2O([sac(), ppo], env=pendulum, run_dir=tmp_path)


def test_learning_starts_beyond_the_first_iteration_is_sb3s_warm_up_with_a_warning(tmp_path):
    """learning_starts counts the lineage's online transitions over its whole life, as in SB3 (issue 21)."""
    with pytest.warns(UserWarning, match=r"first 1000 online transitions take .* first 5 iteration\(s\) of train_steps=200"):
        selector = ActiveO2O([sac(learning_starts=1000)], env=pendulum, train_steps=200, run_dir=tmp_path)
    selector.close()


def test_train_freq_that_would_overshoot(tmp_path):
    with pytest.raises(LineageError, match=r"train_freq=\(2, 'episode'\).*past the iteration's slice"):
        ActiveO2O(
            [TD3("MlpPolicy", pendulum(), train_freq=(2, "episode"), learning_starts=0)],
            env=pendulum,
            train_steps=100,
            run_dir=tmp_path,
        )
    with pytest.raises(LineageError, match="train_freq"):
        ActiveO2O([sac(train_freq=3)], env=pendulum, train_steps=100, run_dir=tmp_path)


def test_offline_algorithm_without_offline_data_is_refused_at_construction(tmp_path):
    """A TD3BC fine-tuning on its offline data but given none: refused before v_R is measured (issue 21)."""
    from sb3_active.offline import TD3BC

    model = TD3BC("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [8]}, batch_size=16)
    with pytest.raises(LineageError, match=r"lineage '0_td3bc' .*offline_sampling='union' but has no offline data"):
        ActiveO2O([model], env=pendulum, train_steps=50, eval_steps=50, run_dir=tmp_path)
    _nothing_spent(tmp_path)
    assert not (tmp_path / "pseudo_value.json").exists()


def test_multi_env_models_and_factories_are_refused(tmp_path):
    multi = SAC(
        "MlpPolicy", make_vec_env(pendulum, n_envs=2), learning_starts=0, policy_kwargs={"net_arch": [8]}
    )
    with pytest.raises(LineageError, match="n_envs=2"):
        ActiveO2O([multi], env=pendulum, run_dir=tmp_path)
    with pytest.raises(LineageError, match="VecEnv with 2 env"):
        ActiveO2O([sac()], env=lambda: make_vec_env(pendulum, n_envs=2), run_dir=tmp_path)


def test_env_instance_and_missing_env(tmp_path):
    with pytest.raises(LineageError, match="every lineage needs its own copy"):
        ActiveO2O([sac()], env=pendulum(), run_dir=tmp_path)
    with pytest.raises(LineageError, match="env is required"):
        ActiveO2O([sac()], run_dir=tmp_path)


def test_bad_rule_and_settings(tmp_path):
    with pytest.raises(ValueError, match="unknown selection rule 'greedy'"):
        ActiveO2O([sac()], env=pendulum, rule="greedy", run_dir=tmp_path)
    with pytest.raises(ValueError, match="no parameter"):
        ActiveO2O([sac()], env=pendulum, rule="fta", window=5, run_dir=tmp_path)
    with pytest.raises(LineageError, match="train_steps must be an integer"):
        ActiveO2O([sac()], env=pendulum, train_steps=0, run_dir=tmp_path)
    with pytest.raises(LineageError, match="names must be unique"):
        ActiveO2O({1: sac(), "1": sac(seed=1)}, env=pendulum, run_dir=tmp_path)
    model = sac()
    with pytest.raises(LineageError, match="same model object is given twice"):
        ActiveO2O({"a": model, "b": model}, env=pendulum, run_dir=tmp_path)
    with pytest.raises(LineageError, match="models is empty"):
        ActiveO2O([], env=pendulum, run_dir=tmp_path)
    with pytest.raises(LineageError, match="time limit"):
        ActiveO2O(
            [sac()],
            env=lambda: gym.make("Pendulum-v1", max_episode_steps=None).unwrapped,
            eval_episodes=2,
            run_dir=tmp_path,
        )


# ------------------------------------------------------------------ the public functions outside ActiveO2O
@pytest.mark.parametrize(
    "call, names",
    [
        (lambda: make_rule("nosuch"), "nosuch"),
        (lambda: make_rule("active", window=0), "window"),
        (lambda: make_rule("active", window=float("nan")), "window"),
        (lambda: forecast([1.0, float("nan")], 3, 1), "finite"),
        (lambda: forecast([1.0, 2.0, 3.0], 0, 1), "window"),
        (lambda: forecast([1.0, 2.0, 3.0], 3, -1), "horizon"),
    ],
    ids=["unknown-rule", "window-0", "window-nan", "forecast-nan", "forecast-window-0", "forecast-horizon-neg"],
)
def test_the_selection_core_raises_its_own_error_naming_the_argument(call, names):
    """Found by benchmarks/faults.py: these were plain ValueErrors; now SelectionError (still a ValueError)."""
    from sb3_active.errors import SB3ActiveError, SelectionError

    with pytest.raises(SelectionError) as info:
        call()
    assert isinstance(info.value, SB3ActiveError) and isinstance(info.value, ValueError)
    assert names in str(info.value)


@pytest.mark.parametrize("kwargs, names", [({"gradient_steps": -1}, "gradient_steps"),
                                           ({"gradient_steps": float("nan")}, "gradient_steps"),
                                           ({"log_interval": 0}, "log_interval")])
def test_pretrain_refuses_bad_counts_with_its_own_error(kwargs, names):
    from stable_baselines3 import SAC

    from sb3_active.errors import PretrainError
    from sb3_active.offline import pretrain

    data = _tiny_pendulum_data()
    args = {"gradient_steps": 5, **kwargs}
    with pytest.raises(PretrainError, match=names):
        pretrain(SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}), data, **args)
    model = TD3BC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]})
    with pytest.raises(PretrainError, match=names):
        model.pretrain(data, **args)


def test_pretrain_of_something_that_is_not_data_is_a_dataset_error():
    from sb3_active.errors import DatasetError

    model = TD3BC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]})
    with pytest.raises(DatasetError, match="OfflineData"):
        model.pretrain(None, gradient_steps=1)


def _tiny_pendulum_data():
    import gymnasium as gym
    import numpy as np

    from sb3_active.data import OfflineData

    env = gym.make("Pendulum-v1")
    n = 64
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    act = rng.uniform(-2, 2, size=(n, 1)).astype(np.float32)
    zeros = np.zeros(n, np.float32)
    return OfflineData(obs, act, zeros, obs, zeros, zeros, np.zeros(n, np.int64), env.observation_space,
                       env.action_space, dataset_id="test/tiny")
