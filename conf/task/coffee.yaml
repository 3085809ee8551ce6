name: coffee
env_name: Coffee
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 168-267 steps (median 198)
  policy_steps: 16000 # grasp the pod, insert it, close the lid: AV+GT-IH 0.10 / 0.30 / 0.50 / 0.70
                      # at 4000 / 8000 / 12000 / 16000 steps, still rising (~55 min of one core);
                      # the six-task run at 16000: AV 0.60, AV+GT-IH 0.65
  max_steps: 400      # 1.5x the longest expert episode
