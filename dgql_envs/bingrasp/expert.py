"""The scripted expert of BinGrasp: a top-down grasp (above, descend, close, lift, terminate).

It reads the true object poses from the simulator (privileged information a learning agent does
not get) and drives the grip point with a proportional controller on the env's own action space,
so its actions can be stored as demos and replayed. Success over 200 seeded scenes is measured by
``benchmarks/bench_bingrasp.py`` and written in ``docs/bingrasp.md``.

With :class:`ExecutionNoise` the expert is recorded DART-style (Laskey et al. 2017,
https://arxiv.org/abs/1703.09327): at every step the expert's own action is the *label*, and a
perturbed copy of it is what the env executes, so the demos visit states off the expert's own path
and show how it recovers from them. The set stores the executed actions as ``actions`` (replay
stays exact) and the labels as ``expert_actions``.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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
from dgql_envs.demos import Demo, DemoSet, load_demos, save_demos

#: Open fingertips sit this far from the grip point along the closing axis (m).
_FINGER_REACH = 0.05
#: Lowest grip point above the bin floor for a grasp (fingertips stay clear of the floor).
_GRASP_FLOOR_CLEARANCE = 0.014
_APPROACH_HEIGHT = 0.10  # above the grasp point
_LIFT_TARGET = BIN_FLOOR_TOP_Z + LIFT_HEIGHT + 0.08
_CLOSE_STEPS = 7
#: The action dimensions :class:`ExecutionNoise` perturbs by default: the motion ``dx, dy, dz, dyaw``.
MOTION_DIMS = (0, 1, 2, 3)
#: The gripper command's action dimension (read by sign).
GRIP_DIM = 4
#: How the expert picks the object to grasp (:class:`ScriptedGraspExpert`'s ``target``).
EXPERT_TARGETS = ("clearance", "nearest")


@dataclass(frozen=True)
class ExecutionNoise:
    """How the executed action differs from the expert's label while recording (DART).

    At every step, with chance ``probability``, Gaussian noise of std ``std`` (action units: 1.0 is
    3 cm of grip motion or 0.2 rad of yaw) is added to the motion dimensions ``dims``, and the
    result is clipped to the action bounds; with chance ``grip_flip`` the gripper command's sign is
    flipped. The terminate command is never perturbed (a flipped one ends the episode). The noise of
    a scene comes from ``numpy.random.default_rng([seed, reset_seed])``: a demo's perturbations do
    not depend on which other scenes were recorded, or in which chunk.

    Attributes:
        std: Gaussian std of the motion noise, in action units, >= 0.
        probability: chance that a step's motion is perturbed, in ``[0, 1]``.
        grip_flip: chance that a step's gripper command is flipped, in ``[0, 1]``.
        dims: the motion dimensions perturbed (of ``[dx, dy, dz, dyaw, grip, terminate]``).
        seed: seed of the noise, combined with each scene's reset seed.
    """

    std: float
    probability: float = 1.0
    grip_flip: float = 0.0
    dims: tuple[int, ...] = MOTION_DIMS
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.std) and self.std >= 0):
            raise ValueError(f"execution noise std must be a finite number >= 0, got {self.std!r}")
        for name in ("probability", "grip_flip"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"execution noise {name} must lie in [0, 1], got {value!r}")
        if not self.dims or any(d not in MOTION_DIMS for d in self.dims):
            raise ValueError(f"execution noise dims must be motion dimensions {MOTION_DIMS}, got {self.dims!r}")

    @property
    def active(self) -> bool:
        """Whether this noise perturbs anything at all."""
        return (self.std > 0 and self.probability > 0) or self.grip_flip > 0

    def rng(self, reset_seed: int) -> np.random.Generator:
        """The noise generator of the scene ``reset_seed``."""
        return np.random.default_rng([self.seed, reset_seed])

    def perturb(self, label: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The action to execute for the expert's ``label`` (a new array; ``label`` is untouched).

        The draws are made every step whether used or not, so ``probability`` and ``grip_flip``
        change which steps are perturbed, not the noise the others get.
        """
        executed = np.array(label, dtype=np.float32, copy=True)
        gaussian = rng.normal(0.0, 1.0, size=len(self.dims))
        perturbed, flipped = rng.random(2) < (self.probability, self.grip_flip)
        if perturbed and self.std > 0:
            dims = list(self.dims)
            executed[dims] = np.clip(executed[dims] + self.std * gaussian, -1.0, 1.0)
        if flipped:
            executed[GRIP_DIM] = -1.0 if executed[GRIP_DIM] > 0 else 1.0
        return executed

    def describe(self) -> dict[str, str]:
        """The noise as ``extras`` strings of a demo set."""
        return {
            "execution_noise_std": repr(float(self.std)),
            "execution_noise_probability": repr(float(self.probability)),
            "execution_noise_grip_flip": repr(float(self.grip_flip)),
            "execution_noise_dims": ",".join(str(d) for d in self.dims),
            "execution_noise_seed": str(self.seed),
        }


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
        target: which object it grasps. ``"clearance"`` (the default, the expert of the shipped
            sets): of all objects and candidate yaws, the one with the most room around the open
            fingers. ``"nearest"``: the object horizontally nearest the grip point at the reset (the
            one the object-centric observation block describes all along), its yaw still chosen by
            clearance. A clone cannot read the clearance choice from an observation (it is an
            argmax over the other objects and the bin walls: ``expert_observability``'s probe), it
            can read the nearest object.

    Raises:
        ValueError: ``target`` is not one of :data:`EXPERT_TARGETS`.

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

    def __init__(self, env: BinGraspEnv, target: str = "clearance") -> None:
        if target not in EXPERT_TARGETS:
            raise ValueError(f"target must be one of {EXPERT_TARGETS}, got {target!r}")
        self.env = env
        self.target = target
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
        chosen = range(len(OBJECT_SPECS)) if self.target == "clearance" else [self.env.nearest_object()]
        for index in chosen:
            spec = OBJECT_SPECS[index]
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


@dataclass(frozen=True)
class ExpertEpisode:
    """One recorded expert episode.

    Attributes:
        actions: ``(T, 6)`` float32, the actions the env executed.
        expert_actions: ``(T, 6)`` float32, the expert's own action at each step (its label);
            equal to ``actions`` without execution noise.
        rewards: ``(T,)`` rewards received.
        success: whether the final reward was 1.
        initial_state: the exact state right after the reset.
    """

    actions: np.ndarray
    expert_actions: np.ndarray
    rewards: np.ndarray
    success: bool
    initial_state: np.ndarray


def record_expert_episode(
    env: BinGraspEnv, seed: int, noise: ExecutionNoise | None = None, target: str = "clearance"
) -> ExpertEpisode:
    """One expert episode from ``env.reset(seed=seed)``, its executed actions perturbed by ``noise``
    (``target``: :class:`ScriptedGraspExpert`'s).

    The expert acts on the state the perturbed actions led to (it reads the simulator after every
    step), so a noisy episode shows the expert correcting its course.
    """
    env.reset(seed=seed)
    initial_state = env.capture_state()
    expert = ScriptedGraspExpert(env, target)
    expert.reset()
    rng = noise.rng(seed) if noise is not None and noise.active else None
    actions, labels, rewards = [], [], []
    done = False
    while not done:
        label = expert.act()
        action = label if rng is None else noise.perturb(label, rng)  # type: ignore[union-attr]
        _obs, reward, terminated, truncated, _info = env.step(action)
        actions.append(action)
        labels.append(label)
        rewards.append(reward)
        done = terminated or truncated
    return ExpertEpisode(
        actions=np.array(actions, dtype=np.float32),
        expert_actions=np.array(labels, dtype=np.float32),
        rewards=np.array(rewards, dtype=np.float64),
        success=rewards[-1] > 0,
        initial_state=initial_state,
    )


def run_expert_episode(env: BinGraspEnv, seed: int) -> tuple[np.ndarray, np.ndarray, bool, np.ndarray]:
    """One noiseless expert episode from ``env.reset(seed=seed)``.

    Returns:
        ``(actions, rewards, success, initial_state)``: the actions taken, the rewards received,
        whether the final reward was 1, and the exact state right after the reset.
    """
    episode = record_expert_episode(env, seed)
    return episode.actions, episode.rewards, episode.success, episode.initial_state


def model_fingerprint(env: BinGraspEnv) -> str:
    """SHA-256 of the env's MuJoCo model XML with asset folders stripped (they differ per install)."""
    xml = re.sub(r'file="[^"]*/([^/"]+)"', r'file="\1"', env.task.sim.model.get_xml())
    return hashlib.sha256(xml.encode()).hexdigest()


#: Chunk files of a resumable recording: ``chunk_00000.npz``, ``chunk_00001.npz``, ...
_CHUNK_NAME = "chunk_{:05d}.npz"


def record_demo_set(
    num_demos: int,
    seed: int = 0,
    progress: bool = True,
    time_limit: int = DEFAULT_TIME_LIMIT,
    arm_drive: str = "weld",
    noise: ExecutionNoise | None = None,
    chunk_dir: str | os.PathLike[str] | None = None,
    chunk_size: int = 500,
    target: str = "clearance",
) -> DemoSet:
    """Expert demos of ``DGQL/BinGrasp-v0`` from scenes ``seed, seed + 1, ...``, successes only.

    A scene whose expert episode fails is skipped (its seed is not used); the set holds
    ``num_demos`` successful demos. Each stores its reset seed, the exact MuJoCo state after the
    reset, the actions and rewards; no images (replay re-renders them). ``extras`` record the
    model fingerprint, the simulator versions and how many scenes were tried.

    With an active ``noise`` (DART) the actions are the executed, perturbed ones and each demo
    also stores the expert's labels (``expert_actions``); ``extras`` record the noise. Only the
    episodes that still succeed are kept, so the noise lowers the share of scenes used.

    Args:
        num_demos: successful demos to record, >= 1.
        seed: the first scene seed.
        progress: show a progress bar.
        time_limit: the env's time limit (recorded in the set's ``env_kwargs``).
        arm_drive: the env's arm drive (recorded too).
        noise: the execution noise (``None``: the noiseless expert, no labels stored).
        chunk_dir: where a resumable recording keeps its chunks: every ``chunk_size`` demos are
            saved there as a demo set of their own, and a run given a folder that already holds
            chunks of the same recording continues after them. ``None``: all in memory.
        chunk_size: demos per chunk, >= 1.
        target: how the expert picks its object (:class:`ScriptedGraspExpert`); a set of the
            non-default ``"nearest"`` records it in ``extras["expert_target"]``.

    Raises:
        ValueError: bad counts or ``target``, or ``chunk_dir`` holds chunks of another recording
            (other noise, expert target, seed, arm drive or time limit).
    """
    import dgql_envs
    from dgql_envs.bingrasp import DEMO_ENV_ID
    from dgql_envs.bingrasp._robosuite import mujoco, robosuite

    if num_demos < 1:
        raise ValueError(f"num_demos must be >= 1, got {num_demos}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if target not in EXPERT_TARGETS:
        raise ValueError(f"target must be one of {EXPERT_TARGETS}, got {target!r}")
    noise = noise if noise is not None and noise.active else None
    env = BinGraspEnv(observation="state", time_limit=time_limit, arm_drive=arm_drive)
    env_kwargs = {"time_limit": time_limit, "arm_drive": arm_drive}
    extras = {
        "model_sha256": model_fingerprint(env),
        "robosuite_version": robosuite.__version__,
        "mujoco_version": mujoco.__version__,
        "initial_state": "mj_getState(mjSTATE_INTEGRATION)",
        **({} if noise is None else noise.describe()),
        **({} if target == "clearance" else {"expert_target": target}),
    }

    def demo_set(demos: list[Demo] | tuple[Demo, ...], next_seed: int) -> DemoSet:
        tried = next_seed - seed
        return DemoSet(
            env_id=DEMO_ENV_ID,
            env_kwargs=env_kwargs,
            demos=tuple(demos),
            package_version=dgql_envs.__version__,
            extras={**extras, "first_seed": str(seed), "scenes_tried": str(tried),
                    "expert_success_rate": f"{len(demos) / tried:.4f}"},  # fmt: skip
            dynamics_version=env.dynamics_version,
        )

    chunks = Path(chunk_dir) if chunk_dir is not None else None
    demos: list[Demo] = []
    next_seed = seed
    if chunks is not None:
        demos, next_seed = _load_chunks(chunks, seed, env_kwargs, extras)
    try:
        _record_into(demos, num_demos, next_seed, env, noise, target, progress,
                     None if chunks is None
                     else lambda batch, first, end: _save_chunk(chunks, batch, first, end, demo_set),
                     chunk_size)  # fmt: skip
    finally:
        env.close()
    demos = demos[:num_demos]
    return demo_set(demos, demos[-1].reset_seed + 1)


def _record_into(
    demos: list[Demo],
    num_demos: int,
    next_seed: int,
    env: BinGraspEnv,
    noise: ExecutionNoise | None,
    target: str,
    progress: bool,
    save_chunk: Callable[[list[Demo], int, int], None] | None,
    chunk_size: int,
) -> None:
    """Append successful demos from scenes ``next_seed, ...`` until ``demos`` holds ``num_demos``."""
    from tqdm import tqdm

    first_tried, first_count = next_seed, len(demos)
    chunk_start = next_seed  # the first scene the pending chunk tried (it may have failed)
    pending: list[Demo] = []
    with tqdm(total=num_demos, initial=min(len(demos), num_demos), desc="BinGrasp expert demos", unit="demo",
              disable=not progress) as bar:  # fmt: skip
        while len(demos) < num_demos:
            reset_seed = next_seed
            next_seed += 1
            episode = record_expert_episode(env, reset_seed, noise, target)
            if not episode.success:
                continue
            demo = Demo(
                actions=episode.actions,
                rewards=episode.rewards,
                success=True,
                reset_seed=reset_seed,
                initial_state=episode.initial_state,
                expert_actions=None if noise is None else episode.expert_actions,
            )
            demos.append(demo)
            pending.append(demo)
            if save_chunk is not None and (len(pending) == chunk_size or len(demos) == num_demos):
                save_chunk(pending, chunk_start, next_seed)
                pending, chunk_start = [], next_seed
            bar.update(1)
            bar.set_postfix(success_rate=f"{(len(demos) - first_count) / (next_seed - first_tried):.3f}")


def _save_chunk(
    folder: Path, demos: list[Demo], first: int, next_seed: int, make_set: Callable[..., DemoSet]
) -> None:
    """Save ``demos`` (of scenes ``first`` to ``next_seed - 1``) as the next chunk of ``folder``.

    Its ``extras`` say which scenes it tried, so that a resumed recording goes on at ``next_seed``.
    """
    index = len(sorted(folder.glob("chunk_*.npz"))) if folder.is_dir() else 0
    chunk = make_set(demos, next_seed)
    chunk = DemoSet(chunk.env_id, chunk.env_kwargs, chunk.demos, chunk.package_version,
                    {**chunk.extras, "chunk_first_seed": str(first), "chunk_next_seed": str(next_seed),
                     "scenes_tried": str(next_seed - first),
                     "expert_success_rate": f"{len(demos) / (next_seed - first):.4f}"},
                    chunk.dynamics_version)  # fmt: skip
    save_demos(chunk, folder / _CHUNK_NAME.format(index))


def _load_chunks(
    folder: Path, seed: int, env_kwargs: dict[str, object], extras: dict[str, str]
) -> tuple[list[Demo], int]:
    """The demos of the chunks already in ``folder``, and the scene seed to go on from."""
    demos: list[Demo] = []
    next_seed = seed
    paths = sorted(folder.glob("chunk_*.npz")) if folder.is_dir() else []
    for index, path in enumerate(paths):
        if path.name != _CHUNK_NAME.format(index):
            raise ValueError(f"{folder} has chunk files out of sequence ({path.name} is number {index}); "
                             "give a folder of one recording")  # fmt: skip
        chunk = load_demos(path)
        keys = {*extras, *(key for key in chunk.extras if key.startswith("execution_noise") or key == "expert_target")}
        recorded = {key: chunk.extras.get(key) for key in keys}
        if dict(chunk.env_kwargs) != env_kwargs or recorded != extras or chunk.extras.get("first_seed") != str(seed):
            raise ValueError(
                f"{path} belongs to another recording (its env kwargs {dict(chunk.env_kwargs)}, first seed "
                f"{chunk.extras.get('first_seed')}, noise and versions differ from this one's); "
                "give another chunk folder or delete it"
            )
        if chunk.extras.get("chunk_first_seed") != str(next_seed):
            raise ValueError(
                f"{path} starts at scene {chunk.extras.get('chunk_first_seed')}, but the chunks before it end "
                f"at {next_seed}: the folder is not one recording"
            )
        demos.extend(chunk.demos)
        next_seed = int(chunk.extras["chunk_next_seed"])
    return demos, next_seed
