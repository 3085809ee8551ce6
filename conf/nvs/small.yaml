# CPU-sized synthesizer of the ZeroNVS class (synih.modules.nvs.NVSConfig preset "small"),
# trained from scratch on the task's demonstrations.
name: small
preset: small
model: {}            # NVSConfig field overrides
train:               # NVSTrainerConfig
  num_steps: 2000
  batch_size: 32
  lr: 2.0e-4
sampler:
  name: ddim
  num_steps: 20
  guidance_scale: 1.0
