"""This project's variants of ``active`` against its admitted weakness, the long warm-up:
``active_commit``, ``active_hedge``, ``active_auto`` and ``active_halving``."""

from __future__ import annotations

import math
import statistics

from sb3_active.errors import SelectionError
from sb3_active.selection.rules.base import first_argmin, rank_descending
from sb3_active.selection.rules.paper import ActiveRule
from sb3_active.selection.state import SelectionState

__all__ = [
    "ActiveAutoRule",
    "ActiveCommitRule",
    "ActiveHalvingRule",
    "ActiveHedgeRule",
    "improvement_evidence",
    "pooled_noise",
]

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

    The paper's admitted weakness (its "Main results"): when every lineage is still in a long warm-up,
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
            raise SelectionError(f"evidence must be a finite number > 0, got {evidence!r}.")
        if isinstance(shortlist, bool) or int(shortlist) != shortlist or shortlist < 1:
            raise SelectionError(f"shortlist must be an integer >= 1, got {shortlist!r}.")
        if not 0.0 < float(share) <= 1.0:
            raise SelectionError(f"share must be in (0, 1], got {share!r}.")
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


class ActiveAutoRule(ActiveCommitRule):
    """active_auto: ``active`` when the budget gives every candidate ``ratio`` iterations or more, else ``active_commit``.

    On the development banks (the four mini-suite banks of seed 0 and the synthetic development split),
    ``active`` led where the budget paid for about 6 or more iterations per candidate (8 of 16
    candidates at N = 50: N/K = 6.25), and fell far behind where it paid for fewer (all 16: N/K = 3.1;
    8 candidates at 75 % of the budget: N/K = 4.6), because its K initialisation iterations and
    linear forecasts over one to three points leave too little to find late improvers, while
    ``active_commit`` deepens a shortlist whenever nothing improves. This rule makes that choice from
    the problem itself, once per run: ``N / K`` with N the iterations the budget pays for (its
    ``state.n_iterations``) and K the candidates. Both branches share the initialisation (one
    iteration per candidate, index order) and every tie rule, so a run of either is exactly that
    rule's run. The threshold ``ratio = 6`` was fixed on the development data only, before the test
    banks of ``benchmarks/results/rule_decision.md`` were recorded.

    :param window: window ``w`` of the local-linear forecast (≥ 3)
    :param ratio: iterations per candidate (``N / K``) from which the rule is plain ``active`` (> 0)
    :param evidence: :class:`ActiveCommitRule`'s improvement threshold (> 0)
    :param shortlist: :class:`ActiveCommitRule`'s shortlist size (≥ 1)
    :param share: :class:`ActiveCommitRule`'s committed share, in (0, 1]
    """

    name = "active_auto"

    def __init__(
        self,
        window: int = 3,
        ratio: float = 6.0,
        evidence: float = 5.0,
        shortlist: int = 2,
        share: float = 1.0,
    ) -> None:
        super().__init__(window, evidence, shortlist, share)
        if isinstance(ratio, bool) or not math.isfinite(float(ratio)) or ratio <= 0:
            raise SelectionError(f"ratio (iterations per candidate) must be a finite number > 0, got {ratio!r}.")
        self.ratio = float(ratio)

    def commits(self, n_lineages: int, n_iterations: int) -> bool:
        """Whether a problem of ``n_lineages`` candidates and ``n_iterations`` iterations runs ``active_commit``."""
        return n_iterations < self.ratio * n_lineages

    def select(self, state: SelectionState) -> int | None:
        if self.commits(state.n_lineages, state.n_iterations):
            choice = super().select(state)
            self.last_info["branch"] = "active_commit"
        else:
            choice = ActiveRule.select(self, state)
            self.last_info["branch"] = "active"
        return choice


class ActiveHalvingRule(ActiveRule):
    """active_halving: ``active``'s choice, among the survivors of a successive-halving schedule.

    The paper's admitted weakness (its "Main results") is that ``active`` tours every candidate while none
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
            raise SelectionError(f"eta (the halving factor) must be an integer >= 2, got {eta!r}.")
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
            alive = sorted(alive[j] for j in rank_descending(best)[: sizes[cut + 1]])
            cut += 1
        memo["halving_survivors"], memo["halving_cuts"] = alive, cut
        scores = self.last_info["score"]
        self.last_info["survivors"] = alive
        if len(alive) < k:
            self.last_info["chosen_by"] = "score among survivors"
        return alive[first_argmin([scores[i] for i in alive])]
