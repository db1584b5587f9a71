"""The experiment stages in process: the run-directory layout they write, idempotent reruns, refusals,
and a curve bank that records the N the live run spends."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sb3_active.errors import ExperimentError
from sb3_active.experiments.config import load_config
from sb3_active.experiments.layout import prepare_run_dir, run_paths
from sb3_active.experiments.stages import (
    ensure_dataset,
    load_pretrained,
    online_plan,
    pretrain_candidates,
    record_bank,
    select,
)
from sb3_active.experiments.stages.online import _selector_kwargs


def test_stages_write_the_run_directory_layout(tiny_experiment):
    config, root = tiny_experiment
    data = ensure_dataset(config)
    plan = online_plan(config, data)
    n_iterations, eval_cost = plan.n_iterations, plan.eval_cost
    assert (n_iterations, eval_cost) == (config.n_iterations, 200) == (5, 200)
    for seed in config.seeds:
        paths = run_paths(config, seed, root)
        experiment = json.loads(paths.experiment_file.read_text())
        assert experiment["seed"] == seed and experiment["config"] == config.to_dict()
        for name in config.candidate_names:
            assert paths.model_path(name).is_file()
            assert json.loads(paths.candidate_file(name).read_text())["summary"]["pretrain_steps"] == 30
        assert json.loads(paths.online_settings.read_text())["budget"] == config.budget
        state = json.loads(paths.online_state.read_text())
        assert state["complete"] and len(state["history"]) == n_iterations
        assert state["history"][-1]["transitions_spent"] == n_iterations * (config.train_steps + eval_cost)
        assert (paths.online / "best" / state["best"]["file"]).is_file()


def test_rerun_trains_nothing_and_spends_nothing(tiny_experiment):
    config, root = tiny_experiment
    paths = run_paths(config, 0, root)
    before = paths.online_state.read_bytes()
    summaries = pretrain_candidates(config, 0, paths, workers=0, progress_bar=False)
    assert [s["skipped"] for s in summaries] == [True, True]
    selector = select(config, 0, paths, ensure_dataset(config), progress_bar=False)
    selector.close()
    after = json.loads(paths.online_state.read_text())
    assert after["history"] == json.loads(before)["history"]


def test_another_config_or_other_online_settings_are_refused(tiny_experiment, tiny_experiment_yaml, tmp_path: Path):
    config, root = tiny_experiment
    paths = run_paths(config, 0, root)
    other = tmp_path / "other.yml"
    other.write_text(tiny_experiment_yaml.replace("algo: [td3bc, iql]", "algo: [td3bc, awac]"))
    with pytest.raises(ExperimentError, match="was made by another config"):
        prepare_run_dir(load_config(other), paths, 0)
    other.write_text(tiny_experiment_yaml.replace("budget: 1500", "budget: 1800"))
    with pytest.raises(ExperimentError, match="other settings.*budget: 1500 -> 1800"):
        select(load_config(other), 0, paths, ensure_dataset(config), progress_bar=False)


def test_a_run_builds_its_rule_once_and_once_again_on_resume(tiny_experiment, tmp_path: Path, monkeypatch):
    """The config holds a RuleSpec; ``select`` builds it into the one rule object the run and its plan use, and a
    resumed run builds it once more, from the run dir's ``config.json`` (issue 19)."""
    import shutil

    from sb3_active.selection.rules import RuleSpec

    config, root = tiny_experiment
    assert config.rule_spec == RuleSpec("active")
    source = run_paths(config, 0, root)
    paths = run_paths(config, 0, tmp_path / "runs")
    shutil.copytree(source.root, paths.root)
    shutil.rmtree(paths.online)  # the pretrained candidates, no online stage yet
    built: list[object] = []
    original = RuleSpec.build

    def counting_build(self):
        rule = original(self)
        built.append(rule)
        return rule

    monkeypatch.setattr(RuleSpec, "build", counting_build)
    data = ensure_dataset(config)
    selector = select(config, 0, paths, data, progress_bar=False)
    assert len(built) == 1 and selector.rule is built[0]
    selector.close()
    assert json.loads((paths.online / "config.json").read_text())["rule"] == {"name": "active", "params": {"window": 3}}
    resumed = select(config, 0, paths, data, progress_bar=False)
    assert len(built) == 2 and resumed.rule is built[1]
    resumed.close()


def test_load_pretrained_before_pretraining_is_a_clear_error(tiny_experiment, tmp_path: Path):
    config, _root = tiny_experiment
    paths = run_paths(config, 0, tmp_path)
    with pytest.raises(ExperimentError, match="not pretrained yet: td3bc, iql"):
        load_pretrained(config, paths, ensure_dataset(config))


def test_missing_dataset_without_recipe(tiny_experiment_yaml, tmp_path: Path):
    path = tmp_path / "nodata.yml"
    path.write_text(
        tiny_experiment_yaml.replace("id: test/pendulum/tiny-experiment-v0", "id: test/pendulum/absent-v0").replace(
            "    collect: {policy: random, n_steps: 400, seed: 0}\n", ""
        )
    )
    with pytest.raises(ExperimentError, match="absent-v0' is not in the local Minari root"):
        ensure_dataset(load_config(path))


def test_bank_records_the_n_of_the_live_run_when_evaluating_by_episodes(tiny_experiment_yaml, tmp_path: Path):
    """eval_episodes: 1 on Pendulum (200-step episodes): an iteration costs 50 + 200, so a budget of 500
    pays for 2 iterations, live and in the bank (not 500 // (50 + 50) = 5)."""
    from sb3_active.online.active import ActiveO2O
    from sb3_active.selection.bank import CurveBank, replay

    path = tmp_path / "episodes.yml"
    path.write_text(
        tiny_experiment_yaml.replace("budget: 1500 ", "budget: 500 ")
        .replace("train_steps: 100", "train_steps: 50")
        .replace("eval_steps: 200", "eval_steps: 50\n  eval_episodes: 1")
        .replace("seeds: [0, 1]", "seeds: [0]")
    )
    config = load_config(path)
    data = ensure_dataset(config)
    paths = run_paths(config, 0, tmp_path / "runs")
    prepare_run_dir(config, paths, 0)
    pretrain_candidates(config, 0, paths, workers=0, progress_bar=False)
    bank = CurveBank.load(record_bank(config, 0, paths, data, workers=0, progress_bar=False))
    live = ActiveO2O(load_pretrained(config, paths, data), **_selector_kwargs(config, 0, paths, data, config.selection_rule()))
    try:
        assert bank.n_iterations == live.manager.plan(config.budget).n_iterations == config.n_iterations == 2
    finally:
        live.close()
    assert bank.eval_steps == 200 and bank.metadata["eval_episodes"] == 1
    outcome = replay("active", bank)
    assert outcome.choices == [0, 1] and outcome.transitions_spent == 500
    record = json.loads((paths.bank / "lineage_000.json").read_text())
    assert record["n_iterations"] == 2 and len(record["values"]) == 3 and record["true_values"] is None


def test_a_lin_schedule_spans_pretraining_and_the_fine_tuning_the_budget_allows(tiny_experiment_yaml, tmp_path):
    """`lin_1e-3` runs once over the lineage's life L = P + N · train_steps (issue 12): after P = 30
    pretraining steps of L = 30 + 5 · 100 = 530, the learning rate is 1e-3 · (1 − 30/530), not ~0."""
    from sb3_active.offline import IQL

    path = tmp_path / "lin.yml"
    path.write_text(tiny_experiment_yaml.replace("batch_size: 32", "batch_size: 32\n        learning_rate: lin_1e-3")
                    .replace("[td3bc, iql]", "[iql]").replace("seeds: [0, 1]", "seeds: [0]"))
    config = load_config(path)
    paths = run_paths(config, 0, tmp_path / "runs")
    prepare_run_dir(config, paths, 0)
    ensure_dataset(config)
    pretrain_candidates(config, 0, paths, workers=0, progress_bar=False)
    model = IQL.load(paths.model_path(config.candidate_names[0]))
    lr = model.critic.optimizer.param_groups[0]["lr"]
    assert lr == pytest.approx(1e-3 * (1 - 30 / 530), rel=2 / 530)
