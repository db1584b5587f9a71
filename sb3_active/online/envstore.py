"""The run's envs on disk, for ``ActiveO2O.load``: declared as JSON (``envs.json``) when they can be, else pickled.

:func:`declare_env` describes the env a factory builds (its ``EnvSpec`` and reset seed);
:func:`build_declared_env` rebuilds it without running code the file names; :func:`save_env_factories` /
:func:`load_env_factories` write and read a run dir's ``envs.json`` (and ``env_factories.pkl``, for factories
JSON cannot declare, opened only with ``trust_pickles=True``).
"""

from __future__ import annotations

import functools
import importlib
import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_active.errors import RunDirError
from sb3_active.online.envs import EnvFactory, resolve_env_factories
from sb3_active.online.fingerprints import class_path
from sb3_active.storage import atomic_write_bytes, atomic_write_json, read_json_file

__all__ = [
    "ENV_DECLARATION",
    "build_declared_env",
    "declare_env",
    "declared_env_factory",
    "load_env_factories",
    "save_env_factories",
]

#: format tag of an env declaration (``envs.json``)
ENV_DECLARATION = "sb3-active/env-v1"


def _outer_fixed_seed(env: gym.Env) -> tuple[int | None, bool]:
    """``(seed, ok)``: the outermost ``FixedResetSeed``'s seed (``None``: none); ``ok=False`` when one sits deeper."""
    from sb3_active.data.envs import FixedResetSeed

    seed = env.fixed_seed if isinstance(env, FixedResetSeed) else None
    inner = env.env if isinstance(env, FixedResetSeed) else env
    while inner is not None:
        if isinstance(inner, FixedResetSeed):
            return seed, False
        inner = getattr(inner, "env", None)
    return seed, True


def _describe_env(env: gym.Env) -> dict[str, Any] | None:
    spec = env.spec
    if spec is None:
        return None
    seed, ok = _outer_fixed_seed(env)
    if not ok:
        return None
    try:
        spec_dict = json.loads(spec.to_json())
    except (ValueError, TypeError):  # kwargs or wrappers that JSON cannot hold
        return None
    wrappers = list(spec_dict.get("additional_wrappers") or [])
    if seed is not None:
        if not wrappers or wrappers[-1].get("entry_point") != "sb3_active.data.envs:FixedResetSeed":
            return None
        wrappers = wrappers[:-1]
    if any(w.get("kwargs") is None for w in wrappers):  # a wrapper that does not record its arguments
        return None
    spec_dict["additional_wrappers"] = wrappers
    return {"format": ENV_DECLARATION, "spec": spec_dict, "fixed_reset_seed": seed}


def _resolve_entry_point(entry_point: Any, what: str) -> Any:
    from sb3_active.errors import RunDirError

    if not isinstance(entry_point, str) or ":" not in entry_point:
        raise RunDirError(f"{what}: entry point {entry_point!r} is not 'module:Name'.")
    module, _, name = entry_point.partition(":")
    try:
        target: Any = importlib.import_module(module)
        for part in name.split("."):
            target = getattr(target, part)
    except (ImportError, AttributeError) as exc:
        raise RunDirError(f"{what}: entry point {entry_point!r} cannot be imported ({exc}).") from None
    return target


def build_declared_env(declaration: Mapping[str, Any]) -> gym.Env:
    """The env an :func:`declare_env` declaration describes, built without running code named by the file.

    Only a *registered* env id is built, with its registered entry point (a declaration naming
    another one is refused), and only wrappers whose entry points are ``gymnasium.Wrapper``
    subclasses are applied; everything else in the declaration is JSON data (kwargs, time limit).

    :raises RunDirError: a declaration that is malformed or names code other than the above
    """
    from gymnasium.envs.registration import EnvSpec

    from sb3_active.data.envs import FixedResetSeed, register_robotics
    from sb3_active.errors import RunDirError

    if not isinstance(declaration, Mapping) or declaration.get("format") != ENV_DECLARATION:
        raise RunDirError(f"not an env declaration ({ENV_DECLARATION}): {str(declaration)[:200]}")
    spec_dict = dict(declaration["spec"])
    env_id = spec_dict.get("id")
    register_robotics()
    registered = gym.registry.get(env_id)
    if registered is None:
        raise RunDirError(
            f"env id {env_id!r} of the run is not registered in this process. Fix: import the module that "
            "registers it before loading, or pass env= and eval_env=."
        )
    own = registered.entry_point
    own = own if isinstance(own, str) else class_path(own)
    if spec_dict.get("entry_point") != own:
        raise RunDirError(
            f"the run's env declaration names entry point {spec_dict.get('entry_point')!r} for {env_id!r}, whose "
            f"registered entry point is {own!r}; refused (it would run code the run directory names). Fix: pass "
            "env= and eval_env=."
        )
    for wrapper in spec_dict.get("additional_wrappers") or []:
        target = _resolve_entry_point(wrapper.get("entry_point"), f"wrapper {wrapper.get('name')!r}")
        if not (isinstance(target, type) and issubclass(target, gym.Wrapper)):
            raise RunDirError(
                f"the run's env declaration names {wrapper.get('entry_point')!r} as a wrapper, which is not a "
                "gymnasium.Wrapper subclass; refused. Fix: pass env= and eval_env=."
            )
    env = gym.make(EnvSpec.from_json(json.dumps(spec_dict)))
    seed = declaration.get("fixed_reset_seed")
    return env if seed is None else FixedResetSeed(env, int(seed))


def declared_env_factory(declaration: Mapping[str, Any]) -> EnvFactory:
    """A picklable zero-argument factory of :func:`build_declared_env`."""
    build_declared_env(declaration).close()  # refuse a bad declaration now, not inside a lineage
    return functools.partial(build_declared_env, dict(declaration))


def declare_env(factory: EnvFactory) -> dict[str, Any] | None:
    """A JSON declaration of the env ``factory`` builds (its ``EnvSpec``: id, kwargs, time limit,
    wrappers, plus the ``FixedResetSeed`` seed), or ``None`` when the env cannot be declared.

    An env is declared only if rebuilding it from the declaration gives the same spec, spaces and
    reset seed; else (an unregistered env class, a wrapper that does not record its arguments, a
    ``VecEnv``) the caller keeps the factory as a pickle, which ``ActiveO2O.load`` only opens
    with ``trust_pickles=True``.
    """
    try:
        env = factory()
    except Exception:  # noqa: BLE001 - a factory that fails here is reported by make_checked_env
        return None
    try:
        if not isinstance(env, gym.Env):
            return None
        declaration = _describe_env(env)
        if declaration is None:
            return None
        try:
            rebuilt = build_declared_env(declaration)
        except Exception:  # noqa: BLE001 - not rebuildable: not declarable
            return None
        try:
            same = (
                rebuilt.spec is not None
                and rebuilt.spec.to_json() == env.spec.to_json()
                and rebuilt.observation_space == env.observation_space
                and rebuilt.action_space == env.action_space
                and _outer_fixed_seed(rebuilt) == _outer_fixed_seed(env)
                and type(rebuilt.unwrapped) is type(env.unwrapped)
            )
        finally:
            rebuilt.close()
        return declaration if same else None
    finally:
        env.close()


def save_env_factories(run_dir: Path, env_factory: EnvFactory, eval_factory: EnvFactory) -> None:
    """Store the envs for ``load``: declared as JSON (``envs.json``) when they can be, else pickled.

    ``envs.json`` holds each env's ``EnvSpec`` (id, kwargs, time limit, wrappers) and its reset
    seed, rebuilt on load without running code from the run dir (:func:`build_declared_env`).
    Factories that cannot be declared (unregistered env classes, wrappers that do not record
    their arguments) are pickled into ``env_factories.pkl``, which ``load`` opens only with
    ``trust_pickles=True``.
    """
    declared = {"env": declare_env(env_factory), "eval_env": declare_env(eval_factory)}
    atomic_write_json(run_dir / "envs.json", {"format": "sb3-active/envs", **declared})
    if declared["env"] is not None and declared["eval_env"] is not None:
        (run_dir / "env_factories.pkl").unlink(missing_ok=True)
        return
    import io

    import cloudpickle

    from sb3_active.data import OfflineData

    class FactoryPickler(cloudpickle.Pickler):
        def reducer_override(self, obj: Any) -> Any:
            if isinstance(obj, OfflineData):
                raise TypeError("an env factory holds an OfflineData (a run dir never stores datasets)")
            return super().reducer_override(obj)

    buffer = io.BytesIO()
    try:
        FactoryPickler(buffer).dump((env_factory, eval_factory))
    except Exception as exc:  # noqa: BLE001 - any pickling failure means: pass env= to load()
        warnings.warn(
            f"the env factories cannot be declared as JSON nor pickled ({exc}); ActiveO2O.load({str(run_dir)!r}) "
            "will need env= and eval_env=.",
            stacklevel=3,
        )
        return
    atomic_write_bytes(run_dir / "env_factories.pkl", buffer.getvalue())


def load_env_factories(
    run_dir: Path, config: Mapping[str, Any], env: Any, eval_env: Any, trust_pickles: bool
) -> tuple[EnvFactory, EnvFactory]:
    """The run's env factories: given, declared (``envs.json``), or unpickled when trusted."""
    if env is not None:
        return resolve_env_factories(env, eval_env, config["fixed_reset_seed"])
    declared_file = run_dir / "envs.json"
    declared: dict[str, Any] = {}
    if declared_file.exists():
        declared = read_json_file(declared_file, "the run's env declarations", "pass env= and eval_env=.")
    if declared.get("env") is not None and (eval_env is not None or declared.get("eval_env") is not None):
        env_factory = declared_env_factory(declared["env"])
        if eval_env is not None:
            return env_factory, resolve_env_factories(env_factory, eval_env, None)[1]
        return env_factory, declared_env_factory(declared["eval_env"])
    pickled = run_dir / "env_factories.pkl"
    if not pickled.exists():
        raise RunDirError(
            f"'{run_dir}' holds no env declaration (envs.json) nor env factories. "
            "Fix: ActiveO2O.load(run_dir, env=..., eval_env=...)."
        )
    if not trust_pickles:
        raise RunDirError(
            f"the run's env factories are custom code, kept only as a pickle ('{pickled}'); unpickling runs "
            "whatever code that file names, so ActiveO2O.load never does it unasked. Fix: pass the envs "
            "again, ActiveO2O.load(run_dir, env=..., eval_env=...), or trust_pickles=True if you trust "
            "everyone who could write to this run directory."
        )
    import cloudpickle

    try:
        env_factory, eval_factory = cloudpickle.loads(pickled.read_bytes())
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign pickle: one clear error
        raise RunDirError(
            f"'{pickled}' cannot be unpickled ({type(exc).__name__}: {str(exc)[:200]}). "
            "Fix: ActiveO2O.load(run_dir, env=..., eval_env=...)."
        ) from None
    if eval_env is not None:
        eval_factory = resolve_env_factories(env_factory, eval_env, None)[1]
    return env_factory, eval_factory
