"""The crash journal: ``inflight.json``, the iteration in progress and the transitions it has spent so far.

An iteration opens its journal before it spends anything and closes it (the file removed) once its result is
committed. In between, the ledger's every charge counts into it and the record is rewritten in place every
``journal_every`` transitions: one fixed-width ``pwrite``, so a process killed at any instant leaves either
the old or the new record. On resume, :func:`interrupted_iteration` reads it back (or, when the file was lost,
``state.json``'s copy of its plan) and :func:`lost_transitions` says how many transitions the interrupted
iteration took: exact when the process recorded its count itself, else rounded up to the next journal mark.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_active.callbacks.budget import BudgetLedger
from sb3_active.errors import RunDirError
from sb3_active.storage import atomic_write_bytes

__all__ = ["JOURNAL_WIDTH", "PLAN_KEYS", "Journal", "interrupted_iteration", "lost_transitions", "read_journal"]

JOURNAL_WIDTH = 1024  # bytes of an inflight.json record
#: the keys of the journal that ``state.json`` records as the iteration in progress (its plan, without the count)
PLAN_KEYS = ("base_commit", "lineage", "name", "iteration", "planned")


class Journal:
    """An open ``inflight.json``: :meth:`open` writes it, :meth:`listener` counts the ledger's charges into it.

    :param path: the file, already written once
    :param record: its content (``base_commit``, ``lineage``, ``name``, ``iteration``, ``planned``, ``spent``,
        ``journal_every``; ``exact`` once the count is exact)
    """

    def __init__(self, path: Path, record: dict[str, Any], fd: int) -> None:
        self.path = path
        self.record = record
        self.every = int(record["journal_every"])
        self._fd: int | None = fd
        #: seconds spent rewriting the record (taken out of the iteration's training time)
        self.write_time = 0.0

    @classmethod
    def open(
        cls, path: Path, base_commit: int, lineage: int, name: str, iteration: int, planned: int, every: int
    ) -> Journal:
        """Create the journal file (atomically) and keep it open for cheap in-place progress updates."""
        record = {
            "base_commit": base_commit,
            "lineage": lineage,
            "name": name,
            "iteration": iteration,
            "planned": planned,
            "spent": 0,
            "journal_every": every,
        }
        path = atomic_write_bytes(path, _encode(record))
        return cls(path, record, os.open(path, os.O_WRONLY))

    def plan(self) -> dict[str, Any]:
        """What ``state.json`` records of the iteration in progress (so a lost journal still charges it)."""
        return {k: self.record[k] for k in PLAN_KEYS}

    def listener(self, lineage: int, kind: str, n: int) -> None:
        """A ``BudgetLedger`` listener: count ``n`` transitions, rewriting the record at every journal mark."""
        before = self.record["spent"]
        self.record["spent"] = before + n
        if self.record["spent"] // self.every != before // self.every:
            t0 = time.perf_counter()
            os.pwrite(self._fd, _encode(self.record), 0)
            self.write_time += time.perf_counter() - t0

    def mark_exact(self) -> None:
        """Write the journal's exact count in place (no new space needed), for a resume after this process."""
        if self._fd is None:
            return
        self.record["exact"] = True
        try:
            os.pwrite(self._fd, _encode(self.record), 0)
        except OSError:
            pass

    def close(self, ledger: BudgetLedger, keep_file: bool = False) -> None:
        """Stop counting; ``keep_file``: the iteration was interrupted in this process, its count (exact) stays on
        disk for the resume; else the file is removed (the iteration was committed, or never started)."""
        if self.listener in ledger.listeners:
            ledger.listeners.remove(self.listener)
        if self._fd is not None:
            if keep_file:
                self.record["exact"] = True  # interrupted in-process: the count is exact
                os.pwrite(self._fd, _encode(self.record), 0)
            os.close(self._fd)
            self._fd = None


def _encode(record: Mapping[str, Any]) -> bytes:
    # fixed width, so every update overwrites the whole record with one small pwrite: a process
    # killed at any instant leaves either the old or the new record (the page cache keeps it)
    encoded = json.dumps(record).encode()
    assert len(encoded) < JOURNAL_WIDTH, encoded
    return encoded.ljust(JOURNAL_WIDTH)


def read_journal(path: Path, marker: Mapping[str, Any] | None, commits: int) -> dict[str, Any]:
    """``inflight.json``, or one clear error saying exactly what deleting it does (``marker``: state.json's
    record of the iteration in progress, which then charges its whole planned cost; ``commits``: the run's)."""
    try:
        journal = json.loads(path.read_bytes().decode().strip())
        for key in ("base_commit", "lineage", "name", "iteration", "planned", "spent"):
            journal[key]
        for key in ("base_commit", "lineage", "iteration", "planned", "spent"):
            int(journal[key])
        return journal
    except (OSError, ValueError, KeyError, TypeError) as exc:
        problem = (
            f"'{path}' (the journal of the iteration a crash interrupted) cannot be read ({type(exc).__name__}: "
            f"{str(exc)[:200]}), so the transitions that iteration took are unknown."
        )
    if marker is not None and marker.get("base_commit") == commits:
        fix = (
            f"delete it to resume: state.json records that iteration {marker.get('iteration')} of lineage "
            f"'{marker.get('name')}' started, so its whole planned cost ({marker.get('planned')} transitions, "
            "at most that many were taken) is then charged to the budget as lost. Or restore the file."
        )
    else:  # the iteration was committed (or a run dir written before state.json kept the plan)
        fix = (
            "delete it to resume; state.json holds no iteration in progress, so nothing more is charged "
            "(the iteration it journaled was committed, or the run dir predates that record and its "
            "transitions, at most one iteration's, go uncharged). Or restore the file."
        )
    raise RunDirError(f"{problem} Fix: {fix}") from None


def interrupted_iteration(path: Path, marker: Any, commits: int) -> dict[str, Any] | None:
    """The journal a resume finds: ``inflight.json`` (:func:`read_journal`), else, when ``state.json``'s
    ``marker`` says an iteration started after the last commit, that plan with an unknown count
    (``spent: None``); ``None``: no journal."""
    marker = marker if isinstance(marker, dict) else None
    if path.exists():
        return read_journal(path, marker, commits)
    if marker is not None and marker.get("base_commit") == commits:
        # inflight.json is gone (deleted, lost with a disk) but state.json says an iteration started: its
        # count is unknown, so the whole planned cost is charged (at most that many were taken)
        return {**marker, "spent": None}
    return None


def lost_transitions(journal: Mapping[str, Any], journal_every: int) -> int:
    """The transitions an interrupted iteration took, as its journal tells (at most its planned cost)."""
    if journal["spent"] is None:
        return int(journal["planned"])
    if journal.get("exact"):
        return int(journal["spent"])
    # killed: up to journal_every - 1 transitions after the last journal mark, plus the one in flight
    return min(int(journal["planned"]), int(journal["spent"]) + journal_every)
