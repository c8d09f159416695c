"""Start-state reuse: the pool's semantics and the wrapper's use of it (gridworlds; BinGrasp in test_bingrasp)."""

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs
from dgql_envs import Demo, DemoSet, make_replay_env
from dgql_envs.start_pool import StartPool, validate_pool_settings
from dgql_envs.wrappers import ReplaySettings


def test_pool_fills_first_then_reuses_by_chance():
    rng = np.random.default_rng(0)
    pool = StartPool(capacity=3, fresh_replay_share=0.25)
    for i in range(3):
        assert pool.wants_fresh_replay(rng)  # not full: always a fresh replay, no draw needed
        pool.add(np.array([float(i)]), demo_index=i)
    fresh = [pool.wants_fresh_replay(rng) for _ in range(4000)]
    assert 0.22 < np.mean(fresh) < 0.28
    drawn = {float(pool.draw(rng).state[0]) for _ in range(200)}
    assert drawn == {0.0, 1.0, 2.0}  # uniform over all pooled states


def test_pool_replaces_the_oldest_state_when_full_and_copies_what_it_keeps():
    pool = StartPool(capacity=2, fresh_replay_share=1.0)
    state = np.array([1.0])
    pool.add(state, 0)
    state[0] = 99.0  # the caller's array changes; the pooled copy must not
    pool.add(np.array([2.0]), 1)
    pool.add(np.array([3.0]), 2)  # replaces [1.0], the oldest
    rng = np.random.default_rng(0)
    assert {float(pool.draw(rng).state[0]) for _ in range(100)} == {2.0, 3.0}
    pool.clear()
    assert len(pool) == 0
    with pytest.raises(LookupError, match="empty"):
        pool.draw(rng)


@pytest.mark.parametrize("size, share", [(-1, 0.5), (1.5, 0.5), (True, 0.5), (4, -0.1), (4, 1.5), (4, float("nan"))])
def test_bad_pool_settings_are_refused(size, share):
    with pytest.raises(ValueError, match="start_pool_size|fresh_replay_share"):
        validate_pool_settings(size, share)


def _line_env(**kwargs):
    return gym.make("DGQL/LineGridReplay-v0", replay_noise=0.3, **kwargs)


def test_reuse_restores_replayed_states_counts_them_apart_and_keeps_the_stream_without_it():
    env = _line_env(start_pool_size=8, fresh_replay_share=0.2)
    wrapper = env.get_wrapper_attr("start_pool")
    replayed_ends, restored, replay_steps = set(), [], 0
    env.reset(seed=3)
    for _ in range(300):
        obs, info = env.reset()
        if info["restored_start"]:
            assert info["replay_steps"] == 0 and info["replay_attempts"] == 0
            restored.append(int(obs))
        else:
            replayed_ends.add(int(obs))
            replay_steps += info["replay_steps"]
    assert len(wrapper) == 8
    assert 0.7 * 300 < len(restored) < 0.85 * 300  # first 8 fresh, then ~80% restored
    assert set(restored) <= replayed_ends  # a restored start is one a noisy replay reached
    assert env.get_wrapper_attr("total_restored_starts") == len(restored)
    assert env.get_wrapper_attr("total_replay_steps") == replay_steps + 18  # + the seeding reset's replay
    # Off (the default) and size 0 give the same reset stream as before the option existed.
    plain, off = _line_env(), _line_env(start_pool_size=0)
    a = [plain.reset(seed=5)[0]] + [plain.reset()[0] for _ in range(30)]
    b = [off.reset(seed=5)[0]] + [off.reset()[0] for _ in range(30)]
    assert a == b


def test_a_stage_change_empties_the_pool_and_restored_starts_match_the_stage():
    env = _line_env(start_pool_size=4, fresh_replay_share=0.0, curriculum_stage=19)
    env.reset(seed=0)
    for _ in range(10):
        env.reset()
    pool = env.get_wrapper_attr("start_pool")
    assert len(pool) == 4
    env.get_wrapper_attr("set_curriculum_stage")(19)  # the same stage keeps the pool
    assert len(pool) == 4
    env.get_wrapper_attr("set_curriculum_stage")(5)
    assert len(pool) == 0
    infos = [env.reset()[1] for _ in range(10)]
    assert [i["restored_start"] for i in infos] == [False] * 4 + [True] * 6
    assert all(i["curriculum_stage"] == 5 for i in infos)


def test_reuse_is_refused_for_an_env_that_cannot_capture_its_state():
    env = gym.make("FrozenLake-v1", is_slippery=False)
    env.reset(seed=0)
    demo = Demo(actions=np.array([2, 2, 1, 1, 1, 2]), rewards=np.zeros(6), success=True, reset_seed=0)
    demos = DemoSet("FrozenLake-v1", {"is_slippery": False}, (demo,), dgql_envs.__version__)
    with pytest.raises(TypeError, match="capture_state.*start_pool_size=0"):
        make_replay_env("FrozenLake-v1", demos, ReplaySettings(start_pool_size=4), is_slippery=False)
    make_replay_env("FrozenLake-v1", demos, ReplaySettings(start_pool_size=0), is_slippery=False).reset(seed=0)
