name: lift
env_name: Lift
