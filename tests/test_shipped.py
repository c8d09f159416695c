"""Shipped demo sets as package resources, and one way to resolve relative demo paths everywhere."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest

import dgql_envs
from dgql_envs.shipped import checkout_demos_dir, default_demo_output_dir, resolve_demo_path, shipped_demos
from dgql_sb3 import CQLDQN

REPO = Path(__file__).resolve().parent.parent


def test_in_a_checkout_the_shipped_sets_are_the_top_level_demos_folder():
    assert shipped_demos("linegrid.npz").resolve() == (REPO / "demos" / "linegrid.npz").resolve()
    assert checkout_demos_dir() == (REPO / "demos").resolve() == default_demo_output_dir()
    with pytest.raises(FileNotFoundError, match=r"shipped: bingrasp_100.npz.*linegrid.npz"):
        shipped_demos("nope.npz")


def test_a_relative_demo_path_resolves_the_same_way_in_env_kwargs_and_algorithms(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = shipped_demos("linegrid.npz")
    assert resolve_demo_path("demos/linegrid.npz") == resolve_demo_path("linegrid.npz") == shipped
    env = gym.make("DGQL/LineGrid-v0", demos="demos/linegrid.npz", curriculum_stage=3)
    assert env.reset(seed=0)[1]["replay_steps"] == 3 * 19 // 20
    model = CQLDQN("MlpPolicy", "DGQL/LineGrid-v0", demos="demos/linegrid.npz", learning_starts=10,
                   policy_kwargs={"net_arch": [8]})  # fmt: skip
    model.pretrain(1, batch_size=8)
    assert model.num_demo_transitions == 19


def test_a_file_in_the_working_folder_wins_over_a_shipped_set_of_the_same_name(tmp_path, monkeypatch, line_demos):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demos").mkdir()
    (tmp_path / "demos" / "linegrid.npz").write_bytes(Path(line_demos).read_bytes())  # the 6-cell line
    assert resolve_demo_path("demos/linegrid.npz") == "demos/linegrid.npz"
    env = gym.make("DGQL/LineGrid-v0", length=6, demos="demos/linegrid.npz")
    assert env.get_wrapper_attr("num_stages") == 6


def test_other_relative_paths_are_left_alone(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_demo_path("elsewhere/linegrid.npz") == "elsewhere/linegrid.npz"
    with pytest.raises(FileNotFoundError, match="no demo file at 'elsewhere/linegrid.npz'"):
        gym.make("DGQL/LineGrid-v0", demos="elsewhere/linegrid.npz")
    assert dgql_envs.DEMOS_DIR == shipped_demos("linegrid.npz").parent
