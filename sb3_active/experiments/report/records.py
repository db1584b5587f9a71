"""A run directory read back as typed records (:class:`RunRecord`, one :class:`IterationRecord` per online
iteration), checked against the schema the online stage writes (``online/state.json``)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.errors import ExperimentError
from sb3_active.experiments.layout import RunPaths, read_candidate, read_experiment, read_online_state
from sb3_active.storage import json_schema_problem

__all__ = ["HISTORY_NUMBERS", "IterationRecord", "RunRecord", "history_records", "load_run"]


@dataclass(frozen=True)
class IterationRecord:
    """One online iteration, as the report needs it.

    :param lineage: index of the lineage that ran
    :param transitions: transitions spent by the whole run once this iteration finished
    :param cost: transitions this iteration cost (training + evaluation)
    :param value: the value estimate it produced
    :param chosen_by: why the rule chose it ("init", "score", "round-robin", ...)
    """

    lineage: int
    transitions: int
    cost: int
    value: float
    chosen_by: str = ""


@dataclass
class RunRecord:
    """What a run directory holds, in report form.

    :param best: the online stage's best-policy record (``state.json``'s ``best``: value, lineage,
        name, iteration, file), ``None`` before any iteration
    :param n_iterations: N, the iterations the online stage planned (``None``: not started)
    """

    run_dir: Path
    experiment: dict[str, Any]
    names: list[str]
    candidates: list[dict[str, Any]]
    history: list[IterationRecord] = field(default_factory=list)
    best: dict[str, Any] | None = None
    best_path: str | None = None
    budget: int | None = None
    n_iterations: int | None = None

    @property
    def transitions_per_lineage(self) -> np.ndarray:
        spent = np.zeros(len(self.names), dtype=np.int64)
        for rec in self.history:
            spent[rec.lineage] += rec.cost
        return spent


# ---------------------------------------------------------------------------- reading a run dir
#: the numeric keys of a history record the report reads
HISTORY_NUMBERS = ("lineage", "transitions_spent", "train_transitions", "eval_transitions", "value")


def history_records(
    raw: Sequence[dict[str, Any]], source: str | os.PathLike[str] = "state.json", n_lineages: int | None = None
) -> list[IterationRecord]:
    """The online stage's history records (``state.json``'s ``history``, one per iteration) for the report.

    :param source: the file they come from, for the message of a record that is not numeric where it must be
    :raises ExperimentError: a record without those keys, or with a non-numeric (or out-of-range lineage) value
    """
    out = []
    for n, r in enumerate(raw):
        problem = json_schema_problem(r, numbers=HISTORY_NUMBERS)
        if problem is None and n_lineages is not None and not 0 <= int(r["lineage"]) < n_lineages:
            problem = f"names lineage {r['lineage']!r} of {n_lineages}"
        if problem is not None:
            raise ExperimentError(
                f"'{source}' (the online stage's commit point): history record {n} {problem}. Fix: restore the "
                "file from a backup (it cannot be rebuilt), or delete the online/ folder to run the online stage "
                "again (its budget is then spent again)."
            )
        out.append(
            IterationRecord(
                lineage=int(r["lineage"]),
                transitions=int(r["transitions_spent"]),
                cost=int(r["train_transitions"]) + int(r["eval_transitions"]),
                value=float(r["value"]),
                chosen_by=str(r.get("chosen_by") or ""),
            )
        )
    return out


def load_run(run_dir: str | os.PathLike[str]) -> RunRecord:
    """Read a run directory written by ``sb3-active run`` (no model is loaded).

    :raises ExperimentError: ``run_dir`` is not a run directory
    """
    paths = RunPaths(Path(run_dir))
    experiment = read_experiment(paths.root)
    config = experiment["config"]
    names = [c["name"] for c in config["candidates"]]
    candidates: list[dict[str, Any]] = []
    for c in config["candidates"]:
        info_path = paths.candidate_file(c["name"])
        summary = read_candidate(paths, c["name"])["summary"] if info_path.is_file() else {}
        candidates.append({"name": c["name"], "algo": c["algo"], "grid_point": c.get("grid_point"), **summary})
    state = read_online_state(paths)
    best = None if state is None else state["best"]
    return RunRecord(
        run_dir=paths.root,
        experiment=experiment,
        names=names,
        candidates=candidates,
        history=[] if state is None else history_records(state["history"], paths.online_state, len(names)),
        best=best,
        best_path=None if best is None else str(paths.online / "best" / best["file"]),
        budget=config["budget"],
        n_iterations=None if state is None else int(state["selection"]["n_iterations"]),
    )
