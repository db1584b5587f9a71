"""Torch CPU threads: what sb3-active does with them, and the knob.

* ``ActiveO2O.learn`` runs with **1** torch thread and sets the previous count back when it returns
  (also when it raises), unless the program chose a count itself: :func:`set_torch_threads` was called,
  ``OMP_NUM_THREADS`` or ``MKL_NUM_THREADS`` is set, or torch's count differs from the one it had when
  this module was first imported (a ``torch.set_num_threads`` after ``import sb3_active.online`` /
  ``from sb3_active import ActiveO2O``; one made before that import cannot be told from torch's default:
  use :func:`set_torch_threads` or ``OMP_NUM_THREADS`` for it). Then ``learn`` keeps that count.
* ``import sb3_active`` and the rest of the Python API (``pretrain``, ``run_experiment`` ...) leave
  torch's thread count as it is, like stable-baselines3: it is process-wide state that belongs to the
  program (torch's own default is one thread per core, or ``OMP_NUM_THREADS``).
* The ``sb3-active`` command line sets it to 1 (``--torch-threads N`` to change it), and every parallel
  job (pretraining, curve banks; local processes or Ray) runs with 1.
* Recommended for the library too: ``sb3_active.set_torch_threads(1)``. The networks of off-policy RL
  (two or three layers of 256) are too small for intra-op threads to pay for their synchronisation,
  and when several processes share a few cores each extra thread only competes for them (the
  ``ActiveO2O`` example of docs/online.md ran about 20x slower on a 2-core machine with torch's default).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

__all__ = ["learn_threads", "set_torch_threads", "threads_chosen"]

#: environment variables through which a program chooses torch's intra-op threads
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")

#: torch's thread count when this module was first imported
_COUNT_AT_IMPORT = torch.get_num_threads()
#: whether set_torch_threads was called in this process
_CHOSEN = False


def set_torch_threads(n: int = 1) -> int:
    """Set torch's intra-op CPU threads for this process (``torch.set_num_threads``); ``ActiveO2O.learn``
    then keeps this count.

    :param n: threads, ``>= 1`` (default 1, what the CLI and every parallel job use)
    :return: the previous count, to restore it later if wanted
    :raises ValueError: if ``n < 1``
    """
    global _CHOSEN
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"torch threads must be an integer >= 1, got {n!r}")
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    _CHOSEN = True
    return previous


def threads_chosen() -> bool:
    """Whether the program chose torch's thread count (see the module docstring)."""
    return (
        _CHOSEN
        or any(os.environ.get(name) for name in THREAD_VARIABLES)
        or torch.get_num_threads() != _COUNT_AT_IMPORT
    )


@contextlib.contextmanager
def learn_threads() -> Iterator[int]:
    """Run the block with 1 torch thread unless :func:`threads_chosen`; the previous count is set back after
    it, also when it raises. Yields the count the block runs with."""
    if threads_chosen():
        yield torch.get_num_threads()
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield 1
    finally:
        torch.set_num_threads(previous)
