"""Lazy public names for a package ``__init__``: a name is imported from its module on first use (PEP 562), so
importing the package, or one of its torch-free subpackages, does not import everything it exports."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, namespace: dict[str, Any], exports: Mapping[str, str], names: list[str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of package ``package``.

    :param package: the package's ``__name__``
    :param namespace: the package's ``globals()`` (a name is cached there once imported)
    :param exports: public name -> the module that defines it
    :param names: the package's ``__all__``
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module '{package}' has no attribute '{name}'")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(names)

    return __getattr__, __dir__
