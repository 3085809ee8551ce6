"""Articulated props of our MimicGen-style tasks, composed from robosuite primitives.

Every prop is described in its own local frame: origin on the table surface at the prop's
footprint centre, z up, +x pointing away from the robot. The dimensions live in frozen
dataclasses so the environments (success predicates), the experts (waypoints) and the tests
read the same numbers the model was built from.

- ``CoffeeMachineObject``: a fixed base + a pod holder (a ring of boxes) + a back column + a lid
  on a hinge about local x (qpos 0 = closed, up to 2*pi/3 = open, leaning back over the column).
- ``DrawerCabinetObject``: a fixed housing (boxes, open front) + a drawer tray on a slide joint
  along local x (qpos 0 = closed, negative = pulled out toward the robot) with a U-shaped pull.
- ``MugObject``: a free cylinder body with a C-shaped handle along its local +x.

The lid and the drawer are child bodies of the fixed part, so MuJoCo's parent/child contact
filter keeps them from colliding with their own housing; their joint limits bound the motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from robosuite.models.objects import CompositeBodyObject, CompositeObject
from robosuite.utils.mjcf_utils import array_to_string

# Distinct flat colours so each part is recognizable at 84 px.
DARK_GREY = (0.18, 0.18, 0.2, 1.0)
SILVER = (0.78, 0.78, 0.82, 1.0)
RED = (0.8, 0.1, 0.08, 1.0)
AMBER = (0.95, 0.62, 0.05, 1.0)
NAVY = (0.12, 0.25, 0.55, 1.0)
SAND = (0.93, 0.8, 0.55, 1.0)
BLACK = (0.05, 0.05, 0.05, 1.0)
GREEN = (0.1, 0.65, 0.25, 1.0)


def _z_quat(angle: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) quaternion of a rotation by ``angle`` rad about z."""
    return (float(np.cos(angle / 2)), 0.0, 0.0, float(np.sin(angle / 2)))


def part_name(composite: CompositeBodyObject, name: str) -> str:
    """Final MJCF name of an element ``name`` of one part of ``composite`` (robosuite prefixes
    a part's names with the composite's own prefix)."""
    return composite.naming_prefix + name


class _Boxes:
    """Accumulates box geoms (centre (3,), half size (3,), rgba, quat) for a CompositeObject."""

    def __init__(self):
        self.kw: dict[str, list] = {k: [] for k in ("geom_types", "geom_locations", "geom_sizes",
                                                     "geom_names", "geom_rgbas", "geom_quats")}

    def add(self, name, center, half, rgba, quat=None, kind="box"):
        self.kw["geom_types"].append(kind)
        self.kw["geom_locations"].append(tuple(float(c) for c in center))
        self.kw["geom_sizes"].append(tuple(float(h) for h in half))
        self.kw["geom_names"].append(name)
        self.kw["geom_rgbas"].append(tuple(rgba))
        self.kw["geom_quats"].append(quat)
        return self

    def build(self, name, total_size, density, joints=None, friction=(1.0, 0.005, 0.0001)):
        n = len(self.kw["geom_types"])
        return CompositeObject(
            name=name,
            total_size=list(total_size),
            locations_relative_to_center=True,
            joints=joints,
            density=density,
            geom_frictions=[friction] * n,
            solref=(0.01, 1.0),
            solimp=(0.95, 0.99, 0.001),
            **self.kw,
        )


# --------------------------------------------------------------------------------------------
# Coffee machine
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CoffeeGeometry:
    """Coffee machine and pod dimensions (m, rad), in the machine's local frame.

    The holder axis is the local z axis through (0, 0); its floor is the top of the base. The
    lid hinge line is parallel to local x at (y=hinge_y, z=hinge_z); the closed lid covers the
    holder, the open lid leans back over the column (+y)."""

    base_half: tuple = (0.06, 0.09, 0.01)
    base_center_y: float = 0.02
    holder_inner_radius: float = 0.03  # apothem of the polygonal ring (the free radius)
    holder_wall: float = 0.008
    holder_height: float = 0.025
    holder_segments: int = 16
    column_half: tuple = (0.05, 0.03, 0.0275)
    column_center_y: float = 0.08
    hinge_y: float = 0.05
    hinge_z: float = 0.072
    lid_half: tuple = (0.045, 0.05, 0.005)  # extends from the hinge toward -y
    lid_open: float = 2 * np.pi / 3  # joint upper limit; the episode starts here
    lid_damping: float = 0.01
    lid_density: float = 600.0
    pod_radius: float = 0.02
    pod_half_height: float = 0.02

    @property
    def floor_z(self) -> float:
        """Height of the holder floor above the table."""
        return 2 * self.base_half[2]

    @property
    def holder_top_z(self) -> float:
        return self.floor_z + self.holder_height


class CoffeeMachineObject(CompositeBodyObject):
    """Fixed coffee machine with a hinged lid (joint ``<name>_lid_hinge``, 0 = closed).

    Body names (after robosuite prefixing): ``<name>_body_root`` (base, holder, column) and
    ``<name>_lid_root`` (the lid, origin on the hinge line)."""

    def __init__(self, name: str = "coffee_machine", geometry: CoffeeGeometry = CoffeeGeometry()):
        g = self.geometry = geometry
        body = _Boxes()
        bx, by, bz = g.base_half
        body.add("base", (0, g.base_center_y, bz), g.base_half, DARK_GREY)
        # Holder: a ring of boxes whose inner faces sit at the apothem holder_inner_radius.
        n, t, h = g.holder_segments, g.holder_wall, g.holder_height
        r_mid = g.holder_inner_radius + t / 2
        half_w = (g.holder_inner_radius + t) * np.tan(np.pi / n) + 1e-4
        for i in range(n):
            a = 2 * np.pi * i / n
            body.add(f"ring{i}", (r_mid * np.cos(a), r_mid * np.sin(a), g.floor_z + h / 2),
                     (t / 2, half_w, h / 2), SILVER, quat=_z_quat(a))
        cx, cy, cz = g.column_half
        body.add("column", (0, g.column_center_y, g.floor_z + cz), g.column_half, DARK_GREY)
        body_obj = body.build("body", total_size=(bx, by + abs(g.base_center_y), g.hinge_z / 2 + 0.01),
                              density=1000.0)

        lx, ly, lz = g.lid_half
        lid = _Boxes().add("lid", (0, -ly, 0), g.lid_half, RED)
        lid_obj = lid.build("lid", total_size=(lx, ly, lz), density=g.lid_density)

        hinge = {
            "name": "lid_hinge", "type": "hinge", "axis": "-1 0 0", "pos": "0 0 0",
            "limited": "true", "range": array_to_string([0.0, g.lid_open]),
            "damping": str(g.lid_damping), "armature": "0.0005", "solreflimit": "0.005 1",
        }
        super().__init__(
            name=name,
            objects=[body_obj, lid_obj],
            object_locations=[(0, 0, 0), (0, g.hinge_y, g.hinge_z)],
            object_parents=[None, body_obj.root_body],
            joints=None,
            body_joints={lid_obj.root_body: [hinge]},
        )
        self.body_obj, self.lid_obj = body_obj, lid_obj

    @property
    def lid_joint(self) -> str:
        return part_name(self, "lid_hinge")

    @property
    def holder_body(self) -> str:
        """The fixed body (base, holder, column); its frame is the machine frame."""
        return part_name(self, self.body_obj.root_body)

    @property
    def lid_body(self) -> str:
        return part_name(self, self.lid_obj.root_body)

    @property
    def lid_geoms(self) -> list[str]:
        return [part_name(self, g) for g in self.lid_obj.contact_geoms]

    @property
    def holder_geoms(self) -> list[str]:
        return [part_name(self, g) for g in self.body_obj.contact_geoms]


# --------------------------------------------------------------------------------------------
# Drawer cabinet and mug
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DrawerGeometry:
    """Drawer cabinet and mug dimensions (m), in the cabinet's local frame (front face at -x).

    The drawer frame coincides with the cabinet frame when closed (qpos 0); it slides along
    local x within [-travel, 0]. The pull is a crossbar in front of the front panel held by two
    standoffs: a closed gripper dropped into the gap between them hooks the bar."""

    housing_half: tuple = (0.10, 0.105, 0.0625)  # outer box: x depth, y width, z height (from 0)
    wall: float = 0.01
    drawer_inner_half: tuple = (0.075, 0.08)  # free interior of the tray (x, y)
    drawer_bottom_z: float = 0.025  # top surface of the tray bottom
    drawer_wall_height: float = 0.045
    panel_half_y: float = 0.10
    panel_top_z: float = 0.115
    travel: float = 0.16
    pull_gap: float = 0.045  # free x gap between the front panel and the crossbar
    pull_z: float = 0.07
    pull_half_width: float = 0.055  # crossbar half length along y (standoffs at its ends)
    slide_damping: float = 8.0
    slide_frictionloss: float = 0.5
    mug_radius: float = 0.025
    mug_half_height: float = 0.035

    @property
    def front_x(self) -> float:
        """x of the housing's front face (the closed front panel's back face)."""
        return -self.housing_half[0]

    @property
    def panel_front_x(self) -> float:
        return self.front_x - self.wall

    @property
    def bar_x(self) -> float:
        """x of the crossbar centre (closed drawer)."""
        return self.panel_front_x - self.pull_gap - 0.006

    @property
    def drawer_center_x(self) -> float:
        """x of the tray interior centre (closed drawer)."""
        return self.front_x + self.drawer_inner_half[0] + 0.005


class DrawerCabinetObject(CompositeBodyObject):
    """Fixed cabinet with a drawer on a slide (joint ``<name>_drawer_slide``, 0 = closed).

    Body names: ``<name>_housing_root`` and ``<name>_drawer_root``; the tray bottom geom is
    ``<name>_drawer_bottom``."""

    def __init__(self, name: str = "cabinet", geometry: DrawerGeometry = DrawerGeometry()):
        g = self.geometry = geometry
        hx, hy, hz = g.housing_half
        w = g.wall
        top = 2 * hz
        housing = _Boxes()
        housing.add("floor", (0, 0, w / 2), (hx, hy, w / 2), NAVY)
        housing.add("roof", (0, 0, top - w / 2), (hx, hy, w / 2), NAVY)
        for s, side in ((-1, "right"), (1, "left")):
            housing.add(side, (0, s * (hy - w / 2), hz), (hx, w / 2, hz), NAVY)
        housing.add("back", (hx - w / 2, 0, hz), (w / 2, hy, hz), NAVY)
        housing_obj = housing.build("housing", total_size=(hx, hy, hz), density=1000.0)

        ix, iy = g.drawer_inner_half
        cx = g.drawer_center_x
        zb = g.drawer_bottom_z
        wall_h = g.drawer_wall_height
        drawer = _Boxes()
        drawer.add("bottom", (cx, 0, zb - w / 2), (ix + w, iy + w, w / 2), SAND)
        for s, side in ((-1, "right"), (1, "left")):
            drawer.add(f"wall_{side}", (cx, s * (iy + w / 2), zb + wall_h / 2), (ix + w, w / 2, wall_h / 2), SAND)
        drawer.add("wall_back", (cx + ix + w / 2, 0, zb + wall_h / 2), (w / 2, iy, wall_h / 2), SAND)
        panel_zc = (g.panel_top_z + w) / 2
        drawer.add("panel", (g.front_x - w / 2, 0, panel_zc), (w / 2, g.panel_half_y, (g.panel_top_z - w) / 2), SAND)
        # U-shaped pull: two standoffs and a crossbar, in front of the panel.
        bar_half = (0.006, g.pull_half_width, 0.01)
        depth = g.pull_gap / 2
        for s, side in ((-1, "right"), (1, "left")):
            drawer.add(f"standoff_{side}", (g.panel_front_x - depth, s * (g.pull_half_width - 0.006), g.pull_z),
                       (depth, 0.006, 0.008), BLACK)
        drawer.add("bar", (g.bar_x, 0, g.pull_z), bar_half, BLACK)
        drawer_obj = drawer.build("drawer", total_size=(hx, hy, hz), density=500.0)

        slide = {
            "name": "drawer_slide", "type": "slide", "axis": "1 0 0", "pos": "0 0 0",
            "limited": "true", "range": array_to_string([-g.travel, 0.0]),
            "damping": str(g.slide_damping), "frictionloss": str(g.slide_frictionloss),
            "armature": "0.01", "solreflimit": "0.005 1",
        }
        super().__init__(
            name=name,
            objects=[housing_obj, drawer_obj],
            object_locations=[(0, 0, 0), (0, 0, 0)],
            object_parents=[None, housing_obj.root_body],
            joints=None,
            body_joints={drawer_obj.root_body: [slide]},
        )
        self.housing_obj, self.drawer_obj = housing_obj, drawer_obj

    @property
    def slide_joint(self) -> str:
        return part_name(self, "drawer_slide")

    @property
    def housing_body(self) -> str:
        return part_name(self, self.housing_obj.root_body)

    @property
    def drawer_body(self) -> str:
        return part_name(self, self.drawer_obj.root_body)

    @property
    def drawer_bottom_geom(self) -> str:
        """The collision geom of the tray bottom (the mug must touch it)."""
        return part_name(self, self.drawer_obj.naming_prefix + "bottom")

    @property
    def drawer_geoms(self) -> list[str]:
        return [part_name(self, g) for g in self.drawer_obj.contact_geoms]


class MugObject(CompositeObject):
    """Free mug: a cylinder body (origin at its centre) and a C-shaped handle along local +x."""

    def __init__(self, name: str = "mug", geometry: DrawerGeometry = DrawerGeometry()):
        r, h = geometry.mug_radius, geometry.mug_half_height
        self.geometry = geometry
        b = _Boxes()
        b.add("body", (0, 0, 0), (r, h), GREEN, kind="cylinder")
        for s, part in ((-1, "lower"), (1, "upper")):
            b.add(f"handle_{part}", (r + 0.007, 0, s * 0.018), (0.009, 0.005, 0.004), GREEN)
        b.add("handle_grip", (r + 0.014, 0, 0), (0.004, 0.005, 0.022), GREEN)
        super().__init__(
            name=name, total_size=[r + 0.018, r, h], locations_relative_to_center=True,
            density=500.0, solref=(0.01, 1.0), solimp=(0.95, 0.99, 0.001),
            geom_frictions=[(1.5, 0.005, 0.0001)] * 4, geom_condims=[4] * 4,
            joints=[{"type": "free", "damping": "0.0005"}],
            **b.kw,
        )
