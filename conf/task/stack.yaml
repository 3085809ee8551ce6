# MimicGen's Stack (D0) is robosuite's own Stack; MimicGen tasks use a 32-step prediction horizon.
name: stack
env_name: Stack
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 60-111 steps (median 83)
  policy_steps: 4000  # twice Lift's: grasp one cube, place it on a second one
  max_steps: 170      # 1.5x the longest expert episode
