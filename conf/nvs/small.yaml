# CPU-sized synthesizer of the ZeroNVS class (synih.modules.nvs.NVSConfig preset "small": pixel
# space, UNet (32, 64, 128), tiny CLIP-style encoder, one cross-attention token), trained from
# scratch on the task's demonstrations. Measured on Lift (2-core CPU, 9 min): x0-prediction with
# zero terminal SNR learns fastest and 1 DDIM step gives the best held-out PSNR (19.3 dB vs
# 17.9 dB for the mean in-hand image); epsilon prediction outputs noise at this budget. In the
# pipeline, 400 steps (173 s) gave 19.2 dB and 60% direct success, the full 480 s budget 20.4 dB
# and 87%.
name: small
preset: small
model:                   # NVSConfig overrides
  image_size: 32         # model resolution; camera images are resized inside the module
  prediction_type: sample
  zero_terminal_snr: true
  num_inference_steps: 1
  guidance_scale: 1.0
train:                   # NVSTrainerConfig
  num_steps: 3000         # the time budget (profile) ends training first on a CPU
  time_budget_s: 600
  batch_size: 16
  lr: 1.0e-3
  warmup_steps: 10
  val_every: 50
  val_frames: 32
  val_steps: 1
  checkpoint_every: 50
sampler:
  name: ddim
  num_steps: 1
  guidance_scale: 1.0
