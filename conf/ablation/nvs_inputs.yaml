# what the synthesizer uses: the agent view blanked (pose only) or the pose zeroed
# (image only), in training and sampling (NVSConfig.condition).
# A sweep definition read by `python -m synih.ablate nvs_inputs`, not a config group of train.py.
title: synthesizer inputs (full / pose only / image only)
views: [av_synih]
variants:
  full: []                        # the default (condition: full): the main run's synthesizer, reused
  pose_only: [++nvs.model.condition=pose_only]
  image_only: [++nvs.model.condition=image_only]
