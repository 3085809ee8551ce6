# does the synthesizer act better when it reads the agent view at a finer resolution than the
# policy's 64 px? A real camera's frame is far larger than the policy's input; here the env renders
# the agent view a second time at nvs.model.av_source_size for the synthesizer (its training
# demonstrations re-rendered from their states), so the crop around the gripper gets 2x the pixels.
# The policies are the same in both variants: only the synthesizer's input changes.
# A sweep definition read by `python -m synih.ablate nvs_source_size`, not a config group of train.py.
title: the agent view's resolution the synthesizer reads
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_crop=0.36]  # the agent view and its crop, not its reprojection
variants:
  source64: [nvs.model.av_source_size=0]     # the policy's agent view
  source128: [nvs.model.av_source_size=128]
grid: [source64, source128]
