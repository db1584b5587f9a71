"""The rule decision's criterion (benchmarks/rule_decision.py), fixed before its test banks exist:
eligibility, passing, the default and the rule of thumb on constructed scores, and the script end to
end on a small synthetic bank."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rd():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("rule_decision", ROOT / "benchmarks" / "rule_decision.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["rule_decision"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _scored(rd, shifts: dict[str, dict[tuple[str, str], float]], n: int = 50) -> dict:
    """Scores of every contender: active's noisy base; the rules in ``shifts`` add a per (pool, dataset) shift
    and a little noise of their own, the others score exactly as active."""
    rng = np.random.default_rng(0)
    datasets = ["a", "b", "c"]
    ratios = {"hi": 8.0, "lo": 3.0}
    scores, ratio = {}, {}
    for regime, r in ratios.items():
        scores[regime], ratio[regime] = {}, {d: r for d in datasets}
        for d in datasets:
            base = 50 + rng.normal(0, 10, size=n)
            scores[regime][d] = {c: base if c not in shifts else
                                 base + shifts[c].get((regime, d), 0.0) + rng.normal(0, 0.5, size=n)
                                 for c in rd.CONTENDERS}
    return {"scores": scores, "ratio": ratio}


def test_a_clear_winner_everywhere_becomes_the_default(rd):
    up = {(p, d): 3.0 for p in ("hi", "lo") for d in "abc"}
    decision = rd.decide(_scored(rd, {"active_hedge": up}))
    row = decision["contenders"]["active_hedge"]
    assert row["eligible"] and row["passes"]
    assert decision["default"] == "active_hedge"
    assert decision["rule_of_thumb"] == {"N/K >= 6": "active_hedge", "N/K < 6": "active_hedge"}


def test_a_large_loss_on_one_dataset_disqualifies_a_rule_that_wins_overall(rd):
    shift = {("lo", d): 20.0 for d in "abc"} | {("hi", "a"): -8.0, ("hi", "b"): 4.0, ("hi", "c"): 4.0}
    decision = rd.decide(_scored(rd, {"active_commit": shift}))
    row = decision["contenders"]["active_commit"]
    assert row["N/K >= 6"]["worst_dataset_deficit"] == pytest.approx(8.0, abs=0.2)
    assert not row["eligible"] and not row["passes"]
    assert decision["default"] == "active"
    # the rule of thumb still names it where it wins without a large deficit
    assert decision["rule_of_thumb"] == {"N/K >= 6": "active", "N/K < 6": "active_commit"}


def test_a_ci_reaching_below_minus_one_disqualifies(rd):
    shift = {("lo", d): 5.0 for d in "abc"} | {("hi", d): -1.5 for d in "abc"}
    decision = rd.decide(_scored(rd, {"active_auto": shift}))
    row = decision["contenders"]["active_auto"]
    assert row["N/K >= 6"]["ci"][0] < -1.0 and row["N/K >= 6"]["worst_dataset_deficit"] < 5.0
    assert not row["eligible"] and decision["default"] == "active"


def test_ties_between_passing_rules_go_to_the_earlier_contender(rd):
    up = {(p, d): 2.0 for p in ("hi", "lo") for d in "abc"}
    decision = rd.decide(_scored(rd, {"active_auto": up, "active_commit": up}))
    assert decision["contenders"]["active_auto"]["passes"] and decision["contenders"]["active_commit"]["passes"]
    assert rd.CONTENDERS.index("active_commit") < rd.CONTENDERS.index("active_auto")
    assert decision["default"] == "active_commit"


def test_no_pass_keeps_active(rd):
    decision = rd.decide(_scored(rd, {}))
    assert decision["default"] == "active"
    assert not any(r.get("passes") for r in decision["contenders"].values())


def test_the_script_end_to_end_and_the_test_split_waits_for_its_banks(rd, tmp_path, monkeypatch):
    from sb3_active.selection.synthetic import make_synthetic_bank

    bank = make_synthetic_bank(n_lineages=16, n_iterations=20, mix="warmup", seed=0)
    bank.save(tmp_path / "dev_bank.json")
    monkeypatch.setattr(rd, "RESULTS", tmp_path)
    monkeypatch.setattr(rd, "DEV_BANKS", {"synthetic": ["dev_bank.json"]})
    monkeypatch.setattr(rd, "REGIMES", tuple(rd.Regime(g.name, g.subset_size, g.budget_fraction, subsets=2)
                                             for g in rd.REGIMES))
    out = rd.main(["--split", "dev", "--replay-seeds", "1"])
    saved = json.loads((tmp_path / "rule_decision_dev.json").read_text())
    assert saved["decision"]["default"] == out["decision"]["default"] in rd.CONTENDERS
    ratios = {name: t["ratio"]["synthetic"] for name, t in saved["tables"].items()}
    assert ratios == {"8 of 16, full budget": 2.5, "all 16, full budget": 1.25, "8 of 16, 75 % budget": 15 / 8,
                      "4 of 16, full budget": 5.0, "12 of 16, full budget": 20 / 12}
    assert "active_auto" in (tmp_path / "rule_decision_dev.md").read_text()
    with pytest.raises(SystemExit, match="needs these test banks first"):
        rd.main(["--split", "test"])
    with pytest.raises(SystemExit, match="development split only"):
        rd.main(["--split", "test", "--extra-rules", "active_auto:ratio=4"])


def test_the_default_rule_everywhere_is_the_committed_decisions_winner(tmp_path: Path, tiny_experiment_yaml) -> None:
    """Issue 20, step 4: the default of ``ActiveO2O`` and of a config without ``rule:``, and the rule of every
    shipped config, are the default ``rule_decision.py --split test`` wrote into the committed results."""
    import inspect
    import re

    from sb3_active import ActiveO2O
    from sb3_active.experiments.config import load_config
    from sb3_active.selection.rules import DEFAULT_RULE

    decided = json.loads((ROOT / "benchmarks" / "results" / "rule_decision_test.json").read_text())
    assert decided["split"] == "test" and decided["decision"]["default"] == DEFAULT_RULE
    assert inspect.signature(ActiveO2O.__init__).parameters["rule"].default == DEFAULT_RULE
    no_rule = re.sub(r"^\s*rule: \S+\n", "", tiny_experiment_yaml, flags=re.MULTILINE)
    assert no_rule != tiny_experiment_yaml
    (tmp_path / "no_rule.yml").write_text(no_rule)
    assert load_config(tmp_path / "no_rule.yml").rule == DEFAULT_RULE
    shipped = sorted((ROOT / "zoo_configs").glob("*.yml")) + sorted((ROOT / "sb3_active" / "configs").glob("*.yml"))
    assert len(shipped) >= 10
    for path in shipped:
        rules = re.findall(r"^\s*rule: (\S+)", path.read_text(), flags=re.MULTILINE)
        assert rules == [DEFAULT_RULE], f"{path.name}: rule {rules}"
