"""Small flight logs for the dashboard and export tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from groundstation.control.factory import make_controller
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import ControlStats, Obstacle, Reference, StepRecord
from groundstation.log.mcap_log import FlightLogWriter, run_metadata
from sim.runner import run_scenario
from sim.scenario import load_builtin

START_NS = 1_700_000_000_000_000_000


def write_sim_log(path: Path, scenario: str = "experiment", steps: int = 30) -> Path:
    """``groundstation simulate SCENARIO --steps STEPS --log PATH``, in process."""
    sc = load_builtin(scenario)
    ctrl = make_controller("dmpc", sc.flock, sc.admm, sc.initial_state.n)
    meta = run_metadata(
        scenario=sc.name, controller=ctrl.name, flock=sc.flock, n=sc.initial_state.n, admm=sc.admm
    )
    with FlightLogWriter(path, metadata=meta, start_time_ns=START_NS) as log:
        run_scenario(sc, ctrl, steps=steps, on_step=log.write_step)
    return path


STATION_IDS = ("a1", "a2", "a3")
STATION_STEPS = 20


def write_station_log(path: Path, *, mission_source: str | None = None) -> Path:
    """A log shaped like the station's: 20 cycles of 3 vehicles east at 1 m/s, with
    ``/station/vehicles`` every cycle, one interlock (a2 held by a separation event at
    t = 1.0 s), mission steps and an operator note."""
    flock = FlockParams(dim=2, r_sep_m=1.5, r_comm_m=4.0, r_obs_m=1.5, max_speed_mps=1.0)
    meta = run_metadata(
        scenario="station-test",
        controller="dmpc",
        flock=flock,
        n=len(STATION_IDS),
        admm=AdmmParams(),
        extra={"kind": "flight", **({"mission_source": mission_source} if mission_source else {})},
    )
    start = np.array([[0.0, 0.0], [2.5, 0.0], [0.0, 2.5]])
    with FlightLogWriter(path, metadata=meta, start_time_ns=START_NS) as log:
        log.write_event("/station/mission", {"text": "step connect"}, 0.0)
        log.write_event("/station/mission", {"text": "step flock"}, 0.05)
        for k in range(STATION_STEPS):
            t = 0.1 * (k + 1)
            held = t >= 1.0
            velocity = np.array([[1.0, 0.0], [0.0 if held else 1.0, 0.0], [1.0, 0.0]])
            position = start + np.array([[t, 0.0], [min(t, 1.0), 0.0], [t, 0.0]])
            log.write_step(
                StepRecord(
                    k=k + 1,
                    t_s=t,
                    position_m=position,
                    velocity_mps=velocity,
                    input_mps2=np.zeros((3, 2)),
                    reference=Reference(np.array([1.25 + t, 1.25]), np.array([1.0, 0.0])),
                    obstacles=(Obstacle(np.array([10.0, 1.0]), np.zeros(2), 1.5),),
                    edges=((0, 1), (0, 2)),
                    stats=ControlStats(
                        iterations=4,
                        residual=0.02,
                        converged=True,
                        compute_ms=150.0 if k == 5 else 20.0,
                        solver_ms=10.0,
                        fallbacks=0,
                        infeasible=0,
                    ),
                    fallback_mask=np.zeros(3, dtype=bool),
                )
            )
            vehicles = []
            for i, vid in enumerate(STATION_IDS):
                is_held = held and vid == "a2"
                vehicles.append(
                    {
                        "id": vid,
                        "status": "overridden" if is_held else "flocking",
                        "action": "HOLD" if is_held else "NONE",
                        "mode": "BRAKE" if is_held else "GUIDED",
                        "armed": True,
                        "landed": False,
                        "link_ok": True,
                        "battery": 0.8 - 0.01 * i,
                        "pose_age_s": 0.03,
                        "position": [*position[i].tolist(), 2.0],
                        "velocity": [*velocity[i].tolist(), 0.0],
                        "setpoints_sent": 10 * k,
                    }
                )
            log.write_event("/station/vehicles", {"t": t, "vehicles": vehicles}, t)
            if k == 9:  # t = 1.0 s
                log.write_event(
                    "/station/interlocks",
                    {
                        "vehicle": "a2",
                        "kind": "separation",
                        "action": "HOLD",
                        "detail": "0.70 m from a1 (min 0.80 m)",
                    },
                    t,
                )
                log.write_event("/station/mission", {"text": "operator hold a2"}, t)
    return path
