"""The operator interface of a running station (what the dashboard calls), in simulated
time over the memory fleet: step through an interactive mission, wait at altitude before
flocking, pause, change the reference, hold one vehicle, land another.

The operator's calls are :class:`~groundstation.runtime.sequence.MissionSequence`'s, which
:class:`~groundstation.runtime.station.Station` delegates to; each is made from a thread of
its own, as the dashboard's are, and waits for the station thread to run it. The real
Station's operator controls are flown over UDP from the dashboard's keys in
tests/tui/test_station.py; pause, hold and land in the control cycle alone in
tests/runtime/test_cycle.py.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from groundstation.runtime.snapshot import StationSnapshot
from tests.runtime.cycle_rig import Rig, four_vehicles

FLIGHT_LIMIT_S = 600.0  # simulated: the whole scripted flight ends before this
QUEUED_TIMEOUT_S = 5.0  # real: an operator thread queues its call well within this


class _OperatorThreads:
    """The dashboard's side: each call on a thread of its own, like the dashboard's
    workers. :meth:`call` returns once the call is queued, so that it runs at the station
    thread's next cycle (deterministic in simulated time)."""

    def __init__(self, r: Rig) -> None:
        self._queued = threading.Event()
        self._threads: list[threading.Thread] = []
        self._futures: list[Any] = []
        self.errors: dict[str, Exception] = {}
        queue_call = r.operator.call

        def queued(*args: Any) -> Any:
            future = queue_call(*args)
            self._futures.append(future)
            self._queued.set()
            return future

        r.operator.call = queued  # type: ignore[method-assign,assignment]

    def call(self, name: str, method: Callable[..., object], *args: object) -> None:
        def run() -> None:
            try:
                method(*args)
            except Exception as e:  # handed to the test, as the dashboard shows it
                self.errors[name] = e

        self._queued.clear()
        thread = threading.Thread(target=run, name=f"operator: {name}", daemon=True)
        self._threads.append(thread)
        thread.start()
        if not self._queued.wait(QUEUED_TIMEOUT_S):
            raise AssertionError(f"{name} was not queued in {QUEUED_TIMEOUT_S} s")

    def idle(self) -> bool:
        """The station thread has run every call made so far."""
        return all(f.done() for f in self._futures)

    def join(self) -> None:
        """Wait (bounded) for every operator thread to have its answer."""
        for t in self._threads:
            t.join(QUEUED_TIMEOUT_S)
        assert not any(t.is_alive() for t in self._threads)


@dataclass
class _Step:
    """Once ``ready(snapshot)`` (within ``timeout_s`` of simulated time), ``act(snapshot)``."""

    name: str
    ready: Callable[[StationSnapshot], bool]
    act: Callable[[StationSnapshot], object]
    timeout_s: float


def _speed(snap: StationSnapshot, vid: str) -> float:
    v = next(v for v in snap.vehicles if v.vehicle_id == vid)
    assert v.velocity_enu_mps is not None
    return float(np.linalg.norm(v.velocity_enu_mps[:2]))


def _script(r: Rig, operator: _OperatorThreads, steps: list[_Step]) -> dict[str, Any]:
    """Play ``steps`` in order from the clock's watch hook (after every physics step, on
    the station thread); a step's condition is only tried once every earlier call has
    come back. A step not ready in its time, or the flight limit, stops the mission."""
    done: dict[str, Any] = {"steps": [], "late": None}
    since = r.clock()
    limit = since + FLIGHT_LIMIT_S

    def play(now: float) -> bool:
        nonlocal since
        if now > limit:
            done["late"] = "flight limit"
            r.cycle.stop.set()
            return True
        if len(done["steps"]) == len(steps):
            return False  # on to the flight limit, should the mission not end
        step = steps[len(done["steps"])]
        snap = r.records.snapshot()
        if snap is None or not operator.idle() or not step.ready(snap):
            if now > since + step.timeout_s:
                done["late"] = (step.name, snap)
                r.cycle.stop.set()
                return True
            return False
        step.act(snap)
        done["steps"].append(step.name)
        since = now
        return False

    r.clock.watch(play)
    return done


def test_an_operator_steps_through_the_mission_and_acts_on_the_flock() -> None:
    mission = four_vehicles()
    r = Rig.on_ground(mission, interactive=True)
    r.measure_truth()
    operator = _OperatorThreads(r)
    seq = r.sequence
    seen: dict[str, Any] = {}
    # The operator takes their time: hovering at altitude while the station waits is not
    # a controller failure, however long it lasts.
    wait_s = 3.0 * mission.interlocks.controller_timeout_s

    def phase(name: str) -> Callable[[StationSnapshot], bool]:
        return lambda s: s.phase == name

    def keep(key: str) -> Callable[[StationSnapshot], object]:
        return lambda s: seen.__setitem__(key, s)

    def flocking_since(s: StationSnapshot) -> bool:
        if all(v.status == "flocking" for v in s.vehicles):
            seen.setdefault("all flocking at", r.clock())
        return "all flocking at" in seen and r.clock() > seen["all flocking at"] + wait_s

    def paused(s: StationSnapshot) -> None:
        seen["reference paused"] = s.reference_position_m.copy()

    def resumed(s: StationSnapshot) -> None:
        seen["resumed"] = s
        operator.call("hold v2", seq.hold, "v2")

    def v3_landed(s: StationSnapshot) -> None:
        seen["v3 landed"] = s
        operator.call("hold v9", seq.hold, "v9")

    def stopped(s: StationSnapshot) -> None:
        seen["stopped"] = s
        operator.call("set_reference_velocity", seq.set_reference_velocity, np.array([0.0, 0.4]))

    steps = [
        _Step("ready: connect", phase("ready: connect"), lambda s: seq.proceed(), 10),
        _Step("ready: prearm", phase("ready: prearm"), lambda s: seq.proceed(), 60),
        _Step("ready: arm", phase("ready: arm"), lambda s: seq.proceed(), 60),
        _Step("ready: takeoff", phase("ready: takeoff"), lambda s: seq.proceed(), 60),
        _Step("ready: flock", phase("ready: flock"), lambda s: None, 60),
        _Step("waited", flocking_since, keep("waited"), 5 + wait_s),
        _Step("start flocking", lambda s: True, lambda s: seq.proceed(), 5),
        _Step(
            "flying",
            lambda s: s.phase == "flock" and _speed(s, "v1") > 0.2,
            lambda s: operator.call("pause", seq.pause),
            20,
        ),
        _Step("paused", phase("paused"), paused, 5),
        _Step(
            "stopped",
            lambda s: max(_speed(s, v.vehicle_id) for v in s.vehicles) < 0.1,
            stopped,
            15,
        ),
        _Step("reference set", lambda s: True, lambda s: operator.call("resume", seq.resume), 5),
        _Step(
            "resumed",
            lambda s: s.phase == "flock" and s.reference_velocity_mps[1] > 0.3,
            resumed,
            5,
        ),
        _Step(
            "v2 held",
            lambda s: s.vehicles[1].status == "overridden" and _speed(s, "v2") < 0.1,
            lambda s: operator.call("land v3", seq.land, "v3"),
            15,
        ),
        _Step(
            "v3 landed",
            lambda s: s.vehicles[2].landed and not s.vehicles[2].armed,
            v3_landed,
            30,
        ),
        _Step("end flocking", lambda s: True, lambda s: seq.proceed(), 5),
        _Step("ready: land", phase("ready: land"), lambda s: seq.proceed(), 10),
    ]
    done = _script(r, operator, steps)
    try:
        summary = seq.run()
        operator.join()
    finally:
        r.close()
    assert done["late"] is None, (done, r.lines)
    assert done["steps"] == [step.name for step in steps]

    waited = seen["waited"]
    assert waited.phase == "ready: flock"
    assert all(v.status == "flocking" and v.action == "NONE" for v in waited.vehicles), [
        (e.vehicle_id, e.kind, e.detail) for e in waited.events
    ]
    np.testing.assert_allclose(seen["stopped"].reference_position_m, seen["reference paused"])
    np.testing.assert_allclose(seen["resumed"].reference_velocity_mps, [0.0, 0.4])
    landed = seen["v3 landed"]
    events = [(e.vehicle_id, e.kind, e.detail) for e in landed.events]
    assert landed.vehicles[0].status == "flocking", events
    assert landed.vehicles[3].status == "flocking", events
    assert set(operator.errors) == {"hold v9"}, operator.errors
    with pytest.raises(ValueError, match="no vehicle 'v9'"):
        raise operator.errors["hold v9"]

    assert summary.completed, (summary.reason, r.lines)
    assert all(v.landed and not v.armed for v in r.vehicles.values())  # in truth
    assert summary.separation_violations == 0
    assert r.min_separation_m >= summary.separation_floor_m, r.min_separation_m
