"""Experiment stages (issue 13): the seed folder's lock, values checked before training, fixed candidates
accepted, the dataset fingerprint, CLI resume without pickles, workers that die with their parent."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import TINY_EXPERIMENT, Planted

from sb3_active.errors import ConfigError, ExperimentError
from sb3_active.experiments.build import validate_candidates
from sb3_active.experiments.config import load_config
from sb3_active.experiments.layout import prepare_run_dir, run_paths
from sb3_active.experiments.stages import ensure_dataset, run_experiment
from sb3_active.locking import RunDirLockedError


def _config(tmp_path, yaml_text, replace=()):
    for old, new in replace:
        assert old in yaml_text, old
        yaml_text = yaml_text.replace(old, new)
    path = tmp_path / f"cfg{abs(hash(yaml_text)) % 10**8}.yml"
    path.write_text(yaml_text)
    return load_config(path)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):

    folder = tmp_path_factory.mktemp("exp_safety")
    config = _config(folder, TINY_EXPERIMENT)
    return config, ensure_dataset(config, progress_bar=False), TINY_EXPERIMENT


# ----------------------------------------------------------------------------- 5. values before training
@pytest.mark.parametrize(
    "old, new, message",
    [
        ("batch_size: 32", "policy: NoSuchPolicy", r"candidate 'iql'.*key 'policy' = 'NoSuchPolicy'"),
        ('"dict(net_arch=[16, 16])"', '"dict(net_arch=[16, -3])"', r"candidate 'td3bc'.*key 'policy_kwargs'"),
        ("learning_starts: 0", "learning_starts: 0\n        train_freq: 7", r"candidate 'td3bc'.*train_freq=7"),
        ("learning_starts: 0", "learning_starts: 0\n        train_freq: [2, episode]",
         r"candidate 'td3bc'.*train_freq=\(2, 'episode'\)"),
        # (learning_starts past the first iteration is SB3's warm-up now; a bad device is refused at load time:
        # tests/test_zoo_values.py)
    ],
)
def test_bad_values_are_refused_naming_candidate_and_key_before_anything_is_trained(tiny, tmp_path, old, new,
                                                                                      message):
    _, data, yaml_text = tiny
    if "NoSuchPolicy" in new:  # only the second candidate is wrong
        yaml_text = yaml_text.replace("    - algo: [td3bc, iql]\n", "    - algo: td3bc\n").replace(
            "  pretrain_steps: 30", "    - algo: iql\n      policy: NoSuchPolicy\n      hyperparams: {batch_size: 32, "
            "learning_starts: 0, policy_kwargs: \"dict(net_arch=[16, 16])\"}\n  pretrain_steps: 30")
        config = _config(tmp_path, yaml_text)
    else:
        config = _config(tmp_path, yaml_text, [(old, new)])
    with pytest.raises(ConfigError, match=message):
        run_experiment(config, root=tmp_path / "runs", workers=0, stages=("pretrain",), progress_bar=False)
    assert not (tmp_path / "runs").exists()  # nothing trained, no run dir made
    with pytest.raises(ConfigError, match=message):
        validate_candidates(config, data)


def test_a_fixed_candidate_that_never_started_is_accepted(tiny, tmp_path):
    _, _, yaml_text = tiny
    one = _config(tmp_path, yaml_text, [("algo: [td3bc, iql]", "algo: [td3bc]")])
    run_experiment(one, root=tmp_path, seeds=[0], workers=0, stages=("pretrain",), progress_bar=False)
    both = _config(tmp_path, yaml_text)  # iql added (e.g. fixed after a refusal): accepted
    run_experiment(both, root=tmp_path, seeds=[0], workers=0, stages=("pretrain",), progress_bar=False)
    assert (run_paths(both, 0, tmp_path).model_path("iql")).is_file()
    changed = _config(tmp_path, yaml_text, [("batch_size: 32", "batch_size: 16")])  # td3bc already pretrained
    with pytest.raises(ExperimentError, match=r"candidate\(s\) td3bc, iql differ"):
        run_experiment(changed, root=tmp_path, seeds=[0], workers=0, stages=("pretrain",), progress_bar=False)


# --------------------------------------------------------------------------------- 6. dataset fingerprint
def test_a_dataset_rewritten_under_the_same_id_is_refused(tiny, tmp_path):
    config, data, _ = tiny
    paths = run_paths(config, 0, tmp_path)
    prepare_run_dir(config, paths, 0, data)
    prepare_run_dir(config, paths, 0, data)  # the same data: fine
    rewritten = dataclasses.replace(data, rewards=data.rewards + 1.0)
    with pytest.raises(ExperimentError, match="another dataset under the id .*content hash differs"):
        prepare_run_dir(config, paths, 0, rewritten)
    shorter = dataclasses.replace(data, **{k: getattr(data, k)[:-10] for k in (
        "observations", "actions", "rewards", "next_observations", "terminations", "truncations", "episode_ids")})
    with pytest.raises(ExperimentError, match="transitions: 400 then, 390 now"):
        prepare_run_dir(config, paths, 0, shorter)


@contextlib.contextmanager
def _lock_held_by_another_process(seed_dir: Path) -> Iterator[int]:
    """A child process holds ``seed_dir``'s run-dir lock for the block; yields its PID, kills it afterwards."""
    code = (
        "import sys, time\nfrom sb3_active.locking import lock_run_dir\n"
        "lock = lock_run_dir(sys.argv[1], 'sb3-active run')\nprint('held', flush=True)\ntime.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(seed_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc.pid
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()


# ---------------------------------------------------------------------------------- 1. the seed folder lock
def test_a_second_experiment_process_on_a_seed_folder_fails_at_once(tiny, tmp_path):
    config, _, _ = tiny
    seed_dir = run_paths(config, 0, tmp_path).root
    with _lock_held_by_another_process(seed_dir) as pid:
        t0 = time.monotonic()
        with pytest.raises(RunDirLockedError, match=f"PID {pid}"):
            run_experiment(config, root=tmp_path, seeds=[0], workers=0, stages=("pretrain",), progress_bar=False)
        assert time.monotonic() - t0 < 10  # validation (a few model builds) and the lock, no training
        assert not (seed_dir / "experiment.json").exists()


# --------------------------------------------------------------- 8. CLI resume rebuilds envs from the dataset


def test_a_resumed_online_stage_rebuilds_its_envs_from_the_dataset_and_report_reads_only_json(
    tiny_experiment, tmp_path
):
    config, root = tiny_experiment
    copy_root = tmp_path / "runs"
    shutil.copytree(root / "tiny" / "seed_0", copy_root / "tiny" / "seed_0")
    online = copy_root / "tiny" / "seed_0" / "online"
    for name in ("envs.json", ".lock", "env_factories.pkl"):
        (online / name).unlink(missing_ok=True)
    marker = tmp_path / "pwned"
    (online / "env_factories.pkl").write_bytes(pickle.dumps(Planted(marker)))
    run_experiment(config, root=copy_root, seeds=[0], workers=0, stages=("select",), progress_bar=False)
    assert not marker.exists()
    from sb3_active.experiments.report import write_report

    for path in (copy_root / "tiny" / "seed_0").rglob("*"):  # every pickle-bearing file planted
        if path.suffix in (".zip", ".pkl"):
            path.write_bytes(pickle.dumps(Planted(marker)))
    write_report(copy_root / "tiny" / "seed_0")
    assert not marker.exists()


# ------------------------------------------------------------------------ 3. workers die with their parent
WORKER_MODULE = textwrap.dedent(
    """
    import os, time

    def sleeper(out, progress=None):
        with open(os.path.join(out, f"worker-{os.getpid()}"), "w") as f:
            f.write("started")
        time.sleep(120)
        with open(os.path.join(out, f"finished-{os.getpid()}"), "w") as f:
            f.write("finished")
    """
)
DRIVER = textwrap.dedent(
    """
    import sys
    import workers_for_test as w
    from sb3_active.experiments.parallel import Job, run_jobs

    if __name__ == "__main__":
        out = sys.argv[1]
        jobs = [Job(f"sleep {i}", w.sleeper, {"out": out}) for i in range(2)]
        run_jobs(jobs, workers=2, on_progress=lambda j, n: None)
    """
)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True, check=False).stdout
    return [int(x) for x in out.split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


def test_sigkill_of_the_parent_kills_its_pretraining_workers(tmp_path):
    (tmp_path / "workers_for_test.py").write_text(WORKER_MODULE)
    (tmp_path / "driver.py").write_text(DRIVER)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    driver = subprocess.Popen([sys.executable, str(tmp_path / "driver.py"), str(out)], env=env)
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("worker-*"))) < 2:
            assert driver.poll() is None and time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.2)
        workers = [int(p.name.split("-")[1]) for p in out.glob("worker-*")]
        helpers = _children(driver.pid)  # the workers and the progress queue's manager process
        assert set(workers) <= set(helpers)
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait()
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in helpers) and time.monotonic() < deadline:
        time.sleep(0.1)
    survivors = [p for p in helpers if _alive(p)]
    for p in survivors:
        os.kill(p, signal.SIGKILL)
    assert not survivors, f"orphaned worker processes {survivors} outlived their parent"
    assert not list(out.glob("finished-*"))


# ------------------------------------------------------------------------- 8. duplicate keys, value ranges
def test_duplicate_yaml_keys_are_refused_naming_the_key_and_the_lines(tmp_path):

    path = tmp_path / "dup.yml"
    path.write_text(TINY_EXPERIMENT.replace("  train_steps: 100\n", "  train_steps: 100\n  budget: 3000\n"))
    with pytest.raises(ConfigError, match=r"(?s)found duplicate key 'budget' \(first given on line \d+\).*line \d+"):
        load_config(path)


@pytest.mark.parametrize(
    "line, message",
    [
        ("gamma: 5", r"gamma = 5 is out of range. Allowed: \[0, 1\]"),
        ("learning_rate: abc", r"learning_rate must be a number, got 'abc'"),
        ("tau: 0", r"tau = 0 is out of range. Allowed: \(0, 1\]"),
        ("learning_rate: -0.001", r"learning_rate = -0.001 is out of range"),
        ("learning_rate: lin_-1", r"bad linear schedule"),
        ("buffer_size: 0", r"buffer_size = 0 is out of range"),
    ],
)
def test_out_of_range_values_are_refused(tmp_path, line, message):

    path = tmp_path / "range.yml"
    path.write_text(TINY_EXPERIMENT.replace("        batch_size: 32\n", f"        batch_size: 32\n        {line}\n"))
    with pytest.raises(ConfigError, match=message):
        load_config(path)
    negative = tmp_path / "negative.yml"
    for old, new in (("batch_size: 32", "batch_size: -32"), ("learning_starts: 0", "learning_starts: -1")):
        negative.write_text(TINY_EXPERIMENT.replace(old, new))
        with pytest.raises(ConfigError, match=rf"{new.replace(': ', ' = ')} is out of range"):
            load_config(negative)


def test_active_o2o_refuses_to_resume_on_rewritten_offline_data(tiny_experiment, tmp_path):
    from sb3_active import ActiveO2O
    from sb3_active.errors import RunDirError

    config, root = tiny_experiment
    online = tmp_path / "online"
    shutil.copytree(root / "tiny" / "seed_0" / "online", online)
    (online / ".lock").unlink(missing_ok=True)
    data = ensure_dataset(config, progress_bar=False)
    ActiveO2O.load(online, offline_data=data).close()
    rewritten = dataclasses.replace(data, rewards=data.rewards * 2.0)
    with pytest.raises(RunDirError, match="lineage 'td3bc' .*data given now differs .*content hash differs"):
        ActiveO2O.load(online, offline_data=rewritten)


# ----------------------------------------------- 9. corrupt run-dir JSON: one line naming the file (issue 21)
def _edit_json(path: Path, edit) -> None:
    import json

    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(record))


def _drop_summary(record):
    del record["summary"]


def _bad_history_value(record):
    record["history"][0]["value"] = "high"


@pytest.mark.parametrize(
    "name, damage",
    [
        ("experiment.json", b"\xff\xfe garbled"),
        ("experiment.json", b'{"version": 1, "config_fi'),
        ("candidates/td3bc/candidate.json", b"\x00\x81"),
        ("candidates/td3bc/candidate.json", _drop_summary),
        ("online/state.json", b'{"format": "sb3-active/run", "hist'),
        ("online/state.json", _bad_history_value),
    ],
)
def test_report_on_a_corrupt_run_dir_file_is_one_line_naming_it(tiny_experiment, tmp_path, capsys, name, damage):
    from sb3_active.experiments.cli import main

    _, root = tiny_experiment
    seed_dir = tmp_path / "seed_0"
    shutil.copytree(root / "tiny" / "seed_0", seed_dir)
    path = seed_dir / name
    if callable(damage):
        _edit_json(path, damage)
    else:
        path.write_bytes(damage)
    code = main(["report", str(seed_dir)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    (line,) = err.strip().splitlines()
    assert f"'{path}'" in line and "Fix:" in line, line


@pytest.mark.parametrize("name", ["online_settings.json", "online/state.json"])
def test_select_on_a_corrupt_run_dir_file_is_one_clear_error(tiny_experiment, tmp_path, name):
    from sb3_active.errors import SB3ActiveError

    config, root = tiny_experiment
    copy_root = tmp_path / "runs"
    shutil.copytree(root / "tiny" / "seed_0", copy_root / "tiny" / "seed_0")
    for lock in (copy_root / "tiny" / "seed_0").rglob(".lock"):
        lock.unlink()
    path = copy_root / "tiny" / "seed_0" / name
    path.write_bytes(b"\xff{ garbled")
    with pytest.raises(SB3ActiveError) as info:
        run_experiment(config, root=copy_root, seeds=[0], workers=0, stages=("select",), progress_bar=False)
    assert f"'{path}'" in str(info.value) and "Fix:" in str(info.value)


def test_active_o2o_load_accepts_the_seed_folder_the_cli_prints(tiny_experiment, tmp_path):
    from sb3_active import ActiveO2O

    _, root = tiny_experiment
    seed_dir = tmp_path / "seed_0"
    shutil.copytree(root / "tiny" / "seed_0", seed_dir)
    for lock in seed_dir.rglob(".lock"):
        lock.unlink()
    selector = ActiveO2O.load(seed_dir)
    try:
        assert selector.run_dir == seed_dir / "online" and len(selector.history) == 5
    finally:
        selector.close()


# ------------------------------------------------ 10. lock order: run dir first, one collector per dataset (issue 21)
COLLECTOR = textwrap.dedent(
    """
    import os, sys, time
    import sb3_active.data as data
    from sb3_active.experiments.stages import ensure_dataset
    from sb3_active.experiments.config import load_config

    real = data.collect

    def slow(*args, **kwargs):  # a collection long enough for the other process to arrive meanwhile
        print("collecting", flush=True)
        time.sleep(2)
        return real(*args, **kwargs)

    data.collect = slow
    config = load_config(sys.argv[1])
    open(sys.argv[2] + ".ready", "w").close()
    while not os.path.exists(sys.argv[2] + ".go"):
        time.sleep(0.05)
    print(ensure_dataset(config, progress_bar=False).n_transitions, flush=True)
    """
)


def test_two_processes_needing_one_missing_dataset_collect_it_once(tiny_experiment_yaml, tmp_path):
    from sb3_active.data import dataset_exists

    dataset_id = "test/pendulum/shared-v0"
    yaml_text = tiny_experiment_yaml.replace("test/pendulum/tiny-experiment-v0", dataset_id).replace(
        "n_steps: 400", "n_steps: 120")
    (tmp_path / "cfg.yml").write_text(yaml_text)
    (tmp_path / "collector.py").write_text(COLLECTOR)
    assert not dataset_exists(dataset_id)
    procs = [
        subprocess.Popen([sys.executable, str(tmp_path / "collector.py"), str(tmp_path / "cfg.yml"),
                          str(tmp_path / f"p{k}")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k in range(2)
    ]
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / f"p{k}.ready").exists() for k in range(2)):
            assert all(p.poll() is None for p in procs) and time.monotonic() < deadline, "the collectors did not start"
            time.sleep(0.1)
        for k in range(2):
            (tmp_path / f"p{k}.go").touch()
        outputs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (out, err) in zip(procs, outputs):
        assert p.returncode == 0 and out.split()[-1] == "120", err[-2000:]
    assert sum(out.count("collecting") for out, _ in outputs) == 1  # the second waited, then found it
    assert any("waiting for it" in err for _, err in outputs)


def test_a_second_run_on_a_locked_fresh_dir_fails_before_collecting(tiny_experiment_yaml, tmp_path):
    from sb3_active.data import dataset_exists

    dataset_id = "test/pendulum/locked-first-v0"
    config = _config(tmp_path, tiny_experiment_yaml, [("test/pendulum/tiny-experiment-v0", dataset_id)])
    seed_dir = run_paths(config, 0, tmp_path / "runs").root
    with _lock_held_by_another_process(seed_dir) as pid:
        with pytest.raises(RunDirLockedError, match=f"PID {pid}"):
            run_experiment(config, root=tmp_path / "runs", seeds=[0], workers=0, stages=("pretrain",),
                           progress_bar=False)
        assert not dataset_exists(dataset_id)  # refused before the dataset stage
