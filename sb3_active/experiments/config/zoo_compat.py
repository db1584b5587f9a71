"""rl-baselines3-zoo compatibility in one place: the zoo's keys of a pasted ``hyperparams/*.yml`` entry mapped
(or refused), its ``env_wrapper`` / ``frame_stack`` and ``callback`` imported, checked and built (what rl_zoo3
keeps in its ``utils.py``)."""

from __future__ import annotations

import importlib
import inspect
import warnings
from collections.abc import Mapping
from typing import Any

from sb3_active.experiments.config.algorithms import hyperparameter_names
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.experiments.config.schema import CandidateSpec
from sb3_active.experiments.config.validate import Validator

__all__ = [
    "FRAME_STACK_CLASS",
    "ConfigWarning",
    "build_callbacks",
    "import_path",
    "parse_callbacks",
    "parse_env_wrappers",
    "resolve_env_wrappers",
]


#: rl-baselines3-zoo keys of a ``hyperparams/*.yml`` entry that are not constructor arguments: accepted in a
#: candidate's ``hyperparams`` so a zoo entry can be pasted unchanged, and mapped (or refused) by
#: ``map_zoo_keys`` at load time
ZOO_KEYS = ("policy", "n_timesteps", "normalize", "n_envs", "env_wrapper", "vec_env_wrapper", "frame_stack",
             "callback")


class ConfigWarning(UserWarning):
    """A config key is accepted but has no effect here (e.g. the zoo's ``n_timesteps``)."""


#: the wrapper ``frame_stack: n`` maps to (SB3's ``VecFrameStack`` layout on one env)
FRAME_STACK_CLASS = "sb3_active.data.wrappers.FrameStack1D"


def import_path(path: str) -> Any:
    """``"package.module.Name"`` -> the object, as rl-zoo imports its wrappers and callbacks.

    :raises ImportError: the module cannot be imported; ``AttributeError``: it has no such name
    """
    module, _, attr = path.rpartition(".")
    return getattr(importlib.import_module(module), attr)


def _import_object(v: Validator, key: str, path: Any) -> Any:
    """:func:`import_path`, each failure a ``ConfigError`` naming the key and the fix."""
    path = v.string(key, path)
    module, _, attr = path.rpartition(".")
    if not module or not attr:
        raise v.error(key, f"{path!r} is not an import path", "a dotted path such as 'module.ClassName'")
    try:
        return import_path(path)
    except ImportError as exc:
        raise v.error(
            key, f"cannot import module '{module}' for {path!r} ({exc}); install the package that provides it"
        ) from None
    except AttributeError:
        raise v.error(key, f"module '{module}' has no attribute '{attr}'") from None


def _zoo_class_list(v: Validator, key: str, value: Any) -> list[tuple[str, str, dict[str, Any]]]:
    """rl-zoo's syntax for wrappers and callbacks -> ``[(key, "module.Class", kwargs), ...]``.

    As the zoo's ``get_wrapper_class`` / ``get_callback_list`` read it: one ``"module.Class"``, a
    ``{"module.Class": {kwargs}}`` mapping with one key, or a list of either (applied in order).
    """
    if value in (None, "", [], {}):
        return []
    items = value if isinstance(value, list) else [value]
    out: list[tuple[str, str, dict[str, Any]]] = []
    for k, item in enumerate(items):
        ikey = f"{key}[{k}]" if isinstance(value, list) else key
        if isinstance(item, str):
            out.append((ikey, v.string(ikey, item), {}))
        elif isinstance(item, Mapping) and len(item) == 1:
            ((path, kwargs),) = item.items()
            kwargs = {} if kwargs is None else dict(v.mapping(f"{ikey}.{path}", kwargs))
            out.append((ikey, v.string(ikey, path), kwargs))
        else:
            raise v.error(
                ikey,
                f"must be 'module.Class' or a one-key mapping {{module.Class: {{kwargs}}}}, got {item!r}",
            )
    return out


def _check_kwargs(v: Validator, key: str, target: Any, kwargs: Mapping[str, Any], leading: int) -> None:
    """``kwargs`` must fit ``target``'s signature (after ``leading`` positional arguments, e.g. the env)."""
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # builtins without a signature: checked when built
        return
    try:
        signature.bind(*([None] * leading), **kwargs)
    except TypeError as exc:
        raise v.error(key, f"arguments {dict(kwargs)} do not fit {getattr(target, '__name__', target)}: {exc}") from None


def parse_env_wrappers(v: Validator, key: str, env_wrapper: Any, frame_stack: Any) -> tuple[dict[str, Any], ...]:
    """rl-zoo's ``env_wrapper`` and ``frame_stack`` -> ``({"class", "kwargs"}, ...)``, innermost first.

    ``env_wrapper`` entries are ``gym.Wrapper`` classes (or callables ``f(env, **kwargs) -> env``),
    imported and their arguments checked here; ``frame_stack: n`` (n > 1) appends
    ``FrameStack1D(n_stack=n)``, the layout SB3's ``VecFrameStack`` gives the zoo, outermost as there.
    Whether each wrapper can be replayed on the offline data (it may change observations and end
    episodes, never actions or rewards) is checked when the dataset is loaded, before any training.
    """
    import gymnasium as gym

    out: list[dict[str, Any]] = []
    for ikey, path, kwargs in _zoo_class_list(v, key + ".env_wrapper", env_wrapper):
        target = _import_object(v, ikey, path)
        if isinstance(target, type) and not issubclass(target, gym.Wrapper):
            raise v.error(ikey, f"{path} is not a gymnasium.Wrapper (VecEnv wrappers go in vec_env_wrapper)")
        if not callable(target):
            raise v.error(ikey, f"{path} is not a wrapper class or a callable")
        _check_kwargs(v, ikey, target, kwargs, leading=1)
        out.append({"class": path, "kwargs": kwargs})
    if frame_stack is not None and frame_stack is not False:
        n_stack = v.integer(key + ".frame_stack", frame_stack, minimum=1)
        if n_stack > 1:
            out.append({"class": FRAME_STACK_CLASS, "kwargs": {"n_stack": n_stack}})
    return tuple(out)


def resolve_env_wrappers(entries: Any) -> list[tuple[Any, dict[str, Any]]]:
    """``ExperimentConfig.env_wrappers`` (or its ``to_dict()`` list) -> ``[(wrapper, kwargs), ...]`` for
    ``sb3_active.data.wrap_offline_data``."""
    return [(import_path(entry["class"]), dict(entry["kwargs"])) for entry in entries or ()]


def parse_callbacks(v: Validator, key: str, value: Any) -> tuple[dict[str, Any], ...]:
    """rl-zoo's ``callback`` key -> ``({"class", "kwargs"}, ...)``, each built once here to check it.

    Every entry must be an SB3 ``BaseCallback`` subclass; one that steps an env of its own
    (``EvalCallback``) is refused, as ``ActiveO2O`` refuses it (``sb3_active.callbacks.user``).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_active.callbacks.user import check_user_callbacks
    from sb3_active.errors import CallbackError

    out: list[dict[str, Any]] = []
    for ikey, path, kwargs in _zoo_class_list(v, key, value):
        target = _import_object(v, ikey, path)
        if not (isinstance(target, type) and issubclass(target, BaseCallback)):
            raise v.error(ikey, f"{path} is not a stable_baselines3 BaseCallback subclass")
        _check_kwargs(v, ikey, target, kwargs, leading=0)
        try:
            check_user_callbacks([target(**kwargs)])
        except CallbackError as exc:
            raise v.error(ikey, str(exc).rstrip(".")) from None
        except Exception as exc:  # noqa: BLE001 - the callback's own constructor refused its arguments
            raise v.error(ikey, f"{path}({kwargs}) failed: {type(exc).__name__}: {exc}") from None
        out.append({"class": path, "kwargs": kwargs})
    return tuple(out)


def build_callbacks(spec: CandidateSpec) -> list[Any]:
    """Fresh instances of a candidate's zoo callbacks (``spec.callbacks``), for one lineage."""
    return [import_path(entry["class"])(**entry["kwargs"]) for entry in spec.callbacks]


#: keys of the zoo's ``normalize`` mapping (``VecNormalize``'s arguments)
_NORMALIZE_KEYS = ("norm_obs", "norm_reward", "gamma", "clip_obs", "clip_reward", "epsilon", "training")


def map_zoo_keys(
    v: Validator, ekey: str, fixed: Mapping[str, Any], cls: type, algo: str
) -> dict[str, Any]:
    """Map the rl-baselines3-zoo keys of a pasted ``hyperparams/*.yml`` entry to what they mean here.

    * ``n_timesteps``: ignored with a :class:`ConfigWarning` (training length is the experiment's
      ``pretrain_steps`` and what the selection rule gives a lineage of the ``budget``);
    * ``normalize``: observation normalisation with the *dataset's* mean/std (the offline algorithms'
      ``normalize_observations``), fixed for the candidate's life; reward normalisation is not applied
      (warning); stock SB3 algorithms have no such option here and are refused;
    * ``n_envs: 1`` is accepted, more is refused (one env per lineage, every transition charged);
    * ``vec_env_wrapper``: accepted when empty, otherwise refused with the reason (each lineage runs one
      plain ``gym.Env``; ``frame_stack`` is the zoo's VecFrameStack);
    * ``policy``, ``env_wrapper``, ``frame_stack`` and ``callback`` are taken out by the caller
      (:func:`parse_env_wrappers`, :func:`parse_callbacks`).

    :return: the hyperparameters with the zoo keys replaced by constructor arguments
    """
    out: dict[str, Any] = {}
    for name, value in fixed.items():
        key = f"{ekey}.hyperparams.{name}"
        if name == "n_timesteps":
            v.number(key, value)
            warnings.warn(
                f"{v.path}: key '{v.experiment}.{key}' is ignored: the zoo's total training steps have no meaning "
                "here (a candidate trains for pretrain_steps offline, then for what the selection rule gives it "
                "of the budget)",
                ConfigWarning,
                stacklevel=4,
            )
        elif name == "n_envs":
            n_envs = v.integer(key, value, minimum=1)
            if n_envs > 1:
                raise v.error(
                    key,
                    f"{n_envs} parallel envs are not supported: each lineage fine-tunes on one env of its own so "
                    "that every transition is charged to the budget (and train_freq / gradient_steps keep their "
                    "single-env meaning). Write n_envs: 1 or remove the key",
                )
        elif name == "normalize":
            out.update(_map_normalize(v, key, value, cls, algo, fixed))
        elif name == "vec_env_wrapper":
            if value in (None, [], {}, ""):
                continue
            raise v.error(
                key,
                "VecEnv wrappers are not applied: each lineage fine-tunes and is evaluated on one plain gym.Env "
                "(so that every transition is charged and a run replays on a curve bank). Use env_wrapper with "
                "gymnasium wrappers, or frame_stack for VecFrameStack; remove the key",
            )
        else:
            out[name] = value
    return out


def _map_normalize(
    v: Validator, key: str, value: Any, cls: type, algo: str, fixed: Mapping[str, Any]
) -> dict[str, Any]:
    """The zoo's ``normalize`` (``True``, a ``VecNormalize`` kwargs string or mapping) -> ``normalize_observations``."""
    if isinstance(value, str):
        try:
            value = parse_policy_kwargs(value)
        except (TypeError, ValueError) as exc:
            raise v.error(key, f"normalize string: {exc}", "true, false, or \"{'norm_obs': True, 'norm_reward': False}\"") from None
    if isinstance(value, bool):
        options = {"norm_obs": value, "norm_reward": value}
    elif isinstance(value, Mapping):
        v.unknown_keys(key, value, _NORMALIZE_KEYS)
        options = {"norm_obs": True, "norm_reward": True, **value}  # VecNormalize's defaults, as in the zoo
    else:
        raise v.error(key, f"must be true, false or a VecNormalize kwargs mapping, got {value!r}")
    norm_obs = v.boolean(f"{key}.norm_obs", options["norm_obs"])
    norm_reward = v.boolean(f"{key}.norm_reward", options["norm_reward"])
    if not norm_obs and not norm_reward:
        return {}
    if norm_reward:
        warnings.warn(
            f"{v.path}: key '{v.experiment}.{key}': reward normalisation is not applied (the offline data keeps "
            "its rewards and lineages are compared by returns in the env's units); only observations are "
            "normalised",
            ConfigWarning,
            stacklevel=5,
        )
    if not norm_obs:
        return {}
    if "normalize_observations" not in hyperparameter_names(cls):
        raise v.error(
            key,
            f"{algo} has no observation normalisation here (SB3's VecNormalize would normalise with running "
            "statistics the offline data never saw). Remove the key, or use an offline algorithm "
            "(td3bc, rebrac, iql, cql, calql, awac: normalize maps to their normalize_observations, the "
            "dataset's mean/std)",
        )
    if fixed.get("normalize_observations", True) is not True:
        raise v.error(key, "contradicts normalize_observations: false; keep one of them")
    return {"normalize_observations": True}
