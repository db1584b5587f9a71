"""The ``candidates`` section: every entry validated and expanded over its grid into candidate specs."""

from __future__ import annotations

import inspect
import itertools
import re
from typing import Any

from sb3_active.experiments.config.algorithms import (
    RESERVED_HYPERPARAMS,
    SPECIAL_HYPERPARAMS,
    constructor_parameters,
    hyperparameter_names,
)
from sb3_active.experiments.config.schema import CandidateSpec
from sb3_active.experiments.config.validate import Validator, check_hyperparam_value
from sb3_active.experiments.config.zoo_compat import (
    ZOO_KEYS,
    map_zoo_keys,
    parse_callbacks,
    parse_env_wrappers,
)

_CANDIDATE_KEYS = ("algo", "policy", "hyperparams", "grid", "pretrain_steps", "name")
_MULTIPLIER = re.compile(r"^x([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)$")


def _resolve_grid_value(v: Validator, key: str, name: str, token: Any, params: dict[str, inspect.Parameter]) -> Any:
    """Turn a grid token (``default``, ``x0.5``, a value) into the hyperparameter value (``None`` = default)."""
    if token == "default":
        return None
    if isinstance(token, str) and (m := _MULTIPLIER.match(token)):
        if name not in params or params[name].default is inspect.Parameter.empty:
            raise v.error(key, f"'{token}' multiplies the algorithm's default but '{name}' has none")
        default = params[name].default
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise v.error(key, f"'{token}' needs a numeric default for '{name}', the default is {default!r}")
        scaled = default * float(m.group(1))
        if isinstance(default, int):
            scaled = max(1, round(scaled))
        return scaled
    return token


def _format_token(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def expand_candidates(
    v: Validator,
    raw: Any,
    default_pretrain_steps: int | None,
    registry: dict[str, type],
    entry_wrappers: list[tuple[str, tuple[dict[str, Any], ...]]] | None = None,
) -> list[CandidateSpec]:
    """The candidate entries, expanded over their grids, validated.

    :param entry_wrappers: filled with ``(entry key, env wrappers)`` of every entry whose hyperparams
        set ``env_wrapper`` / ``frame_stack`` (reconciled across entries by the caller)
    """
    if not isinstance(raw, list) or not raw:
        raise v.error("candidates", "must be a non-empty list of {algo, hyperparams, grid, ...} entries")
    specs: list[CandidateSpec] = []
    for e, entry in enumerate(raw):
        ekey = f"candidates[{e}]"
        if isinstance(entry, str):
            entry = {"algo": entry}
        entry = v.mapping(ekey, entry)
        v.unknown_keys(ekey, entry, _CANDIDATE_KEYS)
        if "algo" not in entry:
            raise v.error(f"{ekey}.algo", "missing", ", ".join(sorted(registry)))
        algos = entry["algo"] if isinstance(entry["algo"], list) else [entry["algo"]]
        if not algos:
            raise v.error(f"{ekey}.algo", "empty list", ", ".join(sorted(registry)))
        for a in algos:
            if not isinstance(a, str) or a.lower() not in registry:
                raise v.error(f"{ekey}.algo", f"unknown algorithm {a!r}", ", ".join(sorted(registry)))
        policy = v.string(f"{ekey}.policy", entry.get("policy", "MlpPolicy"))
        fixed = dict(v.mapping(f"{ekey}.hyperparams", entry.get("hyperparams") or {}))
        if "policy" in fixed:  # a pasted zoo entry names its policy among the hyperparameters
            zoo_policy = v.string(f"{ekey}.hyperparams.policy", fixed.pop("policy"))
            if "policy" in entry and entry["policy"] != zoo_policy:
                raise v.error(
                    f"{ekey}.hyperparams.policy",
                    f"'{zoo_policy}' contradicts {ekey}.policy '{entry['policy']}'; keep one of them",
                )
            policy = zoo_policy
        if "env_wrapper" in fixed or "frame_stack" in fixed:
            wrappers = parse_env_wrappers(
                v, f"{ekey}.hyperparams", fixed.pop("env_wrapper", None), fixed.pop("frame_stack", None)
            )
            if entry_wrappers is not None:
                entry_wrappers.append((ekey, wrappers))
        callbacks = parse_callbacks(v, f"{ekey}.hyperparams.callback", fixed.pop("callback", None))
        grid = dict(v.mapping(f"{ekey}.grid", entry.get("grid") or {}))
        # an axis "a+b" sets hyperparameters a and b together (e.g. both learning rates of Cal-QL)
        axis_members = {gname: [m.strip() for m in str(gname).split("+")] for gname in grid}
        for gname, values in grid.items():
            if not isinstance(values, list) or not values:
                raise v.error(f"{ekey}.grid.{gname}", f"must be a non-empty list of values, got {values!r}")
            for member in axis_members[gname]:
                if member in fixed:
                    raise v.error(f"{ekey}.grid.{gname}", f"'{member}' is also set in hyperparams; keep it in one place")
        pretrain_steps = entry.get("pretrain_steps", default_pretrain_steps)
        if pretrain_steps is None:
            raise v.error("pretrain_steps", "missing (set it at the top level or per candidate entry)")
        pretrain_steps = v.integer(f"{ekey}.pretrain_steps", pretrain_steps, minimum=0)
        prefix = entry.get("name")
        if prefix is not None:
            prefix = v.string(f"{ekey}.name", prefix)
        grid_names = list(grid)
        for algo in algos:
            algo = algo.lower()
            cls = registry[algo]
            params = constructor_parameters(cls)
            allowed = sorted(hyperparameter_names(cls) + list(SPECIAL_HYPERPARAMS))
            members = [m for g in grid_names for m in axis_members[g]]
            if len(set(members)) != len(members):
                raise v.error(f"{ekey}.grid", f"a hyperparameter appears on two axes: {grid_names}")
            for member in members:
                if member in ZOO_KEYS:
                    raise v.error(f"{ekey}.grid.{member}", f"'{member}' cannot vary on a grid; set it in hyperparams")
            algo_fixed = map_zoo_keys(v, ekey, fixed, cls, algo)
            for hname in list(algo_fixed) + members:
                section = "hyperparams" if hname in algo_fixed else "grid"
                if hname in RESERVED_HYPERPARAMS:
                    raise v.error(
                        f"{ekey}.{section}.{hname}",
                        f"'{hname}' is set by the experiment (seeds: top-level 'seeds'; logs: the run dir)",
                    )
                if hname not in allowed:
                    raise v.error(
                        f"{ekey}.{section}.{hname}",
                        f"not a hyperparameter of {algo}",
                        ", ".join(allowed) + " (and the rl-zoo keys " + ", ".join(ZOO_KEYS) + ")",
                    )
            base = {
                k: check_hyperparam_value(v, f"{ekey}.hyperparams.{k}", k, val, cls) for k, val in algo_fixed.items()
            }
            for combo in itertools.product(*(grid[g] for g in grid_names)):
                hyper = dict(base)
                point: dict[str, Any] = {}
                for gname, token in zip(grid_names, combo):
                    gkey = f"{ekey}.grid.{gname}"
                    point[gname] = token
                    for member in axis_members[gname]:
                        value = _resolve_grid_value(v, gkey, member, token, params)
                        if value is not None:
                            hyper[member] = check_hyperparam_value(v, gkey, member, value, cls)
                name = prefix or algo
                if point:
                    name += "-" + "-".join(f"{g}={_format_token(t)}" for g, t in point.items())
                specs.append(
                    CandidateSpec(
                        name=name,
                        algo=algo,
                        policy=policy,
                        hyperparams=hyper,
                        grid_point=point,
                        pretrain_steps=pretrain_steps,
                        callbacks=callbacks,
                    )
                )
    # unique names
    seen: dict[str, int] = {}
    unique: list[CandidateSpec] = []
    for spec in specs:
        count = seen.get(spec.name, 0)
        seen[spec.name] = count + 1
        if count:
            spec = CandidateSpec(**{**spec.__dict__, "name": f"{spec.name}-{count + 1}"})
        unique.append(spec)
    return unique
