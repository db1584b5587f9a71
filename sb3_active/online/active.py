"""``ActiveO2O``: budget-aware online selection and fine-tuning of SB3 models (the paper's online stage; docs/online.md).

::

    from sb3_active import ActiveO2O

    selector = ActiveO2O(models, env="Hopper-v5", rule="active_hedge", window=3, train_steps=4000,
                         eval_steps=1000, run_dir="runs/hopper", tensorboard_log="runs/hopper/tb", seed=0)
    best_model = selector.learn(budget=1_000_000, progress_bar=True)
    selector.history   # one record per iteration
    selector.best      # value, lineage, iteration, path of the saved policy
    ActiveO2O.load("runs/hopper").learn(budget=1_000_000)   # resumes

``models`` are SB3 off-policy models (stock SAC/TD3/TQC, or ``sb3_active.offline``'s),
usually pretrained offline; each becomes one lineage, fine-tuned in place, in its own env
copy with its own replay buffer and RNG streams (``sb3_active.online.lineage``). Every transition,
training or evaluation, is charged to one budget; the loop, persistence and resume are
``sb3_active.online.manager.ActiveSelectionManager``'s.

Why this file is over 500 lines: its one concept is the SB3-style facade — the constructor (a new run, or
the same run resumed from its run dir), ``load``, ``learn`` and the results — and about a third of it is the
documentation of its 25 parameters; the checks, env storage, fingerprints and run-dir files it uses live in
``checks``, ``envs``, ``envstore``, ``fingerprints`` and ``rundir``.
"""

from __future__ import annotations

import os
import tempfile
import warnings
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gymnasium.envs.registration import EnvSpec
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active.callbacks.selection import SelectionCallback
from sb3_active.callbacks.tensorboard import LineageTensorBoardCallback
from sb3_active.errors import LineageError, RunDirError
from sb3_active.locking import lock_run_dir
from sb3_active.numbers import is_finite_number, is_whole_number
from sb3_active.online.checks import check_model, lineage_names, offline_data_of
from sb3_active.online.envs import EnvFactory, make_checked_env, resolve_env_factories, spec_json
from sb3_active.online.envstore import load_env_factories, save_env_factories
from sb3_active.online.evaluation import EvaluationProtocol, max_episode_steps
from sb3_active.online.fingerprints import (
    check_offline_fingerprints,
    class_path,
    offline_fingerprints,
    policy_fingerprint,
)
from sb3_active.online.lineage import Lineage
from sb3_active.online.manager import ActiveSelectionManager
from sb3_active.online.recording import record_curve_bank, record_lineage
from sb3_active.online.rundir import (
    RUN_FORMAT,
    RUN_VERSION,
    RunDir,
    config_differences,
    resolved_path,
    stored_path,
)
from sb3_active.selection.rules import DEFAULT_RULE, RuleSpec, SelectionRule
from sb3_active.threads import learn_threads

__all__ = ["ActiveO2O", "LineageError", "RunDirError", "record_curve_bank", "record_lineage"]

EnvLike = str | EnvSpec | EnvFactory


def _build_rule(
    rule: str | RuleSpec | SelectionRule, window: int | None, rule_kwargs: Mapping[str, Any] | None
) -> SelectionRule:
    """The run's one rule object: ``rule`` itself if it is an instance, else built once from its spec."""
    if rule_kwargs is not None and not isinstance(rule_kwargs, Mapping):
        raise LineageError(f"rule_kwargs must be a mapping of the rule's parameters, got {rule_kwargs!r}.")
    params = dict(rule_kwargs or {})
    if window is not None:
        params["window"] = window
    try:  # the selection core normalises and checks it (a spec or an instance: no params beside it)
        if isinstance(rule, SelectionRule) and not params:
            RuleSpec.parse(rule)  # a registered rule: the run dir stores it by name and builds it on resume
            return rule
        if isinstance(rule, RuleSpec):
            return RuleSpec.parse(rule, params).build()  # refuses params beside a spec
        return RuleSpec(rule, params).build()  # names checked by the spec, values by the one build
    except (TypeError, ValueError) as exc:  # SelectionError, or a builtin error of a rule's own constructor
        raise LineageError(f"rule={rule!r} with {params or 'no parameters'}: {exc} Fix: pass a valid rule name "
                           "and its parameters (sb3_active.selection.rules.RULES).") from None


def _check_arguments(
    train_steps: Any, seed: Any, pseudo_value: Any, pseudo_value_episodes: Any, journal_every: Any, log_interval: Any
) -> None:
    """Refuse a bad count, seed or ``pseudo_value`` of ``ActiveO2O(...)`` with one ``LineageError`` naming it."""
    for label, value, low in (
        ("train_steps", train_steps, 1),
        ("seed", seed, 0),
        ("pseudo_value_episodes", pseudo_value_episodes, 1),
        ("journal_every", journal_every, 0),
        ("log_interval", log_interval, 1),
    ):
        if not is_whole_number(value) or value < low:
            raise LineageError(f"{label} must be an integer >= {low}, got {value!r}.")
    if pseudo_value is not None and not is_finite_number(pseudo_value):
        raise LineageError(
            f"pseudo_value (v_R, the random policy's value) must be a finite number, or None to measure it; got "
            f"{pseudo_value!r}."
        )


def _check_places(fixed_reset_seed: Any, run_dir: Any, tensorboard_log: Any) -> None:
    """Refuse a bad ``fixed_reset_seed`` (an integer in [0, 2**32 - 1], as the YAML key, or None), a ``run_dir`` /
    ``tensorboard_log`` that is not a path, and a ``tensorboard_log`` that is a file, before anything is built."""
    from sb3_active.locking import directory_problem

    if fixed_reset_seed is not None and (
        not is_whole_number(fixed_reset_seed) or not 0 <= fixed_reset_seed <= 2**32 - 1
    ):
        raise LineageError(
            f"fixed_reset_seed must be an integer in [0, 2**32 - 1] (the eval env's reset seed), or None for "
            f"stochastic starts; got {fixed_reset_seed!r}."
        )
    for label, value in (("run_dir", run_dir), ("tensorboard_log", tensorboard_log)):
        if value is not None and not isinstance(value, (str, os.PathLike)):
            raise LineageError(f"{label} must be a folder path (str or os.PathLike) or None, got {value!r}.")
    problem = None if tensorboard_log is None else directory_problem(tensorboard_log)
    if problem is not None:
        raise RunDirError(f"tensorboard_log: {problem}. Fix: pass a folder (or None).")


class ActiveO2O:
    """Select and fine-tune the best of several SB3 models within a budget of environment transitions.

    :param models: the candidates, a list or a dict name -> model (names appear in logs and files);
        SB3 off-policy models, fine-tuned in place
    :param env: the training env: an env id, an ``EnvSpec`` or a zero-argument factory (each lineage
        builds its own copy); ``None``: the env of the models' offline data
    :param eval_env: the evaluation env, same forms; ``None``: the training env with its reset seed
        fixed to ``fixed_reset_seed`` (the paper's downstream task: a deterministic policy's value is exact)
    :param rule: selection rule: a name of ``sb3_active.selection.RULES`` (any case: ``active_hedge``, ``active``,
        ``ucb``, ``active_commit``, ``fta``, ``fts``, ``best``, ``random``, ...), a ``RuleSpec`` or a rule instance;
        default ``active_hedge`` (``DEFAULT_RULE``: the winner on the test banks, docs/selection.md)
    :param window: the forecast window ``w`` of ``active``, ``ucb`` and the ``active_*`` rules (``None``: the rule's
        default, 3)
    :param train_steps: fine-tuning transitions per iteration
    :param eval_steps: evaluation transitions per iteration (a policy's value: the mean return of the
        episodes completed within them)
    :param eval_episodes: evaluate on this many whole episodes instead (the budget plans for
        ``eval_episodes × the eval env's time limit`` per evaluation, and charges what is taken)
    :param deterministic: deterministic actions during evaluation
    :param fixed_reset_seed: reset seed of the default eval env (``None``: stochastic starts)
    :param run_dir: where the run is persisted and resumed from (default: a new temp dir). If it already
        holds this run (same configuration, same pretrained models), the run resumes from disk and the
        models given are only checked against it; if it holds another run, ``RunDirError``
    :param tensorboard_log: TensorBoard root for per-lineage scalars and each model's SB3 logs (``config.json``
        keeps it relative to ``run_dir`` when it lies inside or beside it: a moved run dir logs in its new place)
    :param seed: seed of everything the run draws (lineage streams, the rule's RNG, v_R)
    :param pseudo_value: ``v_R`` (the random policy's value, docs/selection.md); ``None``: measured on the eval env with a uniformly random policy
    :param pseudo_value_episodes: episodes of that measurement
    :param keep_policies: keep every policy of every lineage on disk (``run_dir/policies``)
    :param evaluate_pretrained: evaluate every pretrained policy π⁰ first (in index order, ``K`` evaluations
        charged to the budget, so ``N = (budget − K · eval cost) // (train_steps + eval cost)``): their values
        are logged (TensorBoard ``selection/value`` at iteration 0, ``history``), count for the best value
        ``v*`` and a π⁰ may be returned by the rules that return the best estimate; the forecasts still
        start from ``v_R`` (the random policy's value, docs/selection.md). Off by default: the paper's ``active`` never evaluates π⁰. Not for
        ``best``/``random``, which do not fine-tune.
        Replay a curve bank the same way with ``replay(..., evaluate_pretrained=True)``
    :param journal_every: the in-flight journal is rewritten every this many transitions (resume
        charges at most this many more lost transitions than were taken)
    :param callbacks: ``SelectionCallback`` s (run level) and SB3 ``BaseCallback`` s (copied per lineage,
        applied to each of its iterations, the copies in :attr:`callbacks`; see ``learn``'s ``callback``)
    :param rule_kwargs: further rule parameters (e.g. ``{"c": 2.0}`` for ``ucb``)
    :param charge_lost: when resuming an interrupted run, charge the interrupted iteration's
        transitions to the budget (they were real interactions); ``False`` reproduces the
        uninterrupted run exactly (simulation only)
    :param log_interval: SB3 log interval (episodes) of each ``model.learn``
    :param verbose: 1: one line per iteration
    """

    def __init__(
        self,
        models: Sequence[BaseAlgorithm] | Mapping[str, BaseAlgorithm],
        env: EnvLike | None = None,
        eval_env: EnvLike | None = None,
        rule: str | RuleSpec | SelectionRule = DEFAULT_RULE,
        window: int | None = None,
        train_steps: int = 4000,
        eval_steps: int = 1000,
        eval_episodes: int | None = None,
        deterministic: bool = True,
        fixed_reset_seed: int | None = 0,
        run_dir: str | os.PathLike | None = None,
        tensorboard_log: str | os.PathLike | None = None,
        seed: int = 0,
        pseudo_value: float | None = None,
        pseudo_value_episodes: int = 10,
        keep_policies: bool = False,
        evaluate_pretrained: bool = False,
        journal_every: int = 10,
        callbacks: Sequence[SelectionCallback | BaseCallback] = (),
        rule_kwargs: Mapping[str, Any] | None = None,
        charge_lost: bool = True,
        log_interval: int = 4,
        verbose: int = 0,
    ) -> None:
        names, items = lineage_names(models)
        _check_arguments(train_steps, seed, pseudo_value, pseudo_value_episodes, journal_every, log_interval)
        _check_places(fixed_reset_seed, run_dir, tensorboard_log)
        train_steps = int(train_steps)
        selection_rule = _build_rule(rule, window, rule_kwargs)
        if evaluate_pretrained and not selection_rule.fine_tunes:
            raise LineageError(
                f"evaluate_pretrained=True: rule {selection_rule.name!r} does not fine-tune: it returns a "
                "pretrained policy itself (best evaluates each once, random none). Fix: drop evaluate_pretrained, "
                "or use a rule that fine-tunes."
            )
        env_factory, eval_factory = resolve_env_factories(env, eval_env, fixed_reset_seed, items)
        protocol = EvaluationProtocol(eval_steps, eval_episodes, deterministic)
        env_id, env_spec, eval_env_spec = self._check_inputs(
            names, items, train_steps, env_factory, eval_factory, protocol
        )
        offline = [offline_data_of(m) for m in items]
        config = {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "names": names,
            "classes": [class_path(m) for m in items],
            "fingerprints": [policy_fingerprint(m) for m in items],
            "rule": RuleSpec.parse(selection_rule).to_dict(),
            "train_steps": train_steps,
            "eval_steps": int(eval_steps),
            "eval_episodes": eval_episodes,
            "deterministic": bool(deterministic),
            "seed": int(seed),
            "pseudo_value": None if pseudo_value is None else float(pseudo_value),
            "pseudo_value_episodes": int(pseudo_value_episodes),
            "fixed_reset_seed": fixed_reset_seed,
            "env_id": env_id,
            "env_spec": env_spec,
            "eval_env_spec": eval_env_spec,
            "offline_datasets": [
                None if d is None else str(getattr(d, "dataset_id", "<in-memory>")) for d in offline
            ],
            "offline_fingerprints": offline_fingerprints(offline),
            "keep_policies": bool(keep_policies),
            # only when set: the configs of runs made before the option compare equal
            **({"evaluate_pretrained": True} if evaluate_pretrained else {}),
            "journal_every": int(journal_every),
            "tensorboard_log": None,  # stored relative to the run dir, below
            "log_interval": int(log_interval),
        }
        if run_dir is None:
            run_dir = tempfile.mkdtemp(prefix="sb3-active-run-")
        run_dir = Path(run_dir)
        config["tensorboard_log"] = stored_path(tensorboard_log, run_dir)
        self._hold_lock(run_dir)  # one writer per run dir: a second process fails here, naming the holder
        saved_config = RunDir(run_dir).read_config()
        if saved_config is not None:
            diffs = config_differences(saved_config, config)
            if diffs:
                raise RunDirError(
                    f"run_dir '{run_dir}' holds another run: "
                    + "; ".join(diffs)
                    + ". Fix: use a new run_dir, "
                    "or ActiveO2O.load(run_dir) to resume that run."
                )
            config["budget"] = saved_config.get("budget")
            check_offline_fingerprints(run_dir, saved_config, config["offline_fingerprints"], names)
        resuming = (run_dir / "state.json").exists() or bool(RunDir(run_dir).progress())
        if resuming:
            state = RunDir(run_dir).read_state()  # refused, with the way to recover, when missing or unreadable
            lineages = self._restore_lineages(run_dir, state, config, env_factory, eval_factory, protocol, offline)
        else:
            lineages = [
                Lineage(
                    m,
                    i,
                    names[i],
                    env_factory,
                    eval_factory,
                    protocol,
                    int(seed),
                    offline_data=offline[i],
                    log_interval=int(log_interval),
                )
                for i, m in enumerate(items)
            ]
            save_env_factories(run_dir, env_factory, eval_factory)
        self._setup(
            run_dir, config, lineages, selection_rule, pseudo_value, callbacks, tensorboard_log, verbose
        )
        if resuming:
            self.manager.resume_from_disk(charge_lost=charge_lost)

    # ------------------------------------------------------------------------------------- building
    @staticmethod
    def _check_inputs(
        names: list[str],
        items: list[Any],
        train_steps: int,
        env_factory: EnvFactory,
        eval_factory: EnvFactory,
        protocol: EvaluationProtocol,
    ) -> tuple[str | None, str | None, str | None]:
        probe = make_checked_env(env_factory, "env")
        eval_probe = make_checked_env(eval_factory, "eval_env")
        try:
            for name, model in zip(names, items):
                check_model(model, name, train_steps, probe)
                check_model(model, name, train_steps, eval_probe, warn=False)
            protocol.cost_bound(eval_probe)
            limit = max_episode_steps(eval_probe)
            if protocol.eval_episodes is None and limit is not None and protocol.eval_steps < limit:
                warnings.warn(
                    f"eval_steps={protocol.eval_steps} is shorter than the eval env's episodes ({limit} steps): an "
                    "evaluation may end before any episode does and then estimates from a partial return. Fix: "
                    f"eval_steps >= {limit}, or eval_episodes=.",
                    stacklevel=3,
                )
            return (
                None if probe.spec is None else probe.spec.id,
                spec_json(probe),
                spec_json(eval_probe),
            )
        finally:
            probe.close()
            eval_probe.close()

    def _setup(
        self,
        run_dir: Path,
        config: dict[str, Any],
        lineages: list[Lineage],
        rule: SelectionRule,
        pseudo_value: float | None,
        callbacks: Sequence[SelectionCallback | BaseCallback],
        tensorboard_log: str | os.PathLike | None,
        verbose: int,
    ) -> None:
        callbacks = list(callbacks)
        if tensorboard_log is not None:
            callbacks.append(LineageTensorBoardCallback(tensorboard_log))
        manager_config = {k: v for k, v in config.items() if k != "budget"}
        self.run_dir = run_dir
        self.config = config
        self.manager = ActiveSelectionManager(
            lineages,
            rule,
            config["train_steps"],
            run_dir,
            manager_config,
            seed=config["seed"],
            pseudo_value=pseudo_value,
            pseudo_value_episodes=config["pseudo_value_episodes"],
            keep_policies=config["keep_policies"],
            journal_every=config["journal_every"],
            callbacks=callbacks,
            verbose=verbose,
        )

    @classmethod
    def load(
        cls,
        run_dir: str | os.PathLike,
        env: EnvLike | None = None,
        eval_env: EnvLike | None = None,
        offline_data: Any = None,
        charge_lost: bool = True,
        tensorboard_log: str | os.PathLike | None = None,
        callbacks: Sequence[SelectionCallback | BaseCallback] = (),
        keep_policies: bool | None = None,
        verbose: int = 0,
        trust_pickles: bool = False,
    ) -> ActiveO2O:
        """Reopen a run directory to resume (or inspect) its run (or the seed folder ``sb3-active run`` prints:
        its ``online/`` run directory).

        The envs are rebuilt from ``envs.json`` (their declared ``EnvSpec``), never by running code from
        the run dir, unless the run's env factories were custom code that only a pickle could hold
        (``env_factories.pkl``): then pass ``env=``/``eval_env=``, or ``trust_pickles=True`` to unpickle
        them. The lineages' SB3 model zips are loaded as SB3 loads them, which unpickles some of their
        entries (``cloudpickle``): open only run directories you trust (see docs/online.md, "Safety: what is trusted").

        :param env: / ``eval_env``: the training / evaluation env (id, ``EnvSpec`` or factory); default: as declared
        :param trust_pickles: unpickle ``env_factories.pkl`` (it runs whatever code the file names)
        :param offline_data: the models' ``OfflineData`` (one object, a list, or a dict name -> data);
            default: ``load_dataset(<dataset id>)`` for lineages whose data came from a dataset id
        :param charge_lost: see ``ActiveO2O``
        :param tensorboard_log: default: the run's own (a relative one is relative to ``run_dir``)
        """
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise RunDirError(f"'{run_dir}' holds no started sb3-active run (not a directory). Fix: check the path.")
        if not (run_dir / "config.json").exists() and (run_dir / "online" / "config.json").exists():
            run_dir = run_dir / "online"  # the seed folder `sb3-active run` prints: its online stage's run dir
        lock = lock_run_dir(run_dir, "ActiveO2O.load")
        try:
            config = RunDir(run_dir).read_config()
            if config is None or (not (run_dir / "state.json").exists() and not RunDir(run_dir).progress()):
                raise RunDirError(
                    f"'{run_dir}' holds no started sb3-active run (no config.json/state.json). Fix: check the path, "
                    "or start the run with ActiveO2O(models, ..., run_dir=...).learn(budget)."
                )
            state = RunDir(run_dir).read_state()
            names = config["names"]
            env_factory, eval_factory = load_env_factories(run_dir, config, env, eval_env, trust_pickles)
        except BaseException:
            lock.release()
            raise
        data = cls._offline_data_for(names, config["offline_datasets"], offline_data)
        check_offline_fingerprints(run_dir, config, offline_fingerprints(data), names)
        protocol = EvaluationProtocol(config["eval_steps"], config["eval_episodes"], config["deterministic"])
        rule = RuleSpec.from_dict(config["rule"]).build()
        if keep_policies is not None:
            config["keep_policies"] = bool(keep_policies)
        lineages = cls._restore_lineages(run_dir, state, config, env_factory, eval_factory, protocol, data)
        self = cls.__new__(cls)
        self._lock = lock
        self._lock_finalizer = weakref.finalize(self, lock.release)
        tb = tensorboard_log if tensorboard_log is not None else resolved_path(config.get("tensorboard_log"), run_dir)
        self._setup(run_dir, config, lineages, rule, config["pseudo_value"], callbacks, tb, verbose)
        self.manager.resume_from_disk(charge_lost=charge_lost)
        return self

    @staticmethod
    def _restore_lineages(
        run_dir: Path,
        state: Mapping[str, Any],
        config: Mapping[str, Any],
        env_factory: EnvFactory,
        eval_factory: EnvFactory,
        protocol: EvaluationProtocol,
        offline: Any,
    ) -> list[Lineage]:
        """The lineages of an interrupted run, read back from ``run_dir`` (the run's seed and log interval)."""
        return RunDir(run_dir).restore_lineages(
            state["lineages"],
            config["classes"],
            env_factory,
            eval_factory,
            protocol,
            config["seed"],
            offline,
            config["log_interval"],
            names=config["names"],
        )

    @staticmethod
    def _offline_data_for(names: list[str], dataset_ids: list[str | None], offline_data: Any) -> list[Any]:
        out: list[Any] = []
        for i, (name, dataset_id) in enumerate(zip(names, dataset_ids)):
            if dataset_id is None:
                out.append(None)
                continue
            if isinstance(offline_data, Mapping):
                data = offline_data.get(name)
            elif isinstance(offline_data, Sequence) and not isinstance(offline_data, str):
                data = offline_data[i]
            else:
                data = offline_data
            if data is None:
                if dataset_id == "<in-memory>":
                    raise RunDirError(
                        f"lineage '{name}' was fine-tuned with in-memory offline data, which a run dir never stores. "
                        "Fix: ActiveO2O.load(run_dir, offline_data=<the same OfflineData>)."
                    )
                from sb3_active.data import load_dataset

                data = load_dataset(dataset_id)
            out.append(data)
        return out

    # ------------------------------------------------------------------------------------- running
    def learn(self, budget: int, progress_bar: bool = False, callback: Any = None) -> BaseAlgorithm:
        """Spend ``budget`` environment transitions (or resume spending them); return the selected policy.

        Runs with one torch thread, and sets the previous count back afterwards, unless the program chose a
        count itself (``sb3_active.set_torch_threads``, ``OMP_NUM_THREADS``, ``torch.set_num_threads``; see
        ``sb3_active.threads``).

        :param budget: total transitions ``M`` (training + evaluation); the run plans
            ``N = budget // (train_steps + eval_steps)`` iterations. Bad budgets are refused
            before anything is spent.
        :param progress_bar: a tqdm bar over the budget
        :param callback: SB3 callback(s) as in ``model.learn`` (one, a list or a ``CallbackList``; run-level
            ``SelectionCallback`` s too), for this call: each lineage gets its own copy, applied to each of its
            iterations, its save paths moved under ``<path>/<lineage>/``; the copies, which hold what the
            callbacks gathered, are :attr:`callbacks` (the object given stays untouched). A callback that stops
            training ends that iteration early (what it took is charged; it is still evaluated; a warning says
            how much of the budget early stops left unspent); ``StopTrainingOnMaxEpisodes`` counts its episodes
            per iteration. A callback stepping an env of its own (``EvalCallback``, any callback holding an env)
            and ``StopTrainingOnRewardThreshold`` are refused before anything is spent
            (``sb3_active.callbacks.user``). A mapping ``{lineage name: callback(s)}`` applies SB3 callbacks to
            those lineages only (what a YAML experiment does with a candidate's zoo ``callback:`` key)
        :return: a fresh model holding the policy the rule returns (the best estimate, for most rules)
        """
        records_before = len(self.manager.history)
        with learn_threads():
            self.manager.run(budget, progress_bar=progress_bar, callback=callback)
        self._warn_early_stops(self.manager.history[records_before:])
        return self.manager.load_policy(*self.manager.returned())

    def _warn_early_stops(self, records: Sequence[Mapping[str, Any]]) -> None:
        """Say so when callbacks that stopped iterations early left part of the budget unspent."""
        stopped = [r for r in records if r.get("stopped_early")]
        ledger = self.manager.ledger
        if not stopped or ledger is None or ledger.spent >= ledger.budget:
            return
        short = sum(self.config["train_steps"] - int(r["train_transitions"]) for r in stopped)
        warnings.warn(
            f"a callback stopped {len(stopped)} of {len(records)} iterations early ({short} fine-tuning transitions "
            f"fewer than planned; see history[k]['stopped_early']): the run ended with {ledger.budget - ledger.spent} "
            f"of its {ledger.budget} budget transitions unspent (the run plans N iterations of train_steps="
            f"{self.config['train_steps']} and does not spend what an early stop saves).",
            stacklevel=2,
        )

    @property
    def callbacks(self) -> dict[str, list[BaseCallback]]:
        """The SB3 callbacks each lineage ran in the latest :meth:`learn` call: ``{lineage name: [its copies]}``,
        in the order given (``ActiveO2O(callbacks=...)``'s, then ``learn(callback=...)``'s, then the lineage's
        own from a mapping); empty lists before ``learn``. Each lineage runs its own deep copy of every callback
        given, so what a callback gathers (counters, lists, its ``model``) is here, not in the object given."""
        return {
            lineage.name: list(copies)
            for lineage, copies in zip(self.manager.lineages, self.manager.lineage_callbacks)
        }

    # ------------------------------------------------------------------------------------- results
    @property
    def history(self) -> list[dict[str, Any]]:
        """One record per iteration: ``lineage``, ``name``, ``iteration``, ``value``,
        ``transitions_spent``, ``forecast``, ``scale``, ``chosen_by``, the best so far, timings."""
        return self.manager.history

    @property
    def best(self) -> dict[str, Any] | None:
        """The policy the rule returns: ``value`` (its estimate; ``None`` if never evaluated),
        ``lineage``, ``name``, ``iteration``, ``path`` of its saved file; ``None`` before ``learn``."""
        if self.manager.state is None:
            return None
        lineage, iteration = self.manager.returned()
        return {
            "value": self.manager.value_of(lineage, iteration),
            "lineage": lineage,
            "name": self.manager.names[lineage],
            "iteration": iteration,
            "path": str(self.manager.policy_file(lineage, iteration)),
        }

    @property
    def rule(self) -> SelectionRule:
        """The selection rule this run uses (built once, when the run starts or resumes)."""
        return self.manager.rule

    @property
    def ledger(self) -> Any:
        """The run's ``BudgetLedger`` (``None`` before ``learn``)."""
        return self.manager.ledger

    @property
    def lineages(self) -> list[Lineage]:
        return self.manager.lineages

    @property
    def models(self) -> dict[str, BaseAlgorithm]:
        """Every lineage's current (newest) model, by name."""
        return {lineage.name: lineage.model for lineage in self.manager.lineages}

    def close(self) -> None:
        """Close every lineage's envs and release the run directory's lock."""
        self.manager.close()
        self._release_lock()

    def _hold_lock(self, run_dir: Path) -> None:
        """Take ``run_dir``'s lock (``sb3_active.locking``) for as long as this object lives, or until :meth:`close`."""
        lock = lock_run_dir(run_dir, "ActiveO2O")
        self._lock = lock
        self._lock_finalizer = weakref.finalize(self, lock.release)

    def _release_lock(self) -> None:
        finalizer = getattr(self, "_lock_finalizer", None)
        if finalizer is not None:
            finalizer()
