"""Benchmark: the lab daemon on loopback. Prints one JSON object.

    python bench/daemon.py [--clients 20] [--rate 10] [--seconds 10] [--repeats 4] [--subject 12]

Figures, on the built-in simulated 6x8 rig (48 views, 640x480):
- `load_*`: the status and job endpoints (GET /api/status, GET /api/jobs/{id}, GET /api/jobs?state=queued) from
  `--clients` concurrent clients (threads with keep-alive connections), each at `--rate` requests per second, for
  `--seconds`, with the daemon idle and while a sim capture (a sweep) runs: requests per second, p50 / p99 / max
  latency in ms, counted from when each request was due (target: p99 <= 50 ms during a capture).
- `saturation_*`: the same clients as fast as the daemon answers: the most requests per second it serves (latency
  there is mostly each request queueing behind the other 19). The clients run on the machine of the daemon and its
  capture.
- `capture`: `rig capture --subject N --json` through the running daemon vs in-process (RIG_DAEMON=off), alternated
  `--repeats` times after one warm-up each: the command's wall time and the runner's capture time (elapsed_s),
  medians and minima; overhead = daemon / in-process - 1 (target <= 10 %).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine  # noqa: E402


def environment(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RIG_")}
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def start_daemon(data: Path, cwd: Path) -> tuple[subprocess.Popen, str, str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "rigctl", "daemon", "--port", "0", "--data", str(data)],
        cwd=cwd,
        env=environment(),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert process.stdout is not None
    url = ""
    while True:
        line = process.stdout.readline()
        if not line:
            raise SystemExit(f"the daemon exited ({process.wait()})")
        if line.startswith("rig daemon http://"):
            url = line.split()[2]
        if url and line.startswith(("status page", "token: in")):
            break
    threading.Thread(target=lambda: [None for _ in process.stdout], daemon=True).start()
    return process, url, (data / "daemon" / "token").read_text().strip()


def call(connection: http.client.HTTPConnection, method: str, path: str, token: str = "", body: dict | None = None):
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    connection.request(method, path, body=json.dumps(body).encode() if body is not None else None, headers=headers)
    response = connection.getresponse()
    data = response.read()
    if response.status >= 400:
        raise RuntimeError(f"{method} {path}: {response.status} {data[:200]!r}")
    return json.loads(data)


def connect(url: str) -> http.client.HTTPConnection:
    host, port = url.removeprefix("http://").split(":")
    return http.client.HTTPConnection(host, int(port), timeout=30)


def control(url: str, method: str, path: str, token: str = "", body: dict | None = None):
    """One call on a fresh connection (the server closes idle keep-alive connections after 5 s)."""
    connection = connect(url)
    try:
        return call(connection, method, path, token, body)
    finally:
        connection.close()


def load(url: str, clients: int, seconds: float, job_id: int, rate: float | None = None) -> dict:
    """`clients` threads, each on its own keep-alive connection, cycling through the read endpoints: as fast as the
    daemon answers (rate None: saturation, where latency is mostly queueing behind the other clients), or each at
    `rate` requests per second (latency counted from when the request was due, so a daemon that falls behind pays
    for it)."""
    paths = ["/api/status", f"/api/jobs/{job_id}", "/api/jobs?state=queued&limit=50"]
    latencies: dict[str, list[float]] = {p: [] for p in paths}
    errors: list[str] = []
    lock = threading.Lock()
    start = threading.Barrier(clients + 1)
    deadline = [0.0]

    def client(index: int) -> None:
        connection = connect(url)
        mine: dict[str, list[float]] = {p: [] for p in paths}
        start.wait()
        k = index
        due = time.perf_counter() + (index / clients / rate if rate else 0.0)  # spread the clients' phases
        while time.perf_counter() < deadline[0]:
            path = paths[k % len(paths)]
            k += 1
            if rate:
                time.sleep(max(0.0, due - time.perf_counter()))
                t0, due = due, due + 1.0 / rate
            else:
                t0 = time.perf_counter()
            try:
                call(connection, "GET", path)
            except Exception as exc:
                errors.append(str(exc))
                connection.close()
                connection = connect(url)
                continue
            mine[path].append(time.perf_counter() - t0)
        connection.close()
        with lock:
            for p in paths:
                latencies[p] += mine[p]

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    deadline[0] = time.perf_counter() + seconds
    began = time.perf_counter()
    start.wait()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - began
    every = sorted(x for values in latencies.values() for x in values)

    def summary(values: list[float]) -> dict:
        values = sorted(values)
        if not values:
            return {"requests": 0}
        return {
            "requests": len(values),
            "p50_ms": round(1000 * values[len(values) // 2], 2),
            "p99_ms": round(1000 * values[min(len(values) - 1, int(0.99 * len(values)))], 2),
            "max_ms": round(1000 * values[-1], 2),
        }

    return {
        "clients": clients,
        "rate_per_client": rate or "as fast as answered",
        "seconds": round(wall, 2),
        "requests_per_s": round(len(every) / wall, 1),
        "errors": len(errors),
        **summary(every),
        "by_endpoint": {p.split("?")[0].replace(str(job_id), "{id}"): summary(v) for p, v in latencies.items()},
    }


def rig_capture(cwd: Path, data: Path, subject: int, daemon_url: str | None) -> tuple[float, dict]:
    env = environment(RIG_DAEMON=daemon_url or "off")
    t0 = time.perf_counter()
    process = subprocess.run(
        [sys.executable, "-m", "rigctl", "capture", "--subject", str(subject), "--data", str(data), "--json"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    wall = time.perf_counter() - t0
    if process.returncode != 0:
        raise SystemExit(process.stderr)
    return wall, json.loads(process.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=10.0, help="requests per second per client (paced load)")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--subject", type=int, default=12)
    parser.add_argument("--load-only", action="store_true", help="skip the capture-time comparison")
    args = parser.parse_args()
    results: dict = {"benchmark": "daemon", "machine": machine(), "rig": "built-in simulated 6x8, 640x480"}
    with tempfile.TemporaryDirectory(prefix="bench-daemon-") as tmp:
        root = Path(tmp)
        daemon_data, alone_data = root / "daemon-data", root / "alone-data"
        process, url, token = start_daemon(daemon_data, root)
        try:
            # warm both paths once (scene build caches, first imports), then alternate
            warm = control(url, "POST", "/api/jobs", token, {"kind": "capture", "subject": args.subject})["id"]
            while control(url, "GET", f"/api/jobs/{warm}")["state"] in ("queued", "running"):
                time.sleep(0.2)
            if not args.load_only:
                rig_capture(root, alone_data, args.subject, None)
            through, alone = [], []
            for _ in range(0 if args.load_only else args.repeats):
                alone.append(rig_capture(root, alone_data, args.subject, None))
                through.append(rig_capture(root, daemon_data, args.subject, url))
            results["capture"] = {"repeats": len(through)}
            for name, pick in (("median", statistics.median), ("min", min)) if through else ():
                wall_d, wall_a = pick(w for w, _ in through), pick(w for w, _ in alone)
                run_d, run_a = pick(s["elapsed_s"] for _, s in through), pick(s["elapsed_s"] for _, s in alone)
                results["capture"][name] = {
                    "through_daemon_wall_s": round(wall_d, 3),
                    "in_process_wall_s": round(wall_a, 3),
                    "wall_overhead": round(wall_d / wall_a - 1, 4),
                    "through_daemon_capture_s": round(run_d, 3),
                    "in_process_capture_s": round(run_a, 3),
                    "capture_overhead": round(run_d / run_a - 1, 4),
                }
            results["capture"]["walls_daemon_s"] = [round(w, 3) for w, _ in through]
            results["capture"]["walls_in_process_s"] = [round(w, 3) for w, _ in alone]
            results["capture"]["captures_daemon_s"] = [s["elapsed_s"] for _, s in through]
            results["capture"]["captures_in_process_s"] = [s["elapsed_s"] for _, s in alone]
            # load with the daemon idle, then during a sweep long enough to outlast the window
            last_job = control(url, "GET", "/api/jobs?newest_first=true&limit=1")["jobs"][0]["id"]
            results["load_idle"] = load(url, args.clients, args.seconds, last_job, args.rate)
            results["saturation_idle"] = load(url, args.clients, args.seconds, last_job)
            sweep = {"kind": "sweep", "subject": args.subject, "start_deg": 0, "stop_deg": 360, "step_deg": 10}
            job = control(url, "POST", "/api/jobs", token, sweep)["id"]
            while control(url, "GET", f"/api/jobs/{job}")["progress"].get("frames_done", 0) < 1:
                time.sleep(0.05)
            results["load_during_capture"] = load(url, args.clients, args.seconds, job, args.rate)
            results["saturation_during_capture"] = load(url, args.clients, args.seconds, job)
            during = control(url, "GET", f"/api/jobs/{job}")
            results["load_during_capture"]["capture_state_after"] = during["state"]
            results["load_during_capture"]["frames_stored_by_then"] = during["progress"].get("frames_done")
            control(url, "POST", f"/api/jobs/{job}/cancel", token)
        finally:
            process.terminate()
            process.wait(30)
    median = results["capture"].get("median")
    results["targets"] = {"paced_p99_ms_during_capture<=50": results["load_during_capture"]["p99_ms"] <= 50}
    if median:
        results["targets"]["median_capture_overhead<=10%"] = median["capture_overhead"] <= 0.10
        results["targets"]["median_wall_overhead<=10%"] = median["wall_overhead"] <= 0.10
    results["load_average_1m_at_end"] = os.getloadavg()[0]  # other work on the machine skews every figure
    print(json.dumps(results))


if __name__ == "__main__":
    main()
