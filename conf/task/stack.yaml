# MimicGen's Stack (D0) is robosuite's own Stack; MimicGen tasks use a 32-step prediction horizon.
name: stack
env_name: Stack
pred_horizon: 32
