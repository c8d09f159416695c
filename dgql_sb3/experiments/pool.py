"""Local workers that survive each other: spawned processes that run job after job, a dead one replaced.

:func:`run_in_processes` runs at most ``workers`` jobs at a time in spawned worker processes; a
worker runs one job after another, so the seconds of imports (torch, SB3, robosuite) are paid once
per worker, not once per job. A job that raises is reported with its traceback and not retried (it
would raise again); its worker goes on with the next job. A worker that dies without a result
(killed by a signal: the OOM killer, a segfault in the simulator, a ``kill -9``) is replaced by a
fresh process, which starts its job once more; a grasping job then resumes from its newest
checkpoint, so only what it did since that checkpoint is lost, and the other jobs never notice. (A
``multiprocessing`` pool would be broken by one dead worker, and every job running in it cut off.)

Stopping the driver stops its workers: on ``SIGTERM``, ``SIGINT`` or any error the driver
terminates every running job before it exits, and a worker whose driver was killed outright
(``SIGKILL``) ends itself (:func:`exit_when_orphaned`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from typing import Any, Generic, TypeVar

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


def _worker(target: Callable[..., Any], slot: int, parent: int, conn: Connection) -> None:
    """A worker's body: one torch thread, end with the driver; run the jobs it is sent, one at a time.

    It answers each job with ``("ok", result)`` or ``("error", text)`` and ends when it is sent ``None``
    (or its driver's end of the pipe closes). A worker serves many jobs, so the imports (torch, SB3,
    robosuite: seconds per process) are paid once per worker, not once per job.
    """
    os.environ["OMP_NUM_THREADS"] = "1"  # read by torch when it is first imported (by a job, here)
    if "torch" in sys.modules:  # already imported with the target's module
        sys.modules["torch"].set_num_threads(1)
    exit_when_orphaned(parent)
    while True:
        try:
            job = conn.recv()
        except EOFError:
            break
        if job is None:
            break
        try:
            message: tuple[str, Any] = ("ok", target(job, slot))
        except BaseException:  # noqa: BLE001  (reported to the driver, whatever it was)
            message = ("error", traceback.format_exc())
        conn.send(message)
    conn.close()


@dataclass
class _Worker(Generic[JobT]):
    process: Any
    conn: Connection
    slot: int
    job: JobT | None = None
    attempt: int = 0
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
    """Run ``target(job, slot)`` for every job in spawned worker processes, ``workers`` at a time.

    A worker runs one job after another (its imports are paid once); a worker that dies is replaced
    by a fresh process, and the job it was running is started again there (``retries`` times).

    Args:
        jobs: the jobs, started in this order.
        target: a picklable (module-level) function; ``slot`` is 1..workers, the worker's number
            (a progress bar's position), held by one job at a time.
        workers: processes at a time (>= 1).
        on_done: called in the driver once per job with ``(job, result, None)``, or
            ``(job, None, error)`` where ``error`` is :class:`JobFailed` (the job raised) or
            :class:`WorkerDied` (its process died ``retries + 1`` times).
        retries: how often a job whose process died is started again.
        on_retry: called with ``(job, why)`` before a dead job is started again.

    Raises:
        ValueError: ``workers`` < 1 or ``retries`` < 0.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    context = get_context("spawn")
    queue: deque[tuple[JobT, int]] = deque((job, 0) for job in jobs)
    pool: list[_Worker[JobT]] = []
    free_slots = list(range(workers, 0, -1))

    def spawn() -> _Worker[JobT]:
        mine, theirs = context.Pipe(duplex=True)
        slot = free_slots.pop()
        process = context.Process(target=_worker, args=(target, slot, os.getpid(), theirs), daemon=False)
        process.start()
        theirs.close()  # the driver keeps only its end: EOF once the worker is gone
        worker: _Worker[JobT] = _Worker(process, mine, slot)
        pool.append(worker)
        return worker

    def assign() -> None:
        """Queued jobs to idle workers, spawning workers while there are fewer than ``workers``."""
        idle = [w for w in pool if w.job is None]
        while queue and (idle or len(pool) < workers):
            worker = idle.pop(0) if idle else spawn()
            worker.job, worker.attempt = queue.popleft()
            worker.message = None
            try:
                worker.conn.send(worker.job)
            except (BrokenPipeError, ConnectionResetError, EOFError):
                pass  # it died while idle: its sentinel tells, and the job is started again

    def retire(worker: _Worker[JobT]) -> None:
        worker.process.join()
        worker.conn.close()
        pool.remove(worker)
        free_slots.append(worker.slot)

    def finish(worker: _Worker[JobT]) -> None:
        job, message = worker.job, worker.message
        worker.job, worker.message = None, None
        assert job is not None and message is not None
        if message[0] == "ok":
            on_done(job, message[1], None)
        else:
            on_done(job, None, JobFailed(message[1]))

    def died(job: JobT, attempt: int, exitcode: int | None) -> None:
        """A job whose worker died without a result: queued again (first), or reported."""
        if attempt < retries:
            if on_retry is not None:
                on_retry(job, f"its worker died ({_describe(exitcode)})")
            queue.appendleft((job, attempt + 1))
        else:
            on_done(job, None, WorkerDied(f"its worker died {attempt + 1} times (last: {_describe(exitcode)})"))

    def stop(_signum: int, _frame: Any) -> None:
        raise SystemExit(128 + _signum)

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM,)} if in_main_thread else {}
    try:
        while queue or any(w.job is not None for w in pool):
            assign()
            ready = set(wait([w.conn for w in pool if w.job is not None] + [w.process.sentinel for w in pool]))
            for worker in list(pool):
                dead = worker.process.sentinel in ready
                if worker.job is not None and worker.message is None and (worker.conn in ready or dead):
                    try:
                        if not dead or worker.conn.poll():
                            worker.message = worker.conn.recv()
                    except EOFError:
                        pass  # the worker died before it could answer
                job, attempt = worker.job, worker.attempt
                if worker.message is not None:
                    finish(worker)
                    job = None
                if dead:
                    retire(worker)
                    if job is not None:
                        died(job, attempt, worker.process.exitcode)
        for worker in pool:  # every job is done: the idle workers end
            try:
                worker.conn.send(None)
            except (BrokenPipeError, ConnectionResetError):
                pass
        for worker in list(pool):
            worker.process.join(timeout=30)
            if worker.process.is_alive():
                worker.process.terminate()
            retire(worker)
    finally:
        for worker in pool:  # the driver is stopping (a signal, Ctrl-C, an error): its jobs stop too
            worker.process.terminate()
        for worker in pool:
            worker.process.join(timeout=10)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.conn.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
