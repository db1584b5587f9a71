"""Budget arithmetic: how many iterations a budget of transitions pays for, whether it is enough for a rule,
and the :class:`OnlinePlan` that holds the answer once for a run."""

from __future__ import annotations

from dataclasses import dataclass

from sb3_active.errors import BudgetError
from sb3_active.numbers import is_whole_number
from sb3_active.selection.rules.base import SelectionRule

__all__ = ["OnlinePlan", "check_budget", "iterations_in_budget"]

def iterations_in_budget(budget: int, train_steps: int, eval_steps: int) -> int:
    """``N = budget // (train_steps + eval_steps)``: the fine-tuning iterations ``budget`` transitions pay for.

    The one place this arithmetic lives: the live run, replay, configs and resumes all ask it.
    ``eval_steps`` is an evaluation's cost bound (``eval_episodes ×`` the time limit when evaluating by episodes).
    """
    return int(budget) // (int(train_steps) + int(eval_steps))


def check_budget(
    rule: SelectionRule,
    n_lineages: int,
    budget: int,
    train_steps: int,
    eval_steps: int,
    evaluate_pretrained: bool = False,
) -> int:
    """Check, before any budget is spent, that ``budget`` is enough for ``rule`` on ``n_lineages``.

    :param rule: the selection rule
    :param n_lineages: number K of candidates
    :param budget: online budget in environment transitions
    :param train_steps: fine-tuning transitions per iteration
    :param eval_steps: evaluation transitions per iteration (and per pretrained evaluation of ``best``)
    :param evaluate_pretrained: every pretrained policy π⁰ⁱ is evaluated first, charged (``K · eval_steps``
        off the top; their estimates count for ``v*`` and may be returned, the forecasts still start from
        ``v_R``, docs/selection.md); only for rules that fine-tune (``best``/``random`` do not)
    :return: ``N = (budget − [K · eval_steps]) // (train_steps + eval_steps)``, the fine-tuning iterations the
        budget pays for
    :raises BudgetError: (a ``ValueError``) the budget cannot pay for what the rule needs at least
        (``rule.min_transitions``: one iteration per candidate for ``active``/``ucb``/``fta``/...,
        one iteration for ``fts``, K evaluations for ``best``), a count is not an integer (``None``, ``nan`` and
        ``inf`` included), or the rule's ``window`` is longer than a lineage's forecast list can ever be (N + 2)
    """
    for label, x, low in (
        ("budget", budget, 0),
        ("train_steps", train_steps, 1),
        ("eval_steps", eval_steps, 1),
    ):
        if not is_whole_number(x) or x < low:
            raise BudgetError(f"{label} must be an integer >= {low}, got {x!r}.")
    if evaluate_pretrained:
        if not rule.fine_tunes:
            raise BudgetError(
                f"evaluate_pretrained: rule {rule.name!r} does not fine-tune: it returns a pretrained "
                "policy itself (best evaluates each once, random none). Fix: drop evaluate_pretrained, or use a rule "
                "that fine-tunes."
            )
        upfront = int(n_lineages) * int(eval_steps)
        if upfront > budget:
            raise BudgetError(
                f"evaluate_pretrained: evaluating the {n_lineages} pretrained policies costs {upfront} transitions, "
                f"more than the budget of {budget}; raise the budget or drop evaluate_pretrained."
            )
        budget = int(budget) - upfront
    n_iterations = iterations_in_budget(budget, train_steps, eval_steps)
    needed = rule.min_transitions(n_lineages, int(train_steps), int(eval_steps))
    if needed > budget:
        if rule.fine_tunes:
            why = (
                f"{rule.min_iterations(n_lineages)} iteration(s) of {train_steps} + {eval_steps} transitions"
            )
        else:
            why = f"{n_lineages} evaluations of {eval_steps} transitions"
        after = f" after the {n_lineages} pretrained evaluations" if evaluate_pretrained else ""
        raise BudgetError(
            f"a budget of {budget} transitions{after} is too small for rule {rule.name!r} with {n_lineages} "
            f"candidates: it needs at least {needed} ({why}); raise the budget or use fewer candidates."
        )
    window = getattr(rule, "window", None)
    longest = n_iterations + 2  # the two pseudo-estimates v_R, then one estimate per iteration
    if window is not None and window > longest:
        raise BudgetError(
            f"rule {rule.name!r} has window={window:.6g}, more than the {longest} values a lineage's forecast list "
            f"can ever hold (2 pseudo-estimates + the {n_iterations} iteration(s) the budget pays for), so such a "
            f"window is never filled. Fix: a window between 3 and {longest}, or a larger budget."
        )
    return n_iterations


@dataclass(frozen=True)
class OnlinePlan:
    """How one online run spends its budget: computed once, by :meth:`make`, and passed down.

    :param budget: the online budget, in environment transitions (training + evaluation)
    :param n_lineages: K, the candidates
    :param train_steps: fine-tuning transitions per iteration
    :param eval_cost: the most transitions one evaluation can take (``eval_steps``, or ``eval_episodes ×`` the
        eval env's time limit): what the budget plans per evaluation
    :param evaluate_pretrained: every pretrained policy π⁰ is evaluated first, charged
    :param n_iterations: N, the fine-tuning iterations the budget pays for
    """

    budget: int
    n_lineages: int
    train_steps: int
    eval_cost: int
    evaluate_pretrained: bool
    n_iterations: int

    @classmethod
    def make(
        cls,
        rule: SelectionRule,
        n_lineages: int,
        budget: int,
        train_steps: int,
        eval_cost: int,
        evaluate_pretrained: bool = False,
    ) -> OnlinePlan:
        """The plan of ``rule`` on ``n_lineages`` candidates, checked by :func:`check_budget` before anything is spent.

        :raises BudgetError: the budget cannot pay for what the rule needs, or a count is not an integer
        """
        n = check_budget(rule, n_lineages, budget, train_steps, eval_cost, evaluate_pretrained=evaluate_pretrained)
        return cls(int(budget), int(n_lineages), int(train_steps), int(eval_cost), bool(evaluate_pretrained), n)

    @property
    def iteration_cost(self) -> int:
        """Transitions one fine-tuning iteration may take: ``train_steps + eval_cost``."""
        return self.train_steps + self.eval_cost

    @property
    def pretrained_cost(self) -> int:
        """Transitions the evaluations of the K pretrained policies may take (0 without ``evaluate_pretrained``)."""
        return self.n_lineages * self.eval_cost if self.evaluate_pretrained else 0
