"""Conditional 1-D temporal UNet over an action chunk, FiLM-conditioned on a global vector.

The global condition is [time embedding, observation features]; each residual block turns it
into a per-channel scale and bias (FiLM). Same layout as diffusion_policy's ConditionalUnet1D,
written here from the description: down dims configurable, kernel 5, 8 groups.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEmbedding(nn.Module):
    """Scalar time [B] -> [B, dim] sin/cos features (periods 1 .. 10000)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalEmbedding dim={dim}: expected even")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        arg = t.float()[:, None] * freqs[None]
        return torch.cat([arg.sin(), arg.cos()], -1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        if out_channels % n_groups:
            raise ValueError(f"Conv1dBlock channels={out_channels} not divisible by n_groups={n_groups}")
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first one's output per channel."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        y = self.block1(x) * scale + bias
        return self.block2(y) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Velocity / noise network over action chunks.

    forward(sample [B, T, action_dim], timestep [B] (or scalar), global_cond [B, cond_dim] or None)
    -> [B, T, action_dim]. T must be divisible by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int = 0,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        time_embed_dim: int = 128,
    ):
        super().__init__()
        if not down_dims:
            raise ValueError("ConditionalUnet1D down_dims: expected at least one level")
        self.action_dim, self.global_cond_dim = action_dim, global_cond_dim
        self.down_factor = 2 ** (len(down_dims) - 1)
        self.time_embed = nn.Sequential(
            SinusoidalEmbedding(time_embed_dim),
            nn.Linear(time_embed_dim, 4 * time_embed_dim),
            nn.Mish(),
            nn.Linear(4 * time_embed_dim, time_embed_dim),
        )
        cond_dim = time_embed_dim + global_cond_dim
        block = lambda i, o: FiLMResBlock(i, o, cond_dim, kernel_size, n_groups)  # noqa: E731
        dims = [action_dim, *down_dims]
        self.down = nn.ModuleList()
        for level, (i, o) in enumerate(zip(dims[:-1], dims[1:])):
            last = level == len(down_dims) - 1
            sample = nn.Identity() if last else nn.Conv1d(o, o, 3, 2, 1)
            self.down.append(nn.ModuleList([block(i, o), block(o, o), sample]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for i, o in reversed(list(zip(down_dims[:-1], down_dims[1:]))):
            self.up.append(nn.ModuleList([block(2 * o, i), block(i, i), nn.ConvTranspose1d(i, i, 4, 2, 1)]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor | None = None) -> torch.Tensor:
        b, t, a = sample.shape
        if a != self.action_dim or t % self.down_factor:
            raise ValueError(
                f"ConditionalUnet1D sample: got {tuple(sample.shape)}, expected [B, T, {self.action_dim}] with T divisible by {self.down_factor}"
            )
        timestep = torch.as_tensor(timestep, device=sample.device)
        cond = self.time_embed(timestep.expand(b) if timestep.ndim == 0 else timestep)
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (b, self.global_cond_dim):
                got = None if global_cond is None else tuple(global_cond.shape)
                raise ValueError(f"ConditionalUnet1D global_cond: got {got}, expected [{b}, {self.global_cond_dim}]")
            cond = torch.cat([cond, global_cond.to(cond.dtype)], -1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, up in self.up:
            x = res2(res1(torch.cat([x, skips.pop()], 1), cond), cond)
            x = up(x)
        return self.final(x).transpose(1, 2)
