"""The algorithms a candidate may name, and the hyperparameters each of them takes."""

from __future__ import annotations

import inspect

__all__ = ["algorithm_registry", "hyperparameter_names", "stock_algorithms"]


def algorithm_registry() -> dict[str, type]:
    """``name -> class`` of every algorithm a candidate may use (``sb3_active.offline.ALGORITHMS``)."""
    from sb3_active.offline import ALGORITHMS

    return dict(ALGORITHMS)


def stock_algorithms() -> dict[str, type]:
    """The SB3 / sb3-contrib online algorithms of :func:`algorithm_registry` (those a behaviour policy
    may be trained with): every entry that is not one of ``sb3_active.offline``'s own algorithms."""
    from sb3_active.offline import OfflineAlgorithm

    return {name: cls for name, cls in algorithm_registry().items() if not issubclass(cls, OfflineAlgorithm)}


def constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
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
SPECIAL_HYPERPARAMS = ("noise_type", "noise_std")


#: constructor arguments the experiment sets itself
RESERVED_HYPERPARAMS = ("policy", "env", "seed", "tensorboard_log", "_init_setup_model")


def hyperparameter_names(cls: type) -> list[str]:
    """The hyperparameters a candidate of algorithm ``cls`` may set: the class's own constructor arguments.

    SB3's algorithms list every hyperparameter in their own ``__init__`` and pass fixed values of the base
    classes' arguments themselves (``sde_support``, ``supported_action_spaces``, ``monitor_wrapper``,
    ``support_multi_env``): those are internals, not hyperparameters, and are not offered.
    """
    return [
        name
        for name, p in inspect.signature(cls.__init__).parameters.items()
        if name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and name not in RESERVED_HYPERPARAMS
    ]
