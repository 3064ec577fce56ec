"""The `rig` command run as an operator runs it: a real subprocess (`python -m rigctl`), for the CLI tests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def run_rig(
    *args: str, cwd: Path, env: dict | None = None, check: bool = True, timeout: float = 300, stdin: str | None = None
) -> subprocess.CompletedProcess:
    """`rig ARGS...` in `cwd`; with `check`, AssertionError with its stderr unless it exits 0."""
    process = subprocess.run(
        [sys.executable, "-m", "rigctl", *args],
        cwd=cwd,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and process.returncode != 0:
        raise AssertionError(f"rig {' '.join(args)} failed ({process.returncode}):\n{process.stderr}")
    return process


def last_json(process: subprocess.CompletedProcess) -> dict:
    """The JSON object a `--json` command prints as its last line."""
    return json.loads(process.stdout.strip().splitlines()[-1])


def rig_json(*args: str, cwd: Path, env: dict | None = None, timeout: float = 300) -> dict:
    """`rig ARGS... --json`, which must succeed: its JSON result."""
    return last_json(run_rig(*args, "--json", cwd=cwd, env=env, timeout=timeout))
