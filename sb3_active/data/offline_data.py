"""``OfflineData``: the transitions of an offline dataset as flat float32 arrays.

This is the one object every other layer consumes: the offline algorithms
(``sb3_active.offline``) sample from it, ``fill_replay_buffer`` copies it into a
stock SB3 ``ReplayBuffer``, and ``make_env`` recovers the environment the data
came from, with the same observation wrappers, so that a policy trained on the
data runs unchanged on the env.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_active.data.errors import DatasetError

if TYPE_CHECKING:
    from stable_baselines3.common.buffers import ReplayBuffer

_ARRAY_FIELDS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminations",
    "truncations",
)


@dataclass(eq=False)
class OfflineData:
    """Transitions ``(s_k, a_k, r_k, s_{k+1})`` of an offline dataset.

    All arrays have the same first dimension ``n_transitions`` and are float32
    (``episode_ids`` is int64). Arrays are made read-only on construction, so that
    many models can share one copy without any of them changing it.

    :param observations: ``(n, obs_dim)`` observation ``s_k`` (flattened if the
        env has a ``Dict`` observation space, in ``FlattenObservation`` order)
    :param actions: ``(n, act_dim)`` action ``a_k``
    :param rewards: ``(n,)`` reward ``r_k``
    :param next_observations: ``(n, obs_dim)`` observation ``s_{k+1}``
    :param terminations: ``(n,)`` 1.0 where ``s_{k+1}`` is terminal (the TD "done" flag)
    :param truncations: ``(n,)`` 1.0 where the episode was cut by a time limit at ``k``
        (never a TD "done": bootstrapping continues through a truncation)
    :param episode_ids: ``(n,)`` index of the episode each transition belongs to
        (0-based, contiguous, transitions of an episode are consecutive)
    :param observation_space: the (flattened) ``Box`` observation space the arrays live in
    :param action_space: the ``Box`` action space
    :param dataset_id: Minari id or path the data came from (for error messages, logs)
    :param env_spec: Gymnasium ``EnvSpec`` used to collect the data, if known
    :param eval_env_spec: Gymnasium ``EnvSpec`` to evaluate on, if the dataset names one
    :param flatten_observations: whether the env's observations must be wrapped in
        ``FlattenObservation`` to match ``observations`` (``Dict`` spaces)
    :param metadata: free-form dataset metadata (behaviour policy, ref scores, ...)
    :param env_wrappers: ``(wrapper, kwargs)`` pairs the observations were recorded (or
        replayed, see ``sb3_active.data.wrap_offline_data``) through, in order from the
        innermost; ``make_env`` applies them, each as ``wrapper(env, **kwargs)``, after
        ``FlattenObservation`` and before ``FixedResetSeed``
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    episode_ids: np.ndarray
    observation_space: spaces.Box
    action_space: spaces.Box
    dataset_id: str = "<in-memory>"
    env_spec: Any = None
    eval_env_spec: Any = None
    flatten_observations: bool = False
    metadata: dict[str, Any] = field(default_factory=dict)
    env_wrappers: tuple = ()

    def __post_init__(self) -> None:
        n = len(self.observations)
        if n == 0:
            raise DatasetError(
                f"Dataset '{self.dataset_id}' has no transitions. "
                "Fix: collect or download a dataset with at least one complete episode."
            )
        for name in _ARRAY_FIELDS:
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            if len(arr) != n:
                raise DatasetError(
                    f"Dataset '{self.dataset_id}': '{name}' has {len(arr)} rows but 'observations' has {n}. "
                    "Fix: every array must hold one row per transition."
                )
            setattr(self, name, arr)
        self.episode_ids = np.ascontiguousarray(self.episode_ids, dtype=np.int64)
        if self.episode_ids.shape != (n,):
            raise DatasetError(
                f"Dataset '{self.dataset_id}': 'episode_ids' must have shape ({n},), got {self.episode_ids.shape}."
            )
        for name in ("observations", "next_observations", "actions"):
            arr = getattr(self, name)
            if arr.ndim == 1:
                setattr(self, name, arr.reshape(n, 1))
        for name in ("rewards", "terminations", "truncations"):
            arr = getattr(self, name)
            if arr.ndim != 1:
                setattr(self, name, arr.reshape(n))
        self._validate()
        for name in (*_ARRAY_FIELDS, "episode_ids"):
            getattr(self, name).flags.writeable = False

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        for name in _ARRAY_FIELDS:
            arr = getattr(self, name)
            bad = ~np.isfinite(arr)
            if bad.any():
                k = int(np.argwhere(bad)[0][0])
                raise DatasetError(
                    f"Dataset '{self.dataset_id}': '{name}' contains NaN or inf "
                    f"({int(bad.sum())} values, first at transition {k}, episode {int(self.episode_ids[k])}). "
                    "Fix: drop or repair those episodes before training (e.g. minari's filter_episodes)."
                )
        obs_shape = self.observation_space.shape
        if self.observations.shape[1:] != obs_shape or self.next_observations.shape[1:] != obs_shape:
            raise DatasetError(
                f"Dataset '{self.dataset_id}': observations have shape {self.observations.shape[1:]} per step "
                f"but the environment's observation space has shape {obs_shape}. "
                "Fix: use the environment the dataset was collected on (or its FlattenObservation wrapper)."
            )
        act_shape = self.action_space.shape
        if self.actions.shape[1:] != act_shape:
            raise DatasetError(
                f"Dataset '{self.dataset_id}': actions have shape {self.actions.shape[1:]} per step "
                f"but the environment's action space has shape {act_shape}. "
                "Fix: use the environment the dataset was collected on."
            )
        low, high = self.action_space.low, self.action_space.high
        tol = 1e-5 * np.maximum(1.0, np.abs(high - low))
        outside = (self.actions < low - tol) | (self.actions > high + tol)
        if outside.any():
            k, d = (int(v) for v in np.argwhere(outside)[0])
            raise DatasetError(
                f"Dataset '{self.dataset_id}': {int(outside.any(axis=1).sum())} actions lie outside the "
                f"environment's action space [{low.min()}, {high.max()}] (first: transition {k}, "
                f"dimension {d}, value {self.actions[k, d]}). "
                "Fix: clip the actions to the action space when collecting, or use the matching environment."
            )
        for name in ("terminations", "truncations"):
            arr = getattr(self, name)
            if not np.isin(arr, (0.0, 1.0)).all():
                raise DatasetError(f"Dataset '{self.dataset_id}': '{name}' must be 0/1 flags.")

    # ------------------------------------------------------------------ shape info
    @property
    def n_transitions(self) -> int:
        return len(self.observations)

    def __len__(self) -> int:
        return self.n_transitions

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ids[-1]) + 1

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))

    @property
    def act_dim(self) -> int:
        return int(np.prod(self.action_space.shape))

    @property
    def nbytes(self) -> int:
        """Bytes held by the transition arrays."""
        return sum(getattr(self, name).nbytes for name in (*_ARRAY_FIELDS, "episode_ids"))

    def episode_starts(self) -> np.ndarray:
        """``(n_episodes + 1,)`` index of each episode's first transition, then ``n_transitions``."""
        change = np.flatnonzero(np.diff(self.episode_ids)) + 1
        return np.concatenate(([0], change, [self.n_transitions])).astype(np.int64)

    def episode_returns(self) -> np.ndarray:
        """``(n_episodes,)`` undiscounted return of each episode."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts()[:-1])

    # ------------------------------------------------------------------ targets
    def returns_to_go(self, gamma: float) -> np.ndarray:
        """Discounted Monte-Carlo return from each transition to the end of its episode.

        ``G_k = r_k + gamma * G_{k+1}`` inside an episode, ``G`` of the last
        transition = its reward. (Cal-QL uses this as the lower bound of Q; for an
        episode cut by a time limit this is the return *observed*, the usual choice.)

        :param gamma: discount factor in [0, 1]
        :return: ``(n_transitions,)`` float32
        """
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        cache = self.__dict__.setdefault("_rtg_cache", {})
        if gamma in cache:
            return cache[gamma]
        rtg = np.empty(self.n_transitions, dtype=np.float64)
        rewards = self.rewards.astype(np.float64)
        starts = self.episode_starts()
        # Vectorised over episodes: walk backwards over the position within an episode.
        lengths = np.diff(starts)
        ends = starts[1:] - 1
        acc = np.zeros(len(lengths))
        for offset in range(int(lengths.max())):
            alive = lengths > offset
            idx = ends[alive] - offset
            acc[alive] = rewards[idx] + gamma * acc[alive]
            rtg[idx] = acc[alive]
        out = rtg.astype(np.float32)
        out.flags.writeable = False
        cache[gamma] = out
        return out

    def observation_statistics(self, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and std of the observations (TD3+BC's normalisation).

        :return: ``(mean, std)`` each ``(obs_dim,)`` float32, ``std`` floored at ``eps``
        """
        mean = self.observations.mean(axis=0, dtype=np.float64)
        std = self.observations.std(axis=0, dtype=np.float64) + eps
        return mean.astype(np.float32), std.astype(np.float32)

    # ------------------------------------------------------------------ SB3 buffers
    def to_replay_buffer(self, buffer_size: int | None = None, device: str = "auto", **kwargs: Any) -> ReplayBuffer:
        """A new SB3 ``ReplayBuffer`` holding every transition (plus room for more).

        :param buffer_size: capacity; default = the number of transitions
        :param kwargs: passed to ``ReplayBuffer`` (e.g. ``optimize_memory_usage``)
        """
        from stable_baselines3.common.buffers import ReplayBuffer

        size = self.n_transitions if buffer_size is None else int(buffer_size)
        buffer = ReplayBuffer(size, self.observation_space, self.action_space, device=device, **kwargs)
        fill_replay_buffer(buffer, self)
        return buffer

    # ------------------------------------------------------------------ environment
    def make_env(
        self,
        eval: bool = True,
        fixed_reset_seed: int | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> gym.Env:
        """Recover the dataset's environment with the wrappers its observations need.

        Inside out: the spec's env (with its ``TimeLimit``), ``FlattenObservation`` if
        ``flatten_observations``, each of ``env_wrappers``, then ``FixedResetSeed``.

        :param eval: use the dataset's evaluation env spec when it has one
        :param fixed_reset_seed: if given, every ``reset()`` without an explicit seed
            resets with this seed (the paper's fixed initial state)
        :param kwargs: extra ``gym.make`` keyword arguments
        """
        from sb3_active.data.envs import make_env

        spec = self.eval_env_spec if (eval and self.eval_env_spec is not None) else self.env_spec
        if spec is None:
            raise DatasetError(
                f"Dataset '{self.dataset_id}' records no environment spec. "
                "Fix: build the env yourself with sb3_active.data.make_env(env_id)."
            )
        return make_env(
            spec,
            flatten=self.flatten_observations,
            fixed_reset_seed=fixed_reset_seed,
            render_mode=render_mode,
            wrappers=self.env_wrappers,
            **kwargs,
        )

    def __repr__(self) -> str:
        wrappers = ""
        if self.env_wrappers:
            names = ", ".join(getattr(w, "__name__", type(w).__name__) for w, _ in self.env_wrappers)
            wrappers = f", env_wrappers=[{names}]"
        return (
            f"OfflineData('{self.dataset_id}', transitions={self.n_transitions}, episodes={self.n_episodes}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}{wrappers})"
        )


def fill_replay_buffer(buffer: ReplayBuffer, data: OfflineData) -> ReplayBuffer:
    """Copy every transition of ``data`` into an SB3 ``ReplayBuffer`` (vectorised).

    The buffer must have ``n_envs == 1`` (the default) and room for the data;
    transitions are written from the buffer's current position, which moves on
    like ``buffer.add`` would. Terminations become ``dones``; time-limit
    truncations are never dones (``timeouts`` is set, as SB3 does with
    ``handle_timeout_termination``).

    :return: the same buffer
    """
    n = data.n_transitions
    if buffer.n_envs != 1:
        raise ValueError(f"fill_replay_buffer needs a buffer with n_envs=1, got {buffer.n_envs}")
    if buffer.obs_shape != data.observation_space.shape or buffer.action_dim != data.act_dim:
        raise DatasetError(
            f"Replay buffer expects observations {buffer.obs_shape} / action dim {buffer.action_dim}, "
            f"dataset '{data.dataset_id}' has {data.observation_space.shape} / {data.act_dim}. "
            "Fix: build the model on data.make_env() so its spaces match the dataset."
        )
    if buffer.optimize_memory_usage:
        raise ValueError("fill_replay_buffer does not support optimize_memory_usage=True buffers")
    room = 0 if buffer.full else buffer.buffer_size - buffer.pos
    if n > room:
        raise ValueError(
            f"Replay buffer has room for {room} transitions, dataset "
            f"'{data.dataset_id}' has {n}. Fix: create the model with buffer_size >= {buffer.pos + n}."
        )
    sl = slice(buffer.pos, buffer.pos + n)
    buffer.observations[sl, 0] = data.observations
    buffer.next_observations[sl, 0] = data.next_observations
    buffer.actions[sl, 0] = data.actions
    buffer.rewards[sl, 0] = data.rewards
    buffer.dones[sl, 0] = data.terminations
    if hasattr(buffer, "timeouts"):
        buffer.timeouts[sl, 0] = 0.0
    buffer.pos += n
    if buffer.pos == buffer.buffer_size:
        buffer.full = True
        buffer.pos = 0
    return buffer
