"""Selection rules: which lineage to fine-tune next, in pure numpy.

A rule never sees a model: it sees a :class:`SelectionState` (per-lineage value
lists, the best estimate so far and where it was found, iterations spent and
total, an RNG) and answers with a lineage index. The same rule therefore runs
live on SB3 models (``sb3_active.online.active``), replays exactly on a recorded curve
bank (``sb3_active.selection.bank.replay``) and runs on thousands of synthetic banks.

The loop, shared by the live run and by replay::

    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        value = ...  # fine-tune lineage i once and evaluate it (rule.fine_tunes),
                     # or evaluate lineage i's pretrained policy only (not rule.fine_tunes)
        state.record(i, value, fine_tuned=rule.fine_tunes)
    lineage, iteration = rule.returned(state)

Iteration ``j`` of a lineage is its policy after ``j`` fine-tuning iterations
(``j = 0``: the pretrained policy). Every rule is deterministic given the state's
seed, and ties always break toward the lowest lineage index.

One module per family: :mod:`~sb3_active.selection.rules.base` (the base class and the tie rule),
:mod:`~sb3_active.selection.rules.paper` (``active``, ``ucb``), :mod:`~sb3_active.selection.rules.ours`
(``active_commit``, ``active_hedge``, ``active_auto``, ``active_halving``),
:mod:`~sb3_active.selection.rules.baselines` (``fta``, ``fts``, ``best``, ``random``, ``halving``, ``d3rb``)
and :mod:`~sb3_active.selection.rules.registry` (:data:`RULES`, :func:`make_rule`).
"""

from sb3_active.selection.rules.base import TIE_RTOL, SelectionRule
from sb3_active.selection.rules.baselines import (
    BestRule,
    D3RBRule,
    FineTuneAllRule,
    FineTuneSingleRule,
    RandomRule,
    SuccessiveHalvingRule,
)
from sb3_active.selection.rules.ours import (
    ActiveAutoRule,
    ActiveCommitRule,
    ActiveHalvingRule,
    ActiveHedgeRule,
    improvement_evidence,
    pooled_noise,
)
from sb3_active.selection.rules.paper import ActiveRule, UCBRule, required_scale
from sb3_active.selection.rules.registry import DEFAULT_RULE, RULES, RuleSpec, make_rule, rule_parameters

__all__ = [
    "DEFAULT_RULE",
    "RULES",
    "TIE_RTOL",
    "ActiveAutoRule",
    "ActiveCommitRule",
    "ActiveHalvingRule",
    "ActiveHedgeRule",
    "ActiveRule",
    "BestRule",
    "D3RBRule",
    "FineTuneAllRule",
    "FineTuneSingleRule",
    "RandomRule",
    "RuleSpec",
    "SelectionRule",
    "SuccessiveHalvingRule",
    "UCBRule",
    "improvement_evidence",
    "make_rule",
    "pooled_noise",
    "required_scale",
    "rule_parameters",
]
