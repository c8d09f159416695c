"""Two rooms joined by a doorway: the agent must find the gap in the wall."""

from __future__ import annotations

from dgql_envs.gridworld.base import GridWorldEnv

ROOMS_LAYOUT = (
    "###########",
    "#S...#....#",
    "#....#....#",
    "#.........#",
    "#....#....#",
    "#....#...G#",
    "###########",
)


class RoomsGridEnv(GridWorldEnv):
    """Two 5x4 rooms with a one-cell doorway; shortest path 12 steps, 41 free cells.

    Arguments:
        render_mode: see :class:`GridWorldEnv`.
    """

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(ROOMS_LAYOUT, render_mode=render_mode)
