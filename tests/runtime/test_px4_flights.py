"""A mission flown against the simulated autopilot's PX4 personality (a separate process).

PX4 ends its takeoff in AUTO.LOITER, where it ignores the station's setpoints; the
station must ask for OFFBOARD again (with its setpoints streaming), and every cycle
check that each vehicle it steers obeys. A station that did neither flew a "completed"
flight of vehicles that never moved (issue 14).

The station's reactions around PX4's modes (its takeoff accepted short of the height,
AUTO.TAKEOFF at height, a vehicle switched out of OFFBOARD mid-flock) are flown in
simulated time: tests/runtime/test_flight_faults.py.
"""

from __future__ import annotations

from typing import Any

import pytest

from groundstation.runtime.station import FlightSummary
from tests.runtime.conftest import fly, make_mission, mission_data, sitl

pytestmark = pytest.mark.slow


def _px4_mission(flock_s: float) -> dict[str, Any]:
    data = mission_data("sitl-4.toml", flock_s=flock_s)
    for v in data["vehicles"]:
        v["autopilot"] = "px4"
    return data


def _flown_the_flock(summary: FlightSummary) -> None:
    for v in summary.vehicles:
        assert v.took_off and v.landed and not v.armed, v
        assert v.flock_cycles > 0, v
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
    _flown_the_flock(summary)
    assert not [e for e in summary.events if e.kind == "control_mode"]
    starts = {int(spec.vehicle_id[1:]): spec.start_enu_m for spec in mission.vehicles}
    for v in state["vehicles"]:
        assert v["autopilot"] == "px4"
        assert v["counts"]["setpoints_accepted"] > 0  # OFFBOARD took them ...
        east = v["position_ned_m"][1] - starts[v["sysid"]][0]
        assert east > 1.0, v  # ... and they flew east with the reference (0.5 m/s)
        assert v["landed"] and not v["armed"]
    # The simulated PX4s report their homes 0.3 m above their EKF origins: the altitude
    # hold and the takeoff acceptance are relative to home, so this flew at all.
    assert any("all 4 vehicles at 2 m" in line for line in lines), lines
