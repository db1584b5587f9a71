"""d3rlpy reference for ``offline_quality.py --reference``: run by ``benchmarks/.venv-d3rlpy/bin/python``.

Usage (the driver does this)::

    python benchmarks/_offline_d3rlpy_quality.py DATASET.npz ALGO STEPS POLICY_STEM [CHECKPOINT_STEPS,...] [HIDDEN,...] \
        [SETTINGS] [SEED]

Pretrains d3rlpy 2.8.1's ``ALGO`` (its own defaults) on the transitions in
``DATASET.npz`` (written by the driver from the same ``OfflineData`` our
algorithms train on) for ``STEPS`` gradient steps and saves the greedy policy as
TorchScript (``algo.save_policy``) at every checkpoint; ``HIDDEN`` (e.g. ``64,64``) sets the hidden
units of every encoder (actor, critic, value: d3rlpy's ``VectorEncoderFactory``), else d3rlpy's default (``POLICY_STEM`` gets
``_<steps>.pt`` appended), so that the project venv can evaluate it on the same env
with the same seeds. Prints one ``@@RESULT {json}`` line with the timing.

``SETTINGS``: ``defaults`` (d3rlpy's config defaults, as above) or ``reproduction``: the settings of
d3rlpy's own reproduction script, ``reproductions/offline/<algo>.py`` (only ReBRAC so far:
``REPRODUCTION``). ``SEED`` (default 0) seeds torch and numpy.
"""

from __future__ import annotations

import json
import sys
import time

from _offline_d3rlpy_side import _configs
from _offline_synthetic import load_npz


def reproduction_options(algo: str, dataset_name: str) -> dict:
    """d3rlpy 2.8.1's ``reproductions/offline/<algo>.py`` settings (ReBRAC only).

    ReBRAC (``reproductions/offline/rebrac.py``): lr 1e-3/1e-3, batch 1024, gamma 0.99, actor
    encoder ``VectorEncoderFactory([256, 256, 256])``, critic encoder the same with
    ``use_layer_norm=True``, target smoothing 0.2 clipped at 0.5, actor update every 2 steps,
    ``StandardObservationScaler()``, and ``(actor_beta, critic_beta)`` from its ``BETA_TABLE``:
    ``"hopper-medium": (0.01, 0.001)`` (the script's fallback for other datasets: (0.01, 0.01)).
    """
    import d3rlpy

    if algo != "rebrac":
        raise ValueError(f"no reproduction settings recorded for {algo!r} (only rebrac)")
    beta_table = {"hopper-medium": (0.01, 0.001)}  # the one row of BETA_TABLE our suite has
    actor_beta, critic_beta = next((v for k, v in beta_table.items() if k in dataset_name), (0.01, 0.01))
    return {
        "actor_learning_rate": 1e-3,
        "critic_learning_rate": 1e-3,
        "batch_size": 1024,
        "gamma": 0.99,
        "actor_encoder_factory": d3rlpy.models.VectorEncoderFactory([256, 256, 256]),
        "critic_encoder_factory": d3rlpy.models.VectorEncoderFactory([256, 256, 256], use_layer_norm=True),
        "target_smoothing_sigma": 0.2,
        "target_smoothing_clip": 0.5,
        "update_actor_interval": 2,
        "actor_beta": actor_beta,
        "critic_beta": critic_beta,
        "observation_scaler": d3rlpy.preprocessing.StandardObservationScaler(),
    }


def main(
    dataset_path: str,
    algo: str,
    steps: int,
    policy_path: str,
    checkpoints: list[int],
    hidden: list[int] | None = None,
    settings: str = "defaults",
    seed: int = 0,
) -> None:
    import dataclasses

    import d3rlpy
    import numpy as np
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)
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
    if settings == "reproduction":
        # the dataset's name as d3rlpy's script matches it ("hopper-medium" in "sb3active__hopper__medium-v0")
        options = {**options, **reproduction_options(algo, dataset_path.replace("__", "-"))}
    elif settings != "defaults":
        raise ValueError(f"SETTINGS must be 'defaults' or 'reproduction', got {settings!r}")
    config = config_class(**options)
    model = config.create(device="cpu:0")
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    build_scalers_with_transition_picker(model, dataset)  # what fit() does first (the observation scaler)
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
    preset = sys.argv[7] if len(sys.argv) > 7 and sys.argv[7] else "defaults"
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], marks, units, preset,
         int(sys.argv[8]) if len(sys.argv) > 8 else 0)
