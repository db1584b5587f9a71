"""The stages' one job loop: skip what a run dir holds finished, run the rest in parallel jobs (local
processes or Ray, ``experiments.parallel``) under one progress bar, and commit each result as it arrives.

Pretraining (one job per candidate) and the curve bank (one job per lineage) both run through
:func:`run_stage_jobs`: a run killed midway keeps every result committed before the kill, and its resume
redoes none of them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sb3_active.experiments.parallel import Job, run_jobs
from sb3_active.experiments.stages.progress import stage_progress_bar

__all__ = ["run_stage_jobs"]


def run_stage_jobs(
    n_items: int,
    *,
    finished: Callable[[int], Any],
    make_job: Callable[[int], tuple[Job, int]],
    commit: Callable[[int, dict[str, Any]], tuple[Any, str]],
    announce: Callable[[int], None],
    desc: Callable[[int], str],
    progress_bar: bool,
    backend: str,
    workers: int | None,
    address: str | None,
    group: Callable[[list[int]], list[list[int]]] | None = None,
    make_group_job: Callable[[list[int]], tuple[Job, int]] | None = None,
) -> list[Any]:
    """Items ``0 .. n_items - 1`` of a stage: the finished ones read back, the others run as jobs and committed.

    :param finished: item ``i``'s committed result, or ``None`` when it needs a job (asked in item order,
        before any job runs: it may refuse the run dir by raising)
    :param make_job: item ``i``'s job and its number of steps (the progress bar's share)
    :param commit: ``commit(i, result)`` takes item ``i``'s job result as it arrives, writes it into the run dir
        where the job did not (pretraining's ``candidate.json``; a bank lineage's job writes its own record),
        and returns ``(the item's result, the name the bar shows as the last one done)``
    :param announce: told how many jobs will run (``0`` included), before they run
    :param desc: the progress bar's description, for that number of jobs
    :param group: split the unfinished items into groups, each run by one job (``make_group_job(items)``, whose
        result is ``{"items": [each item's result, in the group's order], "seconds": ...}``); a group of one
        item runs as ``make_job(item)``
    :return: every item's result, in item order
    """
    results: list[Any] = [None] * n_items
    jobs: list[Job] = []
    items_of_job: list[list[int]] = []
    total = 0
    pending = []
    for i in range(n_items):
        done = finished(i)
        if done is not None:
            results[i] = done
            continue
        pending.append(i)
    for items in [[i] for i in pending] if group is None else group(pending):
        if len(items) == 1:
            job, steps = make_job(items[0])
        else:
            assert make_group_job is not None
            job, steps = make_group_job(items)
        jobs.append(job)
        items_of_job.append(items)
        total += steps
    announce(len(jobs))
    if jobs:

        def on_result(j: int, result: dict[str, Any]) -> str:
            items = items_of_job[j]
            if len(items) == 1:
                results[items[0]], name = commit(items[0], result)
                return name
            names = []
            for i, item_result in zip(items, result["items"], strict=True):
                results[i], name = commit(i, item_result)
                names.append(name)
            return " + ".join(names)

        _run_jobs_with_bar(
            jobs,
            total=total,
            desc=desc(len(jobs)),
            progress_bar=progress_bar,
            backend=backend,
            workers=workers,
            address=address,
            on_result=on_result,
        )
    return results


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
    bar = stage_progress_bar(total, desc, "step", progress_bar)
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
