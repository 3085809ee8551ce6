# the synthesizer at 32 px (upsampled to the policy's 64 px) or at the policy's own 64 px, trained
# for equal time: a 64 px training step costs 3.23x a 32 px one on this CPU (bench/train_speed.py
# --nvs-sizes 32,64: 1041 vs 322 ms, one thread), so 2000 / 3.23 = 620 steps.
# A sweep definition read by `python -m synih.ablate nvs_resolution`, not a config group of train.py.
title: synthesizer resolution (32 px vs 64 px at equal training time)
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0]  # the full agent view alone: the synthesizer it was measured with
variants:
  px32: []                                              # the default synthesizer (2000 steps)
  px64: [nvs.model.image_size=64, nvs.train.num_steps=620]
grid: [px32, px64]
