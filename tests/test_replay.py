"""Stage arithmetic and replay noise: pure functions, no env needed."""

import numpy as np
import pytest
from gymnasium import spaces

from dgql_envs.replay import default_num_stages, noisy_action, replay_length, validate_stage


@pytest.mark.parametrize(
    ("length", "stage", "stages", "expected"),
    [(19, 19, 20, 18), (19, 0, 20, 0), (19, 10, 20, 9), (60, 9, 10, 54), (60, 1, 10, 6), (7, 2, 3, 4), (1, 0, 1, 0)],
)
def test_replay_length_is_floor_of_t_l_over_k(length, stage, stages, expected):
    assert replay_length(length, stage, stages) == expected == (length * stage) // stages


def test_each_stage_moves_one_step_back_with_the_paper_k():
    # K = |tau| + 1: stage L replays L - 1 actions for L >= 1 ... and consecutive stages differ by one.
    length = 19
    stages = default_num_stages([length])
    assert stages == 20
    lengths = [replay_length(length, stage, stages) for stage in range(stages)]
    assert lengths[-1] == length - 1 and lengths[0] == 0
    assert np.all(np.diff(lengths) <= 1) and np.all(np.diff(lengths) >= 0)


@pytest.mark.parametrize("stage", [-1, 20, 100])
def test_out_of_range_stage_raises_with_the_valid_range(stage):
    with pytest.raises(ValueError, match=r"must be in \[0, 19\]"):
        validate_stage(stage, 20)


@pytest.mark.parametrize("stage", [1.5, "3", True, None])
def test_non_integer_stage_raises_type_error(stage):
    with pytest.raises(TypeError, match="integer"):
        validate_stage(stage, 20)


@pytest.mark.parametrize("stages", [0, -3, 2.0])
def test_bad_num_stages_raises(stages):
    with pytest.raises(ValueError, match="num_stages"):
        validate_stage(0, stages)


def test_default_num_stages_needs_a_demo():
    with pytest.raises(ValueError):
        default_num_stages([])
    assert default_num_stages([3, 10, 5]) == 11


def test_discrete_noise_zero_keeps_action_and_one_is_uniform():
    space = spaces.Discrete(4)
    rng = np.random.default_rng(0)
    assert all(noisy_action(2, space, 0.0, rng) == 2 for _ in range(100))
    draws = np.array([noisy_action(2, space, 1.0, rng) for _ in range(4000)])
    counts = np.bincount(draws, minlength=4) / len(draws)
    assert np.allclose(counts, 0.25, atol=0.03)


def test_discrete_noise_rate_matches_probability():
    space = spaces.Discrete(4)
    rng = np.random.default_rng(1)
    draws = np.array([noisy_action(0, space, 0.4, rng) for _ in range(10000)])
    # A random action is 0 a quarter of the time, so the action changes with chance 0.4 * 3/4.
    assert abs(np.mean(draws != 0) - 0.3) < 0.02


def test_discrete_noise_respects_space_start():
    space = spaces.Discrete(3, start=-1)
    rng = np.random.default_rng(2)
    draws = {noisy_action(0, space, 1.0, rng) for _ in range(300)}
    assert draws == {-1, 0, 1}


def test_box_noise_is_gaussian_and_clipped():
    space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    rng = np.random.default_rng(3)
    action = np.array([0.0, 0.95, -0.95], dtype=np.float32)
    draws = np.stack([noisy_action(action, space, 0.1, rng) for _ in range(5000)])
    assert draws.dtype == np.float32
    assert abs(draws[:, 0].std() - 0.1) < 0.01 and abs(draws[:, 0].mean()) < 0.01
    assert draws.max() <= 1.0 and draws.min() >= -1.0
    assert np.array_equal(noisy_action(action, space, 0.0, rng), action)


def test_noise_draws_come_only_from_the_given_generator():
    space = spaces.Discrete(4)
    a = [noisy_action(1, space, 0.5, np.random.default_rng(7)) for _ in range(20)]
    b = [noisy_action(1, space, 0.5, np.random.default_rng(7)) for _ in range(20)]
    assert a == b


def test_negative_noise_and_unsupported_space_raise():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=">= 0"):
        noisy_action(0, spaces.Discrete(2), -0.1, rng)
    with pytest.raises(TypeError, match="Discrete and Box"):
        noisy_action([0, 1], spaces.MultiDiscrete([2, 2]), 0.1, rng)
