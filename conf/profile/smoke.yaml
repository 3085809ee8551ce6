# @package _global_
# The whole pipeline in minutes, for tests: tiny data and models, same code paths.
collect:
  num_demos: 3
  workers: 1
env:
  image_size: 32
