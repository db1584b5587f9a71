"""What every offline algorithm shares: ``pretrain``, the offline data attachment,
observation normalisation, fast polyak updates, loss logging and save exclusions.

``OfflineAlgorithm`` is a mixin placed before the SB3 base class
(``class TD3BC(OfflineAlgorithm, TD3)``). A subclass implements one method,
``_gradient_step(batch) -> dict[str, Tensor]``, used both by ``pretrain`` (offline
batches) and by SB3's online ``train`` (batches in the fine-tuning mode).
"""

from __future__ import annotations

import pathlib
import time
from collections import defaultdict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, Self, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import configure_logger, update_learning_rate

try:  # SB3 >= 2.6
    from stable_baselines3.common.utils import FloatSchedule as _schedule
except ImportError:  # pragma: no cover - older SB3
    from stable_baselines3.common.utils import get_schedule_fn as _schedule

from sb3_active.data import OfflineData
from sb3_active.errors import DatasetError, PretrainError
from sb3_active.numbers import is_whole_number
from sb3_active.offline.buffers import OfflineReplayBuffer, OfflineReplaySamples

if TYPE_CHECKING:
    from sb3_active.offline.policies import ObservationNormalizer

SelfOffline = TypeVar("SelfOffline", bound="OfflineAlgorithm")
DataLike = OfflineData | str | pathlib.Path


def resolve_data(data: DataLike) -> OfflineData:
    """An ``OfflineData`` as is; a Minari id or path through ``sb3_active.data.load_dataset``."""
    if isinstance(data, OfflineData):
        return data
    if isinstance(data, (str, pathlib.Path)):
        from sb3_active.data import load_dataset

        return load_dataset(str(data))
    raise DatasetError(
        f"Expected an OfflineData or a Minari dataset id, got {type(data).__name__}. Fix: pass "
        "sb3_active.data.load_dataset(...) or a dataset id."
    )


def _check_pretrain_counts(gradient_steps: Any, log_interval: Any) -> None:
    """Refuse a ``gradient_steps`` that is not an integer >= 0 or a ``log_interval`` that is not one >= 1."""
    for label, value, low in (("gradient_steps", gradient_steps, 0), ("log_interval", log_interval, 1)):
        if not is_whole_number(value) or value < low:
            raise PretrainError(f"{label} must be an integer >= {low}, got {value!r}.")


class _LossHistory:
    """Loss tensors collected per step without a device sync; averaged at log time."""

    def __init__(self) -> None:
        self.values: dict[str, list[th.Tensor]] = defaultdict(list)

    def add(self, losses: dict[str, th.Tensor]) -> None:
        for key, value in losses.items():
            self.values[key].append(value)

    def means(self) -> dict[str, float]:
        out = {key: float(th.stack(vals).mean()) for key, vals in self.values.items() if vals}
        self.values.clear()
        return out


class OfflineAlgorithm:
    """Mixin giving an SB3 off-policy algorithm offline pretraining and O2O fine-tuning.

    Hyperparameters it adds (set by the subclass constructors):

    * ``offline_sampling``: fine-tuning data, ``"union"`` (offline data kept in the
      buffer), ``"mixed"`` (``online_fraction`` online rows per batch) or ``"online"``;
    * ``online_fraction``: see above (Cal-QL: 0.5);
    * ``mixed_min_online``: ``"mixed"`` batches hold no online row before the online
      buffer holds a finished episode or this many transitions (default 1000);
    * ``normalize_observations``: normalise observations with the dataset's mean/std,
      inside training and ``predict`` (saved with the model).
    """

    # per-algorithm: which extras the batches need
    _needs_returns_to_go: ClassVar[bool] = False
    _needs_next_actions: ClassVar[bool] = False

    # provided by the SB3 base class
    policy: Any
    replay_buffer: OfflineReplayBuffer | None
    replay_buffer_class: type[ReplayBuffer] | None
    policy_kwargs: dict[str, Any]
    batch_size: int
    gamma: float
    tau: float
    device: th.device
    verbose: int
    tensorboard_log: str | None
    lr_schedule: Schedule
    _n_updates: int
    _current_progress_remaining: float
    _custom_logger: bool

    def _init_offline(
        self,
        offline_sampling: str,
        online_fraction: float,
        normalize_observations: bool,
        actor_learning_rate: float | Schedule | None = None,
        mixed_min_online: int = 1000,
    ) -> None:
        """Store the offline hyperparameters; call before ``_setup_model``."""
        if offline_sampling not in ("union", "mixed", "online"):
            raise ValueError(
                f"offline_sampling must be 'union', 'mixed' or 'online', got '{offline_sampling}'."
            )
        self.offline_sampling = offline_sampling
        self.online_fraction = online_fraction
        self.mixed_min_online = mixed_min_online
        self.normalize_observations = normalize_observations
        self.actor_learning_rate = actor_learning_rate
        self.policy_kwargs = {**self.policy_kwargs, "normalize_observations": normalize_observations}
        if self.replay_buffer_class is None:
            self.replay_buffer_class = OfflineReplayBuffer
        elif not issubclass(self.replay_buffer_class, OfflineReplayBuffer):
            raise ValueError(
                f"{type(self).__name__} needs an OfflineReplayBuffer (got {self.replay_buffer_class.__name__}). "
                "Fix: leave replay_buffer_class=None."
            )
        self.n_pretrain_steps = 0
        self.n_online_steps = 0  # online gradient steps (``train``), e.g. ReBRAC's BC decay clock
        self._online_phase = False  # True inside ``train`` (SB3's online update), False in ``pretrain``

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        self._configure_buffer()
        self.actor_lr_schedule = (
            None if self.actor_learning_rate is None else _schedule(self.actor_learning_rate)
        )
        self._create_aliases()  # type: ignore[attr-defined]
        self._setup_polyak()

    def _configure_buffer(self) -> None:
        """Sampling mode, mixed minimum and (Cal-QL) the online returns-to-go discount."""
        assert isinstance(self.replay_buffer, OfflineReplayBuffer)
        self.replay_buffer.set_sampling(
            self.offline_sampling, self.online_fraction, getattr(self, "mixed_min_online", 1000)
        )
        if self._needs_returns_to_go:
            self.replay_buffer.set_returns_to_go_gamma(
                self.gamma, getattr(self, "running_returns_to_go", "none")
            )

    # ------------------------------------------------------------------ hooks for subclasses
    def _gradient_step(self, batch: OfflineReplaySamples) -> dict[str, th.Tensor]:
        """One update of every network on ``batch``; returns detached loss tensors."""
        raise NotImplementedError

    def _setup_polyak(self) -> None:
        """Cache the ``(online, target)`` parameter lists for ``polyak_lerp``."""

    def _optimizer_schedules(self) -> list[tuple[th.optim.Optimizer, Schedule]]:
        """``(optimizer, learning-rate schedule)`` pairs updated before each ``train``/``pretrain``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ offline data
    @property
    def offline_data(self) -> OfflineData | None:
        """The shared dataset this model samples (``None`` until ``set_offline_data`` / ``pretrain``)."""
        return None if self.replay_buffer is None else self.replay_buffer.offline_data

    def set_offline_data(self, data: DataLike) -> None:
        """Attach ``data`` by reference (never copied, never saved); call again after ``load()``.

        With ``normalize_observations`` the dataset's statistics are stored in the policy
        the first time (a loaded model keeps the ones it was trained with).
        """
        data = resolve_data(data)
        assert self.replay_buffer is not None
        self.replay_buffer.attach(data)
        normalizer: ObservationNormalizer = self.policy
        if self.normalize_observations and not bool(normalizer.obs_stats_set):
            normalizer.set_observation_statistics(*data.observation_statistics())

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``; the offline data stays attached."""
        data = self.offline_data
        super().load_replay_buffer(path, truncate_last_traj)  # type: ignore[misc]
        self._configure_buffer()
        if data is not None:
            self.replay_buffer.attach(data)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor_lr_schedule", "_polyak_pairs"]  # type: ignore[misc]

    # ------------------------------------------------------------------ batches
    def _sample(self, sample: Callable[..., OfflineReplaySamples], batch_size: int) -> OfflineReplaySamples:
        batch = sample(
            batch_size,
            returns_to_go_gamma=self.gamma if self._needs_returns_to_go else None,
            next_actions=self._needs_next_actions,
        )
        if self.device.type != "cpu":
            batch = OfflineReplaySamples(*(None if x is None else x.to(self.device) for x in batch))
        if self.normalize_observations:
            norm = self.policy.normalize_obs
            batch = batch._replace(
                observations=norm(batch.observations), next_observations=norm(batch.next_observations)
            )
        return batch

    def _update_learning_rates(self, prefix: str = "train") -> None:
        """Set every optimizer's learning rate from its schedule at ``_current_progress_remaining``."""
        progress = self._current_progress_remaining
        for optimizer, schedule in self._optimizer_schedules():
            update_learning_rate(optimizer, schedule(progress))
        self.logger.record(f"{prefix}/learning_rate", self.lr_schedule(progress))  # type: ignore[attr-defined]

    def _actor_schedule(self) -> Schedule:
        return self.lr_schedule if self.actor_lr_schedule is None else self.actor_lr_schedule

    # ------------------------------------------------------------------ online training (SB3 loop)
    def _setup_learn(
        self, total_timesteps: int, callback: MaybeCallback = None, *args: Any, **kwargs: Any
    ) -> Any:
        if self.offline_sampling != "online" and self.offline_data is None:
            raise ValueError(
                f"{type(self).__name__} fine-tunes with offline_sampling='{self.offline_sampling}' but has no "
                "offline data attached. Fix: call model.set_offline_data(data) (needed again after load()), "
                "or create the model with offline_sampling='online'."
            )
        return super()._setup_learn(total_timesteps, callback, *args, **kwargs)  # type: ignore[misc]

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """SB3's online update: ``gradient_steps`` steps on batches in the fine-tuning mode."""
        self.policy.set_training_mode(True)
        self._online_phase = True
        self._update_learning_rates()
        history = _LossHistory()
        assert self.replay_buffer is not None
        for _ in range(gradient_steps):
            history.add(self._gradient_step(self._sample(self.replay_buffer.sample, batch_size)))
            self.n_online_steps += 1
        self._online_phase = False
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")  # type: ignore[attr-defined]
        for key, value in history.means().items():
            self.logger.record(f"train/{key}", value)  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ offline pretraining
    def pretrain(
        self,
        data: DataLike,
        gradient_steps: int,
        callback: MaybeCallback = None,
        progress_bar: bool = False,
        log_interval: int = 1000,
        tb_log_name: str | None = None,
        schedule_steps: int | None = None,
    ) -> Self:
        """Train on the offline dataset only, with the method's offline losses.

        Learning-rate schedules (``lin_3e-4``, any callable) move once per gradient step,
        with the progress remaining ``1 - (n_pretrain_steps_before + step - 1) / schedule_steps``
        (1 at the first step), as they move per update in ``learn()``; the progress of the
        online phase is restored afterwards.

        :param data: an ``OfflineData`` or a Minari dataset id / path
        :param gradient_steps: number of gradient steps (each on ``batch_size`` transitions)
        :param callback: SB3 callback(s); ``on_step`` is called after every gradient step
            (returning False stops pretraining)
        :param progress_bar: show a tqdm/rich progress bar
        :param log_interval: record the mean losses under ``pretrain/`` and dump the
            logger (TensorBoard when ``tensorboard_log`` is set) every this many steps
        :param tb_log_name: TensorBoard run name (default ``<Algo>_pretrain``)
        :param schedule_steps: the steps a schedule spans (default ``gradient_steps``: it ends with
            pretraining). For a lineage of the online stage pass its whole life,
            ``gradient_steps + N · train_steps``: pretraining then runs the first part of the schedule and
            fine-tuning the rest (``sb3_active.callbacks.schedule``)
        :return: the model
        """
        _check_pretrain_counts(gradient_steps, log_interval)
        span = _schedule_span(gradient_steps, schedule_steps, self.n_pretrain_steps)
        self.set_offline_data(data)
        assert self.replay_buffer is not None
        name = tb_log_name or f"{type(self).__name__}_pretrain"
        _configure_pretrain_logger(self, name)
        cb = _init_pretrain_callback(self, callback)
        self.policy.set_training_mode(True)
        self._online_phase = False
        online_progress = self._current_progress_remaining
        history = _LossHistory()
        sample = self.replay_buffer.sample_offline
        pbar = _progress_bar(gradient_steps) if progress_bar else None
        start, last_dump = time.perf_counter(), 0
        for step in range(1, gradient_steps + 1):
            self._current_progress_remaining = span(step - 1)
            self._update_learning_rates("pretrain")
            history.add(self._gradient_step(self._sample(sample, self.batch_size)))
            self.n_pretrain_steps += 1
            if cb is not None:
                cb.update_locals(locals())
                if not cb.on_step():
                    break
            if step % log_interval == 0 or step == gradient_steps:
                elapsed = time.perf_counter() - start
                _dump_pretrain(self, history, steps_per_s=(step - last_dump) / max(elapsed, 1e-9))
                start, last_dump = time.perf_counter(), step
            if pbar is not None and (step % 100 == 0 or step == gradient_steps):
                pbar.update(step - pbar.n)
        if history.values:
            _dump_pretrain(self, history, steps_per_s=float("nan"))
        if pbar is not None:
            pbar.close()
        if cb is not None:
            cb.on_training_end()
        self._current_progress_remaining = online_progress
        self.policy.set_training_mode(False)
        return self


def _schedule_span(
    gradient_steps: int, schedule_steps: int | None, done_before: int
) -> Callable[[int], float]:
    """``k -> progress remaining`` after ``k`` steps of this pretraining call.

    Default (``schedule_steps=None``): the schedule spans this call alone, ``1 - k / gradient_steps``.
    Else it spans ``schedule_steps`` steps counted from the model's first pretraining step:
    ``1 - (done_before + k) / schedule_steps``.
    """
    if schedule_steps is None:
        return lambda k: 1.0 - k / max(gradient_steps, 1)
    if int(schedule_steps) != schedule_steps or schedule_steps < gradient_steps + done_before:
        raise ValueError(
            f"schedule_steps must be an integer >= the pretraining steps ({gradient_steps + done_before}), "
            f"got {schedule_steps!r}."
        )
    total = int(schedule_steps)
    return lambda k: max(0.0, 1.0 - (done_before + k) / max(total, 1))


def _configure_pretrain_logger(model: Any, tb_log_name: str) -> None:
    if not model._custom_logger:
        model._logger = configure_logger(model.verbose, model.tensorboard_log, tb_log_name, True)


def _init_pretrain_callback(model: Any, callback: MaybeCallback) -> BaseCallback | None:
    if callback is None:
        return None
    cb = model._init_callback(callback, progress_bar=False)
    cb.on_training_start(locals(), globals())
    return cb


def _progress_bar(total: int) -> Any:
    from sb3_active.progress import progress_bar  # one style for every bar; lines when piped

    return progress_bar(total, "pretrain", "gradient step")


def _dump_pretrain(model: Any, history: _LossHistory, steps_per_s: float) -> None:
    for key, value in history.means().items():
        model.logger.record(f"pretrain/{key}", value)
    model.logger.record("pretrain/gradient_steps", model.n_pretrain_steps)
    if np.isfinite(steps_per_s):
        model.logger.record("time/pretrain_steps_per_s", steps_per_s)
    model.logger.dump(step=model.n_pretrain_steps)


# ---------------------------------------------------------------------- stock SB3 models
def set_offline_data(model: OffPolicyAlgorithm, data: DataLike) -> None:
    """Attach ``data`` to any SB3 off-policy model (ours or stock) by reference.

    A stock model's replay buffer is replaced by an ``OfflineReplayBuffer`` (online
    transitions it already holds are kept) sampling ``"union"``: offline data kept.
    """
    if isinstance(model, OfflineAlgorithm):
        model.set_offline_data(data)
        return
    data = resolve_data(data)
    old = model.replay_buffer
    if not isinstance(old, OfflineReplayBuffer):
        if old is not None and type(old) is not ReplayBuffer:
            raise ValueError(
                f"Cannot pretrain a model whose replay buffer is a {type(old).__name__}: offline data works with "
                "the plain ReplayBuffer only. Fix: create the model with replay_buffer_class=None and n_steps=1."
            )
        kwargs = dict(model.replay_buffer_kwargs)
        new = OfflineReplayBuffer(
            model.buffer_size,
            model.observation_space,
            model.action_space,
            device=model.device,
            n_envs=model.n_envs,
            **kwargs,
        )
        if old is not None and (old.full or old.pos > 0):
            for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
                getattr(new, name)[:] = getattr(old, name)
            new.pos, new.full = old.pos, old.full
        model.replay_buffer = new
        model.replay_buffer_class = OfflineReplayBuffer
    assert isinstance(model.replay_buffer, OfflineReplayBuffer)
    model.replay_buffer.attach(data)


def pretrain(
    model: OffPolicyAlgorithm,
    data: DataLike,
    gradient_steps: int,
    callback: MaybeCallback = None,
    progress_bar: bool = False,
    log_interval: int = 1000,
    schedule_steps: int | None = None,
) -> OffPolicyAlgorithm:
    """Pretrain any candidate on offline data.

    Our algorithms run their offline losses (``model.pretrain``). A stock SB3 /
    sb3-contrib off-policy model (SAC, TD3, TQC, CrossQ, ...) gets the data attached
    to its replay buffer by reference and is trained by its own ``train`` for
    ``gradient_steps`` steps (plain off-policy training on the offline data); its
    learning-rate schedules move with the pretraining progress, updated before every gradient
    step (as ``learn()`` with ``train_freq=1`` updates them). A model without a schedule (and with
    ``target_update_interval=1``) trains in ``train`` calls of up to 100 steps, which give the same numbers;
    with a callback, a schedule or another ``target_update_interval``, one call per step (SB3 counts that
    interval within a call, so its target then follows every step, as in its own ``learn(train_freq=1)``).
    The numbers never depend on whether a callback or progress bar is given.

    :param schedule_steps: the steps a schedule spans (default ``gradient_steps``); for a lineage of the
        online stage, its whole life ``gradient_steps + N · train_steps`` (see ``OfflineAlgorithm.pretrain``)
    :return: the model
    """
    if isinstance(model, OfflineAlgorithm):
        return model.pretrain(
            data,
            gradient_steps,
            callback=callback,
            progress_bar=progress_bar,
            log_interval=log_interval,
            schedule_steps=schedule_steps,
        )
    if not isinstance(model, OffPolicyAlgorithm):
        raise PretrainError(
            f"pretrain needs an SB3 off-policy model (SAC, TD3, TQC, CrossQ, ...), got {type(model).__name__}."
        )
    _check_pretrain_counts(gradient_steps, log_interval)
    span = _schedule_span(gradient_steps, schedule_steps, getattr(model, "n_pretrain_steps", 0))
    set_offline_data(model, data)
    assert isinstance(model.replay_buffer, OfflineReplayBuffer)
    model.replay_buffer.set_sampling("union")
    _configure_pretrain_logger(model, f"{type(model).__name__}_pretrain")
    cb = _init_pretrain_callback(model, callback)
    # SB3's train() moves the learning rate once per call, and SAC-style models count target_update_interval
    # within a call: one call per gradient step wherever the call's length could change the numbers (a schedule,
    # an interval), so that they never depend on a callback, a progress bar or a checkpoint's chunking
    per_step = cb is not None or callable(getattr(model, "learning_rate", None)) or \
        getattr(model, "target_update_interval", 1) != 1
    chunk = 1 if per_step else min(log_interval, 100)
    online_progress = model._current_progress_remaining
    pbar = _progress_bar(gradient_steps) if progress_bar else None
    done = 0
    n_pretrain = getattr(model, "n_pretrain_steps", 0)
    while done < gradient_steps:
        steps = min(chunk, gradient_steps - done, log_interval - done % log_interval)
        model._current_progress_remaining = span(done)
        model.train(gradient_steps=steps, batch_size=model.batch_size)
        done += steps
        model.n_pretrain_steps = n_pretrain + done  # type: ignore[attr-defined]
        if cb is not None:
            cb.update_locals(locals())
            if not cb.on_step():
                break
        if done % log_interval == 0 or done == gradient_steps:
            model.logger.record("pretrain/gradient_steps", n_pretrain + done)
            model.logger.dump(step=n_pretrain + done)
        if pbar is not None:
            pbar.update(steps)
    if pbar is not None:
        pbar.close()
    if cb is not None:
        cb.on_training_end()
    model._current_progress_remaining = online_progress
    return model
