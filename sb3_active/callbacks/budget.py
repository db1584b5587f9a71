"""The budget ledger and the SB3 callback that charges every environment transition to it.

The online stage (docs/selection.md, "The algorithm") has one budget ``M`` of real environment transitions.
:class:`BudgetLedger` is the single account every transition is charged to, once,
as it happens: training transitions (taken inside ``model.learn``, charged by
:class:`BudgetCallback`), evaluation transitions (charged by the evaluation loop)
and transitions lost to an interrupted iteration (charged when a run resumes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_active.errors import SB3ActiveError

__all__ = ["KINDS", "BudgetCallback", "BudgetExceededError", "BudgetLedger"]

#: What a transition was spent on.
KINDS = ("train", "eval", "lost")


class BudgetExceededError(SB3ActiveError, RuntimeError):
    """A charge would make the ledger's remaining budget negative."""


class BudgetLedger:
    """Transitions spent, per lineage and per kind, against one budget.

    :param budget: total number ``M`` of environment transitions the run may spend
    :param n_lineages: number ``K`` of lineages charges are booked to
    :param names: lineage names (for messages and reports); default ``"0"``, ``"1"``, ...

    Invariants: every count is a non-negative integer, ``spent == sum of all counts``
    and ``0 <= remaining == budget - spent``; a charge that would break them raises
    :class:`BudgetExceededError` and changes nothing.
    """

    def __init__(self, budget: int, n_lineages: int, names: Sequence[str] | None = None) -> None:
        if isinstance(budget, bool) or int(budget) != budget or budget < 0:
            raise ValueError(f"budget must be a non-negative integer number of transitions, got {budget!r}.")
        self.budget = int(budget)
        self.names = [str(n) for n in names] if names is not None else [str(i) for i in range(n_lineages)]
        if len(self.names) != n_lineages:
            raise ValueError(f"{len(self.names)} names for {n_lineages} lineages.")
        self.counts: dict[str, list[int]] = {kind: [0] * n_lineages for kind in KINDS}
        self.spent = 0
        #: called as ``listener(lineage, kind, n)`` after every charge (progress bars, journals)
        self.listeners: list[Callable[[int, str, int], None]] = []

    @property
    def n_lineages(self) -> int:
        return len(self.names)

    @property
    def remaining(self) -> int:
        """Transitions the budget still pays for (never negative)."""
        return self.budget - self.spent

    def total(self, kind: str) -> int:
        """Transitions of ``kind`` (``"train"``, ``"eval"`` or ``"lost"``) over all lineages."""
        return sum(self.counts[kind])

    def lineage_total(self, lineage: int) -> int:
        """Transitions charged to ``lineage``, all kinds together."""
        return sum(self.counts[kind][lineage] for kind in KINDS)

    def can_afford(self, n: int) -> bool:
        return 0 <= n <= self.remaining

    def charge(self, lineage: int, kind: str, n: int = 1) -> None:
        """Book ``n`` transitions of ``kind`` to ``lineage``.

        :raises BudgetExceededError: ``n`` exceeds :attr:`remaining` (nothing is booked)
        :raises ValueError: unknown kind or lineage, or ``n < 0``
        """
        if kind not in self.counts:
            raise ValueError(f"unknown transition kind {kind!r}; valid kinds: {', '.join(KINDS)}.")
        if not 0 <= lineage < self.n_lineages:
            raise ValueError(f"lineage must be an index in [0, {self.n_lineages}), got {lineage}.")
        if n < 0:
            raise ValueError(f"a charge must be >= 0 transitions, got {n}.")
        if n > self.remaining:
            raise BudgetExceededError(
                f"charging {n} {kind} transition(s) to lineage '{self.names[lineage]}' would exceed the budget "
                f"of {self.budget} ({self.spent} spent, {self.remaining} left)."
            )
        self.counts[kind][lineage] += n
        self.spent += n
        for listener in self.listeners:
            listener(lineage, kind, n)

    def to_dict(self) -> dict[str, Any]:
        return {
            "budget": self.budget,
            "names": list(self.names),
            "counts": {k: list(v) for k, v in self.counts.items()},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BudgetLedger:
        ledger = cls(data["budget"], len(data["names"]), data["names"])
        for kind in KINDS:
            ledger.counts[kind] = [int(c) for c in data["counts"][kind]]
        ledger.spent = sum(sum(v) for v in ledger.counts.values())
        if ledger.spent > ledger.budget:
            raise ValueError(
                f"corrupt ledger: {ledger.spent} transitions spent of a budget of {ledger.budget}."
            )
        return ledger

    def summary(self) -> dict[str, Any]:
        """Totals per kind and per lineage, for reports: ``{"budget", "spent", "remaining", "train", ...}``."""
        out: dict[str, Any] = {"budget": self.budget, "spent": self.spent, "remaining": self.remaining}
        for kind in KINDS:
            out[kind] = self.total(kind)
        out["per_lineage"] = {
            name: {kind: self.counts[kind][i] for kind in KINDS} for i, name in enumerate(self.names)
        }
        return out

    def __repr__(self) -> str:
        return (
            f"BudgetLedger(budget={self.budget}, spent={self.spent}, train={self.total('train')}, "
            f"eval={self.total('eval')}, lost={self.total('lost')})"
        )


class BudgetCallback(BaseCallback):
    """Charges every transition ``model.learn`` takes to a :class:`BudgetLedger`.

    Each ``env.step`` of the model's ``VecEnv`` is ``n_envs`` transitions, charged once,
    right after the step. The callback stops ``learn`` (returns ``False``) when the
    iteration's slice (``slice_steps``) or the whole budget cannot pay for another step
    and SB3 would otherwise go on; when SB3 stops by itself at that step (``learn``
    called with ``total_timesteps == slice_steps`` and ``n_envs == 1``, as
    ``ActiveSelectionManager`` does), the callback lets it, so the last transition is
    stored and trained on like every other.

    :param ledger: the run's ledger
    :param lineage: index of the lineage the transitions are charged to
    :param slice_steps: transitions this ``learn`` call may take (``None``: up to the budget)
    :param kind: ledger kind of the transitions (``"train"``)
    :raises BudgetExceededError: at the start of ``learn`` if the budget cannot pay for one step
    """

    def __init__(
        self,
        ledger: BudgetLedger,
        lineage: int,
        slice_steps: int | None = None,
        kind: str = "train",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if slice_steps is not None and slice_steps < 1:
            raise ValueError(f"slice_steps must be >= 1 transition, got {slice_steps}.")
        self.ledger = ledger
        self.lineage = int(lineage)
        self.slice_steps = slice_steps
        self.kind = kind
        #: transitions charged during the current ``learn`` call
        self.spent_in_slice = 0

    def _allowance(self) -> int:
        left = self.ledger.remaining
        if self.slice_steps is not None:
            left = min(left, self.slice_steps - self.spent_in_slice)
        return left

    def _on_training_start(self) -> None:
        self.spent_in_slice = 0
        n_envs = self.training_env.num_envs
        if self._allowance() < n_envs:
            raise BudgetExceededError(
                f"lineage '{self.ledger.names[self.lineage]}': {self.ledger.remaining} transition(s) of the budget "
                f"left, fewer than one step of {n_envs} env(s); nothing was spent."
            )

    def _on_step(self) -> bool:
        n_envs = self.training_env.num_envs
        self.ledger.charge(self.lineage, self.kind, n_envs)
        self.spent_in_slice += n_envs
        if self._allowance() < n_envs:
            # SB3 ends ``learn`` by itself once num_timesteps reaches its target: let it, so the
            # transition just taken is stored and trained on; otherwise stop here.
            return self.model.num_timesteps >= self.model._total_timesteps
        return True
