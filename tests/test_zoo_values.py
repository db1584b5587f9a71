"""Bad values a user can write, given to each surface (YAML / command line / Python API): one clear
``SB3ActiveError`` each, naming the key or argument, before anything is trained or spent (issue 21).

Each surface is one parametrized table: add a row to cover another value."""

from __future__ import annotations

import json
import math
import textwrap
import warnings
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3 import SAC

from sb3_active import ActiveO2O
from sb3_active.errors import BudgetError, ConfigError, LineageError, RunDirError, SB3ActiveError
from sb3_active.experiments.cli import main
from sb3_active.experiments.config import load_config

BASE = textwrap.dedent(
    """
    exp:
      env_id: Pendulum-v1
      dataset:
        id: test/pendulum/values-never-collected-v0
        collect: {policy: random, n_steps: 100, seed: 0, action_noise: 0.0}
      candidates:
        - algo: td3
          hyperparams: {batch_size: 16, learning_rate: !!float 3e-4, noise_type: normal, noise_std: 0.1}
      pretrain_steps: 10
      budget: 600
      train_steps: 100
      eval_steps: 200
      rule: active
      rule_kwargs: {window: 3}
      seeds: [0]
      fixed_reset_seed: 0
      pseudo_value: -1200.0
    """
)


# ----------------------------------------------------------------------------------------------- YAML
YAML_CASES = [
    # (what the base line becomes, the key the message names)
    ("learning_rate: !!float 3e-4", "learning_rate: .inf", "candidates[0].hyperparams.learning_rate"),
    ("learning_rate: !!float 3e-4", "learning_rate: .nan", "candidates[0].hyperparams.learning_rate"),
    ("batch_size: 16", "batch_size: .inf", "candidates[0].hyperparams.batch_size"),
    ("noise_std: 0.1", "noise_std: .nan", "candidates[0].hyperparams.noise_std"),
    ("noise_std: 0.1", "noise_std: -1", "candidates[0].hyperparams.noise_std"),
    ("noise_std: 0.1", "noise_std: .inf", "candidates[0].hyperparams.noise_std"),
    ("pseudo_value: -1200.0", "pseudo_value: .nan", "exp.pseudo_value"),
    ("pseudo_value: -1200.0", "pseudo_value: .inf", "exp.pseudo_value"),
    ("pseudo_value: -1200.0", "pseudo_value: -.inf", "exp.pseudo_value"),
    ("pseudo_value: -1200.0", "pseudo_value: 1" + "0" * 400, "exp.pseudo_value"),  # an int beyond any float
    ("learning_rate: !!float 3e-4", "learning_rate: 1" + "0" * 400, "candidates[0].hyperparams.learning_rate"),
    ("action_noise: 0.0", "action_noise: -1", "exp.dataset.collect.action_noise"),
    ("action_noise: 0.0", "action_noise: .nan", "exp.dataset.collect.action_noise"),
    ("budget: 600", "budget: .nan", "exp.budget"),
    ("budget: 600", "budget: .inf", "exp.budget"),
    ("budget: 600", "budget: 1e400", "exp.budget"),
    ("eval_steps: 200", "eval_steps: .nan", "exp.eval_steps"),
    ("train_steps: 100", "train_steps: .inf", "exp.train_steps"),
    ("pretrain_steps: 10", "pretrain_steps: .nan", "pretrain_steps"),
    ("seeds: [0]", "seeds: [4294967296]", "exp.seeds[0]"),
    ("seeds: [0]", "seeds: [4294968]", "exp.seeds[0]"),  # its model seed 1000 * seed would pass 2**32
    ("seeds: [0]", "seeds: [.nan]", "exp.seeds[0]"),
    ("seed: 0, action_noise", "seed: 4294967296, action_noise", "exp.dataset.collect.seed"),
    ("fixed_reset_seed: 0", "fixed_reset_seed: 4294967296", "exp.fixed_reset_seed"),
    ("window: 3", "window: 1e300", "window"),
    ("window: 3", "window: .nan", "exp.rule_kwargs"),
    ("seeds: [0]", "seeds: [0]\n  device: cuda:7", "exp.device"),
    ("seeds: [0]", "seeds: [0]\n  device: gpu", "exp.device"),
    # gradient_steps: .nan was accepted, the others a TypeError traceback after an env step (benchmarks/faults.py)
    ("batch_size: 16", "batch_size: 16, gradient_steps: .nan", "candidates[0].hyperparams.gradient_steps"),
    ("batch_size: 16", "batch_size: 16, gradient_steps: .inf", "candidates[0].hyperparams.gradient_steps"),
    ("batch_size: 16", "batch_size: 16, gradient_steps: 1.5", "candidates[0].hyperparams.gradient_steps"),
    ("batch_size: 16", "batch_size: 16, gradient_steps: abc", "candidates[0].hyperparams.gradient_steps"),
    ("batch_size: 16", "batch_size: 16, gradient_steps: -2", "candidates[0].hyperparams.gradient_steps"),
]


@pytest.mark.parametrize(("old", "new", "key"), YAML_CASES, ids=[c[1][:40] for c in YAML_CASES])
def test_bad_yaml_values_are_refused_at_load_time_and_nothing_is_trained(tmp_path, capsys, old, new, key):
    assert old in BASE
    path = tmp_path / "exp.yml"
    path.write_text(BASE.replace(old, new))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key in str(info.value), str(info.value)
    assert str(path) in str(info.value)
    code = main(["run", str(path), "--run-dir", str(tmp_path / "runs"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and key in err
    assert len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "runs").exists()  # no dataset collected, nothing pretrained


def test_a_model_that_cannot_be_built_is_one_line_naming_the_key(tmp_path, capsys):
    """torch's error for a batch of 2**64 rows carries C++ frames on further lines: the message keeps the first."""
    path = tmp_path / "exp.yml"
    path.write_text(BASE.replace("values-never-collected-v0", "values-built-v0").replace(
        "batch_size: 16", "batch_size: 18446744073709551616"))
    code = main(["run", str(path), "--run-dir", str(tmp_path / "runs"), "--no-progress", "--workers", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if "error:" in line]
    assert code == 2 and len(errors) == 1 and "key 'batch_size'" in errors[0], err
    assert errors[0] == err[-1] and "Nothing was trained" in err[-1], err
    assert not any((tmp_path / "runs").rglob("model.zip"))


def test_gradient_steps_of_sb3_are_accepted(tmp_path):
    path = tmp_path / "exp.yml"
    for value in (-1, 0, 4):
        path.write_text(BASE.replace("batch_size: 16", f"batch_size: 16, gradient_steps: {value}"))
        assert load_config(path).candidates[0].hyperparams["gradient_steps"] == value


def test_the_base_config_and_its_limits_are_accepted(tmp_path):
    path = tmp_path / "exp.yml"
    path.write_text(BASE.replace("seeds: [0]", "seeds: [0, 4294967]").replace("window: 3", "window: 3.0"))
    config = load_config(path)
    assert config.seeds == (0, 4294967) and config.candidate_seed(4294967, 0) < 2**32


# ------------------------------------------------------------------------------------------- command line
def _bank_like(tmp_path: Path) -> dict:
    from sb3_active.selection.bank import CURVE_BANK_FORMAT, CURVE_BANK_VERSION

    return {"format": CURVE_BANK_FORMAT, "version": CURVE_BANK_VERSION}


CLI_CASES = [
    # (argv with FILE = an existing file, CONFIG = the base config, BANK = a JSON file written by the case; the
    #  text the one-line error names; what BANK holds)
    (["run", "CONFIG", "--run-dir", "FILE"], "argument --run-dir", None),
    (["run", "CONFIG", "--run-dir", "FILE/sub"], "argument --run-dir", None),
    (["pretrain", "CONFIG", "--run-dir", "FILE"], "argument --run-dir", None),
    (["select", "CONFIG", "--run-dir", "FILE"], "argument --run-dir", None),
    (["bank", "CONFIG", "--run-dir", "FILE"], "argument --run-dir", None),
    (["configs", "--out", "FILE"], "argument --out", None),
    (["replay", "BANK", "--out", "FILE"], "argument --out", None),
    (["run", "CONFIG", "--ray-address", "auto"], "argument --ray-address", None),
    (["run", "CONFIG", "--backend", "local", "--ray-address", "auto"], "argument --ray-address", None),
    (["bank", "CONFIG", "--ray-address", "auto"], "argument --ray-address", None),
    (["replay", "BANK"], "BANK", {"hello": 1}),
    (["replay", "BANK"], "BANK", [1, 2, 3]),
    (["replay", "BANK"], "BANK", "garbled"),
    (["replay", "BANK"], "BANK", "partial"),
    (["replay", "BANK"], "BANK", "values"),
    # found by benchmarks/faults.py: a binary config and a garbage checkpoint were tracebacks, a YAML error 3 lines
    (["run", "BANK"], "BANK", "garbled"),
    (["run", "BANK"], "not valid YAML", "unclosed"),
    (["collect", "Pendulum-v1", "--steps", "10", "--dataset-id", "test/values/garbage-policy-v0", "--policy", "BANK"],
     "BANK", "garbled"),
]


@pytest.mark.parametrize(("argv", "names", "bank"), CLI_CASES, ids=[" ".join(c[0]) + f" {c[2]}" for c in CLI_CASES])
def test_bad_command_lines_are_one_line_exit_2_and_nothing_is_done(tmp_path, capsys, argv, names, bank):
    config = tmp_path / "exp.yml"
    config.write_text(BASE)
    existing = tmp_path / "a_file"
    existing.write_text("not a folder")
    bank_path = tmp_path / "bank.json"
    if bank == "garbled":
        bank_path.write_bytes(b"\xff\xfe{\x00garbage")
    elif bank == "unclosed":
        bank_path.write_text("exp: [\n")
    elif bank == "partial":
        bank_path.write_text(json.dumps(_bank_like(tmp_path)))
    elif bank == "values":
        bank_path.write_text(json.dumps({**_bank_like(tmp_path), "values": "abc", "true_values": None, "names": None,
                                         "configs": None, "train_steps": 1, "eval_steps": 1, "pseudo_value": 0.0,
                                         "env_id": None, "dataset_id": None, "seeds": None, "metadata": {},
                                         "n_lineages": 1, "n_iterations": 1}))
    else:
        bank_path.write_text(json.dumps(bank))
    subs = {"CONFIG": str(config), "FILE": str(existing), "BANK": str(bank_path)}
    argv = [subs.get(a, a.replace("FILE", str(existing))) for a in argv] + (["--no-progress"] if argv[0] in (
        "run", "pretrain", "select", "bank") else [])
    before = sorted(p.name for p in tmp_path.iterdir())
    try:
        code = main(argv)
    except SystemExit as exc:  # argument errors exit while the command line is parsed
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert subs.get(names, names) in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written: no runs/, no replay output
    assert existing.read_text() == "not a folder"


# ------------------------------------------------------------------------------------------------ Python API
def _pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


def _sac() -> SAC:
    return SAC("MlpPolicy", _pendulum(), policy_kwargs={"net_arch": [8]}, learning_starts=0, batch_size=16,
               buffer_size=500, seed=0)


CONSTRUCTOR_CASES = [
    # (keyword arguments of ActiveO2O, error type, the name the message gives)
    ({"seed": "x"}, LineageError, "seed"),
    ({"seed": -1}, LineageError, "seed"),
    ({"seed": 1.5}, LineageError, "seed"),
    ({"seed": math.nan}, LineageError, "seed"),
    ({"pseudo_value": math.nan}, LineageError, "pseudo_value"),
    ({"pseudo_value": math.inf}, LineageError, "pseudo_value"),
    ({"pseudo_value": "-100"}, LineageError, "pseudo_value"),
    ({"pseudo_value": 10**400}, LineageError, "pseudo_value"),
    ({"train_steps": math.nan}, LineageError, "train_steps"),
    ({"train_steps": math.inf}, LineageError, "train_steps"),
    ({"eval_steps": math.nan}, LineageError, "eval_steps"),
    ({"eval_episodes": math.inf}, LineageError, "eval_episodes"),
    ({"pseudo_value_episodes": "ten"}, LineageError, "pseudo_value_episodes"),
    ({"journal_every": math.nan}, LineageError, "journal_every"),
    ({"log_interval": None}, LineageError, "log_interval"),
    ({"run_dir": "FILE"}, RunDirError, "FILE"),
    ({"run_dir": "FILE/sub"}, RunDirError, "FILE"),
    # found by benchmarks/faults.py: the selection core's plain ValueError came through
    ({"rule": "nosuch"}, LineageError, "nosuch"),
    ({"rule": None}, LineageError, "rule"),
    ({"rule": "active", "window": 0}, LineageError, "window"),
    ({"rule": "active", "window": "x"}, LineageError, "window"),
    ({"rule": "fta", "rule_kwargs": {"nosuch": 1}}, LineageError, "nosuch"),
    ({"rule_kwargs": "x"}, LineageError, "rule_kwargs"),
    ({"fixed_reset_seed": -1}, LineageError, "fixed_reset_seed"),  # was gymnasium's error after 100 env steps
    ({"fixed_reset_seed": "x"}, LineageError, "fixed_reset_seed"),
    ({"fixed_reset_seed": math.nan}, LineageError, "fixed_reset_seed"),
    ({"fixed_reset_seed": 2**32}, LineageError, "fixed_reset_seed"),
    ({"run_dir": 5}, LineageError, "run_dir"),
    ({"tensorboard_log": 5}, LineageError, "tensorboard_log"),
    ({"tensorboard_log": "FILE"}, RunDirError, "tensorboard_log"),
    ({"env": "NoSuchEnv-v0"}, LineageError, "NoSuchEnv"),
]


@pytest.mark.parametrize(("kwargs", "error", "names"), CONSTRUCTOR_CASES, ids=[repr(c[0])[:40] for c in CONSTRUCTOR_CASES])
def test_bad_constructor_arguments_are_refused_naming_them(tmp_path, kwargs, error, names):
    existing = tmp_path / "a_file"
    existing.write_text("not a folder")
    kwargs = {k: (v.replace("FILE", str(existing)) if k in ("run_dir", "tensorboard_log") and isinstance(v, str)
                  else v) for k, v in kwargs.items()}
    settings = {"env": _pendulum, "train_steps": 50, "eval_steps": 50, "run_dir": tmp_path / "run",
                "pseudo_value": -1000.0, **kwargs}
    with pytest.raises(error) as info:
        ActiveO2O([_sac()], **settings)
    assert isinstance(info.value, SB3ActiveError)
    assert names.replace("FILE", str(existing)) in str(info.value), str(info.value)
    assert not (tmp_path / "run" / "state.json").exists()
    assert existing.read_text() == "not a folder"


LEARN_CASES = [
    # (learn's budget, ActiveO2O keyword arguments, the name the message gives)
    (None, {}, "budget"),
    (math.nan, {}, "budget"),
    (math.inf, {}, "budget"),
    (1e400, {}, "budget"),
    ("500", {}, "budget"),
    (-100, {}, "budget"),
    (500, {"window": 1e300}, "window"),
    (500, {"window": 8}, "window"),  # longer than the 2 pseudo-estimates + the 5 iterations the budget pays for
]


@pytest.mark.parametrize(("budget", "kwargs", "names"), LEARN_CASES, ids=[f"{c[0]!r}-{c[1]}" for c in LEARN_CASES])
def test_bad_budgets_are_refused_at_learn_before_anything_is_spent(tmp_path, budget, kwargs, names):
    selector = ActiveO2O([_sac()], env=_pendulum, train_steps=50, eval_steps=50, run_dir=tmp_path / "run",
                         pseudo_value=-1000.0, **kwargs)
    with pytest.raises(BudgetError) as info:
        selector.learn(budget)
    assert isinstance(info.value, ValueError)  # as the builtin errors before were, mostly
    assert names in str(info.value), str(info.value)
    assert selector.ledger is None and selector.lineages[0].model.num_timesteps == 0
    assert not (tmp_path / "run" / "state.json").exists()
    selector.close()


def test_a_window_filled_by_the_budget_is_accepted(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        selector = ActiveO2O([_sac()], env=_pendulum, train_steps=50, eval_steps=50, run_dir=tmp_path / "run",
                             pseudo_value=-1000.0, window=3)
    selector.learn(2 * 100)  # N = 2 < 3: the smallest window is always allowed
    assert len(selector.history) == 2
    selector.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        selector = ActiveO2O([_sac()], env=_pendulum, train_steps=50, eval_steps=50, run_dir=tmp_path / "run7",
                             pseudo_value=-1000.0, window=7)
    selector.learn(5 * 100)  # N = 5: the forecast list ends with 2 + 5 = 7 values, so a window of 7 is filled
    assert len(selector.history) == 5
    selector.close()
