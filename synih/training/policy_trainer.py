"""Policy training loop: AdamW + warmup/cosine, EMA, gradient clipping, resumable checkpoints.

Layout under ``run_dir``:
- ``checkpoints/step_XXXXXXXX/``: the raw weights + optimizer, LR scheduler, EMA, step and RNG
  state (``save_checkpoint`` format); the newest complete one is resumed after a kill.
- ``policy/``: the EMA policy for evaluation (``synih.modules.policy.load_policy``), rewritten
  at every checkpoint.

The trainer consumes an iterable of TensorDict batches (obs keys [B, obs_horizon, ...],
keys.ACTION [B, pred_horizon, A]); after a resume it starts at ``trainer.step``, so seed or
offset the sampler with it. ``logger(scalars, step)`` is any callable (W&B, CSV, print).

Multi-process: run under ``torchrun`` after ``torch.distributed.init_process_group`` (nccl on
GPUs, gloo on CPU) and give each rank its own batches; the trainer then wraps the policy in
DistributedDataParallel, and only rank 0 logs and writes checkpoints. Every rank resumes rank
0's RNG state, offset by its rank.
"""

from __future__ import annotations

import copy
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import torch
import torch.distributed as dist
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from tensordict import TensorDictBase

from synih.modules.checkpoint import newest_readable, save_checkpoint, step_checkpoints, step_dir
from synih.modules.policy import PolicyConfig, VisuomotorPolicy

Logger = Callable[[dict[str, float], int], None]


@dataclass
class TrainerConfig:
    """Optimization settings (diffusion_policy's defaults; CPU profiles lower num_steps/batch)."""

    num_steps: int = 1000
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    lr_schedule: str = "cosine"  # any diffusers.optimization.get_scheduler name
    warmup_steps: int = 500
    grad_clip: float = 1.0  # max global grad norm; <= 0 disables
    use_ema: bool = True
    ema_max_decay: float = 0.9999
    ema_power: float = 0.75  # EMA warmup: decay = 1 - (1 + step) ** -power, capped
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    val_every: int = 500
    eval_every: int = 0  # calls eval_fn (e.g. rollouts) every N steps; 0 = never
    log_every: int = 50
    bf16: bool = False  # bfloat16 autocast for forward/backward
    device: str = "cpu"

    def __post_init__(self):
        self.betas = tuple(self.betas)
        for name in ("num_steps", "checkpoint_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainerConfig.{name}={getattr(self, name)}: expected >= 1")
        if self.warmup_steps < 0 or self.val_every < 0 or self.eval_every < 0:
            raise ValueError("TrainerConfig warmup_steps/val_every/eval_every: expected >= 0")


class PolicyTrainer:
    """Train a ``VisuomotorPolicy`` whose normalizers are already fitted; resumes from ``run_dir``."""

    def __init__(
        self,
        policy: VisuomotorPolicy,
        config: TrainerConfig,
        run_dir: str | Path,
        logger: Logger | None = None,
        eval_fn: Callable[[VisuomotorPolicy, int], dict[str, float]] | None = None,
    ):
        if not bool(policy.action_normalizer.fitted) or not bool(policy.proprio_normalizer.fitted):
            raise ValueError("PolicyTrainer: policy normalizers are not fitted; call policy.fit_normalizers(data) first")
        self.cfg, self.run_dir = config, Path(run_dir)
        self._logger, self.eval_fn = logger, eval_fn
        self.device = torch.device(config.device)
        self.policy = policy.to(self.device).train()
        self.distributed = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if self.distributed else 0
        self.model = policy
        if self.distributed:
            ids = [self.device.index or 0] if self.device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(policy, device_ids=ids)
        self.optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
        self.scheduler = get_scheduler(
            config.lr_schedule, self.optimizer, num_warmup_steps=config.warmup_steps, num_training_steps=config.num_steps
        )
        self.ema = None
        if config.use_ema:
            self.ema = EMAModel(policy.parameters(), decay=config.ema_max_decay, use_ema_warmup=True, power=config.ema_power)
        self.step = 0
        self.resume()

    def logger(self, scalars: dict[str, float], step: int) -> None:
        if self._logger is not None and self.rank == 0:
            self._logger(scalars, step)

    # --- checkpoints -------------------------------------------------------------------------
    @property
    def checkpoint_root(self) -> Path:
        return self.run_dir / "checkpoints"

    def checkpoints(self) -> list[Path]:
        """Complete step checkpoints, oldest first."""
        return step_checkpoints(self.checkpoint_root)

    def save(self) -> Path:
        """Write a resumable checkpoint for the current step and the EMA policy for evaluation (rank 0)."""
        path = step_dir(self.checkpoint_root, self.step)
        if self.rank != 0:
            dist.barrier()
            return path
        extra = {
            "step": self.step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "rng": torch.get_rng_state(),
        }
        config = {"policy": self.policy.config.to_dict(), "trainer": asdict(self.cfg), "step": self.step}
        save_checkpoint(path, self.policy, config, extra)
        with self.ema_weights():
            save_checkpoint(self.run_dir / "policy", self.policy, self.policy.config.to_dict())
        for old in self.checkpoints()[: -self.cfg.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        if self.distributed:
            dist.barrier()
        return path

    def resume(self) -> bool:
        """Load the newest checkpoint in ``run_dir`` if there is one; True if resumed."""
        found = newest_readable(self.checkpoint_root)
        if found is None:
            return False
        path, state, config, extra = found
        print(f"[policy] resuming from {path}", flush=True)
        if PolicyConfig.from_dict(config["policy"]) != self.policy.config:
            raise ValueError(f"PolicyTrainer.resume {path}: checkpoint policy config differs from the policy being trained")
        self.policy.load_state_dict(state, strict=True)
        self.optimizer.load_state_dict(extra["optimizer"])
        self.scheduler.load_state_dict(extra["scheduler"])
        if self.ema is not None:
            if extra["ema"] is None:
                raise ValueError(f"PolicyTrainer.resume {path}: saved without EMA but use_ema=True")
            self.ema.load_state_dict(extra["ema"])
            self.ema.to(self.device)
        torch.set_rng_state(extra["rng"])
        self.step = int(extra["step"])
        if self.rank:
            torch.manual_seed(int(torch.randint(0, 2**62, ())) + self.rank)
        return True

    # --- evaluation weights --------------------------------------------------------------------
    @contextmanager
    def ema_weights(self):
        """Temporarily swap the EMA weights into ``self.policy`` in eval mode."""
        was_training = self.policy.training
        if self.ema is not None:
            self.ema.store(self.policy.parameters())
            self.ema.copy_to(self.policy.parameters())
        self.policy.eval()
        try:
            yield self.policy
        finally:
            if self.ema is not None:
                self.ema.restore(self.policy.parameters())
            self.policy.train(was_training)

    def eval_policy(self) -> VisuomotorPolicy:
        """A copy of the policy with the EMA weights, in eval mode (what evaluation should use)."""
        with self.ema_weights() as p:
            return copy.deepcopy(p)

    @torch.no_grad()
    def validation_loss(self, batches: Sequence[TensorDictBase], seed: int = 0) -> float:
        """Mean EMA-policy loss over held-out batches with fixed noise (comparable across steps)."""
        gen = torch.Generator(device=self.device).manual_seed(seed)
        with self.ema_weights() as p, self._autocast():
            losses = [p.compute_loss(b.to(self.device), generator=gen).item() for b in batches]
        return sum(losses) / max(len(losses), 1)

    # --- training ----------------------------------------------------------------------------
    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def train_step(self, batch: TensorDictBase) -> float:
        """One optimizer step on ``batch``; returns the loss."""
        with self._autocast():
            loss = self.model(batch.to(self.device))
        if not torch.isfinite(loss):
            raise FloatingPointError(f"PolicyTrainer: non-finite loss {loss.item()} at step {self.step}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.step(self.policy.parameters())
        self.step += 1
        return loss.item()

    def fit(self, train_batches: Iterable[TensorDictBase], val_batches: Sequence[TensorDictBase] | None = None) -> VisuomotorPolicy:
        """Train from ``self.step`` to ``num_steps``; returns the EMA policy (eval mode)."""
        cfg, it = self.cfg, iter(train_batches)
        window_loss, window_n, t0 = 0.0, 0, time.perf_counter()
        while self.step < cfg.num_steps:
            try:
                batch = next(it)
            except StopIteration:
                raise RuntimeError(f"PolicyTrainer.fit: train_batches ran out at step {self.step} of {cfg.num_steps}") from None
            window_loss += self.train_step(batch)
            window_n += 1
            if self.step % cfg.log_every == 0 or self.step == cfg.num_steps:
                dt = time.perf_counter() - t0
                self.logger(
                    {"train/loss": window_loss / window_n, "train/lr": self.scheduler.get_last_lr()[0],
                     "train/samples_per_s": window_n * batch.batch_size[0] / max(dt, 1e-9)},
                    self.step,
                )  # fmt: skip
                window_loss, window_n, t0 = 0.0, 0, time.perf_counter()
            if val_batches and cfg.val_every and (self.step % cfg.val_every == 0 or self.step == cfg.num_steps):
                self.logger({"val/loss": self.validation_loss(val_batches)}, self.step)
            if self.eval_fn is not None and cfg.eval_every and self.step % cfg.eval_every == 0:
                with self.ema_weights() as p:
                    self.logger({f"eval/{k}": v for k, v in self.eval_fn(p, self.step).items()}, self.step)
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.num_steps:
                self.save()
        return self.eval_policy()
