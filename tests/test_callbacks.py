"""The SB3 callbacks on real short DQN runs."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv

import dgql_envs
from dgql_envs import EnvMaker
from dgql_envs.wrappers import SuccessFromReturn
from dgql_sb3 import CurriculumCallback, QErrorCallback, QLearning, SuccessEvalCallback, q_error, q_values

FAST_DQN = dict(
    learning_rate=1e-3, learning_starts=50, batch_size=32, train_freq=1, target_update_interval=1, tau=0.05,
    exploration_fraction=0.3, exploration_final_eps=0.1, policy_kwargs=dict(net_arch=[32]),
)


def _line6(line_demos, **kwargs):
    return gym.make("DGQL/LineGrid-v0", length=6, max_episode_steps=12, demos=line_demos, **kwargs)


def test_curriculum_callback_walks_the_stage_back_on_a_real_run(line_demos, tmp_path):
    env = _line6(line_demos, replay_noise=0.1)
    model = DQN("MlpPolicy", env, seed=0, **FAST_DQN)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = CurriculumCallback(threshold=0.8, eval_freq=100, n_eval_episodes=5)
    model.learn(3000, callback=callback)
    stages = [record.stage for record in callback.history]
    assert stages[0] <= 5 and stages[-1] == 0, f"the curriculum should reach stage 0, got {stages}"
    assert np.all(np.diff(stages) <= 0) and np.all(np.diff(stages) >= -1), "one stage back at most per evaluation"
    for before, after in zip(callback.history, callback.history[1:]):
        if after.stage < before.stage:
            assert after.success >= 0.8 and after.evaluated_stage == before.stage
    assert env.get_wrapper_attr("curriculum_stage") == 0 == model.dgql_curriculum_stage
    assert callback.replay_steps() == env.get_wrapper_attr("total_replay_steps") > 0
    log = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"curriculum/stage", "curriculum/success", "curriculum/replay_steps", "curriculum/eval_steps"} <= set(log)


def test_stage_survives_save_and_resume(line_demos, tmp_path):
    env = _line6(line_demos)
    model = DQN("MlpPolicy", env, seed=1, **FAST_DQN)
    callback = CurriculumCallback(threshold=0.01, eval_freq=50, n_eval_episodes=1)
    model.learn(150, callback=callback)  # threshold near 0: a stage back at most every evaluation
    reached = callback.stage
    assert reached < 5
    model.save(tmp_path / "model.zip")
    fresh_env = _line6(line_demos)
    assert fresh_env.get_wrapper_attr("curriculum_stage") == 5
    loaded = DQN.load(tmp_path / "model.zip", env=fresh_env)
    assert loaded.dgql_curriculum_stage == reached
    resumed = CurriculumCallback(threshold=1.0, eval_freq=10_000, n_eval_episodes=1)
    loaded.learn(10, callback=resumed, reset_num_timesteps=False)
    assert fresh_env.get_wrapper_attr("curriculum_stage") == reached == resumed.stage


def test_stage_is_set_on_every_subprocess_env_and_the_eval_env():
    vec = make_vec_env(
        EnvMaker("DGQL/LineGridReplay-v0"), n_envs=2, vec_env_cls=SubprocVecEnv,
        vec_env_kwargs={"start_method": "forkserver"},
    )
    try:
        model = DQN("MlpPolicy", vec, seed=0, **FAST_DQN)
        callback = CurriculumCallback(threshold=0.01, eval_freq=20, n_eval_episodes=1)
        model.learn(200, callback=callback)
        assert callback.stage < 19
        assert vec.get_attr("curriculum_stage") == [callback.stage] * 2
        assert callback.eval_env.get_attr("curriculum_stage") == [callback.stage]
    finally:
        vec.close()


def test_curriculum_callback_rejects_envs_without_demos_and_bad_arguments():
    model = DQN("MlpPolicy", gym.make("DGQL/LineGrid-v0"), **FAST_DQN)
    with pytest.raises(ValueError, match="demos="):
        model.learn(10, callback=CurriculumCallback())
    with pytest.raises(ValueError, match="threshold"):
        CurriculumCallback(threshold=0)
    with pytest.raises(ValueError, match="eval_freq"):
        CurriculumCallback(eval_freq=0)


def test_eval_env_cannot_be_rebuilt_from_a_replay_env_made_outside_gym_make():
    from tests.test_envs import _frozen_lake_demos

    def make():
        env = dgql_envs.make_replay_env("FrozenLake-v1", _frozen_lake_demos(), is_slippery=False)
        return SuccessFromReturn(env, min_return=1.0)

    model = DQN("MlpPolicy", make(), **FAST_DQN)
    with pytest.raises(ValueError, match="pass eval_env"):
        model.learn(10, callback=CurriculumCallback())
    callback = CurriculumCallback(eval_env=make(), eval_freq=10, n_eval_episodes=1)
    model.learn(20, callback=callback)
    assert len(callback.history) == 2


def test_q_error_callback_matches_a_direct_computation_and_falls_with_learning():
    env = gym.make("DGQL/LineGridReplay-v0", replay_noise=0.1)
    model = DQN("MlpPolicy", env, seed=0, gamma=0.9, **FAST_DQN)
    callback = QErrorCallback(eval_freq=500)
    model.learn(2000, callback=[callback, CurriculumCallback(eval_freq=100, n_eval_episodes=5)])
    base = env.unwrapped
    states = base.non_terminal_states()
    expected = q_error(q_values(model, states), base.optimal_q(0.9)[states])
    assert callback.measure() == pytest.approx(expected)
    assert callback.history[-1][1] < callback.history[0][1]
    with pytest.raises(ValueError, match="shape"):
        q_error(np.zeros((3, 4)), np.zeros((4, 4)))


def test_q_error_callback_needs_exact_values():
    model = DQN("MlpPolicy", gym.make("FrozenLake-v1"), **FAST_DQN)
    with pytest.raises(ValueError, match="optimal_q"):
        model.learn(10, callback=QErrorCallback())


def test_success_eval_callback_reads_is_success(line_demos):
    model = DQN("MlpPolicy", _line6(line_demos), seed=0, **FAST_DQN)
    callback = SuccessEvalCallback(gym.make("DGQL/LineGrid-v0", length=6, max_episode_steps=12), eval_freq=100,
                                   n_eval_episodes=2)
    model.learn(300, callback=callback)
    assert [t for t, _ in callback.history] == [100, 200, 300]
    assert all(s in (0.0, 0.5, 1.0) for _, s in callback.history)


def test_eval_every_episode_as_in_algorithm_1(line_demos):
    class EpisodeEnds(BaseCallback):
        def __init__(self):
            super().__init__()
            self.times = []

        def _on_step(self):
            if self.locals["dones"][0]:
                self.times.append(self.num_timesteps)
            return True

    env = _line6(line_demos)
    model = DQN("MlpPolicy", env, seed=0, **FAST_DQN)
    ends = EpisodeEnds()
    callback = CurriculumCallback(threshold=1.0, eval_every_episodes=1, eval_freq=10_000, n_eval_episodes=1)
    model.learn(300, callback=[ends, callback])
    above_zero = [r.timesteps for r in callback.history if r.evaluated_stage > 0]
    assert len(above_zero) > 3
    assert above_zero == ends.times[: len(above_zero)], "one evaluation at the end of every episode"
    with pytest.raises(ValueError, match="eval_every_episodes"):
        CurriculumCallback(eval_every_episodes=0)


def test_evaluations_at_stage_0_can_be_sparser(line_demos):
    """At the true start nothing is left to decide: final_stage_eval_freq thins the log-only evaluations."""
    counts = {}
    for final in (None, 25):
        model = DQN("MlpPolicy", _line6(line_demos, curriculum_stage=0), seed=0, **FAST_DQN)
        callback = CurriculumCallback(eval_freq=5, n_eval_episodes=1, final_stage_eval_freq=final)
        model.learn(100, callback=callback)
        assert {r.evaluated_stage for r in callback.history} == {0}
        counts[final] = [r.timesteps for r in callback.history]
    assert counts[None] == list(range(5, 101, 5)) and counts[25] == [25, 50, 75, 100]
    with pytest.raises(ValueError, match="final_stage_eval_freq"):
        CurriculumCallback(final_stage_eval_freq=0)


def test_an_out_of_range_stage_is_refused_in_the_parent_before_subprocess_workers_see_it(line_demos):
    # SB3's SubprocVecEnv workers die on an exception in env_method; the parent then sees a bare EOFError.
    env = make_vec_env(EnvMaker("DGQL/LineGrid-v0", length=6, demos=line_demos), n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = DQN("MlpPolicy", env, seed=0, **FAST_DQN)
        model.dgql_curriculum_stage = 99  # e.g. a model saved on a longer demo set
        callback = CurriculumCallback(threshold=0.8, eval_freq=100, n_eval_episodes=1)
        with pytest.raises(ValueError, match=r"curriculum stage 99 is out of range.*\[0, 5\]"):
            model.learn(10, callback=callback)
        assert env.get_attr("curriculum_stage") == [5, 5]  # the workers are alive and unchanged
    finally:
        env.close()


def test_envs_with_different_numbers_of_stages_are_refused(line_demos):
    env = _line6(line_demos)
    eval_env = _line6(line_demos, num_stages=3)
    model = DQN("MlpPolicy", env, seed=0, **FAST_DQN)
    with pytest.raises(ValueError, match="same number of stages"):
        model.learn(10, callback=CurriculumCallback(eval_env=eval_env, eval_freq=100, n_eval_episodes=1))


def test_a_short_dgql_run_writes_the_curriculum_scalars_to_a_tensorboard_event_file(line_demos, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = DQN("MlpPolicy", _line6(line_demos), seed=0, tensorboard_log=str(tmp_path), **FAST_DQN)
    model.learn(300, callback=CurriculumCallback(threshold=0.8, eval_freq=50, n_eval_episodes=2), tb_log_name="dgql")
    event_files = list(tmp_path.glob("dgql_1/events.out.tfevents.*"))
    assert len(event_files) == 1
    events = EventAccumulator(str(event_files[0]))
    events.Reload()
    assert {"curriculum/stage", "curriculum/success"} <= set(events.Tags()["scalars"])
    stages = [event.value for event in events.Scalars("curriculum/stage")]
    successes = [event.value for event in events.Scalars("curriculum/success")]
    assert stages and all(0 <= stage <= 5 for stage in stages)
    assert successes and all(0.0 <= success <= 1.0 for success in successes)


def test_tensorboard_is_installed_by_the_set_up():
    # SB3's tensorboard_log= and rl_zoo3 -tb fail with "tensorboard is not installed" without it.
    from pathlib import Path

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]
    assert any(requirement.startswith("tensorboard") for requirement in project["dependencies"])


class _EpisodeEnds(BaseCallback):
    """Timesteps at which env 0's episodes end."""

    def __init__(self):
        super().__init__()
        self.times = []

    def _on_step(self):
        if self.locals["dones"][0]:
            self.times.append(self.num_timesteps)
        return True


def test_training_episode_checks_step_the_stage_on_a_real_run(line_demos, tmp_path):
    env = _line6(line_demos, replay_noise=0.1)
    model = QLearning("TabularPolicy", env, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    ends = _EpisodeEnds()
    callback = CurriculumCallback(threshold=0.8, stage_check="training", window=5)
    model.learn(3000, callback=[ends, callback])
    assert callback.eval_env is None and callback.eval_steps == 0, "no evaluation episodes in this mode"
    stages = [record.stage for record in callback.history]
    assert stages[-1] == 0 == env.get_wrapper_attr("curriculum_stage") == model.dgql_curriculum_stage
    assert np.all(np.diff(stages) <= 0) and np.all(np.diff(stages) >= -1)
    changes = [after for before, after in zip(callback.history, callback.history[1:]) if after.stage < before.stage]
    assert len(changes) >= 4
    for record in changes:
        assert record.success >= 0.8 and record.evaluated_stage == record.stage + 1
    # Each decision needs `window` episodes that *started* at the stage: the episode reset in the step of
    # a change began at the old stage, so at least window + 1 episode ends lie between two changes.
    change_times = [callback.history[0].timesteps] + [r.timesteps for r in changes]
    for previous, current in zip(change_times[1:], change_times[2:]):
        between = [t for t in ends.times if previous < t <= current]
        assert len(between) >= 6, f"{len(between)} episode ends between changes at {previous} and {current}"
    assert all(record.timesteps in ends.times for record in callback.history), "checks happen at episode ends only"
    log = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"curriculum/stage", "curriculum/success", "curriculum/replay_steps", "curriculum/eval_steps"} <= set(log)


def test_training_episode_checks_resume_with_the_windows_stage(line_demos, tmp_path):
    env = _line6(line_demos, replay_noise=0.1)
    model = QLearning("TabularPolicy", env, seed=1)
    callback = CurriculumCallback(threshold=0.8, stage_check="training", window=4)
    for _ in range(100):  # stop learning with the curriculum between its ends and the window part full
        model.learn(5, callback=callback, reset_num_timesteps=False)
        reached, window = callback.stage, list(model.dgql_curriculum_window)
        if 0 < reached < 5 and 0 < len(window) < 4:
            break
    assert 0 < reached < 5 and 0 < len(window) < 4, (reached, window)
    model.save(tmp_path / "q.zip")
    fresh_env = _line6(line_demos)
    loaded = QLearning.load(tmp_path / "q.zip", env=fresh_env)
    assert loaded.dgql_curriculum_stage == reached and loaded.dgql_curriculum_window == window
    resumed = CurriculumCallback(threshold=1.0, stage_check="training", window=4)
    loaded.learn(1, callback=resumed, reset_num_timesteps=False)
    assert fresh_env.get_wrapper_attr("curriculum_stage") == reached == resumed.stage
    assert resumed.window_outcomes[: len(window)] == window  # the partly filled window goes on


def _check_gate_decisions(callback, threshold):
    """Every check of a relative-gate run moved the stage exactly when the gate rule says."""
    best = None
    for record in callback.history:
        rule = record.success > 0 and record.success >= threshold * (best or 0.0)
        moved = record.stage < record.evaluated_stage
        assert moved == (rule and record.evaluated_stage > 0), (record, best)
        best = record.success if best is None else max(best, record.success)
    assert callback.best_success == best


def test_relative_gate_moves_on_below_beta_as_jsrl_does(line_demos, tmp_path):
    # A behaviour policy that stays random: its success at a stage stays below an absolute 0.9, so
    # only a gate relative to the best success so far lets the curriculum move.
    random_q = dict(exploration_initial_eps=1.0, exploration_final_eps=1.0)
    runs = {}
    for gate in ("absolute", "relative"):
        env = _line6(line_demos, replay_noise=0.1)
        model = QLearning("TabularPolicy", env, seed=0, **random_q)
        callback = CurriculumCallback(threshold=0.9, stage_check="training", window=20, gate=gate)
        model.learn(4000, callback=callback)
        runs[gate] = (model, callback)
    absolute, relative = runs["absolute"][1], runs["relative"][1]
    assert max(r.success for r in absolute.history) < 0.9 and absolute.stage == 5, "absolute 0.9: no stage passed"
    moves = [r for r in relative.history if r.stage < r.evaluated_stage]
    assert len(moves) >= 2 and all(r.success < 0.9 for r in moves), [(r.evaluated_stage, r.success) for r in moves]
    _check_gate_decisions(relative, 0.9)
    model = runs["relative"][0]
    assert model.dgql_curriculum_best == relative.best_success > 0
    model.save(tmp_path / "q.zip")
    loaded = QLearning.load(tmp_path / "q.zip", env=_line6(line_demos))
    resumed = CurriculumCallback(threshold=0.9, stage_check="training", window=20, gate="relative")
    loaded.learn(1, callback=resumed, reset_num_timesteps=False)
    assert resumed.best_success == relative.best_success and resumed.stage == relative.stage


def test_gate_must_be_known():
    with pytest.raises(ValueError, match="gate must be one of"):
        CurriculumCallback(gate="jsrl")


def test_training_episode_checks_need_is_success_and_valid_arguments():
    from tests.test_envs import _frozen_lake_demos

    env = dgql_envs.make_replay_env("FrozenLake-v1", _frozen_lake_demos(), is_slippery=False)
    model = QLearning("TabularPolicy", env, seed=0, exploration_initial_eps=1.0, exploration_final_eps=1.0)
    with pytest.raises(KeyError, match="is_success"):
        model.learn(200, callback=CurriculumCallback(stage_check="training", window=1))
    with pytest.raises(ValueError, match="stage_check"):
        CurriculumCallback(stage_check="greedy")
    with pytest.raises(ValueError, match="window"):
        CurriculumCallback(stage_check="training", window=0)


def test_success_eval_callback_calls_its_child_after_every_evaluation(line_demos):
    class StopWhenSolved(BaseCallback):
        def _on_step(self):
            return self.parent.last_success < 1.0

    model = QLearning("TabularPolicy", _line6(line_demos), seed=0)
    callback = SuccessEvalCallback(
        gym.make("DGQL/LineGrid-v0", length=6, max_episode_steps=12), eval_freq=50, n_eval_episodes=1,
        callback_after_eval=StopWhenSolved(),
    )
    model.learn(20_000, callback=[callback, CurriculumCallback(stage_check="training", window=3)])
    assert callback.history[-1][1] == 1.0 == callback.last_success and model.num_timesteps < 20_000
