"""Where the jobs run: local spawned processes (one per job, :mod:`dgql_sb3.experiments.pool`), or Ray tasks.

A local worker ends itself when the suite that started it is gone (:func:`exit_when_orphaned`); a
killed worker ends only its job, which is retried once from its checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from dgql_sb3.experiments.bingrasp_run import write_json_atomically
from dgql_sb3.experiments.grasping.checkpoint import CHECKPOINT_EVERY
from dgql_sb3.experiments.grasping.jobs import run_job
from dgql_sb3.experiments.grasping.presets import Job, Preset
from dgql_sb3.experiments.pool import exit_when_orphaned, run_in_processes

__all__ = ["exit_when_orphaned", "run_local", "run_ray"]


def _run_job_in_worker(job_and_kwargs: tuple[Job, dict[str, Any]], slot: int) -> dict[str, Any]:
    job, kwargs = job_and_kwargs
    position = slot if kwargs.pop("progress") else None
    return run_job(job, bar_position=position, **kwargs)


def run_local(jobs: list[Job], preset: Preset, out: Path, workers: int, progress: bool,
              on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
              **job_kwargs: Any) -> None:  # fmt: skip
    """The jobs in spawned processes, ``workers`` at a time (:func:`dgql_sb3.experiments.pool.run_in_processes`).

    A job that raises is reported and the rest go on; a job whose worker is killed (a signal: OOM,
    segfault) is started once more and resumes from its newest checkpoint, the other jobs untouched;
    stopping the suite stops its workers. ``job_kwargs`` go to every :func:`run_job` (``folder``,
    ``scene_seeds``, ``checkpoint_every``).
    """
    tasks = [(job, {"preset": preset, "out": out, "save_models": save_models, "progress": progress, **job_kwargs})
             for job in jobs]  # fmt: skip

    def retry(task: tuple[Job, dict[str, Any]], why: str) -> None:
        print(f"{task[0].name}: {why}; starting it again (it resumes from its newest checkpoint)", flush=True)

    run_in_processes(tasks, _run_job_in_worker, workers, lambda task, _result, error: on_done(task[0], error),
                     retries=1, on_retry=retry)  # fmt: skip


def run_ray(jobs: list[Job], preset: Preset, out: Path, address: str, workers: int,
            on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
            checkpoint_every: int = CHECKPOINT_EVERY) -> None:  # fmt: skip
    """The jobs as Ray tasks, their files written here.

    One CPU per job, and one GPU too where the preset's device is not ``"cpu"`` and the cluster has GPUs.
    Saved models (``save_models``) and checkpoints stay on the node that ran the job (under the same
    ``out`` path): a job resumes from its checkpoint where it runs on that node again (or a shared disk).
    """
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray-address needs Ray: pip install 'dgql[ray]' (or scripts/setup.sh)") from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(num_cpus=workers) if address == "local" else ray.init(address=address)
    gpus = 1 if preset.device != "cpu" and ray.cluster_resources().get("GPU", 0) > 0 else 0
    task = ray.remote(num_cpus=1, num_gpus=gpus)(run_job)
    pending = {task.remote(job, preset, out.resolve(), None, save_models, checkpoint_every=checkpoint_every): job
               for job in jobs}  # fmt: skip
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ref)
            try:
                # Written again here: on a cluster the task's own file lies on the node that ran it.
                write_json_atomically(out / "jobs" / f"{job.name}.json", ray.get(ref))
                on_done(job, None)
            except ray.exceptions.RayError as error:
                on_done(job, error)
    finally:
        if started_here:
            ray.shutdown()
