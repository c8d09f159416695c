"""BinGrasp: registration, API checks, determinism, exact restore, replay fidelity, expert, demos, SB3."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dgql_envs.bingrasp._robosuite")  # robosuite, quietly; skips without the robot extra

import gymnasium as gym  # noqa: E402

import dgql_envs  # noqa: E402
from dgql_envs.bingrasp import BINGRASP_IDS, DEMO_ENV_ID  # noqa: E402
from dgql_envs.bingrasp.env import BinGraspEnv  # noqa: E402
from dgql_envs.bingrasp.expert import ScriptedGraspExpert, model_fingerprint, run_expert_episode  # noqa: E402
from dgql_envs.demos import Demo, DemoFormatError, DemoMismatchError, DemoSet, load_demos  # noqa: E402
from dgql_envs.replay import replay_length  # noqa: E402

pytestmark = pytest.mark.robot

SHIPPED = ("bingrasp_100.npz", "bingrasp_1000.npz")


@pytest.fixture(scope="module")
def state_env():
    env = BinGraspEnv(observation="state")
    yield env
    env.close()


@pytest.fixture(scope="module")
def image_env():
    env = BinGraspEnv(observation="image", image_size=48)
    yield env
    env.close()


@pytest.fixture(scope="module")
def demos_100() -> DemoSet:
    return load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))


def _tiny_demo_set(state_env: BinGraspEnv, seeds=(0, 1)) -> DemoSet:
    demos = []
    for seed in seeds:
        actions, rewards, success, initial_state = run_expert_episode(state_env, seed)
        demos.append(Demo(actions, rewards, success, seed, initial_state))
    return DemoSet(DEMO_ENV_ID, {"time_limit": 100}, tuple(demos), dgql_envs.__version__)


def _grip_path(env: BinGraspEnv, actions: np.ndarray) -> np.ndarray:
    path = []
    for action in actions:
        env.replay_step(action)
        path.append(env.grip_position)
    return np.array(path)


# -- registration -----------------------------------------------------------------------------------
def test_import_does_not_load_robosuite():
    code = (
        "import sys, dgql_envs, gymnasium as gym; assert 'DGQL/BinGrasp-v0' in gym.registry; "
        "print('robosuite' in sys.modules or 'mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_registered_ids():
    assert set(BINGRASP_IDS) <= set(gym.registry)
    assert BinGraspEnv.DEMO_IGNORED_KWARGS == ("observation", "image_size", "render_detail", "time_limit")


# -- API checks ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ["DGQL/BinGrasp-v0", "DGQL/BinGraspState-v0", "DGQL/BinGraspStateReplay-v0"])
def test_check_env_gymnasium_and_sb3(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    kwargs = {"image_size": 48} if "State" not in env_id else {}
    env = gym.make(env_id, **kwargs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env.unwrapped if "Replay" not in env_id else env, skip_render_check=True)
            sb3_check_env(env, warn=False)
    finally:
        env.close()


def test_check_env_image_with_demos(demos_100):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("DGQL/BinGrasp-v0", demos=demos_100, curriculum_stage=5, num_stages=10, image_size=48)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env, skip_render_check=True)
            sb3_check_env(env, warn=False)
    finally:
        env.close()


def test_spaces_and_episode_end(state_env):
    obs, info = state_env.reset(seed=3)
    assert state_env.observation_space.contains(obs) and info["is_success"] is False
    terminate = np.array([0, 0, 0, 0, -1, 1], dtype=np.float32)
    obs, reward, terminated, truncated, info = state_env.step(terminate)
    assert (reward, terminated, truncated, info["is_success"]) == (0.0, True, False, False)
    short = BinGraspEnv(observation="state", time_limit=3)
    try:
        short.reset(seed=0)
        ends = [short.step(np.zeros(6, dtype=np.float32))[2:4] for _ in range(3)]
        assert ends == [(False, False), (False, False), (False, True)]
    finally:
        short.close()
    with pytest.raises(ValueError, match="6 finite numbers"):
        state_env.step(np.zeros(5))


def test_image_observation(image_env):
    obs, _ = image_env.reset(seed=0)
    assert obs.shape == (48, 48, 3) and obs.dtype == np.uint8
    assert obs.std() > 10  # a scene, not a blank frame
    with pytest.raises(ValueError, match="observation must be one of"):
        BinGraspEnv(observation="depth")


# -- determinism and exact restore ----------------------------------------------------------------------
def test_same_seed_same_episode(image_env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(8, 6)).astype(np.float32)
    actions[:, 5] = -1
    runs = []
    for _ in range(2):
        obs, _ = image_env.reset(seed=11)
        frames = [obs] + [image_env.step(a)[0] for a in actions]
        runs.append((np.array(frames), image_env.capture_state()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    other, _ = image_env.reset(seed=12)
    assert not np.array_equal(other, runs[0][0][0])


def test_restore_is_exact_across_instances(state_env):
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, size=(15, 6))
    actions[:, 5] = -1
    state_env.reset(seed=5)
    start = state_env.capture_state()
    reference = _grip_path(state_env, actions)
    other = BinGraspEnv(observation="state")
    try:
        other.reset(seed=99)
        _grip_path(other, actions[:4])  # dirty controller and gripper state
        other.reset(seed=42)
        other.restore_state(start)
        np.testing.assert_array_equal(other.capture_state(), start)
        np.testing.assert_array_equal(_grip_path(other, actions), reference)
    finally:
        other.close()
    with pytest.raises(ValueError, match="finite vector"):
        state_env.restore_state(start[:-1])


# -- shipped demos ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_demo_sets_are_sound(name, state_env):
    path = dgql_envs.shipped_demos(name)
    assert path.stat().st_size < 20 * 2**20
    demo_set = load_demos(path)
    assert len(demo_set) == int(name.split("_")[1].split(".")[0])
    assert demo_set.env_id == DEMO_ENV_ID and demo_set.success_rate == 1.0
    assert demo_set.extras["model_sha256"] == model_fingerprint(state_env)
    assert demo_set.demos[0].observations is None and demo_set.demos[0].initial_state is not None


@pytest.mark.parametrize("name", SHIPPED)
def test_replay_fidelity_on_sampled_demos(name, state_env):
    """Reset + restore + zero-noise replay reproduces the recorded success and grip path exactly."""
    demo_set = load_demos(dgql_envs.shipped_demos(name))
    for index in np.random.default_rng(7).choice(len(demo_set), size=3, replace=False):
        demo = demo_set[int(index)]
        state_env.reset(seed=demo.reset_seed)
        np.testing.assert_array_equal(state_env.capture_state(), demo.initial_state)
        recorded = []
        for action in demo.actions:
            *_, reward = state_env.step(action)[:2]
            recorded.append(state_env.grip_position)
        assert reward == demo.rewards[-1] == 1.0
        state_env.reset(seed=demo.reset_seed + 1)
        state_env.restore_state(demo.initial_state)
        replayed = _grip_path(state_env, demo.actions[:-1])
        assert np.max(np.abs(replayed - np.array(recorded[:-1]))) <= 1e-6
        assert state_env.observe()[1]["is_success"]


def test_wrapper_replays_render_free_to_the_stage(demos_100, monkeypatch):
    env = gym.make("DGQL/BinGraspReplay-v0", image_size=48)
    base = env.unwrapped
    renders = []
    original = base._draw
    monkeypatch.setattr(base, "_draw", lambda size: renders.append(size) or original(size))
    try:
        obs, info = env.reset(seed=0)
        demo = demos_100[info["demo_index"]]
        num_stages = env.get_wrapper_attr("num_stages")
        assert info["curriculum_stage"] == num_stages - 1
        assert info["replay_steps"] == replay_length(len(demo), num_stages - 1, num_stages)
        assert obs.shape == (48, 48, 3)
        # exactly one frame: the state reached (none for the seeded reset, the restore or the replay)
        assert renders == [48]
        # the last demo action is terminate: taking it ends the episode with the demo's reward
        _, reward, terminated, truncated, step_info = env.step(demo.actions[-1])
        assert (reward, terminated, truncated, step_info["is_success"]) == (1.0, True, False, True)
    finally:
        env.close()


def test_stage_zero_starts_at_demo_scene_without_replay(demos_100):
    env = gym.make("DGQL/BinGraspState-v0", demos=demos_100, curriculum_stage=0)
    try:
        _, info = env.reset(seed=4)
        demo = demos_100[info["demo_index"]]
        assert info["replay_steps"] == 0 and replay_length(len(demo), 0, 10) == 0
        np.testing.assert_array_equal(env.unwrapped.capture_state(), demo.initial_state)
    finally:
        env.close()


# -- expert -------------------------------------------------------------------------------------------------
def test_expert_succeeds_on_a_few_scenes(state_env):
    for seed in (1000, 1001, 1002):
        actions, rewards, success, _ = run_expert_episode(state_env, seed)
        assert success and rewards[-1] == 1.0 and actions[-1][5] > 0 and len(actions) < state_env.time_limit
    with pytest.raises(RuntimeError, match="reset"):
        ScriptedGraspExpert(state_env).act()


# -- bad demo files ----------------------------------------------------------------------------------------
def test_bad_demo_files_are_rejected(tmp_path: Path, state_env):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(DemoFormatError, match="not a readable"):
        gym.make("DGQL/BinGraspState-v0", demos=garbage)
    with pytest.raises(FileNotFoundError):
        gym.make("DGQL/BinGraspState-v0", demos=tmp_path / "missing.npz")
    with pytest.raises(DemoMismatchError, match="LineGrid"):
        gym.make("DGQL/BinGraspState-v0", demos=dgql_envs.shipped_demos("linegrid.npz"))
    tiny = _tiny_demo_set(state_env, seeds=(0,))
    wrong_state = DemoSet(
        DEMO_ENV_ID,
        tiny.env_kwargs,
        (Demo(tiny[0].actions, tiny[0].rewards, True, 0, tiny[0].initial_state[:10]),),
        dgql_envs.__version__,
    )
    env = gym.make("DGQL/BinGraspState-v0", demos=wrong_state)
    with pytest.raises(ValueError, match="mjSTATE_INTEGRATION"):
        env.reset(seed=0)
    env.close()
    relabelled = DemoSet("DGQL/BinGraspState-v0", tiny.env_kwargs, tiny.demos, dgql_envs.__version__)
    with pytest.raises(DemoMismatchError, match="recorded on 'DGQL/BinGraspState-v0'"):
        gym.make("DGQL/BinGraspState-v0", demos=relabelled)


# -- SB3 through SubprocVecEnv -------------------------------------------------------------------------------
def test_sb3_short_run_in_subprocesses(demos_100):
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import SubprocVecEnv

    makers = [
        dgql_envs.EnvMaker("DGQL/BinGraspStateReplay-v0", curriculum_stage=9, num_stages=10, time_limit=20)
        for _ in range(2)
    ]
    vec_env = SubprocVecEnv(makers)
    try:
        model = SAC("MlpPolicy", vec_env, learning_starts=16, batch_size=16, policy_kwargs={"net_arch": [8]}, seed=0)
        model.learn(total_timesteps=48)
        assert model.num_timesteps >= 48
        assert vec_env.get_attr("curriculum_stage") == [9, 9]
    finally:
        vec_env.close()
