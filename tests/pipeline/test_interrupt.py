"""Issue 15, section 5: a running `rig morph` (a real subprocess with local worker processes) stopped by SIGTERM, or by
Ctrl-C (SIGINT to its whole process group, as a terminal sends it), ends with one error line and exit 130: no Python
traceback, no C stack dump (pycolmap installs glog's SIGTERM handler), no leaked semaphores, no worker left running.
And long work reports progress on stderr with --json."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

RIG = """
[rig]
name = "interrupt"
rows = 3
cols = 2
[cameras]
width = 200
height = 150
[sim]
column_spacing_m = 0.1
row_spacing_m = 0.36
"""


def environment(marker: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    env["RIG_DAEMON"] = "off"
    env["RIG_TEST_MARKER"] = marker  # inherited by every worker: how the test finds them afterwards
    return env


def rig(*args: str, cwd: Path) -> dict:
    process = subprocess.run(
        [sys.executable, "-m", "rigctl", *args, "--json"],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        env=environment("setup"),
    )
    assert process.returncode == 0, process.stderr
    return json.loads(process.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("interrupt")
    (root / "rig.toml").write_text(RIG)
    found = []
    for scene in ("sphere", "torus"):
        common = ["--rig", "rig.toml", "--data", "data", "--subject", "1", "--sweep", "0:360:60"]
        found.append(Path(rig("capture", *common, "--sim-scene", scene, cwd=root)["capture_dir"]))
    return root, found[0], found[1]


def processes_with(marker: str) -> list[int]:
    """Processes whose environment carries RIG_TEST_MARKER=marker (the command and its workers)."""
    needle = f"RIG_TEST_MARKER={marker}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "environ").read_bytes().split(b"\0"):
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_a_stopped_morph_ends_with_one_line_and_no_worker_left(sweeps: tuple[Path, Path, Path], how: str) -> None:
    root, sphere, torus = sweeps
    marker = uuid.uuid4().hex
    out = root / f"morph-{how}"
    arguments = ["morph", str(sphere), str(torus), "--correspondences", "auto", "--stages", "4", "--out", str(out)]
    arguments += ["--volume-cells", "96"]  # the default geometry on a coarse grid: the interrupt is what is tested
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", *arguments, "--workers", "2", "--json"],
        cwd=root,
        env=environment(marker),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )
    seen = []
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:  # stop it while the workers run: once the per-view morphs have begun
        line = process.stderr.readline()
        if not line:
            break
        seen.append(line)
        if line.startswith(("2d-morph: 0/", "reconstruct: 0/")):
            break
    assert any(line.startswith("2d-morph: 0/") for line in seen), "".join(seen)
    started = time.monotonic()
    while len(processes_with(marker)) < 4 and time.monotonic() - started < 30:  # the command, the fork server, workers
        time.sleep(0.2)
    assert len(processes_with(marker)) >= 4, "no worker processes to stop"
    time.sleep(0.5)
    if how == "sigterm":
        process.send_signal(signal.SIGTERM)
    else:
        os.killpg(process.pid, signal.SIGINT)
    stdout, rest = process.communicate(timeout=60)
    stderr = "".join(seen) + rest
    assert process.returncode == 130, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert errors == [f"error: interrupted{' (SIGTERM)' if how == 'sigterm' else ''}"], stderr
    for sign in ("Traceback", "leaked semaphore", "*** SIGTERM", "stack trace", "KeyboardInterrupt"):
        assert sign not in stderr, stderr
    assert json.loads(stdout.strip().splitlines()[-1]) == {
        "ok": False,
        "error": errors[0].removeprefix("error: "),
        "error_type": "CaptureAborted",
    }
    assert not (out / "morph.json").exists()  # an interrupted morph is not a morph
    time.sleep(0.5)
    assert processes_with(marker) == [], "worker processes outlived the command"


def test_long_work_reports_progress_on_stderr_with_json(sweeps: tuple[Path, Path, Path]) -> None:
    """lumigraph build and render (a video) report each phase on stderr while --json keeps stdout one JSON line."""
    root, sphere, _ = sweeps
    lumigraph = root / "lumigraph-progress"
    commands = [
        ["lumigraph", "build", str(sphere), "--out", str(lumigraph)],
        ["lumigraph", "render", str(lumigraph), "--out", str(root / "orbit"), "--frames", "3"],
    ]
    phases = []
    for command in commands:
        process = subprocess.run(
            [sys.executable, "-m", "rigctl", *command, "--json"],
            capture_output=True,
            text=True,
            cwd=root,
            timeout=300,
            env=environment("progress"),
        )
        assert process.returncode == 0, process.stderr
        assert len(process.stdout.strip().splitlines()) == 1 and json.loads(process.stdout)["ok"] is True
        phases.append(process.stderr.splitlines())
    assert phases[0][0] == "building the lumigraph: 0/1" and "saving: 1/1" in phases[0]
    assert phases[1][0] == "rendering frames: 0/3" and phases[1][-1] == "rendering frames: 3/3"


def test_phase_progress_prints_whole_lines_off_a_terminal() -> None:
    import io

    from rigctl.display import phase_progress

    stream = io.StringIO()
    report = phase_progress(stream=stream)
    for done in range(4):
        report("2d-morph", done, 3)
    report("reconstruct", 0, 2)
    report("reconstruct", 2, 2)
    # the first line of a phase, its end, nothing between (within 5 s), each a whole line
    assert stream.getvalue().splitlines() == ["2d-morph: 0/3", "2d-morph: 3/3", "reconstruct: 0/2", "reconstruct: 2/2"]
    quiet = io.StringIO()
    phase_progress(quiet=True, stream=quiet)("x", 0, 1)
    assert quiet.getvalue() == ""
