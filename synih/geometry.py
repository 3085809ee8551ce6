"""Rigid transforms, camera conventions, relative poses, the ZeroNVS pose encoding and the
real-robot calibration chain.

Every function takes numpy arrays or torch tensors of shape [..., 4, 4] (batched over any leading
dims) and returns the same type. Poses are camera-to-world unless a name says otherwise.
Conventions: robosuite's ``get_camera_extrinsic_matrix`` returns OpenCV axes (x right, y down,
z forward); MuJoCo's own camera frame and ZeroNVS use OpenGL axes (x right, y up, z backward).
This module imports nothing of synih.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# Right-multiplying a camera-to-world pose by this flips OpenCV <-> OpenGL camera axes.
_CV_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _lib(x):
    return torch if isinstance(x, torch.Tensor) else np


def check_se3(T, name: str = "pose", atol: float = 1e-4):
    """Raise ValueError unless ``T`` is [..., 4, 4], finite, with an orthonormal, det +1 rotation
    and bottom row (0, 0, 0, 1). Returns ``T`` unchanged so it can wrap an expression."""
    shape = tuple(T.shape)
    if len(shape) < 2 or shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected a [..., 4, 4] SE(3) matrix, got shape {shape}")
    Tn = T.detach().cpu().double().numpy() if isinstance(T, torch.Tensor) else np.asarray(T, dtype=np.float64)
    if not np.isfinite(Tn).all():
        raise ValueError(f"{name}: expected finite values, found NaN/inf")
    R = Tn[..., :3, :3]
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(initial=0.0)
    if err > atol:
        raise ValueError(f"{name}: rotation is not orthonormal (max |R R^T - I| = {err:.2e} > {atol:g})")
    if Tn.size and np.linalg.det(R).min() < 0:
        raise ValueError(f"{name}: rotation has determinant -1 (a reflection), expected +1")
    bottom = np.abs(Tn[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    if bottom > atol:
        raise ValueError(f"{name}: bottom row must be (0, 0, 0, 1), max deviation {bottom:.2e}")
    return T


def invert_se3(T):
    """Inverse of a rigid transform [..., 4, 4] using R^T (exact, no general matrix inverse)."""
    lib = _lib(T)
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Rt = R.transpose(-1, -2) if lib is torch else np.swapaxes(R, -1, -2)
    out = lib.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -(Rt @ t)
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts):
    """Product T1 @ T2 @ ... of rigid transforms (applied right to left to points)."""
    if not Ts:
        raise ValueError("compose: expected at least one transform")
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def make_se3(R, t):
    """Build [..., 4, 4] from a rotation [..., 3, 3] and a translation [..., 3]."""
    lib = _lib(R)
    shape = tuple(R.shape[:-2]) + (4, 4)
    T = lib.zeros(shape, dtype=R.dtype) if lib is np else torch.zeros(shape, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def relative_pose(c2w_a, c2w_b):
    """T_a->b = inv(c2w_a) @ c2w_b: the pose of camera b expressed in camera a's frame."""
    return invert_se3(c2w_a) @ c2w_b


def opencv_to_opengl(c2w):
    """Switch a camera-to-world pose between OpenCV and OpenGL camera axes (an involution)."""
    flip = torch.as_tensor(_CV_GL, dtype=c2w.dtype, device=c2w.device) if isinstance(c2w, torch.Tensor) else _CV_GL
    return c2w @ flip


opengl_to_opencv = opencv_to_opengl


def fovy_from_intrinsics(K, height: int):
    """Vertical field of view (radians) of a pinhole camera: 2 atan(H / (2 fy))."""
    lib = _lib(K)
    return 2.0 * lib.arctan(height / (2.0 * K[..., 1, 1]))


def intrinsics_from_fovy(fovy: float, height: int, width: int) -> np.ndarray:
    """Pinhole K [3, 3] with square pixels and the principal point at the image centre, as
    robosuite's ``get_camera_intrinsic_matrix`` builds it."""
    f = 0.5 * height / math.tan(0.5 * fovy)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def zeronvs_pose_encoding(rel_opengl, fovy, scale=0.7):
    """ZeroNVS ``7dof_quantile_scale`` conditioning, 19-d per pose.

    rel_opengl: [..., 4, 4] relative pose inv(cond_c2w) @ target_c2w in OpenGL axes.
    fovy: [...] or scalar, the condition camera's vertical fov in radians.
    scale: scene scale (ZeroNVS uses the 0.2 depth quantile in training, 0.7 at inference).
    Returns [..., 19]: the 16 entries of the pose (translation divided by max(scale, 1e-2) then
    squashed by 5 tanh(x / 10)), fov, sin fov, cos fov.
    """
    lib = _lib(rel_opengl)
    rel = rel_opengl.clone() if lib is torch else np.array(rel_opengl, dtype=np.float64, copy=True)
    t = rel[..., :3, 3] / max(float(scale), 1e-2)
    rel[..., :3, 3] = 5.0 * lib.tanh(t / 10.0)
    flat = rel.reshape(*rel.shape[:-2], 16)
    if lib is torch:
        flat = torch.nan_to_num(flat)
        fov = torch.as_tensor(fovy, dtype=flat.dtype, device=flat.device).expand(flat.shape[:-1])
        return torch.cat([flat, fov[..., None], torch.sin(fov)[..., None], torch.cos(fov)[..., None]], -1)
    flat = np.nan_to_num(flat)
    fov = np.broadcast_to(np.asarray(fovy, dtype=flat.dtype), flat.shape[:-1])
    return np.concatenate([flat, fov[..., None], np.sin(fov)[..., None], np.cos(fov)[..., None]], -1)


def plucker_rays(T_a_b: torch.Tensor, fovy: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Plücker coordinates of camera b's pixel rays in camera a's frame: [B, 6, H, W] float, the
    unit direction d (3 channels) and the moment o x d (3 channels) of the ray through each pixel
    centre, o being b's centre. ``T_a_b`` [B, 4, 4] in OpenCV axes (pose of b in a's frame);
    ``fovy`` [B] radians of b's pinhole (square pixels, principal point at the centre). A dense,
    per-pixel pose condition: unlike a global pose vector it tells each output pixel where it looks."""
    h, w = (int(v) for v in hw)
    T = torch.as_tensor(T_a_b)
    f = 0.5 * h / torch.tan(0.5 * torch.as_tensor(fovy, dtype=T.dtype, device=T.device).reshape(-1))  # [B] pixels
    ys = torch.arange(h, dtype=T.dtype, device=T.device) + 0.5 - 0.5 * h
    xs = torch.arange(w, dtype=T.dtype, device=T.device) + 0.5 - 0.5 * w
    grid = torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w), torch.ones(h, w, dtype=T.dtype,
                                                                                       device=T.device)], -1)
    rays_b = grid[None] / torch.stack([f, f, torch.ones_like(f)], -1)[:, None, None, :]  # [B, H, W, 3] (x/f, y/f, 1)
    d = torch.einsum("bij,bhwj->bhwi", T[:, :3, :3], rays_b)
    d = d / d.norm(dim=-1, keepdim=True)
    o = T[:, None, None, :3, 3].expand_as(d)
    return torch.cat([d, torch.cross(o, d, dim=-1)], -1).permute(0, 3, 1, 2).contiguous()


def project_point(T_a_b: torch.Tensor, fovy: torch.Tensor, hw: tuple[int, int],
                  point_b=(0.0, 0.0, 0.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """Where ``point_b`` (metres, in camera b's frame; default b's centre) appears in camera a's
    image: pixel (x, y) [B, 2] float (x right, y down, (0, 0) the top-left corner) and whether it
    lies in front of a [B] bool. ``T_a_b`` [B, 4, 4] in OpenCV axes (pose of b in a's frame),
    ``fovy`` [B] or [B, 1] radians of a's pinhole (square pixels, principal point at the centre)."""
    h, w = (int(v) for v in hw)
    T = torch.as_tensor(T_a_b)
    q = torch.as_tensor(point_b, dtype=T.dtype, device=T.device)
    p = T[:, :3, :3] @ q + T[:, :3, 3]
    f = 0.5 * h / torch.tan(0.5 * torch.as_tensor(fovy, dtype=T.dtype, device=T.device).reshape(-1))
    z = p[:, 2].clamp_min(1e-6)
    xy = torch.stack([f * p[:, 0] / z + 0.5 * w, f * p[:, 1] / z + 0.5 * h], -1)
    return xy, p[:, 2] > 1e-6


def calibrate_world_to_av(T_w_gripper_t0, T_gripper_ih, T_av_ih_t0):
    """Agent-view camera pose in the robot's world (base) frame from one measured frame:
    T_W->AV = T_W->gripper(t0) @ T_gripper->IH @ inv(T_AV->IH(t0))."""
    for T, n in ((T_w_gripper_t0, "T_W->gripper(t0)"), (T_gripper_ih, "T_gripper->IH"), (T_av_ih_t0, "T_AV->IH(t0)")):
        check_se3(T, n)
    return compose(T_w_gripper_t0, T_gripper_ih, invert_se3(T_av_ih_t0))


def relative_pose_from_gripper(T_w_av, T_w_gripper_t, T_gripper_ih):
    """Per-frame in-hand pose relative to the agent view from the gripper's forward kinematics:
    T_AV->IH(t) = inv(T_W->AV) @ T_W->gripper(t) @ T_gripper->IH. Batched over t."""
    for T, n in ((T_w_av, "T_W->AV"), (T_w_gripper_t, "T_W->gripper(t)"), (T_gripper_ih, "T_gripper->IH")):
        check_se3(T, n)
    return compose(invert_se3(T_w_av), T_w_gripper_t, T_gripper_ih)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose [4, 4] in OpenCV axes (z forward, y down) of a camera at ``eye``
    looking at ``target`` (numpy); ``up`` must not be parallel to the viewing direction."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return make_se3(np.stack([x, np.cross(z, x), z], -1), eye)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [N, 4] in (x, y, z, w) order with w >= 0 from rotation matrices [N, 3, 3] (numpy)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R)).as_quat()
    return np.where(q[:, 3:4] < 0, -q, q)


def quat_xyzw_to_matrix(q):
    """Rotation matrices [..., 3, 3] from unit quaternions [..., 4] in (x, y, z, w) order, the
    order robosuite and scipy use."""
    lib = _lib(q)
    n = lib.sqrt((q * q).sum(-1, keepdims=True)) if lib is np else q.norm(dim=-1, keepdim=True)
    x, y, z, w = [(q / n)[..., i] for i in range(4)]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    if lib is torch:
        return torch.stack([torch.stack(r, -1) for r in rows], -2)
    return np.stack([np.stack(r, -1) for r in rows], -2)
