"""Persistence and resume: SIGKILL mid-iteration, exact resume, lost transitions, refused run dirs."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active import ActiveO2O
from sb3_active.callbacks import BudgetLedger, SelectionCallback
from sb3_active.errors import RunDirError
from sb3_active.online.envs import resolve_env_factories
from sb3_active.online.evaluation import EvaluationProtocol
from sb3_active.online.lineage import Lineage

SCRIPT = textwrap.dedent(
    """
    import sys

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC, TD3

    from sb3_active import ActiveO2O

    torch.set_num_threads(1)
    TRAIN, EVAL, N = 100, 50, 8
    BUDGET = N * (TRAIN + EVAL)


    def pendulum():
        return gym.make("Pendulum-v1", max_episode_steps=50)


    def make_models(seed=0):
        return {
            "sac": SAC("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, learning_starts=0,
                       batch_size=32, buffer_size=3000, seed=seed),
            "td3": TD3("MlpPolicy", pendulum(), policy_kwargs={"net_arch": [16, 16]}, learning_starts=0,
                       batch_size=32, buffer_size=3000, seed=seed + 1),
        }


    def make_selector(run_dir, train_steps=TRAIN, seed=0, **kwargs):
        return ActiveO2O(make_models(seed), env=pendulum, train_steps=train_steps, eval_steps=EVAL, run_dir=run_dir,
                         seed=2, journal_every=10, pseudo_value=-1200.0, **kwargs)


    if __name__ == "__main__":
        selector = make_selector(sys.argv[1])  # resumes by itself when the run dir holds this run
        print("started", flush=True)
        selector.learn(BUDGET)
    """
)


@pytest.fixture(scope="module")
def script(tmp_path_factory):
    path = tmp_path_factory.mktemp("script") / "resume_script.py"
    path.write_text(SCRIPT)
    spec = importlib.util.spec_from_file_location("resume_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return path, module


def _deterministic(history):
    return [{k: v for k, v in h.items() if k != "timing"} for h in history]


def _params(model):
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


@pytest.fixture(scope="module")
def killed(script, tmp_path_factory):
    """A run killed with SIGKILL in the middle of an iteration (after a few committed ones)."""
    path, _ = script
    root = tmp_path_factory.mktemp("killed")
    run_dir = root / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, str(path), str(run_dir)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail(f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}")
            try:
                state = json.loads((run_dir / "state.json").read_text())
                journal = json.loads((run_dir / "inflight.json").read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                time.sleep(0.01)
                continue
            in_flight = journal["base_commit"] == state["commits"]  # not the journal of a finished iteration
            if len(state["history"]) >= 3 and in_flight and 20 <= journal["spent"] < journal["planned"]:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.01)
        else:
            pytest.fail("the run did not reach its third iteration in time")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    committed = json.loads((run_dir / "state.json").read_text())
    return root, run_dir, committed


@pytest.fixture(scope="module")
def reference(script, tmp_path_factory):
    _, module = script
    selector = module.make_selector(tmp_path_factory.mktemp("reference") / "run")
    selector.learn(module.BUDGET)
    return selector


def test_resume_without_charging_reproduces_the_uninterrupted_run(script, killed, reference):
    _, module = script
    root, run_dir, committed = killed
    copy = root / "no_charge"
    shutil.copytree(run_dir, copy)
    assert (copy / "inflight.json").exists()
    resumed = ActiveO2O.load(copy, charge_lost=False)
    assert len(resumed.history) == len(committed["history"])
    resumed.learn(module.BUDGET)
    assert _deterministic(resumed.history) == _deterministic(reference.history)
    assert resumed.best["value"] == reference.best["value"]
    assert resumed.ledger.counts == reference.ledger.counts
    (entry,) = resumed.manager.interruptions
    assert not entry["charged"] and entry["lost"] >= 20 and entry["after_step"] == len(committed["history"])
    for mine, theirs in zip(resumed.lineages, reference.lineages):  # same weights, bit for bit
        for key, value in _params(theirs.model).items():
            assert th.equal(_params(mine.model)[key], value), key


def test_resume_charges_lost_transitions_and_never_repeats_a_finished_iteration(script, killed):
    _, module = script
    root, run_dir, committed = killed
    copy = root / "charge"
    shutil.copytree(run_dir, copy)
    journal = json.loads((copy / "inflight.json").read_text())
    resumed = ActiveO2O.load(copy)
    ledger = resumed.ledger
    (entry,) = resumed.manager.interruptions
    assert entry["charged"] and entry["lineage"] == journal["lineage"]
    assert journal["spent"] <= entry["lost"] <= min(journal["planned"], journal["spent"] + 10)
    assert ledger.total("lost") == entry["lost"]
    # a journal left behind by a second crash right after this commit is not charged twice
    (copy / "inflight.json").write_text(json.dumps(journal))
    resumed = ActiveO2O.load(copy)
    assert resumed.ledger.total("lost") == entry["lost"] and len(resumed.manager.interruptions) == 1
    resumed.learn(module.BUDGET)
    history = resumed.history
    assert _deterministic(history[: len(committed["history"])]) == _deterministic(committed["history"])
    for i in range(2):  # each lineage's iterations are 1, 2, 3, ... : none repeated, none skipped
        assert [h["iteration"] for h in history if h["lineage"] == i] == list(
            range(1, 1 + sum(h["lineage"] == i for h in history))
        )
    ledger = resumed.ledger
    assert ledger.spent == ledger.total("train") + ledger.total("eval") + entry["lost"] <= module.BUDGET
    assert ledger.total("train") == module.TRAIN * len(history)
    assert (
        len(history) == resumed.manager.state.n_iterations < module.N
    )  # the lost transitions cost an iteration


def test_a_complete_run_resumes_to_itself_and_other_runs_are_refused(script, reference):
    _, module = script
    run_dir = reference.run_dir
    again = module.make_selector(run_dir)  # same config, same pretrained models: resumes
    assert _deterministic(again.history) == _deterministic(reference.history)
    best = again.learn(module.BUDGET)
    assert again.ledger.spent == reference.ledger.spent and len(again.history) == len(reference.history)
    obs = np.zeros((2, 3), dtype=np.float32)
    np.testing.assert_array_equal(
        best.predict(obs, deterministic=True)[0],
        type(best).load(reference.best["path"]).predict(obs, deterministic=True)[0],
    )
    with pytest.raises(RunDirError, match="budget"):
        again.learn(module.BUDGET + 150)
    with pytest.raises(RunDirError, match="train_steps: run dir has 100, given 50"):
        module.make_selector(run_dir, train_steps=50)
    with pytest.raises(RunDirError, match="fingerprints"):
        module.make_selector(run_dir, seed=7)
    with pytest.raises(RunDirError, match="env_spec: run dir has"):
        ActiveO2O(
            module.make_models(),
            env=lambda: gym.make("Pendulum-v1", max_episode_steps=40),
            train_steps=module.TRAIN,
            eval_steps=module.EVAL,
            run_dir=run_dir,
            seed=2,
            pseudo_value=-1200.0,
        )
    with pytest.raises(RunDirError, match="no started sb3-active run"):
        ActiveO2O.load(run_dir / "nowhere")


def test_lineage_save_restore_continues_bit_for_bit(tmp_path):
    def make():
        return SAC(
            "MlpPolicy",
            gym.make("Pendulum-v1", max_episode_steps=50),
            policy_kwargs={"net_arch": [16]},
            learning_starts=0,
            batch_size=16,
            buffer_size=120,
            seed=3,
        )

    env_factory, eval_factory = resolve_env_factories(
        lambda: gym.make("Pendulum-v1", max_episode_steps=50), None, 0
    )
    protocol = EvaluationProtocol(50)
    lineage = Lineage(make(), 0, "a", env_factory, eval_factory, protocol, seed=4)
    ledger = BudgetLedger(10_000, 1)
    manifest = lineage.save(tmp_path)
    for _ in range(2):  # 160 rows into a 120-row ring buffer: the restore must handle the wrap-around
        lineage.fine_tune(80, ledger)
        manifest = lineage.save(tmp_path)
    restored = Lineage.restore(tmp_path, manifest, SAC, 0, env_factory, eval_factory, protocol, seed=4)
    a, b = lineage.model.replay_buffer, restored.model.replay_buffer
    assert (a.pos, a.full) == (b.pos, b.full) == (40, True)
    for name in ("observations", "actions", "rewards", "next_observations", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert lineage.rng_state == restored.rng_state and restored.iteration == 2
    lineage.fine_tune(80, ledger)
    restored.fine_tune(80, ledger)
    assert lineage.evaluate().value == restored.evaluate().value
    for key, value in _params(lineage.model).items():
        assert th.equal(_params(restored.model)[key], value)


class _Calls:
    """A counter every lineage's copy of a callback shares (deep copies return the same object)."""

    def __init__(self) -> None:
        self.n = 0

    def __deepcopy__(self, memo):
        return self


class _StopAt(BaseCallback):
    """Raises KeyboardInterrupt (Ctrl-C) at the n-th environment step of the run's second learn() call."""

    def __init__(self, when: int) -> None:
        super().__init__()
        self.when, self.calls = when, _Calls()

    def _on_training_start(self) -> None:
        self.calls.n += 1
        self.step = 0

    def _on_step(self) -> bool:
        self.step += 1
        if self.calls.n == 2 and self.step == self.when:
            raise KeyboardInterrupt
        return True


def test_ctrl_c_mid_iteration_charges_exactly_what_was_spent(script, tmp_path):
    _, module = script
    selector = module.make_selector(tmp_path, callbacks=[_StopAt(30)], rule="fta")
    with pytest.raises(KeyboardInterrupt):
        selector.learn(module.BUDGET)
    assert len(selector.history) == 1
    with pytest.raises(RunDirError, match="interrupted in this process"):
        selector.learn(module.BUDGET)
    resumed = ActiveO2O.load(tmp_path)
    (entry,) = resumed.manager.interruptions
    assert entry["lost"] == 30 == resumed.ledger.total("lost") and entry["iteration"] == 1
    resumed.learn(module.BUDGET)
    assert resumed.ledger.spent == resumed.ledger.total("train") + resumed.ledger.total("eval") + 30


def test_sigkill_at_random_instants_keeps_the_run_consistent(script, tmp_path):
    """Kill the run three times at random instants (start-up, saving, committing, training, evaluating ...);
    each restart resumes by itself; the finished run is consistent."""
    path, module = script
    run_dir = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    rng = np.random.default_rng(0)
    kills = 0
    for delay in rng.uniform(0.0, 3.0, size=3):
        proc = subprocess.Popen(
            [sys.executable, str(path), str(run_dir)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        try:
            assert proc.stdout.readline().strip() == b"started"
            time.sleep(delay)
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                kills += 1
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
            proc.wait()
    selector = module.make_selector(run_dir)
    selector.learn(module.BUDGET)
    history, ledger = selector.history, selector.ledger
    assert kills >= 1 and len(selector.manager.interruptions) <= kills
    assert [h["step"] for h in history] == list(range(len(history)))
    for i in range(2):
        mine = [h["iteration"] for h in history if h["lineage"] == i]
        assert mine == list(range(1, len(mine) + 1))
        assert (
            selector.lineages[i].model.num_timesteps == module.TRAIN * len(mine) == ledger.counts["train"][i]
        )
    lost = sum(e["lost"] for e in selector.manager.interruptions)
    assert (
        ledger.total("lost") == lost and ledger.spent == ledger.total("train") + ledger.total("eval") + lost
    )
    assert ledger.spent <= module.BUDGET and len(history) == selector.manager.state.n_iterations
    assert not (run_dir / "inflight.json").exists()
    assert selector.best["value"] == max(h["value"] for h in history)


def test_a_run_dir_written_before_the_run_dir_split_resumes_to_the_uninterrupted_run(tmp_path):
    """``tests/fixtures/run_dir_v1`` was written by the code before issue 19's run-dir split (stopped after two
    committed iterations): it resumes, and ends as an uninterrupted run of today's code does, every file of the
    same names and every record with the same keys in the same order."""
    fixtures = __import__("pathlib").Path(__file__).parent / "fixtures"
    spec = importlib.util.spec_from_file_location("make_run_dir_v1", fixtures / "make_run_dir_v1.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    old = tmp_path / "old"
    shutil.copytree(fixtures / "run_dir_v1", old)
    before = json.loads((old / "history.json").read_text())
    assert len(before) == module.STOP_AFTER
    resumed = ActiveO2O.load(old)
    resumed.learn(module.BUDGET)
    resumed.close()
    fresh = module.make_selector(tmp_path / "fresh")
    fresh.learn(module.BUDGET)
    fresh.close()
    assert _deterministic(resumed.history) == _deterministic(fresh.history)
    assert _deterministic(resumed.history[: len(before)]) == _deterministic(before)
    written = [json.loads((d / "history.json").read_text()) for d in (old, fresh.run_dir)]
    assert [list(r) for r in written[0]] == [list(r) for r in written[1]] == [list(r) for r in before] + [
        list(before[0])
    ] * (len(written[1]) - len(before))
    states = [json.loads((d / "state.json").read_text()) for d in (old, fresh.run_dir)]
    assert list(states[0]) == list(states[1]) and states[0]["best"] == states[1]["best"]
    files = [sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file() and p.name != ".lock")
             for d in (old, fresh.run_dir)]
    assert files[0] == files[1]


def test_a_history_record_serialises_to_the_dict_every_run_dir_holds():
    """``HistoryRecord.to_dict`` is exactly the record the old code wrote (same keys, same order, same values), so
    state.json and history.json are unchanged; a record with a key more or less is not a ``HistoryRecord``."""
    from sb3_active.online.history import HistoryRecord

    fixture = __import__("pathlib").Path(__file__).parent / "fixtures" / "run_dir_v1"
    old = json.loads((fixture / "history.json").read_text())
    assert old == json.loads((fixture / "state.json").read_text())["history"]
    for record in old:
        again = HistoryRecord(**record).to_dict()
        assert again == record and list(again) == list(record)
    with pytest.raises(TypeError):
        HistoryRecord(**{k: v for k, v in old[0].items() if k != "timing"})


class _SelectionInStateFile(BaseCallback):
    """Appends the ``selection`` of ``state.json`` as the lineage starts training (its iteration's journal open)."""

    def __init__(self, run_dir: Path, out: Path) -> None:
        super().__init__()
        self.run_dir, self.out = str(run_dir), str(out)

    def _on_training_start(self) -> None:
        selection = json.loads((Path(self.run_dir) / "state.json").read_text())["selection"]
        with open(self.out, "a") as f:
            f.write(json.dumps(selection) + "\n")

    def _on_step(self) -> bool:
        return True


class _CommittedSelection(SelectionCallback):
    def __init__(self, run_dir: Path) -> None:
        self.run_dir, self.seen = run_dir, []

    def on_run_start(self, run) -> None:
        self.seen.append(json.loads((self.run_dir / "state.json").read_text())["selection"])

    def on_iteration_end(self, run, record) -> None:
        self.seen.append(json.loads((self.run_dir / "state.json").read_text())["selection"])


@pytest.mark.parametrize("rule", ["active_hedge", "fts"])
def test_while_an_iteration_runs_the_state_file_holds_the_selection_of_the_last_commit(script, tmp_path, rule):
    """A kill inside an iteration resumes from ``state.json``, whose selection must be the one the iteration's
    ``select`` started from: ``active_hedge`` counts its choices in the rule's memo and ``fts`` draws from the RNG
    while selecting, so a state file written after ``select`` made a resumed run choose otherwise."""
    _, module = script
    run_dir, out = tmp_path / "run", tmp_path / "mid.jsonl"
    committed = _CommittedSelection(run_dir)
    selector = module.make_selector(run_dir, rule=rule, callbacks=[_SelectionInStateFile(run_dir, out), committed])
    selector.learn(module.BUDGET)
    selector.close()
    during = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(during) == module.N and len(committed.seen) == module.N + 1
    assert during == committed.seen[:-1]  # iteration k ran on the state iteration k - 1 committed
    assert any(a != b for a, b in zip(committed.seen, committed.seen[1:]))  # the selection does move
