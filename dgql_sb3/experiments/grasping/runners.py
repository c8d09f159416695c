"""Where the jobs run: a local pool of spawned processes, or Ray tasks on a cluster.

A local worker ends itself when the suite that started it is gone (:func:`exit_when_orphaned`).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch as th

from dgql_sb3.experiments.bingrasp_run import write_json_atomically
from dgql_sb3.experiments.grasping.checkpoint import CHECKPOINT_EVERY
from dgql_sb3.experiments.grasping.jobs import run_job
from dgql_sb3.experiments.grasping.presets import Job, Preset


def exit_when_orphaned(parent: int, poll_s: float = 2.0) -> None:
    """End this process once ``parent`` (the suite that started it) is gone.

    A worker of a killed suite would otherwise finish its job and write its file, beside the rerun
    of the same job. A worker whose suite died before it started (its parent is already another
    process) ends at once.
    """
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-when-orphaned", daemon=True).start()


def _worker_init(parent: int) -> None:
    th.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    exit_when_orphaned(parent)


def run_local(jobs: list[Job], preset: Preset, out: Path, workers: int, progress: bool,
              on_done: Callable[[Job, BaseException | None], None], save_models: bool = False,
              **job_kwargs: Any) -> None:  # fmt: skip
    """The jobs in ``workers`` spawned processes; a job that raises is reported and the rest go on.

    ``job_kwargs`` go to every :func:`run_job` (``folder``, ``scene_seeds``).
    """
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(),))  # fmt: skip
    with pool:
        futures = {pool.submit(run_job, job, preset, out, (i % workers) + 1 if progress else None, save_models,
                               **job_kwargs): job for i, job in enumerate(jobs)}  # fmt: skip
        for future in as_completed(futures):
            on_done(futures[future], future.exception())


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
