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


def _zoo(tmp_path: Path, *args: str, extra_path: str = "") -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), extra_path])),
    }
    command = [sys.executable, "-m", "dgql_sb3.zoo", *args]
    return subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)


def _train(tmp_path: Path, *args: str, extra_path: str = "") -> subprocess.CompletedProcess[str]:
    return _zoo(
        tmp_path, "train", *args, "--eval-freq", "-1", "-f", str(tmp_path), "--seed", "0", "--num-threads", "1",
        extra_path=extra_path,
    )  # fmt: skip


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


def test_yaml_asks_for_the_demo_mix_buffer_with_a_typed_demo_ratio(tmp_path: Path) -> None:
    demos = controller_demos(gain=4.0, num_demos=3).save(tmp_path / "point.npz")
    config = tmp_path / "cql.yml"
    config.write_text(
        f"{ENV_ID}:\n  n_timesteps: 150\n  policy: MlpPolicy\n  demos: {demos}\n  learning_starts: 50\n"
        "  demo_ratio: 0.5\n"
        "  policy_kwargs: dict(net_arch=[8])\n"
    )
    result = _train(
        tmp_path, "--algo", "cql_qtopt", "--env", ENV_ID, "-conf", str(config),
        "--gym-packages", "point_reach", extra_path=str(REPO / "tests"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    (saved,) = tmp_path.glob("cql_qtopt/*/*.zip")
    assert zoo.ALGORITHMS["cql_qtopt"].load(saved).demo_ratio == 0.5


def test_the_zoo_entry_sets_no_attribute_on_rl_zoo3_modules() -> None:
    import rl_zoo3.exp_manager
    import rl_zoo3.utils

    before = {name: set(vars(module)) for name, module in (("exp", rl_zoo3.exp_manager), ("utils", rl_zoo3.utils))}
    zoo.register_algorithms()
    assert {"exp": set(vars(rl_zoo3.exp_manager)), "utils": set(vars(rl_zoo3.utils))} == before
    assert not hasattr(rl_zoo3.exp_manager, "dgql_sb3")


def test_every_dgql_yaml_entry_names_a_known_algorithm_option() -> None:
    import inspect

    import yaml

    for algo, cls in zoo.ALGORITHMS.items():
        config = yaml.safe_load((REPO / "hyperparams" / f"{algo}.yml").read_text())
        accepted = set(inspect.signature(cls.__init__).parameters)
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


@pytest.fixture(scope="module")
def line_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A DQN run of DGQL/LineGridReplay-v0 (the shipped dqn.yml, picked by the zoo entry), for the watch commands."""
    folder = tmp_path_factory.mktemp("line_model")
    result = _train(folder, "--algo", "dqn", "--env", "DGQL/LineGridReplay-v0", "-n", "300")
    assert result.returncode == 0, result.stderr[-3000:]
    return folder


def test_enjoy_runs_a_curriculum_env_at_the_true_start_and_says_so(line_model: Path) -> None:
    result = _zoo(line_model, "enjoy", "--algo", "dqn", "--env", "DGQL/LineGridReplay-v0", "-f", str(line_model),
                  "--no-render", "-n", "200")  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at curriculum stage 0, the task's true start" in result.stdout
    lengths = [int(line.split()[-1]) for line in result.stdout.splitlines() if line.startswith("Episode Length")]
    # From the true start the goal is 19 steps away: no episode can be shorter (stage 19 starts 1 step away).
    assert lengths and min(lengths) >= 19, lengths


def test_enjoy_keeps_a_stage_the_user_asks_for(line_model: Path) -> None:
    result = _zoo(line_model, "enjoy", "--algo", "dqn", "--env", "DGQL/LineGridReplay-v0", "-f", str(line_model),
                  "--no-render", "-n", "60", "--env-kwargs", "curriculum_stage:19")  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "true start" not in result.stdout


def _video_frames(folder: Path) -> int:
    import imageio.v3 as iio

    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1, f"expected one video in {folder}, found {videos}"
    assert videos[0].stat().st_size > 0
    return sum(1 for _frame in iio.imiter(videos[0], plugin="FFMPEG"))


def test_record_video_writes_a_video_of_a_gridworld_at_the_true_start(line_model: Path) -> None:
    out = line_model / "videos"
    result = _zoo(line_model, "record-video", "--algo", "dqn", "--env", "DGQL/LineGridReplay-v0",
                  "-f", str(line_model), "-n", "30", "-o", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at curriculum stage 0" in result.stdout
    assert _video_frames(out) >= 30  # about one frame per step


@pytest.mark.robot
def test_record_video_writes_a_video_of_bingrasp(tmp_path: Path) -> None:
    trained = _train(tmp_path, "--algo", "qtopt", "--env", "DGQL/BinGraspStateReplay-v0", "-n", "20")
    assert trained.returncode == 0, trained.stderr[-3000:]
    out = tmp_path / "videos"
    # The run's env kwargs (the YAML entry's object-centric state, K) reach rl_zoo3's record_video.
    watched = zoo._at_true_start("record-video", ["--algo", "qtopt", "--env", "DGQL/BinGraspStateReplay-v0",
                                                  "-f", str(tmp_path)])  # fmt: skip
    assert {"object_centric:True", "num_stages:25", "curriculum_stage:0"} <= set(watched)
    result = _zoo(tmp_path, "record-video", "--algo", "qtopt", "--env", "DGQL/BinGraspStateReplay-v0",
                  "-f", str(tmp_path), "-n", "10", "-o", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at curriculum stage 0" in result.stdout
    assert _video_frames(out) >= 10


def test_help_names_the_commands_and_the_true_start(capsys: pytest.CaptureFixture[str]) -> None:
    zoo.main(["--help"])
    out = capsys.readouterr().out
    assert "train,enjoy,record-video" in out and "true start" in out


@pytest.mark.robot
def test_the_guided_entry_trains_qtopt_behind_a_bc_guide_in_the_zoo(tmp_path: Path) -> None:
    """``qtopt.yml``'s ``DGQL/Guided-v0`` (the guide's curriculum, relative gate) runs as a user would run it."""
    import gymnasium as gym
    import yaml

    from dgql_sb3 import BC

    observation = {"object_centric": True}  # what the entry's env_kwargs give the inner env
    clone = BC("MlpPolicy", gym.make("DGQL/BinGraspState-v0", **observation), seed=0, device="cpu",
               demos=str(REPO / "demos" / "bingrasp_100_nearest.npz"), demo_env_id="DGQL/BinGraspState-v0",
               demo_env_kwargs=observation, labels="executed")  # fmt: skip
    clone.pretrain(10)
    clone.save(tmp_path / "guide.zip")
    result = _train(
        tmp_path, "--algo", "qtopt", "--env", "DGQL/Guided-v0", "-n", "200", "--env-kwargs",
        "env_id:'DGQL/BinGraspState-v0'", f"guide:'{tmp_path / 'guide.zip'}'", "guide_horizon:20",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    (saved,) = tmp_path.glob("qtopt/DGQL-Guided-v0_1/DGQL-Guided-v0.zip")
    assert zoo.ALGORITHMS["qtopt"].load(saved).num_timesteps == 200
    # The entry's env kwargs (the observation the guide learnt on, K) stay beside the command line's.
    assert "keeps qtopt.yml's env_kwargs for DGQL/Guided-v0" in result.stdout
    saved_args = yaml.load((saved.parent / "DGQL-Guided-v0" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert saved_args["env_kwargs"] == {"object_centric": True, "num_stages": 25, "env_id": "DGQL/BinGraspState-v0",
                                        "guide": str(tmp_path / "guide.zip"), "guide_horizon": 20}  # fmt: skip


def test_train_env_kwargs_add_to_the_entrys_and_override_them_key_by_key(tmp_path: Path) -> None:
    config = tmp_path / "q.yml"
    config.write_text("E-v0:\n  policy: MlpPolicy\n  env_kwargs:\n    object_centric: true\n    num_stages: 25\n")
    args = ["--algo", "qtopt", "--env", "E-v0", "--env-kwargs", "num_stages:5", "-conf", str(config)]
    merged = zoo._with_entry_env_kwargs(args)
    at = merged.index("--env-kwargs") + 1
    assert zoo._env_kwargs_values(merged[at : merged.index("-conf")]) == {"object_centric": True, "num_stages": 5}
    # Nothing to add: no --env-kwargs (rl_zoo3 then uses the entry's own), or another entry.
    assert zoo._with_entry_env_kwargs(args[:4] + args[6:]) == args[:4] + args[6:]
    other = ["--algo", "qtopt", "--env", "F-v0", "--env-kwargs", "a:1", "-conf", str(config)]
    assert zoo._with_entry_env_kwargs(other) == other


@pytest.mark.robot
def test_a_dgql_entry_with_a_demo_ratio_mixes_in_its_curriculums_demos_in_the_zoo(tmp_path: Path) -> None:
    """``demo_ratio: 0.5`` alone in a DGQL entry: QT-Opt keeps the replay env's own demos (here a 20-demo set)."""
    import dataclasses

    import yaml

    from dgql_envs import load_demos

    entry = yaml.safe_load((REPO / "hyperparams" / "qtopt.yml").read_text())["DGQL/BinGraspStateReplay-v0"]
    config = tmp_path / "dgql.yml"
    config.write_text(yaml.safe_dump({"DGQL/BinGraspStateReplay-v0": {
        **entry, "demo_ratio": 0.5, "n_timesteps": 120, "learning_starts": 60, "batch_size": 8}}))  # fmt: skip
    demos = load_demos(REPO / "demos" / "bingrasp_100.npz")
    small = tmp_path / "twenty.npz"
    dataclasses.replace(demos, demos=demos.demos[:20]).save(small)
    result = _train(tmp_path, "--algo", "qtopt", "--env", "DGQL/BinGraspStateReplay-v0", "-conf", str(config),
                    "--env-kwargs", f"demos:'{small}'")  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    (saved,) = tmp_path.glob("qtopt/DGQL-BinGraspStateReplay-v0_1/*.zip")
    model = zoo.ALGORITHMS["qtopt"].load(saved)
    assert model.demo_ratio == 0.5 and model.num_demo_transitions == int(sum(load_demos(small).lengths))
