"""benchmarks/step_speed.py at a tiny scale: every code version timed in its own process with its package first on
the path (this tree stands in for the reference commit's worktree), the results written with their ratios."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(600)
def test_both_code_versions_are_timed_and_compared(tmp_path, monkeypatch):
    versions = _load("_code_versions")
    monkeypatch.setattr(versions, "reference_worktree", lambda work, rev: (ROOT, "e" * 40))
    speed = _load("step_speed")
    out = speed.main(["--algos", "td3bc", "--iterations", "1", "--train-steps", "20", "--eval-steps", "20",
                      "--pretrain-steps", "2", "--dataset-size", "400", "--repeats", "1", "--out",
                      str(tmp_path / "step_speed"), "--notes", "a test"])
    assert list(out["rows"]) == ["sac", "td3bc"]  # the yardstick is always timed
    for row in out["rows"].values():
        assert row["ms"] > 0 and row["reference_ms"] > 0
        assert row["vs_reference"] == pytest.approx(row["ms"] / row["reference_ms"])
    assert out["rows"]["sac"]["vs_sac"] == 1.0 and out["reference_commit"] == "e" * 40
    saved = json.loads((tmp_path / "step_speed.json").read_text())
    assert saved["rows"] == out["rows"] and saved["command"].startswith("OMP_NUM_THREADS=1 python benchmarks/")
    md = (tmp_path / "step_speed.md").read_text()
    assert "| td3bc |" in md and "≤ 0.85×" in md and "a test" in md


def test_a_worker_that_imports_another_package_is_refused(tmp_path, monkeypatch):
    speed = _load("step_speed")
    with pytest.raises(SystemExit, match="imported"):  # tmp_path has no sb3_active: the venv's would be imported
        speed.run_worker(tmp_path, ["--algos", "sac", "--iterations", "1", "--train-steps", "5", "--eval-steps",
                                    "5", "--pretrain-steps", "1", "--dataset-size", "100"])
