"""The documented YAML key ``recipe:`` (docs/offline.md): ``recipe: paper`` loads for every offline algorithm and
builds the paper recipe's model; an unknown recipe is refused when the file loads, naming the key."""

from __future__ import annotations

import textwrap
from pathlib import Path

import gymnasium as gym
import pytest

from sb3_active.errors import ConfigError
from sb3_active.experiments.build import build_model
from sb3_active.experiments.config import load_config

CONFIG = """
exp:
  env_id: Pendulum-v1
  dataset: {{id: test/pendulum/recipes-v0, collect: {{policy: random, n_steps: 500}}}}
  candidates:
    - algo: [td3bc, rebrac, iql, cql, calql, awac]
      hyperparams: {{recipe: {recipe}, policy_kwargs: "dict(net_arch=[8, 8])"}}
  pretrain_steps: 10
  budget: 2400
  train_steps: 200
  eval_steps: 200
"""

#: one attribute per algorithm that its paper recipe sets (sb3_active/offline/recipes.py)
PAPER_MARK = {
    "td3bc": ("normalize_observations", True),
    "iql": ("reward_scale", "return_range"),
    "cql": ("backup", "sampled"),
    "calql": ("backup", "sampled"),
    "awac": ("soft_backup", False),
}


def _write(tmp_path: Path, recipe: str) -> Path:
    path = tmp_path / f"{recipe}.yml"
    path.write_text(textwrap.dedent(CONFIG.format(recipe=recipe)))
    return path


def test_recipe_paper_loads_and_builds_each_algorithms_paper_recipe(tmp_path):
    config = load_config(_write(tmp_path, "paper"))
    assert [c.algo for c in config.candidates] == ["td3bc", "rebrac", "iql", "cql", "calql", "awac"]
    env = gym.make("Pendulum-v1")
    for spec in config.candidates:
        assert spec.hyperparams["recipe"] == "paper"
        model = build_model(spec, env, seed=0, device="cpu")
        assert model.recipe == "paper", spec.algo
        if spec.algo in PAPER_MARK:
            attribute, value = PAPER_MARK[spec.algo]
            assert getattr(model, attribute) == value, (spec.algo, attribute)
        default = build_model(load_config(_write(tmp_path, "d3rlpy")).candidates[config.candidates.index(spec)],
                              env, seed=0, device="cpu")
        assert default.recipe == "d3rlpy"
        if spec.algo in PAPER_MARK:
            assert getattr(default, PAPER_MARK[spec.algo][0]) != PAPER_MARK[spec.algo][1]  # the switch does something


def test_an_unknown_recipe_is_refused_when_the_file_loads(tmp_path):
    with pytest.raises(ConfigError, match="recipe") as info:
        load_config(_write(tmp_path, "corl"))
    assert "paper" in str(info.value)  # the allowed values are named
