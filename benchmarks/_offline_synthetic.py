"""The fixed synthetic offline dataset of the offline benchmarks (numpy only).

Imported by ``offline_speed.py`` / ``offline_memory.py`` (project venv) *and* by
``_offline_d3rlpy_side.py`` (the d3rlpy venv), so it must not import torch,
gymnasium or ``sb3_active``.

The data are "Hopper-sized" (obs 11, act 3) random trajectories: their content
is irrelevant to a speed or memory measurement, only shapes, dtype and episode
structure matter, and both libraries see exactly the same arrays.
"""

from __future__ import annotations

import numpy as np

OBS_DIM = 11
ACT_DIM = 3
EPISODE_LENGTH = 1000


def synthetic_transitions(
    n_transitions: int,
    seed: int = 0,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    episode_length: int = EPISODE_LENGTH,
) -> dict[str, np.ndarray]:
    """Random trajectories as flat transition arrays.

    Every episode has ``episode_length`` transitions (the last one possibly
    shorter); even-numbered episodes end with a termination, odd-numbered ones
    with a time-limit truncation. ``next_observations[k] == observations[k + 1]``
    inside an episode.

    :return: dict of float32 arrays ``observations (n, obs_dim)``, ``actions (n, act_dim)`` in [-1, 1],
        ``rewards (n,)``, ``next_observations (n, obs_dim)``, ``terminations (n,)``, ``truncations (n,)``
        and int64 ``episode_ids (n,)``
    """
    rng = np.random.default_rng(seed)
    n = int(n_transitions)
    episode_ids = np.arange(n, dtype=np.int64) // episode_length
    n_episodes = int(episode_ids[-1]) + 1
    # one extra observation per episode: s_0 .. s_T
    states = rng.standard_normal((n + n_episodes, obs_dim), dtype=np.float32)
    rows = np.arange(n) + episode_ids  # index of s_k in `states`
    observations = states[rows]
    next_observations = states[rows + 1]
    actions = np.tanh(rng.standard_normal((n, act_dim), dtype=np.float32))
    rewards = rng.standard_normal(n, dtype=np.float32)
    last = np.r_[episode_ids[1:] != episode_ids[:-1], True]
    terminations = (last & (episode_ids % 2 == 0)).astype(np.float32)
    truncations = (last & (episode_ids % 2 == 1)).astype(np.float32)
    return {
        "observations": observations,
        "actions": actions,
        "rewards": rewards,
        "next_observations": next_observations,
        "terminations": terminations,
        "truncations": truncations,
        "episode_ids": episode_ids,
    }


def save_npz(path: str, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` uncompressed (both venvs read the file)."""
    np.savez(path, **arrays)


def load_npz(path: str) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}
