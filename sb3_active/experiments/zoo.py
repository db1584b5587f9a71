"""Experiment configs in rl-baselines3-zoo's YAML dialect.

One file holds one or more experiments; each top-level key is an experiment name::

    hopper-medium:                         # experiment name (``sb3-active run FILE -n hopper-medium``)
      env_id: Hopper-v5
      dataset:
        id: sb3active/hopper/medium-v0     # a Minari id (local, or remote with ``download: true``)
        collect:                           # recipe used only when the dataset is missing
          policy: $SB3ACTIVE_BEHAVIOR_DIR/Hopper-v5/medium.zip   # "random", a checkpoint, or train: {...}
          n_steps: !!float 1e5
      candidates:                          # every entry is expanded as a Cartesian product
        - algo: [awac, iql, calql, rebrac]
          hyperparams:                     # fixed hyperparameters, as in rl-zoo
            policy_kwargs: "dict(net_arch=[256, 256])"
          grid:                            # one axis per key; "default" = the algorithm's default,
            batch_size: [default, x0.5]    #   "x0.5" = half of it, a number = that value,
            learning_rate: [default, x0.5] #   "lin_3e-4" = a linear schedule from 3e-4 to 0;
                                           #   "a+b: [...]" sets a and b together
      pretrain_steps: !!float 2e5          # offline gradient steps per candidate
      budget: !!float 1e6                  # online transitions, training + evaluation
      train_steps: 4000                    # training transitions per iteration
      eval_steps: 1000                     # evaluation transitions per iteration
      rule: active
      rule_kwargs: {window: 3}
      seeds: [0, 1, 2, 3]                  # independent repetitions of the whole experiment

The loader mirrors rl-zoo's habits: ``!!float 1e6`` for scientific notation (plain
``1e6`` is also read as a number, YAML 1.2 style), ``policy_kwargs`` as a Python
string (parsed with a restricted evaluator: literals, ``dict(...)`` and ``nn.<Activation>``
only, never ``eval``), ``lin_<value>`` for linear schedules, ``noise_type`` /
``noise_std`` for Gaussian or Ornstein-Uhlenbeck action noise. Every key is validated; a mistake
raises one :class:`ConfigError` naming the file, the key and the allowed values, before anything
is trained.

An entry of rl-baselines3-zoo's ``hyperparams/*.yml`` can be pasted unchanged as a candidate's
``hyperparams`` (YAML anchors and ``<<:`` merges included): ``policy`` is the candidate's policy,
``n_timesteps`` is ignored with a :class:`ConfigWarning`, ``normalize`` maps to observation
normalisation with the dataset's statistics, ``n_envs: 1`` is accepted and more refused,
``train_freq: [1, "episode"]``, ``replay_buffer_class`` / ``replay_buffer_kwargs`` and
``policy_kwargs`` strings are read as the zoo reads them; ``env_wrapper`` and ``frame_stack`` wrap
the experiment's env *and* its offline data (the data is replayed through the wrappers,
``sb3_active.data.wrap_offline_data``), so every candidate of an experiment must agree on them;
``callback`` builds the zoo's callbacks for each lineage of that candidate; ``vec_env_wrapper`` is
refused (each lineage runs one plain env): see :func:`_map_zoo_keys`, :func:`parse_env_wrappers`
and :func:`parse_callbacks`.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import inspect
import itertools
import json
import math
import os
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import yaml

from sb3_active.errors import BudgetError, ConfigError
from sb3_active.numbers import is_finite_number, is_whole_number
from sb3_active.selection.budget import check_budget, iterations_in_budget
from sb3_active.selection.rules import RULES, SelectionRule, make_rule, rule_parameters

__all__ = [
    "CandidateSpec",
    "CollectRecipe",
    "ConfigError",
    "ConfigWarning",
    "DatasetSpec",
    "ExperimentConfig",
    "algorithm_registry",
    "build_callbacks",
    "build_model",
    "hyperparameter_names",
    "load_config",
    "load_configs",
    "parse_callbacks",
    "parse_env_wrappers",
    "parse_policy_kwargs",
    "resolve_env_wrappers",
    "stock_algorithms",
]

# ---------------------------------------------------------------------------- YAML loading
class _ZooLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that also reads ``1e6`` / ``3e-4`` (no dot) as floats, like YAML 1.2.

    A key given twice in one mapping is refused, naming the key and both lines (plain YAML keeps
    the last silently; ``<<`` merge keys may still be overridden).
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:  # an unhashable key: the base constructor reports it
                    continue
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping",
                        node.start_mark,
                        f"found duplicate key {key!r} (first given on line {first.line + 1})",
                        key_node.start_mark,
                    )
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


_ZooLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.VERBOSE,
    ),
    list("-+0123456789."),
)


# ---------------------------------------------------------------------------- policy_kwargs
def _activation_names() -> dict[str, Any]:
    from torch import nn

    names = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Mish", "Sigmoid", "Identity", "Softplus")
    table: dict[str, Any] = {}
    for prefix in ("nn.", "th.nn.", "torch.nn."):
        for name in names:
            table[prefix + name] = getattr(nn, name)
    for prefix in ("th.optim.", "torch.optim.", "optim."):
        for name in ("Adam", "AdamW", "RMSprop", "SGD"):
            from torch import optim

            table[prefix + name] = getattr(optim, name)
    # the zoo's feature extractors and its TF-like RMSprop, by bare name as the zoo's files write them
    from stable_baselines3.common import torch_layers
    from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike

    for name in ("FlattenExtractor", "CombinedExtractor", "NatureCNN"):
        table[name] = getattr(torch_layers, name)
        table[f"stable_baselines3.common.torch_layers.{name}"] = getattr(torch_layers, name)
    table["RMSpropTFLike"] = RMSpropTFLike
    return table


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def parse_policy_kwargs(text: str) -> dict[str, Any]:
    """Evaluate an rl-zoo ``policy_kwargs`` string safely.

    Accepted: Python literals (numbers, strings, lists, tuples, dicts, ``True``/``False``/``None``),
    ``dict(key=value, ...)`` and names of torch activations / optimizers written as
    ``nn.ReLU``, ``th.nn.Tanh``, ``torch.optim.AdamW`` ... Anything else (other calls,
    attribute access, arithmetic beyond a unary minus) is refused.

    :param text: e.g. ``"dict(net_arch=[256, 256], activation_fn=nn.ReLU)"``
    :return: the keyword dict
    :raises ValueError: (or ``TypeError``) with the offending fragment
    """
    allowed_names = _activation_names()

    def convert(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.List):
            return [convert(e) for e in node.elts]
        if isinstance(node, ast.Tuple):
            return tuple(convert(e) for e in node.elts)
        if isinstance(node, ast.Dict):
            if any(k is None for k in node.keys):
                raise ValueError("'**' unpacking is not allowed")
            return {convert(k): convert(v) for k, v in zip(node.keys, node.values)}
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            value = convert(node.operand)
            if not isinstance(value, (int, float)):
                raise TypeError(f"unary sign on a non-number in '{ast.unparse(node)}'")
            return -value if isinstance(node.op, ast.USub) else value
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict":
            if node.args:
                raise ValueError("dict(...) takes keyword arguments only")
            return {kw.arg: convert(kw.value) for kw in node.keywords if kw.arg is not None}
        dotted = _dotted(node)
        if dotted is not None and dotted in allowed_names:
            return allowed_names[dotted]
        raise ValueError(
            f"'{ast.unparse(node)}' is not allowed (only literals, dict(...), "
            "nn.<Activation> / th.optim.<Optimizer> names, and the extractors FlattenExtractor, "
            "CombinedExtractor, NatureCNN)"
        )

    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"not a Python expression ({exc.msg})") from None
    value = convert(tree.body)
    if not isinstance(value, dict):
        raise TypeError(f"must evaluate to a dict, got {type(value).__name__}")
    return value


# ---------------------------------------------------------------------------- algorithms
def algorithm_registry() -> dict[str, type]:
    """``name -> class`` of every algorithm a candidate may use (``sb3_active.offline.ALGORITHMS``)."""
    from sb3_active.offline import ALGORITHMS

    return dict(ALGORITHMS)


def stock_algorithms() -> dict[str, type]:
    """The SB3 / sb3-contrib online algorithms of :func:`algorithm_registry` (those a behaviour policy
    may be trained with): every entry that is not one of ``sb3_active.offline``'s own algorithms."""
    from sb3_active.offline import OfflineAlgorithm

    return {name: cls for name, cls in algorithm_registry().items() if not issubclass(cls, OfflineAlgorithm)}


def _constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
    params: dict[str, inspect.Parameter] = {}
    for klass in reversed(cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            sig = inspect.signature(init)
        except (TypeError, ValueError):
            continue
        for name, p in sig.parameters.items():
            if name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
                params[name] = p
    # the subclass's own signature decides the defaults
    for name, p in inspect.signature(cls.__init__).parameters.items():
        if name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            params[name] = p
    return params


#: keys of ``hyperparams``/``grid`` that are not constructor arguments (handled by ``build_model``)
_SPECIAL_HYPERPARAMS = ("noise_type", "noise_std")
#: rl-baselines3-zoo keys of a ``hyperparams/*.yml`` entry that are not constructor arguments: accepted in a
#: candidate's ``hyperparams`` so a zoo entry can be pasted unchanged, and mapped (or refused) by
#: ``_map_zoo_keys`` at load time
_ZOO_KEYS = ("policy", "n_timesteps", "normalize", "n_envs", "env_wrapper", "vec_env_wrapper", "frame_stack",
             "callback")
#: constructor arguments the experiment sets itself
_RESERVED_HYPERPARAMS = ("policy", "env", "seed", "tensorboard_log", "_init_setup_model")
#: ``replay_buffer_class`` names a config may give (the zoo writes the bare class name)
_REPLAY_BUFFER_CLASSES = ("ReplayBuffer", "DictReplayBuffer", "HerReplayBuffer", "OfflineReplayBuffer")


def hyperparameter_names(cls: type) -> list[str]:
    """The hyperparameters a candidate of algorithm ``cls`` may set: the class's own constructor arguments.

    SB3's algorithms list every hyperparameter in their own ``__init__`` and pass fixed values of the base
    classes' arguments themselves (``sde_support``, ``supported_action_spaces``, ``monitor_wrapper``,
    ``support_multi_env``): those are internals, not hyperparameters, and are not offered.
    """
    return [
        name
        for name, p in inspect.signature(cls.__init__).parameters.items()
        if name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and name not in _RESERVED_HYPERPARAMS
    ]


def _resolve_replay_buffer_class(name: str) -> type:
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
    from stable_baselines3.her import HerReplayBuffer

    from sb3_active.offline.buffers import OfflineReplayBuffer

    table = {
        "ReplayBuffer": ReplayBuffer,
        "DictReplayBuffer": DictReplayBuffer,
        "HerReplayBuffer": HerReplayBuffer,
        "OfflineReplayBuffer": OfflineReplayBuffer,
    }
    return table[name.rsplit(".", 1)[-1]]


# ---------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class CollectRecipe:
    """How to build a missing dataset with ``sb3_active.data.collect``.

    :param policy: ``"random"``, a path to an SB3 checkpoint (``$VARS`` expanded), or
        ``"train"`` to train a behaviour policy first with ``train`` (algorithm, steps, hyperparams)
    :param n_steps: transitions to record
    :param seed: collection seed
    :param deterministic: deterministic behaviour actions (default: stochastic, like Minari)
    :param action_noise: std of Gaussian noise added to the behaviour actions
    :param train: for ``policy: train``: ``{"algo": "sac", "steps": 5000, "hyperparams": {...}}``
    """

    policy: str
    n_steps: int
    seed: int = 0
    deterministic: bool = False
    action_noise: float = 0.0
    train: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "n_steps": self.n_steps,
            "seed": self.seed,
            "deterministic": self.deterministic,
            "action_noise": self.action_noise,
            "train": self.train,
        }


@dataclass(frozen=True)
class DatasetSpec:
    """The offline dataset: a Minari id, downloaded if asked, else collected with ``collect`` if missing."""

    id: str
    collect: CollectRecipe | None = None
    download: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "download": self.download, "collect": None if self.collect is None else self.collect.to_dict()}


@dataclass(frozen=True)
class CandidateSpec:
    """One candidate configuration ψⁱ: algorithm, policy and hyperparameters, as written in the YAML.

    ``hyperparams`` keeps the YAML-level values (``policy_kwargs`` as a string,
    ``lin_3e-4`` schedules, ``noise_type``/``noise_std``) so the spec stays JSON-able and
    picklable; :func:`build_model` turns them into SB3 objects.

    :param name: unique, readable name (used in logs, TensorBoard and file names)
    :param algo: key of :func:`algorithm_registry`
    :param policy: SB3 policy name
    :param hyperparams: constructor keyword arguments (grid multipliers already resolved)
    :param grid_point: the grid values that produced this candidate, as written (for reports)
    :param pretrain_steps: offline gradient steps
    :param callbacks: the zoo's ``callback`` key, ``({"class": "module.Class", "kwargs": {...}}, ...)``:
        SB3 callbacks built afresh for each lineage of this candidate (:func:`build_callbacks`) and run
        on each of its fine-tuning iterations (not during offline pretraining)
    """

    name: str
    algo: str
    policy: str
    hyperparams: dict[str, Any]
    grid_point: dict[str, Any]
    pretrain_steps: int
    callbacks: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = {
            "name": self.name,
            "algo": self.algo,
            "policy": self.policy,
            "hyperparams": self.hyperparams,
            "grid_point": self.grid_point,
            "pretrain_steps": self.pretrain_steps,
        }
        if self.callbacks:  # only when set: the specs (and fingerprints) of existing run dirs stay the same
            d["callbacks"] = [dict(c) for c in self.callbacks]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CandidateSpec:
        return cls(
            name=d["name"],
            algo=d["algo"],
            policy=d["policy"],
            hyperparams=dict(d["hyperparams"]),
            grid_point=dict(d["grid_point"]),
            pretrain_steps=int(d["pretrain_steps"]),
            callbacks=tuple(dict(c) for c in d.get("callbacks") or ()),
        )


@dataclass(frozen=True)
class ExperimentConfig:
    """A validated experiment (one top-level key of a zoo YAML file).

    Budget accounting follows SPEC §1 and is the selection core's
    (``sb3_active.selection.budget.iterations_in_budget``): ``n_iterations = budget // (train_steps
    + eval_cost)``, where an evaluation costs ``eval_steps``, or ``eval_episodes × eval_time_limit``
    when evaluating by episodes (what the live run charges at most).

    :param eval_time_limit: the env's time limit in steps (Gymnasium's registry), read by the loader
        when ``eval_episodes`` is set; not a YAML key
    :param env_wrappers: the experiment's ``env_wrapper`` and ``frame_stack`` (or its candidates', which
        must agree), ``({"class": "module.Class", "kwargs": {...}}, ...)`` innermost first: the env every
        lineage runs on and the offline data every candidate learns from are both wrapped
        (:func:`resolve_env_wrappers`, ``sb3_active.data.wrap_offline_data``)
    """

    name: str
    path: str
    env_id: str
    dataset: DatasetSpec
    candidates: tuple[CandidateSpec, ...]
    budget: int
    train_steps: int
    eval_steps: int
    rule: str
    rule_kwargs: dict[str, Any] = field(default_factory=dict)
    seeds: tuple[int, ...] = (0,)
    eval_episodes: int | None = None
    fixed_reset_seed: int | None = 0
    pseudo_value: float | None = None
    device: str = "auto"
    eval_time_limit: int | None = None
    env_wrappers: tuple[dict[str, Any], ...] = ()
    evaluate_pretrained: bool = False

    @property
    def eval_cost(self) -> int:
        """Most transitions one evaluation can take: ``eval_steps``, or ``eval_episodes × eval_time_limit``."""
        if self.eval_episodes is None:
            return self.eval_steps
        if self.eval_time_limit is None:
            raise ConfigError(
                f"{self.path}: key '{self.name}.eval_episodes': the cost of an evaluation by episodes needs "
                f"the time limit of env '{self.env_id}'"
            )
        return self.eval_episodes * self.eval_time_limit

    @property
    def n_iterations(self) -> int:
        """N: online iterations the budget pays for (as the live run plans them)."""
        upfront = len(self.candidates) * self.eval_cost if self.evaluate_pretrained else 0
        return iterations_in_budget(max(0, self.budget - upfront), self.train_steps, self.eval_cost)

    def selection_rule(self) -> SelectionRule:
        """The selection rule, built by the selection core from ``rule`` and ``rule_kwargs``."""
        return make_rule(self.rule, **self.rule_kwargs)

    @property
    def candidate_names(self) -> list[str]:
        return [c.name for c in self.candidates]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "dataset": self.dataset.to_dict(),
            "candidates": [c.to_dict() for c in self.candidates],
            "budget": self.budget,
            "train_steps": self.train_steps,
            "eval_steps": self.eval_steps,
            "rule": self.rule,
            "rule_kwargs": self.rule_kwargs,
            "seeds": list(self.seeds),
            "eval_episodes": self.eval_episodes,
            "fixed_reset_seed": self.fixed_reset_seed,
            "pseudo_value": self.pseudo_value,
            "device": self.device,
            # only when set: the fingerprints of existing run dirs stay the same
            **({"env_wrappers": [dict(w) for w in self.env_wrappers]} if self.env_wrappers else {}),
            **({"evaluate_pretrained": True} if self.evaluate_pretrained else {}),
        }

    def fingerprint(self, keys: tuple[str, ...] | None = None) -> str:
        """Short hash of the config (or of some of its keys), to refuse a run dir made by another config."""
        d = self.to_dict()
        if keys is not None:  # a key left out of to_dict when unset (env_wrappers) is left out here too
            d = {k: d[k] for k in keys if k in d}
        blob = json.dumps(d, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def candidate_seed(self, seed: int, index: int) -> int:
        """Model seed of candidate ``index`` in the repetition with experiment seed ``seed``."""
        return 1000 * int(seed) + int(index)


# ---------------------------------------------------------------------------- validation helpers
_TOP_KEYS = {
    "env_id": "Gymnasium env id the dataset was collected on and the policies are fine-tuned on",
    "dataset": "a Minari id, or {id, download, collect}",
    "candidates": "list of {algo, policy, hyperparams, grid, pretrain_steps, name}",
    "pretrain_steps": "offline gradient steps per candidate",
    "budget": "online transitions (training + evaluation)",
    "train_steps": "training transitions per iteration",
    "eval_steps": "evaluation transitions per iteration",
    "eval_episodes": "evaluate by episodes instead of transitions (null = by transitions)",
    "rule": "selection rule name",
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
_CANDIDATE_KEYS = ("algo", "policy", "hyperparams", "grid", "pretrain_steps", "name")
_MULTIPLIER = re.compile(r"^x([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)$")
_LINEAR = re.compile(r"^lin_([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)$")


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


class _Validator:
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


def _import_object(v: _Validator, key: str, path: Any) -> Any:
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


def _zoo_class_list(v: _Validator, key: str, value: Any) -> list[tuple[str, str, dict[str, Any]]]:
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


def _check_kwargs(v: _Validator, key: str, target: Any, kwargs: Mapping[str, Any], leading: int) -> None:
    """``kwargs`` must fit ``target``'s signature (after ``leading`` positional arguments, e.g. the env)."""
    try:
        signature = inspect.signature(target)
    except (TypeError, ValueError):  # builtins without a signature: checked when built
        return
    try:
        signature.bind(*([None] * leading), **kwargs)
    except TypeError as exc:
        raise v.error(key, f"arguments {dict(kwargs)} do not fit {getattr(target, '__name__', target)}: {exc}") from None


def parse_env_wrappers(v: _Validator, key: str, env_wrapper: Any, frame_stack: Any) -> tuple[dict[str, Any], ...]:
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


def parse_callbacks(v: _Validator, key: str, value: Any) -> tuple[dict[str, Any], ...]:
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


def _map_zoo_keys(
    v: _Validator, ekey: str, fixed: Mapping[str, Any], cls: type, algo: str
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
    v: _Validator, key: str, value: Any, cls: type, algo: str, fixed: Mapping[str, Any]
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


def _check_hyperparam_value(v: _Validator, key: str, name: str, value: Any, cls: type) -> Any:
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
        if not isinstance(value, str) or value.rsplit(".", 1)[-1] not in _REPLAY_BUFFER_CLASSES:
            raise v.error(key, f"unknown replay buffer class {value!r}", ", ".join(_REPLAY_BUFFER_CLASSES))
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
        if not _LINEAR.match(value):
            raise v.error(key, f"bad linear schedule {value!r}", "lin_<number>, e.g. lin_3e-4")
        if name in _VALUE_RANGES:
            _check_range(v, key, name, float(_LINEAR.match(value).group(1)))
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


def _check_range(v: _Validator, key: str, name: str, value: Any) -> None:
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


def _resolve_grid_value(v: _Validator, key: str, name: str, token: Any, params: dict[str, inspect.Parameter]) -> Any:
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


def _expand_candidates(
    v: _Validator,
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
            params = _constructor_parameters(cls)
            allowed = sorted(hyperparameter_names(cls) + list(_SPECIAL_HYPERPARAMS))
            members = [m for g in grid_names for m in axis_members[g]]
            if len(set(members)) != len(members):
                raise v.error(f"{ekey}.grid", f"a hyperparameter appears on two axes: {grid_names}")
            for member in members:
                if member in _ZOO_KEYS:
                    raise v.error(f"{ekey}.grid.{member}", f"'{member}' cannot vary on a grid; set it in hyperparams")
            algo_fixed = _map_zoo_keys(v, ekey, fixed, cls, algo)
            for hname in list(algo_fixed) + members:
                section = "hyperparams" if hname in algo_fixed else "grid"
                if hname in _RESERVED_HYPERPARAMS:
                    raise v.error(
                        f"{ekey}.{section}.{hname}",
                        f"'{hname}' is set by the experiment (seeds: top-level 'seeds'; logs: the run dir)",
                    )
                if hname not in allowed:
                    raise v.error(
                        f"{ekey}.{section}.{hname}",
                        f"not a hyperparameter of {algo}",
                        ", ".join(allowed) + " (and the rl-zoo keys " + ", ".join(_ZOO_KEYS) + ")",
                    )
            base = {
                k: _check_hyperparam_value(v, f"{ekey}.hyperparams.{k}", k, val, cls) for k, val in algo_fixed.items()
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
                            hyper[member] = _check_hyperparam_value(v, gkey, member, value, cls)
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


def _parse_dataset(v: _Validator, raw: Any) -> DatasetSpec:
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


def _parse_rule(v: _Validator, raw: Mapping[str, Any]) -> tuple[str, dict[str, Any], SelectionRule]:
    """``rule`` and ``rule_kwargs``, checked by the selection core (``selection.rules.make_rule``)."""
    rule = v.string("rule", raw.get("rule", "active"))
    if rule not in RULES:
        raise v.error("rule", f"unknown rule {rule!r}", ", ".join(sorted(RULES)))
    rule_kwargs = dict(v.mapping("rule_kwargs", raw.get("rule_kwargs") or {}))
    accepted = rule_parameters(rule)
    for k in rule_kwargs:
        if k not in accepted:
            raise v.error(f"rule_kwargs.{k}", f"not a parameter of rule '{rule}'", ", ".join(accepted) or "(none)")
    try:
        return rule, rule_kwargs, make_rule(rule, **rule_kwargs)
    except (TypeError, ValueError) as exc:
        raise v.error("rule_kwargs", f"rule '{rule}' refuses {rule_kwargs}: {exc}") from None


def _registered_time_limit(v: _Validator, env_id: str) -> int:
    """The time limit of ``env_id`` in Gymnasium's registry (the cost bound of an evaluation by episodes)."""
    import gymnasium as gym

    from sb3_active.data.envs import _register_robotics

    _register_robotics()  # PointMaze & co. are registered on import of gymnasium-robotics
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
    v: _Validator, raw: Mapping[str, Any], entry_wrappers: list[tuple[str, tuple[dict[str, Any], ...]]], n_entries: int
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


def _parse_experiment(path: str, name: str, raw: Any, registry: dict[str, type]) -> ExperimentConfig:
    v = _Validator(path, name)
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
    candidates = _expand_candidates(v, raw["candidates"], default_pretrain, registry, entry_wrappers)
    env_wrappers = _experiment_env_wrappers(v, raw, entry_wrappers, len(raw["candidates"]))
    budget = v.integer("budget", raw["budget"], minimum=1)
    train_steps = v.integer("train_steps", raw["train_steps"], minimum=1)
    eval_steps = v.integer("eval_steps", raw["eval_steps"], minimum=1)
    eval_episodes = raw.get("eval_episodes")
    if eval_episodes is not None:
        eval_episodes = v.integer("eval_episodes", eval_episodes, minimum=1)
    rule, rule_kwargs, selection_rule = _parse_rule(v, raw)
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
        rule=rule,
        rule_kwargs=rule_kwargs,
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


def _read_yaml(path: str) -> Mapping[str, Any]:
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such config file")
    try:
        with open(path) as f:
            raw = yaml.load(f, Loader=_ZooLoader)
    except yaml.YAMLError as exc:  # one line: the parser's message and its line/column marks
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text (UTF-8) YAML file ({exc}). Fix: pass the experiment's .yml file") from None
    if not isinstance(raw, Mapping) or not raw:
        raise ConfigError(f"{path}: must map experiment names to their settings (rl-zoo style), got {raw!r}")
    return raw


def load_configs(path: str | os.PathLike[str]) -> dict[str, ExperimentConfig]:
    """Load and validate every experiment of a zoo YAML file.

    :raises ConfigError: on the first problem, naming the file, the key and the allowed values
    """
    path = str(path)
    raw = _read_yaml(path)
    registry = algorithm_registry()
    return {str(name): _parse_experiment(path, str(name), body, registry) for name, body in raw.items()}


def load_config(path: str | os.PathLike[str], name: str | None = None) -> ExperimentConfig:
    """Load and validate one experiment: ``name``, or the only one in the file.

    :raises ConfigError: on the first problem, naming the file, the key and the allowed values
    """
    path = str(path)
    raw = _read_yaml(path)
    names = [str(k) for k in raw]
    if name is None:
        if len(names) > 1:
            raise ConfigError(f"{path}: holds several experiments; pick one with -n/--name. Allowed: {', '.join(names)}")
        name = names[0]
    if name not in names:
        raise ConfigError(f"{path}: no experiment '{name}'. Allowed: {', '.join(names)}")
    return _parse_experiment(path, name, raw[name], algorithm_registry())


# ---------------------------------------------------------------------------- building models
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
        if key in _SPECIAL_HYPERPARAMS:
            continue
        if key in ("policy_kwargs", "replay_buffer_kwargs") and isinstance(value, str):
            value = parse_policy_kwargs(value)
        elif key == "replay_buffer_class" and isinstance(value, str):
            value = _resolve_replay_buffer_class(value)
        elif key == "train_freq" and isinstance(value, list):
            value = tuple(value)  # SB3's (frequency, unit), e.g. (1, "episode"); the zoo writes a list
        elif isinstance(value, str) and (m := _LINEAR.match(value)):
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
