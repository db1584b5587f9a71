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

Resumable: at every checkpoint and every ``STATE_EVERY`` steps the whole training state (d3rlpy's
``save_model``: networks, target networks and optimizers; the gradient-step counter; the torch and numpy RNG streams d3rlpy samples batches and
noise from; the seconds spent) goes to ``POLICY_STEM_state.pt``, and its fingerprint (dataset file, algo,
hidden units, settings, seed) to ``POLICY_STEM_state.json``, replaced atomically. A stopped run started
again goes on from there, to the same weights as one uninterrupted run; so does a longer run of the same
fingerprint (a 100 K run continues a finished 20 K one). A state of other settings is ignored.
"""

from __future__ import annotations

import json
import os
import sys
import time

from _offline_d3rlpy_side import _configs
from _offline_synthetic import load_npz

#: gradient steps between two saves of the training state (besides every checkpoint): what a stop can lose
STATE_EVERY = 5000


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
    state_every: int = STATE_EVERY,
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
    fingerprint = {
        "dataset": os.path.basename(dataset_path),
        "dataset_bytes": os.path.getsize(dataset_path),
        "algo": algo,
        "hidden": list(hidden) if hidden else None,
        "settings": settings,
        "seed": seed,
        "d3rlpy": d3rlpy.__version__,
    }
    done, spent = _resume(model, policy_path, fingerprint, steps)
    resumed_at = done
    t0 = time.perf_counter()
    saved = []
    for target in sorted(set(checkpoints) | {steps}):
        path = f"{policy_path}_{target}.pt"
        if target <= done:  # a resumed run: this checkpoint's policy was saved before the stop
            if os.path.exists(path):
                saved.append({"steps": target, "path": path})
            continue
        while done < target:  # the training state is also kept every ``state_every`` steps between checkpoints
            chunk = min(target, (done // state_every + 1) * state_every) - done
            for _ in range(chunk):
                model.update(dataset.sample_transition_batch(config.batch_size))
            done += chunk
            if done < target:
                _save_state(model, policy_path, fingerprint, done, spent + time.perf_counter() - t0)
        model.save_policy(path)
        saved.append({"steps": done, "path": path})
        _save_state(model, policy_path, fingerprint, done, spent + time.perf_counter() - t0)
    seconds = spent + time.perf_counter() - t0
    print("@@RESULT " + json.dumps({"seconds": seconds, "steps": steps, "policies": saved, "resumed_at_step": resumed_at}), flush=True)


def _save_state(model, policy_path: str, fingerprint: dict, done: int, seconds: float) -> None:
    """The training state after ``done`` gradient steps; the JSON, written last, is the commit point."""
    import numpy as np
    import torch

    state = f"{policy_path}_state.pt"
    model.save_model(state + ".tmp")
    os.replace(state + ".tmp", state)
    rng = {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}
    torch.save(rng, f"{policy_path}_rng.pt.tmp")
    os.replace(f"{policy_path}_rng.pt.tmp", f"{policy_path}_rng.pt")
    meta = {"fingerprint": fingerprint, "steps": done, "grad_step": int(model.grad_step), "seconds": seconds}
    with open(f"{policy_path}_state.json.tmp", "w") as f:
        json.dump(meta, f)
    os.replace(f"{policy_path}_state.json.tmp", f"{policy_path}_state.json")


def _resume(model, policy_path: str, fingerprint: dict, steps: int) -> tuple[int, float]:
    """Load the saved state of this run when there is one (at most ``steps`` done); return (steps, seconds)."""
    import numpy as np
    import torch

    meta_path = f"{policy_path}_state.json"
    if not os.path.exists(meta_path):
        return 0, 0.0
    with open(meta_path) as f:
        meta = json.load(f)
    if meta.get("fingerprint") != fingerprint or meta["steps"] > steps:
        print(f"@@IGNORED state {meta_path}: other settings or more steps than {steps}", flush=True)
        return 0, 0.0
    model.load_model(f"{policy_path}_state.pt")
    model._grad_step = int(meta["grad_step"])  # the actor's every-2-steps schedule reads it
    rng = torch.load(f"{policy_path}_rng.pt", weights_only=False)
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    print(f"@@RESUMED at step {meta['steps']}", flush=True)
    return int(meta["steps"]), float(meta["seconds"])


if __name__ == "__main__":
    marks = [int(x) for x in sys.argv[5].split(",")] if len(sys.argv) > 5 and sys.argv[5] else []
    units = [int(x) for x in sys.argv[6].split(",")] if len(sys.argv) > 6 and sys.argv[6] else None
    preset = sys.argv[7] if len(sys.argv) > 7 and sys.argv[7] else "defaults"
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], marks, units, preset,
         int(sys.argv[8]) if len(sys.argv) > 8 else 0)
