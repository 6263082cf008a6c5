"""The mission sequence flown in simulated time over a fleet in memory, and the
operator's queue between threads."""

from __future__ import annotations

import dataclasses
import threading

import pytest

from groundstation.runtime.fleet import Status
from groundstation.runtime.sequence import OperatorQueue
from tests.runtime.cycle_rig import Rig, four_vehicles


def test_the_whole_mission_flies_from_the_ground_and_lands_in_simulated_time() -> None:
    mission = four_vehicles()  # connect, prearm, arm, takeoff to 2 m, flock 30 s, land
    r = Rig.on_ground(mission)
    try:
        summary = r.sequence.run()
        assert summary.completed and summary.clean, (summary.reason, summary.problems, r.lines)
        assert all(event.is_set() for event in r.sequence.phases.values())
        assert r.sequence.world_origin is not None  # anchored on v1's EKF origin
        assert summary.flock_s == pytest.approx(30.0, abs=0.15)
        for v, vs in zip(r.fleet, summary.vehicles, strict=True):
            assert vs.took_off and vs.landed and not vs.armed and vs.status == "landed"
            assert (
                vs.action == "NONE" and vs.flock_cycles >= 0.95 * 30.0 / mission.flock.sample_time_s
            )
            assert r.vehicles[v.vid].position_enu_m[0] > 10.0  # flew east with the reference
        assert summary.separation_violations == 0
        assert summary.min_separation_m >= summary.separation_floor_m
        assert summary.missed_deadlines == 0  # a step takes no simulated time
    finally:
        r.close()


def test_every_setpoint_of_the_mission_goes_through_the_choke_point() -> None:
    # A steep altitude hold asks for more than the climb limit wherever a vehicle is 0.1 m
    # off its height: the hover sent when a takeoff ends and the one sent when the flock
    # step ends come from the sequence, not from a cycle, and must be clamped too.
    mission = dataclasses.replace(
        four_vehicles(), settings=dataclasses.replace(four_vehicles().settings, altitude_gain=30.0)
    )
    r = Rig.on_ground(mission)
    sent = r.record_setpoints()
    try:
        summary = r.sequence.run()
        assert summary.completed, (summary.reason, r.lines)
    finally:
        r.close()
    limits = mission.limits
    assert len(sent) > 0.9 * 4 * 30.0 / mission.flock.sample_time_s
    assert max(sp.velocity_enu_mps[2] for sp in sent) == pytest.approx(limits.max_climb_mps)
    for sp in sent:
        assert sp.is_finite()
        assert -limits.max_descent_mps <= sp.velocity_enu_mps[2] <= limits.max_climb_mps


def test_a_vehicle_still_in_the_air_when_the_landing_time_runs_out_is_a_problem() -> None:
    r = Rig.on_ground(four_vehicles())
    r.vehicles["v2"].fail_commands["land"] = "no COMMAND_ACK"  # refuses every land
    try:
        summary = r.sequence.run()
    finally:
        r.close()
    assert summary.completed  # every step ran ...
    assert not summary.clean  # ... but not every vehicle came down
    assert summary.problems == (
        "v2 had not landed and disarmed when the flight ended (armed, in the air)",
    )
    v2 = next(v for v in summary.vehicles if v.vehicle_id == "v2")
    assert v2.armed and not v2.landed
    assert all(v.landed and not v.armed for v in summary.vehicles if v.vehicle_id != "v2")


def test_a_vehicle_that_refuses_to_arm_aborts_the_mission_and_the_armed_ones_land() -> None:
    r = Rig.on_ground(four_vehicles())
    r.vehicles["v3"].fail_commands["arm"] = "PreArm: compass not calibrated"
    try:
        summary = r.sequence.run()
        assert not summary.completed
        assert summary.reason.startswith("arming failed: v3 (")
        assert "compass not calibrated" in summary.reason
        assert not any(v.took_off for v in summary.vehicles)
        for vid in ("v1", "v2", "v4"):  # armed, then landed (disarmed) by the end
            assert "land" in r.vehicles[vid].commands
            assert not r.vehicles[vid].armed
        assert r.fleet.vehicle("v3").status == Status.CONNECTED
        assert "takeoff" not in r.vehicles["v1"].commands
    finally:
        r.close()


def test_a_stop_request_before_a_step_ends_the_mission_there() -> None:
    r = Rig.on_ground(four_vehicles())
    r.cycle.stop.set()
    try:
        summary = r.sequence.run()
        assert not summary.completed and summary.reason == "stop requested"
        assert all(v.commands == [] for v in r.vehicles.values())  # nothing was asked
        assert not any(e.is_set() for e in r.sequence.phases.values())
    finally:
        r.close()


def test_an_operator_call_runs_on_the_thread_that_drains_the_queue() -> None:
    queue = OperatorQueue()
    ran_on: list[str] = []
    ok = queue.call(lambda: ran_on.append(threading.current_thread().name) or "done")
    failing = queue.call(lambda: {}["missing"])
    station = threading.Thread(target=queue.drain, name="station")
    station.start()
    station.join(5.0)
    assert ok.result(timeout=5.0) == "done" and ran_on == ["station"]
    with pytest.raises(KeyError):
        failing.result(timeout=5.0)
    queue.drain()  # nothing left: runs nothing
    assert ran_on == ["station"]
