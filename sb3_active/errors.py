"""The exceptions a user's mistake can raise, all under one root, :class:`SB3ActiveError`.

Each names the cause and the fix in its message. Catch ``SB3ActiveError`` to handle every
one of them (the command line does); each also keeps the builtin base it always had
(``ValueError`` for bad input, ``RuntimeError`` for a stage that cannot go on), so
``except ValueError`` still works. Torch-free: the selection core raises them too.
"""

from __future__ import annotations

__all__ = [
    "BudgetError",
    "CallbackError",
    "ConfigError",
    "DatasetError",
    "DiskFullError",
    "ExperimentError",
    "LineageError",
    "PretrainError",
    "RunDirError",
    "RunDirLockedError",
    "SB3ActiveError",
    "SelectionError",
]


class SB3ActiveError(Exception):
    """Root of every error sb3-active raises on purpose."""


class ConfigError(SB3ActiveError, ValueError):
    """A config file cannot be used; the message names the file, the key and the allowed values."""


class DatasetError(SB3ActiveError, ValueError):
    """A dataset cannot be used as asked; the message names the dataset, the cause and the fix."""


class BudgetError(SB3ActiveError, ValueError):
    """A budget (or step count) cannot pay for what the selection rule needs, checked before anything is spent."""


class CallbackError(SB3ActiveError, TypeError):
    """An object given as a callback is neither a ``SelectionCallback`` nor an SB3 ``BaseCallback``."""


class LineageError(SB3ActiveError, ValueError):
    """A model, env or setting cannot be used for the online stage; the message names the fix."""


class RunDirError(SB3ActiveError, ValueError):
    """A run directory cannot be used as asked (another run's, corrupt, or a different budget)."""


class ExperimentError(SB3ActiveError, RuntimeError):
    """An experiment cannot go on as asked; the message names the cause and the fix."""


class SelectionError(SB3ActiveError, ValueError):
    """The selection core (rules, forecasts, curve banks, synthetic banks) was given an argument it cannot use."""


class PretrainError(SB3ActiveError, TypeError, ValueError):
    """Offline pretraining was asked for something it cannot do (a step count, a model it cannot train).

    Both a ``TypeError`` (a model of the wrong kind, as before) and a ``ValueError`` (a bad count, as before).
    """


class DiskFullError(SB3ActiveError, OSError):
    """No space is left on the device a run directory (or dataset) is written to; the message names the folder.

    An ``OSError`` too (``errno`` ``ENOSPC`` or ``EDQUOT``), as the failed write it replaces.
    """

    def __init__(self, message: str, code: int | None = None) -> None:
        import errno

        super().__init__(message)
        self.errno = code if code is not None else errno.ENOSPC


class RunDirLockedError(RunDirError):
    """Another live process holds the run directory's lock (``sb3_active.locking``); the message names its PID."""

    def __init__(self, message: str, holder: dict | None = None) -> None:
        super().__init__(message)
        #: the holder's record: ``pid``, ``host``, ``started`` (epoch seconds), ``argv``
        self.holder = holder or {}
