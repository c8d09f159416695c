"""The gridworld base env: one class owns spaces, dynamics, rendering and the exact optimal Q."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

LEFT, UP, RIGHT, DOWN = 0, 1, 2, 3
ACTION_NAMES = ("left", "up", "right", "down")
_MOVES = np.array([(0, -1), (-1, 0), (0, 1), (1, 0)])  # (d_row, d_col) per action

WALL, FREE, START, GOAL = "#", ".", "S", "G"

_COLOURS = {
    WALL: (40, 40, 40),
    FREE: (235, 235, 235),
    START: (180, 210, 255),
    GOAL: (255, 210, 60),
}
_AGENT_COLOUR = (220, 40, 40)


class GridWorldEnv(gym.Env[np.int64, np.int64]):
    """A deterministic gridworld with a sparse goal reward (paper A.1.1).

    ## Description
    The agent walks on a grid of free cells and walls from a start cell ``S`` to a goal cell ``G``.
    Each task (line grid, rooms, maze) is a subclass that only supplies its layout.

    ## Action Space
    ``Discrete(4)``: 0 left, 1 up, 2 right, 3 down. Moving into a wall (or off the grid) leaves
    the agent where it is.

    ## Observation Space
    ``Discrete(rows * cols)``: the agent's cell as ``row * cols + col``. Wall cells never occur.
    SB3 one-hot encodes it, so an MLP Q-network is a tabular Q-function with generalisation.

    ## Starting State
    The ``S`` cell, always (seeding does not change it).

    ## Rewards
    1 on the step that enters ``G``, 0 otherwise.

    ## Episode End
    ``terminated`` when the agent reaches ``G``. ``truncated`` by the registered ``TimeLimit``
    (``max_episode_steps``: twice the number of free cells).

    ## Info
    ``is_success`` (bool): the agent is at the goal; present after every reset and step.

    ## Arguments
    ``render_mode``: ``"rgb_array"`` (16 px per cell, agent in red, goal in yellow) or ``"ansi"``.
    Subclasses add layout parameters.

    ## Exact values
    :meth:`optimal_q` and :meth:`optimal_v` give ``Q*``/``V*`` for a discount ``gamma`` by value
    iteration; :meth:`non_terminal_states` lists the cells the Q-error is averaged over;
    :attr:`transitions` is the whole (deterministic) dynamics as a ``next_state[s, a]`` table.

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array", "ansi"], "render_fps": 4}
    cell_pixels: ClassVar[int] = 16

    def __init__(self, layout: Sequence[str], render_mode: str | None = None) -> None:
        rows = {len(row) for row in layout}
        if len(layout) == 0 or len(rows) != 1:
            raise ValueError(f"a layout needs rows of equal length, got lengths {sorted(rows)}")
        grid = np.array([list(row) for row in layout])
        unknown = set(np.unique(grid)) - {WALL, FREE, START, GOAL}
        if unknown:
            raise ValueError(f"unknown layout characters {sorted(unknown)}; use # . S G")
        if (grid == START).sum() != 1 or (grid == GOAL).sum() != 1:
            raise ValueError("a layout needs exactly one start S and one goal G")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.grid = grid
        self.rows, self.cols = grid.shape
        self.start_state = self._to_state(*np.argwhere(grid == START)[0])
        self.goal_state = self._to_state(*np.argwhere(grid == GOAL)[0])
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(self.rows * self.cols)
        self.action_space = spaces.Discrete(4)
        self._next_state = self._transition_table()
        self._state = self.start_state

    # -- dynamics ---------------------------------------------------------------------------------
    def _to_state(self, row: int, col: int) -> int:
        return int(row) * self.cols + int(col)

    def _transition_table(self) -> np.ndarray:
        """``next_state[s, a]`` for every cell (walls map to themselves)."""
        table = np.tile(np.arange(self.rows * self.cols)[:, None], (1, 4))
        for row, col in np.argwhere(self.grid != WALL):
            for action, (d_row, d_col) in enumerate(_MOVES):
                r, c = row + d_row, col + d_col
                if 0 <= r < self.rows and 0 <= c < self.cols and self.grid[r, c] != WALL:
                    table[self._to_state(row, col), action] = self._to_state(r, c)
        return table

    @property
    def transitions(self) -> np.ndarray:
        """``next_state[s, a]`` for every cell and action, read-only (walls map to themselves)."""
        view = self._next_state.view()
        view.flags.writeable = False
        return view

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.int64, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.start_state
        return self.observe()

    def step(self, action: np.int64 | int) -> tuple[np.int64, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, 3], got {action!r}")
        terminated, _ = self.replay_step(action)
        obs, info = self.observe()
        return obs, float(terminated), terminated, False, info

    # -- replay protocol (see dgql_envs.wrappers) -------------------------------------------------
    def replay_step(self, action: np.int64 | int) -> tuple[bool, bool]:
        """Move without building an observation; returns ``(terminated, truncated)``."""
        self._state = int(self._next_state[self._state, int(action)])
        return self._state == self.goal_state, False

    def observe(self) -> tuple[np.int64, dict[str, Any]]:
        """The current observation and info."""
        return np.int64(self._state), {"is_success": self._state == self.goal_state}

    def capture_state(self) -> np.ndarray:
        """The exact state as a flat vector (the agent's cell)."""
        return np.array([self._state], dtype=np.float64)

    def restore_state(self, state: np.ndarray) -> None:
        """Put the agent on the cell recorded by :meth:`capture_state`."""
        cell = int(np.asarray(state).ravel()[0])
        if not 0 <= cell < self.rows * self.cols or self.grid.flat[cell] == WALL:
            raise ValueError(f"state {cell} is not a free cell of this {self.rows}x{self.cols} grid")
        self._state = cell

    # -- exact values -----------------------------------------------------------------------------
    def free_states(self) -> np.ndarray:
        """All non-wall cells, as state indices."""
        return np.flatnonzero(self.grid.ravel() != WALL)

    def non_terminal_states(self) -> np.ndarray:
        """Free cells other than the goal: where Q-error is measured."""
        free = self.free_states()
        return free[free != self.goal_state]

    def optimal_q(self, gamma: float = 0.99, tolerance: float = 1e-12) -> np.ndarray:
        """``Q*[s, a]`` for every cell by value iteration (walls and the goal hold 0)."""
        if not 0 <= gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        n = self.rows * self.cols
        reward = (self._next_state == self.goal_state).astype(np.float64)
        value = np.zeros(n)
        live = np.zeros(n, dtype=bool)
        live[self.non_terminal_states()] = True
        for _ in range(100_000):
            q = reward + gamma * value[self._next_state]
            new_value = np.where(live, q.max(axis=1), 0.0)
            if np.max(np.abs(new_value - value)) < tolerance:
                value = new_value
                break
            value = new_value
        return np.where(live[:, None], reward + gamma * value[self._next_state], 0.0)

    def optimal_v(self, gamma: float = 0.99) -> np.ndarray:
        """``V*[s] = max_a Q*[s, a]``."""
        return self.optimal_q(gamma).max(axis=1)

    def shortest_path_actions(self) -> np.ndarray:
        """A shortest action sequence from start to goal (breadth-first search, ties by action order)."""
        parent: dict[int, tuple[int, int]] = {}
        queue = deque([self.start_state])
        seen = {self.start_state}
        while queue:
            state = queue.popleft()
            if state == self.goal_state:
                break
            for action in range(4):
                nxt = int(self._next_state[state, action])
                if nxt not in seen:
                    seen.add(nxt)
                    parent[nxt] = (state, action)
                    queue.append(nxt)
        if self.goal_state not in seen:
            raise ValueError("the goal cannot be reached from the start in this layout")
        actions = []
        state = self.goal_state
        while state != self.start_state:
            state, action = parent[state]
            actions.append(action)
        return np.array(actions[::-1], dtype=np.int64)

    @property
    def default_max_episode_steps(self) -> int:
        """The time limit the registered ids use: twice the number of free cells."""
        return 2 * len(self.free_states())

    # -- rendering --------------------------------------------------------------------------------
    def render(self) -> np.ndarray | str | None:
        if self.render_mode == "ansi":
            lines = []
            for row in range(self.rows):
                chars = list(self.grid[row])
                if self._state // self.cols == row:
                    chars[self._state % self.cols] = "A"
                lines.append("".join(chars))
            return "\n".join(lines) + "\n"
        if self.render_mode == "rgb_array":
            image = np.zeros((self.rows, self.cols, 3), dtype=np.uint8)
            for char, colour in _COLOURS.items():
                image[self.grid == char] = colour
            image[self._state // self.cols, self._state % self.cols] = _AGENT_COLOUR
            return np.repeat(np.repeat(image, self.cell_pixels, axis=0), self.cell_pixels, axis=1)
        return None
