"""Building the Gymnasium environment a dataset belongs to, with the same wrappers."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec
from gymnasium.wrappers import FlattenObservation


def register_robotics() -> None:
    """Make gymnasium-robotics' envs (PointMaze, ...) known to ``gym.make``."""
    import contextlib
    import io

    try:
        # gymnasium-robotics prints a notice about its Adroit envs on import; keep the output clean.
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    except ImportError:  # pragma: no cover - gymnasium-robotics is a dependency
        pass


class FixedResetSeed(gym.Wrapper):
    """Every ``reset()`` without an explicit seed resets with the same ``seed``.

    This is the paper's downstream task: the initial state is fixed, so a
    deterministic policy has exactly one return. An explicit ``reset(seed=s)``
    still wins.
    """

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        self.fixed_seed = int(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        return self.env.reset(seed=self.fixed_seed if seed is None else seed, options=options)


def needs_flattening(space: gym.Space) -> bool:
    """Whether observations of ``space`` must pass through ``FlattenObservation`` for an MLP."""
    return isinstance(space, (gym.spaces.Dict, gym.spaces.Tuple))


def make_env(
    env: str | EnvSpec,
    flatten: bool | None = None,
    fixed_reset_seed: int | None = None,
    render_mode: str | None = None,
    wrappers: Sequence[tuple[Callable[..., gym.Env], Mapping[str, Any]]] = (),
    **kwargs: Any,
) -> gym.Env:
    """``gym.make`` plus the wrappers sb3-active's policies expect.

    Wrapping order, inside out: ``gym.make`` (with the spec's own wrappers, e.g.
    ``TimeLimit``), ``FlattenObservation``, each of ``wrappers`` in order, ``FixedResetSeed``.

    :param env: env id or spec (e.g. a Minari dataset's ``env_spec``)
    :param flatten: wrap in ``FlattenObservation``; ``None`` = when the observation
        space is a ``Dict``/``Tuple`` (same rule the data layer uses for the dataset)
    :param fixed_reset_seed: see ``FixedResetSeed``; ``None`` = stochastic starts
    :param wrappers: ``(wrapper, kwargs)`` pairs, each applied as ``wrapper(env, **kwargs)``
        (an ``OfflineData``'s ``env_wrappers``, see ``sb3_active.data.wrap_offline_data``)
    """
    register_robotics()
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    made = gym.make(env, **kwargs)
    if flatten is None:
        flatten = needs_flattening(made.observation_space)
    if flatten:
        made = FlattenObservation(made)
    for wrapper, wrapper_kwargs in wrappers:
        made = wrapper(made, **dict(wrapper_kwargs))
    if fixed_reset_seed is not None:
        made = FixedResetSeed(made, fixed_reset_seed)
    return made
