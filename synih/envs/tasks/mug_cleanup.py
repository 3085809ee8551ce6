"""MugCleanup (MimicGen-style, our own assets): open the drawer, put the mug in, close the drawer.

Scene: robosuite's 0.8 x 0.8 table, a fixed navy cabinet (``DrawerCabinetObject``) whose sand
coloured drawer slides out toward the table centre (world -y: its front faces the side, so the
agent view sees it; qpos 0 closed, -travel fully open) and starts closed, and a green mug (free
cylinder + handle) nearer the robot. Reset randomizes, like MimicGen's D0, the cabinet position
(+-2 cm) and yaw (pi/2 +- 0.1 rad) and the mug position (+-3/5 cm) and yaw (full circle).

Success (``_check_success``) = ``drawer_closed()`` (slide qpos > -1 cm), ``mug_upright()``
(mug axis within 15 deg of world z) and ``mug_on_drawer_bottom()`` (a contact between a mug
geom and the tray bottom geom).
"""

from __future__ import annotations

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.tasks import ManipulationTask

from synih.envs.tasks._common import TableTask, sample_planar_pose
from synih.envs.tasks.objects import DrawerCabinetObject, DrawerGeometry, MugObject

DRAWER_CLOSED_MIN = -0.01  # slide qpos above this counts as closed (m)
MUG_UPRIGHT_MIN_COS = float(np.cos(np.deg2rad(15.0)))


class MugCleanup(TableTask, ManipulationEnv):
    """Single-arm mug cleanup task. Extra kwargs go to robosuite's ManipulationEnv unchanged.

    Args:
        cabinet_x_range, cabinet_y_range, cabinet_yaw_range: (low, high) of the cabinet
            placement (m, m, rad) relative to the table centre.
        mug_x_range, mug_y_range, mug_yaw_range: (low, high) of the mug placement.
    """

    def __init__(
        self,
        robots,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_object_obs=True,
        reward_scale=1.0,
        reward_shaping=False,
        cabinet_x_range=(0.09, 0.13),
        cabinet_y_range=(0.16, 0.20),
        cabinet_yaw_range=(np.pi / 2 - 0.1, np.pi / 2 + 0.1),
        mug_x_range=(-0.13, -0.07),
        mug_y_range=(-0.21, -0.11),
        mug_yaw_range=(0.0, 2 * np.pi),
        horizon=500,
        **kwargs,
    ):
        self._init_table(robots, table_full_size, table_friction, reward_scale, reward_shaping, use_object_obs)
        self.cabinet_ranges = self._placement_ranges("cabinet", cabinet_x_range, cabinet_y_range, cabinet_yaw_range)
        self.mug_ranges = self._placement_ranges("mug", mug_x_range, mug_y_range, mug_yaw_range)
        self.geometry = DrawerGeometry()
        kwargs.setdefault("initialization_noise", "default")
        super().__init__(robots=robots, horizon=horizon, **kwargs)

    # -- model -------------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        arena = self._build_arena()
        self.cabinet = DrawerCabinetObject(name="cabinet", geometry=self.geometry)
        self.mug = MugObject(name="mug", geometry=self.geometry)
        self._default_placement(self.cabinet, self.cabinet_ranges)
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=[self.cabinet, self.mug],
        )
        self._exclude_contacts(self.model, self.cabinet.housing_body, self.cabinet.drawer_body)

    def _setup_references(self):
        super()._setup_references()
        m = self.sim.model
        self.cabinet_body_id = m.body_name2id(self.cabinet.root_body)
        self.housing_body_id = m.body_name2id(self.cabinet.housing_body)
        self.drawer_body_id = m.body_name2id(self.cabinet.drawer_body)
        self.mug_body_id = m.body_name2id(self.mug.root_body)
        self.slide_joint = self.cabinet.slide_joint
        self.slide_qpos_addr = m.get_joint_qpos_addr(self.slide_joint)
        self.slide_qvel_addr = m.get_joint_qvel_addr(self.slide_joint)

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            xy, yaw = sample_planar_pose(self.rng, *self.cabinet_ranges)
            self._place_fixed_body(self.cabinet_body_id, xy, yaw)
            xy, yaw = sample_planar_pose(self.rng, *self.mug_ranges)
            self._place_free_body(self.mug.joints[0], xy, self.geometry.mug_half_height + 0.001, yaw)
        self.sim.data.qpos[self.slide_qpos_addr] = 0.0
        self.sim.data.qvel[self.slide_qvel_addr] = 0.0

    def _setup_observables(self):
        observables = super()._setup_observables()
        if self.use_object_obs:
            observables.update(self._pose_observables({"mug": self.mug_body_id, "drawer": self.drawer_body_id}))
            observables["drawer_qpos"] = self._joint_observable("drawer_qpos", self.slide_joint)
        return observables

    # -- task state --------------------------------------------------------------------------
    @property
    def drawer_qpos(self) -> float:
        """Slide position of the drawer (m): 0 closed, -travel fully open."""
        return float(self.sim.data.qpos[self.slide_qpos_addr])

    def drawer_closed(self) -> bool:
        return self.drawer_qpos > DRAWER_CLOSED_MIN

    def mug_upright(self) -> bool:
        axis = self.sim.data.body_xmat[self.mug_body_id].reshape(3, 3)[:, 2]
        return bool(axis[2] >= MUG_UPRIGHT_MIN_COS)

    def mug_on_drawer_bottom(self) -> bool:
        return bool(self.check_contact(self.mug.contact_geoms, [self.cabinet.drawer_bottom_geom]))

    def _check_success(self) -> bool:
        return self.drawer_closed() and self.mug_upright() and self.mug_on_drawer_bottom()
