"""The stacked engine's iteration: several lineages of one algorithm fine-tuned in lockstep, their gradient
steps taken as one by a :class:`~sb3_active.offline.stacked.StackedModel`.

Each lineage runs SB3's own collection (``collect_rollouts``: its env, its callbacks, its replay buffer,
its exploration), exactly as :meth:`Lineage.fine_tune <sb3_active.online.lineage.Lineage.fine_tune>` does
inside ``model.learn``; only ``train`` is replaced: after every lineage has collected its transitions, each
samples its batches and draws its noise with its own RNG streams in place, and one stacked step updates all
of them. The streams are swapped per lineage at every step, so each lineage draws exactly the random
numbers it draws alone; its numbers then differ from the sequential engine's only by the rounding of the
batched matrix products, which a chaotic environment amplifies over many steps (a lineage's values are not
bit-identical to the sequential engine's, and a bank says which engine made it).

Requirements (:func:`lockstep_problem`): every model a ``StackedModel`` exists for, one stack
(``sb3_active.offline.stacked.stackable``), ``train_freq`` counted in steps.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import TrainFrequencyUnit

from sb3_active.callbacks.budget import BudgetLedger
from sb3_active.offline.stacked import StackedModel, stackable
from sb3_active.online.lineage import Lineage
from sb3_active.online.rng import capture_rng, isolated_rng

__all__ = ["fine_tune_lockstep", "lockstep_problem", "train_batch_size"]


def lockstep_problem(models: Sequence[Any]) -> str | None:
    """Why ``models`` cannot be fine-tuned in lockstep as one stack, or ``None``."""
    why = stackable(models)
    if why is not None:
        return why
    for m in models:
        if m.train_freq.unit != TrainFrequencyUnit.STEP:
            return f"{type(m).__name__} trains per episode (train_freq={m.train_freq}); lockstep needs steps"
        if int(getattr(m, "n_envs", 1)) != 1:
            return "lockstep needs one training env per lineage"
    return None


def train_batch_size(model: Any) -> int:
    """The batch size of the model's online ``train`` (ReBRAC's ``online_batch_size`` where set)."""
    return int(getattr(model, "online_batch_size", None) or model.batch_size)


class _Streams:
    """A lineage's process-global RNG streams between two of its steps, in memory (no JSON)."""

    def __init__(self, space: Any) -> None:
        self.space = space
        self.capture()

    def capture(self) -> None:
        self.torch = th.get_rng_state()
        self.cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None
        self.numpy = np.random.get_state()
        self.python = random.getstate()
        self.action_space = self.space.np_random.bit_generator.state

    def apply(self) -> None:
        th.set_rng_state(self.torch)
        if self.cuda is not None:
            th.cuda.set_rng_state_all(self.cuda)
        np.random.set_state(self.numpy)
        random.setstate(self.python)
        self.space.np_random.bit_generator.state = self.action_space


def fine_tune_lockstep(
    lineages: Sequence[Lineage],
    stack: StackedModel,
    train_steps: int,
    ledgers: Sequence[BudgetLedger],
    callbacks: Sequence[Sequence[BaseCallback]] | None = None,
) -> list[int]:
    """One iteration of every lineage (``train_steps`` transitions each), their updates stacked.

    What each lineage does is :meth:`Lineage.fine_tune`'s, with ``train`` taken as a stacked step; the
    models' actors are views of the stacked actor (``stack.bind_actors``: they act with its newest weights), their
    other networks and optimizers are the stack's until ``stack.release()`` (or ``write_back``).

    :param lineages: the lineages, in the order of ``stack.models``
    :param ledgers: each lineage's ledger (one ledger may serve several)
    :param callbacks: each lineage's own callbacks
    :return: transitions taken per lineage
    """
    if [lin.model for lin in lineages] != stack.models:
        raise ValueError("the lineages must be the stack's models, in its order")
    callbacks = [()] * len(lineages) if callbacks is None else callbacks
    stack.bind_actors()  # the models act with the stacked actor's rows, updated in place: no copies per step
    starts, lists, totals, streams = [], [], [], []
    with isolated_rng():
        for lineage, ledger, cbs in zip(lineages, ledgers, callbacks, strict=True):
            model = lineage.model
            start = lineage.begin_iteration(train_steps, ledger, cbs)
            total, callback = model._setup_learn(
                train_steps, start.callbacks, reset_num_timesteps=False, tb_log_name=lineage.dirname,
                progress_bar=False,
            )
            callback.on_training_start(locals(), globals())
            starts.append(start)
            lists.append(callback)
            totals.append(total)
            streams.append(_Streams(model.action_space))
        running = [True] * len(lineages)
        while any(running):
            batches: list[list[Any] | None] = [None] * len(lineages)
            noises: list[list[Any] | None] = [None] * len(lineages)
            for k, lineage in enumerate(lineages):
                if not running[k]:
                    continue
                model, callback = lineage.model, lists[k]
                streams[k].apply()
                if model.num_timesteps >= totals[k]:
                    callback.on_training_end()
                    running[k] = False
                    streams[k].capture()
                    continue
                rollout = model.collect_rollouts(
                    model.env, train_freq=model.train_freq, action_noise=model.action_noise, callback=callback,
                    learning_starts=model.learning_starts, replay_buffer=model.replay_buffer,
                    log_interval=lineage.log_interval,
                )
                if not rollout.continue_training:
                    callback.on_training_end()
                    running[k] = False
                elif model.num_timesteps > 0 and model.num_timesteps > model.learning_starts:
                    steps = model.gradient_steps if model.gradient_steps >= 0 else rollout.episode_timesteps
                    if steps > 0:
                        batches[k], noises[k] = _prepare_train(model, stack, steps)
                streams[k].capture()
            _stacked_train(stack, batches, noises)
        for lineage, stream in zip(lineages, streams, strict=True):
            stream.apply()
            lineage.rng_state = capture_rng(lineage.model.action_space)
    return [lineage.end_iteration(start, train_steps) for lineage, start in zip(lineages, starts, strict=True)]


def _prepare_train(model: Any, stack: StackedModel, steps: int) -> tuple[list[Any], list[Any]]:
    """``OfflineAlgorithm.train``'s opening for ``steps`` gradient steps, with the model's streams in place:
    online phase, learning rates; then its batches and its noise, drawn in its own order. (Not the training mode:
    the stacked step does not run the model's modules, and the stackable networks have no dropout or batch norm.)"""
    model._online_phase = True
    model._update_learning_rates()
    size = train_batch_size(model)
    batches, noises = [], []
    for _ in range(steps):
        batches.append(model._sample(model.replay_buffer.sample, size))
        noises.append(stack.draw_noise(model, size))
    return batches, noises


def _stacked_train(stack: StackedModel, batches: list[list[Any] | None], noises: list[list[Any] | None]) -> None:
    """The gradient steps the models prepared (:func:`_prepare_train`), stacked; then ``train``'s closing."""
    active = [k for k, b in enumerate(batches) if b is not None]
    if not active:
        return
    n_steps = max(len(batches[k]) for k in active)  # type: ignore[arg-type]
    history: dict[int, dict[str, list[th.Tensor]]] = {k: {} for k in active}
    for j in range(n_steps):
        step_batches = [b[j] if b is not None and j < len(b) else None for b in batches]
        step_noises = [n[j] if n is not None and j < len(n) else None for n in noises]
        losses = stack.gradient_step(step_batches, step_noises)
        for k, loss in enumerate(losses):
            if loss is None:
                continue
            stack.models[k].n_online_steps += 1
            for key, value in loss.items():
                history[k].setdefault(key, []).append(value)
    for k in active:
        model = stack.models[k]
        model._online_phase = False
        model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
        for key, values in history[k].items():
            model.logger.record(f"train/{key}", float(th.stack(values).mean()))
