"""``python -m sim.sitl`` in its own process, flown by an independent client (MAVSDK).

MAVSDK 4.x is the native C++ library loaded in-process. Its ground-station
configuration sends heartbeats from the start, so it connects with
``udpout://127.0.0.1:PORT`` straight to a vehicle's port. For an ArduPilot copter
``Action.hold()`` selects BRAKE (4.1; older versions chose LOITER), which it reports as
``FlightMode.HOLD``; ``Action.takeoff()`` switches to GUIDED first and then
sends MAV_CMD_NAV_TAKEOFF with the altitude set by ``set_takeoff_altitude``, and
``Action.land()`` sends MAV_CMD_NAV_LAND.
"""

from __future__ import annotations

import json
import math
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.telemetry import FlightMode, Telemetry

ROOT = Path(__file__).resolve().parents[2]
_T = TypeVar("_T")


class SitlProcess:
    """The simulator as a child process, driven through its stdin/stdout protocol."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.sitl", *args],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.ports: dict[int, int] = {}
        while (line := self.line(timeout_s=20.0)) != "ready":
            words = line.split()
            assert words[0] == "vehicle", line
            self.ports[int(words[1])] = int(words[2].rsplit(":", 1)[1])

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def line(self, timeout_s: float = 5.0) -> str:
        line = self._lines.get(timeout=timeout_s)
        assert line is not None, f"sim.sitl exited with {self.proc.poll()}"
        return line

    def command(self, text: str) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return self.line()

    def state(self, sysid: int) -> dict[str, Any]:
        answer = self.command("state")
        assert answer.startswith("ok state "), answer
        vehicles = json.loads(answer.removeprefix("ok state "))["vehicles"]
        return next(v for v in vehicles if v["sysid"] == sysid)

    def close(self) -> int | None:
        if self.proc.poll() is None:
            try:
                assert self.command("quit") == "ok quit"
                self.proc.wait(timeout=5.0)
            except (AssertionError, OSError, queue.Empty, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        return self.proc.returncode


@pytest.fixture
def sitl() -> Iterator[SitlProcess]:
    process = SitlProcess("--vehicles", "2", "--base-port", "0", "--ready-after", "3.0")
    try:
        yield process
    finally:
        assert process.close() == 0


def _until(fn: Callable[[], _T], ok: Callable[[_T], bool], timeout_s: float) -> _T:
    """Poll ``fn`` until ``ok`` holds for its value; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = fn()
        if ok(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"still {value} after {timeout_s} s")
        time.sleep(0.05)  # polling interval of a condition with a deadline


def test_mavsdk_reads_position_changes_mode_arms_takes_off_and_lands(sitl: SitlProcess) -> None:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        _fly(mavsdk, sitl)
    finally:
        mavsdk.destroy()
    assert sitl.state(1)["counts"]["commands"] == 0  # the other vehicle heard nothing


def _fly(mavsdk: Any, sitl: SitlProcess) -> None:
    mavsdk.add_any_connection(f"udpout://127.0.0.1:{sitl.ports[2]}")
    system = mavsdk.first_autopilot(10.0)
    assert system is not None and system.get_system_id() == 2
    telemetry, action = Telemetry(system), Action(system)

    # Start-up: the mode change is acknowledged, then reverted by the vehicle.
    if not sitl.state(2)["ready"]:
        action.hold()
        _until(telemetry.flight_mode, lambda m: m == FlightMode.STABILIZED, 2.0)
        assert sitl.state(2)["mode"] == "STABILIZE"

    _until(telemetry.health, lambda h: h.is_armable and h.is_global_position_ok, 10.0)
    position = _until(telemetry.position, lambda p: math.isfinite(p.latitude_deg), 5.0)
    assert position.latitude_deg == pytest.approx(-35.363261, abs=1e-7)
    assert position.longitude_deg > 149.165230  # vehicle 2 starts 2 m east of the origin
    ned = _until(telemetry.position_velocity_ned, lambda p: math.isfinite(p.position.east_m), 5.0)
    # Like a real autopilot, about its own EKF origin, set where it stood when ready.
    assert (ned.position.north_m, ned.position.east_m) == pytest.approx((0.0, 0.0), abs=1e-3)

    action.set_takeoff_altitude(1.0)
    action.arm()  # in STABILIZE, like a pilot would
    _until(telemetry.armed, bool, 3.0)
    action.takeoff()
    _until(telemetry.position, lambda p: p.relative_altitude_m > 0.9, 10.0)
    state = sitl.state(2)
    assert state["mode"] == "GUIDED" and state["armed"] and not state["landed"]
    assert state["position_ned_m"][2] == pytest.approx(-1.0, abs=0.15)
    assert telemetry.in_air()

    action.hold()
    _until(telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 3.0)
    state = sitl.state(2)
    assert state["mode"] in ("BRAKE", "LOITER") and not state["landed"]

    action.land()
    _until(telemetry.armed, lambda armed: not armed, 15.0)
    state = sitl.state(2)
    assert state["mode"] == "LAND" and state["landed"] and not state["armed"]
    assert state["position_ned_m"] == pytest.approx([0.0, 2.0, 0.0], abs=0.05)
    assert state["counts"]["gcs_heartbeats"] > 0
