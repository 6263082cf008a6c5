"""The paper's experiment rig with N Crazyflies under 100 Hz mocap, timed.

Run by hand:  python benchmarks/bench_experiment.py [--crazyflies 10] [--seconds 30]

Starts the simulated rig (``python -m sim.experiment``: Crazyflies that cflib connects
to over UDP, the simulated mocap stream, the obstacle body) in a child process and flies
``examples/experiment-cf.toml`` through the Crazyflie bridge with poses from the mocap
source, the way the paper's Vicon setup ran. With more than the mission's four
vehicles, all start on one 0.35 m grid (r_c apart) from the first one's start. Reports
the DMPC step, the pose-to-setpoint latency (mocap frame received → the setpoint handed
to the bridge), missed deadlines, separations and interlock events.
Prints a table and writes ``benchmarks/results/bench_experiment.json``.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]

from _flight import add_processes_argument, flight_figures, machine, report, timing_rows  # noqa: E402

from groundstation.missions import Mission, mission_from_mapping  # noqa: E402
from groundstation.runtime.flight import assemble_flight  # noqa: E402
from groundstation.runtime.sitl import ExperimentProcess, free_udp_ports  # noqa: E402
from groundstation.runtime.station import FlightSummary  # noqa: E402

SPACING_M = 0.35


def experiment_mission(
    crazyflies: int, seconds: float, *, avoid: bool = True, processes: int = 0
) -> Mission:
    """``examples/experiment-cf.toml`` with ``crazyflies`` vehicles on free ports."""
    data: dict[str, Any] = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    data["admm"]["avoid_uncoordinated"] = avoid
    data["mission"]["controller_processes"] = processes
    vehicles = data["vehicles"]
    if crazyflies > len(vehicles):  # all on one grid, r_c apart, from the first's start
        x0, y0 = vehicles[0]["start_m"]
        cols = math.ceil(crazyflies**0.5)
        while len(vehicles) < crazyflies:
            vehicles.append(copy.deepcopy(vehicles[0]))
        for i, v in enumerate(vehicles):
            v["id"] = f"cf{i + 1}"
            v["start_m"] = [x0 + SPACING_M * (i % cols), y0 + SPACING_M * (i // cols)]
    del vehicles[crazyflies:]
    base = free_udp_ports(crazyflies + 1)
    for i, v in enumerate(vehicles):
        v["address"] = f"udp://127.0.0.1:{base + i}"
    data["mocap"]["address"] = f"127.0.0.1:{base + crazyflies}"
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = seconds
    return mission_from_mapping(data, "<bench_experiment>")


def fly(mission: Mission, *, pin_cpu: bool = True) -> FlightSummary:
    with (
        ExperimentProcess(mission) as rig,
        assemble_flight(
            mission,
            sim=rig,  # the flight sets its obstacle moving as the flock starts (Sec. VII)
            progress=lambda line: print(line, file=sys.stderr),
            progress_interval_s=5.0,
            pin_cpu=pin_cpu,
        ) as assembled,
    ):
        station = assembled.station
        out: list[FlightSummary] = []
        flight = threading.Thread(target=lambda: out.append(station.fly()), daemon=True)
        try:
            flight.start()
            flight.join()
        finally:
            station.stop_requested.set()
            flight.join(60.0)
    if not out:
        raise SystemExit("the flight did not end")
    return out[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crazyflies", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=30.0, help="flocking time")
    ap.add_argument("--no-pin", action="store_true", help="let the station's threads use every CPU")
    ap.add_argument(
        "--no-avoid",
        action="store_true",
        help="admm.avoid_uncoordinated = false (the paper's controller: mates beyond r_c unseen)",
    )
    add_processes_argument(ap)
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_experiment.json"
    )
    args = ap.parse_args()
    mission = experiment_mission(
        args.crazyflies, args.seconds, avoid=not args.no_avoid, processes=args.processes
    )
    start = time.time()
    s = fly(mission, pin_cpu=not args.no_pin)
    result = {
        "machine": machine(),
        "crazyflies": args.crazyflies,
        "avoid_uncoordinated": not args.no_avoid,
        "mocap_rate_hz": mission.mocap.rate_hz if mission.mocap else None,
        **flight_figures(s),
        "min_obstacle_distance_m": s.min_obstacle_distance_m,
        "wall_s": time.time() - start,
    }
    rows = [
        ("Crazyflies", f"{args.crazyflies} (mocap {result['mocap_rate_hz']:g} Hz)"),
        ("flocking", f"{s.flock_s:.0f} s, {s.cycles} cycles, completed {s.completed}"),
        *timing_rows(s),
        ("min separation", f"{s.min_separation_m:.3f} m ({s.separation_violations} violations)"),
        ("min obstacle distance", f"{s.min_obstacle_distance_m:.3f} m"),
        ("interlock events", f"{len(s.events)}"),
    ]
    report(result, rows, args.out)


if __name__ == "__main__":
    main()
