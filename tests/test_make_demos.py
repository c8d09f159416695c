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


# -- DART: demos recorded with execution noise -------------------------------------------------------------
@pytest.mark.robot
def test_noisy_demos_store_labels_replay_exactly_and_resume_from_chunks(tmp_path):
    import numpy as np

    from dgql_envs.bingrasp.env import BinGraspEnv
    from dgql_envs.bingrasp.expert import ExecutionNoise, record_demo_set
    from dgql_sb3.buffers import demo_transitions

    out = tmp_path / "noisy.npz"
    main(["bingrasp", "--episodes", "3", "--seed", "100", "--execution-noise", "0.3", "--chunk-size", "2",
          "--out", str(out)])  # fmt: skip
    demo_set = load_demos(out)
    assert not (tmp_path / "noisy.npz.chunks").exists(), "the chunks are removed once the set is written"
    assert demo_set.has_expert_actions and demo_set.extras["execution_noise_std"] == "0.3"
    # Scenes 102 and 103 fail under this noise (only successes are kept): a chunk may start on a failed scene.
    assert [d.reset_seed for d in demo_set] == [100, 101, 104] and demo_set.extras["scenes_tried"] == "5"
    executed, labels = np.concatenate([d.actions for d in demo_set]), demo_set.expert_actions()
    motion = np.abs(executed[:, :4] - labels[:, :4])
    assert motion.mean() > 0.1 and motion.max() <= 2.0  # perturbed motion, within the bounds
    np.testing.assert_array_equal(executed[:, 4:], labels[:, 4:])  # grip and terminate as the expert's
    # Zero-noise replay of the executed actions reproduces every recorded reward and success exactly.
    env = BinGraspEnv(observation="state")
    for demo in demo_set:
        env.reset(seed=demo.reset_seed)
        env.restore_state(demo.initial_state)
        rewards = [env.step(action)[1] for action in demo.actions]
        assert rewards == demo.rewards.tolist() and rewards[-1] == 1.0 and demo.success
    env.close()
    assert len(demo_transitions(demo_set, "DGQL/BinGraspState-v0")) == len(executed)  # checks the same, in the buffers
    # Resumable: an interrupted recording (2 chunks of 1 demo) continues to the same set, and a run
    # after the last chunk (the third starts on failed scene 102) only reads them back.
    noise, chunks = ExecutionNoise(0.3), tmp_path / "chunks"
    record_demo_set(2, seed=100, progress=False, noise=noise, chunk_dir=chunks, chunk_size=1)
    assert sorted(p.name for p in chunks.iterdir()) == ["chunk_00000.npz", "chunk_00001.npz"]
    for _ in range(2):
        resumed = record_demo_set(3, seed=100, progress=False, noise=noise, chunk_dir=chunks, chunk_size=1)
        assert [d.reset_seed for d in resumed] == [100, 101, 104]
        for a, b in zip(resumed, demo_set, strict=True):
            np.testing.assert_array_equal(a.actions, b.actions)
            np.testing.assert_array_equal(a.expert_actions, b.expert_actions)
        assert resumed.extras["scenes_tried"] == "5"
    assert load_demos(chunks / "chunk_00002.npz").extras["chunk_first_seed"] == "102"
    with pytest.raises(ValueError, match="belongs to another recording"):
        record_demo_set(3, seed=100, progress=False, noise=ExecutionNoise(0.1), chunk_dir=chunks)


@pytest.mark.robot
def test_execution_noise_is_reproducible_per_scene_and_bad_noise_is_refused(capsys):
    import numpy as np

    from dgql_envs.bingrasp.env import BinGraspEnv
    from dgql_envs.bingrasp.expert import ExecutionNoise, record_expert_episode

    env = BinGraspEnv(observation="state")
    noise = ExecutionNoise(0.2, probability=0.5)
    first, again = record_expert_episode(env, 7, noise), record_expert_episode(env, 7, noise)
    np.testing.assert_array_equal(first.actions, again.actions)
    perturbed = np.any(first.actions[:, :4] != first.expert_actions[:, :4], axis=1)
    assert 0.2 < perturbed.mean() < 0.8  # about half of the steps
    noiseless = record_expert_episode(env, 7)
    np.testing.assert_array_equal(noiseless.actions, noiseless.expert_actions)
    flips = record_expert_episode(env, 7, ExecutionNoise(0.0, grip_flip=0.3))
    assert np.any(flips.actions[:, 4] != flips.expert_actions[:, 4])
    env.close()
    for bad in (dict(std=-0.1), dict(std=0.1, probability=1.5), dict(std=0.1, dims=(5,))):
        with pytest.raises(ValueError, match="execution noise"):
            ExecutionNoise(**bad)
    with pytest.raises(SystemExit):
        main(["bingrasp", "--episodes", "1", "--execution-noise", "-1", "--out", "x.npz"])
    assert "execution noise std must be a finite number >= 0" in capsys.readouterr().err


# -- the expert's target: the object with the most clearance (default) or the observed nearest one ----------
@pytest.mark.robot
def test_the_nearest_target_expert_grasps_the_observed_object_and_is_recorded_as_such(tmp_path):
    from dgql_envs.bingrasp.env import BinGraspEnv
    from dgql_envs.bingrasp.expert import ScriptedGraspExpert, record_demo_set

    env = BinGraspEnv(observation="state")
    plans = {}
    for target in ("clearance", "nearest"):
        chosen = []
        for seed in range(6):
            env.reset(seed=seed)
            expert = ScriptedGraspExpert(env, target)
            expert.reset()
            chosen.append((expert._plan.index, env.nearest_object()))
        plans[target] = chosen
    assert all(plan == nearest for plan, nearest in plans["nearest"])
    assert any(plan != nearest for plan, nearest in plans["clearance"]), "the default picks by clearance"
    with pytest.raises(ValueError, match="target must be one of"):
        ScriptedGraspExpert(env, "farthest")
    env.close()
    out = tmp_path / "nearest.npz"
    main(["bingrasp", "--episodes", "2", "--seed", "0", "--expert-target", "nearest", "--chunk-size", "1",
          "--out", str(out)])  # fmt: skip
    demo_set = load_demos(out)
    assert demo_set.extras["expert_target"] == "nearest" and len(demo_set) == 2 and not demo_set.has_expert_actions
    assert "expert_target" not in load_demos(dgql_envs.shipped_demos("bingrasp_100.npz")).extras
    # Chunks of one target are not continued by a recording with the other.
    chunks = tmp_path / "chunks"
    record_demo_set(1, seed=0, progress=False, chunk_dir=chunks, chunk_size=1, target="nearest")
    with pytest.raises(ValueError, match="belongs to another recording"):
        record_demo_set(2, seed=0, progress=False, chunk_dir=chunks, chunk_size=1)
