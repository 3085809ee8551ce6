"""The experiment pipeline behind ``python train.py``: collect -> nvs -> policy -> eval.

Only this module (and train.py) reads the Hydra config; it turns it into the plain arguments and
dataclasses of the lower layers. ``stage=all`` runs every stage whose artifact is missing and
reuses the others; naming a stage runs it (collection then extends the file to
``collect.num_demos``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger("synih")

STAGES = ("collect", "nvs", "policy", "eval", "all")


def demos_path(cfg: DictConfig) -> Path:
    """``data.root/<task>/demos.hdf5`` (the contract of CONTRACTS.md)."""
    return Path(cfg.data.root) / cfg.task.name / "demos.hdf5"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def stage_collect(cfg: DictConfig) -> Path:
    """Write (or extend to) ``collect.num_demos`` successful expert demonstrations."""
    from synih.data.collect import collect_demos

    path = demos_path(cfg)
    summary = collect_demos(
        cfg.task.env_name,
        path,
        int(cfg.collect.num_demos),
        image_size=int(cfg.env.image_size),
        workers=int(cfg.collect.workers),
        seed=int(cfg.collect.seed),
        horizon=int(cfg.task.horizon),
        val_ratio=float(cfg.collect.val_ratio),
        cheap_render=bool(cfg.env.cheap_render),
    )
    print(f"[collect] {summary.total_demos} demos of {cfg.task.name} in {path} "
          f"({summary.demos} new, {summary.failures} failed attempts, {summary.seconds_per_demo:.1f} s/demo)")
    return path


def run(cfg: DictConfig) -> None:
    """Run ``cfg.stage`` (see module docstring)."""
    if cfg.stage not in STAGES:
        raise ValueError(f"stage={cfg.stage!r}: expected one of {', '.join(STAGES)}")
    torch.manual_seed(int(cfg.seed))
    os.environ.setdefault("MUJOCO_GL", "egl")
    log.debug("config:\n%s", OmegaConf.to_yaml(cfg))
    stage = cfg.stage
    if stage == "collect" or (stage == "all" and not demos_path(cfg).exists()):
        stage_collect(cfg)
    elif stage == "all":
        print(f"[collect] reusing {demos_path(cfg)}")
