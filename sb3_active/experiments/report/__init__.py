"""Reports of runs and curve banks: ``report.md``, PNG plots (matplotlib, Agg) and a terminal table (rich).

For a run directory (``sb3-active run``; read through ``sb3_active.experiments.layout``, the online
stage from its committed ``online/state.json`` exactly as ``ActiveSelectionManager`` writes it):

* ``lineage_values.png``: every lineage's value estimate after each of its fine-tuning
  iterations, against the transitions spent so far (training + evaluation), with the
  points where selection switched lineage marked;
* ``budget_per_candidate.png``: transitions allocated to each candidate;
* ``best_value.png``: the best value estimate found so far against transitions spent.

For a curve bank (``sb3-active replay``): ``bank_scores.png`` (every rule's normalized
score, mean ± std over replay seeds) and ``bank_curves.png`` (the recorded curves).

One module per part: :mod:`.records` (a run dir read back), :mod:`.plots`, :mod:`.tables`, :mod:`.run_report`
(``report.md`` of a run and the experiment summary) and :mod:`.bank_report` (rules replayed on a bank).
"""

from sb3_active.experiments.report.bank_report import replay_rules, write_bank_report
from sb3_active.experiments.report.plots import (
    plot_bank_curves,
    plot_bank_scores,
    plot_best_value,
    plot_budget,
    plot_lineage_values,
)
from sb3_active.experiments.report.records import (
    HISTORY_NUMBERS,
    IterationRecord,
    RunRecord,
    history_records,
    load_run,
)
from sb3_active.experiments.report.run_report import write_experiment_summary, write_report
from sb3_active.experiments.report.tables import candidate_rows, markdown_table, print_run_table, rich_table

__all__ = [
    "HISTORY_NUMBERS",
    "IterationRecord",
    "RunRecord",
    "candidate_rows",
    "history_records",
    "load_run",
    "markdown_table",
    "plot_bank_curves",
    "plot_bank_scores",
    "plot_best_value",
    "plot_budget",
    "plot_lineage_values",
    "print_run_table",
    "replay_rules",
    "rich_table",
    "write_bank_report",
    "write_experiment_summary",
    "write_report",
]
