"""ActiveO2O on offline-pretrained candidates sharing one OfflineData (ours and stock SB3), with resume."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC

from sb3_active import ActiveO2O, offline
from sb3_active.callbacks import SelectionCallback
from sb3_active.data import OfflineData
from sb3_active.errors import RunDirError
from sb3_active.online.checks import offline_data_of

TRAIN, EVAL, N = 50, 50, 5


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


def random_dataset(n_episodes: int = 6) -> OfflineData:
    env = pendulum()
    env.action_space.seed(0)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next", "term", "trunc", "ep")}
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=ep)
        done = False
        while not done:
            action = env.action_space.sample()
            nxt, reward, term, trunc, _ = env.step(action)
            for key, value in zip(rows, (obs, action, reward, nxt, term, trunc, ep)):
                rows[key].append(value)
            obs, done = nxt, term or trunc
    return OfflineData(
        observations=np.array(rows["obs"]),
        actions=np.array(rows["act"]),
        rewards=np.array(rows["rew"]),
        next_observations=np.array(rows["next"]),
        terminations=np.array(rows["term"], dtype=np.float32),
        truncations=np.array(rows["trunc"], dtype=np.float32),
        episode_ids=np.array(rows["ep"]),
        observation_space=env.observation_space,
        action_space=env.action_space,
    )


@pytest.fixture(scope="module")
def data() -> OfflineData:
    return random_dataset()


def make_models(data: OfflineData) -> dict:
    ours = offline.TD3BC(
        "MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=32, buffer_size=1000, seed=0
    )
    stock = SAC(
        "MlpPolicy",
        pendulum(),
        policy_kwargs={"net_arch": [16, 16]},
        learning_starts=0,
        batch_size=32,
        buffer_size=1000,
        seed=1,
    )
    for model in (ours, stock):
        offline.pretrain(model, data, gradient_steps=20)
    return {"td3bc": ours, "sac": stock}


class CrashAfter(SelectionCallback):
    """Simulates the process dying right after the n-th iteration was committed."""

    def __init__(self, n: int) -> None:
        self.n = n

    def on_iteration_end(self, manager, record) -> None:
        if record["step"] + 1 == self.n:
            raise KeyboardInterrupt


def test_offline_candidates_share_the_data_and_resume_exactly(data, tmp_path):
    kwargs = {"env": pendulum, "train_steps": TRAIN, "eval_steps": EVAL, "seed": 0, "pseudo_value": -1200.0}
    reference = ActiveO2O(make_models(data), run_dir=tmp_path / "a", **kwargs)
    reference.learn(N * (TRAIN + EVAL))
    for lineage in reference.lineages:
        assert offline_data_of(lineage.model) is data  # by reference, never copied
    assert (
        tmp_path / "a" / "lineages" / "sac" / "buffer_it0.npz"
    ).stat().st_size < 10_000  # no offline rows saved

    crashed = ActiveO2O(make_models(data), run_dir=tmp_path / "b", callbacks=[CrashAfter(3)], **kwargs)
    with pytest.raises(KeyboardInterrupt):
        crashed.learn(N * (TRAIN + EVAL))
    with pytest.raises(RunDirError, match="in-memory offline data"):
        ActiveO2O.load(tmp_path / "b")
    resumed = ActiveO2O.load(tmp_path / "b", offline_data=data)
    assert len(resumed.history) == 3 and not resumed.manager.interruptions
    for lineage in resumed.lineages:
        assert offline_data_of(lineage.model) is data
    best = resumed.learn(N * (TRAIN + EVAL))
    strip = lambda history: [{k: v for k, v in h.items() if k != "timing"} for h in history]
    assert strip(resumed.history) == strip(reference.history)
    assert resumed.best == {**reference.best, "path": resumed.best["path"]}
    assert offline_data_of(best) is data
