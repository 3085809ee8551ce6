name: coffee
env_name: Coffee
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 168-267 steps (median 198)
  policy_steps: 6000  # 3x Lift's: grasp the pod, insert it, close the lid; AV+GT-IH 0.38 here,
                      # its learning curve still rises at 12000 steps (0.50); 16000 steps give 0.70
  max_steps: 400      # 1.5x the longest expert episode
