"""Selection rules and their state (docs/selection.md)."""

from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest

from sb3_active.selection.forecasting import forecast
from sb3_active.selection.rules import (
    RULES,
    ActiveRule,
    SelectionRule,
    improvement_evidence,
    make_rule,
    pooled_noise,
)
from sb3_active.selection.rules.base import first_argmax, first_argmin
from sb3_active.selection.state import SelectionState


def run_loop(
    rule: SelectionRule,
    curves: np.ndarray,
    n_iterations: int,
    seed: int = 0,
    state: SelectionState | None = None,
) -> tuple[SelectionState, list[int]]:
    """The contract's loop on a (K, N+1) array of values (column 0: pretrained)."""
    if state is None:
        state = SelectionState(curves.shape[0], n_iterations, pseudo_value=0.0, seed=seed)
    choices = []
    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        value = curves[i, len(state.values[i]) + 1] if rule.fine_tunes else curves[i, 0]
        state.record(i, value, fine_tuned=rule.fine_tunes)
        choices.append(i)
    return state, choices


def random_curves(k: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    slopes = rng.normal(0.0, 1.0, size=(k, 1))
    return np.cumsum(np.full((k, n + 1), slopes) + rng.normal(0, 1.0, size=(k, n + 1)), axis=1)


# --------------------------------------------------------------------- state


def test_state_record_and_best_ties_earliest() -> None:
    state = SelectionState(3, 5, pseudo_value=-1.0)
    assert state.best is None and state.iterations_left == 5
    state.record(1, 2.0)
    state.record(0, 2.0)  # tie: the earliest found (lineage 1) stays
    state.record(2, 1.0, fine_tuned=False)
    assert state.best == (2.0, 1, 1)
    assert state.values == [[2.0], [2.0], []]
    assert state.pretrained_values == [None, None, 1.0]
    assert state.iterations_spent == 2  # pretrained evaluations spend no iteration
    state.record(2, 3.0)
    assert state.best == (3.0, 2, 1)
    assert state.forecast_values(2) == [-1.0, -1.0, 3.0]
    assert state.history == [[1, 1, 2.0], [0, 1, 2.0], [2, 0, 1.0], [2, 1, 3.0]]


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda s: s.record(3, 1.0), "lineage must be an index"),
        (lambda s: s.record(-1, 1.0), "lineage must be an index"),
        (lambda s: s.record(0, float("nan")), "finite"),
        (lambda s: s.record(0, float("-inf")), "finite"),
    ],
)
def test_state_rejects_bad_records(call, match: str) -> None:
    state = SelectionState(3, 2, pseudo_value=0.0)
    with pytest.raises(ValueError, match=match):
        call(state)


def test_state_rejects_overspending_and_double_pretrained_evaluation() -> None:
    state = SelectionState(2, 1, pseudo_value=0.0)
    state.record(0, 1.0)
    with pytest.raises(ValueError, match="spent"):
        state.record(1, 1.0)
    state.record(1, 0.5, fine_tuned=False)
    with pytest.raises(ValueError, match="already evaluated"):
        state.record(1, 0.5, fine_tuned=False)


@pytest.mark.parametrize(
    "args, match",
    [((0, 3, 0.0), "n_lineages"), ((2, -1, 0.0), "n_iterations"), ((2, 3, float("nan")), "pseudo_value")],
)
def test_state_rejects_bad_construction(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SelectionState(*args)


@pytest.mark.parametrize("name", sorted(RULES))
def test_json_round_trip_resumes_exactly(name: str) -> None:
    curves = random_curves(5, 30, seed=3)
    rule = make_rule(name)
    full, full_choices = run_loop(rule, curves, 30, seed=11)

    partial = SelectionState(5, 30, pseudo_value=0.0, seed=11)
    first = []
    while partial.iterations_spent < 12 and (i := rule.select(partial)) is not None:
        value = curves[i, len(partial.values[i]) + 1] if rule.fine_tunes else curves[i, 0]
        partial.record(i, value, fine_tuned=rule.fine_tunes)
        first.append(i)
    blob = json.dumps(partial.to_dict())
    resumed = SelectionState.from_dict(json.loads(blob))
    assert resumed.to_dict() == partial.to_dict()
    resumed, rest = run_loop(make_rule(name), curves, 30, state=resumed)
    assert first + rest == full_choices
    assert resumed.to_dict() == full.to_dict()
    assert rule.returned(resumed) == rule.returned(full)
    # the RNG continues identically after the round trip
    assert resumed.rng.random() == full.rng.random()


def test_from_dict_rejects_other_versions() -> None:
    d = SelectionState(2, 3, 0.0).to_dict()
    d["version"] = 99
    with pytest.raises(ValueError, match="version"):
        SelectionState.from_dict(d)


# --------------------------------------------------------------------- active


def test_active_initialises_in_index_order_then_scores() -> None:
    k, n = 4, 20
    curves = random_curves(k, n, seed=0)
    rule = make_rule("active")
    state = SelectionState(k, n, pseudo_value=0.0)
    for expected in range(k):
        assert rule.select(state) == expected
        assert rule.last_info["chosen_by"] == "init"
        state.record(expected, curves[expected, 1])
    for _ in range(n - k):
        i = rule.select(state)
        assert rule.last_info["chosen_by"] == "score"
        # recompute the paper's criterion by hand, with the shared horizon min(w, N - j)
        horizon = min(3, n - state.iterations_spent)
        assert rule.last_info["horizon"] == horizon
        v_star = max(max(v) for v in state.values)
        scores = []
        for lineage in range(k):
            fc = forecast([0.0, 0.0, *state.values[lineage]], 3, horizon)
            scores.append(0.0 if math.isinf(fc.scale) else (v_star - fc.mean) / fc.scale)
            assert rule.last_info["forecast_mean"][lineage] == fc.mean
            assert rule.last_info["forecast_scale"][lineage] == fc.scale
        assert scores == pytest.approx(rule.last_info["score"])
        assert i == int(np.argmin(scores))
        state.record(i, curves[i, len(state.values[i]) + 1])
    assert rule.select(state) is None


def test_active_never_evaluates_pretrained_and_prefers_a_rising_lineage() -> None:
    # lineage 1 rises steadily, lineage 0 and 2 are flat noise below it
    n = 15
    curves = np.zeros((3, n + 1))
    curves[0] = [0.0] + [1.0, 1.2, 0.9] * 5
    curves[1] = np.arange(n + 1, dtype=float) * 0.5
    curves[2] = [0.0] + [0.3, 0.1, 0.2] * 5
    state, choices = run_loop(make_rule("active"), curves, n)
    assert choices[:3] == [0, 1, 2]
    assert choices.count(1) >= n - 6
    assert all(v is None for v in state.pretrained_values)
    assert make_rule("active").returned(state)[0] == 1


def test_active_ties_break_to_the_lowest_index() -> None:
    curves = np.tile(np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]), (3, 1))  # identical lineages
    _, choices = run_loop(make_rule("active"), curves, 7)
    rule = make_rule("active")
    state = SelectionState(3, 7, 0.0)
    for i in range(3):
        state.record(i, 1.0)
    assert rule.select(state) == 0
    assert choices[:4] == [0, 1, 2, 0]


def _exact_score_squared(window: list[int], v_star: int, horizon: int) -> tuple[int, Fraction]:
    """sign and square of (v* − ṽ)/s̃ for a 3-point window, in exact rational arithmetic."""
    n = len(window)
    t = [Fraction(k) for k in range(n)]
    v = [Fraction(x) for x in window]
    t_mean, v_mean = sum(t) / n, sum(v) / n
    s_xx = sum((x - t_mean) ** 2 for x in t)
    slope = sum((x - t_mean) * (y - v_mean) for x, y in zip(t, v, strict=True)) / s_xx
    resid = sum((y - v_mean - slope * (x - t_mean)) ** 2 for x, y in zip(t, v, strict=True))
    t_new = t[-1] + horizon
    mean = v_mean + slope * (t_new - t_mean)
    scale_sq = resid / (n - 2) * (1 + Fraction(1, n) + (t_new - t_mean) ** 2 / s_xx)
    gap = v_star - mean
    return (gap > 0) - (gap < 0), gap * gap / scale_sq


def test_mathematically_equal_scores_tie_to_the_lowest_index() -> None:
    # lineage 0's values are lineage 1's stretched by 3 around v* = 7: the same (v* − ṽ)/s̃ exactly,
    # but the floating-point scores differ in the last bit (lineage 1's is the smaller one).
    values = [[-27, -13, -11], [-10, -3, -2], [7, 7, 7]]
    assert _exact_score_squared(values[0], 7, 3) == _exact_score_squared(values[1], 7, 3)
    state = SelectionState(3, 20, pseudo_value=0.0)
    for i, curve in enumerate(values):
        for v in curve:
            state.record(i, float(v))
    rule = make_rule("active")
    assert rule.select(state) == 0
    scores = rule.last_info["score"]
    assert scores[0] != scores[1]  # the floating-point scores do differ
    assert scores[1] < scores[0]
    # ties within the relative tolerance go to the lowest index, everywhere
    assert first_argmin([1.0 + 1e-15, 1.0, 2.0]) == 0
    assert first_argmin([1.0, 1.0 - 1e-9]) == 1  # a real difference still counts
    assert first_argmin([math.inf, -math.inf, -math.inf]) == 1
    assert first_argmin([math.inf, math.inf]) == 0
    assert first_argmax([3.0, 3.0 + 1e-14, 1.0]) == 0


def test_rules_are_reproducible_from_the_seed() -> None:
    curves = random_curves(6, 40, seed=5)
    for name in RULES:
        a = run_loop(make_rule(name), curves, 40, seed=1)
        b = run_loop(make_rule(name), curves, 40, seed=1)
        assert a[1] == b[1] and make_rule(name).returned(a[0]) == make_rule(name).returned(b[0])
    # the random baselines do depend on the seed
    picks = {
        make_rule("fts").returned(run_loop(make_rule("fts"), curves, 5, seed=s)[0])[0] for s in range(20)
    }
    assert len(picks) > 1


# --------------------------------------------------------------------- the other rules


def test_ucb_c_zero_is_greedy_and_large_c_explores() -> None:
    curves = random_curves(4, 30, seed=2)
    state, _ = run_loop(make_rule("ucb", c=0.0), curves, 4)  # init only
    state.n_iterations = 5
    rule = make_rule("ucb", c=0.0)
    i = rule.select(state)
    means = rule.last_info["forecast_mean"]
    assert i == int(np.argmax(means))
    rule = make_rule("ucb", c=1e6)
    assert rule.select(state) == int(np.argmax(rule.last_info["forecast_scale"]))


def test_fta_is_round_robin() -> None:
    _, choices = run_loop(make_rule("fta"), random_curves(3, 8, 0), 8)
    assert choices == [0, 1, 2, 0, 1, 2, 0, 1]


def test_fts_spends_everything_on_one_lineage_and_returns_its_best() -> None:
    curves = random_curves(5, 10, seed=4)
    rule = make_rule("fts")
    state, choices = run_loop(rule, curves, 10, seed=7)
    lineage = state.memo["fts_lineage"]
    assert choices == [lineage] * 10
    assert rule.returned(state) == (lineage, int(np.argmax(curves[lineage, 1:])) + 1)


def test_best_evaluates_each_pretrained_once_and_returns_the_highest() -> None:
    curves = np.array([[1.0, 9.0], [3.0, 0.0], [3.0, 0.0], [-1.0, 0.0]])
    rule = make_rule("best")
    assert rule.fine_tunes is False
    state, choices = run_loop(rule, curves, 1)
    assert choices == [0, 1, 2, 3]
    assert state.iterations_spent == 0 and state.values == [[], [], [], []]
    assert rule.returned(state) == (1, 0)  # tie with lineage 2: lowest index


def test_random_spends_nothing() -> None:
    rule = make_rule("random")
    state, choices = run_loop(rule, random_curves(4, 5, 0), 5, seed=3)
    assert choices == [] and state.history == []
    lineage, iteration = rule.returned(state)
    assert iteration == 0 and rule.returned(state) == (lineage, 0)  # stable across calls
    assert lineage == int(np.random.default_rng(3).integers(4))


def test_returned_without_any_evaluation_raises() -> None:
    with pytest.raises(ValueError, match="at least 3"):
        make_rule("active").returned(SelectionState(3, 0, 0.0))


# --------------------------------------------------------------------- registry


def test_registry_and_make_rule() -> None:
    assert {"active", "ucb", "fta", "fts", "best", "random", "active_commit", "active_hedge"} <= set(RULES)
    rule = make_rule("Active", window=5)
    assert isinstance(rule, ActiveRule) and rule.window == 5 and rule.name == "active"
    assert make_rule(rule) is rule
    assert make_rule("ucb", c=2.0).get_params() == {"c": 2.0, "window": 3}
    for name, cls in RULES.items():
        assert cls.name == name
        again = make_rule(name, **make_rule(name).get_params())
        assert repr(again) == repr(make_rule(name))
    assert make_rule("active").min_iterations(4) == 4
    assert make_rule("best").min_iterations(4) == 0


@pytest.mark.parametrize(
    "name, params, match",
    [
        ("actvie", {}, "valid rules: .*active"),
        ("active", {"c": 1.0}, "no parameter.*c.*valid parameters: window"),
        ("fta", {"window": 3}, "valid parameters: none"),
        ("active", {"window": 2}, "window must be an integer >= 3"),
        ("ucb", {"c": -1.0}, "c .*>= 0"),
    ],
)
def test_make_rule_errors(name: str, params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rule(name, **params)


# --------------------------------------------------------------------- our rules


def warmup_curves(k: int = 8, n: int = 60, warmup: int = 20, seed: int = 0) -> np.ndarray:
    """Every lineage flat (noise 1) for `warmup` iterations, then a rise by 80: the paper's limitation."""
    rng = np.random.default_rng(seed)
    j = np.arange(n + 1)
    rise = np.where(j > warmup, 80.0 * (1.0 - np.exp(-(j - warmup) / 5.0)), 0.0)
    return rng.uniform(10, 20, size=(k, 1)) + rise + rng.normal(0.0, 1.0, size=(k, n + 1))


def test_improvement_evidence_and_pooled_noise() -> None:
    assert pooled_noise([[], [1.0]]) == math.inf and pooled_noise([[1.0, 2.0, 4.0]]) == math.inf
    rng = np.random.default_rng(0)
    flat = [list(10 + rng.normal(0, 2.0, size=40)) for _ in range(5)]
    noise = pooled_noise(flat)
    assert 1.4 < noise < 2.6  # recovers the noise's standard deviation
    assert max(improvement_evidence(v, noise) for v in flat) < 5.0
    assert improvement_evidence([1.0], noise) == 0.0
    assert improvement_evidence([5.0, 4.0, 3.0], noise) == 0.0  # no gain
    assert improvement_evidence([1.0, 2.0, 30.0], noise) > 5.0
    # noiseless and constant inputs: no division error, no NaN
    assert improvement_evidence([1.0, 2.0, 3.0], 0.0) == pytest.approx(2.0 / 2e-6)
    assert improvement_evidence([3.0, 3.0, 3.0], 0.0) == 0.0


def test_active_commit_deepens_a_shortlist_while_nothing_improves() -> None:
    curves = warmup_curves()
    rule = make_rule("active_commit")
    state = SelectionState(8, 60, pseudo_value=0.0, seed=1)
    choices, reasons, first_scores = [], [], None
    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        choices.append(i)
        reasons.append(rule.last_info["chosen_by"])
        if first_scores is None and reasons[-1] == "commit":
            first_scores = rule.last_info["score"]
        state.record(i, curves[i, len(state.values[i]) + 1])
    shortlist = state.memo["commit_shortlist"]
    assert len(shortlist) == 2 and reasons[:8] == ["init"] * 8 and choices[:8] == list(range(8))
    # the shortlist is active's own two favourites when the stall began
    assert shortlist == sorted(range(8), key=lambda i: (first_scores[i], i))[:2]
    first_commit = reasons.index("commit")
    assert first_commit == 8
    committed = [c for c, r in zip(choices, reasons) if r == "commit"]
    assert set(committed) == set(shortlist)
    # the shortlist gets deep enough to leave the warm-up; active itself never does on these curves
    assert max(len(state.values[i]) for i in shortlist) > 20
    returned = rule.returned(state)
    assert curves[returned] > 60
    active_state, _ = run_loop(make_rule("active"), curves, 60, seed=1)
    assert max(len(v) for v in active_state.values) <= 20
    assert active_state.best[0] < 30
    # once a lineage improves beyond the noise, the choices are active's again
    after = reasons[max(k for k, r in enumerate(reasons) if r == "commit") + 1 :]
    assert after and set(after) == {"score"}


def test_active_commit_is_active_when_a_lineage_improves() -> None:
    curves = random_curves(5, 30, seed=8)
    curves[2] = np.linspace(0.0, 300.0, 31)  # a clear riser from its second estimate on
    rule = make_rule("active_commit")
    state = SelectionState(5, 30, pseudo_value=0.0)
    reasons = []
    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        reasons.append(rule.last_info["chosen_by"])
        if reasons[-1] == "score":  # the choice is exactly active's
            assert i == _first_argmin_of(rule.last_info["score"])
        state.record(i, curves[i, len(state.values[i]) + 1])
    # nothing counts as an improvement until the pooled noise rests on 5 differences
    assert reasons[:5] == ["init"] * 5 and reasons.count("commit") <= 5
    assert reasons[-20:] == ["score"] * 20 and len(state.values[2]) > 15


def _first_argmin_of(scores: list[float]) -> int:
    return min(range(len(scores)), key=lambda i: (scores[i], i))


def test_active_hedge_alternates_while_nothing_improves() -> None:
    curves = warmup_curves(k=6, n=40, warmup=30, seed=2)
    rule = make_rule("active_hedge")
    state = SelectionState(6, 40, pseudo_value=0.0, seed=0)
    reasons = []
    while state.iterations_spent < 20 and (i := rule.select(state)) is not None:
        reasons.append(rule.last_info["chosen_by"])
        state.record(i, curves[i, len(state.values[i]) + 1])
    assert reasons[:6] == ["init"] * 6
    stalled = reasons[6:]
    assert stalled[0::2] == ["commit"] * len(stalled[0::2])
    assert set(stalled[1::2]) == {"score"}
    assert len(state.memo["commit_shortlist"]) == 1
    assert make_rule("active_hedge").get_params() == {
        "window": 3,
        "evidence": 5.0,
        "shortlist": 1,
        "share": 0.5,
    }


@pytest.mark.parametrize(
    "params, match",
    [({"evidence": 0.0}, "evidence"), ({"shortlist": 0}, "shortlist"), ({"share": 1.5}, "share")],
)
def test_active_commit_parameters(params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rule("active_commit", **params)


# --------------------------------------------------------------------- practitioners' baselines


def test_halving_k8_n24_runs_three_rounds_of_eight() -> None:
    # flat curves (iteration value = the lineage's level), levels in a scrambled order
    levels = np.array([30.0, 80.0, 10.0, 60.0, 70.0, 20.0, 50.0, 40.0])
    curves = np.repeat(levels[:, None], 25, axis=1)
    rule = make_rule("halving")
    assert rule.get_params() == {"eta": 2, "first_round": None}
    assert rule.round_sizes(8) == [8, 4, 2] and rule.first_round_size(8, 24) == 1
    state, choices = run_loop(rule, curves, 24)
    by_rank = [len(state.values[i]) for i in np.argsort(-levels)]
    assert by_rank == [7, 7, 3, 3, 1, 1, 1, 1]
    # round 0 in index order; round 1: the best 4 (lineages 1, 3, 4, 6) × 2, round-robin;
    # round 2: the best 2 (lineages 1, 4) × 4
    assert choices == [0, 1, 2, 3, 4, 5, 6, 7] + [1, 3, 4, 6] * 2 + [1, 4] * 4
    assert rule.returned(state) == (1, 1)  # the best estimate seen (the first 80)


def test_halving_ranks_by_the_latest_value_and_the_survivor_takes_the_rest() -> None:
    # lineage 0 starts high and falls, lineage 1 starts low and rises; K = 4, eta = 2, first_round = 2
    n = 20
    j = np.arange(n + 1, dtype=float)
    curves = np.stack([50.0 - 5.0 * j, 10.0 + 5.0 * j, np.full(n + 1, 20.0), np.full(n + 1, 15.0)])
    rule = make_rule("halving", first_round=2)
    state, choices = run_loop(rule, curves, n)
    # round 0: 4 × 2 (latest: 40, 20, 20, 15 -> keep 0 and 1, ties to the lowest index);
    # round 1: 2 × 4 (latest: 20 vs 40 -> keep 1), then lineage 1 gets the remaining 4
    assert choices == [0, 1, 2, 3] * 2 + [0, 1] * 4 + [1] * 4
    assert rule.last_info["chosen_by"] == "survivor"
    assert rule.returned(state) == (1, 10)
    # eta = 3: 4 -> 2 -> 1 survivors ([4, 2] rounds), first round fills N // (4 + 2·3) = 2
    assert make_rule("halving", eta=3).round_sizes(4) == [4, 2]
    assert make_rule("halving", eta=3).first_round_size(4, 20) == 2


def test_halving_with_a_budget_that_ends_inside_a_round() -> None:
    curves = random_curves(5, 12, seed=1)
    state, choices = run_loop(make_rule("halving", first_round=3), curves, 12)
    assert choices[:5] == [0, 1, 2, 3, 4] and len(choices) == 12
    assert sorted(len(v) for v in state.values) == [2, 2, 2, 3, 3]


def test_d3rb_hand_worked() -> None:
    """K = 2, v_R = 0, lineage 0 always 1.0, lineage 1 always 0.2 (the largest |v − v_R| is 1, so the
    estimates are already normalized); c = 0.1, δ = 0.5, d_min = 0.1, so the confidence width is
    c·w(n) = 0.1·sqrt(ln(2·max(ln n, 1)/0.5)/n): 0.118 for n = 1, 0.083 for n = 2, 0.061 for n = 5."""
    curves = np.array([[0.0] + [1.0] * 8, [0.0] + [0.2] * 8])
    rule = make_rule("d3rb", c=0.1, delta=0.5, d_min=0.1)

    def width(n: int) -> float:
        return 0.1 * math.sqrt(math.log(4.0 * max(math.log(n), 1.0)) / n)

    assert rule.width(1, 2) == pytest.approx(width(1)) and width(1) == pytest.approx(0.11774, abs=1e-5)
    state, choices = run_loop(rule, curves, 8)
    # t=1: φ = [0, 0] -> 0.  t=2: φ = [0.1, 0] -> 1; its test: 0.2 + 0.1/1 + 0.118 = 0.418
    #   < 1 − 0.118 = 0.882 -> d̂_1 = 0.2.  t=3..5: φ_0 = 0.1·√n_0 (0.1, 0.141, 0.173) < φ_1 = 0.2 -> 0.
    # t=6: φ = [0.1·√4, 0.2·√1] = [0.2, 0.2], a tie -> 0.  t=7: φ_0 = 0.1·√5 = 0.224 > 0.2 -> 1; its test:
    #   0.2 + 0.2/√2 + c·w(2) = 0.425 < 1 − c·w(5) = 0.939 -> d̂_1 = 0.4.  t=8: φ = [0.224, 0.4·√2] -> 0.
    # (lineage 0 holds the best average, so its own tests never fire.)
    assert 0.2 + 0.2 / math.sqrt(2) + width(2) < 1.0 - width(5)
    assert choices == [0, 1, 0, 0, 0, 0, 1, 0]
    assert state.memo["d3rb_coefficients"] == [0.1, 0.4]
    assert rule.returned(state) == (0, 1)
    # the paper's constants (c = 1, δ = 0.05, d_min = 1): the test cannot fire this early -> round-robin
    _, choices = run_loop(make_rule("d3rb"), curves, 8)
    assert choices == [0, 1] * 4


def test_d3rb_starves_a_clearly_worse_lineage() -> None:
    rng = np.random.default_rng(0)
    curves = np.stack([50.0 + rng.normal(0, 1, 61), 10.0 + rng.normal(0, 1, 61), 48.0 + rng.normal(0, 1, 61)])
    state, _ = run_loop(make_rule("d3rb", c=0.1, d_min=0.1), curves, 60)
    counts = [len(v) for v in state.values]
    assert counts[1] < counts[0] and counts[1] < counts[2]


@pytest.mark.parametrize(
    "name, params, match",
    [
        ("halving", {"eta": 1}, "eta .*integer >= 2"),
        ("halving", {"eta": 2.5}, "eta .*integer >= 2"),
        ("halving", {"first_round": 0}, "first_round"),
        ("d3rb", {"c": 0.0}, "c .*> 0"),
        ("d3rb", {"delta": 1.0}, "delta"),
        ("d3rb", {"d_min": -1.0}, "d_min"),
    ],
)
def test_baseline_parameters(name: str, params: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_rule(name, **params)


def test_active_halving_is_active_among_shrinking_survivors() -> None:
    # K = 9, eta = 3: 9 -> 3 -> 1 survivors, R = 2 cuts; N = 39: after the 9 initialisation
    # iterations, 30 are cut into 3 segments of 10 (cuts when 19 and 29 iterations are spent).
    k, n = 9, 39
    curves = random_curves(k, n, seed=4)
    rule = make_rule("active_halving")
    assert rule.get_params() == {"window": 3, "eta": 3}
    state = SelectionState(k, n, pseudo_value=0.0)
    active = make_rule("active")
    seen_survivors = []
    while (i := rule.select(state)) is not None:
        spent = state.iterations_spent
        alive = state.memo.get("halving_survivors", list(range(k)))
        assert i in alive
        if spent >= k:
            # active's own criterion, restricted to the survivors
            active.select(state)
            scores = active.last_info["score"]
            assert scores[i] == min(scores[j] for j in alive)
        expected = 9 if spent < 19 else (3 if spent < 29 else 1)
        assert len(alive) == (expected if spent >= k else 9)
        if spent in (19, 29):
            # each cut keeps the best estimates so far among the previous survivors
            previous = seen_survivors[-1] if seen_survivors else list(range(k))
            top = sorted(previous, key=lambda j: -max(state.values[j]))[: len(alive)]
            assert alive == sorted(top)
            seen_survivors.append(list(alive))
        state.record(i, curves[i, len(state.values[i]) + 1])
    assert state.iterations_spent == n and [len(a) for a in seen_survivors] == [3, 1]


def test_active_halving_on_flat_warmups_goes_deep() -> None:
    """Every lineage flat for 20 of its own iterations, then a rise: active tours, active_halving
    concentrates the last segment on one lineage, which rises."""
    curves = warmup_curves(k=8, n=60, warmup=20, seed=1)
    state, _ = run_loop(make_rule("active_halving"), curves, 60)
    assert max(len(v) for v in state.values) > 20
    assert state.best[0] > 50.0
    with pytest.raises(ValueError, match="eta"):
        make_rule("active_halving", eta=1)


# --------------------------------------------------------------------- active_auto


def test_active_auto_hand_worked_commit_branch() -> None:
    """K = 3 identical flat lineages, N = 6 (N/K = 2 < 6): the initialisation in index order, then the
    commit branch: nothing can count as an improvement (the pooled noise needs 5 differences), the
    shortlist is active's two favourites, all tied, so lineages 0 and 1, deepened in alternation."""
    curves = np.full((3, 7), 5.0)
    rule = make_rule("active_auto")
    state = SelectionState(3, 6, pseudo_value=0.0)
    choices, reasons, branches = [], [], []
    while (i := rule.select(state)) is not None:
        choices.append(i)
        reasons.append(rule.last_info["chosen_by"])
        branches.append(rule.last_info["branch"])
        state.record(i, curves[i, len(state.values[i]) + 1])
    assert choices == [0, 1, 2, 0, 1, 0]
    assert reasons == ["init"] * 3 + ["commit"] * 3
    assert set(branches) == {"active_commit"} and state.memo["commit_shortlist"] == [0, 1]
    assert rule.returned(state) == (0, 1)  # every estimate ties: the first one found


@pytest.mark.parametrize("k, n, branch", [(4, 23, "active_commit"), (4, 24, "active"), (8, 50, "active"),
                                           (16, 50, "active_commit"), (8, 37, "active_commit")])
def test_active_auto_is_exactly_one_rule_by_the_iterations_per_candidate(k: int, n: int, branch: str) -> None:
    """N/K ≥ 6: every choice is active's; below: every choice is active_commit's (on curves where the two
    differ), decided from the problem's own N and K."""
    curves = warmup_curves(k=k, n=n, warmup=n // 3, seed=k + n)
    auto_state, auto_choices = run_loop(make_rule("active_auto"), curves, n, seed=3)
    same_state, same_choices = run_loop(make_rule(branch), curves, n, seed=3)
    other = "active" if branch == "active_commit" else "active_commit"
    assert run_loop(make_rule(other), curves, n, seed=3)[1] != same_choices  # the curves tell them apart
    assert auto_choices == same_choices
    assert auto_state.to_dict() == same_state.to_dict()
    assert make_rule("active_auto").returned(auto_state) == make_rule(branch).returned(same_state)
    assert make_rule("active_auto").commits(k, n) == (branch == "active_commit")


def test_active_auto_ties_go_to_the_lowest_index_in_both_branches() -> None:
    curves = np.tile(np.arange(13, dtype=float), (3, 1))  # identical rising lineages
    for n in (6, 12):  # with ratio=3: N/K = 2, the commit branch; N/K = 4, the active branch
        rule = make_rule("active_auto", ratio=3.0)
        state = SelectionState(3, n, pseudo_value=0.0)
        for i in range(3):
            state.record(i, 1.0)
        assert rule.select(state) == 0
    _, choices = run_loop(make_rule("active_auto", ratio=1.0), curves, 7)
    assert choices[:4] == [0, 1, 2, 0]


@pytest.mark.parametrize("ratio", [0.0, -1.0, math.inf, math.nan, True])
def test_active_auto_ratio_must_be_positive_and_finite(ratio: float) -> None:
    with pytest.raises(ValueError, match="ratio"):
        make_rule("active_auto", ratio=ratio)
    assert make_rule("active_auto").get_params() == {
        "window": 3, "ratio": 6.0, "evidence": 5.0, "shortlist": 2, "share": 1.0,
    }
