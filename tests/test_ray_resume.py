"""On Ray, a job's checkpoints and model reach the driver's out, so a job cut off on one node resumes on another."""

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.robot


def _kill_task_once_a_checkpoint_reached_the_driver(checkpoints: Path, killed: list[int]) -> None:
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if checkpoints.is_dir() and any((p / "state.json").is_file() for p in checkpoints.iterdir()):
            pids = subprocess.run(["pgrep", "-f", "ray::_ray_job"], capture_output=True, text=True).stdout.split()
            for pid in pids:
                os.kill(int(pid), signal.SIGKILL)
                killed.append(int(pid))
            if pids:
                return
        time.sleep(0.05)


def test_a_job_killed_on_one_node_resumes_on_another_from_the_drivers_checkpoint(tmp_path, one_ray_at_a_time):
    ray = pytest.importorskip("ray")
    from dgql_sb3.experiments.grasping import PRESETS, Job
    from dgql_sb3.experiments.grasping.runners import run_ray

    preset, job = PRESETS["quick"], Job("dgql", "demos100", 0)
    out, node1, node2 = tmp_path / "driver", tmp_path / "node1", tmp_path / "node2"
    checkpoints = out / "jobs" / ".checkpoints" / job.name
    ray.init(num_cpus=1, include_dashboard=False)
    try:
        # Node 1: the task's worker is killed once its first checkpoint has reached the driver.
        killed: list[int] = []
        watcher = threading.Thread(target=_kill_task_once_a_checkpoint_reached_the_driver,
                                   args=(checkpoints, killed), daemon=True)  # fmt: skip
        watcher.start()
        done: list[tuple[Job, BaseException | None]] = []
        run_ray([job], preset, out, "local", 1, lambda j, e: done.append((j, e)), save_models=True,
                checkpoint_every=100, retries=0, node_out=node1)  # fmt: skip
        watcher.join(timeout=10)
        assert killed, "the task finished before a checkpoint reached the driver"
        assert len(done) == 1 and isinstance(done[0][1], ray.exceptions.RayError)
        assert not (out / "jobs" / f"{job.name}.json").exists()
        steps = [int(p.name) for p in checkpoints.iterdir() if (p / "state.json").is_file()]
        assert len(steps) == 1 and steps[0] >= 1  # the driver keeps the newest complete checkpoint
        assert {p.name for p in (checkpoints / str(steps[0])).iterdir()} >= {"model.zip", "buffer.pkl", "state.json"}
        # and its portable copy (no buffer), for a fresh clone of the driver's out
        portable = out / "jobs" / "portable" / job.name / str(steps[0])
        assert {p.name for p in portable.iterdir()} == {"model.zip", "vecnormalize.pkl", "state.json"}

        # Node 2 has nothing of the job: it resumes from the checkpoint the driver sends it.
        done.clear()
        run_ray([job], preset, out, "local", 1, lambda j, e: done.append((j, e)), save_models=True,
                checkpoint_every=100, node_out=node2)  # fmt: skip
        assert done == [(job, None)]
        result = json.loads((out / "jobs" / f"{job.name}.json").read_text())
        assert len(result["resumes"]) == 1 and result["resumes"][0]["policy_steps"] == steps[0]
        assert result["env_steps"] >= preset.budget and result["final_eval"]["scenes"] == preset.final_eval_scenes
        assert (out / "models" / f"{job.name}.zip").is_file()  # the model reached the driver
        assert not checkpoints.exists()  # the finished job's checkpoints are gone from the driver
        assert not (out / "jobs" / "portable" / job.name).exists()
    finally:
        ray.shutdown()
