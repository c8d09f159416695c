"""The final evaluation (dgql_sb3.evaluation) and the re-evaluation of saved grasping models."""

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dgql_envs  # noqa: F401
from dgql_envs.gridworld.base import LEFT, RIGHT
from dgql_sb3.evaluation import (
    FINAL_EVAL_SCENES,
    FINAL_EVAL_SEED_START,
    FinalEval,
    episode_successes,
    final_eval_seeds,
    final_evaluation,
)

REPO = Path(__file__).resolve().parent.parent


class ConstantPolicy:
    """A policy that always takes one action: on the line grid, RIGHT is optimal and LEFT never arrives."""

    def __init__(self, action: int) -> None:
        self.action = action
        self.observations: list[object] = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.observations.append(observation)
        return np.int64(self.action), None


def test_defaults_are_a_sample_that_can_carry_a_claim():
    assert FINAL_EVAL_SCENES >= 200
    # Above the curve checks (1,000,000 + 20) and the tuning's validation scenes (2,000,000 + ...).
    assert FINAL_EVAL_SEED_START >= 3_000_000


def test_final_evaluation_counts_successes_and_steps_on_a_real_env():
    env = gym.make("DGQL/LineGrid-v0")  # 20 cells: 19 steps right, time limit 40
    right = final_evaluation(ConstantPolicy(RIGHT), env, scenes=5, first_seed=7)
    assert right == FinalEval(scenes=5, first_seed=7, success=1.0, steps=5 * 19)
    left = final_evaluation(ConstantPolicy(LEFT), env, scenes=3, first_seed=7)
    assert left.success == 0.0 and left.steps == 3 * 40  # every episode runs into the time limit
    assert left.record() == {"scenes": 3, "first_seed": 7, "success": 0.0, "stderr": 0.0, "steps": 120}


def test_the_normalizer_sees_every_observation():
    class Shift:
        def __init__(self):
            self.calls = 0

        def normalize_obs(self, obs):
            self.calls += 1
            return obs + 1000

    policy, shift = ConstantPolicy(RIGHT), Shift()
    successes, steps = episode_successes(policy, gym.make("DGQL/LineGrid-v0"), [0, 1], shift)
    assert successes == [True, True] and steps == 38 == shift.calls
    assert all(obs >= 1000 for obs in policy.observations)


def test_stderr_and_record_round_trip():
    evaluation = FinalEval(scenes=200, first_seed=3_000_000, success=0.75, steps=12_345)
    assert evaluation.stderr == pytest.approx(np.sqrt(0.75 * 0.25 / 200))
    assert FinalEval.from_record(json.loads(json.dumps(evaluation.record()))) == evaluation


@pytest.mark.parametrize(
    ("record", "message"),
    [
        ({"scenes": 200, "success": 0.5}, "needs scenes, first_seed and success"),
        ({"scenes": 0, "first_seed": 1, "success": 0.5}, "scenes must be an integer >= 1"),
        ({"scenes": 10, "first_seed": 1, "success": 1.5}, r"success must be in \[0, 1\]"),
        ([0.5], "needs scenes"),
    ],
)
def test_bad_records_are_refused_by_name(record, message):
    with pytest.raises(ValueError, match=message):
        FinalEval.from_record(record, where="job.json")


def test_seeds_are_checked_disjoint_from_demo_scenes():
    assert final_eval_seeds(3, 10, demo_seeds=[9, 13]) == [10, 11, 12]
    with pytest.raises(ValueError, match=r"\[11\] are demo scenes"):
        final_eval_seeds(3, 10, demo_seeds=[11])
    with pytest.raises(ValueError, match="at least one scene"):
        final_eval_seeds(0)
    with pytest.raises(ValueError, match="first_seed must be >= 0"):
        final_eval_seeds(3, -1)


@pytest.mark.robot
def test_saved_models_are_re_evaluated_once_and_resumably(tmp_path):
    """A saved BC job (VecNormalize statistics beside it) gets its final_eval; a rerun skips it."""
    from dgql_sb3.experiments import final_eval

    name = "bc__demos100__seed0"
    (tmp_path / "jobs").mkdir()
    (tmp_path / "models").mkdir()
    source = REPO / "docs" / "grasping"
    record = json.loads((source / "jobs" / f"{name}.json").read_text())
    record.pop("final_eval", None)
    (tmp_path / "jobs" / f"{name}.json").write_text(json.dumps(record))
    for suffix in (".zip", ".vecnormalize.pkl"):
        shutil.copy(source / "models" / f"{name}{suffix}", tmp_path / "models" / f"{name}{suffix}")
    # A job without a saved model is named and skipped, not fatal.
    (tmp_path / "jobs" / "bc__demos100__seed1.json").write_text(json.dumps({**record, "seed": 1}))

    done = final_eval.main(["--out", str(tmp_path), "--scenes", "2", "--first-seed", "3000000"])
    assert [job for job, _ in done] == [name]
    stored = json.loads((tmp_path / "jobs" / f"{name}.json").read_text())
    assert stored["final_eval"]["scenes"] == 2 and stored["final_eval"]["first_seed"] == 3_000_000
    assert stored["final_eval"]["steps"] >= 2
    assert {k: v for k, v in stored.items() if k != "final_eval"} == record  # nothing else changed
    assert final_eval.main(["--out", str(tmp_path), "--scenes", "2", "--first-seed", "3000000"]) == []
    # Other scenes are a new evaluation.
    assert [job for job, _ in final_eval.main(["--out", str(tmp_path), "--scenes", "1"])] == [name]
    # Under another key, beside the final evaluation, which stays as it was.
    before = json.loads((tmp_path / "jobs" / f"{name}.json").read_text())["final_eval"]
    validation = ["--out", str(tmp_path), "--scenes", "2", "--first-seed", "2000000", "--key", "validation_eval"]
    assert [job for job, _ in final_eval.main(validation)] == [name]
    stored = json.loads((tmp_path / "jobs" / f"{name}.json").read_text())
    assert stored["final_eval"] == before and stored["validation_eval"]["first_seed"] == 2_000_000
    assert final_eval.main(validation) == []
    for bad in (["--key", "final"], ["--key", "validation_eval", "--report"]):
        with pytest.raises(SystemExit):
            final_eval.main(["--out", str(tmp_path), *bad])


def test_the_command_refuses_a_folder_that_is_not_a_suite(tmp_path):
    from dgql_sb3.experiments import final_eval

    with pytest.raises(SystemExit):
        final_eval.main(["--out", str(tmp_path)])


@pytest.mark.robot
def test_greedy_cem_re_evaluates_qtopt_jobs_under_their_own_key(tmp_path):
    """``--greedy-cem`` evaluates a saved QT-Opt-based job with another greedy CEM, beside its final_eval."""
    from dgql_sb3.experiments import final_eval

    (tmp_path / "jobs").mkdir()
    (tmp_path / "models").mkdir()
    source = REPO / "docs" / "grasping"
    for name in ("dgql__demos100__seed0", "bc__demos100__seed0"):
        record = json.loads((source / "jobs" / f"{name}.json").read_text())
        record.pop("greedy_cem_eval", None)  # the suite's own, on the held-out scenes
        (tmp_path / "jobs" / f"{name}.json").write_text(json.dumps(record))
        for suffix in (".zip", ".vecnormalize.pkl"):
            shutil.copy(source / "models" / f"{name}{suffix}", tmp_path / "models" / f"{name}{suffix}")
    before = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "jobs").glob("*.json")}
    thorough = ["--out", str(tmp_path), "--scenes", "2", "--first-seed", "2000000", "--greedy-cem", "128,8,3"]
    assert [job for job, _ in final_eval.main(thorough)] == ["dgql__demos100__seed0"]  # BC has no argmax: skipped
    stored = json.loads((tmp_path / "jobs" / "dgql__demos100__seed0.json").read_text())
    assert stored["greedy_cem_eval"]["greedy_cem"] == [128, 8, 3] and stored["greedy_cem_eval"]["scenes"] == 2
    assert {k: v for k, v in stored.items() if k != "greedy_cem_eval"} == before["dgql__demos100__seed0"]
    assert json.loads((tmp_path / "jobs" / "bc__demos100__seed0.json").read_text()) == before["bc__demos100__seed0"]
    assert final_eval.main(thorough) == []  # done for these scenes and this CEM
    assert [job for job, _ in final_eval.main([*thorough[:-1], "96,8,3"])] == ["dgql__demos100__seed0"]
    for bad in (["--greedy-cem", "64,6"], ["--greedy-cem", "4,6,2"], ["--greedy-cem", "64,6,2", "--key", "final_eval"]):
        with pytest.raises(SystemExit):
            final_eval.main(["--out", str(tmp_path), *bad])
    with pytest.raises(ValueError, match="no CEM argmax"):
        final_eval.evaluate_job(tmp_path / "jobs" / "bc__demos100__seed0.json", tmp_path / "models", 1, 2_000_000,
                                "greedy_cem_eval", (64, 6, 2))  # fmt: skip
