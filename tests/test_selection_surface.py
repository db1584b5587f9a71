"""The selection rules as users reach them: YAML, the replay CLI, the public names (issue 10)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import sb3_active
from sb3_active import selection
from sb3_active.selection.rules import RULES, make_rule
from sb3_active.selection.synthetic import make_synthetic_bank

ROOT = Path(__file__).parents[1]


def _demo_yaml(tmp_path: Path, rule: str, rule_kwargs: str) -> Path:
    text = (ROOT / "zoo_configs" / "demo.yml").read_text()
    text, n = re.subn(r"^  rule: \S+", f"  rule: {rule}", text, count=1, flags=re.MULTILINE)
    assert n == 1 and "  rule_kwargs:\n    window: 3\n" in text, "zoo_configs/demo.yml changed its rule lines"
    text = text.replace("  rule_kwargs:\n    window: 3\n", f"  rule_kwargs: {rule_kwargs}\n", 1)
    path = tmp_path / "demo.yml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "rule, rule_kwargs, params",
    [
        ("halving", "{eta: 3, first_round: 2}", {"eta": 3, "first_round": 2}),
        ("d3rb", "{c: 0.5}", {"c": 0.5, "delta": 0.05, "d_min": 1.0}),
    ],
)
def test_new_rules_load_from_yaml(tmp_path: Path, rule: str, rule_kwargs: str, params: dict) -> None:
    from sb3_active.experiments.config import load_config

    config = load_config(_demo_yaml(tmp_path, rule, rule_kwargs))
    assert config.rule == rule
    built = config.selection_rule()
    assert built.name == rule and built.get_params() == params


def test_new_rules_reject_bad_yaml_parameters(tmp_path: Path) -> None:
    from sb3_active.experiments.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="eta"):
        load_config(_demo_yaml(tmp_path, "halving", "{eta: 1}"))
    with pytest.raises(ConfigError, match="window"):
        load_config(_demo_yaml(tmp_path, "d3rb", "{window: 3}"))


def test_replay_cli_runs_the_new_rules(tmp_path: Path, capsys) -> None:
    from sb3_active.experiments.cli import main

    bank_file = make_synthetic_bank(4, 30, "paper", seed=1).save(tmp_path / "bank.json")
    assert main(["replay", str(bank_file), "--rules", "halving", "d3rb", "--seeds", "0"]) == 0
    out = capsys.readouterr().out + "".join(p.read_text() for p in tmp_path.rglob("*.md"))
    assert "halving" in out and "d3rb" in out


def test_every_rule_is_registered_and_rebuilds_from_its_parameters() -> None:
    assert {"halving", "d3rb"} <= set(RULES)
    for name in ("halving", "d3rb"):
        rule = make_rule(name)
        assert repr(make_rule(name, **rule.get_params())) == repr(rule)


# --------------------------------------------------------------------- public names


@pytest.mark.parametrize(
    "first",
    [
        "import sb3_active",
        "import sb3_active.selection.forecasting",
        "from sb3_active.selection.forecasting import forecast",
        "import sb3_active.selection.rules",
        "import sb3_active.selection",
    ],
)
def test_sb3_active_forecast_is_the_function_whatever_was_imported_first(first: str) -> None:
    code = (
        f"{first}\n"
        "from sb3_active import forecast\n"
        "import sb3_active, sb3_active.selection.forecasting as m\n"
        "assert forecast is m.forecast and sb3_active.forecast is m.forecast, forecast\n"
        "assert callable(forecast) and forecast([0.0, 0.0], 3, 1).n_points == 2\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_no_module_shares_a_name_with_a_public_function() -> None:
    modules = {m.name for m in pkgutil.iter_modules(selection.__path__)}
    for name in modules:
        module = importlib.import_module(f"sb3_active.selection.{name}")
        public = set(getattr(module, "__all__", [n for n in vars(module) if not n.startswith("_")]))
        assert not public & modules, f"sb3_active.selection.{name} exports {public & modules}"
    # the package's lazy top-level exports never shadow a subpackage or module
    top_modules = {m.name for m in pkgutil.iter_modules(sb3_active.__path__)}
    assert not set(sb3_active._EXPORTS) & top_modules
    assert not set(sb3_active._EXPORTS) & modules
    for name, where in sb3_active._EXPORTS.items():
        if where.startswith("sb3_active.selection"):
            assert not inspect.ismodule(getattr(sb3_active, name)), name


# --------------------------------------------------------------------- RuleSpec


def test_rule_spec_normalises_once_and_round_trips() -> None:
    from sb3_active.errors import SelectionError
    from sb3_active.selection import RuleSpec

    spec = RuleSpec("Active", {"window": 4})
    assert spec.name == "active" and dict(spec.params) == {"window": 4}
    assert repr(spec) == "RuleSpec('active', {'window': 4})"
    import copy
    import pickle

    # a config holding a spec travels to worker processes and Ray tasks: it pickles, copies and hashes
    assert pickle.loads(pickle.dumps(spec)) == spec == copy.deepcopy(spec)
    assert hash(spec) == hash(RuleSpec("active", {"window": 4})) and RuleSpec("active") == RuleSpec("active", {})
    assert RuleSpec("active") != spec
    with pytest.raises(TypeError):
        spec.params["window"] = 5  # read-only: a spec cannot drift after it was checked
    assert RuleSpec.from_dict(spec.to_dict()) == spec and spec.to_dict() == {"name": "active", "params": {"window": 4}}
    assert repr(spec.build()) == repr(make_rule("ACTIVE", window=4)) == repr(make_rule(spec))
    rule = make_rule("ucb", c=2.0)
    assert RuleSpec.parse(rule) == RuleSpec("ucb", rule.get_params())
    assert RuleSpec.parse(spec) is spec
    with pytest.raises(SelectionError, match="unknown selection rule 'greedy'.*valid rules: .*active"):
        RuleSpec("greedy")
    with pytest.raises(SelectionError, match="no parameter.*eta.*valid parameters: window"):
        RuleSpec("active", {"eta": 2})
    with pytest.raises(SelectionError, match="window must be"):
        RuleSpec.parse("active", {"window": 1})  # values: checked by building once
    with pytest.raises(SelectionError, match="pass one"):
        RuleSpec.parse(spec, {"window": 3})


def test_a_rule_name_is_case_insensitive_in_yaml_as_in_python(tmp_path: Path) -> None:
    from sb3_active.experiments.config import load_config
    from sb3_active.selection import RuleSpec

    config = load_config(_demo_yaml(tmp_path, "Active_Commit", "{evidence: 4}"))
    assert config.rule == "active_commit" and config.rule_spec == RuleSpec("active_commit", {"evidence": 4})
    assert config.to_dict()["rule"] == "active_commit" and config.rule_kwargs == {"evidence": 4}
    import pickle

    assert pickle.loads(pickle.dumps(config)) == config


def test_active_o2o_takes_a_rule_spec_and_stores_it(monkeypatch) -> None:
    import gymnasium as gym
    from stable_baselines3 import SAC

    from sb3_active import ActiveO2O
    from sb3_active.selection import RuleSpec

    models = [SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=0, policy_kwargs={"net_arch": [8]})]
    selector = ActiveO2O(models, env="Pendulum-v1", rule=RuleSpec("ucb", {"c": 2.0}), train_steps=10, eval_steps=10)
    try:
        assert selector.rule.name == "ucb" and selector.rule.get_params() == {"c": 2.0, "window": 3}
        assert selector.config["rule"] == {"name": "ucb", "params": {"c": 2.0, "window": 3}}
    finally:
        selector.close()
    built = []
    original = RuleSpec.build
    monkeypatch.setattr(RuleSpec, "build", lambda self: built.append(self) or original(self))
    ActiveO2O(models, env="Pendulum-v1", rule="UCB", rule_kwargs={"c": 2.0}, train_steps=10, eval_steps=10).close()
    assert built == [RuleSpec("ucb", {"c": 2.0})]  # a name is built once: names checked by the spec, values there
