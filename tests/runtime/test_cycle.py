"""The control cycle stepped by hand in simulated time, over a fleet in memory.

Nothing here sleeps: the cycle's clock is a :class:`SimClock` that moves only when a test
advances it, the vehicles (double integrators with an autopilot's velocity loop) move
with it, and the flock controller runs Algorithm 1 synchronously. Each test checks what
an operator cares about: the flock flies to its reference, a vehicle the station can no
longer see or steer is stopped and kept clear of, the operator's calls take effect.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from groundstation.missions import Mission
from groundstation.runtime.fleet import Status
from groundstation.safety.monitors import Action
from tests.runtime.cycle_rig import Rig, four_vehicles


@pytest.fixture
def rig() -> Any:
    made: list[Rig] = []

    def make(mission: Mission | None = None) -> Rig:
        r = Rig.flocking(mission or four_vehicles())
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_the_flock_flies_to_its_reference_and_keeps_its_separation(rig: Any) -> None:
    r: Rig = rig(four_vehicles(position_m=[1.25, 5.0], velocity_mps=[0.0, 0.0]))
    start = float(np.linalg.norm(r.centroid_m() - [1.25, 5.0]))
    r.fly(150)  # 15 s
    end = float(np.linalg.norm(r.centroid_m() - [1.25, 5.0]))
    assert start > 3.5 and end < 0.5, (start, end)
    assert r.min_separation_m >= r.records.separation_floor_m, r.min_separation_m
    assert all(v.status == Status.FLOCKING for v in r.fleet)
    assert not {e.kind for e in r.supervisor.events()} - {"setpoint_clamped"}
    assert r.records.cycles == 150 and r.dmpc.steps == 150


def test_a_moving_reference_is_followed_at_its_speed(rig: Any) -> None:
    r: Rig = rig()  # sitl-4: from (1.25, 1.25) east at 0.5 m/s
    r.fly(120)
    reference = r.cycle.reference(r.clock()).position_m
    assert reference[0] == pytest.approx(1.25 + 0.5 * 11.9, abs=0.15)  # the first cycle starts it
    assert float(np.linalg.norm(r.centroid_m() - reference)) < 0.6
    assert r.min_separation_m >= r.records.separation_floor_m


def test_a_vehicle_whose_poses_stop_is_landed_and_the_others_keep_clear_of_it(rig: Any) -> None:
    r: Rig = rig()
    r.fly(20)
    r.vehicles["v2"].poses_stopped = True
    r.fly(80)
    v2 = r.fleet.vehicle("v2")
    assert "pose_loss" in r.kinds("v2")
    assert r.supervisor.action("v2") == Action.LAND
    assert r.vehicles["v2"].commands.count("land") == 1  # acknowledged once, not resent
    assert v2.land_sent and v2.status == Status.LANDED
    assert r.vehicles["v2"].landed and not r.vehicles["v2"].armed
    for vid in ("v1", "v3", "v4"):
        assert r.fleet.vehicle(vid).status == Status.FLOCKING
        assert r.supervisor.action(vid) == Action.NONE, r.supervisor.events()
    # While it came down where its poses stopped, the others kept clear of it.
    assert r.min_separation_m >= r.records.separation_floor_m, r.min_separation_m


def test_a_land_that_fails_is_reported_and_sent_again_once_the_vehicle_answers(
    rig: Any,
) -> None:
    r: Rig = rig()
    r.fly(10)
    r.vehicles["v3"].fail_commands["land"] = "no COMMAND_ACK"
    r.supervisor.estop(r.clock(), "v3")  # latched LAND, applied at the next cycle
    r.fly(3)
    v3 = r.fleet.vehicle("v3")
    assert v3.status == Status.LANDING and not v3.land_sent
    failures = [line for line in r.lines if line.startswith("v3: land failed")]
    assert failures and "no COMMAND_ACK" in failures[0], r.lines
    assert r.vehicles["v3"].commands.count("land") >= 2  # tried again while its link is up
    del r.vehicles["v3"].fail_commands["land"]
    r.fly(60)
    assert v3.land_sent and v3.status == Status.LANDED
    assert r.vehicles["v3"].landed


def test_a_controller_that_fails_brakes_its_vehicle_and_the_flock_flies_on(rig: Any) -> None:
    r: Rig = rig()
    r.fly(30)
    assert r.speed_mps("v4") > 0.2  # flying east with the reference
    r.dmpc.failing = {3}  # v4's controller raises from now on
    r.fly(60)
    assert "controller_failure" in r.kinds("v4")
    assert r.supervisor.action("v4") == Action.BRAKE
    v4 = r.fleet.vehicle("v4")
    assert v4.status == Status.OVERRIDDEN and v4.stop is not None
    # It flew the stop (v̄/ū long) and holds where the stop ends.
    assert r.speed_mps("v4") < 0.02
    end = r.vehicles["v4"].position_enu_m[:2]
    assert float(np.linalg.norm(end - v4.stop.end_m)) < 0.05, (end, v4.stop.end_m)
    for vid in ("v1", "v2", "v3"):
        assert r.supervisor.action(vid) == Action.NONE
        assert r.speed_mps(vid) > 0.2
    assert r.min_separation_m >= r.records.separation_floor_m, r.min_separation_m


def test_the_operator_holds_one_lands_another_and_pauses_through_the_queue(rig: Any) -> None:
    r: Rig = rig()
    r.fly(20)
    hold = r.operator.call(r.cycle.hold_one, "v2")
    assert not hold.done()  # it waits for the station thread's next cycle
    r.fly(1)
    assert hold.result(timeout=0) is None
    land = r.operator.call(r.cycle.land_some, "v3")
    wrong = r.operator.call(r.cycle.hold_one, "v9")
    r.fly(1)
    land.result(timeout=0)
    with pytest.raises(ValueError, match="no vehicle 'v9'"):
        wrong.result(timeout=0)
    r.fly(50)
    assert r.fleet.vehicle("v2").status == Status.OVERRIDDEN and r.speed_mps("v2") < 0.05
    assert r.fleet.vehicle("v3").status == Status.LANDED and r.vehicles["v3"].landed
    for vid in ("v1", "v4"):  # the rest flock on (v1 behind the held v2 must go round)
        assert r.fleet.vehicle(vid).status == Status.FLOCKING
        assert r.supervisor.action(vid) == Action.NONE
    assert r.speed_mps("v4") > 0.2

    r.operator.call(r.cycle.set_paused, True)
    r.fly(1)
    reference = r.cycle.reference(r.clock()).position_m.copy()
    r.fly(30)
    assert max(r.speed_mps(vid) for vid in ("v1", "v4")) < 0.05
    np.testing.assert_allclose(r.cycle.reference(r.clock()).position_m, reference)
    snap = r.records.snapshot()
    assert snap is not None and snap.phase == "paused"
    assert r.min_separation_m >= r.records.separation_floor_m


def test_the_schedule_runs_one_cycle_a_period_in_simulated_time(rig: Any) -> None:
    r: Rig = rig()
    start = r.clock()
    r.cycle.run(until=lambda now: now >= start + 3.0, control=True)
    assert 29 <= r.records.cycles <= 31
    assert r.records.figures.missed == 0  # the step takes no simulated time
    assert r.clock() == pytest.approx(start + 3.0, abs=r.period_s)


def test_a_stop_request_ends_the_cycles_but_not_a_landing(rig: Any) -> None:
    r: Rig = rig()
    r.cycle.stop.set()
    r.cycle.run(until=lambda now: False, control=True)
    assert r.records.cycles == 0
    start = r.clock()
    r.cycle.run(until=lambda now: now >= start + 0.95, control=False, stoppable=False)
    assert r.records.cycles == 10  # at 0, 0.1, ..., 0.9 s


def test_every_setpoint_sent_is_finite_and_within_the_limits(rig: Any) -> None:
    r: Rig = rig()
    sent = r.record_setpoints()
    r.fly(40)
    r.dmpc.failing = {0}  # and while v1 brakes
    r.fly(20)
    limits = r.mission.limits
    assert len(sent) >= 4 * 60 - 4
    for sp in sent:
        assert sp.is_finite()
        assert float(np.linalg.norm(sp.velocity_enu_mps[:2])) <= limits.max_speed_mps + 1e-9
        assert float(np.linalg.norm(sp.accel_enu_mps2[:2])) <= limits.max_accel_mps2 + 1e-9
        assert -limits.max_descent_mps <= sp.velocity_enu_mps[2] <= limits.max_climb_mps
