"""Issue 20 item 3: `rig model build`, `rig morph` and `rig lumigraph build` resume (`--resume`) after being killed
(SIGKILL of a real `python -m rigctl` subprocess, at a few points: before any unit finished, mid-way, near the end)
and then produce the same bytes as an uninterrupted run: the sha256 of every file, except the files that record
timings or creation times (model.json, morph.json), whose other fields are compared. Resuming with other settings is
refused naming the difference; an unfinished run without --resume is refused naming --resume."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import pytest

from tests.rig_command import run_rig

RIG = """
[rig]
name = "resume"
rows = {rows}
cols = {cols}
[cameras]
width = {width}
height = {height}
[sim]
column_spacing_m = 0.08
row_spacing_m = 0.08
"""
# files that record timings or creation times, and the fields of theirs that do (compared without them)
TIMED = {"model.json": ("created", "timings_s"), "morph.json": ("created", "timings", "inputs.load_s", "stages.*_s")}


def environment() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    env["RIG_DAEMON"] = "off"
    return env


def rig(*args: str, cwd: Path) -> dict:
    process = run_rig(*args, "--json", cwd=cwd, env=environment())
    return json.loads(process.stdout.strip().splitlines()[-1])


def without_timings(name: str, document: dict) -> dict:
    document = json.loads(json.dumps(document))
    for key in TIMED[name]:
        if key == "stages.*_s":
            for stage in document["stages"]:
                for field in [f for f in stage if f.endswith("_s")]:
                    del stage[field]
        elif "." in key:
            parent, child = key.split(".")
            del document[parent][child]
        else:
            del document[key]
    return document


def fingerprint(directory: Path) -> dict[str, object]:
    """Every file under `directory` by relative path: its sha256, or for a file in TIMED its JSON without the timed
    fields."""
    found: dict[str, object] = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        relative = str(path.relative_to(directory))
        if path.name in TIMED:
            found[relative] = without_timings(path.name, json.loads(path.read_text()))
        else:
            found[relative] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found


def kill_when(arguments: list[str], cwd: Path, ready: Callable[[], bool], what: str) -> None:
    """Start `rig ARGUMENTS` and SIGKILL it (and its workers: its process group) once `ready()` holds."""
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", *arguments, "--json"],
        cwd=cwd,
        env=environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.monotonic() + 240
    while not ready() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == -signal.SIGKILL, f"it was not killed {what} ({process.returncode}): {stderr!r}"


def records(directory: Path, kind: str) -> int:
    folder = directory / kind
    return len(list(folder.glob("*.json"))) if folder.is_dir() else 0


# --- rig model build ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("resume-model")
    (root / "rig.toml").write_text(RIG.format(rows=2, cols=3, width=64, height=48))
    for subject in ("1", "2", "3"):
        rig("capture", "--rig", "rig.toml", "--data", "data", "--subject", subject, cwd=root)
    rig("capture", "--rig", "rig.toml", "--data", "data", "--background", cwd=root)
    return root


MODEL = ["model", "build", "--subjects", "1-3", "--data", "data", "--size", "64x48", "--workers", "2"]


@pytest.fixture(scope="module")
def model_reference(model_root: Path) -> dict[str, object]:
    built = rig(*MODEL, "--out", "reference", cwd=model_root)
    assert built["ok"]
    return fingerprint(model_root / "reference")


@pytest.mark.parametrize(
    "point",
    [
        ("early", 0, lambda journal: (journal / "journal.json").is_file()),
        ("mid-way", 3, lambda journal: records(journal, "views") >= 3),
        ("near the end", 6, lambda journal: records(journal, "views") == 6 and records(journal, "interview") >= 1),
    ],
    ids=lambda point: point[0],
)
def test_a_killed_model_build_resumes_to_the_same_bytes(model_root: Path, model_reference: dict, point) -> None:
    name, minimum, ready = point
    out = model_root / f"killed-{name.replace(' ', '-')}"
    journal = out.with_name(out.name + ".partial") / "resume"
    kill_when([*MODEL, "--out", str(out)], model_root, lambda: ready(journal), name)
    assert not out.exists() and journal.is_dir()
    refused = run_rig(*MODEL, "--out", str(out), cwd=model_root, env=environment(), check=False)
    assert refused.returncode == 1 and "--resume" in refused.stderr and "Traceback" not in refused.stderr
    resumed = rig(*MODEL, "--out", str(out), "--resume", cwd=model_root)
    assert resumed["ok"] and resumed["model_dir"] == str(out)
    assert fingerprint(out) == model_reference
    assert not out.with_name(out.name + ".partial").exists()
    info = json.loads((out / "model.json").read_text())
    assert info["timings_s"]["resumed_views"] >= minimum


def test_model_resume_without_out_other_settings_and_nothing_to_resume(model_root: Path, model_reference) -> None:
    models = model_root / "data" / "models"
    before = set(models.glob("*.partial")) if models.is_dir() else set()
    kill_when(
        MODEL,
        model_root,
        lambda: any(records(p / "resume", "views") >= 2 for p in models.glob("*.partial") if p not in before),
        "mid-way",
    )
    (partial,) = set(models.glob("*.partial")) - before
    target = partial.with_name(partial.name.removesuffix(".partial"))
    other = [*MODEL, "--pca", "0.9", "--out", str(target), "--resume"]
    refused = run_rig(*other, cwd=model_root, env=environment(), check=False)
    assert refused.returncode == 1 and "settings.pca_variance: 0.98 then, 0.9 now" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr and not target.exists()
    resumed = rig(*MODEL, "--resume", cwd=model_root)  # no --out: the unfinished build of the same inputs
    assert resumed["model_dir"] == str(target)
    assert fingerprint(Path(resumed["model_dir"])) == model_reference
    fresh = rig(*MODEL, "--out", "fresh", "--resume", cwd=model_root)  # nothing to resume: it simply runs
    assert fingerprint(Path(fresh["model_dir"])) == model_reference


# --- rig morph and rig lumigraph build ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("resume-morph")
    (root / "rig.toml").write_text(RIG.format(rows=2, cols=2, width=160, height=120).replace("0.08\n", "0.3\n", 2))
    found = []
    for scene in ("sphere", "torus"):
        common = ["--rig", "rig.toml", "--data", "data", "--subject", "1", "--sweep", "0:360:90", "--sim-scene", scene]
        found.append(Path(rig("capture", *common, cwd=root)["capture_dir"]))
    return root, found[0], found[1]


def morph_command(sweeps: tuple[Path, Path, Path], out: Path, *extra: str) -> list[str]:
    _, sphere, torus = sweeps
    arguments = ["morph", str(sphere), str(torus), "--correspondences", "auto", "--stages", "3", "--scale", "0.5"]
    # the default geometry (volume) on a coarser grid than its default 256: what is resumed, not the grid, is tested
    return [*arguments, "--volume-cells", "96", "--workers", "2", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def morph_reference(sweeps: tuple[Path, Path, Path]) -> dict[str, object]:
    root = sweeps[0]
    assert rig(*morph_command(sweeps, root / "reference"), cwd=root)["ok"]
    return fingerprint(root / "reference")


@pytest.mark.parametrize(
    "point",
    [
        ("early", 0, 0, lambda journal: (journal / "journal.json").is_file()),
        ("mid-way", 8, 0, lambda journal: records(journal, "views") >= 8),
        ("near the end", 16, 1, lambda journal: records(journal, "stages") >= 1),
    ],
    ids=lambda point: point[0],
)
def test_a_killed_morph_resumes_to_the_same_bytes(sweeps, morph_reference: dict, point) -> None:
    name, views, stages, ready = point
    root = sweeps[0]
    out = root / f"killed-{name.replace(' ', '-')}"
    kill_when(morph_command(sweeps, out), root, lambda: ready(out / ".resume"), name)
    assert not (out / "morph.json").exists()
    refused = run_rig(*morph_command(sweeps, out), cwd=root, env=environment(), check=False)
    assert refused.returncode == 1 and "--resume" in refused.stderr and "Traceback" not in refused.stderr
    resumed = rig(*morph_command(sweeps, out, "--resume"), cwd=root)
    assert resumed["ok"] and resumed["timings"]["resumed_views"] >= views
    assert resumed["timings"]["resumed_stages"] >= stages
    assert fingerprint(out) == morph_reference


def test_morph_resume_refuses_other_settings_and_simply_runs_without_work(sweeps, morph_reference) -> None:
    root = sweeps[0]
    out = root / "other-settings"
    kill_when(morph_command(sweeps, out), root, lambda: records(out / ".resume", "views") >= 2, "mid-way")
    other = morph_command(sweeps, out, "--resume", "--poisson-depth", "7")
    refused = run_rig(*other, cwd=root, env=environment(), check=False)
    assert refused.returncode == 1 and "settings.poisson_depth: 8 then, 7 now" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
    unrelated = root / "unrelated"
    unrelated.mkdir()
    (unrelated / "notes.txt").write_text("mine")
    refused = run_rig(*morph_command(sweeps, unrelated, "--resume"), cwd=root, env=environment(), check=False)
    assert refused.returncode == 1 and "holds no interrupted morph to resume" in refused.stderr, refused.stderr
    fresh = rig(*morph_command(sweeps, root / "fresh", "--resume"), cwd=root)
    assert fresh["ok"] and fingerprint(root / "fresh") == morph_reference


LUMIGRAPH = ["lumigraph", "build", "--proxy", "hull", "--scale", "0.5"]


def test_a_killed_lumigraph_build_resumes_to_the_same_bytes(sweeps) -> None:
    root, sphere, _ = sweeps
    assert rig(*LUMIGRAPH, str(sphere), "--out", "lumigraph-reference", cwd=root)["ok"]
    reference = fingerprint(root / "lumigraph-reference")
    assert "mesh.ply" in reference and len([k for k in reference if k.startswith("views/")]) == 16
    points = {
        "early": lambda journal: (journal / "journal.json").is_file(),
        "after the proxy": lambda journal: records(journal, "proxy") == 1,
    }
    for name, ready in points.items():
        out = root / f"lumigraph-{name.replace(' ', '-')}"
        kill_when([*LUMIGRAPH, str(sphere), "--out", str(out)], root, partial(ready, out / ".resume"), name)
        refused = run_rig(*LUMIGRAPH, str(sphere), "--out", str(out), cwd=root, env=environment(), check=False)
        assert refused.returncode == 1 and "--resume" in refused.stderr and "Traceback" not in refused.stderr
        other = run_rig(*LUMIGRAPH[:-1], "0.25", str(sphere), "--out", str(out), "--resume", cwd=root, check=False)
        assert other.returncode == 1 and "scale: 0.5 then, 0.25 now" in other.stderr, other.stderr
        assert rig(*LUMIGRAPH, str(sphere), "--out", str(out), "--resume", cwd=root)["ok"]
        assert fingerprint(out) == reference, name
