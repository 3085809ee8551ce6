# The paper: ZeroNVS (256 px, CLIP ViT-L/14) loaded from the user's checkpoint, LoRA fine-tuned.
# python train.py nvs=zeronvs nvs.checkpoint=/path/to/zeronvs.ckpt profile=paper
name: zeronvs
preset: zeronvs
checkpoint: null     # path to zeronvs.ckpt (never downloaded; torch.load(weights_only=False): only files you trust)
model: {}
train:
  finetune: lora
  lora_rank: 128
  lora_alpha: 256
  lora_dropout: 0.1
  train_cc_projection: true
  cc_projection_lr_scale: 10.0
  batch_size: 64
  grad_accum: 2
  lr: 2.5e-5
  num_steps: 5000
  val_steps: 50
  val_guidance: 3.0
sampler:
  name: ddim
  num_steps: 50
  guidance_scale: 3.0
