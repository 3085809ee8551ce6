"""NutAssemblySquare expert: grasp the square nut by its handle, carry it over the square peg,
turn it to the peg's yaw (90 deg symmetry), lower it down the peg, release, retreat."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .base import CLOSED, OPEN, Phase, Target, WaypointExpert, body_pose, nearest_equivalent, wrap, yaw_of
from .registry import register_expert

_PEG_TOP = 0.10  # peg half height above its body origin
_NUT_HALF = 0.01  # nut half thickness
_HANDLE = np.array([0.054, 0.0, 0.0])  # handle site in the nut frame
# Grasp this far out along the handle (it spans 0.029..0.079 m from the centre, the nut's wall
# ends at 0.044 m): closer in, a finger lands on the wall.
_GRASP_OUT = np.array([0.008, 0.0, 0.0])
# Window of wrist yaw (rad, relative to the start) the Panda's 7th joint allows with margin:
# measured: the OSC holds a downward grip from -2.0 to +3.5 rad (joint 7 hits its limits beyond).
_YAW_WINDOW = (-1.8, 3.3)
_RAD_COST = 0.015  # metres of reach one radian of wrist rotation is worth when planning


@register_expert("NutAssemblySquare")
class SquareExpert(WaypointExpert):
    env_name = "NutAssemblySquare"
    grasp_offset_max = np.array([0.005, 0.002, 0.002])  # along the handle, across it, height

    def _setup(self, env) -> None:
        nut = env.nuts[env.nut_id]
        self.nut_id = env.obj_body_id[nut.name]
        self.handle_id = env.sim.model.site_name2id(nut.important_sites["handle"])
        self.peg_id = env.peg1_body_id
        self.grasp_yaw, self.goal_yaw = self._plan_yaws(env)
        peg_top = env.sim.data.body_xpos[self.peg_id][2] + _PEG_TOP
        self.carry_z = peg_top + _NUT_HALF + 0.04 + self.style.lift
        self.enter_z = peg_top + _NUT_HALF + 0.01
        self.seat_z = env.table_offset[2] + _NUT_HALF + 0.005

    def _plan_yaws(self, env) -> tuple[float, float]:
        """(gripper yaw at the grasp, nut yaw on the peg). The handle runs along the nut's x axis,
        so the fingers close along the nut's y axis (two choices 180 deg apart); on the peg the
        nut may sit at any of 4 yaws. Pick the pair that keeps the gripper closest to the robot
        base (a handle pointing away from the robot is out of reach over the peg) with little
        wrist rotation, within joint 7's range."""
        _, R = body_pose(env, self.nut_id)
        peg_pos, peg_R = body_pose(env, self.peg_id)
        base_xy = env.sim.data.body_xpos[self._base_id][:2]
        nut_yaw, start = yaw_of(R), self._eef_yaw(env)
        g0 = nearest_equivalent(nut_yaw + np.pi / 2, start, np.pi)
        # Fallback (never needed on the default placements): least rotation, ignore reach.
        best = (np.inf, g0, wrap(yaw_of(peg_R) + nearest_equivalent(nut_yaw - yaw_of(peg_R), 0.0, np.pi / 2)))
        for g in (g0, g0 + np.pi if g0 < start else g0 - np.pi):
            for k in range(4):
                goal = wrap(yaw_of(peg_R) + k * np.pi / 2)
                final = g + wrap(goal - nut_yaw)
                if not all(_YAW_WINDOW[0] < y - start < _YAW_WINDOW[1] for y in (g, final)):
                    continue
                eef_xy = peg_pos[:2] + (Rotation.from_euler("z", goal).as_matrix() @ _HANDLE)[:2]
                cost = np.linalg.norm(eef_xy - base_xy) + _RAD_COST * (abs(g - start) + abs(final - g))
                if cost < best[0]:
                    best = (cost, g, goal)
        return best[1], best[2]

    def _handle(self, env) -> np.ndarray:
        _, R = body_pose(env, self.nut_id)
        return env.sim.data.site_xpos[self.handle_id] + R @ (_GRASP_OUT + self.style.grasp_offset)

    def _over_peg(self, env, z: float, grip: float) -> Target:
        nut_pos, nut_R = body_pose(env, self.nut_id)
        peg_pos, peg_R = body_pose(env, self.peg_id)
        return self._carry(env, nut_pos, yaw_of(nut_R), np.r_[peg_pos[:2], z], self.goal_yaw, 2 * np.pi, grip)

    def _phases(self, env) -> list[Phase]:
        s, yaw = self.style, self.grasp_yaw
        return [
            Phase("approach", lambda e: Target(self._handle(e) + [0, 0, s.hover], yaw, OPEN), pos_tol=0.02),
            Phase("descend", lambda e: Target(self._handle(e), yaw, OPEN), pos_tol=0.005),
            Phase("grasp", lambda e: Target(self._handle(e), yaw, CLOSED), pos_tol=1.0, min_steps=12),
            Phase("lift", lambda e: Target(np.r_[self._handle(e)[:2], self.carry_z], yaw, CLOSED), pos_tol=0.02),
            Phase("move", lambda e: self._over_peg(e, self.carry_z, CLOSED), pos_tol=0.01, yaw_tol=0.05),
            Phase("align", lambda e: self._over_peg(e, self.enter_z, CLOSED), pos_tol=0.004, yaw_tol=0.04),
            Phase("insert", lambda e: self._over_peg(e, self.seat_z, CLOSED), pos_tol=0.006, yaw_tol=0.1,
                  max_steps=60),
            Phase("release", lambda e: self._hold(e, OPEN), pos_tol=1.0, yaw_tol=np.pi, min_steps=8),
            Phase("retreat", lambda e: Target(e.sim.data.site_xpos[self.handle_id] + [0, 0, 0.1], self._eef_yaw(e),
                                              OPEN), pos_tol=0.02, yaw_tol=np.pi),
        ]
