"""SB3 habits in the online stage: schedules over a lineage's life, ``learn(callback=...)``, callbacks that
stop an iteration, env-stepping callbacks refused, per-lineage callback copies, a user's own logger, HER
candidates refused, and the TensorBoard custom-scalars layout read back."""

from __future__ import annotations

import functools
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.logger import configure

from sb3_active import ActiveO2O
from sb3_active.callbacks import SelectionCallback
from sb3_active.callbacks.schedule import life_progress_remaining
from sb3_active.data import OfflineData
from sb3_active.errors import CallbackError, LineageError, SB3ActiveError
from sb3_active.offline import pretrain

TRAIN, EVAL = 40, 50
LR = 1e-3


def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=50)


def sac(seed: int = 0, **kwargs) -> SAC:
    kwargs = {
        "policy_kwargs": {"net_arch": [8]},
        "learning_starts": 0,
        "batch_size": 16,
        "buffer_size": 2000,
        "seed": seed,
        "device": "cpu",
        **kwargs,
    }
    return SAC("MlpPolicy", pendulum(), **kwargs)


def selector(models, tmp_path, **kwargs) -> ActiveO2O:
    kwargs = {
        "env": pendulum,
        "rule": "fta",
        "train_steps": TRAIN,
        "eval_steps": EVAL,
        "run_dir": tmp_path / "run",
        "pseudo_value": -1000.0,
        "seed": 0,
        **kwargs,
    }
    return ActiveO2O(models, **kwargs)


def pendulum_data(n: int = 200) -> OfflineData:
    env = pendulum()
    rng = np.random.default_rng(0)
    obs, acts, rews, nxt, ep = [], [], [], [], []
    o, _ = env.reset(seed=0)
    episode = 0
    for _ in range(n):
        a = rng.uniform(-2, 2, (1,)).astype(np.float32)
        o2, r, term, trunc, _ = env.step(a)
        obs.append(o), acts.append(a), rews.append(r), nxt.append(o2), ep.append(episode)
        o = o2
        if term or trunc:
            o, _ = env.reset()
            episode += 1
    return OfflineData(
        observations=np.array(obs, np.float32),
        actions=np.array(acts, np.float32),
        rewards=np.array(rews),
        next_observations=np.array(nxt, np.float32),
        terminations=np.zeros(n),
        truncations=np.zeros(n),
        episode_ids=np.array(ep),
        observation_space=env.observation_space,
        action_space=env.action_space,
        dataset_id="test/pendulum-random-v0",
    )


class LearningRates(SelectionCallback):
    """The actor optimizer's learning rate after each iteration (set by the iteration's last ``train``)."""

    def __init__(self) -> None:
        self.rates: list[tuple[int, float]] = []

    def on_iteration_end(self, run, record) -> None:
        model = run.lineages[record["lineage"]].model
        self.rates.append((record["iteration"], model.actor.optimizer.param_groups[0]["lr"]))


# ------------------------------------------------------------------------------------------ schedules
def test_lin_schedule_runs_once_over_pretraining_and_fine_tuning(tmp_path):
    n_iterations, pretrain_steps = 3, 60
    life = pretrain_steps + n_iterations * TRAIN
    model = sac(learning_rate=lambda p: LR * p)  # what the zoo's lin_1e-3 is
    data = pendulum_data()  # the buffer views it by weak reference: keep it alive
    pretrain(model, data, pretrain_steps, log_interval=20, schedule_steps=life)
    # a stock SAC with a schedule pretrains one train() call per gradient step: the last one ran at progress
    # 1 - (P - 1) / L, the first part of the lineage's schedule, not its end
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(
        LR * (1 - (pretrain_steps - 1) / life)
    )
    rates = LearningRates()
    run = selector([model], tmp_path, callbacks=[rates])
    run.learn(n_iterations * (TRAIN + EVAL))
    for iteration, lr in rates.rates:  # f = iteration · TRAIN at the iteration's last update
        expected = LR * life_progress_remaining(pretrain_steps, iteration * TRAIN, n_iterations * TRAIN)
        assert lr == pytest.approx(expected), (iteration, lr, expected)
    assert [it for it, _ in rates.rates] == [1, 2, 3]
    assert rates.rates[-1][1] == pytest.approx(0.0, abs=1e-12)  # the lineage's whole life ends the schedule
    assert rates.rates[0][1] > 0.5 * LR * (
        1 - pretrain_steps / life
    )  # not restarted and decayed per iteration


def test_schedule_progress_survives_resume(tmp_path):
    """A resumed lineage continues its schedule where it stopped (f comes from the run dir)."""
    n_iterations = 4
    model = sac(learning_rate=lambda p: LR * p)
    run = selector([model], tmp_path)
    run.manager.run(n_iterations * (TRAIN + EVAL))
    assert run.lineages[0].fine_tuned_steps == n_iterations * TRAIN
    run.close()
    again = ActiveO2O.load(tmp_path / "run")
    assert again.lineages[0].fine_tuned_steps == n_iterations * TRAIN
    assert again.lineages[0].model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)
    again.close()


# ------------------------------------------------------------------------------------------ callbacks
@pytest.mark.parametrize("form", ["single", "list", "callbacklist"])
def test_learn_accepts_callbacks_like_sb3_and_copies_them_per_lineage(tmp_path, form):
    ckpt = tmp_path / "ckpt"
    checkpoint = CheckpointCallback(save_freq=TRAIN, save_path=str(ckpt), name_prefix="m")
    callback = {"single": checkpoint, "list": [checkpoint], "callbacklist": CallbackList([checkpoint])}[form]
    run = selector({"a": sac(0), "b": sac(1)}, tmp_path)
    run.learn(4 * (TRAIN + EVAL), callback=callback)
    # both lineages reach num_timesteps 40 and 80: without per-lineage folders their files would collide
    for name in ("a", "b"):
        files = sorted(p.name for p in (ckpt / name).iterdir())
        assert files == [f"m_{TRAIN}_steps.zip", f"m_{2 * TRAIN}_steps.zip"], files
    assert not list(ckpt.glob("*.zip"))
    assert checkpoint.n_calls == 0  # the user's object is a template: each lineage ran its own copy
    run.close()


class Steps(BaseCallback):
    """Counts the transitions it saw and keeps the model it trained with (what a user reads after learn)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[int] = []

    def _on_step(self) -> bool:
        self.seen.append(self.num_timesteps)
        return True


def test_the_per_lineage_copies_are_selector_callbacks(tmp_path):
    mine = Steps()
    checkpoint = CheckpointCallback(save_freq=TRAIN, save_path=str(tmp_path / "ckpt"))
    run = selector({"a": sac(0), "b": sac(1)}, tmp_path, callbacks=[checkpoint])
    assert run.callbacks == {"a": [], "b": []}  # nothing copied before learn
    run.learn(4 * (TRAIN + EVAL), callback=mine)
    assert mine.seen == [] and mine.n_calls == 0  # the object given is a template: it holds nothing
    assert sorted(run.callbacks) == ["a", "b"]
    for name, lineage in zip(("a", "b"), run.lineages):
        own_checkpoint, own = run.callbacks[name]  # the order given: ActiveO2O's, then learn's
        assert type(own_checkpoint) is CheckpointCallback and type(own) is Steps
        assert own is not mine and own.model is lineage.model
        # fta: two iterations of TRAIN transitions each on every lineage
        assert own.seen == list(range(1, 2 * TRAIN + 1)) and own_checkpoint.n_calls == 2 * TRAIN
    assert run.callbacks["a"][1] is not run.callbacks["b"][1]
    run.close()


def test_learn_accepts_a_mapping_of_callbacks_per_lineage(tmp_path):
    ckpt = tmp_path / "ckpt"
    everyone = CheckpointCallback(save_freq=TRAIN, save_path=str(ckpt / "all"), name_prefix="m")
    only_b = CheckpointCallback(save_freq=TRAIN, save_path=str(ckpt / "own"), name_prefix="m")
    run = selector({"a": sac(0), "b": sac(1)}, tmp_path, callbacks=[everyone])
    with pytest.raises(CallbackError, match=r"lineage names this run does not have: \['c'\]"):
        run.learn(4 * (TRAIN + EVAL), callback={"c": only_b})
    with pytest.raises(CallbackError, match="under lineage 'b' is a SelectionCallback"):
        run.learn(4 * (TRAIN + EVAL), callback={"b": SelectionCallback()})
    assert run.ledger is None  # refused before anything was spent
    run.learn(4 * (TRAIN + EVAL), callback={"b": [only_b]})
    assert sorted(p.name for p in (ckpt / "all").iterdir()) == ["a", "b"]  # run-wide callbacks: every lineage
    assert [p.name for p in (ckpt / "own").iterdir()] == ["b"]  # the mapped one: lineage b only
    assert sorted(p.name for p in (ckpt / "own" / "b").iterdir()) == [f"m_{TRAIN}_steps.zip", f"m_{2 * TRAIN}_steps.zip"]
    run.close()


def test_stop_training_callback_ends_the_iteration_early_and_charges_what_was_spent(tmp_path):
    n_iterations, train = 3, 120  # an episode is 50 steps: every iteration stops after 50 transitions
    run = selector([sac()], tmp_path, train_steps=train)
    with pytest.warns(UserWarning, match=r"stopped 3 of 3 iterations early \(210 fine-tuning transitions fewer"):
        run.learn(n_iterations * (train + EVAL), callback=StopTrainingOnMaxEpisodes(max_episodes=1))
    history = run.history
    assert len(history) == n_iterations  # every iteration was evaluated and recorded
    # max_episodes bounds each iteration (one learn() call): SB3's count would span them all and stop every
    # later iteration after one transition
    assert [h["train_transitions"] for h in history] == [50, 50, 50]
    assert all(h["stopped_early"] for h in history)
    ledger = run.ledger
    assert ledger.counts["train"] == [150] and ledger.counts["eval"] == [n_iterations * EVAL]
    assert run.lineages[0].model.num_timesteps == 150
    assert run.callbacks["0_sac"][0].n_episodes == 1  # the last iteration's count
    # SB3 does not store the transition on which a callback stopped it
    assert run.lineages[0].model.replay_buffer.size() == 3 * 49
    assert all(np.isfinite(h["value"]) for h in history)
    run.close()
    again = ActiveO2O.load(tmp_path / "run")  # the run dir's buffer rows match what was stored
    assert again.lineages[0].model.replay_buffer.size() == 3 * 49
    again.close()


def test_no_warning_when_no_callback_stops_an_iteration(tmp_path):
    run = selector([sac()], tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        run.learn(2 * (TRAIN + EVAL) + 7, callback=StopTrainingOnMaxEpisodes(max_episodes=5))  # never reached
    assert not any(h["stopped_early"] for h in run.history)
    run.close()


@pytest.mark.parametrize(
    "make",
    [
        lambda: StopTrainingOnRewardThreshold(reward_threshold=-100.0),
        lambda: StopTrainingOnNoModelImprovement(max_no_improvement_evals=2),
        lambda: CallbackList([CheckpointCallback(10, "ckpt"), StopTrainingOnRewardThreshold(-100.0)]),
    ],
    ids=["reward-threshold", "no-improvement", "in-a-callbacklist"],
)
def test_callbacks_that_need_an_eval_callback_parent_are_refused_before_anything_is_spent(tmp_path, make):
    message = r"works only as an EvalCallback's callback.*Fix: drop it"
    with pytest.raises(CallbackError, match=message):
        selector([sac()], tmp_path, callbacks=[make()])
    run = selector([sac()], tmp_path / "second")
    with pytest.raises(CallbackError, match=message):  # SB3 would assert inside the first iteration
        run.learn(2 * (TRAIN + EVAL), callback=make())
    assert run.ledger is None and not (tmp_path / "second" / "run" / "state.json").exists()
    run.close()


class Hoarder(BaseCallback):
    """Keeps an env where the old check (direct attributes only) did not look, and would step it."""

    def __init__(self, where: str) -> None:
        super().__init__()
        env = pendulum()
        self.steps = 0
        if where == "list":
            self.envs = [None, env]
        elif where == "dict":
            self.store = {"probe": {"eval": env}}
        elif where == "object":
            self.helper = type("Helper", (), {})()
            self.helper.env = env
        elif where == "partial":
            self.step = functools.partial(env.step)
        elif where == "closure":
            self.step = lambda action: env.step(action)
        elif where == "cycle":
            loop: list = []
            loop.append(loop)
            self.loop = [loop, (env,)]

    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize(
    "where, path",
    [
        ("list", r"envs\[1\]="),
        ("dict", r"store\['probe'\]\['eval'\]="),
        ("object", r"helper\.env="),
        ("partial", r"step\.func\.__self__="),
        ("closure", r"step\.<closure env>="),
        ("cycle", r"loop\[1\]\[0\]="),
    ],
)
def test_callbacks_holding_an_env_in_containers_are_refused_before_anything_is_spent(tmp_path, where, path):
    with pytest.raises(CallbackError, match=rf"Hoarder steps an env of its own \({path}.*not be charged"):
        selector([sac()], tmp_path, callbacks=[Hoarder(where)])
    run = selector([sac()], tmp_path / "second")
    nested = CallbackList([CheckpointCallback(10, str(tmp_path)), {"box": [Hoarder(where)]}.get("box")[0]])
    with pytest.raises(CallbackError, match=rf"Hoarder steps an env of its own \({path}"):
        run.learn(2 * (TRAIN + EVAL), callback=nested)
    assert run.ledger is None and not (tmp_path / "second" / "run" / "state.json").exists()
    run.close()


class Keeper(BaseCallback):
    """Holds a callback in a dict (checked as a callback of its own) and harmless data, cycles included."""

    def __init__(self, inner: BaseCallback) -> None:
        super().__init__()
        self.by_name = {"inner": inner}
        self.data = {"values": np.zeros(3), "rows": [[1, 2.0, "x"]], "kind": float}
        self.data["self"] = self.data

    def _on_step(self) -> bool:
        return True


def test_the_env_search_checks_callbacks_it_finds_and_accepts_harmless_data(tmp_path):
    with pytest.raises(CallbackError, match=r"Hoarder steps an env of its own \(envs\[1\]="):
        selector([sac()], tmp_path, callbacks=[Keeper(Hoarder("list"))])
    run = selector([sac()], tmp_path / "second", callbacks=[Keeper(Steps())])
    run.learn(2 * (TRAIN + EVAL))
    keeper = run.callbacks["0_sac"][0]
    assert keeper.n_calls == 2 * TRAIN and keeper.data["self"] is keeper.data  # copied, cycle and all
    run.close()


def test_env_stepping_callbacks_are_refused_before_anything_is_spent(tmp_path):
    evaluation = EvalCallback(pendulum(), eval_freq=10, n_eval_episodes=1, best_model_save_path=str(tmp_path))
    with pytest.raises(CallbackError, match="EvalCallback steps an env of its own"):
        selector([sac()], tmp_path, callbacks=[evaluation])
    run = selector([sac()], tmp_path / "second")
    with pytest.raises(CallbackError, match="not be charged to the budget"):
        run.learn(
            2 * (TRAIN + EVAL), callback=CallbackList([CheckpointCallback(10, str(tmp_path)), evaluation])
        )
    assert run.ledger is None and not (tmp_path / "second" / "run" / "state.json").exists()
    run.close()


def test_users_logger_is_kept_with_tensorboard_log(tmp_path):
    model = sac()
    mine = configure(str(tmp_path / "mine"), ["csv"])
    model.set_logger(mine)
    run = selector([model], tmp_path, tensorboard_log=tmp_path / "tb")
    with pytest.warns(UserWarning, match="tensorboard_log keeps it"):
        run.learn(2 * (TRAIN + EVAL))
    assert model.logger is mine
    # the model's own training records went to it, dumped at the end of each iteration
    assert "train/actor_loss" in (tmp_path / "mine" / "progress.csv").read_text().splitlines()[0].split(",")
    assert not (tmp_path / "tb" / "lineages").exists()
    run.close()
    mine.close()


# ------------------------------------------------------------------------------------------ HER
class ReachGoal(gym.Env):
    """A tiny goal-conditioned task: move a point towards a goal (Dict observations, compute_reward)."""

    observation_space = spaces.Dict(
        {
            "observation": spaces.Box(-1, 1, (2,), np.float32),
            "achieved_goal": spaces.Box(-1, 1, (2,), np.float32),
            "desired_goal": spaces.Box(-1, 1, (2,), np.float32),
        }
    )
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = np.zeros(2, np.float32)
        self.goal = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def _obs(self):
        return {
            "observation": self.pos.copy(),
            "achieved_goal": self.pos.copy(),
            "desired_goal": self.goal.copy(),
        }

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -(np.linalg.norm(achieved_goal - desired_goal, axis=-1) > 0.1).astype(np.float32)

    def step(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.asarray(action, np.float32), -1, 1)
        self.t += 1
        reward = float(self.compute_reward(self.pos, self.goal, {}))
        return self._obs(), reward, False, self.t >= 20, {}


def test_her_candidates_are_refused_before_anything_is_spent(tmp_path):
    from stable_baselines3 import HerReplayBuffer

    model = SAC(
        "MultiInputPolicy",
        ReachGoal(),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 2},
        learning_starts=0,
        batch_size=16,
        policy_kwargs={"net_arch": [8]},
        seed=0,
    )
    with pytest.raises(LineageError, match="HerReplayBuffer.*Nothing was spent"):
        ActiveO2O([model], env=ReachGoal, train_steps=20, eval_steps=20, run_dir=tmp_path / "run")
    assert not (tmp_path / "run" / "state.json").exists()


# ------------------------------------------------------------------------------------------ TensorBoard
def test_tensorboard_layout_and_pretrained_values_read_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.custom_scalar import layout_pb2

    from sb3_active.callbacks.tensorboard import LAYOUT_CATEGORY

    run = selector({"a": sac(0), "b": sac(1)}, tmp_path, tensorboard_log=tmp_path / "tb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run.learn(4 * (TRAIN + EVAL))
    tb = tmp_path / "tb"
    manager = EventAccumulator(str(tb / "manager"), size_guidance={"tensors": 0})
    manager.Reload()
    assert "custom_scalars__config__" in manager.Tags()["tensors"]
    proto = manager.Tensors("custom_scalars__config__")[0].tensor_proto
    layout = layout_pb2.Layout.FromString(proto.string_val[0])
    (category,) = [c for c in layout.category if c.title == LAYOUT_CATEGORY]
    assert not category.closed
    charts = [list(chart.multiline.tag) for chart in category.chart]
    # first the result alone (one monotone curve: TensorBoard's outlier clipping cannot hide it behind the
    # other lineages' values), then every lineage's values with π⁰ marked, then how often each was chosen
    assert charts[:3] == [
        [r"^selection/best_value$"],
        [r"^selection/value$", r"^selection/pretrained_value$"],
        [r"^selection/times_chosen$"],
    ]
    assert not any("chosen_lineage" in tag for tags in charts for tag in tags)  # an index that smoothing blurs
    scalars = set(manager.Tags()["scalars"])
    assert {"selection/best_value", "selection/chosen_lineage", "selection/best_lineage"} <= scalars
    assert manager.Scalars("selection/pseudo_value")[0].value == -1000.0
    spent = [h["transitions_spent"] for h in run.history]
    best = manager.Scalars("selection/best_value")
    assert [e.step for e in best] == spent
    np.testing.assert_allclose([e.value for e in best], [h["best_value"] for h in run.history], rtol=1e-6)
    # one line of text per iteration names the lineage chosen and the best so far
    lines = [e.tensor_proto.string_val[0].decode() for e in manager.Tensors("selection/choices/text_summary")]
    assert len(lines) == len(run.history)
    last = run.history[-1]
    assert f"**{last['name']}** (lineage {last['lineage']}), its iteration {last['iteration']}" in lines[-1]
    assert f"best so far {last['best_value']:.4g}: **{run.lineages[last['best_lineage']].name}**" in lines[-1]
    for i, lineage in enumerate(run.lineages):
        acc = EventAccumulator(str(tb / "selection" / lineage.dirname))
        acc.Reload()
        events = acc.Scalars("selection/value")
        # iteration 0 at x = 0 (fta never evaluates π⁰: the pseudo-estimate v_R), then each iteration's
        assert (events[0].step, events[0].value) == (0, -1000.0)
        mine = [h for h in run.history if h["lineage"] == i]
        assert [e.step for e in events[1:]] == [h["transitions_spent"] for h in mine]
        np.testing.assert_allclose([e.value for e in events[1:]], [h["value"] for h in mine], rtol=1e-6)
        # every lineage gets a point after every iteration: the iterations the run spent on it so far
        chosen = acc.Scalars("selection/times_chosen")
        assert [(e.step, e.value) for e in chosen] == [(0, 0)] + [
            (h["transitions_spent"], sum(g["lineage"] == i for g in run.history[: k + 1]))
            for k, h in enumerate(run.history)
        ]
        assert "selection/pretrained_value" not in acc.Tags()["scalars"]  # fta never evaluates π⁰
    run.close()


class _DieAfterCommit(SelectionCallback):
    """Raises in ``on_iteration_end`` of record ``at``: that record is committed, but the TensorBoard writer
    (called after the user's callbacks) never sees it, as after a kill between commit and write."""

    def __init__(self, at: int) -> None:
        self.at = at
        self.seen = 0

    def on_iteration_end(self, run, record) -> None:
        self.seen += 1
        if self.seen == self.at:
            raise KeyboardInterrupt("killed between commit and TensorBoard write")


def _values(tb, run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = {}
    for lineage in run.lineages:
        acc = EventAccumulator(str(tb / "selection" / lineage.dirname))
        acc.Reload()
        out[lineage.name] = [(e.step, e.value) for e in acc.Scalars("selection/value")]
    manager = EventAccumulator(str(tb / "manager"))
    manager.Reload()
    budget = {tag: [(e.step, e.value) for e in manager.Scalars(tag)] for tag in ("budget/spent", "budget/train")}
    return out, budget


def test_tensorboard_catches_up_a_record_committed_before_a_kill(tmp_path):
    budget = 5 * (TRAIN + EVAL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        whole = selector({"a": sac(0), "b": sac(1)}, tmp_path / "whole", tensorboard_log=tmp_path / "tb_whole")
        whole.learn(budget)
        whole.close()
        cut = selector(
            {"a": sac(0), "b": sac(1)}, tmp_path / "cut", tensorboard_log=tmp_path / "tb_cut",
            callbacks=[_DieAfterCommit(at=3)],
        )
        with pytest.raises(KeyboardInterrupt):
            cut.learn(budget)
        assert len(cut.history) == 3  # committed, but its points were never written
        cut.close()
        values, _ = _values(tmp_path / "tb_cut", cut)
        assert sum(len(v) - 1 for v in values.values()) == 2
        resumed = ActiveO2O.load(tmp_path / "cut" / "run", env=pendulum)
        resumed.learn(budget)
        resumed.close()
    assert [h["value"] for h in resumed.history] == [h["value"] for h in whole.history]
    # every record has its points exactly once, at the same x and value as in the uninterrupted run
    assert _values(tmp_path / "tb_cut", resumed) == _values(tmp_path / "tb_whole", whole)
    # a log dir given only on resume gets the whole history
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        late = ActiveO2O.load(tmp_path / "cut" / "run", env=pendulum, tensorboard_log=tmp_path / "tb_late")
        late.learn(budget)  # complete already: trains nothing, writes the history
        late.close()
    assert _values(tmp_path / "tb_late", late) == _values(tmp_path / "tb_whole", whole)
    # a corrupt count is one error naming the file and the fix
    (tmp_path / "tb_late" / "manager" / "records_written.json").write_text('{"records": "many"}')
    again = ActiveO2O.load(tmp_path / "cut" / "run", env=pendulum, tensorboard_log=tmp_path / "tb_late")
    with pytest.raises(SB3ActiveError, match=r"records_written\.json.*corrupt.*Fix: delete it"):
        again.learn(budget)
    again.close()
    # garbled bytes too (a plain ValueError traceback on the command line: benchmarks/faults.py)
    (tmp_path / "tb_late" / "manager" / "records_written.json").write_bytes(b"\x00\xff garbage")
    again = ActiveO2O.load(tmp_path / "cut" / "run", env=pendulum, tensorboard_log=tmp_path / "tb_late")
    with pytest.raises(SB3ActiveError, match=r"records_written\.json.*cannot be read as JSON.*Fix: delete it"):
        again.learn(budget)
    again.close()


def test_a_models_own_tensorboard_log_gets_one_run_per_lineage(tmp_path):
    """SB3 names a model's TB run after its class ("SAC_0"): two SAC lineages would share one run. Each lineage
    writes its own, continued over its iterations (x: the lineage's num_timesteps), with a point per iteration."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    own = tmp_path / "own"
    models = {name: sac(i, tensorboard_log=str(own)) for i, name in enumerate(("a", "b"))}
    run = selector(models, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run.learn(6 * (TRAIN + EVAL))
    assert sorted(p.name for p in own.iterdir()) == [f"{lineage.dirname}_0" for lineage in run.lineages]
    for i, lineage in enumerate(run.lineages):
        acc = EventAccumulator(str(own / f"{lineage.dirname}_0"))
        acc.Reload()
        # fta: three iterations each, all in this one run; iterations shorter than SB3's log_interval episodes
        # never reach its dump, so each iteration's train/* values are dumped at its end
        assert lineage.model.num_timesteps == 3 * TRAIN
        assert [e.step for e in acc.Scalars("train/actor_loss")] == [TRAIN, 2 * TRAIN, 3 * TRAIN]
    run.close()


def test_the_run_callbacks_see_has_one_name_for_evaluate_pretrained():
    """The manager says whether the run evaluates every π⁰ first by one name, ``SelectionRun``'s
    ``evaluates_pretrained`` (what a ``SelectionCallback`` reads): the option keeps its own name
    (``evaluate_pretrained=True``, the ``config.json`` key), and no second property reads as that command."""
    import inspect

    from sb3_active.callbacks.selection import SelectionRun
    from sb3_active.online.manager import ActiveSelectionManager

    members = [name for name, _ in inspect.getmembers(SelectionRun) if not name.startswith("_")]
    assert "evaluates_pretrained" in members
    assert isinstance(inspect.getattr_static(ActiveSelectionManager, "evaluates_pretrained"), property)
    assert not hasattr(ActiveSelectionManager, "evaluate_pretrained")
    manager = ActiveSelectionManager.__new__(ActiveSelectionManager)
    manager.config = {"evaluate_pretrained": True}
    assert manager.evaluates_pretrained is True
    manager.config = {}  # runs made without the option: the key is absent
    assert manager.evaluates_pretrained is False
