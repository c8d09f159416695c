"""CQL: the penalty lowers Q of actions absent from the data relative to plain Q-learning."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import dgql_envs  # noqa: F401
from dgql_sb3.buffers import DemoMixReplayBuffer, demo_transitions
from dgql_sb3.callbacks import q_values
from dgql_sb3.cql import CQLDQN, CQLQTOpt
from dgql_sb3.qtopt import QTOpt
from tests.point_reach import ENV_ID, assert_same_predictions, bingrasp_ids, controller_demos

ROOMS = "demos/roomsgrid.npz"


def _absent_minus_data_gap(alpha: float) -> float:
    model = CQLDQN(
        "MlpPolicy", gym.make("DGQL/RoomsGrid-v0"), demos=ROOMS, cql_alpha=alpha, seed=0, learning_rate=1e-3,
        target_update_interval=50, batch_size=32, policy_kwargs=dict(net_arch=[32]),
    )  # fmt: skip
    model.pretrain(400)
    transitions = demo_transitions(ROOMS)
    q = q_values(model, transitions.observations)
    rows = np.arange(len(transitions))
    absent = np.ones_like(q, dtype=bool)
    absent[rows, transitions.actions] = False
    return float((q[absent].reshape(len(rows), -1) - q[rows, transitions.actions][:, None]).mean())


def test_discrete_penalty_lowers_absent_actions() -> None:
    plain, conservative = _absent_minus_data_gap(0.0), _absent_minus_data_gap(1.0)
    assert conservative < plain - 1.0, f"gap Q(absent) - Q(data): plain {plain:.2f}, CQL {conservative:.2f}"


def _far_minus_data_gap(alpha: float) -> float:
    demos = controller_demos(gain=0.3)  # slow, small actions: full-speed actions never appear
    model = CQLQTOpt(
        "MlpPolicy", gym.make(ENV_ID), demos=demos, cql_alpha=alpha, seed=0, batch_size=64,
        policy_kwargs=dict(net_arch=[32, 32]),
    )  # fmt: skip
    model.pretrain(300)
    transitions = demo_transitions(demos)
    with th.no_grad():
        parts = model.q_net.state_parts(model.q_net.features(th.as_tensor(transitions.observations)))
        data_actions = th.as_tensor(transitions.actions)
        q_data = model.q_net.q_from_parts(parts, data_actions)
        q_far = model.q_net.q_from_parts(parts, -th.sign(data_actions))
    return float((q_far - q_data).mean())


def test_continuous_penalty_lowers_absent_actions() -> None:
    plain, conservative = _far_minus_data_gap(0.0), _far_minus_data_gap(1.0)
    assert conservative < plain - 1.0, f"gap Q(far) - Q(data): plain {plain:.2f}, CQL {conservative:.2f}"


def test_greedy_action_joins_the_penalty(tmp_path: Path) -> None:
    demos = controller_demos(gain=0.3)
    model = CQLQTOpt(
        "MlpPolicy", gym.make(ENV_ID), demos=demos, cql_samples=1, cql_greedy=True, seed=0, batch_size=16,
        policy_kwargs=dict(net_arch=[16]),
    )  # fmt: skip
    model.pretrain(20)
    transitions = demo_transitions(demos)
    observations, actions = th.as_tensor(transitions.observations[:16]), th.as_tensor(transitions.actions[:16])
    features = model.q_net.features(observations)
    current_q = model.q_net.q_from_parts(model.q_net.state_parts(features), actions)
    th.manual_seed(5)
    _, logs = model.extra_loss(None, features, current_q)  # type: ignore[arg-type]
    th.manual_seed(5)
    uniform = th.rand((16, 1, 1)) * 2 - 1
    with th.no_grad():
        greedy, _, parts = model.policy.greedy_actions(model.q_net, features)
        both = model.q_net.q_from_parts(parts, th.cat([uniform, greedy[:, None, :]], dim=1))
        expected = (th.logsumexp(both, dim=2) - np.log(2) - current_q).mean(dim=1).sum().item()
    assert logs["cql_penalty"] == pytest.approx(expected, rel=1e-5)
    model.save(tmp_path / "cql")
    assert CQLQTOpt.load(tmp_path / "cql").cql_greedy is True
    with pytest.raises(TypeError, match="cql_greedy"):
        CQLQTOpt("MlpPolicy", gym.make(ENV_ID), cql_greedy="yes")  # type: ignore[arg-type]


def test_q_bounds_clip_the_target_and_floor_the_penalty(tmp_path: Path) -> None:
    demos = controller_demos(gain=0.3)
    kwargs = dict(demos=demos, cql_samples=3, seed=0, batch_size=16, policy_kwargs=dict(net_arch=[16]))
    model = CQLQTOpt("MlpPolicy", gym.make(ENV_ID), q_bounds=[0.0, 1.0], **kwargs)  # type: ignore[arg-type]
    model.pretrain(20)
    data = model.replay_buffer.sample(16)
    high, low = data._replace(rewards=data.rewards + 5.0), data._replace(rewards=data.rewards - 5.0)
    assert (QTOpt.td_target(model, high) > 1.0).all() and (QTOpt.td_target(model, low) < 0.0).all()
    assert th.equal(model.td_target(high), th.ones(16)) and th.equal(model.td_target(low), th.zeros(16))
    inside = QTOpt.td_target(model, data).clamp(0.0, 1.0)
    assert th.equal(model.td_target(data), inside)
    # A floor above every value: each sampled value counts as the floor, so the penalty is floor - Q(data).
    floored = CQLQTOpt("MlpPolicy", gym.make(ENV_ID), q_bounds=(50.0, 60.0), **kwargs)  # type: ignore[arg-type]
    features = floored.q_net.features(data.observations)
    current_q = floored.q_net.q_from_parts(floored.q_net.state_parts(features), data.actions)
    _, logs = floored.extra_loss(data, features, current_q)
    assert logs["cql_penalty"] == pytest.approx((50.0 - current_q).mean(dim=1).sum().item(), rel=1e-5)
    # q_floor=False: the same bounds clip the targets, but the penalty is plain CQL's (below the floor).
    unfloored = CQLQTOpt("MlpPolicy", gym.make(ENV_ID), q_bounds=(50.0, 60.0), q_floor=False, **kwargs)  # type: ignore[arg-type]
    unfloored.q_net.load_state_dict(floored.q_net.state_dict())
    _, plain_logs = unfloored.extra_loss(data, features, current_q)
    assert plain_logs["cql_penalty"] < logs["cql_penalty"] - 1.0
    assert th.equal(unfloored.td_target(data), QTOpt.td_target(unfloored, data).clamp(50.0, 60.0))
    with pytest.raises(TypeError, match="q_floor"):
        CQLQTOpt("MlpPolicy", gym.make(ENV_ID), q_floor="no")  # type: ignore[arg-type]
    model.save(tmp_path / "cql")
    loaded = CQLQTOpt.load(tmp_path / "cql")
    assert tuple(loaded.q_bounds) == (0.0, 1.0) and th.equal(loaded.td_target(high), th.ones(16))
    assert loaded.q_floor is True
    unfloored.save(tmp_path / "cql_unfloored")
    assert CQLQTOpt.load(tmp_path / "cql_unfloored").q_floor is False
    assert CQLQTOpt("MlpPolicy", gym.make(ENV_ID)).q_bounds is None
    for bad, match in (([1.0, 0.0], "low < high"), ([0.0], r"\[low, high\]"), ("01", r"\[low, high\]"),
                       ([0.0, float("nan")], "q_bounds\\[1\\]")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            CQLQTOpt("MlpPolicy", gym.make(ENV_ID), q_bounds=bad)  # type: ignore[arg-type]


def test_online_with_a_separate_demo_buffer_and_save_load(tmp_path: Path) -> None:
    model = CQLQTOpt(
        "MlpPolicy", gym.make(ENV_ID), demos=controller_demos(gain=4.0), seed=0, learning_starts=50,
        batch_size=32, replay_buffer_class=DemoMixReplayBuffer, replay_buffer_kwargs=dict(demo_ratio=0.25),
        policy_kwargs=dict(net_arch=[8]),
    )  # fmt: skip
    model.learn(300)
    assert model.replay_buffer.demo_buffer.size() == 100 and model.replay_buffer.size() == 300
    assert "train/cql_penalty" in model.logger.name_to_value
    model.save(tmp_path / "cql")
    assert_same_predictions(
        model, CQLQTOpt.load(tmp_path / "cql"), np.linspace(-1, 1, 7, dtype=np.float32)[:, None]
    )


def test_gridworld_run_and_save_load(tmp_path: Path) -> None:
    model = CQLDQN(
        "MlpPolicy",
        gym.make("DGQL/LineGrid-v0"),
        demos="demos/linegrid.npz",
        seed=0,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.learn(300)
    assert model.replay_buffer.size() == 300 + 19
    model.save(tmp_path / "cql_dqn")
    assert_same_predictions(model, CQLDQN.load(tmp_path / "cql_dqn"), np.arange(model.observation_space.n))


def test_negative_alpha_is_rejected() -> None:
    with pytest.raises(ValueError, match="cql_alpha"):
        CQLDQN("MlpPolicy", gym.make("DGQL/LineGrid-v0"), cql_alpha=-1.0)


@pytest.mark.robot
def test_bingrasp_smoke() -> None:
    for env_id in bingrasp_ids():
        policy = "CnnPolicy" if env_id == "DGQL/BinGrasp-v0" else "MlpPolicy"
        model = CQLQTOpt(
            policy, env_id, seed=0, learning_starts=50, batch_size=16, buffer_size=1000,
            policy_kwargs=dict(net_arch=[32], cem_samples=16, cem_elites=4),
        )  # fmt: skip
        model.learn(200)
        assert model.num_timesteps == 200
