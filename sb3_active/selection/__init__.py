"""Selection core, pure numpy (no torch, no gym): value forecasts (:mod:`.forecasting`), the state a
rule sees (:mod:`.state`), the selection rules (:mod:`.rules`), their budget arithmetic (:mod:`.budget`),
curve banks with exact replay (:mod:`.bank`), synthetic banks (:mod:`.synthetic`) and the exact
dynamic-programming solver for known-distribution problems (:mod:`.known_distributions`)."""

from sb3_active.selection.bank import CurveBank, Outcome, replay
from sb3_active.selection.budget import OnlinePlan, check_budget, iterations_in_budget
from sb3_active.selection.forecasting import Forecast, forecast, forecast_horizon
from sb3_active.selection.rules import RULES, RuleSpec, SelectionRule, make_rule, rule_parameters
from sb3_active.selection.state import SelectionState

__all__ = [
    "RULES",
    "CurveBank",
    "Forecast",
    "OnlinePlan",
    "Outcome",
    "RuleSpec",
    "SelectionRule",
    "SelectionState",
    "check_budget",
    "forecast",
    "forecast_horizon",
    "iterations_in_budget",
    "make_rule",
    "replay",
    "rule_parameters",
]
