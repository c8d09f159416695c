"""AWAC: improves online over its offline start; discrete and continuous; saves/loads."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs  # noqa: F401
from dgql_sb3.awac import AWAC
from tests.point_reach import ENV_ID, assert_same_predictions, bingrasp_ids, controller_demos, mean_return


def test_online_fine_tuning_improves_over_the_offline_start() -> None:
    demos = controller_demos(gain=0.3)  # a slow demonstrator: return -5.2, optimal -0.61
    model = AWAC(
        "MlpPolicy", gym.make(ENV_ID), demos=demos, seed=0, batch_size=64, gamma=0.9, learning_rate=1e-3,
        policy_kwargs=dict(net_arch=[32, 32]),
    )  # fmt: skip
    model.pretrain(300)
    offline = mean_return(model)
    model.learn(1500)
    online = mean_return(model)
    assert online > offline + 1.0, f"offline start {offline:.2f}, after online fine-tuning {online:.2f}"


def test_discrete_offline_start_clones_the_demo_and_saves(tmp_path: Path) -> None:
    model = AWAC(
        "MlpPolicy", gym.make("DGQL/LineGrid-v0"), demos="demos/linegrid.npz", offline_steps=300, seed=0,
        batch_size=32, policy_kwargs=dict(net_arch=[16]),
    )  # fmt: skip
    model.learn(200)
    assert model.offline_done and model.num_timesteps == 200
    assert {"train/actor_loss", "train/critic_loss", "train/advantage_mean"} <= set(
        model.logger.name_to_value
    )
    cells = np.arange(23, 42)  # the corridor, start to goal
    actions, _ = model.predict(cells, deterministic=True)
    assert np.mean(actions == 2) > 0.9  # right, the demo's action
    model.save(tmp_path / "awac")
    loaded = AWAC.load(tmp_path / "awac")
    assert loaded.offline_done
    assert_same_predictions(model, loaded, cells)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="awac_lambda"):
        AWAC("MlpPolicy", gym.make(ENV_ID), awac_lambda=0.0)
    with pytest.raises(ValueError, match="offline_steps"):
        AWAC("MlpPolicy", gym.make(ENV_ID), offline_steps=10).learn(10)


@pytest.mark.robot
def test_bingrasp_smoke() -> None:
    for env_id in bingrasp_ids():
        policy = "CnnPolicy" if env_id == "DGQL/BinGrasp-v0" else "MlpPolicy"
        model = AWAC(
            policy, env_id, seed=0, batch_size=16, buffer_size=1000, policy_kwargs=dict(net_arch=[32])
        )
        model.learn(200)
        assert model.num_timesteps == 200


def test_demo_observations_count_in_vecnormalize_statistics_before_offline_training() -> None:
    """Behind VecNormalize, the offline start sees the demos normalized by the demos' own statistics."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from dgql_sb3.buffers import demo_transitions

    demos = controller_demos(gain=0.3)
    env = VecNormalize(make_vec_env(ENV_ID, n_envs=1, seed=0), norm_reward=False)
    model = AWAC("MlpPolicy", env, demos=demos, offline_steps=5, seed=0, batch_size=16,
                 policy_kwargs=dict(net_arch=[16]))  # fmt: skip
    model.learn(1)
    transitions = demo_transitions(demos)
    seen = np.concatenate([transitions.observations, transitions.next_observations])
    # The statistics hold the demos (and the few env observations since): their mean and spread.
    assert env.obs_rms.count > len(seen)
    np.testing.assert_allclose(env.obs_rms.mean, seen.mean(axis=0), atol=0.05 * (1 + np.abs(seen).max()))
    normalized = env.normalize_obs(seen)
    assert np.all(np.abs(normalized.mean(axis=0)) < 0.2) and np.all(np.abs(normalized.std(axis=0) - 1) < 0.2)
