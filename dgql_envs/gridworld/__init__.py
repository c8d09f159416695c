"""Gridworlds with exact optimal values, for value-propagation studies (paper A.1.1)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from dgql_envs.gridworld.base import ACTION_NAMES, DOWN, LEFT, RIGHT, UP, GridWorldEnv
from dgql_envs.gridworld.line import LineGridEnv, line_layout
from dgql_envs.gridworld.maze import MazeGridEnv
from dgql_envs.gridworld.rooms import RoomsGridEnv
from dgql_envs.wrappers import DemoSource, make_curriculum_env

#: The registered layouts: name -> (id of the plain env, class).
LAYOUTS: dict[str, tuple[str, type[GridWorldEnv]]] = {
    "rooms": ("DGQL/RoomsGrid-v0", RoomsGridEnv),
    "line": ("DGQL/LineGrid-v0", LineGridEnv),
    "maze": ("DGQL/MazeGrid-v0", MazeGridEnv),
}


def make_gridworld(
    layout: str,
    demos: DemoSource | None = None,
    shipped_demos: str | None = None,
    curriculum_stage: int | None = None,
    num_stages: int | None = None,
    replay_noise: float = 0.0,
    max_replay_attempts: int = 10,
    start_pool_size: int = 0,
    fresh_replay_share: float = 0.25,
    **env_kwargs: Any,
) -> gym.Env[Any, Any]:
    """Entry point of the gridworld ids (``"dgql_envs.gridworld:make_gridworld"``, a string, so specs serialise).

    Args:
        layout: a key of :data:`LAYOUTS`.
        demos, shipped_demos, curriculum_stage, num_stages, replay_noise, max_replay_attempts,
            start_pool_size, fresh_replay_share: see
            :func:`dgql_envs.wrappers.make_curriculum_env`.
        **env_kwargs: forwarded to the layout's class (``length`` for the line grid, ``render_mode``).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown gridworld layout {layout!r}; the layouts are {sorted(LAYOUTS)}")
    env_id, env_cls = LAYOUTS[layout]
    return make_curriculum_env(
        env_cls,
        env_id,
        demos=demos,
        shipped_demos=shipped_demos,
        curriculum_stage=curriculum_stage,
        num_stages=num_stages,
        replay_noise=replay_noise,
        max_replay_attempts=max_replay_attempts,
        start_pool_size=start_pool_size,
        fresh_replay_share=fresh_replay_share,
        **env_kwargs,
    )


__all__ = [
    "ACTION_NAMES",
    "DOWN",
    "LEFT",
    "RIGHT",
    "UP",
    "LAYOUTS",
    "GridWorldEnv",
    "LineGridEnv",
    "MazeGridEnv",
    "RoomsGridEnv",
    "line_layout",
    "make_gridworld",
]
