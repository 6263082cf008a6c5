"""The parameter protocol on the wire: names, the value field, both stacks' encodings."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.generator.mavcrc import x25crc

from bridges.mavlink.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    param_id_from_wire,
    param_id_to_wire,
    param_value_from_wire,
    value_field,
)

INT8, INT16, UINT8 = 2, 4, 1


def _frame(name: bytes, value: float, param_type: int, *, v1: bool = False) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mav.param_value_encode(name, value, param_type, 904, 3)
    return bytes(msg.pack(mav, force_mavlink1=v1))


def _decoded(frame: bytes) -> object:
    mav = mavlink2.MAVLink(None)
    (msg,) = mav.parse_buffer(frame)
    return msg


def test_names_are_at_most_sixteen_characters_and_padding_is_dropped() -> None:
    assert param_id_to_wire("ARMING_ACCTHRESH") == b"ARMING_ACCTHRESH"  # 16: no terminator
    assert param_id_from_wire(b"FS_GCS_ENABLE\0\0\0") == "FS_GCS_ENABLE"
    assert param_id_from_wire("ARMING_ACCTHRESH") == "ARMING_ACCTHRESH"
    for bad in ("", "SEVENTEEN_CHARS_X", "FS GCS", "FS-GCS", "ÄÖ"):
        with pytest.raises(ValueError, match="parameter name"):
            param_id_to_wire(bad)


def test_a_sixteen_character_name_survives_the_wire() -> None:
    msg = _decoded(_frame(b"ARMING_ACCTHRESH", 0.75, MAV_PARAM_TYPE_REAL32))
    assert param_id_from_wire(msg.param_id) == "ARMING_ACCTHRESH"  # type: ignore[attr-defined]


# Raw value fields as read from the real stacks (docs/autopilots.md).
@pytest.mark.parametrize(
    ("autopilot", "param_type", "raw", "value"),
    [
        ("ardupilot", INT8, "00000000", 0.0),  # FS_GCS_ENABLE
        ("ardupilot", MAV_PARAM_TYPE_REAL32, "00004040", 3.0),  # GUID_TIMEOUT
        ("ardupilot", MAV_PARAM_TYPE_REAL32, "00007a44", 1000.0),  # WPNAV_SPEED
        ("ardupilot", INT16, "00803b45", 3000.0),  # ANGLE_MAX, cast to float
        ("px4", MAV_PARAM_TYPE_INT32, "0a000000", 10.0),  # COM_DL_LOSS_T: bytes of 10
        ("px4", MAV_PARAM_TYPE_INT32, "01000000", 1.0),  # MAV_SYS_ID
        ("px4", MAV_PARAM_TYPE_REAL32, "0000803f", 1.0),  # COM_OF_LOSS_T
        ("px4", MAV_PARAM_TYPE_INT32, "ffffffff", -1.0),  # a NaN pattern as a float
        ("px4", UINT8, "ff000000", 255.0),
    ],
)
def test_value_field_decodes_as_each_stack_encodes(
    autopilot: str, param_type: int, raw: str, value: float
) -> None:
    assert param_value_from_wire(autopilot, param_type, bytes.fromhex(raw)) == value  # type: ignore[arg-type]


def test_a_value_that_cannot_be_carried_is_none() -> None:
    nan = struct.pack("<f", math.nan)
    assert param_value_from_wire("ardupilot", MAV_PARAM_TYPE_REAL32, nan) is None
    assert param_value_from_wire("px4", 8, bytes(4)) is None  # INT64
    with pytest.raises(ValueError):
        param_value_from_wire("px4", MAV_PARAM_TYPE_INT32, b"\0\0")


def _px4_frame(value: int, *, v1: bool) -> bytes:
    """A PARAM_VALUE frame whose value field holds ``value``'s bytes, as PX4 sends it.

    Built byte by byte: a Python float cannot carry every float32 bit pattern (a
    signalling NaN comes back quiet), so pymavlink cannot pack it.
    """
    frame = bytearray(_frame(b"COM_OBL_RC_ACT", 1.0, MAV_PARAM_TYPE_INT32, v1=v1))
    header = 6 if v1 else 10
    frame[header : header + 4] = struct.pack("<i", value)
    crc = x25crc(bytes(frame[1:-2]))
    crc.accumulate(bytes([mavlink2.MAVLink_param_value_message.crc_extra]))
    frame[-2:] = struct.pack("<H", crc.crc)
    return bytes(frame)


@given(st.integers(-(2**31), 2**31 - 1), st.booleans())
def test_px4_integers_round_trip_through_a_real_frame(value: int, v1: bool) -> None:
    frame = _px4_frame(value, v1=v1)
    assert _decoded(frame).get_type() == "PARAM_VALUE"  # a valid frame
    field = value_field(frame)
    assert field == struct.pack("<i", value)  # the bytes, not pymavlink's float
    assert param_value_from_wire("px4", MAV_PARAM_TYPE_INT32, field) == float(value)
