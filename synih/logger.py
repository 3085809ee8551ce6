"""Experiment logging through TorchRL's loggers: W&B (offline by default), CSV, or none.

The trainers take a plain ``logger(values: dict, step: int)`` callable; :class:`RunLogger` is
that callable, and with ``total_steps`` it also drives a tqdm progress bar (step, latest
losses). Scalars go to ``log_metrics``; a uint8 HWC numpy array (an image grid) becomes a W&B
image, or a PNG under the run directory for the CSV logger. ``table``, ``image`` (also from a
file) and ``video`` (an mp4 file) log the evaluation's results.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

LOGGERS = ("wandb", "csv", "none")


class RunLogger:
    """One experiment run: ``name`` inside ``group`` (a sweep), tagged, with its config."""

    def __init__(self, kind: str, run_dir: str | Path, name: str, *, project: str = "synih", group: str | None = None,
                 tags: list[str] | None = None, config: dict | None = None, mode: str = "offline",
                 total_steps: int | None = None):
        if kind not in LOGGERS:
            raise ValueError(f"logger={kind!r}: expected one of {LOGGERS}")
        self.kind, self.run_dir, self._backend = kind, Path(run_dir), None
        self.bar = None
        if total_steps:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=int(total_steps), desc=name, unit="step", dynamic_ncols=True)
        if kind == "wandb":
            from torchrl.record.loggers import WandbLogger

            self._backend = WandbLogger(name, offline=(mode == "offline"), save_dir=str(self.run_dir), project=project,
                                        group=group, tags=tags, config=config, log_env_packages=False)
        elif kind == "csv":
            from torchrl.record.loggers import CSVLogger

            self._backend = CSVLogger(name, log_dir=str(self.run_dir / "csv"))
            if config:
                self._backend.log_hparams(config)

    def __call__(self, values: dict[str, Any], step: int) -> None:
        scalars = {k: float(v) for k, v in values.items() if np.isscalar(v) or getattr(v, "ndim", 1) == 0}
        if self.bar is not None:
            self.bar.update(max(int(step) - self.bar.n, 0))
            self.bar.set_postfix({k.split("/")[-1]: f"{v:.4g}" for k, v in scalars.items() if "loss" in k or "psnr" in k})
        if self._backend is None:
            return
        if scalars:
            self._backend.log_metrics(scalars, step=step)
        for k, v in values.items():
            if isinstance(v, np.ndarray) and v.ndim == 3:
                self.image(k, v, step)

    def image(self, name: str, image: np.ndarray | str | Path, step: int | None = None) -> None:
        """Log a uint8 HWC image or an image file (W&B image; the CSV logger saves arrays as PNG
        beside its files, a file is already on disk)."""
        if self.kind == "wandb":
            import wandb

            data = str(image) if isinstance(image, (str, Path)) else image
            self._backend.experiment.log({name: wandb.Image(data)}, step=step)
        elif self.kind == "csv" and isinstance(image, np.ndarray):
            from PIL import Image

            path = self.run_dir / "csv" / "images" / f"{name.replace('/', '_')}_{step or 0}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(image).save(path)

    def video(self, name: str, path: str | Path) -> None:
        """Log an mp4 file as a W&B video (wandb reads the file itself: no moviepy needed); for
        the CSV logger the file on disk is the record."""
        if self.kind == "wandb":
            import wandb

            self._backend.experiment.log({name: wandb.Video(str(path), format="mp4")})

    def table(self, name: str, columns: list[str], rows: list[list[Any]]) -> None:
        if self.kind == "wandb":
            import wandb

            self._backend.experiment.log({name: wandb.Table(columns=columns, data=rows)})

    def finish(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.kind == "wandb":
            self._backend.experiment.finish()
