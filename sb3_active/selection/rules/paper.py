"""The paper's forecast rules: ``active`` (auto-calibrated UCB) and plain ``ucb`` over the local-linear
forecast of each lineage's last ``window`` estimates."""

from __future__ import annotations

import math
from typing import Any

from sb3_active.errors import SelectionError
from sb3_active.selection.forecasting import Forecast, forecast, forecast_horizon
from sb3_active.selection.rules.base import SelectionRule, check_window, first_argmin
from sb3_active.selection.state import SelectionState

__all__ = ["ActiveRule", "UCBRule", "required_scale"]

class _ForecastRule(SelectionRule):
    """Common part of the forecast-based rules: one initialisation iteration per lineage, in
    index order, then a score computed from every lineage's forecast at horizon ``min(w, N − j)``."""

    def __init__(self, window: int = 3) -> None:
        super().__init__()
        self.window = check_window(window)

    def forecasts(self, state: SelectionState) -> list[Forecast]:
        """Every lineage's forecast at the current horizon ``δ = min(w, N − j)``."""
        horizon = forecast_horizon(self.window, state.n_iterations, state.iterations_spent)
        return [forecast(state.forecast_values(i), self.window, horizon) for i in range(state.n_lineages)]

    def scores(self, state: SelectionState, forecasts: list[Forecast]) -> list[float]:
        """Per-lineage score; the rule picks the lowest (ties: lowest index)."""
        raise NotImplementedError

    def select(self, state: SelectionState) -> int | None:
        if self._budget_spent(state):
            return None
        fcs = self.forecasts(state)
        info: dict[str, Any] = {
            "horizon": forecast_horizon(self.window, state.n_iterations, state.iterations_spent),
            "v_star": None if state.best is None else state.best[0],
            "forecast_mean": [f.mean for f in fcs],
            "forecast_scale": [f.scale for f in fcs],
        }
        fresh = [i for i in range(state.n_lineages) if not state.values[i]]
        if fresh:
            choice = fresh[0]
            info["chosen_by"] = "init"
        else:
            scores = self.scores(state, fcs)
            choice = first_argmin(scores)
            info["score"] = scores
            info["chosen_by"] = "score"
        self.last_info = info
        return choice


def required_scale(v_star: float, fc: Forecast) -> float:
    """``(v* − ṽ) / s̃``: how many prediction standard errors lineage's forecast is below ``v*``
    (negative: above). A maximally uncertain forecast (``s̃ = inf``) needs 0."""
    if math.isinf(fc.scale):
        return 0.0
    return (v_star - fc.mean) / fc.scale


class ActiveRule(_ForecastRule):
    """The paper's method, "auto-calibrated UCB" (docs/selection.md).

    One initialisation iteration per lineage in index order (the pretrained policies are
    never evaluated on their own), then fine-tune ``argmin_i (v* − ṽⁱ) / s̃ⁱ``: the lineage
    whose prediction interval needs the smallest scale to reach the best estimate so far
    ``v*``. No exploration constant.

    :param window: window ``w`` of the local-linear forecast (≥ 3)
    """

    name = "active"

    def scores(self, state: SelectionState, forecasts: list[Forecast]) -> list[float]:
        assert state.best is not None
        v_star = state.best[0]
        return [required_scale(v_star, f) for f in forecasts]


class UCBRule(_ForecastRule):
    """Plain UCB on the forecast: one initialisation iteration per lineage, then
    ``argmax_i ṽⁱ + c·s̃ⁱ`` with a fixed exploration constant ``c`` (the paper's first form).

    :param c: exploration constant (≥ 0)
    :param window: window ``w`` of the local-linear forecast (≥ 3)
    """

    name = "ucb"

    def __init__(self, c: float = 1.0, window: int = 3) -> None:
        super().__init__(window)
        if not math.isfinite(float(c)) or c < 0:
            raise SelectionError(f"c (the exploration constant) must be finite and >= 0, got {c!r}.")
        self.c = float(c)

    def scores(self, state: SelectionState, forecasts: list[Forecast]) -> list[float]:
        ucb = []
        for f in forecasts:
            if math.isinf(f.scale):
                ucb.append(math.inf if self.c > 0 else f.mean)
            else:
                ucb.append(f.mean + self.c * f.scale)
        return [-u for u in ucb]  # lowest score = highest bound
