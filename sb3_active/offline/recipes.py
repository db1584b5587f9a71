"""Recipe presets: which defaults an offline algorithm starts from.

Every algorithm's constructor takes ``recipe=``:

* ``"d3rlpy"`` (default): d3rlpy 2.x's defaults, the networks, backups and
  coefficients the seed paper ran;
* ``"paper"``: the differences the algorithm's own paper / reference code makes,
  listed in ``RECIPES`` (one switch; every other default stays d3rlpy's).

Arguments passed explicitly always win over the preset; ``policy_kwargs`` are merged
key by key (yours win). In a zoo YAML file: ``recipe: paper``.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any, TypeVar

RECIPE_NAMES = ("d3rlpy", "paper")

#: ``RECIPES[algorithm]["paper"]``: constructor arguments of the paper recipe, with their source.
RECIPES: dict[str, dict[str, dict[str, Any]]] = {
    # Fujimoto & Gu 2021, sec. 5: states normalised by the dataset's mean / std.
    "td3bc": {"paper": {"normalize_observations": True}},
    # Tarasov et al. 2023 (ReBRAC), the authors' CORL code (file + value in ReBRAC's docstring):
    # offline configs/offline/rebrac/hopper/medium_v2.yaml: 3 x 256, LayerNorm critic, BC 0.01 / 0.01;
    # states standardised as d3rlpy's reproductions/offline/rebrac.py (StandardObservationScaler);
    # online algorithms/finetune/rebrac.py: lr 3e-4, batch 256, expl_noise 0, BC decay over the online budget.
    "rebrac": {
        "paper": {
            "policy_kwargs": {"net_arch": [256, 256, 256], "critic_layer_norm": True},
            "normalize_observations": True,
            "beta_actor": 0.01,
            "beta_critic": 0.01,
            "online_learning_rate": 3e-4,
            "online_batch_size": 256,
            "exploration_noise": 0.0,
            "online_actor_bc_decay_steps": "budget",
        }
    },
    # Kostrikov et al. 2021, app. B: rewards x 1000 / (max - min episode return) on locomotion,
    # cosine decay of the actor learning rate over (pre)training.
    "iql": {"paper": {"reward_scale": "return_range", "actor_lr_decay": "cosine"}},
    # Kumar et al. 2020 (official code, MuJoCo): target at an action sampled from the policy,
    # fixed conservative weight (no Lagrange multiplier).
    "cql": {"paper": {"backup": "sampled", "alpha_learning_rate": 0.0}},
    # Nakamoto et al. 2023 (official code): CQL backbone as above.
    "calql": {"paper": {"backup": "sampled", "alpha_learning_rate": 0.0}},
    # Nair et al. 2020: TD backup at a' ~ pi(.|s') without entropy term.
    "awac": {"paper": {"soft_backup": False}},
}

InitT = TypeVar("InitT", bound=Callable[..., None])


def recipe_kwargs(algorithm: str, recipe: str) -> dict[str, Any]:
    """The constructor arguments of ``recipe`` for ``algorithm`` (``{}`` for ``"d3rlpy"``)."""
    if recipe not in RECIPE_NAMES:
        raise ValueError(f"Unknown recipe '{recipe}'. Valid recipes: {', '.join(RECIPE_NAMES)}.")
    if recipe == "d3rlpy":
        return {}
    return dict(RECIPES[algorithm][recipe])


def with_recipes(algorithm: str) -> Callable[[InitT], InitT]:
    """Decorate an ``__init__`` so that it accepts ``recipe=`` (see the module docstring)."""

    def decorate(init: InitT) -> InitT:
        signature = inspect.signature(init)

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, recipe: str = "d3rlpy", **kwargs: Any) -> None:
            preset = recipe_kwargs(algorithm, recipe)
            if preset:
                bound = signature.bind_partial(self, *args, **kwargs)
                for key, value in preset.items():
                    if key == "policy_kwargs":
                        bound.arguments[key] = {**value, **(bound.arguments.get(key) or {})}
                    elif key not in bound.arguments:
                        bound.arguments[key] = value
                args, kwargs = bound.args[1:], bound.kwargs
            init(self, *args, **kwargs)
            self.recipe = recipe

        # the signature that introspection (help(), the YAML validator's list of hyperparameters) sees:
        # the wrapped constructor's, plus ``recipe``
        parameters = list(signature.parameters.values())
        extra = inspect.Parameter("recipe", inspect.Parameter.KEYWORD_ONLY, default="d3rlpy", annotation="str")
        at = next((k for k, q in enumerate(parameters) if q.kind == q.VAR_KEYWORD), len(parameters))
        __init__.__signature__ = signature.replace(parameters=[*parameters[:at], extra, *parameters[at:]])  # type: ignore[attr-defined]
        return __init__  # type: ignore[return-value]

    return decorate
