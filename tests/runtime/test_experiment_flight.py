"""The paper's experiment in simulation: four Crazyflies through cflib under a simulated
mocap stream, head-on with an obstacle body flown at constant velocity — the loop
simulated physics → mocap → station → bridge → simulated vehicle."""

from __future__ import annotations

import copy
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.log.mcap_log import read_flight_log
from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import ExperimentProcess
from groundstation.runtime.station import FlightSummary, Station
from tests.runtime.conftest import ROOT, free_ports

pytestmark = pytest.mark.slow


def experiment(flock_s: float = 25.0) -> Mission:
    data = tomllib.loads((ROOT / "examples" / "experiment-cf.toml").read_text())
    base = free_ports(len(data["vehicles"]) + 1)
    for i, v in enumerate(data["vehicles"]):
        v["address"] = f"udp://127.0.0.1:{base + i}"
    data["mocap"]["address"] = f"127.0.0.1:{base + len(data['vehicles'])}"
    for step in data["sequence"]:
        if step["action"] == "flock":
            step["duration_s"] = flock_s
    return mission_from_mapping(copy.deepcopy(data), "<test experiment>")


def _flocked_for(station: Station, seconds: float, timeout_s: float = 60.0) -> None:
    """Wait (bounded) until the station has flocked ``seconds`` of its own clock."""
    start: list[float] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snap = station.snapshot()
        if snap is not None and snap.phase == "flock":
            start.append(start[0] if start else snap.t_s)
            if snap.t_s >= start[0] + seconds:
                return
        threading.Event().wait(0.05)
    raise AssertionError(f"never flocked {seconds} s (in {timeout_s} s)")


def fly_experiment(
    mission: Mission,
    log_path: Path | None = None,
    inject: Callable[[ExperimentProcess, Station], None] | None = None,
) -> tuple[FlightSummary, dict[str, Any]]:
    """Fly the experiment; ``inject`` once the station has flocked 3 s."""
    with ExperimentProcess(mission) as rig:
        lines: list[str] = []
        out: list[FlightSummary] = []
        with assemble_flight(mission, sim=rig, log_path=log_path, progress=lines.append) as f:
            station = f.station
            flight = threading.Thread(target=lambda: out.append(station.fly()), daemon=True)
            try:
                flight.start()
                for _ in range(600):  # bounded: 60 s
                    if station.phases["flock"].wait(0.1) or not flight.is_alive():
                        break
                flight.join(0.0)
                assert station.phases["flock"].is_set(), (
                    f"never started flocking: {out[0].reason if out else 'still running'}; "
                    + " | ".join(lines[-12:])
                )
                # The flight sets the obstacle moving as the flock starts (x_o(0), Sec. VII).
                if inject is not None:
                    _flocked_for(station, 3.0)  # into the flight, on the station's clock
                    inject(rig, station)
                flight.join(120.0)
            finally:
                station.stop_requested.set()
                flight.join(60.0)
        state = rig.state()
    assert out, "the flight did not end"
    return out[0], state


def _min_distances(summary: FlightSummary, state: dict[str, Any]) -> None:
    r_n = 0.25
    assert summary.separation_violations == 0
    assert summary.min_separation_m >= r_n - 0.1  # r_n − α of (14), α = 0.1 m here
    assert summary.min_obstacle_distance_m >= r_n - 0.1
    # In truth too, between every two airborne Crazyflies, flocking or not (a lost
    # one the station no longer measures included).
    closest = state["closest"]
    assert closest["distance_m"] >= r_n - 0.1, closest


def _bad_frames(rig: ExperimentProcess, station: Station) -> None:
    """NaN frames of one body, then two bodies' names swapped: each rejected by the
    tracker, the flight going on as if they never came."""
    rig.command("mocap-nan cf2 20")
    rig.command("mocap-swap cf1 cf2 20")


def test_the_experiment_flies_through_bad_mocap_frames_and_its_log_gives_figs_11_to_14(
    tmp_path: Path,
) -> None:
    mission = experiment()
    summary, state = fly_experiment(mission, tmp_path / "experiment.mcap", inject=_bad_frames)
    assert summary.completed, summary.reason
    assert all(v.took_off for v in summary.vehicles)
    for cf in state["crazyflies"]:
        assert cf["landed"] and not cf["armed"], cf
    _others_fine(summary, state, "none")  # the bad frames changed nothing
    ob = state["obstacle"]
    assert ob["moving"] and ob["position_m"][0] < 4.5 - 1.0  # it flew head-on through
    log = read_flight_log(tmp_path / "experiment.mcap")
    # The tracked obstacle in the log moved like the body (not the mission's prediction).
    flocking = np.flatnonzero(log.iterations >= 1)
    assert flocking.size > 0
    logged = log.obstacle_position_m[flocking, 0, 0]
    assert logged[0] - logged[-1] > 1.0, logged  # head-on: west, towards the flock
    from groundstation.plots import plot_experiment

    paths = plot_experiment(log, tmp_path / "figs")
    names = {p.name for p in paths}
    for fig in ("fig11", "fig12", "fig13", "fig14"):
        assert any(fig in n for n in names), names
    assert all(p.stat().st_size > 5000 for p in paths)


def _cf(state: dict[str, Any], name: str) -> dict[str, Any]:
    return next(c for c in state["crazyflies"] if c["name"] == name)


def _others_fine(summary: FlightSummary, state: dict[str, Any], *faulty: str) -> None:
    _min_distances(summary, state)
    for v in summary.vehicles:
        if v.vehicle_id not in faulty:
            events = [(e.vehicle_id, e.kind, e.detail) for e in summary.events]
            assert v.took_off and v.action == "NONE", (v, events)
            assert _cf(state, v.vehicle_id)["landed"]


def _dropout_and_cut(rig: ExperimentProcess, station: Station) -> None:
    rig.command("mocap-dropout cf2 inf")  # its body is no longer seen
    rig.command("cut cf3")  # its radio link is lost


def test_a_mocap_dropout_lands_one_and_a_lost_link_stops_another_by_its_watchdog() -> None:
    summary, state = fly_experiment(experiment(12.0), inject=_dropout_and_cut)
    _others_fine(summary, state, "cf2", "cf3")
    assert "pose_loss" in {e.kind for e in summary.events if e.vehicle_id == "cf2"}
    assert _cf(state, "cf2")["landed"] and not _cf(state, "cf2")["armed"]
    assert "link_loss" in {e.kind for e in summary.events if e.vehicle_id == "cf3"}
    cf3 = _cf(state, "cf3")
    assert not cf3["motors_on"] and not cf3["flying"]  # the firmware watchdog stopped it
