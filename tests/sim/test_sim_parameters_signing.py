"""The simulated autopilot's parameters and SETUP_SIGNING, driven frame by frame."""

from __future__ import annotations

import struct
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim.mavlink_vehicle import (
    ARDUCOPTER_PARAMETERS,
    PX4_PARAMETERS,
    CopterMode,
    SimVehicle,
    VehicleConfig,
    param_value_from_field,
    param_wire_value,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
EPOCH_UNIX_S = 1420070400
DT_S = 0.01


class _Frames:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Gcs:
    """A ground station wired straight to one :class:`SimVehicle` (no sockets)."""

    def __init__(self, vehicle: SimVehicle, *, sysid: int = 255, key: bytes | None = None):
        self.vehicle = vehicle
        self._out = _Frames()
        self.mav = mavlink2.MAVLink(self._out, srcSystem=sysid, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.sign_with(key, link_id=sysid % 8)

    def sign_with(self, key: bytes | None, *, link_id: int = 0) -> None:
        signing = self.mav.signing
        signing.secret_key = key
        signing.sign_outgoing = key is not None
        signing.link_id = link_id
        signing.timestamp = int((time.time() - EPOCH_UNIX_S) * 100_000)

    def send(self, msg: Any) -> Any:
        self.mav.send(msg)
        results = [self.vehicle.receive(frame) for frame in self._out.frames]
        self._out.frames.clear()
        return results[-1]

    def received(self) -> list[Any]:
        """What the vehicle sent since the last call, parsed with this station's key."""
        out = []
        for frame in self.vehicle.pop_outgoing():
            for msg in self.mav.parse_buffer(frame) or []:
                if msg.get_type() != "BAD_DATA":
                    out.append(msg)
        return out

    def set_mode(self, mode: CopterMode) -> list[int]:
        self.send(mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, int(mode), 0, 0, 0, 0, 0))
        return [int(m.result) for m in self.received() if m.get_type() == "COMMAND_ACK"]

    def setup_signing(self, key: bytes, timestamp: int | None = None) -> Any:
        stamp = int((time.time() - EPOCH_UNIX_S) * 100_000) if timestamp is None else timestamp
        return self.send(mavlink2.MAVLink_setup_signing_message(1, 1, list(key), stamp))

    def read(self, name: str) -> Any:
        self.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        values = [m for m in self.received() if m.get_type() == "PARAM_VALUE"]
        return values[0] if values else None


def _vehicle(**config: Any) -> SimVehicle:
    return SimVehicle(VehicleConfig(sysid=1, ready_after_s=0.0, **config))


def test_parameters_are_arducopters_measured_defaults_with_their_types() -> None:
    vehicle = _vehicle(max_speed_mps=5.0, max_accel_mps2=3.0)
    gcs = Gcs(vehicle)
    gcs.send(mavlink2.MAVLink_param_request_list_message(1, 1))
    values = {m.param_id: m for m in gcs.received() if m.get_type() == "PARAM_VALUE"}
    assert len(values) == len(ARDUCOPTER_PARAMETERS)
    expected = {name: (value, kind) for name, value, kind in ARDUCOPTER_PARAMETERS}
    for name in ("FS_GCS_ENABLE", "GUID_TIMEOUT", "FENCE_ENABLE", "PSC_JERK_XY", "ANGLE_MAX"):
        assert (values[name].param_value, values[name].param_type) == expected[name]
    assert values["FS_GCS_ENABLE"].param_type == mavlink2.MAV_PARAM_TYPE_INT8
    # The speed and acceleration limits are the vehicle's own physics.
    assert values["WPNAV_SPEED"].param_value == 500.0
    assert values["WPNAV_ACCEL"].param_value == 300.0
    assert values["MAV_SYSID"].param_value == 1.0


def test_read_by_name_unknown_names_and_set() -> None:
    gcs = Gcs(_vehicle())
    assert gcs.read("ARMING_ACCTHRESH") is None  # not simulated: no answer, as the stacks do
    guid = gcs.read("GUID_TIMEOUT")
    assert (guid.param_value, guid.param_count) == (3.0, len(ARDUCOPTER_PARAMETERS))
    gcs.send(mavlink2.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 5.0, 2))
    assert [m.param_value for m in gcs.received() if m.get_type() == "PARAM_VALUE"] == [5.0]
    assert gcs.read("FS_GCS_ENABLE").param_value == 5.0
    gcs.send(mavlink2.MAVLink_param_set_message(1, 1, b"MAV_SYSID", 9.0, 4))
    assert gcs.read("MAV_SYSID").param_value == 1.0  # read-only


@given(st.sampled_from(PX4_PARAMETERS), st.integers(0, 2**31 - 1))
def test_px4_values_travel_bytewise(parameter: tuple[str, float, int], value: int) -> None:
    _, _, kind = parameter
    field = struct.pack("<f", param_wire_value("px4", kind, value))
    if kind == mavlink2.MAV_PARAM_TYPE_INT32:
        assert field == struct.pack("<i", value)  # the integer's own bytes
        assert param_value_from_field("px4", kind, field) == float(value)
    else:  # a float parameter is a float32
        assert param_value_from_field("px4", kind, field) == float(np.float32(value))
    assert param_wire_value("ardupilot", kind, value) == float(value)  # ArduPilot casts


def test_px4_table_is_what_px4_1_16_reports() -> None:
    table = {name: (value, kind) for name, value, kind in PX4_PARAMETERS}
    assert table["COM_OF_LOSS_T"] == (1.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    assert table["COM_OBL_RC_ACT"] == (0.0, mavlink2.MAV_PARAM_TYPE_INT32)
    assert table["COM_DL_LOSS_T"] == (10.0, mavlink2.MAV_PARAM_TYPE_INT32)
    assert table["MPC_XY_VEL_MAX"] == (12.0, mavlink2.MAV_PARAM_TYPE_REAL32)


def test_setup_signing_installs_the_key_and_unsigned_commands_are_then_refused() -> None:
    vehicle = _vehicle()
    station = Gcs(vehicle)  # installs the key, then signs with it
    other = Gcs(vehicle, sysid=254)  # never has the key
    assert other.set_mode(CopterMode.LOITER) == [0]  # no key yet: unsigned is obeyed
    before = int((time.time() - EPOCH_UNIX_S) * 100_000)
    assert station.setup_signing(KEY, before).accepted == 1
    assert vehicle.snapshot().counts.signing_setups == 1
    station.sign_with(KEY)
    assert station.set_mode(CopterMode.GUIDED) == [0]  # its answer verifies with the key
    assert vehicle.mode is CopterMode.GUIDED

    vehicle.step(DT_S)
    frames = vehicle.pop_outgoing()
    assert frames and all(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED for frame in frames)
    # Like ArduPilot, it signs from a minute past the key's initial timestamp on.
    (stamp,) = struct.unpack("<Q", frames[0][-12:-6] + b"\0\0")
    assert 60 * 100_000 <= stamp - before < 70 * 100_000

    guided = mavlink2.MAVLink_command_long_message(1, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0)
    refused = other.send(guided)
    assert (refused.accepted, refused.rejected) == (0, 1)
    assert vehicle.mode is CopterMode.GUIDED  # LOITER (5) was not obeyed


def test_a_key_cannot_be_replaced_unsigned_and_not_while_armed() -> None:
    vehicle = _vehicle(signing_key=KEY)
    intruder = Gcs(vehicle, sysid=254)
    assert intruder.setup_signing(OTHER_KEY).rejected == 1  # unsigned: never read
    station = Gcs(vehicle, key=KEY)
    assert station.set_mode(CopterMode.GUIDED) == [0]
    station.send(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    station.received()
    assert vehicle.snapshot().armed
    assert station.setup_signing(OTHER_KEY).accepted == 1
    texts = [m.text for m in station.received() if m.get_type() == "STATUSTEXT"]
    assert texts == ["ERROR: Won't setup signing when armed"]
    assert vehicle.snapshot().counts.signing_setups == 0
    assert station.set_mode(CopterMode.LOITER) == [0]  # the old key still works


def test_an_all_zero_key_signed_with_the_old_one_turns_signing_off() -> None:
    vehicle = _vehicle(signing_key=KEY)
    station = Gcs(vehicle, key=KEY)
    station.setup_signing(bytes(32), 0)
    other = Gcs(vehicle, sysid=254)
    assert other.set_mode(CopterMode.LOITER) == [0]
    vehicle.step(DT_S)
    assert not any(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED for frame in vehicle.pop_outgoing())


@pytest.mark.parametrize("target", [2, 0])
def test_setup_signing_for_another_system_is_ignored(target: int) -> None:
    vehicle = _vehicle()
    gcs = Gcs(vehicle)
    gcs.send(mavlink2.MAVLink_setup_signing_message(target, 1, list(KEY), 1))
    assert vehicle.snapshot().counts.signing_setups == (1 if target == 0 else 0)
