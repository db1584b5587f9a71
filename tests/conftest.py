"""Shared test set-up: every test session gets its own Minari root and cache folder.

Tests must never read or write a user's ~/.minari or ~/.cache, nor ../shared.
"""

from __future__ import annotations

import os
import tempfile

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
