# @package _global_
# Default: real but small settings for a 2-core CPU (the same code as profile=paper, smaller numbers).
# Measured on Lift (2-core CPU): the dual-view FMP below reached 19/20 with the real in-hand view
# and the AV-only one 16/20 after 2000 steps (~9 and ~6 min of training).
# Sizes that depend on the task (demonstrations, training steps, episode limit, image size,
# observation horizon) come from the task file's `cpu:` block (shared defaults in config.yaml).
collect:
  num_demos: ${task.cpu.num_demos}
env:
  image_size: ${task.cpu.image_size}
task:
  pred_horizon: 16        # paper: 64 (RoboMimic) / 32 (MimicGen)
policy:
  obs_horizon: ${task.cpu.obs_horizon}
  n_action_steps: 8
  width: 8                # ResNet-18 with 8 base channels (paper: 64)
  stem_pool: false        # keep a 4x4+ feature map at 64 px
  num_keypoints: 32
  feature_dim: 128
  down_dims: [64, 128, 256]
  batch_size: 32
  train:
    num_steps: ${task.cpu.policy_steps}
    lr: 1.0e-3
    warmup_steps: 50
    ema_max_decay: 0.999
    checkpoint_every: 500
    val_every: 500
    log_every: 100
nvs:
  train:
    num_steps: ${task.cpu.nvs_steps}   # a step count, not a time budget: a busy machine gets the same model
    time_budget_s: null
eval:
  num_seeds: 20
  repeats: 3
  max_steps: ${task.cpu.max_steps}
  workers: 2              # one persistent ParallelEnv of 2 workers (~1.9x the env throughput of 1)
