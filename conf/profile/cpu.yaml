# @package _global_
# Default: real but small settings that run on a 2-core CPU.
collect:
  num_demos: 40
env:
  image_size: 64
