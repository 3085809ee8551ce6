"""The robot interface of deployment: what an arm (real or simulated) gives and what it takes.

:class:`Robot` is a ``typing.Protocol``: ``observe() -> Observation``, ``act(actions [k, A])``,
``close()``. :class:`CameraRig` holds the calibration that turns the gripper pose into the
relative camera pose the synthesizer needs. This module uses numpy and synih.geometry only, so a
simulator (synih.envs.sim_robot) or a real arm's driver implements it without model code;
synih.deploy runs the policy on anything that satisfies :class:`Robot`.

Frames and units: poses are float64 [4, 4] rigid transforms in metres; ``T_a_b`` is frame b
expressed in frame a (it maps b's coordinates to a's). W is the robot's world (base) frame, the
frame of the gripper pose and of the demonstrations' extrinsics; camera frames use OpenCV axes
(x right, y down, z forward), like every pose in synih.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from synih.geometry import calibrate_world_to_av, check_se3, matrix_to_quat_xyzw, relative_pose_from_gripper

IMAGE_CHANNELS = 3
PROPRIO_SHAPES = {"eef_pos": (3,), "eef_quat": (4,), "gripper_qpos": (2,)}  # as synih.keys documents


def _image(x, name: str) -> np.ndarray:
    x = np.asarray(x)
    if x.dtype != np.uint8 or x.ndim != 3 or x.shape[-1] != IMAGE_CHANNELS or min(x.shape[:2]) < 1:
        raise ValueError(f"Observation.{name}: expected uint8 [H, W, 3] RGB, got {x.dtype} {tuple(x.shape)}")
    return x


def _vector(x, name: str, shape: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != shape or not np.isfinite(x).all():
        raise ValueError(f"Observation.{name}: expected finite float {list(shape)}, got {tuple(x.shape)} {x.ravel()[:8]}")
    return x


@dataclass(frozen=True)
class Observation:
    """One observation of the robot, taken at ``timestamp``.

    av_image: uint8 [H, W, 3] RGB, upright (HWC, what camera drivers deliver), any resolution:
        the loop resizes it (bilinear) to the policy's input size.
    eef_pos [3] (m, in W), eef_quat [4] (x, y, z, w, in W), gripper_qpos [2]: the policy's
        proprioception, in the units of its demonstrations (see :meth:`from_gripper_pose`).
    T_w_gripper [4, 4]: the gripper (flange) frame in W from forward kinematics, the frame the
        hand-eye calibration T_gripper->IH refers to.
    timestamp: seconds (the robot's clock), capture time of ``av_image``.
    ih_image: the real in-hand image, uint8 [h, w, 3], optional: logged for comparison only,
        never given to the policy.
    done: the robot (or the task monitor) says the episode is over; the loop stops before acting.
    info: scalar extras to log per step (e.g. ``success``).
    av_depth: float [H, W] metres along the agent camera's optical axis, registered to
        ``av_image`` pixel for pixel (an RGB-D camera's depth aligned to its colour image); 0 or
        non-finite where the sensor has no reading. Needed only by a synthesizer that reads the
        agent view reprojected into the in-hand camera (``NVSConfig.av_warp``).
    """

    av_image: np.ndarray
    eef_pos: np.ndarray
    eef_quat: np.ndarray
    gripper_qpos: np.ndarray
    T_w_gripper: np.ndarray
    timestamp: float
    ih_image: np.ndarray | None = None
    done: bool = False
    info: dict[str, float] = field(default_factory=dict)
    av_depth: np.ndarray | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("av_image", _image(self.av_image, "av_image"))
        if self.av_depth is not None:
            d = np.asarray(self.av_depth)
            if d.shape != self.av_image.shape[:2] or d.dtype.kind != "f":
                raise ValueError(f"Observation.av_depth: expected float [{self.av_image.shape[0]}, "
                                 f"{self.av_image.shape[1]}] metres (av_image's pixels), got {d.dtype} {tuple(d.shape)}")
            set_("av_depth", d.astype(np.float32, copy=False))
        if self.ih_image is not None:
            set_("ih_image", _image(self.ih_image, "ih_image"))
        for name, shape in PROPRIO_SHAPES.items():
            set_(name, _vector(getattr(self, name), name, shape))
        T = np.asarray(self.T_w_gripper, dtype=np.float64)
        check_se3(T, "Observation.T_w_gripper")
        set_("T_w_gripper", T)
        if not math.isfinite(float(self.timestamp)):
            raise ValueError(f"Observation.timestamp: expected finite seconds, got {self.timestamp!r}")
        set_("timestamp", float(self.timestamp))
        set_("done", bool(self.done))
        bad = {k: v for k, v in self.info.items() if not isinstance(k, str) or not isinstance(v, (int, float, bool, np.number))}
        if bad:
            raise ValueError(f"Observation.info: expected {{str: number}}, got {bad}")

    @classmethod
    def from_gripper_pose(cls, av_image, T_w_gripper, gripper_qpos, timestamp: float, **kwargs) -> "Observation":
        """Proprioception taken from the gripper pose (eef = gripper frame), exactly as
        ``python -m synih.data.import_bag`` writes real demonstrations: the usual constructor for
        a real arm."""
        T = np.asarray(T_w_gripper, dtype=np.float64)
        check_se3(T, "Observation.T_w_gripper")
        return cls(av_image=av_image, eef_pos=T[:3, 3], eef_quat=matrix_to_quat_xyzw(T[None, :3, :3])[0],
                   gripper_qpos=gripper_qpos, T_w_gripper=T, timestamp=timestamp, **kwargs)


@runtime_checkable
class Robot(Protocol):
    """What the deployment loop needs from an arm (see docs/real_robot.md).

    observe(): the latest :class:`Observation`; returns promptly (no waiting for a new frame
        beyond one camera period), called once per control step.
    act(actions): float32 [k, A] actions in the demonstrations' action space, executed in order,
        one per control period; the loop sends the one action due now (k = 1). Validate and clip
        to the arm's safe range here.
    close(): stop the arm safely (hold position, release nothing) and free the hardware;
        idempotent, called once on every exit path (normal end, exception, Ctrl-C).
    """

    def observe(self) -> Observation: ...

    def act(self, actions: np.ndarray) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class CameraRig:
    """The calibration of the two cameras against the arm, float64, validated.

    T_gripper_ih [4, 4]: hand-eye calibration, the in-hand camera in the gripper frame.
    T_w_av [4, 4]: the (fixed) agent-view camera in the world frame.
    av_fovy: vertical field of view of the agent view in radians (the NVS conditioning).
    ih_fovy: vertical field of view of the in-hand camera in radians, or None (unknown): needed
        by a synthesizer that reprojects the agent view into that camera (``NVSConfig.av_warp``).
    """

    T_gripper_ih: np.ndarray
    T_w_av: np.ndarray
    av_fovy: float
    ih_fovy: float | None = None

    def __post_init__(self):
        for name in ("T_gripper_ih", "T_w_av"):
            T = np.asarray(getattr(self, name), dtype=np.float64)
            check_se3(T, f"CameraRig.{name}")
            object.__setattr__(self, name, T)
        for name in ("av_fovy", "ih_fovy"):
            value = getattr(self, name)
            if value is None and name == "ih_fovy":
                continue
            if not 0.0 < float(value) < math.pi:
                raise ValueError(f"CameraRig.{name}: expected radians in (0, pi), got {value!r}")
            object.__setattr__(self, name, float(value))

    def T_av_ih(self, T_w_gripper: np.ndarray) -> np.ndarray:
        """T_AV->IH(t) = inv(T_W->AV) @ T_W->gripper(t) @ T_gripper->IH, [..., 4, 4]."""
        return relative_pose_from_gripper(self.T_w_av, np.asarray(T_w_gripper, dtype=np.float64), self.T_gripper_ih)

    @classmethod
    def from_first_frame(cls, T_gripper_ih, T_av_ih_t0, T_w_gripper_t0, av_fovy: float,
                         ih_fovy: float | None = None) -> "CameraRig":
        """The paper's chain from one measured frame: T_W->AV = T_W->gripper(t0) @ T_gripper->IH
        @ inv(T_AV->IH(t0)) (use after moving the agent-view camera)."""
        return cls(T_gripper_ih, calibrate_world_to_av(T_w_gripper_t0, T_gripper_ih, T_av_ih_t0), av_fovy, ih_fovy)

    def to_dict(self) -> dict:
        return {"T_gripper_ih": self.T_gripper_ih.tolist(), "T_w_av": self.T_w_av.tolist(), "av_fovy": self.av_fovy,
                "ih_fovy": self.ih_fovy}


__all__ = ["CameraRig", "Observation", "Robot"]
