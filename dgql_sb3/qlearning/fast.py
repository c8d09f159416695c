"""Tabular Q-learning on a gridworld's transition table: :class:`~dgql_sb3.QLearning`'s loop, step for step.

:func:`q_learning_on_table` makes the same transitions, the same updates and the same random draws
as ``QLearning("TabularPolicy", gym.make(env_id), seed=seed).learn(...)`` on a
:class:`~dgql_envs.gridworld.GridWorldEnv`, but walks ``next_state[s, a]`` with plain Python floats
instead of stepping a gymnasium env through SB3's ``VecEnv``, ``Monitor`` and callbacks, so the
same seed gives the same Q-table, bit for bit (``tests/test_fast_qlearning.py`` checks it against
the reference), about 50 times faster. The value-propagation study runs its never-solving
Q-learning baselines (200,000 steps each) through it.

What makes it the same run:

- **Random draws.** ``QLearning._explore`` draws, at every step and in this order, one uniform key
  per action (greedy ties go to the largest key), one random action (``integers``) and one uniform
  (explore when it is below epsilon). :func:`exploration_draws` makes the same numbers in bulk from
  the generator's raw 64-bit stream, as NumPy's PCG64 makes them: a double is the top 53 bits of one
  output; a bounded integer with a power-of-two range uses one 32-bit half, the low half of a fresh
  output first and its high half at the next call. :func:`exploration_draws` checks this against the
  generator's own methods once per process and raises if the two disagree; other bit generators and
  action counts fall back to calling the methods one step at a time.
- **Dynamics.** A step moves to ``next_state[s, a]``, gives reward 1 and terminates on the goal,
  and truncates after ``max_episode_steps`` steps (gymnasium's ``TimeLimit``); a terminated step
  does not bootstrap, a truncated one bootstraps from its last state (SB3's
  ``TimeLimit.truncated``); the next episode starts at ``start_state``.
- **Order.** As in ``QLearning.learn``, epsilon is set from the progress before the step, and
  ``callback`` (SB3's ``on_step``) sees the table *before* the step's update and can stop the run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

#: The generator's raw outputs per double (``Generator.random``): the top 53 bits of one 64-bit output.
_DOUBLE_SCALE = 1.0 / 9007199254740992.0


@dataclass
class TableRun:
    """The result of :func:`q_learning_on_table`.

    Attributes:
        q_table: the learned ``Q[s, a]``, ``(n_states, n_actions)`` float64.
        num_timesteps: env steps made (as ``QLearning.num_timesteps``: the step the callback stopped counts).
        episodes: episodes finished.
        stopped: the callback stopped the run before ``total_timesteps``.
    """

    q_table: np.ndarray
    num_timesteps: int
    episodes: int
    stopped: bool


Draws = tuple[list[list[float]], list[int], list[float]]
"""Per step: the tie-breaking keys (one per action), the random action, the uniform that decides exploration."""


def _draws_by_methods(rng: np.random.Generator, n_steps: int, n_actions: int) -> Draws:
    """``n_steps`` steps of ``QLearning._explore``'s draws, made by the generator's own methods (the reference)."""
    keys, actions, uniforms = [], [], []
    for _ in range(n_steps):
        keys.append(rng.random((1, n_actions))[0].tolist())
        actions.append(int(rng.integers(n_actions, size=1)[0]))
        uniforms.append(float(rng.random(1)[0]))
    return keys, actions, uniforms


def _draws_from_raw(rng: np.random.Generator, n_steps: int, n_actions: int) -> Draws:
    """The same numbers as :func:`_draws_by_methods` from PCG64's raw stream, in bulk (see the module docstring)."""
    bit_generator = rng.bit_generator
    state = bit_generator.state
    buffered = bool(state["has_uint32"])
    # Step i takes a fresh output for its integer when no 32-bit half is buffered (every other step).
    fresh = (np.arange(n_steps) + buffered) % 2 == 0
    per_step = n_actions + 1 + fresh.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(per_step)[:-1]])
    raw = bit_generator.random_raw(int(per_step.sum()))
    doubles = (raw >> np.uint64(11)).astype(np.float64) * _DOUBLE_SCALE
    keys = doubles[starts[:, None] + np.arange(n_actions)]
    uniforms = doubles[starts + per_step - 1]
    # The 32-bit halves: a fresh step uses the low half of its output, the next step the high half of it.
    own = raw[np.where(fresh, starts + n_actions, 0)]
    halves = np.where(fresh, own & np.uint64(0xFFFFFFFF), np.uint64(0))
    high = own >> np.uint64(32)
    previous_high = np.concatenate([[np.uint64(state["uinteger"])], high[:-1]])
    halves = np.where(fresh, halves, previous_high)
    last_high = int(high[-1] if fresh[-1] else previous_high[-1])
    # Lemire's bounded integer: (u32 * n) >> 32; with n a power of two it never rejects.
    actions = (halves * np.uint64(n_actions)) >> np.uint64(32)
    # Leave the generator as the methods would: a high half buffered after a fresh last step (the
    # last half used stays in ``uinteger`` either way).
    bit_generator.state = {**bit_generator.state, "has_uint32": int(fresh[-1]), "uinteger": last_high}
    return keys.tolist(), actions.astype(np.int64).tolist(), uniforms.tolist()


@cache
def _raw_decoding_matches_numpy(n_actions: int) -> bool:
    """Whether :func:`_draws_from_raw` reproduces the generator's methods here (this NumPy), for both buffer states."""
    for seed, warm_up in ((12345, 0), (54321, 1)):
        reference, fast = np.random.default_rng(seed), np.random.default_rng(seed)
        reference.integers(2, size=warm_up)
        fast.integers(2, size=warm_up)
        if _draws_by_methods(reference, 7, n_actions) != _draws_from_raw(fast, 7, n_actions):
            return False
        if reference.bit_generator.state != fast.bit_generator.state:
            return False
    return True


def exploration_draws(rng: np.random.Generator, n_steps: int, n_actions: int) -> Draws:
    """``n_steps`` steps of ``QLearning._explore``'s random draws, in the order it makes them.

    Args:
        rng: the generator (``QLearning``'s ``default_rng(seed)``); advanced exactly as the
            per-step calls would advance it.
        n_steps: steps to draw for.
        n_actions: number of actions.

    Returns:
        Per step: the tie-breaking keys (one per action), the random action and the uniform that
        decides exploration.

    Raises:
        RuntimeError: the bulk decoding of PCG64's stream does not reproduce this NumPy's methods.
    """
    if n_steps <= 0:
        return [], [], []
    power_of_two = n_actions > 0 and n_actions & (n_actions - 1) == 0
    if not (isinstance(rng.bit_generator, np.random.PCG64) and power_of_two):
        return _draws_by_methods(rng, n_steps, n_actions)
    if not _raw_decoding_matches_numpy(n_actions):
        raise RuntimeError(
            f"NumPy {np.__version__}'s PCG64 no longer draws as dgql_sb3.qlearning.fast decodes it; "
            "run the reference (dgql_sb3.QLearning) instead"
        )
    return _draws_from_raw(rng, n_steps, n_actions)


def q_learning_on_table(
    next_state: np.ndarray,
    start_state: int,
    goal_state: int,
    max_episode_steps: int,
    total_timesteps: int,
    *,
    learning_rate: float | Schedule = 0.5,
    gamma: float = 0.99,
    initial_value: float = 0.0,
    exploration_fraction: float = 0.0,
    exploration_initial_eps: float = 0.1,
    exploration_final_eps: float = 0.1,
    seed: int | None = None,
    callback: Callable[[int, np.ndarray], bool] | None = None,
    callback_every: int = 1,
) -> TableRun:
    """Watkins' Q-learning on a deterministic gridworld, the same run as ``QLearning(...).learn(total_timesteps)``.

    Args:
        next_state: ``next_state[s, a]``, ``(n_states, n_actions)`` ints (``GridWorldEnv.transitions``).
        start_state: where every episode starts.
        goal_state: the terminal cell; entering it gives reward 1.
        max_episode_steps: the time limit (truncation) of an episode.
        total_timesteps: env steps to make.
        learning_rate: alpha, a float or a schedule of the progress remaining (as ``QLearning``).
        gamma: discount factor.
        initial_value: every ``Q[s, a]`` before learning.
        exploration_fraction: fraction of ``total_timesteps`` over which epsilon decays linearly.
        exploration_initial_eps: epsilon at the start.
        exploration_final_eps: epsilon at the end of the decay and after it.
        seed: seed of the exploration generator (``QLearning``'s ``seed``).
        callback: ``callback(num_timesteps, q_table)`` after every ``callback_every``-th step, before
            that step's update (SB3's ``on_step``); returning False stops the run there. ``q_table``
            is a copy.
        callback_every: steps between callback calls.

    Returns:
        The table and counts (:class:`TableRun`).

    Raises:
        ValueError: for arguments ``QLearning`` rejects too, or a table that does not match the states.
    """
    table_of_next = np.asarray(next_state)
    if table_of_next.ndim != 2 or not np.issubdtype(table_of_next.dtype, np.integer):
        raise ValueError(f"next_state must be an (n_states, n_actions) integer table, got {table_of_next.dtype} "
                         f"of shape {table_of_next.shape}")  # fmt: skip
    n_states, n_actions = table_of_next.shape
    if not (0 <= start_state < n_states and 0 <= goal_state < n_states):
        raise ValueError(f"start_state and goal_state must be in [0, {n_states - 1}], got {start_state}, {goal_state}")
    if not 0 <= gamma < 1:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    if max_episode_steps < 1 or callback_every < 1:
        raise ValueError(f"max_episode_steps and callback_every must be >= 1, got {max_episode_steps}, "
                         f"{callback_every}")  # fmt: skip
    lr_schedule = FloatSchedule(learning_rate)
    epsilon_schedule: Schedule = (
        LinearSchedule(exploration_initial_eps, exploration_final_eps, exploration_fraction)
        if exploration_fraction > 0
        else ConstantSchedule(exploration_final_eps)
    )
    constant_rates = not callable(learning_rate) and exploration_fraction == 0
    alpha, epsilon = float(lr_schedule(1.0)), float(epsilon_schedule(1.0))
    moves = table_of_next.tolist()
    q = [[float(initial_value)] * n_actions for _ in range(n_states)]
    rng = np.random.default_rng(seed)
    state, episode_steps, episodes, t = int(start_state), 0, 0, 0
    stopped = False
    chunk = 20_000  # steps of random draws made at a time
    while t < total_timesteps and not stopped:
        keys, random_actions, uniforms = exploration_draws(rng, min(chunk, total_timesteps - t), n_actions)
        for step_keys, random_action, uniform in zip(keys, random_actions, uniforms):
            if not constant_rates:
                progress = 1.0 - float(t) / float(total_timesteps)
                alpha, epsilon = float(lr_schedule(progress)), float(epsilon_schedule(progress))
            row = q[state]
            if uniform < epsilon:
                action = random_action
            else:  # greedy, ties to the largest key (the first of equal keys, as np.argmax)
                best = max(row)
                action, best_key = 0, -1.0
                for a in range(n_actions):
                    if row[a] == best and step_keys[a] > best_key:
                        action, best_key = a, step_keys[a]
            new_state = moves[state][action]
            episode_steps += 1
            t += 1
            terminated = new_state == goal_state
            truncated = episode_steps >= max_episode_steps
            if callback is not None and t % callback_every == 0 and not callback(t, np.array(q)):
                stopped = True
                break
            bootstrap = gamma * max(q[new_state]) if not terminated else 0.0
            target = (1.0 if terminated else 0.0) + bootstrap
            row[action] += alpha * (target - row[action])
            if terminated or truncated:
                episodes += 1
                state, episode_steps = int(start_state), 0
            else:
                state = new_state
    return TableRun(np.array(q, dtype=np.float64), t, episodes, stopped)


def greedy_reaches_goal(
    q_table: np.ndarray, next_state: np.ndarray, start_state: int, goal_state: int, max_episode_steps: int
) -> bool:
    """Whether the greedy policy (ties to the lowest action, as ``predict(deterministic=True)``) reaches the goal.

    The gridworlds and greedy policies are deterministic, so one episode is the success rate.
    """
    greedy = np.asarray(q_table).argmax(axis=1)
    state = int(start_state)
    for _ in range(max_episode_steps):
        state = int(next_state[state, greedy[state]])
        if state == goal_state:
            return True
    return False
