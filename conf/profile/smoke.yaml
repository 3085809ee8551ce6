# @package _global_
# The whole pipeline in minutes, for tests: tiny data and models, same code paths.
collect:
  num_demos: 3
  workers: 1
  val_ratio: 0.34     # demo_2 is held out
env:
  image_size: 32
policy:
  width: 8
  stem_pool: false
  down_dims: [32, 64]
  feature_dim: 32
  num_keypoints: 8
  batch_size: 8
  train:
    num_steps: 20
    warmup_steps: 2
    checkpoint_every: 10
    val_every: 10
    log_every: 5
nvs:
  model:
    image_size: 16
    unet_channels: [32, 64]
    unet_attention: [false, true]
    unet_heads: 2
    clip_image_size: 16
    clip_patch_size: 8
    clip_width: 32
    clip_layers: 1
    clip_heads: 2
    clip_mlp_dim: 64
    embed_dim: 32
  train:
    num_steps: 20
    time_budget_s: null
    batch_size: 8
    warmup_steps: 0
    checkpoint_every: 10
    val_every: 10
    log_every: 5
    val_frames: 8
    val_batch_size: 8
    val_steps: 1
eval:
  num_seeds: 2
  repeats: 2
  max_steps: 16
  workers: 1
  videos: 0
  nvs_frames: 16
