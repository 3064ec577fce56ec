"""A real `rig daemon` process on a free loopback port, for the daemon tests (not a test module itself)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from capture.daemon.client import DaemonClient, StreamEvent

ROOT = Path(__file__).resolve().parents[2]
# The `rig` command's module: the composition root `rigctl`.
CLI_MODULE = "rigctl"  # the `rig` command: python -m rigctl


def rig_toml(rows: int = 2, cols: int = 3, width: int = 64, height: int = 48, extra: str = "") -> str:
    """A small sim rig: few cameras, tiny images (the wider spacing keeps the baseline of the default rig)."""
    return (
        f'[rig]\nname = "daemon-test"\nrows = {rows}\ncols = {cols}\n'
        f"[cameras]\nwidth = {width}\nheight = {height}\n"
        "[sim]\ncolumn_spacing_m = 0.12\nrow_spacing_m = 0.12\n" + extra
    )


def clean_environment(**extra: str) -> dict[str, str]:
    environment = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    environment["PYTHONPATH"] = str(ROOT)
    environment.update(extra)
    return environment


class DaemonProcess:
    """`python -m rigctl daemon --port 0 --data DATA --rig RIG`; `start()` waits for the URL it prints."""

    def __init__(self, data: Path, rig: Path, cwd: Path | None = None, env: dict[str, str] | None = None):
        self.data = Path(data)
        self.rig = Path(rig)
        self.cwd = cwd or self.rig.parent
        self.env = env or clean_environment()
        self.process: subprocess.Popen | None = None
        self.url = ""
        self.stdout_lines: list[str] = []
        self.log = self.cwd / f"daemon-{time.monotonic_ns()}.log"

    def start(self, timeout_s: float = 60.0) -> DaemonProcess:
        command = [
            sys.executable,
            "-m",
            CLI_MODULE,
            "daemon",
            "--port",
            "0",
            "--data",
            str(self.data),
            "--rig",
            str(self.rig),
        ]
        self._log_handle = open(self.log, "w")  # noqa: SIM115 (closed in wait())
        self.process = subprocess.Popen(
            command, cwd=self.cwd, env=self.env, stdout=subprocess.PIPE, stderr=self._log_handle, text=True
        )
        deadline = time.monotonic() + timeout_s
        assert self.process.stdout is not None
        while time.monotonic() < deadline:
            line = self.process.stdout.readline()
            if not line:
                raise AssertionError(f"the daemon exited ({self.process.wait()}):\n{self.log.read_text()}")
            self.stdout_lines.append(line.rstrip("\n"))
            if line.startswith("rig daemon http://"):
                self.url = line.split()[2]
            if self.url and line.startswith(("status page", "token: in")):
                break
        threading.Thread(target=self._drain, daemon=True).start()
        return self

    def _drain(self) -> None:
        assert self.process is not None and self.process.stdout is not None
        for line in self.process.stdout:
            self.stdout_lines.append(line.rstrip("\n"))

    @property
    def token(self) -> str:
        return (self.data / "daemon" / "token").read_text().strip()

    def client(self, token: str | None = "") -> DaemonClient:
        """A client with the daemon's token (or the one given; None for none)."""
        return DaemonClient(self.url, self.token if token == "" else token)

    def signal(self, sig: int) -> None:
        assert self.process is not None
        self.process.send_signal(sig)

    def wait(self, timeout_s: float = 30.0) -> int:
        assert self.process is not None
        code = self.process.wait(timeout_s)
        self._log_handle.close()
        return code

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.wait(20)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.wait(10)

    def __enter__(self) -> DaemonProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_for(predicate: Callable[[], Any], timeout_s: float = 60.0, what: str = "condition") -> Any:
    """Poll `predicate` until it returns something truthy; AssertionError naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def wait_job(client: DaemonClient, job_id: int, states: tuple[str, ...], timeout_s: float = 60.0) -> dict:
    return wait_for(
        lambda: (job := client.job(job_id))["state"] in states and job, timeout_s, f"job {job_id} to be {states}"
    )


class EventRecorder:
    """Reads the daemon's event stream on a thread and keeps every event."""

    def __init__(self, client: DaemonClient, job: int | None = None):
        self.events: list[StreamEvent] = []
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._read, args=(client, job), daemon=True)
        self._thread.start()

    def _read(self, client: DaemonClient, job: int | None) -> None:
        try:
            for event in client.events(job=job, since=0):
                self.events.append(event)
        except BaseException as exc:  # kept for the test to look at
            self.error = exc

    def of(self, kind: str) -> list[StreamEvent]:
        return [e for e in list(self.events) if e.kind == kind]
