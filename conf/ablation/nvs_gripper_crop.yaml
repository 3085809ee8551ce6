# does the synthesizer act better when it also reads the agent view cropped around the gripper
# (nvs.model.av_crop: a square of that many metres where T_AV->IH projects the wrist camera's
# surroundings, at the camera's resolution, as more UNet input channels)? Scored with the gripper
# covered too (eval.nvs_hide_gripper): the crop then shows the grey square.
# A sweep definition read by `python -m synih.ablate nvs_gripper_crop`, not a config group of train.py.
title: synthesizer with the agent view cropped around the gripper
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0]  # the agent view itself, not its reprojection
variants:
  full_frame: [nvs.model.av_crop=0]
  crop0.36: [nvs.model.av_crop=0.36]
grid: [full_frame, crop0.36]
