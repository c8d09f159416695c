"""Where the jobs run: local spawned workers (job after job, :mod:`dgql_sb3.experiments.pool`), or Ray tasks.

A local worker ends itself when the suite that started it is gone (:func:`exit_when_orphaned`); a
killed worker ends only its job, which is retried once from its checkpoint.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from dgql_sb3.experiments.bingrasp_run import write_json_atomically
from dgql_sb3.experiments.grasping.checkpoint import (
    CHECKPOINT_EVERY,
    complete_checkpoints,
    write_portable_copy,
    write_step_folder,
)
from dgql_sb3.experiments.grasping.jobs import checkpoint_folder, portable_folder, run_job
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


def _read_folder(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _write_checkpoint(checkpoints: Path, step: str, files: dict[str, bytes]) -> None:
    """A shipped checkpoint's files (name -> bytes) into ``checkpoints/<step>/`` (:func:`write_step_folder`)."""
    write_step_folder(checkpoints, step, {name: partial(Path.write_bytes, data=data) for name, data in files.items()})


def _latest_checkpoint(checkpoints: Path) -> tuple[str, dict[str, bytes]] | None:
    complete = complete_checkpoints(checkpoints)
    return None if not complete else (complete[-1].name, _read_folder(complete[-1]))


class _CheckpointStore:
    """A Ray actor on the driver's node: it writes the checkpoints that tasks send into the driver's ``out``."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)

    def put(self, job_name: str, step: str, files: dict[str, bytes]) -> None:
        checkpoints = self.out / "jobs" / ".checkpoints" / job_name
        _write_checkpoint(checkpoints, step, files)
        write_portable_copy(checkpoints / step, self.out / "jobs" / "portable" / job_name)


def _ray_job(job: Job, preset: Preset, node_out: Path, save_models: bool, checkpoint_every: int,
             store: Any, shipped: tuple[str, dict[str, bytes]] | None, driver: tuple[str, Path],
             ) -> tuple[dict[str, Any], dict[str, bytes]]:  # fmt: skip
    """A job in a Ray task: start from the driver's checkpoint where this node has none as new, send each
    checkpoint to the driver, and return the result with the saved model's files."""
    import ray

    on_driver_node = (ray.get_runtime_context().get_node_id(), node_out) == driver  # the driver's own disk
    checkpoints = checkpoint_folder(node_out, job)
    here = None if on_driver_node else _latest_checkpoint(checkpoints)
    if shipped is not None and not on_driver_node and (here is None or int(here[0]) < int(shipped[0])):
        _write_checkpoint(checkpoints, *shipped)

    def ship(path: Path) -> None:
        if not on_driver_node:  # the same disk as the driver's: nothing to send
            ray.get(store.put.remote(job.name, path.name, _read_folder(path)))

    result = run_job(job, preset, node_out, None, save_models, checkpoint_every=checkpoint_every,
                     on_checkpoint=ship)  # fmt: skip
    models = {}
    if save_models:
        models = {p.name: p.read_bytes() for p in sorted((node_out / "models").glob(f"{job.name}.*"))}
    return result, models


def run_ray(jobs: list[Job], preset: Preset, out: Path, address: str, workers: int,
            on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
            checkpoint_every: int = CHECKPOINT_EVERY, retries: int = 1,
            node_out: Path | None = None) -> None:  # fmt: skip
    """The jobs as Ray tasks; their files, checkpoints and models reach the driver's ``out``.

    One CPU per job, and one GPU too where the preset's device is not ``"cpu"`` and the cluster has GPUs.
    A task on another node writes under the same ``out`` path there (``node_out``: another folder, for
    tests) and sends every checkpoint to an actor on the driver's node, which keeps the newest in the
    driver's ``out/jobs/.checkpoints/``. A task whose worker or node dies (not one that raises) is
    started again ``retries`` times with the driver's newest checkpoint, so it resumes on whichever
    node runs it; so does a job cut off with the driver, when the suite is run again. The driver
    writes each job's result file and its saved model (``save_models``).
    """
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray-address needs Ray: pip install 'dgql[ray]' (or scripts/setup.sh)") from None
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(num_cpus=workers) if address == "local" else ray.init(address=address)
    out = out.resolve()
    node_out = out if node_out is None else node_out.resolve()
    gpus = 1 if preset.device != "cpu" and ray.cluster_resources().get("GPU", 0) > 0 else 0
    driver_node = ray.get_runtime_context().get_node_id()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    store = ray.remote(num_cpus=0)(_CheckpointStore).options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(driver_node, soft=False)).remote(str(out))  # fmt: skip
    # Ray's own retries would rerun a task with the arguments it first had; the driver's are newer.
    task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(_ray_job)

    def submit(job: Job) -> Any:
        shipped = _latest_checkpoint(checkpoint_folder(out, job))
        return task.remote(job, preset, node_out, save_models, checkpoint_every, store, shipped, (driver_node, out))

    pending = {submit(job): (job, 0) for job in jobs}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job, attempt = pending.pop(ref)
            try:
                result, models = ray.get(ref)
            except ray.exceptions.RayTaskError as error:  # the job raised: it would raise again
                on_done(job, error)
                continue
            except ray.exceptions.RayError as error:  # its worker or node died
                if attempt < retries:
                    print(f"{job.name}: its Ray task died ({type(error).__name__}); starting it again from the "
                          "driver's newest checkpoint", flush=True)  # fmt: skip
                    pending[submit(job)] = (job, attempt + 1)
                else:
                    on_done(job, error)
                continue
            # Written again here: on a cluster the task's own files lie on the node that ran it.
            for name, data in models.items():
                (out / "models").mkdir(parents=True, exist_ok=True)
                tmp = out / "models" / f".{name}.tmp"
                tmp.write_bytes(data)
                tmp.replace(out / "models" / name)
            write_json_atomically(out / "jobs" / f"{job.name}.json", result)
            shutil.rmtree(checkpoint_folder(out, job), ignore_errors=True)
            shutil.rmtree(portable_folder(out, job), ignore_errors=True)
            on_done(job, None)
    finally:
        if started_here:
            ray.shutdown()
