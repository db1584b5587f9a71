"""What the stages tell the user: one-line messages on stderr, and progress bars (a job reports its steps
through an SB3 callback; ``stages.jobs`` turns them into one bar)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any


def say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def progress_callback(progress: Callable[[int], None] | None, total: int) -> Any:
    """An SB3 callback reporting ``on_step`` counts to ``progress`` (a ``ProgressReporter``) in ~100 reports."""
    if progress is None:
        return None
    from stable_baselines3.common.callbacks import BaseCallback

    every = max(1, total // 100)

    class _Report(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.pending = 0

        def _on_step(self) -> bool:
            self.pending += 1
            if self.pending >= every:
                progress(self.pending)
                self.pending = 0
            return True

        def _on_training_end(self) -> None:
            progress(self.pending)
            self.pending = 0

    return _Report()


def stage_progress_bar(total: int, desc: str, unit: str, enabled: bool):
    from sb3_active.progress import progress_bar

    return progress_bar(total, desc, unit, enabled=enabled, file=sys.stderr)
