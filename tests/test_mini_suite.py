"""The real-task study driver (benchmarks/mini_suite.py) end to end at a tiny scale: a dataset made on
the spot, a curve bank, the live run checked against the replay, tables and plots; then a resume
that redoes nothing."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import stop_fine_tuning_at

ROOT = Path(__file__).resolve().parents[1]


def _driver():
    spec = importlib.util.spec_from_file_location("mini_suite", ROOT / "benchmarks" / "mini_suite.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mini_suite"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


ARGS = [
    "--datasets", "tiny=InvertedPendulum-v5:test/mini-suite/random-v0:600",
    "--algos", "iql",  # IQL x {default, half} batch size x {default, half} learning rate: K = 4
    "--pretrain-steps", "20", "--n-iterations", "5", "--train-steps", "20", "--eval-steps", "30",
    "--net-arch", "8,8", "--subsets", "4", "--subset-size", "2", "--replay-seeds", "2", "--workers", "0",
    "--live-rules", "active", "active_commit",  # active: the study's run dirs; active_commit: a copy of its candidates
]


@pytest.mark.timeout(600)
def test_driver_end_to_end_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("SB3_ACTIVE_CACHE", str(tmp_path / "cache"))
    driver = _driver()
    work, results = tmp_path / "work", tmp_path / "results"
    argv = [*ARGS, "--work", str(work), "--results", str(results)]
    summary = driver.main(argv)

    bank_file = results / "mini_suite_bank_tiny_seed0.json"
    bank = json.loads(bank_file.read_text())
    assert np.asarray(bank["values"]).shape == (4, 6)  # K = 4 lineages, N + 1 = 6 values
    ds = summary["datasets"]["tiny"]["banks"][0]
    live = ds["live"]
    assert live["finished"] and live["choices_equal"] and live["values_equal"], live
    assert live["returned_live"] == live["returned_replay"]
    assert live["value_live"] == pytest.approx(live["value_replay"], abs=1e-9)
    other = ds["live_rules"]["active_commit"]
    assert other["rule"] == "active_commit" and other["finished"] and other["choices_equal"] and other["values_equal"]
    assert other["returned_live"] == other["returned_replay"]
    assert (work / "runs_live_active_commit" / "tiny" / "seed_0" / "online" / "state.json").is_file()
    assert sum(ds["budget_per_lineage_active"]) == 5 and sum(ds["budget_per_lineage_fta"]) == 5
    for table in ("full", "full16", "budget75", "window"):
        assert set(summary[table]["overall"]) >= ({"active w=3", "active w=7"} if table == "window"
                                                   else {"active", "fta", "fts", "best", "random"})
    # the Table 1 analogue: 4 random 2-candidate subsets; best never beats the oracle
    assert summary["full"]["per_dataset"]["tiny"]["active"]["n"] == 4
    assert summary["full16"]["per_dataset"]["tiny"]["best"]["mean"] <= 100.0 + 1e-9
    md = (results / "mini_suite.md").read_text()
    assert "Table 1 analogue" in md and "75 % budget" in md and "Window ablation" in md and "Live run" in md
    assert "| tiny | 0 | `active_commit` | True |" in md
    assert "The paper's way" in md and summary["paper_way"]["tiny"]["rules"]["active"]["paper"] is None
    assert (results / "mini_suite_scores.png").stat().st_size > 0
    assert (results / "mini_suite_curves_tiny_seed0.png").stat().st_size > 0
    compute = json.loads((work / "logs" / "tiny_bank_seed0.compute.json").read_text())
    assert compute["runs"] == 1 and compute["cpu_seconds"] > 0

    # a report of chosen banks (the rule decision's test banks: one seed per dataset, not every seed of each) goes
    # to its own files and leaves the study's untouched; a bank outside --datasets is refused before anything runs
    edited = json.loads(bank_file.read_text())
    edited["values"] = (np.asarray(edited["values"]) + 1.0).tolist()  # another bank of the same dataset: seed 1
    (results / "mini_suite_bank_tiny_seed1.json").write_text(json.dumps(edited))
    study_md = md
    other = driver.main([*argv, "--stages", "analysis", "--bank-seeds", "0", "--analysis-banks", "tiny:1",
                         "--report", "mini_suite_test"])
    assert [b["seed"] for b in other["datasets"]["tiny"]["banks"]] == [1]
    assert other["plots"] == ["mini_suite_test_curves_tiny_seed1.png", "mini_suite_test_scores.png"]
    assert "mini_suite_bank_tiny_seed1.json" in (results / "mini_suite_test.md").read_text()
    assert json.loads((results / "mini_suite_test.json").read_text())["datasets"]["tiny"]["banks"][0]["seed"] == 1
    assert (results / "mini_suite.md").read_text() == study_md
    with pytest.raises(SystemExit):
        driver.parse_args([*argv, "--analysis-banks", "walker:0"])
    (results / "mini_suite_bank_tiny_seed1.json").unlink()

    # resume: the bank exists, so nothing is recorded again; the live run is finished
    before = bank_file.read_bytes()
    summary2 = driver.main(argv)
    assert bank_file.read_bytes() == before
    assert json.loads((work / "logs" / "tiny_bank_seed0.compute.json").read_text())["runs"] == 1
    assert summary2["full"]["per_dataset"]["tiny"] == summary["full"]["per_dataset"]["tiny"]

    # the work dir and the dataset gone (a machine with the committed results only): the analysis still has the
    # dataset's return, the job times and the live run, from the facts file kept beside the bank, and re-checks
    # the live run against the replay
    facts = json.loads((results / "mini_suite_facts_tiny_seed0.json").read_text())
    assert len(facts["live_history"]) == 5 and facts["dataset_return"] == ds["dataset_return"] is not None
    assert facts["job_seconds"]["recording_jobs"] == 4
    assert facts["packages"]["stable_baselines3"] and facts["packages"]["torch"]  # what recorded the bank
    assert facts["dataset_fingerprint"]["sha256"]  # the bank's dataset, from its run dir
    shutil.rmtree(work)
    # a dataset of the same id that is not the bank's (rebuilt on another machine): its return is not taken
    facts_file = results / "mini_suite_facts_tiny_seed0.json"
    planted = dict(facts, dataset_return=123.0, dataset_fingerprint=dict(facts["dataset_fingerprint"], sha256="0" * 64))
    facts_file.write_text(json.dumps(planted))
    driver.main([*argv, "--stages", "analysis"])
    assert json.loads(facts_file.read_text())["dataset_return"] == 123.0
    facts_file.write_text(json.dumps(facts))
    shutil.rmtree(tmp_path / "minari")
    summary3 = driver.main([*argv, "--stages", "analysis"])
    ds3 = summary3["datasets"]["tiny"]["banks"][0]
    assert len(facts["live_history_active_commit"]) == 5
    for key in ("dataset_return", "job_seconds", "compute", "live", "live_rules", "pretrained_normalized_by_dataset",
                "packages"):
        assert ds3[key] == ds[key], key
    assert json.loads((results / "mini_suite_facts_tiny_seed0.json").read_text()) == facts  # nothing dropped
    # facts belong to one bank: a bank file recorded again (here: edited) does not inherit them
    edited = json.loads(bank_file.read_text())
    edited["values"][0][1] += 1.0
    bank_file.write_text(json.dumps(edited))
    summary4 = driver.main([*argv, "--stages", "analysis"])
    ds4 = summary4["datasets"]["tiny"]["banks"][0]
    assert ds4["live"] is None and ds4["job_seconds"] is None and ds4["dataset_return"] is None


def test_other_scale_in_same_work_dir_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    driver = _driver()
    work = tmp_path / "work"
    (work / "configs").mkdir(parents=True)
    (work / "configs" / "tiny.yml").write_text("tiny: {}\n")
    with pytest.raises(SystemExit, match="belong to another scale"):
        driver.main([*ARGS, "--work", str(work), "--results", str(tmp_path / "r")])


def test_suite_configs_follow_the_zoo_grid():
    driver = _driver()
    args = driver.parse_args(["--behavior-dir", "/nonexistent"])
    spec = driver.DatasetSpec.parse("reacher-medium")
    cfg = driver.study_config(spec, args)["reacher-medium"]
    assert cfg["eval_steps"] == 50 and cfg["train_steps"] == 200  # one episode; the paper's 4 : 1
    assert cfg["budget"] == 50 * 250 and cfg["pretrain_steps"] == 20_000
    assert cfg["dataset"] == {"id": "sb3active/reacher/medium-v0",
                              "collect": {"n_steps": 100_000, "seed": 0, "policy": "train",
                                          "train": {"algo": "sac", "steps": 90_000}}}
    algos = [e["algo"] for e in cfg["candidates"]]
    assert algos == [["awac", "iql"], "calql", "rebrac"]
    assert all(e["hyperparams"]["policy_kwargs"] == "dict(net_arch=[64, 64])" for e in cfg["candidates"])
    paper = driver.study_config(spec, driver.parse_args(["--scale", "paper"]))["reacher-medium"]
    assert (paper["train_steps"], paper["eval_steps"], paper["budget"]) == (4000, 1000, 1_000_000)
    assert all("hyperparams" not in e for e in paper["candidates"])
    with pytest.raises(SystemExit, match="unknown"):
        driver.DatasetSpec.parse("cartpole-medium")


def test_bank_facts_record_every_package_a_bank_runs_on():
    from importlib import metadata

    versions = _driver().package_versions()
    # sb3-active itself, the RL libraries its candidates come from, and the env and dataset stack
    for name in ("sb3_active", "stable_baselines3", "sb3_contrib", "torch", "numpy", "gymnasium",
                 "gymnasium_robotics", "mujoco", "minari", "h5py"):
        assert versions[name] == metadata.version(name), name


def test_table_1_the_papers_way_puts_the_papers_value_beside_ours():
    """Per dataset: ours as mean ± std over bank seeds, the paper's Table 1 value beside it, and whether choosing
    (best) or fine-tuning one policy (fts) carries the score, here and in the paper (issue 20, step 3)."""
    driver = _driver()
    rules = ("random", "best", "fts", "fta", "active")
    seed_scores = {"random": (1.0, 3.0), "best": (40.0, 50.0), "fts": (20.0, 30.0), "fta": (60.0, 62.0),
                   "active": (70.0, 80.0)}
    tables = {"full": {"hopper-medium": {r: [np.full(4, a), np.full(4, b)] for r, (a, b) in seed_scores.items()},
                       "mine": {r: [np.full(4, a)] for r, (a, _b) in seed_scores.items()}}}
    summary = {"full": driver.summarise(tables["full"]), "subset_size": 8}
    paper = driver.paper_way(tables, summary)
    active = paper["hopper-medium"]["rules"]["active"]
    assert active["mean_over_seeds"] == 75.0 and active["std_over_seeds"] == pytest.approx(np.std([70, 80], ddof=1))
    assert active["paper"] == 72.9 and active["n_seeds"] == 2
    carries = paper["hopper-medium"]["carries"]
    assert carries["ours"] == "choosing (best)" and carries["paper"] == "fine-tuning (fts)" and carries["agree"] is False
    assert carries["best_minus_fts"] == 20.0 and carries["paper_best_minus_fts"] == pytest.approx(2.6 - 58.9)
    mine = paper["mine"]
    assert mine["rules"]["active"]["std_over_seeds"] is None and mine["rules"]["active"]["paper"] is None
    assert mine["carries"]["paper"] is None and mine["carries"]["agree"] is None
    md = "\n".join(driver.paper_way_md(paper, 8))
    assert "| hopper-medium | 2 | 2.0 ± 1.4" in md and "| 72.9 |" in md and "| mine | 1 |" in md
    assert set(rules) == set(driver.PAPER_RULES)


def test_an_unknown_live_rule_is_refused_before_anything_runs(capsys):
    driver = _driver()
    with pytest.raises(SystemExit):
        driver.parse_args(["--live-rules", "active", "greedy"])
    assert "--live-rules: unknown rule(s) greedy; valid: active" in capsys.readouterr().err


def _recorded_tiny_bank(tmp_path, monkeypatch, dataset: str):
    """A 4-lineage IQL bank of a tiny InvertedPendulum dataset ``test/mini-suite/<dataset>``, recorded in work dir
    ``w1`` by the driver: ``(driver, its options, results, carry, w1's options, the bank)``."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("SB3_ACTIVE_CACHE", str(tmp_path / "cache"))
    driver = _driver()
    small = ["--datasets", f"tiny=InvertedPendulum-v5:test/mini-suite/{dataset}:600", "--algos", "iql",
             "--pretrain-steps", "20", "--n-iterations", "4", "--train-steps", "20", "--eval-steps", "30", "--net-arch",
             "8,8", "--workers", "0"]
    results, carry = tmp_path / "results", tmp_path / "carry"
    first = [*small, "--work", str(tmp_path / "w1"), "--results", str(results), "--carry", str(carry)]
    driver.main([*first, "--stages", "banks"])
    return driver, small, results, carry, first, json.loads((results / "mini_suite_bank_tiny_seed0.json").read_text())


@pytest.mark.timeout(600)
def test_an_unfinished_bank_is_carried_to_another_work_dir(tmp_path, monkeypatch, capsys):
    """--stages carry saves the lineages recorded so far (stamped with their dataset), a work dir on another machine
    restores them and records only the rest; carried from another dataset, the bank says it mixes datasets and no
    live run is made; once the bank is in the results, its carried state is removed."""
    driver, small, results, carry, first, full = _recorded_tiny_bank(tmp_path, monkeypatch, "carry-v0")
    # make it an unfinished bank: two of its four lineages recorded, nothing in the results yet
    bank_dir = tmp_path / "w1" / "runs" / "tiny" / "seed_0" / "bank"
    for name in ("bank.json", "lineage_002.json", "lineage_003.json"):
        (bank_dir / name).unlink()
    (results / "mini_suite_bank_tiny_seed0.json").unlink()
    for rec in ("lineage_000.json", "lineage_001.json"):  # as recorded by a version whose records had no hash
        data = json.loads((bank_dir / rec).read_text())
        data.pop("dataset_sha256")
        (bank_dir / rec).write_text(json.dumps(data))
    driver.main([*first, "--stages", "carry"])
    kept = carry / "tiny_seed0"
    manifest = json.loads((kept / "carry.json").read_text())
    sha = manifest["dataset_fingerprint"]["sha256"]
    assert manifest["lineages"] == ["lineage_000.json", "lineage_001.json"] and manifest["packages"]["torch"]
    assert len(list(kept.glob("candidates/*/candidate.json"))) == 2
    assert len(list(kept.glob("candidates/*/model.zip"))) == 2  # the recorded candidates' models, for live runs
    assert json.loads((kept / "lineage_001.json").read_text())["dataset_sha256"] == sha

    # another machine: a new work dir, the same dataset (so the bank is one dataset's); two lineages recorded there
    capsys.readouterr()
    second = [*small, "--work", str(tmp_path / "w2"), "--results", str(results), "--carry", str(carry)]
    driver.main([*second, "--stages", "banks"])
    out = capsys.readouterr().out
    assert "2 carried lineage record(s) restored" in out and "--allow-other-datasets" in out
    log = (tmp_path / "w2" / "logs" / "tiny_bank_seed0.log").read_text()
    assert "Recording 2 of 4 lineages" in log and "pretrains its candidate first" in log
    w2_candidates = tmp_path / "w2" / "runs" / "tiny" / "seed_0" / "candidates"
    assert len(list(w2_candidates.glob("*/model.zip"))) == 4  # two carried, two pretrained here
    for model in kept.glob("candidates/*/model.zip"):
        assert (w2_candidates / model.parent.name / "model.zip").read_bytes() == model.read_bytes()
    assert driver.job_seconds(tmp_path / "w2", "tiny", 0)["pretraining_jobs"] == 4  # the carried ones' included
    bank = json.loads((results / "mini_suite_bank_tiny_seed0.json").read_text())
    assert bank["values"] == full["values"] and "mixed_datasets" not in bank["metadata"]
    facts = json.loads((results / "mini_suite_facts_tiny_seed0.json").read_text())
    driver.main([*second, "--stages", "carry"])
    assert not kept.exists()
    pretrained = results / "pretrained" / "tiny_seed0"  # kept for the bank's live runs
    assert sorted(p.parent.name for p in pretrained.glob("*/model.zip")) == sorted(bank["names"])

    # a live run on another machine, from the committed bank and its kept candidates: nothing is pretrained
    # again, the live run equals the replay, and the recording machine's facts stay
    fourth = [*small, "--work", str(tmp_path / "w4"), "--results", str(results), "--carry", str(carry)]
    capsys.readouterr()
    driver.main([*fourth, "--stages", "live"])
    assert "4 kept pretrained candidate(s) restored for its live run" in capsys.readouterr().out
    assert "Pretraining 0 of 4 candidates" in (tmp_path / "w4" / "logs" / "tiny_pretrain_seed0.log").read_text()
    for info in pretrained.glob("*/candidate.json"):  # untouched: the run used them as they were
        assert (tmp_path / "w4" / "runs" / "tiny" / "seed_0" / "candidates" / info.parent.name /
                "candidate.json").read_bytes() == info.read_bytes()
    after = json.loads((results / "mini_suite_facts_tiny_seed0.json").read_text())
    assert after["job_seconds"] == facts["job_seconds"] and after["packages"] == facts["packages"]
    assert after["dataset_fingerprint"] == facts["dataset_fingerprint"] and after.get("live_history")
    summary = driver.main([*fourth, "--stages", "analysis", "--subsets", "2", "--subset-size", "2",
                           "--replay-seeds", "1"])
    check = summary["datasets"]["tiny"]["banks"][0]["live"]
    assert check["finished"] and check["choices_equal"] and check["values_equal"]
    assert check["returned_live"] == check["returned_replay"]
    # no kept candidates (a bank recorded before they were kept): pretrained again first, to the same weights
    fifth = [*small, "--work", str(tmp_path / "w5"), "--results", str(results), "--carry", str(carry),
             "--kept-pretrained", str(tmp_path / "none")]
    driver.main([*fifth, "--stages", "live"])
    assert "Pretraining 4 of 4 candidates" in (tmp_path / "w5" / "logs" / "tiny_pretrain_seed0.log").read_text()
    for model in pretrained.glob("*/model.zip"):
        fresh = tmp_path / "w5" / "runs" / "tiny" / "seed_0" / "candidates" / model.parent.name / "model.zip"
        with zipfile.ZipFile(model) as kept_zip, zipfile.ZipFile(fresh) as fresh_zip:
            assert kept_zip.read("policy.pth") == fresh_zip.read("policy.pth")  # the same weights, bit for bit
    (tmp_path / "w4").rename(tmp_path / "w4.done")  # the analysis reads the live run of w5 now
    summary = driver.main([*fifth, "--stages", "analysis", "--subsets", "2", "--subset-size", "2",
                           "--replay-seeds", "1"])
    check = summary["datasets"]["tiny"]["banks"][0]["live"]
    assert check["finished"] and check["choices_equal"] and check["values_equal"]

    # carried from another dataset: kept, said, and no live run
    (results / "mini_suite_bank_tiny_seed0.json").unlink()
    driver.main([*first, "--stages", "carry"])  # w1 still lacks lineages 2, 3 and its bank
    for rec in kept.glob("lineage_*.json"):
        data = json.loads(rec.read_text())
        rec.write_text(json.dumps({**data, "dataset_sha256": "0" * 64}))
    third = [*small, "--work", str(tmp_path / "w3"), "--results", str(results), "--carry", str(carry)]
    capsys.readouterr()
    driver.main([*third, "--stages", "banks", "live"])
    bank = json.loads((results / "mini_suite_bank_tiny_seed0.json").read_text())
    assert bank["metadata"]["mixed_datasets"] is True
    assert bank["metadata"]["lineage_dataset_sha256"] == ["0" * 64] * 2 + [sha] * 2
    assert "mixes lineages of two datasets" in capsys.readouterr().out
    summary = driver.main([*third, "--stages", "analysis", "--subsets", "2", "--subset-size", "2", "--replay-seeds", "1"])
    assert summary["datasets"]["tiny"]["banks"][0]["metadata"]["mixed_datasets"] is True
    assert ("its lineages come from 2 datasets** (carried across machines; dataset SHA-256 prefix: lineages) "
            f"000000000000: 0, 1, {sha[:12]}: 2, 3.") in (results / "mini_suite.md").read_text()
    assert not (tmp_path / "w3" / "runs" / "tiny" / "seed_0" / "online").exists()


class Stop(Exception):
    """A kill, as far as the job can tell."""


@pytest.mark.timeout(600)
def test_the_jobs_in_flight_are_carried_and_resumed_in_another_work_dir(tmp_path, monkeypatch, capsys):
    """A session ends while a --pipeline job records lineage 2 (its pretraining finished, its third iteration cut)
    and while candidate 3 is pretrained but not recorded: --stages carry keeps their checkpoints (in_flight/), a
    new work dir restores them, pretrains nothing and resumes lineage 2 at its checkpoint, and the bank equals the
    one recorded in one go."""
    from sb3_active.experiments.cli import main as cli

    driver, small, results, carry, first, full = _recorded_tiny_bank(tmp_path, monkeypatch, "flight-v0")
    seed_dir = tmp_path / "w1" / "runs" / "tiny" / "seed_0"
    names = [json.loads((seed_dir / "bank" / f"lineage_{i:03d}.json").read_text())["name"] for i in range(4)]
    for rec in ("bank.json", "lineage_002.json", "lineage_003.json"):
        (seed_dir / "bank" / rec).unlink()
    (results / "mini_suite_bank_tiny_seed0.json").unlink()
    shutil.rmtree(seed_dir / "candidates" / names[2])  # candidate 3 stays pretrained, its lineage unrecorded
    resume = stop_fine_tuning_at(monkeypatch, 2, Stop)
    config = tmp_path / "w1" / "configs" / "tiny.yml"
    assert cli(["bank", str(config), "--run-dir", str(tmp_path / "w1" / "runs"), "--seed", "0", "--pipeline",
                "--workers", "0", "--no-progress", "--lineages", "2"]) != 0
    resume()
    assert (seed_dir / "bank" / "lineage_002.partial" / "progress.json").is_file()

    capsys.readouterr()
    driver.main([*first, "--stages", "carry"])
    assert "in flight: lineages lineage_002.partial at iteration 2" in capsys.readouterr().out
    kept = carry / "tiny_seed0"
    manifest = json.loads((kept / "carry.json").read_text())
    assert manifest["in_flight"] == {"pretraining": {names[2]: 20}, "pretrained": [names[3]],
                                     "lineages": {"lineage_002.partial": 2}}
    assert (kept / "in_flight" / "candidates" / names[3] / "model.zip").is_file()

    second = [*small, "--work", str(tmp_path / "w2"), "--results", str(results), "--carry", str(carry)]
    driver.main([*second, "--stages", "banks"])
    assert "in-flight checkpoints restored: candidate " in capsys.readouterr().out
    seed_two = tmp_path / "w2" / "runs" / "tiny" / "seed_0"
    record = json.loads((seed_two / "bank" / "lineage_002.json").read_text())
    assert record["resumed_at_iteration"] == 2
    assert json.loads((seed_two / "candidates" / names[2] / "candidate.json").read_text())["summary"][
        "resumed_at_step"] == 20  # the finished pretraining taken from its checkpoint: no gradient step
    assert ((seed_two / "candidates" / names[3] / "candidate.json").read_bytes()
            == (seed_dir / "candidates" / names[3] / "candidate.json").read_bytes())  # not pretrained again
    assert not list(seed_two.glob("**/*.partial"))
    bank = json.loads((results / "mini_suite_bank_tiny_seed0.json").read_text())
    assert bank["values"] == full["values"]
    driver.main([*second, "--stages", "carry"])
    assert not kept.exists()


def test_a_finished_banks_trained_behaviour_policy_is_kept_and_used_again(tmp_path):
    """--stages carry, once a bank is in the results, moves the behaviour policy its CLI trained into
    --kept-behavior/<EnvId>/<level>.zip with a log.jsonl line; a later study config collects from it (a
    --behavior-dir checkpoint still comes first), instead of training a new policy."""
    driver = _driver()
    spec = driver.DatasetSpec.parse("swimmer-medium")
    kept, shared, results, carry, work = (tmp_path / d for d in ("kept", "shared", "results", "carry", "work"))
    argv = ["--datasets", "swimmer-medium", "--behavior-dir", str(shared), "--kept-behavior", str(kept), "--results",
            str(results), "--carry", str(carry), "--work", str(work)]
    args = driver.parse_args(argv)
    assert driver.study_config(spec, args)["swimmer-medium"]["dataset"]["collect"]["policy"] == "train"

    carried = driver.carry_path(carry, "swimmer-medium", 0)
    carried.mkdir(parents=True)
    (carried / "behavior_policy.zip").write_bytes(b"policy one")
    driver.stage_carry(spec, args, work, results)  # the bank is not in the results yet: nothing is kept
    assert carried.is_dir() and not kept.exists()
    results.mkdir()
    driver.result_bank_path(results, args.tag, "swimmer-medium", 0).write_text("{}")
    driver.facts_path(results, args.tag, "swimmer-medium", 0).write_text(json.dumps(
        {"dataset_fingerprint": {"sha256": "ab" * 32}, "dataset_return": 41.5}))
    driver.stage_carry(spec, args, work, results)
    policy = kept / "Swimmer-v5" / "medium.zip"
    assert not carried.exists() and policy.read_bytes() == b"policy one"
    (line,) = (kept / "Swimmer-v5" / "log.jsonl").read_text().splitlines()
    record = json.loads(line)
    assert record["level"] == "medium" and record["training_steps"] == 90_000 and record["algorithm"] == "SAC"
    assert record["dataset_sha256"] == "ab" * 32 and record["dataset_mean_return"] == 41.5
    assert record["dataset_id"] == "sb3active/swimmer/medium-v0" and len(record["sha256"]) == 64

    collect = driver.study_config(spec, args)["swimmer-medium"]["dataset"]["collect"]
    assert collect["policy"] == str(policy.resolve()) and "train" not in collect
    (shared / "Swimmer-v5").mkdir(parents=True)
    (shared / "Swimmer-v5" / "medium.zip").write_bytes(b"shared")
    assert driver.study_config(spec, args)["swimmer-medium"]["dataset"]["collect"]["policy"] == str(
        (shared / "Swimmer-v5" / "medium.zip").resolve())

    carried.mkdir(parents=True)  # the same policy again: kept once, one log line
    (carried / "behavior_policy.zip").write_bytes(b"policy one")
    assert driver.keep_behavior(carried, spec, kept, tmp_path / "no_facts.json") == policy
    assert len((kept / "Swimmer-v5" / "log.jsonl").read_text().splitlines()) == 1
    (carried / "behavior_policy.zip").write_bytes(b"policy two")  # another policy for the same dataset id
    with pytest.raises(SystemExit, match="another behaviour policy"):
        driver.keep_behavior(carried, spec, kept, tmp_path / "no_facts.json")
    assert driver.keep_behavior(carried, driver.DatasetSpec.parse("tiny=Swimmer-v5:x/y-v0:10"), kept,
                                tmp_path / "no_facts.json") is None  # a dataset of no level: nothing to keep


def test_commands_written_to_results_name_no_absolute_path(tmp_path):
    driver = _driver()
    shared = ROOT.parent / "shared" / "behavior"
    argv = ["--datasets", "swimmer-medium", "--behavior-dir", str(shared), f"--work={ROOT / 'benchmarks' / 'work'}",
            "--results", str(tmp_path)]
    out = driver.portable(argv)
    assert out[:3] == ["--datasets", "swimmer-medium", "--behavior-dir"] and out[3] == "../shared/behavior"
    assert out[4] == "--work=benchmarks/work" and not any(Path(a.partition("=")[2] or a).is_absolute() for a in out)
    assert driver.portable(["--n-iterations", "5", "relative/path"]) == ["--n-iterations", "5", "relative/path"]
