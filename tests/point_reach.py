"""A tiny continuous-control task for the algorithm tests: move a point to the origin.

Registered as ``DGQLTest/PointReach-v0`` when imported. Small enough that QT-Opt, CQL and AWAC
learn it in a few hundred to a few thousand steps on one CPU core.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import dgql_envs
from dgql_envs.demos import Demo, DemoSet

ENV_ID = "DGQLTest/PointReach-v0"
IMAGE_ENV_ID = "DGQLTest/PointReachImage-v0"


class PointReachEnv(gym.Env[np.ndarray, np.ndarray]):
    """A point on ``[-1, 1]`` moved by ``0.25 * action`` per step; reward ``-|x|`` after the move.

    ## Action Space
    ``Box(-1, 1, (1,))``.

    ## Observation Space
    ``Box(-1, 1, (1,))``: the position.

    ## Starting State
    Uniform in ``[-1, -0.5] u [0.5, 1]``.

    ## Episode End
    Truncated after 10 steps (registered ``TimeLimit``); ``info["is_success"]``: ``|x| < 0.1``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    step_size = 0.25

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._x = 0.0

    def render(self) -> np.ndarray:
        image = np.zeros((8, 64, 3), dtype=np.uint8)
        image[:, int(round((self._x + 1) * 31.5))] = 255
        return image

    def _obs(self) -> tuple[np.ndarray, dict[str, Any]]:
        return np.array([self._x], dtype=np.float32), {"is_success": abs(self._x) < 0.1}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._x = float(self.np_random.uniform(0.5, 1.0) * self.np_random.choice([-1.0, 1.0]))
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        move = float(np.clip(np.asarray(action, dtype=np.float64).ravel()[0], -1.0, 1.0))
        self._x = float(np.clip(self._x + self.step_size * move, -1.0, 1.0))
        obs, info = self._obs()
        return obs, -abs(self._x), False, False, info


class PointReachImageEnv(PointReachEnv):
    """:class:`PointReachEnv` seen as a ``(36, 36, 3)`` uint8 image (a bright column at the point)."""

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode)
        self.observation_space = spaces.Box(0, 255, (36, 36, 3), np.uint8)  # type: ignore[assignment]

    def _obs(self) -> tuple[np.ndarray, dict[str, Any]]:
        image = np.zeros((36, 36, 3), dtype=np.uint8)
        image[:, int(round((self._x + 1) * 17.5))] = 255
        return image, {"is_success": abs(self._x) < 0.1}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=PointReachEnv, max_episode_steps=10)
    gym.register(IMAGE_ENV_ID, entry_point=PointReachImageEnv, max_episode_steps=10)


def controller_demos(gain: float, num_demos: int = 10, steps: int = 10, seed: int = 0) -> DemoSet:
    """Demos of the proportional controller ``a = clip(-gain * x)``: ``gain=4`` is optimal, ``0.3`` slow."""
    env = gym.make(ENV_ID)
    demos = []
    for index in range(num_demos):
        reset_seed = seed + index
        obs, _ = env.reset(seed=reset_seed)
        actions, rewards = [], []
        for _ in range(steps):
            action = np.clip(-gain * obs, -1.0, 1.0).astype(np.float32)
            obs, reward, _, _, info = env.step(action)
            actions.append(action)
            rewards.append(reward)
        demos.append(
            Demo(
                actions=np.asarray(actions, dtype=np.float32),
                rewards=np.asarray(rewards, dtype=np.float64),
                success=bool(info["is_success"]),
                reset_seed=reset_seed,
            )
        )
    return DemoSet(env_id=ENV_ID, env_kwargs={}, demos=tuple(demos), package_version=dgql_envs.__version__)


def mean_return(model: Any, episodes: int = 20, seed: int = 1000) -> float:
    """Mean undiscounted return of ``model``'s deterministic policy over ``episodes`` seeded episodes."""
    env = gym.make(ENV_ID)
    total = 0.0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
    return total / episodes


def assert_same_predictions(model: Any, loaded: Any, observations: np.ndarray) -> None:
    """``model`` and ``loaded`` give the same deterministic actions for a batch of observations."""
    expected, _ = model.predict(observations, deterministic=True)
    actual, _ = loaded.predict(observations, deterministic=True)
    np.testing.assert_array_equal(expected, actual)


def bingrasp_ids() -> list[str]:
    """The BinGrasp ids to smoke-test, or a skip if robosuite or the ids are missing."""

    import pytest

    # The package's own quiet import: headless EGL chosen before MuJoCo loads, warnings silenced.
    pytest.importorskip("dgql_envs.bingrasp._robosuite")
    ids = ["DGQL/BinGrasp-v0", "DGQL/BinGraspState-v0"]
    if any(env_id not in gym.registry for env_id in ids):
        pytest.skip("the BinGrasp ids are not registered yet")
    return ids
