"""Curve-bank recording: each lineage fine-tuned alone for N iterations, its values recorded.

:func:`record_lineage` runs one lineage alone (the job unit of curve-bank recording) and
:func:`record_curve_bank` runs them all, through the same :class:`~sb3_active.online.lineage.Lineage`
code, seeds and evaluation protocol as the live ``ActiveSelectionManager``, so that
``sb3_active.selection.bank.replay`` on the bank chooses what the live run chooses.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_active.callbacks.budget import BudgetLedger
from sb3_active.errors import LineageError
from sb3_active.online.checks import check_model, lineage_names, offline_data_of
from sb3_active.online.envs import EnvFactory, make_checked_env, resolve_env_factories
from sb3_active.online.evaluation import EvaluationProtocol, measure_pseudo_value
from sb3_active.online.fingerprints import class_path, dataset_fingerprint, policy_fingerprint
from sb3_active.online.lineage import Lineage
from sb3_active.online.recording_checkpoint import RecordingCheckpoint, restored_arrays

if TYPE_CHECKING:
    from sb3_active.selection.bank import CurveBank

__all__ = ["LineageCurve", "record_curve_bank", "record_lineage", "record_lineages"]


@dataclass
class LineageCurve:
    """What :func:`record_lineage` returns: the value estimates of π⁰ … π^N of one lineage.

    :param values: ``(N+1,)`` estimates, ``values[j]`` after ``j`` iterations (``values[0]``: π⁰,
        ``nan`` if ``evaluate_pretrained=False``); ``np.asarray(curve)`` gives this array
    :param true_values: ``(N+1,)`` more accurate values (``true_eval_episodes``), else ``None``
    :param train_transitions: training transitions taken
    :param eval_transitions: evaluation transitions taken (including π⁰'s)
    :param resumed_at: the iteration whose checkpoint the recording resumed from (``None``: recorded in one go)
    :param resumed_seconds: wall seconds the processes before the resume spent on iterations ``0 .. resumed_at``
    """

    name: str
    values: np.ndarray
    true_values: np.ndarray | None = None
    train_transitions: int = 0
    eval_transitions: int = 0
    config: dict[str, Any] = field(default_factory=dict)
    resumed_at: int | None = None
    resumed_seconds: float = 0.0

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        return self.values if dtype is None else self.values.astype(dtype)

    def __len__(self) -> int:
        return len(self.values)


def record_lineage(
    model: OffPolicyAlgorithm,
    env: str | EnvSpec | EnvFactory | None,
    eval_env: str | EnvSpec | EnvFactory | None = None,
    *,
    n_iterations: int,
    train_steps: int = 4000,
    eval_steps: int = 1000,
    eval_episodes: int | None = None,
    deterministic: bool = True,
    fixed_reset_seed: int | None = 0,
    seed: int = 0,
    lineage_index: int = 0,
    name: str | None = None,
    evaluate_pretrained: bool = True,
    true_eval_episodes: int | None = None,
    callbacks: Sequence[BaseCallback] = (),
    tensorboard_log: str | os.PathLike | None = None,
    checkpoint_dir: str | os.PathLike | None = None,
) -> LineageCurve:
    """Fine-tune one lineage alone for ``n_iterations`` iterations, recording its values ``j = 0 .. N``.

    The job unit of curve-bank recording: with the same ``seed``, ``lineage_index``, step counts
    and evaluation settings, the values equal those the live ``ActiveO2O`` run sees for this
    lineage, whatever the schedule (``lineage_index`` must be the lineage's position in the
    run's ``models``). The model is fine-tuned in place (unless the recording resumes from a checkpoint).

    :param n_iterations: iterations ``N``
    :param evaluate_pretrained: evaluate π⁰ too (``values[0]``), in its own RNG context
    :param true_eval_episodes: also record ``true_values`` with this many episodes per policy
    :param tensorboard_log: point the model's SB3 logger at ``<tensorboard_log>/lineages/<lineage>``
    :param checkpoint_dir: keep a checkpoint here after every iteration (``sb3_active.online.recording_checkpoint``)
        and resume from it: a recording stopped at any instant loses at most the iteration in flight, and the
        resumed curve equals the uninterrupted one bit for bit. On a resume the lineage continues on the
        checkpoint's copy of the model (``model`` then only gives its class, device and offline data). The
        folder is left in place (a finished checkpoint returns its curve at once); delete it when done.
    :return: a :class:`LineageCurve`
    """
    _check_iterations(n_iterations)
    started = time.perf_counter()
    n = int(n_iterations)
    name = name if name is not None else f"{lineage_index}_{type(model).__name__.lower()}"
    env_factory, eval_factory = resolve_env_factories(env, eval_env, fixed_reset_seed, [model])
    protocol = EvaluationProtocol(eval_steps, eval_episodes, deterministic)
    checkpoint = saved = None
    if checkpoint_dir is not None:
        checkpoint = RecordingCheckpoint(checkpoint_dir, _checkpoint_fingerprint(
            model, n, train_steps, protocol, seed, lineage_index, name, evaluate_pretrained, true_eval_episodes))
        saved = checkpoint.load()
    restored = None if saved is None else (checkpoint.folder, saved["lineage"])  # type: ignore[union-attr]
    lineage, ledger = _open_lineage(model, env_factory, eval_factory, protocol, n, train_steps, seed,
                                    lineage_index, name, tensorboard_log, restored)
    if saved is None:
        values = np.full(n + 1, np.nan)
        true_values = np.full(n + 1, np.nan) if true_eval_episodes else None
        first = 0
    else:
        values, true_values = restored_arrays(saved, n, bool(true_eval_episodes))
        ledger = BudgetLedger.from_dict(saved["ledger"])
        first = int(saved["iteration"]) + 1
    before = 0.0 if saved is None else float(saved.get("seconds", 0.0))
    try:
        for j in range(first, n + 1):
            if j > 0:
                lineage.fine_tune(train_steps, ledger, callbacks)
            _evaluate_into(lineage, ledger, j, values, true_values, evaluate_pretrained, true_eval_episodes)
            if checkpoint is not None:
                checkpoint.commit(j, lineage.save(checkpoint.folder), values, true_values, ledger,
                                  before + time.perf_counter() - started)
    finally:
        lineage.close()
    curve = _curve(name, values, true_values, ledger, lineage.model, seed, lineage_index)
    curve.resumed_at = None if saved is None else first - 1
    curve.resumed_seconds = before
    return curve


def _checkpoint_fingerprint(
    model: OffPolicyAlgorithm,
    n_iterations: int,
    train_steps: int,
    protocol: EvaluationProtocol,
    seed: int,
    lineage_index: int,
    name: str,
    evaluate_pretrained: bool,
    true_eval_episodes: int | None,
) -> dict[str, Any]:
    """What a recording's checkpoint must have been started with to be resumed: the starting weights, the
    offline data, the seeds and every setting that shapes the values."""
    data = offline_data_of(model)
    return {
        "class": class_path(model),
        "start_policy_sha256": policy_fingerprint(model),
        "dataset_sha256": None if data is None else dataset_fingerprint(data)["sha256"],
        "n_iterations": n_iterations,
        "train_steps": int(train_steps),
        "eval_steps": protocol.eval_steps,
        "eval_episodes": protocol.eval_episodes,
        "deterministic": protocol.deterministic,
        "seed": int(seed),
        "lineage_index": int(lineage_index),
        "name": name,
        "evaluate_pretrained": bool(evaluate_pretrained),
        "true_eval_episodes": true_eval_episodes,
    }


def _check_iterations(n_iterations: Any) -> None:
    if int(n_iterations) != n_iterations or n_iterations < 0:
        raise LineageError(f"n_iterations must be an integer >= 0, got {n_iterations!r}.")


def _open_lineage(
    model: OffPolicyAlgorithm,
    env_factory: EnvFactory,
    eval_factory: EnvFactory,
    protocol: EvaluationProtocol,
    n_iterations: int,
    train_steps: int,
    seed: int,
    lineage_index: int,
    name: str,
    tensorboard_log: str | os.PathLike | None,
    restored: tuple[Path, Mapping[str, Any]] | None = None,
) -> tuple[Lineage, BudgetLedger]:
    """A checked lineage of ``model`` planned as a live run of ``n_iterations`` plans it, and its own ledger.

    :param restored: ``(folder, manifest)`` of a :meth:`Lineage.save`: the lineage is that saved state (a
        model of ``model``'s class, device and offline data) rather than ``model``
    """
    probe = make_checked_env(env_factory, "env")
    try:
        check_model(model, name, train_steps, probe)
    finally:
        probe.close()
    if restored is None:
        lineage = Lineage(model, lineage_index, name, env_factory, eval_factory, protocol, seed)
    else:
        lineage = Lineage.restore(restored[0], restored[1], type(model), lineage_index, env_factory, eval_factory,
                                  protocol, seed, offline_data=offline_data_of(model), device=model.device)
        model = lineage.model
    lineage.fine_tune_horizon = int(n_iterations) * int(train_steps)  # as a live run of N iterations plans it
    if tensorboard_log is not None:
        from stable_baselines3.common.logger import configure

        model.set_logger(
            configure(os.path.join(os.fspath(tensorboard_log), "lineages", lineage.dirname), ["tensorboard"])
        )
    eval_cost = protocol.cost_bound(lineage.eval_env)
    ledger = BudgetLedger(int(n_iterations) * (train_steps + eval_cost) + eval_cost, lineage_index + 1)
    return lineage, ledger


def _evaluate_into(
    lineage: Lineage,
    ledger: BudgetLedger,
    j: int,
    values: np.ndarray,
    true_values: np.ndarray | None,
    evaluate_pretrained: bool,
    true_eval_episodes: int | None,
) -> None:
    if j > 0 or evaluate_pretrained:
        values[j] = lineage.evaluate(ledger).value
    if true_values is not None:
        true_values[j] = lineage.evaluate_true(int(true_eval_episodes))  # type: ignore[arg-type]


def _curve(
    name: str,
    values: np.ndarray,
    true_values: np.ndarray | None,
    ledger: BudgetLedger,
    model: OffPolicyAlgorithm,
    seed: int,
    lineage_index: int,
    engine: str = "sequential",
) -> LineageCurve:
    config = {"class": class_path(model), "seed": seed, "lineage_index": lineage_index}
    if engine != "sequential":
        config["engine"] = engine
    return LineageCurve(
        name=name,
        values=values,
        true_values=true_values,
        train_transitions=ledger.total("train"),
        eval_transitions=ledger.total("eval"),
        config=config,
    )


def record_lineages(
    models: Sequence[OffPolicyAlgorithm],
    env: str | EnvSpec | EnvFactory | None,
    eval_env: str | EnvSpec | EnvFactory | None = None,
    *,
    n_iterations: int,
    lineage_indices: Sequence[int],
    names: Sequence[str] | None = None,
    train_steps: int = 4000,
    eval_steps: int = 1000,
    eval_episodes: int | None = None,
    deterministic: bool = True,
    fixed_reset_seed: int | None = 0,
    seed: int = 0,
    evaluate_pretrained: bool = True,
    true_eval_episodes: int | None = None,
    callbacks: Sequence[Sequence[BaseCallback]] | None = None,
    tensorboard_log: str | os.PathLike | None = None,
) -> list[LineageCurve]:
    """:func:`record_lineage` for several lineages of one algorithm at once, their gradient steps stacked
    (the stacked engine, ``sb3_active.online.lockstep``): each lineage keeps its own envs, replay buffer, RNG
    streams, evaluation and ledger, and its values equal the sequential engine's to the rounding of the
    batched products (amplified by the environment over the iterations: close, not bit-identical).

    :param models: models that can be one stack (``sb3_active.online.lockstep.lockstep_problem``)
    :param lineage_indices: each model's position in the run's ``models`` (its seeds derive from it)
    :param names: the lineages' names (default ``<index>_<class>``)
    :param callbacks: each lineage's own callbacks
    Other parameters: as :func:`record_lineage`.
    :return: one :class:`LineageCurve` per model, ``config["engine"] == "stacked"``
    """
    from sb3_active.offline.stacked import stack_models
    from sb3_active.online.lockstep import fine_tune_lockstep, lockstep_problem

    _check_iterations(n_iterations)
    models = list(models)
    if len(lineage_indices) != len(models) or len(set(lineage_indices)) != len(models):
        raise LineageError(f"lineage_indices must give {len(models)} distinct indices, got {list(lineage_indices)}.")
    if len({id(m) for m in models}) != len(models):
        raise LineageError("record_lineages got the same model twice: each lineage needs its own model.")
    why = lockstep_problem(models)
    if why is not None:
        raise LineageError(f"these lineages cannot be recorded with the stacked engine: {why}. Fix: record them "
                           "one by one (record_lineage, engine 'sequential').")
    names = [f"{i}_{type(m).__name__.lower()}" for i, m in zip(lineage_indices, models, strict=True)] \
        if names is None else list(names)
    env_factory, eval_factory = resolve_env_factories(env, eval_env, fixed_reset_seed, models)
    protocol = EvaluationProtocol(eval_steps, eval_episodes, deterministic)
    opened: list[tuple[Lineage, BudgetLedger]] = []
    n = int(n_iterations)
    values = [np.full(n + 1, np.nan) for _ in models]
    true_values = [np.full(n + 1, np.nan) if true_eval_episodes else None for _ in models]
    try:
        for m, i, name in zip(models, lineage_indices, names, strict=True):
            opened.append(_open_lineage(m, env_factory, eval_factory, protocol, n, train_steps, seed, i, name,
                                        tensorboard_log))
        lineages, ledgers = [lin for lin, _ in opened], [led for _, led in opened]
        stack = stack_models(models)
        for j in range(n + 1):
            if j > 0:
                fine_tune_lockstep(lineages, stack, train_steps, ledgers, callbacks)
            for k, (lineage, ledger) in enumerate(opened):
                _evaluate_into(lineage, ledger, j, values[k], true_values[k], evaluate_pretrained, true_eval_episodes)
        stack.release()  # the models, fine-tuned in place: every network and optimizer, independent of the stack
    finally:
        for lineage, _ in opened:
            lineage.close()
    return [
        _curve(name, values[k], true_values[k], opened[k][1], models[k], seed, lineage_indices[k], "stacked")
        for k, name in enumerate(names)
    ]


def record_curve_bank(
    models: Sequence[OffPolicyAlgorithm] | Mapping[str, OffPolicyAlgorithm],
    env: str | EnvSpec | EnvFactory | None,
    eval_env: str | EnvSpec | EnvFactory | None = None,
    *,
    n_iterations: int,
    train_steps: int = 4000,
    eval_steps: int = 1000,
    eval_episodes: int | None = None,
    deterministic: bool = True,
    fixed_reset_seed: int | None = 0,
    seed: int = 0,
    pseudo_value: float | None = None,
    pseudo_value_episodes: int = 10,
    true_eval_episodes: int | None = None,
    configs: Sequence[dict[str, Any]] | None = None,
    env_id: str | None = None,
    dataset_id: str | None = None,
    tensorboard_log: str | os.PathLike | None = None,
) -> CurveBank:
    """Fine-tune every lineage alone for ``n_iterations`` iterations and collect a ``CurveBank``.

    Uses the same lineage isolation and seeds as ``ActiveO2O(models, seed=seed, ...)``, so
    ``replay(rule, bank)`` chooses what the live run chooses. The models are fine-tuned in place.
    ``pseudo_value`` (v_R) is measured on the eval env with a uniformly random policy unless given.
    """
    from sb3_active.selection.bank import CurveBank

    names, items = lineage_names(models)
    env_factory, eval_factory = resolve_env_factories(env, eval_env, fixed_reset_seed, items)
    measured = pseudo_value is None
    if measured:
        pseudo_value = measure_pseudo_value(eval_factory, pseudo_value_episodes, seed)
    curves = [
        record_lineage(
            m,
            env_factory,
            eval_factory,
            n_iterations=n_iterations,
            train_steps=train_steps,
            eval_steps=eval_steps,
            eval_episodes=eval_episodes,
            deterministic=deterministic,
            seed=seed,
            lineage_index=i,
            name=names[i],
            true_eval_episodes=true_eval_episodes,
            tensorboard_log=tensorboard_log,
        )
        for i, m in enumerate(items)
    ]
    if env_id is None:
        probe = env_factory()
        env_id = probe.spec.id if probe.spec is not None else None
        probe.close()
    if dataset_id is None:
        data = offline_data_of(items[0])
        dataset_id = getattr(data, "dataset_id", None)
    if eval_episodes is not None:
        eval_cost_note = {"eval_episodes": eval_episodes}
    else:
        eval_cost_note = {}
    return CurveBank(
        values=np.stack([c.values for c in curves]),
        true_values=None if true_eval_episodes is None else np.stack([c.true_values for c in curves]),
        names=names,
        configs=list(configs) if configs is not None else [c.config for c in curves],
        train_steps=train_steps,
        eval_steps=eval_steps,
        pseudo_value=float(pseudo_value),
        env_id=env_id,
        dataset_id=dataset_id,
        seeds=[seed] * len(curves),
        metadata={
            "recorded_by": "sb3_active.online.recording.record_curve_bank",
            "deterministic": deterministic,
            "fixed_reset_seed": fixed_reset_seed,
            **eval_cost_note,
            "pseudo_value_measured": measured,
        },
    )
