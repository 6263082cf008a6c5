"""Simulated ArduCopter-like vehicles that speak real MAVLink 2 over UDP.

Two layers, one concept each:

* :class:`SimVehicle` is the vehicle: a double integrator in its own local NED frame
  (x north, y east, z down, metres; ground at z = 0), an ArduCopter-like mode and
  arming logic, and a MAVLink 2 endpoint that parses datagrams and produces packed
  datagrams. It owns no socket and no thread and reads no clock: time advances only
  through :meth:`SimVehicle.step`, so tests drive it deterministically.
* :class:`SimFleet` runs N such vehicles in one process on one loop thread that
  selects over one UDP socket per vehicle (bound to 127.0.0.1) and steps the physics at
  a fixed rate. Other threads reach the vehicles only through the fleet's methods,
  which hand a call to the loop thread and wait for its result.

Behaviour a client must know (all times are vehicle time since boot, seconds):

* Start-up: for ``ready_after_s`` the estimator has no position. EKF_STATUS_REPORT
  lacks the position flags, SYS_STATUS reports the AHRS, GPS and pre-arm bits unhealthy,
  and LOCAL_POSITION_NED / GLOBAL_POSITION_INT are not sent. A change to GUIDED,
  LOITER or BRAKE is ACKed ACCEPTED, shows in an immediate HEARTBEAT, and is reverted
  to the previous mode :data:`MODE_REVERT_DELAY_S` later with the STATUSTEXT
  ``"Mode change to GUIDED failed: requires position"``. Arming fails with
  ``"PreArm: Need Position Estimate"``. At ready the STATUSTEXT
  ``"EKF3 IMU0 is using GPS"`` is sent and the position streams start.
* Its own frame, as on the real stacks (docs/autopilots.md, "EKF origins"): the physics
  runs in one truth NED frame about the fleet's geodetic origin (``origin_*``, the same
  for every vehicle), but each vehicle reports LOCAL_POSITION_NED about its own EKF
  origin, which its estimator sets from its own position when it becomes ready (or had
  from boot: ``VehicleConfig.ekf_origin``). GPS_GLOBAL_ORIGIN and HOME_POSITION are sent
  when they change and on REQUEST_MESSAGE (before they exist: ACCEPTED and nothing, as
  ArduCopter answers); GLOBAL_POSITION_INT and GPS_RAW_INT carry the true place.
  SET_GPS_GLOBAL_ORIGIN before the vehicle has an origin sets it (both stacks); after,
  ArduCopter ignores it and PX4 moves its frame to it. ArduCopter takes the altitude of
  a given origin for that of its local z = 0 (its z stays relative to where it started),
  PX4's frame is geometric about the origin in all three axes.
* Its response to GUIDED / OFFBOARD targets is the real stack's, fitted to its SITL
  (:data:`GUIDED_RESPONSES`, docs/autopilots.md): a first-order velocity loop
  (ArduCopter τ 0.53 s, PX4 0.94 s) with the acceleration fed forward, each target in
  effect a dead time after it arrives (ArduCopter 215 ms, PX4 none);
  ``VehicleConfig.response`` gives another (:data:`IDEAL_RESPONSE`, the earlier
  τ 0.33 s without dead time). ArduCopter's position catch-up with GUID_OPTIONS bit 4
  clear is not modelled: the simulated vehicle flies as with GUID_OPTIONS = 16.
* A HEARTBEAT is sent at once whenever the mode or the arming state changes, besides
  the 1 Hz stream.
* Refusals are COMMAND_ACK ``MAV_RESULT_FAILED`` (state does not allow it) or
  ``MAV_RESULT_DENIED`` (malformed parameters), each with a STATUSTEXT.
* Retries (same command and parameters, ``confirmation`` > 0) of mode, arm, takeoff
  and land commands are answered with the first result without running them again.
* Parameters (PARAM_REQUEST_READ by name or index, PARAM_REQUEST_LIST, PARAM_SET) are
  those of :data:`PARAMETER_TABLES` with the real stacks' defaults and types; an unknown
  name gets no answer, as from both real stacks.
* SETUP_SIGNING installs a key at once (refused while armed, with ArduPilot's
  STATUSTEXT); from then on everything is signed and only traffic signed with the key is
  obeyed. The vehicle's one link behaves like ArduPilot's SERIAL1 and up: ArduPilot's
  first MAVLink channel (SERIAL0, USB) obeys unsigned traffic even with a key.
"""

from __future__ import annotations

import enum
import math
import random
import struct
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.errors import ConfigError, GroundStationError
from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    FrameTransform,
    GeodeticPoint,
    geodetic_to_enu,
    ned_to_geodetic,
)
from sim.udp import Address, LinkCounts, UdpLink, VehicleServer

ARGUMENTS_SOURCE = "<arguments>"

# ArduCopter behaviour, simplified.
MODE_REVERT_DELAY_S = 0.3
"""How long a mode that needs a position shows before it is reverted (not ready)."""
GUID_TIMEOUT_S = 3.0
"""Default GUID_TIMEOUT: velocity/acceleration targets older than this become zero."""
AUTO_DISARM_DELAY_S = 10.0
"""Default DISARM_DELAY: armed, landed and no takeoff for this long disarms."""
TAKEOFF_CLIMB_RATE_MPS = 1.0
TAKEOFF_TOLERANCE_M = 0.1
TAKEOFF_DECEL_MPS2 = 0.5
LAND_DESCENT_RATE_MPS = 0.5
MAX_CLIMB_RATE_MPS = 2.5
MAX_DESCENT_RATE_MPS = 1.5
AIRBORNE_HEIGHT_M = 0.05
"""Height above ground (m) above which a vehicle taking off no longer counts as landed."""
FORCE_DISARM_MAGIC = 21196
"""``param2`` of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight (a kill)."""
VELOCITY_GAIN_PER_S = 3.0
"""The velocity loop of the vehicle's own modes (hold, takeoff, land), 1/s."""


@dataclass(frozen=True, slots=True)
class GuidedResponse:
    """How a vehicle answers GUIDED / OFFBOARD velocity targets: a first-order velocity
    loop with dead time, ``a = (v_target - v) / time_constant_s + a_feedforward``, each
    target taking effect ``dead_time_s`` after it arrives.

    Attributes:
        time_constant_s: τ of the velocity loop, s (> 0).
        dead_time_s: θ, s (>= 0, < 1).
    """

    time_constant_s: float
    dead_time_s: float


GUIDED_RESPONSES: dict[str, GuidedResponse] = {
    # Fitted to real SITL's velocity-only steps (benchmarks/bench_autopilot_dynamics.py,
    # docs/autopilots.md): ArduCopter 4.7 with GUID_OPTIONS = 16 (what the examples
    # require) K 0.98, τ 0.53 s, θ 215 ms; PX4 1.16 SIH τ 0.94 s, θ 0 (K 0.83 there is
    # SIH's, not modelled: the loop settles on its target).
    "ardupilot": GuidedResponse(time_constant_s=0.53, dead_time_s=0.215),
    "px4": GuidedResponse(time_constant_s=0.94, dead_time_s=0.0),
}
"""Each personality's response to its targets, as measured against the real stack."""
IDEAL_RESPONSE = GuidedResponse(time_constant_s=1.0 / VELOCITY_GAIN_PER_S, dead_time_s=0.0)
"""The project's earlier idealised loop (τ 0.33 s, no dead time), for comparisons."""
POSITION_GAIN_PER_S = 1.0
HOLD_CAPTURE_SPEED_MPS = 0.2
"""A braking vehicle captures its hold position once slower than this."""
GRAVITY_MPS2 = 9.80665
BATTERY_FULL_V = 16.8
BATTERY_EMPTY_V = 13.2
BATTERY_CELLS = 4
BATTERY_CRITICAL_FRACTION = 0.15
DEFAULT_ORIGIN_LAT_DEG = DEFAULT_WORLD_ORIGIN.latitude_deg
DEFAULT_ORIGIN_LON_DEG = DEFAULT_WORLD_ORIGIN.longitude_deg
DEFAULT_ORIGIN_ALT_M = DEFAULT_WORLD_ORIGIN.altitude_amsl_m
SIGNING_EPOCH_UNIX_S = 1420070400
"""MAVLink 2 signing timestamps count 10 µs units since 2015-01-01 00:00 UTC."""
COMMAND_CACHE_S = 10.0
"""How long a command result is kept to answer retries of it."""
SIGNING_NOTICE = "Rejected unsigned or badly signed MAVLink"
AUTOPILOTS = ("ardupilot", "px4")

# PX4 behaviour, measured on PX4 v1.16.2 SITL (SIH), docs/autopilots.md ("px4-modes").
PX4_OFFBOARD_LOSS_S = 1.0
"""COM_OF_LOSS_T's default: in OFFBOARD without a setpoint for this long, PX4 fails safe
(measured: "Failsafe activated" 1.05 s after the last setpoint)."""
PX4_TAKEOFF_SPOOLUP_S = 3.0
"""From MAV_CMD_NAV_TAKEOFF to the start of the climb (measured 2.9-3.2 s)."""
PX4_TAKEOFF_CLIMB_RATE_MPS = 0.8
"""The AUTO.TAKEOFF climb (measured 0.8 m/s over its straight part)."""
PX4_TAKEOFF_ACCEPT_M = 0.6
"""AUTO.TAKEOFF gives way to AUTO.LOITER this far below the target (measured 0.37-0.69 m
for 3 m); LOITER climbs the rest."""
PX4_TAKEOFF_DEFAULT_M = 2.5
"""MIS_TAKEOFF_ALT: the height of a takeoff without an altitude (param7 NaN)."""
PX4_LAND_DESCENT_RATE_MPS = 0.7
"""MPC_LAND_SPEED; the OFFBOARD-loss descent measured 0.6-0.7 m/s."""
PX4_DISARM_LAND_S = 2.0
"""COM_DISARM_LAND: "Landing detected", then "Disarmed by landing" this much later
(measured 2.0 s)."""
PX4_DISARM_PREFLIGHT_S = 10.0
"""COM_DISARM_PRFLT: armed on the ground without a takeoff for this long disarms."""
PX4_EST_BOOTING = 0x00A4
"""ESTIMATOR_STATUS flags before the estimator has a position (measured 0x00a4, 0x00e5)."""
PX4_EST_AT_REST = 0x03FF
"""Healthy on the ground: EKF2 sets const_pos_mode (128) whenever the vehicle is at rest."""
PX4_EST_FLYING = 0x037F
"""Healthy, not at rest (measured 0x037f; 0x033f at times, without pos_vert_agl)."""
SIGNING_TIMESTAMP_ADVANCE = 60 * 100_000
"""ArduPilot starts signing a minute past a new key's initial timestamp (10 µs units)."""

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED (1 = ignore the field).
_MASK_POS = 0b000000000111
_MASK_VEL = 0b000000111000
_MASK_ACC = 0b000111000000
_MASK_FORCE = 1 << 9
_MASK_YAW = 1 << 10
_MASK_YAW_RATE = 1 << 11
TYPE_MASK_VELOCITY = 3527
TYPE_MASK_ACCEL = 3135
TYPE_MASK_VELOCITY_ACCEL = 3079
TYPE_MASK_POSITION = 3576
TYPE_MASK_POSITION_VELOCITY_ACCEL = 3072

_SENSORS_PRESENT = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)
_SENSORS_NEED_POSITION = (
    mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)
_EKF_FLAGS_BOOTING = (  # 0x00a7, as ArduCopter 4.7 SITL reports until its EKF uses GPS
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_HORIZ
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_CONST_POS_MODE
)
_EKF_FLAGS_READY = (
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_HORIZ
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_HORIZ_REL
    | mavlink2.EKF_POS_HORIZ_ABS
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_PRED_POS_HORIZ_REL
    | mavlink2.EKF_PRED_POS_HORIZ_ABS
)
_CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
_FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # "ArduCopter 4.5.0 official"

MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_GLOBAL_POSITION_INT = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_GPS_GLOBAL_ORIGIN = mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
MSG_BATTERY_STATUS = mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS
MSG_AUTOPILOT_VERSION = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_EKF_STATUS_REPORT = mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT
MSG_HOME_POSITION = mavlink2.MAVLINK_MSG_ID_HOME_POSITION
MSG_EXTENDED_SYS_STATE = mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_ESTIMATOR_STATUS = mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS
MSG_GPS_RAW_INT = mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT

DEFAULT_STREAM_RATES_HZ: dict[int, float] = {
    MSG_HEARTBEAT: 1.0,
    MSG_SYS_STATUS: 1.0,
    MSG_BATTERY_STATUS: 1.0,
    MSG_EKF_STATUS_REPORT: 1.0,
    MSG_ESTIMATOR_STATUS: 1.0,
    MSG_GPS_RAW_INT: 1.0,
    MSG_EXTENDED_SYS_STATE: 1.0,
    MSG_LOCAL_POSITION_NED: 20.0,
    MSG_ATTITUDE: 4.0,
    MSG_GLOBAL_POSITION_INT: 4.0,
    MSG_HOME_POSITION: 0.0,
    MSG_GPS_GLOBAL_ORIGIN: 0.0,
}
"""Messages a client may set the rate of (MAV_CMD_SET_MESSAGE_INTERVAL), at their
default rates; 0 means off by default. Rates above the physics rate are capped at one
message per step. The estimator report is the personality's own: EKF_STATUS_REPORT from
ArduPilot, ESTIMATOR_STATUS from PX4; a request for the other one is refused."""


class SimVehicleError(GroundStationError):
    """The simulated vehicles cannot do what they were asked (fleet not running, ...)."""


class Px4Mode(enum.Enum):
    """The PX4 modes this simulator knows, as (main mode, sub mode)."""

    POSCTL = (3, 0)
    OFFBOARD = (6, 0)
    TAKEOFF = (4, 2)
    LOITER = (4, 3)
    LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        """``HEARTBEAT.custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def label(self) -> str:
        """PX4's own name (``"AUTO.LOITER"``, ``"OFFBOARD"``)."""
        return {
            Px4Mode.POSCTL: "POSCTL",
            Px4Mode.OFFBOARD: "OFFBOARD",
            Px4Mode.TAKEOFF: "AUTO.TAKEOFF",
            Px4Mode.LOITER: "AUTO.LOITER",
            Px4Mode.LAND: "AUTO.LAND",
        }[self]


class CopterMode(enum.IntEnum):
    """The ArduCopter modes (``custom_mode``) this simulator knows; a PX4 personality
    flies each of its modes with the behaviour of one of them (:data:`PX4_BEHAVIOUR`)."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    LAND = 9
    BRAKE = 17


_MODES_NEEDING_POSITION = frozenset({CopterMode.GUIDED, CopterMode.LOITER, CopterMode.BRAKE})

PX4_BEHAVIOUR: dict[Px4Mode, CopterMode] = {
    Px4Mode.OFFBOARD: CopterMode.GUIDED,  # follows the setpoints
    Px4Mode.TAKEOFF: CopterMode.LOITER,  # the takeoff climb; setpoints ignored
    Px4Mode.LOITER: CopterMode.LOITER,
    Px4Mode.LAND: CopterMode.LAND,
    # POSCTL without a pilot (no RC): PX4's flight task cannot run and falls back to a
    # descent (measured: "Matching flight task was not able to run", 0.6-0.7 m/s down).
    Px4Mode.POSCTL: CopterMode.LAND,
}
"""How a PX4 personality flies each PX4 mode."""
_ARMABLE_MODES = frozenset({CopterMode.STABILIZE, CopterMode.GUIDED, CopterMode.LOITER})


class _Phase(enum.Enum):
    GROUND = "ground"
    TAKEOFF = "takeoff"
    FLYING = "flying"
    FALLING = "falling"


class _Kind(enum.Enum):
    POS = "position"
    VEL = "velocity"
    ACC = "accel"
    VEL_ACC = "velocity+accel"
    POS_VEL = "position+velocity"
    POS_VEL_ACC = "position+velocity+accel"


_KINDS_BY_USE = {
    (True, False, False): _Kind.POS,
    (False, True, False): _Kind.VEL,
    (False, False, True): _Kind.ACC,
    (False, True, True): _Kind.VEL_ACC,
    (True, True, False): _Kind.POS_VEL,
    (True, True, True): _Kind.POS_VEL_ACC,
}

_INT8 = mavlink2.MAV_PARAM_TYPE_INT8
_INT16 = mavlink2.MAV_PARAM_TYPE_INT16
_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32

ARDUCOPTER_PARAMETERS: tuple[tuple[str, float, int], ...] = (
    ("MAV_SYSID", 1.0, _INT16),
    ("MAV_GCS_SYSID", 255.0, _INT16),
    ("FS_GCS_ENABLE", 0.0, _INT8),
    ("FS_GCS_TIMEOUT", 5.0, _REAL32),
    ("FS_OPTIONS", 16.0, _INT32),
    ("GUID_TIMEOUT", GUID_TIMEOUT_S, _REAL32),
    ("GUID_OPTIONS", 0.0, _INT32),
    ("DISARM_DELAY", AUTO_DISARM_DELAY_S, _INT8),
    ("FENCE_ENABLE", 0.0, _INT8),
    ("FENCE_TYPE", 7.0, _INT8),
    ("FENCE_ACTION", 1.0, _INT8),
    ("FENCE_ALT_MAX", 100.0, _REAL32),
    ("FENCE_RADIUS", 150.0, _REAL32),
    ("FENCE_MARGIN", 2.0, _REAL32),
    ("WPNAV_SPEED", 1000.0, _REAL32),
    ("WPNAV_ACCEL", 250.0, _REAL32),
    ("WPNAV_SPEED_UP", MAX_CLIMB_RATE_MPS * 100.0, _REAL32),
    ("WPNAV_SPEED_DN", MAX_DESCENT_RATE_MPS * 100.0, _REAL32),
    ("PSC_JERK_XY", 5.0, _REAL32),
    ("ANGLE_MAX", 3000.0, _INT16),
    ("PILOT_SPEED_UP", 250.0, _INT16),
    ("PILOT_SPEED_DN", 0.0, _INT16),
    ("LAND_SPEED", LAND_DESCENT_RATE_MPS * 100.0, _INT16),
)
"""(name, default, MAV_PARAM_TYPE) of the parameters an ArduCopter personality answers:
ArduCopter 4.7.0-dev SITL's defaults (with copter.parm) as read from the real SITL
(docs/autopilots.md). GUID_TIMEOUT (s) and DISARM_DELAY (s) take effect when set;
WPNAV_SPEED and WPNAV_ACCEL start at the vehicle's own ``max_speed_mps`` and
``max_accel_mps2`` (its physics); MAV_SYSID is read-only; the rest are informational
(GUID_OPTIONS among them: the simulated vehicle has no position catch-up in GUIDED, as a
real one with its bit 4 set)."""

PX4_PARAMETERS: tuple[tuple[str, float, int], ...] = (
    ("MAV_SYS_ID", 1.0, _INT32),
    ("COM_OF_LOSS_T", 1.0, _REAL32),
    ("COM_OBL_RC_ACT", 0.0, _INT32),
    ("NAV_DLL_ACT", 0.0, _INT32),
    ("COM_DL_LOSS_T", 10.0, _INT32),
    ("NAV_RCL_ACT", 2.0, _INT32),
    ("GF_ACTION", 2.0, _INT32),
    ("GF_MAX_HOR_DIST", 0.0, _REAL32),
    ("GF_MAX_VER_DIST", 0.0, _REAL32),
    ("MPC_XY_VEL_MAX", 12.0, _REAL32),
    ("MPC_ACC_HOR", 3.0, _REAL32),
    ("MPC_TILTMAX_AIR", 45.0, _REAL32),
    ("MPC_Z_VEL_MAX_UP", 3.0, _REAL32),
    ("MPC_Z_VEL_MAX_DN", 1.5, _REAL32),
)
"""The same for a PX4 personality: PX4 v1.16.2 SIH's defaults as read from the real SITL.
PX4 sends integer parameters bytewise in PARAM_VALUE's float (see :func:`param_wire_value`)."""

PARAMETER_TABLES: dict[str, tuple[tuple[str, float, int], ...]] = {
    "ardupilot": ARDUCOPTER_PARAMETERS,
    "px4": PX4_PARAMETERS,
}
_SYSID_PARAMETERS = frozenset({"MAV_SYSID", "MAV_SYS_ID"})
_INT_TYPE_FORMATS = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B",
    _INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H",
    _INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I",
    _INT32: "<i",
}


def param_wire_value(autopilot: str, param_type: int, value: float) -> float:
    """The float that PARAM_VALUE carries for ``value``.

    ArduPilot casts (5 -> 5.0); PX4 copies an integer's bytes into the float (10 ->
    1.4e-44, the float whose bit pattern is 10).
    """
    fmt = _INT_TYPE_FORMATS.get(param_type)
    if autopilot != "px4" or fmt is None:
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
    return float(struct.unpack("<f", raw)[0])


def param_value_from_field(autopilot: str, param_type: int, field: bytes) -> float:
    """The inverse of :func:`param_wire_value`, from PARAM_SET's four value bytes."""
    fmt = _INT_TYPE_FORMATS.get(param_type)
    if autopilot != "px4" or fmt is None:
        return float(struct.unpack("<f", field)[0])
    return float(struct.unpack(fmt, field[: struct.calcsize(fmt)])[0])


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _positive(value: float, key: str, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out < 0.0 or (out == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be finite and {bound}, got {value!r}")
    return out


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """How one simulated vehicle is built.

    Attributes:
        sysid: MAVLink system id, 1..254 (255 is the ground station's).
        start_position_ned_m: (north, east, down) start in the fleet's truth NED frame
            (about ``origin_*``), metres; down must be 0 (vehicles start on the ground).
        compid: MAVLink component id of the autopilot, 1..255.
        ready_after_s: Seconds after boot until the estimator has a position.
        max_accel_mps2: Saturation of the horizontal acceleration norm (and of the
            vertical acceleration), m/s².
        max_speed_mps: Saturation of the horizontal speed, m/s.
        battery_flight_s: Seconds of armed time that drain a full battery.
        signing_key: 32-byte MAVLink 2 signing key, or None for no signing.
        origin_lat_deg: Latitude of the truth frame's origin (the same for a whole
            fleet), degrees.
        origin_lon_deg: Longitude of the truth frame's origin, degrees.
        origin_alt_m: Altitude (AMSL) of the ground, metres.
        ekf_origin: An EKF origin the vehicle has from boot (an autopilot that booted
            long ago somewhere else, and was carried to its start); None: its estimator
            sets one at its own position when it becomes ready.
        autopilot: The personality: ``"ardupilot"`` (ArduCopter) or ``"px4"`` (PX4's
            modes, estimator report, takeoff, OFFBOARD rules and failsafes; see
            :class:`SimVehicle`).
        parameters: (name, value) set at boot over the personality's defaults (as an
            operator configures a vehicle before a mission); a name it does not answer
            is refused.
        response: How it answers GUIDED / OFFBOARD velocity targets; None: the
            personality's, fitted to the real stack (:data:`GUIDED_RESPONSES`).
        altitude_error_m: How far the estimator's altitude reads above the truth (m):
            LOCAL_POSITION_NED's z and the home set from it are off by this, as a real
            barometer-based estimate drifts (PX4 SITL measured its home 0.75 m below to
            0.4 m above its EKF origin); |error| <= 5 m.

    Raises:
        ConfigError: On an impossible value (path ``"<arguments>"``, key ``vehicle.*``).
    """

    sysid: int
    start_position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    compid: int = 1
    ready_after_s: float = 2.0
    max_accel_mps2: float = 3.0
    max_speed_mps: float = 5.0
    battery_flight_s: float = 600.0
    signing_key: bytes | None = None
    origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG
    origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG
    origin_alt_m: float = DEFAULT_ORIGIN_ALT_M
    autopilot: str = "ardupilot"
    altitude_error_m: float = 0.0
    parameters: tuple[tuple[str, float], ...] = ()
    ekf_origin: GeodeticPoint | None = None
    response: GuidedResponse | None = None

    def __post_init__(self) -> None:
        for key, value, low, high in (
            ("sysid", self.sysid, 1, 254),
            ("compid", self.compid, 1, 255),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(
                    ARGUMENTS_SOURCE, f"vehicle.{key}", f"must be an integer in [{low}, {high}]"
                )
        start = tuple(float(v) for v in self.start_position_ned_m)
        if len(start) != 3 or not _finite(*start):
            raise ConfigError(
                ARGUMENTS_SOURCE, "vehicle.start_position_ned_m", "must be 3 finite numbers"
            )
        if start[2] != 0.0:
            raise ConfigError(
                ARGUMENTS_SOURCE,
                "vehicle.start_position_ned_m",
                "down must be 0: vehicles start on the ground",
            )
        object.__setattr__(self, "start_position_ned_m", start)
        _positive(self.ready_after_s, "vehicle.ready_after_s", allow_zero=True)
        _positive(self.max_accel_mps2, "vehicle.max_accel_mps2")
        _positive(self.max_speed_mps, "vehicle.max_speed_mps")
        _positive(self.battery_flight_s, "vehicle.battery_flight_s")
        if self.signing_key is not None and (
            not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32
        ):
            raise ConfigError(ARGUMENTS_SOURCE, "vehicle.signing_key", "must be 32 bytes")
        if not (_finite(self.origin_lat_deg) and -90.0 <= self.origin_lat_deg <= 90.0):
            raise ConfigError(ARGUMENTS_SOURCE, "vehicle.origin_lat_deg", "must be in [-90, 90]")
        if not (_finite(self.origin_lon_deg) and -180.0 <= self.origin_lon_deg <= 180.0):
            raise ConfigError(ARGUMENTS_SOURCE, "vehicle.origin_lon_deg", "must be in [-180, 180]")
        if not _finite(self.origin_alt_m):
            raise ConfigError(ARGUMENTS_SOURCE, "vehicle.origin_alt_m", "must be finite")
        if self.ekf_origin is not None and not isinstance(self.ekf_origin, GeodeticPoint):
            raise ConfigError(ARGUMENTS_SOURCE, "vehicle.ekf_origin", "must be a GeodeticPoint")
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(
                ARGUMENTS_SOURCE, "vehicle.autopilot", f"must be one of {', '.join(AUTOPILOTS)}"
            )
        if self.response is not None and not (
            isinstance(self.response, GuidedResponse)
            and _finite(self.response.time_constant_s, self.response.dead_time_s)
            and self.response.time_constant_s > 0.0
            and 0.0 <= self.response.dead_time_s < 1.0
        ):
            raise ConfigError(
                ARGUMENTS_SOURCE,
                "vehicle.response",
                "must be a GuidedResponse with time_constant_s > 0 and dead_time_s in [0, 1)",
            )
        known = {name for name, _, _ in PARAMETER_TABLES[self.autopilot]}
        for name, number in self.parameters:
            if name not in known or not _finite(number):
                raise ConfigError(
                    ARGUMENTS_SOURCE,
                    f"vehicle.parameters.{name}",
                    f"a simulated {self.autopilot} has no such parameter"
                    if name not in known
                    else "must be finite",
                )
        if (
            isinstance(self.altitude_error_m, bool)
            or not isinstance(self.altitude_error_m, int | float)
            or not (_finite(self.altitude_error_m) and abs(self.altitude_error_m) <= 5.0)
        ):
            raise ConfigError(
                ARGUMENTS_SOURCE, "vehicle.altitude_error_m", "must be a number in [-5, 5] m"
            )


@dataclass(frozen=True, slots=True)
class VehicleCounts:
    """What a vehicle received and did with it, since boot.

    Attributes:
        messages_received: Decoded, accepted messages (any type).
        messages_sent: Messages put on the wire (garbage included).
        gcs_heartbeats: HEARTBEATs from a ground station (type MAV_TYPE_GCS).
        commands: COMMAND_LONG / COMMAND_INT addressed to this vehicle.
        setpoints_accepted: SET_POSITION_TARGET_LOCAL_NED taken as the new target.
        setpoints_ignored_mode: Setpoints dropped because the mode is not GUIDED.
        setpoints_ignored_takeoff: Setpoints dropped during the takeoff climb.
        setpoints_unsupported: Setpoints with a frame or type_mask not simulated.
        nonfinite_dropped: Setpoints and external poses dropped for NaN/inf fields.
        wrong_target: Messages addressed to another system or component.
        signature_rejected: Frames dropped for a missing or wrong signature.
        malformed: Pieces of bytes that were not a valid MAVLink frame.
        unhandled: Valid messages the simulator does nothing with.
        vision_position_estimates: VISION_POSITION_ESTIMATE received.
        odometry: ODOMETRY received.
        gps_global_origins: SET_GPS_GLOBAL_ORIGIN received.
        signing_setups: SETUP_SIGNING taken (not counting those refused while armed).
    """

    messages_received: int = 0
    messages_sent: int = 0
    gcs_heartbeats: int = 0
    commands: int = 0
    setpoints_accepted: int = 0
    setpoints_ignored_mode: int = 0
    setpoints_ignored_takeoff: int = 0
    setpoints_unsupported: int = 0
    nonfinite_dropped: int = 0
    wrong_target: int = 0
    signature_rejected: int = 0
    malformed: int = 0
    unhandled: int = 0
    vision_position_estimates: int = 0
    odometry: int = 0
    gps_global_origins: int = 0
    signing_setups: int = 0


_COUNT_NAMES = tuple(VehicleCounts.__dataclass_fields__)


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A snapshot of one simulated vehicle (its own local NED frame).

    Attributes:
        sysid: MAVLink system id.
        time_s: Vehicle time since boot, s.
        position_ned_m: (north, east, down) position, m.
        velocity_ned_mps: (north, east, down) velocity, m/s.
        accel_ned_mps2: Acceleration applied in the last step, m/s².
        mode: Current flight mode (for a PX4 personality: the behaviour it flies,
            :data:`PX4_BEHAVIOUR`).
        armed: Whether the motors are armed.
        landed: Whether the vehicle is on the ground.
        ready: Whether the estimator has a position.
        taking_off: Whether a takeoff climb is in progress.
        falling: Whether it is falling after an in-flight kill.
        battery_fraction: Remaining charge in [0, 1].
        battery_voltage_v: Pack voltage, V.
        pose_stream_enabled: Whether LOCAL_POSITION_NED is being sent.
        push_ned_mps2: Constant disturbance acceleration, m/s².
        counts: Counters since boot.
        mode_name: The autopilot's own name of its mode (``"GUIDED"``, ``"AUTO.LOITER"``).
        autopilot: The personality (``"ardupilot"`` or ``"px4"``).
        ekf_origin: (latitude deg, longitude deg, altitude m AMSL) of its EKF origin, or
            None while it has none.
    """

    sysid: int
    time_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]
    accel_ned_mps2: tuple[float, float, float]
    mode: CopterMode
    armed: bool
    landed: bool
    ready: bool
    taking_off: bool
    falling: bool
    battery_fraction: float
    battery_voltage_v: float
    pose_stream_enabled: bool
    push_ned_mps2: tuple[float, float, float]
    counts: VehicleCounts
    mode_name: str = ""
    autopilot: str = "ardupilot"
    ekf_origin: tuple[float, float, float] | None = None

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form (the mode by name)."""
        out = asdict(self)
        out["mode"] = self.mode.name
        return out


@dataclass(frozen=True, slots=True)
class ReceiveResult:
    """What :meth:`SimVehicle.receive` made of one datagram.

    Attributes:
        accepted: Messages decoded and handled.
        rejected: Frames dropped for their signature.
        malformed: Pieces that were not valid MAVLink.
        reply_to_sender: Packed datagrams for the datagram's sender only (the
            one-time notice that unsigned traffic is rejected).
    """

    accepted: int
    rejected: int
    malformed: int
    reply_to_sender: tuple[bytes, ...] = ()


@dataclass(slots=True)
class _Target:
    kind: _Kind
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    accel_ned_mps2: np.ndarray
    time_s: float


@dataclass(frozen=True, slots=True)
class _RecentCommand:
    params: tuple[float, ...]
    result: int
    time_s: float


class _Outbox:
    """The ``file`` of a pymavlink MAVLink object: collects packed frames."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def _same_params(a: Sequence[float], b: Sequence[float]) -> bool:
    return len(a) == len(b) and all(
        x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True)
    )


def _norm_clamp(vec: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vec))
    return vec * (limit / norm) if norm > limit else vec


def _text(value: object) -> str:
    if isinstance(value, bytes | bytearray):
        return bytes(value).rstrip(b"\0").decode("ascii", errors="replace")
    return str(value).rstrip("\0")


def signing_timestamp_now(unix_time_s: float | None = None) -> int:
    """The MAVLink 2 signing timestamp (10 µs units since 2015-01-01) of a wall time.

    Args:
        unix_time_s: Seconds since the Unix epoch; ``time.time()`` if omitted.
    """
    now = time.time() if unix_time_s is None else unix_time_s
    return max(0, int((now - SIGNING_EPOCH_UNIX_S) * 100_000))


class SimVehicle:
    """One simulated ArduCopter-like vehicle: physics, autopilot logic, MAVLink codec.

    Not thread-safe: one owner calls every method (the fleet's loop thread, or a test).

    Args:
        config: How the vehicle is built.
        seed: Seed of the random bytes sent by :meth:`queue_garbage`.
        signing_unix_time_s: Wall time (s since the Unix epoch) that the outgoing
            signing timestamps start from; ``time.time()`` if omitted. Only used with
            a signing key.
    """

    def __init__(
        self, config: VehicleConfig, *, seed: int = 0, signing_unix_time_s: float | None = None
    ) -> None:
        self._config = config
        self._rng = random.Random(seed)
        self._outbox = _Outbox()
        self._mav = mavlink2.MAVLink(
            self._outbox, srcSystem=config.sysid, srcComponent=config.compid
        )
        self._mav.robust_parsing = True
        self._signing_t0 = 0
        if config.signing_key is not None:
            self._signing_t0 = signing_timestamp_now(signing_unix_time_s)
            self._mav.signing.secret_key = config.signing_key
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = 0
            self._mav.signing.timestamp = self._signing_t0
        self._signing_notice_sent = False

        self._time_s = 0.0
        self._position = np.array(config.start_position_ned_m, dtype=np.float64)
        self._velocity = np.zeros(3)
        self._accel = np.zeros(3)
        self._push = np.zeros(3)
        self._phase = _Phase.GROUND
        self._landed = True
        self._armed = False
        self._mode = CopterMode.STABILIZE
        self._px4 = config.autopilot == "px4"
        # A PX4 personality's own mode (self._mode is the behaviour it flies); PX4 boots
        # in AUTO.LOITER (measured, disarmed on the ground).
        self._px4_mode: Px4Mode | None = None
        if self._px4:
            self._px4_mode = Px4Mode.LOITER
            self._mode = PX4_BEHAVIOUR[Px4Mode.LOITER]
        self._last_setpoint_s = -math.inf  # any valid SET_POSITION_TARGET_LOCAL_NED
        self._takeoff_climb_at: float | None = None  # PX4: when the takeoff climb starts
        self._landed_disarm_at: float | None = None  # PX4: "Disarmed by landing" due
        self._home_ned = np.array(config.start_position_ned_m, dtype=np.float64)
        self._home_ned[2] -= config.altitude_error_m  # the estimate's view of the ground
        # The frames: truth NED (physics) about the fleet's origin; the vehicle's own NED
        # about its EKF origin (None until it has one), which it reports in.
        self._world = GeodeticPoint(
            config.origin_lat_deg, config.origin_lon_deg, config.origin_alt_m
        )
        self._truth = FrameTransform(self._world, self._world)
        self._ekf_origin: GeodeticPoint | None = None
        self._local: FrameTransform | None = None
        if config.ekf_origin is not None:
            self._set_ekf_origin(config.ekf_origin, announce=False)
        self._revert: tuple[float, CopterMode, CopterMode] | None = None  # (at, to, failed)
        self._was_ready = self.ready
        if self._was_ready and self._ekf_origin is None:  # ready at boot
            self._set_ekf_origin(self._own_origin(), announce=False)
        self._takeoff_altitude_m = 0.0
        self._auto_disarm_at: float | None = None
        self._target: _Target | None = None
        # Targets received but not in effect yet (the response's dead time), oldest first.
        self._pending: deque[_Target] = deque()
        self._response = config.response or GUIDED_RESPONSES[config.autopilot]
        self._hold_ne: np.ndarray | None = None
        self._hold_d: float | None = None
        self._battery_fraction = 1.0
        self._pose_stream = True
        # The parameter table and its PARAM_VALUE encoding follow the personality.
        self._param_autopilot = config.autopilot
        self._param_table = PARAMETER_TABLES[self._param_autopilot]
        self._param_index = {name: i for i, (name, _, _) in enumerate(self._param_table)}
        self._params: dict[str, float] = {name: value for name, value, _ in self._param_table}
        for name in _SYSID_PARAMETERS & set(self._params):
            self._params[name] = float(config.sysid)
        if self._param_autopilot == "ardupilot":
            self._params["WPNAV_SPEED"] = config.max_speed_mps * 100.0
            self._params["WPNAV_ACCEL"] = config.max_accel_mps2 * 100.0
        self._params.update(config.parameters)
        self._intervals_s: dict[int, float | None] = {}
        self._next_due_s: dict[int, float] = {}
        for msg_id in DEFAULT_STREAM_RATES_HZ:
            self._restore_default_interval(msg_id)
        self._recent_commands: dict[tuple[int, int, int], _RecentCommand] = {}
        self._counts: dict[str, int] = dict.fromkeys(_COUNT_NAMES, 0)

    # ------------------------------------------------------------------ properties

    @property
    def config(self) -> VehicleConfig:
        """How the vehicle was built."""
        return self._config

    @property
    def sysid(self) -> int:
        """MAVLink system id."""
        return self._config.sysid

    @property
    def time_s(self) -> float:
        """Vehicle time since boot, s."""
        return self._time_s

    @property
    def ready(self) -> bool:
        """Whether the estimator has a position (``ready_after_s`` has passed)."""
        return self._time_s >= self._config.ready_after_s

    @property
    def mode(self) -> CopterMode:
        """Current flight mode."""
        return self._mode

    def snapshot(self) -> VehicleState:
        """The vehicle's state now, as an immutable value."""
        return VehicleState(
            sysid=self.sysid,
            time_s=self._time_s,
            position_ned_m=_tuple3(self._position),
            velocity_ned_mps=_tuple3(self._velocity),
            accel_ned_mps2=_tuple3(self._accel),
            mode=self._mode,
            armed=self._armed,
            landed=self._landed,
            ready=self.ready,
            taking_off=self._phase is _Phase.TAKEOFF,
            falling=self._phase is _Phase.FALLING,
            battery_fraction=self._battery_fraction,
            battery_voltage_v=self._battery_voltage_v(),
            pose_stream_enabled=self._pose_stream,
            push_ned_mps2=_tuple3(self._push),
            counts=VehicleCounts(**self._counts),
            mode_name=self._mode_name(),
            autopilot=self._config.autopilot,
            ekf_origin=None
            if self._ekf_origin is None
            else (
                self._ekf_origin.latitude_deg,
                self._ekf_origin.longitude_deg,
                self._ekf_origin.altitude_amsl_m,
            ),
        )

    def _mode_name(self) -> str:
        return self._mode.name if self._px4_mode is None else self._px4_mode.label

    # ------------------------------------------------------------------ faults

    def set_pose_stream(self, enabled: bool) -> None:
        """Stop or resume LOCAL_POSITION_NED (a frozen pose stream); nothing else."""
        self._pose_stream = bool(enabled)

    def set_battery_fraction(self, fraction: float) -> None:
        """Set the remaining charge.

        Args:
            fraction: Charge in [0, 1].

        Raises:
            ConfigError: If it is not a finite number in [0, 1].
        """
        value = float(fraction)
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise ConfigError(ARGUMENTS_SOURCE, "battery", f"must be in [0, 1], got {fraction!r}")
        self._battery_fraction = value

    def switch_mode(self, name: str) -> None:
        """Switch the mode from outside the link, as a pilot's RC switch or another
        ground station does: no command, no ACK, the next HEARTBEAT shows it.

        Args:
            name: The autopilot's name of the mode: an ArduCopter mode of
                :class:`CopterMode` (``"LOITER"``, ``"BRAKE"``, ...), or for a PX4
                personality ``"AUTO.LOITER"``, ``"AUTO.LAND"``, ``"OFFBOARD"``,
                ``"POSCTL"``.

        Raises:
            ConfigError: For a mode this personality does not have.
        """
        if self._px4:
            modes = {m.label: m for m in Px4Mode if m is not Px4Mode.TAKEOFF}
            if name not in modes:
                raise ConfigError(
                    ARGUMENTS_SOURCE, "mode", f"PX4 modes are {', '.join(modes)}, got {name!r}"
                )
            self._enter_px4_mode(modes[name])
            return
        try:
            mode = CopterMode[name]
        except KeyError as e:
            known = ", ".join(m.name for m in CopterMode)
            raise ConfigError(
                ARGUMENTS_SOURCE, "mode", f"ArduCopter modes are {known}, got {name!r}"
            ) from e
        self._enter_mode(mode)

    def set_push(self, accel_ned_mps2: Sequence[float]) -> None:
        """Set a constant disturbance acceleration added after the controller.

        Args:
            accel_ned_mps2: (north, east, down) acceleration, m/s².

        Raises:
            ConfigError: If it is not 3 finite numbers.
        """
        push = np.array([float(v) for v in accel_ned_mps2], dtype=np.float64)
        if push.shape != (3,) or not np.all(np.isfinite(push)):
            raise ConfigError(ARGUMENTS_SOURCE, "push", "must be 3 finite numbers (m/s², NED)")
        self._push = push

    def queue_garbage(self, count: int) -> None:
        """Queue ``count`` datagrams of random bytes and ``count`` NaN LOCAL_POSITION_NED.

        Args:
            count: How many of each, 1..1000.

        Raises:
            ConfigError: If ``count`` is out of range.
        """
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000:
            raise ConfigError(
                ARGUMENTS_SOURCE, "garbage", f"count must be in [1, 1000], got {count!r}"
            )
        nan = float("nan")
        for _ in range(count):
            length = self._rng.randint(1, 64)
            self._outbox.frames.append(bytes(self._rng.getrandbits(8) for _ in range(length)))
            self._counts["messages_sent"] += 1
            self._send(
                self._mav.local_position_ned_encode(
                    self._time_boot_ms(), nan, nan, nan, nan, nan, nan
                )
            )

    # ------------------------------------------------------------------ wire in

    def receive(self, datagram: bytes) -> ReceiveResult:
        """Parse one datagram and handle every accepted message in it.

        With a signing key, unsigned and wrongly signed frames are dropped and counted;
        the first one also yields a STATUSTEXT for the sender in ``reply_to_sender``.
        A frame cut short by the end of the datagram counts as malformed.

        Args:
            datagram: The bytes of one UDP datagram.
        """
        accepted = rejected = malformed = 0
        try:
            messages = self._mav.parse_buffer(datagram) or []
        except mavlink2.MAVError:
            messages = []
            malformed += 1
        if self._mav.buf_len() > 0:
            malformed += 1
        # Datagrams are independent: never let a cut-off frame swallow the next one.
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for msg in messages:
            msg_type = msg.get_type()
            if msg_type == "BAD_DATA":
                if getattr(msg, "reason", "") == "Invalid signature":
                    rejected += 1
                else:
                    malformed += 1
            elif msg_type.startswith("UNKNOWN"):
                self._counts["unhandled"] += 1
            else:
                accepted += 1
                self.handle(msg)
        self._counts["signature_rejected"] += rejected
        self._counts["malformed"] += malformed
        reply: tuple[bytes, ...] = ()
        if rejected and not self._signing_notice_sent:
            self._signing_notice_sent = True
            before = len(self._outbox.frames)
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, SIGNING_NOTICE)
            reply = tuple(self._outbox.frames[before:])
            del self._outbox.frames[before:]
        return ReceiveResult(accepted, rejected, malformed, reply)

    def handle(self, msg: mavlink2.MAVLink_message) -> None:
        """Act on one decoded, accepted message (replies go to the outbox).

        Args:
            msg: A message of the v2.0 ardupilotmega dialect.
        """
        self._counts["messages_received"] += 1
        handler = self._HANDLERS.get(msg.get_type())
        if handler is None:
            self._counts["unhandled"] += 1
            return
        handler(self, msg)

    # ------------------------------------------------------------------ wire out

    def pop_outgoing(self) -> list[bytes]:
        """Every packed datagram produced since the last call, oldest first."""
        frames = self._outbox.frames
        self._outbox.frames = []
        return frames

    # ------------------------------------------------------------------ time

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by ``dt_s``: timers, physics, battery, then the streams.

        Args:
            dt_s: Time step, s, finite and positive.

        Raises:
            ConfigError: If ``dt_s`` is not finite and positive.
        """
        dt = _positive(dt_s, "dt_s")
        self._time_s += dt
        if self._mav.signing.sign_outgoing:
            # Keep outgoing signing timestamps moving with (vehicle) time.
            self._mav.signing.timestamp = max(
                self._mav.signing.timestamp, self._signing_t0 + int(self._time_s * 100_000)
            )
        self._update_timers()
        self._integrate(dt)
        if self._armed:
            self._battery_fraction = max(
                0.0, self._battery_fraction - dt / self._config.battery_flight_s
            )
        self._send_due_streams()

    # ================================================================== internals

    def _update_timers(self) -> None:
        if not self._was_ready and self.ready:
            self._was_ready = True
            if self._ekf_origin is None:
                self._set_ekf_origin(self._own_origin())
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
            for msg_id in (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT):
                self._next_due_s[msg_id] = self._first_due(msg_id)
        if self._revert is not None and self._time_s >= self._revert[0]:
            _, back_to, failed = self._revert
            self._revert = None
            self._enter_mode(back_to)
            self._statustext(
                mavlink2.MAV_SEVERITY_WARNING,
                f"Mode change to {failed.name} failed: requires position",
            )
        if (
            self._armed
            and self._phase is _Phase.GROUND
            and self._auto_disarm_at is not None
            and self._time_s >= self._auto_disarm_at
        ):
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Disarming: landed (auto disarm)")
            self._set_armed(False)
        if self._px4:
            self._update_px4_timers()

    def _update_px4_timers(self) -> None:
        """PX4's own timers: disarm after landing, and the OFFBOARD loss failsafe."""
        if self._landed_disarm_at is not None and self._time_s >= self._landed_disarm_at:
            self._landed_disarm_at = None
            if self._armed and self._phase is _Phase.GROUND:
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Disarmed by landing")
                self._set_armed(False)
        loss_s = self._params.get("COM_OF_LOSS_T", PX4_OFFBOARD_LOSS_S)
        if (
            self._px4_mode is Px4Mode.OFFBOARD
            and self._armed
            and self._phase is _Phase.FLYING
            and self._time_s - self._last_setpoint_s > loss_s
        ):
            # COM_OBL_RC_ACT 0 (position mode) without RC: POSCTL, which descends.
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            self._enter_px4_mode(Px4Mode.POSCTL)

    # ---------------------------------------------------------------- physics

    def _integrate(self, dt: float) -> None:
        if (
            self._phase is _Phase.GROUND
            and self._px4
            and self._armed
            and self._px4_mode is Px4Mode.OFFBOARD
            and self._active_target() is not None
            and self._track_target()[1] < 0.0
        ):
            # PX4 leaves the ground in OFFBOARD on a setpoint that climbs (no takeoff
            # command, as real PX4 SITL does); ArduCopter's GUIDED needs its takeoff.
            self._phase = _Phase.FLYING
            self._landed = False
            self._auto_disarm_at = None
            self._landed_disarm_at = None
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Takeoff detected")
        if self._phase is _Phase.GROUND:
            self._accel = np.zeros(3)
            self._velocity = np.zeros(3)
            self._position[2] = 0.0
            return
        if self._phase is _Phase.FALLING:
            accel = np.array([0.0, 0.0, GRAVITY_MPS2])
        else:
            accel = self._control() + self._push
        self._position += self._velocity * dt + 0.5 * accel * dt * dt
        self._velocity += accel * dt
        self._accel = accel
        if self._phase is not _Phase.FALLING:
            self._velocity[:2] = _norm_clamp(self._velocity[:2], self._config.max_speed_mps)
            self._velocity[2] = min(
                max(self._velocity[2], -MAX_CLIMB_RATE_MPS), MAX_DESCENT_RATE_MPS
            )
        height = -self._position[2]
        if self._phase is _Phase.TAKEOFF:
            if self._landed and height > AIRBORNE_HEIGHT_M:
                self._landed = False
                if self._px4:
                    self._statustext(mavlink2.MAV_SEVERITY_INFO, "Takeoff detected")
            accept_m = PX4_TAKEOFF_ACCEPT_M if self._px4 else TAKEOFF_TOLERANCE_M
            if height >= self._takeoff_altitude_m - accept_m:
                self._phase = _Phase.FLYING
                self._landed = False
                if self._px4:  # AUTO.TAKEOFF is done: AUTO.LOITER climbs the rest
                    self._enter_px4_mode(Px4Mode.LOITER)
                self._hold_d = -self._takeoff_altitude_m
        if self._position[2] >= 0.0 and self._phase is not _Phase.TAKEOFF:
            self._touch_down()
        elif self._phase is _Phase.TAKEOFF and self._position[2] > 0.0:
            self._position[2] = 0.0
            self._velocity[2] = min(self._velocity[2], 0.0)

    def _touch_down(self) -> None:
        was_falling = self._phase is _Phase.FALLING
        self._position[2] = 0.0
        self._velocity = np.zeros(3)
        self._phase = _Phase.GROUND
        self._landed = True
        self._drop_targets()
        self._hold_ne = None
        self._hold_d = None
        if was_falling or not self._armed:
            return
        if self._px4:  # PX4's land detector, in whatever mode it came down
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Landing detected")
            self._landed_disarm_at = self._time_s + PX4_DISARM_LAND_S
        elif self._mode is CopterMode.LAND:
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Land complete: disarming")
            self._set_armed(False)
        else:
            self._auto_disarm_at = self._time_s + self._disarm_delay_s()

    def _control(self) -> np.ndarray:
        """The commanded acceleration (NED, m/s²), saturated, before the push."""
        cfg = self._config
        if self._phase is _Phase.TAKEOFF:
            a_h = self._hold_horizontal()
            # Climb at the takeoff rate, slowing down so as to stop at the altitude.
            remaining_m = max(0.0, self._takeoff_altitude_m + float(self._position[2]))
            rate = PX4_TAKEOFF_CLIMB_RATE_MPS if self._px4 else TAKEOFF_CLIMB_RATE_MPS
            climb_mps = min(rate, math.sqrt(2.0 * TAKEOFF_DECEL_MPS2 * remaining_m))
            if self._takeoff_climb_at is not None and self._time_s < self._takeoff_climb_at:
                climb_mps = 0.0  # PX4 spools up first
            a_z = VELOCITY_GAIN_PER_S * (-climb_mps - self._velocity[2])
        elif self._mode is CopterMode.LAND:
            # Like ArduCopter's LAND: the loiter controller holds the horizontal
            # position (against wind, a push) while it descends.
            a_h = self._hold_horizontal()
            rate = PX4_LAND_DESCENT_RATE_MPS if self._px4 else LAND_DESCENT_RATE_MPS
            a_z = VELOCITY_GAIN_PER_S * (rate - self._velocity[2])
        elif self._mode is CopterMode.GUIDED and self._active_target() is not None:
            a_h, a_z = self._track_target()
        elif self._mode is CopterMode.STABILIZE:
            # No pilot: level attitude, hover throttle; nothing holds the position.
            a_h = np.zeros(2)
            a_z = VELOCITY_GAIN_PER_S * (0.0 - self._velocity[2])
        else:  # LOITER, BRAKE, GUIDED without a live target: brake and hold.
            a_h = self._hold_horizontal()
            a_z = self._hold_vertical()
        a_h = _norm_clamp(np.asarray(a_h, dtype=np.float64), cfg.max_accel_mps2)
        a_z = float(min(max(a_z, -cfg.max_accel_mps2), cfg.max_accel_mps2))
        return np.array([a_h[0], a_h[1], a_z])

    def _drop_targets(self) -> None:
        self._target = None
        self._pending.clear()

    def _active_target(self) -> _Target | None:
        while self._pending and self._pending[0].time_s <= self._time_s:
            self._target = self._pending.popleft()
        target = self._target
        if target is None:
            return None
        if self._time_s - target.time_s <= self._target_timeout_s():
            return target
        # GUID_TIMEOUT: velocity and acceleration targets become zero. A position
        # target stays; anything else brakes to a hover.
        if target.kind in (_Kind.POS, _Kind.POS_VEL, _Kind.POS_VEL_ACC):
            if target.kind is not _Kind.POS:
                self._target = _Target(
                    _Kind.POS, target.position_ned_m, np.zeros(3), np.zeros(3), target.time_s
                )
            return self._target
        self._target = None
        return None

    def _track_target(self) -> tuple[np.ndarray, float]:
        target = self._active_target()
        assert target is not None
        self._hold_ne = None
        self._hold_d = None
        kind = target.kind
        if kind is _Kind.ACC:
            return target.accel_ned_mps2[:2].copy(), float(target.accel_ned_mps2[2])
        v_cmd = np.zeros(3)
        if kind in (_Kind.VEL, _Kind.VEL_ACC, _Kind.POS_VEL, _Kind.POS_VEL_ACC):
            v_cmd = target.velocity_ned_mps.copy()
        if kind in (_Kind.POS, _Kind.POS_VEL, _Kind.POS_VEL_ACC):
            v_cmd = v_cmd + POSITION_GAIN_PER_S * (target.position_ned_m - self._position)
        v_cmd[:2] = _norm_clamp(v_cmd[:2], self._config.max_speed_mps)
        v_cmd[2] = min(max(v_cmd[2], -MAX_CLIMB_RATE_MPS), MAX_DESCENT_RATE_MPS)
        a = (v_cmd - self._velocity) / self._response.time_constant_s
        if kind in (_Kind.VEL_ACC, _Kind.POS_VEL_ACC):
            a = a + target.accel_ned_mps2
        return a[:2], float(a[2])

    def _hold_horizontal(self) -> np.ndarray:
        v = self._velocity[:2]
        if self._hold_ne is None:
            # Hold the stopping point (as ArduCopter's brake/loiter does), so a steady
            # push cannot keep the vehicle drifting at push / gain for ever.
            speed = float(np.linalg.norm(v))
            self._hold_ne = self._position[:2] + v * (speed / (2.0 * self._config.max_accel_mps2))
        v_cmd = _norm_clamp(
            POSITION_GAIN_PER_S * (self._hold_ne - self._position[:2]), self._config.max_speed_mps
        )
        return VELOCITY_GAIN_PER_S * (v_cmd - v)

    def _hold_vertical(self) -> float:
        vz = float(self._velocity[2])
        if self._hold_d is None:
            if abs(vz) >= HOLD_CAPTURE_SPEED_MPS:
                return VELOCITY_GAIN_PER_S * (0.0 - vz)
            self._hold_d = float(self._position[2])
        vz_cmd = POSITION_GAIN_PER_S * (self._hold_d - float(self._position[2]))
        vz_cmd = min(max(vz_cmd, -MAX_CLIMB_RATE_MPS), MAX_DESCENT_RATE_MPS)
        return VELOCITY_GAIN_PER_S * (vz_cmd - vz)

    def _target_timeout_s(self) -> float:
        """ArduCopter's GUID_TIMEOUT; PX4 keeps an OFFBOARD setpoint until its loss
        failsafe (COM_OF_LOSS_T) takes the vehicle out of OFFBOARD."""
        return math.inf if self._px4 else self._params["GUID_TIMEOUT"]

    def _disarm_delay_s(self) -> float:
        """Armed on the ground without a takeoff for this long disarms."""
        return PX4_DISARM_PREFLIGHT_S if self._px4 else self._params["DISARM_DELAY"]

    def _battery_voltage_v(self) -> float:
        return BATTERY_EMPTY_V + (BATTERY_FULL_V - BATTERY_EMPTY_V) * self._battery_fraction

    # ---------------------------------------------------------------- modes, arming

    def _request_mode(self, number: int) -> int:
        try:
            mode = CopterMode(number)
        except ValueError:
            self._statustext(
                mavlink2.MAV_SEVERITY_WARNING, f"Mode change to {number} failed: unknown mode"
            )
            return mavlink2.MAV_RESULT_FAILED
        if mode is self._mode:
            return mavlink2.MAV_RESULT_ACCEPTED
        if mode in _MODES_NEEDING_POSITION and not self.ready:
            # What a real ArduCopter appears to do before its EKF has a position: the
            # change is acknowledged and shows, then it falls back.
            back_to = self._revert[1] if self._revert is not None else self._mode
            self._enter_mode(mode)
            self._revert = (self._time_s + MODE_REVERT_DELAY_S, back_to, mode)
            return mavlink2.MAV_RESULT_ACCEPTED
        self._enter_mode(mode)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode: CopterMode) -> None:
        self._revert = None
        changed = mode is not self._mode
        self._mode = mode
        self._drop_targets()
        self._hold_ne = None
        self._hold_d = None
        if self._phase is _Phase.TAKEOFF and mode is not CopterMode.GUIDED:
            self._phase = _Phase.FLYING if not self._landed else _Phase.GROUND
            if self._phase is _Phase.GROUND:
                self._position[2] = 0.0
                self._velocity = np.zeros(3)
        if changed:
            self._send(self._build(MSG_HEARTBEAT))

    def _set_armed(self, armed: bool) -> None:
        if armed == self._armed:
            return
        self._armed = armed
        self._auto_disarm_at = self._time_s + self._disarm_delay_s() if armed else None
        self._landed_disarm_at = None
        if armed and self._px4:  # PX4 sets its home again at arming, from its estimate
            self._home_ned = self._estimated_position()
        if not armed and self._phase is not _Phase.GROUND:
            self._phase = _Phase.FALLING
            self._drop_targets()
        self._send(self._build(MSG_HEARTBEAT))

    def _arm(self) -> int:
        if self._armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        if not self.ready:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
            return mavlink2.MAV_RESULT_FAILED
        if self._mode not in _ARMABLE_MODES:
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL, f"Arm: Mode {self._mode.name} not armable"
            )
            return mavlink2.MAV_RESULT_FAILED
        if self._phase is not _Phase.GROUND:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Arm: not landed")
            return mavlink2.MAV_RESULT_FAILED
        self._set_armed(True)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _disarm(self, force: bool) -> int:
        if not self._armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        if not self._landed and not force:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Disarm: not landed")
            return mavlink2.MAV_RESULT_FAILED
        if self._landed:
            self._phase = _Phase.GROUND
            self._position[2] = 0.0
        else:
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL, "Forced disarm in flight: motors stopped"
            )
        self._set_armed(False)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _takeoff(self, altitude_m: float) -> int:
        if not math.isfinite(altitude_m) or altitude_m <= 0.0:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Takeoff: altitude must be positive")
            return mavlink2.MAV_RESULT_DENIED
        reason = None
        if self._mode is not CopterMode.GUIDED:
            reason = f"Takeoff: not in GUIDED (mode {self._mode.name})"
        elif not self._armed:
            reason = "Takeoff: not armed"
        elif self._phase is not _Phase.GROUND:
            reason = "Takeoff: already flying"
        if reason is not None:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, reason)
            return mavlink2.MAV_RESULT_FAILED
        self._phase = _Phase.TAKEOFF
        self._takeoff_altitude_m = altitude_m
        self._auto_disarm_at = None
        self._drop_targets()
        self._hold_ne = None
        self._hold_d = None
        return mavlink2.MAV_RESULT_ACCEPTED

    # ---------------------------------------------------------------- handlers

    def _targets_me(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.sysid) and (
            target_component is None or target_component in (0, self._config.compid)
        )
        if not ok:
            self._counts["wrong_target"] += 1
        return ok

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type == mavlink2.MAV_TYPE_GCS:
            self._counts["gcs_heartbeats"] += 1

    def _on_command_long(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        self._command(msg, msg.command, tuple(float(p) for p in params), int(msg.confirmation))

    def _on_command_int(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(msg, msg.command, tuple(float(p) for p in params), 0)

    def _command(
        self, msg: Any, command: int, params: tuple[float, ...], confirmation: int
    ) -> None:
        self._counts["commands"] += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (src[0], src[1], command)
        cached = self._recent_commands.get(key)
        if (
            confirmation > 0
            and cached is not None
            and _same_params(cached.params, params)
            and self._time_s - cached.time_s <= COMMAND_CACHE_S
        ):
            result = cached.result  # a retry: answer again, do not act again
        else:
            result = self._execute(command, params)
            if command in _STATEFUL_COMMANDS:
                self._recent_commands[key] = _RecentCommand(params, result, self._time_s)
        self._send(
            self._mav.command_ack_encode(
                command, result, 0, 0, target_system=src[0], target_component=src[1]
            )
        )

    def _execute(self, command: int, p: tuple[float, ...]) -> int:
        if self._px4:
            result = self._execute_px4(command, p)
            if result is not None:
                return result
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            if (
                not _finite(p[0], p[1])
                or not int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            ):
                return mavlink2.MAV_RESULT_DENIED
            if p[1] != int(p[1]):
                return mavlink2.MAV_RESULT_DENIED
            return self._request_mode(int(p[1]))
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return self._arm()
            if p[0] == 0.0:
                return self._disarm(force=p[1] == FORCE_DISARM_MAGIC)
            return mavlink2.MAV_RESULT_DENIED
        if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if command == mavlink2.MAV_CMD_NAV_LAND:
            return self._request_mode(CopterMode.LAND)
        if command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._cmd_message_interval(p[0], p[1])
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            if not _finite(p[0]) or p[0] != int(p[0]):
                return mavlink2.MAV_RESULT_DENIED
            msg = self._build(int(p[0])) if int(p[0]) in _REQUESTABLE else None
            if msg is None and int(p[0]) in (MSG_GPS_GLOBAL_ORIGIN, MSG_HOME_POSITION):
                return mavlink2.MAV_RESULT_ACCEPTED  # none yet: ArduCopter sends nothing
            if msg is None:
                return mavlink2.MAV_RESULT_FAILED
            self._send(msg)
            return mavlink2.MAV_RESULT_ACCEPTED
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self._build(MSG_AUTOPILOT_VERSION))
            return mavlink2.MAV_RESULT_ACCEPTED
        if command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            msg = self._build(MSG_HOME_POSITION)
            if msg is None:
                return mavlink2.MAV_RESULT_FAILED
            self._send(msg)
            return mavlink2.MAV_RESULT_ACCEPTED
        return mavlink2.MAV_RESULT_UNSUPPORTED

    # ---------------------------------------------------------------- PX4

    def _execute_px4(self, command: int, p: tuple[float, ...]) -> int | None:
        """The commands a PX4 personality handles its own way (None: as ArduCopter)."""
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            if (
                not _finite(p[0], p[1])
                or not int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                or p[1] != int(p[1])
            ):
                return mavlink2.MAV_RESULT_DENIED
            sub = int(p[2]) if _finite(p[2]) and p[2] == int(p[2]) else 0
            return self._px4_request_mode(int(p[1]), sub)
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and p[0] == 1.0:
            return self._px4_arm()
        if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return self._px4_takeoff(p[6])
        if command == mavlink2.MAV_CMD_NAV_LAND:
            return self._px4_request_mode(*Px4Mode.LAND.value)
        return None

    def _offboard_available(self) -> bool:
        """PX4 v1.16 offers OFFBOARD while a setpoint came within COM_OF_LOSS_T
        (measured: one setpoint 50 ms before the request was enough in flight)."""
        loss_s = self._params.get("COM_OF_LOSS_T", PX4_OFFBOARD_LOSS_S)
        return self._time_s - self._last_setpoint_s <= loss_s

    def _px4_request_mode(self, main: int, sub: int) -> int:
        try:
            mode = Px4Mode((main, sub if main == 4 else 0))
        except ValueError:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, f"Unsupported mode {main}.{sub}")
            return mavlink2.MAV_RESULT_FAILED
        if mode is Px4Mode.TAKEOFF:
            return self._px4_takeoff(math.nan)
        if mode is self._px4_mode:
            return mavlink2.MAV_RESULT_ACCEPTED
        # Disarmed, PX4 takes any mode as the user's intent (measured: OFFBOARD without a
        # single setpoint); armed, a mode it cannot fly now is refused.
        if self._armed and (
            (mode is Px4Mode.OFFBOARD and not self._offboard_available())
            or (mode is not Px4Mode.LAND and not self.ready)
        ):
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL,
                f"Switching to {mode.label.title()} is currently not available",
            )
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_px4_mode(mode)
        return mavlink2.MAV_RESULT_ACCEPTED

    def _enter_px4_mode(self, mode: Px4Mode) -> None:
        changed = mode is not self._px4_mode
        self._revert = None
        self._px4_mode = mode
        self._mode = PX4_BEHAVIOUR[mode]
        self._drop_targets()
        self._hold_ne = None
        self._hold_d = None
        if self._phase is _Phase.TAKEOFF and mode is not Px4Mode.TAKEOFF:
            self._takeoff_climb_at = None  # another mode ends the takeoff where it is
            self._phase = _Phase.FLYING if not self._landed else _Phase.GROUND
            if self._phase is _Phase.GROUND:
                self._position[2] = 0.0
                self._velocity = np.zeros(3)
        if changed:
            self._send(self._build(MSG_HEARTBEAT))

    def _px4_arm(self) -> int:
        if self._armed:
            return mavlink2.MAV_RESULT_ACCEPTED
        # Measured: arming in OFFBOARD without setpoints is refused with this text.
        if not self.ready or (
            self._px4_mode is Px4Mode.OFFBOARD and not self._offboard_available()
        ):
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL,
                "Arming denied: Resolve system health failures first",
            )
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        if self._phase is not _Phase.GROUND:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        self._set_armed(True)
        self._statustext(mavlink2.MAV_SEVERITY_INFO, "Armed by external command")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _px4_takeoff(self, altitude_amsl_m: float) -> int:
        """MAV_CMD_NAV_TAKEOFF with param7 above mean sea level (NaN: MIS_TAKEOFF_ALT
        above home): AUTO.TAKEOFF, which spools up, climbs, and gives way to
        AUTO.LOITER :data:`PX4_TAKEOFF_ACCEPT_M` below the target."""
        if math.isnan(altitude_amsl_m):
            height = PX4_TAKEOFF_DEFAULT_M
        else:
            height = altitude_amsl_m - self._home_altitude_amsl_m()
        if not math.isfinite(height) or height <= 0.0:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, "Takeoff denied: altitude below home")
            return mavlink2.MAV_RESULT_DENIED
        reason = None
        if not self._armed:
            reason = "Takeoff denied: disarmed"
        elif self._phase is not _Phase.GROUND:
            reason = "Takeoff denied: already flying"
        if reason is not None:
            self._statustext(mavlink2.MAV_SEVERITY_WARNING, reason)
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_px4_mode(Px4Mode.TAKEOFF)
        self._phase = _Phase.TAKEOFF
        self._takeoff_altitude_m = height
        self._takeoff_climb_at = self._time_s + PX4_TAKEOFF_SPOOLUP_S
        self._auto_disarm_at = None
        return mavlink2.MAV_RESULT_ACCEPTED

    def _home_altitude_amsl_m(self) -> float:
        """Altitude (AMSL) of the home the autopilot set (from its estimate)."""
        return self._config.origin_alt_m - float(self._home_ned[2])

    def _estimated_position(self) -> np.ndarray:
        """The estimator's position (NED): the truth with the altitude error."""
        p = self._position.copy()
        p[2] -= self._config.altitude_error_m
        return p

    def _cmd_message_interval(self, msg_id_f: float, interval_us: float) -> int:
        if not _finite(msg_id_f, interval_us) or msg_id_f != int(msg_id_f):
            return mavlink2.MAV_RESULT_DENIED
        msg_id = int(msg_id_f)
        if msg_id not in DEFAULT_STREAM_RATES_HZ or msg_id == self._foreign_estimator_report():
            return mavlink2.MAV_RESULT_FAILED
        if interval_us == -1.0:
            self._intervals_s[msg_id] = None
        elif interval_us == 0.0:
            self._restore_default_interval(msg_id)
        elif interval_us > 0.0:
            self._intervals_s[msg_id] = interval_us * 1e-6
            self._next_due_s[msg_id] = self._first_due(msg_id)
        else:
            return mavlink2.MAV_RESULT_DENIED
        return mavlink2.MAV_RESULT_ACCEPTED

    def _foreign_estimator_report(self) -> int:
        """The estimator report of the other autopilot (this one never sends it)."""
        return MSG_EKF_STATUS_REPORT if self._px4 else MSG_ESTIMATOR_STATUS

    def _restore_default_interval(self, msg_id: int) -> None:
        """Restore the default rate of ``msg_id``."""
        rate_hz = DEFAULT_STREAM_RATES_HZ[msg_id]
        self._intervals_s[msg_id] = 1.0 / rate_hz if rate_hz > 0.0 else None
        self._next_due_s[msg_id] = self._first_due(msg_id)

    def _first_due(self, msg_id: int, *, after_now: bool = False) -> float:
        """The first multiple of the stream's interval on the boot clock not before now
        (``after_now``: after now).

        A fleet's vehicles share one clock, so streams at the same rate are in phase
        across the fleet, as in lock-stepped SITL instances (and as a mocap frame
        carries every body at once).
        """
        interval = self._intervals_s.get(msg_id)
        if interval is None:
            return self._time_s
        if after_now:
            return (math.floor(self._time_s / interval + 1e-9) + 1) * interval
        return math.ceil(self._time_s / interval - 1e-9) * interval

    def _on_set_mode(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system):
            return
        if not msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = mavlink2.MAV_RESULT_DENIED
        elif self._px4:
            custom = int(msg.custom_mode)
            result = self._px4_request_mode((custom >> 16) & 0xFF, (custom >> 24) & 0xFF)
        else:
            result = self._request_mode(int(msg.custom_mode))
        self._send(
            self._mav.command_ack_encode(
                mavlink2.MAVLINK_MSG_ID_SET_MODE,
                result,
                0,
                0,
                target_system=msg.get_srcSystem(),
                target_component=msg.get_srcComponent(),
            )
        )

    def _on_setpoint(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        use = (mask & _MASK_POS == 0, mask & _MASK_VEL == 0, mask & _MASK_ACC == 0)
        partial = any(
            group not in (0, full)
            for group, full in (
                (mask & _MASK_POS, _MASK_POS),
                (mask & _MASK_VEL, _MASK_VEL),
                (mask & _MASK_ACC, _MASK_ACC),
            )
        )
        kind = None if partial or mask & _MASK_FORCE else _KINDS_BY_USE.get(use)
        if kind is None or msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            self._counts["setpoints_unsupported"] += 1
            return
        pos = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        acc = np.array([msg.afx, msg.afy, msg.afz], dtype=np.float64)
        used = [v for v, u in zip((pos, vel, acc), use, strict=True) if u]
        yaw_used = [
            float(value)
            for value, bit in ((msg.yaw, _MASK_YAW), (msg.yaw_rate, _MASK_YAW_RATE))
            if not mask & bit
        ]
        if not all(np.all(np.isfinite(v)) for v in used) or not _finite(*yaw_used):
            self._counts["nonfinite_dropped"] += 1
            return
        self._last_setpoint_s = self._time_s  # PX4 offers OFFBOARD on this, in any mode
        pos, vel, acc = self._from_local(pos, vel, acc)
        if self._mode is not CopterMode.GUIDED:
            self._counts["setpoints_ignored_mode"] += 1
            return
        if self._phase is _Phase.TAKEOFF:
            self._counts["setpoints_ignored_takeoff"] += 1
            return
        # In effect a dead time later (its GUID_TIMEOUT counts from then).
        target = _Target(kind, pos, vel, acc, self._time_s + self._response.dead_time_s)
        if self._response.dead_time_s > 0.0:
            self._pending.append(target)
        else:
            self._target = target
        self._counts["setpoints_accepted"] += 1

    def _on_vision(self, msg: Any) -> None:
        if not _finite(msg.x, msg.y, msg.z, msg.roll, msg.pitch, msg.yaw):
            self._counts["nonfinite_dropped"] += 1
            return
        self._counts["vision_position_estimates"] += 1

    def _on_odometry(self, msg: Any) -> None:
        if not _finite(msg.x, msg.y, msg.z, *msg.q):
            self._counts["nonfinite_dropped"] += 1
            return
        self._counts["odometry"] += 1

    def _on_gps_origin(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system):
            return
        self._counts["gps_global_origins"] += 1
        try:
            origin = GeodeticPoint.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
        except ValueError:
            return
        # Before it has an origin both stacks take it; after, ArduCopter ignores it
        # (silently) and PX4 moves its frame to it (measured, docs/autopilots.md).
        if self._ekf_origin is None or self._px4:
            self._set_ekf_origin(origin)

    # ---------------------------------------------------------------- frames

    def _set_ekf_origin(self, origin: GeodeticPoint, *, announce: bool = True) -> None:
        """Make ``origin`` the EKF origin; tell the ground station (both stacks do)."""
        self._ekf_origin = origin
        # ArduCopter's local z = 0 stays at the altitude it started at, whatever the
        # origin's altitude says; PX4's frame is geometric about the origin.
        frame_altitude = origin.altitude_amsl_m if self._px4 else self._config.origin_alt_m
        self._local = FrameTransform(
            GeodeticPoint(origin.latitude_deg, origin.longitude_deg, frame_altitude), self._world
        )
        if announce:
            for msg_id in (MSG_GPS_GLOBAL_ORIGIN, MSG_HOME_POSITION):
                msg = self._build(msg_id)
                if msg is not None:
                    self._send(msg)

    def _home_position(self) -> Any:
        """HOME_POSITION, or None before the vehicle has an origin (it sets its home
        with it): the home's place, and its position about the EKF origin it reports
        (geometric, on both stacks: measured)."""
        origin = self._ekf_origin
        if origin is None:
            return None
        home = self._home_ned  # PX4 sets it again at arming (from its estimate)
        lat, lon = self._lat_lon_e7(home[0], home[1])
        place = GeodeticPoint(lat * 1e-7, lon * 1e-7, self._home_altitude_amsl_m())
        x, y, z = FrameTransform(origin, self._world).world_enu_to_ned(
            geodetic_to_enu(place, self._world)
        )
        return self._mav.home_position_encode(
            lat,
            lon,
            round(place.altitude_amsl_m * 1000.0),
            x,
            y,
            z,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def _own_origin(self) -> GeodeticPoint:
        """The origin its estimator sets from its own GPS: where it stands, at the
        ground's altitude."""
        here = self._place(self._position)
        return GeodeticPoint(here.latitude_deg, here.longitude_deg, self._config.origin_alt_m)

    def _place(self, position_ned_m: np.ndarray) -> GeodeticPoint:
        """The place of a truth-frame position (NED, m)."""
        return ned_to_geodetic(position_ned_m, self._world)

    def _to_local(self, position_ned_m: np.ndarray, origin: FrameTransform) -> np.ndarray:
        """A truth-frame position (NED, m) in the NED frame of ``origin``."""
        return origin.world_enu_to_ned(self._truth.ned_to_world_enu(position_ned_m))

    def _from_local(
        self, position_ned_m: np.ndarray, velocity_ned_mps: np.ndarray, accel_ned_mps2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A setpoint's vectors from the vehicle's own NED into the truth frame (as they
        are, without an origin yet)."""
        local = self._local
        if local is None:
            return position_ned_m, velocity_ned_mps, accel_ned_mps2
        truth = self._truth
        return (
            truth.world_enu_to_ned(local.ned_to_world_enu(position_ned_m)),
            truth.rotate_world_enu_to_ned(local.rotate_ned_to_world_enu(velocity_ned_mps)),
            truth.rotate_world_enu_to_ned(local.rotate_ned_to_world_enu(accel_ned_mps2)),
        )

    def _on_param_request_list(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        for index in range(len(self._param_table)):
            self._send_param(index)

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        index = int(msg.param_index)
        if index < 0:
            index = self._param_index.get(_text(msg.param_id), -1)
        if 0 <= index < len(self._param_table):
            self._send_param(index)

    def _on_param_set(self, msg: Any) -> None:
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        name = _text(msg.param_id)
        index = self._param_index.get(name)
        if index is None:
            return  # like both stacks: an unknown parameter gets no answer
        field = struct.pack("<f", float(msg.param_value))
        value = param_value_from_field(self._param_autopilot, self._param_table[index][2], field)
        if name not in _SYSID_PARAMETERS and math.isfinite(value) and value >= 0.0:
            self._params[name] = value
        self._send_param(index)

    def _on_setup_signing(self, msg: Any) -> None:
        # What ArduPilot does (GCS_Signing.cpp): refused while armed; an all-zero key and
        # timestamp turns signing off; otherwise the key is stored and used at once on
        # every link, with a timestamp a minute past the initial one. There is no answer.
        if not self._targets_me(msg.target_system, msg.target_component):
            return
        if self._armed:
            self._statustext(mavlink2.MAV_SEVERITY_ERROR, "ERROR: Won't setup signing when armed")
            return
        self._counts["signing_setups"] += 1
        key = bytes(msg.secret_key)
        signing = self._mav.signing
        if not any(key) and int(msg.initial_timestamp) == 0:
            signing.secret_key = None
            signing.sign_outgoing = False
            return
        signing.secret_key = key
        signing.sign_outgoing = True
        signing.link_id = 0
        signing.stream_timestamps.clear()
        signing.timestamp = int(msg.initial_timestamp) + SIGNING_TIMESTAMP_ADVANCE
        # From then on its clock is the initial timestamp plus the time since (ArduPilot
        # follows GPS time); the minute ahead is used up by the messages it signs.
        self._signing_t0 = int(msg.initial_timestamp) - int(self._time_s * 100_000)

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            now_ns = int(self._time_s * 1e9)
            self._send(self._mav.timesync_encode(now_ns, msg.ts1))

    _HANDLERS: ClassVar[dict[str, Callable[[SimVehicle, Any], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "VISION_POSITION_ESTIMATE": _on_vision,
        "ODOMETRY": _on_odometry,
        "SET_GPS_GLOBAL_ORIGIN": _on_gps_origin,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "SETUP_SIGNING": _on_setup_signing,
        "TIMESYNC": _on_timesync,
    }

    # ---------------------------------------------------------------- messages

    def _send(self, msg: Any) -> None:
        self._mav.send(msg)
        self._counts["messages_sent"] += 1

    def _statustext(self, severity: int, text: str) -> None:
        self._send(self._mav.statustext_encode(severity, text.encode("ascii")[:50]))

    def _send_param(self, index: int) -> None:
        name, _, param_type = self._param_table[index]
        self._send(
            self._mav.param_value_encode(
                name.encode("ascii"),
                param_wire_value(self._param_autopilot, param_type, self._params[name]),
                param_type,
                len(self._param_table),
                index,
            )
        )

    def _send_due_streams(self) -> None:
        for msg_id, interval in self._intervals_s.items():
            if interval is None or self._time_s < self._next_due_s[msg_id]:
                continue
            due = self._next_due_s[msg_id] + interval
            # Fell behind by more than an interval (a slow loop): skip ahead, no burst.
            if due <= self._time_s:
                due = self._first_due(msg_id, after_now=True)
            self._next_due_s[msg_id] = due
            if msg_id == MSG_LOCAL_POSITION_NED and not self._pose_stream:
                continue
            msg = self._build(msg_id)
            if msg is not None:
                self._send(msg)

    def _time_boot_ms(self) -> int:
        return round(self._time_s * 1000.0) & 0xFFFFFFFF

    def _lat_lon_e7(self, north_m: float, east_m: float) -> tuple[int, int]:
        place = self._place(np.array([north_m, east_m, 0.0]))
        return round(place.latitude_deg * 1e7), round(place.longitude_deg * 1e7)

    def _system_status(self) -> int:
        if self._phase is _Phase.FALLING:
            return mavlink2.MAV_STATE_CRITICAL
        if self._armed:
            if self._battery_fraction < BATTERY_CRITICAL_FRACTION:
                return mavlink2.MAV_STATE_CRITICAL
            return mavlink2.MAV_STATE_ACTIVE
        return mavlink2.MAV_STATE_STANDBY

    def _landed_state(self) -> int:
        if self._phase is _Phase.TAKEOFF:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self._landed:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self._mode is CopterMode.LAND:
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    def _build(self, msg_id: int) -> Any:
        """The message ``msg_id`` as of now, or None if the vehicle cannot send it."""
        mav = self._mav
        t_ms = self._time_boot_ms()
        p, v = self._position, self._velocity
        if msg_id == MSG_HEARTBEAT:
            base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0
            )
            if self._px4_mode is not None:
                autopilot, custom_mode = mavlink2.MAV_AUTOPILOT_PX4, self._px4_mode.custom_mode
            else:
                autopilot, custom_mode = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, int(self._mode)
            return mav.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR,
                autopilot,
                base_mode,
                custom_mode,
                self._system_status(),
            )
        if msg_id == MSG_SYS_STATUS:
            health = _SENSORS_PRESENT if self.ready else _SENSORS_PRESENT & ~_SENSORS_NEED_POSITION
            current_ca = 1500 if self._armed else 50
            return mav.sys_status_encode(
                _SENSORS_PRESENT,
                _SENSORS_PRESENT,
                health,
                100,
                round(self._battery_voltage_v() * 1000.0),
                current_ca,
                round(self._battery_fraction * 100.0),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if msg_id == MSG_BATTERY_STATUS:
            cell_mv = round(self._battery_voltage_v() * 1000.0 / BATTERY_CELLS)
            voltages = [cell_mv] * BATTERY_CELLS + [65535] * (10 - BATTERY_CELLS)
            return mav.battery_status_encode(
                0,
                mavlink2.MAV_BATTERY_FUNCTION_ALL,
                mavlink2.MAV_BATTERY_TYPE_LIPO,
                32767,
                voltages,
                1500 if self._armed else 50,
                -1,
                -1,
                round(self._battery_fraction * 100.0),
            )
        if msg_id == MSG_ESTIMATOR_STATUS:
            if not self._px4:
                return None  # ArduPilot reports EKF_STATUS_REPORT
            if not self.ready:
                flags = PX4_EST_BOOTING
            elif self._landed and self._phase is _Phase.GROUND:
                flags = PX4_EST_AT_REST
            else:
                flags = PX4_EST_FLYING
            ratio = 0.1 if self.ready else 1.0
            return mav.estimator_status_encode(
                int(self._time_s * 1e6), flags, ratio, ratio, ratio, ratio, 0.0, 0.0, 0.5, 0.8
            )
        if msg_id == MSG_GPS_RAW_INT:
            lat, lon = self._lat_lon_e7(p[0], p[1])
            fix, sats = (3, 12) if self.ready else (1, 3)
            return mav.gps_raw_int_encode(
                int(self._time_s * 1e6),
                fix,
                lat,
                lon,
                round((self._config.origin_alt_m - p[2]) * 1000.0),
                80 if self.ready else 9999,
                120 if self.ready else 9999,
                round(float(np.linalg.norm(v[:2])) * 100.0),
                65535,
                sats,
            )
        if msg_id == MSG_EKF_STATUS_REPORT:
            if self._px4:
                return None  # PX4 reports ESTIMATOR_STATUS
            variance = 0.05 if self.ready else 1.0
            flags = _EKF_FLAGS_READY if self.ready else _EKF_FLAGS_BOOTING
            return mav.ekf_status_report_encode(flags, variance, variance, 0.05, 0.05, 0.0)
        if msg_id == MSG_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, self._landed_state()
            )
        if msg_id == MSG_ATTITUDE:
            roll = math.atan2(float(self._accel[1]), GRAVITY_MPS2)
            pitch = -math.atan2(float(self._accel[0]), GRAVITY_MPS2)
            return mav.attitude_encode(t_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)
        if msg_id == MSG_GPS_GLOBAL_ORIGIN:
            origin = self._ekf_origin
            if origin is None:
                return None
            return mav.gps_global_origin_encode(*origin.to_mavlink(), int(self._time_s * 1e6))
        if msg_id == MSG_HOME_POSITION:
            return self._home_position()
        if not self.ready:
            return None  # nothing below exists without a position estimate
        est = self._estimated_position()  # what the estimator reports (altitude error)
        if msg_id == MSG_LOCAL_POSITION_NED:
            local = self._local
            if local is None:
                return None
            x, y, z = self._to_local(est, local)
            vx, vy, vz = local.rotate_world_enu_to_ned(self._truth.rotate_ned_to_world_enu(v))
            return mav.local_position_ned_encode(t_ms, x, y, z, vx, vy, vz)
        if msg_id == MSG_GLOBAL_POSITION_INT:
            lat, lon = self._lat_lon_e7(p[0], p[1])
            return mav.global_position_int_encode(
                t_ms,
                lat,
                lon,
                round((self._config.origin_alt_m - est[2]) * 1000.0),
                round((self._home_ned[2] - est[2]) * 1000.0),  # above home
                round(v[0] * 100.0),
                round(v[1] * 100.0),
                round(v[2] * 100.0),
                0,
            )
        if msg_id == MSG_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(
                _CAPABILITIES,
                _FLIGHT_SW_VERSION,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                self.sysid,
            )
        return None


_STATEFUL_COMMANDS = frozenset(
    {
        mavlink2.MAV_CMD_DO_SET_MODE,
        mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
        mavlink2.MAV_CMD_NAV_TAKEOFF,
        mavlink2.MAV_CMD_NAV_LAND,
    }
)
_REQUESTABLE = frozenset(DEFAULT_STREAM_RATES_HZ) | {MSG_AUTOPILOT_VERSION}


def _tuple3(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


# ====================================================================== the fleet


@dataclass(frozen=True, slots=True)
class FleetVehicleState:
    """One vehicle of a running fleet: its link and its state.

    Attributes:
        sysid: MAVLink system id.
        port: Local UDP port on 127.0.0.1.
        peer: Address replies go to (last sender of an accepted message), or None.
        outputs: Fixed addresses every datagram also goes to.
        link_cut: Whether traffic is being dropped both ways.
        link: Endpoint counters.
        vehicle: The vehicle's own state.
    """

    sysid: int
    port: int
    peer: Address | None
    outputs: tuple[Address, ...]
    link_cut: bool
    link: LinkCounts
    vehicle: VehicleState

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form: the vehicle's fields flattened in, plus the link's."""
        out = self.vehicle.as_dict()
        out.update(
            port=self.port,
            peer=None if self.peer is None else f"{self.peer[0]}:{self.peer[1]}",
            outputs=[f"{host}:{port}" for host, port in self.outputs],
            link_cut=self.link_cut,
            link=asdict(self.link),
        )
        return out


def _link_state(link: UdpLink[SimVehicle]) -> FleetVehicleState:
    return FleetVehicleState(
        sysid=link.vehicle.sysid,
        port=link.port,
        peer=link.peer,
        outputs=link.outputs,
        link_cut=link.cut,
        link=link.counts(),
        vehicle=link.vehicle.snapshot(),
    )


class SimFleet(VehicleServer[int, SimVehicle]):
    """N simulated vehicles, each on its own UDP socket, stepped by one loop thread.

    Vehicle i binds 127.0.0.1:(base_port + i) (an ephemeral port each if base_port is
    0). It sends everything to the peer that last sent it an accepted message (so a
    client connects with ``udpout:127.0.0.1:PORT`` and speaks first, e.g. a heartbeat)
    and to its fixed outputs. Every public method is safe to call from any thread; the
    link faults (:meth:`cut`, :meth:`restore`, :meth:`set_packet_loss`) are
    :class:`~sim.udp.VehicleServer`'s, by sysid.

    Args:
        configs: One config per vehicle; sysids must be distinct.
        base_port: First UDP port, or 0 for ephemeral ports.
        outputs: Fixed output addresses: none, one shared by every vehicle, or one
            per vehicle (in the order of ``configs``).
        physics_rate_hz: Rate of the physics step (and the finest message rate).
        seed: Seed of the garbage generator (vehicle i uses seed + sysid) and of the
            packet losses.
        clock: Monotonic clock in seconds that paces the loop.

    Raises:
        ConfigError: On duplicate sysids, a bad port, a wrong number of outputs or a
            non-positive rate.
    """

    def __init__(
        self,
        configs: Sequence[VehicleConfig],
        *,
        base_port: int = 14560,
        outputs: Sequence[Address] = (),
        physics_rate_hz: float = 100.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not configs:
            raise ConfigError(ARGUMENTS_SOURCE, "vehicles", "need at least one vehicle")
        sysids = [c.sysid for c in configs]
        if len(set(sysids)) != len(sysids):
            raise ConfigError(ARGUMENTS_SOURCE, "first_sysid", f"duplicate sysids {sysids}")
        super().__init__(
            sysids,
            key_name="sysid",
            base_port=base_port,
            outputs=outputs,
            physics_rate_hz=_positive(physics_rate_hz, "physics_rate_hz"),
            max_datagram_bytes=65535,
            seed=seed,
            error=SimVehicleError,
            name="fleet",
            thread_name="sim-fleet",
            clock=clock,
        )
        self._configs = tuple(configs)
        self._seed = seed

    @property
    def configs(self) -> tuple[VehicleConfig, ...]:
        """How each vehicle is built, in order."""
        return self._configs

    @property
    def addresses(self) -> tuple[tuple[int, Address], ...]:
        """(sysid, (host, port)) of every vehicle, in order (after :meth:`start`)."""
        return tuple((link.vehicle.sysid, link.sock.getsockname()) for link in self._links)

    # ------------------------------------------------------------------ faults, state

    def state(self) -> tuple[FleetVehicleState, ...]:
        """A snapshot of every vehicle and its link, in order."""
        return self._call(lambda: tuple(_link_state(link) for link in self._links))

    def pose_off(self, sysid: int) -> None:
        """Stop LOCAL_POSITION_NED of vehicle ``sysid`` (heartbeats go on)."""
        vehicle = self._link(sysid).vehicle
        self._call(lambda: vehicle.set_pose_stream(False))

    def pose_on(self, sysid: int) -> None:
        """Resume LOCAL_POSITION_NED of vehicle ``sysid``."""
        vehicle = self._link(sysid).vehicle
        self._call(lambda: vehicle.set_pose_stream(True))

    def set_battery(self, sysid: int, fraction: float) -> None:
        """Set the remaining charge (in [0, 1]) of vehicle ``sysid``."""
        vehicle = self._link(sysid).vehicle
        self._call(lambda: vehicle.set_battery_fraction(fraction))

    def switch_mode(self, sysid: int, name: str) -> None:
        """Switch vehicle ``sysid`` into mode ``name`` from outside the link (a pilot or
        another ground station; :meth:`SimVehicle.switch_mode`)."""
        vehicle = self._link(sysid).vehicle
        self._call(lambda: vehicle.switch_mode(name))

    def push(self, sysid: int, accel_ned_mps2: Sequence[float]) -> None:
        """Set a constant disturbance acceleration (NED, m/s²) on vehicle ``sysid``."""
        vehicle = self._link(sysid).vehicle
        accel = tuple(accel_ned_mps2)
        self._call(lambda: vehicle.set_push(accel))

    def garbage(self, sysid: int, count: int) -> None:
        """Send ``count`` random datagrams and ``count`` NaN LOCAL_POSITION_NED to the peer."""
        vehicle = self._link(sysid).vehicle
        self._call(lambda: vehicle.queue_garbage(count))

    # ------------------------------------------------------------------ internals

    def _new_vehicle(self, index: int) -> SimVehicle:
        config = self._configs[index]
        return SimVehicle(config, seed=self._seed + config.sysid)

    def _deliver(self, link: UdpLink[SimVehicle], data: bytes, sender: Address) -> None:
        result = link.vehicle.receive(data)
        if result.accepted:
            link.peer = sender
        for reply in result.reply_to_sender:
            link.send_to(reply, sender)


__all__ = [
    "ARDUCOPTER_PARAMETERS",
    "DEFAULT_STREAM_RATES_HZ",
    "FORCE_DISARM_MAGIC",
    "GUIDED_RESPONSES",
    "GUID_TIMEOUT_S",
    "IDEAL_RESPONSE",
    "MODE_REVERT_DELAY_S",
    "PARAMETER_TABLES",
    "PX4_PARAMETERS",
    "TYPE_MASK_ACCEL",
    "TYPE_MASK_POSITION",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_ACCEL",
    "CopterMode",
    "FleetVehicleState",
    "GuidedResponse",
    "LinkCounts",
    "ReceiveResult",
    "SimFleet",
    "SimVehicle",
    "SimVehicleError",
    "VehicleConfig",
    "VehicleCounts",
    "VehicleState",
    "param_value_from_field",
    "param_wire_value",
    "signing_timestamp_now",
]
