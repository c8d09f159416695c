"""The value-propagation study script, run as a user runs it, in its quick mode; its tables and summary."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dgql_sb3.experiments.value_propagation import (
    RunResult,
    _make_dqn_class,
    hyperparameters,
    jobs,
    parse_args,
    steps_to_solve,
    summarise,
    summary_entries,
)

ROOT = Path(__file__).resolve().parent.parent
SUMMARY_KEYS = {
    "layout": str, "method": str, "stage_checks": str, "solved_seeds": int, "seeds": int,
    "median_env_steps": float, "median_replay_steps": float, "median_eval_steps": float,
}  # fmt: skip


def _check_summary_schema(entries):
    assert isinstance(entries, list) and entries
    for entry in entries:
        assert set(entry) == set(SUMMARY_KEYS), sorted(entry)
        for key, kind in SUMMARY_KEYS.items():
            assert isinstance(entry[key], kind), (key, entry[key])
        assert entry["method"] in ("Q-learning", "DGQL+Q-learning", "DQN", "DGQL+DQN")
        assert entry["stage_checks"] == "none" if "DGQL" not in entry["method"] else entry["stage_checks"] in (
            "evaluation", "training")  # fmt: skip
        assert 0 <= entry["solved_seeds"] <= entry["seeds"]
        assert entry["median_env_steps"] >= entry["median_replay_steps"] >= 0
    keys = [(e["layout"], e["method"], e["stage_checks"]) for e in entries]
    assert len(keys) == len(set(keys)), "one entry per layout x method x stage check"


def test_quick_study_writes_table_plot_data_and_summary(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.value_propagation", "--quick", "--workers", "1",
         "--algorithms", "qlearning", "dqn", "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    report = (tmp_path / "value_propagation.md").read_text()
    for row in ("| DGQL/RoomsGrid-v0 | DGQL+Q-learning | training |", "| DGQL/RoomsGrid-v0 | DQN | none |"):
        assert row in report
    assert (tmp_path / "value_propagation.png").stat().st_size > 10_000
    data = json.loads((tmp_path / "value_propagation.json").read_text())
    runs = sorted((run["algorithm"], run["stage_checks"], run["seed"]) for run in data["runs"])
    assert runs == sorted((a, c, s) for a in ("qlearning", "dqn") for c in ("none", "evaluation", "training")
                          for s in (0, 1))  # fmt: skip
    for run in data["runs"]:
        assert len(run["q_error"]) == len(run["timesteps"]) == len(run["replay_steps"]) > 0
        if run["stage_checks"] != "evaluation":
            assert set(run["eval_steps"]) == {0}, "only evaluation checks run extra episodes"
        if run["stage_checks"] == "none":
            assert set(run["replay_steps"]) == {0}
    summary = json.loads((tmp_path / "value_propagation_summary.json").read_text())
    _check_summary_schema(summary)
    assert len(summary) == 6
    rebuilt = tmp_path / "rebuilt"
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.value_propagation", "--from-json",
         str(tmp_path / "value_propagation.json"), "--out", str(rebuilt)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert (rebuilt / "value_propagation.md").read_text().split("\nReb")[0] == report.split("\nReproduce")[0]
    assert json.loads((rebuilt / "value_propagation_summary.json").read_text()) == summary


def test_shipped_summary_follows_the_schema():
    for folder in (ROOT / "docs", ROOT / "docs" / "value_propagation_dqn"):
        _check_summary_schema(json.loads((folder / "value_propagation_summary.json").read_text()))


def test_the_default_study_is_the_papers_figure_1_and_dqn_is_its_own_job():
    """``make study`` (the README's first command) runs Q-learning only; ``make study-dqn`` the DQN rows."""
    assert parse_args([]).algorithms == ("qlearning",)
    makefile = (ROOT / "Makefile").read_text()
    assert "value_propagation --algorithms dqn --out docs/value_propagation_dqn" in makefile


def _run(algorithm, checks, seed, success, replay, evals=None):
    timesteps = [100 * (i + 1) for i in range(len(success))]
    zeros = [0] * len(success)
    return RunResult("L", algorithm, checks, seed, timesteps, replay, evals or zeros, [0.5] * len(success), success,
                     zeros)  # fmt: skip


def test_steps_to_solve_counts_every_env_step_and_the_table_marks_budget_bounds():
    run = _run("qlearning", "evaluation", 0, [0.0, 0.5, 0.9, 1.0], [10, 30, 60, 90], [50, 100, 150, 200])
    assert steps_to_solve(run) == (300, 60, 150)
    args = parse_args(["--layouts", "L", "--seeds", "1", "--qlearning-budget", "4000"])
    never = _run("qlearning", "none", 0, [0.0] * 40, [0] * 40)
    table = summarise([run, never], args)
    # solved at 300 policy steps, but held for three measurements never (0.9, 1.0, then the run ends)
    row = "| L | DGQL+Q-learning | evaluation | 1/1 | 510 [510, 510] | 360 | 60 | 150 | >= 7.8x | 690 (0/1) |"
    assert row + " n/a (DGQL unsolved) |" in table
    assert "| L | Q-learning | none | 0/1 | >= 4,000 (budget) | 4,000 | 0 | 0 |  | 4,000 (0/1) |  |" in table
    flicker = _run("qlearning", "training", 0, [1.0, 0.0, 1.0, 1.0, 1.0], [0] * 5)
    assert steps_to_solve(flicker) == (100, 0, 0) and steps_to_solve(flicker, held=3) == (300, 0, 0)
    (dgql, baseline) = sorted(summary_entries([run, never]), key=lambda e: e["method"])
    assert dgql == {"layout": "L", "method": "DGQL+Q-learning", "stage_checks": "evaluation", "solved_seeds": 1,
                    "seeds": 1, "median_env_steps": 360.0, "median_replay_steps": 60.0,
                    "median_eval_steps": 150.0}  # fmt: skip
    assert baseline["median_env_steps"] == 4000.0 and baseline["solved_seeds"] == 0
    assert np.isclose(run.env_steps[-1], 490)


def test_jobs_run_dqn_on_the_long_line_only_with_full():
    both = ["--algorithms", "qlearning", "dqn"]
    default = {(j.algorithm, j.layout) for j in jobs(parse_args(both))}
    assert ("qlearning", "DGQL/LineGrid-v0:length=40") in default
    assert ("dqn", "DGQL/LineGrid-v0:length=40") not in default
    full = {(j.algorithm, j.layout) for j in jobs(parse_args([*both, "--full"]))}
    assert ("dqn", "DGQL/LineGrid-v0:length=40") in full
    assert len(jobs(parse_args(both))) == (4 + 3) * 3 * 5
    assert len(jobs(parse_args([]))) == 4 * 3 * 5  # make study: Q-learning only


def test_hyperparameters_come_from_the_yamls():
    dgql = hyperparameters("qlearning", "DGQL/MazeGrid-v0", dgql=True)
    assert dgql.policy == "TabularPolicy" and dgql.env_kwargs == {"replay_noise": 0.1}
    assert dgql.curriculum_kwargs is not None and dgql.curriculum_kwargs["threshold"] == 0.8
    dqn = hyperparameters("dqn", "DGQL/MazeGrid-v0", dgql=False)
    assert dqn.curriculum_kwargs is None and dqn.algorithm_kwargs["policy_kwargs"] == {"net_arch": [64, 64]}
    assert dqn.exploration_steps == pytest.approx(10_000, rel=0.01)
    with pytest.raises(KeyError, match="no entry"):
        hyperparameters("dqn", "DGQL/Nowhere-v0", dgql=False)


def test_every_flag_has_help(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = capsys.readouterr().out
    for flag in ("--qlearning-budget", "--full", "--min-steps", "--exploration-steps", "--workers", "--out"):
        assert flag in text
    assert text.count("(default:") >= 7


def test_the_studys_dqn_acts_and_learns_as_sb3s_dqn():
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN

    import dgql_envs  # noqa: F401  (registers the ids)

    def learn(algorithm_class):
        env = gym.make("DGQL/RoomsGrid-v0")
        # the study's update rule (hyperparams/dqn.yml): a gradient step and a Polyak step (tau 0.02) per env step
        model = algorithm_class("MlpPolicy", env, learning_starts=100, batch_size=16, policy_kwargs={"net_arch": [16]},
                                exploration_fraction=0.5, train_freq=1, gradient_steps=1, target_update_interval=1,
                                tau=0.02, seed=3)  # fmt: skip
        return model.learn(400)

    # the same actions all along (epsilon-greedy from step 100 on) and the same gradient and target steps (the
    # lean train and _on_step) give the same training run, bit for bit: online and target networks
    reference, lean = learn(DQN), learn(_make_dqn_class())
    assert lean._n_updates == reference._n_updates == 300
    assert all(torch.equal(a, b) for a, b in zip(lean.policy.parameters(), reference.policy.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(lean.q_net_target.parameters(), reference.q_net_target.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(lean.q_net.parameters(), lean.q_net_target.parameters()))
    # an untrained network's greedy actions vary from cell to cell: the lean and SB3's predict agree on each
    fresh = _make_dqn_class()("MlpPolicy", gym.make("DGQL/RoomsGrid-v0"), policy_kwargs={"net_arch": [16]}, seed=4)
    cells = fresh.env.get_attr("unwrapped")[0].free_states()
    greedy = [int(fresh.predict(np.array([c]), deterministic=True)[0][0]) for c in cells]
    assert greedy == [int(DQN.predict(fresh, np.array([c]), deterministic=True)[0][0]) for c in cells]
    assert len(set(greedy)) > 1, "the case must have more than one greedy action"
