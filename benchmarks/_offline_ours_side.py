"""Our side of ``offline_speed.py``: run by the project venv (``.venv/bin/python``).

Usage (the driver does this): ``python benchmarks/_offline_ours_side.py DATASET.npz``,
then JSON commands on stdin (see ``_offline_worker.py``).

One gradient step = one step of ``model.pretrain(data, gradient_steps=n)`` of the
``sb3_active.offline`` class, at the batch size d3rlpy uses by default for that
algorithm (AWAC/ReBRAC 1024, others 256) and the classes' own default networks
(2×256, checked in the report through the parameter counts). The per-call
overhead of ``pretrain`` is included: that is what a user pays.
"""

from __future__ import annotations

import sys
from typing import Any

import gymnasium as gym
import numpy as np
from _offline_synthetic import load_npz
from _offline_worker import serve
from gymnasium import spaces

# d3rlpy 2.8.1 default batch sizes (the comparison is at equal batch size)
BATCH_SIZE = {"iql": 256, "cql": 256, "calql": 256, "rebrac": 1024, "awac": 1024, "td3bc": 256}


class SyntheticEnv(gym.Env):
    """An env with the dataset's spaces; only its spaces are used (pretraining never steps it)."""

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.np_random.standard_normal(self.observation_space.shape).astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs = self.np_random.standard_normal(self.observation_space.shape).astype(np.float32)
        return obs, float(self.np_random.standard_normal()), False, False, {}


def offline_data_from_arrays(arrays: dict[str, np.ndarray]) -> Any:
    from sb3_active.data import OfflineData

    obs_dim, act_dim = arrays["observations"].shape[1], arrays["actions"].shape[1]
    env = SyntheticEnv(obs_dim, act_dim)
    return OfflineData(
        **arrays,
        observation_space=env.observation_space,
        action_space=env.action_space,
        dataset_id="synthetic",
    )


def main(dataset_path: str) -> None:
    import torch

    data = offline_data_from_arrays(load_npz(dataset_path))

    def build(algo: str, options: dict[str, Any]) -> Any:
        from sb3_active.offline import ALGORITHMS

        kwargs = {"batch_size": BATCH_SIZE[algo], "seed": 0, "device": "cpu", "verbose": 0, **options}
        model = ALGORITHMS[algo]("MlpPolicy", SyntheticEnv(data.obs_dim, data.act_dim), **kwargs)
        return model

    def run(model: Any, n: int) -> None:
        model.pretrain(data, gradient_steps=n, progress_bar=False, log_interval=10**9)

    def describe(model: Any) -> dict[str, Any]:
        import sb3_active

        params = {
            name: sum(p.numel() for p in module.parameters())
            for name, module in model.policy.named_children()
            if isinstance(module, torch.nn.Module)
        }
        return {
            "batch_size": model.batch_size,
            "parameters": params,
            "library": f"sb3_active {getattr(sb3_active, '__version__', '?')}",
        }

    serve(build, run, describe)


if __name__ == "__main__":
    main(sys.argv[1])
