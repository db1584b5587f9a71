"""The per-lineage TensorBoard writer of the online stage.

:class:`LineageTensorBoardCallback` (a ``sb3_active.callbacks.selection.SelectionCallback``)
turns every iteration's history record into TensorBoard scalars, one TensorBoard *run* per lineage so the lineages
overlay on one chart, and points every model's own SB3 logger at a subfolder per lineage.

Layout under ``log_dir`` (x-axis of the ``selection``/``budget`` tags: transitions spent so far)::

    lineages/<lineage>/     each model's own SB3 logs (train/*, rollout/*, time/*); x = its num_timesteps
                            (a logger the user set with ``model.set_logger`` is kept instead)
    selection/<lineage>/    selection/value           iteration 0: with ``evaluate_pretrained=True``, π⁰'s
                                                      measured value (at the transitions spent once it is
                                                      known); else at x = 0 the value the rule holds for π⁰:
                                                      v_R, the pseudo-estimate every forecast starts from
                                                      (the active rule never evaluates π⁰); then
                                                      the estimate after each of its iterations
                            selection/pretrained_value  π⁰'s measured value, once, where it was evaluated
                                                      (``evaluate_pretrained=True``, the ``best`` rule): a
                                                      series of its own, so π⁰ stands out in the value chart
                            selection/times_chosen    how many iterations the run spent on the lineage so far,
                                                      for every lineage after every iteration (the chosen
                                                      one steps up: an integer staircase that TensorBoard's
                                                      smoothing only rounds, unlike an index that jumps)
                            selection/forecast        forecast ṽ at each choice (finite ones only)
                            selection/forecast_scale  its scale s̃ (finite ones only)
                            selection/iteration       the lineage's iteration count after each of its iterations
    manager/                selection/best_value      best estimate so far (v*): the result, a curve of its own
                            selection/chosen_lineage  index of the lineage each iteration spent on
                            selection/best_lineage    index of the lineage holding v*
                            selection/pseudo_value    v_R, at x = 0
                            selection/choices         text, one line per iteration: the lineage chosen, its
                                                      value, the best so far and where it is (Text tab)
                            budget/spent, budget/train, budget/eval, budget/lost
                            custom_scalars__config__  the custom-scalars layout (below)

The run writes a TensorBoard *custom scalars* layout (the "Custom Scalars" tab, open by default):
category ``sb3-active: selection`` holds, first, the best value so far alone, then every lineage's
``selection/value`` with π⁰'s ``selection/pretrained_value`` marked where evaluated, how many
iterations each lineage got (``selection/times_chosen``), every lineage's forecast, and the budget.
The indices ``chosen_lineage``/``best_lineage`` stay in the Scalars tab (smoothing turns them into
fractions); the ``selection/choices`` text names them.

Smoothing and outlier clipping are settings of TensorBoard's UI, not of the data. With the defaults
(smoothing 0.6, "ignore outliers in chart scaling") a chart is scaled to the 5-95 % quantiles of its
*smoothed* points, so a value that jumps in the last iterations runs off the top.
``http://localhost:6006/#custom_scalars&_smoothingWeight=0`` opens the tab unsmoothed: the best-so-far
curve, whose value repeats from the iteration it is found on and has no other lineage's values beside
it, is then clipped only if its top came in the last one or two of many iterations; unticking "Ignore
outliers in chart scaling" shows every point. Run names are stable (``selection/<lineage>``, no
timestamps), so TensorBoard, which colours runs by name, keeps a lineage's colour from one run dir to
the next as far as its palette allows.

Resume. An iteration is committed to the run dir before its scalars are written, so a kill between
the two leaves a record without points. ``manager/records_written.json`` counts the records written
(after their events are flushed); on resume the callback writes the records of ``run.history`` past
that count, with the budget totals each had then (summed from the history), before the run goes on.
A log dir given for the first time on resume (no events, no count) gets the whole history. A kill
between a flush and the count's update writes that one record's points twice, at the same x.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any

from sb3_active.callbacks.selection import SelectionCallback, SelectionRun
from sb3_active.errors import RunDirError
from sb3_active.storage import atomic_write_json, read_json_file

__all__ = ["LAYOUT_CATEGORY", "LineageTensorBoardCallback", "selection_layout"]

#: title of the custom-scalars category the run writes
LAYOUT_CATEGORY = "sb3-active: selection"
#: file (under ``<log_dir>/manager``) counting the history records whose scalars are written
RECORDS_WRITTEN = "records_written.json"


def selection_layout() -> Any:
    """The custom-scalars layout (``tensorboard.plugins.custom_scalar.layout_pb2.Layout``) of a run."""
    from tensorboard.plugins.custom_scalar import layout_pb2

    def chart(title: str, *tags: str) -> Any:
        return layout_pb2.Chart(title=title, multiline=layout_pb2.MultilineChartContent(tag=list(tags)))

    return layout_pb2.Layout(
        category=[
            layout_pb2.Category(
                title=LAYOUT_CATEGORY,
                closed=False,
                chart=[
                    chart("best value so far (v*), the result, vs transitions spent", r"^selection/best_value$"),
                    chart(
                        "value of every lineage (π⁰: pretrained_value, where evaluated), vs transitions spent",
                        r"^selection/value$",
                        r"^selection/pretrained_value$",
                    ),
                    chart("iterations spent on each lineage (the chosen one steps up)", r"^selection/times_chosen$"),
                    chart("forecast of every lineage at each choice", r"^selection/forecast$"),
                    chart("budget: transitions spent by kind", r"^budget/"),
                ],
            )
        ]
    )


def _finite(x: Any) -> bool:
    return x is not None and math.isfinite(float(x))


def _choice_line(run: SelectionRun, record: dict[str, Any], budget: dict[str, int]) -> str:
    """One iteration in words (markdown): the lineage chosen, its value, the best so far."""
    names = list(run.names)
    what = f"π⁰ of **{record['name']}**" if int(record["iteration"]) == 0 else (
        f"**{record['name']}** (lineage {record['lineage']}), its iteration {record['iteration']}"
    )
    line = f"step {record.get('step', '?')}: {what}: value {float(record['value']):.4g}"
    if record.get("stopped_early"):
        line += f" (stopped early after {record['train_transitions']} transitions)"
    if _finite(record.get("best_value")):
        best = int(record["best_lineage"])
        line += (
            f"; best so far {float(record['best_value']):.4g}: **{names[best]}** iteration {record['best_iteration']}"
        )
    ledger = run.ledger
    total = "" if ledger is None else f"/{ledger.budget}"
    return line + f"; spent {budget['spent']}{total}"


def _layout_summary(layout: Any) -> Any:
    """The summary holding a custom-scalars layout, as ``tensorboard.summary.v1.custom_scalar_pb`` writes it
    (that helper needs TensorFlow; this is the same proto without it)."""
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto

    metadata = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name="custom_scalars"))
    tensor = TensorProto(
        dtype="DT_STRING", string_val=[layout.SerializeToString()], tensor_shape=TensorShapeProto()
    )
    return Summary(value=[Summary.Value(tag="custom_scalars__config__", tensor=tensor, metadata=metadata)])


class LineageTensorBoardCallback(SelectionCallback):
    """Per-lineage TensorBoard scalars of the selection, plus each model's SB3 logs beside them.

    :param log_dir: TensorBoard root (``tensorboard --logdir <log_dir>``)
    :param sb3_logs: point every lineage model's SB3 logger at ``log_dir/lineages/<lineage>``
    """

    def __init__(self, log_dir: str | os.PathLike, sb3_logs: bool = True) -> None:
        self.log_dir = os.fspath(log_dir)
        self.sb3_logs = sb3_logs
        self._writers: dict[str, Any] = {}
        #: the SB3 loggers this callback set, by model id (only those are replaced and closed)
        self._own_loggers: dict[int, Any] = {}

    def _writer(self, *parts: str) -> Any:
        key = "/".join(parts)
        if key not in self._writers:
            from torch.utils.tensorboard import SummaryWriter

            self._writers[key] = SummaryWriter(os.path.join(self.log_dir, *parts))
        return self._writers[key]

    def on_run_start(self, run: SelectionRun) -> None:
        ledger = run.ledger
        if ledger is not None and ledger.spent == 0:
            self._write_start(run)
            self._save_written(0)
        else:
            self._catch_up(run)
        if not self.sb3_logs:
            return
        from stable_baselines3.common.logger import configure

        for lineage in run.lineages:
            model = lineage.model
            current = getattr(model, "_logger", None)
            if getattr(model, "_custom_logger", False) and current is not self._own_loggers.get(id(model)):
                folder = getattr(current, "dir", None)
                warnings.warn(
                    f"lineage '{lineage.name}' has a logger set with model.set_logger (writing to {folder}); "
                    f"tensorboard_log keeps it, so that lineage's own SB3 logs go there, not to "
                    f"{os.path.join(self.log_dir, 'lineages', lineage.dirname)}. The selection scalars are "
                    "written as usual.",
                    stacklevel=2,
                )
                continue
            folder = os.path.join(self.log_dir, "lineages", lineage.dirname)
            logger = configure(folder, ["tensorboard"])
            model.set_logger(logger)
            self._own_loggers[id(model)] = logger

    def _write_start(self, run: SelectionRun) -> None:
        """The layout, v_R and every lineage's iteration-0 point at x = 0 (a run that has spent nothing yet)."""
        manager = self._writer("manager")
        manager._get_file_writer().add_summary(_layout_summary(selection_layout()))
        state = getattr(run, "state", None)
        pseudo = None if state is None else float(state.pseudo_value)
        if pseudo is not None:
            manager.add_scalar("selection/pseudo_value", pseudo, 0)
        for lineage in run.lineages:  # the staircase of iterations spent starts at 0 for everyone
            self._writer("selection", lineage.dirname).add_scalar("selection/times_chosen", 0, 0)
        if getattr(run, "evaluates_pretrained", False):
            # the run evaluates every π⁰ first (evaluate_pretrained): real values come with those records
            for writer in self._writers.values():
                writer.flush()
            return
        for k, lineage in enumerate(run.lineages):
            known = None if state is None else state.pretrained_values[k]
            value = known if known is not None else pseudo
            if _finite(value):
                writer = self._writer("selection", lineage.dirname)
                writer.add_scalar("selection/value", float(value), 0)
                writer.add_scalar("selection/iteration", 0, 0)
        for writer in self._writers.values():
            writer.flush()

    # ------------------------------------------------------------------ records written (resume)
    def _written_path(self) -> str:
        return os.path.join(self.log_dir, "manager", RECORDS_WRITTEN)

    def _save_written(self, n_records: int) -> None:
        atomic_write_json(self._written_path(), {"records": int(n_records)})

    def _records_written(self) -> int | None:
        """Records whose scalars this log dir holds; None when it holds no count (see the module doc)."""
        path = self._written_path()
        if not os.path.exists(path):
            return None
        fix = "delete it to have the whole history written again, or point tensorboard_log at a new folder."
        saved = read_json_file(path, "the count of TensorBoard records written", fix, error=RunDirError)
        if not isinstance(saved, dict) or not isinstance(saved.get("records"), int) or saved["records"] < 0:
            raise RunDirError(f"'{path}' (the count of TensorBoard records written) is corrupt: {saved!r}. Fix: {fix}")
        return saved["records"]

    def _catch_up(self, run: SelectionRun) -> None:
        """Write the committed records that have no points yet (a kill between commit and write)."""
        history = run.history
        written = self._records_written()
        if written is None:
            manager_dir = os.path.join(self.log_dir, "manager")
            has_events = os.path.isdir(manager_dir) and any(
                name.startswith("events.out.tfevents") for name in os.listdir(manager_dir)
            )
            if has_events:  # written by a version that kept no count: leave it as it is
                self._save_written(len(history))
                return
            self._write_start(run)
            written = 0
        totals = {"train": 0, "eval": 0}
        for n, record in enumerate(history):
            totals["train"] += int(record["train_transitions"])
            totals["eval"] += int(record["eval_transitions"])
            if n < written:
                continue
            spent = int(record["transitions_spent"])
            budget = {"spent": spent, **totals, "lost": spent - totals["train"] - totals["eval"]}
            self._write_record(run, record, budget)
        if written != len(history):
            self._save_written(len(history))

    # ------------------------------------------------------------------------------- per record
    def on_iteration_end(self, run: SelectionRun, record: dict[str, Any]) -> None:
        ledger = run.ledger
        assert ledger is not None
        budget = {"spent": ledger.spent, **{kind: ledger.total(kind) for kind in ("train", "eval", "lost")}}
        self._write_record(run, record, budget)
        self._save_written(len(run.history))

    def _write_record(self, run: SelectionRun, record: dict[str, Any], budget: dict[str, int]) -> None:
        """One record's points, flushed; ``budget``: the transitions spent in all and by kind once it ended."""
        dirnames = [lineage.dirname for lineage in run.lineages]
        step_after = int(record["transitions_spent"])
        step_choice = step_after - int(record["train_transitions"]) - int(record["eval_transitions"])
        own = self._writer("selection", dirnames[record["lineage"]])
        own.add_scalar("selection/value", float(record["value"]), step_after)
        own.add_scalar("selection/iteration", int(record["iteration"]), step_after)
        if int(record["iteration"]) == 0 and not record.get("fine_tuned", False):  # π⁰ itself was evaluated
            own.add_scalar("selection/pretrained_value", float(record["value"]), step_after)
        step = int(record["step"]) if "step" in record else len(run.history) - 1
        chosen = [0] * len(dirnames)
        for earlier in list(run.history)[: step + 1]:
            chosen[int(earlier["lineage"])] += 1
        for k, dirname in enumerate(dirnames):
            self._writer("selection", dirname).add_scalar("selection/times_chosen", chosen[k], step_after)
        for k, (mean, scale) in enumerate(
            zip(record.get("forecast_mean") or [], record.get("forecast_scale") or [])
        ):
            if _finite(mean) and _finite(scale):
                writer = self._writer("selection", dirnames[k])
                writer.add_scalar("selection/forecast", float(mean), step_choice)
                writer.add_scalar("selection/forecast_scale", float(scale), step_choice)
        totals = self._writer("manager")
        totals.add_scalar("selection/chosen_lineage", int(record["lineage"]), step_after)
        if _finite(record.get("best_value")):
            totals.add_scalar("selection/best_value", float(record["best_value"]), step_after)
            totals.add_scalar("selection/best_lineage", int(record["best_lineage"]), step_after)
        totals.add_text("selection/choices", _choice_line(run, record, budget), step_after)
        totals.add_scalar("budget/spent", budget["spent"], step_after)
        for kind in ("train", "eval", "lost"):
            totals.add_scalar(f"budget/{kind}", budget[kind], step_after)
        for writer in self._writers.values():
            writer.flush()

    def on_run_end(self, run: SelectionRun) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()
        for lineage in run.lineages:
            logger = getattr(lineage.model, "_logger", None)
            if logger is not None and logger is self._own_loggers.get(id(lineage.model)):
                logger.close()
