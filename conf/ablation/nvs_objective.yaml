# does a generative synthesizer matter, or does a one-pass regressor suffice?
# A sweep definition read by `python -m synih.ablate nvs_objective`, not a config group of train.py.
title: synthesizer objective (diffusion vs regression)
views: [av_synih]
variants:
  diffusion: [nvs=small]
  regression: [nvs=regression]
