"""Gridworlds with exact optimal values, for value-propagation studies (paper A.1.1)."""

from dgql_envs.gridworld.base import ACTION_NAMES, DOWN, LEFT, RIGHT, UP, GridWorldEnv
from dgql_envs.gridworld.line import LineGridEnv, line_layout
from dgql_envs.gridworld.maze import MazeGridEnv
from dgql_envs.gridworld.rooms import RoomsGridEnv

__all__ = [
    "ACTION_NAMES",
    "DOWN",
    "LEFT",
    "RIGHT",
    "UP",
    "GridWorldEnv",
    "LineGridEnv",
    "MazeGridEnv",
    "RoomsGridEnv",
    "line_layout",
]
