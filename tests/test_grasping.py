"""The grasping comparison: the --quick suite end to end (a worker pool and Ray), skipping, schema, accounting."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dgql_envs.bingrasp._robosuite")  # robosuite, quietly; skips without the robot extra

import dgql_envs  # noqa: E402
from dgql_sb3.experiments import grasping  # noqa: E402

pytestmark = pytest.mark.robot
ROOT = Path(__file__).resolve().parent.parent
QUICK = grasping.PRESETS["quick"]
#: The jobs the Ray test runs again (one of each kind: curriculum, offline-online, offline only).
RAY_JOBS = ("--methods", "dgql", "cql", "bc", "--conditions", "demos100")


def _comparable(path: Path) -> dict:
    result = json.loads(path.read_text())
    result.pop("wall_s"), result.pop("cpu_s")
    result.pop("demo_cache", None)  # which job of a run replays a set first (and stores it) is the pool's order
    return result


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The whole --quick suite (1 seed), run as a user runs it, on a local pool of 2 workers."""
    out = tmp_path_factory.mktemp("grasping")
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.grasping", "--quick", "--seeds", "1", "--workers", "2",
         "--no-progress", "--save-models", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "22 jobs: 0 finished (skipped), 22 to run" in result.stdout
    return out


def test_saved_models_are_the_jobs_final_policies_and_the_stage_probe_reads_them(suite: Path, capsys) -> None:
    from dgql_sb3.experiments.probes import stage_probe

    models = suite / "models"
    jobs = grasping.suite_jobs(grasping.METHODS, QUICK.conditions, 1)
    assert sorted(path.stem for path in models.glob("*.zip")) == sorted(job.name for job in jobs)
    # The entries normalize observations (BC's from its demos' statistics): they are saved beside the model.
    assert (models / "dgql__demos100__seed0.vecnormalize.pkl").is_file()
    assert (models / "bc__demos100__seed0.vecnormalize.pkl").is_file()
    stage_probe.main([str(models / "dgql__demos100__seed0.zip"), "--stage", "0", "--episodes", "1", "--held-out", "2",
                      "--scene-start", "2000000", "--by-object", "--trace-failures", "2"])  # fmt: skip
    printed = capsys.readouterr().out
    assert "success: greedy" in printed and "true start, 2 held-out scenes from seed 2,000,000" in printed
    assert "true start by the object under the gripper" in printed
    # A 400-step quick model does not grasp: both scenes fail, and are traced step by step.
    assert printed.count("failed true start, scene 200000") == 2 and "reward 0: " in printed
    outcomes = re.search(r"outcomes: success (\d+), lifts, fails (\d+), closes, no lift (\d+), never closes (\d+)",
                         printed)  # fmt: skip
    assert outcomes and outcomes.group(1) == "0" and sum(int(n) for n in outcomes.groups()) == 2
    # SAC's and BC's models too: SAC's first critic is read, BC has none; CEM settings are QT-Opt's only.
    stage_probe.main([str(models / "sac__demos100__seed0.zip"), "--stage", "0", "--episodes", "1", "--held-out", "1",
                      "--scene-start", "2000000"])  # fmt: skip
    printed = capsys.readouterr().out
    assert "(SAC) at stage 0" in printed and "the policy's mean action" in printed and "n/a" not in printed
    stage_probe.main([str(models / "bc__demos100__seed0.zip"), "--stage", "0", "--episodes", "1"])
    printed = capsys.readouterr().out
    assert "(BC) at stage 0" in printed and "Q(greedy)" in printed and "n/a  (no critic)" in printed
    assert re.search(r"success: greedy\s+[01]\.000", printed)
    with pytest.raises(SystemExit):
        stage_probe.main([str(models / "bc__demos100__seed0.zip"), "--stage", "0", "--cem", "8,2,1"])
    assert "--cem needs a QT-Opt model" in capsys.readouterr().err


def test_the_imitation_probe_measures_saved_policies_against_the_demos(suite: Path, capsys) -> None:
    from dgql_sb3.experiments.probes import imitation_probe

    models = suite / "models"
    imitation_probe.main([str(models / "bc__demos100__seed0.zip"), str(models / "sac__demos100__seed0.zip"),
                          "--max-demos", "2", "--unseen", "2", "--scenes", "2"])  # fmt: skip
    printed = capsys.readouterr().out
    assert "(BC)" in printed and "(SAC)" in printed
    fits = re.findall(r"\((\d+) steps\): ((?:\d+\.\d{3} ?){10})", printed)
    assert len(fits) == 4  # two models, each on the 2 first demos and 2 unseen ones
    for steps, values in fits:
        numbers = [float(v) for v in values.split()]
        assert int(steps) > 0 and all(v >= 0 for v in numbers) and all(v <= 1 for v in numbers[-4:])
    pattern = r"success (\d\.\d\d), closed (\d\.\d\d), reached pose (\d\.\d\d), closed at pose (\d\.\d\d)"
    loops = re.findall(pattern, printed)
    assert len(loops) == 2
    for _success, closed, reached, closed_at_pose in loops:
        assert float(closed_at_pose) <= min(float(closed), float(reached))  # closing there is both
    # Demos of the 100-demo set are all seen when it is the --demos set: none is left to call unseen.
    hundred = dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    with pytest.raises(ValueError, match="none unseen"):
        imitation_probe.unseen_demos(hundred, [hundred], 5)
    with pytest.raises(SystemExit):
        imitation_probe.main([str(models / "bc__demos100__seed0.zip"), "--pose-xy", "0"])
    assert "--pose-xy and --pose-z must be > 0" in capsys.readouterr().err


def test_every_job_of_the_suite_writes_its_file_and_the_report(suite: Path) -> None:
    names = sorted(path.stem for path in (suite / "jobs").glob("*.json"))
    assert names == sorted(job.name for job in grasping.suite_jobs(grasping.METHODS, QUICK.conditions, 1))
    assert not any("demos20000" in name for name in names)  # recorded on demand: the paper preset only
    report = (suite / "grasping.md").read_text()
    rows = ("| dgql | demos100 |", "| qtopt | scenes100 |", "| guide | demos200 |", "| awac | demos2000 |",
            "| sac | demos100 |")  # fmt: skip
    for row in rows:
        assert row in report
    assert "not reached" in report  # no method grasps with a 400-step budget and an 8-unit net
    assert (suite / "grasping.png").stat().st_size > 20_000


def test_jobs_replay_a_demo_set_once_and_a_loaded_set_trains_the_same(suite: Path, tmp_path: Path,
                                                                        monkeypatch) -> None:  # fmt: skip
    records = {path.stem: json.loads(path.read_text()) for path in (suite / "jobs").glob("*.json")}
    used = [record["demo_cache"] for record in records.values() if "demo_cache" in record]
    # The methods with the demos' transitions in a buffer (DGQL's entry has demo_ratio: the mix in its batches).
    assert {record["method"] for name, record in records.items() if "demo_cache" in record} <= {"bc", "awac",
                                                                                                 "cql", "guide", "dgql"}
    stored = list((suite / "jobs" / ".demos" / "transitions").glob("*.npz"))
    assert stored and sum(use["stored"] for use in used) >= len(stored)  # two workers may both store a set
    assert sum(use["loaded"] for use in used) >= 1
    # A job that replays (no cache) ends where the suite's job, replayed or loaded, ended.
    monkeypatch.setenv("DGQL_DEMO_CACHE", "off")
    job = grasping.Job("bc", "demos100", 0)
    replayed = grasping.run_job(job, QUICK, tmp_path)
    assert "demo_cache" not in replayed and not (tmp_path / "jobs" / ".demos" / "transitions").exists()
    assert _comparable(tmp_path / "jobs" / f"{job.name}.json") == _comparable(suite / "jobs" / f"{job.name}.json")


def test_grasping_json_has_the_issue_schema(suite: Path) -> None:
    data = json.loads((suite / "grasping.json").read_text())
    assert len(data["runs"]) == 22 and data["preset"]["name"] == "quick"
    for run in data["runs"]:
        assert set(grasping.RUN_KEYS) <= set(run)
        assert run["method"] in grasping.METHODS and run["condition"] in grasping.CONDITIONS
        assert isinstance(run["seed"], int) and isinstance(run["demos"], int)
        assert 0.0 <= run["final_success"] <= 1.0 and run["final_success"] == run["curve"][-1][1]
        assert all(len(point) == 2 for point in run["curve"])
        steps = [point[0] for point in run["curve"]]
        assert steps == sorted(steps) and steps[-1] == run["env_steps"]


def test_accounting_counts_replayed_guide_and_evaluation_steps(suite: Path) -> None:
    runs = {(r["method"], r["condition"]): r for r in json.loads((suite / "grasping.json").read_text())["runs"]}
    for run in runs.values():
        assert run["env_steps"] == run["policy_steps"] + run["replay_steps"] + run["eval_steps"]
        if run["method"] != "bc":
            assert QUICK.budget <= run["env_steps"] < QUICK.budget + 150  # stops at the budget (one reset over)
    for method in ("dgql", "guide", "sac"):  # curriculum methods: replay (guide) and evaluation steps charged
        run = runs[(method, "demos100")]
        entry = grasping.hyperparams(QUICK, *{"dgql": ("qtopt", QUICK.replay_id), "sac": ("sac_dgql", QUICK.replay_id),
                                              "guide": ("qtopt", "DGQL/Guided-v0")}[method])  # fmt: skip
        # Checks from training episodes cost no env steps (DGQL's entry); greedy evaluation episodes are charged.
        by_training = entry["callback"][0]["dgql_sb3.callbacks.CurriculumCallback"].get("stage_check") == "training"
        assert run["replay_steps"] > 0 and run["policy_steps"] < QUICK.budget
        assert (run["eval_steps"] == 0) if by_training else (run["eval_steps"] > 0)
        num_stages = grasping.hyperparams(QUICK, "qtopt", QUICK.replay_id)["env_kwargs"]["num_stages"]
        assert run["stage_curve"] and all(0 <= stage < num_stages for _steps, stage, _success in run["stage_curve"])
    for method in ("qtopt", "cql", "awac"):  # no replay; scenes100 resets to demo scenes without replaying
        for condition in ("demos100", "scenes100"):
            run = runs[(method, condition)]
            assert run["replay_steps"] == run["eval_steps"] == 0 and run["policy_steps"] == run["env_steps"]
    assert runs[("awac", "demos100")]["offline_gradient_steps"] == QUICK.offline_steps
    assert runs[("guide", "demos100")]["offline_gradient_steps"] == QUICK.offline_steps  # its BC guide
    bc = runs[("bc", "demos100")]
    assert bc["env_steps"] == 0 and bc["offline_gradient_steps"] == QUICK.offline_steps and bc["curve"][0][0] == 0
    assert runs[("qtopt", "demos100")]["demos"] == 0 and runs[("cql", "demos1000")]["demos"] == QUICK.demo_limit


def test_rerunning_skips_finished_jobs_and_refuses_another_presets_files(suite: Path, capsys) -> None:
    path = suite / "jobs" / "dgql__demos100__seed0.json"
    before = path.read_text()
    runs = grasping.main(["--quick", "--seeds", "1", "--no-progress", "--out", str(suite)])
    assert "22 jobs: 22 finished (skipped), 0 to run" in capsys.readouterr().out
    assert path.read_text() == before and len(runs) == 22
    with pytest.raises(ValueError, match="use another --out"):
        grasping.main(["--quick", "--budget", "500", "--methods", "dgql", "--seeds", "1", "--out", str(suite)])


def test_seed_list_picks_seeds_so_two_processes_can_share_a_suite(tmp_path: Path, capsys) -> None:
    assert grasping.suite_jobs(["bc", "dgql"], ["demos100"], [2]) == [
        grasping.Job("dgql", "demos100", 2), grasping.Job("bc", "demos100", 2)]  # fmt: skip
    assert grasping.suite_jobs(["bc"], ["demos100"], [2, 0]) == grasping.suite_jobs(["bc"], ["demos100"], 3)[::2]
    command = ["--quick", "--seed-list", "1", "--methods", "bc", "--conditions", "demos100", "--no-progress",
               "--out", str(tmp_path)]  # fmt: skip
    grasping.main(command)  # only seed 1 runs, not 0..1
    assert "1 jobs: 0 finished (skipped), 1 to run" in capsys.readouterr().out
    assert [path.name for path in (tmp_path / "jobs").glob("*.json")] == ["bc__demos100__seed1.json"]
    assert json.loads((tmp_path / "jobs" / "bc__demos100__seed1.json").read_text())["seed"] == 1
    grasping.main(command)  # and a rerun skips it
    assert "1 jobs: 1 finished (skipped), 0 to run" in capsys.readouterr().out
    for bad in (["--seed-list", "1", "1"], ["--seed-list", "-1"], ["--seeds", "2", "--seed-list", "1"]):
        with pytest.raises(SystemExit):
            grasping.parse_args(bad)
    errors = capsys.readouterr().err
    assert "--seed-list must be distinct seeds >= 0, got [1, 1]" in errors and "not allowed with argument" in errors


def test_a_dry_run_lists_the_jobs_to_run_with_their_cost_and_writes_nothing(
    suite: Path, tmp_path: Path, capsys
) -> None:
    (tmp_path / "jobs").mkdir()
    cpu_s = {}
    for name in ("dgql__demos100__seed0", "cql__demos100__seed0"):
        text = (suite / "jobs" / f"{name}.json").read_text()
        (tmp_path / "jobs" / f"{name}.json").write_text(text)
        cpu_s[name.split("__")[0]] = json.loads(text)["cpu_s"]
    before = sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*"))
    runs = grasping.main(["--quick", "--seeds", "2", "--methods", "dgql", "cql", "sac", "--conditions", "demos100",
                          "demos200", "--dry-run", "--no-progress", "--out", str(tmp_path)])  # fmt: skip
    printed = capsys.readouterr().out
    assert runs == [] and sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*")) == before
    assert "8 jobs: 2 finished (skipped), 6 to run" in printed
    listed = {line.split()[0]: line for line in printed.splitlines() if line.startswith("  ")}
    to_run = ["dgql__demos100__seed1", "cql__demos100__seed1", "sac__demos100__seed0", "sac__demos100__seed1",
              "cql__demos200__seed0", "cql__demos200__seed1"]  # fmt: skip
    assert sorted(listed) == sorted(to_run)
    assert f"~{cpu_s['dgql']:,.0f} CPU-s (mean of 1 finished)" in listed["dgql__demos100__seed1"]
    assert f"~{cpu_s['cql']:,.0f} CPU-s (mean of 1 of its other conditions)" in listed["cql__demos200__seed0"]
    assert "no finished job of sac" in listed["sac__demos100__seed0"]
    total = cpu_s["dgql"] + 3 * cpu_s["cql"]
    # The printed total is rounded to whole seconds; summed in another order, a total at x.5 can round either way.
    pattern = r"estimated: ~([\d,]+) CPU-s \(~([\d.]+) CPU-hours\) for 4 jobs, 2 without an estimate"
    summary = re.search(pattern, printed)
    assert summary is not None, printed
    assert abs(int(summary[1].replace(",", "")) - total) <= 0.5 + 1e-6
    assert abs(float(summary[2]) - total / 3600) <= 0.05 + 1e-9
    with pytest.raises(SystemExit):
        grasping.parse_args(["--dry-run", "--report-only"])
    assert "--dry-run lists jobs to run, --report-only runs none" in capsys.readouterr().err


def test_a_finished_job_of_other_hyperparameters_is_not_skipped_silently(suite: Path, tmp_path: Path) -> None:
    name = "dgql__demos100__seed0.json"
    result = json.loads((suite / "jobs" / name).read_text())
    (entry,) = result["hyperparams"].values()  # the job's one YAML entry, as the YAML gives it today
    assert entry["gamma"] == 0.97 and entry["normalize"] == "{'norm_obs': True, 'norm_reward': False}"
    entry["gamma"] = 0.99  # as if the job had been trained before the YAML changed
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / name).write_text(json.dumps(result))
    with pytest.raises(ValueError, match="other hyperparameters"):
        grasping.main(["--quick", "--seeds", "1", "--methods", "dgql", "--conditions", "demos100",
                       "--no-progress", "--out", str(tmp_path)])  # fmt: skip


def test_a_partial_suite_gives_a_partial_table(suite: Path, tmp_path: Path) -> None:
    (tmp_path / "jobs").mkdir()
    for name in ("dgql__demos100__seed0", "qtopt__demos100__seed0"):
        (tmp_path / "jobs" / f"{name}.json").write_text((suite / "jobs" / f"{name}.json").read_text())
    grasping.main(["--quick", "--report-only", "--no-progress", "--out", str(tmp_path)])
    lines = (tmp_path / "grasping.md").read_text().splitlines()
    rows = [line for line in lines if line.startswith("| ")]
    assert [row.split(" | ")[0:2] for row in rows[1:]] == [["| dgql", "demos100"], ["| qtopt", "demos100"]]
    (missing,) = [line for line in lines if line.startswith("Not run yet")]  # what the partial table lacks
    assert "bc (demos100)" in missing and "awac (demos1000)" in missing and "guide (demos100)" in missing
    assert "dgql (demos100)" not in missing and "qtopt (demos100)" not in missing


def test_the_report_reads_the_end_of_a_curve_from_its_last_checks(suite: Path, tmp_path: Path) -> None:
    """Besides the last evaluation (noisy: 20 scenes in the cpu preset), the mean of the last LAST_CHECKS."""
    result = json.loads((suite / "jobs" / "dgql__demos100__seed0.json").read_text())
    result["curve"] = [[step, success] for step, success in enumerate([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])]
    result["final_success"] = 1.0
    (tmp_path / "jobs").mkdir()
    (tmp_path / "jobs" / "dgql__demos100__seed0.json").write_text(json.dumps(result))
    grasping.main(["--quick", "--report-only", "--no-progress", "--out", str(tmp_path)])
    (row,) = [line for line in (tmp_path / "grasping.md").read_text().splitlines() if line.startswith("| dgql")]
    cells = row.split(" | ")
    assert grasping.LAST_CHECKS == 5 and cells[5:7] == ["1.00 ± 0.00", "0.60 ± 0.00"]
    # The headline column is the job's final evaluation (2 scenes in the quick preset), not a check.
    success = result["final_eval"]["success"]
    assert cells[4] == f"**{success:.2f}** ± 0.00 ({result['final_eval']['stderr']:.3f})"


def test_a_bad_job_file_is_refused(suite: Path, tmp_path: Path) -> None:
    result = json.loads((suite / "jobs" / "dgql__demos100__seed0.json").read_text())
    result["replay_steps"] += 1
    (tmp_path / "bad.json").write_text(json.dumps(result))
    with pytest.raises(ValueError, match="not policy \\+ replay \\+ eval"):
        grasping.load_job_result(tmp_path / "bad.json")


def test_held_out_scenes_are_no_demo_scenes() -> None:
    for preset in grasping.PRESETS.values():
        seeds = grasping.held_out_seeds(preset)
        assert len(seeds) == preset.true_start_episodes and min(seeds) >= 1_000_000
        for name in ("bingrasp_100.npz", "bingrasp_200.npz", "bingrasp_1000.npz", "bingrasp_2000.npz"):
            demo_seeds = {demo.reset_seed for demo in dgql_envs.load_demos(dgql_envs.shipped_demos(name)).demos}
            assert not demo_seeds & set(seeds)


def test_ray_gives_the_same_result_files_as_the_pool(suite: Path, tmp_path: Path, one_ray_at_a_time: None) -> None:
    pytest.importorskip("ray")
    # --ray-address local starts ray.init(num_cpus=2): a real local Ray, its tasks in Ray's worker processes.
    grasping.main(["--quick", "--seeds", "1", "--workers", "2", "--ray-address", "local", "--no-progress",
                   "--out", str(tmp_path), *RAY_JOBS])  # fmt: skip
    names = sorted(path.name for path in (tmp_path / "jobs").glob("*.json"))
    assert names == ["bc__demos100__seed0.json", "cql__demos100__seed0.json", "dgql__demos100__seed0.json"]
    for name in names:
        assert _comparable(tmp_path / "jobs" / name) == _comparable(suite / "jobs" / name), name


def test_a_failing_job_loses_only_itself_and_the_rerun_runs_only_it(tmp_path: Path, capsys) -> None:
    # An unreadable demo set (its quick-preset cache file) makes the demos1000 job fail for real.
    bad = tmp_path / "jobs" / ".demos" / f"first{QUICK.demo_limit}_bingrasp_1000.npz"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a demo set")
    command = ["--quick", "--methods", "bc", "--conditions", "demos100", "demos1000", "--seeds", "1",
               "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    with pytest.raises(SystemExit, match="1 jobs failed: bc__demos1000__seed0"):
        grasping.main(command)
    assert [p.name for p in (tmp_path / "jobs").glob("*.json")] == ["bc__demos100__seed0.json"]
    assert "| bc | demos100 |" in (tmp_path / "grasping.md").read_text()  # the report has the finished job
    bad.unlink()
    capsys.readouterr()
    grasping.main(command)
    assert "2 jobs: 1 finished (skipped), 1 to run" in capsys.readouterr().out
    assert len(list((tmp_path / "jobs").glob("*.json"))) == 2


def test_an_unshipped_demo_set_is_recorded_once_and_its_scenes_checked(tmp_path: Path, monkeypatch, capsys) -> None:
    # The paper preset's 20,000-demo set is recorded by the scripted expert on demand; here a 2-demo
    # stand-in for it (a real recording, cut short) under the same condition.
    monkeypatch.setitem(grasping.DEMO_FILES, "demos20000", "bingrasp_2.npz")
    with pytest.raises(FileNotFoundError, match="bingrasp_2.npz .condition demos20000. is not shipped"):
        grasping.full_demo_path("demos20000", tmp_path)
    path = grasping.record_missing_demo_set("demos20000", tmp_path)
    assert path == tmp_path / "bingrasp_2.npz" and "recording 2 scripted-expert demos" in capsys.readouterr().out
    demo_set = dgql_envs.load_demos(path)
    shipped = dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    assert [d.reset_seed for d in demo_set.demos] == [d.reset_seed for d in shipped.demos[:2]]  # a prefix
    stamp = path.stat().st_mtime_ns
    assert grasping.record_missing_demo_set("demos20000", tmp_path) == path and path.stat().st_mtime_ns == stamp
    assert grasping.held_out_seeds(QUICK, [path])[0] == 1_000_000
    with pytest.raises(SystemExit, match="preset cpu has no condition .'demos20000'."):
        grasping.main(["--conditions", "demos20000", "--out", str(tmp_path)])
    # The nearest-target expert's 20,000-demo set is recorded on demand as well, by that expert.
    monkeypatch.setitem(grasping.DEMO_FILES, "nearest20000", "bingrasp_2_nearest.npz")
    nearest = dgql_envs.load_demos(grasping.record_missing_demo_set("nearest20000", tmp_path))
    shipped = dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_100_nearest.npz"))
    assert nearest.extras["expert_target"] == "nearest" == shipped.extras["expert_target"]
    for recorded, prefix in zip(nearest.demos, shipped.demos[:2], strict=True):  # the shipped sets are its prefixes
        np.testing.assert_array_equal(recorded.actions, prefix.actions)


def test_the_nearest_target_conditions_read_their_own_sets_in_the_cpu_preset_only() -> None:
    cpu, quick = grasping.PRESETS["cpu"], grasping.PRESETS["quick"]
    assert set(grasping.NEAREST_CONDITIONS) <= set(cpu.conditions) and "demos20000" not in cpu.conditions
    assert not set(grasping.NEAREST_CONDITIONS) & set(quick.conditions)
    for condition in ("nearest100", "nearest200", "nearest1000", "nearest2000"):
        path = grasping.full_demo_path(condition, Path("unused"))
        demo_set = dgql_envs.load_demos(path)
        assert path.name == f"bingrasp_{len(demo_set)}_nearest.npz" and demo_set.extras["expert_target"] == "nearest"
    jobs = {job.name for job in grasping.suite_jobs(grasping.METHODS, ["nearest100", "nearest200"], 1, cpu.suite)}
    assert jobs == {"bc__nearest100__seed0", *(f"{m}__nearest200__seed0" for m in grasping.FIGURE5_METHODS)}


def test_every_method_sees_the_same_observation(tmp_path: Path) -> None:
    """The plain QT-Opt entry's env kwargs (object-centric state) are every method's; a differing entry is refused."""
    import shutil

    import yaml

    assert grasping.observation_kwargs(QUICK) == {"object_centric": True}
    folder = tmp_path / "hyperparams"
    shutil.copytree(grasping.HYPERPARAMS_DIR, folder)
    entries = yaml.safe_load((folder / "awac.yml").read_text())
    entries[QUICK.plain_id]["env_kwargs"] = {}
    (folder / "awac.yml").write_text(yaml.safe_dump(entries))
    with pytest.raises(ValueError, match=r"awac.yml DGQL/BinGraspState-v0 sets env_kwargs \{\}, but every method"):
        grasping.observation_kwargs(QUICK, folder)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads parent pids from /proc (Linux)")
def test_the_workers_of_a_killed_suite_stop_instead_of_finishing_their_jobs(tmp_path: Path) -> None:
    import os
    import signal
    import time

    def children(pid: int) -> list[int]:
        found = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue  # the process ended while being read
            if int(fields[1]) == pid:
                found.append(int(stat.parent.name))
        return found

    def alive(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    # One QT-Opt job long enough (100,000 env steps) to be running when the suite is killed.
    suite = subprocess.Popen(
        [sys.executable, "-m", "dgql_sb3.experiments.grasping", "--quick", "--methods", "qtopt", "--conditions",
         "demos100", "--seeds", "1", "--budget", "100000", "--no-progress", "--out", str(tmp_path)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while time.monotonic() < deadline and not workers:
        workers = [pid for pid in children(suite.pid) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        time.sleep(0.5)
    assert workers, "the suite started no worker process"
    time.sleep(5)  # the worker is inside its job now
    suite.send_signal(signal.SIGTERM)  # the suite alone, as `kill PID` does: its workers are orphaned
    suite.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(alive(pid) for pid in workers):
        time.sleep(0.5)
    leftover = [pid for pid in workers if alive(pid)]
    for pid in leftover:
        os.kill(pid, signal.SIGKILL)
    assert not leftover, "a worker of the killed suite kept running its job"
    assert not list((tmp_path / "jobs").glob("*.json"))  # and wrote no job file


def test_a_worker_whose_suite_died_before_it_started_ends_at_once() -> None:
    """The race the watcher alone misses: the suite killed between spawning a worker and its initializer."""
    code = "import os, sys; from dgql_sb3.experiments.grasping import exit_when_orphaned; "
    orphan = subprocess.run([sys.executable, "-c", code + "exit_when_orphaned(os.getppid() + 1); print('ran its job')"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert orphan.returncode == 1 and "ran its job" not in orphan.stdout
    child = subprocess.run([sys.executable, "-c", code + "exit_when_orphaned(os.getppid()); print('ran its job')"],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert child.returncode == 0 and "ran its job" in child.stdout


def test_bc_copycat_clones_with_the_gripper_command_kept_and_hidden(tmp_path: Path) -> None:
    from dgql_sb3.buffers import demo_transitions
    from dgql_sb3.experiments.probes import bc_copycat
    from dgql_sb3.experiments.probes.imitation_probe import GRIP_COMMAND_FEATURE, STATE_ID

    demos = dgql_envs.load_demos(dgql_envs.shipped_demos("bingrasp_100.npz"))
    replayed = demo_transitions(dataclasses.replace(demos, demos=demos.demos[:2]), STATE_ID, {"object_centric": True})
    hidden = bc_copycat.hide_command(replayed)
    assert (replayed.observations[:, GRIP_COMMAND_FEATURE] != 0).any()  # the expert's open, then closed
    assert not hidden.observations[:, GRIP_COMMAND_FEATURE].any()
    assert not hidden.next_observations[:, GRIP_COMMAND_FEATURE].any()
    columns = [i for i in range(replayed.observations.shape[1]) if i != GRIP_COMMAND_FEATURE]
    assert (hidden.observations[:, columns] == replayed.observations[:, columns]).all()  # nothing else changed
    # The command on the set's first 4 demos (the replay of all 100 would be most of its time).
    first4 = dataclasses.replace(demos, demos=demos.demos[:4]).save(tmp_path / "first4.npz")
    result = subprocess.run(
        [sys.executable, "-m", "dgql_sb3.experiments.probes.bc_copycat", "--demos", str(first4),
         "--seeds", "1", "--scenes", "1", "--updates", "20"],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    steps = sum(len(demo.actions) for demo in demos.demos[:4])  # 104: every step of every demo is replayed
    assert f"{steps} demo steps" in result.stdout and "20 updates per clone" in result.stdout
    for variant in ("kept", "hidden"):
        summary = re.search(rf"command {variant}\s+\(1 seeds\): closes where the expert starts to (\d\.\d\d) ± 0\.00, "
                            r"success (\d\.\d\d)", result.stdout)  # fmt: skip
        assert summary and 0 <= float(summary.group(1)) <= 1 and float(summary.group(2)) in (0.0, 1.0)


# a curriculum (replay steps, stage), a demo buffer (offline); and a fresh clone of the demo-buffer job:
# only the portable copy (no buffer) is there, so the buffer starts empty and the demos go in again; the
# guide's job, from its portable copy, follows the clone its checkpoint holds instead of training another
@pytest.mark.parametrize(("method", "fresh_clone"), [("dgql", False), ("awac", False), ("awac", True),
                                                     ("guide", True)])  # fmt: skip
def test_a_job_killed_mid_run_resumes_from_its_checkpoint(method: str, fresh_clone: bool, tmp_path: Path,
                                                          capsys) -> None:  # fmt: skip
    import os
    import shutil
    import signal
    import time

    # The first checkpoint comes at 300 env steps, two true-start checks (0, 200) and, for DGQL, curriculum
    # checks in; the kill lands there, 500 env steps (seconds of work) before the job would end.
    budget = 800
    arguments = ["--quick", "--methods", method, "--conditions", "demos100", "--seeds", "1", "--budget", str(budget),
                 "--checkpoint-every", "300", "--no-progress", "--out", str(tmp_path)]  # fmt: skip
    checkpoints = tmp_path / "jobs" / ".checkpoints" / f"{method}__demos100__seed0"
    # start_new_session: SIGKILL to the whole group, the suite and its worker, as a machine shut down does.
    suite = subprocess.Popen([sys.executable, "-m", "dgql_sb3.experiments.grasping", *arguments], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and suite.poll() is None and not list(checkpoints.glob("*/state.json")):
        time.sleep(0.1)
    os.killpg(suite.pid, signal.SIGKILL)
    suite.wait(timeout=30)
    (saved,) = [json.loads(p.read_text()) for p in checkpoints.glob("*/state.json")]
    assert not list((tmp_path / "jobs").glob("*.json")), "the job ended before it was killed"
    assert 0 < saved["policy_steps"] <= saved["env_steps"] < budget
    # Its portable copy: the same checkpoint without the buffer, outside the git-ignored .checkpoints/.
    portable = tmp_path / "jobs" / "portable" / f"{method}__demos100__seed0"
    (copy,) = grasping.checkpoint.complete_checkpoints(portable)
    assert json.loads((copy / "state.json").read_text()) == saved and (copy / "model.zip").is_file()
    assert not (copy / "buffer.pkl").exists() and (checkpoints / copy.name / "buffer.pkl").is_file()
    if method == "guide":  # the clone it follows, with the statistics it sees through
        clone = tmp_path / "jobs" / ".guides" / f"{method}__demos100__seed0.zip"
        assert (copy / "guide.zip").read_bytes() == clone.read_bytes()
        assert (copy / "guide.vecnormalize.pkl").is_file()
        clone.unlink()  # a fresh clone has none: the resumed job must take the portable copy's
    if fresh_clone:  # what a fresh clone of a commit with the portable copy has
        shutil.rmtree(checkpoints)
    # A dry run says where the job stands and what resuming there keeps.
    assert grasping.main([*arguments, "--dry-run"]) == []
    (line,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"  {method}__")]
    buffer = "without its buffer (portable copy)" if fresh_clone else "with its buffer"
    assert (f"resumes at {saved['env_steps']:,} of {budget:,} env steps, {saved['cpu_s']:,.0f} CPU-s spent, "
            f"last check {saved['curve'][-1][1]:.2f}, {buffer}") in line, line

    # The rerun as the same command, in this process (its job still runs in a spawned worker, as any job does).
    grasping.main(arguments)
    assert "1 jobs: 0 finished (skipped), 1 to run" in capsys.readouterr().out
    result = json.loads((tmp_path / "jobs" / f"{method}__demos100__seed0.json").read_text())
    clone = {"clone": "from the checkpoint"} if method == "guide" else {}
    assert result["resumes"] == [{**{key: saved[key] for key in ("policy_steps", "env_steps", "cpu_s")},
                                  "buffer": not fresh_clone, **clone}]  # fmt: skip
    assert result["curve"][: len(saved["curve"])] == saved["curve"]  # the checks before the cut are kept
    assert len(result["curve"]) > len(saved["curve"])  # and the resumed job checks again
    assert [steps for steps, _success in result["curve"]] == sorted({s for s, _ in result["curve"]})
    assert result["env_steps"] == result["policy_steps"] + result["replay_steps"] + result["eval_steps"] >= budget
    assert result["policy_steps"] > saved["policy_steps"] and result["cpu_s"] >= saved["cpu_s"]
    assert result["replay_steps"] >= saved["replay_steps"] and result["eval_steps"] >= saved["eval_steps"]
    if method in ("dgql", "guide"):  # the guide's steps are counted as replayed steps
        assert saved["replay_steps"] > 0 and saved["history"]
        history_steps = [point[0] for point in result["stage_curve"]]
        assert history_steps == sorted(history_steps) and len(result["stage_curve"]) > len(saved["history"])
        stages = [stage for _steps, stage, _success in result["stage_curve"]]  # resumed at its stage, not the top
        assert stages == sorted(stages, reverse=True)
    else:
        assert result["offline_gradient_steps"] == QUICK.offline_steps and result["replay_steps"] == 0
    assert not checkpoints.exists() and not portable.exists()  # removed once the job file is written


def test_a_model_resumed_without_its_buffer_refills_it_with_its_own_policy_before_training(tmp_path: Path) -> None:
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.env_util import make_vec_env

    from dgql_sb3 import QTOpt
    from dgql_sb3.experiments.grasping.checkpoint import REFILL_LEARNING_STARTS, JobCheckpoint, RefillBuffer
    from tests.point_reach import ENV_ID

    model = QTOpt("MlpPolicy", make_vec_env(ENV_ID, n_envs=1, seed=0), learning_starts=20, gradient_steps=2,
                  batch_size=8, policy_kwargs=dict(net_arch=[8]), seed=0)  # fmt: skip
    model.learn(100)
    trained = model._n_updates
    assert trained > 0
    model.gradient_steps = 0  # as a checkpoint written while refilling holds it
    (tmp_path / "copy").mkdir()
    model.save(tmp_path / "copy" / "model.zip")  # a portable copy: no buffer.pkl
    resumed, _ = JobCheckpoint.restore(tmp_path / "copy", {"policy_steps": 100}, QTOpt,
                                       make_vec_env(ENV_ID, n_envs=1, seed=1), "cpu", seed=1,
                                       learning_starts=20, gradient_steps=2)  # fmt: skip
    until = 100 + REFILL_LEARNING_STARTS * 20
    assert resumed.replay_buffer.size() == 0 and resumed.refill_until == until and resumed.gradient_steps == 2
    # learning_starts stays behind the step count, so the loaded policy acts (SB3 acts at random before it)
    assert resumed.learning_starts == 20 < resumed.num_timesteps

    class Trace(BaseCallback):
        rows: list[tuple[int, int, int, int]] = []

        def _on_step(self) -> bool:
            self.rows.append((self.num_timesteps, self.model._n_updates, self.model.replay_buffer.size(),
                              self.model.gradient_steps))  # fmt: skip
            return True

    resumed.learn(until + 50 - 100, callback=CallbackList([RefillBuffer(2), Trace()]), reset_num_timesteps=False)
    refilling = [row for row in Trace.rows if row[0] < until]
    assert len(refilling) == until - 101 and all(row[1] == trained and row[3] == 0 for row in refilling)
    # the refill's transitions, no gradient step on them (a step's callback runs before it is stored)
    assert refilling[-1][2] == len(refilling) - 1
    after = [row for row in Trace.rows if row[0] > until]
    assert after and all(row[3] == 2 for row in after) and after[-1][1] >= trained + 2 * 49
    # a checkpoint written now resumes with its refill done
    resumed.save(tmp_path / "later.zip")
    assert QTOpt.load(tmp_path / "later.zip").refill_until == until


def test_a_job_of_a_preset_that_has_gained_conditions_still_belongs_to_it(tmp_path: Path) -> None:
    from dgql_sb3.experiments.grasping.checkpoint import JobCheckpoint
    from dgql_sb3.experiments.grasping.presets import job_identity, preset_matches

    cpu = grasping.PRESETS["cpu"]
    before = grasping.preset_record(cpu)  # as a job file from before the nearest* conditions holds it
    before["conditions"] = [c for c in before["conditions"] if c in grasping.presets.CLEARANCE_CONDITIONS]
    before["suite"] = [block for block in before["suite"] if block[0] in before["conditions"]]
    assert preset_matches(before, cpu)
    assert not preset_matches({**before, "conditions": [*before["conditions"], "demos20000"]}, cpu)  # not cpu's
    assert not preset_matches({**before, "budget": 100_000}, cpu)  # how the job ran: still strict
    # A checkpoint written with the older preset resumes; one of another budget is refused.
    identity = {"job": "bc__demos100__seed0", "preset": grasping.preset_record(cpu)}
    older = {**identity, "preset": before}
    assert job_identity(older) == job_identity(identity)
    folder = tmp_path / "checkpoints" / "1000"
    folder.mkdir(parents=True)
    (folder / "state.json").write_text(json.dumps({"identity": older, "policy_steps": 1000}))
    assert JobCheckpoint(tmp_path / "checkpoints", identity).latest() is not None
    (folder / "state.json").write_text(json.dumps({"identity": {**older, "preset": {**before, "budget": 1}}}))
    with pytest.raises(ValueError, match="another preset or other YAML entries"):
        JobCheckpoint(tmp_path / "checkpoints", identity).latest()
