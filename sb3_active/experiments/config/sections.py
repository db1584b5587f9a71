"""One experiment's sections (dataset, candidates, env wrappers, rule, budget, seeds, device) parsed and
checked into an ``ExperimentConfig``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sb3_active.errors import BudgetError, ConfigError
from sb3_active.experiments.config.algorithms import stock_algorithms
from sb3_active.experiments.config.grid import expand_candidates
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.experiments.config.schema import CollectRecipe, DatasetSpec, ExperimentConfig
from sb3_active.experiments.config.validate import Validator, device_problem
from sb3_active.experiments.config.zoo_compat import parse_env_wrappers
from sb3_active.selection.budget import check_budget
from sb3_active.selection.rules import DEFAULT_RULE, RULES, RuleSpec, SelectionRule, rule_parameters

_TOP_KEYS = {
    "env_id": "Gymnasium env id the dataset was collected on and the policies are fine-tuned on",
    "dataset": "a Minari id, or {id, download, collect}",
    "candidates": "list of {algo, policy, hyperparams, grid, pretrain_steps, name}",
    "pretrain_steps": "offline gradient steps per candidate",
    "budget": "online transitions (training + evaluation)",
    "train_steps": "training transitions per iteration",
    "eval_steps": "evaluation transitions per iteration",
    "eval_episodes": "evaluate by episodes instead of transitions (null = by transitions)",
    "rule": f"selection rule name (default {DEFAULT_RULE}, docs/selection.md)",
    "rule_kwargs": "the rule's parameters",
    "seeds": "list of experiment seeds (independent repetitions)",
    "fixed_reset_seed": "reset seed of the downstream task (null = stochastic starts)",
    "pseudo_value": "v_R, the random-policy value (null = measured)",
    "device": "torch device for every model (auto, cpu, or a cuda:<n> / mps device this machine has)",
    "env_wrapper": "rl-zoo env_wrapper: wrappers of the env and of the offline data, for every candidate",
    "frame_stack": "rl-zoo frame_stack: stack this many observations (env and offline data)",
    "evaluate_pretrained": "evaluate every pretrained policy first, charged to the budget (default false)",
}
_DATASET_KEYS = ("id", "download", "collect")
_COLLECT_KEYS = ("policy", "n_steps", "seed", "deterministic", "action_noise", "train")
_TRAIN_KEYS = ("algo", "steps", "hyperparams")


def _parse_dataset(v: Validator, raw: Any) -> DatasetSpec:
    if isinstance(raw, str):
        return DatasetSpec(id=v.string("dataset", raw))
    raw = v.mapping("dataset", raw)
    v.unknown_keys("dataset", raw, _DATASET_KEYS)
    if "id" not in raw:
        raise v.error("dataset.id", "missing (a Minari dataset id like 'sb3active/hopper/medium-v0' or a path)")
    dataset_id = v.string("dataset.id", raw["id"])
    download = v.boolean("dataset.download", raw.get("download", False))
    recipe = None
    if raw.get("collect") is not None:
        c = v.mapping("dataset.collect", raw["collect"])
        v.unknown_keys("dataset.collect", c, _COLLECT_KEYS)
        if "n_steps" not in c:
            raise v.error("dataset.collect.n_steps", "missing (transitions to record)")
        policy = c.get("policy", "random")
        train = None
        if isinstance(policy, Mapping):
            raise v.error(
                "dataset.collect.policy",
                "must be a string; to train a behaviour policy write 'policy: train' and a 'train:' section",
                "random, train, or a path to an SB3 checkpoint (.zip)",
            )
        policy = v.string("dataset.collect.policy", policy)
        if policy == "train":
            t = v.mapping("dataset.collect.train", c.get("train") or {})
            v.unknown_keys("dataset.collect.train", t, _TRAIN_KEYS)
            stock = stock_algorithms()
            algo = str(t.get("algo", "sac")).lower()
            if algo not in stock:
                raise v.error("dataset.collect.train.algo", f"unknown algorithm {algo!r}", ", ".join(sorted(stock)))
            train = {
                "algo": algo,
                "steps": v.integer("dataset.collect.train.steps", t.get("steps", 10_000), minimum=1),
                "hyperparams": dict(v.mapping("dataset.collect.train.hyperparams", t.get("hyperparams") or {})),
            }
            if isinstance(train["hyperparams"].get("policy_kwargs"), str):
                try:
                    parse_policy_kwargs(train["hyperparams"]["policy_kwargs"])
                except (TypeError, ValueError) as exc:
                    raise v.error("dataset.collect.train.hyperparams.policy_kwargs", str(exc)) from None
        elif c.get("train") is not None:
            raise v.error("dataset.collect.train", "only used with 'policy: train'")
        recipe = CollectRecipe(
            policy=policy,
            n_steps=v.integer("dataset.collect.n_steps", c["n_steps"], minimum=1),
            seed=v.seed("dataset.collect.seed", c.get("seed", 0)),
            deterministic=v.boolean("dataset.collect.deterministic", c.get("deterministic", False)),
            action_noise=v.number("dataset.collect.action_noise", c.get("action_noise", 0.0), minimum=0.0),
            train=train,
        )
    return DatasetSpec(id=dataset_id, collect=recipe, download=download)


def _parse_rule(v: Validator, raw: Mapping[str, Any]) -> tuple[RuleSpec, SelectionRule]:
    """``rule`` and ``rule_kwargs`` as one :class:`RuleSpec` (the name any case, as ``ActiveO2O(rule=...)`` takes
    it), with the rule built once by the selection core to check the values (and the budget, by the caller)."""
    rule = v.string("rule", raw.get("rule", DEFAULT_RULE))
    if rule.lower() not in RULES:
        raise v.error("rule", f"unknown rule {rule!r}", ", ".join(sorted(RULES)))
    rule_kwargs = dict(v.mapping("rule_kwargs", raw.get("rule_kwargs") or {}))
    accepted = rule_parameters(rule)
    for k in rule_kwargs:
        if k not in accepted:
            raise v.error(f"rule_kwargs.{k}", f"not a parameter of rule '{rule}'", ", ".join(accepted) or "(none)")
    spec = RuleSpec(rule, rule_kwargs)
    try:
        return spec, spec.build()
    except (TypeError, ValueError) as exc:
        raise v.error("rule_kwargs", f"rule '{spec.name}' refuses {rule_kwargs}: {exc}") from None


def _registered_time_limit(v: Validator, env_id: str) -> int:
    """The time limit of ``env_id`` in Gymnasium's registry (the cost bound of an evaluation by episodes)."""
    import gymnasium as gym

    from sb3_active.data.envs import register_robotics

    register_robotics()  # PointMaze & co. are registered on import of gymnasium-robotics
    try:
        limit = gym.spec(env_id).max_episode_steps
    except gym.error.Error as exc:
        raise v.error("env_id", f"unknown Gymnasium env {env_id!r} ({exc})") from None
    if limit is None:
        raise v.error(
            "eval_episodes",
            f"env {env_id!r} has no time limit, so an evaluation by episodes has no cost bound in the budget; "
            "evaluate by eval_steps instead",
        )
    return int(limit)


def _experiment_env_wrappers(
    v: Validator, raw: Mapping[str, Any], entry_wrappers: list[tuple[str, tuple[dict[str, Any], ...]]], n_entries: int
) -> tuple[dict[str, Any], ...]:
    """The one set of env wrappers of an experiment: its own ``env_wrapper``/``frame_stack``, or its entries'.

    Candidates of one experiment are compared on one downstream task and charged on one env, so they share
    one wrapped env and one wrapped dataset: entries that set wrappers must agree with each other and with
    the experiment's; entries that set none take the experiment's (or, without one, the others').
    """
    top_given = "env_wrapper" in raw or "frame_stack" in raw
    top = parse_env_wrappers(v, "", raw.get("env_wrapper"), raw.get("frame_stack")) if top_given else None
    if top is None and not entry_wrappers:
        return ()
    reference_key, reference = ("env_wrapper/frame_stack", top) if top is not None else entry_wrappers[0]
    for ekey, wrappers in entry_wrappers:
        if wrappers != reference:
            raise v.error(
                f"{ekey}.hyperparams.env_wrapper",
                f"{list(wrappers)} differs from {reference_key.split('.')[0]}'s {list(reference)}: every candidate of "
                "an experiment runs on one env and learns from one dataset (they are compared on one task), so "
                "they share one env_wrapper/frame_stack. Set the same wrappers on every entry, or set them once "
                "at the experiment level",
            )
    if top is None and reference and len(entry_wrappers) < n_entries:
        with_keys = {ekey for ekey, _ in entry_wrappers}
        missing = next(f"candidates[{e}]" for e in range(n_entries) if f"candidates[{e}]" not in with_keys)
        raise v.error(
            f"{missing}.hyperparams",
            f"sets no env_wrapper/frame_stack while {entry_wrappers[0][0]} does: every candidate of an experiment "
            "runs on one wrapped env and learns from one wrapped dataset. Set the same wrappers on every entry, "
            "or once at the experiment level (env_wrapper: / frame_stack: next to env_id)",
        )
    return reference


def parse_experiment(path: str, name: str, raw: Any, registry: dict[str, type]) -> ExperimentConfig:
    v = Validator(path, name)
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{path}: experiment '{name}' must be a mapping of keys, got {type(raw).__name__}")
    v.unknown_keys("", raw, list(_TOP_KEYS))
    for required in ("env_id", "dataset", "candidates", "budget", "train_steps", "eval_steps"):
        if required not in raw:
            raise v.error(required, f"missing ({_TOP_KEYS[required]})")
    env_id = v.string("env_id", raw["env_id"])
    dataset = _parse_dataset(v, raw["dataset"])
    default_pretrain = raw.get("pretrain_steps")
    entry_wrappers: list[tuple[str, tuple[dict[str, Any], ...]]] = []
    candidates = expand_candidates(v, raw["candidates"], default_pretrain, registry, entry_wrappers)
    env_wrappers = _experiment_env_wrappers(v, raw, entry_wrappers, len(raw["candidates"]))
    budget = v.integer("budget", raw["budget"], minimum=1)
    train_steps = v.integer("train_steps", raw["train_steps"], minimum=1)
    eval_steps = v.integer("eval_steps", raw["eval_steps"], minimum=1)
    eval_episodes = raw.get("eval_episodes")
    if eval_episodes is not None:
        eval_episodes = v.integer("eval_episodes", eval_episodes, minimum=1)
    rule_spec, selection_rule = _parse_rule(v, raw)
    seeds_raw = raw.get("seeds", [0])
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        seeds_raw = [seeds_raw]
    if not isinstance(seeds_raw, list) or not seeds_raw:
        raise v.error("seeds", f"must be a non-empty list of integers, got {seeds_raw!r}")
    seeds = tuple(v.seed(f"seeds[{i}]", s, n_candidates=len(candidates)) for i, s in enumerate(seeds_raw))
    if len(set(seeds)) != len(seeds):
        raise v.error("seeds", f"contains duplicates: {list(seeds)}")
    fixed_reset_seed = raw.get("fixed_reset_seed", 0)
    if fixed_reset_seed is not None:
        fixed_reset_seed = v.seed("fixed_reset_seed", fixed_reset_seed)
    pseudo_value = raw.get("pseudo_value")
    if pseudo_value is not None:
        pseudo_value = v.number("pseudo_value", pseudo_value)
    device = v.string("device", raw.get("device", "auto"))
    problem = device_problem(device)
    if problem is not None:
        raise v.error("device", problem, "auto, cpu, cuda, cuda:<n> of a device this machine has, mps")
    evaluate_pretrained = v.boolean("evaluate_pretrained", raw.get("evaluate_pretrained", False))
    config = ExperimentConfig(
        name=name,
        path=path,
        env_id=env_id,
        dataset=dataset,
        candidates=tuple(candidates),
        budget=budget,
        train_steps=train_steps,
        eval_steps=eval_steps,
        rule_spec=rule_spec,
        seeds=seeds,
        eval_episodes=eval_episodes,
        fixed_reset_seed=fixed_reset_seed,
        pseudo_value=pseudo_value,
        device=device,
        eval_time_limit=None if eval_episodes is None else _registered_time_limit(v, env_id),
        env_wrappers=env_wrappers,
        evaluate_pretrained=evaluate_pretrained,
    )
    iteration = train_steps + config.eval_cost
    if config.n_iterations < 1:
        upfront = (
            f" after evaluate_pretrained's {len(candidates)} evaluations of {config.eval_cost} transitions"
            if evaluate_pretrained else ""
        )
        raise v.error(
            "budget", f"{budget} transitions{upfront} do not pay for one iteration of {iteration} (train + eval)"
        )
    try:  # what the rule needs at least, for every rule: refused here, before anything is trained
        check_budget(
            selection_rule, len(candidates), budget, train_steps, config.eval_cost,
            evaluate_pretrained=evaluate_pretrained,
        )
    except BudgetError as exc:
        raise v.error("budget", str(exc).rstrip(".")) from None
    return config
