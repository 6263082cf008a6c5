"""Flight modes: the station's :class:`FlightMode` to and from autopilot custom modes.

Pure tables and functions, no I/O.

ArduCopter puts its mode number in ``HEARTBEAT.custom_mode`` and takes it in
``MAV_CMD_DO_SET_MODE`` (176) as param2 with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.
The station's ``HOLD`` is ArduCopter **BRAKE** (17): it stops at once and holds position
without pilot input (LOITER would follow the RC sticks, POSHOLD needs them too); reading
back, BRAKE, LOITER and POSHOLD all count as ``HOLD``.

PX4 packs ``custom_mode`` as ``union px4_custom_mode { uint16 reserved; uint8 main_mode;
uint8 sub_mode; }`` (little-endian: main mode in bits 16-23, sub mode in bits 24-31) and
takes param2 = main mode, param3 = sub mode in DO_SET_MODE. ``GUIDED`` is OFFBOARD (main
6), ``HOLD`` is AUTO.LOITER (main 4, sub 3), ``LAND`` is AUTO.LAND (main 4, sub 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from bridges.base import FlightMode

Autopilot = Literal["ardupilot", "px4"]

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

ARDUCOPTER_MODE_NAMES: dict[int, str] = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
    28: "TURTLE",
}
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LAND = 9
ARDUCOPTER_BRAKE = 17
_ARDUCOPTER_STATION_MODE = {
    ARDUCOPTER_GUIDED: FlightMode.GUIDED,
    ARDUCOPTER_LAND: FlightMode.LAND,
    ARDUCOPTER_BRAKE: FlightMode.HOLD,
    5: FlightMode.HOLD,  # LOITER
    16: FlightMode.HOLD,  # POSHOLD
}

PX4_MAIN_MODE_NAMES: dict[int, str] = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "TERMINATION",
}
PX4_AUTO_SUB_MODE_NAMES: dict[int, str] = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
    10: "VTOL_TAKEOFF",
}
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_TAKEOFF = 2
PX4_SUB_LOITER = 3
PX4_SUB_LAND = 6
PX4_SUB_PRECLAND = 9


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """``HEARTBEAT.custom_mode`` of a PX4 main/sub mode pair."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def px4_split(custom_mode: int) -> tuple[int, int]:
    """(main mode, sub mode) of a PX4 ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def decode_mode(autopilot: Autopilot, custom_mode: int) -> tuple[FlightMode, str]:
    """The station's mode and the autopilot's own name for a ``HEARTBEAT.custom_mode``."""
    if autopilot == "ardupilot":
        name = ARDUCOPTER_MODE_NAMES.get(custom_mode, f"MODE_{custom_mode}")
        return _ARDUCOPTER_STATION_MODE.get(custom_mode, FlightMode.OTHER), name
    main, sub = px4_split(custom_mode)
    main_name = PX4_MAIN_MODE_NAMES.get(main, f"MAIN_{main}")
    if main == PX4_MAIN_OFFBOARD:
        return FlightMode.GUIDED, main_name
    if main == PX4_MAIN_AUTO:
        name = f"AUTO.{PX4_AUTO_SUB_MODE_NAMES.get(sub, f'SUB_{sub}')}"
        if sub == PX4_SUB_LOITER:
            return FlightMode.HOLD, name
        if sub in (PX4_SUB_LAND, PX4_SUB_PRECLAND):
            return FlightMode.LAND, name
        return FlightMode.OTHER, name
    return FlightMode.OTHER, main_name


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """How to ask an autopilot for a mode, and how to recognise it in a heartbeat.

    Attributes:
        param1: DO_SET_MODE param1 (base mode flags).
        param2: DO_SET_MODE param2 (ArduPilot mode number, PX4 main mode).
        param3: DO_SET_MODE param3 (PX4 sub mode; 0 for ArduPilot).
        custom_mode: The ``HEARTBEAT.custom_mode`` that shows the mode is in effect.
        name: The autopilot's name of the mode.
    """

    param1: float
    param2: float
    param3: float
    custom_mode: int
    name: str

    def matches(self, autopilot: Autopilot, custom_mode: int) -> bool:
        """Whether a heartbeat's ``custom_mode`` shows this mode."""
        if autopilot == "ardupilot":
            return custom_mode == self.custom_mode
        want_main, want_sub = px4_split(self.custom_mode)
        main, sub = px4_split(custom_mode)
        # OFFBOARD has no sub mode: PX4 leaves whatever byte it likes there.
        return main == want_main and (want_main != PX4_MAIN_AUTO or sub == want_sub)


def mode_request(autopilot: Autopilot, mode: FlightMode) -> ModeRequest:
    """The DO_SET_MODE parameters for ``mode``.

    Raises:
        ValueError: For ``FlightMode.OTHER`` (not a mode one can ask for).
    """
    flag = float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == "ardupilot":
        number = {
            FlightMode.GUIDED: ARDUCOPTER_GUIDED,
            FlightMode.HOLD: ARDUCOPTER_BRAKE,
            FlightMode.LAND: ARDUCOPTER_LAND,
        }.get(mode)
        if number is None:
            raise ValueError(f"cannot request flight mode {mode.name}")
        return ModeRequest(flag, float(number), 0.0, number, ARDUCOPTER_MODE_NAMES[number])
    pair = {
        FlightMode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
        FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_LOITER),
        FlightMode.LAND: (PX4_MAIN_AUTO, PX4_SUB_LAND),
    }.get(mode)
    if pair is None:
        raise ValueError(f"cannot request flight mode {mode.name}")
    main, sub = pair
    custom = px4_custom_mode(main, sub)
    return ModeRequest(flag, float(main), float(sub), custom, decode_mode("px4", custom)[1])


__all__ = [
    "ARDUCOPTER_MODE_NAMES",
    "Autopilot",
    "ModeRequest",
    "decode_mode",
    "mode_request",
    "px4_custom_mode",
    "px4_split",
]
