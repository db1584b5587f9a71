"""A recorded lineage's checkpoint (``sb3_active.online.recording_checkpoint``) resumes every offline algorithm of
the bank grid bit for bit: stopped inside an iteration, the lineage restarts from the last finished one and records
the uninterrupted values, with each algorithm's own state (IQL's value net, Cal-QL's Lagrange multiplier and
returns-to-go, ReBRAC's online BC schedule, ...) restored from the checkpoint."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active import offline
from sb3_active.online.recording import record_lineage
from tests.test_active_offline import random_dataset

TRAIN, EVAL, N = 30, 50, 3


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)  # episodes cut by the iteration boundaries too


@pytest.fixture(scope="module")
def data():
    return random_dataset(5)


ALGOS = {
    "iql": (offline.IQL, {}),
    "awac": (offline.AWAC, {}),
    "rebrac": (offline.ReBRAC, {"online_actor_bc_decay_steps": "budget"}),
    "calql": (offline.CalQL, {"n_action_samples": 3}),
    "cql": (offline.CQL, {"n_action_samples": 3}),
    "td3bc": (offline.TD3BC, {}),
}


class Stop(Exception):
    pass


class StopInIteration(BaseCallback):
    """Raises :class:`Stop` a few transitions into the ``at``-th iteration."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.calls, self.steps = at, 0, 0

    def _on_training_start(self) -> None:
        self.calls, self.steps = self.calls + 1, 0

    def _on_step(self) -> bool:
        self.steps += 1
        if self.calls == self.at and self.steps == 12:
            raise Stop
        return True


def make_model(name: str, data):
    cls, extra = ALGOS[name]
    model = cls("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, buffer_size=2000, batch_size=16,
                learning_starts=5, seed=2, device="cpu", **extra)
    model.pretrain(data, gradient_steps=5)
    return model


@pytest.mark.filterwarnings("ignore:lineage '1_.*learning_starts=5")  # the warm-up is part of what is resumed
@pytest.mark.parametrize("name", list(ALGOS))
def test_a_stopped_recording_resumes_to_the_uninterrupted_values(name, data, tmp_path) -> None:
    settings = {"n_iterations": N, "train_steps": TRAIN, "eval_steps": EVAL, "seed": 3, "lineage_index": 1}
    whole = record_lineage(make_model(name, data), pendulum, **settings)
    folder = tmp_path / "partial"
    with pytest.raises(Stop):
        record_lineage(make_model(name, data), pendulum, checkpoint_dir=folder, callbacks=[StopInIteration(2)],
                       **settings)
    assert json.loads((folder / "progress.json").read_text())["iteration"] == 1
    resumed = record_lineage(make_model(name, data), pendulum, checkpoint_dir=folder, **settings)
    assert resumed.resumed_at == 1
    np.testing.assert_array_equal(resumed.values, whole.values)
    assert (resumed.train_transitions, resumed.eval_transitions) == (whole.train_transitions, whole.eval_transitions)
