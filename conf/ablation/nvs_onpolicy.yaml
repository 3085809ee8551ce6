# does the synthesizer act better once it has also trained on the states the policy drives to?
# Each round the paper's dual-view policy acts on the last round's synthesized view on fresh seeds
# (nvs.onpolicy.trials of them, from seed_start: never an evaluation scene), the simulator renders
# the real in-hand camera along the way, and the synthesizer trains nvs.onpolicy.num_steps more
# steps on the demonstrations pooled with every round's frames (DAgger, applied to the synthesizer).
# share10 keeps the demonstrations at 90 % of every batch (uniform pooling gives the on-policy
# frames about half, nearly all of them from failed trials).
# The policies are the same in every variant: they never see a synthesized view in training.
# A sweep definition read by `python -m synih.ablate nvs_onpolicy`, not a config group of train.py.
title: synthesizer training rounds on the policy's own trials
views: [av_synih]
common: [nvs.model.av_warp=false, nvs.model.av_source_size=0, nvs.model.av_crop=0.36]  # the agent view and its crop: the synthesizer it was measured with
variants:
  rounds0: []                          # the demonstrations alone (the default)
  rounds1: [nvs.onpolicy.rounds=1]
  rounds2: [nvs.onpolicy.rounds=2]
  rounds1_share10: [nvs.onpolicy.rounds=1, nvs.onpolicy.share=0.1]
grid: [rounds0, rounds1, rounds2, rounds1_share10]
