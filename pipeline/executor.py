"""Per-view work through an executor: local worker processes by default, a `dask.distributed` cluster when a
scheduler address is given (DESIGN.md: never a hand-made cluster); and `WorkJournal`, what lets such work resume
after an interruption (finished units kept, their files checked by sha256).

`run_tasks(function, tasks)` yields (index, result) as tasks finish. `function` must be a module-level function and
each task picklable. On a dask cluster the workers read the capture files by path, so they must see the same data
root (a shared filesystem) as the client.
"""

from __future__ import annotations

import gc
import hashlib
import json
import multiprocessing
import os
import shutil
import socket
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, TypeVar

from rig.atomic import write_atomic
from rig.errors import ConfigError, StorageError

T = TypeVar("T")


def default_workers() -> int:
    """One worker per core the process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _single_threaded(local: bool = True) -> None:
    """Worker initialiser: one OpenCV and BLAS thread per worker process (the processes are the parallelism). A
    local worker also leaves Ctrl-C to its parent; a dask task runs in a worker thread, where signals cannot be set."""
    import cv2

    if local:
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
    _single_threaded(local=False)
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
    _start_fork_server_ignoring_interrupts()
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


def _start_fork_server_ignoring_interrupts() -> None:
    """Start multiprocessing's fork server (once a process) with SIGINT ignored, so every worker forked from it is
    born ignoring Ctrl-C. A forked worker gets the fork server's own start-up SIGINT disposition back, and a Python
    that starts with SIGINT ignored keeps it so; started normally, a worker has Python's KeyboardInterrupt handler
    until `_single_threaded` runs, and a Ctrl-C in that window (while the worker imports its modules) printed a
    KeyboardInterrupt traceback from the worker: `tests/pipeline/test_interrupt.py` failed so in a suite run on the
    loaded 2-core machine. Ctrl-C stays the parent's: its own handler is put back at once."""
    import signal
    import threading
    from multiprocessing import forkserver

    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        forkserver.ensure_running()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started, end the worker processes (SIGKILL: a task may have imported a library that
    installs its own SIGTERM handler, as pycolmap does with glog's C stack dump, and their work is not wanted) and
    wait for them, so no worker outlives the call and every queue and semaphore of the pool is released."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public way before Python 3.14
    for process in processes:
        if process.is_alive():
            process.kill()
    for process in processes:
        process.join(timeout=10)
    # One shutdown, which waits. A first shutdown(wait=False) forgets the pool's manager thread, so a second
    # shutdown(wait=True) cannot join it: the thread was measured still closing the pool's pipes after this returned
    # (2 of 4 runs), and a command that then exits races it in CPython 3.11's exit hook (`_python_exit` writes to
    # the wakeup pipe the thread is closing: "OSError: [Errno 9] Bad file descriptor" on stderr, gh-125451).
    pool.shutdown(wait=True, cancel_futures=True)


def _scheduler_endpoint(scheduler: str) -> tuple[str, int]:
    """(host, port) of a dask scheduler address, checked before any Client is made. ConfigError naming what
    is wrong: the address is the user's text (`--scheduler`)."""
    from distributed.comm.addressing import parse_address, parse_host_port

    hint = "give tcp://host:port (the address `dask scheduler` prints)"
    try:
        scheme, location = parse_address(scheduler.strip())
        host, port = parse_host_port(location)
    except (ValueError, TypeError) as error:  # no port, an unknown scheme, ...
        raise ConfigError(f"--scheduler {scheduler!r} is not a dask scheduler address ({error}); {hint}") from None
    if scheme not in ("tcp", "tls"):
        raise ConfigError(f"--scheduler {scheduler!r}: the scheme {scheme!r} is not supported here; {hint}")
    if not host or not 0 < int(port) < 65536:
        raise ConfigError(f"--scheduler {scheduler!r}: needs a host and a port in 1-65535; {hint}")
    return host, int(port)


def _run_dask(function: Callable[[Any], T], tasks: Sequence[Any], scheduler: str) -> Iterator[tuple[int, T]]:
    try:
        from distributed import Client, as_completed
    except ImportError as error:  # pragma: no cover - distributed is a dependency
        raise ConfigError(f"--scheduler needs dask.distributed ({error})") from None
    host, port = _scheduler_endpoint(scheduler)
    # A first TCP connection of our own: a refused or unresolvable address fails at once with the system's reason.
    # Handing it to Client instead was measured to go wrong three ways: it retries a refused port for its whole
    # timeout (10 s), some bad addresses ('0:360:0') end in a bare AssertionError from inside distributed after that
    # time, and a Client that failed to start was finalized (Client.__del__) inside the next Client's start and
    # deadlocked it (seen in the CLI fuzz under pytest-xdist).
    try:
        socket.create_connection((host, port), timeout=5).close()
    except OSError as error:
        raise ConfigError(
            f"cannot reach the dask scheduler at {scheduler}: {error.strerror or error}; is `dask scheduler` "
            "running there, and is the port open?"
        ) from None
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, AssertionError) as error:
        gc.collect()  # finalize the half-started client now, not inside some later Client's start
        raise ConfigError(f"cannot reach the dask scheduler at {scheduler}: {error or type(error).__name__}") from None
    try:
        futures = client.map(_call, [function] * len(tasks), tasks, pure=False)
        index_of = {future.key: index for index, future in enumerate(futures)}
        for future in as_completed(futures):
            yield index_of[future.key], future.result()
    finally:
        client.close()


def release_pages(*arrays: Any, flush: bool = True) -> None:
    """Flush memory-mapped arrays and drop their pages from this process (madvise MADV_DONTNEED; the data stays in
    the file and the page cache): a build writes each view's part once, and without this every page it wrote stayed
    in the main process's resident set, which grew with the model (3.47 GB for 50 subjects, measured). Arrays that
    are not memory-mapped are left alone.

    flush=False skips the msync (MS_SYNC: a synchronous write to the disk) for arrays dropped many times over, such
    as a worker's scratch stack: dropping a shared file mapping's pages keeps what was written, since Linux marks
    the page cache's page dirty as it unmaps it (madvise(2): later reads see "the up-to-date contents of the
    underlying mapped file")."""
    import mmap

    for array in arrays:
        handle = getattr(array, "_mmap", None)  # np.memmap's mapping; no public name for it
        if handle is None or not hasattr(mmap, "MADV_DONTNEED"):
            continue
        if flush:
            array.flush()
        handle.madvise(mmap.MADV_DONTNEED)


# --- resumable work -------------------------------------------------------------------------------------------------
def file_sha256(path: Path) -> str:
    """The sha256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def differences(before: Any, now: Any, where: str = "") -> list[str]:
    """The paths (`settings.size`, `captures[2].manifest_sha256`) at which two JSON values differ, each with both
    values: what a refused resume names."""
    if isinstance(before, dict) and isinstance(now, dict):
        found = []
        for key in sorted(set(before) | set(now)):
            path = f"{where}.{key}" if where else str(key)
            if key not in before or key not in now:
                found.append(f"{path}: {before.get(key, '(absent)')!r} then, {now.get(key, '(absent)')!r} now")
            else:
                found.extend(differences(before[key], now[key], path))
        return found
    if isinstance(before, list) and isinstance(now, list) and len(before) == len(now):
        return [d for k, (a, b) in enumerate(zip(before, now, strict=True)) for d in differences(a, b, f"{where}[{k}]")]
    return [] if before == now else [f"{where or 'value'}: {before!r} then, {now!r} now"]


class WorkJournal:
    """The journal of resumable work kept in `directory` (removed once the work is finished): `journal.json`, what
    the work is made from (settings and inputs, JSON), and one record per finished unit, `<kind>/<name>.json`, with
    the sha256 of every file the unit wrote (paths relative to `base`). Every file is written atomically, a unit's
    record after its files, so a unit with a record whose files still hash as recorded is complete."""

    def __init__(self, directory: Path, base: Path) -> None:
        self.directory = Path(directory)
        self.base = Path(base)

    @property
    def path(self) -> Path:
        return self.directory / "journal.json"

    def exists(self) -> bool:
        return self.path.is_file()

    def begin(self, identity: dict[str, Any], what: str) -> bool:
        """Start the journal with `identity` (JSON-able), or, when one is there, check that it was made from the same
        identity: ConfigError naming every difference (`what` names the interrupted work). True when one was there."""
        if self.exists():
            try:
                before = json.loads(self.path.read_text())
            except (OSError, ValueError) as error:
                raise StorageError(
                    f"{self.path}: the journal of {what} is unreadable ({error}); remove {self.base} to start over"
                ) from None
            now = json.loads(json.dumps(identity))
            later = {*self._added(before), "_added_later"}  # what `update` added: checked there
            found = differences({k: v for k, v in before.items() if k in now or k not in later}, now)
            if found:
                raise ConfigError(
                    f"cannot resume {what}: it was made with other settings or inputs ({'; '.join(found)}); resume "
                    f"with the same ones, or remove {self.base} to start over"
                )
            return True
        self.write(self.path, identity)
        return False

    @staticmethod
    def _added(journal: dict[str, Any]) -> list[str]:
        return list(journal.get("_added_later", []))

    def update(self, identity: dict[str, Any], what: str) -> None:
        """Add keys to the identity (what is known only after some work, e.g. the correspondences used): checked
        against the journal where it has them (ConfigError as `begin`), recorded where it does not."""
        before = json.loads(self.path.read_text())
        now = json.loads(json.dumps(identity))
        found = differences({k: before[k] for k in now if k in before}, {k: now[k] for k in now if k in before})
        if found:
            raise ConfigError(
                f"cannot resume {what}: its inputs changed since it was interrupted ({'; '.join(found)}); resume with "
                f"the same ones, or remove {self.base} to start over"
            )
        if any(k not in before for k in now):
            added = sorted({*self._added(before), *now})
            self.write(self.path, {**before, **now, "_added_later": added})

    def finished(self, kind: str, name: str) -> dict[str, Any] | None:
        """The record of unit `kind/name` when it is there and every file it lists still hashes as recorded, else
        None (the unit is to be done again)."""
        path = self.directory / kind / f"{name}.json"
        try:
            record = json.loads(path.read_text())
            files = record["files"]
            for relative, digest in files.items():
                if file_sha256(self.base / relative) != digest:
                    return None
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return record

    def record(self, kind: str, name: str, data: dict[str, Any], files: Sequence[Path] = ()) -> None:
        """Unit `kind/name` is finished: `data` (JSON) and the sha256 of `files` (already written) recorded."""
        hashes = {str(Path(f).relative_to(self.base)): file_sha256(Path(f)) for f in files}
        self.write(self.directory / kind / f"{name}.json", {**data, "files": hashes})

    def write(self, path: Path, content: dict[str, Any]) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, json.dumps(content, indent=1).encode())
        except OSError as error:
            raise StorageError(f"cannot write the journal {path}: {error}") from None

    def remove(self) -> None:
        """The work is finished: the journal goes."""
        shutil.rmtree(self.directory, ignore_errors=True)
