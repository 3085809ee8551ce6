"""A simulated robot: the :class:`synih.robot.Robot` protocol on our robosuite env.

``SimRobot`` renders only the agent view (plus, with ``render_in_hand=True``, the real in-hand
image for the deployment log, never for the policy); the gripper pose is the pose of the body the
in-hand camera is mounted on, read from the sim; ``rig`` is the sim's exact calibration: the
camera mount T_gripper->IH from the MJCF (``cam_pos``/``cam_quat`` in the parent body, MuJoCo's
OpenGL camera axes flipped to OpenCV) and the agent-view extrinsic T_W->AV. So the deployment
loop's T_AV->IH(t) must equal the env's own keys.T_AV_IH, which the tests check.

Like a real camera, it gives one agent-view image at the finest size anything reads: with
``EnvConfig.nvs_image_size`` the agent view at that size (the loop resizes it for the policy),
and with ``EnvConfig.nvs_depth`` that image's depth as ``Observation.av_depth``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from synih import keys
from synih.envs.robosuite_env import EnvConfig, RobosuiteEnv
from synih.geometry import make_se3, opencv_to_opengl
from synih.robot import CameraRig, Observation

_MJ_CAM_FIXED = 0  # mujoco.mjtCamLight.mjCAMLIGHT_FIXED: the camera moves rigidly with its body


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


class SimRobot:
    """Robot protocol backed by one :class:`RobosuiteEnv` (reset on construction).

    ``state``: the env's latest observation tensordict (ground truth for tests and metrics).
    ``act`` steps the env once per action and stops inside a chunk when the episode ends;
    ``observe`` reports ``done`` (success or horizon) and ``info["success"]``.
    """

    def __init__(self, config: EnvConfig, render_in_hand: bool = False, seed: int | None = None):
        if not isinstance(config, EnvConfig):
            raise TypeError(f"SimRobot: expected an EnvConfig, got {type(config).__name__}")
        cams = keys.CAMERAS if render_in_hand else (keys.AGENTVIEW,)
        self.env = RobosuiteEnv(dataclasses.replace(config, render_cameras=cams))
        self.render_in_hand = render_in_hand
        self.closed = False
        if seed is not None:
            self.env.set_seed(seed)
        self.state = self.env.reset()
        model = self.env.robosuite_env.sim.model
        ih, av = model.camera_name2id(keys.EYE_IN_HAND), model.camera_name2id(keys.AGENTVIEW)
        for cam, i in ((keys.EYE_IN_HAND, ih), (keys.AGENTVIEW, av)):
            if model.cam_mode[i] != _MJ_CAM_FIXED:
                raise ValueError(f"SimRobot: camera {cam!r} has mode {model.cam_mode[i]}, expected fixed to its body")
        if model.cam_bodyid[av] != 0:
            raise ValueError(f"SimRobot: camera {keys.AGENTVIEW!r} is on body {model.body(model.cam_bodyid[av]).name!r}, expected the world")
        self._gripper_body = int(model.cam_bodyid[ih])
        mount_gl = make_se3(_quat_wxyz_to_matrix(model.cam_quat[ih]), np.asarray(model.cam_pos[ih], dtype=np.float64))
        self.rig = CameraRig(
            T_gripper_ih=opencv_to_opengl(mount_gl),  # the same axis flip both ways
            T_w_av=self.env.camera_poses()[keys.AGENTVIEW],
            av_fovy=float(np.deg2rad(model.cam_fovy[av])),
            ih_fovy=float(np.deg2rad(model.cam_fovy[ih])),
        )
        self.action_dim = int(self.env.action_spec.shape[-1])

    @property
    def gripper_body(self) -> str:
        """Name of the body the in-hand camera is mounted on (the "gripper" frame)."""
        return self.env.robosuite_env.sim.model.body(self._gripper_body).name

    def T_w_gripper(self) -> np.ndarray:
        """Pose [4, 4] of the gripper body in the sim's world frame, now."""
        data = self.env.robosuite_env.sim.data
        return make_se3(np.asarray(data.xmat[self._gripper_body], dtype=np.float64).reshape(3, 3),
                        np.asarray(data.xpos[self._gripper_body], dtype=np.float64))

    def observe(self) -> Observation:
        if self.closed:
            raise RuntimeError("SimRobot.observe: the robot is closed")
        s = self.state
        hwc = lambda k: s.get(k).permute(1, 2, 0).numpy()  # noqa: E731
        fine = self.env.config.nvs_image_size
        return Observation(
            av_image=hwc(keys.AV_IMAGE_NVS if fine else keys.AV_IMAGE),
            av_depth=s.get(keys.AV_DEPTH)[0].numpy() if self.env.config.nvs_depth else None,
            eef_pos=s.get(keys.EEF_POS).numpy(), eef_quat=s.get(keys.EEF_QUAT).numpy(),
            gripper_qpos=s.get(keys.GRIPPER_QPOS).numpy(),
            T_w_gripper=self.T_w_gripper(),
            timestamp=float(self.env.robosuite_env.sim.data.time),
            ih_image=hwc(keys.IH_IMAGE) if self.render_in_hand else None,
            done=bool(s.get("done", torch.zeros(1, dtype=torch.bool)).any()),
            info={"success": float(bool(s.get("terminated", torch.zeros(1, dtype=torch.bool)).any()))},
        )

    def act(self, actions: np.ndarray) -> None:
        if self.closed:
            raise RuntimeError("SimRobot.act: the robot is closed")
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != self.action_dim or not np.isfinite(a).all():
            raise ValueError(f"SimRobot.act: expected finite float [k, {self.action_dim}], got {a.dtype} {tuple(a.shape)}")
        for row in a:
            td = self.state.clone(recurse=False).set(keys.ACTION, torch.from_numpy(row.copy()))
            self.state = self.env.step(td).get("next")
            if bool(self.state.get("done").any()):
                break

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.env.close(raise_if_closed=False)


__all__ = ["SimRobot"]
