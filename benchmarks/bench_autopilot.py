"""The ground station flying the real autopilots: ArduCopter and PX4 SITL, timed and measured.

Run by hand:  python benchmarks/bench_autopilot.py [--cases ardupilot-3 ardupilot-5 px4-3]
              [--flock-s 30] [--fast-boot] [--defaults]

For each case it starts real SITL instances for the example mission of that name
(``groundstation.runtime.autopilot_sitl``: ArduCopter from a cold start at speed 1 unless
``--fast-boot``, PX4 with SIH), all in one private network namespace with the station,
flies the mission with ``Station.fly`` from connect to disarm, and reports:

* time to ready: from the instances' start to each EKF's first report of an absolute
  position (the autopilot's own, on the fleet's monitor link) and to the station's arm step;
* minimum separation against r_n − α, per cycle as the station saw it (its flight log)
  and as the autopilots reported themselves (GLOBAL_POSITION_INT, interpolated onto 20 Hz);
* top speed from the autopilots' reports against v̄;
* pose→setpoint latency p50/p99, DMPC step, missed deadlines, interlock events.

``--defaults`` flies the ArduCopter cases with ArduCopter's own defaults instead of the
parameters the examples require (GUID_OPTIONS = 16, GUID_TIMEOUT ≤ 0.5 s): the figures
before the fix. Prints a table and writes ``benchmarks/results/bench_autopilot.json``.
"""

from __future__ import annotations

import argparse
import copy
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from _flight import flight_figures, machine, report

from groundstation.control.model import DoubleIntegrator, lemma1_bounds
from groundstation.log.mcap_log import iter_channel_messages
from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.autopilot_sitl import (
    AutopilotFleet,
    PrivateNetwork,
    mission_autopilot,
    reported_flight,
    world_origin,
)
from groundstation.runtime.flight import assemble_flight

ROOT = Path(__file__).resolve().parents[1]
CASES = ("ardupilot-3", "ardupilot-5", "px4-3")


def _mission(case: str, flock_s: float, defaults: bool) -> Mission:
    data = tomllib.loads((ROOT / "examples" / f"{case}.toml").read_text())
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = flock_s
    if defaults:
        data.pop("parameters", None)
    return mission_from_mapping(copy.deepcopy(data), f"{ROOT / 'examples' / case}.toml")


def _phases(log: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for m in iter_channel_messages(log, ["/station/mission"]):
        text = str(m.payload.get("text", ""))
        if text.startswith("step "):
            out.setdefault(text[5:], m.log_time_ns / 1e9)
    return out


def _station_separations(log: Path, start: float, end: float) -> list[float]:
    out = []
    for m in iter_channel_messages(log, ["/station/vehicles"]):
        if not start <= m.log_time_ns / 1e9 < end:
            continue
        xy = [
            v["position"][:2]
            for v in m.payload["vehicles"]
            if v["status"] in ("flocking", "overridden") and v["position"] is not None
        ]
        if len(xy) >= 2:
            p = np.array(xy, dtype=float)
            i, j = np.triu_indices(len(p), 1)
            out.append(float(np.linalg.norm(p[i] - p[j], axis=1).min()))
    return out


def fly_case(case: str, args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    mission = _mission(case, args.flock_s, args.defaults)
    autopilot = mission_autopilot(mission)
    flock = mission.flock
    alpha = lemma1_bounds(DoubleIntegrator(flock.dim, flock.sample_time_s), mission.admm.epsilon)
    floor = flock.r_sep_m - alpha.alpha_m
    log_path = workdir / f"{case}.mcap"
    started = time.time()
    with AutopilotFleet(
        mission, autopilot, workdir=workdir / case, fast_boot=args.fast_boot, start_timeout_s=120.0
    ) as fleet:
        with assemble_flight(
            mission,
            log_path=log_path,
            progress=lambda line: print(f"{case}: {line}", file=sys.stderr, flush=True),
            progress_interval_s=10.0,
        ) as flight:
            summary = flight.fly()
        states = fleet.state()
    phases = _phases(log_path)
    start, end = phases["flock"], phases["land"]
    reported = reported_flight(
        {s.vehicle_id: s.workdir for s in states}, world_origin(mission), start, end
    )
    distance, a, b, at = reported.closest()
    separations = _station_separations(log_path, start, end)
    ready = [s.report.ready_s for s in states]
    return {
        "case": case,
        "autopilot": autopilot,
        "vehicles": len(mission.vehicles),
        "parameters": "ArduCopter defaults" if args.defaults else "as the mission requires",
        "fast_boot": args.fast_boot and autopilot == "ardupilot",
        "separation_floor_m": floor,
        "max_speed_mps": flock.max_speed_mps,
        "ekf_ready_s": max(r for r in ready if r is not None) if all(ready) else None,
        "ready_to_arm_s": phases.get("arm", float("nan")) - started,
        "station_min_separation_m": min(separations) if separations else float("nan"),
        "station_cycles_below_floor": sum(d < floor for d in separations),
        "reported_min_separation_m": distance,
        "reported_closest": [a, b, at],
        "reported_below_floor_s": float(
            (reported.separations_m() < floor).sum() * (reported.t_s[1] - reported.t_s[0])
        ),
        "reported_top_speed_mps": reported.top_speed_mps,
        "reported_speed_mps": dict(
            zip(reported.vehicles, reported.speed_mps.tolist(), strict=True)
        ),
        "landed_disarmed": all(not s.report.armed and s.report.landed_state == 1 for s in states),
        **flight_figures(summary),
        "wall_s": time.time() - started,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    ap.add_argument("--flock-s", type=float, default=30.0)
    ap.add_argument("--fast-boot", action="store_true", help="ArduCopter: boot at speedup 10")
    ap.add_argument("--defaults", action="store_true", help="ArduCopter's default parameters")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_autopilot.json")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if not args.inside:  # the instances and the station in a private network namespace
        with PrivateNetwork() as net:
            argv = [*net.prefix, sys.executable, __file__, "--inside", *sys.argv[1:]]
            sys.exit(subprocess.run(argv, check=False).returncode)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-autopilot-") as tmp:
        for case in args.cases:
            results.append(fly_case(case, args, Path(tmp)))
    rows: list[tuple[str, str]] = []
    for r in results:
        rows += [
            (f"{r['case']}", f"{r['vehicles']} × {r['autopilot']}, parameters {r['parameters']}"),
            (
                "  time to ready",
                f"EKF {r['ekf_ready_s']:.1f} s, arm step {r['ready_to_arm_s']:.1f} s"
                + (" (fast boot)" if r["fast_boot"] else ""),
            ),
            (
                "  min separation",
                f"station {r['station_min_separation_m']:.2f} m "
                f"({r['station_cycles_below_floor']} cycles below), autopilots "
                f"{r['reported_min_separation_m']:.2f} m ({r['reported_below_floor_s']:.2f} s "
                f"below); floor r_n − α {r['separation_floor_m']:.2f} m",
            ),
            (
                "  top speed (autopilots)",
                f"{r['reported_top_speed_mps']:.3f} m/s against v̄ {r['max_speed_mps']:g}",
            ),
            *[(f"  {name}", value) for name, value in _timing(r)],
            ("  landed and disarmed", "yes" if r["landed_disarmed"] else "NO"),
        ]
    report({"machine": machine(), "flock_s": args.flock_s, "cases": results}, rows, args.out)


def _timing(r: dict[str, Any]) -> list[tuple[str, str]]:
    lat = r["pose_to_setpoint_ms"]
    step = r["dmpc_step_ms"]
    return [
        ("flight", f"{'completed' if r['completed'] else 'ended early'}, {r['cycles']} cycles"),
        ("missed deadlines", f"{r['missed_deadlines']}"),
        ("pose→setpoint p50 / p99", f"{lat['p50']:.1f} / {lat['p99']:.1f} ms"),
        ("DMPC step p50 / p99", f"{step['p50']:.1f} / {step['p99']:.1f} ms"),
        ("interlock events", f"{len(r['interlock_events'])}"),
    ]


if __name__ == "__main__":
    main()
