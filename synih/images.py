"""Image helpers shared by import, evaluation, training and deployment: resizing, grids, PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from synih.files import atomic_path


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[H, W, 3] uint8 -> [h, w, 3] uint8, bilinear (antialiased when shrinking)."""
    if img.shape[:2] == tuple(size):
        return img
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float()
    y = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    return y[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def image_grid(columns: list[torch.Tensor], rows: int | None = None, pad: int = 2) -> np.ndarray:
    """uint8 HWC grid of ``columns`` (each uint8 [B, 3, H, W]), one row per frame, white padding."""
    rows = min(c.shape[0] for c in columns) if rows is None else rows
    h = max(c.shape[-2] for c in columns)
    w = sum(c.shape[-1] for c in columns) + pad * (len(columns) + 1)
    grid = np.full((rows * (h + pad) + pad, w, 3), 255, np.uint8)
    for r in range(rows):
        x = pad
        for c in columns:
            img = c[r].permute(1, 2, 0).cpu().numpy()
            y = pad + r * (h + pad)
            grid[y : y + img.shape[0], x : x + img.shape[1]] = img
            x += img.shape[1] + pad
    return grid


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write a uint8 HWC image as PNG atomically."""
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")
    return path
