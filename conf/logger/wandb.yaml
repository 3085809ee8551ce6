# W&B offline by default: runs land in each artifact folder; `wandb sync data/artifacts/*/*/wandb/offline-run-*` uploads them.
name: wandb
mode: offline
project: synih
group: null
