"""``sb3-active bank --engine stacked``: the candidates that differ only in their learning rates are recorded by one
job, stacked, and give the sequential engine's values to rounding; every record and the bank say which engine made
them, and a resume that records a lineage alone makes a bank of mixed engines that says so."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
from helpers import tiny_experiment_yaml

from sb3_active.experiments.cli import main
from sb3_active.selection.bank import CurveBank

GRID = tiny_experiment_yaml("test/pendulum/tiny-stacked-v0", pretrain_steps=20, budget=1200, seeds="[0]").replace(
    "    - algo: [td3bc, iql]\n",
    "    - algo: [td3bc, iql]\n      grid:\n        learning_rate: [default, x0.5]\n",
)


def bank_args(config: Path, run_dir: str, *extra: str) -> list[str]:
    return ["bank", str(config), "--run-dir", run_dir, "--workers", "0", "--no-progress", "--pipeline", "--n-iterations", "2", *extra]


def test_a_stacked_bank_records_the_sequential_values_and_says_its_engine(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "grid.yml"
    config.write_text(textwrap.dedent(GRID))
    assert main(bank_args(config, "seq")) == 0
    sequential = CurveBank.load(tmp_path / "seq" / "tiny" / "seed_0" / "bank" / "bank.json")
    assert len(sequential.names) == 4 and sequential.metadata["engine"] == "sequential"
    capsys.readouterr()

    assert main(bank_args(config, "stk", "--engine", "stacked")) == 0
    err = capsys.readouterr().err
    assert "Recording 4 of 4 lineages" in err and "engine 'stacked' (2 jobs)" in err
    bank_dir = tmp_path / "stk" / "tiny" / "seed_0" / "bank"
    stacked = CurveBank.load(bank_dir / "bank.json")
    assert stacked.names == sequential.names and stacked.metadata["engine"] == "stacked"
    assert np.isfinite(stacked.values).all()
    np.testing.assert_allclose(stacked.values, sequential.values, rtol=1e-5)
    records = [json.loads((bank_dir / f"lineage_{i:03d}.json").read_text()) for i in range(4)]
    assert all(r["engine"] == "stacked" for r in records)
    by_algo = {r["name"]: r["stack"] for r in records}
    assert all(len(stack) == 2 and name in stack for name, stack in by_algo.items())
    assert {n.split("-")[0] for n in by_algo[records[0]["name"]]} == {records[0]["name"].split("-")[0]}

    # a resume that finds one lineage missing records it alone: the bank then mixes engines, and says so
    (bank_dir / "lineage_001.json").unlink()
    (bank_dir / "bank.json").unlink()
    assert main(bank_args(config, "stk", "--engine", "stacked")) == 0
    assert "Recording 1 of 4 lineages" in capsys.readouterr().err
    mixed = CurveBank.load(bank_dir / "bank.json")
    assert mixed.metadata["engine"] == "mixed"
    assert mixed.metadata["lineage_engines"] == ["stacked", "sequential", "stacked", "stacked"]
    np.testing.assert_array_equal(mixed.values[1], sequential.values[1])  # alone: the sequential engine, exactly


def test_a_group_whose_models_cannot_share_a_stack_is_recorded_alone(tmp_path: Path, monkeypatch, capsys):
    """Grouped by their configs, checked on the loaded models: lineages that train per episode have no lockstep, so
    the job records them one after the other, exactly as the sequential engine does."""
    monkeypatch.chdir(tmp_path)
    text = GRID.replace("algo: [td3bc, iql]", "algo: iql").replace(
        "        learning_starts: 0\n", "        learning_starts: 0\n        train_freq: [1, episode]\n")
    assert "train_freq: [1, episode]" in text
    config = tmp_path / "episodes.yml"
    config.write_text(textwrap.dedent(text))
    assert main(bank_args(config, "seq")) == 0
    assert main(bank_args(config, "stk", "--engine", "stacked")) == 0
    err = capsys.readouterr().err
    assert "engine 'stacked' (1 jobs)" in err and "cannot share a stack" in err and "per episode" in err
    bank_dir = tmp_path / "stk" / "tiny" / "seed_0" / "bank"
    stacked = CurveBank.load(bank_dir / "bank.json")
    assert stacked.metadata["engine"] == "sequential"
    assert all("engine" not in json.loads((bank_dir / f"lineage_{i:03d}.json").read_text()) for i in range(2))
    sequential = CurveBank.load(tmp_path / "seq" / "tiny" / "seed_0" / "bank" / "bank.json")
    np.testing.assert_array_equal(stacked.values, sequential.values)
