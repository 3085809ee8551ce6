name: coffee
env_name: Coffee
pred_horizon: 32
