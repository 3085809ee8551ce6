# the policy's random-crop ratio under the three view configs.
# A sweep definition read by `python -m synih.ablate crop`, not a config group of train.py.
title: policy random-crop ratio
views: [av, av_gtih, av_synih]
variants:
  crop0.8: [policy.crop_ratio=0.8]
  crop0.9: [policy.crop_ratio=0.9]
  crop1.0: [policy.crop_ratio=1.0]
