"""The BC probes of BinGrasp (issue 42): the expert-observability fits and the DART / expert-target probe, run small."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.robot
def test_the_observability_probe_keeps_the_experts_hidden_state_and_fits_every_input_set(tmp_path: Path) -> None:
    from dgql_sb3.experiments.probes import expert_observability as probe

    data = probe.record(0, 2, 0.0, "clearance", tmp_path / "episodes.npz")
    steps = len(data["obs"])
    assert steps > 20 and (tmp_path / "episodes.npz").is_file()
    assert data["controller"].shape == (steps, 4) and data["plan"].shape == (steps, 5)
    np.testing.assert_array_equal(data["phase"][:, : len(probe.PHASES)].sum(axis=1), np.ones(steps))  # one-hot
    # Each episode starts with no previous action and its first observation as the previous one.
    firsts = np.r_[True, data["episode"][1:] != data["episode"][:-1]]
    assert not data["previous_action"][firsts].any()
    np.testing.assert_array_equal(data["previous_obs"][firsts], data["obs"][firsts])
    np.testing.assert_array_equal(data["previous_action"][~firsts], data["label"][np.flatnonzero(~firsts) - 1])
    assert probe.close_starts(data).sum() == 2  # the expert starts to close once per episode
    again = probe.record(0, 2, 0.0, "clearance", tmp_path / "episodes.npz")  # read back from the cache
    np.testing.assert_array_equal(again["label"], data["label"])
    out = tmp_path / "probe"
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.probes.expert_observability", "--train", "2", "--test", "1",
         "--steps", "30", "--seeds", "0", "--expert-target", "nearest", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    saved = json.loads((out / "results_noise0_nearest.json").read_text())
    assert list(saved["results"]) == list(probe.INPUT_SETS) and saved["args"]["expert_target"] == "nearest"
    for runs in saved["results"].values():
        assert len(runs) == 1 and all(0 <= value <= 2 for value in runs[0]["rms"].values())
    table = (out / "table_noise0_nearest.md").read_text()
    assert table.count("\n| ") == len(probe.INPUT_SETS) + 1 and "expert target nearest" in table


@pytest.mark.robot
def test_the_dart_probe_records_a_nearest_target_set_and_names_its_runs_apart(tmp_path: Path) -> None:
    out = tmp_path / "dart"
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.probes.dart_noise", "--noises", "0", "--demos", "3",
         "--scenes", "2", "--error-demos", "1", "--offline-steps", "10", "--expert-target", "nearest",
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    # a run with --offline-steps is named apart from the entry's (the first runs' names have neither)
    run = json.loads((out / "runs" / "sigma0__mse__seed0__demos3__updates10_nearest.json").read_text())
    assert run["expert_target"] == "nearest" and run["demos"] == 3 and run["final_eval"]["scenes"] == 2
    assert run["demo_file"].endswith("bingrasp_3_dart0_nearest.npz")  # recorded, not the shipped clearance set
    assert run["offline_steps"] == 10
    assert "| 3 | nearest | 0 | mse | 10 | 1 |" in (out / "dart_noise.md").read_text()
