"""Image helpers shared by import, evaluation, training and deployment: resizing, grids, PNG files,
hiding the gripper in agent views, cropping them around it, reprojecting them into another camera."""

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


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[H, W] depth -> [h, w] float32, nearest (each output pixel takes the reading at its centre):
    averaging would invent depths between a foreground edge and the background behind it."""
    depth = np.asarray(depth, dtype=np.float32)
    h, w = size
    rows = ((np.arange(h) + 0.5) * depth.shape[0] / h).astype(np.int64)
    cols = ((np.arange(w) + 0.5) * depth.shape[1] / w).astype(np.int64)
    return np.ascontiguousarray(depth[rows[:, None], cols[None, :]])


def no_reading_as_zero(depth: np.ndarray) -> np.ndarray:
    """float32 depth with every pixel without a reading (<= 0 or non-finite) set to 0, the schema's
    "no reading" (``obs/agentview_depth``)."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))


def corrupt_depth(depth: torch.Tensor, sigma_m: float, holes: float, generator: torch.Generator) -> torch.Tensor:
    """A stereo / structured-light camera's depth from exact ``depth`` [..., H, W] metres: noise
    ``sigma_m * (z / 1 m)^2 * N(0, 1)`` (its error grows with the square of the distance), then a
    ``holes`` fraction of the pixels without a reading (0); 0 stays 0. Draws from ``generator``."""
    noisy = depth + sigma_m * depth.square() * torch.randn(depth.shape, generator=generator, dtype=depth.dtype)
    keep = torch.rand(depth.shape, generator=generator) >= holes
    return torch.where(keep & (depth > 0), noisy.clamp_min(0.0), torch.zeros_like(depth))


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


def hide_squares(images: torch.Tensor, centres: torch.Tensor, side: int, which: torch.Tensor | None = None,
                 fill: int = 127) -> torch.Tensor:
    """A copy of uint8 ``images`` [B, 3, H, W] with ``side`` x ``side`` squares of ``fill`` centred
    on each frame's pixel ``centres`` ([B, 2] or [B, K, 2]: x, y; clipped at the border), only
    where ``which`` [B] bool is True (None: every frame)."""
    b, _, h, w = images.shape
    c = centres.to(images.device, torch.float32).reshape(b, -1, 2)
    ys = torch.arange(h, device=images.device, dtype=torch.float32)[None, None, :, None]
    xs = torch.arange(w, device=images.device, dtype=torch.float32)[None, None, None, :]
    half = 0.5 * side
    inside = (((ys + 0.5 - c[..., 1, None, None]).abs() <= half)
              & ((xs + 0.5 - c[..., 0, None, None]).abs() <= half)).any(1)  # [B, H, W]
    if which is not None:
        inside = inside & which.to(images.device).reshape(b, 1, 1)
    return images.masked_fill(inside[:, None], fill)


# The point the gripper square centres on, in the in-hand camera's frame (OpenCV, metres): midway
# between the camera and the Panda's grip site, which robosuite puts 5 cm below and 9.7 cm ahead
# of its wrist camera, so the square covers the hand and the fingers.
GRIPPER_IN_IH = (0.0, 0.025, 0.0485)


def hide_gripper(av: torch.Tensor, T_av_ih: torch.Tensor, fovy: torch.Tensor, size: float,
                 which: torch.Tensor | None = None, *, decoys: int = 0, generator: torch.Generator | None = None,
                 point=GRIPPER_IN_IH) -> torch.Tensor:
    """Agent views ``av`` uint8 [B, 3, H, W] with the gripper covered by a grey square of side
    ``size`` x H around where ``point`` (in the in-hand camera's frame) projects (``T_av_ih``
    [B, 4, 4] OpenCV, ``fovy`` [B] / [B, 1] of the agent view), in frames where ``which`` [B] is
    True. With ``decoys`` > 0 the square is shifted at random (up to 0.4 of its side, so it still
    covers the point) and that many more squares land anywhere in the frame (``generator``): the
    squares' places then do not say where the gripper is. A synthesizer trained on such views has
    to take the gripper's place from the pose; scored on them, it shows how much it relies on
    seeing the arm."""
    from synih.geometry import project_point

    h, w = av.shape[-2:]
    side = max(1, round(size * h))
    xy, in_front = project_point(T_av_ih.to(torch.float32), fovy.to(torch.float32), (h, w), point)
    centres = xy[:, None]
    if decoys:
        device = generator.device if generator is not None else "cpu"
        shift = torch.rand(xy.shape[0], 1, 2, generator=generator, device=device).to(xy.device)
        shift = (shift - 0.5) * 0.8 * side  # the gripper's square moves, still covering the point
        extra = torch.rand(xy.shape[0], decoys, 2, generator=generator, device=device).to(xy.device)
        extra = extra * torch.tensor([w, h], dtype=xy.dtype, device=xy.device)  # decoys anywhere
        centres = torch.cat([centres + shift, extra], 1)
    which = in_front if which is None else which.to(in_front.device) & in_front
    return hide_squares(av, centres, side, which)


# The agent-view crop's centre, in the in-hand camera's frame (OpenCV, metres): 15 cm ahead of the
# wrist camera and 4 cm below its axis, past the Panda's grip site (9.7 cm ahead, 5 cm below), so a
# 0.36 m crop holds the hand, the fingers and what lies under them.
CROP_CENTRE_IN_IH = (0.0, 0.04, 0.15)


def crop_around_point(images: torch.Tensor, T_a_b: torch.Tensor, fovy: torch.Tensor, side_m: float, size: int,
                      point=CROP_CENTRE_IN_IH) -> torch.Tensor:
    """Square crops of camera a's ``images`` [B, 3, H, W] (any dtype; returned as float in the same
    value range) around where ``point`` (metres, in camera b's frame) projects, ``side_m`` metres on
    a side at that point's depth, resampled bilinearly to [B, 3, size, size]; outside the frame
    reads as zeros, and so does a frame whose point lies behind camera a. ``T_a_b`` [B, 4, 4]
    OpenCV (pose of b in a's frame), ``fovy`` [B] or [B, 1] radians of a. With a = the agent view
    and b = the in-hand camera, the crop shows the gripper's surroundings at the agent view's full
    resolution, wherever the arm is."""
    from synih.geometry import project_point

    if side_m <= 0 or size < 1:
        raise ValueError(f"crop_around_point: side_m={side_m}, size={size}: expected side_m > 0 and size >= 1")
    b, _, h, w = images.shape
    T = T_a_b.to(torch.float32)
    fov = fovy.to(torch.float32).reshape(-1)
    xy, in_front = project_point(T, fov, (h, w), point)
    depth = (T[:, :3, :3] @ torch.as_tensor(point, dtype=torch.float32, device=T.device) + T[:, :3, 3])[:, 2]
    side_px = 0.5 * h / torch.tan(0.5 * fov) * side_m / depth.clamp_min(1e-3)  # pinhole: f * size / depth
    theta = torch.zeros(b, 2, 3, device=T.device)  # output [-1, 1] -> input [-1, 1] (align_corners=False)
    theta[:, 0, 0], theta[:, 1, 1] = side_px / w, side_px / h
    theta[:, 0, 2], theta[:, 1, 2] = 2.0 * xy[:, 0] / w - 1.0, 2.0 * xy[:, 1] / h - 1.0
    x = images.to(torch.float32)
    grid = F.affine_grid(theta, (b, 3, size, size), align_corners=False)
    out = F.grid_sample(x, grid.to(x.device), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out * in_front.to(out.device, out.dtype)[:, None, None, None]


def reproject(images: torch.Tensor, depth: torch.Tensor, fovy_a: torch.Tensor, T_a_b: torch.Tensor,
              fovy_b: torch.Tensor, size: int) -> torch.Tensor:
    """Camera a's ``images`` [B, 3, H, W] (uint8) seen from camera b, by their ``depth`` [B, 1, H, W]
    (metres along a's optical axis): every pixel of a is lifted to its 3-D point and drawn where
    that point lands in b's [size, size] image; the nearest point wins a pixel, and a pixel no
    point lands on stays 0. Returns uint8 [B, 3, size, size]. ``T_a_b`` [B, 4, 4] OpenCV (pose of
    b in a's frame), ``fovy_a`` / ``fovy_b`` [B] or [B, 1] radians (square pixels, principal points
    at the centres). With a = the agent view and b = the in-hand camera this puts what the agent
    view sees where the wrist camera would see it: the object's place is geometry, not a guess."""
    if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"reproject: images must be uint8 [B, 3, H, W], got {images.dtype} {tuple(images.shape)}")
    b, _, h, w = images.shape
    if tuple(depth.shape) != (b, 1, h, w):
        raise ValueError(f"reproject: depth must be [{b}, 1, {h}, {w}] like the images, got {tuple(depth.shape)}")
    if size < 1:
        raise ValueError(f"reproject: size={size}, expected >= 1")
    dev = images.device
    T = T_a_b.to(dev, torch.float64)
    d = depth.to(dev, torch.float64).reshape(b, -1)
    fa = 0.5 * h / torch.tan(0.5 * fovy_a.to(dev, torch.float64).reshape(-1))
    fb = 0.5 * size / torch.tan(0.5 * fovy_b.to(dev, torch.float64).reshape(-1))
    ys, xs = torch.meshgrid(torch.arange(h, device=dev) + 0.5 - 0.5 * h, torch.arange(w, device=dev) + 0.5 - 0.5 * w,
                            indexing="ij")
    pts = torch.stack([xs.reshape(1, -1) * d / fa[:, None], ys.reshape(1, -1) * d / fa[:, None], d], -1)  # [B, HW, 3]
    R, t = T[:, :3, :3], T[:, :3, 3]  # b's pose in a: a point p_a is R^T (p_a - t) in b
    p = torch.einsum("bji,bnj->bni", R, pts - t[:, None, :])
    z = p[..., 2]
    safe = z.clamp_min(1e-6)
    u = torch.floor(fb[:, None] * p[..., 0] / safe + 0.5 * size).long()
    v = torch.floor(fb[:, None] * p[..., 1] / safe + 0.5 * size).long()
    ok = (z > 1e-3) & (d > 0) & torch.isfinite(d) & (u >= 0) & (u < size) & (v >= 0) & (v < size)
    target = (torch.arange(b, device=dev)[:, None] * size * size + v * size + u)[ok]
    zbuf = torch.full((b * size * size,), float("inf"), dtype=torch.float64, device=dev)
    zbuf.scatter_reduce_(0, target, z[ok], reduce="amin")
    source = torch.arange(b * h * w, device=dev).reshape(b, -1)[ok]
    nearest = z[ok] == zbuf[target]  # ties (equal depths) go to the last source pixel: deterministic
    winner = torch.full((b * size * size,), -1, dtype=torch.long, device=dev)
    winner.scatter_reduce_(0, target[nearest], source[nearest], reduce="amax")
    colours = images.permute(0, 2, 3, 1).reshape(b * h * w, 3)
    out = torch.zeros(b * size * size, 3, dtype=torch.uint8, device=dev)
    hit = winner >= 0
    out[hit] = colours[winner[hit]]
    return out.reshape(b, size, size, 3).permute(0, 3, 1, 2).contiguous()


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write a uint8 HWC image as PNG atomically."""
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")
    return path
