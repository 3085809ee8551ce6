# a base synthesizer trained on another task (the CPU stand-in for pretrained
# ZeroNVS), used as it is and LoRA-fine-tuned (rank 16 on the small UNet) on the target task,
# next to the target-only model. `base` is trained first (stage=nvs with these overrides); its
# model directory replaces <base>. Paper scale, no base job (your overrides come last and win):
#   python -m synih.ablate pretrained_vs_finetuned --base ZERONVS.ckpt --only pretrained,finetuned \
#     nvs=zeronvs profile=paper nvs.train.lora_rank=128 nvs.train.lora_alpha=256
# A sweep definition read by `python -m synih.ablate pretrained_vs_finetuned`, not a config group.
title: pretrained vs fine-tuned synthesizer
views: [av_synih]
base: [task=can]
variants:
  target_only: []
  pretrained: [++nvs.base=<base>, ++nvs.frozen=true]
  finetuned: [++nvs.base=<base>, ++nvs.train.finetune=lora, ++nvs.train.lora_rank=16, ++nvs.train.lora_alpha=32]
grid: [pretrained, finetuned]
