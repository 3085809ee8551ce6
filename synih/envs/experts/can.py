"""PickPlaceCan expert: grasp the can around its body, carry it over the bin walls, drop it in
its target quadrant of the second bin, retreat."""

from __future__ import annotations

import numpy as np

from .base import CLOSED, OPEN, Phase, Target, WaypointExpert
from .registry import register_expert

_WALL_TOP = 0.10  # bin walls rise 0.10 m above the bin origin
_CAN_BELOW = 0.06  # can centre to bottom
# Grasp above the can's centre: lower, the palm lands on the can's top (0.04 m above the centre).
_GRASP_UP = (0.008, 0.018)


@register_expert("PickPlaceCan")
class CanExpert(WaypointExpert):
    env_name = "PickPlaceCan"
    grasp_offset_max = np.array([0.004, 0.004, 0.002])

    def _setup(self, env) -> None:
        self.body_id = env.obj_body_id[env.objects[env.object_id].name]
        # The can's quadrant of bin 2 is [x0, x0 + w/2] x [y0, y0 + h/2] with dividers on its near
        # sides; its far corner is out of the Panda's reach, so aim near the dividers (with room
        # for the can's 3.3 cm radius) and drop the can from just inside the walls.
        x0, y0 = env.bin2_pos[0], env.bin2_pos[1]
        if env.object_id in (0, 2):
            x0 -= env.bin_size[0] / 2
        if env.object_id < 2:
            y0 -= env.bin_size[1] / 2
        self.goal = np.array([x0 + self.rng.uniform(0.06, 0.08), y0 + self.rng.uniform(0.06, 0.09)])
        self.carry_z = env.bin2_pos[2] + _WALL_TOP + _CAN_BELOW + 0.03 + self.style.lift
        self.drop_z = env.bin2_pos[2] + _WALL_TOP + _CAN_BELOW - float(self.rng.uniform(0.0, 0.02))
        self.yaw = self._eef_yaw(env)
        self.grasp_up = np.array([0.0, 0.0, self.rng.uniform(*_GRASP_UP)])

    def _can(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[self.body_id] + self.grasp_up + self.style.grasp_offset

    def _carry_to(self, env, z: float, grip: float) -> Target:
        can = env.sim.data.body_xpos[self.body_id]
        return self._carry(env, can, 0.0, np.r_[self.goal[:2], z], 0.0, None, grip)

    def _phases(self, env) -> list[Phase]:
        s, yaw = self.style, self.yaw
        return [
            Phase("approach", lambda e: Target(self._can(e) + [0, 0, s.hover], yaw, OPEN), pos_tol=0.02),
            Phase("descend", lambda e: Target(self._can(e), yaw, OPEN), pos_tol=0.008),
            Phase("grasp", lambda e: Target(self._can(e), yaw, CLOSED), pos_tol=1.0, min_steps=12),
            Phase("lift", lambda e: Target(np.r_[self._can(e)[:2], self.carry_z], yaw, CLOSED), pos_tol=0.03),
            Phase("move", lambda e: self._carry_to(e, self.carry_z, CLOSED), pos_tol=0.02, yaw_tol=np.pi),
            Phase("lower", lambda e: self._carry_to(e, self.drop_z, CLOSED), pos_tol=0.015, yaw_tol=np.pi),
            Phase("release", lambda e: self._hold(e, OPEN), pos_tol=1.0, yaw_tol=np.pi, min_steps=8),
            Phase("retreat", lambda e: Target(np.r_[self.goal[:2], self.carry_z], yaw, OPEN), pos_tol=0.03,
                  yaw_tol=np.pi),
        ]
