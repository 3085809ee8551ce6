# W&B offline by default: runs land in ./wandb and `wandb sync wandb/offline-run-*` uploads them.
name: wandb
mode: offline
project: synih
group: null
