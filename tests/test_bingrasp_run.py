"""The 45-minute DGQL run script on BinGrasp, cut to seconds: records, files, held-out scenes."""

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("dgql_envs.bingrasp._robosuite")

import dgql_envs  # noqa: E402
from dgql_envs.bingrasp.task import OBJECT_SPECS  # noqa: E402
from dgql_sb3.experiments import bingrasp_run  # noqa: E402
from dgql_sb3.experiments.hyperparams import model_kwargs, read_hyperparams  # noqa: E402
from dgql_sb3.experiments.probes import stage_probe  # noqa: E402

pytestmark = pytest.mark.robot


def test_a_short_run_writes_its_record_plot_and_model(tmp_path, capsys):
    out = tmp_path / "run"
    # 150 policy steps (the entry's n_timesteps caps them), not a wall-clock budget: as long on a busy machine.
    bingrasp_run.main(["--minutes", "10", "--set", "n_timesteps=150", "--true-start-every", "100",
                       "--true-start-episodes", "1", "--out", str(out)])  # fmt: skip
    result = json.loads(out.with_suffix(".json").read_text())
    entry = read_hyperparams("qtopt", "DGQL/BinGraspStateReplay-v0")
    assert result["num_stages"] == entry["env_kwargs"]["num_stages"] and result["settings"]["n_envs"] == entry["n_envs"]
    assert result["policy_steps"] == 150 and result["replay_steps"] > 0
    assert [record["policy_steps"] for record in result["true_start"]][:2] == [1, 100]
    assert result["true_start_eval_steps"] >= len(result["true_start"])  # at least one step per evaluated scene
    demo_seeds = {d.reset_seed for d in dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_1000.npz"))}
    assert result["settings"]["held_out_seeds"][0] > max(demo_seeds)
    assert out.with_suffix(".png").stat().st_size > 0 and out.with_suffix(".zip").stat().st_size > 0
    assert "n_timesteps" not in model_kwargs(entry) and model_kwargs(entry)["gamma"] == entry["gamma"]
    # The entry normalizes observations: the statistics are saved beside the model, and the stage
    # probe feeds the model normalized observations from them.
    assert result["settings"]["normalize"] == {"norm_obs": True, "norm_reward": False, "gamma": entry["gamma"]}
    statistics = out.with_suffix(".vecnormalize.pkl")
    assert statistics.stat().st_size > 0
    stage_probe.main([str(out.with_suffix(".zip")), "--stage", "14", "--episodes", "1", "--num-stages", "15",
                      "--cem", "16,4,2", "--held-out", "1", "--by-object"])  # fmt: skip
    printed = capsys.readouterr().out
    assert "Q(terminate)" in printed and "success: greedy" in printed
    own = tuple(entry["policy_kwargs"].get("greedy_cem", (64, 6, 2)))  # the greedy search, else training's CEM
    assert f"success: greedy, CEM (16, 4, 2) (model's {own})" in printed
    # One row for the one start's object follows each split (the stage's starts, then the true start's).
    at_stage, at_true_start = printed.split("true start by the object under the gripper")
    assert "by the object under the gripper" in at_stage
    assert sum(f"    {spec.name} " in at_stage for spec in OBJECT_SPECS) == 1
    assert sum(f"    {spec.name} " in at_true_start for spec in OBJECT_SPECS) == 1
    assert f"true start, 1 held-out scenes from seed 1,000,000, CEM {own}" in printed
    assert "held-out scenes from seed 1,000,000, CEM (16, 4, 2)" in printed
    with pytest.raises(SystemExit):
        stage_probe.main([str(out.with_suffix(".zip")), "--stage", "14", "--cem", "4,8,2"])  # more elites than samples
    probe_env = stage_probe.NormalizedObservations(gym.make("DGQL/BinGraspState-v0", object_centric=True), statistics)
    raw, _ = probe_env.env.reset(seed=0)
    seen, _ = probe_env.reset(seed=0)
    assert not np.allclose(raw, seen) and np.all(np.abs(seen) <= 10)


def test_overrides_reach_the_model_and_are_recorded(tmp_path):
    out = tmp_path / "run"
    bingrasp_run.main(
        ["--minutes", "0.05", "--true-start-every", "10000", "--true-start-episodes", "1", "--out", str(out),
         "--set", "noise_type=normal", "--set", "noise_std=0.3", "--set", "normalize=false"]
    )  # fmt: skip
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["settings"]["overrides"] == ["noise_type=normal", "noise_std=0.3", "normalize=false"]
    assert result["settings"]["normalize"] is None
    assert "NormalActionNoise" in result["settings"]["model"]["action_noise"]
    assert not out.with_suffix(".vecnormalize.pkl").exists()


def test_the_fixed_stage_check_runs_both_inputs_and_skips_finished_runs(tmp_path, capsys):
    from dgql_sb3.experiments.probes import fixed_stage

    out = tmp_path / "fixed.json"
    argv = ["--stage", "14", "--steps", "40", "--eval-every", "20", "--episodes", "1", "--out", str(out)]
    runs = fixed_stage.main(argv)
    assert sorted(r["variant"] for r in runs) == ["normalized", "raw"]
    assert all([step for step, _ in r["curve"]] == [20, 40] for r in runs)
    before = out.read_text()
    assert len(fixed_stage.main(argv)) == 2 and out.read_text() == before  # nothing rerun
    assert "| 14 | normalized | - | 0 |" in capsys.readouterr().out
    # An override is another run (recorded with it), and reaches the model: K and the CEM settings.
    overrides = ["--set", "env_kwargs.num_stages=15", "--set", "policy_kwargs=dict(net_arch=[8], cem_samples=16)"]
    runs = fixed_stage.main([*argv, "--variants", "normalized", *overrides])
    assert len(runs) == 3 and runs[-1]["overrides"] == overrides[1::2]
    assert runs[-1]["num_stages"] == 15 and runs[-1]["cem"] == [16, 6, 2] and runs[0]["num_stages"] == 25
    assert "| 14 | normalized | env_kwargs.num_stages=15, policy_kwargs=dict(net_arch=[8], cem_samples=16) | 0 |" in (
        capsys.readouterr().out
    )


def test_a_run_resumes_from_its_checkpoint_and_refuses_other_settings(tmp_path):
    out = tmp_path / "run"
    first = ["--minutes", "0.1", "--checkpoint-minutes", "0.03", "--true-start-every", "150",
             "--true-start-episodes", "1", "--out", str(out)]  # fmt: skip
    bingrasp_run.main(first)
    before = json.loads(out.with_suffix(".json").read_text())
    checkpoint = before["checkpoint"]
    assert checkpoint["policy_steps"] == before["policy_steps"] > 0  # the last checkpoint is at the end
    for suffix in (".zip", ".vecnormalize.pkl", ".buffer.pkl"):
        assert out.with_suffix(suffix).stat().st_size > 0
    with pytest.raises(FileExistsError, match="--resume"):  # a second start would overwrite the run
        bingrasp_run.main(first)
    with pytest.raises(ValueError, match="other settings.*seed"):
        bingrasp_run.main([*first[:-2], "--seed", "1", "--out", str(out), "--resume"])
    bingrasp_run.main([*first[2:], "--minutes", "0.2", "--resume"])
    after = json.loads(out.with_suffix(".json").read_text())
    assert after["policy_steps"] > before["policy_steps"] and after["wall_s"] > before["wall_s"]
    assert after["curriculum"][: checkpoint["records"]] == before["curriculum"][: checkpoint["records"]]
    for key in ("replay_steps", "eval_steps", "restored_starts"):  # counts carried over, not restarted
        assert after[key] >= checkpoint[key]
    assert [r["policy_steps"] for r in after["true_start"]] == sorted(r["policy_steps"] for r in after["true_start"])
    assert len({r["policy_steps"] for r in after["true_start"]}) == len(after["true_start"])
    assert after["resumes"] == [{"policy_steps": checkpoint["policy_steps"], "wall_s": checkpoint["wall_s"],
                                 "buffer": True}]  # fmt: skip
    # Without the (uncommitted) buffer, as in a fresh clone: it goes on and says so.
    out.with_suffix(".buffer.pkl").unlink()
    # --minutes counts every sitting's: past what the first two took, whatever this machine's speed
    bingrasp_run.main([*first[2:], "--minutes", f"{after['wall_s'] / 60 + 0.1:.3f}", "--resume"])
    last = json.loads(out.with_suffix(".json").read_text())
    assert last["resumes"][-1]["buffer"] is False and last["policy_steps"] > after["policy_steps"]


def test_result_files_are_replaced_whole_and_readable_by_others(tmp_path):
    path = tmp_path / "run.json"
    bingrasp_run.write_json_atomically(path, {"policy_steps": 1})
    assert path.stat().st_mode & 0o777 == 0o644
    with pytest.raises(TypeError):
        bingrasp_run.write_json_atomically(path, {"policy_steps": object()})  # not JSON: fails mid-write
    assert json.loads(path.read_text()) == {"policy_steps": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]  # no temporary file left behind


def test_sac_on_the_same_curriculum(tmp_path):
    from stable_baselines3 import SAC

    out = tmp_path / "sac"
    # 80 policy steps (not a few wall-seconds, which a loaded machine turns into fewer than 50)
    bingrasp_run.main(["--algo", "sac", "--minutes", "10", "--true-start-every", "100", "--true-start-episodes", "1",
                       "--set", "learning_starts=50", "--set", "n_timesteps=80", "--out", str(out)])  # fmt: skip
    result = json.loads(out.with_suffix(".json").read_text())
    entry = read_hyperparams("sac_dgql", "DGQL/BinGraspStateReplay-v0")
    assert result["settings"]["algo"] == "sac" and result["settings"]["model"]["gamma"] == str(entry["gamma"])
    assert result["policy_steps"] > 50 and result["true_start"] and result["stage"] == result["num_stages"] - 1
    model = SAC.load(out.with_suffix(".zip"))
    assert model.num_timesteps == result["checkpoint"]["policy_steps"]


def test_env_kwargs_of_a_run_reach_its_true_start_and_its_stage_probe(tmp_path, capsys):
    out = tmp_path / "centric"
    bingrasp_run.main(["--minutes", "0.05", "--true-start-every", "10000", "--true-start-episodes", "1",
                       "--set", "env_kwargs.object_centric=true", "--set", "env_kwargs.num_stages=20",
                       "--out", str(out)])  # fmt: skip
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["true_start"] and result["num_stages"] == 20  # the 63-feature true-start env was built
    # The probe rebuilds the run's env (object-centric features, K = 20) from MODEL.json.
    stage_probe.main([str(out.with_suffix(".zip")), "--stage", "18", "--episodes", "1", "--held-out", "1"])
    printed = capsys.readouterr().out
    assert "at stage 18 of 20" in printed and "true start, 1 held-out scenes" in printed
