# flow matching policy vs Diffusion Policy under the three view configs.
# A sweep definition read by `python -m synih.ablate backbone`, not a config group of train.py.
title: policy backbone (flow matching vs diffusion)
views: [av, av_gtih, av_synih]
variants:
  fmp: [backbone=fmp]
  dp: [backbone=dp]
