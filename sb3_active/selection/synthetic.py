"""Synthetic curve banks: seeded lineage curves with the behaviours of the paper's fine-tuning figure.

The paper's fine-tuning figure (Swimmer, CalQL/ReBRAC) shows value curves that
*improve*, *stall*, *regress after improving*, show *high variance*, and, for
some seeds, stay flat for a *long warm-up* before they rise. Each kind below is a
mean curve ``μ(j)`` over iterations ``j = 0..N`` (``j = 0``: the pretrained
policy) plus the iteration-to-iteration variation of the fine-tuned policy itself
(AR(1) noise of standard deviation ``σ`` and correlation ``rho``, occasional
collapses toward ``v_R``). Values are on a normalized scale where the random
policy has ``v_R = 0`` and an expert about 100.

* ``improve`` – saturating rise ``v0 + (top − v0)(1 − exp(−j/τ))``
* ``stall`` – a small early gain, then flat
* ``regress`` – rises to a peak at ``j_peak``, then decays well below it
* ``warmup`` – flat at ``v0`` for ``W`` iterations, then a saturating rise to a high top
* ``volatile`` – a slow rise buried in large noise and frequent collapses
* ``plateau`` – flat at a moderate level with moderate noise and occasional collapses

The true value ``v(π_j)`` is this curve; the *estimate* adds evaluation noise
``N(0, eval_noise²)``. With ``eval_noise = 0`` (the paper's fixed reset seed: a
deterministic policy has one exact return) the bank stores no separate true values.
Time constants are fractions of N, so problems with different budgets look alike.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass

import numpy as np

from sb3_active.errors import SelectionError
from sb3_active.selection.bank import CurveBank

__all__ = [
    "CURVE_KINDS",
    "MIXES",
    "SHIFTED_MIXES",
    "SHIFTED_PARAMS",
    "CurveParams",
    "make_synthetic_bank",
    "sample_curve",
    "synthetic_problems",
]

#: The curve behaviours, in the order of the module docstring.
CURVE_KINDS: tuple[str, ...] = ("improve", "stall", "regress", "warmup", "volatile", "plateau")

#: Named mixtures of curve kinds (probabilities), one per regime the paper discusses.
MIXES: dict[str, dict[str, float]] = {
    # every behaviour of the fine-tuning figure, equally likely
    "paper": {kind: 1.0 / len(CURVE_KINDS) for kind in CURVE_KINDS},
    # fine-tuning pays off quickly for many candidates (Pendulum, Reacher)
    "improving": {"improve": 0.5, "stall": 0.2, "regress": 0.2, "volatile": 0.1},
    # the paper's limitation: long warm-ups before anything improves (Swimmer, Ant)
    "warmup": {"warmup": 0.5, "stall": 0.3, "plateau": 0.2},
    # irregular curves: regressions, high variance, noisy plateaus
    "volatile": {"volatile": 0.35, "regress": 0.35, "plateau": 0.3},
}


@dataclass(frozen=True)
class CurveParams:
    """Parameters of the curve generator (every range is sampled uniformly per lineage).

    Levels are in normalized units (``v_R = 0``, expert ≈ 100); time constants are fractions of N.

    :param pretrained: range of the pretrained value ``v0``
    :param top: range of the final level of improving curves (at least ``v0``)
    :param warmup_top: range of the final level of ``warmup`` curves
    :param tau: range of the rise time constant
    :param warmup_length: range of the warm-up ``W``
    :param peak: range of the regression peak position ``j_peak``
    :param noise: range of the policy noise ``σ`` of the calm kinds
    :param volatile_noise: range of ``σ`` of ``volatile`` curves
    :param plateau_noise: range of ``σ`` of ``plateau`` curves
    :param rho: AR(1) correlation of the policy noise between consecutive iterations
    :param collapse_rate: probability per iteration that ``plateau`` and ``volatile`` policies
        collapse to near ``v_R`` for that iteration (other kinds: a tenth of it)
    :param eval_noise: standard deviation of the evaluation noise of the estimates (0: exact)
    :param stall_gain: range of the small early gain of ``stall`` curves
    :param regress_drop: range of the fraction of its peak a ``regress`` curve loses
    :param plateau_gain: range of the level of ``plateau`` curves above ``v0``
    :param warmup_rise: rise time constant of ``warmup`` curves after the warm-up, as a factor of ``τ``
    """

    pretrained: tuple[float, float] = (5.0, 50.0)
    top: tuple[float, float] = (40.0, 90.0)
    warmup_top: tuple[float, float] = (60.0, 100.0)
    tau: tuple[float, float] = (0.05, 0.4)
    warmup_length: tuple[float, float] = (0.1, 0.4)
    peak: tuple[float, float] = (0.1, 0.5)
    noise: tuple[float, float] = (1.0, 4.0)
    volatile_noise: tuple[float, float] = (8.0, 20.0)
    plateau_noise: tuple[float, float] = (3.0, 8.0)
    rho: float = 0.5
    collapse_rate: float = 0.05
    eval_noise: float = 0.0
    stall_gain: tuple[float, float] = (0.0, 8.0)
    regress_drop: tuple[float, float] = (0.4, 0.9)
    plateau_gain: tuple[float, float] = (0.0, 15.0)
    warmup_rise: float = 0.5


#: Generator settings of the benchmark's *test* split (``benchmarks/selection_synthetic.py``),
#: fixed before any rule was tuned: every range shifted from the defaults (the development
#: split), longer warm-ups that rise more slowly, more noise and collapses, higher stalls and plateaus.
SHIFTED_PARAMS = CurveParams(
    pretrained=(10.0, 55.0),
    top=(35.0, 95.0),
    warmup_top=(55.0, 100.0),
    tau=(0.08, 0.5),
    warmup_length=(0.15, 0.5),
    peak=(0.05, 0.4),
    noise=(0.5, 5.0),
    volatile_noise=(6.0, 24.0),
    plateau_noise=(2.0, 10.0),
    rho=0.65,
    collapse_rate=0.08,
    stall_gain=(0.0, 12.0),
    regress_drop=(0.3, 0.95),
    plateau_gain=(0.0, 22.0),
    warmup_rise=0.8,
)

#: Curve mixes of the test split: the development mixes reweighted, plus ``duds`` (most
#: candidates never improve much), fixed before any rule was tuned.
SHIFTED_MIXES: dict[str, dict[str, float]] = {
    "paper": {kind: 1.0 / len(CURVE_KINDS) for kind in CURVE_KINDS},
    "improving": {"improve": 0.4, "regress": 0.3, "stall": 0.2, "volatile": 0.1},
    "warmup": {"warmup": 0.4, "stall": 0.3, "plateau": 0.3},
    "volatile": {"volatile": 0.4, "regress": 0.3, "plateau": 0.3},
    "duds": {"stall": 0.45, "plateau": 0.3, "warmup": 0.15, "improve": 0.1},
}


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _ar1(rng: np.random.Generator, n: int, sigma: float, rho: float) -> np.ndarray:
    eps = rng.normal(0.0, sigma * np.sqrt(1.0 - rho * rho), size=n)
    out = np.empty(n)
    out[0] = rng.normal(0.0, sigma)
    for k in range(1, n):
        out[k] = rho * out[k - 1] + eps[k]
    return out


def sample_curve(
    kind: str, n_iterations: int, rng: np.random.Generator, params: CurveParams | None = None
) -> np.ndarray:
    """True values ``v(π_j)``, ``j = 0..n_iterations``, of one lineage of the given kind.

    :param kind: one of :data:`CURVE_KINDS`
    :param n_iterations: N
    :param rng: the random generator (consumed)
    :param params: generator parameters
    :return: ``(N+1,)`` float array
    """
    if kind not in CURVE_KINDS:
        raise SelectionError(f"unknown curve kind {kind!r}; valid kinds: {', '.join(CURVE_KINDS)}.")
    p = params or CurveParams()
    n = int(n_iterations)
    j = np.arange(n + 1, dtype=np.float64)
    scale_n = max(n, 1)
    v0 = _uniform(rng, p.pretrained)
    tau = max(_uniform(rng, p.tau) * scale_n, 1.0)
    sigma = _uniform(rng, p.noise)
    collapse = p.collapse_rate / 10.0
    if kind == "improve":
        top = max(v0, _uniform(rng, p.top))
        mu = v0 + (top - v0) * (1.0 - np.exp(-j / tau))
    elif kind == "stall":
        gain = _uniform(rng, p.stall_gain)
        mu = v0 + gain * (1.0 - np.exp(-j / max(0.3 * tau, 1.0)))
    elif kind == "regress":
        top = max(v0, _uniform(rng, p.top))
        peak = _uniform(rng, p.peak) * scale_n
        rise = v0 + (top - v0) * (1.0 - np.exp(-j / max(0.5 * peak, 1.0)))
        drop = _uniform(rng, p.regress_drop) * rise
        after = np.clip(j - peak, 0.0, None)
        mu = rise - drop * (1.0 - np.exp(-after / tau))
    elif kind == "warmup":
        top = max(v0, _uniform(rng, p.warmup_top))
        length = _uniform(rng, p.warmup_length) * scale_n
        after = np.clip(j - length, 0.0, None)
        mu = v0 + (top - v0) * (1.0 - np.exp(-after / max(p.warmup_rise * tau, 1.0)))
    elif kind == "volatile":
        top = max(v0, _uniform(rng, p.top))
        mu = v0 + (top - v0) * (1.0 - np.exp(-j / (2.0 * tau)))
        sigma = _uniform(rng, p.volatile_noise)
        collapse = p.collapse_rate
    else:  # plateau
        mu = np.full(n + 1, v0 + _uniform(rng, p.plateau_gain))
        mu[0] = v0
        sigma = _uniform(rng, p.plateau_noise)
        collapse = p.collapse_rate
    noise = _ar1(rng, n + 1, sigma, p.rho)
    noise[0] *= 0.25  # the pretrained policy is not a fine-tuning sample
    values = mu + noise
    collapsed = rng.random(n + 1) < collapse
    collapsed[0] = False
    values[collapsed] = rng.uniform(-2.0, 5.0, size=int(collapsed.sum()))
    return values


def make_synthetic_bank(
    n_lineages: int,
    n_iterations: int,
    mix: str | Mapping[str, float] = "paper",
    seed: int = 0,
    params: CurveParams | None = None,
    train_steps: int = 4000,
    eval_steps: int = 1000,
) -> CurveBank:
    """A synthetic curve bank: each lineage's kind drawn from ``mix``, its curve from :func:`sample_curve`.

    :param n_lineages: K
    :param n_iterations: N
    :param mix: a name of :data:`MIXES` or a mapping kind -> probability (normalised)
    :param seed: seed of everything random in the bank
    :param params: generator parameters (``eval_noise > 0`` adds separate true values)
    :param train_steps: recorded iteration size (for budget accounting only)
    :param eval_steps: recorded iteration size (for budget accounting only)
    :return: the bank (``pseudo_value = 0``; kinds in ``configs[i]["kind"]``)
    """
    p = params or CurveParams()
    mix_name = mix if isinstance(mix, str) else "custom"
    if isinstance(mix, str):
        if mix not in MIXES:
            raise SelectionError(
                f"unknown curve mix {mix!r}; valid mixes: {', '.join(MIXES)} (or a dict kind -> p)."
            )
        mix = MIXES[mix]
    kinds = list(mix)
    for kind in kinds:
        if kind not in CURVE_KINDS:
            raise SelectionError(
                f"unknown curve kind {kind!r} in the mix; valid kinds: {', '.join(CURVE_KINDS)}."
            )
    weights = np.array([float(mix[k]) for k in kinds])
    if np.any(weights < 0) or not weights.sum() > 0:
        raise SelectionError(f"curve mix probabilities must be >= 0 and not all 0, got {dict(mix)}.")
    rng = np.random.default_rng(seed)
    drawn = rng.choice(len(kinds), size=int(n_lineages), p=weights / weights.sum())
    true = np.stack([sample_curve(kinds[d], n_iterations, rng, p) for d in drawn])
    estimates = true + rng.normal(0.0, p.eval_noise, size=true.shape) if p.eval_noise > 0 else true
    return CurveBank(
        values=estimates,
        true_values=true if p.eval_noise > 0 else None,
        names=[f"{kinds[d]}_{i}" for i, d in enumerate(drawn)],
        configs=[{"kind": kinds[d]} for d in drawn],
        train_steps=train_steps,
        eval_steps=eval_steps,
        pseudo_value=0.0,
        env_id="synthetic",
        dataset_id=None,
        seeds=[int(seed)] * int(n_lineages),
        metadata={
            "generator": "sb3_active.selection.synthetic",
            "mix": mix_name,
            "seed": int(seed),
            "params": asdict(p),
        },
    )


def synthetic_problems(
    n_problems: int,
    n_lineages: tuple[int, ...] = (4, 8, 16),
    n_iterations: tuple[int, ...] = (50, 100, 200),
    mixes: tuple[str, ...] | Mapping[str, Mapping[str, float]] = tuple(MIXES),
    seed: int = 0,
    params: CurveParams | None = None,
) -> Iterator[tuple[dict[str, object], CurveBank]]:
    """``n_problems`` banks cycling over every (mix, K, N) combination, each with its own seed
    ``seed · 1,000,003 + index`` (so different ``seed`` values give disjoint problem streams).

    :param mixes: names of :data:`MIXES`, or a mapping name -> kind probabilities (e.g. :data:`SHIFTED_MIXES`)
    :return: iterator of ``(description, bank)`` where description has ``mix``, ``K``, ``N``, ``seed``
    """
    table = dict(mixes) if isinstance(mixes, Mapping) else {m: m for m in mixes}
    combos = [(m, k, n) for m in table for k in n_lineages for n in n_iterations]
    for index in range(int(n_problems)):
        mix, k, n = combos[index % len(combos)]
        problem_seed = int(seed) * 1_000_003 + index
        yield (
            {"mix": mix, "K": k, "N": n, "seed": problem_seed},
            make_synthetic_bank(k, n, table[mix], seed=problem_seed, params=params),
        )
