"""The Gymnasium env of the visual bin-grasping task (paper A.1.2): ``DGQL/BinGrasp-v0``."""

from __future__ import annotations

import atexit
import weakref
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dgql_envs.bingrasp._robosuite import mujoco
from dgql_envs.bingrasp.task import (
    BIN_CENTERS_XY,
    BIN_FLOOR_TOP_Z,
    BIN_INNER_HALF,
    CAMERA_NAME,
    HAND_TARGET_BODY,
    HAND_WELD,
    OBJECT_SPECS,
    BinGraspTask,
)

#: Steps per episode: 4 times the scripted expert's median episode (25 steps; 40 with robosuite's OSC).
DEFAULT_TIME_LIMIT = 100
#: Per unit of action: the largest gripper displacement (m) and yaw change (rad) of one step.
MAX_TRANSLATION = 0.03
MAX_YAW = 0.2
#: How far the controller's target may lead the grip point: position (m) and yaw (rad).
MAX_LEAD = 0.05
MAX_YAW_LEAD = 0.5
#: Yaw targets are kept in this range (rad) around the top-down grasp; a parallel gripper repeats every pi.
YAW_LIMIT = np.pi / 2
#: The box the gripper's target is clipped to (world frame, m): above the bins, fingertips off the floor.
WORKSPACE_LOW = np.array([min(x for x, _ in BIN_CENTERS_XY) - BIN_INNER_HALF, -0.27, BIN_FLOOR_TOP_Z + 0.01])
WORKSPACE_HIGH = np.array([max(x for x, _ in BIN_CENTERS_XY) + BIN_INNER_HALF, 0.27, BIN_FLOOR_TOP_Z + 0.30])
#: The grip site's orientation with yaw 0: fingers pointing straight down, closing along world y.
TOP_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Mujoco state parts stored as a demo's ``initial_state``: everything ``mj_step`` reads.
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
#: How the arm follows the grip target (see ``docs/bingrasp.md``): ``"weld"`` (default) drives a mocap
#: body welded to the grip point, all inside MuJoCo; ``"robosuite_osc"`` is robosuite's
#: operational-space controller run in Python at every physics substep (kept for comparison).
ARM_DRIVES = ("weld", "robosuite_osc")
#: The dynamics each drive gives, recorded in every demo set made with it: a set made with other
#: dynamics is refused (it would replay somewhere else).
DYNAMICS_VERSIONS = {"weld": "bingrasp-weld-1", "robosuite_osc": "bingrasp-robosuite-osc-1"}
#: Weld drive: stiffness (N m/rad) pulling the arm's joints towards the home pose. The weld fixes
#: the hand's six degrees of freedom; this only settles the seventh (the elbow), so the arm does
#: not drift through its null space.
ARM_POSTURE_STIFFNESS = 2.0
ARM_JOINT_DAMPING = 2.0
#: Finger position-servo targets (m) of the Panda gripper: open and closed.
FINGERS_OPEN = np.array([0.04, -0.04])
FINGERS_CLOSED = np.array([0.0, 0.0])
#: ``userdata`` layout: the drive's target grip position (3), target yaw (1), grip command (1; 0
#: right after a reset, then +1 closed / -1 open).
_TARGET_POS, _TARGET_YAW, _GRIP_COMMAND = slice(0, 3), 3, 4
_BAD_ACC = int(mujoco.mjtWarning.mjWARN_BADQACC)

_ROBOT_RGBA = np.array([0.92, 0.92, 0.92, 1.0])
_GRIPPER_RGBA = np.array([0.25, 0.25, 0.28, 1.0])
_OBSERVATIONS = ("image", "state")
_SHAPES = ("box", "cylinder", "ball")
#: Features ``object_centric=True`` appends: relative position, quaternion, shape one-hot, size.
OBJECT_CENTRIC_SIZE = 3 + 4 + len(_SHAPES) + 3
_RENDER_DETAILS = ("collision", "visual")
#: Size of ``proprioception=True``'s ``"proprio"`` entry: grip position (3), yaw sin/cos (2), fingers (2), command (1).
PROPRIO_SIZE = 8


#: Envs holding a GL renderer now, closed by an exit hook (see :func:`_close_renderers_at_exit`).
_ENVS_WITH_RENDERERS: weakref.WeakSet[BinGraspEnv] = weakref.WeakSet()
_exit_hook_registered = False


def _close_renderers_at_exit() -> None:
    """Free every live env's GL contexts while EGL is still up.

    mujoco's EGL backend registers ``eglTerminate`` at exit when it makes its first context; a
    renderer freed after that (by garbage collection at interpreter exit, when the user did not
    close the env) fails in ``eglDestroyContext`` with ``EGL_NOT_INITIALIZED`` and prints a
    traceback. This hook is registered after the first renderer is made, so it runs first
    (``atexit`` runs its hooks last-in, first-out).
    """
    for env in list(_ENVS_WITH_RENDERERS):
        env.close_renderers()


def yaw_rotation(yaw: float) -> np.ndarray:
    """Rotation matrix about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp_yaw(orientation: np.ndarray) -> float:
    """The yaw of a gripper orientation relative to :data:`TOP_DOWN` (tilt ignored)."""
    relative = orientation @ TOP_DOWN.T
    return float(np.arctan2(relative[1, 0], relative[0, 0]))


def rotation_vector(matrix: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (what robosuite's absolute OSC input expects)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(matrix).ravel())
    w, xyz = quat[0], quat[1:]
    norm = np.linalg.norm(xyz)
    if norm < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(norm, w)
    return xyz / norm * angle


class BinGraspEnv(gym.Env[np.ndarray, np.ndarray]):
    """Grasp any object out of three bins with a 7-DoF arm, seen through an over-the-shoulder camera.

    ## Description
    A Franka Panda (robosuite 1.5.2, MuJoCo) stands in front of three bins on a table. Six
    primitive objects of varied shape, size and colour (see
    :data:`dgql_envs.bingrasp.task.OBJECT_SPECS`) lie upright in the bins, each in a bin drawn at
    random, at a random spot and yaw. The task (paper A.1.2) is to hold any object above the
    bins when the episode ends. The policy acts at 20 Hz (25 physics steps of 2 ms per env step);
    the arm follows a grip target that the actions move (``arm_drive``, below); the gripper stays
    pointing down.

    ## Action Space
    ``Box(-1, 1, (6,), float32)``: ``[dx, dy, dz, dyaw, grip, terminate]``.

    * ``dx, dy, dz``: gripper displacement, ``0.03`` m per unit, as a target relative to the
      current grip point, in the world frame (x away from the robot, z up). Targets are clipped to
      a box above the bins (fingertips cannot be driven through the bin floor).
    * ``dyaw``: rotation about the vertical, ``0.2`` rad per unit; the yaw target stays in
      ``[-pi/2, pi/2]``.
    * ``grip``: ``> 0`` closes the gripper, ``<= 0`` opens it (position servos on the fingers; they
      close in about six steps).
    * ``terminate``: ``> 0`` ends the episode now (no motion is applied that step); ``<= 0`` continues.

    The discrete commands are read by sign so that SB3's Gaussian and CEM policies can emit them.

    ## Observation Space
    ``observation="image"`` (``DGQL/BinGrasp-v0``): ``Box(0, 255, (image_size, image_size, 3), uint8)``,
    channel-last RGB from the over-the-shoulder camera, upright. ``render_detail="collision"`` (the
    default) draws the robot's collision shapes in flat colours (fast on a CPU rasteriser);
    ``"visual"`` draws robosuite's full visual meshes (slow).

    ``proprioception=True`` (image only) makes the observation a ``Dict``: ``"image"`` (the frame
    above) and ``"proprio"``, ``Box(-inf, inf, (8,), float32)``: what the robot knows of itself,
    the first 8 state features below scaled to about ``[-1, 1]`` (grip position relative to the
    workspace box's centre over its half-size (3), yaw ``sin``/``cos`` (2), finger joints over their
    open position (2), the gripper command (1)). QT-Opt's critic gets the gripper's state this
    way; from the camera the fingers are a few pixels and the hand hides the object at the grasp.

    ``observation="state"`` (``DGQL/BinGraspState-v0``): ``Box(-inf, inf, (50,), float32)``: grip
    point position (3), ``sin``/``cos`` of the gripper yaw (2), finger joint positions (2), the
    gripper command (1: 0 after a reset, then +1 closed / -1 open), then per object its position (3)
    and quaternion ``w, x, y, z`` (4). ``object_centric=True`` appends 13 features of the object
    horizontally nearest the grip point (the one a grasp from here would take): its position
    relative to the grip point (3), its quaternion (4), its shape one-hot (box, cylinder, ball: 3)
    and its size padded with zeros to 3 (robosuite's half-extents / radius, half-height / radius):
    ``(63,)``. The per-object slots identify objects by name, so a skill learnt on one object does
    not carry over to another; this block gives every grasp the same inputs.

    ## Starting State
    The arm at robosuite's Panda home pose (gaussian joint noise, std 0.02 rad) with the gripper
    open, the objects placed as described above. All draws come from ``self.np_random``, which
    ``reset(seed=...)`` reseeds: the same seed gives the same scene, bit for bit.

    ## Rewards
    Sparse and binary: on the last step of an episode (terminate command or time limit) 1 if an
    object's centre is at least 10 cm above the bin floor (5 cm above the rims) and over the bins,
    else 0. Every other step gives 0.

    ## Episode End
    ``terminated`` on the terminate command. ``truncated`` after ``time_limit`` steps (the env
    counts them itself so that the final reward can be given; replayed demo steps do not count).
    Registered ids have no extra ``TimeLimit``; use ``time_limit=`` to change the horizon.
    ``truncated`` also when the physics goes unstable (``info["sim_unstable"]``): MuJoCo's silent
    reset of the state is switched off (``mjDSBL_AUTORESET``), the step that blew up returns the
    last good observation with reward 0, and stepping again raises until the next reset.

    ## Info
    ``is_success`` (bool): an object is lifted above the bins now; at every reset and step, so at
    every episode end. ``num_lifted`` (int): how many are. ``sim_unstable`` (bool): the physics
    went unstable in this step (see Episode End).

    ## Arguments
    * ``observation``: ``"image"`` or ``"state"``.
    * ``image_size``: side of the square camera image in pixels (default 64).
    * ``render_detail``: ``"collision"`` or ``"visual"`` (see above).
    * ``time_limit``: steps per episode (default 100; the scripted expert needs about 40).
    * ``object_centric``: state observations only: append the nearest object's block (see above).
    * ``proprioception``: image observations only: a ``Dict`` of the frame and the gripper's state (above).
    * ``render_mode``: ``"rgb_array"``: :meth:`render` returns the camera image at 256 px.
    * ``arm_drive``: ``"weld"`` (default): the grip target is a mocap body welded to the gripper;
      MuJoCo's constraint solver moves the hand, gravity compensation and a soft spring to the
      home pose hold the rest of the arm, so a step is 25 ``mj_step`` in C with no Python per
      substep (about 1.1x the raw physics time). ``"robosuite_osc"``: robosuite's OSC_POSE
      controller run in Python at every substep (about 4x), kept for comparison. Each gives
      other dynamics: a demo set records its ``dynamics_version`` and replays only with it.

    The registered ids also take ``demos``, ``curriculum_stage``, ``num_stages`` and
    ``replay_noise`` (see :class:`dgql_envs.wrappers.DemoReplayCurriculum`). Replay is exact and
    renders nothing: :meth:`restore_state` sets the full MuJoCo integration state (with the weld
    drive that is the env's whole state, at any step); :meth:`replay_step` runs physics only. Starting
    from the demo scenes without any replay (paper Figure 2c) is ``curriculum_stage=0``.

    ## Version History
    * v0: initial version (robosuite's OSC, dynamics ``bingrasp-robosuite-osc-1`` without a tag);
      then the weld drive as default (dynamics ``bingrasp-weld-1``), demo sets re-recorded.
      Later: ``proprioception=True`` (a ``Dict`` of the frame and the gripper's state; same dynamics).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    #: Constructor kwargs that do not change the dynamics: demos recorded with one value replay with any
    #: (replayed steps do not count towards ``time_limit``).
    DEMO_IGNORED_KWARGS: ClassVar[tuple[str, ...]] = (
        "observation", "image_size", "render_detail", "time_limit", "object_centric", "proprioception",
    )  # fmt: skip
    render_size: ClassVar[int] = 256

    def __init__(
        self,
        observation: str = "image",
        image_size: int = 64,
        render_detail: str = "collision",
        time_limit: int = DEFAULT_TIME_LIMIT,
        render_mode: str | None = None,
        arm_drive: str = "weld",
        object_centric: bool = False,
        proprioception: bool = False,
    ) -> None:
        if observation not in _OBSERVATIONS:
            raise ValueError(f"observation must be one of {_OBSERVATIONS}, got {observation!r}")
        if not isinstance(object_centric, (bool, np.bool_)):
            raise ValueError(f"object_centric must be True or False, got {object_centric!r}")
        if object_centric and observation != "state":
            raise ValueError("object_centric=True adds state features: it needs observation='state'")
        if not isinstance(proprioception, (bool, np.bool_)):
            raise ValueError(f"proprioception must be True or False, got {proprioception!r}")
        if proprioception and observation != "image":
            raise ValueError(
                "proprioception=True adds the gripper's state beside the frame: it needs observation='image'"
            )
        if render_detail not in _RENDER_DETAILS:
            raise ValueError(f"render_detail must be one of {_RENDER_DETAILS}, got {render_detail!r}")
        if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or not 8 <= image_size <= 640:
            raise ValueError(f"image_size must be an integer in [8, 640], got {image_size!r}")
        if isinstance(time_limit, bool) or not isinstance(time_limit, (int, np.integer)) or time_limit < 1:
            raise ValueError(f"time_limit must be an integer >= 1, got {time_limit!r}")
        if arm_drive not in ARM_DRIVES:
            raise ValueError(f"arm_drive must be one of {ARM_DRIVES}, got {arm_drive!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.observation_type = observation
        self.object_centric = bool(object_centric)
        self.proprioception = bool(proprioception)
        self.image_size = int(image_size)
        self.render_detail = render_detail
        self.time_limit = int(time_limit)
        self.render_mode = render_mode
        self.arm_drive = arm_drive
        self.dynamics_version = DYNAMICS_VERSIONS[arm_drive]

        self.task = BinGraspTask()
        # robosuite hides its visualization sites (negative alpha) at every reset; hide them now, so
        # the model (and its fingerprint, which demo sets store) is the same before the first reset.
        self.task.visualize(vis_settings={vis: False for vis in self.task._visualizations})
        self._sim = self.task.sim
        self._model = self.task.sim.model._model
        self._data = self.task.sim.data._data
        self._robot = self.task.robots[0]
        self._grip_site = self._robot.eef_site_id["right"]
        self._gripper = self._robot.gripper["right"]
        self._finger_qpos = np.array(self._robot._ref_gripper_joint_pos_indexes["right"])
        self._substeps = int(round(self.task.control_timestep / self.task.model_timestep))
        driven_joint = self._model.actuator_trnid[:, 0]
        arm_joints = [self._model.joint(name).id for name in self._robot.robot_joints]
        finger_joints = [self._model.joint(name).id for name in self._gripper.joints]
        self._arm_ctrl = np.flatnonzero(np.isin(driven_joint, arm_joints))
        self._finger_ctrl = np.flatnonzero(np.isin(driven_joint, finger_joints))
        self._hand_target = int(self._model.body_mocapid[self._model.body(HAND_TARGET_BODY).id])
        self._configure_drive()
        # On an instability MuJoCo would silently reset mjData mid-episode; keep the bad state instead,
        # so that the step detects it and ends the episode (see replay_step).
        self._model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        self._unstable = False
        self._last_observation: np.ndarray | None = None
        self._colour_collision_geoms()

        self.action_space = spaces.Box(-1.0, 1.0, shape=(6,), dtype=np.float32)
        if observation == "image":
            image_space = spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8)
            self.observation_space = image_space if not proprioception else spaces.Dict(
                {"image": image_space, "proprio": spaces.Box(-np.inf, np.inf, shape=(PROPRIO_SIZE,), dtype=np.float32)}
            )  # type: ignore[assignment]
        else:
            size = 8 + 7 * len(OBJECT_SPECS) + (OBJECT_CENTRIC_SIZE if object_centric else 0)
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._scene_option = mujoco.MjvOption()
        self._scene_option.geomgroup[:] = 0
        self._scene_option.geomgroup[0 if render_detail == "collision" else 1] = 1
        if render_detail == "visual":
            self._scene_option.geomgroup[0] = 1  # bins, table and floor are collision geoms
            self._hide_robot_collision_geoms()
        self._scene_option.sitegroup[:] = 0
        self._elapsed_steps = 0

    # -- set-up -----------------------------------------------------------------------------------
    def _robot_body_mask(self) -> np.ndarray:
        """Bodies of the robot's kinematic tree: arm and gripper."""
        root = self._model.body(self._robot.robot_model.root_body).id
        in_robot = np.zeros(self._model.nbody, dtype=bool)
        for body in range(self._model.nbody):  # parents come before children in MuJoCo's body order
            in_robot[body] = body == root or (body > 0 and in_robot[self._model.body_parentid[body]])
        return in_robot

    def _robot_geom_mask(self) -> np.ndarray:
        """Geoms of the robot's kinematic tree."""
        return self._robot_body_mask()[self._model.geom_bodyid]

    def _colour_collision_geoms(self) -> None:
        """Give collision geoms (the fast renderer's scene) flat colours: arm, gripper, objects."""
        model = self._model
        group0 = model.geom_group == 0
        robot = self._robot_geom_mask() & group0
        gripper_bodies = [self._model.body(name).id for name in self._gripper.bodies]
        gripper = np.isin(model.geom_bodyid, gripper_bodies) & group0
        model.geom_matid[robot] = -1  # a material would override the flat colour
        model.geom_rgba[robot] = _ROBOT_RGBA
        model.geom_rgba[gripper] = _GRIPPER_RGBA
        for body_id, spec in zip(self.task.object_body_ids, OBJECT_SPECS, strict=True):
            mask = (model.geom_bodyid == body_id) & group0
            model.geom_matid[mask] = -1
            model.geom_rgba[mask] = spec.rgba

    def _configure_drive(self) -> None:
        """Set the model up for the arm drive: the weld on or off, gravity compensation, posture spring."""
        model = self._model
        weld = model.equality(HAND_WELD).id
        arm_joints = np.array([model.joint(name).id for name in self._robot.robot_joints])
        if self.arm_drive == "weld":
            model.eq_active0[weld] = 1
            # The weld carries the hand; gravity compensation and a soft spring to the home pose carry
            # the links between base and hand, all computed inside mj_step.
            model.body_gravcomp[self._robot_body_mask()] = 1.0
            model.jnt_stiffness[arm_joints] = ARM_POSTURE_STIFFNESS
            model.qpos_spring[model.jnt_qposadr[arm_joints]] = self._robot.init_qpos
            model.dof_damping[model.jnt_dofadr[arm_joints]] = ARM_JOINT_DAMPING
        else:
            model.eq_active0[weld] = 0

    def _hide_robot_collision_geoms(self) -> None:
        model = self._model
        mask = self._robot_geom_mask() & (model.geom_group == 0)
        mask |= np.isin(model.geom_bodyid, self.task.object_body_ids) & (model.geom_group == 0)
        model.geom_rgba[mask, 3] = 0.0

    # -- gym API ----------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        self.reset_scene(seed=seed, options=options)
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 6 finite numbers [dx, dy, dz, dyaw, grip, terminate], got {action!r}")
        terminated, unstable = self.replay_step(action)
        self._elapsed_steps += 1
        if unstable:
            # The state is garbage: end the episode on the last good observation, with no reward.
            assert self._last_observation is not None
            info = {"is_success": False, "num_lifted": 0, "sim_unstable": True}
            return self._last_observation, 0.0, False, True, info
        truncated = not terminated and self._elapsed_steps >= self.time_limit
        obs, info = self.observe()
        reward = float(info["is_success"]) if terminated or truncated else 0.0
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._render_camera(self.render_size)
        return None

    def close(self) -> None:
        self.close_renderers()
        super().close()

    def close_renderers(self) -> None:
        """Free the GL renderers (made again on the next frame); ``close()`` calls it."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        _ENVS_WITH_RENDERERS.discard(self)

    # -- replay protocol (see dgql_envs.wrappers) -------------------------------------------------
    def reset_scene(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """``reset()`` without building the observation (no frame is rendered)."""
        super().reset(seed=seed)
        # robosuite draws robot noise and placements from task.rng; make that our seeded generator.
        self.task.rng = self.np_random
        self.task.reset()
        self._aim_drive_at_grip()
        if self.arm_drive == "robosuite_osc":
            self._sync_controllers()
        self._clear_fault()
        self._elapsed_steps = 0

    def replay_step(self, action: np.ndarray) -> tuple[bool, bool]:
        """One control step of physics and arm drive, no observation.

        Returns ``(terminated, unstable)``: ``unstable`` is True when the physics went unstable during
        the step (then the state is not valid and the episode must end; :meth:`step` truncates it
        with ``info["sim_unstable"]``). Further steps raise until the next reset or restore.
        """
        if self._unstable:
            raise RuntimeError("the simulation went unstable in this episode; call reset() before stepping")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if action[5] > 0:
            return True, False
        if self.arm_drive == "weld":
            self._weld_step(action)
        else:
            self._robosuite_osc_step(action)
        # mj_step leaves the kinematics of the state before its last integration; bring positions up
        # to date, so that observations, the next action's target and a restored copy of this state
        # all read the same numbers (mj_step recomputes them from qpos anyway: dynamics unchanged).
        mujoco.mj_kinematics(self._model, self._data)
        self._unstable = self._physics_fault()
        return False, self._unstable

    def _next_target(self, action: np.ndarray, goal_pos: np.ndarray, goal_yaw: float) -> tuple[np.ndarray, float]:
        """The drive's next grip target (position, yaw) after a displacement action from the current one."""
        # The target moves from the previous target, not from the achieved pose: re-anchoring on the
        # achieved pose lets gravity and tracking lag accumulate into drift. The target may lead the
        # grip point by at most MAX_LEAD / MAX_YAW_LEAD, so that a large action cannot yank the arm.
        position = self._data.site_xpos[self._grip_site]
        target = np.clip(goal_pos + action[:3] * MAX_TRANSLATION, position - MAX_LEAD, position + MAX_LEAD)
        target = np.clip(target, WORKSPACE_LOW, WORKSPACE_HIGH)
        yaw = grasp_yaw(self._data.site_xmat[self._grip_site].reshape(3, 3))
        target_yaw = goal_yaw + action[3] * MAX_YAW
        target_yaw = float(np.clip(target_yaw, max(yaw - MAX_YAW_LEAD, -YAW_LIMIT), min(yaw + MAX_YAW_LEAD, YAW_LIMIT)))
        return target, target_yaw

    def _weld_step(self, action: np.ndarray) -> None:
        """The default drive: move the welded mocap target, set the finger servos, run the substeps in C."""
        data = self._data
        userdata = data.userdata
        target, target_yaw = self._next_target(action, userdata[_TARGET_POS], float(userdata[_TARGET_YAW]))
        grip = 1.0 if action[4] > 0 else -1.0
        userdata[_TARGET_POS], userdata[_TARGET_YAW], userdata[_GRIP_COMMAND] = target, target_yaw, grip
        data.mocap_pos[self._hand_target] = target
        mujoco.mju_mat2Quat(data.mocap_quat[self._hand_target], (yaw_rotation(target_yaw) @ TOP_DOWN).ravel())
        data.ctrl[self._finger_ctrl] = FINGERS_CLOSED if grip > 0 else FINGERS_OPEN
        mujoco.mj_step(self._model, data, nstep=self._substeps)

    def _robosuite_osc_step(self, action: np.ndarray) -> None:
        """robosuite's OSC_POSE and gripper controllers in Python at every substep (the slow reference)."""
        # A saturated OSC swings the arm (a fast yaw turn would spin the forearm instead of the wrist):
        # hence the lead limits of _next_target.
        controller = self._robot.part_controllers["right"]
        target, target_yaw = self._next_target(action, controller.goal_pos, grasp_yaw(controller.goal_ori))
        grip = 1.0 if action[4] > 0 else -1.0
        orientation = rotation_vector(yaw_rotation(target_yaw) @ TOP_DOWN)
        command = np.concatenate([target, orientation, [grip]])
        model, data, robot = self._model, self._data, self._robot
        for substep in range(self._substeps):
            mujoco.mj_step1(model, data)
            robot.control(command, policy_step=substep == 0)
            mujoco.mj_step2(model, data)
        data.userdata[_TARGET_POS], data.userdata[_TARGET_YAW], data.userdata[_GRIP_COMMAND] = target, target_yaw, grip

    def _physics_fault(self) -> bool:
        """Whether the physics went unstable (MuJoCo's bad-acceleration warning, or a non-finite state)."""
        data = self._data
        return bool(
            data.warning[_BAD_ACC].number > 0
            or not np.isfinite(data.qpos).all()
            or not np.isfinite(data.qvel).all()
        )

    def _clear_fault(self) -> None:
        for warning in self._data.warning:
            warning.number = 0
        self._unstable = False

    def _aim_drive_at_grip(self) -> None:
        """Point the drive's target at the grip point as it is (after a reset: no jump on the first step)."""
        data = self._data
        position = data.site_xpos[self._grip_site]
        orientation = data.site_xmat[self._grip_site]
        data.userdata[_TARGET_POS] = position
        data.userdata[_TARGET_YAW] = grasp_yaw(orientation.reshape(3, 3))
        data.userdata[_GRIP_COMMAND] = 0.0
        data.mocap_pos[self._hand_target] = position
        mujoco.mju_mat2Quat(data.mocap_quat[self._hand_target], orientation)
        data.ctrl[self._arm_ctrl] = 0.0
        data.ctrl[self._finger_ctrl] = FINGERS_OPEN

    def observe(self) -> tuple[np.ndarray, dict[str, Any]]:
        """The observation and info of the current state."""
        lifted = self.task.lifted_objects()
        info = {"is_success": bool(lifted.any()), "num_lifted": int(lifted.sum()), "sim_unstable": False}
        if self.observation_type == "image":
            observation = self._render_camera(self.image_size)
            if self.proprioception:
                observation = {"image": observation, "proprio": self.proprio_vector()}  # type: ignore[assignment]
        else:
            observation = self.state_vector()
        self._last_observation = observation
        return observation, info

    def capture_state(self) -> np.ndarray:
        """The exact MuJoCo state (:data:`STATE_SPEC`) as a flat float64 vector."""
        state = np.empty(mujoco.mj_stateSize(self._model, STATE_SPEC))
        mujoco.mj_getState(self._model, self._data, state, STATE_SPEC)
        return state

    def restore_state(self, state: np.ndarray) -> None:
        """Set a state from :meth:`capture_state`, exactly.

        With the weld drive MuJoCo's state is the env's whole state (the drive's targets live in
        ``userdata``), so a state captured at any step restores exactly. With ``robosuite_osc``
        robosuite keeps state outside MuJoCo (controller goals, nullspace target, the gripper's
        ramped command): they are rebuilt here as ``reset()`` builds them, which is exact for a state
        captured right after a reset and within float rounding of the goals for a later one.
        The env has no observables, so there are no sampling timers.
        """
        state = np.asarray(state, dtype=np.float64)
        expected = mujoco.mj_stateSize(self._model, STATE_SPEC)
        if state.shape != (expected,) or not np.all(np.isfinite(state)):
            raise ValueError(
                f"a BinGrasp state is a finite vector of {expected} floats (mjSTATE_INTEGRATION), got "
                f"shape {state.shape}; was it recorded with another robosuite/MuJoCo model?"
            )
        mujoco.mj_setState(self._model, self._data, state, STATE_SPEC)
        mujoco.mj_forward(self._model, self._data)
        self._clear_fault()
        self._elapsed_steps = 0
        if self.arm_drive == "robosuite_osc":
            self._robot._load_controller()
            self._gripper.current_action = np.zeros(self._gripper.dof)
            self._sync_controllers()
            grip = float(self._data.userdata[_GRIP_COMMAND])
            if grip != 0.0:  # captured after a step: aim robosuite's controllers at the drive's targets
                controller = self._robot.part_controllers["right"]
                controller.goal_pos = np.array(self._data.userdata[_TARGET_POS])
                controller.goal_ori = yaw_rotation(float(self._data.userdata[_TARGET_YAW])) @ TOP_DOWN
                self._gripper.current_action = np.array([-grip, grip])

    def _sync_controllers(self) -> None:
        """Recompute the controllers' cached kinematics from the current state and aim them at it.

        robosuite builds a controller before it sets the finger joints, and its first substep runs
        on the Jacobians and mass matrix cached then; refreshing them here makes a restored state
        and a freshly reset one step identically, bit for bit.
        """
        composite = self._robot.composite_controller
        composite.update_state()
        for controller in composite.part_controllers.values():
            controller.update(force=True)
        composite.reset()

    # -- observations -----------------------------------------------------------------------------
    def nearest_object(self) -> int:
        """Index (into ``OBJECT_SPECS``) of the object horizontally nearest to the grip point."""
        grip = self._data.site_xpos[self._grip_site]
        positions = self._data.xpos[self.task.object_body_ids]
        return int(np.argmin(np.linalg.norm(positions[:, :2] - grip[:2], axis=1)))

    def state_vector(self) -> np.ndarray:
        """The low-dimensional observation (see the class docstring)."""
        data = self._data
        parts: list[Any] = list(self._gripper_state())
        for body_id in self.task.object_body_ids:
            parts.append(data.xpos[body_id])
            parts.append(data.xquat[body_id])
        if self.object_centric:
            nearest = self.nearest_object()
            spec = OBJECT_SPECS[nearest]
            body = self.task.object_body_ids[nearest]
            parts += [data.xpos[body] - data.site_xpos[self._grip_site], data.xquat[body],
                      [float(spec.kind == kind) for kind in _SHAPES], (*spec.size, 0.0, 0.0)[:3]]  # fmt: skip
        return np.concatenate(parts).astype(np.float32)

    def proprio_vector(self) -> np.ndarray:
        """The ``"proprio"`` entry of ``proprioception=True`` (see the class docstring)."""
        centre, half = (WORKSPACE_HIGH + WORKSPACE_LOW) / 2, (WORKSPACE_HIGH - WORKSPACE_LOW) / 2
        scale = np.concatenate([half, [1.0, 1.0], [FINGERS_OPEN[0]] * 2, [1.0]])
        offset = np.concatenate([centre, np.zeros(PROPRIO_SIZE - 3)])
        return ((np.concatenate(self._gripper_state()) - offset) / scale).astype(np.float32)

    def _gripper_state(self) -> list[np.ndarray]:
        """Grip position (3), yaw ``sin``/``cos`` (2), finger joints (2), grip command (1): the state's first 8."""
        data = self._data
        yaw = grasp_yaw(data.site_xmat[self._grip_site].reshape(3, 3))
        return [data.site_xpos[self._grip_site], np.array([np.sin(yaw), np.cos(yaw)]), data.qpos[self._finger_qpos],
                data.userdata[_GRIP_COMMAND : _GRIP_COMMAND + 1]]  # fmt: skip

    def _render_camera(self, size: int) -> np.ndarray:
        return self._draw(size).copy()

    def _draw(self, size: int) -> np.ndarray:
        renderer = self._renderers.get(size)
        if renderer is None:
            # Made on first use, so that an env built in a parent process holds no GL context.
            renderer = self._renderers[size] = mujoco.Renderer(self._model, size, size)
            global _exit_hook_registered
            if not _exit_hook_registered:  # after mujoco's eglTerminate hook, so it runs before it
                atexit.register(_close_renderers_at_exit)
                _exit_hook_registered = True
            _ENVS_WITH_RENDERERS.add(self)
        renderer.update_scene(self._data, camera=CAMERA_NAME, scene_option=self._scene_option)
        return renderer.render()

    # -- for the expert and the tests -------------------------------------------------------------
    @property
    def grip_position(self) -> np.ndarray:
        """World position of the grip point between the fingertips."""
        return np.array(self._data.site_xpos[self._grip_site])

    @property
    def grip_yaw(self) -> float:
        """Yaw of the gripper relative to :data:`TOP_DOWN`."""
        return grasp_yaw(self._data.site_xmat[self._grip_site].reshape(3, 3))

    @property
    def target_position(self) -> np.ndarray:
        """Where the arm controller is driving the grip point (moved by the displacement actions)."""
        return np.array(self._data.userdata[_TARGET_POS])

    @property
    def target_yaw(self) -> float:
        """The yaw the arm controller is turning the gripper to."""
        return float(self._data.userdata[_TARGET_YAW])

    @property
    def finger_opening(self) -> float:
        """Distance between the finger joints (m); about 0.08 open."""
        qpos = self._data.qpos[self._finger_qpos]
        return float(qpos[0] - qpos[1])

    @property
    def elapsed_steps(self) -> int:
        """Agent steps taken in this episode (replayed demo steps not included)."""
        return self._elapsed_steps
