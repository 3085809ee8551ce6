name: mug_cleanup
env_name: MugCleanup
horizon: 500
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 218-379 steps (median 274)
  policy_steps: 6000  # 3x Lift's: open the drawer, put the mug in, close it; AV+GT-IH 0.38 here,
                      # and its learning curve levels off at 0.37-0.40 from 8000 to 12000 steps
  max_steps: 570      # 1.5x the longest expert episode
