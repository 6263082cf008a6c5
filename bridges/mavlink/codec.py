"""Wire fields ↔ the station's types: pure functions, no sockets, no threads.

Everything that turns a MAVLink field into a station value (or back) is here, so that
tests can check the numbers without a peer. Frames are converted with
:mod:`bridges.mavlink.frames` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridges.base import Pose, Setpoint, SetpointKind
from bridges.mavlink.frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned

# SET_POSITION_TARGET_LOCAL_NED.type_mask: a set bit means "ignore this field".
IGNORE_YAW = 1024
TYPE_MASK_VELOCITY = 3527  # ignore position, acceleration, yaw, yaw rate
TYPE_MASK_ACCEL = 3135  # ignore position, velocity, yaw, yaw rate
TYPE_MASK_VELOCITY_ACCEL = 3079  # ignore position, yaw, yaw rate
_TYPE_MASKS = {
    SetpointKind.VELOCITY: TYPE_MASK_VELOCITY,
    SetpointKind.ACCEL: TYPE_MASK_ACCEL,
    SetpointKind.VELOCITY_ACCEL: TYPE_MASK_VELOCITY_ACCEL,
}
MAV_FRAME_LOCAL_NED = 1

# EKF_STATUS_REPORT.flags (ArduPilot) and ESTIMATOR_STATUS.flags (PX4) share these bits.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024
EKF_READY_FLAGS = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_ABS

# SYS_STATUS sensor bits.
MAV_SYS_STATUS_PREARM_CHECK = 1 << 28

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1

MAV_MODE_FLAG_SAFETY_ARMED = 128
UINT16_UNKNOWN = 0xFFFF
FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True, slots=True)
class SetpointWire:
    """The fields of one SET_POSITION_TARGET_LOCAL_NED (frame MAV_FRAME_LOCAL_NED).

    Attributes:
        type_mask: Bits of the fields to ignore.
        velocity_ned_mps: (vx, vy, vz), zeros where ignored.
        accel_ned_mps2: (afx, afy, afz), zeros where ignored.
        yaw_ned_rad: Yaw target, 0 where ignored.
    """

    type_mask: int
    velocity_ned_mps: tuple[float, float, float]
    accel_ned_mps2: tuple[float, float, float]
    yaw_ned_rad: float


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    return float(values[0]), float(values[1]), float(values[2])


def setpoint_to_wire(setpoint: Setpoint) -> SetpointWire:
    """Convert a world-frame setpoint to its MAVLink fields (ENU → NED).

    Raises:
        ValueError: If any number of the setpoint is not finite, or too large for the
            wire's float32 (such a setpoint must never reach the wire).
    """
    if not setpoint.is_finite():
        raise ValueError("setpoint has a non-finite component")
    numbers = [*setpoint.velocity_enu_mps.tolist(), *setpoint.accel_enu_mps2.tolist()]
    if setpoint.yaw_enu_rad is not None:
        numbers.append(setpoint.yaw_enu_rad)
    if any(abs(v) > FLOAT32_MAX for v in numbers):
        raise ValueError("setpoint has a component beyond float32 range")
    mask = _TYPE_MASKS[setpoint.kind]
    zero = (0.0, 0.0, 0.0)
    velocity = (
        zero
        if setpoint.kind is SetpointKind.ACCEL
        else _triple(enu_to_ned(setpoint.velocity_enu_mps))
    )
    accel = (
        zero
        if setpoint.kind is SetpointKind.VELOCITY
        else _triple(enu_to_ned(setpoint.accel_enu_mps2))
    )
    yaw = 0.0
    if setpoint.yaw_enu_rad is not None:
        mask &= ~IGNORE_YAW
        yaw = yaw_enu_to_ned(setpoint.yaw_enu_rad)
    return SetpointWire(mask, velocity, accel, yaw)


def pose_from_local_position_ned(
    x: float, y: float, z: float, vx: float, vy: float, vz: float, time_s: float
) -> Pose | None:
    """The ENU pose of a LOCAL_POSITION_NED, or None if any field is not finite.

    Args:
        x, y, z: Position in NED (m).
        vx, vy, vz: Velocity in NED (m/s).
        time_s: Station time at which it was received (s).
    """
    values = (x, y, z, vx, vy, vz)
    if not all(math.isfinite(v) for v in values):
        return None
    return Pose(
        position_enu_m=ned_to_enu([x, y, z]),
        velocity_enu_mps=ned_to_enu([vx, vy, vz]),
        time_s=time_s,
        source="mavlink",
    )


def ekf_ready(flags: int) -> bool:
    """Whether EKF flags show attitude, horizontal velocity and absolute position."""
    return (
        flags & EKF_READY_FLAGS == EKF_READY_FLAGS
        and not flags & EKF_CONST_POS_MODE
        and not flags & EKF_UNINITIALIZED
    )


def prearm_ok(present: int, enabled: int, health: int) -> bool:
    """Whether SYS_STATUS reports the pre-arm checks as present, enabled and passing."""
    bit = MAV_SYS_STATUS_PREARM_CHECK
    return bool(present & bit and enabled & bit and health & bit)


def battery_fraction(remaining_percent: int) -> float | None:
    """Remaining charge in [0, 1] from a ``battery_remaining`` field (−1: unknown)."""
    if remaining_percent < 0:
        return None
    return min(1.0, remaining_percent / 100.0)


def sys_status_voltage(voltage_mv: int) -> float | None:
    """Battery voltage (V) from SYS_STATUS ``voltage_battery`` (UINT16_MAX: unknown)."""
    if voltage_mv == UINT16_UNKNOWN:
        return None
    return voltage_mv / 1000.0


def battery_status_voltage(cells_mv: list[int], cells_ext_mv: list[int]) -> float | None:
    """Pack voltage (V): the sum of the known cell voltages of a BATTERY_STATUS.

    ``voltages`` holds cells 1-10 (UINT16_MAX: no cell); ``voltages_ext`` cells 11-14
    (0: no cell). A battery that reports no cells has no known voltage.
    """
    known = [v for v in cells_mv if v != UINT16_UNKNOWN]
    known += [v for v in cells_ext_mv if v not in (0, UINT16_UNKNOWN)]
    if not known:
        return None
    return sum(known) / 1000.0


def landed_from_state(landed_state: int) -> bool | None:
    """Whether EXTENDED_SYS_STATE says on the ground (None: undefined)."""
    if landed_state == MAV_LANDED_STATE_UNDEFINED:
        return None
    return landed_state == MAV_LANDED_STATE_ON_GROUND


def vision_fields(pose: Pose) -> tuple[int, tuple[float, float, float], float]:
    """(usec, NED position, NED yaw) of a VISION_POSITION_ESTIMATE for ``pose``.

    ``usec`` is the pose's station time in microseconds (the autopilot only uses it
    to measure jitter and lag between consecutive estimates). The yaw is the pose's
    yaw if it has one, else 0.

    Raises:
        ValueError: If the position, time or yaw is not finite, or the time is negative.
    """
    yaw_enu = pose.yaw_enu_rad
    numbers = [*pose.position_enu_m.tolist(), pose.time_s]
    if yaw_enu is not None:
        numbers.append(yaw_enu)
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError("pose has a non-finite component")
    if any(abs(v) > FLOAT32_MAX for v in pose.position_enu_m.tolist()):
        raise ValueError("pose position beyond float32 range")
    if pose.time_s < 0.0:
        raise ValueError("pose time must not be negative")
    yaw_ned = 0.0 if yaw_enu is None else yaw_enu_to_ned(yaw_enu)
    return int(pose.time_s * 1e6), _triple(enu_to_ned(pose.position_enu_m)), yaw_ned


__all__ = [
    "MAV_FRAME_LOCAL_NED",
    "TYPE_MASK_ACCEL",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_ACCEL",
    "SetpointWire",
    "battery_fraction",
    "battery_status_voltage",
    "ekf_ready",
    "landed_from_state",
    "pose_from_local_position_ned",
    "prearm_ok",
    "setpoint_to_wire",
    "sys_status_voltage",
    "vision_fields",
]
