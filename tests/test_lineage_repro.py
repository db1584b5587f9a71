"""benchmarks/lineage_repro.py at a tiny scale: a bank recorded by the mini-suite driver, its lineage 0 recorded
again (equal bit for bit: same dataset, same code), with a reference commit's code (here: this tree, run in a
subprocess as an older commit would be), and a committed value that differs (found at its iteration)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATASET = "tiny=InvertedPendulum-v5:test/lineage-repro/random-v0:600"
SCALE = ["--algos", "iql", "--pretrain-steps", "20", "--n-iterations", "4", "--train-steps", "20",
         "--eval-steps", "30", "--net-arch", "8,8"]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(600)
def test_lineage_zero_recorded_again_equals_the_bank(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("SB3_ACTIVE_CACHE", str(tmp_path / "cache"))
    driver = _load("mini_suite")
    results = tmp_path / "results"
    driver.main(["--datasets", DATASET, *SCALE, "--workers", "0", "--stages", "banks", "--work", str(tmp_path / "w"),
                 "--results", str(results)])
    repro = _load("lineage_repro")
    argv = ["--dataset", DATASET, *SCALE, "--work", str(tmp_path / "repro"), "--results", str(results)]
    out = repro.main(argv)
    bank = json.loads((results / "mini_suite_bank_tiny_seed0.json").read_text())
    assert out["lineage"] == bank["names"][0] and len(out["values_new"]) == 5
    assert out["comparison"]["equal"] and out["comparison"]["first_difference"] is None
    assert out["fingerprint_verdict"] == "the same dataset"
    md = (results / "lineage_repro_tiny_seed0.md").read_text()
    assert "Values equal bit for bit: yes" in md

    # --reference-code: the lineage recorded again in a subprocess with another tree's package first on the path
    # (this tree stands in for an older commit's worktree)
    monkeypatch.setattr(repro, "reference_worktree", lambda work, rev: (ROOT, "f" * 40))
    out = repro.main([*argv, "--reference-code", "HEAD"])
    ref = out["reference"]
    assert ref["comparison"]["equal"] and ref["vs_committed"]["equal"] and ref["values"] == out["values_new"]
    log = next((tmp_path / "repro" / "logs").glob("*_code_ffffffffffff.log")).read_text()
    assert f"sb3_active from {ROOT / 'sb3_active' / '__init__.py'}" in log
    assert "give equal values bit for bit: yes" in (results / "lineage_repro_tiny_seed0.md").read_text()

    # a committed value one ulp away is found, at its iteration (the recordings are kept: nothing runs again)
    bank["values"][0][3] = float(np.nextafter(bank["values"][0][3], np.inf))
    (results / "mini_suite_bank_tiny_seed0.json").write_text(json.dumps(bank))
    out = repro.main(argv)
    assert not out["comparison"]["equal"] and out["comparison"]["first_difference"] == 3
    assert out["comparison"]["n_different"] == 1 and out["wall_seconds"] < 5


def test_a_bank_of_another_scale_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _load("mini_suite")
    repro = _load("lineage_repro")
    results = tmp_path / "results"
    results.mkdir()
    bank = {"names": ["iql"], "seeds": [0], "configs": [{"algo": "iql"}], "values": [[0.0] * 5],
            "train_steps": 999, "eval_steps": 30}
    (results / "mini_suite_bank_tiny_seed0.json").write_text(json.dumps(bank))
    with pytest.raises(SystemExit, match="pass --train-steps 999"):
        repro.main(["--dataset", DATASET, *SCALE, "--work", str(tmp_path / "repro"), "--results", str(results)])
    with pytest.raises(SystemExit, match="must name a committed bank"):
        repro.main(["--dataset", "reacher-medium", "--results", str(results)])
