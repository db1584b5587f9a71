"""Env wrappers on offline data: FrameStack1D against SB3's VecFrameStack, replayed data against wrapped rollouts."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import (
    FrameStackObservation,
    RescaleAction,
    TimeAwareObservation,
    TimeLimit,
    TransformAction,
    TransformReward,
)
from sb3_contrib.common.wrappers import TimeFeatureWrapper
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

from sb3_active.data import DatasetError, FrameStack1D, OfflineData, wrap_offline_data
from sb3_active.data.envs import FixedResetSeed

# InvertedPendulum with uniform random actions: most episodes end by termination, episode 5 by the time limit.
PENDULUM, INVERTED = ("Pendulum-v1", 20), ("InvertedPendulum-v5", 8)
SEEDS = list(range(8))
ARRAYS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminations",
    "truncations",
    "episode_ids",
)


def _rollout(env: gym.Env, seeds: Sequence[int]) -> dict[str, np.ndarray]:
    """One episode per reset seed, actions uniform from a per-episode seeded RNG: the transitions as arrays."""
    rows: dict[str, list] = {name: [] for name in ARRAYS}
    for episode, seed in enumerate(seeds):
        rng = np.random.default_rng(1000 + seed)
        obs, _ = env.reset(seed=seed)
        while True:
            space = env.action_space
            action = rng.uniform(space.low, space.high).astype(space.dtype)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for name, value in zip(ARRAYS, (obs, action, reward, next_obs, terminated, truncated, episode)):
                rows[name].append(value)
            obs = next_obs
            if terminated or truncated:
                break
    arrays = {name: np.asarray(values, dtype=np.float32) for name, values in rows.items()}
    arrays["episode_ids"] = np.asarray(rows["episode_ids"], dtype=np.int64)
    return arrays


def _env(which: tuple[str, int], wrappers: Sequence[tuple] = ()) -> gym.Env:
    env = gym.make(which[0], max_episode_steps=which[1])
    for wrapper, kwargs in wrappers:
        env = wrapper(env, **kwargs)
    return env


def _dataset(which: tuple[str, int], seeds: Sequence[int] = SEEDS) -> OfflineData:
    """A dataset recorded on the unwrapped env, like load_dataset builds one (float32 observation Box)."""
    env = _env(which)
    arrays = _rollout(env, seeds)
    space = env.observation_space
    return OfflineData(
        **arrays,
        observation_space=spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32
        ),
        action_space=env.action_space,
        dataset_id=f"test/{which[0]}",
        env_spec=env.spec,
        metadata={
            "episode_seeds": list(seeds),
            "episode_lengths": np.bincount(arrays["episode_ids"]).tolist(),
        },
    )


@pytest.fixture(scope="module")
def inverted() -> OfflineData:
    return _dataset(INVERTED)


@pytest.fixture(scope="module")
def pendulum() -> OfflineData:
    return _dataset(PENDULUM, seeds=[0, 1, 2])


def _assert_same_arrays(data: OfflineData, expected: dict[str, np.ndarray]) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(data, name), expected[name], err_msg=name)


# ---------------------------------------------------------------------- FrameStack1D
def test_frame_stack_1d_is_sb3_vec_frame_stack_across_resets_and_terminal_observations() -> None:
    n_stack, steps = 3, 41  # two full 20-step episodes and the first step of a third
    vec = VecFrameStack(DummyVecEnv([lambda: _env(PENDULUM)]), n_stack)
    vec.seed(7)
    env = FrameStack1D(_env(PENDULUM), n_stack)
    assert env.observation_space.shape == vec.observation_space.shape
    assert env.observation_space.dtype == vec.observation_space.dtype
    low = _env(PENDULUM).observation_space.low
    np.testing.assert_array_equal(env.observation_space.low, np.tile(low, n_stack))

    vec_obs = vec.reset()[0]
    obs, _ = env.reset(seed=7)
    np.testing.assert_array_equal(obs, vec_obs)
    np.testing.assert_array_equal(obs[: 2 * 3], 0.0)  # zeros before the episode's first observation
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        action = rng.uniform(-2.0, 2.0, size=(1,)).astype(np.float32)
        vec_obs, _, dones, infos = vec.step(action[None])
        obs, _, terminated, truncated, _ = env.step(action)
        assert bool(dones[0]) == (terminated or truncated)
        if dones[0]:
            ends += 1
            np.testing.assert_array_equal(obs, infos[0]["terminal_observation"])
            obs, _ = env.reset()
        np.testing.assert_array_equal(obs, vec_obs[0])
    assert ends == 2
    # One step into the third episode: the oldest slot is still zeros.
    np.testing.assert_array_equal(obs[:3], 0.0)
    assert np.all(obs[3:] != 0.0)


def test_frame_stack_1d_refuses_observations_that_are_not_a_1d_box() -> None:
    with pytest.raises(DatasetError, match="FrameStack1D stacks 1-D Box.*FlattenObservation"):
        FrameStack1D(FrameStackObservation(_env(PENDULUM), 2), 2)


def test_frame_stack_1d_round_trips_through_the_env_spec() -> None:
    env = FrameStack1D(_env(PENDULUM), 4)
    assert gym.make(env.spec).observation_space == env.observation_space


# ---------------------------------------------------------------------- replay = wrapped rollout
WRAPPER_SETS = {
    "frame_stack": [(FrameStack1D, {"n_stack": 3})],
    "time_feature_then_stack": [(TimeFeatureWrapper, {}), (FrameStack1D, {"n_stack": 2})],
    "time_aware": [(TimeAwareObservation, {"normalize_time": True})],
}


@pytest.mark.parametrize("name", list(WRAPPER_SETS))
def test_replayed_data_is_the_wrapped_rollout(inverted: OfflineData, name: str) -> None:
    wrappers = WRAPPER_SETS[name]
    assert inverted.terminations.sum() > 0 and inverted.truncations.sum() > 0  # both episode ends covered
    wrapped = wrap_offline_data(inverted, wrappers)
    expected = _rollout(_env(INVERTED, wrappers), SEEDS)
    _assert_same_arrays(wrapped, expected)
    assert wrapped.observation_space.shape == expected["observations"].shape[1:]
    assert wrapped.env_wrappers == tuple((w, kw) for w, kw in wrappers)
    assert "env_wrappers=[" in repr(wrapped)


def test_wrapping_twice_is_wrapping_with_both(inverted: OfflineData) -> None:
    first, second = WRAPPER_SETS["time_feature_then_stack"]
    twice = wrap_offline_data(wrap_offline_data(inverted, [first]), [second])
    once = wrap_offline_data(inverted, [first, second])
    _assert_same_arrays(twice, {name: getattr(once, name) for name in ARRAYS})
    assert twice.env_wrappers == once.env_wrappers


def test_make_env_of_wrapped_data_is_wrapped_the_same_way(pendulum: OfflineData) -> None:
    wrapped = wrap_offline_data(pendulum, [(TimeFeatureWrapper, {}), (FrameStack1D, {"n_stack": 2})])
    env = wrapped.make_env(fixed_reset_seed=1)
    assert isinstance(env, FixedResetSeed) and isinstance(env.env, FrameStack1D)  # FixedResetSeed outermost
    assert env.observation_space == wrapped.observation_space
    starts = wrapped.episode_starts()
    obs, _ = env.reset()  # episode 1 was recorded from reset seed 1
    for k in range(starts[1], starts[2]):
        np.testing.assert_array_equal(obs, wrapped.observations[k])
        obs, *_ = env.step(wrapped.actions[k])
        np.testing.assert_array_equal(obs, wrapped.next_observations[k])


def test_a_shorter_time_limit_cuts_each_episode_and_drops_the_rest(pendulum: OfflineData) -> None:
    wrapped = wrap_offline_data(pendulum, [(TimeLimit, {"max_episode_steps": 7})])
    assert wrapped.n_transitions == 3 * 7 and wrapped.n_episodes == 3
    np.testing.assert_array_equal(wrapped.episode_ids, np.repeat([0, 1, 2], 7))
    np.testing.assert_array_equal(wrapped.truncations, np.tile([0, 0, 0, 0, 0, 0, 1], 3))
    assert wrapped.metadata["episode_lengths"] == [7, 7, 7]
    expected = _rollout(_env(PENDULUM, [(TimeLimit, {"max_episode_steps": 7})]), [0, 1, 2])
    _assert_same_arrays(wrapped, expected)


def test_no_wrappers_is_the_data_and_a_pass_through_wrapper_replays_it_exactly(inverted: OfflineData) -> None:
    assert wrap_offline_data(inverted, []) is inverted
    replayed = wrap_offline_data(inverted, [(gym.Wrapper, {})])
    _assert_same_arrays(replayed, {name: getattr(inverted, name) for name in ARRAYS})
    assert replayed.observation_space == inverted.observation_space
    assert replayed.metadata["episode_lengths"] == inverted.metadata["episode_lengths"]
    assert replayed.env_wrappers == ((gym.Wrapper, {}),) and inverted.env_wrappers == ()


# ---------------------------------------------------------------------- refusals
class ReadsSimulatorState(gym.Wrapper):
    """Appends nothing, but reads MuJoCo's state like a wrapper that adds contact forces would."""

    def step(self, action):
        _ = self.env.unwrapped.data.qpos
        return self.env.step(action)


def test_a_reward_changing_wrapper_is_refused_and_named(inverted: OfflineData) -> None:
    wrappers = [(FrameStack1D, {"n_stack": 2}), (TransformReward, {"func": lambda r: 2.0 * r})]
    with pytest.raises(
        DatasetError, match=r"TransformReward.*changes the rewards.*own units.*remove the wrapper"
    ) as e:
        wrap_offline_data(inverted, wrappers)
    assert "FrameStack1D" not in str(e.value)  # the culprit, not the whole chain
    assert "record the dataset through the wrapper" in str(e.value)


def test_an_action_changing_wrapper_is_refused(inverted: OfflineData) -> None:
    halve = (TransformAction, {"func": lambda a: 0.5 * a, "action_space": None})
    with pytest.raises(
        DatasetError, match=r"TransformAction.*changes the action the env receives.*record the dataset"
    ):
        wrap_offline_data(inverted, [halve])


def test_a_wrapper_changing_the_action_space_is_refused(inverted: OfflineData) -> None:
    rescale = (RescaleAction, {"min_action": np.float32(-1.0), "max_action": np.float32(1.0)})
    with pytest.raises(
        DatasetError, match=r"RescaleAction.*changes the action space.*record the dataset through"
    ):
        wrap_offline_data(inverted, [rescale])


def test_a_wrapper_reading_the_simulator_is_refused(inverted: OfflineData) -> None:
    with pytest.raises(
        DatasetError, match=r"ReadsSimulatorState.*cannot be replayed on recorded data.*AttributeError"
    ):
        wrap_offline_data(inverted, [(FrameStack1D, {"n_stack": 2}), (ReadsSimulatorState, {})])


@pytest.mark.parametrize(
    "wrapper",
    [(TimeAwareObservation, {"flatten": False}), (FrameStackObservation, {"stack_size": 2})],
    ids=["dict", "2d_box"],
)
def test_observations_that_are_not_a_flat_box_are_refused(inverted: OfflineData, wrapper: tuple) -> None:
    name = wrapper[0].__name__
    with pytest.raises(DatasetError, match=rf"{name}.*flat \(1-D\) Box.*FlattenObservation"):
        wrap_offline_data(inverted, [wrapper])
