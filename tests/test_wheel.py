"""dgql installed from its wheel, outside the source tree: the shipped data travels in the wheel.

The wheel is built from a copy of the source tree and installed with ``pip install --no-deps`` into
a fresh virtual environment. Its dependencies come from this interpreter's site-packages through a
``.pth`` line; a plain path line does not process the ``.pth`` files found there, so the editable
dgql install of the development venv is not seen. Everything runs from a temporary folder.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class FreshInstall:
    """A venv with the dgql wheel installed, and a working folder outside the source tree."""

    wheel: Path
    venv: Path
    site_packages: Path
    workdir: Path

    def run(self, *command: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
        """Run ``command`` (a console script of the venv or ``python``) in the working folder."""
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
        env.update(OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        executable = str(self.venv / "bin" / command[0])
        return subprocess.run(
            [executable, *command[1:]], cwd=self.workdir, env=env, capture_output=True, text=True, timeout=timeout
        )


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> FreshInstall:
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"
    shutil.copytree(
        REPO, source, symlinks=True,
        ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__", "logs", "runs", ".*cache"),
    )  # fmt: skip
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(root / "dist"),
         str(source)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = (root / "dist").glob("dgql-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site_packages,) = venv.glob("lib/python*/site-packages")
    (site_packages / "dev_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    installed = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
        capture_output=True, text=True, timeout=300, env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )  # fmt: skip
    assert installed.returncode == 0, installed.stderr[-3000:]
    workdir = root / "work"
    workdir.mkdir()
    return FreshInstall(wheel, venv, site_packages, workdir)


def test_the_wheel_carries_the_demo_sets_and_the_yamls(fresh: FreshInstall) -> None:
    names = set(zipfile.ZipFile(fresh.wheel).namelist())
    for demo in sorted((REPO / "demos").glob("*.npz")):
        assert f"dgql_envs/demo_sets/{demo.name}" in names
    for config in sorted((REPO / "hyperparams").glob("*.yml")):
        assert f"dgql_sb3/hyperparams/{config.name}" in names
    assert not any(name.startswith("tests/") for name in names)


def test_the_installed_package_is_the_wheel_and_makes_a_replay_id(fresh: FreshInstall) -> None:
    code = (
        "import gymnasium as gym, dgql_envs, dgql_sb3\n"
        "print(dgql_envs.__file__)\nprint(dgql_sb3.__file__)\n"
        "env = gym.make('DGQL/LineGridReplay-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "print(info['curriculum_stage'], info['replay_steps'])\n"
    )
    result = fresh.run("python", "-c", code)
    assert result.returncode == 0, result.stderr[-3000:]
    envs_file, sb3_file, stage_line = result.stdout.split("\n")[:3]
    assert Path(envs_file).is_relative_to(fresh.site_packages) and Path(sb3_file).is_relative_to(fresh.site_packages)
    assert stage_line == "19 18"


@pytest.mark.robot
def test_the_installed_package_makes_bingrasp_with_its_shipped_demos(fresh: FreshInstall) -> None:
    code = (
        "import gymnasium as gym, dgql_envs\n"
        "env = gym.make('DGQL/BinGraspStateReplay-v0', curriculum_stage=5)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(dgql_envs.__file__, info['curriculum_stage'], info['replay_steps'] > 0, obs.shape)\n"
    )
    result = fresh.run("python", "-c", code)
    assert result.returncode == 0, result.stderr[-3000:]
    envs_file, *rest = result.stdout.split()
    assert Path(envs_file).is_relative_to(fresh.site_packages)
    assert rest == ["5", "True", "(50,)"]


@pytest.mark.parametrize(
    ("algo", "env_id"), [("dqn", "DGQL/LineGridReplay-v0"), ("cql_dqn", "DGQL/LineGrid-v0")]
)
def test_the_zoo_entry_trains_with_its_shipped_yaml(fresh: FreshInstall, algo: str, env_id: str) -> None:
    # dqn.yml: the Replay id's shipped demos and the curriculum callback; cql_dqn.yml: `demos: demos/linegrid.npz`.
    result = fresh.run("dgql-zoo", "train", "--algo", algo, "--env", env_id, "-n", "300", "--eval-freq", "-1",
                       "-f", "logs", "--seed", "0", "--num-threads", "1")  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "dgql_sb3/hyperparams" in result.stdout  # the shipped YAML, inside the installed package
    saved = fresh.workdir / "logs" / algo / f"{env_id.replace('/', '-')}_1" / f"{env_id.replace('/', '-')}.zip"
    assert saved.is_file()


def test_the_demo_generator_writes_into_the_working_folder(fresh: FreshInstall) -> None:
    shipped = sorted((fresh.site_packages / "dgql_envs" / "demo_sets").iterdir())
    before = {path: path.stat().st_mtime_ns for path in shipped}
    result = fresh.run("dgql-make-demos", "gridworld")
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("linegrid.npz", "roomsgrid.npz", "mazegrid.npz"):
        assert (fresh.workdir / name).is_file()
    assert {path: path.stat().st_mtime_ns for path in shipped} == before  # the installed package is untouched


@pytest.mark.parametrize("script", ["dgql-make-demos", "dgql-zoo", "dgql-study"])
def test_every_console_script_has_help(fresh: FreshInstall, script: str) -> None:
    result = fresh.run(script, "--help", timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "usage" in result.stdout.lower()
