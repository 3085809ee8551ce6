"""Lift expert: grasp the cube across two faces and raise it."""

from __future__ import annotations

import numpy as np

from .base import CLOSED, OPEN, Phase, Target, WaypointExpert, body_pose, nearest_equivalent, yaw_of
from .registry import register_expert


@register_expert("Lift")
class LiftExpert(WaypointExpert):
    env_name = "Lift"

    def _setup(self, env) -> None:
        pos, R = body_pose(env, env.cube_body_id)
        # Close across a pair of faces (period 90 deg), with the least wrist rotation.
        self.grasp_yaw = nearest_equivalent(yaw_of(R), self._eef_yaw(env), np.pi / 2)
        self.lift_z = env.model.mujoco_arena.table_offset[2] + 0.12 + self.style.lift

    def _cube(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[env.cube_body_id] + self.style.grasp_offset

    def _phases(self, env) -> list[Phase]:
        s, yaw = self.style, self.grasp_yaw
        return [
            Phase("approach", lambda e: Target(self._cube(e) + [0, 0, s.hover], yaw, OPEN), pos_tol=0.02),
            Phase("descend", lambda e: Target(self._cube(e), yaw, OPEN), pos_tol=0.006),
            Phase("grasp", lambda e: Target(self._cube(e), yaw, CLOSED), pos_tol=1.0, min_steps=12),
            Phase("lift", lambda e: Target(np.r_[self._cube(e)[:2], self.lift_z], yaw, CLOSED), pos_tol=0.02),
        ]
