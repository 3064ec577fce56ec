"""How the light field morphable model's build and match scale with the number of subjects (issue 19, item 6).

    python bench/lfmm_scale.py --data DIR [--counts 10,25,50,100] [--size 320x240] [--workers N]

1. Captures every subject 1..max(counts)+1 that has no capture yet (the built-in 6x8 sim rig, 640x480) and the
   background capture (bench/lfmm.py's `ensure_captures`).
2. For each count N: `rig model build --subjects 1-N` as a real subprocess, sampled every 0.2 s through /proc: the
   peak resident set of the command's own process (with its anonymous and file-backed parts at that moment), the
   peak of the largest worker, and the peak of the whole process tree; the wall time, the build's own stage times
   (model.json `timings_s`) and the model's bytes on disk per file.
3. `rig match` end to end (process start, model open, match, 48 views written) on subject max(counts)+1's view r2c3,
   against each model: cold (every file of the model evicted from the page cache first, posix_fadvise DONTNEED after
   a sync, and checked with fincore where it exists) and warm (the same command again), with the match's own
   timings.

Prints one JSON object. The models are kept in DATA/scale-models/<N> (reused when they are already there and
finished; --rebuild builds them again).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))


def status_kb(pid: int) -> dict[str, int]:
    """VmRSS, RssAnon and RssFile (KiB) of a process; {} when it is gone."""
    found = {}
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                key = line.split(":", 1)[0]
                if key in ("VmRSS", "RssAnon", "RssFile"):
                    found[key] = int(line.split()[1])
    except OSError:
        return {}
    return found


def tree(root: int) -> list[int]:
    """root and every living process below it."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as handle:
                    parents[int(entry)] = int(handle.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    found, frontier = {root}, {root}
    while frontier:
        frontier = {pid for pid, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return sorted(found)


class Sampler(threading.Thread):
    """Samples a process tree's resident memory every `period` s until stopped."""

    def __init__(self, pid: int, period: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.main = {"VmRSS": 0, "RssAnon": 0, "RssFile": 0}
        self.worker_kb = 0
        self.tree_kb = 0
        self.samples = 0
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            members = tree(self.pid)
            sizes = {pid: status_kb(pid) for pid in members}
            own = sizes.get(self.pid, {})
            if own.get("VmRSS", 0) > self.main["VmRSS"]:
                self.main = {k: own.get(k, 0) for k in self.main}
            others = [s.get("VmRSS", 0) for pid, s in sizes.items() if pid != self.pid]
            self.worker_kb = max([self.worker_kb, *others])
            self.tree_kb = max(self.tree_kb, sum(s.get("VmRSS", 0) for s in sizes.values()))
            self.samples += 1
            self.done.wait(self.period)


def rig(*args: str, env: dict[str, str]) -> tuple[subprocess.CompletedProcess, Sampler, float]:
    started = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", *args, "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    sampler = Sampler(process.pid)
    sampler.start()
    stdout, stderr = process.communicate()
    wall = time.perf_counter() - started
    sampler.done.set()
    sampler.join()
    done = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    if process.returncode != 0:
        raise SystemExit(f"rig {' '.join(args)} failed ({process.returncode}):\n{stderr[-3000:]}")
    return done, sampler, wall


def mib(kib: int) -> float:
    return round(kib / 1024, 1)


def evict(directory: Path) -> dict[str, object]:
    """Drop every file of `directory` from the page cache; fincore's count of cached bytes after, where it exists."""
    os.sync()
    for path in directory.rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)
    if shutil.which("fincore") is None:
        return {"checked": False}
    files = [str(p) for p in directory.rglob("*.np*")]
    out = subprocess.run(["fincore", "--bytes", "--noheadings", "-o", "RES", *files], capture_output=True, text=True)
    cached = sum(int(line.split()[0]) for line in out.stdout.splitlines() if line.strip())
    return {"checked": True, "cached_bytes_after": cached}


def finished(directory: Path, subjects: list[int]) -> bool:
    try:
        info = json.loads((directory / "model.json").read_text())
    except (OSError, ValueError):
        return False
    return info.get("subjects") == subjects


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("bench-data/lfmm"))
    parser.add_argument("--counts", default="10,25,50,100")
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--rebuild", action="store_true", help="build the models again even when they are there")
    parser.add_argument("--no-match", action="store_true")
    args = parser.parse_args()
    from lfmm import ensure_captures

    counts = [int(c) for c in args.counts.split(",")]
    root = args.data.resolve()
    probe = max(counts) + 1  # the match input: a subject no model was built from
    results: dict[str, object] = {"machine": {"cpus": os.cpu_count(), "affinity": len(os.sched_getaffinity(0))}}
    results["captures"] = ensure_captures(root, list(range(1, probe + 1)), True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    env["RIG_DAEMON"] = "off"
    models = root / "scale-models"
    models.mkdir(exist_ok=True)
    builds = []
    for count in counts:
        out = models / str(count)
        subjects = list(range(1, count + 1))
        if args.rebuild or not finished(out, subjects):
            shutil.rmtree(out, ignore_errors=True)
            shutil.rmtree(out.with_name(out.name + ".partial"), ignore_errors=True)
            command = ["model", "build", "--subjects", f"1-{count}", "--data", str(root), "--out", str(out)]
            command += ["--size", args.size] + (["--workers", str(args.workers)] if args.workers else [])
            _, sampler, wall = rig(*command, env=env)
            measured = {
                "wall_s": round(wall, 1),
                "main_peak_mib": mib(sampler.main["VmRSS"]),
                "main_peak_anon_mib": mib(sampler.main["RssAnon"]),
                "main_peak_file_mib": mib(sampler.main["RssFile"]),
                "worker_peak_mib": mib(sampler.worker_kb),
                "tree_peak_mib": mib(sampler.tree_kb),
                "samples": sampler.samples,
            }
        else:
            measured = {"reused": True}
        info = json.loads((out / "model.json").read_text())
        files = {p.name: p.stat().st_size for p in sorted(out.iterdir()) if p.is_file()}
        builds.append(
            {
                "subjects": count,
                **measured,
                "timings_s": info["timings_s"],
                "disk_gb": round(sum(files.values()) / 1e9, 3),
                "files_mb": {k: round(v / 1e6, 1) for k, v in files.items()},
                "shapes_dtype": str(__import__("numpy").load(out / "shapes.npy", mmap_mode="r").dtype),
            }
        )
        print(json.dumps(builds[-1]), file=sys.stderr, flush=True)
    results["builds"] = builds
    if len(builds) > 1 and all("wall_s" in b for b in builds):
        first, last = builds[0], builds[-1]
        results["wall_s_per_subject"] = {str(b["subjects"]): round(b["wall_s"] / b["subjects"], 2) for b in builds}
        results["main_peak_ratio_last_to_first"] = round(last["main_peak_mib"] / first["main_peak_mib"], 2)
    if not args.no_match:
        from capture.store import CaptureStore
        from pipeline.model_store import latest_captures

        store = CaptureStore(root)
        try:
            capture = latest_captures(store, [probe])[0]
        finally:
            store.close()
        image = Path(capture.capture_dir) / "frames" / "000" / "r2c3.png"
        matches = []
        for count in counts:
            model = models / str(count)
            row: dict[str, object] = {"subjects": count}
            for kind in ("cold", "warm"):
                target = root / "scale-match" / f"{count}-{kind}"
                shutil.rmtree(target, ignore_errors=True)
                if kind == "cold":
                    row["evicted"] = evict(model)
                done, sampler, wall = rig("match", str(image), "--model", str(model), "--out", str(target), env=env)
                answer = json.loads(done.stdout.strip().splitlines()[-1])
                row[kind] = {
                    "wall_s": round(wall, 2),
                    "peak_mib": mib(sampler.main["VmRSS"]),
                    "match_timings_s": answer.get("timings_s") or answer.get("timings"),
                    "view": (answer.get("pose") or {}).get("view"),
                }
            matches.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        results["match"] = {"input": str(image), "by_model": matches}
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
