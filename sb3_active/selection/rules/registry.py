"""Every rule by the name configs spell (``rule: active``), the :class:`RuleSpec` (name + parameters) that configs
and run dirs hold, and building a rule from it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from sb3_active.errors import SelectionError
from sb3_active.selection.rules.base import SelectionRule, init_params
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

__all__ = ["DEFAULT_RULE", "RULES", "RuleSpec", "make_rule", "rule_parameters"]

#: The rule configs and ``ActiveO2O`` use when none is given: the winner of the decision fixed before its test
#: banks were recorded (``benchmarks/results/rule_decision.md``, outcome in ``rule_decision_test.md``).
DEFAULT_RULE = "active_hedge"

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
    return init_params(RULES[key])


@dataclass(frozen=True, init=False)
class RuleSpec:
    """A selection rule as a config and a run dir hold it: its registered name and its parameters.

    Normalised once, on construction: the name is lower-cased and must be a key of :data:`RULES` (so ``Active``
    and ``active`` are one rule everywhere: YAML, ``ActiveO2O`` and :func:`make_rule`), and every parameter must
    be one the rule's constructor takes. The parameter *values* are the rule's own to check: :meth:`build` (or
    :meth:`parse`, which builds once to check them) raises what its constructor raises.

    A spec is immutable, hashable (with hashable parameter values), equal to any spec of the same rule and
    parameters, and pickles (a config that holds one travels to worker processes and Ray tasks).

    :param name: a key of :data:`RULES`, any case
    :param params: keyword arguments of the rule's constructor; the ones left out take the rule's defaults
    :raises SelectionError: (a ``ValueError``) unknown name (lists the valid ones) or unknown parameter (lists the
        rule's)
    """

    name: str
    items: tuple[tuple[str, Any], ...] = field(repr=False)

    def __init__(self, name: str, params: Mapping[str, Any] | None = None) -> None:
        if not isinstance(name, str):
            raise SelectionError(f"a selection rule's name must be a string, got {name!r}.")
        params = {} if params is None else params
        if not isinstance(params, Mapping):
            raise SelectionError(f"a selection rule's parameters must be a mapping, got {params!r}.")
        key = name.lower()
        valid = rule_parameters(key)
        unknown = sorted(set(params) - set(valid))
        if unknown:
            raise SelectionError(
                f"selection rule {key!r} has no parameter(s) {', '.join(map(str, unknown))}; "
                f"valid parameters: {', '.join(valid) if valid else 'none'}."
            )
        object.__setattr__(self, "name", key)
        object.__setattr__(self, "items", tuple(sorted(params.items())))

    @property
    def params(self) -> Mapping[str, Any]:
        """The parameters given (read-only; the others take the rule's defaults)."""
        return MappingProxyType(dict(self.items))

    @classmethod
    def parse(cls, rule: str | RuleSpec | SelectionRule, params: Mapping[str, Any] | None = None) -> RuleSpec:
        """The spec of ``rule`` (a name with ``params``, a spec, or a rule instance: its name and
        ``get_params()``), with its parameter values checked by building it once.

        :raises SelectionError: unknown name or parameter, parameters given beside a spec or an instance
        :raises TypeError, ValueError: what the rule's constructor raises for a bad value
        """
        if isinstance(rule, (RuleSpec, SelectionRule)):
            if params:
                raise SelectionError(f"got the rule {rule!r} and parameters {sorted(params)}; pass one.")
            if isinstance(rule, RuleSpec):
                return rule
            return cls(rule.name, rule.get_params())
        spec = cls(rule, {} if params is None else params)
        spec.build()
        return spec

    def __repr__(self) -> str:
        return f"RuleSpec({self.name!r}, {dict(self.params)!r})"

    def build(self) -> SelectionRule:
        """The rule object: ``RULES[name](**params)``."""
        return RULES[self.name](**self.params)

    def to_dict(self) -> dict[str, Any]:
        """``{"name": ..., "params": {...}}``, as a run dir's ``config.json`` stores it."""
        return {"name": self.name, "params": dict(self.params)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RuleSpec:
        """The inverse of :meth:`to_dict`."""
        return cls(d["name"], d.get("params") or {})


def make_rule(name: str | RuleSpec | SelectionRule, **params: Any) -> SelectionRule:
    """Build a rule by name, e.g. ``make_rule("active", window=5)``.

    :param name: a key of :data:`RULES` (case-insensitive), a :class:`RuleSpec`, or a rule instance (returned as
        is); ``params`` must be empty beside a spec or an instance
    :param params: the rule's parameters
    :raises ValueError: unknown name (lists the valid ones) or unknown parameter (lists the rule's)
    """
    if isinstance(name, SelectionRule):
        if params:
            raise SelectionError(
                f"make_rule got a rule instance {name!r} and parameters {sorted(params)}; pass one."
            )
        return name
    if isinstance(name, RuleSpec):
        if params:
            raise SelectionError(f"make_rule got the spec {name!r} and parameters {sorted(params)}; pass one.")
        return name.build()
    return RuleSpec(name, params).build()
