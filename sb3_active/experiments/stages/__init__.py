"""The end-to-end experiment behind ``sb3-active run/pretrain/select/bank``: its stages.

Dataset (collected if missing, ``dataset``) -> pretraining (parallel jobs, ``pretrain``) -> online selection
(``ActiveO2O``, ``online``) -> report, for every experiment seed, each in its own run directory (the layout
and its identity checks: ``sb3_active.experiments.layout``); a curve bank (``bank``) instead of the online
stage. ``run`` orchestrates them; the dry build of every candidate is ``experiments.build.validate_candidates``.

Steps are idempotent: a candidate already pretrained is skipped, an online stage that
has spent its budget does nothing, a recorded lineage is not recorded again.
"""

from __future__ import annotations

from sb3_active.experiments.stages.bank import record_bank, record_lineage_job
from sb3_active.experiments.stages.dataset import ensure_dataset, wrapped_data
from sb3_active.experiments.stages.online import check_pretrained, load_pretrained, online_plan, select
from sb3_active.experiments.stages.pretrain import pretrain_candidate, pretrain_candidates
from sb3_active.experiments.stages.run import run_experiment

__all__ = [
    "check_pretrained",
    "ensure_dataset",
    "load_pretrained",
    "online_plan",
    "pretrain_candidate",
    "pretrain_candidates",
    "record_bank",
    "record_lineage_job",
    "run_experiment",
    "select",
    "wrapped_data",
]
