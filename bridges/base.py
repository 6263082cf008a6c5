"""The vehicle-bridge interface and the frozen types that cross it.

A bridge is the edge between the ground station and one vehicle. Everything that
crosses it is in the station's world frame: ENU (x east, y north, z up), metres,
seconds, radians. A bridge translates its wire format (MAVLink's NED, Crazyflie's
CRTP, ...) into these types and nowhere else does any translation happen.

Times are the station's monotonic clock (``time.monotonic()``) at which the bridge
received the data, so that the safety layer can compare ages across vehicles.

A MAVLink vehicle reports its position about its own EKF origin; its bridge converts it
into the world frame (:mod:`groundstation.geodesy`) once it knows both that origin and the
world origin (``Telemetry.frame_known``), and reports no pose until then.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from groundstation.errors import GroundStationError
from groundstation.geodesy import GeodeticPoint

FloatArray = NDArray[np.float64]


def _frozen3(values: object, name: str) -> FloatArray:
    out = np.array(values, dtype=np.float64, copy=True).reshape(-1)
    if out.shape != (3,):
        raise ValueError(f"{name} must have 3 entries, got {out.shape}")
    out.setflags(write=False)
    return out


class FlightMode(enum.Enum):
    """What a vehicle's autopilot is doing, in the station's own words.

    ``GUIDED`` is the mode that accepts external setpoints (ArduCopter GUIDED, PX4
    OFFBOARD, a Crazyflie under streamed setpoints); ``HOLD`` keeps position (BRAKE or
    LOITER, PX4 HOLD); ``LAND`` descends and disarms; ``OTHER`` is anything else
    (STABILIZE, a manual mode, a mode the bridge does not know).
    """

    GUIDED = "guided"
    HOLD = "hold"
    LAND = "land"
    OTHER = "other"


class SetpointKind(enum.Enum):
    """Which fields of a :class:`Setpoint` the vehicle should follow.

    ``VELOCITY``: track ``velocity_enu_mps``. ``VELOCITY_ACCEL``: track
    ``velocity_enu_mps`` with ``accel_enu_mps2`` as feed-forward. ``ACCEL``: apply
    ``accel_enu_mps2`` only.
    """

    VELOCITY = "velocity"
    VELOCITY_ACCEL = "velocity+accel"
    ACCEL = "accel"


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A world-frame setpoint for one vehicle.

    Attributes:
        kind: Which fields the vehicle follows.
        velocity_enu_mps: (3,) velocity target.
        accel_enu_mps2: (3,) acceleration (target or feed-forward).
        yaw_enu_rad: Yaw target, or None to leave the heading alone.
    """

    kind: SetpointKind
    velocity_enu_mps: FloatArray
    accel_enu_mps2: FloatArray
    yaw_enu_rad: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "velocity_enu_mps", _frozen3(self.velocity_enu_mps, "velocity_enu_mps")
        )
        object.__setattr__(self, "accel_enu_mps2", _frozen3(self.accel_enu_mps2, "accel_enu_mps2"))

    @classmethod
    def hover(cls) -> Setpoint:
        """Zero velocity and zero acceleration: hold still where you are."""
        return cls(SetpointKind.VELOCITY, np.zeros(3), np.zeros(3))

    def is_finite(self) -> bool:
        """Whether every number in the setpoint is finite."""
        yaw_ok = self.yaw_enu_rad is None or bool(np.isfinite(self.yaw_enu_rad))
        return bool(
            np.all(np.isfinite(self.velocity_enu_mps))
            and np.all(np.isfinite(self.accel_enu_mps2))
            and yaw_ok
        )


@dataclass(frozen=True, slots=True)
class Pose:
    """A measured pose of one vehicle in the world frame.

    Attributes:
        position_enu_m: (3,) position.
        velocity_enu_mps: (3,) velocity (measured or estimated).
        time_s: Station monotonic time at which it was received.
        source: Who measured it (``"mavlink"``, ``"mocap"``, ...).
        yaw_enu_rad: Heading (from east, counter-clockwise), or None if the source
            does not measure it.
    """

    position_enu_m: FloatArray
    velocity_enu_mps: FloatArray
    time_s: float
    source: str = ""
    yaw_enu_rad: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_enu_m", _frozen3(self.position_enu_m, "position_enu_m"))
        object.__setattr__(
            self, "velocity_enu_mps", _frozen3(self.velocity_enu_mps, "velocity_enu_mps")
        )


@dataclass(frozen=True, slots=True)
class Telemetry:
    """The latest of everything a bridge knows about its vehicle.

    Attributes:
        vehicle_id: The mission's name of the vehicle.
        pose: Latest pose, or None before the first one.
        mode: The autopilot's mode, in the station's words.
        mode_name: The autopilot's own name of the mode (``"GUIDED"``, ``"LAND"``, ...).
        armed: Whether the motors are armed.
        landed: Whether the vehicle reports being on the ground.
        ready: Whether the vehicle's estimator has a position (safe to change mode/arm).
        battery_fraction: Remaining charge in [0, 1], or None if unknown.
        battery_voltage_v: Battery voltage, or None if unknown.
        last_heartbeat_s: Station time of the last heartbeat (or any sign of life), or
            None if none yet.
        link_ok: Whether the link is alive by the bridge's own timeout.
        setpoints_sent: Setpoints put on the wire so far.
        max_setpoint_gap_s: Longest gap between two setpoints sent while streaming.
        time_s: Station time of this snapshot.
        not_ready: What the vehicle still lacks before it can fly, by name, in the
            autopilot's own terms (``"EKF: no absolute horizontal position"``,
            ``"GPS: no fix, 4 satellites"``, ``"no LOCAL_POSITION_NED yet"``,
            ``"no EKF origin"``); () when nothing is missing.
        taking_off: The autopilot reports its own takeoff in progress (PX4 AUTO.TAKEOFF,
            EXTENDED_SYS_STATE landed_state TAKEOFF); its end is the autopilot's own
            acceptance of the takeoff.
        frame_known: Whether the bridge can put the vehicle in the world frame (a MAVLink
            bridge: its EKF origin and the world origin are both known); while False,
            ``pose`` is None. Bridges whose vehicles report in the world frame: True.
        ekf_origin: The vehicle's EKF origin (GPS_GLOBAL_ORIGIN), or None if unknown or
            the vehicle has none.
        home_enu_m: (3,) read-only: the vehicle's home (HOME_POSITION) in the world frame,
            m, or None if unknown.
    """

    vehicle_id: str
    pose: Pose | None
    mode: FlightMode
    mode_name: str
    armed: bool
    landed: bool
    ready: bool
    battery_fraction: float | None
    battery_voltage_v: float | None
    last_heartbeat_s: float | None
    link_ok: bool
    setpoints_sent: int
    max_setpoint_gap_s: float
    time_s: float
    not_ready: tuple[str, ...] = ()
    taking_off: bool = False
    frame_known: bool = True
    ekf_origin: GeodeticPoint | None = None
    home_enu_m: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.home_enu_m is not None:
            object.__setattr__(self, "home_enu_m", _frozen3(self.home_enu_m, "home_enu_m"))

    @classmethod
    def unconnected(cls, vehicle_id: str, mode_name: str, time_s: float) -> Telemetry:
        """What a bridge reports before it has a link: on the ground, no pose, no link."""
        return cls(
            vehicle_id=vehicle_id,
            pose=None,
            mode=FlightMode.OTHER,
            mode_name=mode_name,
            armed=False,
            landed=True,
            ready=False,
            battery_fraction=None,
            battery_voltage_v=None,
            last_heartbeat_s=None,
            link_ok=False,
            setpoints_sent=0,
            max_setpoint_gap_s=0.0,
            time_s=time_s,
            not_ready=("no link",),
            frame_known=False,
        )


class BridgeError(GroundStationError):
    """A bridge could not do what it was asked."""

    def __init__(self, vehicle_id: str, reason: str) -> None:
        super().__init__(f"{vehicle_id}: {reason}")
        self.vehicle_id = vehicle_id
        self.reason = reason


class LinkLost(BridgeError):
    """No sign of life from the vehicle within the timeout."""


class CommandRejected(BridgeError):
    """The vehicle answered a command with a refusal (or reverted its effect)."""


class CommandTimeout(BridgeError):
    """The vehicle did not acknowledge a command after every retry."""


@dataclass(frozen=True, slots=True)
class SigningSetup:
    """What installing a MAVLink 2 signing key on a vehicle showed.

    Attributes:
        confirmed_after_s: From the first SETUP_SIGNING to the first message from the
            vehicle signed with the key (s): the key is installed.
        setup_messages: SETUP_SIGNING messages sent (it has no answer; it is resent
            until the vehicle signs).
        unsigned_accepted: An unsigned command sent after the installation was answered:
            this link still obeys unsigned traffic (ArduPilot's first MAVLink channel,
            SERIAL0 / USB, always does). None: not tried.
    """

    confirmed_after_s: float
    setup_messages: int
    unsigned_accepted: bool | None


@runtime_checkable
class WorldFrameBridge(Protocol):
    """A bridge whose vehicle reports about an origin of its own (MAVLink): it has to be
    told the world origin before it can report poses in the world frame."""

    def use_world_frame(self, origin: GeodeticPoint) -> None:
        """Convert between the vehicle's frame and the world ENU frame about ``origin``."""
        ...


class VehicleBridge(Protocol):
    """One vehicle as the station sees it.

    Commands block until the vehicle confirms them (or raise
    :class:`CommandRejected` / :class:`CommandTimeout`); ``send_setpoint`` only stores
    the setpoint, and the bridge's own thread keeps re-sending the latest one at
    ``setpoint_rate_hz`` until ``stop_setpoints`` so the autopilot never times out
    while a controller computes. Every method is safe to call from any thread.
    """

    vehicle_id: str

    def connect(self, timeout_s: float) -> None:
        """Open the link and wait for the first heartbeat."""
        ...

    def wait_ready(self, timeout_s: float) -> None:
        """Wait until the vehicle's estimator has a position and a pose has arrived."""
        ...

    def set_mode(self, mode: FlightMode, timeout_s: float) -> None:
        """Change the flight mode and wait until the vehicle reports it."""
        ...

    def arm(self, timeout_s: float) -> None:
        """Arm the motors and wait until the vehicle reports armed."""
        ...

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """Command a takeoff to ``altitude_m`` above the ground (returns on the ack)."""
        ...

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Make ``setpoint`` the one streamed from now on (starts streaming)."""
        ...

    def stop_setpoints(self) -> None:
        """Stop streaming setpoints."""
        ...

    def land(self, timeout_s: float) -> None:
        """Switch to landing (stops the setpoint stream)."""
        ...

    def kill(self, timeout_s: float) -> None:
        """Stop the motors now, in flight too (a forced disarm)."""
        ...

    def forward_pose(self, pose: Pose) -> None:
        """Send an external pose (mocap) to the vehicle's estimator."""
        ...

    def telemetry(self) -> Telemetry:
        """The latest snapshot (never blocks)."""
        ...

    def close(self) -> None:
        """Stop every thread and close the link (idempotent)."""
        ...


__all__ = [
    "BridgeError",
    "CommandRejected",
    "CommandTimeout",
    "FlightMode",
    "LinkLost",
    "Pose",
    "Setpoint",
    "SetpointKind",
    "SigningSetup",
    "Telemetry",
    "VehicleBridge",
    "WorldFrameBridge",
]
