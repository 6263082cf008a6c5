"""The simulated MAVLink vehicles: the core stepped by hand, the fleet over real UDP."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.errors import ConfigError
from sim.mavlink_vehicle import (
    FORCE_DISARM_MAGIC,
    GUIDED_RESPONSES,
    IDEAL_RESPONSE,
    SIGNING_NOTICE,
    TYPE_MASK_ACCEL,
    TYPE_MASK_POSITION,
    TYPE_MASK_VELOCITY,
    CopterMode,
    GuidedResponse,
    Px4Mode,
    SimFleet,
    SimVehicle,
    VehicleConfig,
)
from sim.sitl import build_fleet, build_parser, execute_command, grid_positions_ned

DT_S = 0.01
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
CMD = mavlink2  # MAV_CMD_* and MAV_RESULT_* live in the dialect module


class _Frames:
    """``file`` of a client MAVLink object: keeps what it packs."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def _client_mav(file: Any, key: bytes | None, sysid: int = 255) -> Any:
    mav = mavlink2.MAVLink(file, srcSystem=sysid, srcComponent=190)
    mav.robust_parsing = True
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return mav


def _parse(mav: Any, datagram: bytes) -> list[Any]:
    msgs = mav.parse_buffer(datagram) or []
    mav.buf, mav.buf_index = bytearray(), 0  # datagrams are independent
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


def _of(msgs: list[Any], msg_type: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == msg_type]


def _texts(msgs: list[Any]) -> list[str]:
    return [m.text for m in _of(msgs, "STATUSTEXT")]


def _setpoint(
    mask: int, *, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), target=1
):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target, 1, mavlink2.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0.0, 0.0
    )


class CoreLink:
    """A ground station wired straight to a :class:`SimVehicle` (no sockets, no clock)."""

    def __init__(self, vehicle: SimVehicle, key: bytes | None = None, sysid: int = 255) -> None:
        self.vehicle = vehicle
        self._out = _Frames()
        self.mav = _client_mav(self._out, key, sysid)
        self.log: list[Any] = []

    def send(self, msg: Any) -> Any:
        self.mav.send(msg)
        result = None
        for data in self._out.frames:
            result = self.vehicle.receive(data)
        self._out.frames.clear()
        return result

    def drain(self) -> list[Any]:
        msgs = [m for d in self.vehicle.pop_outgoing() for m in _parse(self.mav, d)]
        self.log.extend(msgs)
        return msgs

    def run(self, seconds: float, each_step: Callable[[], None] | None = None) -> list[Any]:
        msgs: list[Any] = []
        for _ in range(round(seconds / DT_S)):
            if each_step is not None:
                each_step()
            self.vehicle.step(DT_S)
            msgs.extend(self.drain())
        return msgs

    def command(self, command: int, *params: float, confirmation: int = 0, target: int = 1) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(mavlink2.MAVLink_command_long_message(target, 1, command, confirmation, *p))
        acks = [m for m in _of(self.drain(), "COMMAND_ACK") if m.command == command]
        assert len(acks) == 1, f"expected one ACK of {command}, got {acks}"
        return int(acks[0].result)

    def set_mode(self, mode: CopterMode) -> int:
        return self.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, float(mode))

    @property
    def state(self) -> Any:
        return self.vehicle.snapshot()


def _boot(**config: Any) -> CoreLink:
    config.setdefault("sysid", 1)
    return CoreLink(SimVehicle(VehicleConfig(**config)))


def _airborne(altitude_m: float = 2.0, **config: Any) -> CoreLink:
    """A vehicle past start-up, in GUIDED, armed, hovering at ``altitude_m``."""
    link = _boot(ready_after_s=0.0, **config)
    assert link.set_mode(CopterMode.GUIDED) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(CMD.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, altitude_m) == CMD.MAV_RESULT_ACCEPTED
    link.run(altitude_m / 0.5 + 3.0)
    assert abs(link.state.position_ned_m[2] + altitude_m) < 0.1
    return link


# ---------------------------------------------------------------------- the core


def test_start_up_reverts_guided_and_refuses_arming_until_ready() -> None:
    link = _boot(ready_after_s=1.0)
    early = link.run(0.5)
    ekf = _of(early, "EKF_STATUS_REPORT")[-1]
    assert not ekf.flags & mavlink2.EKF_POS_HORIZ_ABS
    assert (
        not _of(early, "SYS_STATUS")[-1].onboard_control_sensors_health
        & mavlink2.MAV_SYS_STATUS_AHRS
    )
    assert not _of(early, "LOCAL_POSITION_NED")  # no position yet, nothing to stream

    assert link.set_mode(CopterMode.GUIDED) == CMD.MAV_RESULT_ACCEPTED
    assert _of(link.log, "HEARTBEAT")[-1].custom_mode == CopterMode.GUIDED  # shows at once
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_FAILED
    assert "PreArm: Need Position Estimate" in _texts(link.log)
    link.run(0.35)
    assert link.state.mode is CopterMode.STABILIZE
    assert _of(link.log, "HEARTBEAT")[-1].custom_mode == CopterMode.STABILIZE
    assert "Mode change to GUIDED failed: requires position" in _texts(link.log)

    later = link.run(1.1)
    assert _of(later, "EKF_STATUS_REPORT")[-1].flags & mavlink2.EKF_POS_HORIZ_ABS
    health = _of(later, "SYS_STATUS")[-1].onboard_control_sensors_health
    assert health & mavlink2.MAV_SYS_STATUS_AHRS and health & mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    assert _of(later, "LOCAL_POSITION_NED")
    assert link.set_mode(CopterMode.GUIDED) == CMD.MAV_RESULT_ACCEPTED
    link.run(1.0)
    assert link.state.mode is CopterMode.GUIDED
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_ACCEPTED
    assert _of(link.log, "HEARTBEAT")[-1].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("mode", [CopterMode.LAND, CopterMode.BRAKE])
def test_arming_refused_in_a_mode_that_is_not_armable(mode: CopterMode) -> None:
    link = _boot(ready_after_s=0.0)
    assert link.set_mode(mode) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_FAILED
    assert not link.state.armed
    assert any(t.startswith("Arm: Mode") for t in _texts(link.log))


def test_takeoff_rules() -> None:
    link = _boot(ready_after_s=0.0)
    takeoff = (CMD.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6)
    assert link.command(*takeoff, 2.0) == CMD.MAV_RESULT_FAILED  # STABILIZE, disarmed
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(*takeoff, 2.0) == CMD.MAV_RESULT_FAILED  # armed, but STABILIZE
    assert link.set_mode(CopterMode.GUIDED) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(*takeoff, math.nan) == CMD.MAV_RESULT_DENIED
    assert link.command(*takeoff, -1.0) == CMD.MAV_RESULT_DENIED
    assert link.state.landed and not link.state.taking_off


def test_takeoff_climbs_at_one_metre_per_second_and_ignores_setpoints_on_the_way() -> None:
    link = _boot(ready_after_s=0.0)
    link.set_mode(CopterMode.GUIDED)
    link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert link.command(CMD.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 2.0) == CMD.MAV_RESULT_ACCEPTED
    climb: list[float] = []

    def push_sideways() -> None:
        link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(2.0, 0.0, 0.0)))
        climb.append(-link.state.velocity_ned_mps[2])

    link.run(1.0, push_sideways)
    assert not link.state.landed
    assert link.state.counts.setpoints_ignored_takeoff == 100
    assert link.state.position_ned_m[:2] == (0.0, 0.0)
    assert max(climb) <= 1.0 + 1e-9 and max(climb) > 0.9
    msgs = link.run(3.0)
    state = link.state
    assert abs(state.position_ned_m[2] + 2.0) < 0.1 and not state.taking_off
    assert _of(msgs, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    # Once at altitude, setpoints are taken again (acting through the fitted loop).
    link.run(1.0, lambda: link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(1.0, 0.0, 0.0))))
    assert link.state.velocity_ned_mps[0] > 0.5


def test_velocity_setpoint_moves_at_the_commanded_velocity_in_ned() -> None:
    link = _airborne()
    start = np.array(link.state.position_ned_m)
    velocity = (1.0, -2.0, -0.5)  # north, west, up
    msgs = link.run(6.0, lambda: link.send(_setpoint(TYPE_MASK_VELOCITY, vel=velocity)))
    assert np.allclose(link.state.velocity_ned_mps, velocity, atol=1e-3)
    moved = np.array(link.state.position_ned_m) - start
    assert moved[0] > 4.5 and moved[1] < -9.0 and moved[2] < -2.25
    last = _of(msgs, "LOCAL_POSITION_NED")[-1]
    assert np.allclose([last.vx, last.vy, last.vz], velocity, atol=0.01)
    age_s = link.state.time_s - last.time_boot_ms / 1000.0
    then = np.array(link.state.position_ned_m) - age_s * np.array(velocity)
    assert np.allclose([last.x, last.y, last.z], then, atol=5e-3)
    assert link.state.counts.setpoints_accepted == 600


def test_acceleration_and_speed_limits_hold() -> None:
    link = _airborne(max_accel_mps2=2.0, max_speed_mps=4.0)
    accels: list[float] = []
    speeds: list[float] = []

    def record() -> None:
        accels.append(float(np.linalg.norm(link.state.accel_ned_mps2[:2])))
        speeds.append(float(np.linalg.norm(link.state.velocity_ned_mps[:2])))

    def fast() -> None:
        link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(10.0, 10.0, 0.0)))
        record()

    link.run(5.0, fast)
    assert max(accels) <= 2.0 + 1e-9 and max(accels) > 1.9
    assert max(speeds) <= 4.0 + 1e-9 and speeds[-1] > 3.99
    accels.clear()

    def hard_brake() -> None:
        link.send(_setpoint(TYPE_MASK_ACCEL, acc=(-50.0, 0.0, 0.0)))
        record()

    link.run(1.0, hard_brake)
    assert max(accels) <= 2.0 + 1e-9 and accels[-1] > 1.99

    def climb_fast() -> None:
        link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(0.0, 0.0, -10.0)))

    link.run(4.0, climb_fast)
    assert -2.5 - 1e-9 <= link.state.velocity_ned_mps[2] < -2.45


def test_guid_timeout_brakes_to_a_hover_three_seconds_after_the_last_setpoint() -> None:
    link = _airborne()
    link.run(2.5, lambda: link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(2.0, 0.0, 0.0))))
    link.run(2.4)
    assert link.state.velocity_ned_mps[0] == pytest.approx(2.0, abs=1e-3)
    link.run(3.5)
    assert np.linalg.norm(link.state.velocity_ned_mps) < 0.05
    held = link.state.position_ned_m
    link.run(2.0)
    assert np.allclose(link.state.position_ned_m, held, atol=0.05)


def test_position_setpoint_is_tracked() -> None:
    link = _airborne()
    target = (3.0, -2.0, -4.0)
    link.run(10.0, lambda: link.send(_setpoint(TYPE_MASK_POSITION, pos=target)))
    assert np.allclose(link.state.position_ned_m, target, atol=0.05)


def test_setpoints_are_dropped_outside_guided() -> None:
    link = _airborne()
    assert link.set_mode(CopterMode.LOITER) == CMD.MAV_RESULT_ACCEPTED
    held = link.state.position_ned_m
    msgs = link.run(2.0, lambda: link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(3.0, 0.0, 0.0))))
    assert np.allclose(link.state.position_ned_m, held, atol=0.02)
    assert link.state.counts.setpoints_ignored_mode == 200
    assert not _of(msgs, "COMMAND_ACK") and not _of(msgs, "STATUSTEXT")  # dropped silently


def test_nonfinite_and_misaddressed_setpoints_are_dropped() -> None:
    link = _airborne()
    link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(math.nan, 0.0, 0.0)))
    link.send(_setpoint(TYPE_MASK_ACCEL, acc=(0.0, math.inf, 0.0)))
    link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(1.0, 0.0, 0.0), target=7))
    link.send(_setpoint(0b111111111000 ^ 0b1, pos=(1.0, 1.0, 1.0)))  # partial position mask
    link.run(1.0)
    counts = link.state.counts
    assert (counts.nonfinite_dropped, counts.wrong_target, counts.setpoints_unsupported) == (
        2,
        1,
        1,
    )
    assert counts.setpoints_accepted == 0
    assert np.linalg.norm(link.state.velocity_ned_mps) < 1e-3


def test_land_descends_at_half_a_metre_per_second_and_disarms() -> None:
    link = _airborne(altitude_m=2.0)
    assert link.command(CMD.MAV_CMD_NAV_LAND) == CMD.MAV_RESULT_ACCEPTED
    assert link.state.mode is CopterMode.LAND
    msgs = link.run(2.0)
    assert link.state.velocity_ned_mps[2] == pytest.approx(0.5, abs=5e-3)
    assert _of(msgs, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink2.MAV_LANDED_STATE_LANDING
    link.run(3.0)
    state = link.state
    assert state.landed and not state.armed and state.position_ned_m[2] == 0.0
    assert not _of(link.log, "HEARTBEAT")[-1].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def test_disarm_in_flight_needs_force_and_then_falls_and_stays_down() -> None:
    link = _airborne(altitude_m=3.0)
    arm = CMD.MAV_CMD_COMPONENT_ARM_DISARM
    assert link.command(arm, 0.0) == CMD.MAV_RESULT_FAILED
    assert link.state.armed
    assert link.command(arm, 0.0, FORCE_DISARM_MAGIC) == CMD.MAV_RESULT_ACCEPTED
    assert not link.state.armed and link.state.falling
    assert _of(link.log, "HEARTBEAT")[-1].system_status == mavlink2.MAV_STATE_CRITICAL
    link.run(0.5)
    assert link.state.velocity_ned_mps[2] == pytest.approx(0.5 * 9.80665, abs=1e-3)  # free fall
    link.run(1.0)  # 3 m take 0.78 s
    state = link.state
    assert state.landed and not state.armed and not state.falling
    assert state.position_ned_m[2] == 0.0 and state.velocity_ned_mps == (0.0, 0.0, 0.0)
    link.run(1.0, lambda: link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(0.0, 0.0, -1.0))))
    assert link.state.position_ned_m[2] == 0.0


def test_auto_disarm_after_ten_seconds_on_the_ground() -> None:
    link = _boot(ready_after_s=0.0)
    link.set_mode(CopterMode.GUIDED)
    link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    link.run(9.9)
    assert link.state.armed
    link.run(0.2)
    assert not link.state.armed


def test_battery_drains_while_armed_and_can_be_set() -> None:
    link = _boot(ready_after_s=0.0, battery_flight_s=60.0)
    link.run(3.0)
    assert link.state.battery_fraction == 1.0  # disarmed: no drain
    link.set_mode(CopterMode.GUIDED)
    link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    link.run(6.0)
    assert link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == CMD.MAV_RESULT_ACCEPTED
    assert link.state.battery_fraction == pytest.approx(0.9, abs=1e-6)
    sys_status = _of(link.run(1.1), "SYS_STATUS")[-1]
    assert sys_status.voltage_battery == pytest.approx((13.2 + 3.6 * 0.9) * 1000.0, abs=1)
    assert sys_status.battery_remaining == 90
    link.vehicle.set_battery_fraction(0.5)
    msgs = link.run(1.0)
    battery = _of(msgs, "BATTERY_STATUS")[-1]
    assert battery.voltages[:4] == [3750] * 4 and battery.voltages[4] == 65535
    assert battery.battery_remaining == 50 and _of(msgs, "SYS_STATUS")[-1].voltage_battery == 15000
    with pytest.raises(ConfigError):
        link.vehicle.set_battery_fraction(1.5)


def test_command_retries_are_answered_without_acting_twice() -> None:
    link = _boot(ready_after_s=0.0)
    link.set_mode(CopterMode.GUIDED)
    link.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    takeoff = (CMD.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 1.0)
    assert link.command(*takeoff) == CMD.MAV_RESULT_ACCEPTED
    link.run(0.5)
    assert link.command(*takeoff, confirmation=1) == CMD.MAV_RESULT_ACCEPTED  # the retry
    assert link.command(*takeoff, confirmation=2) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(*takeoff) == CMD.MAV_RESULT_FAILED  # a new takeoff, while flying
    link.run(2.5)
    assert abs(link.state.position_ned_m[2] + 1.0) < 0.1


def test_requests_parameters_and_unknown_commands() -> None:
    link = _boot(ready_after_s=0.0)
    link.run(0.1)
    assert link.command(CMD.MAV_CMD_REQUEST_MESSAGE, 148.0) == CMD.MAV_RESULT_ACCEPTED
    version = _of(link.log, "AUTOPILOT_VERSION")[-1]
    assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert link.command(CMD.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0) == CMD.MAV_RESULT_ACCEPTED
    assert link.command(CMD.MAV_CMD_DO_SET_SERVO, 1.0, 1500.0) == CMD.MAV_RESULT_UNSUPPORTED
    assert link.command(CMD.MAV_CMD_SET_MESSAGE_INTERVAL, 9999.0, 1e5) == CMD.MAV_RESULT_FAILED
    assert link.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, 3.0) == CMD.MAV_RESULT_FAILED  # AUTO

    link.send(mavlink2.MAVLink_param_request_list_message(1, 1))
    values = _of(link.drain(), "PARAM_VALUE")
    names = {v.param_id: v.param_value for v in values}
    assert names["GUID_TIMEOUT"] == 3.0 and all(v.param_count == len(values) for v in values)
    link.send(mavlink2.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, 9))
    assert _of(link.drain(), "PARAM_VALUE")[0].param_value == 1.0
    link.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"GUID_TIMEOUT", -1))
    assert _of(link.drain(), "PARAM_VALUE")[0].param_value == 1.0


def test_external_poses_are_counted() -> None:
    link = _boot(ready_after_s=0.0)
    link.send(mavlink2.MAVLink_vision_position_estimate_message(1, 1.0, 2.0, -1.0, 0.0, 0.0, 0.1))
    link.send(mavlink2.MAVLink_vision_position_estimate_message(2, math.nan, 2.0, -1.0, 0, 0, 0))
    zeros21 = [0.0] * 21
    link.send(
        mavlink2.MAVLink_odometry_message(
            1, 1, 8, 1.0, 2.0, -1.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, zeros21, zeros21
        )
    )
    link.send(mavlink2.MAVLink_set_gps_global_origin_message(1, -353632610, 1491652300, 584000))
    counts = link.state.counts
    assert (counts.vision_position_estimates, counts.odometry, counts.gps_global_origins) == (
        1,
        1,
        1,
    )
    assert counts.nonfinite_dropped == 1


def test_signing_accepts_only_the_right_key() -> None:
    vehicle = SimVehicle(VehicleConfig(sysid=1, ready_after_s=0.0, signing_key=KEY))
    signed = CoreLink(vehicle, key=KEY)
    unsigned = CoreLink(vehicle, sysid=254)
    wrong = CoreLink(vehicle, key=OTHER_KEY, sysid=253)
    mode = mavlink2.MAVLink_command_long_message(
        1, 1, CMD.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0
    )

    result = unsigned.send(mode)
    assert (result.accepted, result.rejected) == (0, 1)
    (notice,) = [m for d in result.reply_to_sender for m in _parse(unsigned.mav, d)]
    assert notice.text == SIGNING_NOTICE
    assert wrong.send(mode).reply_to_sender == ()  # the notice goes out once
    assert vehicle.mode is CopterMode.STABILIZE and not signed.drain()
    assert vehicle.snapshot().counts.signature_rejected == 2

    assert signed.send(mode).accepted == 1
    assert vehicle.mode is CopterMode.GUIDED
    out = vehicle.pop_outgoing()
    assert all(d[2] & mavlink2.MAVLINK_IFLAG_SIGNED for d in out)  # everything sent is signed
    # A client with the key verifies the signatures; a wrong key rejects every frame.
    assert [m.get_type() for d in out for m in _parse(signed.mav, d)] == [
        "HEARTBEAT",
        "COMMAND_ACK",
    ]
    assert [m for d in out for m in _parse(wrong.mav, d)] == []
    # Replaying a signed frame does not work either.
    signed.mav.send(_setpoint(TYPE_MASK_VELOCITY))
    frame = signed._out.frames.pop()
    assert vehicle.receive(frame).accepted == 1 and vehicle.receive(frame).rejected == 1


def test_pose_streams_of_a_fleet_are_in_phase_whenever_they_were_requested() -> None:
    a, b = _boot(ready_after_s=0.5), _boot(ready_after_s=0.5, sysid=2)
    interval = CMD.MAV_CMD_SET_MESSAGE_INTERVAL
    assert a.command(interval, 32.0, 25_000.0) == CMD.MAV_RESULT_ACCEPTED
    sent: dict[int, list[int]] = {1: [], 2: []}

    def step_both(seconds: float) -> None:
        for _ in range(round(seconds / DT_S)):
            for link in (a, b):
                link.vehicle.step(DT_S)
                for m in _of(link.drain(), "LOCAL_POSITION_NED"):
                    sent[link.vehicle.sysid].append(m.time_boot_ms)

    step_both(0.33)  # b asks 330 ms after a (both before ready), then again after ready
    assert b.command(interval, 32.0, 25_000.0, target=2) == CMD.MAV_RESULT_ACCEPTED
    step_both(0.5)
    assert b.command(interval, 32.0, 25_000.0, target=2) == CMD.MAV_RESULT_ACCEPTED
    step_both(1.0)
    # Every pose leaves on a multiple of the interval of the shared clock (to the 10 ms
    # physics step), so both vehicles' streams arrive together.
    assert len(sent[1]) >= 30 and sent[2][-20:] == sent[1][-20:]
    assert all(t % 25 < 10 for t in sent[1] + sent[2])


def test_pose_off_and_garbage_faults_in_the_core() -> None:
    link = _boot(ready_after_s=0.0)
    link.vehicle.set_pose_stream(False)
    msgs = link.run(1.0)
    assert not _of(msgs, "LOCAL_POSITION_NED") and len(_of(msgs, "HEARTBEAT")) >= 1
    assert _of(msgs, "GLOBAL_POSITION_INT")
    link.vehicle.set_pose_stream(True)
    assert len(_of(link.run(1.0), "LOCAL_POSITION_NED")) == 20

    link.vehicle.queue_garbage(5)
    raw = link.vehicle.pop_outgoing()
    assert len(raw) == 10
    poses = [m for d in raw for m in _parse(link.mav, d) if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(poses) == 5 and all(math.isnan(p.x) and math.isnan(p.vz) for p in poses)
    with pytest.raises(ConfigError):
        link.vehicle.queue_garbage(0)
    with pytest.raises(ConfigError):
        link.vehicle.set_push((0.0, math.nan, 0.0))


def test_push_disturbs_a_hovering_vehicle() -> None:
    link = _airborne()
    link.vehicle.set_push((0.6, 0.0, 0.0))
    link.run(5.0)
    # The position hold leaves a steady offset push / (k_v k_p) = 0.2 m downwind.
    assert link.state.position_ned_m[0] == pytest.approx(0.2, abs=0.03)


def test_config_is_strict() -> None:
    with pytest.raises(ConfigError, match="sysid"):
        VehicleConfig(sysid=255)
    with pytest.raises(ConfigError, match="start_position"):
        VehicleConfig(sysid=1, start_position_ned_m=(0.0, 0.0, -1.0))
    with pytest.raises(ConfigError, match="signing_key"):
        VehicleConfig(sysid=1, signing_key=b"short")
    with pytest.raises(ConfigError, match="max_accel"):
        VehicleConfig(sysid=1, max_accel_mps2=0.0)


# ---------------------------------------------------------------------- over UDP


class UdpGcs:
    """A minimal MAVLink 2 ground station on its own UDP socket (udpout-like)."""

    def __init__(self, port: int, key: bytes | None = None, sysid: int = 255) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = ("127.0.0.1", port)
        self.mav = _client_mav(self, key, sysid)
        self.raw_datagrams = 0
        self.seen: list[Any] = []

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    def heartbeat(self) -> None:
        self.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))

    def receive(self, timeout_s: float) -> list[Any]:
        """Everything that arrives within ``timeout_s`` (at least one wait)."""
        deadline = time.monotonic() + timeout_s
        msgs: list[Any] = []
        while (remaining := deadline - time.monotonic()) > 0:
            self.sock.settimeout(remaining)
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                break
            self.raw_datagrams += 1
            msgs.extend(_parse(self.mav, data))
        self.seen.extend(msgs)
        return msgs

    def wait_for(self, predicate: Callable[[Any], bool], timeout_s: float = 3.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            self.sock.settimeout(remaining)
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                break
            self.raw_datagrams += 1
            for msg in _parse(self.mav, data):
                self.seen.append(msg)
                if predicate(msg):
                    return msg
        raise AssertionError("no matching message before the deadline")

    def command(self, command: int, *params: float, timeout_s: float = 2.0) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(mavlink2.MAVLink_command_long_message(0, 0, command, 0, *p))
        ack = self.wait_for(
            lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s
        )
        return int(ack.result)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def make_fleet() -> Iterator[Callable[..., SimFleet]]:
    fleets: list[SimFleet] = []
    clients: list[UdpGcs] = []

    def make(count: int = 1, **config: Any) -> SimFleet:
        configs = [VehicleConfig(sysid=1 + i, **config) for i in range(count)]
        fleet = SimFleet(configs, base_port=0)
        fleet.start()
        fleets.append(fleet)
        return fleet

    make.clients = clients  # type: ignore[attr-defined]
    yield make
    for client in clients:
        client.close()
    for fleet in fleets:
        fleet.stop()


def _gcs(make_fleet: Any, fleet: SimFleet, index: int = 0, **kwargs: Any) -> UdpGcs:
    client = UdpGcs(fleet.addresses[index][1][1], **kwargs)
    make_fleet.clients.append(client)
    return client


def test_fleet_over_udp_start_up_and_flight(make_fleet: Any) -> None:
    fleet = make_fleet(2, ready_after_s=1.5)
    gcs = [_gcs(make_fleet, fleet, i) for i in range(2)]
    for client in gcs:
        client.heartbeat()
    # ATTITUDE streams at 4 Hz: the quickest sign that the vehicle answers this client.
    firsts = [g.wait_for(lambda m: m.get_type() == "ATTITUDE") for g in gcs]
    assert [m.get_srcSystem() for m in firsts] == [1, 2]

    first = gcs[0]
    assert first.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == CMD.MAV_RESULT_ACCEPTED
    # The HEARTBEAT that shows GUIDED goes out just before the ACK.
    assert _of(first.seen, "HEARTBEAT")[-1].custom_mode == 4
    first.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "requires position" in m.text)
    beat = first.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 0)
    assert beat.type == mavlink2.MAV_TYPE_QUADROTOR
    assert beat.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    first.wait_for(
        lambda m: m.get_type() == "EKF_STATUS_REPORT" and m.flags & mavlink2.EKF_POS_HORIZ_ABS
    )
    assert first.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == CMD.MAV_RESULT_ACCEPTED
    assert first.command(CMD.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == CMD.MAV_RESULT_ACCEPTED
    assert first.command(CMD.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, 0.5) == CMD.MAV_RESULT_ACCEPTED
    first.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -0.4, timeout_s=4.0)
    states = fleet.state()
    assert states[0].vehicle.armed and not states[1].vehicle.armed
    assert states[0].peer == first.sock.getsockname()
    assert states[1].vehicle.position_ned_m == (0.0, 0.0, 0.0)
    assert states[0].vehicle.counts.gcs_heartbeats == 1


def _rate_hz(client: UdpGcs, msg_type: str, window_s: float) -> float:
    msgs = [m for m in client.receive(window_s) if m.get_type() == msg_type]
    if len(msgs) < 2:
        return 0.0
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    return (len(msgs) - 1) / span_s


def test_set_message_interval_changes_the_local_position_rate(make_fleet: Any) -> None:
    fleet = make_fleet(1, ready_after_s=0.0)
    gcs = _gcs(make_fleet, fleet)
    gcs.heartbeat()
    gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")
    assert _rate_hz(gcs, "LOCAL_POSITION_NED", 0.8) == pytest.approx(20.0, rel=0.1)
    interval = CMD.MAV_CMD_SET_MESSAGE_INTERVAL
    assert gcs.command(interval, 32.0, 20_000.0) == CMD.MAV_RESULT_ACCEPTED
    assert _rate_hz(gcs, "LOCAL_POSITION_NED", 0.8) == pytest.approx(50.0, rel=0.1)
    assert gcs.command(interval, 32.0, -1.0) == CMD.MAV_RESULT_ACCEPTED
    gcs.receive(0.05)  # whatever was already in flight
    assert not [m for m in gcs.receive(0.4) if m.get_type() == "LOCAL_POSITION_NED"]
    assert gcs.command(interval, 32.0, 0.0) == CMD.MAV_RESULT_ACCEPTED
    assert _rate_hz(gcs, "LOCAL_POSITION_NED", 0.8) == pytest.approx(20.0, rel=0.1)


def test_signing_over_udp(make_fleet: Any) -> None:
    fleet = make_fleet(1, ready_after_s=0.0, signing_key=KEY)
    intruder = _gcs(make_fleet, fleet, sysid=250)
    intruder.send(
        mavlink2.MAVLink_command_long_message(1, 1, CMD.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    )
    notice = intruder.wait_for(lambda m: m.get_type() == "STATUSTEXT")
    assert notice.text == SIGNING_NOTICE and notice._header.incompat_flags & 1
    gcs = _gcs(make_fleet, fleet, key=KEY)
    gcs.heartbeat()
    gcs.wait_for(lambda m: m.get_type() == "ATTITUDE")  # signed, and verified by the client
    assert gcs.command(CMD.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == CMD.MAV_RESULT_ACCEPTED
    (state,) = fleet.state()
    assert state.vehicle.mode is CopterMode.GUIDED and state.vehicle.counts.signature_rejected == 1
    assert state.peer == gcs.sock.getsockname()  # the intruder never became the peer


def test_fault_injection_over_udp(make_fleet: Any) -> None:
    fleet = make_fleet(2, ready_after_s=0.0)
    gcs = _gcs(make_fleet, fleet, 1)
    gcs.heartbeat()
    gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")

    fleet.cut(2)
    gcs.receive(0.05)
    gcs.raw_datagrams = 0
    gcs.send(
        mavlink2.MAVLink_command_long_message(2, 1, CMD.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0)
    )
    gcs.receive(0.5)
    assert gcs.raw_datagrams == 0
    (_, state) = fleet.state()
    assert state.link_cut and state.vehicle.mode is CopterMode.STABILIZE
    assert state.link.dropped_while_cut > 10
    fleet.restore(2)
    gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")

    fleet.pose_off(2)
    gcs.receive(0.05)
    msgs = gcs.receive(1.1)
    assert not _of(msgs, "LOCAL_POSITION_NED") and _of(msgs, "HEARTBEAT")
    fleet.pose_on(2)
    gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED")

    fleet.set_battery(2, 0.25)
    gcs.wait_for(lambda m: m.get_type() == "SYS_STATUS" and m.battery_remaining == 25)
    fleet.push(2, (0.0, 0.5, 0.0))
    fleet.garbage(2, 3)
    gcs.raw_datagrams = 0
    msgs = gcs.receive(0.3)
    nan_poses = [m for m in _of(msgs, "LOCAL_POSITION_NED") if math.isnan(m.x)]
    assert len(nan_poses) == 3 and gcs.raw_datagrams >= 6
    (first, second) = fleet.state()
    assert second.vehicle.push_ned_mps2 == (0.0, 0.5, 0.0) and first.vehicle.push_ned_mps2 == (
        0,
        0,
        0,
    )
    with pytest.raises(ConfigError):
        fleet.cut(9)


def test_fixed_output_gets_traffic_without_speaking_first() -> None:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(2.0)
    fleet = SimFleet(
        [VehicleConfig(sysid=1 + i, ready_after_s=0.0) for i in range(2)],
        base_port=0,
        outputs=[listener.getsockname()],  # one output shared by both vehicles
    )
    try:
        fleet.start()
        mav = _client_mav(None, None)
        senders: set[int] = set()
        deadline = time.monotonic() + 3.0
        while senders != {1, 2} and time.monotonic() < deadline:
            senders.update(m.get_srcSystem() for m in _parse(mav, listener.recv(65535)))
        assert senders == {1, 2}
        assert all(s.peer is None for s in fleet.state())
    finally:
        fleet.stop()
        listener.close()


def test_sitl_command_protocol(make_fleet: Any) -> None:
    fleet = make_fleet(2, ready_after_s=0.0)
    assert execute_command(fleet, "cut 2") == ("ok cut 2", False)
    assert execute_command(fleet, "restore 2") == ("ok restore 2", False)
    assert execute_command(fleet, "pose-off 1")[0] == "ok pose-off 1"
    assert execute_command(fleet, "push 1 0.5 0 -0.1")[0] == "ok push 1 0.5 0 -0.1"
    assert execute_command(fleet, "battery 1 0.3")[0] == "ok battery 1 0.3"
    assert execute_command(fleet, "garbage 1 2")[0] == "ok garbage 1 2"
    answer, quit_now = execute_command(fleet, "state")
    assert answer.startswith("ok state ") and not quit_now
    vehicles = json.loads(answer.removeprefix("ok state "))["vehicles"]
    assert [v["sysid"] for v in vehicles] == [1, 2]
    assert vehicles[0]["battery_fraction"] == 0.3 and vehicles[0]["push_ned_mps2"] == [0.5, 0, -0.1]
    assert not vehicles[0]["pose_stream_enabled"] and vehicles[0]["mode"] == "STABILIZE"
    assert set(vehicles[0]["counts"]) >= {"setpoints_accepted", "signature_rejected"}
    for line, answer in [
        ("cut 9", "error unknown vehicle 9"),
        ("cut x", "error unknown vehicle x"),
        ("battery 1 1.5", "error battery"),
        ("push 1 nan 0 0", "error push"),
        ("garbage 1 0", "error garbage"),
        ("fly 1", "error unknown command"),
        ("cut", "error cut takes 1"),
    ]:
        assert execute_command(fleet, line)[0].startswith(answer), line
    assert execute_command(fleet, "quit") == ("ok quit", True)


def test_sitl_arguments() -> None:
    args = build_parser().parse_args(["--vehicles", "3", "--positions-ned", "0,0;1,0;0,1"])
    assert build_fleet(args) is not None
    assert grid_positions_ned(4) == [(0.0, 0.0), (0.0, 2.0), (2.0, 0.0), (2.0, 2.0)]
    for argv, key in [
        (["--vehicles", "2", "--positions-ned", "0,0"], "positions_ned"),
        (["--vehicles", "1", "--signing-key", "abcd"], "signing_key"),
        (["--vehicles", "2", "--out", "127.0.0.1:1", "--out", "a:2", "--out", "b:3"], "out"),
        (["--vehicles", "1", "--out", "nohost"], "out"),
        (["--vehicles", "0"], "vehicles"),
        (["--vehicles", "1", "--max-speed", "-1"], "max_speed"),
    ]:
        with pytest.raises(ConfigError, match=key):
            build_fleet(build_parser().parse_args(argv))


def test_sitl_process_outlives_its_stdin_and_exits_cleanly_on_sigterm() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.sitl", "--vehicles", "1", "--base-port", "0"],
        cwd=Path(__file__).resolve().parents[2],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    watchdog = threading.Timer(30.0, proc.kill)  # never hang the suite on a stuck child
    watchdog.start()
    gcs = None
    try:
        assert proc.stdout is not None and proc.stdin is not None
        vehicle_line, ready_line = proc.stdout.readline(), proc.stdout.readline()
        assert vehicle_line.startswith("vehicle 1 udp:127.0.0.1:") and ready_line == "ready\n"
        proc.stdin.close()  # end of input is not a quit
        gcs = UdpGcs(int(vehicle_line.rsplit(":", 1)[1]))
        gcs.heartbeat()
        assert gcs.wait_for(lambda m: m.get_type() == "ATTITUDE").get_srcSystem() == 1
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
    finally:
        watchdog.cancel()
        if gcs is not None:
            gcs.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize(
    ("autopilot", "response"), [("ardupilot", None), ("px4", None), ("ardupilot", "ideal")]
)
def test_velocity_targets_act_through_the_fitted_loop_a_dead_time_later(
    autopilot: str, response: str | None
) -> None:
    """The response of GUIDED / OFFBOARD targets is the one fitted to real SITL: nothing
    until the dead time, then the first-order step 1 - exp(-(t - θ) / τ)."""
    config: dict[str, Any] = {"autopilot": autopilot}
    if response == "ideal":
        config["response"] = IDEAL_RESPONSE
    fitted = config.get("response") or GUIDED_RESPONSES[autopilot]
    if autopilot == "px4":
        from tests.sim.test_px4_personality import _taken_off

        px4 = _taken_off()
        px4.run(0.5, px4.hover_setpoint)
        assert px4.px4_mode(Px4Mode.OFFBOARD) == CMD.MAV_RESULT_ACCEPTED
        px4.run(3.0, px4.hover_setpoint)
        link: CoreLink = px4
    else:
        link = _airborne(**config)
    assert abs(link.state.velocity_ned_mps[0]) < 1e-3
    speeds: list[float] = []

    def send() -> None:
        link.send(_setpoint(TYPE_MASK_VELOCITY, vel=(1.0, 0.0, 0.0)))
        speeds.append(link.state.velocity_ned_mps[0])

    link.run(fitted.dead_time_s + 3.0 * fitted.time_constant_s, send)
    t = DT_S * np.arange(len(speeds))  # speeds[i]: before step i, i.e. at t[i]
    expected = 1.0 - np.exp(-np.clip(t - fitted.dead_time_s, 0.0, None) / fitted.time_constant_s)
    assert np.max(np.abs(np.array(speeds) - expected)) < 0.03
    if fitted.dead_time_s > 0.0:
        early = np.array(speeds)[t < fitted.dead_time_s]
        assert len(early) > 10 and np.max(np.abs(early)) < 1e-3


def test_a_response_with_an_impossible_value_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"vehicle\.response"):
        VehicleConfig(sysid=1, response=GuidedResponse(time_constant_s=0.0, dead_time_s=0.1))
    with pytest.raises(ConfigError, match=r"vehicle\.response"):
        VehicleConfig(sysid=1, response=GuidedResponse(time_constant_s=0.5, dead_time_s=1.5))
