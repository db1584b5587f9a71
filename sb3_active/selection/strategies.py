"""Selection rules: which lineage to fine-tune next (SPEC §3), in pure numpy.

A rule never sees a model: it sees a :class:`SelectionState` (per-lineage value
lists, the best estimate so far and where it was found, iterations spent and
total, an RNG) and answers with a lineage index. The same rule therefore runs
live on SB3 models (``sb3_active.online.active``), replays exactly on a recorded curve
bank (``sb3_active.selection.bank.replay``) and runs on thousands of synthetic banks.

The loop, shared by the live run and by replay::

    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        value = ...  # fine-tune lineage i once and evaluate it (rule.fine_tunes),
                     # or evaluate lineage i's pretrained policy only (not rule.fine_tunes)
        state.record(i, value, fine_tuned=rule.fine_tunes)
    lineage, iteration = rule.returned(state)

Iteration ``j`` of a lineage is its policy after ``j`` fine-tuning iterations
(``j = 0``: the pretrained policy). Every rule is deterministic given the state's
seed, and ties always break toward the lowest lineage index.
"""

from __future__ import annotations

import inspect
import math
import statistics
from typing import Any, ClassVar

import numpy as np

from sb3_active.errors import BudgetError
from sb3_active.selection.forecasting import Forecast, forecast, forecast_horizon
from sb3_active.storage import to_jsonable

__all__ = [
    "RULES",
    "ActiveCommitRule",
    "ActiveHalvingRule",
    "ActiveHedgeRule",
    "ActiveRule",
    "BestRule",
    "D3RBRule",
    "FineTuneAllRule",
    "FineTuneSingleRule",
    "RandomRule",
    "SelectionRule",
    "SelectionState",
    "SuccessiveHalvingRule",
    "UCBRule",
    "check_budget",
    "improvement_evidence",
    "iterations_in_budget",
    "make_rule",
    "pooled_noise",
    "rule_parameters",
]

_STATE_VERSION = 1


class SelectionState:
    """Everything a selection rule may look at; mutable, JSON round-trip.

    :param n_lineages: number ``K`` of candidate lineages
    :param n_iterations: number ``N`` of fine-tuning iterations the budget pays for
        (``budget // (train_steps + eval_steps)``)
    :param pseudo_value: ``v_R``, the value of a uniformly random policy, used as the
        two pseudo-estimates that start every lineage's forecast list
    :param seed: seed of :attr:`rng`, the only source of randomness of the rules

    Attributes:

    * ``values[i]``: estimates of π¹ⁱ, π²ⁱ, … from lineage ``i``'s fine-tuning
      iterations, oldest first (no pseudo-estimates)
    * ``pretrained_values[i]``: estimate of π⁰ⁱ if it was evaluated, else ``None``
    * ``iterations_spent``: fine-tuning iterations so far (``j`` of SPEC §2)
    * ``history``: every record in order, as ``[lineage, iteration, value]``
    * ``rng``: ``np.random.Generator`` (its state is serialised)
    * ``memo``: JSON-able memory a rule needs between calls (e.g. fts's lineage)
    """

    def __init__(self, n_lineages: int, n_iterations: int, pseudo_value: float, seed: int = 0) -> None:
        if int(n_lineages) != n_lineages or n_lineages < 1:
            raise ValueError(f"n_lineages must be an integer >= 1, got {n_lineages!r}.")
        if int(n_iterations) != n_iterations or n_iterations < 0:
            raise ValueError(f"n_iterations must be an integer >= 0, got {n_iterations!r}.")
        if not math.isfinite(float(pseudo_value)):
            raise ValueError(
                f"pseudo_value (v_R, the random policy's value) must be finite, got {pseudo_value!r}."
            )
        self.n_iterations = int(n_iterations)
        self.pseudo_value = float(pseudo_value)
        self.seed = int(seed)
        self.values: list[list[float]] = [[] for _ in range(int(n_lineages))]
        self.pretrained_values: list[float | None] = [None] * int(n_lineages)
        self.iterations_spent = 0
        self.history: list[list[float | int]] = []
        self.rng = np.random.default_rng(self.seed)
        self.memo: dict[str, Any] = {}
        self._best: tuple[float, int, int] | None = None

    @property
    def n_lineages(self) -> int:
        """Number ``K`` of lineages."""
        return len(self.values)

    @property
    def best(self) -> tuple[float, int, int] | None:
        """``(value, lineage, iteration)`` of the highest estimate so far (ties: the earliest
        found wins), over fine-tuned and evaluated pretrained policies; ``None`` before any record."""
        return self._best

    @property
    def iterations_left(self) -> int:
        """Fine-tuning iterations the budget still pays for (``N − j``)."""
        return self.n_iterations - self.iterations_spent

    def forecast_values(self, lineage: int) -> list[float]:
        """The list ``V`` of SPEC §2 for ``lineage``: ``[v_R, v_R]`` then its fine-tuned estimates."""
        return [self.pseudo_value, self.pseudo_value, *self.values[lineage]]

    def record(self, lineage: int, value: float, fine_tuned: bool = True) -> None:
        """Record the estimate of a newly evaluated policy.

        :param lineage: lineage index in ``[0, K)``
        :param value: its value estimate (finite)
        :param fine_tuned: ``True``: the lineage's newest policy was fine-tuned once and then
            evaluated (one iteration spent); ``False``: its pretrained policy π⁰ was evaluated
            (no iteration spent, at most once per lineage)
        """
        if int(lineage) != lineage or not 0 <= lineage < self.n_lineages:
            raise ValueError(f"lineage must be an index in [0, {self.n_lineages}), got {lineage!r}.")
        lineage = int(lineage)
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(
                f"the value estimate of lineage {lineage} is {value}; evaluations must return finite values "
                "(check the environment's rewards and the evaluation episode count)."
            )
        if fine_tuned:
            if self.iterations_spent >= self.n_iterations:
                raise ValueError(
                    f"all {self.n_iterations} fine-tuning iterations are spent; record() was called once too often."
                )
            self.values[lineage].append(value)
            self.iterations_spent += 1
            iteration = len(self.values[lineage])
        else:
            if self.pretrained_values[lineage] is not None:
                raise ValueError(f"the pretrained policy of lineage {lineage} was already evaluated.")
            self.pretrained_values[lineage] = value
            iteration = 0
        self.history.append([lineage, iteration, value])
        if self._best is None or value > self._best[0]:
            self._best = (value, lineage, iteration)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able snapshot (``json.dumps`` works on it); :meth:`from_dict` restores it exactly."""
        return {
            "version": _STATE_VERSION,
            "n_lineages": self.n_lineages,
            "n_iterations": self.n_iterations,
            "pseudo_value": self.pseudo_value,
            "seed": self.seed,
            "values": [list(v) for v in self.values],
            "pretrained_values": list(self.pretrained_values),
            "iterations_spent": self.iterations_spent,
            "history": [list(h) for h in self.history],
            "best": None if self._best is None else list(self._best),
            "rng": to_jsonable(self.rng.bit_generator.state),
            "memo": to_jsonable(self.memo),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SelectionState:
        """Inverse of :meth:`to_dict`."""
        version = data.get("version")
        if version != _STATE_VERSION:
            raise ValueError(
                f"selection state version {version!r} is not supported (this library reads version "
                f"{_STATE_VERSION}); re-create the run with this version of sb3-active."
            )
        state = cls(data["n_lineages"], data["n_iterations"], data["pseudo_value"], data["seed"])
        state.values = [[float(x) for x in v] for v in data["values"]]
        state.pretrained_values = [None if x is None else float(x) for x in data["pretrained_values"]]
        state.iterations_spent = int(data["iterations_spent"])
        state.history = [[int(h[0]), int(h[1]), float(h[2])] for h in data["history"]]
        best = data["best"]
        state._best = None if best is None else (float(best[0]), int(best[1]), int(best[2]))
        rng_state = data["rng"]
        bit_generator = getattr(np.random, rng_state["bit_generator"])()
        bit_generator.state = rng_state
        state.rng = np.random.Generator(bit_generator)
        state.memo = dict(data["memo"])
        return state


#: Relative tolerance under which two scores count as tied (see :func:`_first_argmin`).
TIE_RTOL = 1e-12


def _first_argmin(scores: list[float]) -> int:
    """Index of the smallest score; ties go to the lowest index.

    Scores that are mathematically equal often differ in the last bits (e.g. the same
    criterion computed from integer-valued curves by different floating-point paths), so
    a tie is any score within ``TIE_RTOL × max |finite score|`` of the minimum: the rule
    returns the lowest index whose score is that close to the smallest one. Infinite
    scores tie only with equal infinities.
    """
    lowest = min(scores)
    if not math.isfinite(lowest):
        return scores.index(lowest)
    magnitude = max(abs(s) for s in scores if math.isfinite(s))
    limit = lowest + TIE_RTOL * magnitude
    return next(i for i, s in enumerate(scores) if s <= limit)


def _first_argmax(scores: list[float]) -> int:
    return _first_argmin([-s for s in scores])


def _ranking(scores: list[float]) -> list[int]:
    """Indices from the highest score to the lowest, ties (as in :func:`_first_argmin`) to the lowest index."""
    left = list(range(len(scores)))
    order = []
    while left:
        k = _first_argmax([scores[i] for i in left])
        order.append(left.pop(k))
    return order


class SelectionRule:
    """Base class of the selection rules.

    Rules are stateless apart from their parameters: everything that changes during a
    run lives in the :class:`SelectionState` (including ``state.memo``), so that a run
    can be saved and resumed anywhere.

    :cvar name: the name the rule is registered under in :data:`RULES`
    :cvar fine_tunes: ``True``: a selection is one fine-tuning iteration (cost
        ``train_steps + eval_steps``); ``False``: a selection evaluates the lineage's
        pretrained policy only (cost ``eval_steps``)
    :ivar last_info: diagnostics of the last :meth:`select` call: ``chosen_by`` (e.g.
        ``"init"``, ``"score"``, ``"round-robin"``) and, for forecast-based rules, every
        lineage's ``forecast_mean``, ``forecast_scale`` (``inf`` = maximally uncertain) and ``score``
    """

    name: ClassVar[str] = ""
    fine_tunes: ClassVar[bool] = True

    def __init__(self) -> None:
        self.last_info: dict[str, Any] = {}

    def select(self, state: SelectionState) -> int | None:
        """The lineage to spend the next iteration on, or ``None`` to spend no more budget."""
        raise NotImplementedError

    def _budget_spent(self, state: SelectionState) -> bool:
        """Whether every planned iteration is spent (then ``last_info`` says so and ``select`` returns ``None``)."""
        if state.iterations_spent >= state.n_iterations:
            self.last_info = {"chosen_by": "budget-spent"}
            return True
        return False

    def returned(self, state: SelectionState) -> tuple[int, int]:
        """``(lineage, iteration)`` of the policy the procedure returns (default: the best estimate)."""
        if state.best is None:
            raise ValueError(
                f"rule {self.name!r} evaluated no policy, so it has nothing to return; the budget must pay "
                f"for at least {max(1, self.min_iterations(state.n_lineages))} iteration(s)."
            )
        return state.best[1], state.best[2]

    def min_iterations(self, n_lineages: int) -> int:
        """Fine-tuning iterations the rule needs at least (check it before spending any budget)."""
        return n_lineages if self.fine_tunes else 0

    def min_transitions(self, n_lineages: int, train_steps: int, eval_steps: int) -> int:
        """Environment transitions the rule needs at least (see :func:`check_budget`)."""
        return self.min_iterations(n_lineages) * (train_steps + eval_steps)

    def get_params(self) -> dict[str, Any]:
        """The rule's parameters, as ``make_rule(rule.name, **rule.get_params())`` takes them."""
        return {k: getattr(self, k) for k in _init_params(type(self))}

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({params})"


def is_whole_number(x: Any) -> bool:
    """``x`` is a whole number: an integer (not a ``bool``) or a finite float without fraction (not ``nan``,
    ``inf``, ``None`` or a string), the one test every count and window of the selection core goes through."""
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


def _check_window(window: int) -> int:
    if not is_whole_number(window) or window < 3:
        raise ValueError(
            f"window must be an integer >= 3 (a line plus one residual degree of freedom), got {window!r}."
        )
    return int(window)


class _ForecastRule(SelectionRule):
    """Common part of the forecast-based rules: one initialisation iteration per lineage, in
    index order, then a score computed from every lineage's forecast at horizon ``min(w, N − j)``."""

    def __init__(self, window: int = 3) -> None:
        super().__init__()
        self.window = _check_window(window)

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
            choice = _first_argmin(scores)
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
    """The paper's method, "auto-calibrated UCB" (SPEC §3).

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
            raise ValueError(f"c (the exploration constant) must be finite and >= 0, got {c!r}.")
        self.c = float(c)

    def scores(self, state: SelectionState, forecasts: list[Forecast]) -> list[float]:
        ucb = []
        for f in forecasts:
            if math.isinf(f.scale):
                ucb.append(math.inf if self.c > 0 else f.mean)
            else:
                ucb.append(f.mean + self.c * f.scale)
        return [-u for u in ucb]  # lowest score = highest bound


def pooled_noise(values: list[list[float]], min_differences: int = 5) -> float:
    """Robust iteration-to-iteration noise scale pooled over lineages.

    1.4826 / √2 × the median absolute deviation of every lineage's successive differences
    ``v_{t+1} − v_t`` (the standard deviation for Gaussian noise; a minority of very noisy or
    jumping lineages does not move it). ``inf`` (nothing is significant yet) with fewer than
    ``min_differences`` differences: the median absolute deviation of one or two numbers is
    often ~0 and would make any wiggle look like an improvement.
    """
    diffs = [v[k + 1] - v[k] for v in values for k in range(len(v) - 1)]
    if len(diffs) < min_differences:
        return math.inf
    center = statistics.median(diffs)
    return 1.4826 * statistics.median(abs(d - center) for d in diffs) / math.sqrt(2.0)


def improvement_evidence(values: list[float], noise: float) -> float:
    """How clearly a lineage has improved on its own start, in units of the noise.

    ``z = (max_t v_t − v_1) / noise`` over its fine-tuned estimates ``v_1, v_2, …`` (0 with
    fewer than two estimates or no gain). ``noise`` is floored at ``1e-6 ×`` the range of the
    values, so a noiseless rise gives a huge ``z``, never a division error.
    """
    if len(values) < 2:
        return 0.0
    gain = max(values) - values[0]
    if gain <= 0.0:
        return 0.0
    return gain / max(noise, 1e-6 * (max(values) - min(values)))


class ActiveCommitRule(ActiveRule):
    """active_commit: ``active``, except that it stops touring while no lineage shows any improvement.

    The paper's admitted weakness (SPEC §3): when every lineage is still in a long warm-up,
    ``active``'s criterion ``(v* − ṽ)/s̃`` prefers whichever lineages are noisiest or creep up
    by tiny amounts, so it spreads the budget over many candidates and none of them gets deep
    enough to leave its warm-up. On curves, the warm-up regime is visible as *no lineage being
    above its own start by more than the noise*: :func:`improvement_evidence` ``z_i < evidence``
    for every lineage, with the noise pooled over lineages (:func:`pooled_noise`; a per-lineage
    estimate from a handful of points is too unreliable, and until 5 differences exist nothing
    counts as an improvement). In that regime the end of a warm-up cannot be predicted from the
    values (flat is flat), so what helps is depth: this rule then gives a share ``share`` of the
    iterations to a fixed *shortlist* of ``shortlist`` lineages — the ones ``active``'s own
    criterion ranks best at the first choice without improvement (ties: lowest index), kept in
    ``state.memo["commit_shortlist"]`` — fine-tuned in alternation (fewest iterations first):
    the "consistent risk-taking" the paper suggests. The other iterations go to ``active``'s
    own choice, which keeps the exploration needed to tell candidates apart. As soon
    as any lineage shows improvement beyond its noise (``z_i ≥ evidence``; typically a
    shortlisted lineage leaving its warm-up), every choice is ``active``'s again. The
    initialisation (one iteration per candidate, index order) is ``active``'s.

    Defaults: ``shortlist=2, share=1.0`` (full commitment while nothing improves). See
    :class:`ActiveHedgeRule` for the half-share variant.

    Measured on the benchmark's test split (``benchmarks/results/selection_synthetic.md``, 1,350
    shifted synthetic problems, fixed before tuning; paired against ``active``): +0.2 overall
    (95 % CI [−0.3, +0.6]), +2.8 in the warm-up mix, but −1.2 [−2.2, −0.1] in the ``paper`` mix,
    where committing before the improvers show themselves costs more than touring. (Its shortlist
    was tuned on what is now the development split.)

    :param window: window ``w`` of the local-linear forecast (≥ 3)
    :param evidence: threshold on ``z`` above which a lineage counts as improving (> 0)
    :param shortlist: number of lineages that get the committed iterations (≥ 1)
    :param share: fraction of the iterations without improvement that go to the shortlist, in (0, 1]
    """

    name = "active_commit"

    def __init__(
        self, window: int = 3, evidence: float = 5.0, shortlist: int = 2, share: float = 1.0
    ) -> None:
        super().__init__(window)
        if not math.isfinite(float(evidence)) or evidence <= 0:
            raise ValueError(f"evidence must be a finite number > 0, got {evidence!r}.")
        if isinstance(shortlist, bool) or int(shortlist) != shortlist or shortlist < 1:
            raise ValueError(f"shortlist must be an integer >= 1, got {shortlist!r}.")
        if not 0.0 < float(share) <= 1.0:
            raise ValueError(f"share must be in (0, 1], got {share!r}.")
        self.evidence = float(evidence)
        self.shortlist = int(shortlist)
        self.share = float(share)

    def select(self, state: SelectionState) -> int | None:
        choice = super().select(state)
        if choice is None or self.last_info["chosen_by"] != "score":
            return choice
        noise = pooled_noise(state.values)
        evidence = [improvement_evidence(v, noise) for v in state.values]
        self.last_info["evidence"] = evidence
        if max(evidence) >= self.evidence:
            return choice
        memo = state.memo
        if "commit_shortlist" not in memo:
            scores = self.last_info["score"]
            order = sorted(range(state.n_lineages), key=lambda i: (scores[i], i))
            memo["commit_shortlist"] = order[: self.shortlist]
        memo["commit_stalled"] = memo.get("commit_stalled", 0) + 1  # choices made while nothing improves
        given = memo.get("commit_given", 0)
        if given >= self.share * memo["commit_stalled"]:
            return choice  # active's turn
        memo["commit_given"] = given + 1
        shortlist = memo["commit_shortlist"]
        self.last_info["chosen_by"] = "commit"
        return min(shortlist, key=lambda i: (len(state.values[i]), shortlist.index(i)))


class ActiveHedgeRule(ActiveCommitRule):
    """active_hedge: :class:`ActiveCommitRule` with ``shortlist=1, share=0.5``.

    While no lineage shows improvement, every other iteration deepens one lineage (``active``'s
    favourite when the stall began: insurance against a long warm-up); the others are
    ``active``'s choice. Measured on the benchmark's test split: +1.0 overall over ``active``
    (95 % CI [+0.6, +1.4]), +2.8 in the warm-up mix, no mix behind ``active``
    (``benchmarks/results/selection_synthetic.md``). Cheaper than full commitment when some
    lineage is about to improve, less deep when none is.
    """

    name = "active_hedge"

    def __init__(
        self, window: int = 3, evidence: float = 5.0, shortlist: int = 1, share: float = 0.5
    ) -> None:
        super().__init__(window, evidence, shortlist, share)


class ActiveHalvingRule(ActiveRule):
    """active_halving: ``active``'s choice, among the survivors of a successive-halving schedule.

    The paper's admitted weakness (SPEC §3) is that ``active`` tours every candidate while none
    improves, so none gets deep enough to leave a long warm-up. Successive halving guarantees
    depth but ranks on single noisy estimates and ignores the forecasts. This rule keeps
    ``active``'s criterion ``argmin_i (v* − ṽⁱ)/s̃ⁱ`` and its initialisation (one iteration per
    candidate, index order), but only over a shrinking set of survivors: the ``N − K``
    iterations after the initialisation are cut into ``R + 1`` equal segments, ``R`` the number
    of halving rounds from ``K`` down to one lineage with factor ``eta``
    (``K → ⌈K/eta⌉ → … → 1``); at the start of segment ``r ≥ 1`` only the best ``⌈n/eta⌉`` of
    the ``n`` survivors by their *best estimate so far* survive (ties: lowest index), and the
    last segment goes to the one lineage left. The survivors live in
    ``state.memo["halving_survivors"]``.

    Chosen on the benchmark's development split only (among a handful of variants listed in
    ``benchmarks/results/selection_synthetic.md``); judged on its test split (1,350 shifted
    problems, fixed before tuning), paired: +1.9 over ``active`` (95 % CI [+1.5, +2.4]), +4.0 over
    ``ucb``, +2.7 over ``halving``, ahead of each in every mix.

    :param window: window ``w`` of the local-linear forecast (≥ 3)
    :param eta: halving factor (an integer ≥ 2)
    """

    name = "active_halving"

    def __init__(self, window: int = 3, eta: int = 3) -> None:
        super().__init__(window)
        if isinstance(eta, bool) or int(eta) != eta or eta < 2:
            raise ValueError(f"eta (the halving factor) must be an integer >= 2, got {eta!r}.")
        self.eta = int(eta)

    def select(self, state: SelectionState) -> int | None:
        choice = super().select(state)
        if choice is None or self.last_info["chosen_by"] != "score":
            return choice
        k, n = state.n_lineages, state.n_iterations
        sizes = [k]
        while sizes[-1] > 1:
            sizes.append(-(-sizes[-1] // self.eta))
        n_rounds = len(sizes) - 1
        memo = state.memo
        alive = [int(i) for i in memo.get("halving_survivors", range(k))]
        cut = int(memo.get("halving_cuts", 0))
        while cut < n_rounds and state.iterations_spent >= k + (n - k) * (cut + 1) / (n_rounds + 1):
            best = [max(state.values[i]) for i in alive]
            alive = sorted(alive[j] for j in _ranking(best)[: sizes[cut + 1]])
            cut += 1
        memo["halving_survivors"], memo["halving_cuts"] = alive, cut
        scores = self.last_info["score"]
        self.last_info["survivors"] = alive
        if len(alive) < k:
            self.last_info["chosen_by"] = "score among survivors"
        return alive[_first_argmin([scores[i] for i in alive])]


class FineTuneAllRule(SelectionRule):
    """fta (fine-tune all): the budget split equally, round-robin in index order, over every
    lineage; return the best estimate overall."""

    name = "fta"

    def select(self, state: SelectionState) -> int | None:
        if state.iterations_spent >= state.n_iterations:
            return None
        counts = [len(v) for v in state.values]
        self.last_info = {"chosen_by": "round-robin"}
        return _first_argmin([float(c) for c in counts])


class SuccessiveHalvingRule(SelectionRule):
    """halving: successive (sequential) halving over learning curves (Karnin et al. 2013;
    Jamieson & Talwalkar 2016; the core of Hyperband and ASHA), a fixed-budget best-arm
    identification rule.

    Round ``r = 0, 1, …`` fine-tunes every surviving lineage ``first_round · eta^r`` more
    iterations (round-robin within the round: the survivor with the fewest iterations first,
    ties to the lowest index); then only the best ``⌈survivors / eta⌉`` by their *latest*
    estimate survive (ties: lowest index). Round 0 holds all ``K`` lineages, so every round
    costs about ``K · first_round`` iterations, and after ``⌈log_eta K⌉`` rounds one lineage is
    left: it gets the rest of the budget. If the budget ends inside a round, the round is cut
    short. Returns the best estimate seen, like every rule.

    Example: ``K = 8, N = 24, eta = 2`` gives ``first_round = 1`` and three rounds of 8
    iterations (8 lineages × 1, the best 4 × 2, the best 2 × 4): by rank, the lineages get
    7, 7, 3, 3, 1, 1, 1, 1 iterations.

    The survivors are a function of the value lists alone (the ranking after round ``r`` reads
    each survivor's estimate number ``first_round · (1 + eta + … + eta^r)``), so the rule needs no
    memory between calls.

    :param eta: the reduction factor (an integer ≥ 2): a ``1/eta`` share survives each round
    :param first_round: iterations per lineage in round 0; ``None`` (default): as many as make the
        halving rounds fill the budget, ``max(1, N // Σ_r n_r · eta^r)`` with ``n_r`` the survivors
        of round ``r`` (Karnin et al.'s equal budget per round)
    """

    name = "halving"

    def __init__(self, eta: int = 2, first_round: int | None = None) -> None:
        super().__init__()
        if isinstance(eta, bool) or int(eta) != eta or eta < 2:
            raise ValueError(f"eta (the halving factor) must be an integer >= 2, got {eta!r}.")
        if first_round is not None and (
            isinstance(first_round, bool) or int(first_round) != first_round or first_round < 1
        ):
            raise ValueError(f"first_round must be None or an integer >= 1, got {first_round!r}.")
        self.eta = int(eta)
        self.first_round = None if first_round is None else int(first_round)

    def round_sizes(self, n_lineages: int) -> list[int]:
        """Survivors of each halving round, ``[K, ⌈K/eta⌉, …]`` down to (excluding) the last one."""
        sizes = [int(n_lineages)]
        while sizes[-1] > 1:
            sizes.append(-(-sizes[-1] // self.eta))
        return sizes[:-1]

    def first_round_size(self, n_lineages: int, n_iterations: int) -> int:
        """Iterations per lineage in round 0 (``first_round``, or the budget-filling default)."""
        if self.first_round is not None:
            return self.first_round
        cost = sum(n * self.eta**r for r, n in enumerate(self.round_sizes(n_lineages)))
        return max(1, int(n_iterations) // max(cost, 1))

    def survivors(self, state: SelectionState) -> tuple[list[int], int]:
        """``(survivors, round)`` at the current state (``round = len(round_sizes)``: one lineage left)."""
        r0 = self.first_round_size(state.n_lineages, state.n_iterations)
        alive = list(range(state.n_lineages))
        target = 0
        for r, _ in enumerate(self.round_sizes(state.n_lineages)):
            target += r0 * self.eta**r
            if any(len(state.values[i]) < target for i in alive):
                return alive, r
            latest = [state.values[i][target - 1] for i in alive]
            keep = -(-len(alive) // self.eta)
            alive = sorted(alive[k] for k in _ranking(latest)[:keep])
        return alive, len(self.round_sizes(state.n_lineages))

    def select(self, state: SelectionState) -> int | None:
        if self._budget_spent(state):
            return None
        alive, r = self.survivors(state)
        self.last_info = {"survivors": alive, "round": r}
        if len(alive) == 1:
            self.last_info["chosen_by"] = "survivor"
            return alive[0]
        self.last_info["chosen_by"] = f"round {r}"
        return alive[_first_argmin([float(len(state.values[i])) for i in alive])]


class D3RBRule(SelectionRule):
    """d3rb: data-driven regret balancing, D³RB (Pacchiano, Dann & Gentile 2023, Alg. 1; applied
    to RL training by Afshar & Pacchiano 2025), with the lineages as base learners.

    Each lineage ``i`` has ``n_i`` iterations, a sum ``u_i`` of its estimates ("rewards") and a
    regret coefficient ``d̂_i`` (start ``d_min``). Each choice fine-tunes the lineage of smallest
    balancing potential ``φ_i = d̂_i · √n_i`` (ties: lowest index; so the first K choices are one
    per lineage in index order). After lineage ``i`` is evaluated, the misspecification test

        ``u_i/n_i + d̂_i/√n_i + c·w(n_i) < max_j (u_j/n_j − c·w(n_j))``,
        ``w(n) = √(ln(K · max(ln n, 1) / δ) / n)``

    doubles ``d̂_i`` when it holds: lineage ``i``'s average, even credited with the regret its
    coefficient allows, is below a lower confidence bound of the best average. (``max(ln n, 1)``
    replaces the paper's ``ln n`` so that ``w(1)`` is defined.) The paper's rewards lie in
    ``[0, 1]``; here the estimates are read in units of the largest ``|v − v_R|`` seen so far
    (``v_R``, the random policy's value, maps to 0 and the best estimate to at most 1). The
    coefficients live in ``state.memo["d3rb_coefficients"]``. D³RB balances *cumulative*
    regret; like every rule it returns the best estimate seen.

    :param c: confidence-width constant (> 0; the paper's ``c``)
    :param delta: failure probability ``δ`` in (0, 1)
    :param d_min: initial (minimum) regret coefficient (> 0; the paper uses 1)
    """

    name = "d3rb"

    def __init__(self, c: float = 1.0, delta: float = 0.05, d_min: float = 1.0) -> None:
        super().__init__()
        if not math.isfinite(float(c)) or c <= 0:
            raise ValueError(f"c (the confidence-width constant) must be finite and > 0, got {c!r}.")
        if not 0.0 < float(delta) < 1.0:
            raise ValueError(f"delta (the failure probability) must be in (0, 1), got {delta!r}.")
        if not math.isfinite(float(d_min)) or d_min <= 0:
            raise ValueError(f"d_min (the initial regret coefficient) must be finite and > 0, got {d_min!r}.")
        self.c = float(c)
        self.delta = float(delta)
        self.d_min = float(d_min)

    def width(self, n: int, n_lineages: int) -> float:
        """``c · w(n)``, the confidence width of an average of ``n`` normalized estimates."""
        return self.c * math.sqrt(math.log(n_lineages * max(math.log(n), 1.0) / self.delta) / n)

    def _update(self, state: SelectionState) -> list[float]:
        """Run the misspecification test for every record not yet tested; the coefficients."""
        memo = state.memo
        coefficients = memo.setdefault("d3rb_coefficients", [self.d_min] * state.n_lineages)
        tested = int(memo.get("d3rb_tested", 0))
        fine_tuned = [h for h in state.history if h[1] != 0]
        if tested < len(fine_tuned):
            spread = max(abs(v - state.pseudo_value) for v in (h[2] for h in fine_tuned))
            spread = spread if spread > 0.0 else 1.0
            counts = [0] * state.n_lineages
            sums = [0.0] * state.n_lineages
            for k, (lineage, _, value) in enumerate(fine_tuned):
                lineage = int(lineage)
                counts[lineage] += 1
                sums[lineage] += (value - state.pseudo_value) / spread
                if k < tested:
                    continue
                n_i = counts[lineage]
                upper = sums[lineage] / n_i + coefficients[lineage] / math.sqrt(n_i)
                upper += self.width(n_i, state.n_lineages)
                lower = max(
                    sums[j] / counts[j] - self.width(counts[j], state.n_lineages)
                    for j in range(state.n_lineages)
                    if counts[j] > 0
                )
                if upper < lower:
                    coefficients[lineage] *= 2.0
            memo["d3rb_tested"] = len(fine_tuned)
        return coefficients

    def select(self, state: SelectionState) -> int | None:
        if self._budget_spent(state):
            return None
        coefficients = self._update(state)
        potentials = [d * math.sqrt(len(v)) for d, v in zip(coefficients, state.values, strict=True)]
        self.last_info = {"chosen_by": "balancing", "coefficients": list(coefficients), "potentials": potentials}
        return _first_argmin(potentials)


class FineTuneSingleRule(SelectionRule):
    """fts (fine-tune single): one lineage drawn uniformly at random (from the state's RNG,
    kept in ``state.memo["fts_lineage"]``) gets the whole budget; return the best of its lineage."""

    name = "fts"

    def min_iterations(self, n_lineages: int) -> int:
        return 1

    def _lineage(self, state: SelectionState) -> int:
        if "fts_lineage" not in state.memo:
            state.memo["fts_lineage"] = int(state.rng.integers(state.n_lineages))
        return int(state.memo["fts_lineage"])

    def select(self, state: SelectionState) -> int | None:
        if state.iterations_spent >= state.n_iterations:
            return None
        self.last_info = {"chosen_by": "single"}
        return self._lineage(state)

    def returned(self, state: SelectionState) -> tuple[int, int]:
        lineage = self._lineage(state)
        values = state.values[lineage]
        if not values:
            return super().returned(state)
        return lineage, _first_argmax(values) + 1


class BestRule(SelectionRule):
    """best: evaluate every pretrained policy once, in index order (each evaluation charged to
    the budget), no fine-tuning; return the pretrained policy with the highest estimate."""

    name = "best"
    fine_tunes = False

    def select(self, state: SelectionState) -> int | None:
        for i, v in enumerate(state.pretrained_values):
            if v is None:
                self.last_info = {"chosen_by": "evaluate-pretrained"}
                return i
        self.last_info = {"chosen_by": "done"}
        return None

    def min_transitions(self, n_lineages: int, train_steps: int, eval_steps: int) -> int:
        return n_lineages * eval_steps


class RandomRule(SelectionRule):
    """random: a pretrained policy drawn uniformly at random (from the state's RNG, kept in
    ``state.memo["random_lineage"]``), no fine-tuning, no evaluation, no budget spent."""

    name = "random"
    fine_tunes = False

    def _lineage(self, state: SelectionState) -> int:
        if "random_lineage" not in state.memo:
            state.memo["random_lineage"] = int(state.rng.integers(state.n_lineages))
        return int(state.memo["random_lineage"])

    def select(self, state: SelectionState) -> int | None:
        self._lineage(state)
        self.last_info = {"chosen_by": "random"}
        return None

    def returned(self, state: SelectionState) -> tuple[int, int]:
        return self._lineage(state), 0


#: Every rule by name, as configs spell it (``rule: active``).
RULES: dict[str, type[SelectionRule]] = {
    cls.name: cls
    for cls in (
        ActiveRule,
        UCBRule,
        ActiveCommitRule,
        ActiveHedgeRule,
        ActiveHalvingRule,
        SuccessiveHalvingRule,
        D3RBRule,
        FineTuneAllRule,
        FineTuneSingleRule,
        BestRule,
        RandomRule,
    )
}


def _init_params(cls: type) -> list[str]:
    sig = inspect.signature(cls.__init__)
    return [p for p in sig.parameters if p != "self"]


def iterations_in_budget(budget: int, train_steps: int, eval_steps: int) -> int:
    """``N = budget // (train_steps + eval_steps)``: the fine-tuning iterations ``budget`` transitions pay for.

    The one place this arithmetic lives: the live run, replay, configs and resumes all ask it.
    ``eval_steps`` is an evaluation's cost bound (``eval_episodes ×`` the time limit when evaluating by episodes).
    """
    return int(budget) // (int(train_steps) + int(eval_steps))


def check_budget(
    rule: SelectionRule,
    n_lineages: int,
    budget: int,
    train_steps: int,
    eval_steps: int,
    evaluate_pretrained: bool = False,
) -> int:
    """Check, before any budget is spent, that ``budget`` is enough for ``rule`` on ``n_lineages``.

    :param rule: the selection rule
    :param n_lineages: number K of candidates
    :param budget: online budget in environment transitions
    :param train_steps: fine-tuning transitions per iteration
    :param eval_steps: evaluation transitions per iteration (and per pretrained evaluation of ``best``)
    :param evaluate_pretrained: every pretrained policy π⁰ⁱ is evaluated first, charged (``K · eval_steps``
        off the top; their estimates count for ``v*`` and may be returned, the forecasts still start from
        ``v_R``, SPEC §2); only for rules that fine-tune (``best``/``random`` do not)
    :return: ``N = (budget − [K · eval_steps]) // (train_steps + eval_steps)``, the fine-tuning iterations the
        budget pays for
    :raises BudgetError: (a ``ValueError``) the budget cannot pay for what the rule needs at least
        (``rule.min_transitions``: one iteration per candidate for ``active``/``ucb``/``fta``/...,
        one iteration for ``fts``, K evaluations for ``best``), a count is not an integer (``None``, ``nan`` and
        ``inf`` included), or the rule's ``window`` is longer than ``max(3, N)`` (never filled)
    """
    for label, x, low in (
        ("budget", budget, 0),
        ("train_steps", train_steps, 1),
        ("eval_steps", eval_steps, 1),
    ):
        if not is_whole_number(x) or x < low:
            raise BudgetError(f"{label} must be an integer >= {low}, got {x!r}.")
    if evaluate_pretrained:
        if not rule.fine_tunes:
            raise BudgetError(
                f"evaluate_pretrained: rule {rule.name!r} does not fine-tune: it returns a pretrained "
                "policy itself (best evaluates each once, random none). Fix: drop evaluate_pretrained, or use a rule "
                "that fine-tunes."
            )
        upfront = int(n_lineages) * int(eval_steps)
        if upfront > budget:
            raise BudgetError(
                f"evaluate_pretrained: evaluating the {n_lineages} pretrained policies costs {upfront} transitions, "
                f"more than the budget of {budget}; raise the budget or drop evaluate_pretrained."
            )
        budget = int(budget) - upfront
    n_iterations = iterations_in_budget(budget, train_steps, eval_steps)
    needed = rule.min_transitions(n_lineages, int(train_steps), int(eval_steps))
    if needed > budget:
        if rule.fine_tunes:
            why = (
                f"{rule.min_iterations(n_lineages)} iteration(s) of {train_steps} + {eval_steps} transitions"
            )
        else:
            why = f"{n_lineages} evaluations of {eval_steps} transitions"
        after = f" after the {n_lineages} pretrained evaluations" if evaluate_pretrained else ""
        raise BudgetError(
            f"a budget of {budget} transitions{after} is too small for rule {rule.name!r} with {n_lineages} "
            f"candidates: it needs at least {needed} ({why}); raise the budget or use fewer candidates."
        )
    window = getattr(rule, "window", None)
    if window is not None and window > max(3, n_iterations):
        raise BudgetError(
            f"rule {rule.name!r} has window={window:.6g}, more than the {n_iterations} iteration(s) the budget pays "
            f"for: a lineage's curve never holds more than {n_iterations} values, so such a window is never filled. "
            f"Fix: a window between 3 and {max(3, n_iterations)}, or a larger budget."
        )
    return n_iterations


def rule_parameters(name: str) -> list[str]:
    """The parameter names rule ``name`` accepts (what ``make_rule(name, **params)`` checks ``params`` against).

    :raises ValueError: unknown rule name (lists the valid ones)
    """
    key = str(name).lower()
    if key not in RULES:
        raise ValueError(f"unknown selection rule {name!r}; valid rules: {', '.join(sorted(RULES))}.")
    return _init_params(RULES[key])


def make_rule(name: str | SelectionRule, **params: Any) -> SelectionRule:
    """Build a rule by name, e.g. ``make_rule("active", window=5)``.

    :param name: a key of :data:`RULES` (case-insensitive), or a rule instance (returned as is,
        ``params`` must then be empty)
    :param params: the rule's parameters
    :raises ValueError: unknown name (lists the valid ones) or unknown parameter (lists the rule's)
    """
    if isinstance(name, SelectionRule):
        if params:
            raise ValueError(
                f"make_rule got a rule instance {name!r} and parameters {sorted(params)}; pass one."
            )
        return name
    key = str(name).lower()
    valid = rule_parameters(name)
    cls = RULES[key]
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise ValueError(
            f"selection rule {key!r} has no parameter(s) {', '.join(unknown)}; "
            f"valid parameters: {', '.join(valid) if valid else 'none'}."
        )
    return cls(**params)
