"""Tabular Q-learning: converges to the exact Q*, fits the SB3 API the callbacks and rl_zoo3 use."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

import dgql_envs
from dgql_sb3 import QErrorCallback, QLearning, q_values

UNIFORM = dict(exploration_initial_eps=1.0, exploration_final_eps=1.0)  # a uniformly random behaviour policy


@pytest.mark.parametrize(
    ("env_id", "kwargs", "steps"),
    [("DGQL/LineGrid-v0", {"length": 6, "max_episode_steps": 12}, 20_000), ("DGQL/RoomsGrid-v0", {}, 60_000)],
)
def test_converges_to_value_iteration_q_star(env_id, kwargs, steps):
    # Off-policy Q-learning from a random behaviour policy visits every (s, a); the env is deterministic,
    # so a constant step size converges. Time-limit truncations must bootstrap, or Q would be biased low.
    env = gym.make(env_id, **kwargs)
    model = QLearning("TabularPolicy", env, learning_rate=0.5, gamma=0.9, seed=0, **UNIFORM)
    model.learn(steps)
    base = env.unwrapped
    states = base.non_terminal_states()
    error = np.abs(model.q_table[states] - base.optimal_q(0.9)[states])
    assert error.max() < 1e-3, f"max |Q - Q*| = {error.max():.2e}"
    q_star = base.optimal_q(0.9)[states]
    greedy = model.predict(states, deterministic=True)[0]
    assert np.allclose(q_star[np.arange(len(states)), greedy], q_star.max(axis=1)), "the greedy action is optimal"


def test_same_seed_same_table_and_epsilon_schedule():
    def run(seed):
        model = QLearning("TabularPolicy", gym.make("DGQL/LineGrid-v0", length=6), seed=seed, exploration_fraction=0.5,
                          exploration_initial_eps=1.0, exploration_final_eps=0.2)  # fmt: skip
        model.learn(2_000)
        return model

    first, again, other = run(3), run(3), run(4)
    assert np.array_equal(first.q_table, again.q_table)
    assert not np.array_equal(first.q_table, other.q_table)
    assert first.exploration_rate == pytest.approx(0.2)


def test_epsilon_greedy_breaks_greedy_ties_at_random_and_predict_is_greedy():
    model = QLearning("TabularPolicy", gym.make("DGQL/LineGrid-v0", length=4), exploration_initial_eps=0.0,
                      exploration_final_eps=0.0, seed=0)  # fmt: skip
    states = np.full(400, 7)
    assert set(model.predict(states)[0]) == {0, 1, 2, 3}, "an all-zero row: every action is greedy"
    model.q_table[7, 2] = 1.0
    assert set(model.predict(states)[0]) == {2}
    assert model.predict(np.int64(7), deterministic=True)[0] == 2


def test_save_load_keeps_the_table_and_q_error_callback_reads_it(tmp_path):
    env = gym.make("DGQL/LineGrid-v0", length=6, max_episode_steps=12)
    model = QLearning("TabularPolicy", env, gamma=0.9, seed=0, **UNIFORM)
    callback = QErrorCallback(eval_freq=500)
    model.learn(3_000, callback=callback)
    assert callback.history[-1][1] < callback.history[0][1]
    states = env.unwrapped.non_terminal_states()
    assert np.array_equal(q_values(model, states), model.q_table[states])
    model.save(tmp_path / "q.zip")
    loaded = QLearning.load(tmp_path / "q.zip", env=env)
    assert np.array_equal(loaded.q_table, model.q_table) and loaded.gamma == 0.9
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 3_100


def test_several_envs_and_the_initial_value():
    vec = make_vec_env("DGQL/LineGrid-v0", n_envs=3, seed=0)
    model = QLearning("TabularPolicy", vec, initial_value=1.0, seed=0)
    assert np.all(model.q_table == 1.0)
    model.learn(600)
    assert model.num_timesteps == 600 and np.any(model.q_table < 1.0)


def test_rejects_what_it_cannot_learn():
    with pytest.raises(TypeError, match="Discrete observation"):
        QLearning("TabularPolicy", gym.make("CartPole-v1"))
    line = gym.make("DGQL/LineGrid-v0")
    with pytest.raises(ValueError, match="step size"):
        QLearning("TabularPolicy", line, learning_rate=0.0)
    with pytest.raises(ValueError, match="gamma"):
        QLearning("TabularPolicy", line, gamma=1.0)
    with pytest.raises(ValueError, match="exploration_final_eps"):
        QLearning("TabularPolicy", line, exploration_final_eps=1.5)
    with pytest.raises(ValueError, match="CPU"):
        QLearning("TabularPolicy", line, device="cuda")


def test_yaml_has_a_plain_and_a_dgql_entry_for_every_gridworld():
    import yaml

    from dgql_sb3.zoo import HYPERPARAMS_DIR

    config = yaml.safe_load((HYPERPARAMS_DIR / "qlearning.yml").read_text())
    for env_id in dgql_envs.GRIDWORLDS:
        assert config[env_id]["policy"] == "TabularPolicy" and "callback" not in config[env_id]
        curriculum = config[env_id.replace("-v0", "Replay-v0")]["callback"][0]["dgql_sb3.CurriculumCallback"]
        assert curriculum["threshold"] == 0.8 and curriculum["stage_check"] == "evaluation"
