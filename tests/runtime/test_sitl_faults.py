"""Faults in flight against simulated vehicles over UDP, where the real path is the
point: a link cut on the socket and restored, garbage and NaN MAVLink on the socket, a
controller process killed. Each ends in its defined safe state, with no collision,
while the station keeps flying the others.

The station's reactions that need no socket or process (a frozen pose stream, a drained
battery, a push toward the fence, a controller that raises, is late or stalls with the
rest, e-stop, kill) are flown in simulated time: tests/runtime/test_flight_faults.py and
test_cycle.py.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import SitlProcess
from groundstation.runtime.station import FlightSummary, Station
from groundstation.safety.monitors import Action
from tests.runtime.conftest import make_mission, mission_data, sitl

pytestmark = pytest.mark.slow

FAULTY = "v2"  # sysid 2


def _until(what: str, cond: Callable[[], bool], timeout_s: float = 30.0) -> None:
    """Wait (bounded) until ``cond()`` holds: an outcome, not a duration."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"never {what} (in {timeout_s} s)"
        threading.Event().wait(0.05)


def _flocked_for(station: Station, seconds: float) -> Callable[[], bool]:
    """Whether the station has flocked ``seconds`` of its own clock (from the first
    snapshot of the flock step seen)."""
    start: list[float] = []

    def flocked() -> bool:
        snap = station.snapshot()
        if snap is None or snap.phase != "flock":
            return False
        start.append(start[0] if start else snap.t_s)
        return snap.t_s >= start[0] + seconds

    return flocked


def _fly_with_fault(
    data: dict[str, Any],
    inject: Callable[[SitlProcess, Station], None] | None,
    **station_kwargs: Any,
) -> tuple[FlightSummary, dict[str, Any], Station]:
    """Fly the mission, call ``inject`` once it has flocked 2 s on the station's clock
    (settled into formation), return the summary."""
    mission = make_mission(data)
    with sitl(mission) as proc, assemble_flight(mission, **station_kwargs) as assembled:
        station = assembled.station
        result: list[FlightSummary] = []
        flight = threading.Thread(target=lambda: result.append(station.fly()), daemon=True)
        flight.start()
        try:
            assert station.phases["flock"].wait(60.0), "never started flocking"
            _until("flocked 2 s", _flocked_for(station, 2.0))
            if inject is not None:
                inject(proc, station)
        finally:
            flight.join(120.0)
        assert not flight.is_alive() and result, "the flight did not end"
        state = proc.state()
    return result[0], state, station


def _by_sysid(state: dict[str, Any], sysid: int) -> dict[str, Any]:
    return next(v for v in state["vehicles"] if v["sysid"] == sysid)


def _others_flew_and_landed(summary: FlightSummary, state: dict[str, Any]) -> None:
    assert summary.separation_violations == 0, summary.min_separation_m
    for v in summary.vehicles:
        if v.vehicle_id == FAULTY:
            continue
        assert v.took_off and v.action == "NONE", v
        sysid = int(v.vehicle_id[1:])
        sim = _by_sysid(state, sysid)
        assert sim["landed"] and not sim["armed"], sim


def _event_kinds(summary: FlightSummary, vehicle: str) -> set[str]:
    return {e.kind for e in summary.events if e.vehicle_id == vehicle}


def _faulty(summary: FlightSummary):
    return next(v for v in summary.vehicles if v.vehicle_id == FAULTY)


def test_a_vehicle_whose_link_is_cut_hovers_is_avoided_and_is_landed_once_it_is_back() -> None:
    data = mission_data(flock_s=9.0)
    seen: dict[str, Any] = {}

    def cut_and_restore(p: SitlProcess, s: Station) -> None:
        p.command("cut 2")
        _until("saw the link lost", lambda: "link_loss" in _kinds_now(s, FAULTY))
        # The autopilot's own GUID_TIMEOUT stops it: hovering in place, still in the air.
        _until("hovering", lambda: _hovering(p.state()), timeout_s=20.0)
        seen["cut"] = _by_sysid(p.state(), 2)
        p.command("restore 2")

    summary, state, _ = _fly_with_fault(data, cut_and_restore)
    _others_flew_and_landed(summary, state)
    assert "link_loss" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    assert not seen["cut"]["landed"] and seen["cut"]["armed"]
    sim = _by_sysid(state, 2)
    assert sim["landed"] and not sim["armed"]  # landed once its link was back


def _kinds_now(station: Station, vehicle: str) -> set[str]:
    """The interlocks of ``vehicle`` so far, from the station's published snapshot."""
    snap = station.snapshot()
    return set() if snap is None else {e.kind for e in snap.events if e.vehicle_id == vehicle}


def _hovering(state: dict[str, Any]) -> bool:
    sim = _by_sysid(state, 2)
    return bool(np.linalg.norm(sim["velocity_ned_mps"]) < 0.1)


def test_garbage_and_nan_mavlink_on_the_socket_change_nothing() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _ = _fly_with_fault(data, lambda p, s: p.command("garbage 2 200"))
    assert summary.completed
    _others_flew_and_landed(summary, state)
    assert _faulty(summary).action == "NONE"
    assert _by_sysid(state, 2)["landed"]


def _controller_processes() -> list[int]:
    """Process ids of this process's controller children (as ``ps`` would find them)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            stat = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if b"groundstation.runtime.shards" in cmd and int(stat[1]) == os.getpid():
            out.append(int(entry))
    return out


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the child through /proc")
def test_a_controller_process_killed_mid_flight_brakes_its_vehicles_only() -> None:
    data = mission_data(flock_s=9.0)
    data["mission"]["controller_processes"] = 2  # v2 and v4 (indices 1, 3) in the child
    killed: list[int] = []

    def crash(p: SitlProcess, s: Station) -> None:
        for pid in _controller_processes():
            os.kill(pid, signal.SIGKILL)  # what the kernel's OOM killer would do
            killed.append(pid)

    summary, state, _ = _fly_with_fault(data, crash)
    assert len(killed) == 1
    assert summary.controller_processes == 2
    assert summary.separation_violations == 0, summary.min_separation_m
    by_id = {v.vehicle_id: v for v in summary.vehicles}
    for vid in ("v2", "v4"):  # their controllers are gone: the defined safe state
        assert "controller_failure" in _event_kinds(summary, vid), summary.events
        assert by_id[vid].action == Action.BRAKE.name, by_id[vid]
    for vid in ("v1", "v3"):  # theirs run in the station: they flocked on
        assert by_id[vid].took_off and by_id[vid].action == "NONE", by_id[vid]
        assert not _event_kinds(summary, vid) - {"setpoint_clamped"}, summary.events
    for sysid in (1, 2, 3, 4):  # and every vehicle landed in the end
        sim = _by_sysid(state, sysid)
        assert sim["landed"] and not sim["armed"], sim
