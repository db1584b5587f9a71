"""The d3rlpy side of ``offline_speed.py``: run by ``benchmarks/.venv-d3rlpy/bin/python``.

Usage (the driver does this): ``python benchmarks/_offline_d3rlpy_side.py DATASET.npz``,
then JSON commands on stdin (see ``_offline_worker.py``).

One gradient step = exactly what ``d3rlpy``'s ``fit`` loop does per step, minus
its logging: ``dataset.sample_transition_batch(batch_size)`` then
``algo.update(batch)``. Every algorithm uses d3rlpy 2.8.1's own defaults (2×256
encoders, default batch sizes: AWAC/ReBRAC 1024, others 256) on CPU.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from _offline_synthetic import load_npz
from _offline_worker import serve


def _configs() -> dict[str, Any]:
    from d3rlpy import algos

    return {
        "iql": algos.IQLConfig,
        "cql": algos.CQLConfig,
        "calql": algos.CalQLConfig,
        "rebrac": algos.ReBRACConfig,
        "awac": algos.AWACConfig,
        "td3bc": algos.TD3PlusBCConfig,
    }


def main(dataset_path: str) -> None:
    import d3rlpy
    import torch

    arrays = load_npz(dataset_path)
    # d3rlpy's episodes are the observation sequences; its own picker derives next_observation.
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminations"],
        timeouts=arrays["truncations"],
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )
    configs = _configs()

    def build(algo: str, options: dict[str, Any]) -> Any:
        import dataclasses

        torch.manual_seed(0)
        np.random.seed(0)
        options = dict(options)
        hidden = options.pop("hidden_units", None)
        if hidden is not None:  # every network of the algorithm (actor, critic, IQL's value) at these widths
            factory = d3rlpy.models.encoders.VectorEncoderFactory(hidden_units=list(hidden))
            for f in dataclasses.fields(configs[algo]):
                if f.name.endswith("encoder_factory"):
                    options[f.name] = factory
        config = configs[algo](**options)
        model = config.create(device="cpu:0")
        model.build_with_dataset(dataset)
        return model, config.batch_size

    def run(state: Any, n: int) -> None:
        model, batch_size = state
        for _ in range(n):
            batch = dataset.sample_transition_batch(batch_size)
            model.update(batch)

    def describe(state: Any) -> dict[str, Any]:
        model, batch_size = state
        modules = model.impl.modules
        params = {}
        for name in modules.__dataclass_fields__:
            module = getattr(modules, name)
            if isinstance(module, torch.nn.Module):
                params[name] = sum(p.numel() for p in module.parameters())
        return {"batch_size": batch_size, "parameters": params, "library": f"d3rlpy {d3rlpy.__version__}"}

    serve(build, run, describe)


if __name__ == "__main__":
    main(sys.argv[1])
