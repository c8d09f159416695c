"""The rl_zoo3 entry: each dgql algorithm trains from its YAML, one subprocess per run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from rl_zoo3.utils import ALGOS

from dgql_sb3 import zoo
from tests.point_reach import ENV_ID, controller_demos

REPO = Path(__file__).resolve().parent.parent


def _train(tmp_path: Path, *args: str, extra_path: str = "") -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), extra_path])),
    }
    command = [sys.executable, "-m", "dgql_sb3.zoo", "train", *args, "--eval-freq", "-1", "-f", str(tmp_path),
               "--seed", "0", "--num-threads", "1"]  # fmt: skip
    return subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize(
    ("algo", "env_id"),
    [
        ("qtopt", "Pendulum-v1"),
        ("bc", "DGQL/MazeGrid-v0"),
        ("cql_dqn", "DGQL/LineGrid-v0"),
        ("cql_qtopt", "Pendulum-v1"),
        ("awac", "DGQL/LineGrid-v0"),
        ("qlearning", "DGQL/MazeGrid-v0"),
        ("qlearning", "DGQL/LineGridReplay-v0"),
    ],
)
def test_trains_each_algorithm_from_its_yaml(tmp_path: Path, algo: str, env_id: str) -> None:
    result = _train(tmp_path, "--algo", algo, "--env", env_id, "-n", "200")
    assert result.returncode == 0, result.stderr[-3000:]
    saved = tmp_path / algo / f"{env_id.replace('/', '-')}_1" / f"{env_id.replace('/', '-')}.zip"
    assert saved.is_file()
    model = zoo.ALGORITHMS[algo].load(saved)
    assert model.num_timesteps == 200


def test_yaml_can_name_the_demo_mix_buffer(tmp_path: Path) -> None:
    demos = controller_demos(gain=4.0, num_demos=3).save(tmp_path / "point.npz")
    config = tmp_path / "cql.yml"
    config.write_text(
        f"{ENV_ID}:\n  n_timesteps: 150\n  policy: MlpPolicy\n  demos: {demos}\n  learning_starts: 50\n"
        "  replay_buffer_class: dgql_sb3.buffers.DemoMixReplayBuffer\n"
        "  replay_buffer_kwargs: dict(demo_ratio=0.5)\n"
        "  policy_kwargs: dict(net_arch=[8])\n"
    )
    result = _train(
        tmp_path, "--algo", "cql_qtopt", "--env", ENV_ID, "-conf", str(config),
        "--gym-packages", "point_reach", extra_path=str(REPO / "tests"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]


def test_every_dgql_yaml_entry_names_a_known_algorithm_option() -> None:
    import inspect

    import yaml

    for algo, cls in zoo.ALGORITHMS.items():
        config = yaml.safe_load((REPO / "hyperparams" / f"{algo}.yml").read_text())
        accepted = set(inspect.signature(cls.__init__).parameters)
        if algo == "cql_qtopt":
            accepted |= set(inspect.signature(zoo.QTOpt.__init__).parameters)
        zoo_keys = {
            "n_timesteps",
            "n_envs",
            "callback",
            "env_kwargs",
            "normalize",
            "env_wrapper",
            "frame_stack",
        }
        for env_id, params in config.items():
            unknown = set(params) - accepted - zoo_keys
            assert not unknown, f"{algo}.yml, {env_id}: unknown hyperparameters {sorted(unknown)}"


def test_register_adds_algorithms_and_refuses_conflicts(monkeypatch: pytest.MonkeyPatch) -> None:
    zoo.register_algorithms()
    assert all(ALGOS[name] is cls for name, cls in zoo.ALGORITHMS.items())
    monkeypatch.setitem(ALGOS, "qtopt", ALGOS["sac"])
    with pytest.raises(ValueError, match="already has"):
        zoo.register_algorithms()


def test_unknown_command_exits_with_usage() -> None:
    with pytest.raises(SystemExit, match="usage"):
        zoo.main(["fly"])
