"""The base class of the selection rules and the tie rule every rule shares (lowest index wins)."""

from __future__ import annotations

import inspect
import math
from typing import Any, ClassVar

from sb3_active.errors import SelectionError
from sb3_active.numbers import is_whole_number
from sb3_active.selection.state import SelectionState

__all__ = ["TIE_RTOL", "SelectionRule"]

#: Relative tolerance under which two scores count as tied (see :func:`first_argmin`).
TIE_RTOL = 1e-12


def first_argmin(scores: list[float]) -> int:
    """Index of the smallest score; ties go to the lowest index.

    Scores that are mathematically equal often differ in the last bits (e.g. the same
    criterion computed from integer-valued curves by different floating-point paths), so
    a tie is any score within ``TIE_RTOL × max |finite score|`` of the minimum: the rule
    returns the lowest index whose score is that close to the smallest one. Infinite
    scores tie only with equal infinities.
    """
    lowest = min(scores)
    if not math.isfinite(lowest):
        return scores.index(lowest)
    magnitude = max(abs(s) for s in scores if math.isfinite(s))
    limit = lowest + TIE_RTOL * magnitude
    return next(i for i, s in enumerate(scores) if s <= limit)


def first_argmax(scores: list[float]) -> int:
    return first_argmin([-s for s in scores])


def rank_descending(scores: list[float]) -> list[int]:
    """Indices from the highest score to the lowest, ties (as in :func:`first_argmin`) to the lowest index."""
    left = list(range(len(scores)))
    order = []
    while left:
        k = first_argmax([scores[i] for i in left])
        order.append(left.pop(k))
    return order


class SelectionRule:
    """Base class of the selection rules.

    Rules are stateless apart from their parameters: everything that changes during a
    run lives in the :class:`SelectionState` (including ``state.memo``), so that a run
    can be saved and resumed anywhere.

    :cvar name: the name the rule is registered under in :data:`RULES`
    :cvar fine_tunes: ``True``: a selection is one fine-tuning iteration (cost
        ``train_steps + eval_steps``); ``False``: a selection evaluates the lineage's
        pretrained policy only (cost ``eval_steps``)
    :ivar last_info: diagnostics of the last :meth:`select` call: ``chosen_by`` (e.g.
        ``"init"``, ``"score"``, ``"round-robin"``) and, for forecast-based rules, every
        lineage's ``forecast_mean``, ``forecast_scale`` (``inf`` = maximally uncertain) and ``score``
    """

    name: ClassVar[str] = ""
    fine_tunes: ClassVar[bool] = True

    def __init__(self) -> None:
        self.last_info: dict[str, Any] = {}

    def select(self, state: SelectionState) -> int | None:
        """The lineage to spend the next iteration on, or ``None`` to spend no more budget."""
        raise NotImplementedError

    def _budget_spent(self, state: SelectionState) -> bool:
        """Whether every planned iteration is spent (then ``last_info`` says so and ``select`` returns ``None``)."""
        if state.iterations_spent >= state.n_iterations:
            self.last_info = {"chosen_by": "budget-spent"}
            return True
        return False

    def returned(self, state: SelectionState) -> tuple[int, int]:
        """``(lineage, iteration)`` of the policy the procedure returns (default: the best estimate)."""
        if state.best is None:
            raise SelectionError(
                f"rule {self.name!r} evaluated no policy, so it has nothing to return; the budget must pay "
                f"for at least {max(1, self.min_iterations(state.n_lineages))} iteration(s)."
            )
        return state.best[1], state.best[2]

    def min_iterations(self, n_lineages: int) -> int:
        """Fine-tuning iterations the rule needs at least (check it before spending any budget)."""
        return n_lineages if self.fine_tunes else 0

    def min_transitions(self, n_lineages: int, train_steps: int, eval_steps: int) -> int:
        """Environment transitions the rule needs at least (see :func:`check_budget`)."""
        return self.min_iterations(n_lineages) * (train_steps + eval_steps)

    def get_params(self) -> dict[str, Any]:
        """The rule's parameters, as ``make_rule(rule.name, **rule.get_params())`` takes them."""
        return {k: getattr(self, k) for k in init_params(type(self))}

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({params})"


def check_window(window: int) -> int:
    if not is_whole_number(window) or window < 3:
        raise SelectionError(
            f"window must be an integer >= 3 (a line plus one residual degree of freedom), got {window!r}."
        )
    return int(window)


def init_params(cls: type) -> list[str]:
    sig = inspect.signature(cls.__init__)
    return [p for p in sig.parameters if p != "self"]
