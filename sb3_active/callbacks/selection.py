"""Run-level callbacks of the online stage, and the small view of a run they are given.

A :class:`SelectionCallback` is told when a run starts, after every iteration (with the
iteration's history record) and when the run ends. It sees the run through
:class:`SelectionRun`: the lineage names, the lineages (their folder name and model), the
budget ledger, the history committed so far and whether π⁰ is evaluated, the things a
callback may read. ``ActiveSelectionManager`` is one.

An iteration is committed to the run dir *before* ``on_iteration_end`` is called, so a process
killed between the two leaves a committed record that no callback saw. A callback that writes
one thing per record (as the TensorBoard writer does) catches up in ``on_run_start`` from
``run.history``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from sb3_active.callbacks.budget import BudgetLedger

__all__ = ["LineageView", "SelectionCallback", "SelectionRun"]


class LineageView(Protocol):
    """What a callback may read of one lineage."""

    @property
    def name(self) -> str: ...

    @property
    def dirname(self) -> str:
        """File-system safe folder name of the lineage (TensorBoard runs, run-dir folders)."""
        ...

    @property
    def model(self) -> Any:
        """The lineage's SB3 model (fine-tuned in place)."""
        ...


class SelectionRun(Protocol):
    """What a callback may read of the run: ``names``, ``lineages`` (index order), the ``ledger`` and the
    ``history`` committed so far."""

    @property
    def names(self) -> list[str]: ...

    @property
    def lineages(self) -> Sequence[LineageView]: ...

    @property
    def ledger(self) -> BudgetLedger | None: ...

    @property
    def history(self) -> Sequence[dict[str, Any]]:
        """The history records committed so far, oldest first (on resume: those of earlier processes too)."""
        ...

    @property
    def evaluates_pretrained(self) -> bool:
        """Whether the run evaluates every pretrained policy π⁰ first (``evaluate_pretrained=True``): their values
        then come as records of iteration 0."""
        ...


class SelectionCallback:
    """Base class of run-level callbacks given to ``ActiveO2O(..., callbacks=[...])``.

    Hooks are no-ops; override the ones you need. ``record`` is the history record of
    the iteration just committed (see ``ActiveO2O.history``).
    """

    def on_run_start(self, run: SelectionRun) -> None:
        """Called at the start of every ``learn`` call (also on resume), lineages built."""

    def on_iteration_end(self, run: SelectionRun, record: dict[str, Any]) -> None:
        """Called after each iteration, once it is persisted."""

    def on_run_end(self, run: SelectionRun) -> None:
        """Called when ``learn`` returns (budget spent or rule done)."""
