"""The MAVLink parameter protocol on the wire: names, types and the value field.

Pure functions, no sockets. A parameter id is at most 16 ASCII characters, padded with
NUL bytes on the wire and *not* terminated when it is exactly 16 long. PARAM_VALUE carries
every value in one float32 field, encoded two ways (measured on the real stacks,
docs/autopilots.md):

* ArduPilot casts: an INT8 parameter set to 5 arrives as the float 5.0 (C cast,
  MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST);
* PX4 copies the bytes: an INT32 parameter set to 10 arrives as the float whose bit
  pattern is the integer 10 (1.4e-44; PARAM_ENCODE_BYTEWISE). A negative integer may
  be a NaN pattern as a float, so the value is decoded from the payload bytes, never
  from pymavlink's float.
"""

from __future__ import annotations

import math
import re
import struct
from typing import Literal

PARAM_ID_LEN = 16
PARAM_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_]{1,16}$")

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

# Integer types that fit the 4-byte value field: (struct format, byte count).
_BYTEWISE_INTS = {
    MAV_PARAM_TYPE_UINT8: ("<B", 1),
    MAV_PARAM_TYPE_INT8: ("<b", 1),
    MAV_PARAM_TYPE_UINT16: ("<H", 2),
    MAV_PARAM_TYPE_INT16: ("<h", 2),
    MAV_PARAM_TYPE_UINT32: ("<I", 4),
    MAV_PARAM_TYPE_INT32: ("<i", 4),
}
_MAVLINK2_MAGIC = 0xFD
_MAVLINK2_HEADER_LEN = 10
_MAVLINK1_HEADER_LEN = 6


def param_id_to_wire(name: str) -> bytes:
    """The 16-byte field of a parameter name (NUL padding is pymavlink's).

    Raises:
        ValueError: If the name is empty, longer than 16 characters or not of
            ``A-Z a-z 0-9 _``.
    """
    if not PARAM_NAME_PATTERN.match(name):
        raise ValueError(f"parameter name must be 1-16 of A-Z a-z 0-9 _, got {name!r}")
    return name.encode("ascii")


def param_id_from_wire(value: str | bytes) -> str:
    """A parameter name from the wire field (padding removed; a 16-character name has
    none)."""
    if isinstance(value, bytes | bytearray):
        value = bytes(value).decode("ascii", errors="replace")
    return value.split("\0", 1)[0]


def value_field(msgbuf: bytes | bytearray) -> bytes:
    """The first four payload bytes of a PARAM_VALUE frame (its ``param_value``).

    MAVLink 2 drops trailing zero bytes of a payload, so a short payload is padded back.
    """
    header = (
        _MAVLINK2_HEADER_LEN if msgbuf and msgbuf[0] == _MAVLINK2_MAGIC else _MAVLINK1_HEADER_LEN
    )
    payload_len = msgbuf[1] if len(msgbuf) > 1 else 0
    head = bytes(msgbuf[header : header + min(4, payload_len)])
    return head.ljust(4, b"\0")


def param_value_from_wire(
    autopilot: Literal["ardupilot", "px4"], param_type: int, field: bytes
) -> float | None:
    """Decode the value field of PARAM_VALUE.

    Args:
        autopilot: Whose encoding (ArduPilot casts, PX4 copies the bytes).
        param_type: MAV_PARAM_TYPE of the parameter.
        field: The four bytes of ``param_value`` (see :func:`value_field`).

    Returns:
        The value, or None for a type that cannot be carried (64-bit) or a non-finite
        float.
    """
    if len(field) != 4:
        raise ValueError(f"the value field has 4 bytes, got {len(field)}")
    if param_type == MAV_PARAM_TYPE_REAL32 or (
        autopilot == "ardupilot" and param_type in _BYTEWISE_INTS
    ):
        value = float(struct.unpack("<f", field)[0])
        return value if math.isfinite(value) else None
    spec = _BYTEWISE_INTS.get(param_type)
    if spec is None:
        return None
    fmt, size = spec
    return float(struct.unpack(fmt, field[:size])[0])


__all__ = [
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32",
    "PARAM_ID_LEN",
    "PARAM_NAME_PATTERN",
    "param_id_from_wire",
    "param_id_to_wire",
    "param_value_from_wire",
    "value_field",
]
