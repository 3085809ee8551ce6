name: square
env_name: NutAssemblySquare
cpu:
  num_demos: 100      # expert episodes: 102-203 steps (median 144)
  policy_steps: 6000  # 3x Lift's: fine placement of the nut on the peg
  max_steps: 300      # 1.5x the longest expert episode
