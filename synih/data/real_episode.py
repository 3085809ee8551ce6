"""A demonstration from a real-robot recording: what the bag and LeRobot importers share.

Given the kept frames of one recording (both camera images, the gripper pose T_W->gripper(t) and
the gripper joint state), the calibration chain gives T_W->AV (from the first frame, unless
given) and T_AV->IH(t); actions are the gripper's position deltas in units of ``pos_scale``
metres plus the gripper command in [-1, 1], as our scripted experts write them.
"""

from __future__ import annotations

import numpy as np

from synih.data import schema
from synih.data.calibration import Calibration
from synih.data.hdf5 import Episode
from synih.geometry import calibrate_world_to_av, matrix_to_quat_xyzw, relative_pose_from_gripper


def check_import_settings(size, tolerance_ms: float, pos_scale: float) -> None:
    """The importers' shared settings: image (H, W), frame-matching tolerance, metres per action unit."""
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"size={size}: expected (H, W) with positive ints")
    if not tolerance_ms > 0:
        raise ValueError(f"tolerance_ms={tolerance_ms}: expected > 0")
    if not pos_scale > 0:
        raise ValueError(f"pos_scale={pos_scale}: expected > 0")


def world_to_av_of(out, extend: bool) -> np.ndarray | None:
    """T_W->AV [4, 4] of the demonstration file being extended (its first frame's agent-view
    extrinsic: the camera is fixed), or None when there is no such file. An extension keeps it,
    so every demo of one file places the camera in the same spot."""
    from pathlib import Path

    from synih.data.hdf5 import open_dataset

    if not extend or not Path(out).exists():
        return None
    with open_dataset(out) as f:
        return np.asarray(f.file["data"][f.demos[0]]["obs/agentview_extrinsic"][0], dtype=np.float64)


def check_same_camera(T_file: np.ndarray, T_new: np.ndarray, out, where: str, tol_m: float = 0.01,
                      tol_deg: float = 1.0) -> None:
    """Refuse an extension whose calibration puts the fixed agent-view camera elsewhere than the file does."""
    dt = float(np.linalg.norm(T_file[:3, 3] - T_new[:3, 3]))
    cos = (np.trace(T_file[:3, :3].T @ T_new[:3, :3]) - 1.0) / 2.0
    deg = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    if dt > tol_m or deg > tol_deg:
        raise ValueError(f"{where}: places the agent-view camera {dt * 100:.1f} cm / {deg:.1f} deg from where {out}"
                         f" has it (at most {tol_m * 100:g} cm / {tol_deg:g} deg); a different calibration? import into"
                         " a new file")


def real_episode(av_images: np.ndarray, ih_images: np.ndarray, T_w_g: np.ndarray, qpos: np.ndarray | None,
                 K_av: np.ndarray, K_ih: np.ndarray, calib: Calibration, T_w_av: np.ndarray | None,
                 pos_scale: float, source: str, frame_labels, attrs: dict,
                 av_depth: np.ndarray | None = None) -> tuple[Episode, np.ndarray]:
    """(Episode, T_w_av) from N kept frames: images uint8 [N, H, W, 3], T_w_g [N, 4, 4], gripper
    joint positions ``qpos`` [N, k] (None: unknown, zeros), intrinsics [3, 3] at the image size,
    the agent view's depth [N, H, W] metres registered to it (None: not recorded).
    ``frame_labels[i]`` names frame i in the error raised when the gripper moves more than one
    action unit (``pos_scale`` m) in a step."""
    n = len(T_w_g)
    if T_w_av is None:
        T_w_av = calibrate_world_to_av(T_w_g[0], calib.T_gripper_ih, calib.T_av_ih_t0)
    T_av_ih = relative_pose_from_gripper(T_w_av, T_w_g, calib.T_gripper_ih)
    if qpos is None:
        qpos, g = np.zeros((n, 2)), np.zeros(n)
    else:
        o = qpos[:, 0]
        span = o.max() - o.min()
        g = 2.0 * (o - o.min()) / span - 1.0 if span > 0 else np.zeros(n)
    pos = T_w_g[:, :3, 3]
    quat = matrix_to_quat_xyzw(T_w_g[:, :3, :3])
    dpos = np.concatenate([np.diff(pos, axis=0), np.zeros((1, 3))]) / pos_scale
    if np.abs(dpos).max() > 1.0:
        t = int(np.abs(dpos).max(-1).argmax())
        raise ValueError(f"{source}: frame {frame_labels[t]}: the gripper moves {np.abs(dpos[t]).max() * pos_scale:.4f} m"
                         f" in one step, more than pos_scale={pos_scale} m (one unit of action); raise pos_scale")
    actions = np.concatenate([dpos, np.append(g[1:], g[-1])[:, None]], -1)
    rewards, dones = np.zeros(n), np.zeros(n, dtype=np.int64)
    rewards[-1], dones[-1] = 1.0, 1
    obs = {
        "obs/agentview_image": av_images,
        "obs/robot0_eye_in_hand_image": ih_images,
        "obs/robot0_eef_pos": pos,
        "obs/robot0_eef_quat": quat,
        "obs/robot0_gripper_qpos": qpos,
        "obs/agentview_extrinsic": np.broadcast_to(T_w_av, (n, 4, 4)).copy(),
        "obs/robot0_eye_in_hand_extrinsic": T_w_av @ T_av_ih,
        "obs/agentview_intrinsic": np.broadcast_to(K_av, (n, 3, 3)).copy(),
        "obs/robot0_eye_in_hand_intrinsic": np.broadcast_to(K_ih, (n, 3, 3)).copy(),
    }
    if av_depth is not None:
        obs[schema.DEPTH_FIELD.name] = np.asarray(av_depth, dtype=np.float32)[..., None]
    ep = Episode(actions=actions, states=np.concatenate([pos, quat], -1), rewards=rewards, dones=dones, obs=obs,
                 model_file="", attrs=attrs)
    return ep, T_w_av


def print_import_summary(reports: list[dict], out, tolerance_ms: float, per: str) -> int:
    """The importers' CLI summary: one line per imported recording (``per``: "topic" or "camera",
    the key ``dropped_by_<per>`` of its report), then the output path; returns exit code 0."""
    for r in reports:
        print(f"{r['source']} -> {r['demo']}: kept {r['kept']}/{r['frames']} frames, dropped {r['dropped']}"
              f" (beyond {tolerance_ms} ms, per {per}: {r[f'dropped_by_{per}']})")
    print(f"wrote {out}")
    return 0
