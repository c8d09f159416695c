"""The transition-table Q-learning loop is dgql_sb3.QLearning's run, bit for bit, and the study's baselines with it."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

import dgql_envs  # noqa: F401  (registers the ids)
from dgql_sb3 import QLearning
from dgql_sb3.experiments.value_propagation import Job, parse_args, train_one
from dgql_sb3.qlearning.fast import exploration_draws, greedy_reaches_goal, q_learning_on_table


def _explore_draws_one_step_at_a_time(rng, n_steps, n_actions):
    # QLearning._explore's calls, in its order: keys for the greedy ties, a random action, the epsilon uniform.
    draws = [], [], []
    for _ in range(n_steps):
        draws[0].append(rng.random((1, n_actions))[0].tolist())
        draws[1].append(int(rng.integers(n_actions, size=1)[0]))
        draws[2].append(float(rng.random(1)[0]))
    return draws


@pytest.mark.parametrize("buffered_half", [0, 1])
@pytest.mark.parametrize("n_actions", [4, 3])
def test_bulk_draws_are_the_generators_own_and_leave_it_where_it_would_be(buffered_half, n_actions):
    reference, bulk = np.random.default_rng(7), np.random.default_rng(7)
    for rng in (reference, bulk):
        rng.integers(2, size=buffered_half)  # leaves a 32-bit half buffered (or not)
    for n_steps in (1, 2, 101):
        assert exploration_draws(bulk, n_steps, n_actions) == _explore_draws_one_step_at_a_time(
            reference, n_steps, n_actions
        )
        assert bulk.bit_generator.state == reference.bit_generator.state
    assert reference.random() == bulk.random()


CASES = [
    # a short line with truncations (12-step limit), the shipped rooms, and a decaying epsilon, another
    # step size, gamma and an optimistic table
    ("DGQL/LineGrid-v0", {"length": 6, "max_episode_steps": 12}, 4_000, {}),
    ("DGQL/RoomsGrid-v0", {}, 6_000, {}),
    ("DGQL/LineGrid-v0", {"length": 6}, 3_000, dict(exploration_fraction=0.5, exploration_initial_eps=1.0,
                                                    exploration_final_eps=0.2, learning_rate=0.3, gamma=0.9,
                                                    initial_value=1.0)),
]  # fmt: skip


@pytest.mark.parametrize(("env_id", "env_kwargs", "steps", "kwargs"), CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_same_seed_same_q_table_as_qlearning(env_id, env_kwargs, steps, kwargs, seed):
    env = gym.make(env_id, **env_kwargs)
    model = QLearning("TabularPolicy", env, seed=seed, **kwargs).learn(steps)
    base = env.unwrapped
    run = q_learning_on_table(base.transitions, base.start_state, base.goal_state, env.spec.max_episode_steps, steps,
                              seed=seed, **kwargs)  # fmt: skip
    assert np.any(model.q_table != model.q_table.flat[0]), "the case must learn something"
    assert np.array_equal(run.q_table, model.q_table)
    assert (run.num_timesteps, run.episodes, run.stopped) == (model.num_timesteps, model._episode_num, False)


def test_the_callback_sees_the_same_tables_as_sb3s_on_step_and_stops_the_same_way():
    env = gym.make("DGQL/LineGrid-v0", length=6, max_episode_steps=12)

    class Snapshots(BaseCallback):
        def __init__(self):
            super().__init__()
            self.tables = []

        def _on_step(self):
            if self.n_calls % 100:
                return True
            self.tables.append(self.model.q_table.copy())
            return self.n_calls < 700

    snapshots = Snapshots()
    model = QLearning("TabularPolicy", env, seed=5).learn(2_000, callback=snapshots)
    tables = []

    def record(timesteps, q_table):
        tables.append(q_table)
        return timesteps < 700

    base = env.unwrapped
    run = q_learning_on_table(base.transitions, base.start_state, base.goal_state, 12, 2_000, seed=5,
                              callback=record, callback_every=100)  # fmt: skip
    assert len(tables) == len(snapshots.tables) == 7
    assert all(np.array_equal(a, b) for a, b in zip(tables, snapshots.tables))
    assert np.array_equal(run.q_table, model.q_table) and run.stopped and run.num_timesteps == model.num_timesteps


def test_greedy_reaches_goal_follows_the_lowest_tied_action():
    base = gym.make("DGQL/LineGrid-v0", length=6).unwrapped
    args = (base.transitions, base.start_state, base.goal_state, 12)
    assert greedy_reaches_goal(base.optimal_q(0.9), *args)
    assert not greedy_reaches_goal(np.zeros((base.observation_space.n, 4)), *args), "all ties: left, into the wall"
    assert not greedy_reaches_goal(base.optimal_q(0.9), *args[:3], 4), "5 steps needed"


def test_study_baseline_on_the_table_gives_the_reference_runs_numbers():
    args = parse_args(["--qlearning-budget", "3000", "--min-steps", "1000", "--measure-every", "100"])
    job = Job("DGQL/LineGrid-v0:length=6", "qlearning", "none", 1)
    fast = train_one(job, args)
    reference = train_one(job, dataclasses.replace(args, reference_qlearning=True))
    assert 0.0 in fast.success and 1.0 in fast.success, "the case must go from unsolved to solved"
    assert {**dataclasses.asdict(fast), "seconds": 0} == {**dataclasses.asdict(reference), "seconds": 0}
