"""sb3-active: offline-to-online RL with active policy selection for stable-baselines3.

Public names are imported lazily, so ``import sb3_active.selection.rules`` (pure numpy)
does not pay for torch, and ``from sb3_active import IQL`` works as usual.
"""

from __future__ import annotations

from sb3_active.lazy import lazy_exports

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    # errors: every one a user can cause is an SB3ActiveError
    "SB3ActiveError": "sb3_active.errors",
    # torch CPU threads (the library leaves them as they are; the CLI and parallel jobs use 1)
    "set_torch_threads": "sb3_active.threads",
    # data layer
    "OfflineData": "sb3_active.data",
    "load_dataset": "sb3_active.data",
    "collect": "sb3_active.data",
    "random_policy_value": "sb3_active.data",
    "fill_replay_buffer": "sb3_active.data",
    "make_env": "sb3_active.data",
    # offline algorithms
    "TD3BC": "sb3_active.offline",
    "ReBRAC": "sb3_active.offline",
    "IQL": "sb3_active.offline",
    "CQL": "sb3_active.offline",
    "CalQL": "sb3_active.offline",
    "AWAC": "sb3_active.offline",
    "pretrain": "sb3_active.offline",
    # selection core
    "forecast": "sb3_active.selection.forecasting",
    "make_rule": "sb3_active.selection.rules",
    "RuleSpec": "sb3_active.selection.rules",
    "CurveBank": "sb3_active.selection.bank",
    "replay": "sb3_active.selection.bank",
    # online stage
    "ActiveO2O": "sb3_active.online.active",
    "record_lineage": "sb3_active.online.recording",
    "record_curve_bank": "sb3_active.online.recording",
    "BudgetCallback": "sb3_active.callbacks",
    "LineageTensorBoardCallback": "sb3_active.callbacks",
}

__all__ = [  # noqa: RUF022 - grouped by layer, like _EXPORTS
    "__version__",
    "SB3ActiveError",
    "set_torch_threads",
    "OfflineData",
    "load_dataset",
    "collect",
    "random_policy_value",
    "fill_replay_buffer",
    "make_env",
    "TD3BC",
    "ReBRAC",
    "IQL",
    "CQL",
    "CalQL",
    "AWAC",
    "pretrain",
    "forecast",
    "make_rule",
    "RuleSpec",
    "CurveBank",
    "replay",
    "ActiveO2O",
    "record_lineage",
    "record_curve_bank",
    "BudgetCallback",
    "LineageTensorBoardCallback",
]


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS, __all__)
