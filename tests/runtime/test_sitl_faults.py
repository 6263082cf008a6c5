"""Faults in flight against simulated vehicles: each ends in its defined safe state, with
no collision, while the station keeps flying the others."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.control.admm import LocalController
from groundstation.runtime.flight import assemble_flight
from groundstation.runtime.sitl import SitlProcess
from groundstation.runtime.station import FlightSummary, Station
from groundstation.safety.monitors import Action
from tests.runtime.conftest import controllers_as, make_mission, mission_data, sitl

pytestmark = pytest.mark.slow

FAULTY = "v2"  # sysid 2


def _fly_with_fault(
    data: dict[str, Any],
    inject: Callable[[SitlProcess, Station], None] | None,
    **station_kwargs: Any,
) -> tuple[FlightSummary, dict[str, Any], Station]:
    """Fly the mission, call ``inject`` 2 s into the flocking, return the summary."""
    mission = make_mission(data)
    with sitl(mission) as proc, assemble_flight(mission, **station_kwargs) as assembled:
        station = assembled.station
        result: list[FlightSummary] = []
        flight = threading.Thread(target=lambda: result.append(station.fly()), daemon=True)
        flight.start()
        try:
            assert station.phases["flock"].wait(60.0), "never started flocking"
            threading.Event().wait(2.0)  # let the flock settle into formation first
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


def test_a_vehicle_whose_link_is_cut_is_left_hovering_and_avoided() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _station = _fly_with_fault(data, lambda p, s: p.command("cut 2"))
    _others_flew_and_landed(summary, state)
    assert "link_loss" in _event_kinds(summary, FAULTY)
    sim = _by_sysid(state, 2)
    # The autopilot's own GUID_TIMEOUT stopped it: hovering in place, still in the air.
    assert not sim["landed"] and np.linalg.norm(sim["velocity_ned_mps"]) < 0.1


def test_a_vehicle_whose_link_comes_back_is_landed() -> None:
    data = mission_data(flock_s=9.0)

    def cut_and_restore(p: SitlProcess, s: Station) -> None:
        p.command("cut 2")
        threading.Event().wait(3.0)  # long enough for the link-loss interlock
        p.command("restore 2")

    summary, state, _ = _fly_with_fault(data, cut_and_restore)
    _others_flew_and_landed(summary, state)
    sim = _by_sysid(state, 2)
    assert sim["landed"] and not sim["armed"]


def test_a_frozen_pose_stream_lands_the_vehicle() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _ = _fly_with_fault(data, lambda p, s: p.command("pose-off 2"))
    _others_flew_and_landed(summary, state)
    assert "pose_loss" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    sim = _by_sysid(state, 2)
    assert sim["landed"] and not sim["armed"]


def test_garbage_and_nan_mavlink_on_the_socket_change_nothing() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _ = _fly_with_fault(data, lambda p, s: p.command("garbage 2 200"))
    assert summary.completed
    _others_flew_and_landed(summary, state)
    assert _faulty(summary).action == "NONE"
    assert _by_sysid(state, 2)["landed"]


def test_a_battery_drained_to_critical_lands_the_vehicle() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _ = _fly_with_fault(data, lambda p, s: p.command("battery 2 0.10"))
    _others_flew_and_landed(summary, state)
    assert "battery_critical" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    assert _by_sysid(state, 2)["landed"]


def test_a_vehicle_pushed_toward_the_fence_is_stopped_before_it() -> None:
    data = mission_data(flock_s=9.0)
    data["geofence"]["min_m"][1] = -2.5  # the south wall, 2.5 m from v1 and v2
    # v2 stands at (2.5, 0); push it south (NED -north = ENU -y) harder than it can hold:
    # ū from the station, and about 0.4 ū more from its velocity loop, which the station's
    # velocity target asks for against a push the delay compensation does not foresee.
    summary, state, _ = _fly_with_fault(data, lambda p, s: p.command("push 2 -2.0 0 0"))
    _others_flew_and_landed(summary, state)
    assert "geofence" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action in (Action.BRAKE.name, Action.LAND.name)
    sim = _by_sysid(state, 2)
    assert sim["position_ned_m"][0] > -2.5 - 1.0  # stopped at (or just past) the wall


class _RaisesAfter(LocalController):
    calls = 0

    def solve(self):  # type: ignore[override]
        type(self).calls += 1
        if type(self).calls > 20:
            raise RuntimeError("injected controller fault")
        return super().solve()


def test_a_controller_thread_that_raises_brakes_its_vehicle() -> None:
    data = mission_data(flock_s=9.0)
    _RaisesAfter.calls = 0
    summary, state, _ = _fly_with_fault(data, None, controllers=controllers_as(_RaisesAfter, [1]))
    _others_flew_and_landed(summary, state)
    assert "controller_failure" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.BRAKE.name
    assert _by_sysid(state, 2)["landed"]  # braked, then landed with the others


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


class _Stalls(LocalController):
    """Solves 31-32 each take 150 ms, past the step's deadline (90 ms at T_s = 0.1 s)."""

    calls = 0

    def solve(self):  # type: ignore[override]
        type(self).calls += 1
        if 30 < type(self).calls <= 32:
            threading.Event().wait(0.15)
        return super().solve()


def test_a_controller_late_for_a_few_steps_flies_its_vehicle_on_its_last_plan() -> None:
    data = mission_data(flock_s=9.0)
    _Stalls.calls = 0
    summary, state, _ = _fly_with_fault(data, None, controllers=controllers_as(_Stalls, [1]))
    _others_flew_and_landed(summary, state)
    faulty = _faulty(summary)
    assert _Stalls.calls > 32  # the stall happened, and the controller came back
    assert faulty.late_plan_steps >= 3, faulty  # flown on its shifted plan meanwhile
    # Shorter than controller_timeout_s: no interlock, it flocked on and landed.
    assert faulty.action == "NONE" and "controller_failure" not in _event_kinds(summary, FAULTY)
    assert _by_sysid(state, 2)["landed"]


class _StallsWhenTold(LocalController):
    """Every solve takes 0.3 s, past every deadline, once ``stalled`` is set."""

    stalled = threading.Event()

    def solve(self):  # type: ignore[override]
        if type(self).stalled.is_set():
            threading.Event().wait(0.3)
        return super().solve()


def _xy(snap: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([v.position_enu_m[:2] for v in snap.vehicles])
    v = np.array([v.velocity_enu_mps[:2] for v in snap.vehicles])
    return p, v


def test_a_flock_whose_controllers_all_stall_stops_together_in_formation() -> None:
    data = mission_data(flock_s=9.0)
    _StallsWhenTold.stalled.clear()
    seen: dict[str, Any] = {}

    def stall_everyone(p: SitlProcess, s: Station) -> None:
        _StallsWhenTold.stalled.set()
        for _ in range(80):  # until every vehicle brakes (1 s controller timeout), <= 8 s
            snap = s.snapshot()
            if snap is not None and all(v.action == "BRAKE" for v in snap.vehicles):
                seen["braking"] = _xy(snap)
                break
            threading.Event().wait(0.1)
        for _ in range(50):  # until all are at rest, <= 5 s
            snap = s.snapshot()
            _, vel = _xy(snap)
            if np.linalg.norm(vel, axis=1).max() < 0.05:
                seen["rest"] = _xy(snap)
                break
            threading.Event().wait(0.1)

    try:
        everyone = controllers_as(_StallsWhenTold)
        summary, state, station = _fly_with_fault(data, stall_everyone, controllers=everyone)
    finally:
        _StallsWhenTold.stalled.clear()
    assert "braking" in seen and "rest" in seen, seen.keys()
    assert summary.separation_violations == 0, summary.min_separation_m
    for v in summary.vehicles:
        assert "controller_failure" in _event_kinds(summary, v.vehicle_id)
        assert v.action == Action.BRAKE.name
        assert _by_sysid(state, int(v.vehicle_id[1:]))["landed"]  # braked, then landed
    # On the common clock of the stop, each pair's distance changes by at most what
    # flying on at their relative velocity for T/2 would change it (plus tracking).
    half_t = 0.5 * station.mission.flock.max_speed_mps / station.mission.flock.max_accel_mps2
    (p0, v0), (p1, _) = seen["braking"], seen["rest"]
    for i in range(len(p0)):
        travel = float(np.linalg.norm(p1[i] - p0[i]))
        assert travel <= np.linalg.norm(v0[i]) * half_t + 0.15, (i, travel)
        for j in range(i):
            change = abs(np.linalg.norm(p1[i] - p1[j]) - np.linalg.norm(p0[i] - p0[j]))
            assert change <= np.linalg.norm(v0[i] - v0[j]) * half_t + 0.15, (i, j, change)


def test_an_emergency_stop_of_one_vehicle_lands_it_and_the_others_fly_on() -> None:
    data = mission_data(flock_s=9.0)
    summary, state, _ = _fly_with_fault(data, lambda p, s: s.request_estop(FAULTY))
    _others_flew_and_landed(summary, state)
    assert "estop" in _event_kinds(summary, FAULTY)
    assert _faulty(summary).action == Action.LAND.name
    assert _by_sysid(state, 2)["landed"] and not _by_sysid(state, 2)["armed"]


def test_a_kill_needs_its_confirmation_then_stops_the_motors_in_flight() -> None:
    from groundstation.safety.errors import KillRejected

    data = mission_data(flock_s=9.0)
    outcome: dict[str, Any] = {}

    def kill(p: SitlProcess, s: Station) -> None:
        token = s.request_kill(FAULTY)
        with pytest.raises(KillRejected):
            s.confirm_kill("not-the-token")
        outcome["before"] = _by_sysid(p.state(), 2)
        s.confirm_kill(token)

    summary, state, _ = _fly_with_fault(data, kill)
    _others_flew_and_landed(summary, state)
    assert outcome["before"]["armed"] and not outcome["before"]["landed"]  # not yet
    assert _faulty(summary).action == Action.KILL.name
    sim = _by_sysid(state, 2)
    assert not sim["armed"] and sim["landed"]  # motors stopped; it fell to the ground
