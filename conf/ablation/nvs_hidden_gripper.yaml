# training that covers the gripper in half the agent views (nvs.train.hide_gripper_prob=0.5: a
# square of half the image height over the hand and most of the arm, shifted at random, and a
# decoy square elsewhere, so the squares' places do not say where the gripper is), so the
# Plücker-conditioned synthesizer has to place the gripper from T_AV->IH. Every variant is also
# scored with the gripper covered in all held-out agent views (eval.nvs_hide_gripper, the "PSNR,
# gripper hidden" column). visible is nvs_pose_map's full variant (the same model).
# A sweep definition read by `python -m synih.ablate nvs_hidden_gripper`, not a config group of train.py.
title: gripper hidden in half the training agent views (Plücker map)
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0]  # the full agent view alone: the synthesizer it was measured with
variants:
  visible: [++nvs.model.pose_map=plucker]
  hidden: [++nvs.model.pose_map=plucker, nvs.train.hide_gripper_prob=0.5]
  hidden_image_only: [++nvs.model.pose_map=plucker, nvs.train.hide_gripper_prob=0.5, ++nvs.model.condition=image_only]
grid: [visible, hidden, hidden_image_only]
