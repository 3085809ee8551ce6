"""Image helpers: the grey squares that hide the gripper in agent views, the crop around it, the
reprojection into another camera, depth resizing and a real RGB-D camera's depth noise."""

import math

import numpy as np
import pytest
import torch

from synih.geometry import project_point
from synih.images import crop_around_point, hide_squares, reproject, resize_depth


def test_hide_squares_fills_exactly_the_square_around_each_centre_of_the_chosen_frames():
    images = torch.full((3, 3, 8, 10), 200, dtype=torch.uint8)
    centres = torch.tensor([[4.0, 3.0], [0.0, 0.0], [5.0, 5.0]])  # (x, y) in pixels; frame 1 at the corner
    out = hide_squares(images, centres, side=4, which=torch.tensor([True, True, False]), fill=7)
    assert images.eq(200).all()  # a copy
    expected = torch.zeros(8, 10, dtype=torch.bool)
    expected[1:5, 2:6] = True  # pixel centres within 2 px of (4, 3)
    assert torch.equal(out[0, 0] == 7, expected)
    corner = torch.zeros(8, 10, dtype=torch.bool)
    corner[:2, :2] = True  # clipped at the border
    assert torch.equal(out[1, 1] == 7, corner)
    assert torch.equal(out[2], images[2])  # not chosen
    assert torch.equal(out[:, 0], out[:, 2])  # every channel


@pytest.mark.parametrize("side", [1, 3])
def test_hide_squares_covers_side_squared_pixels_inside_the_image(side):
    out = hide_squares(torch.zeros(1, 3, 9, 9, dtype=torch.uint8), torch.tensor([[4.5, 4.5]]), side=side, fill=1)
    assert int(out[0, 0].sum()) == side * side


def test_hide_squares_takes_several_squares_per_frame():
    centres = torch.tensor([[[1.0, 1.0], [7.0, 7.0]]])  # [B=1, K=2, 2]
    out = hide_squares(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), centres, side=2, fill=1)
    assert int(out[0, 0].sum()) == 8 and out[0, 0, 0, 0] == 1 and out[0, 0, 7, 7] == 1


def _ramp_views(b=2, hw=(64, 80)):
    """Agent views whose value at each pixel is its column index (channel 0) and row index (1)."""
    h, w = hw
    img = torch.zeros(b, 3, h, w)
    img[:, 0] = torch.arange(w, dtype=torch.float32)[None, None, :]
    img[:, 1] = torch.arange(h, dtype=torch.float32)[None, :, None]
    return img


def test_crop_around_point_is_centred_on_the_projection_and_scaled_by_depth():
    """The crop samples a square of side_m metres at the point's depth around its projection:
    on a ramp image every output pixel reads its own source coordinate."""
    img = _ramp_views()
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor([[0.05, -0.02, 0.6], [-0.1, 0.03, 1.2]])  # the second twice as deep
    fovy = torch.full((2, 1), math.radians(45.0))
    point, side_m, size = (0.0, 0.04, 0.15), 0.2, 16
    crop = crop_around_point(img, T, fovy, side_m, size, point=point)
    assert crop.shape == (2, 3, size, size)
    xy, _ = project_point(T, fovy, (64, 80), point)
    depth = T[:, 2, 3] + point[2]
    f = 32.0 / math.tan(math.radians(22.5))
    for i in range(2):
        side_px = float(f * side_m / depth[i])
        u = xy[i, 0] - side_px / 2 + (torch.arange(size) + 0.5) * side_px / size  # continuous x of each column
        v = xy[i, 1] - side_px / 2 + (torch.arange(size) + 0.5) * side_px / size
        torch.testing.assert_close(crop[i, 0, size // 2], u - 0.5, atol=1e-3, rtol=0)  # pixel i's centre is i + 0.5
        torch.testing.assert_close(crop[i, 1, :, size // 2], v - 0.5, atol=1e-3, rtol=0)
    spans = crop[:, 0, size // 2, -1] - crop[:, 0, size // 2, 0]
    torch.testing.assert_close(spans[0] / spans[1], depth[1] / depth[0])  # twice as deep: half the pixels


def test_crop_around_point_is_zero_outside_the_frame_and_behind_the_camera():
    img = torch.full((2, 3, 32, 32), 200, dtype=torch.uint8)
    T = torch.eye(4).repeat(2, 1, 1)
    T[0, :3, 3] = torch.tensor([0.0, 0.0, -1.0])  # the point is 0.85 m behind the agent view
    T[1, :3, 3] = torch.tensor([0.2, 0.0, 0.5])  # right of centre: the crop's right third leaves the frame
    crop = crop_around_point(img, T, torch.full((2,), math.radians(45.0)), 0.5, 8, point=(0.0, 0.0, 0.15))
    assert crop.dtype == torch.float32 and crop[0].abs().sum() == 0
    assert crop[1, :, :, 0].min() > 150 and crop[1, :, :, -1].max() == 0
    with pytest.raises(ValueError, match="side_m=0"):
        crop_around_point(img, T, torch.full((2,), 0.8), 0.0, 8)


def _coloured(h, w):
    """uint8 [1, 3, h, w] whose pixel (y, x) reads (x, y, 7): each colour names its source pixel."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack([xs, ys, torch.full_like(xs, 7)])[None].to(torch.uint8)


def test_reproject_is_the_identity_for_the_same_camera_and_shifts_by_the_pinhole_disparity():
    """Same pose and field of view: every pixel lands on itself. The target camera moved 1 / f m to
    the right in front of a wall 1 m away: the image moves one pixel to the left."""
    img, fov = _coloured(16, 16), torch.full((1,), math.radians(60.0))
    depth = torch.ones(1, 1, 16, 16)
    assert torch.equal(reproject(img, depth, fov, torch.eye(4)[None], fov, 16), img)
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = math.tan(math.radians(30.0)) / 8  # 1 / f: a shift of exactly one pixel at 1 m
    moved = reproject(img, depth, fov, T, fov, 16)
    assert torch.equal(moved[..., :15], img[..., 1:]) and moved[..., 15].eq(0).all()  # nothing lands on the last column
    half = reproject(img, depth, fov, torch.eye(4)[None], fov, 8)  # half the size: every other source pixel
    assert torch.equal(half[0, 0, 0], torch.tensor([1, 3, 5, 7, 9, 11, 13, 15], dtype=torch.uint8))


def test_reproject_keeps_the_nearest_point_and_drops_what_is_behind_the_camera():
    """A camera 0.4 m to the right of one that sees a wall 1 m away whose right half stands at
    0.5 m: the near half shifts by f * 0.4 / 0.5 = 5.5 px, the far half by 2.8 px, and where
    both land (column 0) the near pixel wins."""
    img, fov = _coloured(8, 8).repeat(2, 1, 1, 1), torch.full((2,), math.radians(60.0))
    depth = torch.ones(2, 1, 8, 8)
    depth[0, 0, :, 4:] = 0.5
    T = torch.eye(4).repeat(2, 1, 1)
    T[0, 0, 3] = 0.4
    T[1, 2, 3] = 2.0  # 2 m forward: everything lies behind it
    out = reproject(img, depth, fov, T, fov, 8)
    f = 4 / math.tan(math.radians(30.0))
    land = lambda col, d: math.floor(col + 0.5 - 4 - f * 0.4 / d + 4)  # noqa: E731  where source column col lands
    assert land(6, 0.5) == land(3, 1.0) == 0 and land(7, 0.5) == 1
    assert out[0, 0, 0, :2].tolist() == [6, 7] and out[0, 0, 0, 2:].eq(0).all()
    assert out[1].eq(0).all()
    with pytest.raises(ValueError, match="depth must be"):
        reproject(img, depth[:, :, :4], fov, T, fov, 8)


def test_resize_depth_takes_the_reading_at_each_pixel_centre():
    depth = np.arange(16, dtype=np.float64).reshape(4, 4)
    np.testing.assert_array_equal(resize_depth(depth, (2, 2)), [[5, 7], [13, 15]])  # no average across an edge
    up = resize_depth(depth, (8, 8))
    assert up.dtype == np.float32 and up.shape == (8, 8) and np.array_equal(up[::2, ::2], depth)
    np.testing.assert_array_equal(resize_depth(depth, (4, 4)), depth)


def test_depth_noise_grows_with_the_square_of_the_distance_and_holes_read_zero():
    from synih.images import corrupt_depth as corrupt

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
