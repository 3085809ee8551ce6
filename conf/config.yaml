# synih experiment config. Groups are orthogonal: task (what to solve), views (which cameras the
# policy sees and who provides the in-hand image), backbone (policy objective), nvs (synthesizer),
# profile (how big: smoke / cpu / paper), logger. A profile only sets sizes.
defaults:
  - _self_
  - task: lift
  - views: av_synih
  - backbone: fmp
  - nvs: small
  - logger: wandb
  - profile: cpu

stage: all            # collect | nvs | policy | eval | all (all: run each stage whose artifact is missing)
seed: 0
device: auto          # auto -> cuda if available, else cpu

task:                 # defaults shared by every task; a task file overrides only what differs
  robot: Panda
  horizon: 400        # evaluation / collection episode limit
  pred_horizon: 64    # action chunk length predicted by the policy (RoboMimic tasks)

data:
  root: data          # demonstrations live in ${data.root}/<task>/demos.hdf5

env:
  image_size: 84
  control_freq: 20
  cheap_render: true  # no MSAA/shadows/reflections/skybox: ~3x faster on CPU, images still right

collect:
  num_demos: 50
  workers: 2
  val_ratio: 0.1
  seed: 0

artifacts:
  root: ${data.root}/artifacts   # trained models cached by a hash of the config that made them

hydra:
  job:
    chdir: false
