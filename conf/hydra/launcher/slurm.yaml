# @package hydra.launcher
# Slurm through hydra-submitit-launcher: each job of a --multirun is one Slurm job with one GPU.
#   python train.py --multirun hydra/launcher=slurm hydra.launcher.partition=gpu task=lift,can views=av,av_gtih,av_synih
# Every key below (and every key of submitit's SlurmQueueConf: qos, account, constraint, setup, ...)
# is overridable as hydra.launcher.<key>=VALUE.
defaults:
  - submitit_slurm

partition: null        # your cluster's GPU partition (null: the cluster default)
timeout_min: 720       # wall-clock limit per job (minutes); the paper profile trains 100k steps
gpus_per_node: 1       # one GPU per job
tasks_per_node: 1
nodes: 1
cpus_per_task: 10      # eval.workers (8 on profile=paper) env workers + the main process
mem_gb: 64
array_parallelism: 32  # jobs of the sweep running at once
