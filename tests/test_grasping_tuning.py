"""Tuning on validation scenes: a variant's YAML, its jobs on scenes that are neither held-out nor demo scenes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("dgql_envs.bingrasp._robosuite")  # robosuite, quietly; skips without the robot extra

from dgql_sb3 import BC  # noqa: E402
from dgql_sb3.experiments import grasping, grasping_tuning  # noqa: E402

pytestmark = pytest.mark.robot
QUICK = grasping.PRESETS["quick"]
NORMALIZE = "normalize={'norm_obs': True, 'norm_reward': False}"


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A BC variant (normalized, another learning rate) and the default, 2 and 1 seeds, quick preset."""
    out = tmp_path_factory.mktemp("tuning")
    common = ["--quick", "--out", str(out), "--method", "bc", "--scenes", "3"]
    grasping_tuning.main([*common, "--variant", "norm", "--set", NORMALIZE, "learning_rate=0.002", "--seeds", "2"])
    grasping_tuning.main([*common, "--variant", "default", "--save-models"])
    return out


def test_a_variant_runs_with_its_yaml_on_validation_scenes(tuned: Path) -> None:
    folder = tuned / "bc" / "norm"
    entry = yaml.safe_load((folder / "hyperparams" / "bc.yml").read_text())[QUICK.plain_id]
    assert entry["learning_rate"] == 0.002 and entry["normalize"] == {"norm_obs": True, "norm_reward": False}
    # Only the method's own entry changed: the other files are the shipped ones.
    shipped = yaml.safe_load((grasping.HYPERPARAMS_DIR / "qtopt.yml").read_text())
    assert yaml.safe_load((folder / "hyperparams" / "qtopt.yml").read_text()) == shipped
    for seed in (0, 1):
        result = grasping.load_job_result(folder / "jobs" / f"bc__demos100__seed{seed}.json", QUICK)
        assert result["true_start_scenes"] == [grasping_tuning.VALIDATION_SEED_START, 3]
        assert result["hyperparams"][f"bc.yml {QUICK.plain_id}"]["learning_rate"] == 0.002
    assert (tuned / "bc" / "default" / "models" / "bc__demos100__seed0.zip").is_file()  # --save-models
    assert not (folder / "models").exists()
    default = json.loads((tuned / "bc" / "default" / "jobs" / "bc__demos100__seed0.json").read_text())
    assert default["hyperparams"] == grasping.job_hyperparams(grasping.Job("bc", "demos100", 0), QUICK)


def test_the_report_lists_every_variant_with_its_changes(tuned: Path) -> None:
    report = (tuned / "tuning.md").read_text()
    rows = [line for line in report.splitlines() if line.startswith("| bc |")]
    assert len(rows) == 2
    default, norm = sorted(rows)  # "default" < "norm"
    assert "(the YAML as it is)" in default and "| 1 |" in default
    assert all("| - |" in row for row in rows)  # BC has no curriculum
    assert "`learning_rate=0.002`" in norm and "| 2 |" in norm and "3 from 2,000,000" in norm
    # The final evaluations (the last policy on the preset's final-evaluation scenes) come first.
    evals = [json.loads(p.read_text())["final_eval"] for p in sorted(tuned.glob("bc/norm/jobs/*.json"))]
    assert all(e["first_seed"] == grasping_tuning.VALIDATION_SEED_START for e in evals)
    successes = [e["success"] for e in evals]
    assert f"| {np.mean(successes):.3f} ± {np.std(successes):.3f} ({evals[0]['scenes']}) | 3 from" in norm
    # The method's budget over its variants: 2 variants, 3 jobs, 1 on >= 2 seeds, both at the preset's budget.
    (summary,) = [line for line in report.splitlines() if line.startswith("| **bc** |")]
    jobs = [json.loads(p.read_text()) for p in sorted(tuned.glob("bc/*/jobs/*.json"))]
    env_steps, cpu_h = sum(job["env_steps"] for job in jobs), sum(job["cpu_s"] for job in jobs) / 3600
    assert summary == f"| **bc** | 2 | 3 | 1 | 2 | {env_steps:,} | {cpu_h:.1f} |"
    assert report.index("## Tuning budget per method") < report.index("## Every variant") < report.index(default)


def test_a_normalized_clone_learns_on_the_statistics_of_its_demos(tuned: Path, tmp_path: Path) -> None:
    """BC behind VecNormalize (the `normalize` key): the demos' observations set the statistics."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    demos = tuned / "bc" / "norm" / "jobs" / ".demos" / "first4_bingrasp_100.npz"
    env = VecNormalize(make_vec_env(QUICK.plain_id, env_kwargs={"object_centric": True}), norm_reward=False)
    bc = BC("MlpPolicy", env, demos=demos, demo_env_id=QUICK.plain_id, demo_env_kwargs={"object_centric": True})
    bc.pretrain(2)
    observations = bc.replay_buffer.observations[: bc.num_demo_transitions, 0]
    assert env.obs_rms.count > len(observations)
    assert np.allclose(env.obs_rms.mean, observations.mean(axis=0), atol=0.05 * observations.std() + 1e-6)


def test_rerunning_a_variant_skips_it_and_other_changes_need_another_name(tuned: Path, capsys) -> None:
    common = ["--quick", "--out", str(tuned), "--method", "bc", "--scenes", "3"]
    stale = tuned / "bc" / "norm" / "jobs" / ".checkpoints" / "bc__demos100__seed0" / "50000"
    stale.mkdir(parents=True)  # as a job cut off after its result file, before its cleanup, leaves it
    (stale / "state.json").write_text("{}")
    grasping_tuning.main([*common, "--variant", "norm", "--set", NORMALIZE, "learning_rate=0.002", "--seeds", "2"])
    assert "bc norm: 2 of 2 jobs finished (skipped), 0 to run" in capsys.readouterr().out
    assert not stale.parent.exists(), "a finished job's stale checkpoint is removed"
    with pytest.raises(SystemExit, match="give these --set items another --variant name"):
        grasping_tuning.main([*common, "--variant", "norm", "--set", "learning_rate=0.1"])


def test_seed_list_runs_only_the_seeds_it_names(tuned: Path, capsys) -> None:
    """--seed-list 2 beside a finished --seeds 2: one job to run, seed 2, and the report counts 3 seeds."""
    common = ["--quick", "--out", str(tuned), "--method", "bc", "--scenes", "3"]
    grasping_tuning.main([*common, "--variant", "norm", "--set", NORMALIZE, "learning_rate=0.002", "--seed-list", "1"])
    assert "bc norm: 1 of 1 jobs finished (skipped), 0 to run" in capsys.readouterr().out
    rows = grasping_tuning.main([*common, "--variant", "norm", "--set", NORMALIZE, "learning_rate=0.002",
                                 "--seed-list", "2"])  # fmt: skip
    assert "bc norm: 0 of 1 jobs finished (skipped), 1 to run" in capsys.readouterr().out
    assert sorted(path.name for path in (tuned / "bc" / "norm" / "jobs").glob("*.json")) == [
        f"bc__demos100__seed{seed}.json" for seed in (0, 1, 2)]  # fmt: skip
    assert [row["seeds"] for row in rows if row["variant"] == "norm"] == [3]
    for bad in (["--seed-list", "1", "1"], ["--seed-list", "-1"], ["--seeds", "2", "--seed-list", "2"]):
        with pytest.raises(SystemExit):
            grasping_tuning.parse_args([*common, "--variant", "norm", *bad])


def test_validation_scenes_miss_the_held_out_and_the_demo_scenes() -> None:
    seeds = grasping_tuning.validation_seeds(QUICK, grasping_tuning.VALIDATION_SEED_START, 5)
    assert seeds == list(range(2_000_000, 2_000_005))
    with pytest.raises(ValueError, match="held-out or demo scenes"):
        grasping_tuning.validation_seeds(QUICK, grasping.HELD_OUT_SEED_START, 3)
    with pytest.raises(ValueError, match="held-out or demo scenes"):
        grasping_tuning.validation_seeds(QUICK, 0, 3)  # the first demos' scenes


def test_bad_variants_are_refused(tmp_path: Path) -> None:
    common = ["--quick", "--out", str(tmp_path), "--method", "bc"]
    with pytest.raises(SystemExit):  # argparse: the default variant is the YAML as it is
        grasping_tuning.main([*common, "--set", "learning_rate=0.1"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        grasping_tuning.main([*common, "--variant", "broken", "--set", "learning_rate"])
    with pytest.raises(ValueError, match="must see the observation"):  # a variant may not change the observation
        grasping_tuning.main([*common, "--variant", "raw", "--set", "env_kwargs.object_centric=false"])


def test_the_guide_of_a_normalized_clone_runs_with_the_clones_statistics(tmp_path: Path) -> None:
    """A guide variant changes its clone's entry (bc.yml); a normalizing clone guides through its statistics."""
    grasping_tuning.main(["--quick", "--out", str(tmp_path), "--method", "guide", "--variant", "bc-norm", "--set",
                          NORMALIZE, "--scenes", "2"])  # fmt: skip
    folder = tmp_path / "guide" / "bc-norm"
    result = grasping.load_job_result(folder / "jobs" / "guide__demos100__seed0.json", QUICK)
    assert result["hyperparams"][f"bc.yml {QUICK.plain_id}"]["normalize"] == {"norm_obs": True, "norm_reward": False}
    assert result["replay_steps"] > 0  # the guide rolled out
    assert not list((folder / "jobs" / ".guides").iterdir())  # the guide and its statistics lived for the job only


def test_the_guides_curriculum_has_jsrls_relative_gate_and_a_variant_changes_only_it(tmp_path: Path) -> None:
    """The guide's curriculum is ``qtopt.yml``'s ``DGQL/Guided-v0`` entry (JSRL's relative gate and the guide's
    steps in the learner's buffer, shipped); ``curriculum.threshold=0.5`` changes that entry only, and the job
    runs with it."""
    grasping_tuning.main(["--quick", "--out", str(tmp_path), "--method", "guide", "--variant", "beta-half",
                          "--set", "curriculum.threshold=0.5", "--scenes", "2"])  # fmt: skip
    folder = tmp_path / "guide" / "beta-half"
    written = yaml.safe_load((folder / "hyperparams" / "qtopt.yml").read_text())
    ((name, kwargs),) = written[grasping.GUIDED_ID]["callback"][0].items()
    assert name == "dgql_sb3.callbacks.CurriculumCallback" and kwargs["gate"] == "relative"
    assert kwargs["store_prefix"] is True
    assert kwargs["threshold"] == 0.5
    shipped = yaml.safe_load((grasping.HYPERPARAMS_DIR / "qtopt.yml").read_text())
    for env_id in (QUICK.plain_id, QUICK.replay_id):  # only the curriculum's entry changed (not DGQL's)
        assert written[env_id] == shipped[env_id]
    assert yaml.safe_load((folder / "hyperparams" / "bc.yml").read_text()) == yaml.safe_load(
        (grasping.HYPERPARAMS_DIR / "bc.yml").read_text())  # fmt: skip
    result = grasping.load_job_result(folder / "jobs" / "guide__demos100__seed0.json", QUICK)
    (row,) = [line for line in (tmp_path / "tuning.md").read_text().splitlines() if line.startswith("| guide |")]
    assert grasping_tuning.curriculum_summary(result["stage_curve"]) in row  # the report shows where it got to
    recorded = result["hyperparams"][f"qtopt.yml {grasping.GUIDED_ID}"]["callback"][0]
    assert recorded[name]["gate"] == "relative" and recorded[name]["threshold"] == 0.5  # what the job ran with
    assert f"qtopt.yml {QUICK.replay_id}" not in result["hyperparams"]  # DGQL's entry is not the guide's
    assert result["prefix_steps_stored"] > 0  # the guide's steps went into the learner's buffer
    # The stage moved back exactly where the relative gate says (beta x the best success so far, success > 0).
    threshold = kwargs["threshold"]
    checks = result["stage_curve"]
    assert len(checks) >= 2 and result["replay_steps"] > 0
    best = None
    for (_, stage, success), (_, next_stage, _) in zip(checks, checks[1:]):
        passes = success > 0 and success >= threshold * (best or 0.0)
        assert next_stage == (stage - 1 if passes and stage > 0 else stage), (stage, success, best)
        best = success if best is None else max(best, success)


def test_curriculum_items_need_a_method_with_a_curriculum(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bc has no curriculum"):
        grasping_tuning.main(["--quick", "--out", str(tmp_path), "--method", "bc", "--variant", "gate",
                              "--set", "curriculum.gate=relative"])  # fmt: skip


def test_a_guide_variant_can_change_its_learner_apart_from_its_clone(tmp_path: Path) -> None:
    """``learner.KEY=VALUE`` changes the guide's QT-Opt learner (qtopt.yml's plain entry), and the job reads it."""
    folder = tmp_path / "hyperparams"
    grasping_tuning.write_variant_hyperparams(folder, "guide", QUICK, ("learner.gamma=0.95", "learning_rate=0.002"))
    shipped = {name: yaml.safe_load((grasping.HYPERPARAMS_DIR / name).read_text()) for name in ("qtopt.yml", "bc.yml")}
    written = {name: yaml.safe_load((folder / name).read_text()) for name in ("qtopt.yml", "bc.yml")}
    assert written["qtopt.yml"][QUICK.plain_id] == {**shipped["qtopt.yml"][QUICK.plain_id], "gamma": 0.95}
    assert written["qtopt.yml"][QUICK.replay_id] == shipped["qtopt.yml"][QUICK.replay_id]
    assert written["qtopt.yml"][grasping.GUIDED_ID] == shipped["qtopt.yml"][grasping.GUIDED_ID]
    assert written["bc.yml"][QUICK.plain_id] == {**shipped["bc.yml"][QUICK.plain_id], "learning_rate": 0.002}
    read = grasping.job_hyperparams(grasping.Job("guide", "demos100", 0), QUICK, folder)
    assert read[f"qtopt.yml {QUICK.plain_id}"]["gamma"] == 0.95  # what the guide's job records and learns with
    with pytest.raises(ValueError, match="only \\['guide'\\] have a learner"):
        grasping_tuning.write_variant_hyperparams(tmp_path / "dgql", "dgql", QUICK, ("learner.gamma=0.95",))
    assert not (tmp_path / "dgql").exists()  # all or nothing



def test_a_guide_variant_can_change_its_curriculums_number_of_stages(tmp_path: Path) -> None:
    """``curriculum.env_kwargs.num_stages`` lands in ``DGQL/Guided-v0``'s entry, which the guide's job reads."""
    folder = tmp_path / "hyperparams"
    grasping_tuning.write_variant_hyperparams(folder, "guide", QUICK, ("curriculum.env_kwargs.num_stages=5",))
    shipped = {name: yaml.safe_load((grasping.HYPERPARAMS_DIR / name).read_text()) for name in ("qtopt.yml", "bc.yml")}
    written = {name: yaml.safe_load((folder / name).read_text()) for name in ("qtopt.yml", "bc.yml")}
    guided = shipped["qtopt.yml"][grasping.GUIDED_ID]
    expected = {**guided, "env_kwargs": {**guided["env_kwargs"], "num_stages": 5}}
    assert written["qtopt.yml"][grasping.GUIDED_ID] == expected
    assert written["bc.yml"] == shipped["bc.yml"]
    assert written["qtopt.yml"][QUICK.plain_id] == shipped["qtopt.yml"][QUICK.plain_id]
    # dgql's curriculum is its own entry: the same item sets its env kwarg there
    grasping_tuning.write_variant_hyperparams(tmp_path / "dgql", "dgql", QUICK, ("curriculum.env_kwargs.num_stages=7",))
    dgql = yaml.safe_load((tmp_path / "dgql" / "qtopt.yml").read_text())[QUICK.replay_id]
    assert dgql["env_kwargs"]["num_stages"] == 7
    with pytest.raises(ValueError, match="bc has no curriculum"):
        grasping_tuning.write_variant_hyperparams(tmp_path / "bc", "bc", QUICK, ("curriculum.env_kwargs.num_stages=5",))

def test_an_observation_variant_changes_what_every_method_sees() -> None:
    """``--observation`` sets an env kwarg in every entry the suite reads, so the comparison stays fair."""
    pixels = grasping.PRESETS["pixels"]
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "hyperparams"
        grasping_tuning.write_variant_hyperparams(folder, "dgql", pixels, ("policy=MultiInputPolicy",),
                                                  ("proprioception=true",))  # fmt: skip
        assert grasping.observation_kwargs(pixels, folder) == {"proprioception": True}
        qtopt = yaml.safe_load((folder / "qtopt.yml").read_text())
        assert qtopt[pixels.replay_id]["policy"] == "MultiInputPolicy"  # the method's own entry only
        assert qtopt[pixels.plain_id]["policy"] == "CnnPolicy"
        for algo in ("bc", "awac", "cql_qtopt"):
            entry = yaml.safe_load((folder / f"{algo}.yml").read_text())[pixels.plain_id]
            assert entry["env_kwargs"]["proprioception"] is True


def _demo_mix_job(tmp_path: Path, method: str, item: str, entry_id: str) -> Path:
    """A quick variant of ``method`` with the ``--set`` ``item`` (demo ratio 0.5), its record checked: its model."""
    grasping_tuning.main(["--quick", "--out", str(tmp_path), "--method", method, "--variant", "demo-mix",
                          "--set", item, "--scenes", "2", "--save-models"])  # fmt: skip
    folder = tmp_path / method / "demo-mix"
    result = json.loads((folder / "jobs" / f"{method}__demos100__seed0.json").read_text())
    assert result["hyperparams"][f"qtopt.yml {entry_id}"]["demo_ratio"] == 0.5
    assert result["replay_steps"] > 0  # still the curriculum's replays (the guide's roll-outs)
    assert result["demo_cache"]["stored"] == 1  # the demos were replayed into observations once, for the buffer
    return folder / "models" / f"{method}__demos100__seed0.zip"


def test_a_dgql_variant_with_a_demo_ratio_trains_on_the_demos_too(tmp_path: Path) -> None:
    from dgql_sb3 import CQLQTOpt

    path = _demo_mix_job(tmp_path, "dgql", "demo_ratio=0.5", QUICK.replay_id)
    model = CQLQTOpt.load(path, device="cpu")
    assert model.cql_alpha == 0.0 and model.demo_ratio == 0.5


def test_a_guide_whose_learner_has_a_demo_ratio_trains_on_the_demos_too(tmp_path: Path) -> None:
    """``--set learner.demo_ratio=...``: the guide's QT-Opt draws that share of each batch from the demos."""
    from dgql_sb3 import QTOpt

    path = _demo_mix_job(tmp_path, "guide", "learner.demo_ratio=0.5", QUICK.plain_id)
    model = QTOpt.load(path, device="cpu")
    assert model.demo_ratio == 0.5 and model.num_demo_transitions > 0
