# MimicGen's Stack (D0) is robosuite's own Stack; MimicGen tasks use a 32-step prediction horizon.
name: stack
env_name: Stack
pred_horizon: 32
cpu:
  num_demos: 100      # expert episodes: 60-111 steps (median 83)
  policy_steps: 12000 # AV+GT-IH at 3000 / 6000 / 9000 / 12000 steps: 0.57 / 0.63 / 0.72 / 0.73 (results/curves/cpu/stack);
                      #   12000 is the curve's own model, and AV-only gets the same (0.75; at 4000 steps 0.27)
  max_steps: 170      # 1.5x the longest expert episode
