"""Min/max normalization to [-1, 1] kept in module buffers, so it travels inside checkpoints."""

from __future__ import annotations

import torch
from torch import nn


class LinearNormalizer(nn.Module):
    """Per-dimension affine map ``y = x * scale + offset`` sending [min, max] to [-1, 1].

    Fit once (``fit`` from data or ``set_range`` from stored dataset statistics); the buffers
    ``scale``, ``offset`` and ``fitted`` are part of ``state_dict``. Dimensions whose range is
    below ``eps`` (e.g. a constant gripper) are only centered, not blown up.
    """

    def __init__(self, dim: int, eps: float = 1e-4):
        super().__init__()
        if dim < 1:
            raise ValueError(f"LinearNormalizer dim={dim}: expected >= 1")
        self.dim, self.eps = dim, eps
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("fitted", torch.tensor(False))

    def set_range(self, low: torch.Tensor, high: torch.Tensor) -> LinearNormalizer:
        """Map per-dim ``low``/``high`` [dim] to -1/+1."""
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != (self.dim,) or high.shape != (self.dim,):
            raise ValueError(f"LinearNormalizer.set_range: got shapes {tuple(low.shape)}, {tuple(high.shape)}, expected ({self.dim},)")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()) or (high < low).any():
            raise ValueError(f"LinearNormalizer.set_range: expected finite low <= high, got low={low.tolist()} high={high.tolist()}")
        span = high - low
        flat = span < self.eps
        scale = torch.where(flat, torch.ones_like(span), 2.0 / span.clamp_min(self.eps))
        offset = -(low + high) / 2 * scale
        self.scale.copy_(scale)
        self.offset.copy_(offset)
        self.fitted.fill_(True)
        return self

    def fit(self, x: torch.Tensor) -> LinearNormalizer:
        """Fit from data ``x`` [..., dim] (all leading dims pooled)."""
        if x.shape[-1] != self.dim or x.numel() == 0:
            raise ValueError(f"LinearNormalizer.fit: got shape {tuple(x.shape)}, expected [..., {self.dim}] non-empty")
        flat = x.detach().reshape(-1, self.dim).float()
        return self.set_range(flat.amin(0), flat.amax(0))

    def _check(self, x: torch.Tensor) -> None:
        if not bool(self.fitted):
            raise RuntimeError("LinearNormalizer used before fit/set_range (or a checkpoint load)")
        if x.shape[-1] != self.dim:
            raise ValueError(f"LinearNormalizer: got last dim {x.shape[-1]}, expected {self.dim}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalize ``x`` [..., dim]."""
        self._check(x)
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """Invert ``forward`` for ``y`` [..., dim]."""
        self._check(y)
        return (y - self.offset) / self.scale
