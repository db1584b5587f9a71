"""The history record: one per iteration (or π⁰ evaluation) of a run, as the run dir stores it.

``state.json``'s ``history`` and ``history.json`` hold :meth:`HistoryRecord.to_dict`'s dicts, the same keys in
the same order as every run dir written so far; ``ActiveO2O.history`` and the run-level callbacks
(``SelectionCallback.on_iteration_end``) see those dicts too.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

__all__ = ["HISTORY_NUMBERS", "HistoryRecord"]

#: the numeric keys of every history record (what resume, the TensorBoard catch-up and the report read)
HISTORY_NUMBERS = ("lineage", "iteration", "value", "train_transitions", "eval_transitions", "transitions_spent")


@dataclass
class HistoryRecord:
    """What one iteration did, what the rule saw when it chose it, and the best policy after it.

    :param step: the record's index in the history
    :param lineage: / ``name``: the lineage chosen (index, name); ``iteration``: its policy evaluated (0: π⁰)
    :param fine_tuned: the iteration fine-tuned the lineage (``False``: π⁰ evaluated only)
    :param value: the policy's value estimate
    :param train_transitions: / ``eval_transitions``: what fine-tuning and evaluation took;
        ``transitions_spent``: the budget spent after it (lost transitions included)
    :param stopped_early: a callback ended the fine-tuning before ``train_steps``
    :param forecast: / ``scale``: the rule's forecast for the lineage chosen (``None``: the rule makes none)
    :param chosen_by: / ``horizon`` / ``v_star`` / ``forecast_mean`` / ``forecast_scale``: the rule's
        ``last_info`` (why it chose, its horizon, the best value it saw, every lineage's forecast)
    :param eval_episodes: / ``eval_partial``: the episodes the evaluation averaged, and whether it ended
        with a partial episode
    :param best_value: / ``best_lineage`` / ``best_iteration``: the best policy after this iteration
    :param timing: seconds: ``select_s``, ``train_s``, ``eval_s``, ``journal_s``, ``persist_s``, ``log_s``
    """

    step: int
    lineage: int
    name: str
    iteration: int
    fine_tuned: bool
    value: float
    train_transitions: int
    stopped_early: bool
    eval_transitions: int
    transitions_spent: int
    forecast: Any
    scale: Any
    chosen_by: Any
    horizon: Any
    v_star: Any
    forecast_mean: Any
    forecast_scale: Any
    eval_episodes: int
    eval_partial: bool
    best_value: float
    best_lineage: int
    best_iteration: int
    timing: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """The record as the run dir stores it (the fields in order; values as they are, not copied)."""
        return {field.name: getattr(self, field.name) for field in fields(self)}
