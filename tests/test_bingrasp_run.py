"""The 45-minute DGQL run script on BinGrasp, cut to seconds: records, files, held-out scenes."""

import json

import pytest

pytest.importorskip("dgql_envs.bingrasp._robosuite")

import dgql_envs  # noqa: E402
from dgql_sb3.experiments import bingrasp_run  # noqa: E402
from dgql_sb3.experiments.hyperparams import model_kwargs, read_hyperparams  # noqa: E402

pytestmark = pytest.mark.robot


def test_a_short_run_writes_its_record_plot_and_model(tmp_path):
    out = tmp_path / "run"
    bingrasp_run.main(
        ["--minutes", "0.15", "--true-start-every", "100", "--true-start-episodes", "1", "--out", str(out)]
    )
    result = json.loads(out.with_suffix(".json").read_text())
    entry = read_hyperparams("qtopt", "DGQL/BinGraspStateReplay-v0")
    assert result["num_stages"] == entry["env_kwargs"]["num_stages"] and result["settings"]["n_envs"] == entry["n_envs"]
    assert result["policy_steps"] > 0 and result["replay_steps"] > 0
    assert [record["policy_steps"] for record in result["true_start"]][:2] == [1, 100]
    assert result["true_start_eval_steps"] >= len(result["true_start"])  # at least one step per evaluated scene
    demo_seeds = {d.reset_seed for d in dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_1000.npz"))}
    assert result["settings"]["held_out_seeds"][0] > max(demo_seeds)
    assert out.with_suffix(".png").stat().st_size > 0 and out.with_suffix(".zip").stat().st_size > 0
    assert "n_timesteps" not in model_kwargs(entry) and model_kwargs(entry)["gamma"] == entry["gamma"]
