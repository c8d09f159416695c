"""Local job workers (dgql_sb3.experiments.pool) under real signals."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dgql_sb3.experiments.pool import JobFailed, WorkerDied, run_in_processes

REPO = Path(__file__).resolve().parent.parent


def _attempt(folder: Path, name: str) -> int:
    """Count this attempt of job ``name`` in ``folder`` (one file per attempt); the attempt's number."""
    attempt = len(list(folder.glob(f"{name}.*")))
    (folder / f"{name}.{attempt}").write_text(str(os.getpid()))
    return attempt


def target(job: tuple[str, str, str], slot: int) -> dict:
    """A job that behaves as its name says: ok, raise, die-once (SIGKILL on its first attempt), die-always."""
    folder, name, behaviour = Path(job[0]), job[1], job[2]
    attempt = _attempt(folder, name)
    if behaviour == "slow-ok":
        time.sleep(3)
    if behaviour == "raise":
        raise ValueError(f"{name} cannot run")
    if behaviour == "die-always" or (behaviour == "die-once" and attempt == 0):
        os.kill(os.getpid(), signal.SIGKILL)
    return {"name": name, "attempt": attempt, "slot": slot, "pid": os.getpid()}


def _run(tmp_path, behaviours, workers=2, retries=1):
    jobs = [(str(tmp_path), f"job{i}", b) for i, b in enumerate(behaviours)]
    done, retried = {}, []
    run_in_processes(jobs, target, workers, lambda job, result, error: done.__setitem__(job[1], (result, error)),
                     retries=retries, on_retry=lambda job, why: retried.append((job[1], why)))  # fmt: skip
    return done, retried


def test_a_killed_worker_ends_only_its_job_and_is_retried_once(tmp_path):
    done, retried = _run(tmp_path, ["slow-ok", "die-once", "ok", "die-always", "raise"])
    assert set(done) == {"job0", "job1", "job2", "job3", "job4"}
    # The job running beside the killed ones went on in the same process, once.
    assert done["job0"][1] is None and done["job0"][0]["attempt"] == 0
    assert len(list(tmp_path.glob("job0.*"))) == 1
    assert done["job1"][1] is None and done["job1"][0]["attempt"] == 1  # the retry succeeded
    assert done["job2"][1] is None
    result, error = done["job3"]
    assert result is None and isinstance(error, WorkerDied) and "SIGKILL" in str(error) and "2 times" in str(error)
    assert [name for name, _ in retried] == ["job1", "job3"]
    assert all("killed by signal SIGKILL" in why for _, why in retried)
    assert {done[n][0]["slot"] for n in ("job0", "job1", "job2")} <= {1, 2}
    # A job that raises is reported with its traceback and not retried (it would raise again).
    result, error = done["job4"]
    assert result is None and isinstance(error, JobFailed) and "ValueError: job4 cannot run" in str(error)
    assert len(list(tmp_path.glob("job4.*"))) == 1


def test_without_retries_a_dead_job_fails_at_once(tmp_path):
    done, retried = _run(tmp_path, ["die-once"], workers=1, retries=0)
    assert isinstance(done["job0"][1], WorkerDied) and retried == []


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="workers must be >= 1"):
        run_in_processes([], target, 0, lambda *_: None)
    with pytest.raises(ValueError, match="retries must be >= 0"):
        run_in_processes([], target, 1, lambda *_: None, retries=-1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split()[2] == "Z")


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGKILL])
def test_stopping_the_driver_stops_its_workers(tmp_path, stop):
    """SIGTERM: the driver terminates its workers before it exits; SIGKILL: the orphans end themselves."""
    driver = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from tests.test_worker_pool import sleeper
        from dgql_sb3.experiments.pool import run_in_processes
        run_in_processes([({str(tmp_path)!r}, "a"), ({str(tmp_path)!r}, "b")], sleeper, 2, lambda *_: None)
    """)
    process = subprocess.Popen([sys.executable, "-c", driver], cwd=REPO)
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    pids = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert len(pids) == 2 and all(_alive(pid) for pid in pids)
    process.send_signal(stop)
    process.wait(timeout=30)
    deadline = time.monotonic() + 20
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in pids), "a worker outlived its driver"
    assert not list(tmp_path.glob("*.done")), "a worker finished its job after its driver stopped"


def sleeper(job: tuple[str, str], slot: int) -> None:
    folder = Path(job[0])
    (folder / f"{job[1]}.pid").write_text(str(os.getpid()))
    time.sleep(120)
    (folder / f"{job[1]}.done").write_text("")


@pytest.mark.robot
def test_a_suite_job_whose_worker_is_killed_resumes_from_its_checkpoint(tmp_path):
    """The real suite: SIGKILL the worker of a running job; the driver starts it again, and it resumes."""
    out = tmp_path / "suite"
    command = [sys.executable, "-m", "dgql_sb3.experiments.grasping", "--quick", "--out", str(out), "--methods",
               "dgql", "--conditions", "demos100", "--seed-list", "0", "--workers", "1", "--checkpoint-every", "100",
               "--no-progress"]  # fmt: skip
    driver = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env={**os.environ, "MUJOCO_GL": "egl"})  # fmt: skip
    checkpoints = out / "jobs" / ".checkpoints" / "dgql__demos100__seed0"
    from dgql_sb3.experiments.grasping.checkpoint import complete_checkpoints

    deadline = time.monotonic() + 300
    # a complete checkpoint (its state.json written last): a folder alone may be one being written
    while not complete_checkpoints(checkpoints) and time.monotonic() < deadline:
        assert driver.poll() is None, driver.stdout.read() if driver.stdout else ""
        time.sleep(0.1)
    children = subprocess.run(["pgrep", "-P", str(driver.pid)], capture_output=True, text=True).stdout.split()
    workers = [int(pid) for pid in children if "resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_text()]
    assert len(workers) == 1, children
    os.kill(workers[0], signal.SIGKILL)
    output, _ = driver.communicate(timeout=600)
    assert driver.returncode == 0, output
    assert "killed by signal SIGKILL" in output and "starting it again" in output
    import json

    result = json.loads((out / "jobs" / "dgql__demos100__seed0.json").read_text())
    assert len(result["resumes"]) == 1 and result["resumes"][0]["env_steps"] >= 100
    assert result["env_steps"] >= 400 and result["final_eval"]["scenes"] == 2  # the quick preset: 400 steps, 2 scenes
    assert not checkpoints.exists()  # a finished job leaves no checkpoint
