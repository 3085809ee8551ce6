name: can
env_name: PickPlaceCan
cpu:
  num_demos: 100      # expert episodes: 96-204 steps (median 135)
  policy_steps: 4000  # twice Lift's: a longer, two-phase task (grasp, then carry to the bin)
  max_steps: 300      # 1.5x the longest expert episode
