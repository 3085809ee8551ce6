"""Stack expert: grasp cube A, carry it over cube B with faces aligned, set it down, release."""

from __future__ import annotations

import numpy as np

from .base import CLOSED, OPEN, Phase, Target, WaypointExpert, body_pose, nearest_equivalent, yaw_of
from .registry import register_expert

_A_HALF, _B_HALF = 0.02, 0.025  # cube half sizes in robosuite's Stack
_NEAR = 0.10  # cube B this close (m, centres): close the fingers across the A-B line, not along it


@register_expert("Stack")
class StackExpert(WaypointExpert):
    env_name = "Stack"

    def _setup(self, env) -> None:
        a_pos, R = body_pose(env, env.cubeA_body_id)
        b_pos = env.sim.data.body_xpos[env.cubeB_body_id]
        self.grasp_yaw = nearest_equivalent(yaw_of(R), self._eef_yaw(env), np.pi / 2)
        ab = b_pos[:2] - a_pos[:2]
        if np.linalg.norm(ab) < _NEAR:
            # Of the two face pairs, take the one whose closing axis is most perpendicular to A->B
            # (a finger along the line would land on cube B).
            other = nearest_equivalent(self.grasp_yaw + np.pi / 2, self._eef_yaw(env), np.pi)
            along = lambda y: abs(np.cos(y - np.arctan2(ab[1], ab[0])))  # noqa: E731
            if along(other) < along(self.grasp_yaw):
                self.grasp_yaw = other
        self.carry_z = env.table_offset[2] + 2 * _B_HALF + _A_HALF + 0.05 + self.style.lift
        self.drop_gap = float(self.rng.uniform(0.003, 0.008))

    def _a(self, env) -> np.ndarray:
        return env.sim.data.body_xpos[env.cubeA_body_id] + self.style.grasp_offset

    def _over_b(self, env, grip: float, z: float | None = None) -> Target:
        a_pos, a_R = body_pose(env, env.cubeA_body_id)
        b_pos, b_R = body_pose(env, env.cubeB_body_id)
        goal = np.r_[b_pos[:2], self.carry_z if z is None else z]
        return self._carry(env, a_pos, yaw_of(a_R), goal, yaw_of(b_R), np.pi / 2, grip)

    def _phases(self, env) -> list[Phase]:
        s, yaw = self.style, self.grasp_yaw
        b_top = env.sim.data.body_xpos[env.cubeB_body_id][2] + _B_HALF
        place_z = b_top + _A_HALF + self.drop_gap
        return [
            Phase("approach", lambda e: Target(self._a(e) + [0, 0, s.hover], yaw, OPEN), pos_tol=0.02),
            Phase("descend", lambda e: Target(self._a(e), yaw, OPEN), pos_tol=0.006),
            Phase("grasp", lambda e: Target(self._a(e), yaw, CLOSED), pos_tol=1.0, min_steps=12),
            Phase("lift", lambda e: Target(np.r_[self._a(e)[:2], self.carry_z], yaw, CLOSED), pos_tol=0.02),
            Phase("move", lambda e: self._over_b(e, CLOSED), pos_tol=0.01, yaw_tol=0.05),
            Phase("lower", lambda e: self._over_b(e, CLOSED, place_z), pos_tol=0.004, yaw_tol=0.05),
            Phase("release", lambda e: self._hold(e, OPEN), pos_tol=1.0, yaw_tol=np.pi, min_steps=8),
            Phase("retreat", lambda e: Target(np.r_[e.sim.data.body_xpos[e.cubeA_body_id][:2], self.carry_z],
                                              self._eef_yaw(e), OPEN), pos_tol=0.02, yaw_tol=np.pi),
        ]
