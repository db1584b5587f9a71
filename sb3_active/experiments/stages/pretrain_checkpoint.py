"""A candidate's pretraining, resumable: a checkpoint every few thousand gradient steps, so that a pretraining job
stopped at any instant (a kill, a machine gone, a session's end) resumes at its last checkpoint and ends with the
weights an uninterrupted job gives, bit for bit.

Pretraining in chunks of ``every`` steps is the same computation as one call (``sb3_active.offline.pretrain``
with an explicit ``schedule_steps``: a learning-rate schedule sees the same progress at every step); between
chunks the model (weights, optimizers, counters: SB3's ``save``) and the process-global RNG streams (torch, CUDA,
numpy, python ``random``: what sampling and the algorithms' noise draw from) are written, then ``progress.json``
is replaced atomically: the commit point. Folder layout (``k``: gradient steps done)::

    progress.json     # fingerprint, steps k, the model file, the RNG streams, seconds spent
    model_<k>.zip     # the newest only; older ones are removed once a newer one is committed

The last chunk's state is committed too: a job that finished pretraining and was stopped before its result was
kept (a curve-bank job that pretrains, then records its lineage) takes the pretrained model from there, with no
gradient step. A checkpoint made from other starting weights, data or settings is discarded with a warning. The
folder is the caller's to remove once the pretrained model is kept
(:func:`~sb3_active.online.recording_checkpoint.clear_checkpoint`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.utils import configure_logger

from sb3_active.online.recording_checkpoint import matching_progress
from sb3_active.storage import atomic_write, atomic_write_json, to_jsonable

__all__ = ["CHECKPOINT_EVERY", "PretrainResume", "pretrain_checkpoint_dir", "pretrain_resumable"]

#: gradient steps between two checkpoints (a multiple of the stock-SB3 path's 100- and 1000-step chunks, so
#: chunking moves no schedule update or log dump)
CHECKPOINT_EVERY = 5000


class PretrainResume:
    """What :func:`pretrain_resumable` resumed from: ``steps`` done before (0: a fresh start) and the wall
    ``seconds`` the stopped jobs spent on them."""

    def __init__(self, steps: int = 0, seconds: float = 0.0) -> None:
        self.steps, self.seconds = int(steps), float(seconds)


def pretrain_checkpoint_dir(model_path: str | os.PathLike[str]) -> Path:
    """Where the job saving its pretrained model at ``model_path`` keeps its checkpoint (``pretrain.partial``
    beside it)."""
    return Path(model_path).with_name("pretrain.partial")


def pretrain_resumable(
    model: OffPolicyAlgorithm,
    data: Any,
    gradient_steps: int,
    folder: str | os.PathLike[str],
    *,
    fingerprint: Mapping[str, Any],
    every: int = CHECKPOINT_EVERY,
    callback: BaseCallback | None = None,
    schedule_steps: int | None = None,
) -> tuple[OffPolicyAlgorithm, PretrainResume]:
    """``sb3_active.offline.pretrain(model, data, gradient_steps, ...)`` with a checkpoint every ``every`` steps and
    after the last one in ``folder``, resumed from when it holds one of this pretraining (one of the last step:
    the checkpoint's model is returned, no gradient step taken).

    :param model: a freshly built model (no pretraining yet): its weights are part of the fingerprint
    :param data: the ``OfflineData`` to pretrain on (its content hash is part of the fingerprint)
    :param fingerprint: what else must match for a checkpoint to be resumed (the candidate's spec, its seed)
    :param schedule_steps: as ``pretrain``'s (default: the schedule spans these ``gradient_steps``)
    :return: the pretrained model (the checkpoint's copy when resumed) and what it resumed from
    """
    from sb3_active.offline import pretrain
    from sb3_active.online.fingerprints import class_path, dataset_fingerprint, policy_fingerprint
    from sb3_active.online.rng import apply_rng, capture_rng

    if int(getattr(model, "n_pretrain_steps", 0) or 0) != 0:
        raise ValueError("pretrain_resumable needs a freshly built model: this one is pretrained already.")
    if int(every) < 1:
        raise ValueError(f"every must be >= 1 gradient step, got {every!r}.")
    folder = Path(folder)
    span = int(gradient_steps) if schedule_steps is None else int(schedule_steps)
    key = to_jsonable({
        **dict(fingerprint),
        "class": class_path(model),
        "start_policy_sha256": policy_fingerprint(model),
        "dataset_sha256": dataset_fingerprint(data)["sha256"],
        "gradient_steps": int(gradient_steps),
        "schedule_steps": span,
    }, finite=True)
    resume = PretrainResume()
    saved = matching_progress(folder, key, ("fingerprint", "steps", "model", "rng"), what="pretraining checkpoint",
                              description="a pretraining checkpoint", restart="pretraining starts over",
                              fix="pretrain from the start")
    if saved is not None:
        loaded = type(model).load(folder / saved["model"], env=model.get_env(), device=model.device)
        loaded.tensorboard_log = model.tensorboard_log
        apply_rng(saved["rng"], loaded.action_space)
        model, resume = loaded, PretrainResume(saved["steps"], saved.get("seconds", 0.0))
    custom_logger = model._custom_logger
    if not custom_logger:  # one TensorBoard run for every chunk of this job, as for one call
        model.set_logger(configure_logger(model.verbose, model.tensorboard_log, f"{type(model).__name__}_pretrain"))
    started = time.perf_counter()
    done = resume.steps
    try:
        while done < gradient_steps:
            chunk = min(int(every), int(gradient_steps) - done)
            pretrain(model, data, chunk, callback=callback, progress_bar=False, schedule_steps=span)
            now = int(model.n_pretrain_steps)  # type: ignore[attr-defined]
            stopped = now < done + chunk  # a callback ended pretraining early: no checkpoint of a cut chunk
            done = now
            if stopped:
                break
            _commit(folder, key, model, done, capture_rng(model.action_space), resume.seconds + time.perf_counter()
                    - started)
    finally:
        model._custom_logger = custom_logger
    return model, resume


def _commit(folder: Path, key: Mapping[str, Any], model: OffPolicyAlgorithm, steps: int, rng: dict[str, Any],
            seconds: float) -> None:
    name = f"model_{steps}.zip"
    # saved without its tensorboard_log, an absolute path SB3 keeps in the zip (a carried checkpoint is committed);
    # a resume takes the live job's own (``pretrain_resumable``)
    tensorboard_log, model.tensorboard_log = model.tensorboard_log, None
    try:
        atomic_write(folder / name, model.save)
    finally:
        model.tensorboard_log = tensorboard_log
    atomic_write_json(folder / "progress.json", {"fingerprint": dict(key), "steps": steps, "model": name, "rng": rng,
                                                 "seconds": float(seconds)})
    for old in folder.glob("model_*.zip"):
        if old.name != name:
            old.unlink(missing_ok=True)
