"""Experiment configs in rl-baselines3-zoo's YAML dialect.

One file holds one or more experiments; each top-level key is an experiment name::

    hopper-medium:                         # experiment name (``sb3-active run FILE -n hopper-medium``)
      env_id: Hopper-v5
      dataset:
        id: sb3active/hopper/medium-v0     # a Minari id (local, or remote with ``download: true``)
        collect:                           # recipe used only when the dataset is missing
          policy: $SB3ACTIVE_BEHAVIOR_DIR/Hopper-v5/medium.zip   # "random", a checkpoint, or train: {...}
          n_steps: !!float 1e5
      candidates:                          # every entry is expanded as a Cartesian product
        - algo: [awac, iql, calql, rebrac]
          hyperparams:                     # fixed hyperparameters, as in rl-zoo
            policy_kwargs: "dict(net_arch=[256, 256])"
          grid:                            # one axis per key; "default" = the algorithm's default,
            batch_size: [default, x0.5]    #   "x0.5" = half of it, a number = that value,
            learning_rate: [default, x0.5] #   "lin_3e-4" = a linear schedule from 3e-4 to 0;
                                           #   "a+b: [...]" sets a and b together
      pretrain_steps: !!float 2e5          # offline gradient steps per candidate
      budget: !!float 1e6                  # online transitions, training + evaluation
      train_steps: 4000                    # training transitions per iteration
      eval_steps: 1000                     # evaluation transitions per iteration
      rule: active_hedge
      rule_kwargs: {window: 3}
      seeds: [0, 1, 2, 3]                  # independent repetitions of the whole experiment

The loader mirrors rl-zoo's habits: ``!!float 1e6`` for scientific notation (plain
``1e6`` is also read as a number, YAML 1.2 style), ``policy_kwargs`` as a Python
string (parsed with a restricted evaluator: literals, ``dict(...)`` and ``nn.<Activation>``
only, never ``eval``), ``lin_<value>`` for linear schedules, ``noise_type`` /
``noise_std`` for Gaussian or Ornstein-Uhlenbeck action noise. Every key is validated; a mistake
raises one :class:`ConfigError` naming the file, the key and the allowed values, before anything
is trained.

An entry of rl-baselines3-zoo's ``hyperparams/*.yml`` can be pasted unchanged as a candidate's
``hyperparams`` (YAML anchors and ``<<:`` merges included): ``policy`` is the candidate's policy,
``n_timesteps`` is ignored with a :class:`ConfigWarning`, ``normalize`` maps to observation
normalisation with the dataset's statistics, ``n_envs: 1`` is accepted and more refused,
``train_freq: [1, "episode"]``, ``replay_buffer_class`` / ``replay_buffer_kwargs`` and
``policy_kwargs`` strings are read as the zoo reads them; ``env_wrapper`` and ``frame_stack`` wrap
the experiment's env *and* its offline data (the data is replayed through the wrappers,
``sb3_active.data.wrap_offline_data``), so every candidate of an experiment must agree on them;
``callback`` builds the zoo's callbacks for each lineage of that candidate; ``vec_env_wrapper`` is
refused (each lineage runs one plain env): see :mod:`.zoo_compat`.

The modules, one concept each:

* :mod:`.yaml_io`: the YAML loader and the entry points :func:`load_config` / :func:`load_configs`;
* :mod:`.sections`: one experiment's sections parsed into an :class:`ExperimentConfig`;
* :mod:`.grid`: the ``candidates`` entries expanded over their grids;
* :mod:`.zoo_compat`: the rl-zoo key mapping, env wrappers and callbacks;
* :mod:`.validate`: the validator primitives, seeds, devices, hyperparameter values and ranges;
* :mod:`.pyexpr`: the safe ``policy_kwargs`` evaluator;
* :mod:`.algorithms`: the algorithm registry and each algorithm's hyperparameters;
* :mod:`.schema`: the dataclasses.

Specs become SB3 objects in ``sb3_active.experiments.build`` (``build_model``).
"""

from sb3_active.errors import ConfigError
from sb3_active.experiments.config.algorithms import (
    algorithm_registry,
    hyperparameter_names,
    stock_algorithms,
)
from sb3_active.experiments.config.pyexpr import parse_policy_kwargs
from sb3_active.experiments.config.schema import CandidateSpec, CollectRecipe, DatasetSpec, ExperimentConfig
from sb3_active.experiments.config.validate import MAX_SEED, device_problem
from sb3_active.experiments.config.yaml_io import load_config, load_configs
from sb3_active.experiments.config.zoo_compat import (
    FRAME_STACK_CLASS,
    ConfigWarning,
    build_callbacks,
    import_path,
    parse_callbacks,
    parse_env_wrappers,
    resolve_env_wrappers,
)

__all__ = [
    "FRAME_STACK_CLASS",
    "MAX_SEED",
    "CandidateSpec",
    "CollectRecipe",
    "ConfigError",
    "ConfigWarning",
    "DatasetSpec",
    "ExperimentConfig",
    "algorithm_registry",
    "build_callbacks",
    "device_problem",
    "hyperparameter_names",
    "import_path",
    "load_config",
    "load_configs",
    "parse_callbacks",
    "parse_env_wrappers",
    "parse_policy_kwargs",
    "resolve_env_wrappers",
    "stock_algorithms",
]
