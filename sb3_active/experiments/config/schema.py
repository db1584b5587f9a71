"""The validated config as dataclasses: ExperimentConfig, CandidateSpec, DatasetSpec, CollectRecipe."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sb3_active.errors import ConfigError
from sb3_active.selection.budget import iterations_in_budget
from sb3_active.selection.rules import RuleSpec, SelectionRule

__all__ = ["CandidateSpec", "CollectRecipe", "DatasetSpec", "ExperimentConfig"]


@dataclass(frozen=True)
class CollectRecipe:
    """How to build a missing dataset with ``sb3_active.data.collect``.

    :param policy: ``"random"``, a path to an SB3 checkpoint (``$VARS`` expanded), or
        ``"train"`` to train a behaviour policy first with ``train`` (algorithm, steps, hyperparams)
    :param n_steps: transitions to record
    :param seed: collection seed
    :param deterministic: deterministic behaviour actions (default: stochastic, like Minari)
    :param action_noise: std of Gaussian noise added to the behaviour actions
    :param train: for ``policy: train``: ``{"algo": "sac", "steps": 5000, "hyperparams": {...}}``
    """

    policy: str
    n_steps: int
    seed: int = 0
    deterministic: bool = False
    action_noise: float = 0.0
    train: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "n_steps": self.n_steps,
            "seed": self.seed,
            "deterministic": self.deterministic,
            "action_noise": self.action_noise,
            "train": self.train,
        }


@dataclass(frozen=True)
class DatasetSpec:
    """The offline dataset: a Minari id, downloaded if asked, else collected with ``collect`` if missing."""

    id: str
    collect: CollectRecipe | None = None
    download: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "download": self.download, "collect": None if self.collect is None else self.collect.to_dict()}


@dataclass(frozen=True)
class CandidateSpec:
    """One candidate configuration ψⁱ: algorithm, policy and hyperparameters, as written in the YAML.

    ``hyperparams`` keeps the YAML-level values (``policy_kwargs`` as a string,
    ``lin_3e-4`` schedules, ``noise_type``/``noise_std``) so the spec stays JSON-able and
    picklable; :func:`build_model` turns them into SB3 objects.

    :param name: unique, readable name (used in logs, TensorBoard and file names)
    :param algo: key of :func:`algorithm_registry`
    :param policy: SB3 policy name
    :param hyperparams: constructor keyword arguments (grid multipliers already resolved)
    :param grid_point: the grid values that produced this candidate, as written (for reports)
    :param pretrain_steps: offline gradient steps
    :param callbacks: the zoo's ``callback`` key, ``({"class": "module.Class", "kwargs": {...}}, ...)``:
        SB3 callbacks built afresh for each lineage of this candidate (:func:`build_callbacks`) and run
        on each of its fine-tuning iterations (not during offline pretraining)
    """

    name: str
    algo: str
    policy: str
    hyperparams: dict[str, Any]
    grid_point: dict[str, Any]
    pretrain_steps: int
    callbacks: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = {
            "name": self.name,
            "algo": self.algo,
            "policy": self.policy,
            "hyperparams": self.hyperparams,
            "grid_point": self.grid_point,
            "pretrain_steps": self.pretrain_steps,
        }
        if self.callbacks:  # only when set: the specs (and fingerprints) of existing run dirs stay the same
            d["callbacks"] = [dict(c) for c in self.callbacks]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CandidateSpec:
        return cls(
            name=d["name"],
            algo=d["algo"],
            policy=d["policy"],
            hyperparams=dict(d["hyperparams"]),
            grid_point=dict(d["grid_point"]),
            pretrain_steps=int(d["pretrain_steps"]),
            callbacks=tuple(dict(c) for c in d.get("callbacks") or ()),
        )


@dataclass(frozen=True)
class ExperimentConfig:
    """A validated experiment (one top-level key of a zoo YAML file).

    Budget accounting follows docs/selection.md ("The algorithm") and is the selection core's
    (``sb3_active.selection.budget.iterations_in_budget``): ``n_iterations = budget // (train_steps
    + eval_cost)``, where an evaluation costs ``eval_steps``, or ``eval_episodes × eval_time_limit``
    when evaluating by episodes (what the live run charges at most).

    :param rule_spec: the selection rule, ``rule`` and ``rule_kwargs`` normalised once by the loader (a run builds
        it into a rule object once: ``stages.online.select``)
    :param eval_time_limit: the env's time limit in steps (Gymnasium's registry), read by the loader
        when ``eval_episodes`` is set; not a YAML key
    :param env_wrappers: the experiment's ``env_wrapper`` and ``frame_stack`` (or its candidates', which
        must agree), ``({"class": "module.Class", "kwargs": {...}}, ...)`` innermost first: the env every
        lineage runs on and the offline data every candidate learns from are both wrapped
        (:func:`resolve_env_wrappers`, ``sb3_active.data.wrap_offline_data``)
    """

    name: str
    path: str
    env_id: str
    dataset: DatasetSpec
    candidates: tuple[CandidateSpec, ...]
    budget: int
    train_steps: int
    eval_steps: int
    rule_spec: RuleSpec
    seeds: tuple[int, ...] = (0,)
    eval_episodes: int | None = None
    fixed_reset_seed: int | None = 0
    pseudo_value: float | None = None
    device: str = "auto"
    eval_time_limit: int | None = None
    env_wrappers: tuple[dict[str, Any], ...] = ()
    evaluate_pretrained: bool = False

    @property
    def eval_cost(self) -> int:
        """Most transitions one evaluation can take: ``eval_steps``, or ``eval_episodes × eval_time_limit``."""
        if self.eval_episodes is None:
            return self.eval_steps
        if self.eval_time_limit is None:
            raise ConfigError(
                f"{self.path}: key '{self.name}.eval_episodes': the cost of an evaluation by episodes needs "
                f"the time limit of env '{self.env_id}'"
            )
        return self.eval_episodes * self.eval_time_limit

    @property
    def n_iterations(self) -> int:
        """N: online iterations the budget pays for (as the live run plans them)."""
        upfront = len(self.candidates) * self.eval_cost if self.evaluate_pretrained else 0
        return iterations_in_budget(max(0, self.budget - upfront), self.train_steps, self.eval_cost)

    @property
    def rule(self) -> str:
        """The rule's registered name (``rule:``, lower-cased)."""
        return self.rule_spec.name

    @property
    def rule_kwargs(self) -> dict[str, Any]:
        """The parameters the config gives the rule (``rule_kwargs:``; the others take the rule's defaults)."""
        return dict(self.rule_spec.params)

    def selection_rule(self) -> SelectionRule:
        """A new rule object built from :attr:`rule_spec` (a run builds it once and passes it down)."""
        return self.rule_spec.build()

    @property
    def candidate_names(self) -> list[str]:
        return [c.name for c in self.candidates]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "dataset": self.dataset.to_dict(),
            "candidates": [c.to_dict() for c in self.candidates],
            "budget": self.budget,
            "train_steps": self.train_steps,
            "eval_steps": self.eval_steps,
            "rule": self.rule,
            "rule_kwargs": self.rule_kwargs,
            "seeds": list(self.seeds),
            "eval_episodes": self.eval_episodes,
            "fixed_reset_seed": self.fixed_reset_seed,
            "pseudo_value": self.pseudo_value,
            "device": self.device,
            # only when set: the fingerprints of existing run dirs stay the same
            **({"env_wrappers": [dict(w) for w in self.env_wrappers]} if self.env_wrappers else {}),
            **({"evaluate_pretrained": True} if self.evaluate_pretrained else {}),
        }

    def fingerprint(self, keys: tuple[str, ...] | None = None) -> str:
        """Short hash of the config (or of some of its keys), to refuse a run dir made by another config."""
        d = self.to_dict()
        if keys is not None:  # a key left out of to_dict when unset (env_wrappers) is left out here too
            d = {k: d[k] for k in keys if k in d}
        blob = json.dumps(d, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def candidate_seed(self, seed: int, index: int) -> int:
        """Model seed of candidate ``index`` in the repetition with experiment seed ``seed``."""
        return 1000 * int(seed) + int(index)
