"""One lineage of the online stage: a model, its own envs, replay buffer and RNG streams.

A *lineage* i is the sequence π⁰ⁱ (pretrained), π¹ⁱ, π²ⁱ, … where π^{t+1} is π^t
after one fine-tuning iteration (docs/selection.md, "The algorithm"). Lineages never share data or weights,
and — what makes a live run replay exactly on a curve bank — a lineage's
trajectory does not depend on when, or between which other lineages, its
iterations run:

* it owns its training env (a 1-env ``DummyVecEnv`` over ``Monitor(env_factory())``),
  its evaluation env and its replay buffer;
* its RNG streams — torch, numpy's global generator (SB3's replay sampling and
  action noise), python ``random`` and the model's action space (SB3's warm-up
  actions) — are restored before each of its iterations and saved after it, and
  the caller's own streams are put back afterwards;
* every iteration starts a fresh training episode, the reset seeded from
  ``(seed, lineage, iteration)``, so an iteration resumed from disk starts exactly
  like one run in memory (an episode cut by the iteration boundary is truncated,
  never marked terminal: its last transition keeps its real next observation);
  with ``train_freq=(1, "episode")`` the cut is an episode end SB3 sees
  (:class:`IterationBoundary`), so SB3 trains after it as after every episode and
  the iteration takes exactly ``train_steps`` transitions;
* ``learning_starts`` keeps SB3's meaning over the lineage's whole online life:
  ``num_timesteps`` carries over from one iteration to the next, so the iterations
  before it collect (random actions, charged) without gradient steps;
* every evaluation runs in its own RNG context, seeded from
  ``(seed, lineage, iteration)``: evaluating π⁰ for a curve bank, or not, leaves
  the lineage's training streams untouched.

The rows each iteration adds to a lineage's replay buffer are saved beside its model
(:func:`save_buffer_rows`), so a resumed lineage has exactly the buffer it had.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_active.callbacks.budget import BudgetCallback, BudgetLedger
from sb3_active.callbacks.schedule import LineageProgressCallback
from sb3_active.callbacks.user import start_iteration
from sb3_active.errors import LineageError, RunDirError
from sb3_active.offline import set_offline_data
from sb3_active.online.checks import offline_data_of
from sb3_active.online.envs import EnvFactory, make_checked_env
from sb3_active.online.evaluation import Evaluation, EvaluationProtocol, run_evaluation
from sb3_active.online.rng import (
    KEY_EVAL,
    KEY_STREAMS,
    KEY_TRAIN_RESET,
    KEY_TRUE_EVAL,
    apply_rng,
    capture_rng,
    derive_seed,
    isolated_rng,
    seed_global_rng,
)
from sb3_active.storage import atomic_write, atomic_write_json, read_json_file

__all__ = [
    "Lineage",
    "filled_rows",
    "load_buffer_rows",
    "newest_rows",
    "safe_dirname",
    "save_buffer_rows",
    "save_model",
    "supports_row_snapshots",
]


def _buffer_arrays(buffer: Any) -> dict[str, Any]:
    """The per-row arrays of a replay buffer (leading dim ``buffer_size``, writeable), by attribute."""
    size = buffer.buffer_size

    def is_rows(v: Any) -> bool:
        return isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == size and v.flags.writeable

    return {
        key: value
        for key, value in vars(buffer).items()
        if is_rows(value) or (isinstance(value, dict) and value and all(is_rows(v) for v in value.values()))
    }


def _buffer_scalars(buffer: Any) -> dict[str, Any]:
    return {
        k: (v.item() if isinstance(v, np.generic) else v)
        for k, v in vars(buffer).items()
        if isinstance(v, (bool, int, float, str, np.integer, np.floating, np.bool_))
    }


def supports_row_snapshots(buffer: Any) -> bool:
    return isinstance(buffer, ReplayBuffer) and hasattr(buffer, "pos") and hasattr(buffer, "buffer_size")


def save_buffer_rows(buffer: Any, path: Path, rows: np.ndarray) -> None:
    """Write the buffer's ``rows`` (and its scalar attributes: ``pos``, ``full``, ...) to ``path`` (npz)."""
    payload: dict[str, np.ndarray] = {"__rows__": rows.astype(np.int64)}
    for key, value in _buffer_arrays(buffer).items():
        if isinstance(value, dict):
            for sub, arr in value.items():
                payload[f"{key}//{sub}"] = arr[rows]
        else:
            payload[key] = value[rows]
    payload["__scalars__"] = np.frombuffer(json.dumps(_buffer_scalars(buffer)).encode(), dtype=np.uint8)
    atomic_write(path, lambda f: np.savez(f, **payload))


def load_buffer_rows(buffer: Any, path: Path) -> None:
    """Apply a :func:`save_buffer_rows` file to ``buffer`` (rows written in place, scalars set)."""
    arrays = _buffer_arrays(buffer)
    with np.load(path) as payload:
        rows = payload["__rows__"]
        for key in payload.files:
            if key.startswith("__"):
                continue
            name, _, sub = key.partition("//")
            if name not in arrays:
                raise LineageError(
                    f"{path}: the replay buffer has no array '{name}'; it was saved by another buffer."
                )
            target = arrays[name][sub] if sub else arrays[name]
            target[rows] = payload[key]
        scalars = json.loads(payload["__scalars__"].tobytes().decode())
    for key, value in scalars.items():
        setattr(buffer, key, value)


def filled_rows(buffer: Any) -> np.ndarray:
    return np.arange(buffer.buffer_size if buffer.full else buffer.pos, dtype=np.int64)


def newest_rows(buffer: Any, n: int) -> np.ndarray:
    """Indices of the ``n`` rows written last (ring buffer, ``n_envs = 1``)."""
    n = min(int(n), buffer.buffer_size)
    return (buffer.pos - n + np.arange(n, dtype=np.int64)) % buffer.buffer_size


def save_model(model: BaseAlgorithm, path: Path) -> None:
    """``model.save`` (weights, optimizers, counters; no replay buffer), atomically."""
    atomic_write(path, lambda f: model.save(f))


def check_replay_buffer(model: Any, name: str) -> None:
    """Refuse a goal-conditioned (HER) candidate before anything is spent.

    ``HerReplayBuffer`` keeps episode bookkeeping (episode starts and lengths, written back over
    earlier rows when an episode ends) that an iteration boundary cuts in the middle, so neither
    the per-iteration buffer snapshots of a run dir nor a resume would hold the buffer the run
    had; loading its policies also needs the env. Rather than run the budget and fail at the end,
    the online stage refuses it.
    """
    from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

    buffer_class = getattr(model, "replay_buffer_class", None)
    her = isinstance(getattr(model, "replay_buffer", None), HerReplayBuffer) or (
        isinstance(buffer_class, type) and issubclass(buffer_class, HerReplayBuffer)
    )
    if her:
        raise LineageError(
            f"lineage '{name}' uses HerReplayBuffer (goal-conditioned HER). ActiveO2O cannot fine-tune it: HER's "
            "episode bookkeeping does not survive the iteration boundaries, the run dir's buffer snapshots and "
            "resume. Nothing was spent. Fix: use a plain replay buffer (replay_buffer_class=None, e.g. "
            "'MultiInputPolicy' on the Dict observations or a FlattenObservation wrapper), or fine-tune the HER "
            "model with model.learn() outside ActiveO2O."
        )


class IterationBoundary(gym.Wrapper):
    """Truncates the training episode at an iteration's last transition (``train_freq`` in episodes).

    SB3 collects a rollout of ``(1, "episode")`` until an episode ends, past any transition count.
    The lineage sets :attr:`steps_left` to the iteration's ``train_steps`` before each ``learn``:
    the step that reaches it ends the episode as truncated (never terminal: the transition keeps
    its real next observation and bootstraps), so SB3 trains after it, as after every episode, and
    ``learn`` ends with the iteration's slice.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        #: transitions left in the current iteration (``None``: no boundary)
        self.steps_left: int | None = None

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.steps_left is not None:
            self.steps_left -= 1
            if self.steps_left <= 0:
                truncated = truncated or not terminated
        return obs, reward, terminated, truncated, info


def trains_per_episode(model: Any) -> bool:
    """Whether the model's ``train_freq`` counts episodes (SB3's ``(n, "episode")``)."""
    freq = getattr(model, "train_freq", None)
    return getattr(freq, "unit", None) == TrainFrequencyUnit.EPISODE


def safe_dirname(index: int, name: str) -> str:
    """A folder name for lineage ``name``: the name itself if it is file-system safe, else ``<index>_<safe>``."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[:60]
    return safe if safe == name and not name.startswith(".") else f"{index:02d}_{safe.lstrip('.')}"


@dataclass
class IterationStart:
    """What :meth:`Lineage.begin_iteration` hands to :meth:`Lineage.end_iteration`."""

    num_timesteps: int
    rows_before: tuple[int, bool] | None
    #: the callbacks of the iteration's ``learn``: budget, life-progress schedule, the caller's
    callbacks: list[BaseCallback]


class Lineage:
    """One candidate's lineage: its model, env copies, replay buffer and RNG streams.

    :param model: the SB3 off-policy model (fine-tuned in place)
    :param index: the lineage's index ``i`` (part of its seeds)
    :param name: its name in logs and files
    :param env_factory: builds its training env
    :param eval_env_factory: builds its evaluation env
    :param protocol: the evaluation protocol
    :param seed: the run's seed; the lineage's streams derive from ``(seed, index)``
    :param offline_data: the model's ``OfflineData`` (re-attached after a reload, never pickled)
    :param log_interval: SB3 ``learn`` log interval (episodes)

    Learning-rate schedules run once over the lineage's life: ``pretrain_steps`` (the model's
    ``n_pretrain_steps``) and then :attr:`fine_tune_horizon` fine-tuning transitions (set by the
    manager to ``N · train_steps``); see ``sb3_active.callbacks.schedule``.
    """

    def __init__(
        self,
        model: OffPolicyAlgorithm,
        index: int,
        name: str,
        env_factory: EnvFactory,
        eval_env_factory: EnvFactory,
        protocol: EvaluationProtocol,
        seed: int = 0,
        offline_data: Any = None,
        log_interval: int = 4,
    ) -> None:
        self.model = model
        self.index = int(index)
        self.name = name
        self.dirname = safe_dirname(index, name)
        self.env_factory = env_factory
        self.eval_env_factory = eval_env_factory
        self.protocol = protocol
        self.seed = int(seed)
        self.offline_data = offline_data if offline_data is not None else offline_data_of(model)
        self.log_interval = log_interval
        check_replay_buffer(model, name)
        #: fine-tuning iterations done (the newest policy is π^iteration)
        self.iteration = 0
        #: training RNG streams as of the end of the last iteration (None: not started, seeded on first use)
        self.rng_state: dict[str, Any] | None = None
        #: rows the last iteration wrote into the replay buffer
        self.new_rows = 0
        #: fine-tuning transitions taken over the lineage's life (f of the schedules' progress)
        self.fine_tuned_steps = 0
        #: F_max: the most fine-tuning transitions the run could give this lineage (None: SB3's per-call progress)
        self.fine_tune_horizon: int | None = None
        #: pretraining gradient steps P (the model's ``n_pretrain_steps``; 0 if it was not pretrained here)
        self.pretrain_steps = int(getattr(model, "n_pretrain_steps", 0) or 0)
        #: whether a callback stopped the last iteration before its train_steps
        self.stopped_early = False
        #: the training env's episode cut at each iteration's end (``train_freq`` in episodes), else ``None``
        self.boundary: IterationBoundary | None = None

        def make_train_env() -> gym.Env:
            env = make_checked_env(env_factory, "env")
            if trains_per_episode(model):
                env = self.boundary = IterationBoundary(env)
            return Monitor(env)

        self.train_env = DummyVecEnv([make_train_env])
        self.eval_env = make_checked_env(eval_env_factory, "eval_env")
        self.model.set_env(self.train_env)
        self._true_eval_env: gym.Env | None = None

    # -------------------------------------------------------------------------------- one iteration
    def fine_tune(
        self, train_steps: int, ledger: BudgetLedger, callbacks: Sequence[BaseCallback] = ()
    ) -> int:
        """Fine-tune the newest policy on ``train_steps`` transitions charged to ``ledger``.

        A callback that stops training (``_on_step`` returning ``False``) ends the iteration
        early: the transitions taken are charged (they were), and :attr:`stopped_early` is set.

        :return: transitions taken (``train_steps``, or fewer when a callback stopped training)
        """
        model = self.model
        with isolated_rng():
            iteration = self.begin_iteration(train_steps, ledger, callbacks)
            model.learn(
                train_steps,
                callback=iteration.callbacks,
                log_interval=self.log_interval,
                reset_num_timesteps=False,
                # a model's own tensorboard_log: one TB run per lineage (<tensorboard_log>/<dirname>_0), not
                # every lineage of one class in one run named after the class's default (SB3's "SAC_0")
                tb_log_name=self.dirname,
                progress_bar=False,
            )
            self.rng_state = capture_rng(model.action_space)
        return self.end_iteration(iteration, train_steps)

    def begin_iteration(
        self, train_steps: int, ledger: BudgetLedger, callbacks: Sequence[BaseCallback] = ()
    ) -> IterationStart:
        """What an iteration does before SB3's ``learn``: its callbacks, its RNG streams put in place (the
        process-global ones: call it inside :func:`isolated_rng`), the seeded reset of its training env.

        :meth:`fine_tune` is ``begin_iteration``, ``model.learn(train_steps, callback=start.callbacks, ...)``,
        the streams captured into :attr:`rng_state`, then :meth:`end_iteration` (the stacked engine,
        ``sb3_active.online.lockstep``, runs the middle part for several lineages at once).
        """
        model = self.model
        buffer = model.replay_buffer
        rows_before = (int(buffer.pos), bool(buffer.full)) if supports_row_snapshots(buffer) else None
        budget_callback = BudgetCallback(ledger, self.index, slice_steps=train_steps)
        extra: list[BaseCallback] = []
        if self.fine_tune_horizon is not None:
            extra.append(
                LineageProgressCallback(self.pretrain_steps, self.fine_tuned_steps, self.fine_tune_horizon)
            )
            if hasattr(model, "fine_tune_horizon"):  # e.g. ReBRAC's BC decay over the planned fine-tuning
                model.fine_tune_horizon = self.fine_tune_horizon
        if self.rng_state is None:
            seed_global_rng(derive_seed(self.seed, self.index, KEY_STREAMS, 0))
            model.action_space.seed(derive_seed(self.seed, self.index, KEY_STREAMS, 1))
        else:
            apply_rng(self.rng_state, model.action_space)
        self.train_env.seed(derive_seed(self.seed, self.index, KEY_TRAIN_RESET, self.iteration))
        model._last_obs = None  # a fresh, seeded episode: same start in memory and after a reload
        start_iteration(callbacks)  # StopTrainingOnMaxEpisodes counts per iteration (callbacks.user)
        if self.boundary is not None:
            self.boundary.steps_left = train_steps
        return IterationStart(int(model.num_timesteps), rows_before, [budget_callback, *extra, *callbacks])

    def end_iteration(self, start: IterationStart, train_steps: int) -> int:
        """What an iteration does after SB3's ``learn`` (and after :attr:`rng_state` was captured): the log
        dump, the count of transitions taken and of rows written; returns the transitions taken."""
        model = self.model
        if self.boundary is not None:
            self.boundary.steps_left = None
        # SB3 dumps its logs only at the end of every log_interval-th episode, which an iteration shorter than
        # that never reaches: dump what this iteration recorded (train/*), one point per iteration at least
        logger = getattr(model, "_logger", None)
        if logger is not None and logger.name_to_value:
            logger.dump(step=model.num_timesteps)
        taken = model.num_timesteps - start.num_timesteps
        if not 0 < taken <= train_steps:
            raise RuntimeError(
                f"lineage '{self.name}' took {taken} transitions in an iteration of {train_steps}; "
                "this is a bug (n_envs must be 1, and train_freq (k, 'step') with k dividing train_steps or (1, 'episode'))."
            )
        self.stopped_early = taken < train_steps
        self.iteration += 1
        self.fine_tuned_steps += taken
        self.new_rows = taken if start.rows_before is None else self._rows_written(start.rows_before, taken)
        return taken

    def _rows_written(self, before: tuple[int, bool], taken: int) -> int:
        """Rows the iteration wrote: ``taken``, or one fewer when a callback stopped SB3 before it stored the last."""
        buffer = self.model.replay_buffer
        size = int(buffer.buffer_size)
        pos = int(buffer.pos)
        if size > 1 and (before[0] + taken) % size != pos and (before[0] + taken - 1) % size == pos:
            return taken - 1
        return taken

    def evaluate(self, ledger: BudgetLedger | None = None, iteration: int | None = None) -> Evaluation:
        """Evaluate the newest policy, in its own RNG context, charging ``ledger`` (``None``: not charged).

        :param iteration: the iteration index the evaluation seed derives from (default: the newest)
        """
        it = self.iteration if iteration is None else iteration
        charge = None if ledger is None else (lambda n: ledger.charge(self.index, "eval", n))
        with isolated_rng():
            eval_seed = derive_seed(self.seed, self.index, KEY_EVAL, it)
            seed_global_rng(eval_seed)
            result = run_evaluation(self.model, self.eval_env, self.protocol, eval_seed, charge)
        if result.partial:
            warnings.warn(
                f"lineage '{self.name}': no evaluation episode ended within eval_steps={self.protocol.eval_steps}, "
                "so its value is the return of an unfinished episode. Fix: raise eval_steps to the episode length "
                "or evaluate by eval_episodes.",
                stacklevel=2,
            )
        return result

    def evaluate_true(self, n_episodes: int, iteration: int | None = None) -> float:
        """A more accurate value for scoring curve banks: ``n_episodes`` episodes, not charged."""
        it = self.iteration if iteration is None else iteration
        if self._true_eval_env is None:
            self._true_eval_env = make_checked_env(self.eval_env_factory, "eval_env")
        protocol = EvaluationProtocol(eval_episodes=n_episodes, deterministic=self.protocol.deterministic)
        with isolated_rng():
            seed = derive_seed(self.seed, self.index, KEY_TRUE_EVAL, it)
            seed_global_rng(seed)
            return run_evaluation(self.model, self._true_eval_env, protocol, seed).value

    # ---------------------------------------------------------------------------------- persistence
    def save(self, folder: Path, keep_previous: bool = False) -> dict[str, Any]:
        """Write the lineage's state after its newest iteration into ``folder``; return its manifest.

        Files (``t`` = :attr:`iteration`): ``model_it<t>.zip`` (weights, optimizers, counters),
        ``rng_it<t>.json`` (training RNG streams), ``buffer_it<t>.npz`` (the rows iteration ``t``
        wrote into the replay buffer; ``t = 0``: every filled row). The manifest is what the
        manager commits; nothing here is visible to a resume before that commit.
        """
        folder = Path(folder)
        t = self.iteration
        save_model(self.model, folder / f"model_it{t}.zip")
        atomic_write_json(folder / f"rng_it{t}.json", {"iteration": t, "rng": self.rng_state})
        buffer = self.model.replay_buffer
        if supports_row_snapshots(buffer):
            rows = filled_rows(buffer) if t == 0 else newest_rows(buffer, self.new_rows)
            save_buffer_rows(buffer, folder / f"buffer_it{t}.npz", rows)
            buffer_file = f"buffer_it{t}.npz"
            buffer_mode = "rows"
        else:  # an unknown buffer type: SB3's own pickle of the whole buffer
            atomic_write(folder / f"buffer_it{t}.pkl", self.model.save_replay_buffer)
            buffer_file = f"buffer_it{t}.pkl"
            buffer_mode = "pickle"
        return {
            "name": self.name,
            "dirname": self.dirname,
            "iteration": t,
            "model": f"model_it{t}.zip",
            "rng": f"rng_it{t}.json",
            "buffer": buffer_file,
            "buffer_mode": buffer_mode,
            "num_timesteps": int(self.model.num_timesteps),
            "fine_tuned_steps": int(self.fine_tuned_steps),
        }

    @classmethod
    def restore(
        cls,
        folder: Path,
        manifest: Mapping[str, Any],
        model_class: type[BaseAlgorithm],
        index: int,
        env_factory: EnvFactory,
        eval_env_factory: EnvFactory,
        protocol: EvaluationProtocol,
        seed: int,
        offline_data: Any = None,
        device: str | th.device = "auto",
        log_interval: int = 4,
    ) -> Lineage:
        """Rebuild a lineage from the files a committed :meth:`save` manifest names."""
        folder = Path(folder)
        t = int(manifest["iteration"])
        with isolated_rng():  # building the model draws weights we then overwrite: keep the caller's streams
            model = model_class.load(folder / manifest["model"], env=None, device=device)
            if offline_data is not None:
                set_offline_data(model, offline_data)
        lineage = cls(
            model,
            index,
            manifest["name"],
            env_factory,
            eval_env_factory,
            protocol,
            seed,
            offline_data=offline_data,
            log_interval=log_interval,
        )
        lineage.iteration = t
        lineage.fine_tuned_steps = int(manifest.get("fine_tuned_steps", 0))
        lineage.rng_state = read_json_file(folder / manifest["rng"], f"RNG streams of lineage '{lineage.name}'",
                                           keys=("rng",))["rng"]
        # the buffer's mode is the one save() writes for this model's buffer, never state.json's word alone:
        # a 'pickle' manifest over a buffer that saves rows would unpickle a file the run never wrote
        written = "rows" if supports_row_snapshots(model.replay_buffer) else "pickle"
        if manifest["buffer_mode"] != written:
            raise RunDirError(
                f"'state.json' (the run's commit point) says lineage '{lineage.name}' saved its replay buffer as "
                f"{manifest['buffer_mode']!r}, but its model's {type(model.replay_buffer).__name__} is saved as "
                f"{written!r}: state.json was edited, and no {manifest['buffer']!r} is loaded. Fix: restore "
                "state.json from a backup, or start a new run_dir."
            )
        if manifest["buffer_mode"] == "rows":
            for k in range(t + 1):
                load_buffer_rows(model.replay_buffer, folder / f"buffer_it{k}.npz")
        else:
            model.load_replay_buffer(folder / manifest["buffer"])
            if offline_data is not None:
                set_offline_data(model, offline_data)
        if int(model.num_timesteps) != int(manifest["num_timesteps"]):
            raise LineageError(
                f"{folder}: model file and manifest disagree on num_timesteps; the run dir is corrupt."
            )
        return lineage

    def close(self) -> None:
        self.train_env.close()
        self.eval_env.close()
        if self._true_eval_env is not None:
            self._true_eval_env.close()
