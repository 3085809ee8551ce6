"""Coffee (MimicGen-style, our own assets): pick the pod, drop it into the holder, close the lid.

Scene: robosuite's 0.8 x 0.8 table, a fixed coffee machine (``CoffeeMachineObject``: base, a
ring-shaped pod holder, a column and a red lid hinged about the machine's x axis, starting open
at 2*pi/3) and an amber pod (free cylinder). Reset randomizes, like MimicGen's D0, the machine
position (+-2.5 cm) and yaw (+-0.15 rad) and the pod position (+-4 cm) and yaw.

Success (``_check_success``) = ``lid_closed()`` (hinge angle < 15 deg) and ``pod_seated()``:
the pod's axis centre within (holder radius - pod radius) of the holder axis, its bottom within
[-5 mm, +1 cm] of the holder floor and its top within 1 cm of floor + pod height.
"""

from __future__ import annotations

import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.objects import CylinderObject
from robosuite.models.tasks import ManipulationTask

from synih.envs.tasks._common import TableTask, sample_planar_pose
from synih.envs.tasks.objects import AMBER, CoffeeGeometry, CoffeeMachineObject

LID_CLOSED_MAX = np.deg2rad(15.0)
POD_BOTTOM_TOL = (-0.005, 0.01)  # allowed (below, above) offset of the pod bottom from the floor
POD_TOP_TOL = 0.01  # allowed |offset| of the pod top from floor + pod height


class Coffee(TableTask, ManipulationEnv):
    """Single-arm coffee task. Extra kwargs go to robosuite's ManipulationEnv unchanged.

    Args:
        machine_x_range, machine_y_range, machine_yaw_range: (low, high) of the machine
            placement on the table (m, m, rad), relative to the table centre.
        pod_x_range, pod_y_range, pod_yaw_range: (low, high) of the pod placement.
    """

    def __init__(
        self,
        robots,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_object_obs=True,
        reward_scale=1.0,
        reward_shaping=False,
        machine_x_range=(0.025, 0.075),
        machine_y_range=(0.075, 0.125),
        machine_yaw_range=(-0.15, 0.15),
        pod_x_range=(-0.12, -0.04),
        pod_y_range=(-0.22, -0.14),
        pod_yaw_range=(0.0, 2 * np.pi),
        horizon=400,
        **kwargs,
    ):
        self._init_table(robots, table_full_size, table_friction, reward_scale, reward_shaping, use_object_obs)
        self.machine_ranges = self._placement_ranges("machine", machine_x_range, machine_y_range, machine_yaw_range)
        self.pod_ranges = self._placement_ranges("pod", pod_x_range, pod_y_range, pod_yaw_range)
        self.geometry = CoffeeGeometry()
        kwargs.setdefault("initialization_noise", "default")
        super().__init__(robots=robots, horizon=horizon, **kwargs)

    # -- model -------------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        arena = self._build_arena()
        g = self.geometry
        self.machine = CoffeeMachineObject(name="coffee_machine", geometry=g)
        self.pod = CylinderObject(
            name="pod", size=[g.pod_radius, g.pod_half_height], rgba=AMBER, density=500.0,
            friction=[1.5, 0.005, 0.0001], solref=[0.01, 1.0], solimp=[0.95, 0.99, 0.001],
        )
        self._default_placement(self.machine, self.machine_ranges)
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model for robot in self.robots],
            mujoco_objects=[self.machine, self.pod],
        )
        self._exclude_contacts(self.model, self.machine.holder_body, self.machine.lid_body)

    def _setup_references(self):
        super()._setup_references()
        m = self.sim.model
        self.machine_body_id = m.body_name2id(self.machine.root_body)
        self.holder_body_id = m.body_name2id(self.machine.holder_body)
        self.lid_body_id = m.body_name2id(self.machine.lid_body)
        self.pod_body_id = m.body_name2id(self.pod.root_body)
        self.lid_joint = self.machine.lid_joint
        self.lid_qpos_addr = m.get_joint_qpos_addr(self.lid_joint)

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            xy, yaw = sample_planar_pose(self.rng, *self.machine_ranges)
            self._place_fixed_body(self.machine_body_id, xy, yaw)
            xy, yaw = sample_planar_pose(self.rng, *self.pod_ranges)
            self._place_free_body(self.pod.joints[0], xy, self.geometry.pod_half_height + 0.001, yaw)
        self.sim.data.qpos[self.lid_qpos_addr] = self.geometry.lid_open
        self.sim.data.qvel[self.sim.model.get_joint_qvel_addr(self.lid_joint)] = 0.0

    def _setup_observables(self):
        observables = super()._setup_observables()
        if self.use_object_obs:
            observables.update(self._pose_observables({"pod": self.pod_body_id, "holder": self.holder_body_id}))
            observables["lid_angle"] = self._joint_observable("lid_angle", self.lid_joint)
        return observables

    # -- task state --------------------------------------------------------------------------
    @property
    def lid_angle(self) -> float:
        """Hinge angle of the lid (rad): 0 closed, 2*pi/3 fully open."""
        return float(self.sim.data.qpos[self.lid_qpos_addr])

    def holder_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) of the holder floor centre and the machine rotation (3, 3)."""
        R = self.sim.data.body_xmat[self.holder_body_id].reshape(3, 3).copy()
        p = self.sim.data.body_xpos[self.holder_body_id] + R @ np.array([0.0, 0.0, self.geometry.floor_z])
        return p, R

    def pod_axis_points(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (3,), (3,) of the pod's bottom and top face centres."""
        p = self.sim.data.body_xpos[self.pod_body_id]
        axis = self.sim.data.body_xmat[self.pod_body_id].reshape(3, 3)[:, 2]
        h = self.geometry.pod_half_height
        return p - h * axis, p + h * axis

    def lid_closed(self) -> bool:
        return self.lid_angle < LID_CLOSED_MAX

    def pod_seated(self) -> bool:
        """Pod centre inside the holder radially, its bottom on the floor and its top in range."""
        g = self.geometry
        floor, R = self.holder_frame()
        bottom, top = (R.T @ (q - floor) for q in self.pod_axis_points())
        center = (bottom + top) / 2
        radial_ok = np.linalg.norm(center[:2]) <= g.holder_inner_radius - g.pod_radius
        bottom_ok = POD_BOTTOM_TOL[0] <= bottom[2] <= POD_BOTTOM_TOL[1]
        top_ok = abs(top[2] - 2 * g.pod_half_height) <= POD_TOP_TOL
        return bool(radial_ok and bottom_ok and top_ok)

    def _check_success(self) -> bool:
        return self.lid_closed() and self.pod_seated()
