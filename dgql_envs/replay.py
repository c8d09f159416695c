"""Noisy partial replay: the stage arithmetic and the replay noise (pure, no simulator needed).

At curriculum stage ``L`` of ``K``, a demo of ``T`` actions is replayed for its first
``replay_length(T, L, K) = floor(T * L / K)`` actions (paper, section 3.2). Stage ``K - 1``
starts closest to the goal, stage ``0`` replays nothing: the episode starts from the demo's
initial state, which is a true start of the task.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces


def finite_number(name: str, value: Any, low: float | None = None, high: float | None = None) -> float:
    """``value`` as a float if it is a finite real number in ``[low, high]``; raise ``ValueError`` otherwise.

    NaN and infinities are rejected by name: a NaN noise would silently act as no noise.

    >>> finite_number("replay_noise", 0.1, low=0.0)
    0.1
    >>> finite_number("replay_noise", float("nan"), low=0.0)
    Traceback (most recent call last):
    ...
    ValueError: replay_noise must be a finite number >= 0.0, got nan
    """
    bounds = ""
    if low is not None and high is not None:
        bounds = f" in [{low}, {high}]"
    elif low is not None:
        bounds = f" >= {low}"
    elif high is not None:
        bounds = f" <= {high}"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number{bounds}, got {type(value).__name__} {value!r}")
    number = float(value)
    if not math.isfinite(number) or (low is not None and number < low) or (high is not None and number > high):
        raise ValueError(f"{name} must be a finite number{bounds}, got {value!r}")
    return number


def positive_int(name: str, value: Any) -> int:
    """``value`` as an int if it is an integer >= 1 (a whole float such as ``40.0`` counts); else ``ValueError``.

    >>> positive_int("max_episode_steps", 40.0)
    40
    """
    whole_float = isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer()
    if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) or whole_float) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def validate_stage(stage: int, num_stages: int) -> int:
    """Return ``stage`` as an int if ``0 <= stage < num_stages``; raise ``ValueError`` otherwise."""
    if isinstance(num_stages, bool) or not isinstance(num_stages, (int, np.integer)) or num_stages < 1:
        raise ValueError(f"num_stages must be an integer >= 1, got {num_stages!r}")
    if isinstance(stage, bool) or not isinstance(stage, (int, np.integer)):
        raise TypeError(f"curriculum stage must be an integer, got {type(stage).__name__} {stage!r}")
    if not 0 <= stage < num_stages:
        raise ValueError(
            f"curriculum stage {stage} is out of range: with num_stages={num_stages} it must be in "
            f"[0, {num_stages - 1}] (0 = start of the demo, {num_stages - 1} = closest to the goal)"
        )
    return int(stage)


def replay_length(demo_length: int, stage: int, num_stages: int) -> int:
    """Number of demo actions replayed at ``stage`` of ``num_stages``: ``floor(T * L / K)``.

    >>> replay_length(19, 19, 20), replay_length(19, 10, 20), replay_length(19, 0, 20)
    (18, 9, 0)
    """
    stage = validate_stage(stage, num_stages)
    if demo_length < 0:
        raise ValueError(f"demo_length must be >= 0, got {demo_length}")
    return (int(demo_length) * stage) // int(num_stages)


def default_num_stages(demo_lengths: Sequence[int] | np.ndarray) -> int:
    """The paper's choice of K: one more than the (longest) demo, so each stage moves one step back.

    With shortest-path demos on a gridworld this is the shortest path length + 1 (paper A.1.1).
    """
    if len(demo_lengths) == 0:
        raise ValueError("default_num_stages needs at least one demo length")
    return int(np.max(demo_lengths)) + 1


def noisy_action(
    action: np.ndarray | int, action_space: spaces.Space, noise: float, rng: np.random.Generator
) -> np.ndarray | int:
    """The action ``a + eps`` that a noisy replay executes in place of the demo action ``a``.

    Args:
        action: the demo action.
        action_space: ``Discrete`` (``noise`` is the chance of a uniformly random action instead)
            or ``Box`` (``noise`` is the std of Gaussian noise added per dimension, then clipped
            to the bounds).
        noise: the noise level, >= 0; 0 returns the demo action unchanged.
        rng: the generator every random draw comes from.
    """
    noise = finite_number("replay noise", noise, low=0.0)
    if isinstance(action_space, spaces.Discrete):
        # Draw both numbers every step so the random stream does not depend on the outcome.
        flip, random_action = rng.random(), int(action_space.start) + int(rng.integers(action_space.n))
        return random_action if flip < noise else int(action)
    if isinstance(action_space, spaces.Box):
        action = np.asarray(action, dtype=action_space.dtype)
        if noise == 0:
            return action.copy()
        perturbed = action + rng.normal(0.0, noise, size=action.shape)
        return np.clip(perturbed, action_space.low, action_space.high).astype(action_space.dtype)
    raise TypeError(f"noisy replay supports Discrete and Box action spaces, not {type(action_space).__name__}")
