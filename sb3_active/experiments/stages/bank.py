"""The curve-bank stage: every pretrained candidate fine-tuned alone for the N iterations the live run
spends, one job per lineage (resumable: a lineage's record is committed as its job returns), then
``bank.json``."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_active.experiments.config import CandidateSpec, ExperimentConfig, algorithm_registry, build_callbacks
from sb3_active.experiments.layout import RunPaths, write_json
from sb3_active.experiments.parallel import Job
from sb3_active.experiments.stages.dataset import dataset_ref, load_job_data
from sb3_active.experiments.stages.jobs import run_stage_jobs
from sb3_active.experiments.stages.online import check_pretrained, online_plan
from sb3_active.experiments.stages.pretrain import (
    commit_pretrained,
    pretrain_candidate,
    pretrain_job_kwargs,
    pretrained_summary,
)
from sb3_active.experiments.stages.progress import progress_callback, say

__all__ = ["record_bank", "record_lineage_job", "recorded_lineage", "recorded_lineages"]


def record_lineage_job(
    spec: dict[str, Any],
    index: int,
    model_path: str,
    config: dict[str, Any],
    seed: int,
    n_iterations: int,
    out_path: str,
    tensorboard_log: str | None = None,
    true_eval_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_sha256: str | None = None,
    pretrain: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Job: fine-tune one pretrained candidate alone for ``n_iterations`` and record its values.

    :param pretrain: :func:`~sb3_active.experiments.stages.pretrain.pretrain_candidate`'s arguments: pretrain
        the candidate first, in this job (``record_bank(pipeline=True)``)
    :return: ``{"name", "index", "values": [v_0..v_N], ...}`` also written to ``out_path``; with ``pretrain``,
        also ``"pretrain_summary"`` (not written: the driver commits it as the pretraining stage does)
    """
    from sb3_active.callbacks.user import copy_for_lineage
    from sb3_active.offline import set_offline_data
    from sb3_active.online.envs import dataset_env_factories
    from sb3_active.online.lineage import safe_dirname
    from sb3_active.online.recording import record_lineage

    pretrain_summary = None if pretrain is None else pretrain_candidate(**pretrain, progress=progress)
    candidate = CandidateSpec.from_dict(spec)
    data = load_job_data(config["dataset"]["id"], config.get("env_wrappers"))
    cls = algorithm_registry()[candidate.algo]
    env = data.make_env(eval=False, fixed_reset_seed=config["fixed_reset_seed"])
    model = cls.load(model_path, env=env, device=config["device"])
    set_offline_data(model, data)
    callback = progress_callback(progress, n_iterations * config["train_steps"])
    # the candidate's zoo callbacks, one fresh set for its lineage, as live; save paths under
    # <path>/bank/<lineage>, so a curve bank never overwrites the live run's files (<path>/<lineage>)
    where = os.path.join("bank", safe_dirname(index, candidate.name))
    callbacks = [copy_for_lineage(c, where) for c in build_callbacks(candidate)]
    train_env, eval_env = dataset_env_factories(data, config["fixed_reset_seed"])
    start = time.perf_counter()
    result = record_lineage(
        model,
        env=train_env,
        eval_env=eval_env,
        n_iterations=n_iterations,
        train_steps=config["train_steps"],
        eval_steps=config["eval_steps"],
        eval_episodes=config["eval_episodes"],
        fixed_reset_seed=config["fixed_reset_seed"],
        seed=seed,
        lineage_index=index,
        name=candidate.name,
        tensorboard_log=tensorboard_log,
        callbacks=[*callbacks, *(() if callback is None else (callback,))],
        true_eval_episodes=true_eval_episodes,
    )
    record = {
        "name": candidate.name,
        "index": index,
        "seed": seed,
        "n_iterations": n_iterations,
        "true_eval_episodes": true_eval_episodes,
        "seconds": time.perf_counter() - start,
        "values": [float(x) for x in result.values],
        "true_values": None if result.true_values is None else [float(x) for x in result.true_values],
        "dataset_sha256": dataset_sha256,
    }
    write_json(Path(out_path), record)
    return record if pretrain_summary is None else {**record, "pretrain_summary": pretrain_summary}


def recorded_lineage(
    config: ExperimentConfig,
    index: int,
    seed: int,
    paths: RunPaths,
    n_iterations: int,
    true_eval_episodes: int | None,
    dataset_sha256: str,
    allow_other_datasets: bool = False,
    report: bool = True,
) -> dict[str, Any] | None:
    """The finished record of lineage ``index`` in ``paths``, ``None`` when it must be recorded (again): none,
    unreadable, of another candidate / N / seed / evaluation, or made on another dataset (unless allowed).

    :param report: say why a record that exists is recorded again
    """
    from sb3_active.errors import RunDirError
    from sb3_active.storage import read_json_file

    candidate, out = config.candidates[index], paths.bank / f"lineage_{index:03d}.json"
    if not out.is_file():
        return None
    try:  # a record that does not read back (a kill, a full disk, an edit) is recorded again
        rec = read_json_file(out, f"curve-bank record of lineage '{candidate.name}'", keys=("values",))
        if not isinstance(rec["values"], list) or not all(isinstance(v, int | float) for v in rec["values"]):
            raise RunDirError(f"'{out}' holds non-numeric values")
    except RunDirError as exc:
        if report:
            say(f"{exc} It is recorded again.")
        return None
    same = (rec.get("name"), rec.get("n_iterations"), rec.get("seed"), rec.get("true_eval_episodes"))
    if same != (candidate.name, n_iterations, seed, true_eval_episodes):
        return None
    other = rec.get("dataset_sha256") not in (None, dataset_sha256)
    if other and not allow_other_datasets:
        if report:
            say(f"{out} was recorded on another dataset (SHA-256 {str(rec['dataset_sha256'])[:12]}, this run dir's "
                f"{dataset_sha256[:12]}): it is recorded again (allow_other_datasets keeps it).")
        return None
    return rec


def recorded_lineages(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    n_iterations: int,
    true_eval_episodes: int | None,
    dataset_sha256: str,
    allow_other_datasets: bool = False,
    report: bool = True,
) -> dict[int, dict[str, Any]]:
    """``{index: record}`` of the lineages of ``paths`` that need no recording (:func:`recorded_lineage`)."""
    out = {}
    for i in range(len(config.candidates)):
        rec = recorded_lineage(config, i, seed, paths, n_iterations, true_eval_episodes, dataset_sha256,
                               allow_other_datasets, report)
        if rec is not None:
            out[i] = rec
    return out


def record_bank(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    data: Any,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    n_iterations: int | None = None,
    true_eval_episodes: int | None = None,
    progress_bar: bool = True,
    allow_other_datasets: bool = False,
    pipeline: bool = False,
) -> Path:
    """Record a curve bank: every candidate fine-tuned alone for N iterations (resumable, parallel).

    Each lineage's record (``bank/lineage_<i>.json``) keeps the SHA-256 of the dataset it was recorded on.
    Only the candidates whose lineage is not recorded yet need to be pretrained.

    :param true_eval_episodes: also record, for every policy, a more accurate value over this many
        episodes (the bank's ``true_values``, used for scoring; the stochastic-start evaluation mode). These
        evaluations are not charged to any budget.
    :param allow_other_datasets: keep lineage records made on another dataset than this run dir's (records
        carried in from a run dir of another machine, where the same collection gave other numbers); the
        bank then says so (``metadata["mixed_datasets"]``, and each lineage's dataset hash). Without it such a
        record is recorded again.
    :param pipeline: a lineage's job also pretrains its candidate first when the run dir lacks it (the same
        pretraining as ``pretrain_candidates``, committed as it does), so that a run stopped midway keeps whole
        lineages, each with its pretraining, and loses only the jobs in flight; without it every candidate whose
        lineage is not recorded must be pretrained already

    :return: path of ``bank.json``
    """
    from sb3_active.online.fingerprints import dataset_fingerprint
    from sb3_active.selection.bank import CurveBank

    plan = online_plan(config, data)
    eval_cost = plan.eval_cost
    n = plan.n_iterations if n_iterations is None else int(n_iterations)
    dataset_sha = dataset_fingerprint(data)["sha256"]
    done = recorded_lineages(config, seed, paths, n, true_eval_episodes, dataset_sha, allow_other_datasets)
    if not pipeline:
        check_pretrained(config, paths, [c.name for i, c in enumerate(config.candidates) if i not in done])
    fine_tune_horizon = plan.n_iterations * config.train_steps  # as pretrain_candidates plans it

    def out_path(i: int) -> Path:
        return paths.bank / f"lineage_{i:03d}.json"

    def finished(i: int) -> dict[str, Any] | None:
        return done.get(i)

    def make_job(i: int) -> tuple[Job, int]:
        candidate = config.candidates[i]
        pretrain = None
        if pipeline and pretrained_summary(config, paths, i) is None:
            pretrain = pretrain_job_kwargs(config, seed, paths, i, fine_tune_horizon)
        job = Job(
            name=f"{'pretrain + ' if pretrain else ''}record {candidate.name}",
            function=record_lineage_job,
            kwargs={
                "spec": candidate.to_dict(),
                "index": i,
                "model_path": str(paths.model_path(candidate.name).resolve()),
                "config": {**config.to_dict(), "dataset": {**config.dataset.to_dict(), "id": dataset_ref(config)}},
                "seed": int(seed),
                "n_iterations": n,
                "out_path": str(out_path(i).resolve()),
                "tensorboard_log": str((paths.tensorboard / "bank").resolve()),
                "true_eval_episodes": true_eval_episodes,
                "dataset_sha256": dataset_sha,
                "pretrain": pretrain,
            },
        )
        return job, n * config.train_steps + (candidate.pretrain_steps if pretrain else 0)

    def commit(i: int, rec: dict[str, Any]) -> tuple[dict[str, Any], str]:
        # the job wrote its record (out_path) itself, atomically; a pretraining it did is committed here
        if "pretrain_summary" in rec:
            rec = dict(rec)
            commit_pretrained(config, paths, i, rec.pop("pretrain_summary"))
        return rec, rec["name"]

    records = run_stage_jobs(
        len(config.candidates),
        finished=finished,
        make_job=make_job,
        commit=commit,
        announce=lambda n_jobs: say(
            f"Recording {n_jobs} of {len(config.candidates)} lineages for {n} iterations on backend '{backend}'"
            + (" (each job pretrains its candidate first where it is not pretrained)" if pipeline and n_jobs else "")
        ),
        desc=lambda n_jobs: f"curve bank, {n_jobs} lineages",
        progress_bar=progress_bar,
        backend=backend,
        workers=workers,
        address=address,
    )
    assert all(r is not None for r in records)
    pseudo_value = config.pseudo_value
    if pseudo_value is None:  # measured exactly as the live ActiveO2O run measures it, once per run dir
        pseudo_value = _bank_pseudo_value(config, int(seed), paths, data)
    has_true = all(r.get("true_values") is not None for r in records)  # type: ignore[union-attr]
    # a record without a dataset hash predates that field: it was made in this run dir, on its dataset
    lineage_sha = [r.get("dataset_sha256") or dataset_sha for r in records]  # type: ignore[union-attr]
    mixed = any(sha != dataset_sha for sha in lineage_sha)
    bank = CurveBank(
        values=[r["values"] for r in records],  # type: ignore[index]
        true_values=[r["true_values"] for r in records] if has_true else None,  # type: ignore[index]
        names=config.candidate_names,
        configs=[c.to_dict() for c in config.candidates],
        train_steps=config.train_steps,
        eval_steps=eval_cost,  # what the live run plans per evaluation, so replay budgets as it does
        pseudo_value=pseudo_value,
        env_id=config.env_id,
        dataset_id=config.dataset.id,
        seeds=[int(seed)] * len(config.candidates),
        metadata={
            "experiment": config.name,
            "config_file": config.path,
            "seed": int(seed),
            "dataset_sha256": dataset_sha,
            # lineages carried in from another run dir whose dataset differs (allow_other_datasets): which
            **({"mixed_datasets": True, "lineage_dataset_sha256": lineage_sha} if mixed else {}),
            **({} if config.eval_episodes is None else {"eval_episodes": config.eval_episodes}),
            # the live run evaluated every π⁰ first: replay it with replay(..., evaluate_pretrained=True)
            **({"evaluate_pretrained": True} if config.evaluate_pretrained else {}),
        },
    )
    bank.save(str(paths.bank_file))
    return paths.bank_file


def _bank_pseudo_value(config: ExperimentConfig, seed: int, paths: RunPaths, data: Any) -> float:
    """v_R for a curve bank: the online stage's measurement if it made one, else measured once and kept
    in ``bank/pseudo_value.json`` (its transitions are outside the budget, as the live run's)."""
    from sb3_active.errors import RunDirError
    from sb3_active.online.envs import dataset_env_factories
    from sb3_active.online.evaluation import pseudo_value_record
    from sb3_active.storage import read_json_file

    for path in (paths.online / "pseudo_value.json", paths.bank / "pseudo_value.json"):
        if not path.is_file():
            continue
        try:  # an unreadable record is measured again (outside the budget)
            record = read_json_file(path, "the measured v_R", numbers=("value",))
        except RunDirError as exc:
            say(f"{exc} v_R is measured again.")
            continue
        if isinstance(record, dict) and record.get("episodes") == 10 and record.get("seed") == seed:
            return float(record["value"])
    record = pseudo_value_record(dataset_env_factories(data, config.fixed_reset_seed)[1], 10, seed)
    write_json(paths.bank / "pseudo_value.json", {**record, "charged_to_budget": False})
    return float(record["value"])
