"""ActiveO2O end to end on tiny SB3 SAC/TD3 models: live == replay, the ledger, TensorBoard, best policy."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC, TD3

from sb3_active import ActiveO2O
from sb3_active.callbacks import SelectionCallback
from sb3_active.data import random_policy_value
from sb3_active.online.recording import record_curve_bank, record_lineage
from sb3_active.selection.bank import CurveBank, replay

TRAIN, EVAL, N, K, SEED = 50, 50, 6, 3, 1
OBS = np.random.default_rng(0).uniform(-1, 1, size=(8, 3)).astype(np.float32)


def pendulum() -> gym.Env:
    """Pendulum with 50-step episodes: one evaluation of 50 transitions is one whole episode."""
    return gym.make("Pendulum-v1", max_episode_steps=50)


def make_models(k: int = K) -> list:
    models = []
    for i in range(k):
        cls = SAC if i % 2 == 0 else TD3
        models.append(
            cls(
                "MlpPolicy",
                pendulum(),
                policy_kwargs={"net_arch": [16, 16]},
                learning_starts=0,
                batch_size=32,
                buffer_size=2000,
                seed=10 + i,
            )
        )
    return models


class ActionRecorder(SelectionCallback):
    """Records every new policy's deterministic actions on fixed observations, as it is created."""

    def __init__(self) -> None:
        self.actions: dict[tuple[int, int], np.ndarray] = {}

    def on_iteration_end(self, manager, record) -> None:
        model = manager.lineages[record["lineage"]].model
        self.actions[(record["lineage"], record["iteration"])] = model.predict(OBS, deterministic=True)[0]


@pytest.fixture(scope="module")
def bank() -> CurveBank:
    return record_curve_bank(
        make_models(), pendulum, n_iterations=N, train_steps=TRAIN, eval_steps=EVAL, seed=SEED
    )


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("live")
    recorder = ActionRecorder()
    selector = ActiveO2O(
        make_models(),
        env=pendulum,
        rule="active",
        window=3,
        train_steps=TRAIN,
        eval_steps=EVAL,
        run_dir=run_dir / "run",
        tensorboard_log=run_dir / "tb",
        seed=SEED,
        callbacks=[recorder],
        log_interval=1,
    )
    best_model = selector.learn(budget=N * (TRAIN + EVAL), progress_bar=True)
    return selector, best_model, recorder, run_dir


def test_live_equals_replay(bank, live):
    selector, _, _, _ = live
    outcome = replay("active", bank, seed=SEED)
    assert [h["lineage"] for h in selector.history] == outcome.choices
    assert (selector.best["lineage"], selector.best["iteration"]) == outcome.returned
    assert selector.best["value"] == outcome.value
    for h in selector.history:  # every live estimate is the bank's, bit for bit
        assert h["value"] == bank.values[h["lineage"], h["iteration"]]
    assert selector.ledger.spent == outcome.transitions_spent
    # the rule saw the same forecasts: the chosen_by sequence starts with one init per candidate
    assert [h["chosen_by"] for h in selector.history[:K]] == ["init"] * K


def test_pseudo_value_is_measured_on_the_eval_env(bank, live):
    selector, _, _, _ = live
    from sb3_active.data import FixedResetSeed

    expected = random_policy_value(lambda: FixedResetSeed(pendulum(), 0), n_episodes=10, seed=SEED)
    assert selector.manager.state.pseudo_value == pytest.approx(expected)
    assert bank.pseudo_value == selector.manager.state.pseudo_value


def test_ledger_is_exact(live):
    selector, _, _, _ = live
    ledger = selector.ledger
    assert ledger.budget == N * (TRAIN + EVAL) and ledger.spent == ledger.budget and ledger.remaining == 0
    assert ledger.total("lost") == 0
    counts = np.bincount([h["lineage"] for h in selector.history], minlength=K)
    assert ledger.counts["train"] == [TRAIN * c for c in counts]
    assert ledger.counts["eval"] == [EVAL * c for c in counts]
    assert sum(h["train_transitions"] + h["eval_transitions"] for h in selector.history) == ledger.spent
    spent = [h["transitions_spent"] for h in selector.history]
    assert spent == [(TRAIN + EVAL) * (s + 1) for s in range(N)]
    for i, lineage in enumerate(selector.lineages):  # the models took exactly what was charged
        assert lineage.model.num_timesteps == ledger.counts["train"][i]
        assert lineage.model.replay_buffer.size() == ledger.counts["train"][i]


def test_best_policy_saved_when_found_loads_with_identical_actions(live):
    selector, best_model, recorder, run_dir = live
    best = selector.best
    assert Path(best["path"]).exists()
    expected = recorder.actions[(best["lineage"], best["iteration"])]
    np.testing.assert_array_equal(best_model.predict(OBS, deterministic=True)[0], expected)
    cls = type(selector.lineages[best["lineage"]].model)
    np.testing.assert_array_equal(cls.load(best["path"]).predict(OBS, deterministic=True)[0], expected)
    assert best["value"] == max(h["value"] for h in selector.history)
    state = json.loads((run_dir / "run" / "state.json").read_text())
    assert state["complete"] and state["best"]["file"] == Path(best["path"]).name
    assert not (run_dir / "run" / "inflight.json").exists()
    assert (
        json.loads((run_dir / "run" / "history.json").read_text())[-1]["value"]
        == selector.history[-1]["value"]
    )


def test_tensorboard_tags_read_back(live):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    selector, _, _, run_dir = live
    tb = run_dir / "tb"
    for i, lineage in enumerate(selector.lineages):
        acc = EventAccumulator(str(tb / "selection" / lineage.dirname))
        acc.Reload()
        tags = acc.Tags()["scalars"]
        assert {"selection/value", "selection/iteration"} <= set(tags)
        mine = [h for h in selector.history if h["lineage"] == i]
        start, *events = acc.Scalars("selection/value")  # iteration 0 at x = 0: v_R (active never evaluates π⁰)
        assert (start.step, start.value) == (0, pytest.approx(selector.manager.state.pseudo_value))
        assert [e.step for e in events] == [h["transitions_spent"] for h in mine]
        np.testing.assert_allclose([e.value for e in events], [h["value"] for h in mine], rtol=1e-6)
        sb3 = EventAccumulator(str(tb / "lineages" / lineage.dirname))
        sb3.Reload()
        assert any(t.startswith("train/") for t in sb3.Tags()["scalars"]), sb3.Tags()["scalars"]
    # after the K init iterations every lineage has a finite forecast
    acc = EventAccumulator(str(tb / "selection" / selector.lineages[0].dirname))
    acc.Reload()
    assert {"selection/forecast", "selection/forecast_scale"} <= set(acc.Tags()["scalars"])
    run = EventAccumulator(str(tb / "manager"))
    run.Reload()
    assert {
        "selection/chosen_lineage",
        "selection/best_value",
        "budget/spent",
        "budget/train",
        "budget/eval",
        "budget/lost",
    } <= set(run.Tags()["scalars"])
    assert [int(e.value) for e in run.Scalars("selection/chosen_lineage")] == [
        h["lineage"] for h in selector.history
    ]
    assert run.Scalars("selection/best_value")[-1].value == pytest.approx(selector.best["value"])


def test_history_records(live):
    selector, _, _, _ = live
    for h in selector.history:
        assert {
            "lineage",
            "name",
            "iteration",
            "value",
            "transitions_spent",
            "forecast",
            "scale",
            "chosen_by",
            "best_value",
            "timing",
        } <= set(h)
        json.dumps(h, allow_nan=False)
    after_init = selector.history[K:]
    assert after_init and all(h["chosen_by"] == "score" for h in after_init)
    assert all(math.isfinite(h["forecast"]) and h["scale"] > 0 for h in after_init)


def test_best_rule_evaluates_pretrained_policies_like_the_bank(bank, tmp_path):
    selector = ActiveO2O(
        make_models(),
        env=pendulum,
        rule="best",
        train_steps=TRAIN,
        eval_steps=EVAL,
        run_dir=tmp_path,
        seed=SEED,
        pseudo_value=bank.pseudo_value,
    )
    selector.learn(budget=N * (TRAIN + EVAL))
    outcome = replay("best", bank, seed=SEED)
    assert [h["lineage"] for h in selector.history] == outcome.choices == list(range(K))
    assert [h["value"] for h in selector.history] == list(bank.values[:, 0])
    assert (selector.best["lineage"], selector.best["iteration"]) == outcome.returned
    assert selector.ledger.spent == K * EVAL == selector.ledger.total("eval")


def test_random_rule_spends_nothing_and_returns_a_pretrained_policy(tmp_path):
    models = make_models()
    expected = [m.predict(OBS, deterministic=True)[0] for m in models]
    selector = ActiveO2O(
        models,
        env=pendulum,
        rule="random",
        train_steps=TRAIN,
        eval_steps=EVAL,
        run_dir=tmp_path,
        seed=SEED,
        pseudo_value=-1000.0,
    )
    model = selector.learn(budget=N * (TRAIN + EVAL))
    assert selector.ledger.spent == 0 and selector.history == []
    best = selector.best
    assert best["iteration"] == 0 and best["value"] is None
    np.testing.assert_array_equal(model.predict(OBS, deterministic=True)[0], expected[best["lineage"]])


def test_stochastic_starts_live_equals_replay(tmp_path):
    """Stochastic starts and stochastic evaluation actions: the seeds still make live == replay."""
    kwargs = {
        "train_steps": TRAIN,
        "eval_steps": 2 * EVAL,
        "seed": 3,
        "fixed_reset_seed": None,
        "deterministic": False,
    }
    bank = record_curve_bank(make_models(2), pendulum, n_iterations=3, true_eval_episodes=3, **kwargs)
    assert bank.true_values.shape == bank.values.shape == (2, 4)
    selector = ActiveO2O(make_models(2), env=pendulum, rule="fta", run_dir=tmp_path, **kwargs)
    selector.learn(budget=3 * (TRAIN + 2 * EVAL))
    outcome = replay("fta", bank, seed=3)
    assert [h["lineage"] for h in selector.history] == outcome.choices
    assert [h["value"] for h in selector.history] == [
        bank.values[h["lineage"], h["iteration"]] for h in selector.history
    ]
    assert selector.best["value"] == outcome.estimate  # outcome.value is the bank's true value
    assert (selector.best["lineage"], selector.best["iteration"]) == outcome.returned
    assert all(h["eval_episodes"] == 2 for h in selector.history)


def test_eval_episodes_charges_what_it_takes(tmp_path):
    selector = ActiveO2O(
        make_models(1),
        env=pendulum,
        rule="fts",
        train_steps=TRAIN,
        eval_episodes=2,
        run_dir=tmp_path,
        seed=0,
        pseudo_value=-1000.0,
        keep_policies=True,
    )
    # the budget plans for 2 episodes x 50 steps (the eval env's time limit) per evaluation
    selector.learn(budget=2 * (TRAIN + 100) + 30)
    assert len(selector.history) == 2
    assert selector.ledger.total("eval") == 2 * 100 == sum(h["eval_transitions"] for h in selector.history)
    assert selector.ledger.remaining == 30
    # keep_policies: every policy stays loadable, not only the best and the newest
    kept = sorted(p.name for p in (tmp_path / "policies" / "0_sac").iterdir())
    assert kept == ["it1.zip", "it2.zip"]
    first = selector.manager.load_policy(0, 1)
    assert first.num_timesteps == TRAIN


def test_record_lineage_values_do_not_depend_on_evaluating_the_pretrained_policy():
    a = record_lineage(
        make_models(1)[0], pendulum, n_iterations=2, train_steps=TRAIN, eval_steps=EVAL, seed=5
    )
    b = record_lineage(
        make_models(1)[0],
        pendulum,
        n_iterations=2,
        train_steps=TRAIN,
        eval_steps=EVAL,
        seed=5,
        evaluate_pretrained=False,
    )
    assert np.isfinite(a.values).all() and np.isnan(b.values[0])
    np.testing.assert_array_equal(a.values[1:], b.values[1:])
    assert np.asarray(a).shape == (3,)
    assert a.train_transitions == 2 * TRAIN and a.eval_transitions == 3 * EVAL


def test_sb3_contrib_tqc_and_learning_starts_warning(tmp_path):
    from sb3_contrib import TQC

    tqc = TQC(
        "MlpPolicy",
        pendulum(),
        policy_kwargs={"net_arch": [16, 16], "n_critics": 2},
        learning_starts=20,
        batch_size=32,
        buffer_size=500,
        seed=0,
    )
    with pytest.warns(UserWarning, match="first 20 online transitions take uniformly random actions"):
        selector = ActiveO2O(
            {"tqc": tqc},
            env=pendulum,
            rule="fts",
            train_steps=TRAIN,
            eval_steps=EVAL,
            run_dir=tmp_path,
            pseudo_value=-1000.0,
        )
    model = selector.learn(budget=2 * (TRAIN + EVAL))
    assert isinstance(model, TQC) and [h["iteration"] for h in selector.history] == [1, 2]


def test_evaluations_shorter_than_an_episode_warn_and_are_flagged(tmp_path):
    with pytest.warns(UserWarning, match="shorter than the eval env's episodes"):
        selector = ActiveO2O(
            make_models(1),
            env=pendulum,
            rule="fts",
            train_steps=TRAIN,
            eval_steps=30,
            run_dir=tmp_path,
            pseudo_value=-1000.0,
        )
    with pytest.warns(UserWarning, match="no evaluation episode ended within eval_steps=30"):
        selector.learn(budget=TRAIN + 30)
    (record,) = selector.history
    assert record["eval_partial"] and record["eval_episodes"] == 0 and record["eval_transitions"] == 30


class _StopAfterFirstRecord(SelectionCallback):
    """Interrupts the run (as a kill would) right after its first committed record."""

    def on_iteration_end(self, manager, record) -> None:
        raise KeyboardInterrupt


def test_evaluate_pretrained_live_equals_replay_and_logs_real_iteration_0_values(bank, tmp_path):
    """evaluate_pretrained=True: every π⁰ evaluated first (charged), their values in history, TensorBoard and v*;
    live == replay(evaluate_pretrained=True), also across an interruption right after the first of them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    n = N - 1
    budget = K * EVAL + n * (TRAIN + EVAL)
    kwargs = {"env": pendulum, "rule": "active", "window": 3, "train_steps": TRAIN, "eval_steps": EVAL, "seed": SEED}
    run_dir = tmp_path / "run"
    first = ActiveO2O(make_models(), run_dir=run_dir, evaluate_pretrained=True, callbacks=[_StopAfterFirstRecord()],
                      tensorboard_log=tmp_path / "tb", **kwargs)
    with pytest.raises(KeyboardInterrupt):
        first.learn(budget)
    first.close()
    selector = ActiveO2O.load(run_dir, tensorboard_log=tmp_path / "tb")
    selector.learn(budget)
    outcome = replay("active", bank, n_iterations=n, seed=SEED, evaluate_pretrained=True)
    history = selector.history
    assert [h["lineage"] for h in history] == outcome.choices
    assert [h["iteration"] for h in history[:K]] == [0] * K
    assert [h["chosen_by"] for h in history[:K]] == ["evaluate_pretrained"] * K
    assert [h["chosen_by"] for h in history[K : 2 * K]] == ["init"] * K  # the rule starts as without the option
    for h in history:
        assert h["value"] == bank.values[h["lineage"], h["iteration"]]
    assert (selector.best["lineage"], selector.best["iteration"]) == outcome.returned
    assert selector.ledger.spent == outcome.transitions_spent == budget
    assert selector.manager.state.pretrained_values == [float(v) for v in bank.values[:, 0]]
    # without the option the same budget pays for more iterations: the K evaluations are charged
    assert selector.manager.state.n_iterations == n
    from sb3_active.selection.budget import check_budget
    from sb3_active.selection.rules import make_rule

    assert check_budget(make_rule("active"), K, budget, TRAIN, EVAL) == n + 1
    # TensorBoard: iteration 0 of each lineage is π⁰'s measured value (no v_R placeholder at x = 0)
    for i, lineage in enumerate(selector.lineages):
        acc = EventAccumulator(str(tmp_path / "tb" / "selection" / lineage.dirname))
        acc.Reload()
        points = acc.Scalars("selection/value")
        # the interruption came in a callback that runs before the TensorBoard writer: record 0 (lineage 0's
        # π⁰, committed to the run dir) got its point on resume; every record is logged where it was spent
        mine = [h for h in history if h["lineage"] == i]
        assert [p.step for p in points] == [h["transitions_spent"] for h in mine]
        np.testing.assert_allclose([p.value for p in points], [h["value"] for h in mine], rtol=1e-6)
        # π⁰'s measured value is also a series of its own (marked in the value chart), one point
        (pretrained,) = acc.Scalars("selection/pretrained_value")
        assert (pretrained.step, pretrained.value) == (mine[0]["transitions_spent"], pytest.approx(mine[0]["value"]))
    selector.close()


def test_evaluate_pretrained_is_refused_for_rules_that_do_not_fine_tune_and_too_small_budgets(tmp_path):
    from sb3_active.errors import BudgetError, LineageError

    with pytest.raises(LineageError, match="rule 'best' does not fine-tune"):
        ActiveO2O(make_models(), env=pendulum, rule="best", evaluate_pretrained=True, run_dir=tmp_path / "a")
    selector = ActiveO2O(make_models(), env=pendulum, rule="fta", train_steps=TRAIN, eval_steps=EVAL,
                         evaluate_pretrained=True, run_dir=tmp_path / "b")
    with pytest.raises(BudgetError, match="after the 3 pretrained evaluations is too small"):
        selector.learn(K * EVAL + (K - 1) * (TRAIN + EVAL))
    assert selector.ledger is None
    selector.close()


class _CrashOnStep(gym.Wrapper):
    """Raises KeyboardInterrupt (as a kill would) on the ``crash_at``-th step over every instance, then never."""

    steps = 0
    crash_at: int | None = None

    def step(self, action):
        cls = type(self)
        cls.steps += 1
        if cls.crash_at is not None and cls.steps == cls.crash_at:
            cls.crash_at = None
            raise KeyboardInterrupt
        return self.env.step(action)


def crashing_eval_env() -> gym.Env:
    from sb3_active.data.envs import FixedResetSeed

    return _CrashOnStep(FixedResetSeed(pendulum(), 0))


def plain_eval_env() -> gym.Env:
    from sb3_active.data.envs import FixedResetSeed

    return FixedResetSeed(pendulum(), 0)


@pytest.mark.parametrize("charge_lost", [True, False])
def test_evaluate_pretrained_survives_a_crash_in_the_middle_of_a_pretrained_evaluation(bank, tmp_path, charge_lost):
    """Killed 10 steps into lineage 1's π⁰ evaluation: on resume π⁰ of lineage 1 is evaluated again; the lost
    transitions are charged once (one fine-tuning iteration fewer) or, with charge_lost=False, the run is the
    uninterrupted one, equal to the replay."""
    n = N - 1
    budget = K * EVAL + n * (TRAIN + EVAL)
    kwargs = {"rule": "active", "window": 3, "train_steps": TRAIN, "eval_steps": EVAL, "seed": SEED,
              "pseudo_value": bank.pseudo_value}
    _CrashOnStep.steps, _CrashOnStep.crash_at = 0, EVAL + 10
    first = ActiveO2O(make_models(), env=pendulum, eval_env=crashing_eval_env, run_dir=tmp_path / "run",
                      evaluate_pretrained=True, **kwargs)
    with pytest.raises(KeyboardInterrupt):
        first.learn(budget)
    first.close()
    assert (tmp_path / "run" / "inflight.json").exists()
    again = ActiveO2O.load(tmp_path / "run", env=pendulum, eval_env=plain_eval_env, charge_lost=charge_lost)
    again.learn(budget)
    history, ledger, state = again.history, again.ledger, again.manager.state
    assert [(h["lineage"], h["iteration"]) for h in history[:K]] == [(i, 0) for i in range(K)]
    assert state.pretrained_values == [float(v) for v in bank.values[:, 0]]
    for h in history:
        assert h["value"] == bank.values[h["lineage"], h["iteration"]]
    assert ledger.spent <= budget
    if charge_lost:
        assert ledger.total("lost") == 9  # the 9 steps taken before the 10th raised (an exact journal)
        assert state.n_iterations == n - 1 and state.iterations_spent == n - 1
    else:
        outcome = replay("active", bank, n_iterations=n, seed=SEED, evaluate_pretrained=True)
        assert [h["lineage"] for h in history] == outcome.choices
        assert ledger.spent == outcome.transitions_spent == budget
    again.close()


# ------------------------------------------------------------------------------------------ torch threads
def test_learn_runs_on_one_torch_thread_unless_the_program_chose_and_restores_the_count(tmp_path, monkeypatch):
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_active import threads

    class Threads(BaseCallback):
        def __init__(self, fail: bool = False) -> None:
            super().__init__()
            self.fail = fail
            self.seen: set[int] = set()

        def _on_step(self) -> bool:
            self.seen.add(torch.get_num_threads())
            if self.fail:
                raise RuntimeError("a callback failed")
            return True

    def learn(name: str, callback: Threads) -> set[int]:
        run = ActiveO2O(
            make_models(1), env=pendulum, rule="fta", train_steps=TRAIN, eval_steps=EVAL,
            run_dir=tmp_path / name, pseudo_value=-1000.0, seed=0,
        )
        try:
            run.learn(TRAIN + EVAL, callback=callback)
            return run.callbacks["0_sac"][0].seen
        finally:
            run.close()

    for name in threads.THREAD_VARIABLES:  # the test session sets OMP_NUM_THREADS=1 (conftest)
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(threads, "_CHOSEN", False)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        monkeypatch.setattr(threads, "_COUNT_AT_IMPORT", 2)  # torch's own count: nobody chose it
        assert learn("default", Threads()) == {1}
        assert torch.get_num_threads() == 2  # set back
        with pytest.raises(RuntimeError, match="a callback failed"):
            learn("raises", Threads(fail=True))
        assert torch.get_num_threads() == 2  # set back when learn raises too
        torch.set_num_threads(3)  # the program's own torch.set_num_threads: kept
        assert learn("torch", Threads()) == {3} and torch.get_num_threads() == 3
        threads.set_torch_threads(2)  # sb3_active's knob, even at torch's own count: kept
        assert learn("knob", Threads()) == {2} and torch.get_num_threads() == 2
        monkeypatch.setattr(threads, "_CHOSEN", False)
        monkeypatch.setenv("OMP_NUM_THREADS", "2")  # chosen through the environment: kept
        assert learn("env", Threads()) == {2}
    finally:
        torch.set_num_threads(previous)
