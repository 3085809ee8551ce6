# Deterministic baseline synthesizer: the same network as nvs=small, conditioned on the full agent
# view (in c_concat, no gripper crop) + the CLIP-style token from image embedding and pose, trained with
# an L1 loss to output the in-hand image in one pass — no noise, no sampler, no guidance.
name: regression
preset: small
model:                   # NVSConfig overrides
  objective: regression
  regression_loss: l1
  image_size: 64
  cond_drop_prob: 0.0    # no unconditional branch to learn
train:                   # NVSTrainerConfig
  num_steps: 3000        # the time budget (profile) ends training first on a CPU
  time_budget_s: 600
  batch_size: 32
  lr: 5.0e-4
  warmup_steps: 10
  val_every: 50
  val_frames: 32
  val_steps: 1
  checkpoint_every: 50
sampler:                 # ignored by the regression objective (kept so every nvs= has the same keys)
  name: ddim
  num_steps: 1
  guidance_scale: 1.0
