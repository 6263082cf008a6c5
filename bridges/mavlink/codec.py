"""Wire fields ↔ the station's types: pure functions, no sockets, no threads.

Everything that turns a MAVLink field into a station value (or back) is here, so that
tests can check the numbers without a peer. Positions, velocities and accelerations go
between a vehicle's NED frame (about its EKF origin) and the world ENU frame with the
vehicle's :class:`~groundstation.geodesy.FrameTransform`; the plain axis swap is
:mod:`bridges.mavlink.frames`, used where no vehicle origin is involved (external poses,
which are in the world frame the vehicle fuses, and setpoints before the frame is known:
a velocity's direction differs between the two by the angle between the tangent planes,
1.6e-7 rad per metre between the origins).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridges.base import Pose, Setpoint, SetpointKind
from bridges.mavlink.frames import enu_to_ned, yaw_enu_to_ned
from groundstation.geodesy import FrameTransform, GeodesyError, GeodeticPoint, geodetic_to_enu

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

# EKF_STATUS_REPORT.flags (ArduPilot, EKF_STATUS_FLAGS) and ESTIMATOR_STATUS.flags (PX4,
# ESTIMATOR_STATUS_FLAGS) agree on bits 1..512 and differ above, and the two autopilots
# set bit 128 in different situations:
# * ArduPilot sets EKF_CONST_POS_MODE while its EKF has no position aiding (measured on
#   ArduCopter 4.7 SITL: 0x00a7 for the ~35 s until "EKF3 IMU0 is using GPS", then 0x033f);
#   1024 is EKF_UNINITIALIZED (never healthy yet), 32768 EKF_GPS_GLITCHING.
# * PX4's EKF2 (v1.16) sets ESTIMATOR_CONST_POS_MODE whenever the vehicle is at rest
#   (``const_pos_mode = fake_pos || valid_fake_pos || vehicle_at_rest``), so a healthy
#   PX4 on the ground reports 0x03ff; in flight 0x037f / 0x033f (measured, SIH SITL);
#   1024 is ESTIMATOR_GPS_GLITCH and 2048 ESTIMATOR_ACCEL_ERROR.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024  # ArduPilot
EKF_GPS_GLITCHING = 32768  # ArduPilot
PX4_GPS_GLITCH = 1024
PX4_ACCEL_ERROR = 2048
EKF_READY_FLAGS = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS

_MISSING_NAMES = (
    (EKF_ATTITUDE, "EKF: no attitude"),
    (EKF_VELOCITY_HORIZ, "EKF: no horizontal velocity"),
    (EKF_POS_HORIZ_REL, "EKF: no relative horizontal position"),
    (EKF_POS_HORIZ_ABS, "EKF: no absolute horizontal position"),
)
_BAD_NAMES: dict[str, tuple[tuple[int, str], ...]] = {
    "ardupilot": (
        (EKF_CONST_POS_MODE, "EKF: constant-position mode (no position aiding)"),
        (EKF_UNINITIALIZED, "EKF: not initialised yet"),
        (EKF_GPS_GLITCHING, "EKF: GPS glitching"),
    ),
    "px4": (
        (PX4_GPS_GLITCH, "EKF: GPS glitch"),
        (PX4_ACCEL_ERROR, "EKF: bad accelerometer data"),
    ),
}

# GPS_RAW_INT.fix_type (GPS_FIX_TYPE).
GPS_FIX_NO_GPS = 0
GPS_FIX_3D = 3
_GPS_FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D fix"}

# SYS_STATUS sensor bits.
MAV_SYS_STATUS_PREARM_CHECK = 1 << 28

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3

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


def setpoint_to_wire(setpoint: Setpoint, transform: FrameTransform | None = None) -> SetpointWire:
    """Convert a world-frame setpoint to its MAVLink fields (world ENU → vehicle NED).

    Args:
        setpoint: The setpoint in the world frame.
        transform: The vehicle's frame; None: the plain axis swap (before it is known).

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
    rotate = enu_to_ned if transform is None else transform.rotate_world_enu_to_ned
    velocity = (
        zero if setpoint.kind is SetpointKind.ACCEL else _triple(rotate(setpoint.velocity_enu_mps))
    )
    accel = (
        zero if setpoint.kind is SetpointKind.VELOCITY else _triple(rotate(setpoint.accel_enu_mps2))
    )
    yaw = 0.0
    if setpoint.yaw_enu_rad is not None:
        mask &= ~IGNORE_YAW
        yaw = (
            yaw_enu_to_ned(setpoint.yaw_enu_rad)
            if transform is None
            else transform.yaw_world_enu_to_ned(setpoint.yaw_enu_rad)
        )
    return SetpointWire(mask, velocity, accel, yaw)


def pose_from_local_position_ned(
    x: float,
    y: float,
    z: float,
    vx: float,
    vy: float,
    vz: float,
    time_s: float,
    *,
    transform: FrameTransform,
) -> Pose | None:
    """The world ENU pose of a LOCAL_POSITION_NED, or None if any field is not finite.

    Args:
        x, y, z: Position in the vehicle's NED frame, about its EKF origin (m).
        vx, vy, vz: Velocity in the vehicle's NED frame (m/s).
        time_s: Station time at which it was received (s).
        transform: The vehicle's frame in the world.
    """
    values = (x, y, z, vx, vy, vz)
    if not all(math.isfinite(v) for v in values):
        return None
    return Pose(
        position_enu_m=transform.ned_to_world_enu([x, y, z]),
        velocity_enu_mps=transform.rotate_ned_to_world_enu([vx, vy, vz]),
        time_s=time_s,
        source="mavlink",
    )


def geodetic_from_wire(
    latitude_e7: int, longitude_e7: int, altitude_mm: int
) -> GeodeticPoint | None:
    """The place of a GPS_GLOBAL_ORIGIN or HOME_POSITION (1e-7 deg, mm AMSL), or None.

    None for values that are no place on Earth, and for latitude = longitude = 0: a
    vehicle without an origin may fill the fields with zeros, and no flight starts at
    0° N 0° E (in the Gulf of Guinea).
    """
    if latitude_e7 == 0 and longitude_e7 == 0:
        return None
    try:
        return GeodeticPoint.from_mavlink(latitude_e7, longitude_e7, altitude_mm)
    except GeodesyError:
        return None


def home_mismatch_m(
    home: GeodeticPoint,
    home_local_ned_m: tuple[float, float, float],
    transform: FrameTransform,
) -> float:
    """How far apart (m) HOME_POSITION's two statements of the home put it in the world.

    HOME_POSITION gives the home both as a place (latitude, longitude, altitude) and in
    the vehicle's NED frame (x, y, z, about its EKF origin). With the right EKF origin
    both are the same point (measured: within 0.1 m on ArduCopter 4.7 and PX4 1.16 SITL);
    a large distance means the vehicle's frame has moved since its origin was learnt.
    Non-finite local fields give infinity.
    """
    if not all(math.isfinite(v) for v in home_local_ned_m):
        return math.inf
    world = transform.world_origin
    from_place = geodetic_to_enu(home, world)
    from_frame = transform.ned_to_world_enu(home_local_ned_m)
    return float(np.linalg.norm(from_place - from_frame))


def estimator_problems(flags: int, autopilot: str = "ardupilot") -> tuple[str, ...]:
    """What an estimator report says the vehicle still lacks, by name; () when ready.

    Ready is attitude, horizontal velocity and horizontal position (relative and
    absolute) with nothing wrong, each read in the autopilot's own terms: ArduPilot's
    EKF_STATUS_REPORT (constant-position mode, never initialised and GPS glitching are
    problems) or PX4's ESTIMATOR_STATUS (GPS glitch and accelerometer error are; its
    constant-position bit is set whenever the vehicle is at rest and is not).

    Args:
        flags: ``EKF_STATUS_REPORT.flags`` (ArduPilot) or ``ESTIMATOR_STATUS.flags`` (PX4).
        autopilot: ``"ardupilot"`` or ``"px4"``.

    Raises:
        ValueError: For another autopilot.
    """
    if autopilot not in _BAD_NAMES:
        raise ValueError(f"autopilot must be 'ardupilot' or 'px4', got {autopilot!r}")
    missing = [name for bit, name in _MISSING_NAMES if not flags & bit]
    bad = [name for bit, name in _BAD_NAMES[autopilot] if flags & bit]
    return (*missing, *bad)


def ekf_ready(flags: int, autopilot: str = "ardupilot") -> bool:
    """Whether an estimator report shows a usable position (:func:`estimator_problems`)."""
    return not estimator_problems(flags, autopilot)


def gps_fix_problem(fix_type: int, satellites: int) -> str | None:
    """What a GPS_RAW_INT says is missing for a 3D position fix, or None.

    ``fix_type`` 0 (no GPS at all: e.g. a vehicle on external navigation) is no problem
    of the GPS; the estimator's flags say whether the vehicle has a position anyway.

    Args:
        fix_type: ``GPS_RAW_INT.fix_type`` (GPS_FIX_TYPE).
        satellites: ``GPS_RAW_INT.satellites_visible`` (255: unknown).
    """
    if fix_type == GPS_FIX_NO_GPS or fix_type >= GPS_FIX_3D:
        return None
    sats = "" if satellites == 255 else f", {satellites} satellites"
    return f"GPS: {_GPS_FIX_NAMES.get(fix_type, f'fix type {fix_type}')}{sats}"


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


def taking_off_from_state(landed_state: int) -> bool:
    """Whether EXTENDED_SYS_STATE says the autopilot's own takeoff is in progress.

    ArduCopter reports TAKEOFF from the first climb until the takeoff altitude is
    reached, then IN_AIR (measured on 4.7 SITL: 6.1 s for 3 m); PX4 from "Takeoff
    detected" until about when AUTO.TAKEOFF gives way to AUTO.LOITER.
    """
    return landed_state == MAV_LANDED_STATE_TAKEOFF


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
    "estimator_problems",
    "geodetic_from_wire",
    "gps_fix_problem",
    "home_mismatch_m",
    "landed_from_state",
    "pose_from_local_position_ned",
    "prearm_ok",
    "setpoint_to_wire",
    "sys_status_voltage",
    "taking_off_from_state",
    "vision_fields",
]
