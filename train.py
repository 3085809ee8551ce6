"""synih entry point: `python train.py [hydra overrides]`.

Composes the config in conf/ and runs the pipeline stages (collect -> nvs -> policy -> eval).
Examples:
    python train.py                                   # whole pipeline, CPU defaults, Lift, av_synih
    python train.py task=square views=av_gtih stage=policy
    python train.py --cfg job task=square views=av_synih   # print the composed config
    python train.py --multirun task=lift views=av,av_gtih,av_synih
"""

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from synih.errors import run_cli  # a mistake the user can fix: one line, exit 2; a bug keeps its trace
    from synih.pipeline import run  # heavy imports only once Hydra has validated the config

    run_cli(run, cfg)


if __name__ == "__main__":
    main()
