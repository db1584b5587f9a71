"""``ActiveSelectionManager``: the online loop behind ``ActiveO2O``.

The loop is the selection core's own (``sb3_active.selection.rules``)::

    while state.iterations_spent < state.n_iterations and (i := rule.select(state)) is not None:
        value = lineage[i].fine_tune + evaluate      # or evaluate π⁰ only, for rules that do not fine-tune
        state.record(i, value, fine_tuned=rule.fine_tunes)

so a live run makes exactly the choices ``sb3_active.selection.bank.replay`` makes on a curve bank of
the same lineages. Around it the manager keeps one :class:`~sb3_active.callbacks.BudgetLedger`
(every transition charged once: training, evaluation, lost to an interruption), saves the best
policy the moment it is found, and persists the run after every iteration in its run directory
(``sb3_active.online.rundir``: its files, the commit, the readers resume uses; the crash journal:
``sb3_active.online.journal``; the record of an iteration: ``sb3_active.online.history``).

Why this file is over 500 lines: its one concept is the run's life — plan, the loop, one iteration's
writes in the order that makes a kill at any instant resumable (journal opened, transitions spent,
lineage files, best snapshot, commit, journal closed; a disk-full write kept pending), start and resume —
and that order is only checkable when it is read in one place. Everything it writes or reads through is
delegated to the modules above.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_active.callbacks.budget import BudgetLedger
from sb3_active.callbacks.selection import SelectionCallback
from sb3_active.callbacks.user import callbacks_of_call, copy_for_lineage, split_callbacks
from sb3_active.errors import DiskFullError, RunDirError, SB3ActiveError
from sb3_active.offline import set_offline_data
from sb3_active.online.evaluation import pseudo_value_record
from sb3_active.online.history import HISTORY_NUMBERS, HistoryRecord
from sb3_active.online.journal import Journal, interrupted_iteration, lost_transitions
from sb3_active.online.lineage import Lineage
from sb3_active.online.rundir import RUN_FORMAT, RUN_VERSION, SB3_ZIP, RunDir
from sb3_active.selection.budget import OnlinePlan, iterations_in_budget
from sb3_active.selection.rules import SelectionRule
from sb3_active.selection.state import SelectionState
from sb3_active.storage import (
    atomic_write_json,
    check_zip_file,
    disk_full,
    json_schema_problem,
    read_json_file,
    to_jsonable,
)

__all__ = ["ActiveSelectionManager", "RunDirError"]



class ActiveSelectionManager:
    """Runs the online stage on a set of lineages with one selection rule and one budget.

    Usually built by ``ActiveO2O``; build it directly to supply your own :class:`Lineage` objects.

    :param lineages: the K lineages, index order = the rule's lineage indices
    :param rule: the selection rule
    :param train_steps: fine-tuning transitions per iteration
    :param run_dir: where the run is persisted (its layout: ``sb3_active.online.rundir``)
    :param config: the run's identity (``config.json``), see ``ActiveO2O``
    :param seed: seed of the selection state's RNG
    :param pseudo_value: ``v_R``; ``None``: measured on lineage 0's eval env with a uniformly random policy
    :param pseudo_value_episodes: episodes of that measurement
    :param keep_policies: keep every policy of every lineage on disk (``policies/``)
    :param journal_every: ``inflight.json`` is rewritten every this many transitions of an iteration
    :param callbacks: run-level :class:`SelectionCallback` s and SB3 ``BaseCallback`` s (the latter are
        copied per lineage and passed to every ``model.learn`` of that lineage; see
        ``sb3_active.callbacks.user``)
    """

    def __init__(
        self,
        lineages: Sequence[Lineage],
        rule: SelectionRule,
        train_steps: int,
        run_dir: str | os.PathLike,
        config: Mapping[str, Any],
        seed: int = 0,
        pseudo_value: float | None = None,
        pseudo_value_episodes: int = 10,
        keep_policies: bool = False,
        journal_every: int = 10,
        callbacks: Sequence[SelectionCallback | BaseCallback] = (),
        verbose: int = 0,
    ) -> None:
        self.lineages = list(lineages)
        self.rule = rule
        self.train_steps = int(train_steps)
        self.run_dir = Path(run_dir)
        #: the run directory's files (``sb3_active.online.rundir``)
        self.files = RunDir(self.run_dir)
        self.config = dict(config)
        self.seed = int(seed)
        self.pseudo_value = pseudo_value
        self.pseudo_value_episodes = int(pseudo_value_episodes)
        self.keep_policies = keep_policies
        self.journal_every = max(1, int(journal_every))
        self.selection_callbacks, self.sb3_callbacks = split_callbacks(callbacks)
        #: the SB3 callbacks of the current ``learn`` call, one copy per lineage (index order)
        self.lineage_callbacks: list[list[BaseCallback]] = [[] for _ in self.lineages]
        self._run_selection_callbacks: list[SelectionCallback] = list(self.selection_callbacks)
        self.verbose = verbose
        self.state: SelectionState | None = None
        self.ledger: BudgetLedger | None = None
        self.history: list[dict[str, Any]] = []
        self.best_record: dict[str, Any] | None = None
        self.manifests: list[dict[str, Any] | None] = [None] * len(self.lineages)
        self.interruptions: list[dict[str, Any]] = []
        self.commits = 0
        self.complete = False
        self._journal: Journal | None = None
        #: the selection state as of the last commit (or load): what ``state.json`` holds while an iteration runs,
        #: because the rule's ``select`` for it may already have changed its memo or drawn from its RNG
        self._committed_selection: dict[str, Any] | None = None
        #: a finished iteration whose files found no space, kept in memory until :meth:`_persist` saves it
        self._pending: dict[str, Any] | None = None
        #: an iteration is spending transitions (its journal is open and not yet committed)
        self._spending = False
        #: the iteration in progress as state.json records it (a copy of inflight.json's plan, without the count)
        self.inflight: dict[str, Any] | None = None
        #: an iteration was interrupted in this process: the in-memory lineage is half-trained
        self.interrupted = False

    # ----------------------------------------------------------------------------------- properties
    @property
    def names(self) -> list[str]:
        return [lineage.name for lineage in self.lineages]

    @property
    def evaluates_pretrained(self) -> bool:
        """Whether the run evaluates every π⁰ first, charged: the option ``evaluate_pretrained=True`` as
        ``config.json`` records it. Their values come as iteration-0 records. (``best`` evaluates π⁰ as its own
        iterations; ``random`` evaluates nothing.)"""
        return bool(self.config.get("evaluate_pretrained", False))

    def _pending_pretrained(self) -> list[int]:
        """Lineages whose π⁰ the run still has to evaluate (none unless ``evaluate_pretrained``)."""
        if not self.evaluates_pretrained or self.state is None:
            return []
        return [i for i, v in enumerate(self.state.pretrained_values) if v is None]

    @property
    def eval_cost(self) -> int:
        """Most transitions one evaluation can take."""
        return self.lineages[0].protocol.cost_bound(self.lineages[0].eval_env)

    @property
    def iteration_cost(self) -> int:
        return self.train_steps + self.eval_cost

    @property
    def budget(self) -> int | None:
        return None if self.ledger is None else self.ledger.budget

    # ------------------------------------------------------------------------------------ planning
    def plan(self, budget: int) -> OnlinePlan:
        """Check ``budget`` for the rule and the lineages before anything is spent; return the run's plan (N and costs).

        :raises BudgetError: the budget cannot pay for what the rule needs (``selection.budget.check_budget``)
        """
        plan = OnlinePlan.make(
            self.rule, len(self.lineages), budget, self.train_steps, self.eval_cost,
            evaluate_pretrained=self.evaluates_pretrained,
        )
        if self.ledger is not None and budget != self.ledger.budget:
            raise RunDirError(
                f"the run in '{self.run_dir}' was started with a budget of {self.ledger.budget} transitions; "
                f"learn(budget={budget}) cannot change it (the horizon of every forecast depends on it). "
                f"Fix: call learn(budget={self.ledger.budget}) to resume, or start a new run_dir."
            )
        return plan

    # ------------------------------------------------------------------------------------- the loop
    def run(self, budget: int, progress_bar: bool = False, callback: Any = None) -> None:
        """Spend ``budget`` (or resume spending it): the loop of the module docstring.

        :param callback: more callbacks for this call only (one, a list or a ``CallbackList``), as ``callbacks``;
            or a mapping ``{lineage name: callback(s)}`` of SB3 callbacks for those lineages only
        """
        extra_selection, extra_sb3, own = callbacks_of_call(callback, self.names)  # refused before anything is spent
        if self.interrupted:
            raise RunDirError(
                f"an iteration of this run was interrupted in this process, so its in-memory lineage is half "
                f"fine-tuned. Fix: reopen the run with ActiveO2O.load({str(self.run_dir)!r}) to resume it from disk."
            )
        n_iterations = self.plan(budget).n_iterations
        self._run_selection_callbacks = [*self.selection_callbacks, *extra_selection]
        self.lineage_callbacks = [
            [copy_for_lineage(c, lineage.dirname) for c in (*self.sb3_callbacks, *extra_sb3, *own.get(i, ()))]
            for i, lineage in enumerate(self.lineages)
        ]
        for lineage in self.lineages:  # schedules span P + N·train_steps (sb3_active.callbacks.schedule)
            lineage.fine_tune_horizon = n_iterations * self.train_steps
        if self.state is None:
            self._start(budget, n_iterations)
        assert self.state is not None and self.ledger is not None
        for selection_callback in self._run_selection_callbacks:
            selection_callback.on_run_start(self)
        bar = self._progress_bar() if progress_bar else None
        try:
            if self._pending is not None:  # a finished iteration whose save found no space: saved first
                self._persist()
            state, rule, ledger = self.state, self.rule, self.ledger
            for i in self._pending_pretrained():  # evaluate_pretrained: every π⁰ first, in index order, charged
                if self.complete or not ledger.can_afford(self.eval_cost):
                    break
                self._guarded_iteration(i, {"chosen_by": "evaluate_pretrained"}, self.eval_cost, 0.0, False)
            while not self.complete and state.iterations_spent < state.n_iterations:
                t0 = time.perf_counter()
                i = rule.select(state)
                if i is None:
                    break
                cost = self.iteration_cost if rule.fine_tunes else self.eval_cost
                if not ledger.can_afford(cost):  # only after transitions were lost to an interruption
                    break
                info = to_jsonable(rule.last_info, finite=True)
                t_select = time.perf_counter() - t0
                self._guarded_iteration(int(i), info, cost, t_select, rule.fine_tunes)
            self.complete = True
            t0 = time.perf_counter()
            self._commit()
            if self.history:
                self.history[-1]["timing"]["persist_s"] += time.perf_counter() - t0
        finally:
            if bar is not None:
                bar.close()
                self.ledger.listeners.remove(bar.listener)
            for selection_callback in self._run_selection_callbacks:
                selection_callback.on_run_end(self)

    def _guarded_iteration(self, i: int, info: dict[str, Any], cost: int, t_select: float, fine_tunes: bool) -> None:
        """:meth:`_iteration`, marking the run interrupted if it raises (or is killed by a signal).

        Not interrupted: a failure before anything was spent (the journal could not be written), or a
        finished iteration whose files found no space (:meth:`_persist`: it is kept in memory, and the
        next ``run`` saves it first).
        """
        try:
            self._iteration(i, info, cost, t_select, fine_tunes)
        except BaseException as exc:
            if self._pending is not None or not self._spending:
                raise
            # the in-memory lineage may be half fine-tuned: only a reload from disk is safe now;
            # inflight.json stays (with the exact count) unless the iteration was committed
            self.interrupted = True
            self._spending = False
            journal = self._journal
            if journal is not None:
                try:
                    self._journal_close(keep_file=True)
                except OSError:
                    pass
            if disk_full(exc) and not isinstance(exc, SB3ActiveError):  # e.g. a logger writing its events
                spent = "?" if journal is None else journal.record["spent"]
                raise DiskFullError(
                    f"no space left on a device while iteration {journal and journal.record['iteration']} of lineage "
                    f"'{self.names[i]}' ran ({type(exc).__name__}: {str(exc)[:200]}). Fix: free space (the run dir "
                    f"'{self.run_dir}', its TensorBoard folder, the callbacks' save paths), then resume it "
                    f"(ActiveO2O.load, or the same command again): the {spent} transitions that iteration took "
                    "are charged as lost."
                ) from None
            raise

    def _iteration(self, i: int, info: dict[str, Any], cost: int, t_select: float, fine_tunes: bool) -> None:
        """One iteration on lineage ``i``: fine-tune it once (``fine_tunes``) or not (π⁰), evaluate, commit."""
        state, ledger = self.state, self.ledger
        assert state is not None and ledger is not None
        lineage = self.lineages[i]
        iteration = lineage.iteration + 1 if fine_tunes else 0
        spent_before = ledger.spent
        try:
            self._journal_open(i, iteration, cost)
        except BaseException:  # nothing spent yet: leave no journal, and the run as it was
            self.inflight = None
            self._journal_close()
            raise
        self._spending = True
        t0 = time.perf_counter()
        train = lineage.fine_tune(self.train_steps, ledger, self.lineage_callbacks[i]) if fine_tunes else 0
        t1 = time.perf_counter()
        evaluation = lineage.evaluate(ledger, iteration=iteration)
        t2 = time.perf_counter()
        assert self._journal is not None
        journal_time = self._journal.write_time
        state.record(i, evaluation.value, fine_tuned=fine_tunes)
        best = state.best
        assert best is not None
        means, scales = info.get("forecast_mean"), info.get("forecast_scale")
        assert ledger.spent - spent_before == train + evaluation.transitions
        record = HistoryRecord(
            step=len(self.history),
            lineage=i,
            name=lineage.name,
            iteration=iteration,
            fine_tuned=fine_tunes,
            value=float(evaluation.value),
            train_transitions=int(train),
            stopped_early=bool(fine_tunes and lineage.stopped_early),
            eval_transitions=int(evaluation.transitions),
            transitions_spent=int(ledger.spent),
            forecast=None if not means else means[i],
            scale=None if not scales else scales[i],
            chosen_by=info.get("chosen_by"),
            horizon=info.get("horizon"),
            v_star=info.get("v_star"),
            forecast_mean=means,
            forecast_scale=scales,
            eval_episodes=len(evaluation.returns),
            eval_partial=evaluation.partial,
            best_value=float(best[0]),
            best_lineage=int(best[1]),
            best_iteration=int(best[2]),
            timing={
                "select_s": t_select,
                "train_s": t1 - t0 - journal_time,
                "eval_s": t2 - t1,
                "journal_s": journal_time,
                "persist_s": 0.0,
                "log_s": 0.0,
            },
        ).to_dict()
        self._pending = {"lineage": i, "iteration": iteration, "fine_tunes": fine_tunes, "record": record}
        self._persist()

    def _persist(self) -> None:
        """Save the finished iteration in :attr:`_pending` (lineage files, best policy, commit), then report it.

        A write that finds no space (``DiskFullError``) keeps it pending, in memory, with its journal marked
        exact: the next :meth:`run` in this process saves it first, so nothing is lost; a process that ends
        first leaves the journal, and resume charges the iteration's transitions as lost (they are).
        """
        pending = self._pending
        assert pending is not None and self.state is not None and self.ledger is not None
        i, iteration, fine_tunes, record = pending["lineage"], pending["iteration"], pending["fine_tunes"], pending["record"]
        lineage, ledger, best = self.lineages[i], self.ledger, self.state.best
        assert best is not None
        t3 = time.perf_counter()
        try:
            if fine_tunes:
                self.manifests[i] = lineage.save(self._lineage_dir(i))
            if (best[1], best[2]) == (i, iteration):  # found just now: save it before the commit names it
                self._snapshot_best(i, iteration, float(best[0]))
            if self.keep_policies and fine_tunes:
                self.files.keep_policy(lineage.dirname, iteration)
            self.history.append(record)
            inflight, self.inflight = self.inflight, None
            try:
                self._commit()
            except BaseException:
                self.history.pop()  # not committed: the next try appends it again
                self.inflight = inflight
                raise
        except BaseException as exc:
            if not disk_full(exc):
                self._pending = None  # any other failure: the run is interrupted (see _guarded_iteration)
                raise
            self._journal_mark_exact()
            raise DiskFullError(
                f"{exc} The iteration that just finished (iteration {iteration} of lineage '{lineage.name}', "
                f"{record['train_transitions'] + record['eval_transitions']} transitions) is kept in memory: free "
                "space, then call learn() again on this object and it is saved first, nothing lost; if this process "
                "ends before, resuming charges those transitions as lost (its result could not be saved)."
            ) from None
        self._pending = None
        self._spending = False
        self._journal_close()
        t4 = time.perf_counter()
        record["timing"]["persist_s"] = t4 - t3
        for selection_callback in self._run_selection_callbacks:
            selection_callback.on_iteration_end(self, record)
        record["timing"]["log_s"] = time.perf_counter() - t4
        if self.verbose:
            print(
                f"[sb3-active] {record['step']:4d} lineage {lineage.name} it {iteration} value {record['value']:.2f} "
                f"spent {ledger.spent}/{ledger.budget} best {best[0]:.2f} ({self.names[best[1]]} it {best[2]})"
            )

    # ------------------------------------------------------------------------------- start / resume
    def _start(self, budget: int, n_iterations: int) -> None:
        """First ``learn``: write the config, measure v_R, save every lineage's π⁰, commit."""
        config = dict(self.config, budget=int(budget))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.files.config_file, config)
        self.config = config
        if self.pseudo_value is None:
            self.pseudo_value = self._measured_pseudo_value()
        self.state = SelectionState(
            len(self.lineages), n_iterations, float(self.pseudo_value), seed=self.seed
        )
        self.ledger = BudgetLedger(budget, len(self.lineages), self.names)
        try:
            for i, lineage in enumerate(self.lineages):
                self.manifests[i] = lineage.save(self._lineage_dir(i))
            self._commit()
        except BaseException:  # not started (e.g. no space left): the next learn() starts it again
            self.state = self.ledger = None
            self.manifests = [None] * len(self.lineages)
            raise

    def _measured_pseudo_value(self) -> float:
        """v_R measured on lineage 0's eval env, once per run dir: ``pseudo_value.json`` keeps it (and the
        transitions it took, outside the budget: see ``sb3_active.online.evaluation``) for any restart."""
        path = self.files.pseudo_value_file
        wanted = {"episodes": self.pseudo_value_episodes, "seed": self.seed, "eval_env_spec": self.config.get("eval_env_spec")}
        if path.is_file():
            record = read_json_file(path, "the measured v_R", "delete it to measure v_R again.", numbers=("value",))
            if isinstance(record, dict) and all(record.get(k) == v for k, v in wanted.items()):
                return float(record["value"])
        record = pseudo_value_record(self.lineages[0].eval_env_factory, self.pseudo_value_episodes, self.seed)
        atomic_write_json(path, {**record, **wanted, "charged_to_budget": False})
        return float(record["value"])

    def resume_from_disk(self, charge_lost: bool = True) -> None:
        """Load ``state.json`` (lineages are already rebuilt from its manifests); handle an interrupted iteration."""
        saved = self.files.read_state()
        self._load_state(saved)
        journal_file = self.files.inflight_file
        journal = interrupted_iteration(journal_file, self.inflight, self.commits)
        self.inflight = None
        if journal is not None:
            if journal.get("base_commit") == self.commits:  # not yet accounted for
                assert self.ledger is not None and self.state is not None
                if not 0 <= int(journal["lineage"]) < len(self.lineages):
                    raise RunDirError(
                        f"'{journal_file}' (the journal of the iteration a crash interrupted) names lineage "
                        f"{journal['lineage']!r} of {len(self.lineages)}: it was edited. Fix: restore it, or delete it "
                        "to charge the whole planned iteration as lost."
                    )
                lost = min(lost_transitions(journal, self.journal_every), self.ledger.remaining)
                entry = {
                    "lineage": int(journal["lineage"]),
                    "name": journal["name"],
                    "iteration": int(journal["iteration"]),
                    "spent_logged": None if journal["spent"] is None else int(journal["spent"]),
                    "lost": lost,
                    "charged": bool(charge_lost),
                    "after_step": len(self.history),
                }
                if charge_lost:
                    self.ledger.charge(entry["lineage"], "lost", lost)
                    if self.rule.fine_tunes:  # what is left after the π⁰ evaluations still to come
                        left = self.ledger.remaining - len(self._pending_pretrained()) * self.eval_cost
                        affordable = self.state.iterations_spent + iterations_in_budget(
                            max(0, left), self.train_steps, self.eval_cost
                        )
                        self.state.n_iterations = min(self.state.n_iterations, affordable)
                self.interruptions.append(entry)
                self._commit()
            journal_file.unlink(missing_ok=True)

    def _state_dict(self) -> dict[str, Any]:
        assert self.state is not None and self.ledger is not None
        return {
            "format": RUN_FORMAT,
            "version": RUN_VERSION,
            "commits": self.commits,
            "complete": self.complete,
            "pseudo_value": self.pseudo_value,
            "selection": self.state.to_dict(),
            "ledger": self.ledger.to_dict(),
            "history": self.history,
            "best": self.best_record,
            "lineages": self.manifests,
            "interruptions": self.interruptions,
            "inflight": self.inflight,
        }

    def _load_state(self, saved: Mapping[str, Any]) -> None:
        if saved.get("format") != RUN_FORMAT or saved.get("version") != RUN_VERSION:
            raise RunDirError(
                f"'{self.run_dir / 'state.json'}' is not a {RUN_FORMAT} v{RUN_VERSION} state file "
                f"(format {saved.get('format')!r}, version {saved.get('version')!r})."
            )
        try:
            self.commits = int(saved["commits"])
            self.complete = bool(saved["complete"])
            self.pseudo_value = float(saved["pseudo_value"])
            self.state = SelectionState.from_dict(saved["selection"])
            self._committed_selection = copy.deepcopy(saved["selection"])
            self.ledger = BudgetLedger.from_dict(saved["ledger"])
            self.history = list(saved["history"])
            self.best_record = saved["best"]
            self.manifests = list(saved["lineages"])
            self.interruptions = list(saved["interruptions"])
            self.inflight = saved.get("inflight")  # absent in run dirs written before it was kept
        except (KeyError, TypeError, ValueError) as exc:
            raise RunDirError(
                f"'{self.run_dir / 'state.json'}' is incomplete or edited ({type(exc).__name__}: {exc}). "
                "Fix: restore it from a backup, or start a new run_dir."
            ) from None
        self._check_loaded_state()

    def _check_loaded_state(self) -> None:
        """Refuse an edited ``state.json`` whose history or best record the run would index or open."""
        where = f"'{self.run_dir / 'state.json'}' (the run's commit point)"
        fix = "Fix: restore it from a backup, or start a new run_dir."
        for n, record in enumerate(self.history):
            problem = json_schema_problem(record, numbers=HISTORY_NUMBERS)
            if problem is None and not 0 <= int(record["lineage"]) < len(self.lineages):
                problem = f"names lineage {record['lineage']!r} of {len(self.lineages)}"
            if problem is not None:
                raise RunDirError(f"{where}: history record {n} {problem}. {fix}")
        best = self.best_record
        if best is not None:
            problem = json_schema_problem(best, ("file",), ("lineage", "iteration", "value"))
            if problem is None and not (
                isinstance(best["lineage"], int) and 0 <= best["lineage"] < len(self.lineages)
                and isinstance(best["iteration"], int) and best["iteration"] >= 0
            ):
                problem = "names no lineage and iteration of this run"
            if problem is None:  # the best policy is loaded (unpickled): only the file the run writes for it
                expected = self._best_name(best["lineage"], best["iteration"])
                if best["file"] != expected:
                    problem = (
                        f"names {str(best['file'])[:120]!r} as the best policy's file; the run writes {expected!r} "
                        "(in best/) and opens no other"
                    )
            if problem is not None:
                raise RunDirError(f"{where}: the best-policy record {problem}. {fix}")

    # ---------------------------------------------------------------------------------- persistence
    def _lineage_dir(self, i: int) -> Path:
        return self.files.lineage_dir(self.lineages[i].dirname)

    def _model_file(self, i: int, iteration: int) -> Path:
        return self.files.model_file(self.lineages[i].dirname, iteration)

    def _commit(self) -> None:
        """Make everything written so far the run's state (``state.json``), then drop stale files."""
        self.commits += 1
        saved = self._state_dict()
        try:
            self.files.write_state(saved)
        except BaseException:
            self.commits -= 1  # not committed: the journal still names this commit as its base
            raise
        self._committed_selection = copy.deepcopy(saved["selection"])
        self.files.write_history(self.history)
        keep_best = None if self.best_record is None else self.best_record["file"]
        self.files.drop_stale_files(keep_best, self.manifests, [lineage.dirname for lineage in self.lineages])

    def _best_name(self, i: int, iteration: int) -> str:
        """The file name (in ``best/``) of π^iteration of lineage ``i`` as the best policy."""
        return self.files.best_name(self.lineages[i].dirname, iteration)

    def _snapshot_best(self, i: int, iteration: int, value: float) -> None:
        name = self.files.snapshot_best(self.lineages[i].dirname, iteration)
        self.best_record = {
            "value": value,
            "lineage": i,
            "name": self.lineages[i].name,
            "iteration": iteration,
            "file": name,
            # relative to the run dir, as every path a run dir stores: a moved run dir stays whole
            "path": f"best/{name}",
            "transitions_spent": None if self.ledger is None else self.ledger.spent,
        }

    def _journal_open(self, i: int, iteration: int, planned: int) -> None:
        """Open the iteration's journal (``sb3_active.online.journal``) and count the ledger's charges into it."""
        assert self.ledger is not None
        self._journal = Journal.open(
            self.files.inflight_file, self.commits, i, self.lineages[i].name, iteration, planned,
            self.journal_every,
        )
        # state.json records the plan too (not a commit), before anything is spent: if inflight.json is lost
        # or deleted, resume still knows an iteration started and charges its whole planned cost
        self.inflight = self._journal.plan()
        planned = self._state_dict()
        if self._committed_selection is not None:
            # the selection as it was before this iteration's select(): a resume selects again from there, so a
            # rule's memo (active_commit's counters) or RNG (fts, random) must not carry this select's changes
            planned["selection"] = self._committed_selection
        self.files.write_state(planned)
        self.ledger.listeners.append(self._journal.listener)

    def _journal_mark_exact(self) -> None:
        """Write the journal's exact count in place (no new space needed), for a resume after this process."""
        if self._journal is not None:
            self._journal.mark_exact()

    def _journal_close(self, keep_file: bool = False) -> None:
        assert self.ledger is not None
        journal, self._journal = self._journal, None
        if journal is not None:
            journal.close(self.ledger, keep_file)
        path = self.files.inflight_file
        if not keep_file and path.exists():
            path.unlink()

    def _progress_bar(self) -> Any:
        from sb3_active.progress import progress_bar  # one style for every bar; lines when piped

        assert self.ledger is not None
        bar = progress_bar(self.ledger.budget, "sb3-active", "transition", initial=self.ledger.spent)
        pending = [0]

        def listener(lineage: int, kind: str, n: int) -> None:
            pending[0] += n
            if pending[0] >= 100 or self.ledger.remaining == 0:
                bar.update(pending[0])
                pending[0] = 0
                bar.set_postfix_str(f"lineage {self.names[lineage]}", refresh=False)

        bar.listener = listener
        self.ledger.listeners.append(listener)
        return bar

    # ------------------------------------------------------------------------------------ results
    def returned(self) -> tuple[int, int]:
        """``(lineage, iteration)`` of the policy the rule returns."""
        assert self.state is not None
        return self.rule.returned(self.state)

    def policy_file(self, lineage: int, iteration: int) -> Path:
        """The file holding policy π^iteration of ``lineage``, or a clear error if it was not kept."""
        if self.best_record is not None and (self.best_record["lineage"], self.best_record["iteration"]) == (
            lineage,
            iteration,
        ):
            return self.files.best_dir / self.best_record["file"]
        manifest = self.manifests[lineage]
        if iteration == 0 or (manifest is not None and int(manifest["iteration"]) == iteration):
            return self._model_file(lineage, iteration)
        kept = self.files.kept_policy_file(self.lineages[lineage].dirname, iteration)
        if kept.is_file():
            return kept
        raise RunDirError(
            f"policy {iteration} of lineage '{self.names[lineage]}' was not kept on disk. "
            "Fix: run with keep_policies=True to keep every policy."
        )

    def value_of(self, lineage: int, iteration: int) -> float | None:
        """The value estimate recorded for π^iteration of ``lineage`` (``None``: never evaluated)."""
        assert self.state is not None
        if iteration == 0:
            return self.state.pretrained_values[lineage]
        return self.state.values[lineage][iteration - 1]

    def load_policy(self, lineage: int, iteration: int) -> BaseAlgorithm:
        """A fresh model object holding π^iteration of ``lineage`` (offline data re-attached)."""
        source = self.lineages[lineage]
        cls = type(source.model)
        path = check_zip_file(
            self.policy_file(lineage, iteration),
            f"policy {iteration} of lineage '{self.names[lineage]}'",
            "restore it from a backup; the run's other files are intact.",
            require=SB3_ZIP,
        )
        model = cls.load(path, device=source.model.device)
        if source.offline_data is not None:
            set_offline_data(model, source.offline_data)
        return model

    def close(self) -> None:
        for lineage in self.lineages:
            lineage.close()
