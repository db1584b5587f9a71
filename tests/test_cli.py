"""`sb3-active` end to end: a tiny config through `run` as a subprocess on both backends, resume, errors, --help."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from helpers import tiny_experiment_yaml

from sb3_active.experiments.cli import build_parser, main

TINY = tiny_experiment_yaml("test/pendulum/tiny-cli-v0", pretrain_steps=50, budget=1200, seeds="[0]")


def sb3_active_command() -> list[str]:
    script = Path(sys.executable).parent / "sb3-active"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "sb3_active.experiments.cli"]


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    # a guard against a hang, not a speed limit: on 2 loaded cores a Ray start alone has taken minutes
    proc = subprocess.run(
        [*sb3_active_command(), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def model_parameters(path: Path) -> dict:
    import zipfile

    import torch

    with zipfile.ZipFile(path) as archive, archive.open("policy.pth") as f:
        return torch.load(f, map_location="cpu", weights_only=True)


def assert_same_parameters(a: Path, b: Path) -> None:
    pa, pb = model_parameters(a), model_parameters(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        assert (pa[key] == pb[key]).all(), key


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cli")
    path = root / "tiny.yml"
    path.write_text(textwrap.dedent(TINY))
    return path


@pytest.mark.timeout(1200)  # three CLI runs, one on a Ray instance it starts: minutes on loaded cores
def test_run_local_then_ray_same_results_and_rerun_trains_nothing(tiny_config: Path):
    cwd = tiny_config.parent
    local = run_cli(["run", str(tiny_config), "--run-dir", "local", "--workers", "2", "--no-progress"], cwd)
    run_dir = cwd / "local" / "tiny" / "seed_0"
    # where things are, printed for the user
    assert "Report:       local/tiny/seed_0/report.md" in local.stdout
    assert "TensorBoard:  tensorboard --logdir local/tiny/seed_0/tb" in local.stdout
    assert "Chosen policy: local/tiny/seed_0/online/best/" in local.stdout
    assert "Pretraining 2 of 2 candidates" in local.stderr
    for png in ("lineage_values.png", "budget_per_candidate.png", "best_value.png"):
        assert (run_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    history = json.loads((run_dir / "online" / "history.json").read_text())
    assert len(history) == 4 and history[-1]["transitions_spent"] <= 1200
    assert any(p.suffix == ".zip" for p in (run_dir / "online" / "best").iterdir())
    assert any((run_dir / "tb").rglob("events.out.tfevents.*"))

    # the same config on a real local Ray instance (2 CPUs): same pretrained weights, same run
    run_cli(["run", str(tiny_config), "--run-dir", "ray", "--backend", "ray", "--workers", "2", "--no-progress"], cwd)
    ray_dir = cwd / "ray" / "tiny" / "seed_0"
    for name in ("td3bc", "iql"):
        assert_same_parameters(run_dir / "candidates" / name / "model.zip", ray_dir / "candidates" / name / "model.zip")
    ray_history = json.loads((ray_dir / "online" / "history.json").read_text())
    assert [(h["lineage"], h["value"]) for h in ray_history] == [(h["lineage"], h["value"]) for h in history]

    # re-running on the finished run dir trains nothing
    stamps = {p: p.stat().st_mtime_ns for p in run_dir.rglob("*.zip")}
    state = (run_dir / "online" / "state.json").read_text()
    again = run_cli(["run", str(tiny_config), "--run-dir", "local", "--no-progress"], cwd)
    assert "Pretraining 0 of 2 candidates (2 already pretrained" in again.stderr
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("*.zip")} == stamps
    assert json.loads((run_dir / "online" / "state.json").read_text())["history"] == json.loads(state)["history"]
    assert "Report:" in again.stdout


def test_config_errors_are_one_line_and_spend_nothing(tmp_path: Path, capsys):
    bad = tmp_path / "bad.yml"
    bad.write_text(textwrap.dedent(TINY).replace("rule: active", "rule: greedy"))
    assert main(["run", str(bad), "--run-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: key 'tiny.rule': unknown rule 'greedy'. Allowed: " in err and "active" in err
    assert "Traceback" not in err
    assert not (tmp_path / "runs").exists()
    assert main(["report", str(tmp_path)]) == 2
    assert "not an sb3-active run directory" in capsys.readouterr().err


def test_every_command_has_complete_help(capsys):
    parser = build_parser()
    commands = ["run", "pretrain", "select", "report", "bank", "replay", "collect", "datasets"]
    with pytest.raises(SystemExit) as info:
        parser.parse_args(["--help"])
    assert info.value.code == 0
    top = capsys.readouterr().out
    for command in commands:
        assert command in top
    for command in commands:
        with pytest.raises(SystemExit) as info:
            parser.parse_args([command, "--help"])
        assert info.value.code == 0
        text = capsys.readouterr().out
        assert text.startswith("usage: sb3-active") and len(text) > 200, (command, text)
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--help"])
    run_help = capsys.readouterr().out
    assert "--torch-threads" in top
    for option in ("--backend", "--workers", "--ray-address", "--run-dir", "--seed", "--behavior-policy", "-n NAME"):
        assert option in run_help


def test_bank_then_replay_matches_the_live_run(tiny_config: Path, capsys, monkeypatch):
    monkeypatch.chdir(tiny_config.parent)
    # in this process (--workers 0); reuses the candidates pretrained by the test above when it ran
    assert main(["bank", str(tiny_config), "--run-dir", "local", "--workers", "0", "--no-progress"]) == 0
    run_dir = tiny_config.parent / "local" / "tiny" / "seed_0"
    bank_file = run_dir / "bank" / "bank.json"
    assert f"Curve bank:   {Path('local/tiny/seed_0/bank/bank.json')}" in capsys.readouterr().out
    from sb3_active.selection.bank import CurveBank, replay

    bank = CurveBank.load(bank_file)
    assert bank.values.shape == (2, 5) and bank.names == ["td3bc", "iql"]
    assert bank.pseudo_value == -1200.0
    # re-running the bank records nothing again
    stamp = bank_file.with_name("lineage_000.json").stat().st_mtime_ns
    assert main(["bank", str(tiny_config), "--run-dir", "local", "--workers", "0", "--no-progress"]) == 0
    assert "Recording 0 of 2 lineages" in capsys.readouterr().err
    assert bank_file.with_name("lineage_000.json").stat().st_mtime_ns == stamp

    assert main(["replay", str(bank_file), "--rules", "active", "fta", "random", "--seeds", "0", "1"]) == 0
    out = capsys.readouterr().out
    assert "active" in out and "fta" in out
    assert (run_dir / "bank" / "bank_report.md").is_file()
    assert (run_dir / "bank" / "bank_scores.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # live == replay, when the live run exists: same choices, same returned value
    history_file = run_dir / "online" / "history.json"
    if history_file.is_file():
        history = json.loads(history_file.read_text())
        outcome = replay("active", bank, seed=0)
        live = [(h["lineage"], h["iteration"], h["value"]) for h in history]
        assert outcome.choices == [h["lineage"] for h in history], (live, bank.values.tolist())
        assert outcome.estimate == max(h["value"] for h in history), (live, bank.values.tolist())
    # a bank with separate, more accurate "true" values for scoring (stochastic mode)
    assert main(["bank", str(tiny_config), "--run-dir", "local", "--workers", "0", "--no-progress",
                 "--n-iterations", "1", "--true-eval-episodes", "1"]) == 0
    bank = CurveBank.load(bank_file)
    assert bank.values.shape == (2, 2) and bank.true_values is not None and bank.true_values.shape == (2, 2)
