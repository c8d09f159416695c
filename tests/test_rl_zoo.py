"""`rl_zoo3 train` with hyperparams/dqn.yml, plain DQN and DGQL, as a user runs it (a subprocess)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from stable_baselines3 import DQN

import dgql_envs

ROOT = Path(__file__).resolve().parent.parent
RL_ZOO3 = Path(sys.executable).with_name("rl_zoo3")


def test_dqn_yaml_has_a_plain_and_a_dgql_entry_for_every_gridworld():
    config = yaml.safe_load((ROOT / "hyperparams" / "dqn.yml").read_text())
    for env_id in dgql_envs.GRIDWORLDS:
        assert "callback" not in config[env_id]
        dgql = config[env_id.replace("-v0", "Replay-v0")]
        assert dgql["callback"][0]["dgql_sb3.CurriculumCallback"]["threshold"] == 0.8


@pytest.mark.parametrize("env_id", ["DGQL/LineGrid-v0", "DGQL/LineGridReplay-v0"])
def test_rl_zoo3_train_runs_end_to_end(env_id, tmp_path):
    command = [
        str(RL_ZOO3), "train", "--algo", "dqn", "--env", env_id, "--gym-packages", "dgql_envs",
        "-conf", "hyperparams/dqn.yml", "-n", "400", "--eval-freq", "-1", "--seed", "0",
        "-f", str(tmp_path), "--log-interval", "10",
    ]
    result = subprocess.run(
        command, cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    saved = list(tmp_path.glob("dqn/*/*.zip"))
    assert len(saved) == 1, f"expected one saved model, found {saved}"
    model = DQN.load(saved[0])
    if "Replay" in env_id:
        assert "curriculum/" in result.stdout
        assert 0 <= model.dgql_curriculum_stage <= 19
    else:
        assert not hasattr(model, "dgql_curriculum_stage")
