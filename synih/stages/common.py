"""What every stage shares: the device, plain config values and typed settings from them, the run
directory, and training a cached artifact with a run logger.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from omegaconf import DictConfig, OmegaConf

if TYPE_CHECKING:
    from synih.stages.settings import Logging

STAGES = ("collect", "nvs", "distill", "policy", "eval", "curve", "all")


def resolve_device(name: str) -> str:
    """``auto`` -> cuda when available, else cpu; a named device must exist on this machine."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"config device={name!r}: expected auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and (not torch.cuda.is_available() or (device.index or 0) >= torch.cuda.device_count()):
        raise ValueError(f"config device={name!r}: no such CUDA device on this machine (use device=auto or device=cpu)")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"config device={name!r}: expected auto, cpu, cuda or cuda:N")
    return name


def plain_values(node) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def dataclass_from(cls, values: dict | DictConfig | None, where: str, **fixed):
    """``cls(**values, **fixed)``, with a one-line error naming the config key of a typo."""
    values = copy.deepcopy(dict(plain_values(values) or {}))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"config {where}: unknown key(s) {unknown}; valid keys: {sorted(names)}")
    return cls(**{**values, **fixed})


def run_logger(log: Logging, run_dir: Path, name: str, total_steps: int | None = None):
    from synih.logger import RunLogger

    return RunLogger(log.backend, run_dir, name, project=log.project, group=log.group, tags=list(log.tags),
                     mode=log.mode, config=log.config, total_steps=total_steps)


def train_logged(log: Logging, art, run_name: str, total_steps: int, subdir: str, train, done: str) -> None:
    """Build artifact ``art`` by ``train(dir, logger)`` with a run logger, then print ``done``,
    the time taken and where the model (``dir/subdir``) is. In a group of training processes
    (:mod:`synih.distributed`) every rank trains; rank 0 alone logs, reports and commits."""
    from synih.distributed import build_artifact, rank

    def build(d: Path):
        logger = run_logger(log, d, run_name, total_steps) if rank() == 0 else None
        t0 = time.time()
        try:
            train(d, logger)
        finally:
            if logger is not None:
                logger.finish()
        if rank() == 0:
            print(f"{done} in {time.time() - t0:.0f} s -> {d / subdir}")

    build_artifact(art, build)


def run_dir() -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under Hydra (a notebook)
        return Path("outputs")
