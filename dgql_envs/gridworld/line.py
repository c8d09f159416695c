"""The paper's "line grid" (Figure 3, left): a one-cell-wide corridor, start at one end, goal at the other."""

from __future__ import annotations

from dgql_envs.gridworld.base import GridWorldEnv


def line_layout(length: int) -> list[str]:
    """A corridor of ``length`` free cells: ``S`` at the left end, ``G`` at the right end."""
    if not isinstance(length, int) or length < 2:
        raise ValueError(f"a line grid needs length >= 2 (start and goal), got {length!r}")
    return ["#" * (length + 2), "#S" + "." * (length - 2) + "G#", "#" * (length + 2)]


class LineGridEnv(GridWorldEnv):
    """A corridor of ``length`` cells; the shortest path is ``length - 1`` steps right.

    Exploring it at random is a 1-d random walk (up and down bump into walls), so the chance of
    reaching the goal within the time limit falls off fast with ``length``; the value of the start
    is ``gamma ** (length - 2)``.

    Arguments:
        length: number of free cells, >= 2 (default 20). ``DGQL/LineGrid-v0`` has a time limit of
            40 steps (twice the cells of the default); pass ``max_episode_steps=2 * length`` to
            ``gym.make`` when changing ``length``.
        render_mode: see :class:`GridWorldEnv`.
    """

    def __init__(self, length: int = 20, render_mode: str | None = None) -> None:
        super().__init__(line_layout(length), render_mode=render_mode)
        self.length = length
