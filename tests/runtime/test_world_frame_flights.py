"""One world frame for vehicles that each report about their own EKF origin, as met by a
user: missions flown through the project's simulated autopilots (each sets its EKF
origin where it stands when its estimator is ready, like ArduCopter and PX4)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    GeodeticPoint,
    enu_to_geodetic,
    geodetic_to_enu,
)
from groundstation.log.mcap_log import read_flight_log
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

pytestmark = pytest.mark.slow

STARTS = [(0.0, 0.0), (9.08, 0.0), (18.16, 0.0)]  # the three ArduCopters


def _three_in_a_row(flock_s: float = 1.0) -> dict[str, Any]:
    """Three vehicles 9.08 m apart, flocking ten control periods: long enough for the
    station to steer them in its world frame, which is what these flights are about."""
    data = mission_data("sitl-4.toml", flock_s=flock_s)
    data["vehicles"] = data["vehicles"][:3]
    for vehicle, start in zip(data["vehicles"], STARTS, strict=True):
        vehicle["start_m"] = list(start)
    data["obstacles"] = []
    data["reference"] = {"position_m": [9.08, 0.0], "velocity_mps": [0.0, 0.0]}
    return data


def _place(vehicle: dict[str, Any]) -> GeodeticPoint:
    lat, lon, alt = vehicle["ekf_origin"]
    return GeodeticPoint(lat, lon, alt)


def _first_positions(log_path: Path) -> np.ndarray:
    """(n, 2) where the station saw the vehicles in the world frame in its first cycle."""
    return np.asarray(read_flight_log(log_path).position_m[0, :, :2])


def test_vehicles_nine_metres_apart_each_about_its_own_origin_fly_nine_metres_apart(
    tmp_path: Path,
) -> None:
    """No [world] table: v1 anchors the world. v3 booted long ago 335 m away and kept
    that EKF origin (its LOCAL_POSITION_NED reads about (150, 318) m): it flies too."""
    old = enu_to_geodetic([-300.0, 150.0, 0.0], DEFAULT_WORLD_ORIGIN)
    mission = make_mission(_three_in_a_row())
    assert mission.world.anchor == "v1" and mission.world.origin is None
    old_arg = f"--ekf-origin=3:{old.latitude_deg:.9f},{old.longitude_deg:.9f},584"
    with sitl(mission, old_arg) as proc:
        station, summary = fly(mission, tmp_path / "flight.mcap")
        state = proc.state()["vehicles"]
    assert summary.completed, summary.reason
    assert all(v.took_off and v.flock_cycles > 0 for v in summary.vehicles)
    # Three frames: each vehicle's EKF origin is its own home, or the old one.
    origins = [geodetic_to_enu(_place(v), DEFAULT_WORLD_ORIGIN) for v in state]
    np.testing.assert_allclose(origins[0], [0.0, 0.0, 0.0], atol=0.02)
    np.testing.assert_allclose(origins[1], [9.08, 0.0, 0.0], atol=0.02)
    np.testing.assert_allclose(origins[2][:2], [-300.0, 150.0], atol=0.02)
    # ... one world: the anchor's EKF origin at its start_m, the others where they stand.
    assert station.world_origin is not None
    np.testing.assert_allclose(
        geodetic_to_enu(station.world_origin, DEFAULT_WORLD_ORIGIN), [0.0, 0.0, 0.0], atol=0.02
    )
    seen = _first_positions(tmp_path / "flight.mcap")
    np.testing.assert_allclose(seen, np.array(STARTS), atol=0.1)
    assert float(np.linalg.norm(seen[1] - seen[0])) == pytest.approx(9.08, abs=0.1)


def test_a_mission_with_a_geodetic_origin_flies_where_it_says(tmp_path: Path) -> None:
    data = _three_in_a_row()
    origin = GeodeticPoint(47.397742, 8.545594, 488.0)
    data["world"] = {"origin_lla": [47.397742, 8.545594, 488.0], "start_tolerance_m": 0.5}
    mission = make_mission(data)
    with sitl(mission) as proc:  # the simulator puts each home at origin + start_m
        station, summary = fly(mission, tmp_path / "flight.mcap")
        state = proc.state()["vehicles"]
    assert summary.completed, summary.reason
    assert all(v.took_off and v.flock_cycles > 0 for v in summary.vehicles)
    assert station.world_origin == origin
    for vehicle, start in zip(state, STARTS, strict=True):
        # Its own origin at its home, or the world's if the station shared it first.
        ekf = geodetic_to_enu(_place(vehicle), origin)
        assert np.allclose(ekf[:2], start, atol=0.02) or np.allclose(ekf[:2], 0.0, atol=0.02)
    np.testing.assert_allclose(_first_positions(tmp_path / "flight.mcap"), STARTS, atol=0.1)


def test_vehicles_that_booted_somewhere_else_are_refused_at_prearm() -> None:
    mission = make_mission(_three_in_a_row())
    # v2 stands 5 m north of where the mission expects it (its home is there).
    moved = "--positions-ned=0,0;5,9.08;0,18.16"
    with sitl(mission, moved) as proc:
        _, summary = fly(mission)
        state = proc.state()["vehicles"]
    assert not summary.completed
    assert not any(v.took_off for v in summary.vehicles)
    assert all(not v["armed"] for v in state)
    assert "pre-arm checks failed" in summary.reason
    assert (
        "v2: at (9.08, 5.00) m in the world frame, 5.00 m from where the mission expects it "
        "(9.08, 0.00) m (start_tolerance_m = 1 m)"
    ) in summary.reason, summary.reason
    assert "v1:" not in summary.reason and "v3:" not in summary.reason


def test_without_the_anchors_origin_there_is_no_world_frame_and_no_flight() -> None:
    data = _three_in_a_row()
    data["mission"]["ready_timeout_s"] = 3.0
    mission = make_mission(data)
    with sitl(mission, "--ready-after", "1000") as proc:  # no estimator, no origin
        _, summary = fly(mission)
        state = proc.state()["vehicles"]
    assert not summary.completed
    assert summary.reason.startswith("no world frame: v1, whose EKF origin anchors it"), (
        summary.reason
    )
    assert all(v["ekf_origin"] is None and not v["armed"] for v in state)
