"""A maze with dead ends: the hardest layout, with the longest shortest path."""

from __future__ import annotations

from dgql_envs.gridworld.base import GridWorldEnv

MAZE_LAYOUT = (
    "#############",
    "#S#.......#.#",
    "#.#.#####.#.#",
    "#.#.#...#...#",
    "#.#.#.#.###.#",
    "#...#.#.....#",
    "#####.#####.#",
    "#.....#...#.#",
    "#.#####.#.#.#",
    "#.......#..G#",
    "#############",
)


class MazeGridEnv(GridWorldEnv):
    """An 11x9 maze with dead ends.

    Arguments:
        render_mode: see :class:`GridWorldEnv`.
    """

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(MAZE_LAYOUT, render_mode=render_mode)
