"""A run directory is safe to trust and hard to corrupt (issue 13): its lock, no unpickling on resume,
refused missing/corrupt state, clear errors naming corrupt files."""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import pytest
from helpers import Planted
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active import ActiveO2O
from sb3_active.errors import RunDirError
from sb3_active.locking import RunDirLockedError, lock_run_dir

TRAIN, EVAL = 50, 50
BUDGET = 4 * (TRAIN + EVAL)  # fta: two iterations per lineage


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


class _Unrecorded(gym.Wrapper):
    """A wrapper that does not record its constructor arguments: the env cannot be declared as JSON."""


def custom_pendulum() -> gym.Env:
    return _Unrecorded(pendulum())


def make_models(env=pendulum):
    return {
        name: SAC("MlpPolicy", env(), policy_kwargs={"net_arch": [8]}, learning_starts=0, batch_size=16,
                  buffer_size=1000, seed=i)
        for i, name in enumerate(("a", "b"))
    }


def make_selector(run_dir, env=pendulum, **kwargs):
    return ActiveO2O(make_models(env), env=env, rule="fta", train_steps=TRAIN, eval_steps=EVAL, run_dir=run_dir,
                     seed=0, pseudo_value=-1200.0, **kwargs)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("safety") / "run"
    selector = make_selector(run_dir)
    selector.learn(BUDGET)
    selector.close()
    return run_dir


@pytest.fixture
def run_copy(finished, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(finished, copy)
    (copy / ".lock").unlink(missing_ok=True)
    return copy


def _hold_lock_in_child(run_dir: Path) -> subprocess.Popen:
    code = (
        "import sys, time\nfrom sb3_active.locking import lock_run_dir\n"
        "lock = lock_run_dir(sys.argv[1], 'test holder')\nprint('held', flush=True)\ntime.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


# ------------------------------------------------------------------------------------------- 1. the lock
def test_a_second_process_is_refused_at_once_naming_the_holder_and_a_dead_holder_leaves_no_lock(run_copy):
    proc = _hold_lock_in_child(run_copy)
    try:
        t0 = time.monotonic()
        with pytest.raises(RunDirLockedError, match=rf"PID {proc.pid} on host .*\(alive\)") as info:
            ActiveO2O.load(run_copy)
        assert time.monotonic() - t0 < 5
        assert info.value.holder["pid"] == proc.pid
        with pytest.raises(RunDirLockedError, match=f"PID {proc.pid}"):
            make_selector(run_copy)  # a fresh start on the same run dir, too
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # SIGKILL: the kernel dropped the lock; its record is recognised as stale, not live
    (run_copy / f".state.json.tmp-{proc.pid}").write_text("half a file")
    lock = lock_run_dir(run_copy)
    try:
        assert lock.stale_holder["pid"] == proc.pid
        assert not (run_copy / f".state.json.tmp-{proc.pid}").exists()  # its temp file is cleaned up
        assert json.loads((run_copy / ".lock").read_text())["pid"] == os.getpid()
    finally:
        lock.release()
    assert (run_copy / ".lock").read_text() == ""  # a clean release leaves no holder record
    selector = ActiveO2O.load(run_copy)
    assert lock_run_dir(run_copy).stale_holder is None  # same process: re-entrant
    selector.close()


# ------------------------------------------------------------------------------ 2. no pickles on resume


def test_resume_rebuilds_declared_envs_and_never_executes_a_planted_pickle(run_copy, tmp_path):
    declared = json.loads((run_copy / "envs.json").read_text())
    assert declared["env"]["spec"]["id"] == "Pendulum-v1" and declared["eval_env"]["fixed_reset_seed"] == 0
    assert not (run_copy / "env_factories.pkl").exists()
    marker = tmp_path / "pwned"
    (run_copy / "env_factories.pkl").write_bytes(pickle.dumps(Planted(marker)))
    selector = ActiveO2O.load(run_copy)  # envs from envs.json
    assert not marker.exists()
    assert selector.lineages[0].eval_env.unwrapped.spec.id == "Pendulum-v1"
    selector.close()
    (run_copy / "envs.json").unlink()
    with pytest.raises(RunDirError, match="trust_pickles=True"):
        ActiveO2O.load(run_copy)
    assert not marker.exists()
    with pytest.raises(RunDirError, match="cannot be unpickled"):
        ActiveO2O.load(run_copy, trust_pickles=True)  # the explicit opt-in does unpickle
    assert marker.exists()


def test_a_declaration_naming_other_code_is_refused(run_copy):
    declared = json.loads((run_copy / "envs.json").read_text())
    declared["env"]["spec"]["entry_point"] = "subprocess:getoutput"
    (run_copy / "envs.json").write_text(json.dumps(declared))
    with pytest.raises(RunDirError, match="registered entry point"):
        ActiveO2O.load(run_copy)
    declared["env"]["spec"]["entry_point"] = "gymnasium.envs.classic_control.pendulum:PendulumEnv"
    declared["env"]["spec"]["additional_wrappers"] = [{"name": "x", "entry_point": "os:system", "kwargs": {}}]
    (run_copy / "envs.json").write_text(json.dumps(declared))
    with pytest.raises(RunDirError, match="not a gymnasium.Wrapper"):
        ActiveO2O.load(run_copy)


def test_custom_env_factories_need_env_or_trust_pickles(tmp_path):
    run_dir = tmp_path / "custom"
    selector = make_selector(run_dir, env=custom_pendulum)
    selector.learn(BUDGET)
    selector.close()
    assert json.loads((run_dir / "envs.json").read_text())["env"] is None
    with pytest.raises(RunDirError, match="trust_pickles=True"):
        ActiveO2O.load(run_dir)
    ActiveO2O.load(run_dir, env=custom_pendulum).close()
    ActiveO2O.load(run_dir, trust_pickles=True).close()


# ------------------------------------------------------------------- 4. missing or corrupt run-dir files
def test_a_missing_state_file_is_refused_with_the_way_to_recover(run_copy):
    (run_copy / "state.json").unlink()
    with pytest.raises(RunDirError, match=r"state.json' is missing but the run has made progress.*backup"):
        ActiveO2O.load(run_copy)
    with pytest.raises(RunDirError, match="missing but the run has made progress"):
        make_selector(run_copy)  # the same constructor again used to restart it silently
    (run_copy / "history.json").unlink()
    with pytest.raises(RunDirError, match="missing but the run has made progress"):
        make_selector(run_copy)  # lineage files of finished iterations are progress too


@pytest.mark.parametrize(
    "name, damage, message",
    [
        ("state.json", b'{"format": "sb3-active/run", "comm', "state.json' .*cannot be read as JSON"),
        ("state.json", b"\x00\xff garbage", "state.json' .*cannot be read as JSON"),
        ("config.json", b"[1, 2", "config.json' .*cannot be read as JSON"),
        ("envs.json", b"{", "envs.json' .*cannot be read as JSON"),
        ("inflight.json", b"{\"base_comm", "inflight.json' .*cannot be read"),
        ("lineages/a/model_it2.zip", b"PK\x03\x04 truncated", "model_it2.zip' .*(not a readable zip|truncated)"),
        ("lineages/a/model_it2.zip", None, r"model_it2.zip' \(model of lineage 'a' after iteration 2\) is missing"),
        ("lineages/a/rng_it2.json", b"{", "rng_it2.json' .*cannot be read as JSON"),
        ("lineages/a/buffer_it1.npz", b"garbage", "buffer_it1.npz' .*(not a readable zip|truncated)"),
        ("lineages/b/buffer_it2.npz", None, "buffer_it2.npz' .*is missing"),
    ],
)
def test_a_corrupt_file_gives_one_clear_error_naming_it(run_copy, name, damage, message):
    path = run_copy / name
    if damage is None:
        path.unlink()
    elif path.exists() and path.suffix in (".zip", ".npz"):
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])  # truncated
    else:
        path.write_bytes(damage)
    with pytest.raises(RunDirError, match=message) as info:
        ActiveO2O.load(run_copy)
    assert ".zip.zip" not in str(info.value)
    assert info.value.__traceback__ is not None and info.value.__cause__ is None


# ---------------------------------------------------------------------- 7. v_R measured once, persisted
def test_pseudo_value_is_measured_once_persisted_and_not_remeasured_after_a_crash(tmp_path, monkeypatch):
    import sb3_active.online.manager as manager_module
    from sb3_active.online.lineage import Lineage

    run_dir = tmp_path / "vr"
    calls = []
    real = manager_module.pseudo_value_record

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(manager_module, "pseudo_value_record", counting)

    def crash(self, folder, keep_previous=False):
        raise KeyboardInterrupt  # killed after v_R was measured, before the first commit

    def selector():
        return ActiveO2O(make_models(), env=pendulum, rule="fta", train_steps=TRAIN, eval_steps=EVAL,
                         run_dir=run_dir, seed=0, pseudo_value_episodes=2)

    first = selector()
    with monkeypatch.context() as m:
        m.setattr(Lineage, "save", crash)
        with pytest.raises(KeyboardInterrupt):
            first.learn(BUDGET)
    first.close()
    record = json.loads((run_dir / "pseudo_value.json").read_text())
    assert record["transitions"] == 2 * 50 and record["charged_to_budget"] is False and len(calls) == 1
    again = selector()  # nothing was committed: the run starts again, v_R read back, not measured
    again.learn(BUDGET)
    assert len(calls) == 1
    assert again.manager.state.pseudo_value == record["value"]
    assert again.ledger.spent == BUDGET  # the v_R transitions are outside the budget, by design


# ---------------------------------------------------- 8. state.json never chooses what is unpickled (issue 21)
def _edit_state(run_dir: Path, edit) -> None:
    state = json.loads((run_dir / "state.json").read_text())
    edit(state)
    (run_dir / "state.json").write_text(json.dumps(state))


def _planted_model_zip(source: Path, target: Path, marker: Path) -> None:
    """A copy of an SB3 model zip whose ``data`` holds a cloudpickled entry that touches ``marker`` when loaded."""
    import base64
    import zipfile

    import cloudpickle

    with zipfile.ZipFile(source) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data["policy_class"] = {":type:": "<class 'type'>",
                            ":serialized:": base64.b64encode(cloudpickle.dumps(Planted(marker))).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


@pytest.mark.parametrize("plant", ["pickle buffer", "model outside the lineage", "best outside best/"])
def test_an_edited_state_json_never_chooses_a_file_to_unpickle(run_copy, tmp_path, plant):
    marker = tmp_path / "pwned"
    a = run_copy / "lineages" / "a"
    if plant == "pickle buffer":  # the model saves rows, so the run never wrote a pickled buffer
        (a / "buffer_it2.pkl").write_bytes(pickle.dumps(Planted(marker)))

        def edit(state):
            state["lineages"][0].update(buffer_mode="pickle", buffer="buffer_it2.pkl")
        message = r"saved its replay buffer as 'pickle'.*'rows'"
    elif plant == "model outside the lineage":
        _planted_model_zip(a / "model_it2.zip", tmp_path / "planted.zip", marker)

        def edit(state):
            state["lineages"][0]["model"] = "../../../planted.zip"
        message = r"names '\.\./\.\./\.\./planted\.zip' as its model; a run writes 'model_it2\.zip'"
    else:
        _planted_model_zip(a / "model_it2.zip", run_copy / "lineages" / "planted.zip", marker)

        def edit(state):
            state["best"]["file"] = "../lineages/planted.zip"
        message = r"best-policy record names '\.\./lineages/planted\.zip'"
    _edit_state(run_copy, edit)
    with pytest.raises(RunDirError, match=message):
        ActiveO2O.load(run_copy).learn(BUDGET)  # learn() loads the best policy: the third plant's target
    assert not marker.exists()


def test_a_run_dir_holds_no_absolute_path_and_a_moved_one_logs_tensorboard_in_its_new_place(tmp_path):
    from sb3_active.callbacks.selection import SelectionCallback

    class _StopAfter(SelectionCallback):
        def on_iteration_end(self, run, record):
            if len(run.history) == 2:
                raise KeyboardInterrupt

    old, new = tmp_path / "old", tmp_path / "moved"
    selector = make_selector(old / "run", tensorboard_log=old / "tb", callbacks=[_StopAfter()])
    with pytest.raises(KeyboardInterrupt):
        selector.learn(BUDGET)
    selector.close()
    shutil.move(old, new)
    for path in (new / "run").rglob("*"):
        if path.is_file():
            assert str(old).encode() not in path.read_bytes(), path
    assert json.loads((new / "run" / "config.json").read_text())["tensorboard_log"] == "../tb"
    before = {p.relative_to(new) for p in (new / "tb").rglob("events.out.tfevents*")}
    resumed = ActiveO2O.load(new / "run")
    resumed.learn(BUDGET)
    resumed.close()
    assert len(resumed.history) == 4 and not old.exists()  # nothing written in the old place
    after = {p.relative_to(new) for p in (new / "tb").rglob("events.out.tfevents*")}
    assert after - before  # the resumed iterations' events are in the new place
    for path in (new / "run").rglob("*"):
        if path.is_file():
            assert str(old).encode() not in path.read_bytes(), path


# ------------------------------------------------------------- 9. inflight.json deleted: nothing lost (issue 21)
class _Interrupt(BaseCallback):
    """Ctrl-C at the 20th step of the run's third iteration."""

    def __init__(self) -> None:
        super().__init__()
        self.counter = [0]

    def __deepcopy__(self, memo):
        return self  # one shared counter over the lineages' copies

    def _on_training_start(self) -> None:
        self.counter[0] += 1
        self.step = 0

    def _on_step(self) -> bool:
        self.step += 1
        if self.counter[0] == 3 and self.step == 20:
            raise KeyboardInterrupt
        return True


def test_a_deleted_or_garbled_journal_charges_the_whole_interrupted_iteration(tmp_path):
    run_dir = tmp_path / "run"
    selector = make_selector(run_dir, callbacks=[_Interrupt()])
    with pytest.raises(KeyboardInterrupt):
        selector.learn(BUDGET)
    selector.close()
    assert json.loads((run_dir / "inflight.json").read_text())["spent"] == 20
    (run_dir / "inflight.json").write_text('{"base_comm')
    with pytest.raises(RunDirError, match=r"Fix: delete it to resume: .*iteration 2 of lineage 'a' started, so its "
                                          rf"whole planned cost \({TRAIN + EVAL} transitions"):
        ActiveO2O.load(run_dir)
    (run_dir / "inflight.json").unlink()  # what that error says to do
    resumed = ActiveO2O.load(run_dir)
    (entry,) = resumed.manager.interruptions
    assert entry["lost"] == TRAIN + EVAL == resumed.ledger.total("lost") and entry["spent_logged"] is None
    resumed.learn(BUDGET)
    assert resumed.ledger.total("lost") == TRAIN + EVAL and resumed.ledger.spent <= BUDGET
    resumed.close()


# ----------------------------------------------------------------------- 10. a full disk (issue 21)
def test_a_full_disk_in_the_run_dir_is_one_clear_error_and_loses_nothing(finished, tmp_path, monkeypatch):
    import errno

    from sb3_active.errors import DiskFullError, SB3ActiveError
    from sb3_active.online.lineage import Lineage

    full = [False]
    real_fsync, real_save = os.fsync, Lineage.save

    def fsync(fd):
        if full[0]:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    def save(self, folder, keep_previous=False):
        full[0] = self.iteration == 2  # the disk fills as the third iteration's files are written
        return real_save(self, folder, keep_previous)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(Lineage, "save", save)
    run_dir = tmp_path / "run"
    selector = make_selector(run_dir)
    with pytest.raises(DiskFullError, match=rf"no space left on the device of '{re.escape(str(run_dir))}.*Fix: free") as info:
        selector.learn(BUDGET)
    assert isinstance(info.value, SB3ActiveError) and info.value.errno == errno.ENOSPC
    assert "kept in memory" in str(info.value) and len(selector.history) == 2
    full[0] = False
    monkeypatch.setattr(Lineage, "save", real_save)  # space freed: the same object saves it, then goes on
    selector.learn(BUDGET)
    assert selector.ledger.total("lost") == 0 and selector.ledger.spent == BUDGET
    reference = json.loads((finished / "history.json").read_text())  # the same run, never short of space
    assert [r["value"] for r in selector.history] == [r["value"] for r in reference]
    selector.close()
    # a process that ends before space is freed: resume charges exactly that iteration as lost
    run_dir = tmp_path / "run2"
    monkeypatch.setattr(Lineage, "save", save)
    selector = make_selector(run_dir)
    with pytest.raises(DiskFullError):
        selector.learn(BUDGET)
    selector.close()
    full[0] = False
    monkeypatch.setattr(Lineage, "save", real_save)
    resumed = ActiveO2O.load(run_dir)
    (entry,) = resumed.manager.interruptions
    assert entry["lost"] == TRAIN + EVAL and len(resumed.history) == 2
    resumed.close()
