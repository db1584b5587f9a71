"""The local-linear forecast of docs/selection.md against statsmodels, and its degenerate cases."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import statsmodels.api as sm
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_active.selection.forecasting import EPS_REL, Forecast, forecast, forecast_horizon

PURE_MODULES = [
    "sb3_active.selection.forecasting",
    "sb3_active.selection.state",
    "sb3_active.selection.budget",
    "sb3_active.selection.rules",
    "sb3_active.selection.bank",
    "sb3_active.selection.synthetic",
    "sb3_active.selection.known_distributions",
]


def _statsmodels(values: list[float], window: int, horizon: int) -> tuple[float, float]:
    """OLS on the last n points at times ..., -1, 0, 1, ...; prediction at t_last + horizon."""
    y = np.asarray(values[-window:], dtype=np.float64)
    n = y.size
    t = np.arange(len(values) - n, len(values), dtype=np.float64) - 1.0  # V[0] is at t = -1
    fit = sm.OLS(y, sm.add_constant(t, has_constant="add")).fit()
    pred = fit.get_prediction(np.array([[1.0, t[-1] + horizon]]))
    return float(pred.predicted_mean[0]), float(pred.se_obs[0])


finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(finite, min_size=3, max_size=12),
    window=st.integers(3, 12),
    horizon=st.integers(0, 20),
)
def test_matches_statsmodels_se_obs(values: list[float], window: int, horizon: int) -> None:
    fc = forecast(values, window, horizon)
    mean, se_obs = _statsmodels(values, window, horizon)
    n = min(window, len(values))
    assert fc.n_points == n
    spread = max(values) - min(values)
    tol = 1e-7 * (1.0 + max(abs(v) for v in values)) * (1 + horizon)
    assert fc.mean == pytest.approx(mean, abs=tol)
    eps = EPS_REL * (spread if spread > 0 else max(abs(v) for v in values))
    # the scale is the textbook se_obs, floored at the documented epsilon
    assert fc.scale == pytest.approx(max(se_obs, eps), rel=1e-6, abs=tol)
    assert fc.scale > 0


def test_known_example_by_hand() -> None:
    # V = [0, 0, 1, 3, 2.5], w = 3 -> points (1, 1), (2, 3), (3, 2.5)
    fc = forecast([0.0, 0.0, 1.0, 3.0, 2.5], window=3, horizon=2)
    assert fc.slope == pytest.approx(0.75)
    y_bar = 6.5 / 3  # x̄ = 2, prediction at t' = 3 + 2 = 5
    assert fc.mean == pytest.approx(y_bar + 0.75 * (5 - 2))
    resid = np.array([1.0, 3.0, 2.5]) - (y_bar + 0.75 * np.array([-1.0, 0.0, 1.0]))
    s = math.sqrt(float(resid @ resid) / 1)
    assert fc.residual_std == pytest.approx(s)
    assert fc.scale == pytest.approx(s * math.sqrt(1 + 1 / 3 + 3.0**2 / 2.0))


def test_fresh_lineage_and_short_lists_are_maximally_uncertain() -> None:
    fc = forecast([5.0, 5.0], window=3, horizon=3)  # V = [v_R, v_R]
    assert fc == Forecast(5.0, math.inf, 2, 0.0, math.inf)
    fc = forecast([1.0, 2.0], window=3, horizon=2)
    assert fc.mean == pytest.approx(4.0) and math.isinf(fc.scale) and fc.n_points == 2
    fc = forecast([7.0], window=3, horizon=2)
    assert fc.mean == 7.0 and math.isinf(fc.scale)
    fc = forecast([1.0, 2.0, 4.0, 8.0], window=2, horizon=1)  # window < 3
    assert fc.n_points == 2 and math.isinf(fc.scale) and fc.mean == pytest.approx(12.0)


@pytest.mark.parametrize(
    "values",
    [
        [3.0, 3.0, 3.0, 3.0],  # constant
        [0.0, 0.0, 0.0],  # all zero
        [0.0, 0.0, 1.0, 2.0, 3.0],  # collinear
        [-5.0, -5.0, 10.0, 20.0, 30.0],
        [1e300, -1e300, 1e300, 1.7e308],  # huge
        [-1.7e308, 1.7e308, -1.7e308],
        [1e-300, 2e-300, 3e-300],  # tiny, collinear
        [5e-324, 0.0, 5e-324],  # subnormal
        [1e6 + 1e-6, 1e6, 1e6 + 2e-6],  # small variation on a big offset
    ],
)
@pytest.mark.parametrize("horizon", [0, 1, 3, 1000])
def test_degenerate_inputs_never_nan(values: list[float], horizon: int) -> None:
    with np.errstate(all="raise"):  # no floating-point warnings either
        fc = forecast(values, window=3, horizon=horizon)
    assert math.isfinite(fc.mean) and not math.isnan(fc.scale)
    assert math.isfinite(fc.scale) and fc.scale > 0
    assert math.isfinite(fc.slope) and math.isfinite(fc.residual_std)


def test_collinear_floor_scales_with_the_value_range() -> None:
    small = forecast([0.0, 0.0, 1.0, 2.0, 3.0], window=3, horizon=1)
    big = forecast([0.0, 0.0, 1000.0, 2000.0, 3000.0], window=3, horizon=1)
    assert small.mean == pytest.approx(4.0) and big.mean == pytest.approx(4000.0)
    assert small.scale == pytest.approx(EPS_REL * 3.0)
    assert big.scale == pytest.approx(EPS_REL * 3000.0)
    const = forecast([-50.0, -50.0, -50.0], window=3, horizon=1)
    assert const.mean == -50.0 and const.scale == pytest.approx(EPS_REL * 50.0)


def test_only_the_window_matters() -> None:
    a = forecast([100.0, -3.0, 1.0, 2.0, 4.0], window=3, horizon=2)
    b = forecast([1.0, 2.0, 4.0], window=3, horizon=2)
    assert a.mean == pytest.approx(b.mean) and a.scale == pytest.approx(b.scale)


def test_horizon() -> None:
    assert forecast_horizon(3, 10, 0) == 3
    assert forecast_horizon(3, 10, 8) == 2
    assert forecast_horizon(3, 10, 10) == 0
    far = forecast([0.0, 0.0, 1.0, 3.0, 2.0], 3, 10)
    near = forecast([0.0, 0.0, 1.0, 3.0, 2.0], 3, 1)
    assert far.scale > near.scale


@pytest.mark.parametrize(
    "args, match",
    [
        (([], 3, 1), "at least one value"),
        (([1.0, float("nan"), 2.0], 3, 1), "non-finite"),
        (([1.0, float("inf")], 3, 1), "non-finite"),
        (([1.0, 2.0, 3.0], 0, 1), "window"),
        (([1.0, 2.0, 3.0], 3, -1), "horizon"),
        (([1.0, 2.0, 3.0], 2.5, 1), "window"),
    ],
)
def test_bad_input_raises_one_clear_error(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        forecast(*args)


def test_selection_core_imports_no_torch_gym_or_sb3() -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {PURE_MODULES!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in ('torch', 'gymnasium', 'gym', 'stable_baselines3') if m in sys.modules)\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
