"""Local workers that survive each other: one spawned process per job, a dead one retried from its checkpoint.

:func:`run_in_processes` runs at most ``workers`` jobs at a time, each in a process of its own. A job
that raises is reported with its traceback and not retried (it would raise again). A job whose
process dies without a result (killed by a signal: the OOM killer, a segfault in the simulator, a
``kill -9``) is started once more; a grasping job then resumes from its newest checkpoint, so only
what it did since that checkpoint is lost, and the other jobs never notice. (A process pool would
be broken by one dead worker, and every job running in it cut off.)

Stopping the driver stops its workers: on ``SIGTERM``, ``SIGINT`` or any error the driver
terminates every running job before it exits, and a worker whose driver was killed outright
(``SIGKILL``) ends itself (:func:`exit_when_orphaned`).
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from typing import Any, Generic, TypeVar

import torch as th

JobT = TypeVar("JobT")


class JobFailed(RuntimeError):
    """A job raised in its worker; the message carries the worker's traceback."""


class WorkerDied(RuntimeError):
    """A job's worker process ended without a result, as often as it was allowed to."""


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


def _worker(target: Callable[..., Any], job: Any, slot: int, parent: int, conn: Connection) -> None:
    """A worker's body: one torch thread, end with the driver, send ``("ok", result)`` or ``("error", text)``."""
    th.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    exit_when_orphaned(parent)
    try:
        message: tuple[str, Any] = ("ok", target(job, slot))
    except BaseException:  # noqa: BLE001  (reported to the driver, whatever it was)
        message = ("error", traceback.format_exc())
    conn.send(message)
    conn.close()


@dataclass
class _Running(Generic[JobT]):
    job: JobT
    process: Any
    conn: Connection
    slot: int
    attempt: int
    message: tuple[str, Any] | None = None


def _describe(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        return f"killed by signal {signal.Signals(-exitcode).name}"
    return f"exit code {exitcode}"


def run_in_processes(
    jobs: Sequence[JobT], target: Callable[[JobT, int], Any], workers: int,
    on_done: Callable[[JobT, Any, BaseException | None], None], retries: int = 1,
    on_retry: Callable[[JobT, str], None] | None = None,
) -> None:  # fmt: skip
    """Run ``target(job, slot)`` for every job in spawned processes, ``workers`` at a time.

    Args:
        jobs: the jobs, started in this order.
        target: a picklable (module-level) function; ``slot`` is 1..workers, free while the job runs
            (a progress bar's position).
        workers: processes at a time (>= 1).
        on_done: called in the driver once per job with ``(job, result, None)``, or
            ``(job, None, error)`` where ``error`` is :class:`JobFailed` (the job raised) or
            :class:`WorkerDied` (its process died ``retries + 1`` times).
        retries: how often a job whose process died is started again.
        on_retry: called with ``(job, why)`` before a dead job's process is started again.

    Raises:
        ValueError: ``workers`` < 1 or ``retries`` < 0.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    context = get_context("spawn")
    queue: deque[tuple[JobT, int]] = deque((job, 0) for job in jobs)
    running: list[_Running[JobT]] = []
    free_slots = list(range(workers, 0, -1))

    def start(job: JobT, attempt: int) -> None:
        receive, send = context.Pipe(duplex=False)
        slot = free_slots.pop()
        process = context.Process(target=_worker, args=(target, job, slot, os.getpid(), send), daemon=False)
        process.start()
        send.close()  # the driver keeps only its end: EOF once the worker is gone
        running.append(_Running(job, process, receive, slot, attempt))

    def stop(_signum: int, _frame: Any) -> None:
        raise SystemExit(128 + _signum)

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM,)} if in_main_thread else {}
    try:
        while queue or running:
            while queue and len(running) < workers:
                start(*queue.popleft())
            ready = set(wait([r.conn for r in running] + [r.process.sentinel for r in running]))
            for item in list(running):
                if item.conn in ready and item.message is None:
                    try:
                        item.message = item.conn.recv()
                    except EOFError:
                        pass  # the worker died before it could answer
                if item.process.sentinel not in ready:
                    continue
                item.process.join()
                if item.message is None and item.conn.poll():
                    try:
                        item.message = item.conn.recv()
                    except EOFError:
                        pass
                item.conn.close()
                running.remove(item)
                free_slots.append(item.slot)
                if item.message is not None and item.message[0] == "ok":
                    on_done(item.job, item.message[1], None)
                elif item.message is not None:
                    on_done(item.job, None, JobFailed(item.message[1]))
                elif item.attempt < retries:
                    why = f"its worker died ({_describe(item.process.exitcode)})"
                    if on_retry is not None:
                        on_retry(item.job, why)
                    queue.appendleft((item.job, item.attempt + 1))
                else:
                    on_done(item.job, None, WorkerDied(
                        f"its worker died {item.attempt + 1} times (last: {_describe(item.process.exitcode)})"
                    ))  # fmt: skip
    finally:
        for item in running:  # the driver is stopping (a signal, Ctrl-C, an error): its jobs stop too
            item.process.terminate()
        for item in running:
            item.process.join(timeout=10)
            if item.process.is_alive():
                item.process.kill()
                item.process.join()
            item.conn.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
