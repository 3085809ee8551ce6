# what the synthesizer uses: the agent view blanked (pose only) or the pose zeroed
# (image only), in training and sampling (NVSConfig.condition).
# A sweep definition read by `python -m synih.ablate nvs_inputs`, not a config group of train.py.
title: synthesizer inputs (full / pose only / image only)
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0]  # the full agent view alone: the synthesizer it was measured with
variants:
  full: []                        # the default (condition: full): the main run's synthesizer, reused
  pose_only: [++nvs.model.condition=pose_only]
  image_only: [++nvs.model.condition=image_only]
