"""The stacked engine (``record_lineages``): lineages fine-tuned in lockstep as one stacked model record the
values the sequential engine (``record_lineage``) records for them, to rounding, with their own learning
rates, batch sizes, warm-ups, seeds, envs and ledgers."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_active import offline
from sb3_active.errors import LineageError
from sb3_active.online.recording import record_lineage, record_lineages
from tests.test_active_offline import random_dataset

TRAIN, EVAL, N = 30, 50, 2


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


@pytest.fixture(scope="module")
def data():
    return random_dataset(4)


VARIANTS = [  # what may differ inside one stack: learning rate, batch size, warm-up
    {"learning_rate": 3e-4, "batch_size": 32},
    {"learning_rate": 1e-3, "batch_size": 16, "learning_starts": 10},
    {"learning_rate": 5e-4, "batch_size": 32},
]
ALGOS = {
    "iql": (offline.IQL, {}),
    "awac": (offline.AWAC, {}),
    "rebrac": (offline.ReBRAC, {"online_actor_bc_decay_steps": "budget"}),
    "calql": (offline.CalQL, {"n_action_samples": 3}),
}


def make_models(name: str, data) -> list:
    cls, extra = ALGOS[name]
    models = []
    for i, variant in enumerate(VARIANTS):
        model = cls("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, buffer_size=2000, seed=i,
                    device="cpu", **extra, **variant)
        model.pretrain(data, gradient_steps=5)
        models.append(model)
    return models


def close(a: np.ndarray, b: np.ndarray, rtol: float) -> bool:
    return bool(np.all(np.abs(a - b) <= rtol * np.maximum(np.abs(b), 1.0)))


@pytest.mark.parametrize("name", list(ALGOS))
def test_lockstep_lineages_record_what_they_record_alone(name, data) -> None:
    settings = {"n_iterations": N, "train_steps": TRAIN, "eval_steps": EVAL, "seed": 3}
    alone = [
        record_lineage(m, pendulum, lineage_index=i, name=f"l{i}", **settings)
        for i, m in enumerate(make_models(name, data))
    ]
    models = make_models(name, data)
    stacked = record_lineages(models, pendulum, lineage_indices=[0, 1, 2], names=["l0", "l1", "l2"], **settings)
    for a, s, m in zip(alone, stacked, models, strict=True):
        assert s.name == a.name and s.config["engine"] == "stacked" and "engine" not in a.config
        assert s.train_transitions == a.train_transitions == N * TRAIN
        assert s.eval_transitions == a.eval_transitions
        assert a.values[0] == s.values[0]  # pi^0: the same weights, the same evaluation
        assert close(s.values, a.values, 1e-5), (s.values, a.values)  # seen: ~1e-8
        assert m.num_timesteps == N * TRAIN
    # the warm-up lineage took fewer gradient steps, and every lineage its own
    assert models[1].n_online_steps == N * TRAIN - 10 and models[0].n_online_steps == N * TRAIN


def test_the_stacked_models_are_written_back_whole(data) -> None:
    settings = {"n_iterations": 1, "train_steps": TRAIN, "eval_steps": EVAL, "seed": 0}
    alone = make_models("iql", data)
    for i, m in enumerate(alone):
        record_lineage(m, pendulum, lineage_index=i, **settings)
    models = make_models("iql", data)
    record_lineages(models, pendulum, lineage_indices=[0, 1, 2], **settings)
    # released: every parameter has memory of its own again (the actors acted as views of the stack)
    pointers = [p.untyped_storage().data_ptr() for m in models for p in m.policy.parameters()]
    assert len(set(pointers)) == len(pointers)
    assert all(p.is_contiguous() for m in models for p in m.policy.parameters())
    for a, m in zip(alone, models, strict=True):
        for key, value in a.policy.state_dict().items():
            if value.is_floating_point():
                scale = float(value.abs().max()) + 1e-12
                assert float((m.policy.state_dict()[key] - value).abs().max()) <= 1e-4 * scale, key
        for pa, pm in zip(a.critic.optimizer.param_groups[0]["params"], m.critic.optimizer.param_groups[0]["params"],
                          strict=True):
            assert float(a.critic.optimizer.state[pa]["step"]) == float(m.critic.optimizer.state[pm]["step"])


def test_lineages_that_cannot_share_a_stack_are_refused_before_any_step(data) -> None:
    a = offline.IQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, device="cpu")
    b = offline.IQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, device="cpu",
                    train_freq=(1, "episode"))
    c = offline.IQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, device="cpu",
                    train_freq=(1, "episode"))
    for m in (a, b, c):
        m.set_offline_data(data)
    with pytest.raises(LineageError, match="train_freq differ"):
        record_lineages([a, b], pendulum, lineage_indices=[0, 1], n_iterations=1, train_steps=TRAIN, eval_steps=EVAL)
    with pytest.raises(LineageError, match="per episode"):
        record_lineages([b, c], pendulum, lineage_indices=[0, 1], n_iterations=1, train_steps=TRAIN, eval_steps=EVAL)
    with pytest.raises(LineageError, match="same model twice"):
        record_lineages([a, a], pendulum, lineage_indices=[0, 1], n_iterations=1, train_steps=TRAIN, eval_steps=EVAL)
    with pytest.raises(LineageError, match="distinct"):
        record_lineages([a, a], pendulum, lineage_indices=[0, 0], n_iterations=1, train_steps=TRAIN, eval_steps=EVAL)
    assert a.num_timesteps == 0 and b.num_timesteps == 0
