"""Per-view work through an executor: local worker processes by default, a `dask.distributed` cluster when a
scheduler address is given (DESIGN.md: never a hand-made cluster).

`run_tasks(function, tasks)` yields (index, result) as tasks finish. `function` must be a module-level function and
each task picklable. On a dask cluster the workers read the capture files by path, so they must see the same data
root (a shared filesystem) as the client.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from rig.errors import ConfigError

T = TypeVar("T")


def default_workers() -> int:
    """One worker per core the process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _single_threaded() -> None:
    """Worker initialiser: one OpenCV and BLAS thread per worker process (the processes are the parallelism)."""
    import cv2

    _quiet_on_interrupt()
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)


def _quiet_on_interrupt() -> None:
    """In a local worker: Ctrl-C (SIGINT, sent to the whole process group) is the parent's to handle, so the worker
    ignores it (no KeyboardInterrupt stack dump from every worker); SIGTERM, which the parent sends when it stops
    the pool, ends the worker at once (the default action: no Python traceback)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _in_worker(function: Callable[[Any], T], task: Any) -> T:
    """function(task) in a local worker. The signals are set again here, after the task was unpickled: importing
    its modules may have installed handlers of their own (pycolmap installs glog's, which dumps a C stack trace on
    SIGTERM)."""
    _quiet_on_interrupt()
    return function(task)


def _call(function: Callable[[Any], T], task: Any) -> T:
    _single_threaded()
    return function(task)


def run_tasks(
    function: Callable[[Any], T],
    tasks: Sequence[Any],
    scheduler: str | None = None,
    workers: int | None = None,
) -> Iterator[tuple[int, T]]:
    """Run function(task) for every task; yield (task index, result) in completion order.

    scheduler: a dask.distributed scheduler address (tcp://host:port); None runs local processes (`workers` of
    them, default one per core; 0 or 1 runs in this process, which tests and small jobs use)."""
    if not tasks:
        return
    if scheduler:
        yield from _run_dask(function, tasks, scheduler)
        return
    count = default_workers() if workers is None else workers
    if count <= 1 or len(tasks) == 1:
        for index, task in enumerate(tasks):
            yield index, function(task)
        return
    # forkserver: a worker forked from a process that already runs OpenCV / BLAS threads can deadlock on a lock one
    # of those threads held (seen with fork in the benchmark); the fork server is a clean single-threaded process
    context = multiprocessing.get_context("forkserver")
    pool = ProcessPoolExecutor(max_workers=min(count, len(tasks)), initializer=_single_threaded, mp_context=context)
    try:
        pending = {pool.submit(_in_worker, function, task): index for index, task in enumerate(tasks)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                index = pending.pop(future)
                yield index, future.result()
    except BaseException:
        # Ctrl-C, SIGTERM (rigctl turns it into KeyboardInterrupt), a failed task or a consumer that stops early:
        # nothing more is wanted, so the running tasks are not waited for
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started, end the worker processes (SIGTERM) and wait for them, so no worker outlives the
    call and every queue and semaphore of the pool is released."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public way before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)
    pool.shutdown(wait=True)


def _run_dask(function: Callable[[Any], T], tasks: Sequence[Any], scheduler: str) -> Iterator[tuple[int, T]]:
    try:
        from distributed import Client, as_completed
    except ImportError as error:  # pragma: no cover - distributed is a dependency
        raise ConfigError(f"--scheduler needs dask.distributed ({error})") from None
    try:
        client = Client(scheduler, timeout="10s")
    except OSError as error:
        raise ConfigError(f"cannot reach the dask scheduler at {scheduler}: {error}") from None
    except (ValueError, TypeError) as error:  # dask's address parser: no port, an unknown scheme, ...
        raise ConfigError(
            f"--scheduler {scheduler!r} is not a dask scheduler address ({error}); give tcp://host:port"
        ) from None
    try:
        futures = client.map(_call, [function] * len(tasks), tasks, pure=False)
        index_of = {future.key: index for index, future in enumerate(futures)}
        for future in as_completed(futures):
            yield index_of[future.key], future.result()
    finally:
        client.close()
