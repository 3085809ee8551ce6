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

stage: all            # collect | nvs | distill | policy | eval | curve | all (all: run each stage whose artifact is missing)
seed: 0               # the policies' training seed (results.dir: <views>.json for 0, <views>.seed<K>.json for K); the synthesizer's is nvs.seed
device: auto          # auto -> cuda if available, else cpu
threads: null         # torch CPU threads (null: all the cores, split between the jobs hydra/launcher=joblib runs at once; jobs started side by side by hand: threads=1 each)

task:                 # defaults shared by every task; a task file overrides only what differs
  robot: Panda
  horizon: 400        # evaluation / collection episode limit
  pred_horizon: 64    # action chunk length predicted by the policy (RoboMimic tasks)
  cpu:                # profile=cpu's sizes; a task file overrides only the ones it was measured to need
    num_demos: 50     # successful expert demonstrations collected
    policy_steps: 2000  # optimizer steps of each policy
    nvs_steps: 2000   # optimizer steps of the synthesizer (fixed: the same config gives the same model)
    max_steps: 200    # evaluation episode limit: >= 1.5x the expert's longest episode (Lift's policies take up to ~110 steps, its expert 54)
    image_size: 64    # both cameras' renders (px), so the policy's images (paper: 84)
    obs_horizon: 1    # observations the policy reads per query (paper: 2; ~1.3x per training step here)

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
  commit_every_s: 60   # the demos so far are committed this often: a killed collection loses at most this much

policy:              # the policy architecture (PolicyConfig) + its training; paper values, profiles shrink them
  obs_horizon: 2
  n_action_steps: 8
  crop_ratio: 0.9
  width: 64           # ResNet-18 base width (64 = the real ResNet-18)
  stem_pool: true
  pool: spatial_softmax
  down_dims: [256, 512, 1024]
  batch_size: 256
  train:              # TrainerConfig
    num_steps: 100000
    lr: 1.0e-4
    warmup_steps: 500
    amp: auto           # bf16 autocast where the device runs it fast (CUDA, AMX CPUs); fp32 elsewhere | bf16 | none
    checkpoint_every: 5000
    keep_checkpoints: 2   # step checkpoints kept (the newest); more for stage=curve, which evaluates each
    val_every: 2000
    log_every: 100
    synth_ih_prob: 0.0  # > 0 (beyond the paper; set results.arm): swap a window's in-hand images for the synthesizer's with this probability

nvs:                 # shared by every nvs= (the group file holds the model, training and sampler)
  seed: 0             # the synthesizer's training seed: one synthesizer serves every policy seed
  pretrain:           # a multi-task prior, adapted to this task by nvs.train (finetune: full | lora)
    tasks: null       # e.g. [can,square,stack,coffee,mug_cleanup]: trained from scratch on their data.root demos
    num_steps: null   # the prior's training steps (null: nvs.train.num_steps)
  onpolicy:           # DAgger for the synthesizer (views=av_synih): train it further on the states the policy drives to
    rounds: 0         # each round: the policy acts on the last round's views on `trials` fresh seeds, the simulator
    trials: 40        #   renders the real in-hand camera along the way, and the synthesizer trains num_steps more
    seed_start: 1000000  #   steps on the demonstrations plus every round's frames (0 rounds: demonstrations alone)
    num_steps: 2000
    share: null       # the fraction of each batch from the rounds' frames (null: uniform over all, by count)
  train:
    num_demos: null   # train on the first N training demonstrations only (null: all)
    hide_gripper_prob: 0.0  # cover the gripper in this fraction of the training agent views (the pose must place it)
    hide_gripper_size: 0.5  #   with a grey square of this fraction of the image height (the hand and most of the arm),
    hide_gripper_decoys: 1  #   shifted at random and this many more anywhere, so where the squares are says nothing
    finetune: full    # full | lora: how a base (nvs.base, nvs.checkpoint, nvs.pretrain) is adapted
    lora_rank: 16     # LoRA on the UNet's attention projections: a rank the small UNet fits
    lora_alpha: 32    #   (nvs=zeronvs: the paper's 128 / 256)
    lora_dropout: 0.1

depth:               # the agent view's depth learned from RGB (nvs.model.depth=learned; synih.modules.depth)
  preset: small       # small (a CPU trains it in minutes) | large (wider, more depth bins: a GPU)
  model:              # DepthConfig overrides (null: the preset's)
    channels: null    #   encoder widths, one stride-2 level each
    bins: null        #   depth hypotheses, evenly spaced from min_depth to max_depth
    min_depth: 0.3    #   metres: the range of the agent camera's scene
    max_depth: 4.0
  train:              # DepthTrainerConfig: self-supervised from the wrist images at their poses, no depth label
    num_steps: 500      # a step count, not a time budget: a busy machine gets the same model
    time_budget_s: null # or a training time limit (s); the best held-out loss is kept
    batch_size: 8
    lr: 1.0e-3
    neighbours: [-6, 0, 6]  # the wrist frames t+k each agent view is compared with
    volume_pixels: 2048 # pixels per frame whose every depth hypothesis is scored
    photometric_weight: 0.0  # the dense SSIM + L1 at the predicted depth (Can: it rewards wrong depths)
    smooth_weight: 0.05
    val_every: 100
    val_frames: 64
    checkpoint_every: 100
    log_every: 20

eval:
  num_seeds: 50       # seeds seed_start.. (demonstrations use seeds >= 10_000_000)
  seed_start: 0
  repeats: 3          # per seed, differing only in the policy's sampling noise
  max_steps: ${task.horizon}
  workers: 2          # > 1: trials run on one ParallelEnv of that many workers
  retries: 2          # re-runs of a batch whose eval worker died; then its trials are errors, not failures
  av_only: run        # the two-stage protocol's AV-only trials: run (train or reuse the AV policy and its
                      #   evaluation here) | results (read them from results.dir's committed AV run of this
                      #   setup, <profile>/<task>/av[.seed<K>].json: a machine without the AV policy skips it;
                      #   view configs without the two-stage protocol ignore it)
  videos: 2           # first N trials -> videos/seed<S>_repeat<R>.mp4 (agent view | real in-hand | synthesized)
  nvs_frames: 256     # held-out frames for the NVS PSNR / SSIM
  nvs_hide_gripper: 0.5  # also score them with the gripper covered in the agent view (this fraction of the height; null: skip)
  nvs_hide_gripper_decoys: 1  #   and this many decoy squares (the same on every run)
  pose_noise:         # hand-eye calibration error (views=av_synih): T_AV->IH @ E per episode, E of exactly
    rot_deg: 0.0      #   this rotation angle about a random axis (degrees)
    trans_mm: 0.0     #   and this translation norm in a random direction (mm); 0, 0 = the exact pose
    seed: 0
  depth_noise:        # a real RGB-D camera's depth for the reprojecting synthesizer (views=av_synih, nvs.model.av_warp)
    sigma_mm: 0.0     #   noise at 1 m, growing with the square of the distance (a RealSense D4xx: ~5)
    holes: 0.0        #   fraction of pixels without a reading; 0, 0 = the simulator's exact depth
    seed: 0

results:
  dir: null           # also write each results.json as <dir>/<profile>[-<arm>]/<task>/<views>.json (e.g. results)
  arm: null           # a variant beyond the paper's setup, kept apart: <dir>/<profile>-<arm>/...

profile_name: ${hydra:runtime.choices.profile}

artifacts:
  root: ${data.root}/artifacts   # trained models cached by a hash of the config that made them

hydra:
  job:
    chdir: false
