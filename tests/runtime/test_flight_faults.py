"""Faults in flight, in simulated time: the whole mission flown over the memory fleet
(connect to landed), a fault injected 2 s into the flocking; each ends in its defined
safe state, with no collision in truth, while the station keeps flying the others.

These are the station's reactions that tests/runtime/test_sitl_faults.py once flew in
real time over UDP; what needs the real path (a UDP link cut, garbage on the socket, a
controller process killed) is still flown there.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from bridges.base import FlightMode
from groundstation.missions import Mission, mission_from_mapping
from groundstation.runtime.records import FlightSummary
from groundstation.safety.errors import KillRejected
from groundstation.safety.monitors import Action
from tests.runtime.cycle_rig import Rig, four_vehicles_data
from tests.runtime.memory_fleet import PX4_TAKEOFF_ACCEPT_M

FAULTY = "v2"  # index 1
INTO_FLOCK_S = 2.0  # the fault comes once the flock has settled into formation


def _mission(flock_s: float = 9.0, **edit: Any) -> Mission:
    data = four_vehicles_data(flock_s=flock_s)
    for key, value in edit.items():
        data[key] = value
    return mission_from_mapping(data, "<test>")


@pytest.fixture
def rig() -> Iterator[Callable[[Mission], Rig]]:
    made: list[Rig] = []

    def make(mission: Mission) -> Rig:
        r = Rig.on_ground(mission)
        r.measure_truth()
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _others_flew_and_landed(r: Rig, summary: FlightSummary) -> None:
    assert summary.separation_violations == 0, summary.min_separation_m
    assert r.min_separation_m >= summary.separation_floor_m, r.min_separation_m  # in truth
    for v in summary.vehicles:
        if v.vehicle_id == FAULTY:
            continue
        assert v.took_off and v.action == "NONE", (v, summary.events)
        truth = r.vehicles[v.vehicle_id]
        assert truth.landed and not truth.armed, v.vehicle_id


def _kinds(summary: FlightSummary, vehicle: str) -> set[str]:
    return {e.kind for e in summary.events if e.vehicle_id == vehicle}


def _faulty(summary: FlightSummary) -> Any:
    return next(v for v in summary.vehicles if v.vehicle_id == FAULTY)


def test_a_vehicle_whose_link_is_cut_is_left_hovering_and_avoided(rig: Any) -> None:
    r: Rig = rig(_mission())
    r.after_flocking(INTO_FLOCK_S, r.vehicles[FAULTY].cut_link)
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    assert "link_loss" in _kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name  # latched, for when it comes back
    truth = r.vehicles[FAULTY]
    # Its autopilot's GUID_TIMEOUT stopped it: hovering in place, still in the air.
    assert not truth.landed and truth.armed
    assert float(np.linalg.norm(truth.velocity_enu_mps)) < 0.1
    assert "land" not in truth.commands  # never heard


def test_a_vehicle_whose_link_comes_back_is_landed(rig: Any) -> None:
    r: Rig = rig(_mission())
    truth = r.vehicles[FAULTY]
    r.after_flocking(INTO_FLOCK_S, truth.cut_link)
    r.after_flocking(INTO_FLOCK_S + 3.0, truth.restore_link)  # past the link timeout
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    assert "link_loss" in _kinds(summary, FAULTY)
    assert truth.commands.count("land") == 1  # sent once it answered again
    assert truth.landed and not truth.armed
    assert r.fleet.vehicle(FAULTY).land_sent


def test_a_battery_drained_to_critical_lands_the_vehicle(rig: Any) -> None:
    r: Rig = rig(_mission())
    truth = r.vehicles[FAULTY]
    for v in r.vehicles.values():
        v.battery_fraction = 0.9
    r.after_flocking(INTO_FLOCK_S, lambda: setattr(truth, "battery_fraction", 0.10))
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    assert "battery_critical" in _kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    assert truth.landed and not truth.armed


def test_a_vehicle_pushed_toward_the_fence_is_stopped_before_it(rig: Any) -> None:
    data = four_vehicles_data(flock_s=9.0)
    data["geofence"]["min_m"][1] = -2.5  # the south wall, 2.5 m from v1 and v2
    r: Rig = rig(mission_from_mapping(data, "<test>"))
    truth = r.vehicles[FAULTY]
    r.after_flocking(INTO_FLOCK_S, lambda: truth.push_enu_mps2.__setitem__(1, -2.0))
    lowest = [np.inf]
    r.clock.watch(lambda _now: lowest.__setitem__(0, min(lowest[0], truth.position_enu_m[1])))
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    assert "geofence" in _kinds(summary, FAULTY)
    assert _faulty(summary).action in (Action.BRAKE.name, Action.LAND.name)
    assert lowest[0] > -2.5 - 1.0, lowest  # stopped at (or just past) the wall
    assert truth.landed and not truth.armed


def test_a_controller_late_for_a_few_steps_flies_its_vehicle_on_its_last_plan(rig: Any) -> None:
    r: Rig = rig(_mission())
    late_from: list[int] = []

    def stall() -> None:
        r.dmpc.late = {1}
        late_from.append(r.dmpc.steps)

    def recover(_now: float) -> bool:
        if late_from and r.dmpc.steps >= late_from[0] + 3:
            r.dmpc.late = set()
            return True
        return False

    r.after_flocking(INTO_FLOCK_S, stall)
    r.clock.watch(recover)
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    faulty = _faulty(summary)
    # Three steps without its result, each flown on its shifted plan (33) ...
    assert faulty.late_plan_steps == 3, faulty
    # ... shorter than controller_timeout_s: no interlock, it flocked on and landed.
    assert faulty.action == "NONE" and "controller_failure" not in _kinds(summary, FAULTY)
    assert r.vehicles[FAULTY].landed and not r.vehicles[FAULTY].armed


def test_a_flock_whose_controllers_all_stall_stops_together_in_formation(rig: Any) -> None:
    r: Rig = rig(_mission())
    seen: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def truth_xy() -> tuple[np.ndarray, np.ndarray]:
        p = np.array([v.position_enu_m[:2] for v in r.vehicles.values()])
        vel = np.array([v.velocity_enu_mps[:2] for v in r.vehicles.values()])
        return p, vel

    def watch(_now: float) -> bool:
        if "braking" not in seen:
            if all(r.supervisor.action(vid) == Action.BRAKE for vid in r.vehicles):
                seen["braking"] = truth_xy()
            return False
        p, vel = truth_xy()
        if np.linalg.norm(vel, axis=1).max() < 0.05:
            seen["rest"] = (p, vel)
            return True
        return False

    r.after_flocking(INTO_FLOCK_S, lambda: setattr(r.dmpc, "late", {0, 1, 2, 3}))
    r.clock.watch(watch)
    summary = r.sequence.run()
    assert "braking" in seen and "rest" in seen, seen.keys()
    assert summary.separation_violations == 0, summary.min_separation_m
    assert r.min_separation_m >= summary.separation_floor_m, r.min_separation_m
    for v in summary.vehicles:
        assert "controller_failure" in _kinds(summary, v.vehicle_id)
        assert v.action == Action.BRAKE.name
        truth = r.vehicles[v.vehicle_id]
        assert truth.landed and not truth.armed  # braked, then landed
    # On the common clock of the stop, each pair's distance changes by at most what
    # flying on at their relative velocity for T/2 would change it (plus tracking).
    flock = r.mission.flock
    half_t = 0.5 * flock.max_speed_mps / flock.max_accel_mps2
    (p0, v0), (p1, _) = seen["braking"], seen["rest"]
    for i in range(len(p0)):
        travel = float(np.linalg.norm(p1[i] - p0[i]))
        assert travel <= np.linalg.norm(v0[i]) * half_t + 0.15, (i, travel)
        for j in range(i):
            change = abs(np.linalg.norm(p1[i] - p1[j]) - np.linalg.norm(p0[i] - p0[j]))
            assert change <= np.linalg.norm(v0[i] - v0[j]) * half_t + 0.15, (i, j, change)


def test_an_emergency_stop_of_one_vehicle_lands_it_and_the_others_fly_on(rig: Any) -> None:
    r: Rig = rig(_mission())
    # As Station.request_estop does from the dashboard's thread: through the queue.
    r.after_flocking(INTO_FLOCK_S, lambda: r.operator.call(r.cycle.estop, FAULTY))
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    assert "estop" in _kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    truth = r.vehicles[FAULTY]
    assert truth.landed and not truth.armed and truth.commands.count("land") == 1


def test_a_kill_needs_its_confirmation_then_stops_the_motors_in_flight(rig: Any) -> None:
    r: Rig = rig(_mission())
    truth = r.vehicles[FAULTY]
    calls: dict[str, Any] = {}

    def operator(_now: float) -> bool:
        """The operator's two steps, each through the queue, the second once the token
        is back (the station thread answers at its next cycle)."""
        if r.cycle.flock_start_s is None or _now < r.cycle.flock_start_s + INTO_FLOCK_S:
            return False
        if "request" not in calls:
            calls["request"] = r.operator.call(r.cycle.request_kill, FAULTY)
        elif "wrong" not in calls and calls["request"].done():
            calls["wrong"] = r.operator.call(r.cycle.confirm_kill, "not-the-token")
        elif "right" not in calls and "wrong" in calls and calls["wrong"].done():
            calls["before"] = (truth.armed, truth.landed, truth.commands.copy())
            calls["right"] = r.operator.call(r.cycle.confirm_kill, calls["request"].result())
            return True
        return False

    r.clock.watch(operator)
    summary = r.sequence.run()
    _others_flew_and_landed(r, summary)
    with pytest.raises(KillRejected):
        calls["wrong"].result(timeout=0)
    armed, landed, commands = calls["before"]
    assert armed and not landed and "kill" not in commands  # nothing until confirmed
    calls["right"].result(timeout=0)
    assert "kill" in _kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.KILL.name
    assert not truth.armed and truth.landed and truth.commands.count("kill") == 1


# ---------------------------------------------------------------------- PX4's takeoff


def _px4(flock_s: float, **mission: Any) -> Mission:
    data = four_vehicles_data(flock_s=flock_s)
    for v in data["vehicles"]:
        v["autopilot"] = "px4"
    data["mission"].update(mission)
    return mission_from_mapping(data, "<test>")


def _after_takeoff(commands: list[str]) -> list[str]:
    return commands[commands.index("takeoff") + 1 :]


def test_a_vehicle_switched_out_of_offboard_mid_flock_is_a_fault_not_a_success(rig: Any) -> None:
    mission = _px4(flock_s=8.0)
    r: Rig = rig(mission)
    truth = r.vehicles[FAULTY]
    # Another ground station switches v2 to LOITER as the flock starts.
    r.after_flocking(0.0, lambda: truth.switch_mode(FlightMode.HOLD, "AUTO.LOITER"))
    summary = r.sequence.run()
    assert summary.completed  # the sequence ran ...
    assert not summary.clean  # ... but not as told
    (problem,) = summary.problems
    assert problem.startswith("v2 ")
    assert "in AUTO.LOITER, not in the mode that obeys setpoints" in problem
    events = [e for e in summary.events if e.kind == "control_mode"]
    assert [e.vehicle_id for e in events] == ["v2"]
    assert events[0].action.name == "BRAKE"
    v2 = _faulty(summary)
    assert v2.lost_control and v2.action == "BRAKE"
    for v in summary.vehicles:
        if v.vehicle_id != FAULTY:
            assert v.lost_control == "" and v.flock_cycles >= 0.95 * 8.0 / r.period_s, v
    assert any("interlock control_mode v2: BRAKE" in line for line in r.lines), r.lines
    # v2 was told nothing: it stayed in LOITER until the mission's landing.
    assert _after_takeoff(truth.commands) == ["mode guided", "land"]  # asked once, after it
    assert truth.mode is FlightMode.LAND
    assert all(v.landed and not v.armed for v in r.vehicles.values())
    assert summary.min_separation_m >= summary.separation_floor_m
    assert r.min_separation_m >= summary.separation_floor_m


def test_px4_takeoff_is_accepted_on_the_autopilots_word_short_of_the_height(rig: Any) -> None:
    """PX4 calls its takeoff done short of the target; the station takes that as up,
    asks for OFFBOARD a second later and climbs the rest on its altitude hold."""
    mission = _px4(flock_s=1.0)
    r: Rig = rig(mission)
    summary = r.sequence.run()
    assert summary.clean, (summary.reason, summary.problems)
    assert all(v.took_off for v in summary.vehicles)
    assert not [e for e in summary.events if e.kind == "control_mode"]
    assert any("all 4 vehicles at 2 m" in line for line in r.lines), r.lines
    ended = [line for line in r.lines if "takeoff ended in AUTO.LOITER at" in line]
    assert sorted(line.split(":")[0] for line in ended) == ["v1", "v2", "v3", "v4"]
    tolerance = mission.settings.takeoff_tolerance_m
    for line in ended:  # up by PX4's word, short of the station's own tolerance
        height = float(line.split(" at ")[1].split(" m above home")[0])
        assert 2.0 - PX4_TAKEOFF_ACCEPT_M - 0.2 <= height < 2.0 - tolerance, line
    for v in r.vehicles.values():
        assert _after_takeoff(v.commands) == ["mode guided", "land"] and v.landed and not v.armed


def test_a_vehicle_at_height_still_in_auto_takeoff_is_not_up_yet(rig: Any) -> None:
    """With a tolerance looser than PX4's own acceptance the height reads right while
    PX4 still flies AUTO.TAKEOFF: taken as up then, it would be steered in AUTO.TAKEOFF
    and trip control_mode. It is up once PX4 ends its takeoff in AUTO.LOITER."""
    r: Rig = rig(_px4(flock_s=2.0, takeoff_tolerance_m=1.0))  # PX4 hands over 0.6 m short
    summary = r.sequence.run()
    assert summary.clean, (summary.reason, summary.problems)
    assert not [e for e in summary.events if e.kind == "control_mode"]
    ended = [line for line in r.lines if "takeoff ended in AUTO.LOITER at" in line]
    assert len(ended) == 4, r.lines
