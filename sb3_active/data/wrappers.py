"""Env wrappers on offline data: ``wrap_offline_data`` and ``FrameStack1D``.

A zoo entry's ``env_wrapper:`` / ``frame_stack:`` changes what the policy sees.
For a policy pretrained offline to mean the same thing, the *data* must look as
if it had been recorded through the wrappers, and the online env must be
wrapped the same way. ``wrap_offline_data`` does the first half by replaying
each recorded episode through the wrappers on a *replay env* (an env that plays
the record back) and records the result's ``env_wrappers`` so that
``OfflineData.make_env`` does the second half.

Only wrappers that are functions of what was recorded can be replayed: they
may change observations and end episodes earlier, but not the actions the env
receives, the rewards, or anything that needs the real simulator.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FrameStackObservation

from sb3_active.data.errors import DatasetError
from sb3_active.data.offline_data import OfflineData

__all__ = ["FrameStack1D", "WrapperEntry", "wrap_offline_data"]

#: ``(wrapper, kwargs)``: applied to an env as ``wrapper(env, **kwargs)``
WrapperEntry = tuple[Callable[..., gym.Env], Mapping[str, Any]]

# A wrapper's action may differ from the recorded one by float noise only (float32 round trip).
_ACTION_RTOL, _ACTION_ATOL = 1e-5, 1e-6
_REWARD_RTOL = 1e-5
# Exceptions a wrapper raises when it reaches for something a replay env does not have.
_SIMULATOR_ERRORS = (AttributeError, NotImplementedError)


# ---------------------------------------------------------------------- frame stacking
class FrameStack1D(FrameStackObservation):
    """SB3's ``VecFrameStack`` on one env with 1-D ``Box`` observations, as a gym wrapper.

    The observation is the last ``n_stack`` observations concatenated oldest to
    newest, ``(n_stack * obs_dim,)``, with zeros in place of the observations
    before the episode's first: the numbers ``VecFrameStack(DummyVecEnv([env]),
    n_stack)`` gives, including the stacked observation of the terminal step (SB3's
    ``infos[0]["terminal_observation"]``). Built on Gymnasium's
    ``FrameStackObservation(padding_type="zero")``, whose ``(n_stack, obs_dim)``
    stack is flattened row by row.

    The observation space's bounds are the env's tiled ``n_stack`` times, the box the
    observations lie in. (SB3's ``StackedObservations`` repeats each bound ``n_stack``
    times in place instead, ``np.repeat``; same shape and dtype, different bounds
    when the env's bounds differ per dimension. MLP policies do not read the bounds.)

    :param env: env with a 1-D ``Box`` observation space ``(obs_dim,)``
    :param n_stack: number of observations stacked, ``>= 1``
    """

    def __init__(self, env: gym.Env, n_stack: int) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, n_stack=n_stack)
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise DatasetError(
                f"FrameStack1D stacks 1-D Box observations, the env's observation space is {_describe(space)}. "
                "Fix: put gymnasium.wrappers.FlattenObservation before it, or use gymnasium's "
                "FrameStackObservation for image observations."
            )
        if isinstance(n_stack, bool) or not isinstance(n_stack, (int, np.integer)) or n_stack < 1:
            raise DatasetError(f"FrameStack1D needs an integer n_stack >= 1, got {n_stack!r}.")
        super().__init__(env, int(n_stack), padding_type="zero")
        self.n_stack = int(n_stack)
        self.observation_space = spaces.Box(
            low=np.tile(space.low, self.n_stack),
            high=np.tile(space.high, self.n_stack),
            dtype=space.dtype,  # type: ignore[arg-type]
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = super().reset(seed=seed, options=options)
        return obs.reshape(-1), info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs.reshape(-1), reward, terminated, truncated, info


# ---------------------------------------------------------------------- replay
class _ReplayFailure(Exception):
    """The replay of one transition through the wrappers went wrong (internal: becomes a DatasetError)."""

    def __init__(self, kind: str, transition: int, detail: str = "") -> None:
        super().__init__(kind, transition, detail)
        self.kind, self.transition, self.detail = kind, transition, detail


class _ReplayEnv(gym.Env):
    """Plays one recorded episode of ``record`` back, whatever actions it is given.

    ``reset()`` returns the episode's first observation; each ``step`` returns the
    recorded next observation, reward, termination and truncation, after checking
    that the action it receives is the recorded one. It has the record's spaces and
    ``spec`` (so wrappers find ``max_episode_steps``) and nothing of a simulator.
    """

    def __init__(self, record: OfflineData) -> None:
        self._record = record
        self.observation_space = record.observation_space
        self.action_space = record.action_space
        self.spec = record.env_spec
        self._obs_dtype = record.observation_space.dtype
        self._start = self._end = self._k = 0
        #: steps the driver allows before its next call (1 during its ``step``, 0 otherwise)
        self.steps_allowed = 0

    def play(self, start: int, end: int) -> None:
        """Play transitions ``start .. end - 1`` (one episode) from the next ``reset``."""
        self._start, self._end = start, end

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._k = self._start
        return self._record.observations[self._start].astype(self._obs_dtype), {}

    def step(self, action: Any):
        k = self._k
        if self.steps_allowed <= 0 or k >= self._end:
            raise _ReplayFailure("extra_step", min(k, self._end - 1))
        self.steps_allowed -= 1
        recorded = self._record.actions[k]
        received = np.asarray(action)
        # Exact equality is the common case and cheap; tolerance only when it fails.
        if received.shape != recorded.shape or not (
            (received == recorded).all()
            or (np.abs(received - recorded) <= _ACTION_ATOL + _ACTION_RTOL * np.abs(recorded)).all()
        ):
            raise _ReplayFailure(
                "action",
                k,
                f"recorded {np.array2string(recorded)}, the env received {np.array2string(received)}",
            )
        self._k = k + 1
        record = self._record
        return (
            record.next_observations[k].astype(self._obs_dtype),
            float(record.rewards[k]),
            bool(record.terminations[k]),
            bool(record.truncations[k]),
            {},
        )


def _name(wrapper: Callable[..., gym.Env], kwargs: Mapping[str, Any]) -> str:
    """``module.Name(key=value, ...)`` of a wrapper entry, for messages."""
    target = getattr(wrapper, "func", wrapper)  # functools.partial
    name = getattr(target, "__qualname__", None) or type(target).__name__
    module = getattr(target, "__module__", None)
    if module and not module.startswith("builtins"):
        # gymnasium.wrappers.common.TimeLimit -> gymnasium.wrappers.TimeLimit when that is where it's exported
        parent = module.rsplit(".", 1)[0]
        short = sys.modules.get(parent)
        module = parent if short is not None and getattr(short, name, None) is target else module
        name = f"{module}.{name}"
    args = ", ".join(f"{k}={v!r}" for k, v in dict(kwargs).items())
    return f"{name}({args})"


def _describe(space: gym.Space) -> str:
    """A one-line description of a space (Box reprs print their bounds over several lines)."""
    if isinstance(space, spaces.Box):

        def bound(a: np.ndarray) -> str:
            return np.array2string(a.reshape(-1), max_line_width=10**6, threshold=8, precision=4)

        return (
            f"Box(low={bound(space.low)}, high={bound(space.high)}, shape={space.shape}, dtype={space.dtype})"
        )
    return " ".join(str(space).split())


def _same_box(a: gym.Space, b: spaces.Box) -> bool:
    return (
        isinstance(a, spaces.Box)
        and a.shape == b.shape
        and np.array_equal(a.low, b.low)
        and np.array_equal(a.high, b.high)
    )


def _build(replay: _ReplayEnv, wrappers: Sequence[WrapperEntry], data: OfflineData) -> gym.Env:
    """Wrap ``replay`` in ``wrappers``, refusing one that changes the action space or cannot be built."""
    env: gym.Env = replay
    for wrapper, kwargs in wrappers:
        where = f"Dataset '{data.dataset_id}': env wrapper {_name(wrapper, kwargs)}"
        try:
            env = wrapper(env, **dict(kwargs))
        except _SIMULATOR_ERRORS as err:
            raise DatasetError(
                f"{where} cannot be replayed on recorded data: building it needs the real simulator "
                f"({type(err).__name__}: {err}), and the dataset only holds observations, actions, rewards "
                "and flags. Fix: record the dataset through the wrapper instead, or remove the wrapper."
            ) from err
        except Exception as err:
            raise DatasetError(
                f"{where} could not be built on the dataset's env "
                f"(observations {_describe(env.observation_space)}, actions {_describe(env.action_space)}): {type(err).__name__}: {err}. "
                "Fix: check the wrapper's arguments and that it accepts this observation space."
            ) from err
        if not _same_box(env.action_space, data.action_space):
            raise DatasetError(
                f"{where} changes the action space from {_describe(data.action_space)} to "
                f"{_describe(env.action_space)}. The dataset holds the actions the env received, which cannot be replayed through a wrapper that changes "
                "the actions. Fix: record the dataset through the wrapper instead, or remove the wrapper."
            )
    return env


class _Sink:
    """Preallocated output rows: wrapped observations and flags, plus the recorded row each came from."""

    def __init__(self, n: int, obs_shape: tuple[int, ...]) -> None:
        self.observations = np.empty((n, *obs_shape), dtype=np.float32)
        self.next_observations = np.empty((n, *obs_shape), dtype=np.float32)
        self.terminations = np.empty(n, dtype=np.float32)
        self.truncations = np.empty(n, dtype=np.float32)
        self.source = np.empty(n, dtype=np.int64)
        self.obs_shape = obs_shape
        self.size = 0

    def add(self, obs: Any, next_obs: Any, terminated: bool, truncated: bool, k: int) -> None:
        i = self.size
        for name, value in (("observations", obs), ("next_observations", next_obs)):
            row = np.asarray(value, dtype=np.float32)
            if row.shape != self.obs_shape:
                raise _ReplayFailure("obs_shape", k, f"shape {row.shape}, expected {self.obs_shape}")
            getattr(self, name)[i] = row
        self.terminations[i] = float(terminated)
        self.truncations[i] = float(truncated)
        self.source[i] = k
        self.size = i + 1


def _replay(
    data: OfflineData,
    replay: _ReplayEnv,
    env: gym.Env,
    sink: _Sink | None = None,
    last_episode: int | None = None,
) -> None:
    """Replay episodes ``0 .. last_episode`` (default: all) of ``data`` through ``env`` (built on ``replay``).

    Raises ``_ReplayFailure`` at the first transition that cannot be replayed.
    """
    starts = data.episode_starts()
    n_episodes = data.n_episodes if last_episode is None else last_episode + 1
    actions = data.actions.astype(data.action_space.dtype)
    rewards = data.rewards
    recorded_end = (data.terminations > 0) | (data.truncations > 0)
    for episode in range(n_episodes):
        lo, hi = int(starts[episode]), int(starts[episode + 1])
        replay.play(lo, hi)
        replay.steps_allowed = 0
        k = lo
        try:
            obs, _ = env.reset()
            for k in range(lo, hi):
                replay.steps_allowed = 1
                next_obs, reward, terminated, truncated, _ = env.step(actions[k].copy())
                if replay.steps_allowed:
                    raise _ReplayFailure("no_step", k)
                replay.steps_allowed = 0
                recorded = float(rewards[k])
                if abs(float(reward) - recorded) > _REWARD_RTOL * max(1.0, abs(recorded)):
                    raise _ReplayFailure(
                        "reward", k, f"recorded {recorded:.6g}, the wrapper gave {float(reward):.6g}"
                    )
                if sink is not None:
                    sink.add(obs, next_obs, bool(terminated), bool(truncated), k)
                obs = next_obs
                if terminated or truncated:
                    break
            else:
                if recorded_end[hi - 1]:
                    raise _ReplayFailure("continues", hi - 1)
        except _SIMULATOR_ERRORS as err:
            raise _ReplayFailure("simulator", k, f"{type(err).__name__}: {err}") from err


def _culprit(data: OfflineData, wrappers: Sequence[WrapperEntry], failure: _ReplayFailure) -> int | None:
    """Index of the first wrapper whose prefix of the chain reproduces ``failure`` (None: not found)."""
    episode = int(data.episode_ids[failure.transition])
    for m in range(1, len(wrappers) + 1):
        replay = _ReplayEnv(data)
        try:
            _replay(data, replay, _build(replay, wrappers[:m], data), last_episode=episode)
        except _ReplayFailure as again:
            if again.kind == failure.kind:
                return m - 1
    return None


def _refusal(data: OfflineData, wrappers: Sequence[WrapperEntry], failure: _ReplayFailure) -> DatasetError:
    k = failure.transition
    index = _culprit(data, wrappers, failure)
    if index is None:
        who = "env wrappers " + " -> ".join(_name(w, kw) for w, kw in wrappers)
    else:
        who = f"env wrapper {_name(*wrappers[index])}"
    where = f"Dataset '{data.dataset_id}': {who}"
    at = f"transition {k}, episode {int(data.episode_ids[k])}"
    record_fix = "Fix: record the dataset through the wrapper instead, or remove the wrapper."
    detail = f": {failure.detail}" if failure.detail else ""
    messages = {
        "action": (
            f"{where} changes the action the env receives ({at}{detail}). The dataset holds the actions the "
            f"env received, which a wrapper that changes actions cannot reproduce. {record_fix}"
        ),
        "reward": (
            f"{where} changes the rewards ({at}{detail}). Lineages are compared by their returns in the env's "
            "own units (and against the dataset's reference scores), so a reward-shaping wrapper would make "
            f"them incomparable. {record_fix}"
        ),
        "simulator": (
            f"{where} cannot be replayed on recorded data: it needs the real simulator ({at}{detail}), and the "
            f"dataset only holds observations, actions, rewards and flags. {record_fix}"
        ),
        "extra_step": (
            f"{where} steps the env on its own ({at}: on reset, or more than once per step, as no-op resets, "
            f"frame skipping or action repeats do), which recorded data cannot replay. {record_fix}"
        ),
        "no_step": (
            f"{where} returned a step without stepping the env ({at}), which recorded data cannot replay. "
            f"{record_fix}"
        ),
        "continues": (
            f"{where} goes on with an episode past its recorded end ({at}: the record ends the episode, the "
            f"wrapper reported neither termination nor truncation), and the dataset has no steps beyond it. "
            f"{record_fix}"
        ),
        "obs_shape": (
            f"{where} returned an observation that does not match its observation space ({at}{detail}). "
            "Fix: end the wrappers with gymnasium.wrappers.FlattenObservation."
        ),
    }
    return DatasetError(messages[failure.kind])


def _check_entries(
    wrappers: Sequence[WrapperEntry],
) -> tuple[tuple[Callable[..., gym.Env], dict[str, Any]], ...]:
    entries = []
    for entry in wrappers:
        if not (
            isinstance(entry, tuple)
            and len(entry) == 2
            and callable(entry[0])
            and isinstance(entry[1], Mapping)
        ):
            raise TypeError(
                f"wrap_offline_data takes (wrapper, kwargs) pairs, got {entry!r}. "
                "Fix: pass e.g. [(FrameStack1D, {'n_stack': 2})]."
            )
        entries.append((entry[0], dict(entry[1])))
    return tuple(entries)


def wrap_offline_data(data: OfflineData, wrappers: Sequence[WrapperEntry]) -> OfflineData:
    """The dataset as it would have been recorded through ``wrappers``.

    Each episode is replayed, in order, through ``wrappers`` (applied in order,
    each as ``wrapper(env, **kwargs)``, on top of the ones ``data.env_wrappers``
    already holds) on a replay env that returns the recorded observations, rewards
    and flags for the recorded actions. One replay env and one wrapped chain serve
    every episode (``reset`` between episodes, as online), so a wrapper's state
    across episodes behaves as it would online.

    The result holds, per transition: the wrapped observation and next observation
    (``(n', obs_dim')`` float32), the recorded action and reward, and the wrappers'
    termination and truncation flags. ``episode_ids`` are kept (still contiguous).
    A wrapper that ends an episode earlier than the record (e.g. a shorter
    ``TimeLimit``) keeps the episode up to there, with its flags, and the rest of
    that recorded episode is dropped, so ``n' <= n``. ``observation_space`` is the
    wrapped env's as a float32 ``Box`` (like ``load_dataset``'s), ``env_wrappers`` is
    ``data.env_wrappers + wrappers``, so ``result.make_env()`` is wrapped the same way;
    ``metadata["episode_lengths"]``, when present, gives the new lengths.

    Refused with a ``DatasetError`` naming the wrapper, the cause and the fix: a
    wrapper that changes the action space or the actions the env receives (beyond
    float tolerance), that changes the rewards (lineages are compared by returns in
    the env's own units), that needs the real simulator (``AttributeError`` /
    ``NotImplementedError`` on the replay env, e.g. reading ``env.unwrapped.data``),
    that steps the env on its own (no-op resets, frame skip) or continues an episode
    past its recorded end, and a wrapped observation space that is not a 1-D ``Box``.

    Observations are replayed from the float32 record, so a wrapper doing arithmetic on
    them sees float32-rounded inputs (stacking, appending a time feature, ... are exact).

    :param data: the recorded dataset
    :param wrappers: ``(wrapper_class_or_callable, kwargs)`` pairs; empty: ``data`` itself
    :return: a new ``OfflineData`` (``data`` itself when ``wrappers`` is empty)
    """
    entries = _check_entries(wrappers)
    if not entries:
        return data
    replay = _ReplayEnv(data)
    env = _build(replay, entries, data)
    space = env.observation_space
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise DatasetError(
            f"Dataset '{data.dataset_id}': env wrapper {_name(*entries[-1])} gives observations in "
            f"{_describe(space)}, but sb3-active's policies are MLPs on a flat (1-D) Box. Fix: add "
            "(gymnasium.wrappers.FlattenObservation, {}) after it (for frame stacking of vector "
            "observations, use sb3_active.data.FrameStack1D)."
        )
    sink = _Sink(data.n_transitions, space.shape)
    try:
        _replay(data, replay, env, sink)
    except _ReplayFailure as failure:
        raise _refusal(data, entries, failure) from failure

    n, source = sink.size, sink.source[: sink.size]
    metadata = dict(data.metadata)
    if "episode_lengths" in metadata:
        metadata["episode_lengths"] = np.bincount(
            data.episode_ids[source], minlength=data.n_episodes
        ).tolist()
    return dataclasses.replace(
        data,
        observations=sink.observations[:n],
        actions=data.actions[source],
        rewards=data.rewards[source],
        next_observations=sink.next_observations[:n],
        terminations=sink.terminations[:n],
        truncations=sink.truncations[:n],
        episode_ids=data.episode_ids[source],
        observation_space=spaces.Box(
            low=space.low.astype(np.float32), high=space.high.astype(np.float32), dtype=np.float32
        ),
        metadata=metadata,
        env_wrappers=tuple(data.env_wrappers) + entries,
    )
