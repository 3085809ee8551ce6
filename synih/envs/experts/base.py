"""Waypoint experts over robosuite's OSC pose controller, driven by true simulator poses.

An expert walks through a list of phases (approach, descend, grasp, lift, move, align, place,
release, retreat). Each phase names a target end-effector pose (world position (3,), yaw about
world z, gripper command) as a function of the simulator state, so the target follows the objects
(e.g. "the nut's centre over the peg"). ``act`` turns the error to the target into one 7-d OSC
delta action in [-1, 1]: (dx, dy, dz, axis-angle (3,), gripper) in the robot base frame, with the
gripper pointing straight down. Per-episode randomness (speed, heights, small offsets, action
noise) comes from the numpy Generator the caller passes, so demonstrations differ but are
reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.spatial.transform import Rotation

OPEN, CLOSED = -1.0, 1.0
# Gripper pointing down at yaw 0: site x (the finger-closing axis) = world x, z = world -z.
_DOWN = np.diag([1.0, -1.0, -1.0])
# Scaling of the default BASIC/OSC_POSE controller: action 1 = 5 cm / 0.5 rad of goal offset.
_POS_SCALE, _ROT_SCALE = 0.05, 0.5


@dataclass(frozen=True)
class Target:
    """Desired gripper state: world position (3,), yaw (rad) of the closing axis, grip in {-1, 1}."""

    pos: np.ndarray
    yaw: float
    grip: float


@dataclass(frozen=True)
class Phase:
    """One waypoint: ``target(env)`` is re-evaluated every step; the phase ends once the gripper is
    within ``pos_tol`` m and ``yaw_tol`` rad of it after at least ``min_steps`` steps, or after
    ``max_steps`` steps whatever the error (so a stuck phase cannot eat the horizon)."""

    name: str
    target: Callable[[Any], Target]
    pos_tol: float = 0.01
    yaw_tol: float = 0.08
    min_steps: int = 0
    max_steps: int = 80


def wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def yaw_of(R: np.ndarray) -> float:
    """Yaw (rad) of a (3, 3) rotation's x axis projected on the world xy plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def nearest_equivalent(angle: float, reference: float, period: float) -> float:
    """The angle ``angle + k * period`` closest to ``reference`` (symmetric objects, grippers)."""
    return reference + wrap((angle - reference) * 2 * np.pi / period) * period / (2 * np.pi)


def body_pose(env, body_id: int) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and rotation (3, 3) of a MuJoCo body."""
    return env.sim.data.body_xpos[body_id].copy(), env.sim.data.body_xmat[body_id].reshape(3, 3).copy()


def eef_pose(env) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and rotation (3, 3) of the first arm's grip site (the OSC reference)."""
    robot = env.robots[0]
    sid = robot.eef_site_id[robot.arms[0]]
    return env.sim.data.site_xpos[sid].copy(), env.sim.data.site_xmat[sid].reshape(3, 3).copy()


@dataclass(frozen=True)
class Style:
    """Per-episode randomness of one demonstration (sampled in ``WaypointExpert.reset``).

    speed: largest action norm in free space (OSC saturates at 1); noise: std of the Gaussian
    added to the translation action; hover: approach height above the grasp (m); lift: extra
    lift height (m); grasp_offset: (3,) offset of the grasp point on the object (m)."""

    speed: float
    noise: float
    hover: float
    lift: float
    grasp_offset: np.ndarray


class WaypointExpert:
    """Base class: subclasses set ``env_name`` and implement ``_phases(env) -> list[Phase]``.

    Usage: ``expert.reset(env)`` after ``env.reset()``, then ``env.step(expert.act(env))`` until
    ``expert.done`` or the env reports success.
    """

    env_name: str = ""
    # Bounds of the per-episode style; subclasses may narrow them for precise tasks.
    speed_range = (0.6, 1.0)
    noise_range = (0.0, 0.05)
    hover_range = (0.06, 0.12)
    lift_range = (0.0, 0.05)
    grasp_offset_max = np.array([0.004, 0.004, 0.003])
    gain = 1.5  # proportional gain on the pose error (action units per controller range)

    def __init__(self, rng: np.random.Generator):
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        self.rng = rng
        self.phases: list[Phase] = []
        self.phase_index = 0
        self.phase_steps = 0
        self.grip = OPEN
        self.style: Style | None = None

    # -- episode control -------------------------------------------------------------------
    def reset(self, env) -> None:
        """Start a new episode on ``env`` (already reset): samples the style, plans the phases."""
        if type(env).__name__ != self.env_name:
            raise ValueError(f"env: {type(self).__name__} drives {self.env_name!r}, got a {type(env).__name__} env")
        r = self.rng
        self.style = Style(
            speed=float(r.uniform(*self.speed_range)),
            noise=float(r.uniform(*self.noise_range)),
            hover=float(r.uniform(*self.hover_range)),
            lift=float(r.uniform(*self.lift_range)),
            grasp_offset=r.uniform(-1.0, 1.0, 3) * self.grasp_offset_max,
        )
        self._base_id = env.sim.model.body_name2id(env.robots[0].robot_model.root_body)
        self._setup(env)
        self.phases = self._phases(env)
        self.phase_index = 0
        self.phase_steps = 0
        self.grip = OPEN

    @property
    def done(self) -> bool:
        """True once every phase (the retreat last) has ended; ``act`` then holds the pose."""
        return self.phase_index >= len(self.phases)

    @property
    def phase(self) -> str:
        """Name of the current phase ("done" at the end)."""
        return "done" if self.done else self.phases[self.phase_index].name

    def act(self, env) -> np.ndarray:
        """Next action (7,) float64 in [-1, 1] from the simulator state of ``env``."""
        if self.style is None:
            raise RuntimeError(f"{type(self).__name__}.act called before reset(env)")
        pos, R = eef_pose(env)
        yaw = yaw_of(R)
        while not self.done:
            ph = self.phases[self.phase_index]
            tgt = ph.target(env)
            reached = (
                np.linalg.norm(tgt.pos - pos) < ph.pos_tol and abs(wrap(tgt.yaw - yaw)) < ph.yaw_tol
            )
            if (reached and self.phase_steps >= ph.min_steps) or self.phase_steps >= ph.max_steps:
                self.phase_index += 1
                self.phase_steps = 0
                continue
            self.phase_steps += 1
            self.grip = tgt.grip
            return self._action(env, pos, R, tgt)
        return self._action(env, pos, R, Target(pos, yaw, self.grip))

    # -- for subclasses ----------------------------------------------------------------------
    def _setup(self, env) -> None:
        """Read per-episode constants (ids, goal poses) from the freshly reset env."""

    def _phases(self, env) -> list[Phase]:
        raise NotImplementedError

    def _eef_yaw(self, env) -> float:
        return yaw_of(eef_pose(env)[1])

    @staticmethod
    def _hold(env, grip: float) -> Target:
        """Target that keeps the gripper where it is (e.g. while the fingers open or close)."""
        pos, R = eef_pose(env)
        return Target(pos, yaw_of(R), grip)

    @staticmethod
    def _carry(env, obj_pos, obj_yaw, goal_pos, goal_yaw, period: float | None, grip: float) -> Target:
        """Target that moves a held object (pose obj_pos (3,), obj_yaw) to (goal_pos, goal_yaw):
        the gripper is offset by the object's own error, so slip in the grasp is corrected.
        ``period``: the object's yaw symmetry (None: keep the gripper yaw)."""
        pos, R = eef_pose(env)
        yaw = yaw_of(R)
        if period is not None:
            yaw += nearest_equivalent(goal_yaw - obj_yaw, 0.0, period)
        return Target(pos + (np.asarray(goal_pos) - obj_pos), yaw, grip)

    # -- control law -------------------------------------------------------------------------
    def _action(self, env, pos: np.ndarray, R: np.ndarray, tgt: Target) -> np.ndarray:
        """Proportional OSC delta toward ``tgt``, norm-limited by the episode speed, in [-1, 1]."""
        R_base = env.sim.data.body_xmat[self._base_id].reshape(3, 3)  # OSC input frame = robot base
        dpos = R_base.T @ (tgt.pos - pos) / _POS_SCALE * self.gain
        n = np.linalg.norm(dpos)
        if n > self.style.speed:
            dpos *= self.style.speed / n
        dpos = dpos + self.rng.normal(0.0, self.style.noise, 3)
        R_des = Rotation.from_euler("z", tgt.yaw).as_matrix() @ _DOWN
        drot = R_base.T @ Rotation.from_matrix(R_des @ R.T).as_rotvec() / _ROT_SCALE * self.gain
        return np.clip(np.concatenate([dpos, drot, [tgt.grip]]), -1.0, 1.0)
