"""The ground station flying simulated MAVLink vehicles over real UDP, timed.

Run by hand:  python benchmarks/bench_runtime.py [--vehicles 10] [--minutes 5]

Starts ``--vehicles`` simulated ArduCopters in a child process, flies the built-in
``sitl-10`` mission (or its first N vehicles) with the flock going back and forth along
the x axis past the obstacle for ``--minutes`` of flocking at the mission's 10 Hz, and
reports: missed control deadlines, cycle lateness (p50/p99/max), DMPC step time,
pose-to-setpoint latency (p50/p99), the longest gap in each vehicle's setpoint
stream, and interlock events. Prints a table and writes
``benchmarks/results/bench_runtime.json``.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from _flight import add_processes_argument, flight_figures, machine, report, timing_rows

from groundstation.missions import mission_from_mapping
from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import SitlProcess, free_udp_ports


def _mission(vehicles: int, minutes: float, processes: int = 0):  # type: ignore[no-untyped-def]
    entry = resources.files("groundstation").joinpath("builtin_missions", "sitl-10.toml")
    data = tomllib.loads(entry.read_text())
    data["vehicles"] = data["vehicles"][:vehicles]
    base = free_udp_ports(vehicles)
    for i, v in enumerate(data["vehicles"]):
        v["address"] = f"udpout:127.0.0.1:{base + i}"
    x0, y0 = data["reference"]["position_m"]
    # Back and forth past the obstacle, far enough for the whole flight.
    legs = int(minutes * 60 * 0.5 / 15.0) + 2
    data["reference"] = {
        "position_m": [x0, y0],
        "velocity_mps": [0.5, 0.0],
        "waypoints_m": [[x0 + 15.0 * (i % 2 == 0), y0] for i in range(legs)],
    }
    data["mission"]["controller_processes"] = processes
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = minutes * 60.0
    return mission_from_mapping(copy.deepcopy(data), "<bench_runtime>")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument(
        "--no-align",
        action="store_true",
        help="the plain absolute schedule, not phase-locked to the poses",
    )
    ap.add_argument("--no-pin", action="store_true", help="let the station's threads use every CPU")
    add_processes_argument(ap)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_runtime.json"))
    args = ap.parse_args()
    mission = _mission(args.vehicles, args.minutes, args.processes)
    start = time.time()
    with (
        SitlProcess(mission, extra_args=["--ready-after", "1.0"]),
        assemble_flight(
            mission,
            progress=lambda line: print(line, file=sys.stderr),
            progress_interval_s=10.0,
            align_to_poses=not args.no_align,
            pin_cpu=not args.no_pin,
        ) as flight,
    ):
        s = flight.fly()
    gaps = {v.vehicle_id: v.max_setpoint_gap_s for v in s.vehicles}
    result = {
        "machine": machine(),
        "vehicles": args.vehicles,
        "control_period_s": mission.flock.sample_time_s,
        **flight_figures(s),
        "max_setpoint_gap_s": max(gaps.values()),
        "setpoint_gap_s": gaps,
        "wall_s": time.time() - start,
    }
    rows = [
        ("vehicles", f"{args.vehicles}"),
        ("flocking", f"{s.flock_s:.0f} s, {s.cycles} cycles"),
        *timing_rows(s),
        ("longest setpoint gap", f"{1e3 * max(gaps.values()):.0f} ms"),
        ("min separation", f"{s.min_separation_m:.2f} m ({s.separation_violations} violations)"),
        ("interlock events", f"{len(s.events)}"),
    ]
    report(result, rows, args.out)


if __name__ == "__main__":
    main()
