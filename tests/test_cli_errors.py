"""`sb3-active run/pretrain/select` in this process: user mistakes give one clear message, exit 2 and
nothing trained; the dataset recipes; the offline and online stages run separately."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from sb3_active.experiments.cli import main

CONFIG = """
exp:
  env_id: Pendulum-v1
  dataset:
    id: DATASET
    COLLECT
  candidates:
    - algo: td3bc
  pretrain_steps: 10
  budget: 400
  train_steps: 100
  eval_steps: 100
"""


def write_config(tmp_path: Path, dataset_id: str, collect: str = "", env_id: str = "Pendulum-v1") -> Path:
    text = textwrap.dedent(CONFIG).replace("DATASET", dataset_id).replace("COLLECT", collect)
    path = tmp_path / "exp.yml"
    path.write_text(text.replace("Pendulum-v1", env_id))
    return path


def run_and_get_error(path: Path, tmp_path: Path, capsys, *extra: str) -> str:
    code = main(["run", str(path), "--run-dir", str(tmp_path / "runs"), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert not (tmp_path / "runs" / "exp" / "seed_0" / "candidates").exists()  # nothing trained
    return err


def test_missing_dataset_without_recipe(tmp_path: Path, capsys):
    path = write_config(tmp_path, "test/nowhere/none-v0")
    err = run_and_get_error(path, tmp_path, capsys)
    assert "dataset 'test/nowhere/none-v0' is not in the local Minari root" in err
    assert "sb3-active collect" in err and "collect: recipe" in err


def test_behavior_checkpoint_from_an_unset_variable(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.delenv("SB3ACTIVE_BEHAVIOR_DIR", raising=False)
    collect = "collect: {policy: $SB3ACTIVE_BEHAVIOR_DIR/Pendulum-v1/medium.zip, n_steps: 100}"
    path = write_config(tmp_path, "test/pendulum/unset-var-v0", collect)
    err = run_and_get_error(path, tmp_path, capsys)
    assert "key 'exp.dataset.collect.policy'" in err
    assert "$SB3ACTIVE_BEHAVIOR_DIR" in err and "--behavior-policy PATH" in err
    err = run_and_get_error(path, tmp_path, capsys, "--behavior-policy", str(tmp_path / "missing.zip"))
    assert "missing.zip" in err


def test_dataset_of_another_env(tmp_path: Path, capsys):
    from sb3_active.data import collect

    collect("Pendulum-v1", "random", n_steps=50, dataset_id="test/pendulum/other-env-v0")
    path = write_config(tmp_path, "test/pendulum/other-env-v0", env_id="MountainCarContinuous-v0")
    err = run_and_get_error(path, tmp_path, capsys)
    assert "key 'exp.env_id' is 'MountainCarContinuous-v0'" in err
    assert "collected on 'Pendulum-v1'" in err


def test_run_dir_of_another_config_is_refused(tmp_path: Path, capsys):
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.layout import prepare_run_dir, run_paths

    path = write_config(tmp_path, "test/pendulum/other-env-v0")
    config = load_config(path)
    paths = run_paths(config, 0, tmp_path / "runs")
    prepare_run_dir(config, paths, 0)
    path.write_text(path.read_text().replace("algo: td3bc", "algo: iql"))
    changed = load_config(path)
    from sb3_active.errors import ExperimentError

    prepare_run_dir(changed, paths, 0)  # no candidate started: a fixed config is accepted (issue 13)
    paths.candidate_dir(changed.candidates[0].name).mkdir(parents=True)
    paths.candidate_file(changed.candidates[0].name).write_text("{}")  # this one has started now
    path.write_text(path.read_text().replace("algo: iql", "algo: iql\n      hyperparams: {batch_size: 64}"))
    with pytest.raises(ExperimentError, match="was made by another config: candidate.s. iql differ"):
        prepare_run_dir(load_config(path), paths, 0)


def test_select_before_pretrain(tmp_path: Path, capsys):
    from sb3_active.data import collect, dataset_exists

    if not dataset_exists("test/pendulum/other-env-v0"):
        collect("Pendulum-v1", "random", n_steps=50, dataset_id="test/pendulum/other-env-v0")
    path = write_config(tmp_path, "test/pendulum/other-env-v0")
    code = main(["select", str(path), "--run-dir", str(tmp_path / "runs"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "candidates not pretrained yet: td3bc" in err and "sb3-active pretrain" in err


def test_train_recipe_trains_a_behaviour_policy_then_collects(tmp_path: Path):
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.stages import ensure_dataset

    collect = (
        "collect: {policy: train, n_steps: 150, action_noise: 0.1, "
        "train: {algo: sac, steps: 120, hyperparams: {learning_starts: 100, policy_kwargs: 'dict(net_arch=[8])'}}}"
    )
    config = load_config(write_config(tmp_path, "test/pendulum/trained-behavior-v0", collect))
    data = ensure_dataset(config, behavior_dir=tmp_path / "behavior")
    assert (tmp_path / "behavior" / "behavior_policy.zip").is_file()
    assert data.n_transitions == 150 and data.env_spec.id == "Pendulum-v1"
    assert "behavior_policy.zip" in str(data.metadata)
    assert ensure_dataset(config, behavior_dir=tmp_path / "behavior") is data  # found, not collected again


def test_pretrain_then_select(tmp_path: Path, capsys):
    from sb3_active.data import collect, dataset_exists

    if not dataset_exists("test/pendulum/other-env-v0"):
        collect("Pendulum-v1", "random", n_steps=50, dataset_id="test/pendulum/other-env-v0")
    path = write_config(tmp_path, "test/pendulum/other-env-v0")
    text = path.read_text().replace("budget: 400", "budget: 600\n  pseudo_value: -1200.0")
    path.write_text(text.replace("eval_steps: 100", "eval_steps: 200"))
    runs = str(tmp_path / "runs")
    assert main(["pretrain", str(path), "--run-dir", runs, "--workers", "0", "--no-progress"]) == 0
    seed_dir = tmp_path / "runs" / "exp" / "seed_0"
    assert (seed_dir / "candidates" / "td3bc" / "model.zip").is_file()
    assert not (seed_dir / "online").exists() and "Report:" not in capsys.readouterr().out
    assert main(["select", str(path), "--run-dir", runs, "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "Pretraining" not in captured.err and "Report:" in captured.out
    assert len(json.loads((seed_dir / "online" / "history.json").read_text())) == 2
    # a started online stage refuses other settings with a message naming them
    path.write_text(path.read_text().replace("budget: 600", "budget: 900"))
    assert main(["select", str(path), "--run-dir", runs, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "budget: 600 -> 900" in err and "delete" in err and "Traceback" not in err
