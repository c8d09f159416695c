"""Behaviour cloning: reproduces demo actions, solves a gridworld from its demo, saves/loads."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs
from dgql_envs.demos import DemoFormatError
from dgql_sb3.bc import BC, with_expert_labels
from dgql_sb3.buffers import demo_transitions
from tests.point_reach import ENV_ID, assert_same_predictions, bingrasp_ids, controller_demos, mean_return

MAZE_DEMOS = "demos/mazegrid.npz"


@pytest.fixture(scope="module")
def maze_bc() -> BC:
    model = BC(
        "MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, seed=0, policy_kwargs=dict(net_arch=[32])
    )
    return model.pretrain(300)


def test_reproduces_the_demo_actions(maze_bc: BC) -> None:
    transitions = demo_transitions(MAZE_DEMOS)
    predicted, _ = maze_bc.predict(transitions.observations, deterministic=True)
    np.testing.assert_array_equal(predicted, transitions.actions)


def test_solves_the_maze_from_its_start(maze_bc: BC) -> None:
    env = gym.make("DGQL/MazeGrid-v0")
    obs, info = env.reset(seed=0)
    steps, done = 0, False
    while not done:
        action, _ = maze_bc.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        steps, done = steps + 1, terminated or truncated
    assert terminated and info["is_success"]
    assert steps == len(demo_transitions(MAZE_DEMOS))


def test_continuous_bc_matches_an_optimal_controller() -> None:
    demos = controller_demos(gain=4.0, num_demos=20)
    model = BC("MlpPolicy", gym.make(ENV_ID), demos=demos, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    model.pretrain(1000)
    transitions = demo_transitions(demos)
    predicted, _ = model.predict(transitions.observations, deterministic=True)
    assert np.mean(np.abs(predicted - transitions.actions)) < 0.1
    assert mean_return(model) > -1.0  # the demonstrator scores -0.61, holding still -6.7


def test_learn_steps_the_env_without_learning_from_it() -> None:
    model = BC(
        "MlpPolicy",
        gym.make("DGQL/LineGrid-v0"),
        demos="demos/linegrid.npz",
        seed=0,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.replay_buffer.size() == model.num_demo_transitions == 19  # only the demo
    assert "train/accuracy" in model.logger.name_to_value


def test_save_load_predicts_identically(tmp_path: Path, maze_bc: BC) -> None:
    maze_bc.save(tmp_path / "bc")
    loaded = BC.load(tmp_path / "bc")
    assert_same_predictions(maze_bc, loaded, np.arange(maze_bc.observation_space.n))


def test_needs_demos() -> None:
    with pytest.raises(ValueError, match="demos"):
        BC("MlpPolicy", gym.make("DGQL/LineGrid-v0")).pretrain(10)


@pytest.mark.robot
def test_bingrasp_smoke() -> None:
    for env_id in bingrasp_ids():
        path = Path(dgql_envs.DEMOS_DIR / "bingrasp_100.npz")
        if not path.is_file():
            pytest.skip("demos/bingrasp_100.npz is not shipped yet")
        shipped = dgql_envs.load_demos(path)
        # Five demos: each is replayed through the real env (re-rendered) to rebuild its observations.
        demos = dataclasses.replace(shipped, demos=shipped.demos[:5])
        policy = "CnnPolicy" if env_id == "DGQL/BinGrasp-v0" else "MlpPolicy"
        model = BC(
            policy,
            env_id,
            demos=demos,
            demo_env_id=env_id,
            seed=0,
            batch_size=16,
            policy_kwargs=dict(net_arch=[32]),
        )
        model.learn(200)
        assert model.num_timesteps == 200


# -- labels: BC learns the expert's actions where a set has them (DART) -----------------------------------
def _maze_with_labels(label: int) -> dgql_envs.DemoSet:
    """The shipped maze demo with every step labelled ``label`` (its executed actions unchanged)."""
    shipped = dgql_envs.load_demos(MAZE_DEMOS)
    demo = dataclasses.replace(shipped[0], expert_actions=np.full(len(shipped[0]), label, dtype=np.int64))
    return dataclasses.replace(shipped, demos=(demo,))


def test_learns_the_expert_labels_not_the_executed_actions() -> None:
    demos = _maze_with_labels(2)
    executed = demo_transitions(demos)
    assert set(executed.actions.tolist()) != {2}  # the replay follows the executed path
    model = BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=demos, seed=0, policy_kwargs=dict(net_arch=[32]))
    model.pretrain(200)
    predicted, _ = model.predict(executed.observations, deterministic=True)
    assert predicted.tolist() == [2] * len(executed)
    cloned = BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=demos, seed=0, labels="executed",
                policy_kwargs=dict(net_arch=[32])).pretrain(300)  # fmt: skip
    np.testing.assert_array_equal(cloned.predict(executed.observations, deterministic=True)[0], executed.actions)


def test_a_set_without_labels_falls_back_to_its_actions_and_says_so_once() -> None:
    with pytest.warns(UserWarning, match="has no expert_actions; learning its executed actions") as record:
        model = BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, seed=0,
                   policy_kwargs=dict(net_arch=[8]))  # fmt: skip
        model.pretrain(5)
        model.pretrain(5)
        model.learn(20)
    assert len([w for w in record if "expert_actions" in str(w.message)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # labels="executed" asks for the actions: nothing to say
        BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, labels="executed").pretrain(5)
    with pytest.raises(ValueError, match="labels must be 'expert' or 'executed'"):
        BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, labels="noisy")  # type: ignore[arg-type]


def test_labels_that_do_not_fit_the_transitions_are_named() -> None:
    other = demo_transitions("demos/linegrid.npz")
    with pytest.raises(DemoFormatError, match=r"expert_actions of the 'DGQL/MazeGrid-v0' demo set must have the shape"):
        with_expert_labels(other, _maze_with_labels(1))
    with pytest.raises(DemoFormatError, match="has no expert_actions"):
        with_expert_labels(other, dgql_envs.load_demos(MAZE_DEMOS))


def test_sign_dims_are_classified_and_predicted_at_the_bounds(tmp_path: Path) -> None:
    demos = controller_demos(gain=4.0, num_demos=20)
    model = BC("MlpPolicy", gym.make(ENV_ID), demos=demos, seed=0,
               policy_kwargs=dict(net_arch=[32, 32], sign_dims=[0]))  # fmt: skip
    model.pretrain(1000)
    transitions = demo_transitions(demos)
    predicted, _ = model.predict(transitions.observations, deterministic=True)
    assert set(np.unique(predicted).tolist()) == {-1.0, 1.0}
    moving = np.abs(transitions.actions[:, 0]) > 0.05
    assert np.mean(np.sign(predicted[moving, 0]) == np.sign(transitions.actions[moving, 0])) > 0.95
    model.save(tmp_path / "bc")
    loaded = BC.load(tmp_path / "bc")
    assert loaded.policy.sign_dims == [0]
    assert_same_predictions(model, loaded, transitions.observations)
    with pytest.raises(ValueError, match="sign_dims must be dimensions of a Box action space"):
        BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, policy_kwargs=dict(sign_dims=[0]))


def test_a_learning_rate_schedule_runs_over_the_offline_updates() -> None:
    """``lin_X`` in pretrain: the rate falls from X towards 0 over its updates; a constant rate stays put."""
    from dgql_sb3.experiments.hyperparams import learning_rate_schedule

    model = BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, seed=0,
               learning_rate=learning_rate_schedule("lin_0.004"), policy_kwargs=dict(net_arch=[32]))  # fmt: skip
    rates: list[float] = []
    train = model.train

    def recording_train(gradient_steps: int, batch_size: int = 64) -> None:
        train(gradient_steps, batch_size)
        rates.append(model.policy.optimizer.param_groups[0]["lr"])

    model.train = recording_train  # type: ignore[method-assign]
    model.pretrain(400)
    assert len(rates) == 400
    np.testing.assert_allclose(rates, 0.004 * (1 - np.arange(400) / 400), rtol=1e-6)
    constant = BC("MlpPolicy", gym.make("DGQL/MazeGrid-v0"), demos=MAZE_DEMOS, seed=0, learning_rate=0.002)
    constant.pretrain(50)
    assert constant.policy.optimizer.param_groups[0]["lr"] == 0.002
    transitions = demo_transitions(MAZE_DEMOS)  # and the decayed clone still learnt the demos
    np.testing.assert_array_equal(model.predict(transitions.observations, deterministic=True)[0], transitions.actions)


def test_ema_acts_with_the_averaged_weights_and_leaves_training_as_it_was(tmp_path: Path) -> None:
    demos = controller_demos(gain=4.0, num_demos=20)
    kwargs = dict(demos=demos, seed=0, policy_kwargs=dict(net_arch=[32, 32]))
    plain = BC("MlpPolicy", gym.make(ENV_ID), **kwargs).pretrain(300)
    averaged = BC("MlpPolicy", gym.make(ENV_ID), ema=0.99, **kwargs)
    assert averaged.ema_policy is not None
    expected = [p.detach().clone() for p in averaged.policy.parameters()]
    for n in range(300):  # the recursion by hand, one update at a time
        averaged.pretrain(1)
        decay = min(0.99, (1 + n) / (10 + n))
        expected = [decay * e + (1 - decay) * p.detach() for e, p in zip(expected, averaged.policy.parameters())]
    for trained, reference in zip(averaged.policy.parameters(), plain.policy.parameters()):
        np.testing.assert_array_equal(trained.detach().numpy(), reference.detach().numpy())  # training unchanged
    for got, want in zip(averaged.ema_policy.parameters(), expected):
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-5, atol=1e-6)
    transitions = demo_transitions(demos)
    acted, _ = averaged.predict(transitions.observations, deterministic=True)
    by_ema, _ = averaged.ema_policy.predict(transitions.observations, deterministic=True)
    by_trained, _ = averaged.policy.predict(transitions.observations, deterministic=True)
    np.testing.assert_array_equal(acted, by_ema)
    assert not np.array_equal(acted, by_trained)
    assert np.mean(np.abs(acted - transitions.actions)) < 0.15  # the average is a clone too
    averaged.save(tmp_path / "bc")
    loaded = BC.load(tmp_path / "bc")
    assert loaded.ema == 0.99 and loaded.ema_updates == 300
    assert_same_predictions(averaged, loaded, transitions.observations)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=r"ema .* must be in \[0, 1\)"):
            BC("MlpPolicy", gym.make(ENV_ID), ema=bad, **kwargs)
