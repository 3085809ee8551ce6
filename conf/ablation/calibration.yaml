# how much hand-eye calibration error Syn-IH tolerates. The models are those of the
# main run (the noise only enters evaluation); rotation and translation are swept separately.
# A sweep definition read by `python -m synih.ablate calibration`, not a config group of train.py.
title: success vs hand-eye calibration error (T_AV->IH @ E)
views: [av_synih]
plot: line
variants:
  exact: [eval.pose_noise.rot_deg=0, eval.pose_noise.trans_mm=0]
  rot0.5deg: [eval.pose_noise.rot_deg=0.5]
  rot1deg: [eval.pose_noise.rot_deg=1]
  rot2deg: [eval.pose_noise.rot_deg=2]
  rot5deg: [eval.pose_noise.rot_deg=5]
  rot10deg: [eval.pose_noise.rot_deg=10]
  trans2mm: [eval.pose_noise.trans_mm=2]
  trans5mm: [eval.pose_noise.trans_mm=5]
  trans10mm: [eval.pose_noise.trans_mm=10]
  trans20mm: [eval.pose_noise.trans_mm=20]
  trans50mm: [eval.pose_noise.trans_mm=50]
