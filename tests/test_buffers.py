"""Demos into replay buffers: zero-noise replay through the env, checks, layouts, the demo mix."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

import dgql_envs
from dgql_envs.demos import DemoMismatchError, load_demos
from dgql_envs.shipped import resolve_demo_path
from dgql_sb3.buffers import (
    DemoMixReplayBuffer,
    DemoTransitions,
    add_demos_to_buffer,
    add_transitions,
    demo_transitions,
)
from tests.point_reach import controller_demos

LINE = "demos/linegrid.npz"


def test_replay_regenerates_the_recorded_observations_and_rewards() -> None:
    demo = load_demos(LINE)[0]
    transitions = demo_transitions(LINE)
    assert len(transitions) == len(demo) == 19
    np.testing.assert_array_equal(transitions.observations, demo.observations[:-1])
    np.testing.assert_array_equal(transitions.next_observations, demo.observations[1:])
    np.testing.assert_array_equal(transitions.rewards, demo.rewards)
    assert transitions.terminated[-1] and not transitions.terminated[:-1].any()
    assert transitions.demo_end[-1] and transitions.demo_end.sum() == 1


def test_a_demo_that_does_not_replay_is_rejected() -> None:
    demo_set = load_demos(LINE)
    wrong_rewards = dataclasses.replace(demo_set[0], rewards=demo_set[0].rewards + 1.0)
    with pytest.raises(DemoMismatchError, match="rewards"):
        demo_transitions(dataclasses.replace(demo_set, demos=(wrong_rewards,)))
    wrong_success = dataclasses.replace(demo_set[0], success=False)
    with pytest.raises(DemoMismatchError, match="success"):
        demo_transitions(dataclasses.replace(demo_set, demos=(wrong_success,)))


def test_box_actions_are_stored_scaled_and_demo_ends_as_timeouts() -> None:
    demos = controller_demos(gain=4.0, num_demos=3)
    transitions = demo_transitions(demos)
    env_space = spaces.Box(-2.0, 2.0, (1,), np.float32)  # a buffer for an env with wider bounds
    buffer = ReplayBuffer(100, spaces.Box(-1, 1, (1,), np.float32), env_space, device="cpu")
    assert add_transitions(buffer, transitions) == 30
    np.testing.assert_allclose(buffer.actions[:30, 0], transitions.actions / 2.0, atol=1e-6)
    # Point reach never terminates: each demo's last step is a time-out, so targets bootstrap.
    assert buffer.dones[:30, 0].sum() == 3 and buffer.timeouts[:30, 0].sum() == 3


def test_multi_env_buffer_rows_are_filled_and_padded() -> None:
    transitions = demo_transitions(LINE)  # 19 transitions
    buffer = ReplayBuffer(50, spaces.Discrete(60), spaces.Discrete(4), device="cpu", n_envs=2)
    add_transitions(buffer, transitions)
    assert buffer.pos == 10  # ceil(19 / 2) rows; the last row's second slot repeats the first demo step
    assert buffer.observations[9, 1, 0] == transitions.observations[0]


def test_channel_last_images_are_transposed_for_a_channel_first_buffer() -> None:
    images = np.arange(2 * 4 * 5 * 3, dtype=np.uint8).reshape(2, 4, 5, 3)
    transitions = DemoTransitions(
        images, np.zeros((2, 1), np.float32), np.zeros(2, np.float32), images, np.zeros(2, bool),
        np.array([False, True]), np.zeros(2, np.int64),
    )  # fmt: skip
    buffer = ReplayBuffer(10, spaces.Box(0, 255, (3, 4, 5), np.uint8), spaces.Box(-1, 1, (1,)), device="cpu")
    add_transitions(buffer, transitions)
    np.testing.assert_array_equal(buffer.observations[1, 0], images[1].transpose(2, 0, 1))
    wrong = ReplayBuffer(10, spaces.Box(0, 255, (3, 8, 8), np.uint8), spaces.Box(-1, 1, (1,)), device="cpu")
    with pytest.raises(ValueError, match="shape"):
        add_transitions(wrong, transitions)


def test_demo_mix_samples_the_fixed_ratio() -> None:
    obs_space, act_space = spaces.Box(-10, 10, (1,), np.float32), spaces.Box(-1, 1, (1,), np.float32)
    buffer = DemoMixReplayBuffer(100, obs_space, act_space, device="cpu", demo_ratio=0.25)
    demos = controller_demos(gain=4.0, num_demos=2)
    assert add_demos_to_buffer(buffer, demos) == 20
    assert buffer.size() == 0 and buffer.sample(8).observations.shape == (
        8,
        1,
    )  # demos only, no online data yet
    for _ in range(10):  # online observations are all 5.0, demo ones lie in [-1, 1]
        buffer.add(
            np.array([[5.0]]), np.array([[5.0]]), np.array([[0.0]]), np.array([0.0]), np.array([False]), [{}]
        )
    batch = buffer.sample(40)
    assert int((batch.observations[:, 0] == 5.0).sum()) == 30
    with pytest.raises(ValueError, match="demo_ratio"):
        DemoMixReplayBuffer(10, obs_space, act_space, demo_ratio=1.5)


def test_memory_optimised_buffers_are_refused() -> None:
    buffer = ReplayBuffer(
        50, spaces.Discrete(60), spaces.Discrete(4), device="cpu", optimize_memory_usage=True,
        handle_timeout_termination=False,
    )  # fmt: skip
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        add_transitions(buffer, demo_transitions(LINE))


def test_relative_demo_paths_resolve_to_the_shipped_sets(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert resolve_demo_path(LINE) == dgql_envs.shipped_demos("linegrid.npz")
    assert len(demo_transitions(LINE)) == 19


def test_demo_ratio_gives_the_demo_mix_buffer_and_refuses_another_class() -> None:
    from dgql_sb3 import CQLDQN
    from dgql_sb3.buffers import DemoMixReplayBuffer, demo_mix_buffer

    model = CQLDQN("MlpPolicy", "DGQL/LineGrid-v0", demos=LINE, demo_ratio=0.25, policy_kwargs={"net_arch": [8]})
    assert isinstance(model.replay_buffer, DemoMixReplayBuffer) and model.replay_buffer.demo_ratio == 0.25
    assert demo_mix_buffer(None, ReplayBuffer, {"x": 1}) == (ReplayBuffer, {"x": 1})
    with pytest.raises(ValueError, match="cannot go with replay_buffer_class=ReplayBuffer"):
        demo_mix_buffer(0.5, ReplayBuffer, None)
    with pytest.raises(ValueError, match="give it once"):
        demo_mix_buffer(0.5, None, {"demo_ratio": 0.5})
