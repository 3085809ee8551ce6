"""Image helpers: the grey squares that hide the gripper in agent views."""

import pytest
import torch

from synih.images import hide_squares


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
