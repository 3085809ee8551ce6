# does the synthesizer act better when geometry places what the agent view sees? With an RGB-D
# agent camera, every agent-view pixel is lifted by its depth and drawn where the wrist camera
# would see it (nvs.model.av_warp, nvs=small's default); the UNet fills in the rest. Against the
# agent view plus its crop around the gripper (the default before). The policies are the same in
# every variant.
# A sweep definition read by `python -m synih.ablate nvs_warp`, not a config group of train.py.
title: the synthesizer's condition (agent view and crop, or its reprojection)
views: [av_synih]
variants:
  crop: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0.36]
  warp: []                                  # nvs=small's default
grid: [crop, warp]
