"""Data layer: collect -> load round trips on real envs, alignment, flags, flattening, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch
from gymnasium.wrappers import FlattenObservation
from minari.data_collector import EpisodeBuffer
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_active.data import (
    DatasetError,
    OfflineData,
    collect,
    dataset_exists,
    fill_replay_buffer,
    load_dataset,
    make_env,
    random_policy_value,
)
from sb3_active.data.envs import FixedResetSeed


@pytest.fixture(scope="module")
def hopper() -> OfflineData:
    collect("Hopper-v5", "random", 400, "test/hopper/random-v0", seed=3)
    return load_dataset("test/hopper/random-v0")


@pytest.fixture(scope="module")
def pointmaze() -> OfflineData:
    # 650 steps: two full 300-step episodes cut by the time limit, then one cut by the step budget.
    collect("PointMaze_UMazeDense-v3", "random", 650, "test/pointmaze/random-v0", seed=5)
    return load_dataset("test/pointmaze/random-v0")


def _resimulate(data: OfflineData, env: gym.Env) -> None:
    """Replay every recorded action from the recorded reset seed and compare each transition."""
    seeds = data.metadata["episode_seeds"]
    starts = data.episode_starts()
    for episode, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        lo, hi = starts[episode], starts[episode + 1]
        for k in range(lo, hi):
            np.testing.assert_array_equal(np.asarray(obs, dtype=np.float32), data.observations[k])
            obs, reward, terminated, truncated, _ = env.step(data.actions[k])
            np.testing.assert_array_equal(np.asarray(obs, dtype=np.float32), data.next_observations[k])
            assert np.float32(reward) == data.rewards[k]
            assert float(terminated) == data.terminations[k]
            if k < hi - 1:
                assert not (terminated or truncated)


def test_hopper_round_trip_is_a_real_minari_dataset(hopper: OfflineData) -> None:
    assert "test/hopper/random-v0" in minari.list_local_datasets()
    raw = minari.load_dataset("test/hopper/random-v0")
    assert raw.total_steps == 400 == hopper.n_transitions
    assert hopper.observations.dtype == np.float32 and hopper.observations.shape == (400, 11)
    assert hopper.actions.shape == (400, 3) and hopper.rewards.shape == (400,)
    assert hopper.n_episodes == raw.total_episodes
    # arrays are read-only: models share them
    with pytest.raises(ValueError):
        hopper.observations[0, 0] = 1.0
    assert hopper.metadata["behavior_policy"] == "uniform random"
    assert np.isclose(hopper.metadata["behavior_mean_return"], hopper.episode_returns()[:-1].mean())
    assert hopper.metadata["ref_min_score"] == random_policy_value("Hopper-v5", n_episodes=10, seed=0)
    # cached: the same object for the same dataset
    assert load_dataset("test/hopper/random-v0") is hopper


def test_hopper_alignment_by_resimulation(hopper: OfflineData) -> None:
    env = make_env("Hopper-v5")
    _resimulate(hopper, env)


def test_pointmaze_alignment_and_flattening(pointmaze: OfflineData) -> None:
    assert pointmaze.flatten_observations
    raw_env = gym.make("PointMaze_UMazeDense-v3")
    flat_env = FlattenObservation(raw_env)
    assert pointmaze.observation_space.shape == flat_env.observation_space.shape == (8,)
    # the recovered env has the same wrappers and spaces
    env = pointmaze.make_env()
    assert env.observation_space.shape == (8,)
    assert any(isinstance(w, FlattenObservation) for w in _wrappers(env))
    # flattening order = FlattenObservation's, checked on the recorded first observation
    obs, _ = flat_env.reset(seed=pointmaze.metadata["episode_seeds"][0])
    np.testing.assert_array_equal(obs.astype(np.float32), pointmaze.observations[0])
    _resimulate(pointmaze, env)


def _wrappers(env: gym.Env) -> list[gym.Env]:
    out = []
    while isinstance(env, gym.Wrapper):
        out.append(env)
        env = env.env
    return out


def test_terminations_vs_truncations(hopper: OfflineData, pointmaze: OfflineData) -> None:
    # Hopper terminates when it falls: every complete episode ends with a termination.
    ends = hopper.episode_starts()[1:] - 1
    assert hopper.terminations[ends[:-1]].all()
    assert hopper.terminations.sum() == hopper.n_episodes - 1
    assert hopper.truncations[ends[-1]] == 1.0 and hopper.truncations.sum() == 1.0  # cut by the budget
    # PointMaze never terminates; the 300-step time limit truncates.
    assert pointmaze.terminations.sum() == 0
    np.testing.assert_array_equal(np.flatnonzero(pointmaze.truncations), [299, 599, 649])
    # In a replay buffer the TD "done" flag is the termination only.
    buffer = pointmaze.to_replay_buffer()
    assert buffer.size() == 650 and buffer.dones.sum() == 0
    hb = hopper.to_replay_buffer(buffer_size=1000)
    np.testing.assert_array_equal(hb.dones[:400, 0], hopper.terminations)
    np.testing.assert_array_equal(hb.next_observations[:400, 0], hopper.next_observations)
    assert hb.pos == 400 and not hb.full


def test_stock_sac_starts_from_the_data(hopper: OfflineData) -> None:
    model = SAC("MlpPolicy", hopper.make_env(), buffer_size=1000, learning_starts=0, batch_size=32,
                policy_kwargs={"net_arch": [16, 16]}, seed=0)
    fill_replay_buffer(model.replay_buffer, hopper)
    model.set_logger(configure(folder=None, format_strings=[]))
    before = [p.detach().clone() for p in model.critic.parameters()]
    model.train(gradient_steps=5, batch_size=32)
    assert any(not torch.equal(a, b) for a, b in zip(before, model.critic.parameters()))
    assert model.replay_buffer.size() == 400


def test_fill_replay_buffer_is_vectorised_for_a_million_transitions() -> None:
    n = 1_000_000
    rng = np.random.default_rng(0)
    space = gym.spaces.Box(-1, 1, (11,), dtype=np.float32)
    data = OfflineData(
        observations=rng.standard_normal((n, 11), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        rewards=np.ones(n, np.float32),
        next_observations=rng.standard_normal((n, 11), dtype=np.float32),
        terminations=np.zeros(n, np.float32),
        truncations=np.zeros(n, np.float32),
        episode_ids=np.repeat(np.arange(n // 1000), 1000),
        observation_space=space,
        action_space=gym.spaces.Box(-1, 1, (3,), dtype=np.float32),
    )
    buffer = data.to_replay_buffer(device="cpu")
    assert buffer.full and buffer.size() == n
    np.testing.assert_array_equal(buffer.observations[-1, 0], data.observations[-1])
    with pytest.raises(ValueError, match="room for"):
        fill_replay_buffer(buffer, data)


def test_returns_to_go_against_hand_computation(hopper: OfflineData) -> None:
    gamma = 0.9
    expected = np.zeros(hopper.n_transitions)
    for lo, hi in zip(hopper.episode_starts()[:-1], hopper.episode_starts()[1:]):
        g = 0.0
        for k in range(hi - 1, lo - 1, -1):
            g = float(hopper.rewards[k]) + gamma * g
            expected[k] = g
    np.testing.assert_allclose(hopper.returns_to_go(gamma), expected, rtol=1e-5)
    np.testing.assert_allclose(hopper.returns_to_go(1.0)[hopper.episode_starts()[:-1]], hopper.episode_returns(),
                               rtol=1e-5)


def test_sb3_checkpoint_policy_and_noise(tmp_path) -> None:
    env = gym.make("Pendulum-v1")
    model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, seed=0)
    path = tmp_path / "behavior.zip"
    model.save(path)
    collect("Pendulum-v1", str(path), 250, "test/pendulum/ckpt-v0", seed=0, deterministic=True)
    a = load_dataset("test/pendulum/ckpt-v0")
    assert "SAC checkpoint behavior.zip (deterministic)" in a.metadata["behavior_policy"]
    expected, _ = model.predict(a.observations[:5], deterministic=True)
    np.testing.assert_allclose(a.actions[:5], expected, atol=1e-6)
    collect("Pendulum-v1", str(path), 250, "test/pendulum/noisy-v0", seed=0, deterministic=True, action_noise=0.3)
    b = load_dataset("test/pendulum/noisy-v0")
    assert not np.allclose(a.actions[:5], b.actions[:5])
    assert np.all(np.abs(b.actions) <= 2.0)
    # a callable policy
    collect("Pendulum-v1", lambda obs: np.array([obs[0]]), 200, "test/pendulum/callable-v0", seed=1)
    c = load_dataset("test/pendulum/callable-v0")
    np.testing.assert_allclose(c.actions[:, 0], c.observations[:, 0], atol=1e-6)


def test_existing_id_is_refused_unless_overwrite(hopper: OfflineData) -> None:
    with pytest.raises(DatasetError, match="already exists.*overwrite=True"):
        collect("Hopper-v5", "random", 10, "test/hopper/random-v0")
    collect("Pendulum-v1", "random", 10, "test/pendulum/over-v0")
    collect("Pendulum-v1", "random", 20, "test/pendulum/over-v0", overwrite=True)
    assert minari.load_dataset("test/pendulum/over-v0").total_steps == 20


def test_random_policy_value_is_seeded_and_cached(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SB3_ACTIVE_CACHE", str(tmp_path))
    v1 = random_policy_value("Pendulum-v1", n_episodes=2, seed=1)
    cache = json.loads((tmp_path / "random_policy_values.json").read_text())
    assert list(cache.values()) == [v1]
    assert random_policy_value("Pendulum-v1", n_episodes=2, seed=1, cache=False) == v1
    assert random_policy_value(lambda: gym.make("Pendulum-v1"), n_episodes=2, seed=1) == v1
    # a fixed reset seed is honoured: every episode starts from the same state
    env = FixedResetSeed(gym.make("Pendulum-v1"), seed=7)
    v_fixed = random_policy_value(env, n_episodes=2, seed=1)
    assert v_fixed != v1
    first, _ = env.reset()
    again, _ = env.reset()
    np.testing.assert_array_equal(first, again)


# ------------------------------------------------------------------------------------- bad input
def _write_pendulum_dataset(dataset_id: str, observations, actions, rewards, observation_space=None) -> None:
    steps = len(rewards)
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=[
            EpisodeBuffer(
                id=0,
                observations=np.asarray(observations, dtype=np.float64),
                actions=np.asarray(actions, dtype=np.float32),
                rewards=list(rewards),
                terminations=[False] * steps,
                truncations=[False] * (steps - 1) + [True],
            )
        ],
        env="Pendulum-v1",
        observation_space=observation_space,
    )


def test_unknown_dataset_names_the_download_fix() -> None:
    with pytest.raises(DatasetError, match=r"mujoco/hopper/nothing-v0.*download=True"):
        load_dataset("mujoco/hopper/nothing-v0")


def test_path_without_a_dataset(tmp_path) -> None:
    with pytest.raises(DatasetError, match="holds no Minari dataset"):
        load_dataset(tmp_path)


def test_load_by_path(hopper: OfflineData) -> None:
    from minari.storage.datasets_root_dir import get_dataset_path

    assert load_dataset(get_dataset_path("test/hopper/random-v0")) is hopper


def test_empty_dataset() -> None:
    minari.create_dataset_from_buffers("test/pendulum/empty-v0", buffer=[], env="Pendulum-v1")
    with pytest.raises(DatasetError, match="empty"):
        load_dataset("test/pendulum/empty-v0")
    with pytest.raises(DatasetError, match="no transitions"):
        OfflineData(np.zeros((0, 3)), np.zeros((0, 1)), np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                    np.zeros(0), gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (1,)))


def test_nan_in_dataset() -> None:
    obs = np.zeros((4, 3))
    obs[2, 1] = np.nan
    _write_pendulum_dataset("test/pendulum/nan-v0", obs, np.zeros((3, 1)), [0.0, 1.0, 2.0])
    with pytest.raises(DatasetError, match=r"test/pendulum/nan-v0.*NaN or inf.*Fix"):
        load_dataset("test/pendulum/nan-v0")
    _write_pendulum_dataset("test/pendulum/inf-v0", np.zeros((4, 3)), np.zeros((3, 1)), [0.0, np.inf, 2.0])
    with pytest.raises(DatasetError, match="'rewards' contains NaN or inf"):
        load_dataset("test/pendulum/inf-v0")


def test_action_outside_action_space() -> None:
    _write_pendulum_dataset("test/pendulum/bigaction-v0", np.zeros((4, 3)), [[0.0], [5.0], [0.0]], [0.0, 0.0, 0.0])
    with pytest.raises(DatasetError, match=r"outside the environment's action space.*value 5\.0.*Fix"):
        load_dataset("test/pendulum/bigaction-v0")


def test_observation_shape_that_does_not_match_the_env() -> None:
    box4 = gym.spaces.Box(-np.inf, np.inf, (4,), dtype=np.float64)
    _write_pendulum_dataset("test/pendulum/shape-v0", np.zeros((4, 4)), np.zeros((3, 1)), [0.0] * 3, box4)
    with pytest.raises(DatasetError, match=r"shape \(4,\).*Pendulum-v1.*\(3,\)"):
        load_dataset("test/pendulum/shape-v0")


def test_missing_storage_backend(monkeypatch, hopper: OfflineData) -> None:
    from minari.dataset import _storages

    def no_h5py():
        raise ImportError("No module named 'h5py'")

    monkeypatch.setitem(_storages._registry, "hdf5", no_h5py)
    with pytest.raises(DatasetError, match=r"storage backend.*minari\[hdf5\]"):
        load_dataset("test/hopper/random-v0")


def test_collect_cli_and_datasets_listing(tmp_path) -> None:
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "sb3_active.data.cli"]
    out = subprocess.run([*cmd, "collect", "Pendulum-v1", "--policy", "random", "--steps", "120",
                          "--dataset-id", "test/pendulum/cli-v0", "--seed", "2"],
                         capture_output=True, text=True, env=env, check=False)
    assert out.returncode == 0, out.stderr
    assert "test/pendulum/cli-v0" in out.stdout
    assert load_dataset("test/pendulum/cli-v0").n_transitions == 120
    again = subprocess.run([*cmd, "collect", "Pendulum-v1", "--steps", "10", "--dataset-id", "test/pendulum/cli-v0"],
                           capture_output=True, text=True, env=env, check=False)
    assert again.returncode != 0 and "already exists" in again.stderr and "Traceback" not in again.stderr
    listing = subprocess.run([*cmd, "datasets"], capture_output=True, text=True, env=env, check=False)
    assert listing.returncode == 0, listing.stderr
    assert "test/pendulum/cli-v0" in listing.stdout and "120" in listing.stdout


def test_train_behavior_then_collect_from_it(tmp_path) -> None:
    out = tmp_path / "behavior" / "Pendulum-v1"
    cmd = [sys.executable, "-m", "sb3_active.data.cli", "train-behavior", "Pendulum-v1", "--out", str(out),
           "--snapshot", "simple=150", "--snapshot", "medium=300", "--learning-starts", "100",
           "--eval-episodes", "1", "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["level"] for r in log] == ["simple", "medium"] and log[1]["training_steps"] == 300
    assert log[0]["algorithm"] == "SAC"
    simple = SAC.load(out / "simple.zip")
    assert simple.num_timesteps == 150
    collect("Pendulum-v1", str(out / "medium.zip"), 50, "test/pendulum/trained-v0", seed=0)
    assert "SAC checkpoint medium.zip" in load_dataset("test/pendulum/trained-v0").metadata["behavior_policy"]


def _swing_up(obs: np.ndarray) -> np.ndarray:
    """Pendulum: pump energy, then balance upright (about -120 per 100 steps; random: about -580)."""
    theta, velocity = np.arctan2(obs[1], obs[0]), obs[2]
    if np.cos(theta) > 0.8:
        return np.clip([-10.0 * theta - 2.0 * velocity], -2.0, 2.0).astype(np.float32)
    energy = 0.5 * velocity**2 + 10.0 * np.cos(theta)
    return np.array([2.0 if velocity * (10.0 - energy) >= 0 else -2.0], dtype=np.float32)


def test_collect_sets_ref_max_score_so_minari_normalizes(tmp_path) -> None:
    dataset_id = "test/pendulum/refmax-v0"
    collect("Pendulum-v1", _swing_up, 300, dataset_id, seed=1, max_episode_steps=100, overwrite=True,
            author="Ada", author_email="ada@example.org", code_permalink="https://example.org/code")
    raw = minari.load_dataset(dataset_id)
    data = load_dataset(dataset_id)
    meta = data.metadata
    # default: the behaviour policy's mean return, said so; Minari's own metadata keys and helper
    assert meta["ref_max_score"] == pytest.approx(meta["behavior_mean_return"])
    assert meta["ref_max_score_source"].startswith("behaviour policy")
    # ref_min_score: the random policy on the dataset's own eval env (its 100-step episodes)
    assert meta["ref_min_score"] == random_policy_value(gym.make("Pendulum-v1", max_episode_steps=100).spec)
    assert meta["num_episodes_average_score"] == 10
    raw_meta = raw.storage.metadata
    assert raw_meta["author"] in ("Ada", {"Ada"}, ["Ada"]) and "ada@example.org" in str(raw_meta["author_email"])
    assert raw_meta["code_permalink"] == "https://example.org/code"
    lo, hi = meta["ref_min_score"], meta["ref_max_score"]
    scores = minari.get_normalized_score(raw, np.array([lo, hi]))
    np.testing.assert_allclose(scores, [0.0, 1.0], atol=1e-6)

    collect("Pendulum-v1", "random", 300, dataset_id, seed=1, max_episode_steps=100, overwrite=True,
            ref_max_score=-150.0)
    assert load_dataset(dataset_id).metadata["ref_max_score"] == -150.0
    with pytest.raises(DatasetError, match=r"ref_max_score=-5000.0 is not above ref_min_score=.*Nothing was collected"):
        collect("Pendulum-v1", "random", 300, dataset_id, overwrite=True, ref_max_score=-5000.0)
    with pytest.raises(ValueError, match="not both"):
        collect("Pendulum-v1", "random", 300, dataset_id, overwrite=True, ref_max_score=1.0, expert_policy="random")


def test_collect_expert_policy_is_measured_by_minari() -> None:
    dataset_id = "test/pointmaze/expert-ref-v0"
    calls = []

    def expert(obs: np.ndarray) -> np.ndarray:  # takes the flattened observation, like every behaviour policy
        calls.append(obs.shape)
        return np.zeros(2, dtype=np.float32)

    with pytest.warns(UserWarning, match="no ref_max_score"):  # a zero action is worse than random here
        collect("PointMaze_UMazeDense-v3", "random", 50, dataset_id, seed=0, overwrite=True, expert_policy=expert,
                ref_episodes=2)
    meta = load_dataset(dataset_id).metadata
    assert meta["num_episodes_average_score"] == 2 and meta["ref_max_score_source"].startswith("none: expert policy")
    assert meta["ref_max_score"] is None and meta["expert_mean_return"] < meta["ref_min_score"]
    assert calls and set(calls) == {(8,)}  # Minari rolled it out on raw Dict observations, flattened for it
    assert len(calls) == 2 * 300  # two full episodes of the 300-step time limit (a zero action never succeeds)


def test_download_without_the_remote_extra_names_the_install(tmp_path, monkeypatch) -> None:
    try:
        import huggingface_hub  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("the remote extra is installed: a download would go to the network")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(DatasetError, match=r"pip install 'sb3-active\[remote\]'"):
        load_dataset("mujoco/hopper/medium-v0", download=True)


def test_reference_scores_are_ordered_or_the_max_is_left_out_saying_why() -> None:
    dataset_id = "test/pendulum/spinning-v0"  # constant full torque: spinning costs more than random actions
    with pytest.warns(UserWarning, match="no ref_max_score"):
        collect("Pendulum-v1", lambda obs: np.array([2.0], dtype=np.float32), 400, dataset_id, seed=0)
    meta = load_dataset(dataset_id).metadata
    assert meta["behavior_mean_return"] < meta["ref_min_score"] == random_policy_value("Pendulum-v1")
    assert meta.get("ref_max_score") is None and meta["ref_max_score_source"].startswith("none: the behaviour policy")


def test_a_full_disk_while_collecting_leaves_no_dataset_and_the_next_collect_works(monkeypatch) -> None:
    import errno

    import h5py
    from minari.storage.datasets_root_dir import get_dataset_path

    from sb3_active.data.collection import STAGING
    from sb3_active.errors import DiskFullError, SB3ActiveError

    dataset_id = "test/pendulum/full-disk-v0"
    real = h5py.Group.create_dataset

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(h5py.Group, "create_dataset", full)
    with pytest.raises(DiskFullError, match=r"no space left on the device of .*Fix: free space") as info:
        collect("Pendulum-v1", "random", 100, dataset_id, seed=0)
    assert isinstance(info.value, SB3ActiveError)
    root = get_dataset_path()
    assert not (root / dataset_id).exists() and not any((root / STAGING).glob("*"))
    monkeypatch.setattr(h5py.Group, "create_dataset", real)  # space freed: nothing blocks the id
    collect("Pendulum-v1", "random", 100, dataset_id, seed=0)
    assert load_dataset(dataset_id).n_transitions == 100
    assert dataset_id in minari.list_local_datasets() and not any((root / STAGING).glob("*"))


def test_a_failed_download_is_one_dataset_error_naming_the_dataset(tmp_path, monkeypatch) -> None:
    from minari.storage import hosting

    class ConnectError(Exception):  # what httpx raises without a network
        pass

    def offline(dataset_id, *args, **kwargs):
        raise ConnectError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(hosting, "download_dataset", offline)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(DatasetError, match=r"'mujoco/hopper/medium-v0' could not be downloaded \(ConnectError: .*Fix: "
                                           r"check the network"):
        load_dataset("mujoco/hopper/medium-v0", download=True)


# found by benchmarks/faults.py: plain ValueError/TypeError, a NameNotFound traceback, or nan accepted
BAD_COLLECT = [
    ({"env_id": "NoSuchEnv-v0"}, "NoSuchEnv-v0"),
    ({"n_steps": -5}, "n_steps"),
    ({"n_steps": float("nan")}, "n_steps"),
    ({"n_steps": 10.5}, "n_steps"),
    ({"action_noise": float("nan")}, "action_noise"),
    ({"action_noise": -1.0}, "action_noise"),
    ({"action_noise": "x"}, "action_noise"),
    ({"seed": "x"}, "seed"),
    ({"seed": 2**32}, "seed"),
    ({"ref_episodes": 0}, "ref_episodes"),
    ({"max_episode_steps": 0}, "max_episode_steps"),
    ({"dataset_id": None}, "dataset_id"),
]


@pytest.mark.parametrize(("kwargs", "names"), BAD_COLLECT, ids=[repr(k)[:40] for k, _ in BAD_COLLECT])
def test_bad_collect_arguments_are_one_dataset_error_before_any_step(kwargs, names, monkeypatch):
    from gymnasium.envs.classic_control.pendulum import PendulumEnv

    from sb3_active.errors import SB3ActiveError

    def no_step(self, action):
        raise AssertionError("an env step was taken before the arguments were checked")

    monkeypatch.setattr(PendulumEnv, "step", no_step)
    settings = {"env_id": "Pendulum-v1", "n_steps": 10, "dataset_id": "test/pendulum/bad-collect-v0", **kwargs}
    with pytest.raises(DatasetError, match=names) as info:
        collect(**settings)
    assert isinstance(info.value, SB3ActiveError)
    assert not dataset_exists("test/pendulum/bad-collect-v0")


@pytest.mark.parametrize("n_episodes", [0, float("nan"), "ten"])
def test_a_bad_episode_count_of_random_policy_value_is_a_dataset_error(n_episodes):
    with pytest.raises(DatasetError, match="n_episodes"):
        random_policy_value("Pendulum-v1", n_episodes=n_episodes)


@pytest.mark.parametrize("given", [5, None, 1.5])
def test_load_dataset_of_something_that_is_not_an_id_is_a_dataset_error(given):
    with pytest.raises(DatasetError, match="load_dataset takes"):
        load_dataset(given)
