"""MavlinkBridge against a fake MAVLink 2 vehicle on 127.0.0.1 (and the SITL-like sim).

The fake vehicle is a UDP server built from pymavlink's v20 dialect: it answers the last
peer, sends heartbeats, acknowledges commands as each test tells it to, and records every
message (with its raw datagram) so that tests can check the exact bytes on the wire.
Every wait polls a condition with a deadline; nothing sleeps to wait for something.

What the link does at a given time (resends, deadlines, the setpoint and heartbeat
schedules, when the link counts as lost) is tested on a :class:`ManualClock` that the test
moves: the link's decisions are on the station clock, so they do not depend on how fast
the machine runs the test, and no test asserts how long something took.
"""

from __future__ import annotations

import json
import math
import os
import queue
import random
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridges.base import (
    BridgeError,
    CommandRejected,
    CommandTimeout,
    FlightMode,
    LinkLost,
    Pose,
    Setpoint,
    SetpointKind,
)
from bridges.mavlink import MavlinkBridge
from bridges.mavlink.modes import px4_custom_mode
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN, GeodeticPoint
from tests.bridges.clock import ManualClock

GUIDED, LAND, BRAKE, STABILIZE = 4, 9, 17, 0
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
MAV_TYPE_QUADROTOR = 2
ACCEPTED, DENIED = 0, 2
ARMED_FLAG = 128
_T = TypeVar("_T")


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str = "") -> None:
    """Poll ``predicate`` until it holds; fail the test at the deadline."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what or predicate}")
        time.sleep(0.005)  # polling interval of a condition with a deadline


class FakeVehicle:
    """A minimal MAVLink 2 autopilot on a UDP server socket.

    Args:
        system, component: Ids it sends with.
        heartbeat_hz: Heartbeat rate (0: none).
        signing_key: Sign outgoing, and verify incoming, with this key.
        autopilot: HEARTBEAT.autopilot value (ArduPilot or PX4); for PX4, DO_SET_MODE is
            decoded as main/sub mode.
        origin: Its EKF origin, sent as GPS_GLOBAL_ORIGIN when asked for with
            REQUEST_MESSAGE (None: it has none, and answers the request with nothing, as
            ArduCopter does). The default is the world origin of :func:`make_bridge`, so
            that its local frame is the world frame.
    """

    def __init__(
        self,
        *,
        system: int = 1,
        component: int = 1,
        heartbeat_hz: float = 20.0,
        signing_key: bytes | None = None,
        autopilot: int = MAV_AUTOPILOT_ARDUPILOTMEGA,
        origin: GeodeticPoint | None = DEFAULT_WORLD_ORIGIN,
    ) -> None:
        self.origin = origin
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.port = self.sock.getsockname()[1]
        self.tx = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        if signing_key is not None:
            for mav in (self.tx, self.rx):
                mav.signing.secret_key = signing_key
                mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.tx.signing.sign_outgoing = True
        self.autopilot = autopilot
        self.heartbeat_period_s = 1.0 / heartbeat_hz if heartbeat_hz > 0 else math.inf
        self.lock = threading.Lock()
        self.peer: tuple[str, int] | None = None
        self.received: list[tuple[float, Any, bytes]] = []
        self.bad = 0
        self.sent = 0  # messages sent to the bridge
        self.loops = 0  # passes of its loop (a pass after a change has seen the change)
        self.custom_mode = STABILIZE
        self.armed = False
        self.heartbeats_on = True
        self.heartbeat_on_change = False  # send a heartbeat (before the ACK) on a change
        # command id -> actions to take on the next COMMAND_LONGs: a MAV_RESULT, or None
        # to drop it silently. When empty, the default is ACCEPTED.
        self.scripted_acks: dict[int, list[int | None]] = {}
        self.mode_accept: Callable[[int], bool] = lambda mode: True
        self.revert_after_s: float | None = None  # revert a new mode after this long
        self.revert_to = STABILIZE
        self._revert_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # ---- sending ----------------------------------------------------------------------

    def send(self, msg: Any, *, system: int | None = None) -> None:
        with self.lock:
            if self.peer is None:
                return
            saved = self.tx.srcSystem
            if system is not None:
                self.tx.srcSystem = system
            buf = msg.pack(self.tx)
            self.tx.srcSystem = saved
            self.tx.seq = (self.tx.seq + 1) % 256
            self.sock.sendto(buf, self.peer)
            self.sent += 1

    def send_raw(self, data: bytes) -> None:
        with self.lock:
            if self.peer is not None:
                self.sock.sendto(data, self.peer)

    def heartbeat(self, system: int | None = None) -> None:
        base = 1 | (ARMED_FLAG if self.armed else 0)
        self.send(
            self.tx.heartbeat_encode(MAV_TYPE_QUADROTOR, self.autopilot, base, self.custom_mode, 4),
            system=system,
        )

    def local_position(
        self, x: float, y: float, z: float, vx: float = 0.0, vy: float = 0.0, vz: float = 0.0
    ) -> None:
        self.send(self.tx.local_position_ned_encode(0, x, y, z, vx, vy, vz))

    # ---- receiving ----------------------------------------------------------------------

    def _run(self) -> None:
        last_heartbeat = -math.inf
        while not self._stop.is_set():
            self.loops += 1
            now = time.monotonic()
            if self.heartbeats_on and now - last_heartbeat >= self.heartbeat_period_s:
                self.heartbeat()
                last_heartbeat = now
            if self._revert_at is not None and now >= self._revert_at:
                self.custom_mode = self.revert_to
                self._revert_at = None
                if self.heartbeat_on_change:
                    self.heartbeat()
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            with self.lock:
                self.peer = addr
            for msg in self.rx.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                with self.lock:
                    self.received.append((time.monotonic(), msg, bytes(data)))
                if msg.get_type() == "COMMAND_LONG":
                    self._on_command(msg)

    def _on_command(self, msg: Any) -> None:
        script = self.scripted_acks.get(msg.command)
        result: int | None = script.pop(0) if script else ACCEPTED
        if result is None:
            return
        if result == ACCEPTED and msg.command == 176:
            if self.autopilot == MAV_AUTOPILOT_PX4:
                mode = px4_custom_mode(int(msg.param2), int(msg.param3))
            else:
                mode = int(msg.param2)
            if self.mode_accept(mode):
                self.custom_mode = mode
                if self.revert_after_s is not None:
                    self._revert_at = time.monotonic() + self.revert_after_s
                    if self.revert_after_s == 0.0:
                        self.custom_mode = self.revert_to
                        self._revert_at = None
                if self.heartbeat_on_change:
                    self.heartbeat()
        if result == ACCEPTED and msg.command == 400:
            self.armed = msg.param1 == 1.0
            if self.heartbeat_on_change:
                self.heartbeat()
        self.send(self.tx.command_ack_encode(msg.command, result, 0, 0, 255, 190))
        if result == ACCEPTED and msg.command == 512 and int(msg.param1) == 49:
            self.send_origin()

    def send_origin(self) -> None:
        """GPS_GLOBAL_ORIGIN with :attr:`origin` (nothing if it is None)."""
        origin = self.origin
        if origin is not None:
            self.send(self.tx.gps_global_origin_encode(*origin.to_mavlink(), 0))

    def messages(self, mtype: str) -> list[tuple[float, Any, bytes]]:
        with self.lock:
            return [r for r in self.received if r[1].get_type() == mtype]

    def commands(self, command: int) -> list[Any]:
        return [m for _, m, _ in self.messages("COMMAND_LONG") if m.command == command]

    def quiet(self) -> int:
        """Stop the regular heartbeats and answer no command; the messages sent so far."""
        self.heartbeats_on = False
        self.scripted_acks[512] = [None] * 10_000  # the link's own REQUEST_MESSAGEs
        loops = self.loops
        wait_until(lambda: self.loops >= loops + 2, 2.0, "the fake to see it")
        return self.sent

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


@pytest.fixture
def vehicle() -> Iterator[FakeVehicle]:
    fake = FakeVehicle()
    yield fake
    fake.close()


def make_bridge(fake: FakeVehicle, **overrides: Any) -> MavlinkBridge:
    options: dict[str, Any] = {
        "target_system": 1,
        "command_timeout_s": 0.1,
        "command_retries": 3,
        "mode_settle_s": 0.2,
        "link_timeout_s": 0.5,
        "world_origin": DEFAULT_WORLD_ORIGIN,
    }
    options.update(overrides)
    return MavlinkBridge("v1", f"udpout:127.0.0.1:{fake.port}", **options)


@pytest.fixture
def bridge(vehicle: FakeVehicle) -> Iterator[MavlinkBridge]:
    b = make_bridge(vehicle)
    b.connect(3.0)
    yield b
    b.close()


def caught_up(bridge: MavlinkBridge, clock: ManualClock) -> None:
    """Wait until the link has run a cycle (its sends and deadlines) at ``clock``'s time."""
    now = clock()
    wait_until(lambda: bridge.stats().time_s >= now, 2.0, f"a cycle of the link at {now}")


def drive(
    bridge: MavlinkBridge,
    clock: ManualClock,
    call: Callable[[], _T],
    *,
    step_s: float = 1 / 32,
    limit_s: float = 60.0,
) -> _T:
    """``call()`` on another thread while the station clock moves on by ``step_s`` each
    time the link has run at the last step: simulated time, as fast as the link goes."""
    with ThreadPoolExecutor(1) as pool:
        running = pool.submit(call)
        end = clock() + limit_s
        while not running.done():
            assert clock() < end, f"not done within {limit_s} s of station time"
            caught_up(bridge, clock)
            clock.advance(step_s)
        return running.result()


def wait_stream_stopped(vehicle: FakeVehicle, bridge: MavlinkBridge) -> int:
    """Wait until the bridge has stopped streaming and every setpoint it sent arrived."""
    wait_until(lambda: bridge.stats().streaming_since_s is None, 1.0, "the stream to stop")
    sent = bridge.telemetry().setpoints_sent
    wait_until(
        lambda: len(vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")) == sent,
        1.0,
        f"all {sent} sent setpoints to arrive",
    )
    return sent


def velocity(east: float, north: float, up: float, yaw: float | None = None) -> Setpoint:
    return Setpoint(SetpointKind.VELOCITY, np.array([east, north, up]), np.zeros(3), yaw)


# ---- dialect and connection ---------------------------------------------------------------


def test_package_asks_pymavlink_for_mavlink2() -> None:
    assert "MAVLINK20" in os.environ
    assert os.environ["MAVLINK_DIALECT"]


def test_connect_sends_a_gcs_heartbeat_in_mavlink2_and_requests_streams(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    beats = vehicle.messages("HEARTBEAT")
    assert beats, "the bridge sent no heartbeat"
    _, hb, raw = beats[0]
    assert raw[0] == 0xFD  # MAVLink 2 magic
    assert (hb.type, hb.autopilot) == (6, 8)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (255, 190)
    intervals = {int(m.param1): m.param2 for m in vehicle.commands(511)}
    assert intervals[32] == pytest.approx(1e6 / 50.0)  # LOCAL_POSITION_NED at 50 Hz
    for message_id in (1, 147, 245, 193):  # SYS_STATUS, BATTERY_STATUS, EXT_SYS_STATE, EKF
        assert intervals[message_id] == pytest.approx(5e5)
    for m in vehicle.commands(511):
        assert (m.target_system, m.target_component) == (1, 1)
    telemetry = bridge.telemetry()
    assert telemetry.link_ok
    assert telemetry.mode_name == "STABILIZE"
    assert telemetry.mode is FlightMode.OTHER


def test_connect_without_a_vehicle_raises_link_lost_and_can_be_retried() -> None:
    silent = FakeVehicle(heartbeat_hz=0)
    clock = ManualClock()
    try:
        b = make_bridge(silent, clock=clock)
        with ThreadPoolExecutor(1) as pool:
            attempt = pool.submit(b.connect, 30.0)
            wait_until(lambda: b.stats().heartbeats_sent > 0, 2.0, "the link to run")
            clock.advance(29.5)
            caught_up(b, clock)
            assert not attempt.done()  # waits while the station clock says it may
            clock.advance(0.5)  # its deadline: it gives up
            with pytest.raises(LinkLost, match="within 30 s"):
                attempt.result(timeout=5.0)
        assert not b.telemetry().link_ok
        silent.heartbeats_on = True
        silent.heartbeat_period_s = 0.05
        b.connect(2.0)  # a fresh attempt on the same bridge works
        assert b.telemetry().link_ok
        b.close()
    finally:
        silent.close()


def test_heartbeats_from_other_systems_are_ignored() -> None:
    stranger = FakeVehicle(system=7)
    try:
        b = make_bridge(stranger)  # expects system 1
        with pytest.raises(LinkLost):
            b.connect(0.4)
        b.close()
    finally:
        stranger.close()


def test_bad_address_is_a_bridge_error() -> None:
    b = MavlinkBridge("v1", "udpout:not-a-port", target_system=1)
    with pytest.raises(BridgeError) as info:
        b.connect(0.1)
    assert info.value.__cause__ is not None
    b.close()


def test_methods_before_connect_and_after_close(vehicle: FakeVehicle) -> None:
    b = make_bridge(vehicle)
    with pytest.raises(BridgeError, match="not connected"):
        b.arm(0.1)
    with pytest.raises(BridgeError, match="not connected"):
        b.send_setpoint(Setpoint.hover())
    b.connect(2.0)
    b.close()
    b.close()  # idempotent
    with pytest.raises(BridgeError, match="closed"):
        b.stop_setpoints()
    with pytest.raises(BridgeError, match="closed"):
        b.connect(0.1)
    assert not b.telemetry().link_ok
    assert not any(t.name == "mavlink-v1" for t in threading.enumerate())


@pytest.mark.parametrize(
    "bad",
    [
        {"signing_key": b"short"},
        {"setpoint_rate_hz": 0.0},
        {"target_system": 0},
        {"command_retries": -1},
        {"autopilot": "inav"},
    ],
)
def test_constructor_refuses_bad_arguments(bad: dict[str, Any]) -> None:
    options: dict[str, Any] = {"target_system": 1, **bad}
    with pytest.raises(ValueError):
        MavlinkBridge("v1", "udpout:127.0.0.1:1", **options)


# ---- heartbeat and setpoint streaming -------------------------------------------------


def test_heartbeat_at_1hz_and_setpoints_at_their_rate_on_a_steady_grid(
    vehicle: FakeVehicle,
) -> None:
    clock = ManualClock()
    b = make_bridge(vehicle, clock=clock, setpoint_rate_hz=16.0)
    try:
        b.connect(3.0)
        beats = b.stats().heartbeats_sent  # the first went out at once
        b.send_setpoint(velocity(1.0, 0.0, 0.0))
        wait_until(lambda: b.telemetry().setpoints_sent == 1, 2.0, "the first setpoint at once")
        seen, expected = [], []
        for k in range(1, 65):  # 2 s of station time in half setpoint periods
            clock.advance(1 / 32)
            caught_up(b, clock)
            seen.append((b.telemetry().setpoints_sent, b.stats().heartbeats_sent - beats))
            expected.append((1 + k // 2, k // 32))  # one each 1/16 s, a heartbeat each 1 s
        assert seen == expected
        assert b.telemetry().max_setpoint_gap_s == 1 / 16
        b.stop_setpoints()
        sent = wait_stream_stopped(vehicle, b)
        clock.advance(1.0)  # stopped: nothing more goes out, heartbeats do
        caught_up(b, clock)
        assert b.telemetry().setpoints_sent == sent == 33
        assert b.stats().heartbeats_sent - beats == 3
        assert len(vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")) == sent
    finally:
        b.close()


@pytest.mark.parametrize(
    ("setpoint", "mask", "vel_ned", "acc_ned", "yaw_ned"),
    [
        (velocity(1.0, 2.0, 3.0), 3527, (2.0, 1.0, -3.0), (0.0, 0.0, 0.0), 0.0),
        (
            Setpoint(SetpointKind.ACCEL, np.array([9.0, 9.0, 9.0]), np.array([0.5, -0.25, 1.0])),
            3135,
            (0.0, 0.0, 0.0),
            (-0.25, 0.5, -1.0),
            0.0,
        ),
        (
            Setpoint(
                SetpointKind.VELOCITY_ACCEL, np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.25, 1.0])
            ),
            3079,
            (2.0, 1.0, -3.0),
            (0.25, 0.5, -1.0),
            0.0,
        ),
        (
            velocity(0.0, 1.0, 0.0, yaw=math.pi),
            3527 & ~1024,
            (1.0, 0.0, 0.0),
            (0, 0, 0),
            -math.pi / 2,
        ),
    ],
)
def test_setpoint_on_the_wire(
    vehicle: FakeVehicle,
    bridge: MavlinkBridge,
    setpoint: Setpoint,
    mask: int,
    vel_ned: tuple[float, float, float],
    acc_ned: tuple[float, float, float],
    yaw_ned: float,
) -> None:
    bridge.send_setpoint(setpoint)
    wait_until(lambda: vehicle.messages("SET_POSITION_TARGET_LOCAL_NED"), 1.0, "a setpoint")
    bridge.stop_setpoints()
    _, msg, raw = vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert raw[0] == 0xFD
    assert msg.coordinate_frame == 1  # MAV_FRAME_LOCAL_NED
    assert msg.type_mask == mask
    assert (msg.target_system, msg.target_component) == (1, 1)
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx(vel_ned)
    assert (msg.afx, msg.afy, msg.afz) == pytest.approx(acc_ned)
    assert msg.yaw == pytest.approx(yaw_ned, abs=1e-6)
    assert (msg.x, msg.y, msg.z) == (0.0, 0.0, 0.0)


def test_a_new_setpoint_replaces_the_streamed_one(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    bridge.send_setpoint(velocity(1.0, 0.0, 0.0))
    wait_until(lambda: vehicle.messages("SET_POSITION_TARGET_LOCAL_NED"), 1.0, "a setpoint")
    bridge.send_setpoint(velocity(0.0, 0.0, -0.5))
    wait_until(
        lambda: any(
            m.vz == pytest.approx(0.5)
            for _, m, _ in vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")
        ),
        1.0,
        "the new setpoint (down 0.5 m/s is +0.5 in NED)",
    )
    bridge.stop_setpoints()


@pytest.mark.parametrize(
    "bad",
    [
        velocity(math.nan, 0.0, 0.0),
        velocity(0.0, 0.0, math.inf),
        velocity(0.0, 0.0, 0.0, yaw=math.nan),
        Setpoint(SetpointKind.ACCEL, np.zeros(3), np.array([0.0, -math.inf, 0.0])),
    ],
)
def test_non_finite_setpoints_never_reach_the_wire(
    vehicle: FakeVehicle, bridge: MavlinkBridge, bad: Setpoint
) -> None:
    with pytest.raises(ValueError):
        bridge.send_setpoint(bad)
    bridge.send_setpoint(velocity(0.0, 0.0, 0.0))  # a good one after: the stream works
    wait_until(lambda: len(vehicle.messages("SET_POSITION_TARGET_LOCAL_NED")) >= 3, 1.0)
    bridge.stop_setpoints()
    for _, msg, _ in vehicle.messages("SET_POSITION_TARGET_LOCAL_NED"):
        values = [msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw]
        assert all(math.isfinite(v) for v in values)
        assert values == [0.0] * 7


# ---- commands ----------------------------------------------------------------------


def test_unacknowledged_command_is_resent_with_confirmation_incremented(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    vehicle.scripted_acks[400] = [None, None]  # drop two, then accept
    bridge.arm(2.0)
    arms = vehicle.commands(400)
    assert [m.confirmation for m in arms] == [0, 1, 2]
    assert all(m.param1 == 1.0 for m in arms)
    assert bridge.stats().commands_retried == 2
    wait_until(lambda: bridge.telemetry().armed, 1.0, "armed in telemetry")


def sends_at(
    bridge: MavlinkBridge, clock: ManualClock, steps: list[float], first: int
) -> list[int]:
    """COMMAND_LONGs the link has sent since ``first``, after each step of the clock."""
    out = []
    for step in steps:
        clock.advance(step)
        caught_up(bridge, clock)
        out.append(bridge.stats().commands_sent - first)
    return out


def test_never_acknowledged_command_is_resent_each_timeout_and_fails_after_the_retries(
    vehicle: FakeVehicle,
) -> None:
    clock = ManualClock()
    b = make_bridge(vehicle, clock=clock, command_timeout_s=0.125)
    try:
        b.connect(3.0)
        vehicle.scripted_acks[22] = [None] * 10
        first = b.stats().commands_sent
        with ThreadPoolExecutor(1) as pool:
            takeoff = pool.submit(b.takeoff, 2.0, 30.0)
            wait_until(lambda: b.stats().commands_sent == first + 1, 2.0, "the first send")
            # A resend each command_timeout_s without an ACK, none in between; after the
            # last retry's timeout it fails, long before the caller's 30 s.
            half = 0.0625
            assert sends_at(b, clock, [half] * 7, first) == [1, 2, 2, 3, 3, 4, 4]
            assert not takeoff.done()
            clock.advance(half)
            with pytest.raises(CommandTimeout, match="no COMMAND_ACK after 4 sends"):
                takeoff.result(timeout=5.0)
        sends = vehicle.commands(22)
        assert [m.confirmation for m in sends] == [0, 1, 2, 3]  # 1 + command_retries
        assert b.stats().commands_retried == 3
        assert sends[0].param7 == 2.0
    finally:
        b.close()


def test_command_deadline_cuts_retries_short(vehicle: FakeVehicle) -> None:
    clock = ManualClock()
    b = make_bridge(vehicle, clock=clock, command_timeout_s=0.125)
    try:
        b.connect(3.0)
        vehicle.scripted_acks[22] = [None] * 10
        first = b.stats().commands_sent
        with ThreadPoolExecutor(1) as pool:
            takeoff = pool.submit(b.takeoff, 2.0, 0.1875)
            wait_until(lambda: b.stats().commands_sent == first + 1, 2.0, "the first send")
            assert sends_at(b, clock, [0.125], first) == [2]
            clock.advance(0.0625)  # the caller's deadline, before the third send
            with pytest.raises(CommandTimeout, match=r"no COMMAND_ACK after 2 send\(s\)"):
                takeoff.result(timeout=5.0)
        assert b.stats().commands_sent - first == 2
        assert len(vehicle.commands(22)) == 2
    finally:
        b.close()


def test_refused_command_raises_command_rejected(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    vehicle.scripted_acks[400] = [DENIED]
    with pytest.raises(CommandRejected, match="DENIED"):
        bridge.arm(1.0)
    assert not bridge.telemetry().armed
    bridge.arm(1.0)  # the next one is accepted: the bridge is not stuck


def test_kill_is_a_forced_disarm(vehicle: FakeVehicle, bridge: MavlinkBridge) -> None:
    bridge.arm(1.0)
    bridge.send_setpoint(Setpoint.hover())
    bridge.kill(1.0)
    kill = vehicle.commands(400)[-1]
    assert (kill.param1, kill.param2) == (0.0, 21196.0)
    assert not bridge.telemetry().armed
    wait_stream_stopped(vehicle, bridge)


def test_set_mode_waits_for_the_heartbeat_to_show_it(vehicle: FakeVehicle) -> None:
    clock = ManualClock()
    b = make_bridge(vehicle, clock=clock, mode_settle_s=0.25)
    try:
        b.connect(3.0)
        with ThreadPoolExecutor(1) as pool:
            switch = pool.submit(b.set_mode, FlightMode.GUIDED, 30.0)
            wait_until(lambda: b.telemetry().mode is FlightMode.GUIDED, 2.0, "GUIDED shown")
            for _ in range(2):
                # Heartbeats show GUIDED, but none yet mode_settle_s after the ACK.
                beats = b.stats().heartbeats_received
                wait_until(
                    lambda beats=beats: b.stats().heartbeats_received >= beats + 2, 2.0, "beats"
                )
                assert not switch.done()
                clock.advance(0.125)
            switch.result(timeout=5.0)  # the next heartbeat, 0.25 s after the ACK
        command = vehicle.commands(176)[-1]
        assert (command.param1, command.param2) == (1.0, 4.0)
        telemetry = b.telemetry()
        assert (telemetry.mode, telemetry.mode_name) == (FlightMode.GUIDED, "GUIDED")
    finally:
        b.close()


@pytest.mark.parametrize(
    ("mode", "number", "name"), [(FlightMode.HOLD, 17, "BRAKE"), (FlightMode.LAND, 9, "LAND")]
)
def test_hold_is_brake_and_land_is_land(
    vehicle: FakeVehicle, bridge: MavlinkBridge, mode: FlightMode, number: int, name: str
) -> None:
    bridge.set_mode(mode, 2.0)
    assert vehicle.commands(176)[-1].param2 == float(number)
    assert (bridge.telemetry().mode, bridge.telemetry().mode_name) == (mode, name)


@pytest.mark.parametrize("revert_after_s", [0.0, 0.1])
def test_acknowledged_then_reverted_mode_is_rejected(
    vehicle: FakeVehicle, bridge: MavlinkBridge, revert_after_s: float
) -> None:
    vehicle.revert_after_s = revert_after_s
    with pytest.raises(CommandRejected, match="reverted"):
        bridge.set_mode(FlightMode.GUIDED, 2.0)
    assert bridge.telemetry().mode_name == "STABILIZE"


def test_land_stops_the_stream(vehicle: FakeVehicle, bridge: MavlinkBridge) -> None:
    bridge.send_setpoint(Setpoint.hover())
    bridge.land(2.0)
    assert bridge.telemetry().mode is FlightMode.LAND
    wait_stream_stopped(vehicle, bridge)


def test_px4_offboard_streams_setpoints_first_and_reads_px4_modes() -> None:
    fake = FakeVehicle(autopilot=MAV_AUTOPILOT_PX4)
    fake.custom_mode = px4_custom_mode(3)  # POSCTL
    clock = ManualClock()
    try:
        b = make_bridge(fake, autopilot="px4", clock=clock, setpoint_rate_hz=16.0)
        b.connect(3.0)
        assert b.telemetry().mode_name == "POSCTL"
        drive(b, clock, lambda: b.set_mode(FlightMode.GUIDED, 30.0))
        command = fake.commands(176)[-1]
        assert (command.param1, command.param2, command.param3) == (1.0, 6.0, 0.0)
        with fake.lock:
            wire = [m for _, m, _ in fake.received]
        first_mode = next(i for i, m in enumerate(wire) if getattr(m, "command", None) == 176)
        before = [m for m in wire[:first_mode] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        # A second of station time at 16 Hz first (the stream's first setpoint at 0 s, the
        # last at 1 s): PX4 takes OFFBOARD only after more than 2 Hz for about a second.
        assert len(before) >= 17
        assert (b.telemetry().mode, b.telemetry().mode_name) == (FlightMode.GUIDED, "OFFBOARD")
        drive(b, clock, lambda: b.set_mode(FlightMode.HOLD, 30.0))
        hold = fake.commands(176)[-1]
        assert (hold.param2, hold.param3) == (4.0, 3.0)
        assert b.telemetry().mode_name == "AUTO.LOITER"
        intervals = {int(m.param1) for m in fake.commands(511)}
        assert {32, 230, 33} <= intervals  # pose, ESTIMATOR_STATUS, GLOBAL_POSITION_INT
        with pytest.raises(BridgeError, match="home altitude"):
            b.takeoff(2.0, 1.0)  # PX4 wants AMSL: unknown until GLOBAL_POSITION_INT
        fake.send(fake.tx.global_position_int_encode(0, 0, 0, 490_500, -500, 0, 0, 0, 0))
        wait_until(lambda: b.stats().home_altitude_amsl_m is not None, 1.0, "origin altitude")
        drive(b, clock, lambda: b.takeoff(2.0, 30.0))
        takeoff = fake.commands(22)[-1]
        assert takeoff.param7 == pytest.approx(491.0 + 2.0)
        assert math.isnan(takeoff.param5) and math.isnan(takeoff.param6)
        b.close()
    finally:
        fake.close()


# ---- telemetry ---------------------------------------------------------------------------


def test_local_position_becomes_an_enu_pose(vehicle: FakeVehicle, bridge: MavlinkBridge) -> None:
    t0 = time.monotonic()
    vehicle.local_position(1.0, 2.0, -3.0, 0.5, -0.25, -1.0)
    wait_until(lambda: bridge.telemetry().pose is not None, 1.0, "a pose")
    pose = bridge.telemetry().pose
    assert pose is not None
    np.testing.assert_allclose(pose.position_enu_m, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(pose.velocity_enu_mps, [-0.25, 0.5, 1.0])
    assert pose.source == "mavlink"
    assert t0 <= pose.time_s <= time.monotonic()
    assert not pose.position_enu_m.flags.writeable


def test_non_finite_local_position_is_rejected_and_counted(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    vehicle.local_position(1.0, 2.0, -3.0)
    wait_until(lambda: bridge.telemetry().pose is not None, 1.0, "a pose")
    good = bridge.telemetry().pose
    vehicle.local_position(math.nan, 2.0, -3.0)
    vehicle.local_position(1.0, math.inf, -3.0)
    vehicle.local_position(1.0, 2.0, -3.0, vz=-math.inf)
    wait_until(lambda: bridge.stats().rejected_messages == 3, 1.0, "three rejections")
    assert bridge.telemetry().pose is good


def test_garbage_on_the_socket_cannot_crash_or_stall_the_bridge(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    rng = random.Random(1)
    valid = vehicle.tx.local_position_ned_encode(0, 5.0, 6.0, -7.0, 0, 0, 0).pack(vehicle.tx)
    bad_crc = bytearray(valid)
    bad_crc[-1] ^= 0xFF
    junk = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(200)]
    junk += [b"\xfd\xff" + bytes(20), bytes(bad_crc), valid[:-3], b"\xfe", b"\xfd\x05\x00"]
    for chunk in junk:
        vehicle.send_raw(chunk)
    vehicle.local_position(5.0, 6.0, -7.0)  # a good one right after the junk
    wait_until(lambda: bridge.telemetry().pose is not None, 2.0, "the good pose after junk")
    pose = bridge.telemetry().pose
    assert pose is not None
    np.testing.assert_allclose(pose.position_enu_m, [6.0, 5.0, 7.0])
    stats = bridge.stats()
    assert stats.parse_errors >= 100
    assert bridge.telemetry().link_ok
    bridge.arm(1.0)  # commands still work


def test_status_messages(vehicle: FakeVehicle, bridge: MavlinkBridge) -> None:
    tx = vehicle.tx
    assert not bridge.telemetry().ready
    vehicle.send(tx.sys_status_encode(0, 0, 0, 0, 12600, 0, 55, 0, 0, 0, 0, 0, 0))
    vehicle.send(tx.extended_sys_state_encode(0, 2))  # in air
    vehicle.send(tx.ekf_status_report_encode(0x1F | 0x20, 0, 0, 0, 0, 0))
    wait_until(lambda: bridge.telemetry().ready, 1.0, "ready from EKF flags")
    t = bridge.telemetry()
    assert t.battery_voltage_v == pytest.approx(12.6)
    assert t.battery_fraction == pytest.approx(0.55)
    assert t.landed is False
    cells = [4000, 4000, 4000, 4000] + [0xFFFF] * 6
    vehicle.send(tx.battery_status_encode(0, 0, 0, 0, cells, 0, 0, 0, 40))
    vehicle.send(tx.extended_sys_state_encode(0, 1))  # on ground
    vehicle.send(tx.ekf_status_report_encode(0x0F, 0, 0, 0, 0, 0))  # lost absolute position
    wait_until(lambda: not bridge.telemetry().ready, 1.0, "not ready")
    t = bridge.telemetry()
    assert t.battery_voltage_v == pytest.approx(16.0)
    assert t.battery_fraction == pytest.approx(0.40)
    assert t.landed is True
    assert bridge.stats().ekf_flags == 0x0F
    vehicle.armed = True
    wait_until(lambda: bridge.telemetry().armed, 1.0, "armed from base_mode")


def test_link_ok_follows_the_vehicle(vehicle: FakeVehicle) -> None:
    clock = ManualClock()
    b = make_bridge(vehicle, clock=clock)  # link_timeout_s 0.5
    try:
        b.connect(3.0)
        assert b.telemetry().link_ok
        sent = vehicle.quiet()
        wait_until(lambda: b.stats().messages_received == sent, 2.0, "the last message")
        last = b.telemetry().last_heartbeat_s
        assert last == clock()  # any message is a sign of life, stamped on the station clock
        clock.advance(0.5 - 1 / 64)
        assert b.telemetry().link_ok
        clock.advance(1 / 64)  # link_timeout_s of silence: lost
        assert not b.telemetry().link_ok
        clock.advance(10.0)
        caught_up(b, clock)
        assert not b.telemetry().link_ok and b.stats().messages_received == sent
        vehicle.heartbeats_on = True
        wait_until(lambda: b.telemetry().link_ok, 2.0, "link_ok back")
    finally:
        b.close()


def test_wait_ready_needs_estimator_and_fresh_pose(
    vehicle: FakeVehicle, bridge: MavlinkBridge
) -> None:
    with pytest.raises(BridgeError, match="not ready"):
        bridge.wait_ready(0.2)
    vehicle.send(vehicle.tx.ekf_status_report_encode(0x1F, 0, 0, 0, 0, 0))
    with pytest.raises(BridgeError, match="no LOCAL_POSITION_NED"):
        bridge.wait_ready(0.2)
    stop = threading.Event()

    def stream() -> None:
        while not stop.wait(0.02):
            vehicle.local_position(0.0, 0.0, 0.0)

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    try:
        bridge.wait_ready(1.0)
    finally:
        stop.set()
        streamer.join(1.0)


# ---- mocap forwarding -------------------------------------------------------------------


def test_forward_pose_and_origin(vehicle: FakeVehicle, bridge: MavlinkBridge) -> None:
    bridge.forward_pose(Pose(np.array([1.0, 2.0, 3.0]), np.zeros(3), time_s=12.5, yaw_enu_rad=0.0))
    bridge.set_global_origin(47.3977419, 8.5455938, 488.0)
    wait_until(lambda: vehicle.messages("VISION_POSITION_ESTIMATE"), 1.0, "vision estimate")
    _, vision, _ = vehicle.messages("VISION_POSITION_ESTIMATE")[0]
    assert vision.usec == 12_500_000
    assert (vision.x, vision.y, vision.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (vision.roll, vision.pitch) == (0.0, 0.0)
    assert vision.yaw == pytest.approx(math.pi / 2)  # facing east
    wait_until(lambda: vehicle.messages("SET_GPS_GLOBAL_ORIGIN"), 1.0, "origin")
    _, origin, _ = vehicle.messages("SET_GPS_GLOBAL_ORIGIN")[0]
    assert (origin.target_system, origin.latitude, origin.longitude, origin.altitude) == (
        1,
        473977419,
        85455938,
        488000,
    )
    with pytest.raises(ValueError):
        bridge.forward_pose(Pose(np.array([math.nan, 0.0, 0.0]), np.zeros(3), time_s=1.0))
    with pytest.raises(ValueError):
        bridge.set_global_origin(91.0, 0.0, 0.0)


# ---- signing ------------------------------------------------------------------------------

KEY = bytes(range(32))


def test_signed_link_signs_everything_and_accepts_signed_incoming() -> None:
    fake = FakeVehicle(signing_key=KEY)
    try:
        b = make_bridge(fake, signing_key=KEY)
        b.connect(3.0)
        b.arm(1.0)
        b.send_setpoint(Setpoint.hover())
        wait_until(lambda: fake.messages("SET_POSITION_TARGET_LOCAL_NED"), 1.0, "a setpoint")
        b.stop_setpoints()
        assert fake.received
        for _, msg, raw in fake.received:
            assert raw[0] == 0xFD and raw[2] & 0x01, msg  # MAVLINK_IFLAG_SIGNED
            assert msg.get_signed()
        assert fake.bad == 0
        assert b.telemetry().armed
        b.close()
    finally:
        fake.close()


def test_unsigned_or_wrongly_signed_peers_are_dropped() -> None:
    unsigned = FakeVehicle()
    try:
        b = make_bridge(unsigned, signing_key=KEY)
        with pytest.raises(LinkLost):
            b.connect(0.3)
        b.close()
    finally:
        unsigned.close()
    other_key = FakeVehicle(signing_key=bytes(32))
    try:
        b = make_bridge(other_key, signing_key=KEY)
        with pytest.raises(LinkLost):
            b.connect(0.3)
        # its own signed messages were rejected by the vehicle as well
        assert other_key.bad > 0 and not other_key.received
        b.close()
    finally:
        other_key.close()


def test_an_unsigned_bridge_cannot_command_a_signing_vehicle() -> None:
    fake = FakeVehicle(signing_key=KEY)
    try:
        b = make_bridge(fake)  # no key: the vehicle's signed messages are still parsed
        with pytest.raises(CommandTimeout, match="SET_MESSAGE_INTERVAL"):
            b.connect(3.0)  # heard the vehicle, but it ignores every unsigned command
        assert b.telemetry().link_ok
        with pytest.raises(CommandTimeout):
            b.arm(0.5)
        assert not fake.armed
        assert fake.bad > 0 and not fake.received
        b.close()
    finally:
        fake.close()


def test_heartbeat_sent_before_the_ack_confirms_at_once() -> None:
    # Like ArduPilot and the sim: a change is shown in a heartbeat sent right away (here
    # even before the ACK). The regular heartbeats stop after connecting and the station
    # clock stands still: only the heartbeat of the change itself can decide.
    fake = FakeVehicle(heartbeat_hz=1.0)
    fake.heartbeat_on_change = True
    clock = ManualClock()
    try:
        b = make_bridge(fake, clock=clock)
        b.connect(3.0)
        fake.heartbeats_on = False
        b.arm(2.0)
        assert b.telemetry().armed
        fake.revert_after_s = 0.1  # the fake's own time: its revert sends a heartbeat
        with pytest.raises(CommandRejected, match="reverted"):
            b.set_mode(FlightMode.GUIDED, 3.0)
        assert b.telemetry().mode_name == "STABILIZE"
        b.close()
    finally:
        fake.close()


# ---- against the simulated vehicles (python -m sim.sitl) ----------------------------------

ROOT = Path(__file__).resolve().parents[2]


class Sitl:
    """``python -m sim.sitl`` as a child process; always closed by its fixture."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.sitl", "--base-port", "0", *args],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.addresses: dict[int, str] = {}
        deadline = time.monotonic() + 15.0
        while True:
            line = self._next_line(deadline - time.monotonic())
            if line.startswith("vehicle "):
                _, sysid, address = line.split()
                self.addresses[int(sysid)] = address.replace("udp:", "udpout:", 1)
            elif line == "ready":
                return

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())

    def _next_line(self, timeout_s: float) -> str:
        try:
            return self.lines.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            pytest.fail(f"sim.sitl said nothing for {timeout_s:.1f} s (exit {self.proc.poll()})")

    def command(self, line: str, timeout_s: float = 5.0) -> str:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        deadline = time.monotonic() + timeout_s
        while True:
            answer = self._next_line(deadline - time.monotonic())
            if answer.startswith(("ok", "error")):
                assert answer.startswith("ok"), answer
                return answer

    def vehicle(self, sysid: int) -> dict[str, Any]:
        state = json.loads(self.command("state").removeprefix("ok state "))
        return next(v for v in state["vehicles"] if v["sysid"] == sysid)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write("quit\n")
                self.proc.stdin.flush()
                self.proc.wait(3.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.terminate()
                try:
                    self.proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(2.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()


@contextmanager
def sitl(*args: str) -> Iterator[Sitl]:
    process: Sitl | None = None
    try:
        process = Sitl(*args)
        yield process
    finally:
        if process is not None:
            process.close()


@contextmanager
def sitl_bridge(process: Sitl, sysid: int, **options: Any) -> Iterator[MavlinkBridge]:
    # The world frame is the simulator's: its positions are about DEFAULT_WORLD_ORIGIN.
    options.setdefault("world_origin", DEFAULT_WORLD_ORIGIN)
    b = MavlinkBridge(
        f"sitl{sysid}",
        process.addresses[sysid],
        target_system=sysid,
        mode_settle_s=0.5,
        **options,
    )
    try:
        yield b
    finally:
        b.close()


def finite_pose(b: MavlinkBridge) -> Pose:
    pose = b.telemetry().pose
    assert pose is not None
    assert np.all(np.isfinite(pose.position_enu_m)) and np.all(np.isfinite(pose.velocity_enu_mps))
    return pose


@pytest.mark.slow
def test_sitl_flight_takeoff_move_east_land() -> None:
    with sitl("--vehicles", "1", "--ready-after", "3") as sim, sitl_bridge(sim, 1) as b:
        b.connect(5.0)
        # Before its estimator is ready the vehicle acks GUIDED, then reverts it.
        with pytest.raises(CommandRejected, match="reverted"):
            b.set_mode(FlightMode.GUIDED, 3.0)
        with pytest.raises(CommandRejected, match="FAILED"):
            b.arm(2.0)
        b.wait_ready(6.0)
        b.set_mode(FlightMode.GUIDED, 3.0)
        b.arm(3.0)
        b.takeoff(2.0, 3.0)
        wait_until(lambda: finite_pose(b).position_enu_m[2] > 1.8, 6.0, "climb to 2 m")
        start = finite_pose(b).position_enu_m.copy()
        b.send_setpoint(velocity(1.0, 0.0, 0.0))  # 1 m/s east, in ENU
        wait_until(lambda: finite_pose(b).position_enu_m[0] - start[0] > 0.8, 4.0, "moving east")
        pose = finite_pose(b)
        assert abs(pose.position_enu_m[1] - start[1]) < 0.1  # not north
        assert pose.velocity_enu_mps[0] > 0.5
        own = sim.vehicle(1)  # the vehicle's own NED: east is its y, up is −z
        assert own["position_ned_m"][1] == pytest.approx(pose.position_enu_m[0], abs=0.3)
        assert -own["position_ned_m"][2] == pytest.approx(pose.position_enu_m[2], abs=0.3)
        b.land(3.0)
        assert b.telemetry().mode is FlightMode.LAND
        wait_until(lambda: not b.telemetry().armed, 8.0, "landed and disarmed")
        own = sim.vehicle(1)
        assert own["landed"] and not own["armed"]
        t = b.telemetry()
        assert t.setpoints_sent > 10
        assert t.max_setpoint_gap_s < 0.2
        assert own["counts"]["setpoints_accepted"] > 10
        assert own["counts"]["nonfinite_dropped"] == 0


@pytest.fixture(scope="module")
def faults_sim() -> Iterator[Sitl]:
    with sitl("--vehicles", "2", "--ready-after", "0.5") as sim:
        yield sim


@pytest.mark.slow
def test_sitl_link_cut_is_noticed_and_the_link_comes_back(faults_sim: Sitl) -> None:
    # When link_ok drops is the reader's rule on the station clock, checked exactly in
    # test_link_ok_follows_the_vehicle; here: a real cut is noticed, and healed.
    with sitl_bridge(faults_sim, 1, link_timeout_s=1.0) as b:
        b.connect(5.0)
        assert b.telemetry().link_ok
        faults_sim.command("cut 1")
        wait_until(lambda: not b.telemetry().link_ok, 10.0, "link_ok false")
        with pytest.raises(CommandTimeout):
            b.arm(0.5)
        faults_sim.command("restore 1")
        wait_until(lambda: b.telemetry().link_ok, 3.0, "link back")


@pytest.mark.slow
def test_sitl_garbage_and_nan_poses_leave_the_bridge_alive(faults_sim: Sitl) -> None:
    with sitl_bridge(faults_sim, 2) as b:
        b.connect(5.0)
        b.wait_ready(5.0)
        faults_sim.command("garbage 2 300")
        deadline = time.monotonic() + 3.0
        # UDP may drop some of a 600-datagram burst; most must arrive and be refused.
        while b.stats().rejected_messages < 200 or b.stats().parse_errors < 200:
            assert time.monotonic() < deadline, b.stats()
            finite_pose(b)  # never NaN, at any moment
            time.sleep(0.002)
        assert b.telemetry().link_ok
        b.wait_ready(2.0)  # fresh, finite poses keep coming
        b.arm(3.0)  # and commands still work
        b.kill(3.0)


SIGNING_KEY = bytes.fromhex("a5" * 32)


@pytest.mark.slow
def test_sitl_signing() -> None:
    with sitl("--vehicles", "1", "--ready-after", "0.5", "--signing-key", SIGNING_KEY.hex()) as sim:
        with sitl_bridge(sim, 1) as unsigned, pytest.raises(LinkLost):
            unsigned.connect(1.5)  # the vehicle drops it all, never answers it
        with sitl_bridge(sim, 1, signing_key=bytes(32)) as wrong, pytest.raises(LinkLost):
            wrong.connect(1.5)
        own = sim.vehicle(1)
        assert own["counts"]["signature_rejected"] > 0
        assert own["counts"]["commands"] == 0 and not own["armed"]
        with sitl_bridge(sim, 1, signing_key=SIGNING_KEY) as signed:
            signed.connect(3.0)
            signed.wait_ready(3.0)
            signed.arm(3.0)
            assert sim.vehicle(1)["armed"]
            signed.kill(3.0)
            assert signed.stats().signature_errors == 0


def test_times_are_on_the_injected_clock(vehicle: FakeVehicle) -> None:
    def station_clock() -> float:
        return time.monotonic() + 1000.0

    b = make_bridge(vehicle, clock=station_clock)
    try:
        b.connect(3.0)
        vehicle.local_position(0.0, 0.0, 0.0)
        wait_until(lambda: b.telemetry().pose is not None, 1.0, "a pose")
        t = b.telemetry()
        assert t.pose is not None and t.last_heartbeat_s is not None
        now = station_clock()
        assert now - 1.0 < t.pose.time_s <= now
        assert now - 1.0 < t.last_heartbeat_s <= now
        assert now - 1.0 < t.time_s <= now
    finally:
        b.close()
