"""Missions flown against the simulated autopilot's PX4 personality (a separate process).

PX4 ends its takeoff in AUTO.LOITER, where it ignores the station's setpoints; the
station must ask for OFFBOARD again (with its setpoints streaming), and every cycle
check that each vehicle it steers obeys. A station that did neither flew a "completed"
flight of vehicles that never moved (issue 14).
"""

from __future__ import annotations

import threading
from typing import Any

import pytest

from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.station import FlightSummary
from sim.mavlink_vehicle import PX4_TAKEOFF_ACCEPT_M
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

pytestmark = pytest.mark.slow


def _px4_mission(flock_s: float) -> dict[str, Any]:
    data = mission_data("sitl-4.toml", flock_s=flock_s)
    for v in data["vehicles"]:
        v["autopilot"] = "px4"
    return data


def _flown_the_flock(summary: FlightSummary, cycles: int) -> None:
    for v in summary.vehicles:
        assert v.took_off and v.landed and not v.armed, v
        assert v.flock_cycles >= cycles, v
        assert v.lost_control == "", v


def test_px4_vehicles_are_put_back_into_offboard_after_their_takeoff_and_flock(
    lines: list[str],
) -> None:
    data = _px4_mission(flock_s=6.0)
    mission = make_mission(data)
    with sitl(mission) as proc:
        _, summary = fly(mission, progress=lines.append)
        state = proc.state()
    assert summary.clean, (summary.reason, summary.problems)
    assert summary.problems == ()
    flock_cycles = 6.0 / mission.flock.sample_time_s
    _flown_the_flock(summary, round(0.8 * flock_cycles))
    assert not [e for e in summary.events if e.kind == "control_mode"]
    for v in state["vehicles"]:
        assert v["autopilot"] == "px4"
        assert v["counts"]["setpoints_accepted"] > 0.8 * 20 * 6.0  # OFFBOARD took them
        assert v["landed"] and not v["armed"]
    # The simulated PX4s report their homes 0.3 m above their EKF origins: the altitude
    # hold and the takeoff acceptance are relative to home, so this flew at all.
    assert any("all 4 vehicles at 2 m" in line for line in lines), lines


def test_a_vehicle_switched_out_of_offboard_mid_flock_is_a_fault_not_a_success(
    lines: list[str],
) -> None:
    data = _px4_mission(flock_s=8.0)
    mission = make_mission(data)
    with sitl(mission) as proc, assemble_flight(mission, progress=lines.append) as flight:
        station = flight.station

        def pilot_takes_over() -> None:  # another ground station switches v2 to LOITER
            if station.phases["flock"].wait(timeout=120.0):
                proc.command("mode 2 AUTO.LOITER")

        switcher = threading.Thread(target=pilot_takes_over, daemon=True)
        switcher.start()
        summary = station.fly()
        switcher.join(timeout=5.0)
        state = proc.state()
    assert summary.completed  # the sequence ran ...
    assert not summary.clean  # ... but not as told
    (problem,) = summary.problems
    assert problem.startswith("v2 ")
    assert "in AUTO.LOITER, not in the mode that obeys setpoints" in problem
    events = [e for e in summary.events if e.kind == "control_mode"]
    assert [e.vehicle_id for e in events] == ["v2"]
    assert events[0].action.name == "BRAKE"
    v2 = next(v for v in summary.vehicles if v.vehicle_id == "v2")
    assert v2.lost_control and v2.action == "BRAKE"
    others = [v for v in summary.vehicles if v.vehicle_id != "v2"]
    for v in others:
        assert v.lost_control == "" and v.flock_cycles > 0.8 * 8.0 / mission.flock.sample_time_s
    assert any("interlock control_mode v2: BRAKE" in line for line in lines), lines
    # v2 was told nothing: it stayed where the other station put it until the landing.
    modes = {v["sysid"]: v["mode_name"] for v in state["vehicles"]}
    assert modes[2] == "AUTO.LAND"  # the mission's landing still brought it down
    assert all(v["landed"] and not v["armed"] for v in state["vehicles"])
    assert summary.min_separation_m >= summary.separation_floor_m


def test_takeoff_counts_from_home_with_the_autopilots_own_acceptance(lines: list[str]) -> None:
    """PX4 calls its takeoff done short of the target; the station takes that as up,
    asks for OFFBOARD a second later and climbs the rest on its altitude hold."""
    data = _px4_mission(flock_s=1.0)
    data["sequence"] = [
        {"action": "connect"},
        {"action": "prearm"},
        {"action": "arm"},
        {"action": "takeoff", "altitude_m": 3.0},
        {"action": "land"},
    ]
    mission = make_mission(data)
    with sitl(mission), assemble_flight(mission, progress=lines.append) as flight:
        summary = flight.fly()
    assert summary.clean, (summary.reason, summary.problems)
    assert all(v.took_off for v in summary.vehicles)
    assert any("all 4 vehicles at 3 m" in line for line in lines), lines
    ended = [line for line in lines if "takeoff ended in AUTO.LOITER at" in line]
    assert sorted(line.split(":")[0] for line in ended) == ["v1", "v2", "v3", "v4"]
    tolerance = mission.settings.takeoff_tolerance_m
    for line in ended:  # up by PX4's word, short of the station's own tolerance
        height = float(line.split(" at ")[1].split(" m above home")[0])
        assert 3.0 - PX4_TAKEOFF_ACCEPT_M - 0.2 <= height < 3.0 - tolerance, line


def test_a_vehicle_at_height_still_in_auto_takeoff_is_not_up_yet(lines: list[str]) -> None:
    """With a tolerance looser than PX4's own acceptance, the height reads right while
    PX4 still flies AUTO.TAKEOFF (measured on real PX4, its home and its estimate
    disagreeing): taken as up then, it would be steered in AUTO.TAKEOFF and trip
    control_mode. It is up once PX4 ends its takeoff in AUTO.LOITER."""
    data = _px4_mission(flock_s=2.0)
    data["mission"]["takeoff_tolerance_m"] = 1.0  # PX4 hands over 0.6 m short
    mission = make_mission(data)
    with sitl(mission):
        _, summary = fly(mission, progress=lines.append)
    assert summary.clean, (summary.reason, summary.problems)
    assert not [e for e in summary.events if e.kind == "control_mode"]
    ended = [line for line in lines if "takeoff ended in AUTO.LOITER at" in line]
    assert len(ended) == 4, lines
