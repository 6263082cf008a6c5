"""Pre-flight autopilot parameters: what a flock flown from the ground relies on.

A GCS-driven flock leans on settings that live in each autopilot, not in the station:
what a vehicle does when the station falls silent (ArduPilot's GCS failsafe and GUIDED
timeout, PX4's offboard-loss action), its own fence, and the limits its position
controller puts on the setpoints (speed, acceleration, jerk, lean angle) against the
flock's v̄ and ū. Before arming, the station reads them from every vehicle, reports them,
warns where one contradicts the flock, and refuses a vehicle that differs from what the
mission requires (``[parameters.ardupilot]`` / ``[parameters.px4]``).

The station reads and refuses; it does not set parameters. They live on in the vehicle
(saved in its storage) after the flight, for whoever flies it next and with whatever
ground station: a change there belongs to the operator's own tool, and the refusal names
the vehicle, the parameter, its value and what the mission wants.

Everything here is pure except :func:`read_report`, which makes one call to a
:class:`PreflightSource` (a MAVLink bridge) and turns its failure into a value.
Values are in the autopilot's own units (ArduPilot's cm/s, cdeg); reports convert them
for reading.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from bridges.base import BridgeError, SigningSetup
from groundstation.control.params import FlockParams
from groundstation.errors import ConfigError

Autopilot = Literal["ardupilot", "px4"]
GRAVITY_MPS2 = 9.80665
PARAMETER_NAME = re.compile(r"^[A-Z0-9_]{1,16}$")
"""A parameter name as both stacks spell them: 1-16 of A-Z, 0-9 and _."""


def parse_parameter_items(items: Sequence[str]) -> dict[str, float]:
    """``NAME=VALUE`` strings (a ``--param`` option) as a mapping, in order.

    Raises:
        ConfigError: An item that is not ``NAME=number`` with a name as
            :data:`PARAMETER_NAME` (key ``param``).
    """
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not sep or not PARAMETER_NAME.match(name) or not math.isfinite(number):
            raise ConfigError("<arguments>", "param", f"expected NAME=VALUE, got {item!r}")
        out[name] = number
    return out


def _f32(value: float) -> float:
    """``value`` as the float32 a parameter holds (0.1 compares equal to its float32)."""
    return float(np.float32(value))


def _number(value: float) -> str:
    return f"{value:g}"


@dataclass(frozen=True, slots=True)
class ParameterRule:
    """What a mission requires of one parameter: an exact value, one of several, or
    bounds. Values compare as float32, the way the autopilot stores them.

    Attributes:
        name: The parameter, as the autopilot names it.
        equals: The value it must have, or None.
        one_of: Values it may have (empty: no such rule).
        minimum: Smallest allowed value (inclusive), or None.
        maximum: Largest allowed value (inclusive), or None.

    Raises:
        ValueError: On a malformed name, a non-finite value, no rule or two kinds of
            rule, or ``minimum > maximum``.
    """

    name: str
    equals: float | None = None
    one_of: tuple[float, ...] = ()
    minimum: float | None = None
    maximum: float | None = None

    def __post_init__(self) -> None:
        if not PARAMETER_NAME.match(self.name):
            raise ValueError(f"parameter name must be 1-16 of A-Z 0-9 _, got {self.name!r}")
        numbers = [v for v in (self.equals, self.minimum, self.maximum) if v is not None]
        if not all(math.isfinite(v) for v in [*numbers, *self.one_of]):
            raise ValueError(f"{self.name}: values must be finite")
        kinds = (
            (self.equals is not None)
            + bool(self.one_of)
            + (self.minimum is not None or self.maximum is not None)
        )
        if kinds != 1:
            raise ValueError(f"{self.name}: give exactly one of a value, one_of, or min/max")
        if self.minimum is not None and self.maximum is not None and self.minimum > self.maximum:
            raise ValueError(f"{self.name}: min {self.minimum:g} exceeds max {self.maximum:g}")

    def allows(self, value: float) -> bool:
        """Whether ``value`` (as read from the autopilot) satisfies the rule."""
        v = _f32(value)
        if self.equals is not None:
            return v == _f32(self.equals)
        if self.one_of:
            return any(v == _f32(x) for x in self.one_of)
        low_ok = self.minimum is None or v >= _f32(self.minimum)
        high_ok = self.maximum is None or v <= _f32(self.maximum)
        return low_ok and high_ok

    def describe(self) -> str:
        """The requirement in words: ``"= 1"``, ``"one of 4, 5"``, ``"<= 3"``, ``"in [1, 5]"``."""
        if self.equals is not None:
            return f"= {_number(self.equals)}"
        if self.one_of:
            return "one of " + ", ".join(_number(v) for v in self.one_of)
        if self.minimum is not None and self.maximum is not None:
            return f"in [{_number(self.minimum)}, {_number(self.maximum)}]"
        if self.minimum is not None:
            return f">= {_number(self.minimum)}"
        assert self.maximum is not None
        return f"<= {_number(self.maximum)}"


@dataclass(frozen=True, slots=True)
class ParameterRequirements:
    """The mission's ``[parameters]`` tables.

    Attributes:
        ardupilot: Rules for the vehicles with ``autopilot = "ardupilot"``.
        px4: Rules for the vehicles with ``autopilot = "px4"``.
        read_timeout_s: How long pre-arm waits for a vehicle's parameters (s).
    """

    ardupilot: tuple[ParameterRule, ...] = ()
    px4: tuple[ParameterRule, ...] = ()
    read_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.read_timeout_s) and self.read_timeout_s > 0.0):
            raise ValueError(f"read_timeout_s must be positive, got {self.read_timeout_s}")

    def for_autopilot(self, autopilot: str) -> tuple[ParameterRule, ...]:
        """The rules for vehicles of ``autopilot``."""
        return self.px4 if autopilot == "px4" else self.ardupilot


# ---- what each parameter means --------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Meaning:
    """How to show a parameter: scale and unit, or names of its values."""

    scale: float = 1.0
    unit: str = ""
    values: Mapping[int, str] = field(default_factory=dict)

    def show(self, value: float) -> str:
        label = self.values.get(int(value)) if value == int(value) else None
        if label is not None:
            return f"{_number(value)} ({label})"
        if self.unit:
            space = "" if self.unit == "°" else " "
            return f"{_number(value * self.scale)}{space}{self.unit}"
        return _number(value)


_S = _Meaning(unit="s")
_M = _Meaning(unit="m")
_CM_S = _Meaning(0.01, "m/s")
_AP_FS_GCS = {
    0: "off",
    1: "RTL",
    2: "continue in AUTO",
    3: "SmartRTL or RTL",
    4: "SmartRTL or LAND",
    5: "LAND",
    6: "DO_LAND_START or RTL",
    7: "BRAKE or LAND",
}
_AP_FENCE_ACTION = {
    0: "report only",
    1: "RTL or LAND",
    2: "LAND",
    3: "SmartRTL or RTL or LAND",
    4: "BRAKE or LAND",
    5: "SmartRTL or LAND",
}
_PX4_OBL = {
    0: "Position mode",
    1: "Altitude mode",
    2: "Stabilized",
    3: "Return",
    4: "Land",
    5: "Hold",
    6: "Terminate",
    7: "Disarm",
}
_PX4_DLL = {0: "off", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"}
_PX4_GF = {0: "none", 1: "warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}

_MEANINGS: Mapping[str, Mapping[str, _Meaning]] = MappingProxyType(
    {
        "ardupilot": MappingProxyType(
            {
                "FS_GCS_ENABLE": _Meaning(values=_AP_FS_GCS),
                "FS_GCS_TIMEOUT": _S,
                "FS_OPTIONS": _Meaning(),
                "GUID_TIMEOUT": _S,
                "MAV_GCS_SYSID": _Meaning(),
                "FENCE_ENABLE": _Meaning(values={0: "off", 1: "on"}),
                "FENCE_TYPE": _Meaning(),
                "FENCE_ACTION": _Meaning(values=_AP_FENCE_ACTION),
                "FENCE_ALT_MAX": _M,
                "FENCE_RADIUS": _M,
                "FENCE_MARGIN": _M,
                "WPNAV_SPEED": _CM_S,
                "WPNAV_ACCEL": _Meaning(0.01, "m/s²"),
                "WPNAV_SPEED_UP": _CM_S,
                "WPNAV_SPEED_DN": _CM_S,
                "PSC_JERK_XY": _Meaning(unit="m/s³"),
                "ANGLE_MAX": _Meaning(0.01, "°"),
            }
        ),
        "px4": MappingProxyType(
            {
                "COM_OF_LOSS_T": _S,
                "COM_OBL_RC_ACT": _Meaning(values=_PX4_OBL),
                "NAV_DLL_ACT": _Meaning(values=_PX4_DLL),
                "COM_DL_LOSS_T": _S,
                "NAV_RCL_ACT": _Meaning(),
                "GF_ACTION": _Meaning(values=_PX4_GF),
                "GF_MAX_HOR_DIST": _M,
                "GF_MAX_VER_DIST": _M,
                "MPC_XY_VEL_MAX": _Meaning(unit="m/s"),
                "MPC_ACC_HOR": _Meaning(unit="m/s²"),
                "MPC_TILTMAX_AIR": _Meaning(unit="°"),
                "MPC_Z_VEL_MAX_UP": _Meaning(unit="m/s"),
                "MPC_Z_VEL_MAX_DN": _Meaning(unit="m/s"),
            }
        ),
    }
)

REPORTED_PARAMETERS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {autopilot: tuple(meanings) for autopilot, meanings in _MEANINGS.items()}
)
"""The parameters pre-arm reads and reports from every vehicle, by autopilot (the
mission's required ones are read as well)."""


def show_value(autopilot: str, name: str, value: float) -> str:
    """A parameter value for reading: ``"1000 cm/s"`` shows as ``"10 m/s"``, an action
    by its name (``"0 (off)"``), anything unknown as the number."""
    meaning = _MEANINGS.get(autopilot, {}).get(name, _Meaning())
    return meaning.show(value)


def parameters_to_read(autopilot: str, rules: Sequence[ParameterRule]) -> tuple[str, ...]:
    """The reported parameters of ``autopilot`` followed by the required ones, once each."""
    names = list(REPORTED_PARAMETERS.get(autopilot, ()))
    names += [rule.name for rule in rules]
    return tuple(dict.fromkeys(names))


# ---- the check ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ParameterProblem:
    """A vehicle whose parameter differs from what the mission requires.

    Attributes:
        vehicle_id: The vehicle.
        name: The parameter.
        value: Its value, or None when it could not be read.
        wanted: The requirement in words (``"= 1"``, ``"<= 3"``).
        shown: The value for reading, or why there is none.
    """

    vehicle_id: str
    name: str
    value: float | None
    wanted: str
    shown: str

    @property
    def message(self) -> str:
        """One line for the operator, naming the vehicle, the parameter, its value and
        what the mission wants."""
        if self.value is None:
            return f"{self.vehicle_id}: {self.name} {self.shown}; the mission wants {self.wanted}"
        return f"{self.vehicle_id}: {self.name} is {self.shown}; the mission wants {self.wanted}"


def check_parameters(
    vehicle_id: str,
    autopilot: str,
    values: Mapping[str, float],
    rules: Sequence[ParameterRule],
    *,
    unread_reason: str = "was not read",
) -> tuple[ParameterProblem, ...]:
    """Every rule that ``values`` break (a parameter not read breaks its rule).

    Args:
        vehicle_id: The vehicle, for the messages.
        autopilot: Its autopilot, to show values in its units.
        values: Parameter name -> value as read.
        rules: The mission's rules for this autopilot.
        unread_reason: What to say of a parameter that is missing from ``values``.
    """
    problems = []
    for rule in rules:
        value = values.get(rule.name)
        if value is None:
            problems.append(
                ParameterProblem(vehicle_id, rule.name, None, rule.describe(), unread_reason)
            )
        elif not rule.allows(value):
            shown = show_value(autopilot, rule.name, value)
            problems.append(ParameterProblem(vehicle_id, rule.name, value, rule.describe(), shown))
    return tuple(problems)


def flock_warnings(
    autopilot: str,
    values: Mapping[str, float],
    flock: FlockParams,
    *,
    has_fence: bool,
    station_sysid: int = 255,
) -> tuple[str, ...]:
    """Where a parameter contradicts flying this flock from the ground.

    Nothing here forbids arming; a mission that cares turns a warning into a rule.

    Args:
        autopilot: ``"ardupilot"`` or ``"px4"``.
        values: Parameter name -> value as read (missing ones are not judged).
        flock: The mission's flock: v̄ (``max_speed_mps``), ū (``max_accel_mps2``), T_s.
        has_fence: Whether the mission has a geofence.
        station_sysid: The station's MAVLink system id.
    """
    v = values.get
    v_max, u_max, t_s = flock.max_speed_mps, flock.max_accel_mps2, flock.sample_time_s
    out: list[str] = []

    def lean_accel(deg: float) -> float:
        return GRAVITY_MPS2 * math.tan(math.radians(min(max(deg, 0.0), 89.0)))

    if autopilot == "ardupilot":
        fs = v("FS_GCS_ENABLE")
        if fs == 0:
            timeout = v("GUID_TIMEOUT")
            after = "" if timeout is None else f" for GUID_TIMEOUT = {timeout:g} s"
            out.append(
                "FS_GCS_ENABLE = 0: no GCS failsafe: a vehicle cut off from the station flies "
                f"its last velocity{after}, then hovers where it stopped until someone takes "
                "over or its battery runs out"
            )
        elif fs is not None and int(fs) in (1, 3, 6):
            out.append(
                f"FS_GCS_ENABLE = {fs:g} ({_AP_FS_GCS.get(int(fs), '?')}): on a lost link the "
                "vehicle climbs to RTL_ALT and flies straight to its own home, across the "
                "flock; 5 (LAND) or 7 (BRAKE or LAND) keeps it where it is"
            )
        gcs = v("MAV_GCS_SYSID")
        if fs not in (None, 0) and gcs is not None and int(gcs) != station_sysid:
            out.append(
                f"MAV_GCS_SYSID = {gcs:g}: the GCS failsafe watches that system's heartbeats, "
                f"and the station is system {station_sysid}"
            )
        if has_fence and v("FENCE_ENABLE") == 0:
            out.append(
                "FENCE_ENABLE = 0: the mission's geofence is kept by the station alone; the "
                "vehicle's own fence is off"
            )
        accel = v("WPNAV_ACCEL")
        if accel is not None and accel / 100.0 < u_max:
            out.append(
                f"WPNAV_ACCEL = {accel / 100.0:g} m/s² is below ū = {u_max:g} m/s²: ArduCopter "
                "shapes GUIDED velocity targets to it, so the vehicle lags the planned inputs"
            )
        speed = v("WPNAV_SPEED")
        if speed is not None and speed / 100.0 < v_max:
            out.append(
                f"WPNAV_SPEED = {speed / 100.0:g} m/s is below v̄ = {v_max:g} m/s: ArduCopter "
                "caps its position corrections to it"
            )
        jerk = v("PSC_JERK_XY")
        if jerk is not None and jerk > 0.0 and u_max / jerk > t_s:
            lag = u_max / jerk
            out.append(
                f"PSC_JERK_XY = {jerk:g} m/s³: changing the acceleration by ū = {u_max:g} m/s² "
                f"takes {lag:.2g} s = {lag / t_s:.2g} control periods, where the controller's "
                "model has the input act within one"
            )
        angle = v("ANGLE_MAX")
        if angle is not None and lean_accel(angle / 100.0) < u_max:
            out.append(
                f"ANGLE_MAX = {angle / 100.0:g}° allows {lean_accel(angle / 100.0):.2g} m/s² "
                f"horizontally, below ū = {u_max:g} m/s²"
            )
    elif autopilot == "px4":
        action = v("COM_OBL_RC_ACT")
        if action is not None:
            name = _PX4_OBL.get(int(action), "?")
            if int(action) in (0, 1, 2):
                out.append(
                    f"COM_OBL_RC_ACT = {action:g} ({name}): when the setpoints stop for "
                    "COM_OF_LOSS_T the vehicle goes to a pilot's mode (PX4 SITL without RC "
                    "was seen descending in it); Land (4) or Hold (5) says what it does"
                )
            elif int(action) == 3:
                out.append(
                    "COM_OBL_RC_ACT = 3 (Return): when the setpoints stop the vehicle flies "
                    "to its own home, across the flock; Land (4) or Hold (5) keeps it where it is"
                )
            elif int(action) in (6, 7):
                out.append(
                    f"COM_OBL_RC_ACT = {action:g} ({name}): when the setpoints stop for "
                    "COM_OF_LOSS_T the motors stop in the air"
                )
        speed = v("MPC_XY_VEL_MAX")
        if speed is not None and speed < v_max:
            out.append(
                f"MPC_XY_VEL_MAX = {speed:g} m/s is below v̄ = {v_max:g} m/s: PX4 caps every "
                "velocity setpoint to it"
            )
        tilt = v("MPC_TILTMAX_AIR")
        if tilt is not None and lean_accel(tilt) < u_max:
            out.append(
                f"MPC_TILTMAX_AIR = {tilt:g}° allows {lean_accel(tilt):.2g} m/s² horizontally, "
                f"below ū = {u_max:g} m/s²"
            )
        if has_fence and v("GF_MAX_HOR_DIST") == 0 and v("GF_MAX_VER_DIST") == 0:
            out.append(
                "GF_MAX_HOR_DIST = GF_MAX_VER_DIST = 0: the mission's geofence is kept by the "
                "station alone; the vehicle's own fence is off"
            )
    return tuple(out)


# ---- one vehicle's report -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PreflightReport:
    """What pre-arm found out about one vehicle's autopilot.

    Attributes:
        vehicle_id: The vehicle.
        autopilot: ``"ardupilot"`` or ``"px4"``.
        values: Parameter name -> value as read (read-only).
        missing: Parameters asked for and not read.
        problems: Rules of the mission the vehicle breaks (pre-arm refuses it).
        warnings: Where its parameters contradict the flock.
        error: Why nothing could be read, or None.
        signing: What installing the signing key showed, or None.
    """

    vehicle_id: str
    autopilot: str
    values: Mapping[str, float]
    missing: tuple[str, ...] = ()
    problems: tuple[ParameterProblem, ...] = ()
    warnings: tuple[str, ...] = ()
    error: str | None = None
    signing: SigningSetup | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))

    def shown_values(self) -> str:
        """Every value read, for reading: ``"FS_GCS_ENABLE 0 (off), GUID_TIMEOUT 3 s"``."""
        return ", ".join(
            f"{name} {show_value(self.autopilot, name, value)}"
            for name, value in self.values.items()
        )

    def as_payload(self) -> dict[str, object]:
        """The report as a JSON-ready log record (``/station/preflight``)."""
        signing = self.signing
        return {
            "vehicle": self.vehicle_id,
            "autopilot": self.autopilot,
            "parameters": dict(self.values),
            "missing": list(self.missing),
            "problems": [p.message for p in self.problems],
            "warnings": list(self.warnings),
            "error": self.error,
            "signing": None
            if signing is None
            else {
                "confirmed_after_s": signing.confirmed_after_s,
                "setup_messages": signing.setup_messages,
                "unsigned_accepted": signing.unsigned_accepted,
            },
        }


def preflight_report(
    vehicle_id: str,
    autopilot: str,
    values: Mapping[str, float],
    requested: Sequence[str],
    rules: Sequence[ParameterRule],
    flock: FlockParams,
    *,
    has_fence: bool,
    timeout_s: float,
    signing: SigningSetup | None = None,
    error: str | None = None,
) -> PreflightReport:
    """Judge what was read from one vehicle (pure).

    Args:
        vehicle_id: The vehicle.
        autopilot: Its autopilot.
        values: What was read (name -> value), in the order asked.
        requested: The names that were asked for.
        rules: The mission's rules for this autopilot.
        flock: The mission's flock parameters.
        has_fence: Whether the mission has a geofence.
        timeout_s: How long the reading waited (for the messages).
        signing: What installing the key showed, if it was installed.
        error: Why the reading failed, if it did.
    """
    ordered = {name: values[name] for name in requested if name in values}
    missing = tuple(name for name in requested if name not in values)
    reason = (
        f"could not be read ({error})"
        if error is not None
        else f"was not read (no PARAM_VALUE within {timeout_s:g} s: no such parameter?)"
    )
    return PreflightReport(
        vehicle_id=vehicle_id,
        autopilot=autopilot,
        values=ordered,
        missing=missing,
        problems=check_parameters(vehicle_id, autopilot, ordered, rules, unread_reason=reason),
        warnings=flock_warnings(autopilot, ordered, flock, has_fence=has_fence),
        error=error,
        signing=signing,
    )


@runtime_checkable
class PreflightSource(Protocol):
    """A bridge that can read autopilot parameters (a MAVLink bridge)."""

    def read_parameters(self, names: Sequence[str], timeout_s: float) -> dict[str, float]:
        """Name -> value of the parameters read within ``timeout_s``."""
        ...

    @property
    def signing_setup(self) -> SigningSetup | None:
        """What installing the signing key showed (None: not installed by this bridge)."""
        ...


def read_report(
    vehicle_id: str,
    autopilot: str,
    source: PreflightSource,
    requirements: ParameterRequirements,
    flock: FlockParams,
    *,
    has_fence: bool,
) -> PreflightReport:
    """Read one vehicle's parameters and judge them; a failed read is a report too.

    Blocks for at most ``requirements.read_timeout_s`` (plus the bridge's margin).
    """
    rules = requirements.for_autopilot(autopilot)
    names = parameters_to_read(autopilot, rules)
    timeout = requirements.read_timeout_s
    error = None
    try:
        values = source.read_parameters(names, timeout)
    except BridgeError as e:
        values, error = {}, e.reason
    return preflight_report(
        vehicle_id,
        autopilot,
        values,
        names,
        rules,
        flock,
        has_fence=has_fence,
        timeout_s=timeout,
        signing=source.signing_setup,
        error=error,
    )


def report_lines(reports: Sequence[PreflightReport]) -> list[str]:
    """Progress lines for the operator: vehicles whose values agree share one line, and
    each warning is said once with the vehicles it concerns."""
    lines: list[str] = []
    groups: dict[tuple[str, str, tuple[str, ...]], list[str]] = {}
    for r in reports:
        if r.error is not None:
            lines.append(f"{r.vehicle_id}: parameters could not be read: {r.error}")
            continue
        groups.setdefault((r.autopilot, r.shown_values(), r.missing), []).append(r.vehicle_id)
    for (autopilot, shown, missing), vehicles in groups.items():
        line = f"{', '.join(vehicles)} ({autopilot}) parameters: {shown or 'none read'}"
        if missing:
            line += f"; not read: {', '.join(missing)}"
        lines.append(line)
    warned: dict[str, list[str]] = {}
    for r in reports:
        for text in r.warnings:
            warned.setdefault(text, []).append(r.vehicle_id)
    lines += [f"warning: {', '.join(vs)}: {text}" for text, vs in warned.items()]
    for r in reports:
        if r.signing is not None:
            line = (
                f"{r.vehicle_id}: signing key installed (the vehicle signed "
                f"{r.signing.confirmed_after_s:.2f} s after SETUP_SIGNING)"
            )
            if r.signing.unsigned_accepted:
                line += (
                    "; warning: this link still obeys unsigned commands (ArduPilot's first "
                    "MAVLink channel, SERIAL0 / USB, always does): signing guards its other "
                    "links only"
                )
            lines.append(line)
    return lines


__all__ = [
    "REPORTED_PARAMETERS",
    "ParameterProblem",
    "ParameterRequirements",
    "ParameterRule",
    "PreflightReport",
    "PreflightSource",
    "check_parameters",
    "flock_warnings",
    "parameters_to_read",
    "parse_parameter_items",
    "preflight_report",
    "read_report",
    "report_lines",
    "show_value",
]
