"""Geometry checked against independent computations (scipy rotations, general matrix inverse,
the ZeroNVS encoding written out step by step)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from synih import geometry as G


def random_se3(rng, n=None):
    shape = () if n is None else (n,)
    R = Rotation.random(num=n, random_state=rng).as_matrix()
    t = rng.normal(size=shape + (3,))
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def test_invert_and_compose_match_general_inverse():
    rng = np.random.default_rng(0)
    A, B = random_se3(rng, 5), random_se3(rng, 5)
    np.testing.assert_allclose(G.invert_se3(A), np.linalg.inv(A), atol=1e-12)
    np.testing.assert_allclose(G.compose(A, B), np.einsum("nij,njk->nik", A, B), atol=1e-12)
    At = torch.as_tensor(A)
    torch.testing.assert_close(G.invert_se3(At), torch.linalg.inv(At))


def test_relative_pose_maps_points_between_frames():
    rng = np.random.default_rng(1)
    c2w_a, c2w_b = random_se3(rng), random_se3(rng)
    rel = G.relative_pose(c2w_a, c2w_b)
    p_b = np.array([0.3, -0.2, 1.5, 1.0])  # a point in camera b's frame
    p_world = c2w_b @ p_b
    np.testing.assert_allclose(rel @ p_b, np.linalg.inv(c2w_a) @ p_world, atol=1e-12)


def test_opencv_opengl_flip_is_an_involution_and_flips_view_direction():
    rng = np.random.default_rng(2)
    c2w = random_se3(rng)
    gl = G.opencv_to_opengl(c2w)
    np.testing.assert_allclose(G.opengl_to_opencv(gl), c2w, atol=1e-12)
    # OpenCV looks along +z, OpenGL along -z: both must give the same world viewing direction.
    np.testing.assert_allclose(c2w[:3, 2], -gl[:3, 2], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 0], gl[:3, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 3], gl[:3, 3], atol=1e-12)


def test_intrinsics_fov_round_trip():
    K = G.intrinsics_from_fovy(math.radians(45.0), 84, 84)
    assert K[1, 1] == pytest.approx(42 / math.tan(math.radians(22.5)), abs=1e-9)  # robosuite agentview at 84 px
    assert K[0, 2] == 42 and K[1, 2] == 42
    assert float(G.fovy_from_intrinsics(K, 84)) == pytest.approx(math.radians(45.0))
    assert float(G.fovy_from_intrinsics(torch.as_tensor(K), 84)) == pytest.approx(math.radians(45.0))


def test_zeronvs_encoding_matches_written_out_steps():
    rng = np.random.default_rng(3)
    rel = random_se3(rng)
    fov, scale = math.radians(45.0), 0.7
    expected = rel.copy()
    for i in range(3):
        expected[i, 3] = 5 * math.tanh((rel[i, 3] / scale) / 10)
    expected = list(expected.reshape(-1)) + [fov, math.sin(fov), math.cos(fov)]
    enc = G.zeronvs_pose_encoding(rel, fov, scale)
    assert enc.shape == (19,)
    np.testing.assert_allclose(enc, expected, atol=1e-12)
    enc_t = G.zeronvs_pose_encoding(torch.as_tensor(rel[None].repeat(3, 0)), fov, scale)
    assert enc_t.shape == (3, 19)
    np.testing.assert_allclose(enc_t[1].numpy(), expected, atol=1e-12)
    # tiny scales are clamped to 1e-2, as ZeroNVS does
    np.testing.assert_allclose(G.zeronvs_pose_encoding(rel, fov, 1e-5), G.zeronvs_pose_encoding(rel, fov, 1e-2))


def test_plucker_rays_are_the_target_cameras_pixel_rays_in_the_reference_frame():
    """Each pixel's ray: unit direction through its centre (OpenCV: x right, y down, z forward),
    rotated into the reference camera's frame, and moment o x d from the target's centre."""
    R = torch.tensor(Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix(), dtype=torch.float64)
    o = torch.tensor([0.1, -0.4, 0.7], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[1, :3, :3], T[1, :3, 3] = R, o
    fovy = torch.tensor([math.radians(60.0)] * 2, dtype=torch.float64)
    rays = G.plucker_rays(T, fovy, (4, 6))
    assert rays.shape == (2, 6, 4, 6)
    d, m = rays[:, :3], rays[:, 3:]
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2, 4, 6, dtype=torch.float64))
    f = 0.5 * 4 / math.tan(math.radians(30.0))
    # pixel (row 0, col 5): centre at (5.5 - 3, 0.5 - 2) from the principal point
    ray = torch.tensor([2.5 / f, -1.5 / f, 1.0], dtype=torch.float64)
    torch.testing.assert_close(d[0, :, 0, 5], ray / ray.norm())
    assert m[0].abs().max() == 0  # a ray through the origin has no moment
    torch.testing.assert_close(d[1, :, 0, 5], R @ (ray / ray.norm()))
    torch.testing.assert_close(m[1, :, 0, 5], torch.linalg.cross(o, R @ (ray / ray.norm())))


def test_project_point_matches_the_pinhole_intrinsics():
    """A point of camera b's frame lands where K [R|t] puts it in camera a's image."""
    rng = np.random.default_rng(0)
    T = torch.tensor(random_se3(rng, 4))
    T[:, :3, 3] = torch.tensor([[0.1, -0.2, 1.5], [-0.3, 0.1, 0.8], [0.0, 0.0, 2.0], [0.2, 0.1, -1.0]])
    q = (0.05, -0.02, 0.1)
    xy, in_front = G.project_point(T, torch.full((4,), math.radians(50.0), dtype=torch.float64), (48, 64), q)
    K = torch.tensor(G.intrinsics_from_fovy(math.radians(50.0), 48, 64))
    p = T[:, :3, :3] @ torch.tensor(q, dtype=torch.float64) + T[:, :3, 3]
    uvw = p @ K.T
    torch.testing.assert_close(xy[in_front], (uvw[:, :2] / uvw[:, 2:])[in_front])
    assert in_front.tolist() == (p[:, 2] > 0).tolist() and in_front.sum() >= 3
    ahead = torch.eye(4, dtype=torch.float64)[None].clone()
    ahead[0, 2, 3] = 1.0
    centre, _ = G.project_point(ahead, torch.tensor([1.0]), (48, 64))
    torch.testing.assert_close(centre, torch.tensor([[32.0, 24.0]], dtype=torch.float64))  # the principal point


def test_quaternion_matches_scipy():
    q = Rotation.random(4, random_state=4).as_quat()  # xyzw
    np.testing.assert_allclose(G.quat_xyzw_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_calibration_chain_recovers_relative_pose():
    """Simulate a robot: fixed agent-view camera, moving gripper, known hand-eye transform."""
    rng = np.random.default_rng(5)
    T_w_av = random_se3(rng)
    T_gripper_ih = random_se3(rng)
    T_w_gripper = random_se3(rng, 20)  # gripper poses over an episode
    truth = np.linalg.inv(T_w_av)[None] @ T_w_gripper @ T_gripper_ih[None]
    T_w_av_est = G.calibrate_world_to_av(T_w_gripper[0], T_gripper_ih, truth[0])
    np.testing.assert_allclose(T_w_av_est, T_w_av, atol=1e-6)
    est = G.relative_pose_from_gripper(T_w_av_est, T_w_gripper, T_gripper_ih)
    np.testing.assert_allclose(est, truth, atol=1e-6)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.eye(3), "expected a \\[..., 4, 4\\]"),
        (np.full((4, 4), np.nan), "finite"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not orthonormal"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "determinant -1"),
        (np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]), "bottom row"),
    ],
)
def test_non_se3_input_is_rejected_with_its_name(bad, message):
    with pytest.raises(ValueError, match=message) as err:
        G.check_se3(bad, "T_gripper->IH")
    assert str(err.value).startswith("T_gripper->IH:")
    with pytest.raises(ValueError, match="T_gripper->IH"):
        G.relative_pose_from_gripper(np.eye(4), np.eye(4)[None], bad)


def test_look_at_points_the_optical_axis_at_the_target():
    eye, target = np.array([1.2, 0.1, 1.0]), np.array([0.2, 0.0, 0.3])
    T = G.look_at(eye, target)
    G.check_se3(T, "look_at")
    np.testing.assert_allclose(T[:3, 3], eye)
    target_in_cam = G.invert_se3(T) @ np.append(target, 1.0)
    np.testing.assert_allclose(target_in_cam[:2], 0.0, atol=1e-12)  # on the optical axis (OpenCV z)
    assert target_in_cam[2] == pytest.approx(np.linalg.norm(target - eye))
    assert (T[:3, :3].T @ np.array([0.0, 0.0, 1.0]))[1] < 0  # world up is image up (y down)
