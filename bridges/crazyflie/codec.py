"""Pure conversions between the station's frozen types and what cflib calls take.

The Crazyflie's world frame is z up like the station's (x, y, z in metres, yaw from x
counter-clockwise), so the only conversion is a configurable translation:
``position_world = position_cf + frame_offset_m`` (the Crazyflie's origin expressed in
the station's world frame). Velocities and accelerations are the same in both frames.
Nothing here touches cflib, a thread or a clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bridges.base import FloatArray, Pose, Setpoint, SetpointKind

# Bits of the firmware's supervisor bitfield (log ``supervisor.info``; cflib supervisor.py).
BIT_CAN_BE_ARMED = 0
BIT_IS_ARMED = 1
BIT_IS_AUTO_ARMED = 2
BIT_CAN_FLY = 3
BIT_IS_FLYING = 4
BIT_IS_TUMBLED = 5
BIT_IS_LOCKED = 6
BIT_IS_CRASHED = 7
BIT_HL_CONTROL_ACTIVE = 8
BIT_HL_TRAJ_FINISHED = 9
BIT_HL_CONTROL_DISABLED = 10

STATE_VARIABLES = (
    "stateEstimate.x",
    "stateEstimate.y",
    "stateEstimate.z",
    "stateEstimate.vx",
    "stateEstimate.vy",
    "stateEstimate.vz",
)
"""The state log block: 6 floats = 24 bytes (a log packet holds at most 26)."""
STATUS_VARIABLES = ("supervisor.info", "pm.vbat", "pm.batteryLevel", "stateEstimate.yaw")
"""The status log block: uint16 + float + uint8 + float = 11 bytes."""

FULL_STATE_LIMIT = 32.767
"""Full-state setpoints carry mm, mm/s and mm/s² in int16: |value| must stay below this."""
FLOAT32_MAX = 3.4028234663852886e38


@dataclass(frozen=True, slots=True)
class SupervisorState:
    """The firmware supervisor's bitfield, decoded.

    Attributes:
        bits: The raw ``supervisor.info`` value.
    """

    bits: int

    def _bit(self, index: int) -> bool:
        return bool((self.bits >> index) & 1)

    @property
    def can_be_armed(self) -> bool:
        """Pre-flight checks pass: an arming request will be accepted."""
        return self._bit(BIT_CAN_BE_ARMED)

    @property
    def armed(self) -> bool:
        """Armed."""
        return self._bit(BIT_IS_ARMED)

    @property
    def can_fly(self) -> bool:
        """Armed and ready to fly."""
        return self._bit(BIT_CAN_FLY)

    @property
    def flying(self) -> bool:
        """Airborne with the motors running."""
        return self._bit(BIT_IS_FLYING)

    @property
    def tumbled(self) -> bool:
        """Upside down."""
        return self._bit(BIT_IS_TUMBLED)

    @property
    def locked(self) -> bool:
        """Emergency-stopped: must be rebooted."""
        return self._bit(BIT_IS_LOCKED)

    @property
    def crashed(self) -> bool:
        """Crashed: needs a crash-recovery request."""
        return self._bit(BIT_IS_CRASHED)

    @property
    def hl_active(self) -> bool:
        """The high-level commander is flying the vehicle."""
        return self._bit(BIT_HL_CONTROL_ACTIVE)

    @property
    def hl_finished(self) -> bool:
        """The last high-level trajectory has finished."""
        return self._bit(BIT_HL_TRAJ_FINISHED)

    @property
    def hl_disabled(self) -> bool:
        """The high-level commander is disabled."""
        return self._bit(BIT_HL_CONTROL_DISABLED)

    def describe(self) -> str:
        """The set flags by name, e.g. ``"armed, flying"`` (``"none"`` if none)."""
        names = [
            name
            for name, on in (
                ("can be armed", self.can_be_armed),
                ("armed", self.armed),
                ("can fly", self.can_fly),
                ("flying", self.flying),
                ("tumbled", self.tumbled),
                ("locked", self.locked),
                ("crashed", self.crashed),
                ("high-level active", self.hl_active),
                ("trajectory finished", self.hl_finished),
                ("high-level disabled", self.hl_disabled),
            )
            if on
        ]
        return ", ".join(names) or "none"


@dataclass(frozen=True, slots=True)
class VelocityWorldCommand:
    """Arguments of ``commander.send_velocity_world_setpoint`` (m/s, deg/s)."""

    vx_mps: float
    vy_mps: float
    vz_mps: float
    yaw_rate_dps: float


@dataclass(frozen=True, slots=True)
class FullStateCommand:
    """Arguments of ``commander.send_full_state_setpoint`` (Crazyflie frame).

    Attributes:
        position_m: (x, y, z) reference position.
        velocity_mps: Reference velocity.
        accel_mps2: Acceleration feed-forward.
        orientation_xyzw: Attitude quaternion (only its yaw matters for a quadrotor).
    """

    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    accel_mps2: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]


WireSetpoint = VelocityWorldCommand | FullStateCommand


def _frozen(values: object) -> FloatArray:
    out = np.array(values, dtype=np.float64, copy=True).reshape(-1)
    if out.shape != (3,) or not np.all(np.isfinite(out)):
        raise ValueError(f"expected 3 finite numbers, got {values!r}")
    out.setflags(write=False)
    return out


def frame_offset(values: object) -> FloatArray:
    """A validated, read-only (3,) frame offset (the Crazyflie origin in the world, m).

    Raises:
        ValueError: Unless 3 finite numbers.
    """
    return _frozen(values)


def world_from_cf(position_cf_m: FloatArray, offset_m: FloatArray) -> FloatArray:
    """World position of a Crazyflie-frame position."""
    return np.asarray(position_cf_m, dtype=np.float64) + offset_m


def cf_from_world(position_world_m: FloatArray, offset_m: FloatArray) -> FloatArray:
    """Crazyflie-frame position of a world position (the inverse of :func:`world_from_cf`)."""
    return np.asarray(position_world_m, dtype=np.float64) - offset_m


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_quaternion_xyzw(yaw_rad: float) -> tuple[float, float, float, float]:
    """The (x, y, z, w) quaternion of a rotation by ``yaw_rad`` about z."""
    return (0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad))


def yaw_rate_command(
    target_rad: float | None, current_rad: float | None, gain_per_s: float, max_dps: float
) -> float:
    """Yaw rate (deg/s) that turns toward ``target_rad``: proportional, clamped.

    None target (leave the heading alone) or unknown current yaw: 0.
    """
    if target_rad is None or current_rad is None:
        return 0.0
    rate = math.degrees(gain_per_s * wrap_angle(target_rad - current_rad))
    return max(-max_dps, min(max_dps, rate))


def _check_float32(values: FloatArray, what: str) -> None:
    if not np.all(np.isfinite(values)) or np.any(np.abs(values) > FLOAT32_MAX):
        raise ValueError(f"{what} is not a finite float32: {values}")


def _check_int16_mm(values: FloatArray, what: str) -> None:
    if not np.all(np.isfinite(values)) or np.any(np.abs(values) >= FULL_STATE_LIMIT):
        raise ValueError(f"{what} must be finite and below {FULL_STATE_LIMIT} in magnitude")


def check_setpoint(setpoint: Setpoint) -> None:
    """Raise ``ValueError`` if ``setpoint`` cannot be put on the wire.

    Velocity setpoints become float32 velocity-world packets; the others full-state
    packets, whose velocity and acceleration are int16 mm/s and mm/s².
    """
    if not setpoint.is_finite():
        raise ValueError("setpoint has non-finite values")
    if setpoint.kind is SetpointKind.VELOCITY:
        _check_float32(setpoint.velocity_enu_mps, "velocity")
    else:
        _check_int16_mm(setpoint.velocity_enu_mps, "velocity")
        _check_int16_mm(setpoint.accel_enu_mps2, "acceleration")


def setpoint_to_wire(
    setpoint: Setpoint,
    *,
    estimate_cf_m: FloatArray | None,
    estimate_velocity_mps: FloatArray | None,
    estimate_age_s: float,
    yaw_rad: float | None,
    yaw_gain_per_s: float,
    max_yaw_rate_dps: float,
) -> WireSetpoint:
    """The packet that makes the Crazyflie follow ``setpoint``.

    * ``VELOCITY``: a velocity-world setpoint (exact; yaw as a rate toward the target).
    * ``VELOCITY_ACCEL`` / ``ACCEL``: the firmware has no velocity-only packet with an
      acceleration, so a full-state setpoint whose position is the latest estimate
      advanced by the estimate's velocity over its age: the position loop then adds
      (almost) nothing and velocity plus feed-forward drive the controller. ``ACCEL``
      uses the estimated velocity as the reference velocity.

    Args:
        setpoint: World-frame setpoint (velocities are frame independent).
        estimate_cf_m: Latest position estimate in the Crazyflie frame, or None.
        estimate_velocity_mps: Latest velocity estimate, or None.
        estimate_age_s: Age of that estimate, s (clamped to [0, 0.5]).
        yaw_rad: Latest yaw estimate, rad, or None.
        yaw_gain_per_s: Proportional gain of the yaw-rate command, 1/s.
        max_yaw_rate_dps: Clamp of the yaw-rate command, deg/s.

    Raises:
        ValueError: If the setpoint cannot be encoded, or a full-state setpoint is asked
            for without a position estimate.
    """
    check_setpoint(setpoint)
    if setpoint.kind is SetpointKind.VELOCITY:
        v = setpoint.velocity_enu_mps
        rate = yaw_rate_command(setpoint.yaw_enu_rad, yaw_rad, yaw_gain_per_s, max_yaw_rate_dps)
        return VelocityWorldCommand(float(v[0]), float(v[1]), float(v[2]), rate)
    if estimate_cf_m is None or estimate_velocity_mps is None:
        raise ValueError("a full-state setpoint needs a position estimate")
    age = min(max(estimate_age_s, 0.0), 0.5)
    position = np.asarray(estimate_cf_m) + np.asarray(estimate_velocity_mps) * age
    _check_int16_mm(position, "position")
    if setpoint.kind is SetpointKind.ACCEL:
        velocity = np.asarray(estimate_velocity_mps, dtype=np.float64)
        _check_int16_mm(velocity, "estimated velocity")
    else:
        velocity = setpoint.velocity_enu_mps
    yaw = setpoint.yaw_enu_rad if setpoint.yaw_enu_rad is not None else (yaw_rad or 0.0)
    accel = setpoint.accel_enu_mps2
    return FullStateCommand(
        (float(position[0]), float(position[1]), float(position[2])),
        (float(velocity[0]), float(velocity[1]), float(velocity[2])),
        (float(accel[0]), float(accel[1]), float(accel[2])),
        yaw_quaternion_xyzw(yaw),
    )


def pose_from_state(
    values: Mapping[str, float],
    *,
    yaw_deg: float | None,
    offset_m: FloatArray,
    time_s: float,
) -> Pose | None:
    """The world pose of one state log packet, or None if it is incomplete or not finite.

    Args:
        values: The log packet's ``stateEstimate.*`` values (m, m/s).
        yaw_deg: Latest ``stateEstimate.yaw`` (degrees), or None.
        offset_m: Frame offset (the Crazyflie origin in the world).
        time_s: Station time of reception.
    """
    try:
        position = np.array([values[f"stateEstimate.{a}"] for a in "xyz"], dtype=np.float64)
        velocity = np.array([values[f"stateEstimate.v{a}"] for a in "xyz"], dtype=np.float64)
    except KeyError:
        return None
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
        return None
    yaw = None
    if yaw_deg is not None and math.isfinite(yaw_deg):
        yaw = wrap_angle(math.radians(yaw_deg))
    return Pose(
        world_from_cf(position, offset_m), velocity, time_s, source="crazyflie", yaw_enu_rad=yaw
    )


def battery_fraction(level_percent: float | None) -> float | None:
    """``pm.batteryLevel`` (percent) as a fraction in [0, 1], or None if unknown."""
    if level_percent is None or not math.isfinite(level_percent):
        return None
    return min(max(level_percent / 100.0, 0.0), 1.0)


__all__ = [
    "STATE_VARIABLES",
    "STATUS_VARIABLES",
    "FullStateCommand",
    "SupervisorState",
    "VelocityWorldCommand",
    "WireSetpoint",
    "battery_fraction",
    "cf_from_world",
    "check_setpoint",
    "frame_offset",
    "pose_from_state",
    "setpoint_to_wire",
    "world_from_cf",
    "wrap_angle",
    "yaw_quaternion_xyzw",
    "yaw_rate_command",
]
