name: coffee
env_name: Coffee
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 207-234 steps (first 2 measured)
  policy_steps: 6000  # 3x Lift's: grasp the pod, insert it, close the lid
  max_steps: 350      # 1.5x the longest expert episode
