"""The operator interface of a running station (what the dashboard calls), against
simulated vehicles: step through the mission, pause, change the reference, hold one,
land one."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.snapshot import StationSnapshot
from groundstation.runtime.station import FlightSummary, Station
from tests.runtime.conftest import make_mission, mission_data, sitl

pytestmark = pytest.mark.slow


def _until(
    station: Station, cond: Callable[[StationSnapshot], bool], timeout_s: float
) -> StationSnapshot:
    """Wait (bounded) until the station's snapshot satisfies ``cond``."""
    deadline = time.monotonic() + timeout_s
    seen = threading.Event()
    while time.monotonic() < deadline:
        snap = station.snapshot()
        if snap is not None and cond(snap):
            return snap
        seen.wait(0.05)  # snapshots come once a cycle; poll at twice that rate
    raise AssertionError(f"condition not met in {timeout_s} s; last: {station.snapshot()}")


def _speed(snap: StationSnapshot, vid: str) -> float:
    v = next(v for v in snap.vehicles if v.vehicle_id == vid)
    assert v.velocity_enu_mps is not None
    return float(np.linalg.norm(v.velocity_enu_mps[:2]))


def test_an_operator_steps_through_the_mission_and_acts_on_the_flock() -> None:
    mission = make_mission(mission_data())
    with sitl(mission) as proc, assemble_flight(mission, interactive=True) as assembled:
        station = assembled.station
        out: list[FlightSummary] = []
        flight = threading.Thread(target=lambda: out.append(station.fly()), daemon=True)
        flight.start()
        try:
            _until(station, lambda s: s.phase == "ready: connect", 10)
            for step in ("prearm", "arm", "takeoff", "flock"):
                station.proceed()
                _until(station, lambda s, step=step: s.phase == f"ready: {step}", 60)
            snap = _until(station, lambda s: all(v.status == "flocking" for v in s.vehicles), 5)
            # The operator takes their time: hovering at altitude while the station waits is
            # not a controller failure, however long it lasts.
            wait_s = 3.0 * mission.interlocks.controller_timeout_s
            snap = _until(station, lambda s: s.t_s > snap.t_s + wait_s, wait_s + 5)
            assert snap.phase == "ready: flock"
            assert all(v.status == "flocking" and v.action == "NONE" for v in snap.vehicles), [
                (e.vehicle_id, e.kind, e.detail) for e in snap.events
            ]
            station.proceed()  # start flocking
            _until(station, lambda s: s.phase == "flock" and _speed(s, "v1") > 0.2, 20)

            station.pause()
            snap = _until(station, lambda s: s.phase == "paused", 5)
            ref_paused = snap.reference_position_m.copy()
            snap = _until(
                station, lambda s: max(_speed(s, v.vehicle_id) for v in s.vehicles) < 0.1, 15
            )
            np.testing.assert_allclose(snap.reference_position_m, ref_paused)  # it waited

            station.set_reference_velocity(np.array([0.0, 0.4]))
            station.resume()
            snap = _until(
                station, lambda s: s.phase == "flock" and s.reference_velocity_mps[1] > 0.3, 5
            )
            np.testing.assert_allclose(snap.reference_velocity_mps, [0.0, 0.4])

            station.hold("v2")
            snap = _until(
                station,
                lambda s: s.vehicles[1].status == "overridden" and _speed(s, "v2") < 0.1,
                15,
            )
            station.land("v3")
            snap = _until(station, lambda s: s.vehicles[2].landed and not s.vehicles[2].armed, 30)
            events = [(e.vehicle_id, e.kind, e.detail) for e in snap.events]
            assert snap.vehicles[0].status == "flocking", events
            assert snap.vehicles[3].status == "flocking", events
            with pytest.raises(ValueError):
                station.hold("v9")

            station.proceed()  # end flocking
            _until(station, lambda s: s.phase == "ready: land", 10)
            station.proceed()
            flight.join(60)
        finally:
            station.stop_requested.set()
            flight.join(60)
        state = proc.state()
    assert out and out[0].completed, out
    assert all(v["landed"] and not v["armed"] for v in state["vehicles"])
    assert out[0].separation_violations == 0
