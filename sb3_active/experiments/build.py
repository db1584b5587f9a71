"""Specs to SB3 objects: YAML-level hyperparameters resolved (``lin_`` schedules, action noise, replay buffer
classes, ``policy_kwargs`` strings) and ``build_model``; the dry build of every candidate before anything is
trained (``validate_candidates``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from sb3_active.errors import ConfigError
from sb3_active.experiments.config.algorithms import SPECIAL_HYPERPARAMS, algorithm_registry
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.experiments.config.schema import CandidateSpec
from sb3_active.experiments.config.validate import (
    LINEAR_SCHEDULE_PATTERN,
    REPLAY_BUFFER_CLASSES,
    device_problem,
)
from sb3_active.experiments.config.zoo_compat import import_path

if TYPE_CHECKING:
    from sb3_active.experiments.config import ExperimentConfig

__all__ = ["build_model", "resolve_hyperparams", "validate_candidates"]


def _resolve_replay_buffer_class(name: str) -> type:
    """The class a config's ``replay_buffer_class`` names (checked against ``REPLAY_BUFFER_CLASSES`` when loaded)."""
    return import_path(REPLAY_BUFFER_CLASSES[name.rsplit(".", 1)[-1]])


def resolve_hyperparams(hyperparams: Mapping[str, Any], action_dim: int | None = None) -> dict[str, Any]:
    """YAML-level hyperparameters -> SB3 constructor keyword arguments.

    ``policy_kwargs`` strings are parsed with :func:`parse_policy_kwargs`, ``lin_<v>`` becomes
    ``LinearSchedule(v, 0, 1)`` (rl-zoo's ``linear_schedule``), ``noise_type: normal`` /
    ``ornstein-uhlenbeck`` with ``noise_std`` becomes a ``NormalActionNoise`` /
    ``OrnsteinUhlenbeckActionNoise`` (needs ``action_dim``), ``train_freq: [1, "episode"]`` a tuple,
    ``replay_buffer_class: HerReplayBuffer`` the class and a ``replay_buffer_kwargs`` string a dict.
    """
    from stable_baselines3.common.utils import LinearSchedule

    out: dict[str, Any] = {}
    noise_type = hyperparams.get("noise_type")
    noise_std = hyperparams.get("noise_std")
    for key, value in hyperparams.items():
        if key in SPECIAL_HYPERPARAMS:
            continue
        if key in ("policy_kwargs", "replay_buffer_kwargs") and isinstance(value, str):
            value = parse_policy_kwargs(value)
        elif key == "replay_buffer_class" and isinstance(value, str):
            value = _resolve_replay_buffer_class(value)
        elif key == "train_freq" and isinstance(value, list):
            value = tuple(value)  # SB3's (frequency, unit), e.g. (1, "episode"); the zoo writes a list
        elif isinstance(value, str) and (m := LINEAR_SCHEDULE_PATTERN.match(value)):
            value = LinearSchedule(float(m.group(1)), 0.0, 1.0)
        out[key] = value
    if noise_type == "normal":
        import numpy as np
        from stable_baselines3.common.noise import NormalActionNoise

        if action_dim is None:
            raise ValueError("noise_type needs the action dimension")
        std = 0.1 if noise_std is None else float(noise_std)
        out["action_noise"] = NormalActionNoise(np.zeros(action_dim), std * np.ones(action_dim))
    elif noise_type == "ornstein-uhlenbeck":  # as rl-zoo builds it: mean 0, sigma noise_std on every dimension
        import numpy as np
        from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

        if action_dim is None:
            raise ValueError("noise_type needs the action dimension")
        std = 0.1 if noise_std is None else float(noise_std)
        out["action_noise"] = OrnsteinUhlenbeckActionNoise(np.zeros(action_dim), std * np.ones(action_dim))
    return out


def build_model(
    spec: CandidateSpec,
    env: Any,
    seed: int,
    tensorboard_log: str | None = None,
    device: str = "auto",
    verbose: int = 0,
) -> Any:
    """Instantiate the SB3 model of a candidate on ``env``."""
    cls = algorithm_registry()[spec.algo]
    action_dim = int(env.action_space.shape[0]) if getattr(env.action_space, "shape", None) else None
    kwargs = resolve_hyperparams(spec.hyperparams, action_dim)
    kwargs.setdefault("device", device)
    kwargs.setdefault("verbose", verbose)
    return cls(spec.policy, env, seed=seed, tensorboard_log=tensorboard_log, **kwargs)


# ---------------------------------------------------------------------------- the dry build
def validate_candidates(config: ExperimentConfig, data: Any) -> None:
    """Build every candidate's model once, cheaply, before anything is trained, and refuse bad values.

    Each candidate is built on the dataset's env on the CPU, takes one offline gradient step (a
    wrong batch size or learning rate fails there, not in a worker after the others trained), and
    passes the online stage's checks (``train_freq`` against ``train_steps``, offline data attached).
    A failure names the candidate and, when removing one hyperparameter makes it build, that key.

    :raises ConfigError: naming the config file, the candidate, the key and the cause
    """
    import warnings

    from sb3_active.errors import LineageError
    from sb3_active.offline import pretrain
    from sb3_active.online.checks import check_model
    from sb3_active.online.rng import isolated_rng

    problem = device_problem(config.device)  # load_config checked it; a config built in Python is checked here
    if problem is not None:
        raise ConfigError(
            f"{config.path}: key '{config.name}.device': {problem}. "
            "Allowed: auto, cpu, cuda, cuda:<n> of a device this machine has, mps"
        )
    env = data.make_env(eval=False)

    def attempt(candidate: CandidateSpec) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = build_model(candidate, env, seed=0, device="cpu")
            pretrain(model, data, 1, progress_bar=False)  # attaches the data the online checks look for
            check_model(model, candidate.name, config.train_steps, env)

    try:
        with isolated_rng():
            for candidate in config.candidates:
                try:
                    attempt(candidate)
                except Exception as exc:  # noqa: BLE001 - any failure here is a bad value of this candidate
                    if isinstance(exc, LineageError):  # the online stage's checks name the key already
                        raise ConfigError(
                            f"{config.path}: candidate '{candidate.name}': {exc} Nothing was trained."
                        ) from None
                    key = _culprit_key(candidate, attempt)
                    value = candidate.policy if key == "policy" else candidate.hyperparams.get(key)
                    where = f"key '{key}' = {value!r}" if key else f"hyperparameters {candidate.hyperparams}"
                    cause = (str(exc).strip().splitlines() or [""])[0]  # torch appends C++ frames on more lines
                    raise ConfigError(
                        f"{config.path}: experiment '{config.name}', candidate '{candidate.name}' ({candidate.algo}), "
                        f"{where}: the model cannot be built or trained ({type(exc).__name__}: {cause[:300]}). "
                        "Nothing was trained. Fix: correct that value."
                    ) from None
    finally:
        env.close()


def _culprit_key(candidate: CandidateSpec, attempt: Callable[[CandidateSpec], None]) -> str | None:
    """The one hyperparameter (or ``policy``) without which ``candidate`` builds, if there is one."""
    fields = candidate.to_dict()
    trials = [(k, {**fields, "hyperparams": {n: v for n, v in candidate.hyperparams.items() if n != k}})
              for k in candidate.hyperparams]
    if candidate.policy != "MlpPolicy":
        trials.append(("policy", {**fields, "policy": "MlpPolicy"}))
    for key, trial in trials:
        try:
            attempt(CandidateSpec.from_dict(trial))
        except Exception:  # noqa: BLE001, S112 - still failing: not this key
            continue
        return key
    return None
