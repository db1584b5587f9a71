"""Resumable pretraining (``sb3_active.experiments.stages.pretrain_checkpoint``): pretraining in checkpointed
chunks gives the weights of one uninterrupted call, a job stopped midway resumes at its last checkpoint to those
same weights (optimizer moments, counters and learning-rate schedule included), and a checkpoint of another start
is discarded."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active import offline
from sb3_active.experiments.layout import run_paths
from sb3_active.experiments.stages.pretrain import pretrain_candidate, pretrain_job_kwargs
from sb3_active.experiments.stages.pretrain_checkpoint import pretrain_checkpoint_dir, pretrain_resumable
from tests.test_active_offline import random_dataset

STEPS = 60


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


@pytest.fixture(scope="module")
def data():
    return random_dataset(3)


def schedule(progress: float) -> float:  # a learning-rate schedule: chunking must feed it the same progress
    return 1e-3 * (0.2 + 0.8 * progress)


BUILDERS = {
    "iql": lambda: offline.IQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=16,
                               learning_rate=schedule, seed=4, device="cpu"),
    "calql": lambda: offline.CalQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=16,
                                   n_action_samples=3, seed=4, device="cpu"),
    "sac": lambda: SAC("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=16,
                       learning_rate=schedule, buffer_size=1000, seed=4, device="cpu"),
}


class Stop(Exception):
    pass


class StopAt(BaseCallback):
    def __init__(self, step: int) -> None:
        super().__init__()
        self.step, self.seen = step, 0

    def _on_step(self) -> bool:
        self.seen += 1
        if self.seen == self.step:
            raise Stop
        return True


def state(model) -> dict[str, th.Tensor]:
    """Every tensor of the model's weights and optimizer states, flattened to one dict."""
    flat: dict[str, th.Tensor] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}", v)
        elif isinstance(value, list | tuple):
            for k, v in enumerate(value):
                walk(f"{prefix}.{k}", v)
        elif isinstance(value, th.Tensor):
            flat[prefix] = value.detach().clone()
        elif isinstance(value, float | int):
            flat[prefix] = th.tensor(value)

    walk("", model.get_parameters())
    return flat


def assert_same(a, b) -> None:
    sa, sb = state(a), state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert th.equal(sa[k], sb[k]), k
    assert a.n_pretrain_steps == b.n_pretrain_steps == STEPS and a._n_updates == b._n_updates


@pytest.mark.parametrize("name", list(BUILDERS))
def test_a_stopped_pretraining_resumes_to_the_uninterrupted_weights(name, data, tmp_path) -> None:
    build = BUILDERS[name]
    whole = offline.pretrain(build(), data, STEPS, schedule_steps=2 * STEPS)
    folder = tmp_path / "pretrain.partial"
    with pytest.raises(Stop):
        pretrain_resumable(build(), data, STEPS, folder, fingerprint={"case": name}, every=20,
                           callback=StopAt(45), schedule_steps=2 * STEPS)
    progress = json.loads((folder / "progress.json").read_text())
    assert progress["steps"] == 40 and [p.name for p in folder.glob("model_*.zip")] == ["model_40.zip"]
    resumed, info = pretrain_resumable(build(), data, STEPS, folder, fingerprint={"case": name}, every=20,
                                       schedule_steps=2 * STEPS)
    assert info.steps == 40 and info.seconds == progress["seconds"] > 0
    assert_same(resumed, whole)
    # the last step is committed too: run again, the finished pretraining is returned with no gradient step
    assert json.loads((folder / "progress.json").read_text())["steps"] == STEPS
    again, info = pretrain_resumable(build(), data, STEPS, folder, fingerprint={"case": name}, every=20,
                                     schedule_steps=2 * STEPS, callback=StopAt(1))
    assert info.steps == STEPS
    assert_same(again, whole)


def test_a_checkpoint_of_another_start_is_discarded(data, tmp_path) -> None:
    folder = tmp_path / "pretrain.partial"
    with pytest.raises(Stop):
        pretrain_resumable(BUILDERS["iql"](), data, STEPS, folder, fingerprint={}, every=20, callback=StopAt(30))
    other = offline.IQL("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=16,
                        learning_rate=schedule, seed=5, device="cpu")
    with pytest.warns(UserWarning, match=r"other settings \(start_policy_sha256 differ\)"):
        model, info = pretrain_resumable(other, data, STEPS, folder, fingerprint={}, every=20)
    assert info.steps == 0 and model is other and model.n_pretrain_steps == STEPS


def test_a_pretraining_job_stopped_midway_resumes_and_saves_the_same_model(tiny_experiment, tmp_path) -> None:
    """The stage's job: checkpoints beside its model, a stop resumed to the same saved model as one go (and as
    one chunk), the summary saying where it resumed, the checkpoint folder removed."""
    config, _ = tiny_experiment
    paths = run_paths(config, 0, tmp_path / "runs")
    kwargs = pretrain_job_kwargs(config, 0, paths, 1, fine_tune_horizon=500)  # iql, 30 steps
    kwargs.pop("model_path")

    def job(out: str, **more):
        return pretrain_candidate(**kwargs, model_path=str(tmp_path / out / "model.zip"), **more)

    one_go = job("one", checkpoint_every=5000)
    job("chunked", checkpoint_every=10)
    seen = []

    def stopping(n: int) -> None:
        seen.append(n)
        if sum(seen) >= 25:
            raise Stop

    with pytest.raises(Stop):
        job("stopped", checkpoint_every=10, progress=stopping)
    folder = pretrain_checkpoint_dir(tmp_path / "stopped" / "model.zip")
    assert json.loads((folder / "progress.json").read_text())["steps"] == 20
    resumed = job("stopped", checkpoint_every=10)
    assert resumed["resumed_at_step"] == 20 and "resumed_at_step" not in one_go and not folder.exists()
    cls = offline.IQL
    models = [cls.load(tmp_path / out / "model.zip", device="cpu") for out in ("one", "chunked", "stopped")]
    for other in models[1:]:
        for (k, a), (_, b) in zip(models[0].policy.state_dict().items(), other.policy.state_dict().items()):
            assert th.equal(a, b), k
    assert np.isfinite(resumed["seconds"]) and resumed["seconds"] > 0
    # keep_checkpoint (a bank job that records next): the finished pretraining stays; a rerun takes no step
    kept = job("kept", checkpoint_every=10, keep_checkpoint=True)
    folder = pretrain_checkpoint_dir(tmp_path / "kept" / "model.zip")
    assert "resumed_at_step" not in kept and json.loads((folder / "progress.json").read_text())["steps"] == 30
    assert kwargs["tensorboard_log"] and Path(kwargs["tensorboard_log"]).is_absolute()
    with zipfile.ZipFile(folder / "model_30.zip") as saved:  # no path of this machine in a checkpoint that is carried
        data = saved.read("data").decode()
    assert kwargs["tensorboard_log"] not in data and '"tensorboard_log": null' in data
    (tmp_path / "kept" / "model.zip").unlink()
    reported: list[int] = []
    again = job("kept", checkpoint_every=10, progress=reported.append)
    assert again["resumed_at_step"] == 30 and reported == [30] and not folder.exists()  # no step of its own
    for (k, a), (_, b) in zip(models[0].policy.state_dict().items(),
                              cls.load(tmp_path / "kept" / "model.zip", device="cpu").policy.state_dict().items()):
        assert th.equal(a, b), k


@pytest.mark.parametrize("kwargs", [{"learning_rate": schedule}, {"target_update_interval": 2}, {}])
def test_a_stock_models_pretraining_does_not_depend_on_a_callback(kwargs, data) -> None:
    """A progress bar (a callback) used to make SB3's train() run one step per call, and its absence 100: with a
    learning-rate schedule or a target_update_interval that changed the numbers."""
    def build():
        return SAC("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, batch_size=16, buffer_size=1000,
                   seed=4, device="cpu", **kwargs)

    class Count(BaseCallback):
        def _on_step(self) -> bool:
            return True

    plain = offline.pretrain(build(), data, STEPS)
    watched = offline.pretrain(build(), data, STEPS, callback=Count())
    for k, v in state(plain).items():
        assert th.equal(v, state(watched)[k]), k
