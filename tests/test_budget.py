"""The online plan (selection.budget.OnlinePlan): N and the costs computed once, by the one budget check."""

from __future__ import annotations

import dataclasses

import pytest

from sb3_active.errors import BudgetError
from sb3_active.selection import OnlinePlan, check_budget, iterations_in_budget, make_rule


def test_a_plan_holds_n_and_the_costs_the_budget_check_computes():
    plan = OnlinePlan.make(make_rule("active"), 4, budget=10_000, train_steps=900, eval_cost=100)
    assert plan.n_iterations == iterations_in_budget(10_000, 900, 100) == 10
    assert (plan.iteration_cost, plan.pretrained_cost) == (1000, 0)
    pre = OnlinePlan.make(make_rule("active"), 4, budget=10_000, train_steps=900, eval_cost=100,
                          evaluate_pretrained=True)
    assert pre.pretrained_cost == 400
    assert pre.n_iterations == check_budget(make_rule("active"), 4, 10_000, 900, 100, evaluate_pretrained=True) == 9
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.n_iterations = 3  # type: ignore[misc]


@pytest.mark.parametrize("budget, match", [(3_999, "too small for rule 'active' with 4 candidates"),
                                            (float("nan"), "budget must be an integer")])
def test_a_plan_is_refused_before_anything_is_spent(budget, match):
    with pytest.raises(BudgetError, match=match):
        OnlinePlan.make(make_rule("active"), 4, budget=budget, train_steps=900, eval_cost=100)
