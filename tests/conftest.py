"""Shared test set-up: every test session gets its own Minari root and cache folder.

Tests must never read or write a user's ~/.minari or ~/.cache, nor ../shared.
"""

from __future__ import annotations

import os
import tempfile

import pytest

_ROOT = tempfile.mkdtemp(prefix="sb3-active-tests-")


def pytest_configure(config) -> None:
    os.environ["MINARI_DATASETS_PATH"] = os.path.join(_ROOT, "minari")
    os.environ["SB3_ACTIVE_CACHE"] = os.path.join(_ROOT, "cache")
    os.environ.setdefault("MPLBACKEND", "Agg")
    # Tests train tiny networks: one torch thread is faster than two on a shared 2-core machine,
    # and subprocesses started by tests inherit the setting.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Every test starts with one torch thread (tiny networks: one intra-op thread is faster, and far
    faster on a shared machine), and a test that changes the count does not leak it into the next."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TINY_EXPERIMENT = """
tiny:
  env_id: Pendulum-v1
  dataset:
    id: test/pendulum/tiny-experiment-v0
    collect: {policy: random, n_steps: 400, seed: 0}
  candidates:
    - algo: [td3bc, iql]
      hyperparams:
        batch_size: 32
        learning_starts: 0
        policy_kwargs: "dict(net_arch=[16, 16])"
  pretrain_steps: 30
  budget: 1500                  # 5 iterations of 100 train + 200 eval transitions
  train_steps: 100
  eval_steps: 200
  rule: active
  seeds: [0, 1]
  pseudo_value: -1200.0         # v_R given: no time spent measuring it
"""


@pytest.fixture(scope="session")
def tiny_experiment(tmp_path_factory):
    """A real run directory: `TINY_EXPERIMENT` through the pretrain and select stages, both seeds, in process.

    Returns ``(config, root)``; the seed folders are ``root / "tiny" / "seed_<s>"``.
    """
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.experiment import run_experiment

    folder = tmp_path_factory.mktemp("experiment")
    path = folder / "tiny.yml"
    path.write_text(TINY_EXPERIMENT)
    config = load_config(path)
    root = folder / "runs"
    run_experiment(config, root=root, workers=0, stages=("pretrain", "select"), progress_bar=False)
    return config, root


@pytest.fixture(scope="session")
def tiny_experiment_yaml() -> str:
    """The YAML of `tiny_experiment`, to derive other configs from."""
    return TINY_EXPERIMENT
