"""CrazyflieBridge through cflib's own udp:// driver against the simulated Crazyflies.

Everything on 127.0.0.1: cflib connects to :class:`sim.crazyflie.CrazyflieSimServer`
exactly as to a Crazyflie (TOC download, parameters, log blocks, ping), the bridge flies
it, and the tests check both the bridge's telemetry and the simulator's true state.
Every wait polls a condition with a deadline; nothing sleeps to wait for something.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from typing import Any

import numpy as np
import pytest

from bridges.base import (
    BridgeError,
    CommandRejected,
    FlightMode,
    LinkLost,
    Pose,
    Setpoint,
    SetpointKind,
)
from bridges.crazyflie import CrazyflieBridge
from sim.crazyflie import CrazyflieConfig, CrazyflieSimServer, CrazyflieState
from tests.bridges.clock import ManualClock


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``predicate`` until it holds; fail at the deadline. Returns the time it took."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)  # polling interval of a condition with a deadline
    return time.monotonic() - start


def caught_up(bridge: CrazyflieBridge, clock: ManualClock) -> None:
    """Wait until the link has run a cycle (its sends) at ``clock``'s time."""
    now = clock()
    wait_until(lambda: bridge.stats().time_s >= now, 2.0, f"a cycle of the link at {now}")


def velocity(vx: float, vy: float, vz: float = 0.0) -> Setpoint:
    return Setpoint(SetpointKind.VELOCITY, [vx, vy, vz], [0.0, 0.0, 0.0])


@pytest.fixture
def sim() -> Iterator[CrazyflieSimServer]:
    server = CrazyflieSimServer(
        [
            CrazyflieConfig(name="cf1", start_position_m=(0.0, 0.0, 0.0)),
            CrazyflieConfig(name="cf2", start_position_m=(1.0, 0.0, 0.0)),
        ],
        base_port=0,
    )
    server.start()
    yield server
    server.stop()


def truth(sim: CrazyflieSimServer, name: str) -> CrazyflieState:
    return sim.state(name)


def fly_up(bridge: CrazyflieBridge, altitude_m: float = 0.5) -> None:
    bridge.connect(5.0)
    bridge.wait_ready(3.0)
    bridge.set_mode(FlightMode.GUIDED, 1.0)
    bridge.arm(2.0)
    bridge.takeoff(altitude_m, 2.0)

    def up() -> bool:
        pose = bridge.telemetry().pose
        return pose is not None and abs(pose.position_enu_m[2] - altitude_m) < 0.05

    wait_until(up, 4.0, f"{bridge.vehicle_id} at {altitude_m} m")


def test_two_crazyflies_take_off_stream_velocities_and_land(sim: CrazyflieSimServer) -> None:
    uris = dict(zip(sim.names, sim.uris, strict=True))
    with ExitStack() as stack:
        a = stack.enter_context(CrazyflieBridge("a", uris["cf1"]))
        b = stack.enter_context(CrazyflieBridge("b", uris["cf2"], frame_offset_m=(10.0, 0.0, 0.0)))
        for bridge in (a, b):
            fly_up(bridge)
        tel = b.telemetry()
        assert tel.armed and not tel.landed and tel.link_ok
        assert tel.pose is not None and tel.pose.position_enu_m[0] == pytest.approx(11.0, abs=0.02)
        assert a.stats().latency_ms is not None  # cflib's ping answered by the sim

        before = {name: truth(sim, name).counts.velocity_setpoints for name in sim.names}
        a.send_setpoint(velocity(0.5, 0.0))
        b.send_setpoint(velocity(0.0, -0.4))
        wait_until(lambda: truth(sim, "cf1").position_m[0] > 0.4, 3.0, "cf1 to move +x")
        wait_until(lambda: truth(sim, "cf2").position_m[1] < -0.3, 3.0, "cf2 to move -y")
        # Both streams ran in parallel (the rate on the station clock is
        # test_setpoints_are_resent_on_their_grid's): each vehicle flew on the low-level
        # commander, whose 0.5 s watchdog would have levelled it at a gap in its stream.
        for name, bridge in (("cf1", a), ("cf2", b)):
            assert truth(sim, name).counts.velocity_setpoints > before[name]
            assert truth(sim, name).control == "low-level"
            assert bridge.telemetry().setpoints_sent > 0
        state = truth(sim, "cf1")
        assert state.velocity_mps[0] == pytest.approx(0.5, abs=0.05)
        pose = a.telemetry().pose
        assert pose is not None and pose.velocity_enu_mps[0] == pytest.approx(0.5, abs=0.1)
        assert pose.position_enu_m[0] == pytest.approx(state.position_m[0], abs=0.1)

        a.send_setpoint(Setpoint(SetpointKind.VELOCITY_ACCEL, [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]))
        wait_until(lambda: truth(sim, "cf1").counts.full_state_setpoints >= 5, 2.0, "full state")

        for bridge in (a, b):
            bridge.land(3.0)
            assert bridge.telemetry().mode is FlightMode.LAND
        for name, bridge in (("cf1", a), ("cf2", b)):

            def down(bridge: CrazyflieBridge = bridge) -> bool:
                tel = bridge.telemetry()
                return tel.landed and not tel.armed

            wait_until(down, 8.0, f"{name} landed and disarmed")
            state = truth(sim, name)
            assert state.position_m[2] == 0.0 and not state.crashed and not state.armed
        assert a.stats().cflib_errors == 0 and b.stats().cflib_errors == 0


def test_link_loss_while_streaming_trips_the_firmware_watchdog(sim: CrazyflieSimServer) -> None:
    with CrazyflieBridge("a", sim.uris[0], estop_watchdog=False) as bridge:
        fly_up(bridge)
        bridge.send_setpoint(velocity(0.2, 0.0))
        wait_until(lambda: truth(sim, "cf1").control == "low-level", 2.0, "streaming")
        sim.cut("cf1")
        cut_at = truth(sim, "cf1").time_s
        wait_until(lambda: not bridge.telemetry().link_ok, 1.5, "link not ok")
        wait_until(lambda: truth(sim, "cf1").control == "level", 1.5, "levelled")
        wait_until(lambda: not truth(sim, "cf1").motors_on, 3.0, "motors off")
        state = truth(sim, "cf1")
        assert state.stop_reason == "watchdog"
        assert 1.9 <= state.time_s - cut_at <= 2.3  # 2 s after the last setpoint
        wait_until(lambda: truth(sim, "cf1").position_m[2] == 0.0, 2.0, "on the ground")
        tel = bridge.telemetry()
        assert not tel.link_ok and tel.setpoints_sent > 0
        sim.restore("cf1")
        wait_until(lambda: bridge.telemetry().link_ok, 2.0, "link back")
        wait_until(lambda: bridge.telemetry().landed, 2.0, "bridge sees it down")


def test_link_loss_under_the_high_level_commander_trips_the_estop_watchdog(
    sim: CrazyflieSimServer,
) -> None:
    with CrazyflieBridge("a", sim.uris[0]) as bridge:
        fly_up(bridge)  # hovering under the high-level commander: no commander watchdog
        assert truth(sim, "cf1").control == "high-level"
        wait_until(lambda: bridge.stats().estop_watchdogs_sent >= 2, 1.0, "estop watchdogs")
        sim.cut("cf1")
        cut_at = truth(sim, "cf1").time_s
        wait_until(lambda: truth(sim, "cf1").locked, 2.0, "locked")
        state = truth(sim, "cf1")
        assert state.stop_reason == "emergency-stop watchdog"
        assert state.time_s - cut_at <= 1.3
        assert not bridge.telemetry().link_ok


def test_hold_and_stop_setpoints_hand_over_to_the_high_level_commander(
    sim: CrazyflieSimServer,
) -> None:
    with CrazyflieBridge("a", sim.uris[0]) as bridge:
        fly_up(bridge)
        bridge.send_setpoint(velocity(0.4, 0.0))
        wait_until(lambda: truth(sim, "cf1").position_m[0] > 0.2, 2.0, "moving")
        bridge.stop_setpoints()
        wait_until(lambda: truth(sim, "cf1").control == "high-level", 1.0, "high level")
        wait_until(lambda: abs(truth(sim, "cf1").velocity_mps[0]) < 0.02, 3.0, "braked")
        x = truth(sim, "cf1").position_m[0]
        bridge.send_setpoint(velocity(0.0, 0.3))  # GUIDED: streams again
        wait_until(lambda: truth(sim, "cf1").control == "low-level", 1.0, "streaming")
        bridge.set_mode(FlightMode.HOLD, 2.0)
        assert bridge.telemetry().mode is FlightMode.HOLD
        assert truth(sim, "cf1").motors_on and truth(sim, "cf1").control == "high-level"
        ignored = bridge.stats().setpoints_ignored_mode
        bridge.send_setpoint(velocity(1.0, 0.0))  # not GUIDED: dropped, never sent
        wait_until(lambda: bridge.stats().setpoints_ignored_mode == ignored + 1, 1.0, "ignored")
        assert truth(sim, "cf1").control == "high-level"
        assert abs(truth(sim, "cf1").position_m[0] - x) < 0.2


def test_kill_stops_the_motors_and_locks(sim: CrazyflieSimServer) -> None:
    with CrazyflieBridge("a", sim.uris[0]) as bridge:
        fly_up(bridge, 0.3)
        bridge.kill(2.0)
        state = truth(sim, "cf1")
        assert state.locked and not state.motors_on
        assert state.stop_reason == "emergency stop"
        tel = bridge.telemetry()
        assert not tel.armed and tel.mode_name == "LOCKED"
        with pytest.raises(CommandRejected, match="locked"):
            bridge.arm(1.0)


def test_battery_and_readiness_come_from_the_log_blocks(sim: CrazyflieSimServer) -> None:
    with CrazyflieBridge("a", sim.uris[0]) as bridge:
        bridge.connect(5.0)
        sim.set_battery_voltage("cf1", 3.6)
        wait_until(
            lambda: abs((bridge.telemetry().battery_voltage_v or 0.0) - 3.6) < 0.01,
            2.0,
            "battery voltage",
        )
        fraction = bridge.telemetry().battery_fraction
        assert fraction == pytest.approx(0.5, abs=0.02)
        sim.set_battery_voltage("cf1", 3.1)  # below the low-voltage limit: cannot arm
        wait_until(lambda: not bridge.telemetry().ready, 2.0, "not ready")
        with pytest.raises(BridgeError, match="not ready"):
            bridge.wait_ready(0.3)
        with pytest.raises(CommandRejected, match="cannot be armed"):
            bridge.arm(1.0)


def test_forwarded_mocap_poses_reach_the_estimator_at_the_configured_rate() -> None:
    server = CrazyflieSimServer(
        [CrazyflieConfig(name="cf1", start_position_m=(0.5, 0.5, 0.0), estimator="extpos")],
        base_port=0,
    )
    server.start()
    try:
        with CrazyflieBridge(
            "a", server.uris[0], extpos_rate_hz=25.0, frame_offset_m=(1.0, 2.0, 0.0)
        ) as bridge:
            bridge.connect(5.0)
            with pytest.raises(BridgeError, match="not ready"):
                bridge.wait_ready(0.3)  # no external position yet: cannot be armed
            sent_before = server.state("cf1").counts.extpos
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.0:  # 1 s of poses at ~200 Hz
                now = time.monotonic()
                bridge.forward_pose(Pose([1.5, 2.5, 0.0], [0.0, 0.0, 0.0], now, "mocap"))
                time.sleep(0.005)  # the pose stream's own period
            # Rate-limited (exactly, on the station clock: test_extpos_is_rate_limited...):
            # newer poses replaced older ones, and every one sent reached the estimator.
            wait_until(lambda: bridge.stats().extpos_superseded > 0, 1.0, "rate limit")
            wait_until(
                lambda: (
                    server.state("cf1").counts.extpos - sent_before == bridge.stats().extpos_sent
                ),
                2.0,
                "the poses sent to arrive",
            )
            assert server.state("cf1").estimate_m == pytest.approx((0.5, 0.5, 0.0), abs=0.01)
            bridge.wait_ready(2.0)
            with pytest.raises(ValueError):
                bridge.forward_pose(Pose([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0))
    finally:
        server.stop()


def test_setpoints_are_resent_on_their_grid(sim: CrazyflieSimServer) -> None:
    clock = ManualClock()  # the station clock stands still unless the test moves it
    with CrazyflieBridge("a", sim.uris[0], clock=clock, setpoint_rate_hz=16.0) as bridge:
        bridge.connect(5.0)
        bridge.set_mode(FlightMode.GUIDED, 1.0)
        before = truth(sim, "cf1").counts.packets_in
        bridge.send_setpoint(velocity(0.0, 0.0))
        wait_until(lambda: bridge.telemetry().setpoints_sent == 1, 2.0, "the first at once")
        seen, expected = [], []
        for k in range(1, 33):  # 1 s of station time in half setpoint periods
            clock.advance(1 / 32)
            caught_up(bridge, clock)
            seen.append(bridge.telemetry().setpoints_sent)
            expected.append(1 + k // 2)
        assert seen == expected
        assert bridge.telemetry().max_setpoint_gap_s == 1 / 16
        bridge.stop_setpoints()
        wait_until(lambda: bridge.stats().streaming_since_s is None, 2.0, "the stream to stop")
        sent = bridge.telemetry().setpoints_sent
        clock.advance(1.0)
        caught_up(bridge, clock)
        assert bridge.telemetry().setpoints_sent == sent == 17
        assert truth(sim, "cf1").counts.packets_in > before


def test_extpos_is_rate_limited_on_the_station_clock() -> None:
    server = CrazyflieSimServer(
        [CrazyflieConfig(name="cf1", start_position_m=(0.5, 0.5, 0.0), estimator="extpos")],
        base_port=0,
    )
    server.start()
    clock = ManualClock()
    try:
        with CrazyflieBridge("a", server.uris[0], clock=clock, extpos_rate_hz=32.0) as bridge:
            bridge.connect(5.0)

            def forward() -> None:
                bridge.forward_pose(Pose([0.5, 0.5, 0.0], [0.0, 0.0, 0.0], clock(), "mocap"))

            for _ in range(20):
                forward()
            wait_until(
                lambda: bridge.stats().extpos_sent + bridge.stats().extpos_superseded >= 19,
                2.0,
                "the poses applied",
            )
            caught_up(bridge, clock)
            assert bridge.stats().extpos_sent == 1  # the first at once, the rest replaced
            forward()
            sent = []
            for _ in range(2):
                clock.advance(1 / 64)
                caught_up(bridge, clock)
                sent.append(bridge.stats().extpos_sent)
            assert sent == [1, 2]  # the newest pose, 1/32 s after the first
            wait_until(lambda: server.state("cf1").counts.extpos == 2, 2.0, "both poses")
    finally:
        server.stop()


def test_setpoints_are_validated_before_they_are_queued(sim: CrazyflieSimServer) -> None:
    with CrazyflieBridge("a", sim.uris[0]) as bridge:
        with pytest.raises(BridgeError, match="not connected"):
            bridge.send_setpoint(velocity(0.1, 0.0))
        bridge.connect(5.0)
        with pytest.raises(ValueError):
            bridge.send_setpoint(velocity(math.nan, 0.0))
        with pytest.raises(ValueError):
            bridge.send_setpoint(
                Setpoint(SetpointKind.VELOCITY_ACCEL, [40.0, 0.0, 0.0], [0.0, 0.0, 0.0])
            )
        with pytest.raises(ValueError):
            bridge.set_mode(FlightMode.OTHER, 1.0)
        with pytest.raises(CommandRejected, match="not armed"):
            bridge.takeoff(0.5, 1.0)


def test_connect_to_a_port_without_a_crazyflie_is_link_lost() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there now: ICMP port unreachable
    bridge = CrazyflieBridge("a", f"udp://127.0.0.1:{port}")
    with pytest.raises(LinkLost, match="Connection refused"):
        bridge.connect(30.0)  # the failure cflib reports (ICMP), not the timeout
    assert not bridge.telemetry().link_ok
    bridge.close()
    with pytest.raises(BridgeError, match="closed"):
        bridge.connect(1.0)


class _ExplodingCrazyflie:
    """A fake at the cflib call boundary whose open_link raises like a broken driver."""

    def __init__(self) -> None:
        from cflib.utils.callbacks import Caller

        self.connected = Caller()
        self.fully_connected = Caller()
        self.connection_failed = Caller()
        self.connection_lost = Caller()

        class _Stats:
            latency_updated = Caller()
            link_quality_updated = Caller()

        self.link_statistics = _Stats()

    def open_link(self, uri: str) -> Any:
        raise OSError("no Crazyradio found")

    def close_link(self) -> None:
        pass


def test_cflib_exceptions_become_bridge_errors_with_the_cause() -> None:
    bridge = CrazyflieBridge("a", "radio://0/80/2M", crazyflie_factory=_ExplodingCrazyflie)
    with pytest.raises(LinkLost) as info:
        bridge.connect(2.0)
    assert isinstance(info.value.__cause__, OSError)
    assert "no Crazyradio" in str(info.value)
    assert bridge.stats().cflib_errors == 1
    bridge.close()


def test_invalid_arguments_are_rejected() -> None:
    with pytest.raises(ValueError):
        CrazyflieBridge("a", "udp://127.0.0.1:1", setpoint_rate_hz=1.0)
    with pytest.raises(ValueError):
        CrazyflieBridge("a", "udp://127.0.0.1:1", state_period_ms=5)
    with pytest.raises(ValueError):
        CrazyflieBridge("a", "udp://127.0.0.1:1", frame_offset_m=(0.0, np.inf, 0.0))
    with pytest.raises(ValueError):
        CrazyflieBridge("a", "udp://127.0.0.1:1", params={"nodot": 1.0})
