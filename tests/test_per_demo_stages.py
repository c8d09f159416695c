"""Per-demo stages (RFCL-style): the pure rules, the wrapper's sampling, and the callback on real runs."""

import json

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

import dgql_envs
from dgql_envs import Demo, DemoSet, EnvMaker
from dgql_envs.per_demo import PerDemoStages, demo_sampling_weights, per_demo_step_back, validate_per_demo_settings
from dgql_envs.replay import replay_length
from dgql_sb3 import CurriculumCallback, QLearning
from dgql_sb3.experiments.per_demo_stages import noisy_expert_demo_set

Q_LEARNING = dict(learning_rate=0.5, gamma=0.99, exploration_fraction=0.0, exploration_initial_eps=0.1,
                  exploration_final_eps=0.1)  # fmt: skip


@pytest.fixture(scope="module")
def line_set():
    """Three demos of the 8-cell line grid from its true start, of differing lengths (7 = shortest)."""
    demos = noisy_expert_demo_set("DGQL/LineGrid-v0", 3, 0.4, seed=3, env_kwargs={"length": 8})
    assert len(set(demos.lengths)) > 1, "the demos should differ in length"
    return demos


def _line8(demos, **kwargs):
    return gym.make("DGQL/LineGrid-v0", length=8, max_episode_steps=16, demos=demos, **kwargs)


# -- the pure rules -----------------------------------------------------------------------------------------


def test_a_demo_moves_back_after_m_consecutive_successes_at_its_stage_only():
    state = PerDemoStages([10, 4], num_stages=11, successes=3)
    assert state.stages.tolist() == [10, 10]
    for success in (True, True, False, True, True):  # a failure restarts the count
        assert not state.record(0, 10, success)
    assert not state.record(0, 9, True), "an episode started elsewhere (under way when the demo moved) must not count"
    assert not state.record(1, 10, True)
    assert state.record(0, 10, True)
    assert state.stages.tolist() == [9, 10] and state.streaks.tolist() == [0, 1]


def test_a_short_demo_skips_stages_that_repeat_its_start_and_delta_moves_further():
    # 4 actions under K = 11: stages 10..8 all replay 3 actions, so one move goes to stage 7 (2 actions).
    assert [replay_length(4, s, 11) for s in (10, 9, 8, 7)] == [3, 3, 2, 2]
    assert per_demo_step_back(4, 10, 11) == 8
    assert replay_length(4, per_demo_step_back(4, 10, 11), 11) == 2
    assert per_demo_step_back(10, 10, 11, delta=4) == 6
    assert per_demo_step_back(10, 2, 11, delta=4) == 0
    assert replay_length(4, 2, 11) == 0 and per_demo_step_back(4, 5, 11) == 0, "no replay is the true start"


def test_a_demo_at_stage_0_is_solved_after_m_successes_and_stays():
    state = PerDemoStages([3], num_stages=4, start_stage=0, successes=2)
    assert not state.record(0, 0, True) and not state.record(0, 0, True)
    assert state.solved.tolist() == [True] and state.stages.tolist() == [0]
    assert state.summary() == {"per_demo_stage_mean": 0.0, "per_demo_stage_max": 0, "demos_at_start": 1.0,
                               "demos_solved": 1.0}  # fmt: skip


def test_sampling_weights_follow_work_left_and_a_done_demo_is_rare():
    weights = demo_sampling_weights([10, 5, 0, 0], num_stages=11, done_weight=0.01)
    assert weights.sum() == pytest.approx(1.0)
    assert weights[0] == pytest.approx(2 * weights[1])
    assert weights[2] == weights[3] == pytest.approx(0.01 * weights[0])
    assert demo_sampling_weights([0, 0, 0], 11, 0.01) == pytest.approx([1 / 3] * 3)


def test_per_demo_state_round_trips_through_json_and_refuses_other_demos():
    state = PerDemoStages([5, 6, 7], num_stages=8, successes=2)
    state.record(2, 7, True)
    state.record(2, 7, True)
    state.record(1, 7, True)
    copy = PerDemoStages([5, 6, 7], num_stages=8, successes=2)
    copy.load_state_dict(json.loads(json.dumps(state.state_dict())))
    assert copy.state_dict() == state.state_dict()
    assert copy.stages.tolist() == [7, 7, 6] and copy.streaks.tolist() == [0, 1, 0]
    with pytest.raises(ValueError, match="same demo set"):
        PerDemoStages([5, 6], num_stages=8).load_state_dict(state.state_dict())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"successes": 0}, "per_demo_successes"),
        ({"delta": 1.5}, "per_demo_delta"),
        ({"done_weight": 0.0}, "per_demo_done_weight"),
        ({"done_weight": 2.0}, "per_demo_done_weight"),
    ],
)
def test_per_demo_settings_are_validated(kwargs, match):
    settings = {"successes": 3, "delta": 1, "done_weight": 0.01, **kwargs}
    with pytest.raises(ValueError, match=match):
        validate_per_demo_settings(**settings)


# -- the wrapper --------------------------------------------------------------------------------------------


def test_wrapper_draws_demos_by_weight_and_replays_each_at_its_own_stage(line_set):
    env = _line8(line_set, replay_noise=0.0)
    k = env.get_wrapper_attr("num_stages")
    stages = [k - 1, 3, 0]
    env.get_wrapper_attr("set_demo_stages")(stages, [0.6, 0.3, 0.1])
    assert env.get_wrapper_attr("demo_stages") == stages
    counts = np.zeros(3)
    env.reset(seed=0)
    for _ in range(1500):
        _, info = env.reset()
        demo = info["demo_index"]
        counts[demo] += 1
        assert info["curriculum_stage"] == info["demo_stage"] == stages[demo]
        assert info["replay_steps"] == replay_length(line_set.lengths[demo], stages[demo], k)
    assert counts / counts.sum() == pytest.approx([0.6, 0.3, 0.1], abs=0.04)
    _, _, _, _, step_info = env.step(0)
    assert step_info["demo_index"] == demo and step_info["demo_stage"] == stages[demo]
    env.get_wrapper_attr("set_demo_stages")(None)  # back to the global stage: no per-demo keys
    _, info = env.reset()
    assert info["curriculum_stage"] == k - 1 and "demo_stage" not in info
    assert "demo_stage" not in env.step(0)[4]


def test_wrapper_refuses_bad_per_demo_stages_and_start_reuse(line_set):
    env = _line8(line_set)
    set_stages = env.get_wrapper_attr("set_demo_stages")
    with pytest.raises(ValueError, match="one stage per demo"):
        set_stages([1, 1])
    with pytest.raises(ValueError, match="out of range"):
        set_stages([1, 1, 99])
    with pytest.raises(ValueError, match="weights"):
        set_stages([1, 1, 1], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="start reuse"):
        _line8(line_set, start_pool_size=4).get_wrapper_attr("set_demo_stages")([1, 1, 1])


def test_a_replay_fallback_reports_the_demo_start_so_the_episode_does_not_count():
    # A demo with a detour (right, left, right, right on a 3-cell line): a random prefix can hit the goal.
    plain = gym.make("DGQL/LineGrid-v0", length=3)
    plain.reset(seed=0)
    demo = Demo(np.array([2, 0, 2, 2]), np.array([0.0, 0.0, 0.0, 1.0]), True, 0, plain.unwrapped.capture_state())
    demos = DemoSet("DGQL/LineGrid-v0", {"length": 3}, (demo,), package_version=dgql_envs.__version__)
    env = gym.make("DGQL/LineGrid-v0", length=3, demos=demos, replay_noise=1.0, max_replay_attempts=1)
    env.get_wrapper_attr("set_demo_stages")([4])  # K = 5: replay 3 of the 4 actions, all random
    env.reset(seed=0)
    fallbacks = 0
    for _ in range(300):
        _, info = env.reset()
        assert info["curriculum_stage"] == 4
        if info["replay_fallback"]:
            fallbacks += 1
            assert info["demo_stage"] == 0 and env.step(1)[4]["demo_stage"] == 0
        else:
            assert info["demo_stage"] == 4
    assert fallbacks > 0
    state = PerDemoStages([4], num_stages=5, successes=1)
    assert not state.record(0, 0, True) and state.stages.tolist() == [4], "a fallback episode does not count"


# -- the callback -------------------------------------------------------------------------------------------


def test_callback_arguments_are_validated():
    with pytest.raises(ValueError, match="stage_check"):
        CurriculumCallback(per_demo=True, stage_check="evaluation")
    with pytest.raises(ValueError, match="gate"):
        CurriculumCallback(per_demo=True, gate="relative")
    with pytest.raises(ValueError, match="per_demo_successes"):
        CurriculumCallback(per_demo=True, per_demo_successes=0)
    with pytest.raises(ValueError, match="per_demo must be"):
        CurriculumCallback(per_demo="yes")
    assert CurriculumCallback(per_demo=True).stage_check == "training"
    assert CurriculumCallback().stage_check == "evaluation"


def test_per_demo_q_learning_brings_every_demo_to_its_start_and_logs(line_set, tmp_path):
    env = _line8(line_set, replay_noise=0.1)
    model = QLearning("TabularPolicy", env, seed=0, **Q_LEARNING)
    model.set_logger(configure(str(tmp_path), ["csv", "tensorboard"]))
    callback = CurriculumCallback(per_demo=True, per_demo_successes=3)
    model.learn(2000, callback=callback)
    assert callback.demo_stages is not None
    assert callback.demo_stages.stages.tolist() == [0, 0, 0] and callback.stage == 0
    assert callback.eval_env is None and callback.eval_steps == 0, "per-demo stages run no evaluation episode"
    assert env.get_wrapper_attr("demo_stages") == [0, 0, 0]
    for demo in range(3):  # each demo walked back from K - 1 to 0, one distinct start at a time
        moves = [r for r in callback.history if r.demo_index == demo]
        assert moves[0].evaluated_stage == env.get_wrapper_attr("num_stages") - 1 and moves[-1].stage == 0
        assert all(a.stage == b.evaluated_stage for a, b in zip(moves, moves[1:]))
        starts = [replay_length(line_set.lengths[demo], r.stage, env.get_wrapper_attr("num_stages")) for r in moves]
        assert np.all(np.diff(starts) == -1) or starts == [0], "each move starts one demo step earlier"
    assert callback.replay_steps() == env.get_wrapper_attr("total_replay_steps") > 0
    assert model.dgql_curriculum_per_demo["stages"] == [0, 0, 0]
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"curriculum/per_demo_stage_mean", "curriculum/demos_at_start", "curriculum/stage"} <= set(header)
    assert "curriculum/per_demo_stages" not in header, "the histogram goes to TensorBoard only"
    assert list(tmp_path.glob("events.out.tfevents*"))
    # the greedy policy then succeeds from the true start (no demos)
    true_start = gym.make("DGQL/LineGrid-v0", length=8, max_episode_steps=16)
    obs, _ = true_start.reset(seed=0)
    for _ in range(16):
        obs, _, terminated, truncated, info = true_start.step(int(model.predict(obs, deterministic=True)[0]))
        if terminated or truncated:
            break
    assert info["is_success"]


def test_per_demo_state_survives_save_and_resume(line_set, tmp_path):
    env = _line8(line_set)
    model = QLearning("TabularPolicy", env, seed=1, **Q_LEARNING)
    callback = CurriculumCallback(per_demo=True, per_demo_successes=2)
    model.learn(400, callback=callback)
    saved = callback.demo_stages.state_dict()
    assert min(saved["stages"]) < 8, "some demo should have moved"
    model.save(tmp_path / "model.zip")
    fresh_env = _line8(line_set)
    loaded = QLearning.load(tmp_path / "model.zip", env=fresh_env)
    resumed = CurriculumCallback(per_demo=True, per_demo_successes=2)
    loaded.learn(1, callback=resumed, reset_num_timesteps=False)
    assert resumed.demo_stages.stages.tolist() == fresh_env.get_wrapper_attr("demo_stages")
    assert resumed.demo_stages.stages.tolist() == saved["stages"] or sum(resumed.demo_stages.stages) < sum(
        saved["stages"]
    )
    # state_dict / load_state_dict: the same through JSON, for checkpoints kept outside the model
    state = json.loads(json.dumps(callback.state_dict()))
    assert state["per_demo"] == saved and state["replay_steps"] == callback.replay_steps()
    outside = CurriculumCallback(per_demo=True, per_demo_successes=2)
    outside.load_state_dict(state)
    assert outside.replay_steps_offset == state["replay_steps"] and outside.history == callback.history
    other = QLearning("TabularPolicy", _line8(line_set), seed=2, **Q_LEARNING)  # a model without the attribute
    other.learn(1, callback=outside)
    assert outside.demo_stages.stages.tolist() == saved["stages"] or sum(outside.demo_stages.stages) < sum(
        saved["stages"]
    )
    other_demos = noisy_expert_demo_set("DGQL/LineGrid-v0", 2, 0.4, seed=9, env_kwargs={"length": 8})
    with pytest.raises(ValueError, match="same demo set"):
        wrong = QLearning("TabularPolicy", _line8(other_demos), **Q_LEARNING)
        retry = CurriculumCallback(per_demo=True)
        retry.load_state_dict(state)
        wrong.learn(1, callback=retry)


def test_a_global_stage_model_resumes_with_every_demo_at_its_stage(line_set):
    model = QLearning("TabularPolicy", _line8(line_set), seed=0, **Q_LEARNING)
    model.dgql_curriculum_stage = 4
    callback = CurriculumCallback(per_demo=True)
    model.learn(1, callback=callback)
    assert callback.demo_stages.stages.tolist() == [4, 4, 4]


def test_two_envs_share_one_per_demo_state(line_set):
    vec = make_vec_env(EnvMaker("DGQL/LineGrid-v0", length=8, max_episode_steps=16, demos=line_set,
                                replay_noise=0.1), n_envs=2, vec_env_cls=DummyVecEnv)  # fmt: skip
    model = QLearning("TabularPolicy", vec, seed=0, **Q_LEARNING)
    counted_by_env = np.zeros(2, dtype=np.int64)

    class Spy(CurriculumCallback):
        def _check_per_demo(self) -> None:
            for i in np.flatnonzero(self.locals["dones"]):
                info = self.locals["infos"][i]
                if info["demo_stage"] == self.demo_stages.stages[info["demo_index"]]:
                    counted_by_env[i] += 1
            super()._check_per_demo()

    callback = Spy(per_demo=True, per_demo_successes=2)
    model.learn(4000, callback=callback)
    assert np.all(counted_by_env > 0), "both envs' episodes should count"
    pushed = vec.get_attr("demo_stages")
    assert pushed[0] == pushed[1] == callback.demo_stages.stages.tolist()
    assert callback.stage == 0 and len(callback.history) > 0, "every demo should reach its start"
    assert callback.replay_steps() == sum(vec.get_attr("total_replay_steps"))


def test_per_demo_needs_demo_replay_envs():
    model = QLearning("TabularPolicy", gym.make("DGQL/LineGrid-v0"), **Q_LEARNING)
    with pytest.raises(ValueError, match="demos="):
        model.learn(10, callback=CurriculumCallback(per_demo=True))


def test_per_demo_stages_are_selected_from_an_rl_zoo_yaml_entry():
    import yaml
    from rl_zoo3.utils import get_callback_list

    entry = yaml.safe_load("""
    callback:
      - dgql_sb3.CurriculumCallback:
          per_demo: true
          per_demo_successes: 2
          per_demo_delta: 2
    """)
    (callback,) = get_callback_list(entry)
    assert isinstance(callback, CurriculumCallback) and callback.per_demo
    assert (callback.per_demo_successes, callback.per_demo_delta, callback.stage_check) == (2, 2, "training")


def test_the_comparison_script_writes_its_table(tmp_path):
    from dgql_sb3.experiments import per_demo_stages

    runs = per_demo_stages.main(["--quick", "--demo-sets", "shipped", "--methods", "global", "per-demo",
                                 "--out", str(tmp_path)])  # fmt: skip
    assert [r.method for r in runs] == ["global", "per-demo"] and all(r.replay_steps[-1] > 0 for r in runs)
    saved = json.loads((tmp_path / "per_demo_stages.json").read_text())
    assert len(saved["runs"]) == 2 and saved["settings"]["seeds"] == 1
    page = (tmp_path / "per_demo_stages.md").read_text()
    assert "| DGQL/LineGrid-v0 | shipped (1: 19) | per-demo |" in page
