"""Simulated Crazyflies that cflib itself connects to: CRTP over UDP.

cflib's ``udp://HOST:PORT`` driver (cflib 0.1.34, ``cflib/crtp/udpdriver.py``) opens a
UDP socket *connected* to the simulator and puts exactly one CRTP packet in each
datagram: byte 0 is the CRTP header (port in bits 7-4, link bits 3-2, channel in bits
1-0), bytes 1.. are the payload (at most 30 bytes). There is no framing, checksum or
acknowledgement, so the simulator answers the address that sent the last datagram.
Port 19850 is cflib's conventional first simulator port (its scan probes 19850-19859
with a null packet ``0xFF``, which is answered).

Two layers, one concept each (as in :mod:`sim.mavlink_vehicle`):

* :class:`SimCrazyflie` is one vehicle: double-integrator physics in the world frame
  (x, y, z up, metres), the firmware behaviour the ground station relies on, and the CRTP
  endpoint. It owns no socket or thread and reads no clock; time advances only through
  :meth:`SimCrazyflie.step`.
* :class:`CrazyflieSimServer` runs N of them on one loop thread, one UDP socket each on
  127.0.0.1, stepping the physics at a fixed rate. Other threads reach the vehicles only
  through its methods (marshalled onto the loop thread) or the immutable snapshot it
  publishes every step.

What of the protocol is implemented (everything cflib's connection sequence needs, and
what :mod:`bridges.crazyflie` uses):

* Link control (port 15): echo (channel 0, cflib's 10 Hz latency ping), source
  (channel 1, answered with ``"Bitcraze Crazyflie"`` so that cflib asks the protocol
  version), the null packet.
* Platform (13): protocol version (:data:`PROTOCOL_VERSION`, 12: the supervisor port
  exists), firmware version string; the legacy arming request.
* Log (5): TOC v2 (info with a CRC32 of the TOC, items), reset, create/append (v2),
  start, stop, delete; log data at each block's period with a 24-bit millisecond
  timestamp. Variables: ``stateEstimate.{x,y,z,vx,vy,vz,yaw}``, ``pm.{vbat,batteryLevel,
  state}``, ``supervisor.info``. Any fetch type cflib knows is packed.
* Param (2): TOC v2, read (with the v2 status byte), write (echoed), set-by-name.
  Parameters: see :data:`PARAMS`. Writing ``kalman.resetEstimation`` = 1 snaps the
  estimate to the latest external position.
* Memory (4): reports zero memories.
* Commander (3): legacy roll/pitch/yawrate/thrust; thrust 0 (what cflib's
  ``close_link`` sends) stops the motors, anything else is counted and ignored.
* Generic commander (7): stop, velocity world, position, full state, hover; the meta
  command notify-setpoint-stop (hands control to the high-level commander).
* High-level commander (8): takeoff, land, stop, go to (v1 and v2), group mask.
* Localization (6): external position (channel 0), external pose; the legacy
  emergency stop and emergency-stop watchdog.
* Supervisor (9): state bitfield request, arm/disarm, crash recovery, emergency stop,
  emergency-stop watchdog.

Firmware behaviour (simplified, all in vehicle time):

* Streamed (low-level) setpoints take priority over the high-level commander until a
  notify-setpoint-stop. Their watchdog: :data:`COMMANDER_LEVEL_S` (0.5 s) without one
  levels the vehicle (no horizontal thrust, the vertical command kept), and
  :data:`COMMANDER_SHUTDOWN_S` (2 s) stops the motors: a flying vehicle falls.
* The emergency-stop watchdog: once one arrived, the motors stop unless another follows
  within :data:`ESTOP_WATCHDOG_S` (1 s). An emergency stop locks the vehicle until
  :meth:`SimCrazyflie.reboot`.
* Arming is needed to fly. ``can be armed`` needs an unlocked, uncrashed vehicle and,
  with ``estimator="extpos"``, an external position in the last second.
* A high-level land that ends on the ground stops the motors; a vehicle that has flown
  and stands still on the ground disarms itself after :data:`LANDED_DISARM_S`.
* Falling onto the ground faster than :data:`CRASH_SPEED_MPS` sets ``crashed``.
* The battery is a 1S LiPo drained while the motors run.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import random
import struct
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import ClassVar, Literal

import numpy as np

from groundstation.errors import ConfigError, GroundStationError
from sim.process import parse_command, serve_process
from sim.udp import Address, UdpLink, VehicleServer

ARGUMENTS_SOURCE = "<arguments>"
DEFAULT_BASE_PORT = 19850
"""cflib's conventional first simulator port (``udp://127.0.0.1:19850``)."""

PROTOCOL_VERSION = 12
"""CRTP protocol version reported: >= 12 makes cflib use the supervisor port."""
FIRMWARE_VERSION = "2025.02 (sim)"

# Firmware timings.
COMMANDER_LEVEL_S = 0.5
COMMANDER_SHUTDOWN_S = 2.0
ESTOP_WATCHDOG_S = 1.0
LANDED_DISARM_S = 1.0
EXTPOS_VALID_S = 1.0
"""With ``estimator="extpos"``, the estimate is valid this long after an external position."""

# Physics.
GRAVITY_MPS2 = 9.81
CRASH_SPEED_MPS = 1.5
AIRBORNE_HEIGHT_M = 0.02
POSITION_GAIN_PER_S = 2.0
VELOCITY_GAIN_PER_S = 6.0
LEVEL_DRAG_PER_S = 0.3
"""Horizontal velocity decay while levelled (no horizontal thrust), 1/s."""
YAW_GAIN_PER_S = 3.0
EXTPOS_GAIN = 0.5
"""Share of the innovation an external position corrects (estimator="extpos")."""
HL_LAND_DONE_HEIGHT_M = 0.05
BATTERY_FULL_V = 4.2
BATTERY_EMPTY_V = 3.0
BATTERY_LOW_V = 3.2
BATTERY_IDLE_DRAIN = 0.02
"""Idle (motors off) drain relative to flying."""

# CRTP ports and channels.
PORT_CONSOLE = 0x0
PORT_PARAM = 0x2
PORT_COMMANDER = 0x3
PORT_MEM = 0x4
PORT_LOG = 0x5
PORT_LOCALIZATION = 0x6
PORT_COMMANDER_GENERIC = 0x7
PORT_SETPOINT_HL = 0x8
PORT_SUPERVISOR = 0x9
PORT_PLATFORM = 0xD
PORT_LINKCTRL = 0xF
MAX_PAYLOAD = 30

# Generic commander setpoint types.
SP_STOP = 0
SP_FULL_STATE = 6
SP_POSITION = 7
SP_VELOCITY_WORLD = 8
SP_HOVER = 10
META_NOTIFY_SETPOINT_STOP = 0

# High-level commander commands.
HL_SET_GROUP_MASK = 0
HL_STOP = 3
HL_GO_TO = 4
HL_TAKEOFF_2 = 7
HL_LAND_2 = 8
HL_GO_TO_2 = 12

# Supervisor.
SUP_CMD_GET_STATE_BITFIELD = 0x0C
SUP_CMD_ARM = 0x01
SUP_CMD_RECOVER = 0x02
SUP_CMD_ESTOP = 0x03
SUP_CMD_ESTOP_WATCHDOG = 0x04
BIT_CAN_BE_ARMED = 0
BIT_IS_ARMED = 1
BIT_CAN_FLY = 3
BIT_IS_FLYING = 4
BIT_IS_LOCKED = 6
BIT_IS_CRASHED = 7
BIT_HL_CONTROL_ACTIVE = 8
BIT_HL_TRAJ_FINISHED = 9
BIT_HL_CONTROL_DISABLED = 10

# Localization.
LOC_EMERGENCY_STOP = 3
LOC_EMERGENCY_STOP_WATCHDOG = 4
LOC_EXT_POSE = 8

# Log / param / TOC commands.
TOC_ITEM_V2 = 2
TOC_INFO_V2 = 3
LOG_DELETE = 2
LOG_START = 3
LOG_STOP = 4
LOG_RESET = 5
LOG_CREATE_V2 = 6
LOG_APPEND_V2 = 7
LOG_MAX_BLOCKS = 16
LOG_MAX_PAYLOAD = 26
ENOENT, E2BIG, ENOMEM, EEXIST, ENOEXEC, EINVAL = 2, 7, 12, 17, 8, 22

# cflib's log type ids (LogTocElement.types) and param type ids (ParamTocElement.types).
_LOG_TYPES: dict[int, tuple[str, str]] = {
    0x01: ("uint8_t", "<B"),
    0x02: ("uint16_t", "<H"),
    0x03: ("uint32_t", "<L"),
    0x04: ("int8_t", "<b"),
    0x05: ("int16_t", "<h"),
    0x06: ("int32_t", "<i"),
    0x07: ("float", "<f"),
    0x08: ("FP16", "<e"),
}
_LOG_TYPE_ID = {name: code for code, (name, _) in _LOG_TYPES.items()}
_PARAM_TYPES: dict[str, tuple[int, str]] = {
    "uint8_t": (0x08, "<B"),
    "uint16_t": (0x09, "<H"),
    "uint32_t": (0x0A, "<L"),
    "float": (0x06, "<f"),
}
_PARAM_RO = 0x40

LOG_VARIABLES: tuple[tuple[str, str], ...] = (
    ("stateEstimate.x", "float"),
    ("stateEstimate.y", "float"),
    ("stateEstimate.z", "float"),
    ("stateEstimate.vx", "float"),
    ("stateEstimate.vy", "float"),
    ("stateEstimate.vz", "float"),
    ("stateEstimate.yaw", "float"),
    ("pm.vbat", "float"),
    ("pm.batteryLevel", "uint8_t"),
    ("pm.state", "int8_t"),
    ("supervisor.info", "uint16_t"),
)
"""The log TOC, in TOC order: (complete name, C type). ``stateEstimate.yaw`` is in degrees."""

PARAMS: tuple[tuple[str, str, bool, float], ...] = (
    ("commander.enHighLevel", "uint8_t", False, 1.0),
    ("stabilizer.estimator", "uint8_t", False, 2.0),
    ("stabilizer.controller", "uint8_t", False, 1.0),
    ("kalman.resetEstimation", "uint8_t", False, 0.0),
    ("locSrv.extPosStdDev", "float", False, 0.01),
    ("firmware.revision0", "uint32_t", True, 0x5117),
)
"""The param TOC, in TOC order: (complete name, C type, read-only, default)."""


class SimCrazyflieError(GroundStationError):
    """The simulated Crazyflies cannot do what they were asked (server not running, ...)."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _positive(value: object, key: str, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out) or out < 0.0 or (out == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ConfigError(ARGUMENTS_SOURCE, key, f"must be finite and {bound}, got {value!r}")
    return out


def toc_crc32(entries: Sequence[tuple[int, str]]) -> int:
    """The CRC32 cflib uses as the TOC's cache key: of every (type byte, name) in order.

    cflib only compares it with its cache, so any stable function of the content works;
    a changed TOC must change it so that a cached copy is not reused.
    """
    blob = b"".join(bytes([code]) + name.encode("ascii") + b"\0" for code, name in entries)
    return zlib.crc32(blob) & 0xFFFFFFFF


def header(port: int, channel: int) -> int:
    """The CRTP header byte of ``port``/``channel`` (link bits 3-2 set, as cflib does)."""
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def _split_header(byte: int) -> tuple[int, int]:
    return (byte >> 4) & 0x0F, byte & 0x03


def _smoothstep(tau: float) -> tuple[float, float, float]:
    """Minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and its first two derivatives in τ."""
    t = min(max(tau, 0.0), 1.0)
    s = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
    ds = 30.0 * t * t * (1.0 - t) * (1.0 - t)
    dds = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return s, ds, dds


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _clamp_norm(vec: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vec))
    return vec * (limit / norm) if norm > limit else vec


def _decompress_quaternion(comp: int) -> tuple[float, float, float, float]:
    """Inverse of cflib's ``compress_quaternion`` (firmware ``quatcompress.h``): x, y, z, w."""
    q = [0.0, 0.0, 0.0, 0.0]
    mask = (1 << 9) - 1
    i_largest = comp >> 30
    sum_squares = 0.0
    for i in range(3, -1, -1):
        if i != i_largest:
            mag = comp & mask
            negbit = (comp >> 9) & 0x1
            comp >>= 10
            q[i] = mag / mask / math.sqrt(2.0)
            if negbit:
                q[i] = -q[i]
            sum_squares += q[i] * q[i]
    q[i_largest] = math.sqrt(max(0.0, 1.0 - sum_squares))
    return q[0], q[1], q[2], q[3]


def _yaw_from_xyzw(x: float, y: float, z: float, w: float) -> float:
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True, slots=True)
class CrazyflieConfig:
    """How one simulated Crazyflie is built.

    Attributes:
        name: Its name (used as the mocap rigid-body name too).
        start_position_m: (x, y, z) start in the world frame (z up), metres; z must be 0.
        start_yaw_rad: Start heading, rad (from x, counter-clockwise).
        max_speed_mps: Saturation of the speed (norm), m/s.
        max_accel_mps2: Saturation of the commanded acceleration (norm), m/s².
        battery_flight_s: Seconds of motor time that drain a full battery.
        battery_start_v: Battery voltage at boot, V.
        estimator: ``"internal"``: the estimate is the true state (a positioning deck);
            ``"extpos"``: it dead-reckons and is corrected by external positions, and is
            only valid for :data:`EXTPOS_VALID_S` after one.

    Raises:
        ConfigError: On an impossible value (path ``"<arguments>"``, key ``crazyflie.*``).
    """

    name: str = "cf"
    start_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    max_speed_mps: float = 1.5
    max_accel_mps2: float = 3.0
    battery_flight_s: float = 420.0
    battery_start_v: float = 4.1
    estimator: Literal["internal", "extpos"] = "internal"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or len(self.name) > 32:
            raise ConfigError(ARGUMENTS_SOURCE, "crazyflie.name", "must be 1..32 characters")
        start = tuple(float(v) for v in self.start_position_m)
        if len(start) != 3 or not _finite(*start):
            raise ConfigError(
                ARGUMENTS_SOURCE, "crazyflie.start_position_m", "must be 3 finite numbers"
            )
        if start[2] != 0.0:
            raise ConfigError(
                ARGUMENTS_SOURCE, "crazyflie.start_position_m", "z must be 0: start on the ground"
            )
        object.__setattr__(self, "start_position_m", start)
        if not _finite(float(self.start_yaw_rad)):
            raise ConfigError(ARGUMENTS_SOURCE, "crazyflie.start_yaw_rad", "must be finite")
        _positive(self.max_speed_mps, "crazyflie.max_speed_mps")
        _positive(self.max_accel_mps2, "crazyflie.max_accel_mps2")
        _positive(self.battery_flight_s, "crazyflie.battery_flight_s")
        volts = _positive(self.battery_start_v, "crazyflie.battery_start_v")
        if not BATTERY_EMPTY_V <= volts <= BATTERY_FULL_V:
            raise ConfigError(
                ARGUMENTS_SOURCE,
                "crazyflie.battery_start_v",
                f"must be in [{BATTERY_EMPTY_V}, {BATTERY_FULL_V}] V",
            )
        if self.estimator not in ("internal", "extpos"):
            raise ConfigError(
                ARGUMENTS_SOURCE, "crazyflie.estimator", "must be 'internal' or 'extpos'"
            )


@dataclass(frozen=True, slots=True)
class CrazyflieCounts:
    """What one simulated Crazyflie received and did, since boot.

    Attributes:
        packets_in: CRTP packets received (any port).
        packets_out: CRTP packets sent.
        pings: Link echo requests answered.
        setpoints: Streamed setpoints accepted (generic commander, all types).
        velocity_setpoints: Velocity-world setpoints among them.
        full_state_setpoints: Full-state setpoints among them.
        notify_stops: Notify-setpoint-stop meta commands.
        hl_commands: High-level commander packets handled.
        extpos: External positions / poses received.
        log_packets: Log data packets sent.
        param_writes: Parameter writes applied.
        estop_watchdogs: Emergency-stop watchdog packets.
        nonfinite_dropped: Setpoints / positions dropped for NaN or inf fields.
        malformed: Packets too short or with an unknown command.
        unhandled: Packets on a port the simulator does nothing with.
    """

    packets_in: int = 0
    packets_out: int = 0
    pings: int = 0
    setpoints: int = 0
    velocity_setpoints: int = 0
    full_state_setpoints: int = 0
    notify_stops: int = 0
    hl_commands: int = 0
    extpos: int = 0
    log_packets: int = 0
    param_writes: int = 0
    estop_watchdogs: int = 0
    nonfinite_dropped: int = 0
    malformed: int = 0
    unhandled: int = 0


_COUNT_NAMES = tuple(CrazyflieCounts.__dataclass_fields__)


@dataclass(frozen=True, slots=True)
class CrazyflieState:
    """A snapshot of one simulated Crazyflie (world frame, z up).

    Attributes:
        name: Its name.
        time_s: Vehicle time since boot, s.
        position_m: True position, m.
        velocity_mps: True velocity, m/s.
        yaw_rad: True heading, rad.
        estimate_m: The onboard position estimate, m.
        armed: Armed by the supervisor.
        motors_on: Producing thrust.
        flying: Airborne.
        locked: Emergency-stopped (needs a reboot).
        crashed: Hit the ground too fast.
        control: Who commands it: ``"idle"``, ``"low-level"``, ``"level"`` (watchdog
            levelled), ``"high-level"``, ``"falling"``.
        stop_reason: Why the motors last stopped in flight or were cut (``"watchdog"``,
            ``"emergency stop"``, ``"emergency-stop watchdog"``, ``"stop setpoint"``,
            ``"high-level stop"``, ``"zero thrust"``, ``"disarmed"``, ``"landed"``), or None.
        battery_v: Battery voltage, V.
        supervisor_info: The supervisor bitfield (``supervisor.info``).
        link_cut: Whether the server drops its traffic (fault injection).
        counts: Counters since boot.
    """

    name: str
    time_s: float
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    yaw_rad: float
    estimate_m: tuple[float, float, float]
    armed: bool
    motors_on: bool
    flying: bool
    locked: bool
    crashed: bool
    control: str
    stop_reason: str | None
    battery_v: float
    supervisor_info: int
    link_cut: bool
    counts: CrazyflieCounts

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return asdict(self)


def _tuple3(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


@dataclass(slots=True)
class _LogBlock:
    block_id: int
    items: list[tuple[int, int]]  # (variable index, fetch type id)
    period_s: float = 0.0
    started: bool = False
    next_s: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(_LOG_TYPES[fetch][1]) for _, fetch in self.items)


@dataclass(slots=True)
class _LowLevel:
    """The last streamed setpoint (firmware ``setpoint_t``, simplified)."""

    kind: str  # "velocity", "position", "full_state", "hover"
    position_m: np.ndarray
    velocity_mps: np.ndarray
    accel_mps2: np.ndarray
    yaw_rad: float | None
    yaw_rate_rps: float
    time_s: float


@dataclass(slots=True)
class _Trajectory:
    """A high-level commander segment: a minimum-jerk blend from start to goal."""

    start_m: np.ndarray
    goal_m: np.ndarray
    start_yaw_rad: float
    goal_yaw_rad: float
    t0_s: float
    duration_s: float
    landing: bool


class SimCrazyflie:
    """One simulated Crazyflie: physics, firmware behaviour, CRTP endpoint.

    Not thread-safe: one owner calls every method (the server's loop thread, or a test).

    Args:
        config: How it is built.
        seed: Seed of its random generator (reserved for noise; deterministic).
    """

    def __init__(self, config: CrazyflieConfig, *, seed: int = 0) -> None:
        self._config = config
        self._rng = random.Random(seed)
        self._outbox: list[bytes] = []
        self._counts: dict[str, int] = dict.fromkeys(_COUNT_NAMES, 0)
        self._log_toc = [(_LOG_TYPE_ID[ctype], name) for name, ctype in LOG_VARIABLES]
        self._log_crc = toc_crc32(self._log_toc)
        self._param_toc = [
            (_PARAM_TYPES[ctype][0] | (_PARAM_RO if ro else 0), name)
            for name, ctype, ro, _ in PARAMS
        ]
        self._param_crc = toc_crc32(self._param_toc)
        self.reboot()

    # ------------------------------------------------------------------ lifecycle

    def reboot(self) -> None:
        """Power-cycle: back on the ground where it is (or its start), unlocked, disarmed.

        The battery keeps its charge; log blocks and parameters are reset.
        """
        previous = getattr(self, "_position", None)
        self._time_s = 0.0
        self._position = (
            np.array(self._config.start_position_m, dtype=np.float64)
            if previous is None
            else np.array([previous[0], previous[1], 0.0])
        )
        self._velocity = np.zeros(3)
        self._accel = np.zeros(3)
        self._push = np.zeros(3)
        self._yaw = float(self._config.start_yaw_rad)
        self._estimate = self._position.copy()
        self._extpos_time_s: float | None = None
        self._extpos_m: np.ndarray | None = None
        if not hasattr(self, "_battery_v"):
            self._battery_v = float(self._config.battery_start_v)
        self._armed = False
        self._motors_on = False
        self._locked = False
        self._crashed = False
        self._has_flown = False
        self._landed_since_s: float | None = None
        self._stop_reason: str | None = None
        self._low: _LowLevel | None = None
        self._low_priority = False  # a stream is in charge (until notify-stop)
        self._traj: _Trajectory | None = None
        self._hl_hold_m: np.ndarray | None = None
        self._hl_hold_yaw = self._yaw
        self._hl_finished = False
        self._hl_landing = False
        self._estop_deadline_s: float | None = None
        self._group_mask = 0
        self._log_blocks: dict[int, _LogBlock] = {}
        self._params = {name: default for name, _, _, default in PARAMS}

    # ------------------------------------------------------------------ properties

    @property
    def config(self) -> CrazyflieConfig:
        """How it was built."""
        return self._config

    @property
    def name(self) -> str:
        """Its name."""
        return self._config.name

    def snapshot(self, *, link_cut: bool = False) -> CrazyflieState:
        """Its state now, as an immutable value."""
        return CrazyflieState(
            name=self._config.name,
            time_s=self._time_s,
            position_m=_tuple3(self._position),
            velocity_mps=_tuple3(self._velocity),
            yaw_rad=self._yaw,
            estimate_m=_tuple3(self._estimate),
            armed=self._armed,
            motors_on=self._motors_on,
            flying=self._airborne(),
            locked=self._locked,
            crashed=self._crashed,
            control=self._control_source(),
            stop_reason=self._stop_reason,
            battery_v=self._battery_v,
            supervisor_info=self.supervisor_info(),
            link_cut=link_cut,
            counts=CrazyflieCounts(**self._counts),
        )

    def supervisor_info(self) -> int:
        """The supervisor bitfield (firmware ``supervisor.info``)."""
        bits = 0
        if self._can_be_armed():
            bits |= 1 << BIT_CAN_BE_ARMED
        if self._armed:
            bits |= 1 << BIT_IS_ARMED
            if self._estimate_valid():
                bits |= 1 << BIT_CAN_FLY
        if self._airborne() and self._motors_on:
            bits |= 1 << BIT_IS_FLYING
        if self._locked:
            bits |= 1 << BIT_IS_LOCKED
        if self._crashed:
            bits |= 1 << BIT_IS_CRASHED
        if self._motors_on and self._control_source() == "high-level":
            bits |= 1 << BIT_HL_CONTROL_ACTIVE
        if self._hl_finished:
            bits |= 1 << BIT_HL_TRAJ_FINISHED
        if self._params["commander.enHighLevel"] == 0:
            bits |= 1 << BIT_HL_CONTROL_DISABLED
        return bits

    # ------------------------------------------------------------------ faults

    def set_battery_voltage(self, volts: float) -> None:
        """Set the battery voltage (fault injection).

        Raises:
            ConfigError: Unless finite and in [0, 4.2] V.
        """
        value = float(volts)
        if not (math.isfinite(value) and 0.0 <= value <= BATTERY_FULL_V):
            raise ConfigError(ARGUMENTS_SOURCE, "battery", f"must be in [0, 4.2] V, got {volts!r}")
        self._battery_v = value

    def set_push(self, accel_mps2: Sequence[float]) -> None:
        """Set a constant disturbance acceleration (world frame, m/s²) while airborne.

        Raises:
            ConfigError: Unless 3 finite numbers.
        """
        push = np.array([float(v) for v in accel_mps2], dtype=np.float64)
        if push.shape != (3,) or not np.all(np.isfinite(push)):
            raise ConfigError(ARGUMENTS_SOURCE, "push", "must be 3 finite numbers (m/s²)")
        self._push = push

    # ------------------------------------------------------------------ wire

    def pop_outgoing(self) -> list[bytes]:
        """Every CRTP packet (header + payload, one datagram each) since the last call."""
        out, self._outbox = self._outbox, []
        return out

    def receive(self, datagram: bytes) -> None:
        """Handle one datagram (one CRTP packet); replies go to the outbox.

        Args:
            datagram: Header byte and payload.
        """
        self._counts["packets_in"] += 1
        if not datagram:
            self._counts["malformed"] += 1
            return
        port, channel = _split_header(datagram[0])
        data = bytes(datagram[1:])
        handler = self._PORTS.get(port)
        if handler is None:
            self._counts["unhandled"] += 1
            return
        try:
            handler(self, channel, data)
        except (struct.error, IndexError, UnicodeDecodeError, ValueError):
            self._counts["malformed"] += 1

    def _send(self, port: int, channel: int, payload: bytes) -> None:
        if len(payload) > MAX_PAYLOAD:
            raise ValueError(f"CRTP payload of {len(payload)} bytes")
        self._outbox.append(bytes([header(port, channel)]) + payload)
        self._counts["packets_out"] += 1

    # ---- link control, platform, console ----------------------------------------

    def _on_linkctrl(self, channel: int, data: bytes) -> None:
        if channel == 0:  # echo: cflib's latency ping
            self._counts["pings"] += 1
            self._send(PORT_LINKCTRL, 0, data)
        elif channel == 1:  # source: the magic string tells cflib to ask the version
            self._send(PORT_LINKCTRL, 1, b"Bitcraze Crazyflie" + bytes(MAX_PAYLOAD - 18))
        elif channel == 3:  # null packet (scan probe, radio polling)
            self._outbox.append(b"\xff")
            self._counts["packets_out"] += 1
        # channel 2 (sink) swallows its data, as the firmware does

    def _on_platform(self, channel: int, data: bytes) -> None:
        if channel == 1:  # version
            if data[0] == 0:
                self._send(PORT_PLATFORM, 1, bytes([0, PROTOCOL_VERSION]))
            elif data[0] == 1:
                self._send(PORT_PLATFORM, 1, b"\x01" + FIRMWARE_VERSION.encode("ascii"))
            else:
                self._counts["malformed"] += 1
        elif channel == 0 and data and data[0] == 1 and len(data) >= 2:
            self._arming_request(bool(data[1]))  # legacy arming request
        else:
            self._counts["unhandled"] += 1

    def _on_console(self, channel: int, data: bytes) -> None:
        self._counts["unhandled"] += 1

    # ---- TOCs ----------------------------------------------------------------------

    def _toc(self, port: int, data: bytes, toc: list[tuple[int, str]], crc: int) -> bool:
        """Answer a v2 TOC request on ``port``; False if ``data`` is not one."""
        if data[0] == TOC_INFO_V2:
            if port == PORT_LOG:
                info = struct.pack("<HIBB", len(toc), crc, LOG_MAX_BLOCKS, 128)
            else:
                info = struct.pack("<HI", len(toc), crc)
            self._send(port, 0, bytes([TOC_INFO_V2]) + info)
            return True
        if data[0] == TOC_ITEM_V2:
            index = struct.unpack("<H", data[1:3])[0]
            if index >= len(toc):
                self._counts["malformed"] += 1
                return True
            code, name = toc[index]
            group, _, var = name.partition(".")
            text = group.encode("ascii") + b"\0" + var.encode("ascii") + b"\0"
            self._send(
                port, 0, bytes([TOC_ITEM_V2]) + struct.pack("<H", index) + bytes([code]) + text
            )
            return True
        return False

    # ---- log -----------------------------------------------------------------------

    def _on_log(self, channel: int, data: bytes) -> None:
        if channel == 0:
            if not self._toc(PORT_LOG, data, self._log_toc, self._log_crc):
                self._counts["malformed"] += 1
            return
        if channel != 1:
            self._counts["unhandled"] += 1
            return
        cmd = data[0]
        if cmd == LOG_RESET:
            self._log_blocks.clear()
            self._send(PORT_LOG, 1, bytes([LOG_RESET, 0, 0]))
            return
        block_id = data[1]
        status = 0
        if cmd in (LOG_CREATE_V2, LOG_APPEND_V2):
            status = self._log_define(cmd, block_id, data[2:])
        elif cmd == LOG_START:
            block = self._log_blocks.get(block_id)
            if block is None:
                status = ENOENT
            elif data[2] == 0:
                status = EINVAL
            else:
                block.period_s = data[2] * 0.01
                block.started = True
                block.next_s = self._time_s
        elif cmd == LOG_STOP:
            block = self._log_blocks.get(block_id)
            if block is None:
                status = ENOENT
            else:
                block.started = False
        elif cmd == LOG_DELETE:
            status = ENOENT if self._log_blocks.pop(block_id, None) is None else 0
        else:
            status = ENOEXEC
        self._send(PORT_LOG, 1, bytes([cmd, block_id, status]))

    def _log_define(self, cmd: int, block_id: int, items: bytes) -> int:
        if len(items) % 3:
            return EINVAL
        parsed: list[tuple[int, int]] = []
        for i in range(0, len(items), 3):
            fetch = items[i] & 0x0F
            index = struct.unpack("<H", items[i + 1 : i + 3])[0]
            if fetch not in _LOG_TYPES or index >= len(self._log_toc):
                return ENOENT
            parsed.append((index, fetch))
        if cmd == LOG_CREATE_V2:
            if block_id in self._log_blocks:
                return EEXIST
            if len(self._log_blocks) >= LOG_MAX_BLOCKS:
                return ENOMEM
            block = _LogBlock(block_id, parsed)
            if block.size() > LOG_MAX_PAYLOAD:
                return E2BIG
            self._log_blocks[block_id] = block
            return 0
        existing = self._log_blocks.get(block_id)
        if existing is None:
            return ENOENT
        candidate = _LogBlock(block_id, existing.items + parsed)
        if candidate.size() > LOG_MAX_PAYLOAD:
            return E2BIG
        existing.items = candidate.items
        return 0

    def _log_value(self, index: int) -> float:
        name = LOG_VARIABLES[index][0]
        if name.startswith("stateEstimate."):
            axis = name.rsplit(".", 1)[1]
            if axis == "yaw":
                return math.degrees(self._yaw)
            if axis.startswith("v"):
                return float(self._velocity["xyz".index(axis[1])])
            return float(self._estimate["xyz".index(axis)])
        if name == "pm.vbat":
            return self._battery_v
        if name == "pm.batteryLevel":
            return self._battery_fraction() * 100.0
        if name == "pm.state":
            return 3.0 if self._battery_v < BATTERY_LOW_V else 0.0
        if name == "supervisor.info":
            return float(self.supervisor_info())
        raise ValueError(name)  # pragma: no cover - the TOC lists only the above

    def _send_due_logs(self) -> None:
        for block in self._log_blocks.values():
            if not block.started or self._time_s + 1e-9 < block.next_s:
                continue
            block.next_s += block.period_s
            if block.next_s <= self._time_s:
                block.next_s = self._time_s + block.period_s
            stamp = int(self._time_s * 1000.0) & 0xFFFFFF
            body = bytearray([block.block_id]) + stamp.to_bytes(3, "little")
            for index, fetch in block.items:
                fmt = _LOG_TYPES[fetch][1]
                value = self._log_value(index)
                if fmt in ("<f", "<e"):
                    body += struct.pack(fmt, value)
                else:
                    info = struct.calcsize(fmt) * 8
                    signed = fmt.islower() and fmt[1] != "e"
                    low = -(1 << (info - 1)) if signed else 0
                    high = (1 << (info - 1)) - 1 if signed else (1 << info) - 1
                    body += struct.pack(fmt, min(max(round(value), low), high))
            self._send(PORT_LOG, 2, bytes(body))
            self._counts["log_packets"] += 1

    # ---- params --------------------------------------------------------------------

    def _on_param(self, channel: int, data: bytes) -> None:
        if channel == 0:
            if not self._toc(PORT_PARAM, data, self._param_toc, self._param_crc):
                self._counts["malformed"] += 1
            return
        if channel == 1:  # read: [id u16] -> [id u16, status, value]
            index = struct.unpack("<H", data[:2])[0]
            if index >= len(PARAMS):
                self._send(PORT_PARAM, 1, data[:2] + bytes([ENOENT]))
                return
            self._send(PORT_PARAM, 1, data[:2] + b"\0" + self._param_bytes(index))
            return
        if channel == 2:  # write: [id u16, value] -> echoed with the value now held
            index = struct.unpack("<H", data[:2])[0]
            if index >= len(PARAMS) or PARAMS[index][2]:
                self._counts["malformed"] += 1
                return
            fmt = _PARAM_TYPES[PARAMS[index][1]][1]
            (value,) = struct.unpack(fmt, data[2 : 2 + struct.calcsize(fmt)])
            self._param_set(index, float(value))
            self._send(PORT_PARAM, 2, data[:2] + self._param_bytes(index))
            return
        if channel == 3 and data[0] == 0:  # set by name: [0, group\0name\0, type, value]
            group, name, rest = data[1:].split(b"\0", 2)
            complete = f"{group.decode('ascii')}.{name.decode('ascii')}"
            names = [p[0] for p in PARAMS]
            if complete not in names:
                self._send(PORT_PARAM, 3, data[: len(group) + len(name) + 3] + bytes([ENOENT]))
                return
            index = names.index(complete)
            fmt = _PARAM_TYPES[PARAMS[index][1]][1]
            (value,) = struct.unpack(fmt, rest[1 : 1 + struct.calcsize(fmt)])
            self._param_set(index, float(value))
            self._send(PORT_PARAM, 3, data[: len(group) + len(name) + 3] + b"\0")
            return
        self._counts["unhandled"] += 1

    def _param_bytes(self, index: int) -> bytes:
        name, ctype, _, _ = PARAMS[index]
        fmt = _PARAM_TYPES[ctype][1]
        value = self._params[name]
        return struct.pack(fmt, value if fmt == "<f" else int(value))

    def _param_set(self, index: int, value: float) -> None:
        name = PARAMS[index][0]
        self._counts["param_writes"] += 1
        if name == "kalman.resetEstimation" and value >= 1.0:
            # The firmware resets the estimator and clears the flag itself.
            self._estimate = (
                self._extpos_m.copy() if self._extpos_m is not None else self._position.copy()
            )
            self._params[name] = 0.0
            return
        self._params[name] = value

    # ---- memory --------------------------------------------------------------------

    def _on_mem(self, channel: int, data: bytes) -> None:
        if channel == 0 and data[0] == 1:  # CMD_INFO_NBR: no memories
            self._send(PORT_MEM, 0, bytes([1, 0]))
        else:
            self._counts["unhandled"] += 1

    # ---- commanders ------------------------------------------------------------------

    def _on_commander(self, channel: int, data: bytes) -> None:
        _, _, _, thrust = struct.unpack("<fffH", data[:14])
        if thrust == 0:
            self._take_low_level(None)
            self._cut_motors("zero thrust")
        else:
            self._counts["unhandled"] += 1  # attitude control is not simulated

    def _on_generic(self, channel: int, data: bytes) -> None:
        if channel == 1:
            if data[0] == META_NOTIFY_SETPOINT_STOP:
                struct.unpack("<BI", data[:5])
                self._counts["notify_stops"] += 1
                if self._low_priority:
                    self._low_priority = False
                    self._hl_hold_here()
            else:
                self._counts["malformed"] += 1
            return
        kind = data[0]
        now = self._time_s
        zero = np.zeros(3)
        if kind == SP_STOP:
            self._take_low_level(None)
            self._cut_motors("stop setpoint")
            return
        if kind == SP_VELOCITY_WORLD:
            vx, vy, vz, yawrate = struct.unpack("<ffff", data[1:17])
            if not _finite(vx, vy, vz, yawrate):
                self._counts["nonfinite_dropped"] += 1
                return
            sp = _LowLevel(
                "velocity", zero, np.array([vx, vy, vz]), zero, None, math.radians(yawrate), now
            )
            self._counts["velocity_setpoints"] += 1
        elif kind == SP_POSITION:
            x, y, z, yaw_deg = struct.unpack("<ffff", data[1:17])
            if not _finite(x, y, z, yaw_deg):
                self._counts["nonfinite_dropped"] += 1
                return
            sp = _LowLevel(
                "position", np.array([x, y, z]), zero, zero, math.radians(yaw_deg), 0.0, now
            )
        elif kind == SP_FULL_STATE:
            fields = struct.unpack("<hhhhhhhhhIhhh", data[1:30])
            pos = np.array(fields[0:3], dtype=np.float64) / 1000.0
            vel = np.array(fields[3:6], dtype=np.float64) / 1000.0
            acc = np.array(fields[6:9], dtype=np.float64) / 1000.0
            qx, qy, qz, qw = _decompress_quaternion(int(fields[9]))
            sp = _LowLevel(
                "full_state",
                pos,
                vel,
                acc,
                _yaw_from_xyzw(qx, qy, qz, qw),
                math.radians(fields[12] / 1000.0),
                now,
            )
            self._counts["full_state_setpoints"] += 1
        elif kind == SP_HOVER:
            vx, vy, yawrate, zdist = struct.unpack("<ffff", data[1:17])
            if not _finite(vx, vy, yawrate, zdist):
                self._counts["nonfinite_dropped"] += 1
                return
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            sp = _LowLevel(
                "hover",
                np.array([0.0, 0.0, zdist]),
                np.array([c * vx - s * vy, s * vx + c * vy, 0.0]),
                zero,
                None,
                math.radians(yawrate),
                now,
            )
        else:
            self._counts["malformed"] += 1
            return
        self._counts["setpoints"] += 1
        self._take_low_level(sp)

    def _take_low_level(self, setpoint: _LowLevel | None) -> None:
        self._low = setpoint
        if setpoint is None:
            self._low_priority = False
            return
        self._low_priority = True
        self._traj = None
        self._hl_hold_m = None
        self._hl_finished = False
        self._hl_landing = False
        if self._armed and not self._locked and not self._crashed:
            self._motors_on = True
            self._stop_reason = None

    def _on_high_level(self, channel: int, data: bytes) -> None:
        cmd = data[0]
        self._counts["hl_commands"] += 1
        if cmd == HL_SET_GROUP_MASK:
            self._group_mask = data[1]
            return
        group = data[1]
        if group and self._group_mask and not (group & self._group_mask):
            return  # addressed to other groups
        if cmd == HL_STOP:
            self._traj = None
            self._hl_hold_m = None
            self._cut_motors("high-level stop")
            return
        if cmd in (HL_TAKEOFF_2, HL_LAND_2):
            _, _, height, yaw, use_current, duration = struct.unpack("<BBff?f", data[:15])
            if not _finite(height, yaw, duration) or duration <= 0.0:
                self._counts["nonfinite_dropped"] += 1
                return
            goal = np.array([self._estimate[0], self._estimate[1], height])
            goal_yaw = self._yaw if use_current else yaw
            self._start_trajectory(goal, goal_yaw, duration, landing=cmd == HL_LAND_2)
            return
        if cmd in (HL_GO_TO, HL_GO_TO_2):
            if cmd == HL_GO_TO:
                _, _, relative, x, y, z, yaw, duration = struct.unpack("<BBBfffff", data[:23])
            else:
                _, _, relative, _, x, y, z, yaw, duration = struct.unpack("<BBBBfffff", data[:24])
            if not _finite(x, y, z, yaw, duration) or duration <= 0.0:
                self._counts["nonfinite_dropped"] += 1
                return
            goal = np.array([x, y, z])
            if relative:
                goal = goal + self._estimate
                yaw = yaw + self._yaw
            self._start_trajectory(goal, yaw, duration, landing=False)
            return
        self._counts["malformed"] += 1

    def _start_trajectory(
        self, goal: np.ndarray, yaw: float, duration: float, *, landing: bool
    ) -> None:
        if not self._armed or self._locked or self._crashed:
            return  # the firmware ignores it: nothing to fly with
        if self._low_priority:
            return  # a stream has priority until notify-setpoint-stop
        if landing and not self._airborne():
            return
        self._traj = _Trajectory(
            self._estimate.copy(), goal, self._yaw, yaw, self._time_s, duration, landing
        )
        self._hl_hold_m = None
        self._hl_finished = False
        self._hl_landing = False
        self._motors_on = True
        self._stop_reason = None

    def _hl_hold_here(self) -> None:
        """After a stream hands over: the high-level commander holds where it is."""
        if self._motors_on and self._airborne():
            self._hl_hold_m = self._estimate.copy()
            self._hl_hold_yaw = self._yaw

    # ---- localization, supervisor ----------------------------------------------------

    def _on_localization(self, channel: int, data: bytes) -> None:
        if channel == 0:
            x, y, z = struct.unpack("<fff", data[:12])
            self._extpos(x, y, z)
            return
        kind = data[0]
        if kind == LOC_EXT_POSE:
            x, y, z, *_ = struct.unpack("<fffffff", data[1:29])
            self._extpos(x, y, z)
        elif kind == LOC_EMERGENCY_STOP:
            self._emergency_stop("emergency stop")
        elif kind == LOC_EMERGENCY_STOP_WATCHDOG:
            self._counts["estop_watchdogs"] += 1
            self._estop_deadline_s = self._time_s + ESTOP_WATCHDOG_S
        else:
            self._counts["unhandled"] += 1

    def _extpos(self, x: float, y: float, z: float) -> None:
        if not _finite(x, y, z):
            self._counts["nonfinite_dropped"] += 1
            return
        self._counts["extpos"] += 1
        measured = np.array([x, y, z])
        self._extpos_m = measured
        if self._config.estimator == "extpos":
            if self._extpos_time_s is None:
                self._estimate = measured.copy()
            else:
                self._estimate += EXTPOS_GAIN * (measured - self._estimate)
        self._extpos_time_s = self._time_s

    def _on_supervisor(self, channel: int, data: bytes) -> None:
        cmd = data[0]
        if channel == 0 and cmd == SUP_CMD_GET_STATE_BITFIELD:
            self._send(
                PORT_SUPERVISOR, 0, bytes([cmd | 0x80]) + struct.pack("<H", self.supervisor_info())
            )
        elif channel == 1 and cmd == SUP_CMD_ARM:
            ok = self._arming_request(bool(data[1]))
            self._send(PORT_SUPERVISOR, 1, bytes([cmd | 0x80, int(ok), int(self._armed)]))
        elif channel == 1 and cmd == SUP_CMD_RECOVER:
            ok = self._crashed and not self._airborne() and not self._locked
            if ok:
                self._crashed = False
            self._send(PORT_SUPERVISOR, 1, bytes([cmd | 0x80, int(ok), int(not self._crashed)]))
        elif channel == 1 and cmd == SUP_CMD_ESTOP:
            self._emergency_stop("emergency stop")
        elif channel == 1 and cmd == SUP_CMD_ESTOP_WATCHDOG:
            self._counts["estop_watchdogs"] += 1
            self._estop_deadline_s = self._time_s + ESTOP_WATCHDOG_S
        else:
            self._counts["malformed"] += 1

    def _arming_request(self, arm: bool) -> bool:
        if not arm:
            if self._armed:
                self._armed = False
                self._cut_motors("disarmed")
            return True
        if self._armed:
            return True
        if not self._can_be_armed():
            return False
        self._armed = True
        self._landed_since_s = None
        return True

    def _emergency_stop(self, reason: str) -> None:
        self._locked = True
        self._armed = False
        self._estop_deadline_s = None
        self._cut_motors(reason, force=True)

    def _cut_motors(self, reason: str, *, force: bool = False) -> None:
        if self._motors_on or force:
            self._stop_reason = reason
        self._motors_on = False
        self._hl_landing = False
        self._traj = None
        self._hl_hold_m = None
        self._low = None
        self._low_priority = False

    _PORTS: ClassVar[dict[int, Callable[[SimCrazyflie, int, bytes], None]]] = {
        PORT_CONSOLE: _on_console,
        PORT_PARAM: _on_param,
        PORT_COMMANDER: _on_commander,
        PORT_MEM: _on_mem,
        PORT_LOG: _on_log,
        PORT_LOCALIZATION: _on_localization,
        PORT_COMMANDER_GENERIC: _on_generic,
        PORT_SETPOINT_HL: _on_high_level,
        PORT_SUPERVISOR: _on_supervisor,
        PORT_PLATFORM: _on_platform,
        PORT_LINKCTRL: _on_linkctrl,
    }

    # ------------------------------------------------------------------ state helpers

    def _airborne(self) -> bool:
        return bool(self._position[2] > AIRBORNE_HEIGHT_M)

    def _estimate_valid(self) -> bool:
        if self._config.estimator == "internal":
            return True
        return self._extpos_time_s is not None and (
            self._time_s - self._extpos_time_s <= EXTPOS_VALID_S
        )

    def _can_be_armed(self) -> bool:
        return (
            not self._locked
            and not self._crashed
            and self._battery_v > BATTERY_LOW_V
            and self._estimate_valid()
        )

    def _battery_fraction(self) -> float:
        span = BATTERY_FULL_V - BATTERY_EMPTY_V
        return min(max((self._battery_v - BATTERY_EMPTY_V) / span, 0.0), 1.0)

    def _control_source(self) -> str:
        if not self._motors_on:
            return "falling" if self._airborne() else "idle"
        if self._low_priority and self._low is not None:
            if self._time_s - self._low.time_s > COMMANDER_LEVEL_S:
                return "level"
            return "low-level"
        if self._traj is not None or self._hl_hold_m is not None:
            return "high-level"
        return "idle"

    # ------------------------------------------------------------------ time

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s``: watchdogs, physics, estimator, battery, then the log blocks.

        Raises:
            ConfigError: If ``dt_s`` is not finite and positive.
        """
        dt = _positive(dt_s, "dt_s")
        self._time_s += dt
        self._watchdogs()
        self._integrate(dt)
        self._update_estimate(dt)
        drain = 1.0 if self._motors_on else BATTERY_IDLE_DRAIN
        span = BATTERY_FULL_V - BATTERY_EMPTY_V
        self._battery_v = max(
            0.0, self._battery_v - drain * span * dt / self._config.battery_flight_s
        )
        self._send_due_logs()

    def _watchdogs(self) -> None:
        now = self._time_s
        if self._estop_deadline_s is not None and now > self._estop_deadline_s:
            self._emergency_stop("emergency-stop watchdog")
        low = self._low
        if self._low_priority and low is not None and now - low.time_s > COMMANDER_SHUTDOWN_S:
            self._cut_motors("watchdog")
        if self._armed and self._has_flown and not self._airborne() and not self._motors_on:
            if self._landed_since_s is None:
                self._landed_since_s = now
            elif now - self._landed_since_s >= LANDED_DISARM_S:
                self._armed = False
                self._has_flown = False
                self._landed_since_s = None
        else:
            self._landed_since_s = None

    def _command(self) -> tuple[np.ndarray, float]:
        """The commanded acceleration (world, m/s²) and yaw rate (rad/s) of the active source."""
        est = self._estimate
        vel = self._velocity
        source = self._control_source()
        if source == "level" and self._low is not None:
            accel = -LEVEL_DRAG_PER_S * vel
            accel[2] = VELOCITY_GAIN_PER_S * (self._vertical_target(self._low) - vel[2])
            return accel, 0.0
        if source == "low-level" and self._low is not None:
            sp = self._low
            if sp.kind == "velocity":
                v_ref = sp.velocity_mps
                a_ff = np.zeros(3)
            elif sp.kind == "hover":
                v_ref = sp.velocity_mps.copy()
                v_ref[2] = POSITION_GAIN_PER_S * (sp.position_m[2] - est[2])
                a_ff = np.zeros(3)
            else:
                v_ref = sp.velocity_mps + POSITION_GAIN_PER_S * (sp.position_m - est)
                a_ff = sp.accel_mps2
            v_ref = _clamp_norm(v_ref, self._config.max_speed_mps)
            accel = a_ff + VELOCITY_GAIN_PER_S * (v_ref - vel)
            if sp.yaw_rad is not None:
                rate = YAW_GAIN_PER_S * _wrap(sp.yaw_rad - self._yaw)
            else:
                rate = sp.yaw_rate_rps
            return accel, rate
        if source == "high-level":
            goal, v_ff, a_ff, yaw_goal = self._hl_reference()
            v_ref = _clamp_norm(
                v_ff + POSITION_GAIN_PER_S * (goal - est), self._config.max_speed_mps
            )
            accel = a_ff + VELOCITY_GAIN_PER_S * (v_ref - vel)
            return accel, YAW_GAIN_PER_S * _wrap(yaw_goal - self._yaw)
        return np.zeros(3), 0.0

    @staticmethod
    def _vertical_target(sp: _LowLevel) -> float:
        return float(sp.velocity_mps[2]) if sp.kind == "velocity" else 0.0

    def _hl_reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        traj = self._traj
        if traj is None:
            hold = self._hl_hold_m if self._hl_hold_m is not None else self._estimate
            return hold, np.zeros(3), np.zeros(3), self._hl_hold_yaw
        tau = (self._time_s - traj.t0_s) / traj.duration_s
        s, ds, dds = _smoothstep(tau)
        delta = traj.goal_m - traj.start_m
        goal = traj.start_m + s * delta
        v_ff = (ds / traj.duration_s) * delta
        a_ff = (dds / traj.duration_s**2) * delta
        yaw = traj.start_yaw_rad + s * _wrap(traj.goal_yaw_rad - traj.start_yaw_rad)
        if tau >= 1.0:
            # Finished: hold the goal (a landing that ends on the ground stops the motors).
            self._traj = None
            self._hl_hold_m = traj.goal_m.copy()
            self._hl_hold_yaw = traj.goal_yaw_rad
            self._hl_finished = True
            self._hl_landing = traj.landing and traj.goal_m[2] <= HL_LAND_DONE_HEIGHT_M
        return goal, v_ff, a_ff, yaw

    def _integrate(self, dt: float) -> None:
        if self._motors_on:
            accel, yaw_rate = self._command()
            accel = _clamp_norm(accel, self._config.max_accel_mps2)
            accel = accel + (self._push if self._airborne() else 0.0)
        else:
            above = self._position[2] > 0.0
            accel = np.array([0.0, 0.0, -GRAVITY_MPS2]) if above else np.zeros(3)
            yaw_rate = 0.0
        if self._position[2] <= 0.0 and accel[2] <= 0.0 and self._velocity[2] >= 0.0:
            # At rest on the ground and not climbing: it stays there.
            self._velocity = np.zeros(3)
            self._accel = np.zeros(3)
            self._position[2] = 0.0
        else:
            self._velocity = self._velocity + accel * dt
            if self._motors_on:
                self._velocity = _clamp_norm(self._velocity, self._config.max_speed_mps)
            self._position = self._position + self._velocity * dt
            self._accel = accel
            self._yaw = _wrap(self._yaw + yaw_rate * dt)
            if self._motors_on and self._airborne():
                self._has_flown = True
        if self._position[2] < 0.0:
            impact = -float(self._velocity[2])
            if not self._motors_on and impact > CRASH_SPEED_MPS:
                self._crashed = True
                self._armed = False
            self._position[2] = 0.0
            self._velocity = np.zeros(3)
        if (
            self._hl_landing
            and self._motors_on
            and self._traj is None
            and self._position[2] <= HL_LAND_DONE_HEIGHT_M
        ):
            self._cut_motors("landed")  # a high-level landing that ends on the ground

    def _update_estimate(self, dt: float) -> None:
        if self._config.estimator == "internal":
            self._estimate = self._position.copy()
        else:
            self._estimate = self._estimate + self._velocity * dt
            if self._position[2] <= 0.0 and self._estimate[2] < 0.0:
                self._estimate[2] = 0.0


# ====================================================================== the server


class CrazyflieSimServer(VehicleServer[str, SimCrazyflie]):
    """N simulated Crazyflies, each on its own UDP socket on 127.0.0.1, one loop thread.

    Vehicle i binds ``base_port + i`` (an ephemeral port each if ``base_port`` is 0) and
    answers the address of the last datagram it received; connect with
    ``udp://127.0.0.1:PORT`` (:attr:`uris`). Every public method is safe to call from
    any thread; the link faults (:meth:`cut`, :meth:`restore`, :meth:`set_packet_loss`)
    are :class:`~sim.udp.VehicleServer`'s, by name.

    Args:
        configs: One config per vehicle; names must be distinct.
        base_port: First UDP port, or 0 for ephemeral ports.
        physics_rate_hz: Rate of the physics step (and the finest log period).
        seed: Seed of the packet-loss generator.
        clock: Monotonic clock in seconds that paces the loop.

    Raises:
        ConfigError: On duplicate names, a bad port or a non-positive rate.
    """

    def __init__(
        self,
        configs: Sequence[CrazyflieConfig],
        *,
        base_port: int = DEFAULT_BASE_PORT,
        physics_rate_hz: float = 100.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not configs:
            raise ConfigError(ARGUMENTS_SOURCE, "crazyflies", "need at least one vehicle")
        names = [c.name for c in configs]
        if len(set(names)) != len(names):
            raise ConfigError(ARGUMENTS_SOURCE, "crazyflie.name", f"duplicate names {names}")
        super().__init__(
            names,
            key_name="name",
            base_port=base_port,
            physics_rate_hz=_positive(physics_rate_hz, "physics_rate_hz"),
            max_datagram_bytes=4096,
            seed=seed,
            error=SimCrazyflieError,
            name="server",
            thread_name="sim-crazyflie",
            clock=clock,
        )
        self._configs = tuple(configs)
        self._seed = seed
        self._published: tuple[CrazyflieState, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        """The vehicles' names, in order."""
        return tuple(c.name for c in self._configs)

    @property
    def uris(self) -> tuple[str, ...]:
        """cflib URIs (``udp://127.0.0.1:PORT``) of every vehicle, in order (after start)."""
        return tuple(f"udp://127.0.0.1:{link.port}" for link in self._links)

    # ------------------------------------------------------------------ state, faults

    def states(self) -> tuple[CrazyflieState, ...]:
        """The snapshot published after the latest physics step (never blocks)."""
        return self._published

    def state(self, name: str) -> CrazyflieState:
        """The latest published snapshot of vehicle ``name``.

        Raises:
            ConfigError: No such vehicle.
        """
        self._link(name)
        return next(s for s in self._published if s.name == name)

    def set_battery_voltage(self, name: str, volts: float) -> None:
        """Set the battery voltage of vehicle ``name`` (V)."""
        vehicle = self._link(name).vehicle
        self._call(lambda: vehicle.set_battery_voltage(volts))

    def push(self, name: str, accel_mps2: Sequence[float]) -> None:
        """Set a constant disturbance acceleration (world, m/s²) on vehicle ``name``."""
        vehicle = self._link(name).vehicle
        accel = tuple(accel_mps2)
        self._call(lambda: vehicle.set_push(accel))

    def reboot(self, name: str) -> None:
        """Power-cycle vehicle ``name`` (clears a lock; the client must reconnect)."""
        self._call(self._link(name).vehicle.reboot)

    # ------------------------------------------------------------------ internals

    def _new_vehicle(self, index: int) -> SimCrazyflie:
        return SimCrazyflie(self._configs[index], seed=self._seed + index)

    def _deliver(self, link: UdpLink[SimCrazyflie], data: bytes, sender: Address) -> None:
        link.peer = sender
        link.vehicle.receive(data)

    def _publish(self) -> None:
        self._published = tuple(link.vehicle.snapshot(link_cut=link.cut) for link in self._links)


# ====================================================================== command line


def grid_positions(count: int, spacing_m: float = 1.0) -> list[tuple[float, float]]:
    """Start positions (x, y) of ``count`` vehicles on a square grid, ``spacing_m`` apart."""
    columns = max(1, math.ceil(math.sqrt(count)))
    return [(spacing_m * (i % columns), spacing_m * (i // columns)) for i in range(count)]


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sim.crazyflie``."""
    parser = argparse.ArgumentParser(
        prog="sim.crazyflie",
        description="Simulated Crazyflies speaking CRTP over UDP (cflib udp:// driver).",
    )
    parser.add_argument("--count", type=int, default=1, help="number of vehicles")
    parser.add_argument(
        "--base-port", type=int, default=DEFAULT_BASE_PORT, help="UDP port of the first (0: any)"
    )
    parser.add_argument("--spacing", type=float, default=1.0, help="grid spacing, m")
    parser.add_argument(
        "--estimator", choices=("internal", "extpos"), default="internal", help="position source"
    )
    parser.add_argument("--max-speed", type=float, default=1.5, help="m/s")
    parser.add_argument("--max-accel", type=float, default=3.0, help="m/s²")
    return parser


_ARITY = {
    "cut": 1,
    "restore": 1,
    "loss": 2,
    "battery": 2,
    "push": 4,
    "reboot": 1,
    "state": 0,
    "quit": 0,
}


def execute_command(server: CrazyflieSimServer, line: str) -> tuple[str, bool]:
    """Run one stdin command (see :func:`main`) against a running ``server``.

    Returns:
        The answer line (without newline) and whether the process should quit.
    """
    parsed = parse_command(line, _ARITY)
    if isinstance(parsed, str):
        return parsed, False
    name, args = parsed
    if name == "quit":
        return "ok quit", True
    if name == "state":
        states = [s.as_dict() for s in server.states()]
        return "ok state " + json.dumps({"crazyflies": states}, separators=(",", ":")), False
    try:
        numbers = [float(a) for a in args[1:]]
        actions: dict[str, Callable[[], None]] = {
            "cut": lambda: server.cut(args[0]),
            "restore": lambda: server.restore(args[0]),
            "loss": lambda: server.set_packet_loss(args[0], numbers[0]),
            "battery": lambda: server.set_battery_voltage(args[0], numbers[0]),
            "push": lambda: server.push(args[0], numbers),
            "reboot": lambda: server.reboot(args[0]),
        }
        actions[name]()
    except ValueError:
        return f"error {name}: not a number in {args[1:]}", False
    except ConfigError as e:
        if e.key == "name":
            return f"error unknown vehicle {args[0]}", False
        return f"error {name}: {e.reason}", False
    except SimCrazyflieError as e:
        return f"error {name}: {e}", False
    return "ok " + " ".join([name, *args]), False


def main(argv: Sequence[str] | None = None) -> int:
    """Run simulated Crazyflies until ``quit``, SIGTERM or SIGINT: ``python -m sim.crazyflie``.

    Prints ``crazyflie NAME udp://127.0.0.1:PORT`` per vehicle (names ``cf1``, ``cf2``,
    ...), then ``ready``, then answers stdin commands one line each (``ok ...`` or
    ``error ...``): ``cut NAME``, ``restore NAME``, ``loss NAME FRACTION``, ``battery
    NAME VOLTS``, ``push NAME AX AY AZ``, ``reboot NAME``, ``state`` (one JSON line),
    ``quit``.

    Returns:
        0 on a clean exit, 1 if a port could not be bound or the loop died, 2 on a bad
        argument value.
    """
    args = build_parser().parse_args(None if argv is None else list(argv))
    try:
        if not 1 <= args.count <= 100:
            raise ConfigError(ARGUMENTS_SOURCE, "count", f"must be in [1, 100], got {args.count}")
        configs = [
            CrazyflieConfig(
                name=f"cf{i + 1}",
                start_position_m=(x, y, 0.0),
                estimator=args.estimator,
                max_speed_mps=args.max_speed,
                max_accel_mps2=args.max_accel,
            )
            for i, (x, y) in enumerate(grid_positions(args.count, args.spacing))
        ]
        server = CrazyflieSimServer(configs, base_port=args.base_port)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return serve_process(
        server,
        functools.partial(execute_command, server),
        lambda: [f"crazyflie {n} {u}" for n, u in zip(server.names, server.uris, strict=True)],
        name="sim-crazyflie-stdin",
    )


__all__ = [
    "COMMANDER_LEVEL_S",
    "COMMANDER_SHUTDOWN_S",
    "DEFAULT_BASE_PORT",
    "ESTOP_WATCHDOG_S",
    "LOG_VARIABLES",
    "PARAMS",
    "PROTOCOL_VERSION",
    "CrazyflieConfig",
    "CrazyflieCounts",
    "CrazyflieSimServer",
    "CrazyflieState",
    "SimCrazyflie",
    "SimCrazyflieError",
    "grid_positions",
    "main",
]


if __name__ == "__main__":
    sys.exit(main())
