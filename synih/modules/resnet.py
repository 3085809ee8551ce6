"""ResNet-18 image trunk with GroupNorm, trained from scratch (no torchvision here).

GroupNorm replaces BatchNorm because BatchNorm's running statistics break EMA weight averaging
(diffusion_policy's finding). ``width`` is the channel count of the first stage (64 = the real
ResNet-18); smaller widths give the same architecture for CPU profiles.
"""

from __future__ import annotations

import torch
from torch import nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 channels per group (diffusion_policy's choice), at least one group."""
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """Two 3x3 convs with a residual; a 1x1 projection when stride or channels change."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = group_norm(out_channels)
        self.act = nn.ReLU(inplace=True)
        self.shortcut = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), group_norm(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + self.shortcut(x))


class ResNet18(nn.Module):
    """ResNet-18 trunk without the pooling/fc head.

    Input float [N, in_channels, H, W]; output [N, 8 * width, h, w] with h = ``output_size(H)``
    (ceil(H/32); ceil(H/16) with ``stem_pool=False``, which keeps a usable feature map on
    small CPU-profile images).
    """

    def __init__(
        self, width: int = 64, in_channels: int = 3, blocks_per_stage: tuple[int, ...] = (2, 2, 2, 2), stem_pool: bool = True
    ):
        super().__init__()
        if width < 1 or width % 8:
            raise ValueError(f"ResNet18 width={width}: expected a positive multiple of 8")
        if len(blocks_per_stage) != 4 or min(blocks_per_stage) < 1:
            raise ValueError(f"ResNet18 blocks_per_stage={blocks_per_stage}: expected 4 positive ints")
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 7, 2, 3, bias=False),
            group_norm(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1) if stem_pool else nn.Identity(),
        )
        self.downsamplings = 5 if stem_pool else 4
        stages, channels = [], width
        for i, n in enumerate(blocks_per_stage):
            out = width * 2**i
            blocks = [BasicBlock(channels, out, 1 if i == 0 else 2)]
            blocks += [BasicBlock(out, out) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            channels = out
        self.stages = nn.Sequential(*stages)
        self.out_channels = channels
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def output_size(self, size: int) -> int:
        """Spatial side of the output for an input side ``size`` (each stride-2 layer takes a ceil half)."""
        for _ in range(self.downsamplings):
            size = (size + 1) // 2
        return size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))
