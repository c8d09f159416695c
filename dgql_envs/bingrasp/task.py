"""The robosuite side of BinGrasp: arena with three bins, primitive objects, a bin sampler, the task.

Composed like robosuite's ``pick_place.py``: an arena (:class:`ThreeBinsArena`), objects
(:data:`OBJECT_SPECS`), a placement sampler (:class:`BinsSampler`) merged into a
``ManipulationTask`` by :class:`BinGraspTask`. The Gymnasium env in :mod:`dgql_envs.bingrasp.env`
owns one ``BinGraspTask`` and drives its physics and controller itself, so that it can replay
without rendering and restore states exactly.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

# isort: off
from dgql_envs.bingrasp import _robosuite  # noqa: F401  (first: sets MUJOCO_GL, silences robosuite)
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BallObject, BoxObject, CylinderObject, MujocoObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.errors import RandomizationError
from robosuite.utils.mjcf_utils import array_to_string
from robosuite.utils.placement_samplers import ObjectPositionSampler

# isort: on

#: Table top height (m) and the bins' layout: three square bins side by side along y.
TABLE_TOP_Z = 0.8
BIN_CENTERS_XY = ((-0.06, -0.19), (-0.06, 0.0), (-0.06, 0.19))
BIN_INNER_HALF = 0.08  # half the inner side of a bin (m)
BIN_WALL_HALF_THICKNESS = 0.006
BIN_WALL_HEIGHT = 0.05
BIN_FLOOR_HALF_THICKNESS = 0.005
BIN_FLOOR_TOP_Z = TABLE_TOP_Z + 2 * BIN_FLOOR_HALF_THICKNESS
#: An object counts as lifted when its centre is this far above the bin floor (5 cm over the rims)...
LIFT_HEIGHT = BIN_WALL_HEIGHT + 0.05
#: ...and lies over the bins' footprint (xy, with this margin outside the outer walls).
_FOOTPRINT_MARGIN = 0.02

#: The default arm drive (see ``docs/bingrasp.md``): a mocap body welded to the gripper body whose
#: origin is the grip site, the weld's stiffness (MuJoCo ``solref``: time constant, damping ratio),
#: and how many ``userdata`` slots the env keeps its drive's targets in.
HAND_TARGET_BODY = "grip_target"
HAND_WELD = "grip_weld"
GRIP_BODY = "gripper0_right_eef"
HAND_WELD_SOLREF = "0.01 1"
USERDATA_SIZE = 5

#: The over-the-shoulder camera: high above the robot's left shoulder, looking down at the bins.
CAMERA_NAME = "overshoulder"
CAMERA_POS = (-0.55, 0.75, 1.9)
CAMERA_TARGET = (-0.07, 0.0, 0.84)
CAMERA_FOVY = 31.0


@dataclass(frozen=True)
class ObjectSpec:
    """One graspable primitive; ``size`` is robosuite's: half-extents, (radius, half-height) or (radius,)."""

    name: str
    kind: str  # "box" | "cylinder" | "ball"
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]


#: The objects in the bins: varied shapes, sizes and colours, all narrower than the open gripper (8 cm).
OBJECT_SPECS: tuple[ObjectSpec, ...] = (
    ObjectSpec("red_cube", "box", (0.02, 0.02, 0.02), (0.85, 0.15, 0.12, 1.0)),
    ObjectSpec("blue_block", "box", (0.03, 0.016, 0.018), (0.15, 0.3, 0.9, 1.0)),
    ObjectSpec("green_can", "cylinder", (0.018, 0.03), (0.15, 0.75, 0.2, 1.0)),
    ObjectSpec("yellow_puck", "cylinder", (0.024, 0.015), (0.95, 0.85, 0.1, 1.0)),
    ObjectSpec("orange_ball", "ball", (0.022,), (1.0, 0.5, 0.05, 1.0)),
    ObjectSpec("purple_cube", "box", (0.015, 0.015, 0.015), (0.6, 0.2, 0.75, 1.0)),
)

_OBJECT_CLASSES = {"box": BoxObject, "cylinder": CylinderObject, "ball": BallObject}


def make_object(spec: ObjectSpec) -> MujocoObject:
    """The robosuite object of ``spec``, with friction and density that a parallel gripper can hold."""
    return _OBJECT_CLASSES[spec.kind](
        name=spec.name,
        size=list(spec.size),
        rgba=list(spec.rgba),
        density=400.0,
        friction=(1.5, 0.01, 0.001),
        solref=(0.01, 1.0),
    )


def look_at_xyaxes(pos: tuple[float, ...], target: tuple[float, ...]) -> np.ndarray:
    """MuJoCo ``xyaxes`` of a camera at ``pos`` looking at ``target`` with the world z axis up."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])


class ThreeBinsArena(TableArena):
    """robosuite's table arena with three open bins on the table and an over-the-shoulder camera.

    Everything that should appear in the fast renderer (bins, table, floor) is a collision geom
    (group 0) with a flat colour, so the env can render group 0 only.
    """

    def __init__(self) -> None:
        super().__init__(table_full_size=(0.8, 0.8, 0.05), table_offset=(0.0, 0.0, TABLE_TOP_Z), has_legs=False)
        self.floor.set("group", "0")
        self.floor.set("rgba", "0.55 0.55 0.58 1")
        self.table_collision.set("rgba", "0.82 0.78 0.72 1")
        wall_half_height = BIN_WALL_HEIGHT / 2
        outer = BIN_INNER_HALF + BIN_WALL_HALF_THICKNESS
        for index, (x, y) in enumerate(BIN_CENTERS_XY):
            body = ET.SubElement(self.worldbody, "body", name=f"bin{index}", pos=array_to_string((x, y, TABLE_TOP_Z)))
            colour = "0.35 0.28 0.22 1"
            walls = {
                "floor": ((0, 0, BIN_FLOOR_HALF_THICKNESS), (outer, outer, BIN_FLOOR_HALF_THICKNESS)),
                "front": ((outer, 0, wall_half_height), (BIN_WALL_HALF_THICKNESS, outer, wall_half_height)),
                "back": ((-outer, 0, wall_half_height), (BIN_WALL_HALF_THICKNESS, outer, wall_half_height)),
                "left": ((0, outer, wall_half_height), (outer, BIN_WALL_HALF_THICKNESS, wall_half_height)),
                "right": ((0, -outer, wall_half_height), (outer, BIN_WALL_HALF_THICKNESS, wall_half_height)),
            }
            for part, (pos, size) in walls.items():
                ET.SubElement(
                    body,
                    "geom",
                    name=f"bin{index}_{part}",
                    type="box",
                    pos=array_to_string(pos),
                    size=array_to_string(size),
                    group="0",
                    rgba=colour if part != "floor" else "0.62 0.55 0.45 1",
                    friction="1 0.005 0.0001",
                )
        ET.SubElement(
            self.worldbody,
            "camera",
            name=CAMERA_NAME,
            mode="fixed",
            pos=array_to_string(CAMERA_POS),
            xyaxes=array_to_string(look_at_xyaxes(CAMERA_POS, CAMERA_TARGET)),
            fovy=str(CAMERA_FOVY),
        )


class BinsSampler(ObjectPositionSampler):
    """Places each object upright in a bin drawn at random, at a random spot and yaw, without overlaps.

    All draws come from ``self.rng`` (the env replaces it with its seeded generator every reset).
    """

    def __init__(self, mujoco_objects: list[MujocoObject], margin: float = 0.004, rng: Any = None) -> None:
        super().__init__(
            "bins_sampler",
            mujoco_objects=mujoco_objects,
            ensure_object_boundary_in_range=True,
            ensure_valid_placement=True,
            rng=rng,
        )
        self.margin = margin

    def sample(self, fixtures: Any = None, reference: Any = None, on_top: bool = True) -> dict[str, Any]:
        placed: dict[str, Any] = {}
        for obj in self.mujoco_objects:
            radius = obj.horizontal_radius
            for _ in range(1000):
                bin_x, bin_y = BIN_CENTERS_XY[int(self.rng.integers(len(BIN_CENTERS_XY)))]
                half = BIN_INNER_HALF - radius - self.margin
                x = bin_x + self.rng.uniform(-half, half)
                y = bin_y + self.rng.uniform(-half, half)
                if all(
                    np.hypot(x - px, y - py) > radius + other.horizontal_radius + self.margin
                    for (px, py, _), _, other in placed.values()
                ):
                    break
            else:
                raise RandomizationError(f"could not place {obj.name} in the bins without overlaps")
            yaw = self.rng.uniform(-np.pi, np.pi)
            z = BIN_FLOOR_TOP_Z - obj.bottom_offset[2]
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            placed[obj.name] = ((x, y, z), quat, obj)
        return placed


class BinGraspTask(ManipulationEnv):
    """robosuite env of the bin-grasping task: a Panda, three bins, :data:`OBJECT_SPECS`.

    It has no observables and no renderer of its own: :class:`dgql_envs.bingrasp.BinGraspEnv`
    reads the MuJoCo state directly and renders with its own ``mujoco.Renderer``. Its arm
    controller is OSC_POSE with absolute world-frame targets; the Gymnasium env turns its
    displacement actions into those targets.
    """

    def __init__(self, control_freq: int = 20, initialization_noise: float = 0.02) -> None:
        from robosuite.controllers import load_composite_controller_config

        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        arm = controller["body_parts"]["right"]
        arm["input_type"] = "absolute"
        arm["input_ref_frame"] = "world"
        arm["uncouple_pos_ori"] = (
            False  # the full operational-space inertia: turning the wrist must not move the grip point
        )
        arm["kp"] = 300  # stiffer than robosuite's 150: the grip point follows a target within a step or two
        self.objects = [make_object(spec) for spec in OBJECT_SPECS]
        super().__init__(
            robots="Panda",
            controller_configs=controller,
            initialization_noise={"magnitude": initialization_noise, "type": "gaussian"},
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=False,
            control_freq=control_freq,
            lite_physics=True,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
            renderer="mujoco",
            seed=None,
        )

    # -- model ------------------------------------------------------------------------------------
    def _load_model(self) -> None:
        super()._load_model()
        robot = self.robots[0].robot_model
        robot.set_base_xpos(robot.base_xpos_offset["table"](0.8))
        arena = ThreeBinsArena()
        arena.set_origin([0, 0, 0])
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=self.objects)
        self.placement_initializer = BinsSampler(self.objects, rng=self.rng)

    def edit_model_xml(self, xml_str: str) -> str:
        """robosuite's path fixes, then cheap rendering: no multisampling, no reflections."""
        root = ET.fromstring(super().edit_model_xml(xml_str))
        visual = root.find("visual")
        if visual is None:
            visual = ET.SubElement(root, "visual")
        quality = visual.find("quality")
        if quality is None:
            quality = ET.SubElement(visual, "quality")
        quality.set("offsamples", "0")
        for material in root.iter("material"):
            material.set("reflectance", "0")
        self._add_hand_weld(root)
        return ET.tostring(root, encoding="unicode")

    @staticmethod
    def _add_hand_weld(root: ET.Element) -> None:
        """A mocap body welded to the grip point (the default arm drive), and room for the drive's state.

        The weld's frame is the grip site's (the site sits at the origin of ``GRIP_BODY``), so the
        mocap pose *is* the commanded grip pose. ``userdata`` holds the drive's targets, so that
        MuJoCo's own state (``mjSTATE_INTEGRATION`` includes ``userdata``, ``mocap_*`` and ``ctrl``)
        is the whole state of the env: capture and restore are exact at any step.
        """
        worldbody = root.find("worldbody")
        assert worldbody is not None
        ET.SubElement(worldbody, "body", name=HAND_TARGET_BODY, mocap="true", pos="0 0 1.2")
        equality = root.find("equality")
        if equality is None:
            equality = ET.SubElement(root, "equality")
        ET.SubElement(
            equality, "weld", name=HAND_WELD, body1=HAND_TARGET_BODY, body2=GRIP_BODY,
            relpose="0 0 0 1 0 0 0", solref=HAND_WELD_SOLREF, solimp="0.95 0.99 0.001",
        )  # fmt: skip
        size = root.find("size")
        if size is None:
            size = ET.SubElement(root, "size")
        size.set("nuserdata", str(USERDATA_SIZE))

    def _setup_references(self) -> None:
        super()._setup_references()
        self.object_body_ids = np.array([self.sim.model.body_name2id(obj.root_body) for obj in self.objects])
        self.object_qpos_addrs = [self.sim.model.get_joint_qpos_addr(obj.joints[0]) for obj in self.objects]

    def _setup_observables(self) -> OrderedDict[str, Any]:
        # The Gymnasium env builds its own observation; robosuite's observables would only cost time.
        return OrderedDict()

    def _reset_internal(self) -> None:
        super()._reset_internal()
        self.placement_initializer.rng = self.rng
        for pos, quat, obj in self.placement_initializer.sample().values():
            self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.asarray(pos), quat]))

    # -- task -------------------------------------------------------------------------------------
    def object_positions(self) -> np.ndarray:
        """``(num_objects, 3)`` world positions of the objects' centres."""
        return np.array(self.sim.data.xpos[self.object_body_ids])

    def lifted_objects(self) -> np.ndarray:
        """Boolean mask of objects lifted above a bin (see :data:`LIFT_HEIGHT`)."""
        pos = self.object_positions()
        xs = [x for x, _ in BIN_CENTERS_XY]
        ys = [y for _, y in BIN_CENTERS_XY]
        reach = BIN_INNER_HALF + 2 * BIN_WALL_HALF_THICKNESS + _FOOTPRINT_MARGIN
        over = (
            (pos[:, 0] > min(xs) - reach)
            & (pos[:, 0] < max(xs) + reach)
            & (pos[:, 1] > min(ys) - reach)
            & (pos[:, 1] < max(ys) + reach)
        )
        return over & (pos[:, 2] > BIN_FLOOR_TOP_Z + LIFT_HEIGHT)

    def _check_success(self) -> bool:
        return bool(self.lifted_objects().any())

    def reward(self, action: Any = None) -> float:
        return float(self._check_success())
