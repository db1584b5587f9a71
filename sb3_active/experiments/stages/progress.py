"""What the stages tell the user: one-line messages on stderr, and one progress bar over parallel jobs
(the jobs report their steps through an SB3 callback)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from sb3_active.experiments.parallel import Job, run_jobs


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _progress_callback(progress: Callable[[int], None] | None, total: int) -> Any:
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


def _progress(total: int, desc: str, unit: str, enabled: bool):
    from sb3_active.progress import progress_bar

    return progress_bar(total, desc, unit, enabled=enabled, file=sys.stderr)


def _run_jobs_with_bar(
    jobs: list[Job],
    *,
    total: int,
    desc: str,
    progress_bar: bool,
    backend: str,
    workers: int | None,
    address: str | None,
    on_result: Callable[[int, dict[str, Any]], str],
) -> None:
    """Run ``jobs`` (``run_jobs``) under one progress bar of ``total`` steps.

    ``on_result(j, result)`` stores job ``j``'s result and returns the name the bar shows as the last one done.
    """
    bar = _progress(total, desc, "step", progress_bar)
    n_done = 0

    def finished(j: int, result: dict[str, Any]) -> None:
        nonlocal n_done
        name = on_result(j, result)
        n_done += 1
        bar.set_postfix_str(f"{n_done}/{len(jobs)} done, last {name} {result['seconds']:.0f}s")

    try:
        run_jobs(
            jobs,
            backend=backend,
            workers=workers,
            address=address,
            on_result=finished,
            on_progress=(lambda _j, n: bar.update(n)) if progress_bar else None,
        )
    finally:
        bar.close()
