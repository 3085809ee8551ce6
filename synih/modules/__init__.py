"""TensorDict modules: encoders, normalizers, the visuomotor policy, NVS, checkpoints."""
