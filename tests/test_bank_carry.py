"""A curve bank carried across run dirs (another machine's lineages): a recorded lineage needs no pretraining, each
record keeps its dataset's SHA-256, and a record made on another dataset is recorded again unless
--allow-other-datasets keeps it (the bank then says it mixes datasets)."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import stop_fine_tuning_at, tiny_experiment_yaml

from sb3_active.experiments.cli import main
from sb3_active.selection.bank import CurveBank

TINY = tiny_experiment_yaml("test/pendulum/tiny-carry-v0", pretrain_steps=20, budget=900, seeds="[0]")


def bank_args(config: Path, run_dir: str, *extra: str) -> list[str]:
    return ["bank", str(config), "--run-dir", run_dir, "--workers", "0", "--no-progress", *extra]


@pytest.fixture
def recorded(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """A config and the bank dir of its first recording, in run dir ``a``."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "tiny.yml"
    config.write_text(textwrap.dedent(TINY))
    assert main(bank_args(config, "a")) == 0
    return config, tmp_path / "a" / "tiny" / "seed_0" / "bank"


def carry(bank_dir: Path, run_dir: Path, indices: list[int], sha: str | None = None) -> Path:
    """Copy lineage records of ``bank_dir`` into run dir ``run_dir`` (optionally stamped with another dataset)."""
    target = run_dir / "tiny" / "seed_0" / "bank"
    target.mkdir(parents=True)
    for i in indices:
        rec = json.loads((bank_dir / f"lineage_{i:03d}.json").read_text())
        if sha is not None:
            rec["dataset_sha256"] = sha
        (target / f"lineage_{i:03d}.json").write_text(json.dumps(rec))
    return target


def test_a_carried_lineage_is_kept_and_its_candidate_not_pretrained(recorded, capsys):
    config, bank_a = recorded
    first = CurveBank.load(bank_a / "bank.json")
    sha = first.metadata["dataset_sha256"]
    assert len(sha) == 64 and "mixed_datasets" not in first.metadata
    # no absolute path of this machine in a run dir: the config as seen from the file that names it
    assert first.metadata["config_file"] == "../../../../tiny.yml"
    assert json.loads((bank_a.parent / "experiment.json").read_text())["config_file"] == "../../../tiny.yml"
    assert all(json.loads((bank_a / f"lineage_{i:03d}.json").read_text())["dataset_sha256"] == sha for i in (0, 1))
    capsys.readouterr()

    target = carry(bank_a, config.parent / "b", [0])
    assert main(bank_args(config, "b")) == 0
    err = capsys.readouterr().err
    assert "Pretraining 1 of 2 candidates (1 not needed: their curve-bank lineages are recorded)" in err
    assert "Recording 1 of 2 lineages" in err
    seed_dir = target.parent
    assert not (seed_dir / "candidates" / "td3bc" / "model.zip").exists()  # lineage 0's candidate: not pretrained
    assert (seed_dir / "candidates" / "iql" / "model.zip").is_file()
    second = CurveBank.load(target / "bank.json")
    # same dataset, same code, same machine: the lineage recorded here equals the first run's, bit for bit
    np.testing.assert_array_equal(second.values, first.values)
    assert second.metadata["dataset_sha256"] == sha and "mixed_datasets" not in second.metadata


def test_a_lineage_of_another_dataset_is_recorded_again_unless_allowed(recorded, capsys):
    config, bank_a = recorded
    first = CurveBank.load(bank_a / "bank.json")
    other = "0" * 64
    target = carry(bank_a, config.parent / "c", [0], sha=other)
    capsys.readouterr()
    assert main(bank_args(config, "c")) == 0
    err = capsys.readouterr().err
    assert err.count("was recorded on another dataset (SHA-256 000000000000") == 1 and "Recording 2 of 2 lineages" in err
    assert json.loads((target / "lineage_000.json").read_text())["dataset_sha256"] == first.metadata["dataset_sha256"]

    shutil.rmtree(config.parent / "d", ignore_errors=True)
    target = carry(bank_a, config.parent / "d", [0], sha=other)
    assert main(bank_args(config, "d", "--allow-other-datasets")) == 0
    assert "Recording 1 of 2 lineages" in capsys.readouterr().err
    mixed = CurveBank.load(target / "bank.json")
    assert mixed.metadata["mixed_datasets"] is True
    assert mixed.metadata["lineage_dataset_sha256"] == [other, first.metadata["dataset_sha256"]]
    np.testing.assert_array_equal(mixed.values, first.values)


def test_bank_trains_its_behaviour_policy_into_the_run_dir(tmp_path: Path, monkeypatch):
    """As `run`: RUN_DIR/NAME/behavior_policy.zip (what a carried bank takes along to rebuild its dataset)."""
    monkeypatch.chdir(tmp_path)
    yaml_text = textwrap.dedent(tiny_experiment_yaml("test/pendulum/tiny-carry-trained-v0", pretrain_steps=10,
                                                     budget=600, seeds="[0]"))
    trained = ("collect: {policy: train, n_steps: 150, seed: 0, train: {algo: sac, steps: 120, "
               "hyperparams: {learning_starts: 100, policy_kwargs: 'dict(net_arch=[8])'}}}")
    yaml_text = yaml_text.replace("collect: {policy: random, n_steps: 400, seed: 0}", trained)
    assert trained in yaml_text
    config = tmp_path / "trained.yml"
    config.write_text(yaml_text)
    assert main(bank_args(config, "r")) == 0
    assert (tmp_path / "r" / "tiny" / "behavior_policy.zip").is_file()
    assert not (tmp_path / "runs").exists()


def test_pipelined_bank_equals_the_two_stage_bank_and_resumes_per_lineage(recorded, capsys):
    """--pipeline: each job pretrains its candidate, then records its lineage; the same numbers as pretraining every
    candidate first, and a run stopped midway redoes only the lineages it had not finished."""
    config, bank_a = recorded
    first = CurveBank.load(bank_a / "bank.json")
    capsys.readouterr()
    assert main(bank_args(config, "p", "--pipeline")) == 0
    err = capsys.readouterr().err
    assert "Pretraining" not in err and "Recording 2 of 2 lineages" in err and "pretrains its candidate first" in err
    seed_dir = config.parent / "p" / "tiny" / "seed_0"
    piped = CurveBank.load(seed_dir / "bank" / "bank.json")
    np.testing.assert_array_equal(piped.values, first.values)
    for name in ("td3bc", "iql"):  # committed as the pretraining stage commits them
        info = json.loads((seed_dir / "candidates" / name / "candidate.json").read_text())
        assert info["summary"]["model_path"] == f"candidates/{name}/model.zip" and info["spec"]["name"] == name
    # stopped after lineage 0: lineage 1's record and pretraining gone; the resume redoes that one job only
    (seed_dir / "bank" / "lineage_001.json").unlink()
    (seed_dir / "bank" / "bank.json").unlink()
    shutil.rmtree(seed_dir / "candidates" / "iql")
    stamp = (seed_dir / "candidates" / "td3bc" / "model.zip").stat().st_mtime_ns
    assert main(bank_args(config, "p", "--pipeline")) == 0
    assert "Recording 1 of 2 lineages" in capsys.readouterr().err
    assert (seed_dir / "candidates" / "td3bc" / "model.zip").stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(CurveBank.load(seed_dir / "bank" / "bank.json").values, first.values)


def test_a_bank_recorded_in_parts_is_written_once_every_lineage_is(recorded, capsys):
    """--lineages: a part of the bank (another machine's share, or a session's shorter jobs) is recorded and kept;
    bank.json waits for the rest, and equals the bank recorded in one go; an index that does not exist is refused
    before anything runs."""
    config, bank_a = recorded
    first = CurveBank.load(bank_a / "bank.json")
    capsys.readouterr()
    assert main(bank_args(config, "parts", "--pipeline", "--lineages", "7")) == 2
    assert "--lineages 7: no such lineage" in capsys.readouterr().err
    assert not (config.parent / "parts").exists()
    assert main(bank_args(config, "parts", "--pipeline", "--lineages", "1")) == 0
    out = capsys.readouterr()
    assert "Recording 1 of 2 lineages" in out.err and "not complete yet" in out.out
    seed_dir = config.parent / "parts" / "tiny" / "seed_0"
    assert (seed_dir / "bank" / "lineage_001.json").is_file() and not (seed_dir / "bank" / "lineage_000.json").exists()
    assert not (seed_dir / "bank" / "bank.json").exists()
    assert not (seed_dir / "candidates" / "td3bc").exists()  # lineage 0 was not asked for: not pretrained
    assert main(bank_args(config, "parts", "--pipeline")) == 0
    assert "Recording 1 of 2 lineages" in capsys.readouterr().err
    np.testing.assert_array_equal(CurveBank.load(seed_dir / "bank" / "bank.json").values, first.values)


class Stop(Exception):
    """A kill, as far as the job can tell."""


def test_a_lineage_stopped_midway_resumes_at_its_last_finished_iteration(recorded, monkeypatch, capsys):
    """A --pipeline job killed inside lineage 1's third iteration leaves a checkpoint of its second, and its finished
    pretraining's checkpoint (uncommitted: no candidate.json); the next run takes the pretrained model from there
    (no gradient step: the same weights), resumes the lineage at its checkpoint (the record says so), removes both,
    and the bank equals the one recorded in one go."""
    config, bank_a = recorded
    first = CurveBank.load(bank_a / "bank.json")
    (bank_a / "lineage_001.json").unlink()
    (bank_a / "bank.json").unlink()
    shutil.rmtree(bank_a.parent / "candidates" / "iql")
    resume = stop_fine_tuning_at(monkeypatch, 2, Stop)
    assert main(bank_args(config, "a", "--pipeline")) != 0  # the job's failure, reported
    assert "job 'pretrain + record iql' failed" in capsys.readouterr().err
    partial = bank_a / "lineage_001.partial"
    progress = json.loads((partial / "progress.json").read_text())
    assert progress["iteration"] == 2
    assert not (bank_a / "lineage_001.json").exists()
    pretrained = bank_a.parent / "candidates" / "iql"
    assert json.loads((pretrained / "pretrain.partial" / "progress.json").read_text())["steps"] == 20
    assert not (pretrained / "candidate.json").exists()

    resume()
    assert main(bank_args(config, "a", "--pipeline")) == 0
    record = json.loads((bank_a / "lineage_001.json").read_text())
    assert record["resumed_at_iteration"] == 2 and not partial.exists()
    summary = json.loads((pretrained / "candidate.json").read_text())["summary"]
    assert summary["resumed_at_step"] == 20 and not (pretrained / "pretrain.partial").exists()
    assert record["seconds"] > progress["seconds"] > 0  # the stopped job's finished iterations counted
    assert "resumed_at_iteration" not in json.loads((bank_a / "lineage_000.json").read_text())
    np.testing.assert_array_equal(CurveBank.load(bank_a / "bank.json").values, first.values)
