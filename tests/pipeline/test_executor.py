"""pipeline.executor's local pool: stopping it early leaves nothing behind. A consumer that stops (an exception in
its loop body, or Ctrl-C while it waits) must find, once the generator is closed, no worker process alive and no
pool manager thread still running: a command exits right after, and a manager thread still closing the pool's pipes
then races CPython 3.11's exit hook ("OSError: [Errno 9] Bad file descriptor" printed at exit; issue 15's interrupt
test saw it)."""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures.process import _ExecutorManagerThread

import pytest

from pipeline.executor import run_tasks


def manager_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if isinstance(t, _ExecutorManagerThread) and t.is_alive()]


def descendants() -> set[int]:
    """Living processes below this one, less the two multiprocessing helpers (the fork server, whose children the
    workers are, and the resource tracker), which live as long as this process. A worker forked by the fork server
    has its command line, so the helpers are told by being this process's own children."""
    parents: dict[int, int] = {}
    helpers = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as handle:
                    fields = handle.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{entry}/cmdline") as handle:
                    command = handle.read()
            except OSError:
                continue
            if fields[0] != "Z":
                parents[int(entry)] = int(fields[1])
            helper = "multiprocessing.forkserver" in command or "multiprocessing.resource_tracker" in command
            if helper and int(fields[1]) == os.getpid():
                helpers.add(int(entry))
    found, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {pid for pid, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found - helpers


@pytest.mark.parametrize("repeat", range(3))
def test_a_consumer_that_stops_early_leaves_no_manager_thread_and_no_worker(repeat: int) -> None:
    before = descendants()
    results = run_tasks(time.sleep, [0.05, 60, 60, 60], workers=2)
    index, value = next(results)
    assert (index, value) == (0, None)
    started = time.monotonic()
    results.close()  # the consumer stops: the two 60 s tasks running and the one queued are not waited for
    assert time.monotonic() - started < 15
    assert manager_threads() == []
    assert descendants() - before == set(), "worker processes left"


def test_ctrl_c_while_waiting_stops_the_pool_before_the_interrupt_reaches_the_caller() -> None:
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        for _ in run_tasks(time.sleep, [60, 60], workers=2):
            pass
    timer.join()
    assert manager_threads() == []


def test_the_process_check_sees_running_workers() -> None:
    """The check above can fail: while the pool runs, its workers are found as descendants."""
    before = descendants()
    results = run_tasks(time.sleep, [0.05, 60, 60], workers=2)
    next(results)
    try:
        assert len(descendants() - before) == 2
    finally:
        results.close()


_BORN_WITH = """
import multiprocessing, signal, sys
from multiprocessing import forkserver

def report(queue):
    queue.put(repr(signal.getsignal(signal.SIGINT)))

if __name__ == "__main__":
    if sys.argv[1] == "run_tasks":
        from pipeline.executor import run_tasks
        assert sorted(r for _, r in run_tasks(abs, [-1, -2, -3], workers=2)) == [1, 2, 3]
    else:
        forkserver.ensure_running()
    context = multiprocessing.get_context("forkserver")
    queue = context.Queue()
    child = context.Process(target=report, args=(queue,))  # forked as a pool's worker is, without its initializer
    child.start()
    print(queue.get(timeout=30))
    child.join()
"""


def test_workers_are_born_ignoring_ctrl_c(tmp_path) -> None:
    """A process forked by the fork server `run_tasks` starts ignores SIGINT before any of its own code runs (a
    Ctrl-C while a worker still imported printed its KeyboardInterrupt traceback); one forked by a fork server
    started the usual way has Python's KeyboardInterrupt handler, which is what the check tells apart."""
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "born.py"
    script.write_text(_BORN_WITH)
    root = Path(__file__).resolve().parents[2]

    def born(how: str) -> str:
        done = subprocess.run(
            [sys.executable, str(script), how],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=root,
            env={**os.environ, "PYTHONPATH": str(root)},
        )
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    assert born("run_tasks") == "<Handlers.SIG_IGN: 1>"
    assert "default_int_handler" in born("plain")
