name: mug_cleanup
env_name: MugCleanup
horizon: 500
pred_horizon: 32
