"""QT-Opt: learns a small continuous task, saves/loads, handles images with features computed once."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.torch_layers import NatureCNN

import dgql_envs  # noqa: F401
from dgql_sb3.qtopt import QTOpt
from tests.point_reach import ENV_ID, IMAGE_ENV_ID, assert_same_predictions, bingrasp_ids, mean_return

TINY = dict(net_arch=[32, 32])


def _point_qtopt(seed: int = 0, policy_kwargs: dict | None = None, **kwargs) -> QTOpt:
    return QTOpt(
        "MlpPolicy", gym.make(ENV_ID), seed=seed, learning_starts=100, batch_size=32,
        policy_kwargs=policy_kwargs or TINY, gamma=0.9, tau=0.05, exploration_initial_eps=0.3,
        exploration_final_eps=0.1, **kwargs,
    )  # fmt: skip


def test_learns_point_reach_within_a_small_budget() -> None:
    th.set_num_threads(1)
    model = _point_qtopt(seed=0)
    untrained = mean_return(model)
    model.learn(800)
    trained = mean_return(model)
    # Holding still scores -6.7, the optimal controller -0.61.
    assert trained > -1.5, f"QT-Opt reached only {trained:.2f} after 800 steps (untrained {untrained:.2f})"
    assert trained > untrained + 1.0


def test_td_target_uses_clipped_double_q_at_the_cem_argmax() -> None:
    model = _point_qtopt(seed=1)
    model.learn(150)
    data = model.replay_buffer.sample(16)
    target = model.td_target(data)
    with th.no_grad():
        features = model.q_net_target.features(data.next_observations)
        grid = th.linspace(-1, 1, 401)[None, :, None].expand(16, -1, -1)
        parts = model.q_net_target.state_parts(features)
        best = model.q_net_target.q_from_parts(parts, grid, critics=1)[0].max(dim=1).values
        best_min = model.q_net_target.q_from_parts(parts, grid).min(dim=0).values.max(dim=1).values
    expected_upper = (data.rewards + (1 - data.dones) * model.gamma * best[:, None]).squeeze(-1)
    # min over heads at the first head's argmax: never above the first head's max (up to CEM accuracy).
    assert th.all(target <= expected_upper + 1e-3)
    assert th.all(
        target >= (data.rewards + (1 - data.dones) * model.gamma * (best_min[:, None] - 0.05)).squeeze(-1) - 1
    )


def test_save_load_predicts_identically(tmp_path: Path) -> None:
    model = _point_qtopt(seed=2)
    model.learn(200)
    model.save(tmp_path / "qtopt")
    loaded = QTOpt.load(tmp_path / "qtopt")
    observations = np.linspace(-1, 1, 9, dtype=np.float32)[:, None]
    assert_same_predictions(model, loaded, observations)
    # Deterministic predictions do not depend on the global torch generator.
    th.manual_seed(123)
    again, _ = model.predict(observations, deterministic=True)
    np.testing.assert_array_equal(again, model.predict(observations, deterministic=True)[0])


def test_cnn_policy_computes_image_features_once_per_state() -> None:
    """SB3's NatureCNN (CnnPolicy's default is PixelEncoder: tests/test_pixels.py)."""
    model = QTOpt(
        "CnnPolicy", gym.make(IMAGE_ENV_ID), seed=0, learning_starts=20, batch_size=8, buffer_size=500,
        policy_kwargs=dict(net_arch=[8], features_extractor_class=NatureCNN,
                           features_extractor_kwargs=dict(features_dim=16)),
    )  # fmt: skip
    model.learn(60)
    calls: list[int] = []
    for net in (model.q_net, model.q_net_target):
        net.features_extractor.register_forward_hook(
            lambda module, inputs, output: calls.append(len(inputs[0]))
        )
    obs = np.stack([gym.make(IMAGE_ENV_ID).reset(seed=s)[0] for s in range(5)])
    model.predict(obs, deterministic=True)
    assert calls == [5], "CEM's 64 x 2 samples must reuse one CNN pass per state"
    calls.clear()
    model.train(gradient_steps=1, batch_size=8)
    assert calls == [8, 8], "one CNN pass for s' (target) and one for s (online) per gradient step"


def test_cem_evaluates_the_state_part_of_the_first_layer_once_per_state() -> None:
    """The target's CEM (64 samples x 2 iterations per state) runs only the action part per sample."""
    model = _point_qtopt()
    model.learn(150)
    state_rows: list[int] = []
    action_rows: list[int] = []
    for head in model.q_net_target.heads:
        head.state_layer.register_forward_hook(lambda module, inputs, output: state_rows.append(inputs[0].shape[0]))
        head.action_layer.register_forward_hook(
            lambda module, inputs, output: action_rows.append(int(np.prod(inputs[0].shape[:-1])))
        )
    batch = 32
    model.td_target(model.replay_buffer.sample(batch))
    policy = model.policy
    assert state_rows == [batch] * model.q_net_target.n_critics  # once per state and head
    cem = [batch * policy.cem_samples] * policy.cem_iterations
    assert action_rows == [*cem, batch, batch]  # CEM on head 0, then every head at the argmax


def test_rejects_discrete_actions_and_bad_arguments() -> None:
    with pytest.raises(ValueError, match="Box"):
        QTOpt("MlpPolicy", gym.make("DGQL/LineGrid-v0"))
    with pytest.raises(ValueError, match="loss"):
        QTOpt("MlpPolicy", gym.make(ENV_ID), loss="l1")
    with pytest.raises(ValueError, match="num_elites"):
        QTOpt("MlpPolicy", gym.make(ENV_ID), policy_kwargs=dict(cem_samples=4, cem_elites=6))


def test_logs_under_train() -> None:
    model = _point_qtopt(seed=3)
    model.learn(150)
    logged = model.logger.name_to_value
    assert {"train/loss", "train/q_mean", "train/target_q_mean"} <= set(logged)


@pytest.mark.robot
def test_bingrasp_smoke() -> None:
    for env_id in bingrasp_ids():
        policy = "CnnPolicy" if env_id == "DGQL/BinGrasp-v0" else "MlpPolicy"
        model = QTOpt(
            policy, env_id, seed=0, learning_starts=50, batch_size=16, buffer_size=1000,
            policy_kwargs=dict(net_arch=[32], cem_samples=16, cem_elites=4),
        )  # fmt: skip
        model.learn(200)
        assert model.num_timesteps == 200


@pytest.mark.robot
def test_one_dimension_exploration_redraws_one_component_of_the_greedy_action() -> None:
    """On BinGrasp's 6-D actions an epsilon step keeps five components greedy and redraws one."""
    with pytest.raises(ValueError, match="exploration_mode"):
        QTOpt("MlpPolicy", gym.make(ENV_ID), exploration_mode="gaussian")
    env = gym.make("DGQL/BinGraspState-v0")
    observations = np.stack([env.reset(seed=seed)[0] for seed in range(200)])
    changed = {}
    for mode in ("one_dimension", "uniform"):
        model = QTOpt("MlpPolicy", env, seed=0, exploration_mode=mode, policy_kwargs=dict(net_arch=[16]))
        model.exploration_rate = 1.0  # every step explores
        th.manual_seed(1)  # CEM draws its samples from torch's generator: the same greedy actions in both calls
        greedy, _ = model.policy.predict(observations, deterministic=False)  # CEM alone, no epsilon step
        th.manual_seed(1)
        explored, _ = model.predict(observations, deterministic=False)
        changed[mode] = ~np.isclose(greedy, explored)
        assert np.all(np.abs(explored) <= 1.0)
    assert np.all(changed["one_dimension"].sum(axis=1) == 1)  # one component redrawn, the rest greedy
    assert np.bincount(np.argmax(changed["one_dimension"], axis=1), minlength=6).min() >= 15  # each of the 6
    assert np.mean(changed["uniform"].sum(axis=1) == 6) > 0.95  # a whole new action


def test_greedy_cem_searches_greedy_actions_only_and_is_saved(tmp_path: Path) -> None:
    """``greedy_cem`` changes the CEM of ``predict(deterministic=True)``; exploration and the TD target keep theirs."""
    model = _point_qtopt(seed=4, policy_kwargs=dict(**TINY, greedy_cem=(128, 8, 3)))
    model.learn(150)
    rows: list[int] = []
    model.q_net.heads[0].action_layer.register_forward_hook(
        lambda module, inputs, output: rows.append(int(np.prod(inputs[0].shape[:-1])))
    )
    model.observation_space.seed(0)
    obs = np.stack([model.observation_space.sample() for _ in range(5)])
    model.predict(obs, deterministic=True)
    assert rows == [5 * 128] * 3  # the greedy search: 128 samples, 3 iterations
    rows.clear()
    model.policy.predict(obs, deterministic=False)
    assert rows == [5 * 64] * 2  # exploration: the training CEM (64 samples, 2 iterations)
    target_rows: list[int] = []
    model.q_net_target.heads[0].action_layer.register_forward_hook(
        lambda module, inputs, output: target_rows.append(int(np.prod(inputs[0].shape[:-1])))
    )
    model.td_target(model.replay_buffer.sample(8))
    assert target_rows[:2] == [8 * 64, 8 * 64]  # the target's argmax: 64 samples x 2 iterations, as trained
    model.save(tmp_path / "greedy")
    loaded = QTOpt.load(tmp_path / "greedy")
    assert loaded.policy.greedy_cem == (128, 8, 3)
    assert_same_predictions(model, loaded, obs)
    loaded.policy.greedy_cem = None  # back to the training CEM
    assert loaded.policy.greedy_cem is None
    with pytest.raises(ValueError, match="num_elites"):
        loaded.policy.greedy_cem = (4, 8, 1)
    with pytest.raises(ValueError, match="samples, elites, iterations"):
        loaded.policy.greedy_cem = (256, 16)
    with pytest.raises(ValueError, match="num_iterations"):
        _point_qtopt(policy_kwargs=dict(**TINY, greedy_cem=(16, 4, 0)))


def test_demo_ratio_alone_mixes_in_the_curriculum_envs_own_demos() -> None:
    """``QTOpt(demo_ratio=...)`` on a replay env keeps that env's demos, replayed in its observation."""
    from dgql_envs import ReplaySettings
    from dgql_envs.wrappers import make_replay_env
    from dgql_sb3.buffers import DemoMixReplayBuffer, demo_transitions
    from tests.point_reach import controller_demos

    demos = controller_demos(gain=4.0, num_demos=3)
    env = make_replay_env(ENV_ID, demos, ReplaySettings(curriculum_stage=2, num_stages=5))
    model = QTOpt("MlpPolicy", env, demo_ratio=0.25, learning_starts=20, batch_size=8, policy_kwargs=TINY, seed=0)
    assert isinstance(model.replay_buffer, DemoMixReplayBuffer) and model.replay_buffer.demo_ratio == 0.25
    model.learn(40)
    expected = demo_transitions(demos, ENV_ID)
    assert model.num_demo_transitions == len(expected.actions) == 30
    demo_part = model.replay_buffer.demo_buffer
    assert demo_part is not None
    np.testing.assert_allclose(demo_part.actions[:30, 0], expected.actions, atol=1e-6)  # stored as float32
    np.testing.assert_allclose(demo_part.observations[:30, 0], expected.observations, atol=1e-6)
    # The mix: a quarter of every batch from the demo part.
    batch = model.replay_buffer.sample(8)
    demo_rows = {tuple(row) for row in expected.observations.round(6)}
    from_demos = sum(tuple(row) in demo_rows for row in batch.observations.numpy().round(6))
    assert from_demos >= 2


def test_demo_ratio_without_demos_on_a_plain_env_says_what_is_missing() -> None:
    model = QTOpt("MlpPolicy", gym.make(ENV_ID), demo_ratio=0.5, learning_starts=10, policy_kwargs=TINY)
    with pytest.raises(ValueError, match="this env has none; pass demos="):
        model.learn(20)
