"""The state a selection rule sees: per-lineage value lists, the best estimate so far, the iterations
spent and planned, an RNG and the rules' own memo; JSON round trip for resume. Pure numpy."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sb3_active.errors import SelectionError
from sb3_active.storage import to_jsonable

__all__ = ["SelectionState"]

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
    * ``iterations_spent``: fine-tuning iterations so far (``j`` of the forecast horizon)
    * ``history``: every record in order, as ``[lineage, iteration, value]``
    * ``rng``: ``np.random.Generator`` (its state is serialised)
    * ``memo``: JSON-able memory a rule needs between calls (e.g. fts's lineage)
    """

    def __init__(self, n_lineages: int, n_iterations: int, pseudo_value: float, seed: int = 0) -> None:
        if int(n_lineages) != n_lineages or n_lineages < 1:
            raise SelectionError(f"n_lineages must be an integer >= 1, got {n_lineages!r}.")
        if int(n_iterations) != n_iterations or n_iterations < 0:
            raise SelectionError(f"n_iterations must be an integer >= 0, got {n_iterations!r}.")
        if not math.isfinite(float(pseudo_value)):
            raise SelectionError(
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
        """The forecast list ``V`` (docs/selection.md) for ``lineage``: ``[v_R, v_R]`` then its fine-tuned estimates."""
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
            raise SelectionError(f"lineage must be an index in [0, {self.n_lineages}), got {lineage!r}.")
        lineage = int(lineage)
        value = float(value)
        if not math.isfinite(value):
            raise SelectionError(
                f"the value estimate of lineage {lineage} is {value}; evaluations must return finite values "
                "(check the environment's rewards and the evaluation episode count)."
            )
        if fine_tuned:
            if self.iterations_spent >= self.n_iterations:
                raise SelectionError(
                    f"all {self.n_iterations} fine-tuning iterations are spent; record() was called once too often."
                )
            self.values[lineage].append(value)
            self.iterations_spent += 1
            iteration = len(self.values[lineage])
        else:
            if self.pretrained_values[lineage] is not None:
                raise SelectionError(f"the pretrained policy of lineage {lineage} was already evaluated.")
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
            raise SelectionError(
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
