"""Zoo configs: loading in rl-zoo's dialect, grid expansion, every validation error."""

from __future__ import annotations

import glob
import textwrap
from pathlib import Path

import pytest
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

from sb3_active.experiments.build import build_model, resolve_hyperparams
from sb3_active.experiments.config import (
    ConfigError,
    algorithm_registry,
    load_config,
    load_configs,
    parse_policy_kwargs,
)
from sb3_active.selection.budget import iterations_in_budget
from sb3_active.selection.rules import RULES, make_rule

REPO = Path(__file__).resolve().parent.parent

BASE = """
exp:
  env_id: Pendulum-v1
  dataset: {id: test/pendulum/random-v0, collect: {policy: random, n_steps: 500}}
  candidates:
    - algo: [td3bc, iql]
      hyperparams: {policy_kwargs: "dict(net_arch=[8, 8])"}
  pretrain_steps: 10
  budget: 2000
  train_steps: 200
  eval_steps: 200
"""


def write(tmp_path: Path, text: str, name: str = "c.yml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def with_changes(tmp_path: Path, old: str, new: str) -> Path:
    assert old in BASE, old
    return write(tmp_path, BASE.replace(old, new))


def test_paper_grid_is_16_candidates_with_resolved_defaults():
    config = load_config(REPO / "zoo_configs" / "hopper-medium.yml")
    assert len(config.candidates) == 16
    registry = algorithm_registry()
    names = config.candidate_names
    assert len(set(names)) == 16
    for algo in ("awac", "iql", "calql", "rebrac"):
        mine = [c for c in config.candidates if c.algo == algo]
        assert len(mine) == 4
        import inspect

        defaults = inspect.signature(registry[algo].__init__).parameters
        bs = sorted({c.hyperparams.get("batch_size", defaults["batch_size"].default) for c in mine})
        assert bs == [defaults["batch_size"].default // 2, defaults["batch_size"].default]
        lr_names = ["learning_rate", "actor_learning_rate"] if algo == "calql" else ["learning_rate"]
        for lr in lr_names:  # Cal-QL's two learning rates are halved together
            lrs = sorted({c.hyperparams.get(lr, defaults[lr].default) for c in mine})
            assert lrs == pytest.approx([defaults[lr].default / 2, defaults[lr].default])
        if algo == "calql":
            assert all(("learning_rate" in c.hyperparams) == ("actor_learning_rate" in c.hyperparams) for c in mine)
    assert config.budget == 1_000_000 and config.candidates[0].pretrain_steps == 200_000
    assert config.n_iterations == 200
    assert config.rule == "active_hedge" and config.rule_kwargs == {"window": 3}
    assert config.seeds == (0, 1, 2, 3)


@pytest.mark.parametrize("path", sorted(glob.glob(str(REPO / "zoo_configs" / "*.yml"))))
def test_every_shipped_config_loads(path: str):
    configs = load_configs(path)
    assert configs
    for config in configs.values():
        assert config.n_iterations >= len(config.candidates)


def test_rl_zoo_dialect(tmp_path: Path):
    path = write(
        tmp_path,
        """
        exp:
          env_id: Pendulum-v1
          dataset: test/pendulum/random-v0
          candidates:
            - algo: td3bc
              hyperparams:
                learning_rate: lin_1e-3
                policy_kwargs: "dict(net_arch=dict(pi=[8], qf=[16, 16]), activation_fn=nn.Tanh)"
            - algo: sac
              hyperparams: {buffer_size: !!float 1e4, gamma: 1e-1}
          pretrain_steps: !!float 1e2
          budget: !!float 1e4
          train_steps: 1000
          eval_steps: 1000
        """,
    )
    config = load_config(path)
    assert config.budget == 10_000 and config.candidates[0].pretrain_steps == 100
    td3bc, sac = config.candidates
    assert sac.hyperparams["gamma"] == pytest.approx(0.1)  # plain 1e-1 is a float too
    kwargs = resolve_hyperparams(td3bc.hyperparams)
    assert isinstance(kwargs["learning_rate"], LinearSchedule)
    assert kwargs["learning_rate"](1.0) == pytest.approx(1e-3) and kwargs["learning_rate"](0.0) == 0.0
    assert kwargs["policy_kwargs"] == {"net_arch": {"pi": [8], "qf": [16, 16]}, "activation_fn": nn.Tanh}


def test_grid_is_a_cartesian_product_with_multipliers(tmp_path: Path):
    text = BASE.replace("budget: 2000", "budget: 8000").replace(
        'hyperparams: {policy_kwargs: "dict(net_arch=[8, 8])"}',
        "grid: {batch_size: [default, x0.5, 64], gamma: [0.9, 0.99]}",
    )
    path = write(tmp_path, text)
    config = load_config(path)
    assert len(config.candidates) == 2 * 3 * 2
    first = config.candidates[0]
    assert first.grid_point == {"batch_size": "default", "gamma": 0.9}
    assert "batch_size" not in first.hyperparams  # default = not set
    default_bs = registry_default("td3bc", "batch_size")
    halves = [c for c in config.candidates if c.grid_point["batch_size"] == "x0.5"]
    assert {c.hyperparams["batch_size"] for c in halves} == {default_bs // 2, registry_default("iql", "batch_size") // 2}
    assert config.candidates[0].name == "td3bc-batch_size=default-gamma=0.9"


def registry_default(algo: str, name: str):
    import inspect

    return inspect.signature(algorithm_registry()[algo].__init__).parameters[name].default


def test_policy_kwargs_evaluator_refuses_code():
    assert parse_policy_kwargs("dict(net_arch=[64, 64], activation_fn=th.nn.ReLU, log_std_init=-2)") == {
        "net_arch": [64, 64],
        "activation_fn": nn.ReLU,
        "log_std_init": -2,
    }
    for bad in ("__import__('os').system('true')", "dict(a=open('x'))", "[1, 2]", "dict(a=1 + 2)", "dict(a=os.sep)"):
        with pytest.raises((ValueError, TypeError)):
            parse_policy_kwargs(bad)


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ("budget: 2000", "budget: 2000\n  bugdet: 3", ["'exp.bugdet'", "unknown key", "budget", "train_steps"]),
        ("algo: [td3bc, iql]", "algo: [td3bc, dqn]", ["'exp.candidates[0].algo'", "'dqn'", "iql", "td3bc"]),
        ("policy_kwargs:", "not_a_param: 1, policy_kwargs:", ["candidates[0].hyperparams.not_a_param", "batch_size"]),
        ('"dict(net_arch=[8, 8])"', '"dict(net_arch=os.getcwd())"', ["policy_kwargs", "not allowed"]),
        ("budget: 2000", "budget: 300", ["'exp.budget'", "one iteration"]),
        ("budget: 2000", "budget: 600", ["'exp.budget'", "2 candidates", "at least 800"]),
        ("budget: 2000", "budget: 1e6x", ["'exp.budget'", "integer"]),
        ("train_steps: 200", "train_steps: 20.5", ["'exp.train_steps'", "integer"]),
        ("eval_steps: 200", "eval_steps: 200\n  rule: bandit", ["'exp.rule'", "'bandit'", "active", "fta"]),
        ("eval_steps: 200", "eval_steps: 200\n  rule_kwargs: {c: 2}", ["'exp.rule_kwargs.c'", "window"]),
        ("eval_steps: 200", "eval_steps: 200\n  rule_kwargs: {window: 1}", ["'exp.rule_kwargs'", "window must be"]),
        ("eval_steps: 200", "eval_steps: 200\n  seeds: [1, 1]", ["'exp.seeds'", "duplicates"]),
        ("n_steps: 500", "steps: 500", ["'exp.dataset.collect.steps'", "n_steps"]),
        ("policy: random", "policy: train, train: {algo: ppo}", ["dataset.collect.train.algo", "'ppo'", "sac"]),
        ("  env_id: Pendulum-v1\n", "", ["'exp.env_id'", "missing"]),
        ("policy_kwargs:", "seed: 3, policy_kwargs:", ["hyperparams.seed", "top-level 'seeds'"]),
        ("policy_kwargs:", "learning_rate: lin_fast, policy_kwargs:", ["learning_rate", "lin_<number>"]),
    ],
)
def test_validation_errors_name_file_key_and_allowed_values(tmp_path: Path, old: str, new: str, fragments):
    path = with_changes(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_file_level_errors(tmp_path: Path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.yml")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(write(tmp_path, "exp: [unclosed"))
    two = write(tmp_path, BASE + BASE.replace("exp:", "other:"), "two.yml")
    with pytest.raises(ConfigError, match="several experiments.*exp, other"):
        load_config(two)
    with pytest.raises(ConfigError, match="no experiment 'nope'. Allowed: exp, other"):
        load_config(two, "nope")
    assert load_config(two, "other").name == "other"


def test_build_model_applies_hyperparameters(tmp_path: Path):
    import gymnasium as gym

    path = with_changes(tmp_path, "policy_kwargs:", "noise_type: normal, noise_std: 0.3, gamma: 0.9, policy_kwargs:")
    config = load_config(path)
    td3bc = config.candidates[0]
    model = build_model(td3bc, gym.make("Pendulum-v1"), seed=3, device="cpu")
    assert type(model) is algorithm_registry()["td3bc"]
    assert model.gamma == 0.9 and model.seed == 3
    assert model.action_noise is not None
    assert model.policy.actor.mu[0].out_features == 8



def _budget_config(tmp_path: Path, rule: str) -> Path:
    text = (
        BASE.replace("algo: [td3bc, iql]", "algo: [td3bc, iql, awac]")
        .replace("budget: 2000", "budget: 4000")
        .replace("train_steps: 200", "train_steps: 1000")
        .replace("eval_steps: 200", f"eval_steps: 1000\n  rule: {rule}")
    )
    return write(tmp_path, text, f"{rule}.yml")


@pytest.mark.parametrize("rule", sorted(RULES))
def test_every_rule_gets_its_budget_checked_when_the_config_loads(tmp_path: Path, rule: str):
    """K = 3, budget 4000, iterations of 1000 + 1000: 2 iterations, fewer than a tour of the candidates.

    Every rule that must fine-tune each candidate once (active, ucb, fta, active_commit, active_hedge, ...)
    is refused when the file loads, before any candidate is pretrained; the others load.
    """
    path = _budget_config(tmp_path, rule)
    if make_rule(rule).min_transitions(3, 1000, 1000) > 4000:
        with pytest.raises(ConfigError) as info:
            load_config(path)
        message = str(info.value)
        assert "'exp.budget'" in message and f"too small for rule '{rule}' with 3 candidates" in message
        assert "at least 6000" in message
    else:
        assert load_config(path).n_iterations == 2


def test_n_iterations_charges_evaluation_by_episodes_like_the_live_run(tmp_path: Path):
    """With eval_episodes, an evaluation is planned as episodes × time limit (Pendulum: 200 steps), as the
    live run's EvaluationProtocol.cost_bound plans it, not as eval_steps."""
    import gymnasium as gym

    from sb3_active.online.evaluation import EvaluationProtocol

    by_episodes = "eval_steps: 200\n  eval_episodes: 2"
    config = load_config(with_changes(tmp_path, "eval_steps: 200", by_episodes))
    live_cost = EvaluationProtocol(200, 2).cost_bound(gym.make("Pendulum-v1"))
    assert config.eval_cost == live_cost == 400
    assert config.n_iterations == iterations_in_budget(2000, 200, live_cost) == 3  # not 2000 // 400 = 5
    small = BASE.replace("budget: 2000", "budget: 1000").replace("eval_steps: 200", by_episodes)
    with pytest.raises(ConfigError, match="'exp.budget'.*at least 1200"):
        load_config(write(tmp_path, small, "small.yml"))


def test_evaluate_pretrained_key_charges_the_pretrained_evaluations(tmp_path: Path):
    """evaluate_pretrained: true takes K evaluations off the top of the budget, as the live run plans it."""
    from sb3_active.selection.budget import check_budget

    config = load_config(with_changes(tmp_path, "eval_steps: 200", "eval_steps: 200\n  evaluate_pretrained: true"))
    assert config.evaluate_pretrained and config.to_dict()["evaluate_pretrained"] is True
    # (2000 - 2 · 200) // 400 = 4, against 2000 // 400 = 5 without the option
    assert config.n_iterations == 4 == check_budget(make_rule("active"), 2, 2000, 200, 200, evaluate_pretrained=True)
    assert load_config(with_changes(tmp_path, "eval_steps: 200", "eval_steps: 200")).n_iterations == 5
    assert "evaluate_pretrained" not in load_config(write(tmp_path, BASE, "plain.yml")).to_dict()
    with pytest.raises(ConfigError, match="'exp.budget'.*rule 'best' does not fine-tune"):
        load_config(with_changes(tmp_path, "eval_steps: 200", "eval_steps: 200\n  evaluate_pretrained: true\n  rule: best"))
    with pytest.raises(ConfigError, match="'exp.evaluate_pretrained'"):
        load_config(with_changes(tmp_path, "eval_steps: 200", "eval_steps: 200\n  evaluate_pretrained: maybe"))
