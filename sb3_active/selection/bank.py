"""Curve banks and exact replay (docs/selection.md, "Scores").

A *curve bank* holds, for K candidate lineages, the value estimates of their
policies after ``j = 0 .. N`` fine-tuning iterations (``j = 0``: the pretrained
policy), each lineage fine-tuned alone for the whole budget. Lineages never
share data or weights, so a lineage's trajectory does not depend on the order in
which a rule visits it, and every selection rule can be *replayed* on the bank
exactly and for free: :func:`replay` runs the same loop as the live run
(``sb3_active.selection.rules``), reading each new estimate from the bank instead of
fine-tuning a model.

Scoring (docs/selection.md, "Scores"): the oracle is the highest *true* value over every lineage
and every iteration the budget reaches, ``v_oracle = max_{i, j ≤ N} v(π_jⁱ)``
(the estimates stand in for the true values when the bank has none, e.g. with a
fixed reset seed where a deterministic policy has one exact return). A procedure
that returns π̂ has regret ``v_oracle − v(π̂)`` and normalized score
``100 · (v(π̂) − v_R) / (v_oracle − v_R)``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_active.errors import RunDirError, SelectionError
from sb3_active.selection.budget import check_budget
from sb3_active.selection.rules import RuleSpec, SelectionRule, make_rule
from sb3_active.selection.state import SelectionState
from sb3_active.storage import read_json_file

__all__ = ["CURVE_BANK_FORMAT", "CURVE_BANK_VERSION", "CurveBank", "Outcome", "replay"]

CURVE_BANK_FORMAT = "sb3-active/curve-bank"
CURVE_BANK_VERSION = 1


def _as_curves(name: str, array: Any) -> np.ndarray:
    try:
        curves = np.array(array, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SelectionError(f"CurveBank {name} must be a (K, N+1) array of numbers: {exc}") from exc
    if curves.ndim != 2 or curves.shape[0] < 1 or curves.shape[1] < 1:
        raise SelectionError(
            f"CurveBank {name} must have shape (K, N+1) with K >= 1 lineages and column j = 0 for the "
            f"pretrained policy, got shape {curves.shape}."
        )
    if not np.all(np.isfinite(curves)):
        bad = np.argwhere(~np.isfinite(curves))[0]
        raise SelectionError(
            f"CurveBank {name} has a non-finite entry at lineage {bad[0]}, iteration {bad[1]}; "
            "record the lineage again or drop it."
        )
    curves.setflags(write=False)
    return curves


@dataclass(eq=False)
class CurveBank:
    """Value estimates of K lineages after ``j = 0 .. N`` fine-tuning iterations.

    :param values: ``(K, N+1)`` value estimates (e.g. mean evaluation return over the
        ``eval_steps`` evaluation transitions); column ``j = 0`` is the pretrained policy
    :param true_values: optional ``(K, N+1)`` more accurate values of the same policies,
        used for scoring only (stochastic-start mode); ``None``: score on ``values``
    :param names: ``K`` lineage names (default ``"lineage_<i>"``)
    :param configs: ``K`` JSON-able candidate configurations ψⁱ (algorithm, hyperparameters, ...)
    :param train_steps: environment transitions of fine-tuning per iteration
    :param eval_steps: environment transitions of evaluation per iteration
    :param pseudo_value: ``v_R``, the value of a uniformly random policy (pseudo-estimates and
        the zero of the normalized score); required
    :param env_id: id of the environment the lineages were fine-tuned on
    :param dataset_id: id of the offline dataset the candidates were pretrained on
    :param seeds: ``K`` seeds the lineages were run with
    :param metadata: free-form JSON-able information (how the bank was made, versions, ...)
    """

    values: np.ndarray
    true_values: np.ndarray | None = None
    names: list[str] | None = None
    configs: list[dict[str, Any]] | None = None
    train_steps: int = 4000
    eval_steps: int = 1000
    pseudo_value: float | None = None
    env_id: str | None = None
    dataset_id: str | None = None
    seeds: list[int] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.values = _as_curves("values", self.values)
        k = self.values.shape[0]
        if self.true_values is not None:
            self.true_values = _as_curves("true_values", self.true_values)
            if self.true_values.shape != self.values.shape:
                raise SelectionError(
                    f"CurveBank true_values has shape {self.true_values.shape} but values has "
                    f"{self.values.shape}; both hold the same policies."
                )
        if self.pseudo_value is None or not math.isfinite(float(self.pseudo_value)):
            raise SelectionError(
                f"CurveBank needs a finite pseudo_value (v_R, the random policy's value), got "
                f"{self.pseudo_value!r}; measure it with sb3_active.data.random_policy_value(env)."
            )
        self.pseudo_value = float(self.pseudo_value)
        for name in ("train_steps", "eval_steps"):
            steps = getattr(self, name)
            if isinstance(steps, bool) or int(steps) != steps or steps < 1:
                raise SelectionError(f"CurveBank {name} must be a positive integer, got {steps!r}.")
            setattr(self, name, int(steps))
        self.names = (
            [f"lineage_{i}" for i in range(k)] if self.names is None else [str(n) for n in self.names]
        )
        self.configs = [{} for _ in range(k)] if self.configs is None else [dict(c) for c in self.configs]
        for label, items in (("names", self.names), ("configs", self.configs), ("seeds", self.seeds)):
            if items is not None and len(items) != k:
                raise SelectionError(
                    f"CurveBank has {k} lineages but {len(items)} {label}; give one per lineage."
                )
        if self.seeds is not None:
            self.seeds = [int(s) for s in self.seeds]
        self.metadata = dict(self.metadata)

    # ------------------------------------------------------------------ sizes

    @property
    def n_lineages(self) -> int:
        """Number K of lineages."""
        return int(self.values.shape[0])

    @property
    def n_iterations(self) -> int:
        """Number N of fine-tuning iterations recorded per lineage."""
        return int(self.values.shape[1] - 1)

    @property
    def iteration_steps(self) -> int:
        """Environment transitions of one iteration, ``train_steps + eval_steps``."""
        return self.train_steps + self.eval_steps

    @property
    def scoring_values(self) -> np.ndarray:
        """The values scores are computed on: ``true_values`` if present, else ``values``."""
        return self.values if self.true_values is None else self.true_values

    def oracle(self, n_iterations: int | None = None) -> float:
        """``v_oracle = max_{i, j ≤ n_iterations}`` of :attr:`scoring_values` (default ``n = N``)."""
        n = self.n_iterations if n_iterations is None else int(n_iterations)
        return float(np.max(self.scoring_values[:, : n + 1]))

    def normalized_score(self, value: float, n_iterations: int | None = None) -> float:
        """``100 · (value − v_R) / (v_oracle − v_R)``; ``nan`` if no policy beats ``v_R``
        (``v_oracle ≤ v_R``: the score is undefined, not 0 or 100)."""
        denominator = self.oracle(n_iterations) - self.pseudo_value
        if not denominator > 0:
            return math.nan
        return 100.0 * (value - self.pseudo_value) / denominator

    # ------------------------------------------------------------------ I/O

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (the content of the saved file)."""
        return {
            "format": CURVE_BANK_FORMAT,
            "version": CURVE_BANK_VERSION,
            "n_lineages": self.n_lineages,
            "n_iterations": self.n_iterations,
            "train_steps": self.train_steps,
            "eval_steps": self.eval_steps,
            "pseudo_value": self.pseudo_value,
            "env_id": self.env_id,
            "dataset_id": self.dataset_id,
            "names": list(self.names),
            "seeds": self.seeds,
            "configs": self.configs,
            "metadata": self.metadata,
            "values": self.values.tolist(),
            "true_values": None if self.true_values is None else self.true_values.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "curve bank") -> CurveBank:
        """Inverse of :meth:`to_dict`.

        :raises RunDirError: (a ``ValueError``) ``data`` is not a curve bank, of another version, or its content is
            missing or inconsistent; the message names ``source``
        """
        if not isinstance(data, dict) or data.get("format") != CURVE_BANK_FORMAT:
            raise RunDirError(
                f"{source} is not an sb3-active curve bank (no 'format': {CURVE_BANK_FORMAT!r}). "
                "Fix: give a bank.json written by CurveBank.save / `sb3-active bank`."
            )
        if data.get("version") != CURVE_BANK_VERSION:
            raise RunDirError(
                f"{source} has curve-bank version {data.get('version')!r}; this sb3-active reads version "
                f"{CURVE_BANK_VERSION}. Re-record the bank or use the matching sb3-active version."
            )
        try:
            bank = cls(
                values=data["values"],
                true_values=data["true_values"],
                names=data["names"],
                configs=data["configs"],
                train_steps=data["train_steps"],
                eval_steps=data["eval_steps"],
                pseudo_value=data["pseudo_value"],
                env_id=data["env_id"],
                dataset_id=data["dataset_id"],
                seeds=data["seeds"],
                metadata=data["metadata"],
            )
            consistent = (bank.n_lineages, bank.n_iterations) == (data["n_lineages"], data["n_iterations"])
        except KeyError as exc:
            raise RunDirError(f"{source} is a damaged curve bank: it has no {exc} entry. Fix: re-record it.") from None
        except (TypeError, ValueError) as exc:
            raise RunDirError(f"{source} is a damaged curve bank ({exc}). Fix: re-record it.") from None
        if not consistent:
            raise RunDirError(f"{source} is inconsistent: its header and its values disagree on K or N.")
        return bank

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the bank as human-readable JSON (one line per lineage curve), atomically.

        :param path: file to write (conventionally ``*.json``); parent folders are created
        :return: the path written
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = self.to_dict()
        curves = {"values": data.pop("values"), "true_values": data.pop("true_values")}
        lines = ["{"]
        for key, value in data.items():
            lines.append(f"  {json.dumps(key)}: {json.dumps(value, sort_keys=True)},")
        for i, (key, rows) in enumerate(curves.items()):
            last = i == len(curves) - 1
            if rows is None:
                lines.append(f"  {json.dumps(key)}: null" + ("" if last else ","))
                continue
            lines.append(f"  {json.dumps(key)}: [")
            lines.extend(
                f"    {json.dumps(row)}" + ("," if r < len(rows) - 1 else "") for r, row in enumerate(rows)
            )
            lines.append("  ]" + ("" if last else ","))
        lines.append("}")
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CurveBank:
        """Read a bank written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no curve bank at {path}; record one with record_curve_bank() first.")
        data = read_json_file(path, "a curve bank", "give a bank.json written by CurveBank.save / `sb3-active bank`.")
        return cls.from_dict(data, source=str(path))

    def __repr__(self) -> str:
        return (
            f"CurveBank(K={self.n_lineages}, N={self.n_iterations}, train_steps={self.train_steps}, "
            f"eval_steps={self.eval_steps}, pseudo_value={self.pseudo_value}, env_id={self.env_id!r}, "
            f"dataset_id={self.dataset_id!r}, true_values={'yes' if self.true_values is not None else 'no'})"
        )


@dataclass
class Outcome:
    """Result of one selection procedure on one bank.

    :param rule: the rule's name
    :param choices: the lineage of every selection, in order (for ``best``: the pretrained
        policies it evaluated; empty for ``random``)
    :param returned: ``(lineage, iteration)`` of the returned policy π̂
    :param value: its value used for scoring (true value if the bank has them, else its estimate)
    :param estimate: its value estimate
    :param oracle: ``v_oracle`` over the iterations the budget reaches
    :param regret: ``oracle − value``
    :param normalized_score: ``100 · (value − v_R) / (oracle − v_R)`` (``nan`` if ``oracle ≤ v_R``)
    :param transitions_spent: environment transitions charged to the budget, exactly as in a
        live run: ``train_steps + eval_steps`` per fine-tuning iteration, ``eval_steps`` per
        evaluation of a pretrained policy
    :param budget: the budget ``n_iterations · (train_steps + eval_steps)``
    :param n_iterations: number N of iterations the budget pays for
    :param state: the final :class:`SelectionState` (values seen, RNG, memo)
    """

    rule: str
    choices: list[int]
    returned: tuple[int, int]
    value: float
    estimate: float
    oracle: float
    regret: float
    normalized_score: float
    transitions_spent: int
    budget: int
    n_iterations: int
    state: SelectionState = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (without the state)."""
        return {
            "rule": self.rule,
            "choices": list(self.choices),
            "returned": list(self.returned),
            "value": self.value,
            "estimate": self.estimate,
            "oracle": self.oracle,
            "regret": self.regret,
            "normalized_score": self.normalized_score,
            "transitions_spent": self.transitions_spent,
            "budget": self.budget,
            "n_iterations": self.n_iterations,
        }


def replay(
    rule: SelectionRule | RuleSpec | str,
    bank: CurveBank,
    n_iterations: int | None = None,
    seed: int = 0,
    evaluate_pretrained: bool = False,
) -> Outcome:
    """Replay a selection rule on a curve bank, exactly as a live run would choose.

    :param rule: a rule, or a name of ``sb3_active.selection.rules.RULES`` (default parameters)
    :param bank: the curve bank
    :param n_iterations: budget in iterations, ``N ≤ bank.n_iterations`` (default: the bank's N);
        the horizon ``min(w, N − j)`` and the oracle use this N
    :param seed: seed of the rule's RNG (``fts``, ``random``)
    :param evaluate_pretrained: as a live run with ``evaluate_pretrained=True``: every π⁰ⁱ (the bank's column
        0) is evaluated first, in index order, charged ``eval_steps`` each, before the rule's N iterations
        (``choices`` starts with those K evaluations; the budget is ``K · eval_steps + N · iteration_steps``)
    :return: the :class:`Outcome`
    """
    rule = make_rule(rule)
    n = bank.n_iterations if n_iterations is None else n_iterations
    if isinstance(n, bool) or int(n) != n or not 0 <= n <= bank.n_iterations:
        raise SelectionError(
            f"n_iterations must be an integer in [0, {bank.n_iterations}] (the bank records {bank.n_iterations} "
            f"iterations per lineage), got {n_iterations!r}."
        )
    n = int(n)
    k = bank.n_lineages
    budget = n * bank.iteration_steps + (k * bank.eval_steps if evaluate_pretrained else 0)
    check_budget(rule, k, budget, bank.train_steps, bank.eval_steps, evaluate_pretrained=evaluate_pretrained)

    state = SelectionState(k, n, bank.pseudo_value, seed=seed)
    choices: list[int] = []
    spent = 0
    if evaluate_pretrained:
        for i in range(k):
            state.record(i, float(bank.values[i, 0]), fine_tuned=False)
            choices.append(i)
            spent += bank.eval_steps
    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        if rule.fine_tunes:
            j = len(state.values[i]) + 1
            spent += bank.iteration_steps
        else:
            j = 0
            spent += bank.eval_steps
        state.record(i, float(bank.values[i, j]), fine_tuned=rule.fine_tunes)
        choices.append(int(i))
    lineage, iteration = rule.returned(state)
    value = float(bank.scoring_values[lineage, iteration])
    oracle = bank.oracle(n)
    return Outcome(
        rule=rule.name,
        choices=choices,
        returned=(int(lineage), int(iteration)),
        value=value,
        estimate=float(bank.values[lineage, iteration]),
        oracle=oracle,
        regret=oracle - value,
        normalized_score=bank.normalized_score(value, n),
        transitions_spent=spent,
        budget=budget,
        n_iterations=n,
        state=state,
    )
