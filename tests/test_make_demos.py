"""The demo generator's command line: where it writes, and bad output paths refused before any recording."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import dgql_envs
from dgql_envs import load_demos
from dgql_envs.make_demos import main

REPO = Path(__file__).resolve().parent.parent


def test_gridworld_demos_go_to_the_given_folder(tmp_path):
    main(["gridworld", "--out", str(tmp_path / "sets")])
    for env_id, (_cls, _limit, demo_file) in dgql_envs.GRIDWORLDS.items():
        written = load_demos(tmp_path / "sets" / demo_file)
        assert written.env_id == env_id
        shipped = load_demos(dgql_envs.shipped_demos(demo_file))
        assert [d.actions.tolist() for d in written] == [d.actions.tolist() for d in shipped]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["bingrasp", "--episodes", "1", "--out", "{tmp}/demos.txt"], "demo sets are .npz files"),
        (["bingrasp", "--episodes", "1", "--out", "{tmp}/folder.npz"], "is a folder"),
        (["gridworld", "--out", "{tmp}/a_file"], "is a file"),
    ],
)
def test_a_bad_out_is_refused_before_anything_is_recorded(tmp_path, args, message):
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "folder.npz").mkdir()
    args = [a.format(tmp=tmp_path) for a in args]
    # In a fresh interpreter: before the fix one BinGrasp demo was recorded (importing the expert) first.
    code = (
        "import sys\n"
        "from dgql_envs.make_demos import main\n"
        f"try:\n    main({args!r})\nexcept SystemExit as e:\n    code = e.code\n"
        "print('recorded' if 'dgql_envs.bingrasp.expert' in sys.modules else 'clean', code)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert result.stdout.split() == ["clean", "2"], result.stdout + result.stderr[-2000:]
    assert message in result.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a_file", "folder.npz"]


def test_help_describes_the_default_output_folder(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["gridworld", "--help"])
    assert exit_info.value.code == 0
    assert "folder to write into (default" in capsys.readouterr().out
