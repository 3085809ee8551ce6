# what a real RGB-D camera's depth costs the reprojecting synthesizer in closed loop. The models
# are those of the main run (exact simulator depth in training); the noise only enters evaluation:
# sigma at 1 m growing with z^2, and a share of pixels without a reading (a RealSense D4xx: ~5 mm).
# A sweep definition read by `python -m synih.ablate depth_noise`, not a config group of train.py.
title: success vs the agent camera's depth noise (reprojecting synthesizer)
views: [av_synih]
variants:
  exact: [eval.depth_noise.sigma_mm=0, eval.depth_noise.holes=0]
  5mm: [eval.depth_noise.sigma_mm=5]
  5mm_holes10: [eval.depth_noise.sigma_mm=5, eval.depth_noise.holes=0.1]
  20mm: [eval.depth_noise.sigma_mm=20]
  50mm: [eval.depth_noise.sigma_mm=50]
