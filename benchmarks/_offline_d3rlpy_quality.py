"""d3rlpy reference for ``offline_quality.py --reference``: run by ``benchmarks/.venv-d3rlpy/bin/python``.

Usage (the driver does this)::

    python benchmarks/_offline_d3rlpy_quality.py DATASET.npz ALGO STEPS POLICY_STEM [CHECKPOINT_STEPS,...] [HIDDEN,...]

Pretrains d3rlpy 2.8.1's ``ALGO`` (its own defaults) on the transitions in
``DATASET.npz`` (written by the driver from the same ``OfflineData`` our
algorithms train on) for ``STEPS`` gradient steps and saves the greedy policy as
TorchScript (``algo.save_policy``) at every checkpoint; ``HIDDEN`` (e.g. ``64,64``) sets the hidden
units of every encoder (actor, critic, value: d3rlpy's ``VectorEncoderFactory``), else d3rlpy's default (``POLICY_STEM`` gets
``_<steps>.pt`` appended), so that the project venv can evaluate it on the same env
with the same seeds. Prints one ``@@RESULT {json}`` line with the timing.
"""

from __future__ import annotations

import json
import sys
import time

from _offline_d3rlpy_side import _configs
from _offline_synthetic import load_npz


def main(
    dataset_path: str, algo: str, steps: int, policy_path: str, checkpoints: list[int], hidden: list[int] | None = None
) -> None:
    import dataclasses

    import d3rlpy
    import numpy as np
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    np.random.seed(0)
    arrays = load_npz(dataset_path)
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminations"],
        timeouts=arrays["truncations"],
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )
    config_class = _configs()[algo]
    options = {}
    if hidden:
        factory = d3rlpy.models.encoders.VectorEncoderFactory(hidden_units=list(hidden))
        options = {f.name: factory for f in dataclasses.fields(config_class) if f.name.endswith("_encoder_factory")}
    config = config_class(**options)
    model = config.create(device="cpu:0")
    model.build_with_dataset(dataset)
    t0 = time.perf_counter()
    done = 0
    saved = []
    for target in sorted(set(checkpoints) | {steps}):
        for _ in range(target - done):
            model.update(dataset.sample_transition_batch(config.batch_size))
        done = target
        path = f"{policy_path}_{done}.pt"
        model.save_policy(path)
        saved.append({"steps": done, "path": path})
    seconds = time.perf_counter() - t0
    print("@@RESULT " + json.dumps({"seconds": seconds, "steps": steps, "policies": saved}), flush=True)


if __name__ == "__main__":
    marks = [int(x) for x in sys.argv[5].split(",")] if len(sys.argv) > 5 and sys.argv[5] else []
    units = [int(x) for x in sys.argv[6].split(",")] if len(sys.argv) > 6 and sys.argv[6] else None
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], marks, units)
