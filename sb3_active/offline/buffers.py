"""A replay buffer that samples a shared, read-only ``OfflineData`` by reference plus
the model's own online transitions.

The offline arrays are never copied into a model: ``shared_offline_tensors(data)``
wraps them once per dataset as zero-copy torch views (cached per ``OfflineData``
object, so K models built on one dataset share one copy), and every
``OfflineReplayBuffer`` only holds a reference. The buffer's own numpy storage
(SB3's ``ReplayBuffer`` arrays) receives the online transitions; pickling the buffer
(``save_replay_buffer``) stores those and drops the offline reference.

Monte-Carlo returns-to-go of online transitions (Cal-QL): once
``set_returns_to_go_gamma(gamma)`` is called, every online episode gets
``G_k = r_k + gamma G_{k+1}`` written for all its rows the moment it ends, whether
it ends by termination or by truncation (time limit). Conventions:

* an episode still running has no return yet: by default (``running="none"``) its rows
  carry ``-inf`` (no bound). Why: a partial sum is a lower bound of the return only where
  the rewards still to come are non-negative, and the official Cal-QL code likewise bounds
  by the returns of collected, finished trajectories only. ``running="partial"`` gives them
  d3rlpy's value instead, the discounted sum of the rewards observed so far (d3rlpy's
  ``BasicTransitionPicker`` takes ``rewards_to_go = episode.rewards[index:]`` of the episode
  being written, and its ``ExperienceWriter`` makes those rows sampleable at once), updated at
  every step; at the episode's end it becomes the full return, as in the default;
* a truncated episode gets the return observed up to the time limit, with no
  bootstrap: the same convention as the offline rows (``OfflineData.returns_to_go``)
  and as the official Cal-QL code, which sums each collected trajectory to its end.

Sampling modes (``buffer.sampling``):

* ``"union"``  – offline data kept: uniform over offline ∪ online transitions;
* ``"mixed"``  – each batch takes ``online_fraction`` of its rows from the online
  transitions and the rest from the offline data (Cal-QL's 50/50); no online row is
  drawn before the online part holds one finished episode or ``mixed_min_online``
  transitions (until then batches are offline only, so the first batches are not
  copies of a handful of rows);
* ``"online"`` – online transitions only.
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_active.data import DatasetError, OfflineData

SAMPLING_MODES = ("union", "mixed", "online")
#: returns-to-go of the rows of a running online episode: none (-inf) or the partial discounted sum
RUNNING_RETURNS = ("none", "partial")


class OfflineReplaySamples(NamedTuple):
    """A batch; the first six fields are SB3's ``ReplayBufferSamples``.

    Shapes: ``observations``/``next_observations`` ``(B, obs_dim)``, ``actions`` ``(B, act_dim)``
    scaled to [-1, 1], ``dones``/``rewards`` ``(B, 1)``. Optional extras (``None`` unless asked
    for): ``returns_to_go`` ``(B, 1)`` Monte-Carlo return (``-inf``
    for online rows whose episode has not ended yet, i.e. no bound), ``next_actions``
    ``(B, act_dim)`` the action logged at ``s'`` and
    ``next_action_mask`` ``(B, 1)`` = 1 where that action exists.
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None
    returns_to_go: th.Tensor | None = None
    next_actions: th.Tensor | None = None
    next_action_mask: th.Tensor | None = None


def _view(array: np.ndarray) -> th.Tensor:
    """Zero-copy torch view of a (read-only) numpy array; torch never writes to it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*not writable.*")
        return th.from_numpy(array)


@dataclass(eq=False)
class SharedOfflineTensors:
    """Torch views of one ``OfflineData``'s arrays (plus derived arrays computed once)."""

    data_ref: weakref.ref
    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    rewards: th.Tensor
    dones: th.Tensor
    _returns_to_go: dict[float, th.Tensor] = field(default_factory=dict)
    _next_actions: tuple[th.Tensor, th.Tensor] | None = None

    @property
    def n_transitions(self) -> int:
        return self.observations.shape[0]

    @property
    def data(self) -> OfflineData:
        data = self.data_ref()
        assert data is not None, "the OfflineData these tensors view was freed"
        return data

    def returns_to_go(self, gamma: float) -> th.Tensor:
        """``(n, 1)`` view of ``data.returns_to_go(gamma)``."""
        if gamma not in self._returns_to_go:
            self._returns_to_go[gamma] = _view(self.data.returns_to_go(gamma)).view(-1, 1)
        return self._returns_to_go[gamma]

    def next_actions(self) -> tuple[th.Tensor, th.Tensor]:
        """``(next_actions (n, act_dim), mask (n, 1))``: the action logged at ``s_{k+1}`` (ReBRAC).

        The last transition of an episode has no logged next action: its row repeats
        ``a_k`` and its mask is 0.
        """
        if self._next_actions is None:
            ids = self.data.episode_ids
            has_next = np.zeros(len(ids), dtype=np.float32)
            has_next[:-1] = ids[1:] == ids[:-1]
            acts = self.actions.numpy()
            nxt = acts.copy()
            nxt[:-1][has_next[:-1] == 1.0] = acts[1:][has_next[:-1] == 1.0]
            self._next_actions = (th.from_numpy(nxt), th.from_numpy(has_next).view(-1, 1))
        return self._next_actions


_SHARED: weakref.WeakKeyDictionary[OfflineData, SharedOfflineTensors] = weakref.WeakKeyDictionary()


def shared_offline_tensors(data: OfflineData) -> SharedOfflineTensors:
    """The (cached) torch views of ``data``; every caller gets the same object.

    Actions are rescaled to [-1, 1] (SB3's buffer convention); for the usual
    ``[-1, 1]`` action spaces this is the data's own array, otherwise one rescaled
    copy is made per dataset (not per model).
    """
    shared = _SHARED.get(data)
    if shared is not None:
        return shared
    low = data.action_space.low.astype(np.float32)
    high = data.action_space.high.astype(np.float32)
    if np.all(low == -1.0) and np.all(high == 1.0):
        actions = _view(data.actions)
    else:
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise DatasetError(
                f"Dataset '{data.dataset_id}': the action space is unbounded, SB3 off-policy models need a "
                "bounded Box. Fix: wrap the env in gymnasium.wrappers.ClipAction / RescaleAction."
            )
        actions = th.from_numpy((2.0 * (data.actions - low) / (high - low) - 1.0).astype(np.float32))
    shared = SharedOfflineTensors(
        data_ref=weakref.ref(data),
        observations=_view(data.observations),
        actions=actions,
        next_observations=_view(data.next_observations),
        rewards=_view(data.rewards).view(-1, 1),
        dones=_view(data.terminations).view(-1, 1),
    )
    _SHARED[data] = shared
    return shared


def check_spaces(data: OfflineData, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """One clear error if a model's spaces do not match the dataset's."""
    if (
        not isinstance(observation_space, spaces.Box)
        or observation_space.shape != data.observation_space.shape
    ):
        raise DatasetError(
            f"Dataset '{data.dataset_id}' has observations of shape {data.observation_space.shape} but the "
            f"model's observation space is {observation_space}. "
            "Fix: build the model on data.make_env() (Dict observations flattened) so the spaces match."
        )
    if (
        not isinstance(action_space, spaces.Box)
        or action_space.shape != data.action_space.shape
        or not np.allclose(action_space.low, data.action_space.low)
        or not np.allclose(action_space.high, data.action_space.high)
    ):
        raise DatasetError(
            f"Dataset '{data.dataset_id}' has action space {data.action_space} but the model's action space "
            f"is {action_space}. Fix: build the model on data.make_env() so the spaces match."
        )


def _float32_space(space: spaces.Space) -> spaces.Space:
    if isinstance(space, spaces.Box) and space.dtype != np.float32:
        return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
    return space


class OfflineReplayBuffer(ReplayBuffer):
    """SB3 ``ReplayBuffer`` for online transitions + a shared read-only offline dataset.

    Drop-in for ``replay_buffer_class`` of any SB3 off-policy algorithm; observations
    are stored as float32. Attach the data with ``attach(data)``; choose the mode with
    ``sampling`` (see the module docstring) and ``online_fraction``.

    :param sampling: ``"union"``, ``"mixed"`` or ``"online"``
    :param online_fraction: share of online rows per batch in ``"mixed"`` mode
    :param mixed_min_online: in ``"mixed"`` mode, online rows are drawn once the online
        part holds a finished episode or at least this many transitions
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        sampling: str = "union",
        online_fraction: float = 0.5,
        mixed_min_online: int = 1000,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError(
                "OfflineReplayBuffer does not support optimize_memory_usage=True. Fix: leave it False."
            )
        super().__init__(
            buffer_size,
            _float32_space(observation_space),
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.set_sampling(sampling, online_fraction, mixed_min_online)
        self.offline: SharedOfflineTensors | None = None
        # Monte-Carlo returns-to-go of the online rows, -inf until their episode ends
        self.returns_to_go = np.full((self.buffer_size, self.n_envs), -np.inf, dtype=np.float32)
        self.returns_to_go_gamma: float | None = None
        self.running_returns_to_go = "none"  # rows of running episodes: "none" (-inf) or "partial"
        self.episode_lengths = np.zeros(self.n_envs, dtype=np.int64)  # rows of each env's running episode
        self.n_finished_episodes = 0

    # ------------------------------------------------------------------ configuration
    def set_sampling(self, sampling: str, online_fraction: float = 0.5, mixed_min_online: int = 1000) -> None:
        if sampling not in SAMPLING_MODES:
            raise ValueError(f"Unknown sampling mode '{sampling}'. Valid modes: {', '.join(SAMPLING_MODES)}.")
        if not 0.0 <= online_fraction <= 1.0:
            raise ValueError(f"online_fraction must lie in [0, 1], got {online_fraction}")
        if mixed_min_online < 1:
            raise ValueError(f"mixed_min_online must be >= 1, got {mixed_min_online}")
        self.sampling = sampling
        self.online_fraction = float(online_fraction)
        self.mixed_min_online = int(mixed_min_online)

    def set_returns_to_go_gamma(self, gamma: float, running: str = "none") -> None:
        """Compute the Monte-Carlo return-to-go of every online episode, discounted by ``gamma``,
        when it ends (Cal-QL). Episodes that ended before this call keep ``-inf``.

        :param running: the rows of an episode still running: ``"none"`` (``-inf``, no bound) or
            ``"partial"`` (the discounted sum of its rewards so far, d3rlpy's); see the module docstring
        """
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        if running not in RUNNING_RETURNS:
            raise ValueError(
                f"running returns-to-go must be one of {', '.join(RUNNING_RETURNS)}, got {running!r}"
            )
        self.returns_to_go_gamma = float(gamma)
        self.running_returns_to_go = running

    def attach(self, data: OfflineData) -> None:
        """Reference ``data`` (no copy) as the offline part of this buffer."""
        check_spaces(data, self.observation_space, self.action_space)
        self.offline = shared_offline_tensors(data)
        # The shared tensors hold the data weakly (their cache is keyed by it); the buffer keeps it
        # alive, so a model pretrained from a dataset id that nobody else holds still has its data.
        self._offline_data = data

    @property
    def offline_data(self) -> OfflineData | None:
        return None if self.offline is None else self.offline.data

    @property
    def online_size(self) -> int:
        """Number of online transitions stored (all envs)."""
        return (self.buffer_size if self.full else self.pos) * self.n_envs

    @property
    def mixed_online_ready(self) -> bool:
        """Whether ``"mixed"`` batches draw online rows yet (a finished episode or enough rows)."""
        return self.n_finished_episodes > 0 or self.online_size >= self.mixed_min_online

    # ------------------------------------------------------------------ storage
    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SB3's ``add`` (one row per env); at an episode end (termination or truncation)
        the episode's rows get their discounted returns-to-go."""
        row = self.pos
        self.returns_to_go[row] = -np.inf  # the row may hold an older episode's value
        super().add(obs, next_obs, action, reward, done, infos)
        self.episode_lengths += 1
        ended = np.asarray(done).reshape(-1).astype(bool)
        if self.returns_to_go_gamma is not None and self.running_returns_to_go == "partial":
            for env in np.flatnonzero(~ended):  # G_k += gamma^(t - k) r_t over the running episode's rows
                length = int(min(self.episode_lengths[env], self.buffer_size))
                rows = (row - np.arange(length)) % self.buffer_size  # newest (t) first
                self.returns_to_go[row, env] = 0.0
                powers = np.power(self.returns_to_go_gamma, np.arange(length), dtype=np.float64)
                self.returns_to_go[rows, env] += (float(self.rewards[row, env]) * powers).astype(np.float32)
        for env in np.flatnonzero(ended):
            length = int(min(self.episode_lengths[env], self.buffer_size))
            if self.returns_to_go_gamma is not None:
                rows = (row - np.arange(length)) % self.buffer_size  # last row first
                gamma, g = self.returns_to_go_gamma, 0.0
                for r in rows:
                    g = float(self.rewards[r, env]) + gamma * g
                    self.returns_to_go[r, env] = g
            self.episode_lengths[env] = 0
            self.n_finished_episodes += 1

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["offline"] = None  # the offline data is never pickled
        state["_offline_data"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if "returns_to_go" not in state:  # a buffer pickled before online returns-to-go existed
            self.returns_to_go = np.full((self.buffer_size, self.n_envs), -np.inf, dtype=np.float32)
            self.returns_to_go_gamma = None
            self.episode_lengths = np.zeros(self.n_envs, dtype=np.int64)
            self.n_finished_episodes = int(self.dones.any()) if self.pos or self.full else 0
            self.mixed_min_online = 1000
        if "running_returns_to_go" not in state:  # pickled before the "partial" option existed
            self.running_returns_to_go = "none"

    # ------------------------------------------------------------------ sampling
    def sample(  # type: ignore[override]
        self,
        batch_size: int,
        env: VecNormalize | None = None,
        returns_to_go_gamma: float | None = None,
        next_actions: bool = False,
    ) -> OfflineReplaySamples:
        """A batch in the buffer's ``sampling`` mode (see the class docstring).

        :param returns_to_go_gamma: also return the offline Monte-Carlo returns-to-go
        :param next_actions: also return the logged next actions and their mask
        """
        if env is not None:
            raise ValueError(
                "OfflineReplayBuffer cannot normalise with VecNormalize (the offline data is raw). "
                "Fix: drop VecNormalize and use the model's normalize_observations=True."
            )
        extras = {"returns_to_go_gamma": returns_to_go_gamma, "next_actions": next_actions}
        n_online = self.online_size
        if self.sampling == "online" or (self.offline is None and n_online > 0):
            if n_online == 0:
                raise ValueError("The replay buffer holds no online transitions yet; nothing to sample.")
            return self.sample_online(batch_size, **extras)
        if self.offline is None:
            raise ValueError(
                "The replay buffer has no offline data attached and no online transitions. "
                "Fix: call model.set_offline_data(data) (again after load())."
            )
        if n_online == 0 or (self.sampling == "mixed" and not self.mixed_online_ready):
            return self.sample_offline(batch_size, **extras)
        if self.sampling == "mixed":
            k_online = round(batch_size * self.online_fraction)
        else:  # union: each row is online with probability n_online / (n_offline + n_online)
            k_online = int(np.random.binomial(batch_size, n_online / (n_online + self.offline.n_transitions)))
        if k_online == 0:
            return self.sample_offline(batch_size, **extras)
        if k_online == batch_size:
            return self.sample_online(batch_size, **extras)
        return concat_samples(
            self.sample_offline(batch_size - k_online, **extras), self.sample_online(k_online, **extras)
        )

    def sample_offline(
        self, batch_size: int, returns_to_go_gamma: float | None = None, next_actions: bool = False
    ) -> OfflineReplaySamples:
        """``batch_size`` offline transitions drawn uniformly (one index op per array)."""
        off = self.offline
        assert off is not None, "no offline data attached"
        idx = th.randint(off.n_transitions, (batch_size,))
        rtg = nxt = mask = None
        if returns_to_go_gamma is not None:
            rtg = off.returns_to_go(returns_to_go_gamma).index_select(0, idx)
        if next_actions:
            all_next, all_mask = off.next_actions()
            nxt, mask = all_next.index_select(0, idx), all_mask.index_select(0, idx)
        return OfflineReplaySamples(
            off.observations.index_select(0, idx),
            off.actions.index_select(0, idx),
            off.next_observations.index_select(0, idx),
            off.dones.index_select(0, idx),
            off.rewards.index_select(0, idx),
            None,
            rtg,
            nxt,
            mask,
        )

    def sample_online(
        self, batch_size: int, returns_to_go_gamma: float | None = None, next_actions: bool = False
    ) -> OfflineReplaySamples:
        """``batch_size`` of the model's own transitions drawn uniformly."""
        upper = self.buffer_size if self.full else self.pos
        rows = np.random.randint(0, upper, size=batch_size)
        envs = np.random.randint(0, self.n_envs, size=batch_size)
        dones = self.dones[rows, envs]
        if self.handle_timeout_termination:
            dones = dones * (1.0 - self.timeouts[rows, envs])
        rtg = nxt = mask = None
        if returns_to_go_gamma is not None:
            if returns_to_go_gamma != self.returns_to_go_gamma:
                raise ValueError(
                    f"Online returns-to-go were asked for gamma={returns_to_go_gamma} but the buffer computes "
                    f"them for gamma={self.returns_to_go_gamma}. Fix: call "
                    "replay_buffer.set_returns_to_go_gamma(gamma) before collecting online data."
                )
            rtg = th.from_numpy(self.returns_to_go[rows, envs].reshape(-1, 1))
        if next_actions:
            nrows = (rows + 1) % self.buffer_size
            valid = (1.0 - self.dones[rows, envs]) * (1.0 - self.timeouts[rows, envs]) * (nrows != self.pos)
            nxt = th.from_numpy(self.actions[nrows, envs].astype(np.float32))
            mask = th.from_numpy(valid.astype(np.float32).reshape(-1, 1))
        return OfflineReplaySamples(
            th.from_numpy(self.observations[rows, envs]),
            th.from_numpy(self.actions[rows, envs].astype(np.float32, copy=False)),
            th.from_numpy(self.next_observations[rows, envs]),
            th.from_numpy(dones.astype(np.float32).reshape(-1, 1)),
            th.from_numpy(self.rewards[rows, envs].reshape(-1, 1)),
            None,
            rtg,
            nxt,
            mask,
        )


def concat_samples(a: OfflineReplaySamples, b: OfflineReplaySamples) -> OfflineReplaySamples:
    """Row-wise concatenation of two batches with the same fields."""
    return OfflineReplaySamples(*(None if x is None else th.cat([x, y]) for x, y in zip(a, b, strict=True)))
