# @package _global_
# The paper's settings, for a GPU machine: ResNet-18 per view, UNet (256, 512, 1024), obs horizon 2,
# prediction horizon from the task (64 RoboMimic / 32 MimicGen), batch 256, 50 seeds x 3 repeats.
# Pair with nvs=zeronvs nvs.checkpoint=/path/to/zeronvs.ckpt for the paper's synthesizer.
collect:
  num_demos: 200
  workers: 8
env:
  image_size: 84
policy:
  train:
    num_steps: 100000
eval:
  num_seeds: 50
  repeats: 3
  workers: 8
  videos: 4
