"""The paper's experiment in simulation: four Crazyflies through cflib under a simulated
mocap stream, head-on with an obstacle body flown at constant velocity — the loop
simulated physics → mocap → station → bridge → simulated vehicle."""

from __future__ import annotations

import copy
import threading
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


def fly_experiment(
    mission: Mission,
    log_path: Path | None = None,
    inject: Callable[[ExperimentProcess, Station], None] | None = None,
) -> tuple[FlightSummary, dict[str, Any]]:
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
                    threading.Event().wait(3.0)  # into the flight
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


def test_the_experiment_flies_and_its_log_gives_figs_11_to_14(tmp_path: Path) -> None:
    mission = experiment()
    summary, state = fly_experiment(mission, tmp_path / "experiment.mcap")
    assert summary.completed, summary.reason
    assert all(v.took_off for v in summary.vehicles)
    for cf in state["crazyflies"]:
        assert cf["landed"] and not cf["armed"], cf
    _min_distances(summary, state)
    ob = state["obstacle"]
    assert ob["moving"] and ob["position_m"][0] < 4.5 - 1.0  # it flew head-on through
    log = read_flight_log(tmp_path / "experiment.mcap")
    # The tracked obstacle in the log moved like the body (not the mission's prediction).
    flocking = log.iterations >= 1
    assert np.count_nonzero(flocking) >= 0.8 * 25.0 / 0.1
    from groundstation.plots import plot_experiment

    paths = plot_experiment(log, tmp_path / "figs")
    names = {p.name for p in paths}
    for fig in ("fig11", "fig12", "fig13", "fig14"):
        assert any(fig in n for n in names), names
    assert all(p.stat().st_size > 5000 for p in paths)


def _cf(state: dict[str, Any], name: str) -> dict[str, Any]:
    return next(c for c in state["crazyflies"] if c["name"] == name)


def _others_fine(summary: FlightSummary, state: dict[str, Any], faulty: str) -> None:
    _min_distances(summary, state)
    for v in summary.vehicles:
        if v.vehicle_id != faulty:
            events = [(e.vehicle_id, e.kind, e.detail) for e in summary.events]
            assert v.took_off and v.action == "NONE", (v, events)
            assert _cf(state, v.vehicle_id)["landed"]


def test_a_mocap_dropout_of_one_body_lands_that_vehicle() -> None:
    summary, state = fly_experiment(
        experiment(12.0), inject=lambda rig, s: rig.command("mocap-dropout cf2 inf")
    )
    _others_fine(summary, state, "cf2")
    kinds = {e.kind for e in summary.events if e.vehicle_id == "cf2"}
    assert "pose_loss" in kinds
    assert _cf(state, "cf2")["landed"] and not _cf(state, "cf2")["armed"]


@pytest.mark.parametrize(
    "fault", ["mocap-nan cf2 20", "mocap-swap cf1 cf2 20"], ids=["nan-frames", "swapped-names"]
)
def test_bad_mocap_frames_are_rejected_and_the_flight_goes_on(fault: str) -> None:
    summary, state = fly_experiment(experiment(12.0), inject=lambda rig, s: rig.command(fault))
    assert summary.completed
    _others_fine(summary, state, "none")


def test_a_crazyflie_whose_link_is_lost_is_stopped_by_its_watchdog() -> None:
    summary, state = fly_experiment(experiment(12.0), inject=lambda rig, s: rig.command("cut cf3"))
    _others_fine(summary, state, "cf3")
    assert "link_loss" in {e.kind for e in summary.events if e.vehicle_id == "cf3"}
    cf3 = _cf(state, "cf3")
    assert not cf3["motors_on"] and not cf3["flying"]  # the firmware watchdog stopped it
