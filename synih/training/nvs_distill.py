"""Distil a trained NVS teacher's guided N-step sampler into a few-step student without guidance.

Method: direct output distillation (Luhman & Luhman 2021, "Knowledge Distillation in Iterative
Generative Models for Improved Sampling Speed"). The teacher's sampler (default: 50 DDIM steps,
eta 0, classifier-free guidance 3.0: the ZeroNVS setting) is a deterministic map from the
initial noise x_T and the condition to a final latent. We draw ``num_pairs`` (training frame,
x_T) pairs, run the teacher once on each (cached in ``run_dir/pairs.safetensors``), and train a
student to reproduce the teacher's final latent from the same x_T with its own ``student_steps``
(1-4) DDIM steps (eta 0) and ONE UNet call per step: the guidance is distilled into the weights.
The loss is the MSE between the student's unrolled sampler output and the teacher's, with
gradients through all student steps (Luhman & Luhman use one step; k > 1 unrolls the same loss).

The student is the teacher's ``NVSModel`` class and config (initialised from its weights) with
``num_inference_steps = student_steps``, ``guidance_scale = 1``, ``eta = 0`` and trailing
timesteps (so its first step starts at the last training timestep), so the pipeline's ordinary
sampler (``NVSModel.sample`` with the config defaults) is the sampler that was trained. Adam +
warmup, bf16 autocast where fast, EMA of the weights (diffusers ``EMAModel``), a step and a time
budget; the EMA student is saved with ``save_nvs`` (safetensors + JSON) in ``run_dir/nvs`` with
its held-out PSNR / SSIM and the teacher's on the same frames in ``extra_state``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from synih.data.buffer import DemoBuffer
from synih.files import atomic_path
from synih.modules.nvs import SAMPLERS, Condition, NVSModel, load_nvs, nvs_batch, save_nvs
from synih.training.nvs_trainer import frame_psnr_ssim
from synih.training.trainer import Logger, Trainer


@dataclass
class DistillConfig:
    """Teacher sampler, pair set and optimisation of :func:`distill_nvs`.

    ``num_steps`` optimizer steps of ``batch_size`` pairs, stopped early by ``time_budget_s``
    (training time, the teacher's pair generation excluded). ``amp`` as in NVSTrainerConfig.
    """

    student_steps: int = 1
    teacher_steps: int = 50
    teacher_guidance: float = 3.0
    teacher_sampler: str = "ddim"
    teacher_eta: float = 0.0  # deterministic teacher: x_T -> x_0 is a function the student can learn
    num_pairs: int = 512
    teacher_batch_size: int = 32
    num_steps: int = 1000
    time_budget_s: float | None = None
    batch_size: int = 16
    lr: float = 1e-4
    warmup_steps: int = 10
    grad_clip: float = 1.0
    use_ema: bool = True
    ema_max_decay: float = 0.999
    ema_power: float = 0.75
    amp: Literal["auto", "bf16", "none"] = "auto"
    device: str = "cpu"
    log_every: int = 20
    val_frames: int = 32
    val_split: str = "valid"
    seed: int = 0

    def __post_init__(self):
        if not 1 <= self.student_steps <= 4:
            raise ValueError(f"DistillConfig.student_steps={self.student_steps}: expected 1..4")
        for name in ("teacher_steps", "num_pairs", "teacher_batch_size", "num_steps", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"DistillConfig.{name}={getattr(self, name)}: expected >= 1")
        if self.teacher_sampler not in SAMPLERS:
            raise ValueError(f"DistillConfig.teacher_sampler={self.teacher_sampler!r}: expected one of {sorted(SAMPLERS)}")
        if self.lr <= 0 or self.warmup_steps < 0 or self.val_frames < 0:
            raise ValueError(f"DistillConfig lr={self.lr}, warmup_steps={self.warmup_steps}, val_frames={self.val_frames}: "
                             "expected lr > 0, the others >= 0")
        if self.amp not in ("auto", "bf16", "none"):
            raise ValueError(f"DistillConfig.amp={self.amp!r}: expected 'auto', 'bf16' or 'none'")
        if self.time_budget_s is not None and self.time_budget_s <= 0:
            raise ValueError(f"DistillConfig.time_budget_s={self.time_budget_s}: expected > 0 or None")


def sampler_rollout(model: NVSModel, cond: Condition, x: torch.Tensor, num_steps: int, guidance_scale: float = 1.0,
                    sampler: str = "ddim", eta: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """The denoising loop of ``NVSModel.sample`` from a given x_T [B, C, h, w] to the final latent,
    differentiable (no no_grad here): the teacher's targets and the student's training forward."""
    scheduler = SAMPLERS[sampler].from_config(model.scheduler.config)
    scheduler.set_timesteps(num_steps, device=x.device)
    step_kwargs = {"eta": eta} if sampler == "ddim" else {}
    for t in scheduler.timesteps:
        out = model.predict(scheduler.scale_model_input(x, t), t, cond, guidance_scale)
        x = scheduler.step(out, t, x, generator=generator, **step_kwargs).prev_sample
    return x


def student_from_teacher(teacher: NVSModel, student_steps: int) -> NVSModel:
    """A new NVSModel with the teacher's weights and a config whose sampling defaults are the
    student's: ``student_steps`` DDIM steps, no guidance, eta 0, trailing timesteps."""
    if getattr(teacher.config, "objective", "diffusion") != "diffusion":
        raise ValueError(f"distill: the teacher's objective is {teacher.config.objective!r}; only a diffusion "
                         "model has a sampler to distil")
    cfg = dataclasses.replace(teacher.config, name=f"{teacher.config.name}_student", num_inference_steps=student_steps,
                              guidance_scale=1.0, eta=0.0, timestep_spacing="trailing")
    student = NVSModel(cfg)
    student.load_state_dict(teacher.state_dict())
    return student


def initial_noise(model: NVSModel, n: int, generator: torch.Generator) -> torch.Tensor:
    """x_T [n, C, h, w] for ``model``'s latent (DDIM's init_noise_sigma is 1)."""
    return torch.randn((n, *model.config.latent_shape), generator=generator)


class StudentDistiller(Trainer):
    """Training state of one distillation run in ``run_dir`` (see the module docstring)."""

    def __init__(self, teacher: NVSModel, config: DistillConfig, run_dir, logger: Logger | None = None):
        self.cfg = config
        device = torch.device(config.device)
        self.teacher = teacher.to(device).eval().requires_grad_(False)
        torch.manual_seed(config.seed)
        self.student = student_from_teacher(teacher, config.student_steps).to(device)
        if self.student.vae is not None:
            self.student.vae.requires_grad_(False)
        self.trainable = [p for p in self.student.parameters() if p.requires_grad]
        super().__init__(self.trainable, run_dir, lr=config.lr, lr_schedule="constant_with_warmup",
                         warmup_steps=config.warmup_steps, grad_clip=config.grad_clip,
                         ema=(config.ema_max_decay, config.ema_power) if config.use_ema else None, amp=config.amp,
                         device=device, logger=logger, tag="distill")
        self.train_seconds = 0.0

    def log(self, values: dict) -> None:
        self.logger(values, self.step)

    # --- the teacher's pairs ------------------------------------------------------------------
    @torch.no_grad()
    def teacher_targets(self, frames: TensorDict, noise: torch.Tensor) -> torch.Tensor:
        """The teacher sampler's final latents [N, C, h, w] from ``noise`` on ``frames``."""
        cfg, out = self.cfg, []
        for i in range(0, noise.shape[0], cfg.teacher_batch_size):
            av, _, T, fovy = (x.to(self.device) for x in nvs_batch(frames[i : i + cfg.teacher_batch_size]))
            with self.autocast():
                cond = self.teacher.encode_condition(av, T, fovy)
                z = sampler_rollout(self.teacher, cond, noise[i : i + cfg.teacher_batch_size].to(self.device),
                                    cfg.teacher_steps, cfg.teacher_guidance, cfg.teacher_sampler, cfg.teacher_eta)
            out.append(z.float().cpu())
        return torch.cat(out)

    def pairs(self, buffer: DemoBuffer) -> dict[str, torch.Tensor]:
        """{"index" [P] into the train split, "noise", "target" [P, C, h, w]}: loaded from
        ``run_dir/pairs.safetensors`` if present (same count and shape), else generated and saved."""
        path = self.run_dir / "pairs.safetensors"
        shape = (self.cfg.num_pairs, *self.teacher.config.latent_shape)
        if path.is_file():
            pairs = load_file(path)
            if tuple(pairs["target"].shape) == shape:
                return pairs
        frames = buffer.frames("train")
        gen = torch.Generator().manual_seed(self.cfg.seed)
        index = torch.randint(0, frames.batch_size[0], (self.cfg.num_pairs,), generator=gen)
        noise = initial_noise(self.teacher, self.cfg.num_pairs, gen)
        t0 = time.perf_counter()
        target = self.teacher_targets(frames[index].apply(lambda x: x.as_subclass(torch.Tensor)), noise)
        self.log({"distill/teacher_seconds": time.perf_counter() - t0})
        pairs = {"index": index, "noise": noise, "target": target}
        with atomic_path(path) as tmp:
            save_file(pairs, tmp)
        return pairs

    # --- the student --------------------------------------------------------------------------
    def loss(self, frames: TensorDict, noise: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """MSE between the student's unrolled sampler output from ``noise`` and the teacher's latent."""
        av, _, T, fovy = (x.to(self.device) for x in nvs_batch(frames))
        with self.autocast():
            cond = self.student.encode_condition(av, T, fovy)
            z = sampler_rollout(self.student, cond, noise.to(self.device), self.cfg.student_steps)
        return F.mse_loss(z.float(), target.to(self.device).float())

    def train_step(self, frames: TensorDict, noise: torch.Tensor, target: torch.Tensor) -> float:
        self.student.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.loss(frames, noise, target)
        self.check_loss(loss)
        loss.backward()
        self.optimizer_step()
        return loss.item()

    @torch.no_grad()
    def evaluate(self, frames: TensorDict) -> dict:
        """Held-out PSNR / SSIM of the student (its own default sampler) and of the teacher's sampler."""
        cfg = self.cfg
        scores = {"student": [], "teacher": []}
        for i in range(0, frames.batch_size[0], cfg.teacher_batch_size):
            av, ih, T, fovy = (x.to(self.device) for x in nvs_batch(frames[i : i + cfg.teacher_batch_size]))
            with self.autocast():
                preds = {
                    "student": self.student.eval().sample(av, T, fovy, generator=torch.Generator(self.device).manual_seed(0),
                                                          out_hw=tuple(ih.shape[-2:])),
                    "teacher": self.teacher.sample(av, T, fovy, num_steps=cfg.teacher_steps,
                                                   guidance_scale=cfg.teacher_guidance, sampler=cfg.teacher_sampler,
                                                   eta=cfg.teacher_eta, out_hw=tuple(ih.shape[-2:]),
                                                   generator=torch.Generator(self.device).manual_seed(0)),
                }
            for k, p in preds.items():
                scores[k].append(frame_psnr_ssim(p, ih))
        out = {}
        for k, v in scores.items():
            out[f"{k}_psnr"] = torch.cat([p for p, _ in v]).mean().item()
            out[f"{k}_ssim"] = torch.cat([s for _, s in v]).mean().item()
        return out

    def fit(self, buffer: DemoBuffer) -> Path:
        """Generate (or load) the pairs, train to ``num_steps`` / the time budget, save the EMA student."""
        cfg = self.cfg
        pairs = self.pairs(buffer)
        train = buffer.frames("train")
        gen = torch.Generator().manual_seed(cfg.seed + 1)
        window, n = 0.0, 0
        last_loss = math.nan
        while self.step < cfg.num_steps and not (cfg.time_budget_s is not None and self.train_seconds >= cfg.time_budget_s):
            ts = time.perf_counter()
            pick = torch.randint(0, cfg.num_pairs, (cfg.batch_size,), generator=gen)
            frames = train[pairs["index"][pick]].apply(lambda x: x.as_subclass(torch.Tensor))
            last_loss = self.train_step(frames, pairs["noise"][pick], pairs["target"][pick])
            self.train_seconds += time.perf_counter() - ts
            window, n = window + last_loss, n + 1
            if self.step % cfg.log_every == 0:
                self.log({"distill/loss": window / n, "distill/seconds": self.train_seconds})
                window, n = 0.0, 0
        if self.ema is not None:
            self.ema.copy_to(self.trainable)
        self.student.eval()
        scores = {}
        if cfg.val_frames and cfg.val_split in buffer.splits:
            scores = self.evaluate(buffer.spaced_frames(cfg.val_split, cfg.val_frames))
            self.log({f"distill/val_{k}": v for k, v in scores.items()})
        extra = {"step": self.step, "train_seconds": self.train_seconds, "last_loss": last_loss, "distill": asdict(cfg),
                 **scores}
        save_nvs(self.run_dir / "nvs", self.student, extra)
        return self.run_dir / "nvs"


def distill_nvs(buffer: DemoBuffer, teacher_dir, config: DistillConfig, run_dir, logger: Logger | None = None) -> Path:
    """Distil the teacher saved in ``teacher_dir`` (``save_nvs``) on ``buffer``'s train split;
    returns ``run_dir / "nvs"`` (a ``load_nvs`` directory whose config samples the student)."""
    teacher = load_nvs(teacher_dir)
    return StudentDistiller(teacher, config, run_dir, logger).fit(buffer)
