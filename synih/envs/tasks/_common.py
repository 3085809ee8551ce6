"""Shared pieces of our table-top tasks: arena, fixed-prop placement, pose sensors, validation.

A mixin rather than a base env class, because robosuite's metaclass registers every env class
it sees; ``TableTask`` has no metaclass and never appears in ``robosuite.ALL_ENVIRONMENTS``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
from robosuite.models.arenas import TableArena
from robosuite.utils.observables import Observable, sensor
from robosuite.utils.transform_utils import convert_quat


def yaw_quat_wxyz(yaw: float) -> np.ndarray:
    """(4,) MuJoCo (w, x, y, z) quaternion of a rotation by ``yaw`` rad about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def sample_planar_pose(rng: np.random.Generator, x_range, y_range, yaw_range) -> tuple[np.ndarray, float]:
    """Uniform (x, y) (2,) and yaw (rad) within the given (low, high) ranges."""
    xy = np.array([rng.uniform(*x_range), rng.uniform(*y_range)])
    return xy, float(rng.uniform(*yaw_range))


class TableTask:
    """Mixin for single-arm ManipulationEnv tasks on robosuite's 0.8 x 0.8 table.

    Subclasses set ``self.table_full_size`` etc. through ``_init_table`` before calling the
    ManipulationEnv constructor, and use ``_build_arena`` in ``_load_model``."""

    table_offset = np.array((0.0, 0.0, 0.8))

    def _init_table(self, robots, table_full_size, table_friction, reward_scale, reward_shaping, use_object_obs):
        robots_list = list(robots) if isinstance(robots, (list, tuple)) else [robots]
        if len(robots_list) != 1:
            raise ValueError(f"robots: {type(self).__name__} is a single-arm task, got {robots_list!r}")
        if reward_shaping:
            raise ValueError(f"reward_shaping: {type(self).__name__} has a sparse success reward only, got True")
        if len(table_full_size) != 3 or min(table_full_size) <= 0:
            raise ValueError(f"table_full_size: expected 3 positive sizes, got {table_full_size!r}")
        self.table_full_size = tuple(table_full_size)
        self.table_friction = tuple(table_friction)
        self.reward_scale = reward_scale
        self.reward_shaping = False
        self.use_object_obs = use_object_obs

    @staticmethod
    def _placement_ranges(prop: str, x_range, y_range, yaw_range) -> tuple[tuple, tuple, tuple]:
        """Validated (low, high) ranges of a prop's table placement (m, m, rad), as tuples."""
        ranges = (tuple(x_range), tuple(y_range), tuple(yaw_range))
        for axis, rng in zip(("x", "y", "yaw"), ranges):
            if len(rng) != 2 or rng[0] > rng[1]:
                raise ValueError(f"{prop}_{axis}_range: expected (low, high) with low <= high, got {rng!r}")
        return ranges

    def _default_placement(self, prop, ranges) -> None:
        """Puts a fixed prop at the centre of its x/y ranges on the table top until reset samples."""
        x, y = np.mean(ranges[0]), np.mean(ranges[1])
        prop.get_obj().set("pos", f"{x} {y} {self.table_offset[2]}")

    def _build_arena(self) -> TableArena:
        """Places the robot base at the table edge and returns the table arena at the origin."""
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=self.table_friction,
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])
        return arena

    @staticmethod
    def _exclude_contacts(task_model, body1: str, body2: str) -> None:
        """Adds ``<exclude body1 body2/>``: a jointed part and its fixed housing must not collide
        (MuJoCo's parent filter does not apply when the parent is welded to the world)."""
        task_model.contact.append(ET.Element("exclude", attrib={"body1": body1, "body2": body2}))

    def _place_fixed_body(self, body_id: int, xy: np.ndarray, yaw: float) -> None:
        """Moves a joint-less prop (its root body) to table position ``xy`` with ``yaw``.

        Written into the model (not the state), so ``sim.model.get_xml()`` carries it and a
        replay from that xml reproduces it."""
        self.sim.model.body_pos[body_id] = [xy[0], xy[1], self.table_offset[2]]
        self.sim.model.body_quat[body_id] = yaw_quat_wxyz(yaw)

    def _place_free_body(self, joint: str, xy: np.ndarray, z: float, yaw: float) -> None:
        """Sets a free joint's qpos: position (xy, table top + z), yaw about z, zero velocity."""
        pos = np.array([xy[0], xy[1], self.table_offset[2] + z])
        self.sim.data.set_joint_qpos(joint, np.concatenate([pos, yaw_quat_wxyz(yaw)]))
        self.sim.data.set_joint_qvel(joint, np.zeros(6))

    def _pose_observables(self, bodies: dict[str, int]) -> dict[str, Observable]:
        """``<name>_pos`` (3,) and ``<name>_quat`` (4,) xyzw world-pose observables of bodies."""
        out = {}
        for name, bid in bodies.items():

            @sensor(modality="object")
            def pos(obs_cache, bid=bid):
                return np.array(self.sim.data.body_xpos[bid])

            @sensor(modality="object")
            def quat(obs_cache, bid=bid):
                return convert_quat(np.array(self.sim.data.body_xquat[bid]), to="xyzw")

            for suffix, fn in (("pos", pos), ("quat", quat)):
                fn.__name__ = f"{name}_{suffix}"
                out[fn.__name__] = Observable(name=fn.__name__, sensor=fn, sampling_rate=self.control_freq)
        return out

    def _joint_observable(self, name: str, joint: str) -> Observable:
        """Scalar observable of a 1-dof joint's qpos (robosuite hands it out with shape ())."""

        @sensor(modality="object")
        def fn(obs_cache):
            return np.array([self.sim.data.get_joint_qpos(joint)])

        fn.__name__ = name
        return Observable(name=name, sensor=fn, sampling_rate=self.control_freq)

    def reward(self, action=None) -> float:
        """Sparse reward: ``reward_scale`` (or 1) on success, else 0."""
        return float(self._check_success()) * (self.reward_scale if self.reward_scale is not None else 1.0)
