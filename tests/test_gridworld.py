"""Gridworld dynamics, exact optimal values and rendering."""

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs  # noqa: F401  (registers the ids)
from dgql_envs.gridworld import DOWN, LEFT, RIGHT, UP, GridWorldEnv, LineGridEnv, MazeGridEnv, RoomsGridEnv

LAYOUTS = [RoomsGridEnv, LineGridEnv, MazeGridEnv]


@pytest.mark.parametrize("length", [2, 5, 20, 37])
@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_line_grid_q_star_matches_closed_form(length, gamma):
    env = LineGridEnv(length=length)
    q = env.optimal_q(gamma)
    for col in range(1, length):  # cells 1 .. length-1 are non-terminal (goal at col `length`)
        state = env._to_state(1, col)
        d = length - col  # steps to the goal
        assert q[state, RIGHT] == pytest.approx(gamma ** (d - 1))
        stay = gamma**d  # up/down bump into the corridor walls
        assert q[state, UP] == pytest.approx(stay) and q[state, DOWN] == pytest.approx(stay)
        assert q[state, LEFT] == pytest.approx(stay if col == 1 else gamma ** (d + 1))
    assert np.all(q[env.goal_state] == 0)


@pytest.mark.parametrize("env_cls", LAYOUTS)
def test_q_star_satisfies_the_bellman_optimality_equation(env_cls):
    env = env_cls()
    gamma = 0.95
    q = env.optimal_q(gamma)
    v = q.max(axis=1)
    for state in env.non_terminal_states():
        for action in range(4):
            nxt = env._next_state[state, action]
            target = 1.0 if nxt == env.goal_state else gamma * v[nxt]
            assert q[state, action] == pytest.approx(target, abs=1e-10)
    # The greedy policy of Q* reaches the goal along a shortest path.
    start_value = env.optimal_v(gamma)[env.start_state]
    assert start_value == pytest.approx(gamma ** (len(env.shortest_path_actions()) - 1))


@pytest.mark.parametrize("env_cls", LAYOUTS)
def test_shortest_path_reaches_goal_and_difficulty_rises(env_cls):
    env = env_cls()
    env.reset(seed=0)
    actions = env.shortest_path_actions()
    for i, action in enumerate(actions):
        _, reward, terminated, truncated, info = env.step(action)
        assert terminated == (i == len(actions) - 1) and not truncated
    assert reward == 1.0 and info["is_success"]
    path_lengths = [len(cls().shortest_path_actions()) for cls in LAYOUTS]
    assert path_lengths == sorted(path_lengths)


def test_walls_block_and_reward_is_sparse():
    env = LineGridEnv(length=5)
    obs, info = env.reset(seed=0)
    assert info == {"is_success": False}
    for action in (LEFT, UP, DOWN):
        new_obs, reward, terminated, truncated, _ = env.step(action)
        assert new_obs == obs and reward == 0.0 and not terminated and not truncated
    new_obs, reward, *_ = env.step(RIGHT)
    assert new_obs == obs + 1 and reward == 0.0


def test_registered_time_limit_truncates_and_is_twice_the_free_cells():
    for env_id in dgql_envs.GRIDWORLDS:
        env = gym.make(env_id)
        assert env.spec.max_episode_steps == env.unwrapped.default_max_episode_steps
    env = gym.make("DGQL/LineGrid-v0")
    env.reset(seed=0)
    for _ in range(40):
        _, _, terminated, truncated, info = env.step(LEFT)
        assert not terminated
    assert truncated and not info["is_success"]


def test_bad_layouts_and_actions_raise():
    with pytest.raises(ValueError, match="equal length"):
        GridWorldEnv(["#S#", "#G"])
    with pytest.raises(ValueError, match="exactly one start"):
        GridWorldEnv(["#SS#", "#G.#"])
    with pytest.raises(ValueError, match="unknown layout"):
        GridWorldEnv(["#SX#", "#G.#"])
    with pytest.raises(ValueError, match="length >= 2"):
        LineGridEnv(length=1)
    with pytest.raises(ValueError, match="render_mode"):
        LineGridEnv(render_mode="human")
    env = LineGridEnv()
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(4)
    with pytest.raises(ValueError, match="not a free cell"):
        env.restore_state(np.array([0.0]))  # a wall
    with pytest.raises(ValueError, match="cannot be reached"):
        GridWorldEnv(["#####", "#S#G#", "#####"]).shortest_path_actions()


def test_rgb_and_ansi_rendering():
    env = gym.make("DGQL/MazeGrid-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    base = env.unwrapped
    assert frame.shape == (base.rows * 16, base.cols * 16, 3) and frame.dtype == np.uint8
    row, col = divmod(base.start_state, base.cols)
    assert tuple(frame[row * 16 + 8, col * 16 + 8]) == (220, 40, 40)  # the agent, in red
    text = gym.make("DGQL/LineGrid-v0", render_mode="ansi", length=4, max_episode_steps=8)
    text.reset(seed=0)
    assert text.render() == "######\n#A..G#\n######\n"


def test_capture_and_restore_state_round_trip():
    env = MazeGridEnv()
    env.reset(seed=0)
    for action in env.shortest_path_actions()[:7]:
        env.step(action)
    state = env.capture_state()
    obs, _ = env.observe()
    env.reset(seed=0)
    env.restore_state(state)
    assert env.observe()[0] == obs
