name: mug_cleanup
env_name: MugCleanup
horizon: 500
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 218-379 steps (median 274)
  policy_steps: 6000  # 3x Lift's: open the drawer, put the mug in, close it
  max_steps: 570      # 1.5x the longest expert episode
