"""Shared test set-up: every test session gets its own Minari root and cache folder.

Tests must never read or write a user's ~/.minari or ~/.cache, nor ../shared.
"""

from __future__ import annotations

import os
import tempfile

import pytest
from helpers import TINY_EXPERIMENT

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


@pytest.fixture(scope="session")
def tiny_experiment(tmp_path_factory):
    """A real run directory: `TINY_EXPERIMENT` through the pretrain and select stages, both seeds, in process.

    Returns ``(config, root)``; the seed folders are ``root / "tiny" / "seed_<s>"``.
    """
    from sb3_active.experiments.config import load_config
    from sb3_active.experiments.stages import run_experiment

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
