"""The value-propagation study script, run as a user runs it, in its quick mode."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from dgql_sb3.experiments.value_propagation import RunResult, parse_args, steps_to_solve, summarise

ROOT = Path(__file__).resolve().parent.parent


def test_quick_study_writes_table_plot_and_data(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.value_propagation", "--quick", "--workers", "1",
         "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    report = (tmp_path / "value_propagation.md").read_text()
    assert "| DGQL/RoomsGrid-v0 | DGQL+DQN |" in report and "of which replay" in report
    assert (tmp_path / "value_propagation.png").stat().st_size > 10_000
    data = json.loads((tmp_path / "value_propagation.json").read_text())
    methods = sorted((run["method"], run["seed"]) for run in data["runs"])
    assert methods == [("dgql", 0), ("dgql", 1), ("dqn", 0), ("dqn", 1)]
    for run in data["runs"]:
        assert len(run["q_error"]) == len(run["timesteps"]) == len(run["replay_steps"]) > 0
        if run["method"] == "dqn":
            assert set(run["replay_steps"]) == {0}


def _run(method, seed, success, replay):
    timesteps = [100 * (i + 1) for i in range(len(success))]
    return RunResult("L", method, seed, timesteps, replay, [0] * len(success), [0.5] * len(success), success,
                     [0] * len(success))


def test_steps_to_solve_counts_replay_and_the_table_marks_budget_bounds():
    run = _run("dgql", 0, [0.0, 0.5, 0.9, 1.0], [10, 30, 60, 90])
    assert steps_to_solve(run) == (300, 60, 0)
    args = parse_args(["--layouts", "L", "--seeds", "1", "--dqn-budget", "400"])
    never = _run("dqn", 0, [0.0, 0.0, 0.0, 0.0], [0, 0, 0, 0])
    table = summarise([run, never], args)
    assert "| L | DGQL+DQN | 1/1 | 360 [360, 360] | 60 |" in table
    assert "| L | DQN | 0/1 | >= 400 (budget) |" in table
    assert ">= 1.1x" in table  # 400 / 360, a lower bound
    assert np.isclose(run.env_steps[-1], 490)
