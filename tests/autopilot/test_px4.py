"""Real PX4 SITL (SIH): three vehicles at three homes flown by ``groundstation run`` from
connect to disarm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.geodesy import geodetic_to_enu
from groundstation.missions import load_mission
from groundstation.runtime.autopilot_sitl import (
    PrivateNetwork,
    read_positions,
    reported_flight,
    world_origin,
)
from tests.autopilot.conftest import (
    SPEED_TOLERANCE_MPS,
    demanding,
    floor_m,
    fly,
    last_reports,
    mission_file,
    require,
)

pytestmark = pytest.mark.autopilot


def test_three_px4_vehicles_at_three_homes_fly_from_connect_to_disarm(
    network: PrivateNetwork, tmp_path: Path
) -> None:
    require("px4")
    path = mission_file("px4-3.toml", tmp_path, flock_s=8.0, edit=demanding)
    mission = load_mission(path)
    fleet_dir = tmp_path / "fleet"
    flight = fly(
        network,
        str(path),
        "--sitl",
        "px4",
        f"--sitl-arg=--workdir={fleet_dir}",
        log=tmp_path / "flight.mcap",
    )
    assert flight.returncode == 0, flight.out + flight.err
    assert "flight test-px4-3: completed" in flight.out
    floor = floor_m(mission)
    separations = flight.flock_separations_m()
    assert separations.size >= 0.9 * 8.0 / mission.flock.sample_time_s
    assert separations.min() >= floor, (separations.min(), floor)
    # the vehicles flew the flock in OFFBOARD, not parked in AUTO.LOITER
    start, end = flight.flock_window()
    in_flock = [c for c in flight.cycles() if start + 1.0 <= c["wall_s"] < end]
    assert in_flock and all(v["mode"] == "OFFBOARD" for c in in_flock for v in c["vehicles"])
    workdirs = {
        v.vehicle_id: fleet_dir / f"{i}-{v.vehicle_id}" for i, v in enumerate(mission.vehicles)
    }
    reported = reported_flight(workdirs, world_origin(mission), start, end)
    distance, a, b, at = reported.closest()
    assert distance >= floor, f"{a} and {b} {distance:.2f} m apart at t = {at:.1f} s"
    v_max = mission.flock.max_speed_mps
    speeds = dict(zip(reported.vehicles, reported.speed_mps.round(3), strict=True))
    print(f"top speeds {speeds}, closest {distance:.2f} m, floor {floor:.2f} m")
    assert reported.top_speed_mps <= v_max + SPEED_TOLERANCE_MPS, speeds
    assert reported.top_speed_mps >= 0.85 * v_max, speeds
    phases = flight.phases()
    tolerance = mission.world.start_tolerance_m
    for spec in mission.vehicles:
        workdir = workdirs[spec.vehicle_id]
        last = last_reports(workdir)
        assert last["heartbeat"]["armed"] is False, (spec.vehicle_id, last["heartbeat"])
        assert last["landed"]["state"] == 1, (spec.vehicle_id, last["landed"])
        first = read_positions(workdir, phases["arm"], phases["takeoff"])[0]
        east_north = geodetic_to_enu(first.place, world_origin(mission))[:2]
        assert np.linalg.norm(east_north - spec.start_enu_m) < tolerance, east_north
