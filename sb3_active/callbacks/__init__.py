"""Callbacks of the online stage: budget charging (SB3 callback) and per-lineage TensorBoard logs."""

from sb3_active.callbacks.budget import KINDS, BudgetCallback, BudgetExceededError, BudgetLedger
from sb3_active.callbacks.tensorboard import LineageTensorBoardCallback, SelectionCallback

__all__ = [
    "KINDS",
    "BudgetCallback",
    "BudgetExceededError",
    "BudgetLedger",
    "LineageTensorBoardCallback",
    "SelectionCallback",
]
