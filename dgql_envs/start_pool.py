"""Start-state reuse: keep the states that noisy replays reached and restore them instead of replaying.

At the top curriculum stages an episode may last one or two agent steps while its reset replays
dozens of demo actions, so replay dominates the cost of training. With ``start_pool_size > 0``
:class:`dgql_envs.wrappers.DemoReplayCurriculum` keeps the exact states (``capture_state()``)
reached by its noisy replays at the current stage in a :class:`StartPool` and, once the pool is
full, starts an episode from a uniformly drawn pooled state (``restore_state()``) with probability
``1 - fresh_replay_share`` instead of replaying again. The starts drawn are the same distribution a
fresh replay samples from (every pooled state *is* a noisy replay's end state); the pool only
reuses them. The pool is emptied whenever the stage changes.

This is opt-in: the default (``start_pool_size=0``) is the paper's one fresh noisy replay per reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PooledStart:
    """A start reached by a noisy replay: its exact state and the demo it came from."""

    state: np.ndarray
    demo_index: int


def validate_pool_settings(start_pool_size: int, fresh_replay_share: float) -> tuple[int, float]:
    """Return the settings as ``(int, float)``; raise ``ValueError`` naming the valid range otherwise.

    >>> validate_pool_settings(64, 0.25)
    (64, 0.25)
    """
    if isinstance(start_pool_size, bool) or not isinstance(start_pool_size, (int, np.integer)) or start_pool_size < 0:
        raise ValueError(f"start_pool_size must be an integer >= 0 (0 = no reuse), got {start_pool_size!r}")
    if (
        isinstance(fresh_replay_share, bool)
        or not isinstance(fresh_replay_share, (int, float, np.floating))
        or not math.isfinite(fresh_replay_share)
        or not 0.0 <= fresh_replay_share <= 1.0
    ):
        raise ValueError(f"fresh_replay_share must be a number in [0, 1], got {fresh_replay_share!r}")
    return int(start_pool_size), float(fresh_replay_share)


class StartPool:
    """A fixed-size pool of replay end states (first in, first out once full).

    Args:
        capacity: the most states kept, >= 1.
        fresh_replay_share: once the pool is full, the chance that a reset replays afresh (its end
            state then replaces the oldest pooled one) instead of restoring a pooled state.

    Example:
        >>> pool = StartPool(capacity=2, fresh_replay_share=0.0)
        >>> rng = np.random.default_rng(0)
        >>> pool.wants_fresh_replay(rng)  # not full yet: always replay
        True
        >>> pool.add(np.array([1.0]), demo_index=0); pool.add(np.array([2.0]), demo_index=1)
        >>> pool.wants_fresh_replay(rng), len(pool)
        (False, 2)
    """

    def __init__(self, capacity: int, fresh_replay_share: float) -> None:
        capacity, fresh_replay_share = validate_pool_settings(capacity, fresh_replay_share)
        if capacity < 1:
            raise ValueError(f"a StartPool needs capacity >= 1, got {capacity}")
        self.capacity = capacity
        self.fresh_replay_share = fresh_replay_share
        self._starts: list[PooledStart] = []
        self._next = 0  # the slot the next added state overwrites once the pool is full

    def __len__(self) -> int:
        return len(self._starts)

    def clear(self) -> None:
        """Forget every pooled state (the wrapper does this on a stage change)."""
        self._starts.clear()
        self._next = 0

    def wants_fresh_replay(self, rng: np.random.Generator) -> bool:
        """Whether the next reset replays afresh: always until the pool is full, then by chance."""
        if len(self._starts) < self.capacity:
            return True
        return bool(rng.random() < self.fresh_replay_share)

    def add(self, state: np.ndarray, demo_index: int) -> None:
        """Keep a replay's end state (a copy), replacing the oldest one when full."""
        start = PooledStart(np.array(state, copy=True), int(demo_index))
        if len(self._starts) < self.capacity:
            self._starts.append(start)
        else:
            self._starts[self._next] = start
            self._next = (self._next + 1) % self.capacity

    def draw(self, rng: np.random.Generator) -> PooledStart:
        """A uniformly drawn pooled start; raises ``LookupError`` on an empty pool."""
        if not self._starts:
            raise LookupError("the start pool is empty: nothing to restore")
        return self._starts[int(rng.integers(len(self._starts)))]
