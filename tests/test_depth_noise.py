"""bench/depth_noise.py's camera model: noise growing with the square of the distance, holes."""

from __future__ import annotations

import bench_scripts
import torch


def test_depth_noise_grows_with_the_square_of_the_distance_and_holes_read_zero():
    corrupt = bench_scripts.load("depth_noise").corrupt_depth
    depth = torch.cat([torch.full((1, 1, 64, 64), 1.0), torch.full((1, 1, 64, 64), 2.0)])
    depth[:, :, 0, 0] = 0.0  # no reading stays no reading
    noisy = corrupt(depth, 0.005, 0.0, torch.Generator().manual_seed(0))
    err = (noisy - depth)[:, 0, 1:].flatten(1).std(1)
    assert abs(err[0].item() - 0.005) < 0.0005 and abs(err[1].item() - 0.020) < 0.002  # 5 mm at 1 m, 4x at 2 m
    assert (noisy[:, :, 0, 0] == 0).all()
    holed = corrupt(depth, 0.0, 0.3, torch.Generator().manual_seed(0))
    assert abs((holed == 0).float().mean().item() - 0.3) < 0.03 and torch.equal(holed[holed > 0], depth[holed > 0])
    again = corrupt(depth, 0.005, 0.3, torch.Generator().manual_seed(0))
    assert torch.equal(again, corrupt(depth, 0.005, 0.3, torch.Generator().manual_seed(0)))  # seeded
