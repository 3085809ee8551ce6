# @package _global_
# The paper's settings, for a GPU machine.
collect:
  num_demos: 200
  workers: 8
env:
  image_size: 84
