"""Mission files: a strict TOML loader into a frozen :class:`Mission`.

A mission names the vehicles and how to reach them, the controller, the limits, the
geofence and the interlock actions, and the sequence to fly. Every key is checked
before anything connects: an unknown key, a wrong type, a missing vehicle address or
a fence that does not contain the start positions is a
:class:`~groundstation.errors.ConfigError` naming the file and the dotted key::

    [mission]        name (str), pose_source ("mavlink"), setpoint_rate_hz (>= 10),
                     connect_timeout_s, ready_timeout_s, command_timeout_s,
                     altitude_gain (1/s, vertical hold), controller_processes
                     (0: one per CPU), cost_gap_every (cycles; 0: off),
                     uncontrolled_margin_m (added to r_n around vehicles not steered)
    [flock]          FlockParams by name (dim must be 2: the flock flies in the
                     horizontal plane at the takeoff altitude); sample_time_s is the
                     control period
    [admm]           AdmmParams by name
    [limits]         max_climb_mps, max_descent_mps, max_vertical_accel_mps2
                     (horizontal limits are flock.max_speed_mps / max_accel_mps2)
    [reference]      position_m, velocity_mps, waypoints_m = [[x, y], ...] (optional)
    [[obstacles]]    position_m, velocity_mps (default 0), radius_m (default r_obs_m)
    [geofence]       min_m + max_m (a box) or polygon_m = [[x, y], ...];
                     altitude_min_m, altitude_max_m
    [interlocks]     InterlockConfig fields; [interlocks.actions] kind = "hold" | ...
    [signing]        key_hex (64 hex digits) or key_file (a file of 32 bytes or hex);
                     install (bool, default false: the station sends the key to each
                     vehicle with SETUP_SIGNING on connect, over a link you trust)
    [parameters]     timeout_s (pre-arm's wait for each vehicle's parameters);
                     [parameters.ardupilot] / [parameters.px4]: NAME = value,
                     NAME = { one_of = [...] } or NAME = { min = ..., max = ... }
                     (either bound alone): pre-arm refuses a vehicle that differs
    [world]          origin_lla = [lat_deg, lon_deg, alt_amsl_m] or anchor = "v1";
                     share_origin (bool, default true), start_tolerance_m (default 1)
    [[vehicles]]     id, address (pymavlink connection string), sysid, start_m,
                     bridge ("mavlink"), autopilot ("ardupilot" | "px4"),
                     response_delay_s (default by bridge kind and autopilot, bridges/kinds.py)
    [[sequence]]     action = connect | prearm | arm | takeoff (altitude_m) |
                     flock (duration_s) | land; default: all six in that order

Positions are world ENU metres; ``start_m`` is where each vehicle stands before takeoff.

The world frame ([world])
-------------------------
Every autopilot reports its position about its own EKF origin (ArduCopter sets it from its
own GPS some 19 s after boot, PX4 at its home); the station flies them all in one world
frame, ENU about a geodetic *world origin*, which the mission names in one of two ways:

* ``origin_lla = [lat, lon, alt_amsl]``: the world origin itself (WGS-84 degrees, metres
  above mean sea level). Each vehicle then stands wherever it is: pre-arm checks that it is
  within ``start_tolerance_m`` of its ``start_m``.
* ``anchor = "v1"``: the world origin is placed so that vehicle v1's EKF origin lies at
  v1's ``start_m`` (z = 0 at its origin's altitude); the station learns it from v1 when
  the flight begins. This is the default (with the first MAVLink vehicle) when the
  mission names no ``origin_lla``, so a mission written without [world] flies as before.

``share_origin`` (default true) lets a bridge give a vehicle that has no EKF origin yet
the world's (SET_GPS_GLOBAL_ORIGIN, e.g. a vehicle without GPS); a vehicle that already
has an origin keeps it (the bridge converts from it). With ``pose_source = "mocap"`` the
world frame is the mocap frame: poses come from mocap, an anchor is refused, and
``origin_lla`` (or :data:`~groundstation.geodesy.DEFAULT_WORLD_ORIGIN`) is only the origin
given to the vehicles that need one.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bridges.base import FloatArray
from bridges.kinds import BRIDGE_KINDS, autopilots, bridge_kind
from groundstation.config import (
    TomlParser,
    dataclass_values,
    kind_of,
    parse_admm_params,
    parse_flock_params,
    parse_toml,
    read_toml,
)
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import Obstacle, Reference, frozen_array
from groundstation.errors import ConfigError
from groundstation.geodesy import GeodesyError, GeodeticPoint
from groundstation.safety.choke import VehicleLimits
from groundstation.safety.fence import Geofence
from groundstation.safety.monitors import KINDS, Action, InterlockConfig
from groundstation.safety.preflight import PARAMETER_NAME, ParameterRequirements, ParameterRule

ACTIONS = ("connect", "prearm", "arm", "takeoff", "flock", "land")
AUTOPILOTS = autopilots()
POSE_SOURCES = ("mavlink", "mocap")
MOCAP_SYSTEMS = ("sim", "vicon", "optitrack", "qualisys", "vrpn", "mock")

_TOP = (
    "mission",
    "flock",
    "admm",
    "limits",
    "reference",
    "obstacles",
    "geofence",
    "interlocks",
    "signing",
    "parameters",
    "mocap",
    "world",
    "vehicles",
    "sequence",
)
_VEHICLE_KEYS = (
    "id",
    "address",
    "sysid",
    "start_m",
    "bridge",
    "autopilot",
    "body",
    "response_delay_s",
)
_MOCAP_KEYS = (
    "system",
    "address",
    "rate_hz",
    "dropout_timeout_s",
    "max_latency_s",
    "rotation_yaw_deg",
    "translation_m",
    "forward_to_vehicles",
)
_STEP_KEYS = ("action", "altitude_m", "duration_s")
_REFERENCE_KEYS = ("position_m", "velocity_mps", "waypoints_m")
_FENCE_KEYS = ("min_m", "max_m", "polygon_m", "altitude_min_m", "altitude_max_m")
_SIGNING_KEYS = ("key_hex", "key_file", "install")
_PARAMETERS_KEYS = ("timeout_s", *AUTOPILOTS)
_RULE_KEYS = ("min", "max", "one_of")
_WORLD_KEYS = ("origin_lla", "anchor", "share_origin", "start_tolerance_m")
DEFAULT_START_TOLERANCE_M = 1.0
"""Pre-arm's default horizontal tolerance between a vehicle's world position and its
start_m (m): GPS-based EKF origins of vehicles side by side agree to a few decimetres."""
_ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")


@dataclass(frozen=True, slots=True)
class MissionSettings:
    """The [mission] table.

    Attributes:
        name: Short name, used in logs.
        pose_source: Where poses come from (``"mavlink"``: the vehicles' telemetry).
        setpoint_rate_hz: Rate at which bridges re-send the latest setpoint.
        connect_timeout_s: Per vehicle, until its first heartbeat.
        ready_timeout_s: Per vehicle, until it lacks nothing (estimator, GPS, origin,
            pose). The default allows a real cold start with margin: ArduCopter 4.7
            SITL needs about 41 s to an EKF on GPS (PX4 SITL about 3 s).
        command_timeout_s: Per command (mode, arm, takeoff) including retries.
        altitude_gain: Vertical velocity per metre of altitude error (1/s).
        takeoff_tolerance_m: A vehicle has taken off when this close to the altitude.
        controller_processes: Processes that run the controller workers, the station's
            included (vehicle i in process i mod this); 0: one per CPU the station may
            use, at most one per vehicle (:mod:`groundstation.runtime.shards`).
        cost_gap_every: While flocking, every this many control cycles, solve
            centralized MPC for the same step in a background process and report the
            cost gap of DMPC's plans to it (:mod:`groundstation.runtime.gap`); 0: off.
        uncontrolled_margin_m: Vehicles the station does not steer (lost, braking,
            landing, out of GUIDED) are obstacles of radius r_n plus this. The others
            keep clear of an obstacle alone, and a real vehicle's velocity loop carries
            it a little inside a constraint the controller holds exactly: 4 cm measured
            on ArduCopter 4.7 SITL sliding along a hovering lost vehicle
            (docs/autopilots.md).
    """

    name: str = "mission"
    pose_source: str = "mavlink"
    setpoint_rate_hz: float = 20.0
    connect_timeout_s: float = 10.0
    ready_timeout_s: float = 90.0
    command_timeout_s: float = 5.0
    altitude_gain: float = 1.0
    takeoff_tolerance_m: float = 0.15
    controller_processes: int = 0
    cost_gap_every: int = 10
    uncontrolled_margin_m: float = 0.1


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    """One vehicle of the mission.

    Attributes:
        vehicle_id: The mission's name of it (unique).
        address: Connection string of its bridge, e.g. ``udpout:127.0.0.1:14560``.
        sysid: Its MAVLink system id.
        start_enu_m: (2,) where it stands before takeoff (world xy).
        bridge: Bridge kind (``"mavlink"`` or ``"crazyflie"``; for a Crazyflie the
            address is its cflib URI, ``radio://...`` or ``udp://host:port``).
        autopilot: ``"ardupilot"`` or ``"px4"``.
        body: Its rigid-body name in the mocap system (default: its id).
        response_delay_s: Its dead time from a setpoint's sending to its effect; the
            station plans from the state it will be in by then
            (:mod:`groundstation.runtime.delay`). Default: its bridge kind's for its
            autopilot (``bridges.kinds``: ArduCopter 0.2 s, PX4 and a Crazyflie 0).
    """

    vehicle_id: str
    address: str
    sysid: int
    start_enu_m: FloatArray
    bridge: str = "mavlink"
    autopilot: str = "ardupilot"
    body: str = ""
    response_delay_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_enu_m", frozen_array(self.start_enu_m, shape=(2,)))
        if not (math.isfinite(self.response_delay_s) and 0.0 <= self.response_delay_s <= 1.0):
            raise ValueError(f"response_delay_s must be in [0, 1] s, got {self.response_delay_s}")


def velocity_lead(vehicle: VehicleSpec) -> float:
    """How far into a control step the velocity target of the vehicle's flock setpoints
    lies: its bridge kind's for its autopilot (``bridges.kinds``; half-way for a loop
    that follows the feed-forward, ArduCopter and a Crazyflie; one step for PX4)."""
    return bridge_kind(vehicle.bridge).lead_for(vehicle.autopilot)


@dataclass(frozen=True, slots=True)
class MocapSettings:
    """The [mocap] table: where poses come from when ``pose_source = "mocap"``.

    Attributes:
        system: ``"sim"`` (the simulated stream of :mod:`sim.mocap`) or a type of the
            ``motioncapture`` library (vicon, optitrack, qualisys, vrpn, mock).
        address: ``host:port`` of the stream (``sim``) or the mocap host.
        rate_hz: Nominal frame rate.
        dropout_timeout_s: A body not seen for this long has dropped out.
        max_latency_s: Capture-to-receive latency above which a warning is raised.
        rotation_yaw_deg: World-from-mocap rotation about z.
        translation_m: (3,) the mocap origin in the world, m.
        forward_to_vehicles: Send the poses to the vehicles' estimators (Crazyflie
            extpos, MAVLink VISION_POSITION_ESTIMATE).
    """

    system: str
    address: str
    rate_hz: float = 100.0
    dropout_timeout_s: float = 0.1
    max_latency_s: float = 0.03
    rotation_yaw_deg: float = 0.0
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    forward_to_vehicles: bool = True


@dataclass(frozen=True, slots=True)
class WorldSettings:
    """The [world] table: what the world frame is (see the module docstring).

    Attributes:
        origin: The world origin, or None when an anchor vehicle defines it.
        anchor: The vehicle whose EKF origin lies at its ``start_m``, or None when
            ``origin`` is given (or there is no MAVLink vehicle). The loader fills in the
            default: the first MAVLink vehicle when the mission names no origin.
        share_origin: Give vehicles without an EKF origin the world's
            (SET_GPS_GLOBAL_ORIGIN).
        start_tolerance_m: Pre-arm refuses a vehicle whose world position is farther
            than this from its ``start_m`` horizontally, m.
    """

    origin: GeodeticPoint | None = None
    anchor: str | None = None
    share_origin: bool = True
    start_tolerance_m: float = DEFAULT_START_TOLERANCE_M


@dataclass(frozen=True, slots=True)
class TrackedObstacle:
    """A mission obstacle whose position the mocap system measures.

    Attributes:
        index: Its index in :attr:`Mission.obstacles` (what it is until it is seen).
        body: Its rigid-body name.
    """

    index: int
    body: str


@dataclass(frozen=True, slots=True)
class Step:
    """One entry of the mission sequence.

    Attributes:
        action: One of :data:`ACTIONS`.
        altitude_m: Takeoff altitude above the ground (``takeoff`` only).
        duration_s: How long to flock (``flock`` only).
    """

    action: str
    altitude_m: float | None = None
    duration_s: float | None = None


@dataclass(frozen=True, slots=True)
class ReferencePlan:
    """The flock's reference x_r over time: constant velocity, or along waypoints.

    Without waypoints the reference moves at ``velocity_mps`` for ever. With
    waypoints it goes from ``position_m`` through each waypoint in turn at the speed
    ||velocity_mps|| and stops at the last one.

    Attributes:
        position_m: (2,) reference position when flocking starts.
        velocity_mps: (2,) reference velocity (its norm is the speed along waypoints).
        waypoints_m: (k, 2) waypoints, k >= 0.
    """

    position_m: FloatArray
    velocity_mps: FloatArray
    waypoints_m: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", frozen_array(self.position_m, shape=(2,)))
        object.__setattr__(self, "velocity_mps", frozen_array(self.velocity_mps, shape=(2,)))
        wp = np.asarray(self.waypoints_m, dtype=float).reshape(-1, 2)
        object.__setattr__(self, "waypoints_m", frozen_array(wp))

    def at(self, t_s: float) -> Reference:
        """x_r at ``t_s`` seconds after flocking started."""
        t = max(0.0, float(t_s))
        if self.waypoints_m.shape[0] == 0:
            return Reference(self.position_m + t * self.velocity_mps, self.velocity_mps)
        speed = float(np.linalg.norm(self.velocity_mps))
        here = self.position_m
        travel = speed * t
        for wp in self.waypoints_m:
            leg = wp - here
            length = float(np.linalg.norm(leg))
            if length > 0.0 and travel < length:
                direction = leg / length
                return Reference(here + travel * direction, speed * direction)
            travel -= length
            here = wp
        return Reference(here, np.zeros(2))


@dataclass(frozen=True, slots=True)
class Mission:
    """A complete, validated mission.

    Attributes:
        settings: The [mission] table.
        flock: Controller model, limits and radii (dim 2, T_s = control period).
        admm: Consensus-ADMM settings.
        limits: Per-vehicle setpoint limits of the safety choke point.
        reference: The reference plan of the flock.
        obstacles: Obstacles at the start of flocking.
        fence: Geofence, or None.
        interlocks: Thresholds and actions of the safety monitors.
        vehicles: The vehicles, in order (index = controller index).
        sequence: What to do, in order.
        signing_key: 32-byte MAVLink 2 signing key, or None.
        source: The file it came from.
        world: The [world] table: the world origin or the anchor vehicle.
        signing_install: The station installs ``signing_key`` on every MAVLink vehicle
            when it connects (SETUP_SIGNING), instead of expecting it there.
        parameters: The autopilot parameters pre-arm requires, per autopilot.
    """

    settings: MissionSettings
    flock: FlockParams
    admm: AdmmParams
    limits: VehicleLimits
    reference: ReferencePlan
    obstacles: tuple[Obstacle, ...]
    fence: Geofence | None
    interlocks: InterlockConfig
    vehicles: tuple[VehicleSpec, ...]
    sequence: tuple[Step, ...]
    signing_key: bytes | None = field(default=None, repr=False)
    source: str = "<mission>"
    mocap: MocapSettings | None = None
    tracked_obstacles: tuple[TrackedObstacle, ...] = ()
    world: WorldSettings = field(default_factory=WorldSettings)
    signing_install: bool = False
    parameters: ParameterRequirements = field(default_factory=ParameterRequirements)

    @property
    def takeoff_altitude_m(self) -> float:
        """Altitude of the (first) takeoff step; 1 m if there is none."""
        for step in self.sequence:
            if step.action == "takeoff" and step.altitude_m is not None:
                return step.altitude_m
        return 1.0


def load_mission(path: str | Path) -> Mission:
    """Load and validate a mission TOML file.

    Raises:
        ConfigError: The file, with the dotted key of the first offending value.
    """
    return mission_from_mapping(read_toml(path), str(path))


def builtin_missions() -> tuple[str, ...]:
    """Names of the missions shipped in ``groundstation/builtin_missions``, sorted."""
    folder = resources.files("groundstation").joinpath("builtin_missions")
    return tuple(
        sorted(
            entry.name.removesuffix(".toml")
            for entry in folder.iterdir()
            if entry.is_file() and entry.name.endswith(".toml")
        )
    )


def resolve_mission(name_or_path: str | Path) -> Mission:
    """A mission file, or a built-in mission by name (see :func:`builtin_missions`).

    Raises:
        ConfigError: Neither an existing file nor a built-in name.
    """
    path = Path(name_or_path)
    if path.is_file():
        return load_mission(path)
    name = str(name_or_path)
    if name in builtin_missions():
        entry = resources.files("groundstation").joinpath("builtin_missions", f"{name}.toml")
        return mission_from_mapping(
            parse_toml(entry.read_bytes(), f"<builtin:{name}>"), f"<builtin:{name}>"
        )
    raise ConfigError(
        name,
        "<file>",
        f"no such file and no built-in mission of that name ({', '.join(builtin_missions())})",
    )


def mission_from_mapping(data: Mapping[str, Any], source: str) -> Mission:
    """Validate a parsed mission (a TOML document as a mapping)."""
    p = TomlParser(source)
    root = p.table(dict(data), "")
    p.no_unknown(root, _TOP, "")
    settings = _settings(p, root.get("mission", {}))
    flock = parse_flock_params(p, root.get("flock", {}))
    if flock.dim != 2:
        raise p.fail("flock.dim", f"must be 2 (flocking in the horizontal plane), got {flock.dim}")
    admm = parse_admm_params(p, root.get("admm", {}))
    limits = _limits(p, root.get("limits", {}), flock)
    reference = _reference(p, root.get("reference", {}))
    obstacles, tracked = _obstacles(p, root.get("obstacles", []), flock)
    interlocks = _interlocks(p, root.get("interlocks", {}))
    # A late controller's vehicle flies on along its last plan until the interlock
    # trips and it stops. Near its end a plan may bring a pair to r_n still closing in
    # (separation (6) binds only up to H; the terminal law (7f) steers every vehicle to
    # the same reference): a stop begun there carries them below the floor.
    plan_s = 0.5 * flock.horizon * flock.sample_time_s
    if interlocks.controller_timeout_s > plan_s + 1e-9:
        raise p.fail(
            "interlocks.controller_timeout_s",
            f"{interlocks.controller_timeout_s:g} s is longer than half the plan a late "
            f"controller's vehicle flies meanwhile (H T_s / 2 = {plan_s:g} s)",
        )
    vehicles = _vehicle_specs(p, root.get("vehicles"), flock)
    fence = _fence(p, root["geofence"]) if "geofence" in root else None
    sequence = _sequence(p, root.get("sequence"))
    if fence is not None:
        _check_fence(p, fence, vehicles, sequence)
    signing, signing_install = (
        _signing(p, root["signing"], source) if "signing" in root else (None, False)
    )
    parameters = _parameters(p, root.get("parameters", {}))
    mocap = _mocap(p, root["mocap"]) if "mocap" in root else None
    if settings.pose_source == "mocap" and mocap is None:
        raise p.fail("mocap", 'missing: mission.pose_source = "mocap" needs a [mocap] table')
    if tracked and mocap is None:
        raise p.fail(f"obstacles[{tracked[0].index}].body", "needs a [mocap] table")
    bodies = [v.body for v in vehicles] + [t.body for t in tracked]
    if len(set(bodies)) != len(bodies):
        raise p.fail("obstacles", f"rigid-body names must be distinct, got {bodies}")
    world = _world(p, root.get("world", {}), vehicles, settings.pose_source)
    return Mission(
        settings=settings,
        flock=flock,
        admm=admm,
        limits=limits,
        reference=reference,
        obstacles=obstacles,
        fence=fence,
        interlocks=interlocks,
        vehicles=vehicles,
        sequence=sequence,
        signing_key=signing,
        source=source,
        mocap=mocap,
        tracked_obstacles=tracked,
        world=world,
        signing_install=signing_install,
        parameters=parameters,
    )


# --------------------------------------------------------------------------- tables

_SETTINGS_RULES = {
    "name": (lambda v: bool(_ID_PATTERN.match(v)), "must be 1-32 of A-Z a-z 0-9 _ . -"),
    "pose_source": (lambda v: v in POSE_SOURCES, f"must be one of {', '.join(POSE_SOURCES)}"),
    "setpoint_rate_hz": (lambda v: 10.0 <= v <= 200.0, "must be in [10, 200] Hz"),
    "connect_timeout_s": (lambda v: v > 0.0, "must be > 0"),
    "ready_timeout_s": (lambda v: v > 0.0, "must be > 0"),
    "command_timeout_s": (lambda v: v > 0.0, "must be > 0"),
    "altitude_gain": (lambda v: v > 0.0, "must be > 0"),
    "takeoff_tolerance_m": (lambda v: v > 0.0, "must be > 0"),
    "controller_processes": (lambda v: 0 <= v <= 64, "must be in [0, 64] (0: one per CPU)"),
    "cost_gap_every": (lambda v: v >= 0, "must be >= 0 (0: off)"),
    "uncontrolled_margin_m": (lambda v: 0.0 <= v <= 10.0, "must be in [0, 10] m"),
}


def _settings(p: TomlParser, raw: object) -> MissionSettings:
    return MissionSettings(**dataclass_values(p, raw, MissionSettings, "mission", _SETTINGS_RULES))


def _limits(p: TomlParser, raw: object, flock: FlockParams) -> VehicleLimits:
    table = p.table(raw, "limits")
    keys = ("max_climb_mps", "max_descent_mps", "max_vertical_accel_mps2")
    p.no_unknown(table, keys, "limits")
    values: dict[str, float] = {}
    for key in keys:
        if key in table:
            value = p.number(table[key], f"limits.{key}")
            if value <= 0.0:
                raise p.fail(f"limits.{key}", f"must be > 0, got {value:g}")
            values[key] = value
    return VehicleLimits(
        max_speed_mps=flock.max_speed_mps, max_accel_mps2=flock.max_accel_mps2, **values
    )


def _reference(p: TomlParser, raw: object) -> ReferencePlan:
    table = p.table(raw, "reference")
    p.no_unknown(table, _REFERENCE_KEYS, "reference")
    position = p.vector(p.required(table, "position_m", "reference"), 2, "reference.position_m")
    velocity = p.vector(p.required(table, "velocity_mps", "reference"), 2, "reference.velocity_mps")
    waypoints = np.zeros((0, 2))
    if "waypoints_m" in table:
        waypoints = p.matrix(table["waypoints_m"], 2, "reference.waypoints_m")
        if float(np.linalg.norm(velocity)) <= 0.0:
            raise p.fail(
                "reference.velocity_mps", "must be non-zero with waypoints (its norm is the speed)"
            )
    return ReferencePlan(position, velocity, waypoints)


def _obstacles(
    p: TomlParser, raw: object, flock: FlockParams
) -> tuple[tuple[Obstacle, ...], tuple[TrackedObstacle, ...]]:
    if not isinstance(raw, list):
        raise p.fail("obstacles", f"must be an array of tables ([[obstacles]]), got {kind_of(raw)}")
    out = []
    tracked = []
    for i, item in enumerate(raw):
        key = f"obstacles[{i}]"
        table = p.table(item, key)
        p.no_unknown(table, ("position_m", "velocity_mps", "radius_m", "body"), key)
        if "body" in table:
            tracked.append(TrackedObstacle(i, p.string(table["body"], f"{key}.body")))
        position = p.vector(p.required(table, "position_m", key), 2, f"{key}.position_m")
        velocity = (
            p.vector(table["velocity_mps"], 2, f"{key}.velocity_mps")
            if "velocity_mps" in table
            else np.zeros(2)
        )
        radius = p.number(table.get("radius_m", flock.r_obs_m), f"{key}.radius_m")
        if radius <= 0.0:
            raise p.fail(f"{key}.radius_m", f"must be > 0, got {radius:g}")
        out.append(Obstacle(position, velocity, radius))
    return tuple(out), tuple(tracked)


def _interlocks(p: TomlParser, raw: object) -> InterlockConfig:
    table = dict(p.table(raw, "interlocks"))
    actions_raw = table.pop("actions", None)
    values = dataclass_values(
        p,
        {k: v for k, v in table.items() if k != "actions"},
        _InterlockNumbers,
        "interlocks",
        {},
    )
    kwargs: dict[str, Any] = dict(values)
    if actions_raw is not None:
        actions_table = p.table(actions_raw, "interlocks.actions")
        p.no_unknown(actions_table, tuple(KINDS), "interlocks.actions")
        names = tuple(a.name.lower() for a in Action)
        actions = dict(InterlockConfig().actions)
        for kind, name in actions_table.items():
            value = p.string(name, f"interlocks.actions.{kind}")
            if value not in names:
                raise p.fail(f"interlocks.actions.{kind}", f"must be one of {', '.join(names)}")
            actions[kind] = Action[value.upper()]
        kwargs["actions"] = actions
    try:
        return InterlockConfig(**kwargs)
    except ValueError as e:
        raise p.fail("interlocks", str(e)) from e


def _interlock_number_fields() -> type[Any]:
    """A dataclass with InterlockConfig's numeric fields, for the typed parser."""
    fields = [
        (f.name, f.type, dataclasses.field(default=f.default))
        for f in dataclasses.fields(InterlockConfig)
        if f.name != "actions"
    ]
    return dataclasses.make_dataclass("_InterlockNumbers", fields, frozen=True)


_InterlockNumbers = _interlock_number_fields()


def _vehicle_specs(p: TomlParser, raw: object, flock: FlockParams) -> tuple[VehicleSpec, ...]:
    if raw is None:
        raise p.fail("vehicles", "missing: list the vehicles as [[vehicles]] tables")
    if not isinstance(raw, list) or not raw:
        raise p.fail("vehicles", "must be a non-empty array of tables ([[vehicles]])")
    out: list[VehicleSpec] = []
    for i, item in enumerate(raw):
        key = f"vehicles[{i}]"
        table = p.table(item, key)
        p.no_unknown(table, _VEHICLE_KEYS, key)
        vid = p.string(p.required(table, "id", key), f"{key}.id")
        if not _ID_PATTERN.match(vid):
            raise p.fail(f"{key}.id", f"must be 1-32 of A-Z a-z 0-9 _ . -, got {vid!r}")
        address = p.string(p.required(table, "address", key), f"{key}.address")
        if not address.strip():
            raise p.fail(f"{key}.address", "must not be empty")
        bridge = p.string(table.get("bridge", "mavlink"), f"{key}.bridge")
        if bridge not in BRIDGE_KINDS:  # the registry as it is now, kinds added later too
            raise p.fail(f"{key}.bridge", f"must be one of {', '.join(BRIDGE_KINDS)}")
        kind = bridge_kind(bridge)
        if kind.sysid_required:
            sysid = p.integer(p.required(table, "sysid", key), f"{key}.sysid")
        else:
            sysid = p.integer(table.get("sysid", i + 1), f"{key}.sysid")
        if not 1 <= sysid <= 254:
            raise p.fail(f"{key}.sysid", f"must be in 1..254, got {sysid}")
        start = p.vector(p.required(table, "start_m", key), 2, f"{key}.start_m")
        body = p.string(table.get("body", vid), f"{key}.body")
        autopilot = p.string(table.get("autopilot", "ardupilot"), f"{key}.autopilot")
        if autopilot not in AUTOPILOTS:
            raise p.fail(f"{key}.autopilot", f"must be one of {', '.join(AUTOPILOTS)}")
        default_delay = kind.delay_for(autopilot)
        delay = p.number(table.get("response_delay_s", default_delay), f"{key}.response_delay_s")
        if not 0.0 <= delay <= 1.0:
            raise p.fail(f"{key}.response_delay_s", f"must be in [0, 1] s, got {delay:g}")
        for j, other in enumerate(out):
            if other.vehicle_id == vid:
                raise p.fail(f"{key}.id", f"{vid!r} is also vehicles[{j}].id")
            if other.address == address:
                raise p.fail(f"{key}.address", f"{address!r} is also vehicles[{j}].address")
            if other.sysid == sysid and other.address.split(":")[-1] == address.split(":")[-1]:
                raise p.fail(f"{key}.sysid", f"{sysid} is also vehicles[{j}].sysid")
            gap = float(np.linalg.norm(other.start_enu_m - start))
            if gap < flock.r_sep_m:
                raise p.fail(
                    f"{key}.start_m",
                    f"{gap:.3g} m from vehicles[{j}] ({other.vehicle_id}), closer than "
                    f"flock.r_sep_m = {flock.r_sep_m:g} m",
                )
        if not kind.address_ok(address):
            raise p.fail(f"{key}.address", f"{kind.address_hint}, got {address!r}")
        out.append(VehicleSpec(vid, address, sysid, start, bridge, autopilot, body, delay))
    return tuple(out)


def _mocap(p: TomlParser, raw: object) -> MocapSettings:
    table = p.table(raw, "mocap")
    p.no_unknown(table, _MOCAP_KEYS, "mocap")
    system = p.string(p.required(table, "system", "mocap"), "mocap.system")
    if system not in MOCAP_SYSTEMS:
        raise p.fail("mocap.system", f"must be one of {', '.join(MOCAP_SYSTEMS)}")
    address = p.string(p.required(table, "address", "mocap"), "mocap.address")
    if system == "sim" and not re.fullmatch(r"[\w.\-]+:\d{1,5}", address):
        raise p.fail(
            "mocap.address", f"must be host:port for the simulated stream, got {address!r}"
        )
    values: dict[str, Any] = {}
    for key in ("rate_hz", "dropout_timeout_s", "max_latency_s"):
        if key in table:
            v = p.number(table[key], f"mocap.{key}")
            if v <= 0.0:
                raise p.fail(f"mocap.{key}", f"must be > 0, got {v:g}")
            values[key] = v
    if "rotation_yaw_deg" in table:
        values["rotation_yaw_deg"] = p.number(table["rotation_yaw_deg"], "mocap.rotation_yaw_deg")
    if "translation_m" in table:
        t = p.vector(table["translation_m"], 3, "mocap.translation_m")
        values["translation_m"] = (float(t[0]), float(t[1]), float(t[2]))
    if "forward_to_vehicles" in table:
        values["forward_to_vehicles"] = p.boolean(
            table["forward_to_vehicles"], "mocap.forward_to_vehicles"
        )
    return MocapSettings(system, address, **values)


def _world(
    p: TomlParser, raw: object, vehicles: tuple[VehicleSpec, ...], pose_source: str
) -> WorldSettings:
    table = p.table(raw, "world")
    p.no_unknown(table, _WORLD_KEYS, "world")
    if "origin_lla" in table and "anchor" in table:
        raise p.fail("world", "give either origin_lla or anchor, not both")
    origin = None
    if "origin_lla" in table:
        lla = p.vector(table["origin_lla"], 3, "world.origin_lla")
        try:
            origin = GeodeticPoint(float(lla[0]), float(lla[1]), float(lla[2]))
        except GeodesyError as e:
            raise p.fail("world.origin_lla", f"not a place on Earth: {e}") from e
    geodetic = [v for v in vehicles if bridge_kind(v.bridge).geodetic]
    anchor = None
    if "anchor" in table:
        anchor = p.string(table["anchor"], "world.anchor")
        if pose_source == "mocap":
            raise p.fail(
                "world.anchor",
                'with mission.pose_source = "mocap" the world frame is the mocap frame: '
                "give origin_lla (the origin shared with the vehicles) or nothing",
            )
        spec = next((v for v in vehicles if v.vehicle_id == anchor), None)
        if spec is None:
            ids = ", ".join(v.vehicle_id for v in vehicles)
            raise p.fail("world.anchor", f"{anchor!r} is not a vehicle of the mission ({ids})")
        if not bridge_kind(spec.bridge).geodetic:
            raise p.fail(
                "world.anchor", f"{anchor!r} is a {spec.bridge} vehicle: it has no EKF origin"
            )
    elif origin is None and pose_source != "mocap" and geodetic:
        anchor = geodetic[0].vehicle_id
    share = True
    if "share_origin" in table:
        share = p.boolean(table["share_origin"], "world.share_origin")
    tolerance = DEFAULT_START_TOLERANCE_M
    if "start_tolerance_m" in table:
        tolerance = p.number(table["start_tolerance_m"], "world.start_tolerance_m")
        if not tolerance > 0.0:
            raise p.fail("world.start_tolerance_m", f"must be > 0, got {tolerance:g}")
    return WorldSettings(origin, anchor, share, tolerance)


def _fence(p: TomlParser, raw: object) -> Geofence:
    table = p.table(raw, "geofence")
    p.no_unknown(table, _FENCE_KEYS, "geofence")
    lo = p.number(p.required(table, "altitude_min_m", "geofence"), "geofence.altitude_min_m")
    hi = p.number(p.required(table, "altitude_max_m", "geofence"), "geofence.altitude_max_m")
    has_box = "min_m" in table or "max_m" in table
    if has_box == ("polygon_m" in table):
        raise p.fail("geofence", "give either min_m and max_m (a box) or polygon_m")
    try:
        if has_box:
            mn = p.vector(p.required(table, "min_m", "geofence"), 2, "geofence.min_m")
            mx = p.vector(p.required(table, "max_m", "geofence"), 2, "geofence.max_m")
            if np.any(mx <= mn):
                raise p.fail("geofence.max_m", "must exceed geofence.min_m in x and y")
            return Geofence.box(mn, mx, lo, hi)
        poly = p.matrix(table["polygon_m"], 2, "geofence.polygon_m")
        return Geofence(poly, lo, hi)
    except ValueError as e:
        raise p.fail("geofence", str(e)) from e


def _sequence(p: TomlParser, raw: object) -> tuple[Step, ...]:
    if raw is None:
        return (
            Step("connect"),
            Step("prearm"),
            Step("arm"),
            Step("takeoff", altitude_m=1.5),
            Step("flock", duration_s=30.0),
            Step("land"),
        )
    if not isinstance(raw, list) or not raw:
        raise p.fail("sequence", "must be a non-empty array of tables ([[sequence]])")
    out: list[Step] = []
    for i, item in enumerate(raw):
        key = f"sequence[{i}]"
        table = p.table(item, key)
        p.no_unknown(table, _STEP_KEYS, key)
        action = p.string(p.required(table, "action", key), f"{key}.action")
        if action not in ACTIONS:
            raise p.fail(f"{key}.action", f"must be one of {', '.join(ACTIONS)}, got {action!r}")
        altitude = duration = None
        if action == "takeoff":
            altitude = p.number(p.required(table, "altitude_m", key), f"{key}.altitude_m")
            if altitude <= 0.0:
                raise p.fail(f"{key}.altitude_m", f"must be > 0, got {altitude:g}")
        elif "altitude_m" in table:
            raise p.fail(f"{key}.altitude_m", "only for action = takeoff")
        if action == "flock":
            duration = p.number(p.required(table, "duration_s", key), f"{key}.duration_s")
            if duration <= 0.0:
                raise p.fail(f"{key}.duration_s", f"must be > 0, got {duration:g}")
        elif "duration_s" in table:
            raise p.fail(f"{key}.duration_s", "only for action = flock")
        out.append(Step(action, altitude, duration))
    order = [s.action for s in out]
    if order[0] != "connect":
        raise p.fail("sequence[0].action", "the sequence must start with connect")
    for before, after in (("arm", "takeoff"), ("takeoff", "flock")):
        if after in order and (before not in order or order.index(before) > order.index(after)):
            raise p.fail(f"sequence[{order.index(after)}].action", f"{after} needs {before} first")
    return tuple(out)


def _check_fence(
    p: TomlParser, fence: Geofence, vehicles: tuple[VehicleSpec, ...], sequence: tuple[Step, ...]
) -> None:
    for i, v in enumerate(vehicles):
        if not _inside_xy(fence, v.start_enu_m):
            raise p.fail(
                f"vehicles[{i}].start_m",
                f"{v.vehicle_id} starts at ({v.start_enu_m[0]:g}, {v.start_enu_m[1]:g}) m, "
                "outside the geofence",
            )
    for i, step in enumerate(sequence):
        alt = step.altitude_m
        if alt is not None and not fence.altitude_min_m < alt < fence.altitude_max_m:
            raise p.fail(
                f"sequence[{i}].altitude_m",
                f"{alt:g} m is outside the fence's altitudes "
                f"[{fence.altitude_min_m:g}, {fence.altitude_max_m:g}] m",
            )


def _inside_xy(fence: Geofence, xy: FloatArray) -> bool:
    mid = 0.5 * (fence.altitude_min_m + fence.altitude_max_m)
    return fence.contains(np.array([xy[0], xy[1], mid]))


def _signing(p: TomlParser, raw: object, source: str) -> tuple[bytes, bool]:
    table = p.table(raw, "signing")
    p.no_unknown(table, _SIGNING_KEYS, "signing")
    install = p.boolean(table.get("install", False), "signing.install")
    return _signing_key(p, table, source), install


def _signing_key(p: TomlParser, table: dict[str, Any], source: str) -> bytes:
    if ("key_hex" in table) == ("key_file" in table):
        raise p.fail("signing", "give exactly one of key_hex or key_file")
    if "key_hex" in table:
        return _key_from_hex(p, p.string(table["key_hex"], "signing.key_hex"), "signing.key_hex")
    name = p.string(table["key_file"], "signing.key_file")
    path = Path(name)
    if not path.is_absolute() and source and not source.startswith("<"):
        path = Path(source).parent / path
    try:
        data = path.read_bytes()
    except OSError as e:
        raise p.fail("signing.key_file", f"cannot read {path}: {e.strerror or e}") from e
    if len(data) == 32:
        return data
    return _key_from_hex(p, data.decode("ascii", "replace").strip(), "signing.key_file")


def _parameters(p: TomlParser, raw: object) -> ParameterRequirements:
    table = p.table(raw, "parameters")
    p.no_unknown(table, _PARAMETERS_KEYS, "parameters")
    rules: dict[str, tuple[ParameterRule, ...]] = {}
    for autopilot in AUTOPILOTS:
        prefix = f"parameters.{autopilot}"
        entries = p.table(table.get(autopilot, {}), prefix)
        rules[autopilot] = tuple(
            _parameter_rule(p, name, value, f"{prefix}.{name}") for name, value in entries.items()
        )
    timeout = ParameterRequirements().read_timeout_s
    if "timeout_s" in table:
        timeout = p.number(table["timeout_s"], "parameters.timeout_s")
        if timeout <= 0.0:
            raise p.fail("parameters.timeout_s", f"must be > 0, got {timeout:g}")
    return ParameterRequirements(rules["ardupilot"], rules["px4"], timeout)


def _parameter_rule(p: TomlParser, name: str, raw: object, key: str) -> ParameterRule:
    if not PARAMETER_NAME.match(name):
        raise p.fail(key, "a parameter name is 1-16 of A-Z 0-9 _ (as the autopilot spells it)")
    if not isinstance(raw, dict):
        return ParameterRule(name, equals=p.number(raw, key))
    rule = p.table(raw, key)
    p.no_unknown(rule, _RULE_KEYS, key)
    if not rule:
        raise p.fail(key, "give min, max (or both) or one_of")
    if "one_of" in rule:
        if len(rule) > 1:
            raise p.fail(key, "one_of goes alone, without min or max")
        values = rule["one_of"]
        if not isinstance(values, list) or not values:
            raise p.fail(f"{key}.one_of", f"must be a non-empty array of numbers, got {values!r}")
        return ParameterRule(name, one_of=tuple(p.number(v, f"{key}.one_of") for v in values))
    low = p.number(rule["min"], f"{key}.min") if "min" in rule else None
    high = p.number(rule["max"], f"{key}.max") if "max" in rule else None
    if low is not None and high is not None and low > high:
        raise p.fail(key, f"min {low:g} exceeds max {high:g}")
    return ParameterRule(name, minimum=low, maximum=high)


def _key_from_hex(p: TomlParser, text: str, key: str) -> bytes:
    if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
        raise p.fail(key, "must be 64 hex digits (a 32-byte key)")
    return bytes.fromhex(text)


__all__ = [
    "ACTIONS",
    "Mission",
    "MissionSettings",
    "MocapSettings",
    "ReferencePlan",
    "Step",
    "TrackedObstacle",
    "VehicleSpec",
    "WorldSettings",
    "builtin_missions",
    "load_mission",
    "mission_from_mapping",
    "resolve_mission",
    "velocity_lead",
]
