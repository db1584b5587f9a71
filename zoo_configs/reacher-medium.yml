# The paper's experiment (Sec. "Experiments") on the mini-suite dataset sb3active/reacher/medium-v0:
# 4 algorithms (AWAC, IQL, Cal-QL, ReBRAC) x {default, half} batch size x {default, half} learning rate
# = 16 candidates, each pretrained for 200 K gradient steps with the d3rlpy defaults, then a budget of
# 1 M online transitions in iterations of 4 K training + 1 K evaluation transitions (N = 200), rule
# "active_hedge" (the default, chosen on test banks: benchmarks/results/rule_decision.md; the paper's
# "active" is `rule: active`) with window w = 3, four seeds.
#
#   sb3-active run zoo_configs/reacher-medium.yml --behavior-policy PATH/Reacher-v5/medium.zip
#
# The dataset is built on the spot when it is missing (the same recipe as benchmarks/make_datasets.sh):
# point $SB3ACTIVE_BEHAVIOR_DIR at a folder of <EnvId>/medium.zip SB3 checkpoints, or pass
# --behavior-policy. The paper's scale takes days on 2 cores: scale pretrain_steps and budget down
# (e.g. !!float 2e4 and !!float 1e5) for a first look.
reacher-medium:
  env_id: Reacher-v5
  dataset:
    id: sb3active/reacher/medium-v0
    collect:
      policy: $SB3ACTIVE_BEHAVIOR_DIR/Reacher-v5/medium.zip
      n_steps: 100000
      seed: 0
  candidates:
    - algo: [awac, iql]
      grid:
        batch_size: [default, x0.5]
        learning_rate: [default, x0.5]
    - algo: calql                           # Cal-QL has two learning rates (critic 3e-4, actor 1e-4):
      grid:                                 # "a+b" halves both together
        batch_size: [default, x0.5]
        learning_rate+actor_learning_rate: [default, x0.5]
    - algo: rebrac
      grid:
        batch_size: [default, x0.5]
        learning_rate: [default, x0.5]
  pretrain_steps: !!float 2e5
  budget: !!float 1e6
  train_steps: 4000
  eval_steps: 1000
  rule: active_hedge
  rule_kwargs:
    window: 3
  seeds: [0, 1, 2, 3]
  fixed_reset_seed: 0
