"""The curve-bank stage: every pretrained candidate fine-tuned alone for the N iterations the live run
spends, one job per lineage (resumable: a lineage's record is committed as its job returns), then
``bank.json``."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sb3_active.experiments.config import CandidateSpec, ExperimentConfig, algorithm_registry, build_callbacks
from sb3_active.experiments.layout import RunPaths, relative_to_file, write_json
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
from sb3_active.experiments.stages.pretrain_checkpoint import pretrain_checkpoint_dir
from sb3_active.experiments.stages.progress import progress_callback, say
from sb3_active.online.recording_checkpoint import clear_checkpoint

__all__ = ["ENGINES", "record_bank", "record_lineage_job", "record_stack_job", "recorded_lineage", "recorded_lineages",
           "stack_groups"]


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

    The lineage keeps a checkpoint after every iteration in ``<out_path without .json>.partial/``
    (``record_lineage(checkpoint_dir=...)``): a job stopped midway resumes at its last finished iteration, with
    the values an uninterrupted job gives; the folder is removed once the record is written.
    """
    from sb3_active.online.recording import record_lineage

    # the finished pretraining's checkpoint stays until the record is written: a job stopped while recording
    # takes its pretrained model from there when run again, instead of pretraining once more
    pretrain_summary = None if pretrain is None else pretrain_candidate(**pretrain, progress=progress,
                                                                        keep_checkpoint=True)
    data, train_env, eval_env = _job_data(config)
    candidate, model, callbacks = _job_lineage(spec, index, model_path, config, data, n_iterations, progress)
    start = time.perf_counter()
    result = record_lineage(
        model,
        env=train_env,
        eval_env=eval_env,
        n_iterations=n_iterations,
        **_protocol(config),
        seed=seed,
        lineage_index=index,
        name=candidate.name,
        tensorboard_log=tensorboard_log,
        callbacks=callbacks,
        true_eval_episodes=true_eval_episodes,
        checkpoint_dir=checkpoint_path(out_path),
    )
    if progress is not None and result.resumed_at:  # the iterations a stopped job had done, not reported by this one
        progress(result.resumed_at * int(config["train_steps"]))
    # a resumed lineage's time includes what the stopped jobs spent on the iterations its checkpoint kept
    record = _record(candidate.name, index, seed, n_iterations, true_eval_episodes,
                     time.perf_counter() - start + result.resumed_seconds, result, dataset_sha256)
    write_json(Path(out_path), record)
    clear_checkpoint(checkpoint_path(out_path))
    if pretrain is not None:
        clear_checkpoint(pretrain_checkpoint_dir(pretrain["model_path"]))
    return record if pretrain_summary is None else {**record, "pretrain_summary": pretrain_summary}


def checkpoint_path(out_path: str | os.PathLike[str]) -> Path:
    """Where the job writing the lineage record ``out_path`` keeps its checkpoint (``lineage_<i>.partial``)."""
    return Path(out_path).with_suffix(".partial")


def record_stack_job(
    specs: list[dict[str, Any]],
    indices: list[int],
    model_paths: list[str],
    config: dict[str, Any],
    seed: int,
    n_iterations: int,
    out_paths: list[str],
    tensorboard_log: str | None = None,
    true_eval_episodes: int | None = None,
    progress: Callable[[int], None] | None = None,
    dataset_sha256: str | None = None,
    pretrains: list[dict[str, Any] | None] | None = None,
) -> dict[str, Any]:
    """Job of the stacked engine: several pretrained candidates of one algorithm fine-tuned in lockstep, their
    gradient steps stacked (``sb3_active.online.recording.record_lineages``), each lineage's values recorded.

    :param pretrains: per candidate, :func:`record_lineage_job`'s ``pretrain`` (or ``None``)
    :return: ``{"items": [each lineage's record, as record_lineage_job returns it], "seconds": ...}``; each record
        is written to its ``out_paths`` entry and says ``"engine": "stacked"``, the lineages it shared its stack
        with (``"stack"``) and, as ``"seconds"``, the whole stack's time. Models that turn out not to fit one
        stack (``lockstep_problem``) are recorded one after the other, as the sequential engine records them
    """
    from sb3_active.online.lockstep import lockstep_problem
    from sb3_active.online.recording import record_lineages

    pretrains = pretrains or [None] * len(specs)
    summaries = [None if p is None else pretrain_candidate(**p, progress=progress, keep_checkpoint=True)
                 for p in pretrains]
    data, train_env, eval_env = _job_data(config)
    loaded = [_job_lineage(spec, index, path, config, data, n_iterations, progress)
              for spec, index, path in zip(specs, indices, model_paths, strict=True)]
    names = [candidate.name for candidate, _, _ in loaded]
    why = lockstep_problem([model for _, model, _ in loaded])
    if why is not None:  # the grouping looks at the configs; the loaded models have the last word
        say(f"{' + '.join(names)} cannot share a stack ({why}): each is recorded alone")
    start = time.perf_counter()
    if why is None:
        curves = record_lineages(
            [model for _, model, _ in loaded],
            env=train_env,
            eval_env=eval_env,
            n_iterations=n_iterations,
            lineage_indices=indices,
            names=names,
            **_protocol(config),
            seed=seed,
            tensorboard_log=tensorboard_log,
            callbacks=[callbacks for _, _, callbacks in loaded],
            true_eval_episodes=true_eval_episodes,
        )
    else:
        from sb3_active.online.recording import record_lineage

        curves = [
            record_lineage(model, env=train_env, eval_env=eval_env, n_iterations=n_iterations, **_protocol(config),
                           seed=seed, lineage_index=index, name=candidate.name, tensorboard_log=tensorboard_log,
                           callbacks=callbacks, true_eval_episodes=true_eval_episodes)
            for (candidate, model, callbacks), index in zip(loaded, indices, strict=True)
        ]
    seconds = time.perf_counter() - start
    items = []
    for k, curve in enumerate(curves):
        record = _record(names[k], indices[k], seed, n_iterations, true_eval_episodes, seconds, curve,
                         dataset_sha256)
        if why is None:
            record.update(engine="stacked", stack=names)
        write_json(Path(out_paths[k]), record)
        if pretrains[k] is not None:  # kept until the record is written, as record_lineage_job keeps it
            clear_checkpoint(pretrain_checkpoint_dir(pretrains[k]["model_path"]))
        items.append(record if summaries[k] is None else {**record, "pretrain_summary": summaries[k]})
    return {"items": items, "seconds": seconds}


def _protocol(config: dict[str, Any]) -> dict[str, Any]:
    """The iteration and evaluation settings of a job's lineages, from the experiment config."""
    return {key: config[key] for key in ("train_steps", "eval_steps", "eval_episodes", "fixed_reset_seed")}


def _job_data(config: dict[str, Any]) -> tuple[Any, Any, Any]:
    """A job's dataset and its training / evaluation env factories."""
    from sb3_active.online.envs import dataset_env_factories

    data = load_job_data(config["dataset"]["id"], config.get("env_wrappers"))
    train_env, eval_env = dataset_env_factories(data, config["fixed_reset_seed"])
    return data, train_env, eval_env


def _job_lineage(
    spec: dict[str, Any],
    index: int,
    model_path: str,
    config: dict[str, Any],
    data: Any,
    n_iterations: int,
    progress: Callable[[int], None] | None,
) -> tuple[CandidateSpec, Any, list[Any]]:
    """A pretrained candidate loaded for its lineage: the spec, the model (its offline data attached) and its
    callbacks (its zoo callbacks, a fresh set for its lineage as live, and the job's progress report)."""
    from sb3_active.callbacks.user import copy_for_lineage
    from sb3_active.offline import set_offline_data
    from sb3_active.online.lineage import safe_dirname

    candidate = CandidateSpec.from_dict(spec)
    cls = algorithm_registry()[candidate.algo]
    env = data.make_env(eval=False, fixed_reset_seed=config["fixed_reset_seed"])
    model = cls.load(model_path, env=env, device=config["device"])
    set_offline_data(model, data)
    callback = progress_callback(progress, n_iterations * config["train_steps"])
    # save paths under <path>/bank/<lineage>, so a curve bank never overwrites the live run's files (<path>/<lineage>)
    where = os.path.join("bank", safe_dirname(index, candidate.name))
    callbacks = [copy_for_lineage(c, where) for c in build_callbacks(candidate)]
    return candidate, model, [*callbacks, *(() if callback is None else (callback,))]


def _record(
    name: str,
    index: int,
    seed: int,
    n_iterations: int,
    true_eval_episodes: int | None,
    seconds: float,
    curve: Any,
    dataset_sha256: str | None,
) -> dict[str, Any]:
    return {
        "name": name,
        "index": index,
        "seed": seed,
        "n_iterations": n_iterations,
        "true_eval_episodes": true_eval_episodes,
        "seconds": seconds,
        "values": [float(x) for x in curve.values],
        "true_values": None if curve.true_values is None else [float(x) for x in curve.true_values],
        "dataset_sha256": dataset_sha256,
        # a job resumed from its checkpoint ("seconds": its time and the finished iterations' of the jobs before)
        **({} if getattr(curve, "resumed_at", None) is None else {"resumed_at_iteration": curve.resumed_at}),
    }


#: the engines that record a curve bank: each lineage alone (what a live run does), or lockstep stacks
ENGINES = ("sequential", "stacked")
_LEARNING_RATES = ("learning_rate", "actor_learning_rate", "online_learning_rate")


def stack_groups(config: ExperimentConfig, items: list[int]) -> list[list[int]]:
    """The stacked engine's jobs: ``items`` grouped by candidates that differ in their learning rates only
    (same algorithm, policy and every other hyperparameter, the batch size included: a stack of equal batches
    wastes no arithmetic on padded rows), in item order; an algorithm without a stacked implementation, or a
    candidate with zoo callbacks, runs alone."""
    from sb3_active.offline.stacked import stackable_class

    groups: dict[str, list[int]] = {}
    alone = []
    for i in items:
        candidate = config.candidates[i]
        if not stackable_class(algorithm_registry()[candidate.algo]) or candidate.callbacks:
            alone.append([i])
            continue
        rest = {k: v for k, v in candidate.hyperparams.items() if k not in _LEARNING_RATES}
        key = json.dumps([candidate.algo, candidate.policy, rest, candidate.pretrain_steps], sort_keys=True,
                         default=repr)
        groups.setdefault(key, []).append(i)
    return sorted([*groups.values(), *alone], key=lambda g: g[0])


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
    engine: str = "sequential",
    lineages: Sequence[int] | None = None,
) -> Path | None:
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
    :param engine: ``"sequential"`` (default): each lineage fine-tuned alone, as a live run fine-tunes it, so that a
        live run and the bank give the same values bit for bit; ``"stacked"``: the candidates that differ only in
        their learning rates (:func:`stack_groups`) fine-tuned in lockstep by one job, their gradient steps
        stacked (``sb3_active.online.lockstep``): values equal to the sequential engine's to rounding, not bit
        for bit. Each record, and the bank's metadata, says which engine made it
    :param lineages: record only these lineages (indices into the candidates), e.g. to share one bank between
        machines or to spend a session's end on the shorter jobs; ``bank.json`` is written once every lineage is
        recorded

    :return: path of ``bank.json``, or ``None`` while some lineage outside ``lineages`` is not recorded
    """
    from sb3_active.online.fingerprints import dataset_fingerprint
    from sb3_active.selection.bank import CurveBank

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}.")
    plan = online_plan(config, data)
    eval_cost = plan.eval_cost
    n = plan.n_iterations if n_iterations is None else int(n_iterations)
    dataset_sha = dataset_fingerprint(data)["sha256"]
    done = recorded_lineages(config, seed, paths, n, true_eval_episodes, dataset_sha, allow_other_datasets)
    selected = set(range(len(config.candidates))) if lineages is None else {int(i) for i in lineages}
    unknown = sorted(i for i in selected if not 0 <= i < len(config.candidates))
    if unknown:
        raise ValueError(f"lineages {unknown} do not exist: the experiment has {len(config.candidates)} candidates "
                         f"(indices 0..{len(config.candidates) - 1}).")
    left_out = {i for i in range(len(config.candidates)) if i not in selected and i not in done}
    if not pipeline:
        check_pretrained(config, paths,
                         [c.name for i, c in enumerate(config.candidates) if i not in done and i not in left_out])
    fine_tune_horizon = plan.n_iterations * config.train_steps  # as pretrain_candidates plans it

    def out_path(i: int) -> Path:
        return paths.bank / f"lineage_{i:03d}.json"

    def finished(i: int) -> dict[str, Any] | None:
        return {"left_out": True} if i in left_out else done.get(i)

    def job_kwargs(i: int) -> dict[str, Any]:
        candidate = config.candidates[i]
        pretrain = None
        if pipeline and pretrained_summary(config, paths, i) is None:
            pretrain = pretrain_job_kwargs(config, seed, paths, i, fine_tune_horizon)
        return {
            "spec": candidate.to_dict(),
            "index": i,
            "model_path": str(paths.model_path(candidate.name).resolve()),
            "out_path": str(out_path(i).resolve()),
            "pretrain": pretrain,
        }

    shared = {
        "config": {**config.to_dict(), "dataset": {**config.dataset.to_dict(), "id": dataset_ref(config)}},
        "seed": int(seed),
        "n_iterations": n,
        "tensorboard_log": str((paths.tensorboard / "bank").resolve()),
        "true_eval_episodes": true_eval_episodes,
        "dataset_sha256": dataset_sha,
    }

    def steps_of(kwargs: dict[str, Any]) -> int:
        return n * config.train_steps + (config.candidates[kwargs["index"]].pretrain_steps if kwargs["pretrain"] else 0)

    def make_job(i: int) -> tuple[Job, int]:
        kwargs = job_kwargs(i)
        name = f"{'pretrain + ' if kwargs['pretrain'] else ''}record {config.candidates[i].name}"
        return Job(name=name, function=record_lineage_job, kwargs={**kwargs, **shared}), steps_of(kwargs)

    def make_group_job(items: list[int]) -> tuple[Job, int]:
        each = [job_kwargs(i) for i in items]
        names = " + ".join(config.candidates[i].name for i in items)
        job = Job(
            name=f"{'pretrain + ' if any(k['pretrain'] for k in each) else ''}record stacked {names}",
            function=record_stack_job,
            kwargs={
                "specs": [k["spec"] for k in each],
                "indices": items,
                "model_paths": [k["model_path"] for k in each],
                "out_paths": [k["out_path"] for k in each],
                "pretrains": [k["pretrain"] for k in each],
                **shared,
            },
        )
        return job, sum(steps_of(k) for k in each)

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
            f"Recording {len(config.candidates) - len(done) - len(left_out)} of {len(config.candidates)} lineages for "
            f"{n} iterations "
            f"on backend '{backend}'"
            + (f", engine 'stacked' ({n_jobs} jobs)" if engine == "stacked" else "")
            + (" (each job pretrains its candidate first where it is not pretrained)" if pipeline and n_jobs else "")
        ),
        desc=lambda n_jobs: f"curve bank, {len(config.candidates) - len(done) - len(left_out)} lineages",
        progress_bar=progress_bar,
        backend=backend,
        workers=workers,
        address=address,
        group=(lambda items: stack_groups(config, items)) if engine == "stacked" else None,
        make_group_job=make_group_job,
    )
    assert all(r is not None for r in records)
    if left_out:
        say(f"{len(left_out)} lineage(s) not asked for are not recorded yet ({', '.join(map(str, sorted(left_out)))}): "
            "bank.json is written once every lineage is.")
        return None
    pseudo_value = config.pseudo_value
    if pseudo_value is None:  # measured exactly as the live ActiveO2O run measures it, once per run dir
        pseudo_value = _bank_pseudo_value(config, int(seed), paths, data)
    has_true = all(r.get("true_values") is not None for r in records)  # type: ignore[union-attr]
    # a record without a dataset hash predates that field: it was made in this run dir, on its dataset
    lineage_sha = [r.get("dataset_sha256") or dataset_sha for r in records]  # type: ignore[union-attr]
    mixed = any(sha != dataset_sha for sha in lineage_sha)
    # a record without an engine was made alone (the sequential engine; a stack of one is recorded alone too)
    engines = [r.get("engine", "sequential") for r in records]  # type: ignore[union-attr]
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
            "config_file": relative_to_file(config.path, paths.bank_file),
            "seed": int(seed),
            "dataset_sha256": dataset_sha,
            # lineages carried in from another run dir whose dataset differs (allow_other_datasets): which
            **({"mixed_datasets": True, "lineage_dataset_sha256": lineage_sha} if mixed else {}),
            # which engine recorded the lineages (record_bank's engine): one word, or each lineage's
            "engine": engines[0] if len(set(engines)) == 1 else "mixed",
            **({"lineage_engines": engines} if len(set(engines)) > 1 else {}),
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
