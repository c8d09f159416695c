"""Every registered DGQL id: env checkers, determinism, pickling, vectorisation, the replay curriculum."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import dgql_envs
from dgql_envs import Demo, DemoSet, EnvMaker, load_demos, make_replay_env
from dgql_envs.wrappers import ReplaySettings

# DGQL/Guided-v0 wraps another id around a guide model it must be given: tests/test_guide.py covers it.
ALL_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("DGQL/") and env_id != "DGQL/Guided-v0")
ROBOT_IDS = {env_id for env_id in ALL_IDS if "BinGrasp" in env_id}
REPLAY_IDS = [env_id for env_id in ALL_IDS if env_id.endswith("Replay-v0")]


def _params(ids):
    return [pytest.param(i, marks=pytest.mark.robot) if i in ROBOT_IDS else i for i in ids]


def _make(env_id, **kwargs):
    if env_id in ROBOT_IDS:
        pytest.importorskip("dgql_envs.bingrasp._robosuite")  # the quiet, headless robosuite import
    return gym.make(env_id, **kwargs)


def test_every_gridworld_has_a_plain_and_a_replay_id():
    for env_id in dgql_envs.GRIDWORLDS:
        assert env_id in ALL_IDS and env_id.replace("-v0", "Replay-v0") in REPLAY_IDS


@pytest.mark.parametrize("env_id", _params(ALL_IDS))
def test_env_checkers_pass(env_id):
    env = _make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env, warn=False)


@pytest.mark.parametrize("env_id", _params(REPLAY_IDS))
def test_env_checkers_pass_with_demos_at_several_stages(env_id):
    num_stages = _make(env_id).get_wrapper_attr("num_stages")
    for stage in sorted({0, num_stages // 2, num_stages - 1}):
        env = _make(env_id, curriculum_stage=stage, replay_noise=0.1)
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=False)
        _, info = env.reset(seed=0)
        assert info["curriculum_stage"] == stage


def _rollout(env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    trace = [(np.asarray(obs).copy(), dict(info))]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        trace.append((np.asarray(obs).copy(), reward, terminated, truncated, dict(info)))
        if terminated or truncated:
            obs, info = env.reset()
            trace.append((np.asarray(obs).copy(), dict(info)))
    return trace


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for u, v in zip(x, y):
            if isinstance(u, np.ndarray):
                np.testing.assert_array_equal(u, v)
            else:
                assert u == v


@pytest.mark.parametrize("env_id", _params(ALL_IDS))
def test_same_seed_gives_the_same_episodes_including_replay_noise(env_id):
    kwargs = {"replay_noise": 0.3} if env_id in REPLAY_IDS else {}
    steps = 25 if env_id in ROBOT_IDS else 60  # a robosuite step costs ~10 ms
    a = _rollout(_make(env_id, **kwargs), seed=3, steps=steps)
    b = _rollout(_make(env_id, **kwargs), seed=3, steps=steps)
    _same(a, b)


def test_different_seeds_give_different_noisy_replays():
    starts = {gym.make("DGQL/MazeGridReplay-v0", replay_noise=0.5).reset(seed=s)[0] for s in range(12)}
    assert len(starts) > 1


@pytest.mark.parametrize("env_id", _params(ALL_IDS))
def test_env_pickles_and_behaves_the_same_after(env_id):
    kwargs = {"replay_noise": 0.2} if env_id in REPLAY_IDS else {}
    env = _make(env_id, **kwargs)
    if env_id not in ROBOT_IDS:  # a robosuite env holds ctypes pointers; its constructor (EnvMaker) pickles
        clone = pickle.loads(pickle.dumps(env))
        _same(_rollout(env, seed=1), _rollout(clone, seed=1))
    maker = pickle.loads(pickle.dumps(EnvMaker(env_id, **kwargs)))
    steps = 10 if env_id in ROBOT_IDS else 60
    _same(_rollout(maker(), seed=2, steps=steps), _rollout(_make(env_id, **kwargs), seed=2, steps=steps))


@pytest.mark.parametrize("vec_cls", [DummyVecEnv, SubprocVecEnv])
def test_set_curriculum_stage_through_vec_envs(vec_cls):
    env_fns = [EnvMaker("DGQL/LineGridReplay-v0", replay_noise=0.0) for _ in range(2)]
    vec = vec_cls(env_fns) if vec_cls is DummyVecEnv else vec_cls(env_fns, start_method="forkserver")
    try:
        assert vec.get_attr("curriculum_stage") == [19, 19]
        assert vec.get_attr("num_stages") == [20, 20]
        vec.env_method("set_curriculum_stage", 5)
        assert vec.get_attr("curriculum_stage") == [5, 5]
        obs = vec.reset()
        # Stage 5 of 20 replays floor(19 * 5 / 20) = 4 steps right of the start cell (23).
        assert list(obs) == [27, 27]
        if vec_cls is DummyVecEnv:
            with pytest.raises(ValueError, match="out of range"):
                vec.env_method("set_curriculum_stage", 20, indices=[0])
    finally:
        vec.close()


def test_out_of_range_stage_kills_a_subprocess_worker_loudly():
    # SB3's SubprocVecEnv worker re-raises and exits: the ValueError is printed by the worker and the
    # parent sees the broken pipe. CurriculumCallback never sends an invalid stage.
    vec = SubprocVecEnv([EnvMaker("DGQL/LineGridReplay-v0")], start_method="forkserver")
    with pytest.raises((EOFError, BrokenPipeError)):
        vec.env_method("set_curriculum_stage", 20)
    for process in vec.processes:
        process.join(timeout=10)
        assert process.exitcode not in (0, None)


def test_invalid_stage_and_kwargs_raise_at_construction():
    with pytest.raises(ValueError, match=r"must be in \[0, 19\]"):
        gym.make("DGQL/LineGridReplay-v0", curriculum_stage=20)
    with pytest.raises(ValueError, match="need demos"):
        gym.make("DGQL/LineGrid-v0", curriculum_stage=3)
    with pytest.raises(ValueError, match="replay_noise"):
        gym.make("DGQL/LineGridReplay-v0", replay_noise=-1)
    with pytest.raises(ValueError, match="probability"):
        gym.make("DGQL/LineGridReplay-v0", replay_noise=1.5)
    with pytest.raises(ValueError, match="num_stages"):
        gym.make("DGQL/LineGridReplay-v0", num_stages=0)
    with pytest.raises(FileNotFoundError):
        gym.make("DGQL/LineGrid-v0", demos="demos/does-not-exist.npz")


def test_reset_info_and_replay_counting():
    env = gym.make("DGQL/LineGridReplay-v0", curriculum_stage=10)
    obs, info = env.reset(seed=0)
    assert info["curriculum_stage"] == 10 and info["demo_index"] == 0
    assert info["replay_steps"] == 9 and info["replay_attempts"] == 1 and not info["replay_fallback"]
    assert obs == 23 + 9
    env.reset()
    assert env.get_wrapper_attr("total_replay_steps") == 18


def test_replayed_steps_do_not_eat_into_the_time_limit():
    env = gym.make("DGQL/LineGridReplay-v0")  # stage 19: 18 steps replayed, one cell from the goal
    env.reset(seed=0)
    for t in range(1, 41):
        _, _, terminated, truncated, _ = env.step(0)  # walk away from the goal
        assert not terminated
        assert truncated == (t == 40)


def test_a_replay_that_ends_the_episode_is_retried_then_falls_back_to_the_demo_start(tmp_path):
    # A demo that walks into the goal and beyond: replaying more than 5 actions always terminates.
    overshoot = Demo(
        actions=np.array([2] * 5 + [0] * 5), rewards=np.zeros(10), success=True, reset_seed=0,
        initial_state=np.array([9.0]),
    )
    demos = DemoSet("DGQL/LineGrid-v0", {"length": 6}, (overshoot,), dgql_envs.__version__)
    env = gym.make("DGQL/LineGrid-v0", length=6, demos=demos, curriculum_stage=8, max_episode_steps=12)
    obs, info = env.reset(seed=0)
    assert info["replay_fallback"] and info["replay_attempts"] == 10
    assert info["replay_steps"] == 10 * 5  # each attempt ended on its 5th action; all are counted
    assert obs == 9  # the demo's initial state
    short = gym.make("DGQL/LineGrid-v0", length=6, demos=demos, curriculum_stage=4, max_episode_steps=12)
    obs, info = short.reset(seed=0)  # floor(10 * 4 / 11) = 3 actions: no goal reached
    assert not info["replay_fallback"] and obs == 12


def test_demo_is_chosen_at_random_from_the_set(line_demos):
    demo = load_demos(line_demos)[0]
    three = DemoSet("DGQL/LineGrid-v0", {"length": 6}, (demo, demo, demo), dgql_envs.__version__)
    env = gym.make("DGQL/LineGrid-v0", length=6, demos=three, max_episode_steps=12)
    env.reset(seed=0)
    chosen = [env.reset()[1]["demo_index"] for _ in range(60)]
    assert set(chosen) == {0, 1, 2}


def _frozen_lake_demos(is_slippery=False):
    env = gym.make("FrozenLake-v1", is_slippery=False)
    env.reset(seed=0)
    actions = np.array([2, 2, 1, 1, 1, 2])  # right, right, down, down, down, right: avoids the holes
    rewards = []
    for action in actions:
        _, reward, terminated, _, _ = env.step(action)
        rewards.append(reward)
    assert terminated and rewards[-1] == 1.0
    demo = Demo(actions=actions, rewards=np.array(rewards), success=True, reset_seed=0)
    return DemoSet("FrozenLake-v1", {"is_slippery": is_slippery}, (demo,), dgql_envs.__version__)


def test_replay_on_an_env_this_project_did_not_write():
    env = make_replay_env("FrozenLake-v1", _frozen_lake_demos(), is_slippery=False)
    assert isinstance(env, gym.wrappers.TimeLimit)  # the id's own limit, outside the replay
    assert env.get_wrapper_attr("num_stages") == 7
    expected = {6: 14, 3: 2, 0: 0}  # floor(6 * L / 7) = 5, 2, 0 steps along the path
    for stage, cell in expected.items():
        env.get_wrapper_attr("set_curriculum_stage")(stage)
        obs, info = env.reset(seed=1)
        assert obs == cell and info["curriculum_stage"] == stage
    gym_check_env(env, skip_render_check=True)
    with pytest.raises(dgql_envs.DemoMismatchError, match="is_slippery"):
        make_replay_env("FrozenLake-v1", _frozen_lake_demos(), is_slippery=True)
    with pytest.raises(dgql_envs.DemoMismatchError, match="CliffWalking"):
        make_replay_env("CliffWalking-v1", _frozen_lake_demos())


def test_slippery_env_gets_fresh_dynamics_noise_per_episode():
    # With a slippery floor, reseeding the env from the demo's seed alone would repeat the same slips.
    demos = _frozen_lake_demos(is_slippery=True)  # the path recorded without slips, labelled slippery
    env = make_replay_env("FrozenLake-v1", demos, ReplaySettings(curriculum_stage=6), is_slippery=True)
    env.reset(seed=0)
    ends = {env.reset()[0] for _ in range(40)}
    assert len(ends) > 1
