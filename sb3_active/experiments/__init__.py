"""Experiments from configs: the rl-zoo YAML dialect, the experiment stages (dataset,
pretraining, online selection, curve banks), parallel jobs, reports and the CLI.

Public names are imported lazily (as ``sb3_active``'s are), so ``sb3-active --help`` and
``from sb3_active.experiments import load_config`` pay only for the module they use.
"""

from __future__ import annotations

from sb3_active.lazy import lazy_exports

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    # configs (sb3_active.experiments.config)
    "load_config": "sb3_active.experiments.config",
    "load_configs": "sb3_active.experiments.config",
    "ExperimentConfig": "sb3_active.experiments.config",
    "CandidateSpec": "sb3_active.experiments.config",
    "DatasetSpec": "sb3_active.experiments.config",
    "CollectRecipe": "sb3_active.experiments.config",
    "ConfigError": "sb3_active.experiments.config",
    "ConfigWarning": "sb3_active.experiments.config",
    # specs -> SB3 objects
    "build_model": "sb3_active.experiments.build",
    "resolve_hyperparams": "sb3_active.experiments.build",
    # the stages
    "run_experiment": "sb3_active.experiments.stages.run",
    "validate_candidates": "sb3_active.experiments.build",
    "ensure_dataset": "sb3_active.experiments.stages.dataset",
    "pretrain_candidate": "sb3_active.experiments.stages.pretrain",
    "pretrain_candidates": "sb3_active.experiments.stages.pretrain",
    "load_pretrained": "sb3_active.experiments.stages.online",
    "online_plan": "sb3_active.experiments.stages.online",
    "select": "sb3_active.experiments.stages.online",
    "record_bank": "sb3_active.experiments.stages.bank",
    "prepare_run_dir": "sb3_active.experiments.layout",
    "ExperimentError": "sb3_active.errors",
    # the run-directory layout
    "RunPaths": "sb3_active.experiments.layout",
    "run_paths": "sb3_active.experiments.layout",
    "read_experiment": "sb3_active.experiments.layout",
    # reports
    "load_run": "sb3_active.experiments.report",
    "write_report": "sb3_active.experiments.report",
    "write_bank_report": "sb3_active.experiments.report",
    "replay_rules": "sb3_active.experiments.report",
    "print_run_table": "sb3_active.experiments.report",
    "RunRecord": "sb3_active.experiments.report",
    "IterationRecord": "sb3_active.experiments.report",
}

__all__ = [  # noqa: RUF022 - grouped by module, like _EXPORTS
    "load_config",
    "load_configs",
    "ExperimentConfig",
    "CandidateSpec",
    "DatasetSpec",
    "CollectRecipe",
    "ConfigError",
    "ConfigWarning",
    "build_model",
    "resolve_hyperparams",
    "run_experiment",
    "validate_candidates",
    "ensure_dataset",
    "pretrain_candidate",
    "pretrain_candidates",
    "load_pretrained",
    "online_plan",
    "select",
    "record_bank",
    "prepare_run_dir",
    "ExperimentError",
    "RunPaths",
    "run_paths",
    "read_experiment",
    "load_run",
    "write_report",
    "write_bank_report",
    "replay_rules",
    "print_run_table",
    "RunRecord",
    "IterationRecord",
]


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS, __all__)
