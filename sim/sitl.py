"""A separate process that flies simulated MAVLink vehicles: ``python -m sim.sitl``.

On start it prints one line per vehicle, ``vehicle SYSID udp:127.0.0.1:PORT``, then
``ready`` (flushed), and from then on reads fault-injection commands from stdin, one per
line, answering each with one line on stdout that starts with ``ok`` or ``error``:

=============================  ===================================================
``cut SYSID``                  drop all traffic of the vehicle both ways (link loss)
``restore SYSID``              undo ``cut``
``pose-off SYSID``             stop LOCAL_POSITION_NED only (heartbeats go on)
``pose-on SYSID``              resume LOCAL_POSITION_NED
``battery SYSID FRACTION``     set the remaining charge, FRACTION in [0, 1]
``push SYSID AN AE AD``        constant disturbance acceleration, NED, m/s²
``mode SYSID NAME``            switch the mode from outside (a pilot's RC switch, another
                               ground station): ``LOITER``, ``AUTO.LOITER``, ...
``garbage SYSID COUNT``        send COUNT random datagrams and COUNT NaN poses
``state``                      ``ok state {json}``: every vehicle's state, one line
``quit``                       ``ok quit``, then exit 0
=============================  ===================================================

Successful answers echo the command (``ok cut 1``, ``ok push 2 0.5 0 0``); failures
say why (``error unknown vehicle 9``). End of stdin is not a quit (a parent may close
it): the process then runs until ``quit`` arrives, SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from collections.abc import Callable, Sequence

from groundstation.errors import ConfigError
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN, GeodesyError, GeodeticPoint
from groundstation.safety.preflight import parse_parameter_items
from sim.mavlink_vehicle import (
    ARGUMENTS_SOURCE,
    AUTOPILOTS,
    SimFleet,
    SimVehicleError,
    VehicleConfig,
)
from sim.process import parse_command, serve_process
from sim.sitl_cli import DESCRIPTION, PX4_ALTITUDE_ERROR_M, add_arguments

GRID_SPACING_M = 2.0


def grid_positions_ned(count: int, spacing_m: float = GRID_SPACING_M) -> list[tuple[float, float]]:
    """Start positions (north, east) of ``count`` vehicles on a square grid.

    Args:
        count: Number of vehicles.
        spacing_m: Distance between neighbours, m.
    """
    columns = max(1, math.ceil(math.sqrt(count)))
    return [(spacing_m * (i // columns), spacing_m * (i % columns)) for i in range(count)]


def parse_positions_ned(text: str, count: int) -> list[tuple[float, float]]:
    """Parse ``"n,e;n,e;..."`` into ``count`` (north, east) pairs in metres.

    Raises:
        ConfigError: On a malformed list, a non-finite number or the wrong count.
    """
    positions: list[tuple[float, float]] = []
    for item in text.split(";"):
        parts = item.split(",")
        try:
            north, east = (float(p) for p in parts)
        except ValueError as e:
            raise ConfigError(
                ARGUMENTS_SOURCE, "positions_ned", f"expected 'n,e', got {item!r}"
            ) from e
        if not (math.isfinite(north) and math.isfinite(east)):
            raise ConfigError(ARGUMENTS_SOURCE, "positions_ned", f"not finite: {item!r}")
        positions.append((north, east))
    if len(positions) != count:
        raise ConfigError(
            ARGUMENTS_SOURCE, "positions_ned", f"{len(positions)} positions for {count} vehicles"
        )
    return positions


def parse_address(text: str) -> tuple[str, int]:
    """Parse ``HOST:PORT``.

    Raises:
        ConfigError: If it is not a host and a port in 1..65535.
    """
    host, sep, port_text = text.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not 1 <= port <= 65535:
        raise ConfigError(ARGUMENTS_SOURCE, "out", f"expected HOST:PORT, got {text!r}")
    return host, port


def parse_place(text: str, key: str) -> GeodeticPoint:
    """Parse ``"LAT,LON,ALT"`` (degrees, degrees, metres AMSL).

    Raises:
        ConfigError: If it is not three numbers that make a place on Earth.
    """
    try:
        lat, lon, alt = (float(part) for part in text.split(","))
        return GeodeticPoint(lat, lon, alt)
    except (ValueError, GeodesyError) as e:
        raise ConfigError(ARGUMENTS_SOURCE, key, f"expected 'lat,lon,alt', got {text!r}") from e


def parse_ekf_origins(items: Sequence[str]) -> dict[int, GeodeticPoint]:
    """Parse ``--ekf-origin SYSID:LAT,LON,ALT`` options into sysid -> origin.

    Raises:
        ConfigError: On a malformed item or a sysid given twice.
    """
    out: dict[int, GeodeticPoint] = {}
    for item in items:
        sysid_text, sep, place = item.partition(":")
        try:
            sysid = int(sysid_text)
        except ValueError:
            sep = ""
        if not sep:
            raise ConfigError(
                ARGUMENTS_SOURCE, "ekf_origin", f"expected 'SYSID:LAT,LON,ALT', got {item!r}"
            )
        if sysid in out:
            raise ConfigError(ARGUMENTS_SOURCE, "ekf_origin", f"sysid {sysid} given twice")
        out[sysid] = parse_place(place, "ekf_origin")
    return out


def parse_signing_key(text: str) -> bytes:
    """Parse a 64-hex-digit (32-byte) MAVLink 2 signing key.

    Raises:
        ConfigError: If it is not 64 hex digits.
    """
    try:
        key = bytes.fromhex(text)
    except ValueError as e:
        raise ConfigError(ARGUMENTS_SOURCE, "signing_key", "must be 64 hex digits") from e
    if len(key) != 32:
        raise ConfigError(ARGUMENTS_SOURCE, "signing_key", "must be 64 hex digits")
    return key


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sim.sitl``."""
    parser = argparse.ArgumentParser(prog="sim.sitl", description=DESCRIPTION)
    add_arguments(parser)
    return parser


def parse_autopilots(text: str, count: int) -> list[str]:
    """Parse ``--autopilot``: one personality for all ``count`` vehicles, or one each.

    Raises:
        ConfigError: On an unknown personality or the wrong count.
    """
    names = [name.strip() for name in text.split(",")]
    if len(names) == 1:
        names *= count
    if len(names) != count:
        raise ConfigError(
            ARGUMENTS_SOURCE, "autopilot", f"{len(names)} personalities for {count} vehicles"
        )
    for name in names:
        if name not in AUTOPILOTS:
            raise ConfigError(
                ARGUMENTS_SOURCE,
                "autopilot",
                f"must be one of {', '.join(AUTOPILOTS)}, got {name!r}",
            )
    return names


def build_fleet(args: argparse.Namespace) -> SimFleet:
    """A (not yet started) fleet from parsed arguments.

    Raises:
        ConfigError: On any impossible value.
    """
    count = args.vehicles
    if count < 1 or count > 254:
        raise ConfigError(ARGUMENTS_SOURCE, "vehicles", f"must be in [1, 254], got {count}")
    if not 1 <= args.first_sysid <= 255 - count:
        raise ConfigError(
            ARGUMENTS_SOURCE, "first_sysid", f"sysids {args.first_sysid}.. leave 1..254"
        )
    positions = (
        grid_positions_ned(count)
        if args.positions_ned is None
        else parse_positions_ned(args.positions_ned, count)
    )
    key = None if args.signing_key is None else parse_signing_key(args.signing_key)
    autopilots = parse_autopilots(args.autopilot, count)
    origin = DEFAULT_WORLD_ORIGIN if args.origin is None else parse_place(args.origin, "origin")
    ekf_origins = parse_ekf_origins(args.ekf_origin)
    unknown = sorted(set(ekf_origins) - {args.first_sysid + i for i in range(count)})
    if unknown:
        raise ConfigError(ARGUMENTS_SOURCE, "ekf_origin", f"no vehicle with sysid {unknown[0]}")
    configs = [
        VehicleConfig(
            sysid=args.first_sysid + i,
            start_position_ned_m=(north, east, 0.0),
            ready_after_s=args.ready_after,
            max_accel_mps2=args.max_accel,
            max_speed_mps=args.max_speed,
            battery_flight_s=args.battery_flight_s,
            signing_key=key,
            autopilot=autopilots[i],
            altitude_error_m=_altitude_error(args.altitude_error, autopilots[i]),
            origin_lat_deg=origin.latitude_deg,
            origin_lon_deg=origin.longitude_deg,
            origin_alt_m=origin.altitude_amsl_m,
            ekf_origin=ekf_origins.get(args.first_sysid + i),
            parameters=tuple(parse_parameter_items(args.param).items()),
        )
        for i, (north, east) in enumerate(positions)
    ]
    outputs = [parse_address(text) for text in args.out]
    return SimFleet(configs, base_port=args.base_port, outputs=outputs, seed=args.seed)


def _altitude_error(value: float | None, autopilot: str) -> float:
    if value is not None:
        return value
    return PX4_ALTITUDE_ERROR_M if autopilot == "px4" else 0.0


def _sysid(text: str) -> int:
    try:
        return int(text)
    except ValueError as e:
        raise ConfigError(ARGUMENTS_SOURCE, "sysid", f"not an integer: {text!r}") from e


def _number(text: str, key: str) -> float:
    try:
        value = float(text)
    except ValueError as e:
        raise ConfigError(ARGUMENTS_SOURCE, key, f"not a number: {text!r}") from e
    if not math.isfinite(value):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"not finite: {text!r}")
    return value


def _state_json(fleet: SimFleet) -> str:
    return json.dumps({"vehicles": [s.as_dict() for s in fleet.state()]}, separators=(",", ":"))


_ARITY = {
    "cut": 1,
    "restore": 1,
    "pose-off": 1,
    "pose-on": 1,
    "battery": 2,
    "push": 4,
    "mode": 2,
    "garbage": 2,
    "state": 0,
    "quit": 0,
}


def execute_command(fleet: SimFleet, line: str) -> tuple[str, bool]:
    """Run one stdin command against ``fleet``.

    Args:
        fleet: A running fleet.
        line: One command line (see the module docstring).

    Returns:
        The answer line (without newline) and whether the process should quit.
    """
    parsed = parse_command(line, _ARITY)
    if isinstance(parsed, str):
        return parsed, False
    name, args = parsed
    echo = " ".join([name, *args])
    try:
        if name == "quit":
            return "ok quit", True
        if name == "state":
            return f"ok state {_state_json(fleet)}", False
        sysid = _sysid(args[0])
        actions: dict[str, Callable[[], None]] = {
            "cut": lambda: fleet.cut(sysid),
            "restore": lambda: fleet.restore(sysid),
            "pose-off": lambda: fleet.pose_off(sysid),
            "pose-on": lambda: fleet.pose_on(sysid),
            "battery": lambda: fleet.set_battery(sysid, _number(args[1], "battery")),
            "push": lambda: fleet.push(sysid, [_number(a, "push") for a in args[1:]]),
            "mode": lambda: fleet.switch_mode(sysid, args[1]),
            "garbage": lambda: fleet.garbage(sysid, int(_number(args[1], "garbage"))),
        }
        actions[name]()
    except ConfigError as e:
        if e.key == "sysid":
            return f"error unknown vehicle {args[0]}", False
        return f"error {name}: {e.reason}", False
    except SimVehicleError as e:
        return f"error {name}: {e}", False
    return f"ok {echo}", False


def main(argv: Sequence[str] | None = None) -> int:
    """Run the simulated vehicles until ``quit``, SIGTERM or SIGINT.

    Args:
        argv: Arguments without the program name; ``sys.argv[1:]`` if omitted.

    Returns:
        0 on a clean exit, 1 if a socket could not be bound or the loop died, 2 on a
        bad argument value.
    """
    return run(build_parser().parse_args(None if argv is None else list(argv)))


def run(args: argparse.Namespace) -> int:
    """Run the vehicles of parsed arguments (:func:`add_arguments`); as :func:`main`."""
    try:
        fleet = build_fleet(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return serve_process(
        fleet,
        functools.partial(execute_command, fleet),
        lambda: [f"vehicle {sysid} udp:{host}:{port}" for sysid, (host, port) in fleet.addresses],
        name="sitl-stdin",
        bind_error="cannot bind the vehicles' UDP ports",
    )


if __name__ == "__main__":
    sys.exit(main())
