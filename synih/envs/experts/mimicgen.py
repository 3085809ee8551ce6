"""Scripted experts for our MimicGen-style tasks (Coffee, MugCleanup), in the registry style of
``synih.envs.experts``: ``make_expert("Coffee", rng)`` / ``make_expert("MugCleanup", rng)`` once
this module is imported.

Both are ``WaypointExpert``s over the OSC pose controller with the gripper pointing down; every
target is recomputed each step from the true simulator poses (pod, holder frame, lid, drawer
slide, mug), written in the prop's local frame and mapped to the world with its pose.

- Coffee: grasp the pod, carry it over the holder (correcting for the pod's own offset in the
  grasp), lower it into the ring and let go, then, with closed fingers, come down behind the
  open lid and sweep it past vertical toward the holder; gravity closes it.
- MugCleanup: drop the closed fingers into the drawer pull's gap and pull the drawer out, grasp
  the mug across its body (fingers perpendicular to the handle), set it on the tray bottom,
  then hook the pull again and push the drawer shut.
"""

from __future__ import annotations

import numpy as np

from synih.envs.experts.base import (
    CLOSED,
    OPEN,
    Phase,
    Target,
    WaypointExpert,
    eef_pose,
    wrap,
    yaw_of,
)
from synih.envs.experts.registry import register_expert

_Q7_SOFT_LIMIT = 2.2  # rad; the Panda's last joint stops at +-2.9


def _wrist_safe_yaw(env, yaw: float, period: float) -> float:
    """The gripper yaw equivalent to ``yaw`` (mod ``period``) to turn to, keeping the Panda's
    last joint off its limit: with the gripper pointing down, turning the yaw by d moves that
    joint by about -d. The shortest turn is taken unless it would push the joint past
    +-_Q7_SOFT_LIMIT; then the turn that keeps the joint nearer its centre is taken."""
    current = yaw_of(eef_pose(env)[1])
    q7 = float(env.robots[0]._joint_positions[-1])
    n = max(1, int(round(2 * np.pi / period)))
    turns = sorted((wrap(yaw + k * period - current) for k in range(n)), key=abs)
    safe = [d for d in turns if abs(q7 - d) <= _Q7_SOFT_LIMIT]
    best = safe[0] if safe else min(turns, key=lambda d: abs(q7 - d))
    return current + best


class _Latch:
    """Per-episode memory of choices made when a phase starts, so they do not flip mid-phase.

    ``up``: the gripper's xy and yaw when a vertical move starts (a lift whose xy target follows
    the held object, or the gripper itself, has no xy feedback: the OSC drifts sideways while it
    lifts). ``yaw``: which of a symmetric target's equivalent yaws to turn to (decided once, from
    the wrist's state when first asked)."""

    def __init__(self):
        self.saved: dict[str, tuple[np.ndarray, float]] = {}
        self.yaws: dict[str, float] = {}

    def yaw(self, env, key: str, yaw: float, period: float) -> float:
        if key not in self.yaws:
            self.yaws[key] = _wrist_safe_yaw(env, yaw, period)
        return self.yaws[key]

    def up(self, env, key: str, z: float, grip: float) -> Target:
        """Target at world height z above the xy (and with the yaw) the gripper had when this
        ``key`` was first asked for in the episode."""
        if key not in self.saved:
            pos, R = eef_pose(env)
            self.saved[key] = (pos[:2].copy(), yaw_of(R))
        xy, yaw = self.saved[key]
        return Target(np.r_[xy, z], yaw, grip)


def _frame(env, body_id: int) -> tuple[np.ndarray, np.ndarray, float]:
    """World origin (3,), rotation (3, 3) and yaw (rad) of a prop's body frame."""
    p = env.sim.data.body_xpos[body_id].copy()
    R = env.sim.data.body_xmat[body_id].reshape(3, 3).copy()
    return p, R, yaw_of(R)


@register_expert("Coffee")
class CoffeeExpert(WaypointExpert):
    env_name = "Coffee"
    hover_range = (0.09, 0.13)  # high enough that the approach never clips the 4 cm pod
    grasp_offset_max = np.array([0.002, 0.002, 0.003])

    def _setup(self, env) -> None:
        g = env.geometry
        self.g = g
        self.latch = _Latch()
        _, _, m_yaw = _frame(env, env.holder_body_id)
        # The pod is round: grasp with the fingers closing along the machine's x axis.
        self.yaw = _wrist_safe_yaw(env, m_yaw, np.pi)
        self.carry_z = g.holder_top_z + 2 * g.pod_half_height + 0.03 + self.style.lift  # pod bottom height
        # Pod bottom above the floor at release: the finger bodies reach ~1 cm below the grip site
        # and outside the ring's radius, so the pod is let go before they touch the ring top.
        self.release_z = float(self.rng.uniform(0.011, 0.016))
        self.push_z = float(self.rng.uniform(0.125, 0.14))  # fingertip height behind the lid (local)
        self.push_end_y = g.hinge_y - float(self.rng.uniform(0.015, 0.03))

    # -- geometry -------------------------------------------------------------------------
    def _m(self, env, local) -> np.ndarray:
        """World position of a point given in the machine frame."""
        p, R, _ = _frame(env, env.holder_body_id)
        return p + R @ np.asarray(local, dtype=float)

    def _pod(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[env.pod_body_id] + self.style.grasp_offset

    def _carry_pod(self, env, bottom_z: float, grip: float) -> Target:
        """Gripper target putting the pod's bottom centre on the holder axis at height bottom_z."""
        bottom, _ = env.pod_axis_points()
        goal = self._m(env, (0.0, 0.0, bottom_z))
        return self._carry(env, bottom, 0.0, goal, 0.0, None, grip)

    def _phases(self, env) -> list[Phase]:
        s, g, yaw = self.style, self.g, self.yaw
        grasp_dz = 0.012  # grasp high on the pod so it can go deep into the ring before release
        # Behind the open lid's free edge (which leans back over the column at lid_open).
        push_y0 = g.hinge_y - np.cos(g.lid_open) * 2 * g.lid_half[1] + 0.035
        return [
            Phase("approach", lambda e: Target(self._pod(e) + [0, 0, s.hover], yaw, OPEN), pos_tol=0.02),
            Phase("descend", lambda e: Target(self._pod(e) + [0, 0, grasp_dz], yaw, OPEN), pos_tol=0.005),
            Phase("grasp", lambda e: Target(self._pod(e) + [0, 0, grasp_dz], yaw, CLOSED), pos_tol=1.0,
                  min_steps=10),
            Phase("lift", lambda e: self.latch.up(e, "lift", self._m(e, (0, 0, self.carry_z + 0.04))[2], CLOSED),
                  pos_tol=0.02),
            Phase("move", lambda e: self._carry_pod(e, g.floor_z + self.carry_z, CLOSED), pos_tol=0.004,
                  yaw_tol=np.pi, max_steps=100),
            Phase("insert", lambda e: self._carry_pod(e, g.floor_z + self.release_z, CLOSED), pos_tol=0.003,
                  yaw_tol=np.pi, max_steps=30),
            Phase("release", lambda e: self._hold(e, OPEN), pos_tol=1.0, yaw_tol=np.pi, min_steps=15),
            Phase("rise", lambda e: self.latch.up(e, "rise", self._m(e, (0, 0, 0.25))[2], OPEN), pos_tol=0.03,
                  yaw_tol=np.pi),
            Phase("behind_lid", lambda e: Target(self._m(e, (0, push_y0, 0.25)), yaw, CLOSED), pos_tol=0.015),
            Phase("lower_behind", lambda e: Target(self._m(e, (0, push_y0, self.push_z)), yaw, CLOSED),
                  pos_tol=0.008),
            Phase("push", lambda e: Target(self._m(e, (0, self.push_end_y, self.push_z)), yaw, CLOSED),
                  pos_tol=0.008, max_steps=100),
            Phase("retreat", lambda e: Target(self._m(e, (0, g.hinge_y + 0.06, 0.25)), yaw, CLOSED),
                  pos_tol=0.02, yaw_tol=np.pi),
        ]


@register_expert("MugCleanup")
class MugCleanupExpert(WaypointExpert):
    env_name = "MugCleanup"
    hover_range = (0.05, 0.09)
    grasp_offset_max = np.array([0.002, 0.002, 0.004])

    def _setup(self, env) -> None:
        g = self.g = env.geometry
        self.latch = _Latch()
        _, _, c_yaw = _frame(env, env.housing_body_id)
        # Closed fingers side by side along the cabinet's y axis fit the pull's gap.
        self.pull_yaw = c_yaw + np.pi / 2  # mod pi
        self.gap_x = g.panel_front_x - g.pull_gap / 2  # pull gap centre, drawer frame
        self.hook_z = g.pull_z - float(self.rng.uniform(0.0, 0.008))
        # Cabinet frame; the fingers sit ~1 cm in front of the gap centre, so this is past the limit.
        self.open_x = self.gap_x - g.travel - float(self.rng.uniform(0.0, 0.005))
        self.close_x = self.gap_x + 0.022
        self.high_z = 2 * g.housing_half[2] + 0.09 + self.style.lift
        self.carry_z = g.panel_top_z + 0.03 + self.style.lift  # mug bottom, clear of the front panel
        self.place_z = g.drawer_bottom_z + float(self.rng.uniform(0.003, 0.01))
        # Toward the tray's front: the handle (4.3 cm from the axis, pointing along the slide) then
        # stays clear of the cabinet roof's edge while the mug goes down.
        self.place_offset = np.array([self.rng.uniform(-0.02, -0.01), self.rng.uniform(-0.015, 0.015)])

    # -- geometry -------------------------------------------------------------------------
    def _c(self, env, local) -> np.ndarray:
        """World position of a point in the (fixed) cabinet frame."""
        p, R, _ = _frame(env, env.housing_body_id)
        return p + R @ np.asarray(local, dtype=float)

    def _d(self, env, local) -> np.ndarray:
        """World position of a point in the (sliding) drawer frame."""
        p, R, _ = _frame(env, env.drawer_body_id)
        return p + R @ np.asarray(local, dtype=float)

    def _mug(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[env.mug_body_id] + self.style.grasp_offset

    def _mug_bottom(self, env) -> np.ndarray:
        R = env.sim.data.body_xmat[env.mug_body_id].reshape(3, 3)
        return env.sim.data.body_xpos[env.mug_body_id] - self.g.mug_half_height * R[:, 2]

    def _mug_yaw(self, env) -> float:
        """Grasp yaw, fixed when the approach starts: fingers close perpendicular to the handle
        (the mug's local x)."""
        R = env.sim.data.body_xmat[env.mug_body_id].reshape(3, 3)
        return self.latch.yaw(env, "mug", yaw_of(R) + np.pi / 2, np.pi)

    def _carry_mug(self, env, bottom_z: float) -> Target:
        """Gripper target putting the mug's bottom centre over the tray centre at height bottom_z,
        with the hand turned so its long side (the finger axis) runs across the slide: along the
        slide it would reach over the tray's end into the cabinet."""
        g = self.g
        goal = self._d(env, (g.drawer_center_x + self.place_offset[0], self.place_offset[1], bottom_z))
        yaw = self.latch.yaw(env, "carry", self.pull_yaw, np.pi)
        return Target(eef_pose(env)[0] + goal - self._mug_bottom(env), yaw, CLOSED)

    def _high(self, env, key: str, grip: float) -> Target:
        return self.latch.up(env, key, self._c(env, (0, 0, self.high_z))[2], grip)

    def _phases(self, env) -> list[Phase]:
        s = self.style

        def at_pull(e, key, x, z, frame):
            """Target at (x, 0, z) of the drawer ("d") or cabinet ("c") frame, fingers across the
            slide; ``key`` names the visit (first pull / final push) whose yaw is latched."""
            point = (self._d if frame == "d" else self._c)(e, (x, 0, z))
            return Target(point, self.latch.yaw(e, key, self.pull_yaw, np.pi), CLOSED)

        def mug_target(e, dz, grip):
            return Target(self._mug(e) + [0, 0, dz], self._mug_yaw(e), grip)

        grasp_dz = 0.02  # the palm (1.9 cm above the grip site) stays clear of the mug's top
        return [
            Phase("over_pull", lambda e: at_pull(e, "open", self.gap_x, self.high_z, "d"), pos_tol=0.02),
            Phase("hook", lambda e: at_pull(e, "open", self.gap_x, self.hook_z, "d"), pos_tol=0.006),
            Phase("pull", lambda e: at_pull(e, "open", self.open_x, self.hook_z, "c"), pos_tol=0.025,
                  max_steps=100),
            Phase("unhook", lambda e: self._high(e, "unhook", CLOSED), pos_tol=0.02, yaw_tol=np.pi),
            # Over the mug high enough to clear the open drawer's panel, then down to it.
            Phase("approach_mug", lambda e: mug_target(e, self._c(e, (0, 0, self.high_z))[2] - self._mug(e)[2], OPEN),
                  pos_tol=0.02),
            Phase("hover_mug", lambda e: mug_target(e, s.hover, OPEN), pos_tol=0.015),
            Phase("descend_mug", lambda e: mug_target(e, grasp_dz, OPEN), pos_tol=0.005),
            Phase("grasp", lambda e: mug_target(e, grasp_dz, CLOSED), pos_tol=1.0, min_steps=10),
            Phase("lift", lambda e: self.latch.up(e, "lift", self._c(e, (0, 0, self.carry_z + 0.06))[2], CLOSED),
                  pos_tol=0.02),
            Phase("move", lambda e: self._carry_mug(e, self.carry_z), pos_tol=0.008, yaw_tol=0.1, max_steps=100),
            Phase("lower", lambda e: self._carry_mug(e, self.place_z), pos_tol=0.005, yaw_tol=0.1, max_steps=30),
            Phase("release", lambda e: self._hold(e, OPEN), pos_tol=1.0, yaw_tol=np.pi, min_steps=15),
            Phase("rise", lambda e: self._high(e, "rise", OPEN), pos_tol=0.02, yaw_tol=np.pi),
            Phase("over_pull_again", lambda e: at_pull(e, "close", self.gap_x, self.high_z, "d"), pos_tol=0.015),
            Phase("hook_again", lambda e: at_pull(e, "close", self.gap_x, self.hook_z, "d"), pos_tol=0.006),
            Phase("push", lambda e: at_pull(e, "close", self.close_x, self.hook_z, "c"), pos_tol=0.01,
                  max_steps=100),
            Phase("retreat", lambda e: self._high(e, "retreat", CLOSED), pos_tol=0.02, yaw_tol=np.pi),
        ]
