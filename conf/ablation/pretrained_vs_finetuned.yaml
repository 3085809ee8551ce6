# the paper's recipe at CPU scale: a multi-task prior (one synthesizer trained on the five other
# tasks' demonstrations, never on the target: collect them first with
#   python train.py --multirun stage=collect task=can,square,stack,coffee,mug_cleanup)
# used as it is, adapted to the target by LoRA (rank 16 on the small UNet) or by full fine-tuning,
# next to the target-only model; every arm trains the same number of target steps. Add
# nvs.train.num_demos=5 (10, 25, ...) to adapt on fewer target demonstrations. `base` is trained
# first (stage=nvs with these overrides); its model directory replaces <base>. Paper scale, no
# base job (your overrides come last and win):
#   python -m synih.ablate pretrained_vs_finetuned --base ZERONVS.ckpt --only pretrained,lora \
#     nvs=zeronvs profile=paper nvs.train.lora_rank=128 nvs.train.lora_alpha=256
# A sweep definition read by `python -m synih.ablate pretrained_vs_finetuned`, not a config group.
title: multi-task prior vs target-only synthesizer
views: [av_synih]
base: ["nvs.pretrain.tasks=[can,square,stack,coffee,mug_cleanup]", ++nvs.frozen=true]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0]  # the full agent view alone: the synthesizer it was measured with
variants:
  target_only: []
  pretrained: [++nvs.base=<base>, ++nvs.frozen=true]
  lora: [++nvs.base=<base>, nvs.train.finetune=lora]
  full: [++nvs.base=<base>, nvs.train.finetune=full]
grid: [pretrained, lora, full]
