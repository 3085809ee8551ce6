# does a synthesizer trained longer act better? profile=cpu's steps (the task's cpu.nvs_steps, 2000)
# against three and four times as many; each longer run continues the last checkpoint of the
# shorter one before it (a constant LR schedule), so it costs only the added steps.
# A sweep definition read by `python -m synih.ablate nvs_steps`, not a config group of train.py.
title: synthesizer training steps
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0.36]  # the agent view and its crop: the synthesizer it was measured with
variants:
  steps2000: []                         # profile=cpu's default
  steps6000: [nvs.train.num_steps=6000]
  steps8000: [nvs.train.num_steps=8000]
grid: [steps2000, steps6000, steps8000]
