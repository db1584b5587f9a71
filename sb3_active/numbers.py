"""The number tests every validator shares (YAML, the Python API, the selection core): whole numbers and
finite numbers, with ``bool``, ``None``, strings, ``nan``, ``±inf`` and integers too large for a float refused."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["is_finite_number", "is_whole_number"]


def is_whole_number(x: Any) -> bool:
    """``x`` is a whole number: an integer (not a ``bool``) or a finite float without fraction (not ``nan``,
    ``inf``, ``None`` or a string), the one test every count and window goes through."""
    if isinstance(x, (bool, np.bool_)):
        return False
    if isinstance(x, (int, np.integer)):
        return True
    return isinstance(x, (float, np.floating)) and float(x).is_integer()


def is_finite_number(x: Any) -> bool:
    """``x`` is a real number (not a ``bool``) that is finite as a float (not ``nan``, ``±inf``, nor an integer too
    large for a float)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False
