"""Observation encoders: one image trunk per camera view, concatenated with proprioception.

Images arrive as uint8 [*, 3, H, W] (CHW, upright, see synih.keys). In training each image gets its
own random crop of ``crop_ratio`` of its size; in eval mode the center crop, so train and test
see the same resolution.
"""

from __future__ import annotations

import torch
from torch import nn

from synih.modules.resnet import ResNet18

POOLS = ("spatial_softmax", "avg")


def crop_size(size: int, crop_ratio: float) -> int:
    """Side of the crop taken from an image side ``size`` (84 at 0.9 -> 76)."""
    return max(1, round(size * crop_ratio))


class SpatialSoftmax(nn.Module):
    """Keypoint head: 1x1 conv to ``num_keypoints`` maps, softmax over space, expected (x, y).

    [N, C, h, w] -> [N, 2 * num_keypoints], coordinates in [-1, 1].
    """

    def __init__(self, in_channels: int, num_keypoints: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, num_keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        attn = torch.softmax(self.proj(x).flatten(2).float(), dim=-1)  # [N, K, h*w]
        ys = torch.linspace(-1.0, 1.0, h, device=x.device)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(h * w, 2)  # (x, y)
        return (attn @ grid).reshape(n, -1).to(x.dtype)


class ViewEncoder(nn.Module):
    """One camera view: crop, uint8 -> [-1, 1], ResNet-18 trunk, pooling head, linear projection.

    uint8 [N, 3, H, W] -> float [N, feature_dim].
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        crop_ratio: float = 0.9,
        width: int = 64,
        pool: str = "spatial_softmax",
        num_keypoints: int = 32,
        feature_dim: int = 256,
        stem_pool: bool = True,
    ):
        super().__init__()
        if not 0.0 < crop_ratio <= 1.0:
            raise ValueError(f"ViewEncoder crop_ratio={crop_ratio}: expected in (0, 1]")
        if pool not in POOLS:
            raise ValueError(f"ViewEncoder pool={pool!r}: expected one of {POOLS}")
        self.image_size = tuple(int(s) for s in image_size)
        self.crop = tuple(crop_size(s, crop_ratio) for s in self.image_size)
        self.trunk = ResNet18(width, stem_pool=stem_pool)
        c = self.trunk.out_channels
        fmap = tuple(self.trunk.output_size(s) for s in self.crop)
        if pool == "spatial_softmax" and fmap == (1, 1):
            raise ValueError(
                f"ViewEncoder: crop {self.crop} gives a 1x1 feature map, where spatial softmax is constant; "
                "use stem_pool=False, larger images or pool='avg'"
            )
        if pool == "spatial_softmax":
            self.pool, pooled = SpatialSoftmax(c, num_keypoints), 2 * num_keypoints
        else:
            self.pool, pooled = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten()), c
        self.proj = nn.Linear(pooled, feature_dim)
        self.feature_dim = feature_dim

    def crop_images(self, images: torch.Tensor) -> torch.Tensor:
        """Random per-image crop in training, center crop in eval: [N, C, H, W] -> [N, C, h, w]."""
        (H, W), (h, w) = images.shape[-2:], self.crop
        if not self.training:
            top, left = (H - h) // 2, (W - w) // 2
            return images[..., top : top + h, left : left + w]
        n = images.shape[0]
        top = torch.randint(0, H - h + 1, (n, 1), device=images.device)
        left = torch.randint(0, W - w + 1, (n, 1), device=images.device)
        rows = (top + torch.arange(h, device=images.device))[:, None, :, None]  # [N, 1, h, 1]
        cols = (left + torch.arange(w, device=images.device))[:, None, None, :]  # [N, 1, 1, w]
        batch = torch.arange(n, device=images.device)[:, None, None, None]
        chan = torch.arange(images.shape[1], device=images.device)[None, :, None, None]
        return images[batch, chan, rows, cols]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dtype != torch.uint8 or images.ndim != 4 or tuple(images.shape[1:]) != (3, *self.image_size):
            raise ValueError(
                f"ViewEncoder: got {images.dtype} {tuple(images.shape)}, expected uint8 [N, 3, {self.image_size[0]}, {self.image_size[1]}]"
            )
        x = self.crop_images(images).float().div_(127.5).sub_(1.0)
        return self.proj(self.pool(self.trunk(x)))


class ObsEncoder(nn.Module):
    """All views and all observation frames, concatenated with (normalized) proprioception.

    ``images``: {camera: uint8 [B, T, 3, H, W]}, ``proprio``: float [B, T, proprio_dim] ->
    float [B, T * (len(cameras) * feature_dim + proprio_dim)] (the UNet's global condition).
    """

    def __init__(self, cameras: tuple[str, ...], obs_horizon: int, proprio_dim: int, **view_kwargs):
        super().__init__()
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"ObsEncoder cameras={cameras}: expected distinct camera names")
        if obs_horizon < 1:
            raise ValueError(f"ObsEncoder obs_horizon={obs_horizon}: expected >= 1")
        self.cameras, self.obs_horizon, self.proprio_dim = tuple(cameras), obs_horizon, proprio_dim
        self.views = nn.ModuleDict({cam: ViewEncoder(**view_kwargs) for cam in self.cameras})
        per_frame = sum(v.feature_dim for v in self.views.values()) + proprio_dim
        self.output_dim = obs_horizon * per_frame

    def forward(self, images: dict[str, torch.Tensor], proprio: torch.Tensor) -> torch.Tensor:
        b, t = proprio.shape[:2]
        if t != self.obs_horizon or proprio.shape[-1] != self.proprio_dim:
            raise ValueError(f"ObsEncoder proprio: got {tuple(proprio.shape)}, expected [B, {self.obs_horizon}, {self.proprio_dim}]")
        feats = []
        for cam, enc in self.views.items():
            img = images[cam]
            if tuple(img.shape[:2]) != (b, t):
                raise ValueError(f"ObsEncoder image {cam!r}: got {tuple(img.shape)}, expected [{b}, {t}, 3, H, W]")
            feats.append(enc(img.flatten(0, 1)).reshape(b, t, -1))
        feats.append(proprio.to(feats[0].dtype))
        return torch.cat(feats, -1).flatten(1)
