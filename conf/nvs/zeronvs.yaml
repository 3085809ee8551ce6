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
  name: ddim             # ddim | dpm | student (the few-step student distilled from this model, nvs.distill)
  num_steps: 50
  guidance_scale: 3.0
  guidance_steps: null   # CFG only on the first k steps (int) or this fraction of them (float); null: all
  amp: auto              # none | bf16 | fp16 | auto: the device's fast low precision, kept only if it matches fp32
  attention: sdpa        # sdpa (diffusers' default: torch scaled_dot_product_attention) | eager
  compile: false         # torch.compile the UNet: true, or a mode ("reduce-overhead" = CUDA graphs on a GPU)
distill:                 # synih.training.nvs_distill.DistillConfig (python train.py stage=distill), GPU sizes
  student_steps: 4
  teacher_steps: 50
  teacher_guidance: 3.0
  num_pairs: 4096
  teacher_batch_size: 32
  num_steps: 5000
  batch_size: 16
  lr: 1.0e-5
  val_frames: 64
