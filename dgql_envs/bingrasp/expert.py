"""The scripted expert of BinGrasp: a top-down grasp (above, descend, close, lift, terminate).

It reads the true object poses from the simulator (privileged information a learning agent does
not get) and drives the grip point with a proportional controller on the env's own action space,
so its actions can be stored as demos and replayed. Success over 200 seeded scenes is measured by
``benchmarks/bench_bingrasp.py`` and written in ``docs/bingrasp.md``.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

import numpy as np

from dgql_envs.bingrasp.env import DEFAULT_TIME_LIMIT, MAX_TRANSLATION, MAX_YAW, YAW_LIMIT, BinGraspEnv
from dgql_envs.bingrasp.task import (
    BIN_CENTERS_XY,
    BIN_FLOOR_TOP_Z,
    BIN_INNER_HALF,
    LIFT_HEIGHT,
    OBJECT_SPECS,
    ObjectSpec,
)
from dgql_envs.demos import Demo, DemoSet

#: Open fingertips sit this far from the grip point along the closing axis (m).
_FINGER_REACH = 0.05
#: Lowest grip point above the bin floor for a grasp (fingertips stay clear of the floor).
_GRASP_FLOOR_CLEARANCE = 0.014
_APPROACH_HEIGHT = 0.10  # above the grasp point
_LIFT_TARGET = BIN_FLOOR_TOP_Z + LIFT_HEIGHT + 0.08
_CLOSE_STEPS = 7


def wrap_half_turn(angle: float) -> float:
    """``angle`` folded into ``[-pi/2, pi/2)``: a parallel gripper looks the same after half a turn."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def _object_yaw(quat: np.ndarray) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


@dataclass
class _Plan:
    index: int
    yaw: float
    grasp_z: float


class ScriptedGraspExpert:
    """Top-down grasping of the object with the most room around the open fingers.

    Args:
        env: the (unwrapped) env to act in; the expert reads its simulator state.

    Example:
        >>> env = BinGraspEnv(observation="state")
        >>> expert = ScriptedGraspExpert(env)
        >>> obs, info = env.reset(seed=0)
        >>> expert.reset()
        >>> done = False
        >>> while not done:
        ...     obs, reward, terminated, truncated, info = env.step(expert.act())
        ...     done = terminated or truncated
        >>> reward
        1.0
    """

    def __init__(self, env: BinGraspEnv) -> None:
        self.env = env
        self._phase = "above"
        self._phase_steps = 0
        self._plan: _Plan | None = None

    def reset(self) -> None:
        """Plan a grasp for the current scene (call after every ``env.reset``)."""
        self._plan = self._choose_grasp()
        self._phase, self._phase_steps = "above", 0

    # -- planning ---------------------------------------------------------------------------------
    def _choose_grasp(self) -> _Plan:
        positions = self.env.task.object_positions()
        quats = np.array(self.env._data.xquat[self.env.task.object_body_ids])
        best: tuple[float, _Plan] | None = None
        for index, spec in enumerate(OBJECT_SPECS):
            for yaw in self._candidate_yaws(spec, quats[index]):
                # Clearance first; a centimetre of it is worth a radian of wrist turning.
                clearance = self._finger_clearance(index, yaw, positions) - 0.01 * abs(yaw - self.env.grip_yaw)
                grasp_z = max(positions[index, 2], BIN_FLOOR_TOP_Z + _GRASP_FLOOR_CLEARANCE)
                if best is None or clearance > best[0] + 1e-9:
                    best = (clearance, _Plan(index, yaw, grasp_z))
        assert best is not None
        return best[1]

    def _candidate_yaws(self, spec: ObjectSpec, quat: np.ndarray) -> list[float]:
        """Gripper yaws that close the fingers across the object (yaw 0 closes along world y)."""
        if spec.kind == "box":
            object_yaw = _object_yaw(quat)
            half_x, half_y = spec.size[0], spec.size[1]
            narrow = object_yaw if half_x <= half_y else object_yaw + np.pi / 2
            candidates = [narrow]
            if max(half_x, half_y) / min(half_x, half_y) < 1.2:
                candidates.append(narrow + np.pi / 2)
            return [wrap_half_turn(c - np.pi / 2) for c in candidates]
        return [wrap_half_turn(angle) for angle in np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False)]

    def _finger_clearance(self, index: int, yaw: float, positions: np.ndarray) -> float:
        """Smallest gap between an open fingertip and another object or a bin wall."""
        axis = np.array([np.cos(yaw + np.pi / 2), np.sin(yaw + np.pi / 2)])
        centre = positions[index, :2]
        bin_xy = np.array(min(BIN_CENTERS_XY, key=lambda c: np.hypot(*(centre - c))))
        gaps = []
        for sign in (1.0, -1.0):
            tip = centre + sign * _FINGER_REACH * axis
            gaps.append(float(np.min(BIN_INNER_HALF - np.abs(tip - bin_xy))))
            for other, spec in enumerate(OBJECT_SPECS):
                if other != index:
                    radius = np.hypot(spec.size[0], spec.size[1]) if spec.kind == "box" else spec.size[0]
                    gaps.append(float(np.hypot(*(tip - positions[other, :2])) - radius))
        return min(gaps)

    # -- acting -----------------------------------------------------------------------------------
    def act(self) -> np.ndarray:
        """The next action ``[dx, dy, dz, dyaw, grip, terminate]`` in the env's action space."""
        if self._plan is None:
            raise RuntimeError("call expert.reset() after env.reset() before act()")
        plan = self._plan
        env = self.env
        grip_pos = env.grip_position
        object_pos = env.task.object_positions()[plan.index]
        self._phase_steps += 1
        grip, terminate = -1.0, -1.0
        if self._phase == "above":
            target = np.array([object_pos[0], object_pos[1], plan.grasp_z + _APPROACH_HEIGHT])
            error = target - grip_pos
            yaw_error = plan.yaw - env.grip_yaw
            if (
                np.hypot(*error[:2]) < 0.006 and abs(error[2]) < 0.03 and abs(yaw_error) < 0.15
            ) or self._phase_steps > 40:
                self._next("descend")
        elif self._phase == "descend":
            target = np.array([object_pos[0], object_pos[1], plan.grasp_z])
            settled = abs(grip_pos[2] - plan.grasp_z) < 0.006 and abs(plan.yaw - env.grip_yaw) < 0.05
            if settled or self._phase_steps > 25:
                self._next("close")
        elif self._phase == "close":
            target = np.array([grip_pos[0], grip_pos[1], plan.grasp_z])
            grip = 1.0
            if self._phase_steps >= _CLOSE_STEPS:
                self._next("lift")
        elif self._phase == "lift":
            target = np.array([grip_pos[0], grip_pos[1], _LIFT_TARGET])
            grip = 1.0
            if env.task.lifted_objects()[plan.index] and object_pos[2] > BIN_FLOOR_TOP_Z + LIFT_HEIGHT + 0.03:
                self._next("terminate")
            elif self._phase_steps > 30:
                self._next("terminate")
        else:
            target, grip, terminate = grip_pos, 1.0, 1.0
        # Move the controller's target (not the grip point) towards the goal: the arm then settles
        # on it without the overshoot a loop closed over the tracking lag would have.
        action = np.zeros(6)
        action[:3] = np.clip((target - env.target_position) / MAX_TRANSLATION, -1.0, 1.0)
        yaw_target = float(np.clip(plan.yaw, -YAW_LIMIT, YAW_LIMIT))
        action[3] = np.clip((yaw_target - env.target_yaw) / MAX_YAW, -1.0, 1.0)
        action[4], action[5] = grip, terminate
        return action.astype(np.float32)

    def _next(self, phase: str) -> None:
        self._phase, self._phase_steps = phase, 0


def run_expert_episode(env: BinGraspEnv, seed: int) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
    """One expert episode from ``env.reset(seed=seed)``.

    Returns:
        ``(actions, rewards, success, initial_state)``: the actions taken, the rewards received,
        whether the final reward was 1, and the exact state right after the reset.
    """
    env.reset(seed=seed)
    initial_state = env.capture_state()
    expert = ScriptedGraspExpert(env)
    expert.reset()
    actions, rewards = [], []
    done = False
    while not done:
        action = expert.act()
        _obs, reward, terminated, truncated, _info = env.step(action)
        actions.append(action)
        rewards.append(reward)
        done = terminated or truncated
    return (
        np.array(actions, dtype=np.float32),
        np.array(rewards, dtype=np.float64),
        rewards[-1] > 0,
        initial_state,
    )


def model_fingerprint(env: BinGraspEnv) -> str:
    """SHA-256 of the env's MuJoCo model XML with asset folders stripped (they differ per install)."""
    xml = re.sub(r'file="[^"]*/([^/"]+)"', r'file="\1"', env.task.sim.model.get_xml())
    return hashlib.sha256(xml.encode()).hexdigest()


def record_demo_set(
    num_demos: int,
    seed: int = 0,
    progress: bool = True,
    time_limit: int = DEFAULT_TIME_LIMIT,
    arm_drive: str = "weld",
) -> DemoSet:
    """Expert demos of ``DGQL/BinGrasp-v0`` from scenes ``seed, seed + 1, ...``, successes only.

    A scene whose expert episode fails is skipped (its seed is not used); the set holds
    ``num_demos`` successful demos. Each stores its reset seed, the exact MuJoCo state after the
    reset, the actions and rewards; no images (replay re-renders them). ``extras`` record the
    model fingerprint, the simulator versions and how many scenes were tried.
    """
    from tqdm import tqdm

    import dgql_envs
    from dgql_envs.bingrasp import DEMO_ENV_ID
    from dgql_envs.bingrasp._robosuite import mujoco, robosuite

    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    env = BinGraspEnv(observation="state", time_limit=time_limit, arm_drive=arm_drive)
    demos: list[Demo] = []
    tried = 0
    with tqdm(total=num_demos, desc="BinGrasp expert demos", unit="demo", disable=not progress) as bar:
        while len(demos) < num_demos:
            reset_seed = seed + tried
            tried += 1
            actions, rewards, success, initial_state = run_expert_episode(env, reset_seed)
            if not success:
                continue
            demos.append(
                Demo(
                    actions=actions,
                    rewards=rewards,
                    success=True,
                    reset_seed=reset_seed,
                    initial_state=initial_state,
                )
            )
            bar.update(1)
            bar.set_postfix(success_rate=f"{len(demos) / tried:.3f}")
    extras = {
        "model_sha256": model_fingerprint(env),
        "robosuite_version": robosuite.__version__,
        "mujoco_version": mujoco.__version__,
        "initial_state": "mj_getState(mjSTATE_INTEGRATION)",
        "scenes_tried": str(tried),
        "expert_success_rate": f"{num_demos / tried:.4f}",
    }
    env.close()
    return DemoSet(
        env_id=DEMO_ENV_ID,
        env_kwargs={"time_limit": time_limit, "arm_drive": arm_drive},
        demos=tuple(demos),
        package_version=dgql_envs.__version__,
        extras=extras,
        dynamics_version=env.dynamics_version,
    )
