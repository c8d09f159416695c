"""Reset and step streams of the curriculum wrappers, compared with ones recorded before a refactor.

``tests/data/reset_streams.json`` holds, per scenario, every reset's observation, info and state
and a few steps after it, as recorded by this module (``python -m tests.test_reset_streams``
rewrites it; do so only for a deliberate change of behaviour, and say so). A refactor of the reset
loop must reproduce them bit for bit: the same random draws in the same order.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs
from dgql_envs import Demo, DemoSet, make_replay_env
from dgql_envs.guide import GuidePolicyCurriculum, make_guide_env
from dgql_envs.wrappers import DemoReplayCurriculum, ReplaySettings
from tests.point_reach import ENV_ID, controller_demos

GOLDEN = Path(__file__).with_name("data") / "reset_streams.json"


def _plain(value: Any) -> Any:
    """JSON-ready: numpy scalars and arrays as Python numbers and lists (floats round-trip exactly)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _frozen_lake_demos() -> DemoSet:
    env = gym.make("FrozenLake-v1", is_slippery=False)
    env.reset(seed=0)
    actions = np.array([2, 2, 1, 1, 1, 2])
    rewards = [float(env.step(a)[1]) for a in actions]
    demo = Demo(actions=actions, rewards=np.array(rewards), success=True, reset_seed=0)
    return DemoSet("FrozenLake-v1", {"is_slippery": True}, (demo,), dgql_envs.__version__)


class _RightThenDown:
    """A deterministic guide for FrozenLake: right along the top row, then down."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.int64(2 if int(obs) % 4 < 2 else 1), None


class _Down:
    """A guide that walks down the first column of FrozenLake, into the hole at 12."""

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.int64(1), None


def _unlimited(env_id: str, **kwargs: Any) -> gym.Env[Any, Any]:
    return gym.make(gym.spec(env_id), max_episode_steps=None, **kwargs)


def _stream(env: gym.Env[Any, Any], action: Callable[[int], Any], resets: int, stage_change: int | None = None,
            steps: int = 3) -> list[Any]:  # fmt: skip
    records = []
    for episode in range(resets):
        if stage_change is not None and episode == resets // 2:
            env.get_wrapper_attr("set_curriculum_stage")(stage_change)
        obs, info = env.reset(seed=0 if episode == 0 else None)
        state = getattr(env.unwrapped, "capture_state", lambda: None)()
        after = []
        for step in range(steps):
            obs_next, reward, terminated, truncated, _ = env.step(action(step))
            after.append([obs_next, reward, terminated, truncated])
            if terminated or truncated:
                break
        records.append({"obs": obs, "info": info, "state": state, "steps": after})
    env.close()
    return _plain(records)


def _scenarios() -> dict[str, Callable[[], list[Any]]]:
    frozen = _frozen_lake_demos()
    point = controller_demos(gain=4.0, num_demos=3)
    return {
        "line_noise": lambda: _stream(gym.make("DGQL/LineGridReplay-v0", replay_noise=0.3), lambda _: 2, 15, 10),
        "line_pool": lambda: _stream(
            gym.make("DGQL/LineGridReplay-v0", replay_noise=0.3, start_pool_size=3, fresh_replay_share=0.3),
            lambda _: 0, 20, 12,
        ),
        "frozen_slippery": lambda: _stream(
            make_replay_env(
                "FrozenLake-v1", frozen, ReplaySettings(curriculum_stage=5, replay_noise=0.4), is_slippery=True
            ),
            lambda step: [2, 1, 1][step], 20,
        ),
        "point_box": lambda: _stream(
            make_replay_env(ENV_ID, point, ReplaySettings(replay_noise=0.2)),
            lambda _: np.array([0.1], np.float32), 10, 3,
        ),
        "frozen_fallback": lambda: _stream(
            gym.wrappers.TimeLimit(
                DemoReplayCurriculum(
                    _unlimited("FrozenLake-v1", is_slippery=True), frozen,
                    ReplaySettings(curriculum_stage=6, replay_noise=0.9, max_replay_attempts=2),
                    env_id="FrozenLake-v1", env_kwargs={"is_slippery": True},
                ),
                max_episode_steps=100,
            ),
            lambda step: [2, 1, 1][step], 20,
        ),
        "guide_fallback": lambda: _stream(
            GuidePolicyCurriculum(
                _unlimited("FrozenLake-v1", is_slippery=True), _Down(), guide_horizon=6, curriculum_stage=6,
                num_stages=7, max_guide_attempts=2,
            ),
            lambda step: [2, 1, 1][step], 20,
        ),
        "guide_frozen": lambda: _stream(
            make_guide_env("FrozenLake-v1", _RightThenDown(), guide_horizon=6, is_slippery=True, curriculum_stage=5),
            lambda step: [2, 1, 1][step], 20, 2,
        ),
    }


def record() -> None:
    """Rewrite the golden streams from the current code."""
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps({name: make() for name, make in _scenarios().items()}, indent=0) + "\n")


@pytest.mark.parametrize("name", sorted(_scenarios()))
def test_reset_streams_are_the_recorded_ones(name: str) -> None:
    golden = json.loads(GOLDEN.read_text())[name]
    assert _scenarios()[name]() == golden


if __name__ == "__main__":
    record()
