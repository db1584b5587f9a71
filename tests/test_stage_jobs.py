"""The stages' one job loop (``experiments.stages.jobs.run_stage_jobs``), which pretraining and the curve bank
share: finished items are skipped, each result is committed as it arrives, a resume redoes nothing finished."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sb3_active.experiments.parallel import Job, JobError
from sb3_active.experiments.stages.jobs import run_stage_jobs


def square(x: int, run_dir: str, fail: bool = False) -> dict:
    """A job: sees which items the driver had committed when it started (jobs run one by one in process)."""
    if fail:
        raise ValueError(f"item {x} broke")
    return {"x": x, "value": x * x, "seconds": 0.0, "committed": sorted(p.stem for p in Path(run_dir).iterdir())}


def _stage(run_dir: Path, n_items: int, fail_on: int | None = None):
    """One stage over ``n_items`` whose commit point is ``<run_dir>/<i>.json``; returns its results and a log."""
    log: dict[str, list] = {"made": [], "announced": []}

    def finished(i: int):
        path = run_dir / f"{i}.json"
        return {**json.loads(path.read_text()), "skipped": True} if path.is_file() else None

    def make_job(i: int):
        log["made"].append(i)
        return Job(name=f"square {i}", function=square,
                   kwargs={"x": i, "run_dir": str(run_dir), "fail": i == fail_on}), 10

    def commit(i: int, result: dict):
        (run_dir / f"{i}.json").write_text(json.dumps(result))
        return {**result, "skipped": False}, f"item {i}"

    results = run_stage_jobs(
        n_items, finished=finished, make_job=make_job, commit=commit, announce=log["announced"].append,
        desc=lambda n_jobs: f"{n_jobs} squares", progress_bar=False, backend="local", workers=0, address=None,
    )
    return results, log


def test_finished_items_are_skipped_and_each_result_is_committed_as_it_arrives(tmp_path: Path):
    (tmp_path / "1.json").write_text(json.dumps({"x": 1, "value": 1, "seconds": 0.0, "committed": []}))
    results, log = _stage(tmp_path, 4)
    assert log == {"made": [0, 2, 3], "announced": [3]}
    assert [r["value"] for r in results] == [0, 1, 4, 9]  # item order
    assert [r["skipped"] for r in results] == [False, True, False, False]
    assert results[2]["committed"] == ["0", "1"] and results[3]["committed"] == ["0", "1", "2"]
    again, log = _stage(tmp_path, 4)
    assert log == {"made": [], "announced": [0]} and all(r["skipped"] for r in again)


def test_a_failed_job_keeps_the_results_committed_before_it_and_the_resume_redoes_none(tmp_path: Path):
    with pytest.raises(JobError, match=r"job 'square 2' failed: ValueError: item 2 broke"):
        _stage(tmp_path, 4, fail_on=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.json", "1.json"]
    results, log = _stage(tmp_path, 4)
    assert log["made"] == [2, 3]
    assert [r["value"] for r in results] == [0, 1, 4, 9]
