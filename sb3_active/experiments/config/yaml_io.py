"""Reading a config file: the YAML loader (rl-zoo's number habits, duplicate keys refused) and the entry
points ``load_config`` / ``load_configs``."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any

import yaml

from sb3_active.errors import ConfigError
from sb3_active.experiments.config.algorithms import algorithm_registry
from sb3_active.experiments.config.schema import ExperimentConfig
from sb3_active.experiments.config.sections import parse_experiment

__all__ = ["load_config", "load_configs"]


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
    return {str(name): parse_experiment(path, str(name), body, registry) for name, body in raw.items()}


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
    return parse_experiment(path, name, raw[name], algorithm_registry())
