"""Every rule by the name configs spell (``rule: active``), and building one from its name and parameters."""

from __future__ import annotations

from typing import Any

from sb3_active.errors import SelectionError
from sb3_active.selection.rules.base import SelectionRule, _init_params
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
)
from sb3_active.selection.rules.paper import ActiveRule, UCBRule

__all__ = ["RULES", "make_rule", "rule_parameters"]

#: Every rule by name, as configs spell it (``rule: active``).
RULES: dict[str, type[SelectionRule]] = {
    cls.name: cls
    for cls in (
        ActiveRule,
        UCBRule,
        ActiveCommitRule,
        ActiveHedgeRule,
        ActiveAutoRule,
        ActiveHalvingRule,
        SuccessiveHalvingRule,
        D3RBRule,
        FineTuneAllRule,
        FineTuneSingleRule,
        BestRule,
        RandomRule,
    )
}


def rule_parameters(name: str) -> list[str]:
    """The parameter names rule ``name`` accepts (what ``make_rule(name, **params)`` checks ``params`` against).

    :raises ValueError: unknown rule name (lists the valid ones)
    """
    key = str(name).lower()
    if key not in RULES:
        raise SelectionError(f"unknown selection rule {name!r}; valid rules: {', '.join(sorted(RULES))}.")
    return _init_params(RULES[key])


def make_rule(name: str | SelectionRule, **params: Any) -> SelectionRule:
    """Build a rule by name, e.g. ``make_rule("active", window=5)``.

    :param name: a key of :data:`RULES` (case-insensitive), or a rule instance (returned as is,
        ``params`` must then be empty)
    :param params: the rule's parameters
    :raises ValueError: unknown name (lists the valid ones) or unknown parameter (lists the rule's)
    """
    if isinstance(name, SelectionRule):
        if params:
            raise SelectionError(
                f"make_rule got a rule instance {name!r} and parameters {sorted(params)}; pass one."
            )
        return name
    key = str(name).lower()
    valid = rule_parameters(name)
    cls = RULES[key]
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise SelectionError(
            f"selection rule {key!r} has no parameter(s) {', '.join(unknown)}; "
            f"valid parameters: {', '.join(valid) if valid else 'none'}."
        )
    return cls(**params)
