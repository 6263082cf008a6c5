"""The bridge kinds a mission may name, in one registry.

Each kind says what the mission loader checks of a vehicle of it (its address, whether
it needs a sysid, the autopilots it may run), the facts of its vehicles that the station
plans with (their response delay and where in a step their velocity target lies), and
how to build its bridge. A new kind of vehicle is one new package under ``bridges/`` and
one :func:`register` call here; the loader (``groundstation.missions``) and the flight's
assembly (``groundstation.runtime.compose``) ask the registry and name no kind.

The builders import their package only when called, so loading a mission imports
neither pymavlink nor cflib.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from bridges.base import VehicleBridge
from groundstation.geodesy import GeodeticPoint

__all__ = [
    "BRIDGE_KINDS",
    "BridgeKind",
    "BridgeSettings",
    "autopilots",
    "bridge_kind",
    "register",
]


@dataclass(frozen=True, slots=True)
class BridgeSettings:
    """What a bridge is built with, from the mission (``runtime.compose``).

    Attributes:
        vehicle_id: The mission's id of the vehicle.
        address: Its address (a MAVLink connection string, a Crazyflie URI, ...).
        sysid: Its MAVLink system id (a kind without one ignores it).
        autopilot: The autopilot it runs (a kind without a choice ignores it).
        setpoint_rate_hz: Rate at which the bridge repeats the last setpoint.
        link_timeout_s: Silence after which the link is down.
        clock: Monotonic clock, s.
        signing_key: MAVLink 2 signing key, or None.
        install_signing: Install the key on the vehicle before signing.
        world_origin: The world origin, where the mission fixes it before connecting.
        share_origin: Give the vehicle the world origin as its EKF origin.
    """

    vehicle_id: str
    address: str
    sysid: int
    autopilot: str
    setpoint_rate_hz: float
    link_timeout_s: float
    clock: Callable[[], float] = time.monotonic
    signing_key: bytes | None = None
    install_signing: bool = False
    world_origin: GeodeticPoint | None = None
    share_origin: bool = False


@dataclass(frozen=True, slots=True)
class BridgeKind:
    """One kind of vehicle link.

    Attributes:
        name: The mission's ``bridge = "..."``.
        builder: ``"module:function"`` taking :class:`BridgeSettings` and returning the
            bridge (imported when first called).
        autopilots: The autopilots a vehicle of this kind may name (its ``autopilot``
            key); empty for a kind with one firmware.
        sysid_required: Whether a vehicle must give its ``sysid``.
        address_schemes: The address prefixes accepted; empty for any address.
        address_hint: What the loader says when an address has none of them.
        geodetic: Whether its vehicles report about a geodetic EKF origin (one may then
            anchor the world frame, ``[world] anchor``).
        response_delay_s: Default dead time between a setpoint's sending and its
            effect, by autopilot (``""`` for a kind without a choice).
        velocity_lead: Where in a control step a flock setpoint's velocity target lies,
            by autopilot (``runtime.cycle``'s ``ControlCycle.flock_setpoint``).
    """

    name: str
    builder: str
    autopilots: tuple[str, ...] = ()
    sysid_required: bool = False
    address_schemes: tuple[str, ...] = ()
    address_hint: str = ""
    geodetic: bool = False
    response_delay_s: Mapping[str, float] = field(default_factory=lambda: {"": 0.0})
    velocity_lead: Mapping[str, float] = field(default_factory=lambda: {"": 0.5})

    def delay_for(self, autopilot: str) -> float:
        """The default response delay of a vehicle of this kind running ``autopilot``."""
        return self.response_delay_s.get(autopilot, self.response_delay_s.get("", 0.0))

    def lead_for(self, autopilot: str) -> float:
        """The velocity lead of a vehicle of this kind running ``autopilot``."""
        return self.velocity_lead.get(autopilot, self.velocity_lead.get("", 0.5))

    def address_ok(self, address: str) -> bool:
        """Whether ``address`` has one of the accepted prefixes (any, with none)."""
        return not self.address_schemes or address.startswith(self.address_schemes)

    def build(self, settings: BridgeSettings) -> VehicleBridge:
        """The bridge of one vehicle (not connected)."""
        module, _, function = self.builder.partition(":")
        make: Callable[[BridgeSettings], VehicleBridge] = getattr(
            importlib.import_module(module), function
        )
        return make(settings)


BRIDGE_KINDS: dict[str, BridgeKind] = {}
"""Every registered kind, by name (in registration order)."""


def register(kind: BridgeKind) -> BridgeKind:
    """Add a bridge kind (its name must be new)."""
    if kind.name in BRIDGE_KINDS:
        raise ValueError(f"bridge kind {kind.name!r} is already registered")
    BRIDGE_KINDS[kind.name] = kind
    return kind


def bridge_kind(name: str) -> BridgeKind:
    """The registered kind ``name``.

    Raises:
        KeyError: No kind of that name (its message lists the known ones).
    """
    try:
        return BRIDGE_KINDS[name]
    except KeyError:
        raise KeyError(f"no bridge kind {name!r} (known: {', '.join(BRIDGE_KINDS)})") from None


register(
    BridgeKind(
        name="mavlink",
        builder="bridges.mavlink.bridge:build_bridge",
        autopilots=("ardupilot", "px4"),
        sysid_required=True,
        geodetic=True,
        # docs/autopilots.md: ArduCopter 4.7 SITL in GUIDED acts 0.21 s after a setpoint,
        # PX4 1.16 SIH with none measured.
        response_delay_s={"ardupilot": 0.2, "px4": 0.0},
        # Half-way for a loop that follows the feed-forward (ArduCopter); one step for
        # PX4, whose loop follows it at about 84 % (docs/autopilots.md, "With the delay
        # compensated").
        velocity_lead={"ardupilot": 0.5, "px4": 1.0},
    )
)
register(
    BridgeKind(
        name="crazyflie",
        builder="bridges.crazyflie.bridge:build_bridge",
        address_schemes=("radio://", "udp://", "usb://"),
        address_hint="a Crazyflie needs a radio://, udp:// or usb:// URI",
        response_delay_s={"": 0.0},  # its commander is taken to act at once
        velocity_lead={"": 0.5},
    )
)


def autopilots() -> tuple[str, ...]:
    """Every autopilot some registered kind runs (for ``[parameters.<autopilot>]``)."""
    out: list[str] = []
    for kind in BRIDGE_KINDS.values():
        out += [a for a in kind.autopilots if a not in out]
    return tuple(out)
