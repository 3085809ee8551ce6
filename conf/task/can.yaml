name: can
env_name: PickPlaceCan
