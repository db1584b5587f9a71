"""The online stage: its plan (N, the evaluation's cost bound), the pretrained candidates loaded to
fine-tune, and ``select`` (``ActiveO2O`` started or resumed in the run dir's ``online/``)."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

from sb3_active.errors import ExperimentError
from sb3_active.experiments.config import ExperimentConfig, algorithm_registry, build_callbacks
from sb3_active.experiments.layout import ONLINE_KEYS, RunPaths, read_online_settings, write_json
from sb3_active.experiments.stages.progress import say
from sb3_active.selection.budget import OnlinePlan
from sb3_active.selection.rules import SelectionRule

__all__ = ["check_pretrained", "load_pretrained", "online_plan", "select"]


def online_plan(config: ExperimentConfig, data: Any, rule: SelectionRule | None = None) -> OnlinePlan:
    """The online stage's plan (N, the evaluation's cost bound), made exactly as the live run makes it.

    The evaluation's cost bound is the live run's (``EvaluationProtocol.cost_bound`` on the
    dataset's evaluation env: ``eval_steps``, or ``eval_episodes ×`` its time limit), and N is the
    selection core's (``selection.budget.OnlinePlan``), so a curve bank records the N the live run spends.

    :param rule: the run's rule object (default: one built from ``config.rule_spec``)
    :raises BudgetError: the budget cannot pay for what the rule needs
    """
    from sb3_active.online.envs import dataset_env_factories
    from sb3_active.online.evaluation import EvaluationProtocol

    eval_env = dataset_env_factories(data, config.fixed_reset_seed)[1]()
    try:
        eval_cost = EvaluationProtocol(config.eval_steps, config.eval_episodes).cost_bound(eval_env)
    finally:
        eval_env.close()
    return OnlinePlan.make(
        config.selection_rule() if rule is None else rule, len(config.candidates), config.budget, config.train_steps, eval_cost,
        evaluate_pretrained=config.evaluate_pretrained,
    )


def check_pretrained(config: ExperimentConfig, paths: RunPaths, names: Collection[str] | None = None) -> None:
    """Raise ``ExperimentError`` naming the candidates of ``names`` (default: all) not pretrained in ``paths``."""
    missing = [
        c.name for c in config.candidates
        if (names is None or c.name in names) and not paths.model_path(c.name).is_file()
    ]
    if missing:
        raise ExperimentError(
            f"{paths.root}: candidates not pretrained yet: {', '.join(missing)}. "
            f"Fix: run `sb3-active pretrain {config.path}` (or `sb3-active run`) first."
        )


def load_pretrained(config: ExperimentConfig, paths: RunPaths, data: Any, names: list[str] | None = None) -> dict[str, Any]:
    """Load the pretrained candidates of a run dir, ready to fine-tune (offline data attached).

    Every model gets its offline data back (``sb3_active.offline.set_offline_data``), as after pretraining.
    """
    from sb3_active.offline import set_offline_data

    registry = algorithm_registry()
    check_pretrained(config, paths)
    env = data.make_env(eval=False, fixed_reset_seed=config.fixed_reset_seed)
    models: dict[str, Any] = {}
    for candidate in config.candidates:
        if names is not None and candidate.name not in names:
            continue
        cls = registry[candidate.algo]
        model = cls.load(paths.model_path(candidate.name), env=env, device=config.device)
        set_offline_data(model, data)
        models[candidate.name] = model
    return models


def _selector_kwargs(
    config: ExperimentConfig, seed: int, paths: RunPaths, data: Any, rule: SelectionRule
) -> dict[str, Any]:
    from sb3_active.online.envs import dataset_env_factories

    train_env, eval_env = dataset_env_factories(data, config.fixed_reset_seed)
    return {
        "env": train_env,
        "eval_env": eval_env,
        "rule": rule,
        "train_steps": config.train_steps,
        "eval_steps": config.eval_steps,
        "eval_episodes": config.eval_episodes,
        "fixed_reset_seed": config.fixed_reset_seed,
        "run_dir": str(paths.online),
        "tensorboard_log": str(paths.tensorboard / "online"),
        "seed": int(seed),
        "pseudo_value": config.pseudo_value,
        "evaluate_pretrained": config.evaluate_pretrained,
    }


def select(
    config: ExperimentConfig,
    seed: int,
    paths: RunPaths,
    data: Any,
    progress_bar: bool = True,
) -> Any:
    """Run (or resume) the online stage with ``ActiveO2O``; returns the selector."""
    from sb3_active.online.active import ActiveO2O

    described = config.to_dict()
    settings = {k: described[k] for k in ONLINE_KEYS if k in described}  # keys left out when unset stay out
    settings_file = paths.online_settings
    if paths.online_state.is_file():
        before = read_online_settings(paths) if settings_file.is_file() else settings
        changed = [
            f"{k}: {before.get(k)!r} -> {settings.get(k)!r}" for k in ONLINE_KEYS if before.get(k) != settings.get(k)
        ]
        if changed:
            raise ExperimentError(
                f"Run directory {paths.root} holds an online stage started with other settings ({'; '.join(changed)}); "
                "a started online stage cannot change them (the forecast horizons depend on the budget). "
                f"Fix: restore them in {config.path}, use another --run-dir, or delete {paths.online} to select "
                "again (the pretrained candidates are kept)."
            )
        # the envs come from the dataset, as when the stage started: nothing in the run dir is unpickled
        from sb3_active.online.envs import dataset_env_factories

        train_env, eval_env = dataset_env_factories(data, config.fixed_reset_seed)
        selector = ActiveO2O.load(
            str(paths.online), env=train_env, eval_env=eval_env, offline_data=data,
            tensorboard_log=str(paths.tensorboard / "online"),  # where the seed folder is now
        )
        say(f"Resuming the online stage in {paths.online}")
    else:
        models = load_pretrained(config, paths, data)
        write_json(settings_file, settings)
        # the run's one rule object, built here from the config's spec (on resume: by ActiveO2O.load, from the run dir)
        selector = ActiveO2O(models, **_selector_kwargs(config, seed, paths, data, config.selection_rule()))
    plan = online_plan(config, data, selector.rule)
    say(
        f"Online stage: rule '{config.rule}', budget {config.budget} transitions = "
        + (f"{plan.n_lineages} pretrained evaluations of {plan.eval_cost} + " if plan.evaluate_pretrained else "")
        + f"{plan.n_iterations} iterations of {plan.train_steps} train + {plan.eval_cost} eval"
    )
    # the candidates' zoo callbacks (``callback:``), one fresh set per lineage (save paths moved per lineage)
    zoo_callbacks = {c.name: build_callbacks(c) for c in config.candidates if c.callbacks}
    selector.learn(config.budget, progress_bar=progress_bar, callback=zoo_callbacks or None)
    return selector
