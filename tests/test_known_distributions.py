"""The exact DP solver reproduces the paper's illustrative example (docs/selection.md)."""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import pytest

from sb3_active.selection.known_distributions import solve_known_distributions


def paper_arms(p: float) -> list[dict[float, float]]:
    return [{1: p, 0: round(1 - p, 12)}, {3: 0.1, 2: 0.1, 0: 0.8}]


@pytest.mark.parametrize(
    "p, plan",
    [
        (0.1, [2, 2, 2]),
        (0.3, [2, 2, 2]),
        (0.49, [2, 2, 2]),
        (0.6, [1, 1, 1]),
        (0.9, [2, 1, 1]),
        (0.99, [2, 2, 1]),
    ],
)
def test_the_four_optimal_plans_of_the_paper(p: float, plan: list[int]) -> None:
    solved = solve_known_distributions(paper_arms(p), n_iterations=3, initial_best=0)
    assert [a + 1 for a in solved.plan()] == plan  # the paper numbers configurations from 1


@pytest.mark.parametrize("p", [0.1, 0.6, 0.9, 0.99])
def test_the_other_states_of_the_paper(p: float) -> None:
    solved = solve_known_distributions(paper_arms(p), n_iterations=3, initial_best=0)
    for j in range(3):
        # v* in {1, 2}: only configuration 2 can still improve it
        assert solved.action(j, 1) == 1 and solved.action(j, 2) == 1
        q = solved.q_values(j, 1)
        assert q[1] > q[0]
        # v* = 3: both are optimal (the tie breaks to the lowest index)
        assert solved.q_values(j, 3) == (3, 3) and solved.action(j, 3) == 0


def test_expected_value_by_hand() -> None:
    # N = 1 from v* = 0: E = max(p, 0.5)
    assert solve_known_distributions(paper_arms(0.6), 1, 0).expected_value == Fraction(6, 10)
    assert solve_known_distributions(paper_arms(0.3), 1, 0).expected_value == Fraction(1, 2)
    # N = 2, p = 0.9: 1 first gives 0.9 * (0.1*3 + 0.1*2 + 0.8*1) + 0.1 * 0.9 = 1.26,
    # 2 first gives 0.1*3 + 0.1 * (0.1*3 + 0.9*2) + 0.8 * 0.9 = 1.23; with N = 3 the order flips ({2, 1, 1})
    two = solve_known_distributions(paper_arms(0.9), 2, 0)
    assert two.plan() == [0, 0] and two.expected_value == Fraction(126, 100)
    assert two.q_values(0, 0) == (Fraction(126, 100), Fraction(123, 100))
    solved = solve_known_distributions(paper_arms(0.6), 3, 0)
    assert solved.expected_value == _brute_force(solved.arms, 3, Fraction(0))


def _brute_force(arms, left: int, best: Fraction) -> Fraction:
    """An independent, memo-free recursion over every outcome sequence."""
    if left == 0:
        return best
    return max(
        sum((p * _brute_force(arms, left - 1, max(best, x)) for x, p in arm.items()), Fraction(0))
        for arm in arms
    )


def test_matches_brute_force_on_random_problems() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        k = int(rng.integers(1, 4))
        arms = []
        for _ in range(k):
            support = rng.choice(6, size=int(rng.integers(1, 4)), replace=False)
            weights = rng.integers(1, 10, size=support.size)
            arms.append({int(v): Fraction(int(w), int(weights.sum())) for v, w in zip(support, weights)})
        n = int(rng.integers(1, 5))
        solved = solve_known_distributions(arms, n)
        assert solved.expected_value == _brute_force(solved.arms, n, solved.initial_best)
        # the stored plan is greedy with respect to its own Q-values at every reachable state
        for j, b in itertools.product(range(n), {solved.initial_best, *[v for a in arms for v in a]}):
            if b >= solved.initial_best:
                q = solved.q_values(j, b)
                assert q[solved.action(j, b)] == max(q)


@pytest.mark.parametrize(
    "arms, n, match",
    [
        ([], 3, "at least one"),
        ([{1: 0.5, 0: 0.4}], 3, "sum to 0.9"),
        ([{1: -0.5, 0: 1.5}], 3, "negative"),
        ([{1: 1.0}], 0, "n_iterations"),
    ],
)
def test_bad_problems_raise(arms, n: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        solve_known_distributions(arms, n)


def test_unknown_state_raises() -> None:
    solved = solve_known_distributions(paper_arms(0.6), 3, 0)
    with pytest.raises(ValueError, match="no state"):
        solved.q_values(3, 0)
    with pytest.raises(ValueError, match="no state"):
        solved.q_values(0, 7)
