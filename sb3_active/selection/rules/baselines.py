"""Baselines: the paper's (``fta``, ``fts``, ``best``, ``random``) and the practitioners' fixed-budget
rules over learning curves (successive ``halving``, ``d3rb`` regret balancing)."""

from __future__ import annotations

import math

from sb3_active.errors import SelectionError
from sb3_active.selection.rules.base import SelectionRule, first_argmax, first_argmin, rank_descending
from sb3_active.selection.state import SelectionState

__all__ = [
    "BestRule",
    "D3RBRule",
    "FineTuneAllRule",
    "FineTuneSingleRule",
    "RandomRule",
    "SuccessiveHalvingRule",
]

class FineTuneAllRule(SelectionRule):
    """fta (fine-tune all): the budget split equally, round-robin in index order, over every
    lineage; return the best estimate overall."""

    name = "fta"

    def select(self, state: SelectionState) -> int | None:
        if state.iterations_spent >= state.n_iterations:
            return None
        counts = [len(v) for v in state.values]
        self.last_info = {"chosen_by": "round-robin"}
        return first_argmin([float(c) for c in counts])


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
            raise SelectionError(f"eta (the halving factor) must be an integer >= 2, got {eta!r}.")
        if first_round is not None and (
            isinstance(first_round, bool) or int(first_round) != first_round or first_round < 1
        ):
            raise SelectionError(f"first_round must be None or an integer >= 1, got {first_round!r}.")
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
            alive = sorted(alive[k] for k in rank_descending(latest)[:keep])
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
        return alive[first_argmin([float(len(state.values[i])) for i in alive])]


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
            raise SelectionError(f"c (the confidence-width constant) must be finite and > 0, got {c!r}.")
        if not 0.0 < float(delta) < 1.0:
            raise SelectionError(f"delta (the failure probability) must be in (0, 1), got {delta!r}.")
        if not math.isfinite(float(d_min)) or d_min <= 0:
            raise SelectionError(f"d_min (the initial regret coefficient) must be finite and > 0, got {d_min!r}.")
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
        return first_argmin(potentials)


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
        return lineage, first_argmax(values) + 1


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
