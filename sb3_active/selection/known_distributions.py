"""Exact dynamic programming for known-distribution selection problems (the paper's "Illustrative example").

The paper's illustrative example: K configurations, each fine-tuning iteration of
configuration ``i`` yields a policy whose value is drawn, independently of
everything before, from a *known* discrete distribution ``p_i``; values are
observed exactly; after ``N`` iterations the best value found is returned. The
best value so far ``v*`` is then a sufficient statistic, and the Bayes-optimal
schedule solves

.. code-block:: text

    V(0, v*) = v*
    V(k, v*) = max_i  Σ_x p_i(x) · V(k − 1, max(v*, x))      (k iterations left)

This module solves it exactly: probabilities given as decimal floats are read as
the decimals they spell (``0.1`` is 1/10, via :class:`fractions.Fraction`), so
ties between configurations are decided exactly and break toward the lowest
index. It is a test oracle for the selection rules and a teaching tool: it shows
how the optimal choice depends on the remaining budget and on ``v*``, which is
what ``active`` approximates without knowing the distributions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from functools import cache

from sb3_active.errors import SelectionError

__all__ = ["OptimalPlan", "solve_known_distributions"]

Number = int | float | Fraction


def _exact(x: Number) -> Fraction:
    if isinstance(x, Fraction):
        return x
    if isinstance(x, int):
        return Fraction(x)
    if not math.isfinite(float(x)):
        raise SelectionError(f"values and probabilities must be finite, got {x!r}.")
    return Fraction(repr(float(x)))  # the decimal the float spells


@dataclass(frozen=True)
class OptimalPlan:
    """The solved problem.

    :param arms: the value distributions, as ``{value: probability}`` with exact fractions
    :param n_iterations: N
    :param initial_best: ``v*`` before the first iteration
    :param expected_value: ``E[v*_N]`` under the optimal schedule, from ``initial_best``
    """

    arms: tuple[dict[Fraction, Fraction], ...]
    n_iterations: int
    initial_best: Fraction
    expected_value: Fraction
    _q: dict[tuple[int, Fraction], tuple[Fraction, ...]] = field(repr=False, compare=False)

    def q_values(self, iteration: int, best: Number) -> tuple[Fraction, ...]:
        """Expected final ``v*`` of choosing each configuration at ``iteration`` (0-based, iterations
        already spent) with best value ``best``, then acting optimally."""
        key = (self.n_iterations - int(iteration), _exact(best))
        if key not in self._q:
            raise SelectionError(
                f"no state (iteration {iteration}, best {best}) in the plan: iteration must be in "
                f"[0, {self.n_iterations}) and best the initial best or a value some configuration can produce."
            )
        return self._q[key]

    def action(self, iteration: int, best: Number) -> int:
        """Optimal configuration (0-based; ties: lowest index) at ``iteration`` with best value ``best``."""
        q = self.q_values(iteration, best)
        return max(range(len(q)), key=lambda i: (q[i], -i))

    def plan(self, best: Number | None = None) -> list[int]:
        """The optimal choice at every iteration ``j = 0..N−1`` *while* ``v*`` stays at ``best``
        (default: the initial best), as the paper states its plans (``{2, 1, 1}`` → ``[1, 0, 0]``)."""
        b = self.initial_best if best is None else best
        return [self.action(j, b) for j in range(self.n_iterations)]


def solve_known_distributions(
    arms: Sequence[Mapping[Number, Number]],
    n_iterations: int,
    initial_best: Number | None = None,
) -> OptimalPlan:
    """Solve the known-distribution selection problem exactly.

    :param arms: one distribution per configuration, ``{value: probability}``; probabilities
        sum to 1 (exactly as decimals, or within 1e-9, then renormalised)
    :param n_iterations: N ≥ 1 iterations
    :param initial_best: ``v*`` before the first iteration (default: the smallest value any
        configuration can produce, i.e. "nothing found yet")
    :return: the :class:`OptimalPlan`

    Example (the paper, ``p = 0.9``)::

        plan = solve_known_distributions([{1: 0.9, 0: 0.1}, {3: 0.1, 2: 0.1, 0: 0.8}], 3, 0)
        plan.plan()  # [1, 0, 0]: configuration 2 first, then 1, 1
    """
    if not arms:
        raise SelectionError("solve_known_distributions needs at least one configuration.")
    if isinstance(n_iterations, bool) or int(n_iterations) != n_iterations or n_iterations < 1:
        raise SelectionError(f"n_iterations must be an integer >= 1, got {n_iterations!r}.")
    exact_arms: list[dict[Fraction, Fraction]] = []
    for i, arm in enumerate(arms):
        dist: dict[Fraction, Fraction] = {}
        for value, prob in dict(arm).items():
            p = _exact(prob)
            if p < 0:
                raise SelectionError(
                    f"configuration {i} has a negative probability {prob!r} for value {value!r}."
                )
            if p > 0:
                dist[_exact(value)] = dist.get(_exact(value), Fraction(0)) + p
        total = sum(dist.values(), Fraction(0))
        if total != 1:
            if not dist or abs(float(total) - 1.0) > 1e-9:
                raise SelectionError(f"the probabilities of configuration {i} sum to {float(total)}, not 1.")
            dist = {v: p / total for v, p in dist.items()}
        exact_arms.append(dist)
    support = sorted({v for dist in exact_arms for v in dist})
    start = support[0] if initial_best is None else _exact(initial_best)
    q_table: dict[tuple[int, Fraction], tuple[Fraction, ...]] = {}

    @cache
    def value(left: int, best: Fraction) -> Fraction:
        if left == 0:
            return best
        q = tuple(
            sum((p * value(left - 1, max(best, x)) for x, p in dist.items()), Fraction(0))
            for dist in exact_arms
        )
        q_table[(left, best)] = q
        return max(q)

    # every reachable v*: the start and every value above it
    for best in [start, *[v for v in support if v > start]]:
        value(int(n_iterations), best)
    return OptimalPlan(
        arms=tuple(exact_arms),
        n_iterations=int(n_iterations),
        initial_best=start,
        expected_value=value(int(n_iterations), start),
        _q=q_table,
    )
