# `make demo`: the whole pipeline on a cheap task in a few minutes on 2 CPU cores.
#
#   sb3-active run zoo_configs/demo.yml            (what `make demo` runs)
#
# rl-baselines3-zoo dialect: the top-level key is the experiment name, !!float for 1e4-style numbers,
# policy_kwargs as a Python string, lin_<value> for a linear schedule.
demo:
  env_id: InvertedPendulum-v5
  dataset:
    id: sb3active/inverted-pendulum/demo-v0     # a local Minari dataset ...
    collect:                                    # ... built with this recipe when it is missing
      policy: train                             # "random", an SB3 checkpoint .zip, or "train":
      train:                                    #   train a behaviour policy first (SB3 SAC, online)
        algo: sac
        steps: 3000
        hyperparams:
          learning_starts: 500
          policy_kwargs: "dict(net_arch=[64, 64])"
      n_steps: 10000                            # transitions to record
      action_noise: 0.2                         # Gaussian noise on the behaviour actions
      seed: 0
  candidates:                                   # each entry expands to algo x grid (Cartesian product)
    - algo: [td3bc, iql, awac, calql]           # 4 algorithms ...
      hyperparams:                              # ... with these fixed hyperparameters
        batch_size: 128
        learning_starts: 0
        policy_kwargs: "dict(net_arch=[64, 64])"
  pretrain_steps: 2000                          # offline gradient steps per candidate
  budget: 24000                                 # online transitions, training + evaluation
  train_steps: 1000                             # per iteration: fine-tune on 1000 transitions ...
  eval_steps: 1000                              # ... then evaluate on 1000 (N = 24000 // 2000 = 12)
  rule: active_hedge                            # the default; also active (the paper's), active_auto, active_commit, halving, ucb, fta, fts, best, random, ...
  rule_kwargs:
    window: 3
  seeds: [0]
  fixed_reset_seed: 0                           # the downstream task's fixed initial state
