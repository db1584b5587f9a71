"""The online stage's lineage modules, one at a time: RNG streams (``online.rng``), the evaluation
protocol (``online.evaluation``), candidate checks (``online.checks``), env checks (``online.envs``),
fingerprints (``online.fingerprints``), buffer-row snapshots (``online.lineage``) and curve recording (``online.recording``)."""

from __future__ import annotations

import json
import random

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_active.errors import LineageError
from sb3_active.online.checks import lineage_names
from sb3_active.online.envs import make_checked_env, resolve_env_factories
from sb3_active.online.evaluation import EvaluationProtocol, max_episode_steps, run_evaluation
from sb3_active.online.fingerprints import class_path, import_class, policy_fingerprint
from sb3_active.online.lineage import (
    filled_rows,
    load_buffer_rows,
    newest_rows,
    safe_dirname,
    save_buffer_rows,
)
from sb3_active.online.recording import record_lineage
from sb3_active.online.rng import apply_rng, capture_rng, derive_seed, isolated_rng, seed_global_rng


def tiny_sac(seed: int = 0) -> SAC:
    return SAC("MlpPolicy", "Pendulum-v1", learning_starts=0, batch_size=16, buffer_size=500,
               policy_kwargs={"net_arch": [8]}, seed=seed, device="cpu")


# ------------------------------------------------------------------------------------------ rng
def draws() -> tuple[float, float, float]:
    return float(th.rand(1)), float(np.random.rand()), random.random()


def test_rng_state_round_trips_and_isolated_blocks_leave_no_trace():
    seed_global_rng(3)
    state = capture_rng()
    first = draws()
    apply_rng(state)
    assert draws() == first
    seed_global_rng(3)
    with isolated_rng():
        seed_global_rng(99)
        draws()
    assert draws() == first
    assert derive_seed(0, 1, 2) == derive_seed(0, 1, 2) != derive_seed(0, 1, 3)
    space = gym.spaces.Box(-1, 1, (2,))
    space.seed(5)
    state = capture_rng(space)
    sample = space.sample()
    apply_rng(state, space)
    assert (space.sample() == sample).all()


# ----------------------------------------------------------------------------------- evaluation
def test_evaluation_by_steps_and_by_episodes_charges_every_transition():
    model = tiny_sac()
    env = gym.make("Pendulum-v1")
    charged: list[int] = []
    by_steps = run_evaluation(model, env, EvaluationProtocol(eval_steps=250), 0, charged.append)
    assert by_steps.transitions == len(charged) == 250 and len(by_steps.returns) == 1 and not by_steps.partial
    charged.clear()
    by_episodes = run_evaluation(model, env, EvaluationProtocol(eval_episodes=2), 0, charged.append)
    assert by_episodes.transitions == len(charged) == 400 and len(by_episodes.returns) == 2
    partial = run_evaluation(model, env, EvaluationProtocol(eval_steps=10), 0)
    assert partial.partial and partial.returns == []
    assert max_episode_steps(env) == 200 and EvaluationProtocol(eval_episodes=3).cost_bound(env) == 600
    with pytest.raises(LineageError, match="time limit"):
        EvaluationProtocol(eval_episodes=1).cost_bound(env.unwrapped)
    with pytest.raises(LineageError, match="eval_episodes must be"):
        EvaluationProtocol(eval_episodes=0)


# --------------------------------------------------------------------------------------- checks
def test_checks_refuse_what_a_lineage_cannot_use():
    model = tiny_sac()
    names, items = lineage_names([model, tiny_sac(1)])
    assert names == ["0_sac", "1_sac"] and items[0] is model
    with pytest.raises(LineageError, match="given twice"):
        lineage_names([model, model])
    with pytest.raises(LineageError, match="VecEnv"):
        make_checked_env(lambda: DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    train, evaluation = resolve_env_factories("Pendulum-v1", None, 7)
    assert not any(isinstance(e, gym.Wrapper) and hasattr(e, "fixed_seed") for e in [train()])
    first, again = evaluation(), evaluation()
    assert (first.reset()[0] == again.reset()[0]).all()  # the fixed reset seed: one start state
    assert import_class(class_path(model)) is SAC
    assert policy_fingerprint(model) == policy_fingerprint(model) != policy_fingerprint(tiny_sac(1))


# ------------------------------------------------------------------------------ buffer snapshots
def test_buffer_rows_saved_after_each_iteration_rebuild_the_buffer(tmp_path):
    model = tiny_sac()
    model.learn(30)
    save_buffer_rows(model.replay_buffer, tmp_path / "b0.npz", filled_rows(model.replay_buffer))
    model.learn(20, reset_num_timesteps=False)
    save_buffer_rows(model.replay_buffer, tmp_path / "b1.npz", newest_rows(model.replay_buffer, 20))
    fresh = tiny_sac(1)
    for k in (0, 1):
        load_buffer_rows(fresh.replay_buffer, tmp_path / f"b{k}.npz")
    assert fresh.replay_buffer.pos == model.replay_buffer.pos == 50
    for name in ("observations", "actions", "rewards", "next_observations", "dones"):
        assert (getattr(fresh.replay_buffer, name) == getattr(model.replay_buffer, name)).all(), name
    assert safe_dirname(3, "a/b") == "03_a_b" and safe_dirname(0, "sac") == "sac"


# ------------------------------------------------------------------------------------ recording
def test_record_lineage_is_reproducible_and_charges_what_it_takes():
    curves = [
        record_lineage(tiny_sac(), "Pendulum-v1", n_iterations=2, train_steps=20, eval_steps=200, seed=4)
        for _ in range(2)
    ]
    assert curves[0].values.shape == (3,) and (curves[0].values == curves[1].values).all()
    assert curves[0].train_transitions == 40 and curves[0].eval_transitions == 600


class Stop(Exception):
    """A kill, as far as the recording can tell."""


class StopDuringIteration(BaseCallback):
    """Raises :class:`Stop` a few steps into the ``at``-th iteration (``learn`` call): weights and buffer have moved
    in memory, and nothing of that iteration is on disk."""

    def __init__(self, at: int, after_steps: int = 5) -> None:
        super().__init__()
        self.at, self.after_steps, self.learn_calls, self.steps = at, after_steps, 0, 0

    def _on_training_start(self) -> None:
        self.learn_calls += 1
        self.steps = 0

    def _on_step(self) -> bool:
        self.steps += 1
        if self.learn_calls == self.at and self.steps == self.after_steps:
            raise Stop
        return True


def test_record_lineage_resumes_from_its_checkpoint_bit_for_bit(tmp_path):
    """A recording stopped inside iteration 3 resumes at iteration 2's checkpoint and gives the uninterrupted
    curve bit for bit (values, true values, transitions); a finished checkpoint returns its curve; a checkpoint
    of another starting model is discarded, with a warning."""
    settings = {"n_iterations": 4, "train_steps": 20, "eval_steps": 200, "seed": 4, "true_eval_episodes": 1}
    whole = record_lineage(tiny_sac(), "Pendulum-v1", **settings)
    folder = tmp_path / "lineage.partial"
    with pytest.raises(Stop):
        record_lineage(tiny_sac(), "Pendulum-v1", checkpoint_dir=folder, callbacks=[StopDuringIteration(3)],
                       **settings)
    progress = json.loads((folder / "progress.json").read_text())
    assert progress["iteration"] == 2 and len(progress["values"]) == 3 and progress["seconds"] > 0
    assert sorted(p.name for p in folder.glob("model_it*")) == ["model_it2.zip"]  # older models removed
    assert sorted(p.name for p in folder.glob("buffer_it*")) == [f"buffer_it{k}.npz" for k in range(3)]

    resumed = record_lineage(tiny_sac(), "Pendulum-v1", checkpoint_dir=folder, **settings)
    assert resumed.resumed_at == 2 and whole.resumed_at is None
    assert resumed.resumed_seconds == progress["seconds"] and whole.resumed_seconds == 0.0
    np.testing.assert_array_equal(resumed.values, whole.values)
    np.testing.assert_array_equal(resumed.true_values, whole.true_values)
    assert (resumed.train_transitions, resumed.eval_transitions) == (whole.train_transitions, whole.eval_transitions)

    again = record_lineage(tiny_sac(), "Pendulum-v1", checkpoint_dir=folder, **settings)  # nothing left to do
    assert again.resumed_at == 4
    np.testing.assert_array_equal(again.values, whole.values)

    with pytest.warns(UserWarning, match=r"other settings \(start_policy_sha256 differ\)"):
        other = record_lineage(tiny_sac(seed=1), "Pendulum-v1", checkpoint_dir=folder, **settings)
    assert other.resumed_at is None and not (other.values == whole.values).all()
