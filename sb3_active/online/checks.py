"""What the online stage checks before it spends anything: the candidates, their envs, their identity.

* :func:`lineage_names` and :func:`check_model`: each candidate is an SB3 off-policy model on one
  env, with spaces, ``train_freq`` and ``learning_starts`` that an iteration of ``train_steps`` can use;
* :func:`resolve_env_factories`: the one way a training and an evaluation env factory are found
  (given, or the env of the models' offline data, :func:`dataset_env_factories`), and
  :func:`make_checked_env`, which builds one and refuses a ``VecEnv``;
* :func:`policy_fingerprint`, :func:`class_path`, :func:`import_class`: which models a run was
  started with, so a run directory is never resumed with others.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from sb3_active.errors import LineageError

__all__ = [
    "EnvFactory",
    "build_declared_env",
    "check_model",
    "class_path",
    "dataset_env_factories",
    "dataset_fingerprint",
    "declare_env",
    "declared_env_factory",
    "fingerprint_differences",
    "import_class",
    "lineage_names",
    "make_checked_env",
    "offline_data_of",
    "policy_fingerprint",
    "resolve_env_factories",
]

EnvFactory = Callable[[], gym.Env]


def offline_data_of(model: BaseAlgorithm) -> Any:
    """The ``OfflineData`` a model samples by reference (ours: ``model.offline_data``; a stock model
    given data by ``sb3_active.offline.set_offline_data``: its replay buffer's), else ``None``."""
    data = getattr(model, "offline_data", None)
    if data is None:
        data = getattr(getattr(model, "replay_buffer", None), "offline_data", None)
    return data


def dataset_env_factories(data: Any, fixed_reset_seed: int | None) -> tuple[EnvFactory, EnvFactory]:
    """The training and evaluation env factories of an ``OfflineData``: the env it was recorded on.

    Built from the dataset's env specs, as picklable ``functools.partial`` s with no dataset inside
    (factories are pickled into the run dir), with the data's ``env_wrappers`` (the wrappers its
    observations were replayed through): the training env starts episodes as the env does; the
    evaluation env (``data.eval_env_spec`` if the dataset records one, else its env spec) resets
    with ``fixed_reset_seed`` (``None``: stochastic starts).
    """
    from sb3_active.data.envs import make_env

    if data.env_spec is None:
        raise LineageError(
            f"env is required: dataset '{data.dataset_id}' records no env spec. "
            "Fix: pass env='<env id>' or env=<zero-argument factory>."
        )
    eval_spec = data.eval_env_spec if data.eval_env_spec is not None else data.env_spec
    wrappers = tuple(getattr(data, "env_wrappers", ()))  # the wrappers the data was replayed through
    train = functools.partial(make_env, data.env_spec, flatten=data.flatten_observations, wrappers=wrappers)
    evaluation = functools.partial(
        make_env, eval_spec, flatten=data.flatten_observations, fixed_reset_seed=fixed_reset_seed, wrappers=wrappers
    )
    return train, evaluation


def resolve_env_factories(
    env: str | EnvSpec | EnvFactory | None,
    eval_env: str | EnvSpec | EnvFactory | None,
    fixed_reset_seed: int | None,
    models: Sequence[BaseAlgorithm] = (),
) -> tuple[EnvFactory, EnvFactory]:
    """Zero-argument factories of the training and evaluation envs every lineage builds its copies with.

    :param env: env id, ``EnvSpec`` or factory; ``None``: the env of the models' offline data
        (:func:`dataset_env_factories` of the first model's)
    :param eval_env: same; ``None``: with ``env=None`` the dataset's evaluation env, else the training
        env wrapped in ``FixedResetSeed(fixed_reset_seed)`` (the paper's downstream task), or plain
        if ``fixed_reset_seed`` is ``None``
    :param fixed_reset_seed: reset seed of the default eval env (``None``: stochastic starts)
    """
    from sb3_active.data.envs import FixedResetSeed, make_env

    def as_factory(what: str, value: Any) -> EnvFactory:
        if isinstance(value, (str, EnvSpec)):
            return lambda: make_env(value)
        if isinstance(value, (gym.Env, VecEnv)):
            raise LineageError(
                f"{what} is an env instance ({type(value).__name__}); every lineage needs its own copy. "
                f"Fix: pass an env id (e.g. 'Pendulum-v1') or a zero-argument factory (lambda: gym.make(...))."
            )
        if callable(value):
            return value
        raise LineageError(
            f"{what} must be an env id, an EnvSpec or a zero-argument env factory, got {value!r}."
        )

    if env is None:
        data = [offline_data_of(m) for m in models]
        if not data or any(d is None for d in data):
            raise LineageError(
                "env is required: ActiveO2O fine-tunes online and builds one env per lineage. "
                "Fix: pass env='<env id>' or env=<zero-argument factory>."
            )
        env_factory, data_eval_factory = dataset_env_factories(data[0], fixed_reset_seed)
        if eval_env is None:
            return env_factory, data_eval_factory
    else:
        env_factory = as_factory("env", env)
    if eval_env is None:
        if fixed_reset_seed is None:
            eval_factory = env_factory
        else:
            seed = int(fixed_reset_seed)
            eval_factory = lambda: FixedResetSeed(env_factory(), seed)
    else:
        eval_factory = as_factory("eval_env", eval_env)
    return env_factory, eval_factory


def make_checked_env(factory: EnvFactory, what: str = "env") -> gym.Env:
    """``factory()``, refused with a clear error unless it is one plain ``gym.Env`` (``what``: its name in messages)."""
    try:
        made = factory()
    except gym.error.Error as exc:  # an unknown id, a missing dependency: Gymnasium's own errors
        raise LineageError(
            f"the {what} cannot be made ({type(exc).__name__}: {exc}). Fix: pass a registered env id (e.g. "
            "'Pendulum-v1') or a factory that builds one."
        ) from None
    if isinstance(made, VecEnv):
        n = made.num_envs
        made.close()
        raise LineageError(
            f"the {what} factory returned a VecEnv with {n} env(s); ActiveO2O needs a plain gym.Env and wraps "
            "it in a 1-env DummyVecEnv itself (n_envs > 1 is not supported: SB3's learn() may overshoot an "
            "iteration's slice by up to n_envs - 1 transitions). Fix: return gym.make(...) from the factory."
        )
    if not isinstance(made, gym.Env):
        raise LineageError(f"the {what} factory must return a gym.Env, got {type(made).__name__}.")
    return made


def lineage_names(
    models: Sequence[BaseAlgorithm] | Mapping[str, BaseAlgorithm],
) -> tuple[list[str], list[Any]]:
    """``(names, models)`` from a list (names ``"<i>_<algo>"``) or a dict name -> model."""
    if isinstance(models, Mapping):
        names, items = [str(k) for k in models], list(models.values())
    else:
        items = list(models)
        names = [f"{i}_{type(m).__name__.lower()}" for i, m in enumerate(items)]
    if not items:
        raise LineageError(
            "models is empty; give at least one SB3 off-policy model (a list or a dict name -> model)."
        )
    if len(set(names)) != len(names):
        raise LineageError(f"lineage names must be unique, got {names}.")
    if len({id(m) for m in items}) != len(items):
        raise LineageError(
            "the same model object is given twice; lineages never share weights or data. "
            "Fix: build (or load) one model per candidate."
        )
    return names, items


def check_model(model: Any, name: str, train_steps: int, env: gym.Env, warn: bool = True) -> None:
    """Refuse, with one clear error, a model the online stage cannot fine-tune on ``env``.

    :param warn: warn about settings that work but are unusual for a pretrained model (``learning_starts``);
        ``False`` when the same model is checked again (against the evaluation env)
    """
    if not isinstance(model, BaseAlgorithm):
        raise LineageError(f"lineage '{name}' is a {type(model).__name__}, not a stable-baselines3 model.")
    if not isinstance(model, OffPolicyAlgorithm):
        raise LineageError(
            f"lineage '{name}' is a {type(model).__name__}, an on-policy algorithm. ActiveO2O fine-tunes "
            "off-policy models (SAC, TD3, TQC, sb3_active.offline's algorithms ...), whose replay buffer carries "
            "over from one iteration to the next. Fix: use an off-policy algorithm."
        )
    if model.n_envs != 1:
        raise LineageError(
            f"lineage '{name}' was built with n_envs={model.n_envs}; ActiveO2O fine-tunes on one env so that "
            "every iteration takes exactly train_steps transitions. Fix: build the model on a single env."
        )
    for label, own, theirs in (
        ("observation", model.observation_space, env.observation_space),
        ("action", model.action_space, env.action_space),
    ):
        if own != theirs:
            raise LineageError(
                f"lineage '{name}': the model's {label} space {own} differs from the env's {theirs}. "
                "Fix: fine-tune on the env the model was trained for (the dataset's env, with the same wrappers)."
            )
    sampling = getattr(model, "offline_sampling", None)
    if sampling is not None and sampling != "online" and offline_data_of(model) is None:
        raise LineageError(
            f"lineage '{name}' is a {type(model).__name__} that fine-tunes with offline_sampling='{sampling}' but "
            "has no offline data attached; nothing was spent. Fix: pretrain it on the data "
            "(sb3_active.offline.pretrain), or attach it with sb3_active.offline.set_offline_data(model, data) "
            "(needed again after Model.load), or create it with offline_sampling='online'."
        )
    freq = model.train_freq
    if freq.unit == TrainFrequencyUnit.EPISODE:
        if freq.frequency != 1:
            raise LineageError(
                f"lineage '{name}' has train_freq=({freq.frequency}, 'episode'): an iteration ends after train_steps="
                f"{train_steps} transitions, which ends its episode, and SB3 would then go on collecting until "
                f"{freq.frequency} episodes end, past the iteration's slice. Fix: train_freq=(1, 'episode') (train "
                "after every episode, the iteration's last transition ending one), or (k, 'step') with k dividing "
                "train_steps."
            )
    elif train_steps % freq.frequency != 0:
        raise LineageError(
            f"lineage '{name}' has train_freq={freq.frequency} {freq.unit.value}(s); an iteration of train_steps="
            f"{train_steps} would overshoot its slice. Fix: use train_freq=(k, 'step') with k dividing train_steps, "
            "or (1, 'episode')."
        )
    if warn and model.learning_starts > model.num_timesteps:
        # SB3's meaning, over the lineage's online life (num_timesteps carries over from one iteration to the
        # next): the iterations before it collect with random actions and take no gradient step, charged
        warm_up = model.learning_starts - model.num_timesteps
        warnings.warn(
            f"lineage '{name}': learning_starts={model.learning_starts}, so its first {warm_up} online transitions "
            "take uniformly random actions and no gradient step (SB3's warm-up, counted over the lineage's whole "
            f"online life: its first {warm_up // train_steps} iteration(s) of train_steps={train_steps} leave its "
            "policy unchanged), all charged to the budget. For a pretrained model set learning_starts=0.",
            stacklevel=3,
        )
    if getattr(model, "_vec_normalize_env", None) is not None:
        raise LineageError(f"lineage '{name}' uses VecNormalize, which ActiveO2O does not support.")



def class_path(obj: Any) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def import_class(path: str) -> type:
    module, _, qualname = path.partition(":")
    target: Any = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    return target


def policy_fingerprint(model: BaseAlgorithm) -> str:
    """sha256 of the model's class and policy parameters (which models a run was started with)."""
    digest = hashlib.sha256(class_path(model).encode())
    for key, tensor in model.policy.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def dataset_fingerprint(data: Any) -> dict[str, Any]:
    """What identifies an ``OfflineData``'s content: id, transitions, episodes and a sha256 of its arrays.

    Recorded when a run starts; a dataset rewritten under the same id is then refused on resume.
    """
    digest = hashlib.sha256()
    for key in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        array = getattr(data, key, None)
        if array is None:
            continue
        for part in array.values() if isinstance(array, Mapping) else (array,):
            digest.update(key.encode())
            digest.update(str(part.dtype).encode() + str(part.shape).encode())
            digest.update(memoryview(part.__array__()).cast("B") if part.flags.c_contiguous else part.tobytes())
    episode_ids = getattr(data, "episode_ids", None)
    return {
        "dataset_id": str(getattr(data, "dataset_id", "<in-memory>")),
        "transitions": len(data.rewards),
        "episodes": None if episode_ids is None else len(set(episode_ids.tolist())),
        "sha256": digest.hexdigest(),
    }


def fingerprint_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> str | None:
    """``None`` when two :func:`dataset_fingerprint` s match, else what differs (for messages)."""
    diffs = [f"{k}: {saved.get(k)} then, {current.get(k)} now" for k in ("transitions", "episodes") if saved.get(k) != current.get(k)]
    if saved.get("sha256") != current.get("sha256"):
        diffs.append("content hash differs")
    return "; ".join(diffs) or None


# ------------------------------------------------------------------------ declarative env storage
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

    from sb3_active.data.envs import FixedResetSeed, _register_robotics
    from sb3_active.errors import RunDirError

    if not isinstance(declaration, Mapping) or declaration.get("format") != ENV_DECLARATION:
        raise RunDirError(f"not an env declaration ({ENV_DECLARATION}): {str(declaration)[:200]}")
    spec_dict = dict(declaration["spec"])
    env_id = spec_dict.get("id")
    _register_robotics()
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
