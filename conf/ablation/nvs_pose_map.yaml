# does the synthesizer use the pose once it arrives as a per-pixel ray map (Plücker coordinates
# of the in-hand camera's rays in the agent view's frame, 6 UNet input channels) beside the
# ZeroNVS token? The inputs removed one at a time, as in nvs_inputs (which has no ray map).
# A sweep definition read by `python -m synih.ablate nvs_pose_map`, not a config group of train.py.
title: synthesizer inputs with a Plücker ray map (full / pose only / image only)
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0]  # the full agent view alone: the synthesizer it was measured with
variants:
  full: [++nvs.model.pose_map=plucker]
  pose_only: [++nvs.model.pose_map=plucker, ++nvs.model.condition=pose_only]
  image_only: [++nvs.model.pose_map=plucker, ++nvs.model.condition=image_only]
grid: [full, pose_only, image_only]
