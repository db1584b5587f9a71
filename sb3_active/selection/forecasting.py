"""Local-linear value forecast of a lineage (the paper's Alg. 3, corrected; docs/selection.md).

A lineage's value list ``V`` holds, oldest first, the pseudo-estimates (two copies
of ``v_R``, the value of a uniformly random policy, at times ``t = -1, 0``) and then
the value estimates of its fine-tuned policies π¹, π², … at ``t = 1, 2, …``.
:func:`forecast` fits ordinary least squares ``v ≈ b + m·t`` to the last
``n = min(window, len(V))`` points and predicts the value ``horizon`` iterations
after the last one, with the textbook OLS prediction standard error

.. code-block:: text

    s  = sqrt( Σ (v_t − b − m·t)² / (n − 2) )
    t' = t_last + horizon
    ṽ  = b + m·t'
    s̃  = s · sqrt(1 + 1/n + (t' − x̄)² / S_xx)

(``se_obs`` in statsmodels). OLS is invariant to a shift of the time axis, so
only the last ``n`` values and the horizon matter; the absolute times never do.

Degenerate cases, chosen so that the result is never NaN and never raises a
division error:

* ``n < 3`` (fewer points than a line plus one residual degree of freedom): the
  lineage is *maximally uncertain*, ``scale = inf``. ``mean`` is then the line
  through the two points (``n = 2``) or the single value (``n = 1``).
* ``s = 0`` (the points are exactly collinear, e.g. a deterministic policy whose
  return does not change): ``scale`` is floored at
  ``ε = EPS_REL · (max(V) − min(V))`` over the *whole* list ``V`` (pseudo-estimates
  included); if every value in ``V`` is equal, ``ε = EPS_REL · max|V|``; if they
  are all zero, ``ε`` is the smallest positive normal float. The same floor
  applies whenever the exact ``s̃`` is smaller than ``ε`` (rounding noise of
  collinear points), so ``scale > 0`` always.
* Huge and tiny magnitudes: the fit is done on values divided by ``max|V|`` and
  centred, so nothing overflows or underflows in the squares; ``mean`` is clipped
  to the finite float range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sb3_active.errors import SelectionError

__all__ = ["EPS_REL", "Forecast", "forecast", "forecast_horizon"]

#: Relative size of the floor ``ε`` on the forecast scale (see the module docstring).
EPS_REL = 1e-6

_FLOAT_MAX = float(np.finfo(np.float64).max)
_FLOAT_TINY = float(np.finfo(np.float64).tiny)


@dataclass(frozen=True)
class Forecast:
    """Forecast of a lineage's value ``horizon`` iterations ahead.

    :param mean: predicted value ``ṽ`` (same unit as the value estimates, e.g. an episode return)
    :param scale: prediction standard error ``s̃ > 0`` (same unit); ``inf`` when fewer
        than 3 points were available (maximally uncertain)
    :param n_points: number ``n`` of points the line was fitted to
    :param slope: fitted slope ``m`` (value per iteration)
    :param residual_std: residual standard deviation ``s`` (``inf`` when ``n < 3``)
    """

    mean: float
    scale: float
    n_points: int
    slope: float = 0.0
    residual_std: float = 0.0


def forecast_horizon(window: int, n_iterations: int, iterations_spent: int) -> int:
    """Horizon ``δ = min(w, N − j)`` (docs/selection.md), recomputed at every choice.

    :param window: window ``w``
    :param n_iterations: total number ``N`` of fine-tuning iterations of the budget
    :param iterations_spent: fine-tuning iterations ``j`` already spent
    :return: the horizon (never negative)
    """
    return max(0, min(int(window), int(n_iterations) - int(iterations_spent)))


def _clip(x: float) -> float:
    return float(min(max(x, -_FLOAT_MAX), _FLOAT_MAX))


def forecast(values: Sequence[float] | np.ndarray, window: int, horizon: int) -> Forecast:
    """Local-linear forecast of docs/selection.md, "The algorithm".

    :param values: the full value list ``V`` of one lineage, oldest first, *including*
        the pseudo-estimates (a fresh lineage has ``V = [v_R, v_R]``); at least one value,
        all finite
    :param window: window ``w ≥ 1``: the line is fitted to the last ``min(w, len(V))`` values
    :param horizon: how many iterations after the last value to predict (``δ ≥ 0``)
    :return: the :class:`Forecast`
    """
    # Plain floats, not numpy: windows are a handful of points, and rules call this K times per choice.
    v = (
        np.asarray(values, dtype=np.float64).reshape(-1).tolist()
        if isinstance(values, np.ndarray)
        else values
    )
    v = [float(x) for x in v]
    if not v:
        raise SelectionError("forecast() needs at least one value; start a lineage with V = [v_R, v_R].")
    if not all(math.isfinite(x) for x in v):
        raise SelectionError(f"forecast() got non-finite values {v}; every value estimate must be finite.")
    if isinstance(window, bool) or int(window) != window or window < 1:
        raise SelectionError(f"window must be an integer >= 1, got {window!r}.")
    if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 0:
        raise SelectionError(f"horizon must be an integer >= 0, got {horizon!r}.")
    window, horizon = int(window), int(horizon)

    n = min(window, len(v))
    magnitude = max(abs(x) for x in v)
    if magnitude == 0.0:
        # Every value is exactly zero: a flat line at zero.
        return Forecast(0.0, math.inf if n < 3 else _FLOAT_TINY, n, 0.0, math.inf if n < 3 else 0.0)
    full_range = max(v) / magnitude - min(v) / magnitude  # in units of `magnitude`, no overflow
    eps = max(EPS_REL * magnitude * (full_range if full_range > 0.0 else 1.0), _FLOAT_TINY)

    u = [x / magnitude for x in v[-n:]]  # in [-1, 1]
    u_mean = math.fsum(u) / n
    d = [x - u_mean for x in u]
    spread = max(abs(x) for x in d)
    if n == 1:
        return Forecast(_clip(v[-1]), math.inf, 1, 0.0, math.inf)
    # Times centred on the window: x̄ = 0, S_xx = n (n² − 1) / 12; t' − x̄ = (n − 1)/2 + horizon.
    half = (n - 1) / 2.0
    s_xx = n * (n * n - 1) / 12.0
    t_new = half + horizon
    if spread == 0.0:
        slope_d = 0.0
        resid_ss = 0.0
    else:
        dn = [x / spread for x in d]  # in [-1, 1]
        slope_d = math.fsum((k - half) * y for k, y in enumerate(dn)) / s_xx
        resid_ss = math.fsum((y - slope_d * (k - half)) ** 2 for k, y in enumerate(dn))
    mean = _clip(magnitude * (u_mean + spread * slope_d * t_new))
    slope = _clip(magnitude * (spread * slope_d))
    if n < 3:
        return Forecast(mean, math.inf, n, slope, math.inf)
    s_d = math.sqrt(resid_ss / (n - 2))
    residual_std = magnitude * (spread * s_d)
    scale = _clip(magnitude * (spread * s_d * math.sqrt(1.0 + 1.0 / n + t_new * t_new / s_xx)))
    return Forecast(mean, max(scale, eps), n, slope, _clip(residual_std))
