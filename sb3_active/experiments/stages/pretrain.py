"""The pretraining stage: every candidate pretrained offline in its own job (local processes or Ray), each
committed (``candidate.json``) as its job returns; a candidate already pretrained is skipped."""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from typing import Any

from sb3_active.errors import ExperimentError
from sb3_active.experiments.build import build_model
from sb3_active.experiments.config import CandidateSpec, ExperimentConfig
from sb3_active.experiments.layout import RunPaths, pretrain_view, read_candidate, write_json
from sb3_active.experiments.parallel import Job
from sb3_active.experiments.stages.dataset import dataset_ref, load_job_data
from sb3_active.experiments.stages.jobs import run_stage_jobs
from sb3_active.experiments.stages.online import online_plan
from sb3_active.experiments.stages.pretrain_checkpoint import CHECKPOINT_EVERY
from sb3_active.experiments.stages.progress import progress_callback, say

__all__ = [
    "commit_pretrained",
    "pretrain_candidate",
    "pretrain_candidates",
    "pretrain_job_kwargs",
    "pretrained_summary",
]

#: the stage's result for a candidate of ``skip`` that is not pretrained (left out of the returned summaries)
NOT_NEEDED: dict[str, Any] = {"not_needed": True}


def pretrain_candidate(
    spec: dict[str, Any],
    dataset_id: str,
    seed: int,
    model_path: str,
    tensorboard_log: str | None,
    device: str = "auto",
    progress: Callable[[int], None] | None = None,
    fine_tune_horizon: int = 0,
    env_wrappers: Any = (),
    checkpoint_every: int = CHECKPOINT_EVERY,
    keep_checkpoint: bool = False,
) -> dict[str, Any]:
    """Job: build candidate ``spec`` on the dataset's env, pretrain it offline, save it atomically.

    Runs in a worker process (local or Ray); the result depends only on the arguments.

    :param spec: ``CandidateSpec.to_dict()``
    :param model_path: where the pretrained model is saved (``.zip``)
    :param progress: called with the number of gradient steps done since the last call
    :param fine_tune_horizon: ``N · train_steps``, the most fine-tuning the online budget can give the
        lineage: a learning-rate schedule (``lin_...``) then spans the lineage's whole life, pretraining
        steps + this (``sb3_active.callbacks.schedule``), and the online stage continues it
    :param env_wrappers: the experiment's env wrappers (``ExperimentConfig.to_dict()["env_wrappers"]``)
    :param checkpoint_every: gradient steps between two checkpoints in ``<model dir>/pretrain.partial/``
        (``sb3_active.experiments.stages.pretrain_checkpoint``): a job stopped midway resumes at its last one,
        to the same weights bit for bit; the folder is removed once the model is saved
    :param keep_checkpoint: leave the folder, holding the finished pretraining, for the caller to remove once it
        has kept what follows (a curve-bank job pretrains, then records its lineage: stopped while recording, the
        job run again takes its pretrained model from there, with no gradient step)
    :return: summary ``{"name", "algo", "seed", "pretrain_steps", "seconds", "model_path"}`` (and
        ``"resumed_at_step"`` when it resumed; ``"seconds"`` then include the steps the stopped jobs finished)
    """
    from sb3_active.experiments.stages.pretrain_checkpoint import pretrain_checkpoint_dir, pretrain_resumable
    from sb3_active.online.recording_checkpoint import clear_checkpoint
    from sb3_active.storage import atomic_write

    candidate = CandidateSpec.from_dict(spec)
    data = load_job_data(dataset_id, env_wrappers)
    env = data.make_env(eval=False)
    model = build_model(candidate, env, seed=seed, tensorboard_log=tensorboard_log, device=device)
    start = time.perf_counter()
    callback = progress_callback(progress, candidate.pretrain_steps)
    scheduled = any(callable(getattr(model, key, None)) for key in _LEARNING_RATE_KEYS)
    schedule_steps = candidate.pretrain_steps + int(fine_tune_horizon) if scheduled else None
    folder = pretrain_checkpoint_dir(model_path)
    model, resumed = pretrain_resumable(
        model, data, candidate.pretrain_steps, folder, every=checkpoint_every, callback=callback,
        schedule_steps=schedule_steps, fingerprint={"spec": candidate.to_dict(), "seed": int(seed)},
    )
    if progress is not None and resumed.steps:  # the steps the stopped jobs did, not reported by this one
        progress(resumed.steps)
    seconds = time.perf_counter() - start + resumed.seconds
    # saved without its absolute tensorboard_log (SB3 keeps it in the zip): the online stage and the curve
    # bank point each model's logger at the run dir's own tb/ folder, wherever the run dir is then
    model.tensorboard_log = None
    path = atomic_write(model_path, model.save)
    if not keep_checkpoint:
        clear_checkpoint(folder)
    env.close()
    return {
        "name": candidate.name,
        "algo": candidate.algo,
        "seed": seed,
        "pretrain_steps": candidate.pretrain_steps,
        "seconds": seconds,
        "model_path": str(path),
        **({"resumed_at_step": resumed.steps} if resumed.steps else {}),
    }


# hyperparameters that may hold an SB3 schedule (a callable of the remaining progress)
_LEARNING_RATE_KEYS = ("learning_rate", "actor_learning_rate", "temperature_learning_rate", "alpha_learning_rate")


def _pretrained(paths: RunPaths, name: str) -> bool:
    """Whether candidate ``name`` finished pretraining: a valid ``model.zip`` and its ``candidate.json``.

    ``candidate.json`` is written by the driver only after the job returned (and the model was
    renamed into place), so a model.zip without it, or files that do not read back, are the partial
    output of a killed run: the candidate is pretrained again (its files are replaced atomically).
    """
    from sb3_active.errors import RunDirError
    from sb3_active.online.rundir import SB3_ZIP
    from sb3_active.storage import check_zip_file, read_json_file

    model, info = paths.model_path(name), paths.candidate_file(name)
    if not (model.is_file() and info.is_file()):
        return False
    try:
        check_zip_file(model, f"pretrained model of candidate '{name}'", require=SB3_ZIP)
        record = read_json_file(info, f"record of candidate '{name}'")
        if not isinstance(record, dict) or "spec" not in record or "summary" not in record:
            raise RunDirError(f"'{info}' is not a candidate record")
    except RunDirError as exc:
        say(f"Candidate '{name}': {exc} It is pretrained again.")
        return False
    return True


def pretrained_summary(config: ExperimentConfig, paths: RunPaths, index: int) -> dict[str, Any] | None:
    """Candidate ``index``'s pretraining summary (``"skipped": True``) when ``paths`` holds it pretrained, else
    ``None``.

    :raises ExperimentError: it was pretrained with another spec than the config's
    """
    candidate = config.candidates[index]
    if not _pretrained(paths, candidate.name):
        return None
    info = read_candidate(paths, candidate.name)
    if pretrain_view(info.get("spec")) != pretrain_view(candidate.to_dict()):
        raise ExperimentError(
            f"{paths.candidate_file(candidate.name)} was pretrained with another spec than candidate "
            f"'{candidate.name}' of {config.path}. Fix: use another --run-dir or delete "
            f"{paths.candidate_dir(candidate.name)}."
        )
    return {**info["summary"], "skipped": True}


def pretrain_job_kwargs(
    config: ExperimentConfig, seed: int, paths: RunPaths, index: int, fine_tune_horizon: int
) -> dict[str, Any]:
    """The keyword arguments of :func:`pretrain_candidate` for candidate ``index`` of experiment seed ``seed``."""
    candidate = config.candidates[index]
    return {
        "spec": candidate.to_dict(),
        "dataset_id": dataset_ref(config),
        "seed": config.candidate_seed(seed, index),
        "model_path": str(paths.model_path(candidate.name).resolve()),
        "tensorboard_log": str((paths.tensorboard / "pretrain" / candidate.name).resolve()),
        "device": config.device,
        "fine_tune_horizon": fine_tune_horizon,
        "env_wrappers": [dict(w) for w in config.env_wrappers],
    }


def commit_pretrained(config: ExperimentConfig, paths: RunPaths, index: int, summary: dict[str, Any]) -> dict[str, Any]:
    """Write candidate ``index``'s ``candidate.json`` once its job returned (the model is in place): what makes it
    pretrained (:func:`_pretrained`); the summary returned, ``"skipped": False``."""
    candidate = config.candidates[index]
    # relative to the seed folder, as every path a run dir stores (a moved run dir stays whole)
    summary = {**summary, "model_path": paths.model_path(candidate.name).relative_to(paths.root).as_posix()}
    write_json(paths.candidate_file(candidate.name), {"spec": candidate.to_dict(), "summary": summary})
    return {**summary, "skipped": False}


def pretrain_candidates(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress_bar: bool = True,
    data: Any = None,
    skip: Collection[str] = (),
) -> list[dict[str, Any]]:
    """Pretrain every candidate not yet pretrained in ``paths``, in parallel jobs.

    :param data: the experiment's data as :func:`ensure_dataset` returns it (wrapped), to plan the online
        stage's N with; ``None``: loaded (and wrapped) here when a candidate needs pretraining
    :param skip: names of candidates that need no pretraining (a curve bank's recorded lineages)
    :return: one summary per candidate (config order) that is pretrained or was pretrained now, ``"skipped":
        True`` for those already done; none for the candidates of ``skip`` not pretrained
    """
    fine_tune_horizon: int | None = None  # N · train_steps, planned once for the jobs that need it

    def finished(i: int) -> dict[str, Any] | None:
        summary = pretrained_summary(config, paths, i)
        if summary is None and config.candidates[i].name in skip:
            return NOT_NEEDED
        return summary

    def make_job(i: int) -> tuple[Job, int]:
        nonlocal data, fine_tune_horizon
        candidate = config.candidates[i]
        if fine_tune_horizon is None:
            if data is None:
                data = load_job_data(dataset_ref(config), config.env_wrappers)
            fine_tune_horizon = online_plan(config, data).n_iterations * config.train_steps
        job = Job(
            name=f"pretrain {candidate.name}",
            function=pretrain_candidate,
            kwargs=pretrain_job_kwargs(config, seed, paths, i, fine_tune_horizon),
        )
        return job, candidate.pretrain_steps

    def commit(i: int, summary: dict[str, Any]) -> tuple[dict[str, Any], str]:
        return commit_pretrained(config, paths, i, summary), config.candidates[i].name

    def announce(n_jobs: int) -> None:
        unneeded = sum(1 for c in config.candidates if c.name in skip and not _pretrained(paths, c.name))
        done = len(config.candidates) - n_jobs - unneeded
        say(
            f"Pretraining {n_jobs} of {len(config.candidates)} candidates"
            + (f" ({done} already pretrained in {paths.candidates})" if done else "")
            + (f" ({unneeded} not needed: their curve-bank lineages are recorded)" if unneeded else "")
            + (f" on backend '{backend}'" if n_jobs else "")
        )

    summaries = run_stage_jobs(
        len(config.candidates),
        finished=finished,
        make_job=make_job,
        commit=commit,
        announce=announce,
        desc=lambda n_jobs: f"pretraining {n_jobs} candidates",
        progress_bar=progress_bar,
        backend=backend,
        workers=workers,
        address=address,
    )
    return [s for s in summaries if s is not None and s is not NOT_NEEDED]
