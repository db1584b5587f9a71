"""Curve banks: save/load, exact replay, budget accounting and the normalized score."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sb3_active.selection.bank import CurveBank, replay
from sb3_active.selection.budget import check_budget
from sb3_active.selection.rules import RULES, make_rule
from sb3_active.selection.state import SelectionState


def small_bank(true_values: bool = False) -> CurveBank:
    # K = 3, N = 6; lineage 2 ends best, lineage 0 starts best
    values = np.array(
        [
            [5.0, 4.0, 3.0, 3.5, 2.0, 1.0, 1.0],
            [1.0, 2.0, 2.5, 3.0, 3.2, 3.1, 3.3],
            [0.0, 0.5, 1.0, 4.0, 6.0, 8.0, 9.0],
        ]
    )
    return CurveBank(
        values=values,
        true_values=values + 0.25 if true_values else None,
        names=["iql", "cql", "rebrac"],
        configs=[{"algo": "iql"}, {"algo": "cql", "lr": 1e-4}, {"algo": "rebrac"}],
        train_steps=400,
        eval_steps=100,
        pseudo_value=-1.0,
        env_id="Hopper-v5",
        dataset_id="sb3active/hopper/medium-v0",
        seeds=[0, 1, 2],
        metadata={"made_by": "test"},
    )


def test_save_load_round_trip_is_exact_and_human_readable(tmp_path) -> None:
    rng = np.random.default_rng(0)
    bank = CurveBank(
        values=rng.normal(size=(4, 9)) * 1e3,
        true_values=rng.normal(size=(4, 9)),
        configs=[{"algo": "iql", "batch_size": 256}] * 4,
        pseudo_value=-123.456789,
        seeds=[1, 2, 3, 4],
        metadata={"note": "ünïcode"},
    )
    path = bank.save(tmp_path / "sub" / "bank.json")
    text = path.read_text()
    assert '"format": "sb3-active/curve-bank"' in text and '"version": 1' in text
    assert len(text.splitlines()) < 40  # one line per curve, not one per number
    loaded = CurveBank.load(path)
    np.testing.assert_array_equal(loaded.values, bank.values)
    np.testing.assert_array_equal(loaded.true_values, bank.true_values)
    assert loaded.to_dict() == bank.to_dict()
    assert loaded.names == [f"lineage_{i}" for i in range(4)]
    # the same replay on both
    assert replay("active", loaded).to_dict() == replay("active", bank).to_dict()
    no_true = small_bank()
    assert CurveBank.load(no_true.save(tmp_path / "b2.json")).true_values is None


def test_load_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no curve bank"):
        CurveBank.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="a curve bank.*cannot be read as JSON"):
        CurveBank.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(ValueError, match="not an sb3-active curve bank"):
        CurveBank.load(tmp_path / "other.json")
    data = small_bank().to_dict()
    data["version"] = 7
    (tmp_path / "v7.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="version 7"):
        CurveBank.load(tmp_path / "v7.json")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"values": np.zeros(5)}, "shape"),
        ({"values": [[0.0, np.nan]]}, "non-finite entry at lineage 0, iteration 1"),
        ({"values": np.zeros((2, 3)), "true_values": np.zeros((2, 4))}, "true_values has shape"),
        ({"values": np.zeros((2, 3)), "pseudo_value": None}, "pseudo_value"),
        ({"values": np.zeros((2, 3)), "names": ["a"]}, "2 lineages but 1 names"),
        ({"values": np.zeros((2, 3)), "train_steps": 0}, "train_steps"),
    ],
)
def test_bank_validation(kwargs: dict, match: str) -> None:
    kwargs.setdefault("pseudo_value", 0.0)
    with pytest.raises(ValueError, match=match):
        CurveBank(**kwargs)


def test_replay_active_by_hand() -> None:
    bank = small_bank()
    out = replay("active", bank)
    # init 0, 1, 2 (values 4.0, 2.0, 0.5) -> then the forecast criterion
    assert out.choices[:3] == [0, 1, 2]
    assert len(out.choices) == 6
    # the values recorded are the bank's, lineage by lineage, in order
    for i in range(3):
        assert out.state.values[i] == bank.values[i, 1 : 1 + out.choices.count(i)].tolist()
    lineage, iteration = out.returned
    assert out.estimate == bank.values[lineage, iteration] == max(max(v) for v in out.state.values if v)
    assert out.oracle == 9.0
    assert out.regret == pytest.approx(9.0 - out.value)
    assert out.normalized_score == pytest.approx(100 * (out.value + 1.0) / (9.0 + 1.0))
    assert out.transitions_spent == 6 * 500 == out.budget


def test_budget_accounting_of_every_baseline() -> None:
    bank = small_bank()
    best = replay("best", bank)
    assert best.choices == [0, 1, 2]
    assert best.transitions_spent == 3 * 100  # evaluations only
    assert best.returned == (0, 0) and best.value == 5.0
    rnd = replay("random", bank, seed=4)
    assert rnd.transitions_spent == 0 and rnd.choices == [] and rnd.returned[1] == 0
    assert rnd.returned[0] == int(np.random.default_rng(4).integers(3))
    fta = replay("fta", bank)
    assert fta.choices == [0, 1, 2, 0, 1, 2] and fta.transitions_spent == 6 * 500
    assert fta.returned == (0, 1) and fta.value == 4.0
    fts = replay("fts", bank, seed=0)
    lineage = fts.state.memo["fts_lineage"]
    assert fts.choices == [lineage] * 6 and fts.transitions_spent == 3000
    assert fts.value == bank.values[lineage, 1:].max()


def test_true_values_score_and_a_shorter_budget() -> None:
    bank = small_bank(true_values=True)
    out = replay("fta", bank, n_iterations=3)
    assert out.choices == [0, 1, 2] and out.n_iterations == 3
    assert out.estimate == 4.0 and out.value == 4.25  # scored on the true value
    # the oracle only reaches the iterations the budget pays for (j <= 3)
    assert out.oracle == 5.25
    assert out.normalized_score == pytest.approx(100 * (4.25 + 1) / (5.25 + 1))
    # the horizon uses the replay's N: the last choice of a 4-iteration budget looks 1 ahead
    rule = make_rule("active")
    state = SelectionState(3, 4, bank.pseudo_value)
    for i in range(3):
        state.record(i, bank.values[i, 1])
    rule.select(state)
    assert rule.last_info["horizon"] == 1


def test_score_is_nan_when_nothing_beats_random() -> None:
    bank = CurveBank(values=np.zeros((2, 4)), pseudo_value=0.0)
    out = replay("active", bank)
    assert math.isnan(out.normalized_score) and out.regret == 0.0


@pytest.mark.parametrize("name", sorted(RULES))
def test_replay_equals_the_contract_loop(name: str) -> None:
    rng = np.random.default_rng(1)
    bank = CurveBank(values=np.cumsum(rng.normal(0.1, 1.0, size=(5, 26)), axis=1), pseudo_value=-2.0)
    out = replay(name, bank, seed=3)
    rule = make_rule(name)
    state = SelectionState(5, 25, -2.0, seed=3)
    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        j = len(state.values[i]) + 1 if rule.fine_tunes else 0
        state.record(i, bank.values[i, j], fine_tuned=rule.fine_tunes)
    assert state.to_dict() == out.state.to_dict()
    assert rule.returned(state) == out.returned


def test_budget_errors_before_any_spending() -> None:
    bank = small_bank()
    with pytest.raises(ValueError, match="n_iterations must be an integer in"):
        replay("active", bank, n_iterations=7)
    with pytest.raises(ValueError, match="too small for rule 'active' with 3 candidates"):
        replay("active", bank, n_iterations=2)
    with pytest.raises(ValueError, match="3 evaluations of 100"):
        replay("best", bank, n_iterations=0)
    assert replay("fts", bank, n_iterations=1).transitions_spent == 500
    assert check_budget(make_rule("active"), 16, 1_000_000, 4000, 1000) == 200
    assert check_budget(make_rule("best"), 16, 16_000, 4000, 1000) == 3
    with pytest.raises(ValueError, match="too small"):
        check_budget(make_rule("fta"), 16, 79_999, 4000, 1000)
    with pytest.raises(ValueError, match="train_steps"):
        check_budget(make_rule("fta"), 16, 79_999, 0, 1000)


def test_replay_with_evaluate_pretrained_by_hand() -> None:
    """Every π⁰ first (column 0, charged eval_steps each), then the rule's N iterations; π⁰ may be returned."""
    bank = small_bank()
    out = replay("fta", bank, n_iterations=3, evaluate_pretrained=True)
    assert out.choices == [0, 1, 2, 0, 1, 2]
    assert out.state.pretrained_values == [5.0, 1.0, 0.0]
    # lineage 0's pretrained policy (5.0) beats every fine-tuned one of these 3 iterations: it is returned
    assert out.returned == (0, 0) and out.value == 5.0
    assert out.transitions_spent == out.budget == 3 * 100 + 3 * 500
    assert replay("fta", bank, n_iterations=3).returned == (0, 1)  # without the option π⁰ is never seen
    with pytest.raises(ValueError, match="rule 'best' does not fine-tune"):
        replay("best", bank, evaluate_pretrained=True)


def test_replay_rules_follow_the_banks_evaluate_pretrained_flag() -> None:
    from sb3_active.experiments.report import replay_rules

    flagged = small_bank()
    flagged.metadata["evaluate_pretrained"] = True  # what record_bank writes for such an experiment
    rows = {row["rule"]: row for row in replay_rules(flagged, ["fta", "best"])}
    assert rows["fta"]["transitions"] == 3 * 100 + 6 * 500  # K evaluations, then N = 6 iterations
    assert rows["best"]["transitions"] == 3 * 100  # best evaluates π⁰ itself, once
