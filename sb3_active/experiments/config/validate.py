"""Checking config values: the validator primitives (each problem one ``ConfigError`` naming the file, the key
and the allowed values), seeds, devices and hyperparameter values and ranges."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

from sb3_active.errors import ConfigError
from sb3_active.experiments.config.algorithms import hyperparameter_names
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.numbers import is_finite_number, is_whole_number

__all__ = ["MAX_SEED", "device_problem"]


#: ``replay_buffer_class`` names a config may give (the zoo writes the bare class name)
#: the replay buffer classes a config may name (by class name) -> where each is defined
REPLAY_BUFFER_CLASSES: dict[str, str] = {
    "ReplayBuffer": "stable_baselines3.common.buffers.ReplayBuffer",
    "DictReplayBuffer": "stable_baselines3.common.buffers.DictReplayBuffer",
    "HerReplayBuffer": "stable_baselines3.her.HerReplayBuffer",
    "OfflineReplayBuffer": "sb3_active.offline.buffers.OfflineReplayBuffer",
}


LINEAR_SCHEDULE_PATTERN = re.compile(r"^lin_([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)$")


#: the largest seed numpy's ``np.random.seed`` (and so SB3's ``set_random_seed``) takes
MAX_SEED = 2**32 - 1


def device_problem(device: str) -> str | None:
    """Why the torch ``device`` cannot be used on this machine, or ``None`` (``"auto"``: always usable).

    A CUDA or MPS device that this machine does not have is refused: SB3 would fall back to the CPU without a
    word, and a run would train on another device than the config says.
    """
    if device == "auto":
        return None
    import torch as th

    try:
        dev = th.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        return f"{device!r} is not a torch device ({exc})"
    if dev.type == "cuda":
        count = th.cuda.device_count() if th.cuda.is_available() else 0
        if count == 0:
            return f"{device!r}: this machine has no CUDA device (SB3 would silently fall back to the CPU)"
        if dev.index is not None and dev.index >= count:
            return f"{device!r}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}"
    elif dev.type == "mps" and not th.backends.mps.is_available():
        return f"{device!r}: MPS is not available on this machine (SB3 would silently fall back to the CPU)"
    return None


class Validator:
    def __init__(self, path: str, experiment: str) -> None:
        self.path = path
        self.experiment = experiment

    def error(self, key: str, problem: str, allowed: str | None = None) -> ConfigError:
        msg = f"{self.path}: key '{self.experiment}.{key}': {problem}"
        if allowed:
            msg += f". Allowed: {allowed}"
        return ConfigError(msg)

    def unknown_keys(self, key: str, given: Mapping[str, Any], allowed: tuple[str, ...] | list[str]) -> None:
        extra = [k for k in given if k not in allowed]
        if extra:
            where = f"{key}.{extra[0]}" if key else str(extra[0])
            raise self.error(where, "unknown key", ", ".join(allowed))

    def integer(self, key: str, value: Any, minimum: int = 0, maximum: int | None = None, why: str = "") -> int:
        """A whole number in ``[minimum, maximum]`` (``why``: the reason for the maximum, for the message)."""
        if not is_whole_number(value):
            finite = "a finite integer" if isinstance(value, float) and not math.isfinite(value) else "an integer"
            raise self.error(key, f"must be {finite} (write !!float 1e6 for 1e6), got {value!r}")
        value = int(value)
        if value < minimum:
            raise self.error(key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"must be <= {maximum}{f' ({why})' if why else ''}, got {value}")
        return value

    def number(self, key: str, value: Any, minimum: float | None = None) -> float:
        """A finite number (``.nan``, ``.inf`` and ``1e400`` refused), ``>= minimum`` if given."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {value!r}")
        if not is_finite_number(value):
            raise self.error(key, f"must be a finite number, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be >= {minimum:g}, got {value!r}")
        return float(value)

    def seed(self, key: str, value: Any, n_candidates: int | None = None) -> int:
        """A seed: an integer in ``[0, 2**32 - 1]`` (numpy's and SB3's seeds); an experiment seed (``n_candidates``
        given) such that the candidates' model seeds ``1000 * seed + index`` fit too."""
        if n_candidates is None:
            return self.integer(key, value, maximum=MAX_SEED, why="numpy and SB3 take seeds below 2**32")
        return self.integer(
            key, value, maximum=(MAX_SEED - (n_candidates - 1)) // 1000,
            why=f"the model seeds 1000 * seed + index of its {n_candidates} candidate(s) must be below 2**32",
        )

    def boolean(self, key: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def string(self, key: str, value: Any) -> str:
        if not isinstance(value, str) or not value:
            raise self.error(key, f"must be a non-empty string, got {value!r}")
        return value

    def mapping(self, key: str, value: Any) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.error(key, f"must be a mapping (key: value), got {type(value).__name__}")
        return value


def check_hyperparam_value(v: Validator, key: str, name: str, value: Any, cls: type) -> Any:
    """Check one fixed hyperparameter value; returns the (JSON-able) value to keep."""
    if name == "policy_kwargs":
        if isinstance(value, str):
            try:
                parse_policy_kwargs(value)
            except (TypeError, ValueError) as exc:
                raise v.error(key, f"policy_kwargs string {value!r}: {exc}") from None
        elif not isinstance(value, Mapping):
            raise v.error(key, "policy_kwargs must be a string like \"dict(net_arch=[64, 64])\" or a mapping")
        return value
    if name == "recipe":
        from sb3_active.offline.recipes import RECIPE_NAMES

        if value not in RECIPE_NAMES:
            raise v.error(key, f"unknown recipe {value!r}", ", ".join(RECIPE_NAMES))
        return value
    if name == "noise_type":
        if isinstance(value, str):
            value = value.strip()
        if value not in ("normal", "ornstein-uhlenbeck", None):
            raise v.error(key, f"unknown noise_type {value!r}", "normal, ornstein-uhlenbeck")
        if value is not None and "action_noise" not in hyperparameter_names(cls):
            raise v.error(key, f"{cls.__name__} takes no action noise")
        return value
    if name == "noise_std":
        _check_range(v, key, name, v.number(key, value))
        return value
    if name == "train_freq":
        if isinstance(value, (list, tuple)):
            if (
                len(value) != 2
                or isinstance(value[0], bool)
                or not isinstance(value[0], int)
                or value[0] < 1
                or value[1] not in ("step", "episode")
            ):
                raise v.error(key, f"bad train_freq {value!r}", 'an integer >= 1, or [n, "step"] / [n, "episode"]')
            return [value[0], value[1]]
        return v.integer(key, value, minimum=1)
    if name == "replay_buffer_class":
        if value is None:
            return value
        if not isinstance(value, str) or value.rsplit(".", 1)[-1] not in REPLAY_BUFFER_CLASSES:
            raise v.error(key, f"unknown replay buffer class {value!r}", ", ".join(REPLAY_BUFFER_CLASSES))
        return value
    if name == "replay_buffer_kwargs":
        if isinstance(value, str):
            try:
                parse_policy_kwargs(value)
            except (TypeError, ValueError) as exc:
                raise v.error(key, f"replay_buffer_kwargs string {value!r}: {exc}") from None
        elif value is not None and not isinstance(value, Mapping):
            raise v.error(key, "replay_buffer_kwargs must be a string like \"dict(n_sampled_goal=4)\" or a mapping")
        return value
    if isinstance(value, str) and value.startswith("lin_"):
        if not LINEAR_SCHEDULE_PATTERN.match(value):
            raise v.error(key, f"bad linear schedule {value!r}", "lin_<number>, e.g. lin_3e-4")
        if name in _VALUE_RANGES:
            _check_range(v, key, name, float(LINEAR_SCHEDULE_PATTERN.match(value).group(1)))
        return value
    if name in _VALUE_RANGES:
        _check_range(v, key, name, value)
    return value


#: hyperparameter -> (kind, low, high, low inclusive, high inclusive, allowed words); ``None``: unbounded
_VALUE_RANGES: dict[str, tuple[str, float | None, float | None, bool, bool, tuple[str, ...]]] = {
    "gamma": ("number", 0.0, 1.0, True, True, ()),
    "tau": ("number", 0.0, 1.0, False, True, ()),
    "learning_rate": ("number", 0.0, None, False, False, ()),
    "actor_learning_rate": ("number", 0.0, None, False, False, ()),
    "critic_learning_rate": ("number", 0.0, None, False, False, ()),
    "batch_size": ("integer", 1, None, True, False, ()),
    "buffer_size": ("integer", 1, None, True, False, ()),
    "learning_starts": ("integer", 0, None, True, False, ()),
    "policy_delay": ("integer", 1, None, True, False, ()),
    "gradient_steps": ("integer", -1, None, True, False, ()),  # SB3: -1 = as many as the env steps collected
    "target_update_interval": ("integer", 1, None, True, False, ()),
    "target_policy_noise": ("number", 0.0, None, True, False, ()),
    "target_noise_clip": ("number", 0.0, None, True, False, ()),
    "noise_std": ("number", 0.0, None, True, False, ()),
    "expectile": ("number", 0.0, 1.0, False, False, ()),
    "ent_coef": ("number", 0.0, None, False, False, ("auto",)),
}


def _check_range(v: Validator, key: str, name: str, value: Any) -> None:
    """Refuse a value outside the range its hyperparameter can take (``gamma: 5``, ``batch_size: -32``)."""
    kind, low, high, low_in, high_in, words = _VALUE_RANGES[name]
    if isinstance(value, str) and any(value == w or value.startswith(f"{w}_") for w in words):
        return
    if value is None:
        return
    if kind == "integer":
        if not is_whole_number(value):
            raise v.error(key, f"{name} must be a finite integer, got {value!r}")
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        allowed = f" (or {', '.join(words)})" if words else ""
        raise v.error(key, f"{name} must be a number{allowed}, got {value!r}")
    x = float(value) if is_finite_number(value) else math.nan  # nan, inf, or an integer beyond a float
    below = low is not None and (x < low or (x == low and not low_in))
    above = high is not None and (x > high or (x == high and not high_in))
    if below or above or not math.isfinite(x):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        interval = f"{'[' if low_in else '('}{lo}, {hi}{']' if high_in else ')'}"
        raise v.error(key, f"{name} = {value!r} is out of range", interval)
