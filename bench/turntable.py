"""Benchmark: the GRBL turntable driver on the byte-level emulator. Prints one JSON object.

    python bench/turntable.py [--steps 36] [--speed 360] [--steps-per-deg 53.333] [--tolerance 0.05]

A sweep of `--steps` equal moves over 360 deg (10 deg each by default) through the real driver and the real byte
protocol: for each step the commanded angle, the angle the driver confirmed (the controller's MPos after `G4 P0.001`
and an Idle status report), and the emulator's true axis position; the errors (max / mean |confirmed - commanded|
and |true - confirmed|, deg), the time per step (mean / max, s), and how much of it is the table turning
(distance / speed) rather than confirmation (the dwell's ok and status polling at <= 5 Hz). Position errors come from
whole-step quantisation (1 / steps-per-deg deg) and the 3 decimals of GRBL's reports.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, peak_rss_mb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=36, help="moves in the sweep (360 / steps deg each)")
    parser.add_argument("--speed", type=float, default=360.0, help="emulated rapid rate, deg/s")
    parser.add_argument("--steps-per-deg", type=float, default=200 * 16 * 6 / 360, help="emulated $103")
    parser.add_argument("--tolerance", type=float, default=0.05, help="turntable.tolerance_deg")
    args = parser.parse_args()

    from rig.drivers.turntable import GrblTurntable
    from sim.emulators import register

    register()
    url = f"grbl-emu://bench?speed={args.speed:g}&steps={args.steps_per_deg:g}"
    started = time.perf_counter()
    table = GrblTurntable(url, tolerance_deg=args.tolerance)
    connect_s = time.perf_counter() - started
    try:
        t0 = time.perf_counter()
        table.home().wait(30)
        home_s = time.perf_counter() - t0
        step_deg = 360.0 / args.steps
        rows = []
        for index in range(args.steps):
            target = index * step_deg
            t0 = time.perf_counter()
            confirmed = table.set(target).wait(60)
            elapsed = time.perf_counter() - t0
            rows.append((target, confirmed, table.serial.device.axis_position(), elapsed))
        device = table.serial.device
        reports, lines = device.reports_sent, device.lines_received
    finally:
        table.close()

    commanded_error = [abs(c - t) for t, c, _, _ in rows]
    true_error = [abs(true - c) for _, c, true, _ in rows]
    times = [e for *_, e in rows]
    moving = [step_deg / args.speed for _ in rows[1:]]  # the first step (to 0 deg) does not move
    result = {
        "benchmark": "turntable",
        "machine": machine(),
        "emulator": {"url": url, "speed_deg_s": args.speed, "steps_per_deg": round(args.steps_per_deg, 3)},
        "steps": args.steps,
        "step_deg": step_deg,
        "tolerance_deg": args.tolerance,
        "connect_s": round(connect_s, 4),
        "home_s": round(home_s, 4),
        "confirmed_vs_commanded_deg": {
            "max": round(max(commanded_error), 4),
            "mean": round(statistics.fmean(commanded_error), 4),
        },
        "true_vs_confirmed_deg": {"max": round(max(true_error), 4), "mean": round(statistics.fmean(true_error), 4)},
        "time_per_step_s": {
            "mean": round(statistics.fmean(times[1:]), 4),
            "max": round(max(times[1:]), 4),
            "min": round(min(times[1:]), 4),
        },
        "turning_per_step_s": round(statistics.fmean(moving), 4) if moving else 0.0,
        "status_reports": reports,
        "lines_sent": lines,
        "sweep_s": round(sum(times), 3),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
