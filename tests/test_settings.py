"""Every float setting rejects NaN and infinities with a clear error (noise, threshold, time limits, image size)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import dgql_envs
from dgql_envs import make_replay_env
from dgql_envs.guide import make_guide_env
from dgql_envs.replay import noisy_action
from dgql_envs.wrappers import ReplaySettings, SuccessFromReturn
from dgql_sb3 import AWAC, CQLDQN, CurriculumCallback, DemoMixReplayBuffer

NON_FINITE = [math.nan, math.inf, -math.inf]


class _Right:
    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.int64(2), None


@pytest.mark.parametrize("value", NON_FINITE)
def test_replay_noise_must_be_finite_on_the_gridworlds(value):
    with pytest.raises(ValueError, match=r"replay_noise must be a finite number >= 0.0, got (nan|inf|-inf)"):
        gym.make("DGQL/LineGridReplay-v0", replay_noise=value)


@pytest.mark.parametrize("value", NON_FINITE)
def test_noisy_action_refuses_a_non_finite_noise(value):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="finite"):
        noisy_action(np.zeros(2, np.float32), spaces.Box(-1, 1, (2,)), value, rng)
    with pytest.raises(ValueError, match="finite"):
        noisy_action(1, spaces.Discrete(3), value, rng)


@pytest.mark.parametrize("value", NON_FINITE)
def test_make_replay_env_refuses_non_finite_noise_and_time_limit(value):
    demos = dgql_envs.shipped_demos("linegrid.npz")
    with pytest.raises(ValueError, match="replay_noise must be a finite number"):
        make_replay_env("DGQL/LineGrid-v0", demos, ReplaySettings(replay_noise=value))
    with pytest.raises(ValueError, match=r"max_episode_steps must be an integer >= 1"):
        make_replay_env("DGQL/LineGrid-v0", demos, max_episode_steps=value)
    with pytest.raises(ValueError, match=r"max_episode_steps must be an integer >= 1"):
        make_guide_env("DGQL/LineGrid-v0", _Right(), guide_horizon=19, max_episode_steps=value)


@pytest.mark.parametrize("value", NON_FINITE)
def test_callback_threshold_and_other_float_settings_must_be_finite(value):
    with pytest.raises(ValueError, match=r"threshold \(beta\) must be a finite number"):
        CurriculumCallback(threshold=value)
    with pytest.raises(ValueError, match="min_return must be a finite number"):
        SuccessFromReturn(gym.make("FrozenLake-v1"), min_return=value)
    with pytest.raises(ValueError, match="demo_ratio must be a finite number"):
        DemoMixReplayBuffer(10, spaces.Discrete(3), spaces.Discrete(2), demo_ratio=value)
    with pytest.raises(ValueError, match="cql_alpha .* must be a finite number"):
        CQLDQN("MlpPolicy", "DGQL/LineGrid-v0", cql_alpha=value)
    with pytest.raises(ValueError, match="awac_lambda must be a finite number"):
        AWAC("MlpPolicy", "Pendulum-v1", awac_lambda=value)


def test_the_checks_keep_valid_values_and_name_the_range():
    from dgql_envs.replay import finite_number, positive_int

    assert finite_number("x", np.float32(0.5), low=0.0, high=1.0) == 0.5
    assert positive_int("steps", np.int64(3)) == 3 and positive_int("steps", 40.0) == 40
    with pytest.raises(ValueError, match=r"x must be a finite number in \[0.0, 1.0\], got 2"):
        finite_number("x", 2, low=0.0, high=1.0)
    with pytest.raises(ValueError, match="got str '0.1'"):
        finite_number("x", "0.1")
    with pytest.raises(ValueError, match="got True"):
        positive_int("steps", True)
    with pytest.raises(ValueError, match="got 2.5"):
        positive_int("steps", 2.5)


@pytest.mark.robot
@pytest.mark.parametrize("value", NON_FINITE)
def test_bingrasp_settings_must_be_finite(value):
    # On BinGrasp a NaN noise reached MuJoCo ("Nan, Inf or huge value in CTRL") and reset returned a wrong state.
    with pytest.raises(ValueError, match="replay_noise must be a finite number"):
        gym.make("DGQL/BinGraspStateReplay-v0", replay_noise=value)
    with pytest.raises(ValueError, match="time_limit must be an integer"):
        gym.make("DGQL/BinGraspState-v0", time_limit=value)
    with pytest.raises(ValueError, match="image_size must be an integer"):
        gym.make("DGQL/BinGrasp-v0", image_size=value)
