"""The command line of the simulated MAVLink vehicles, without the simulator: the
``groundstation`` command builds its ``sitl`` verb from it without importing pymavlink."""

from __future__ import annotations

import argparse

from groundstation.geodesy import DEFAULT_WORLD_ORIGIN

DESCRIPTION = (
    "Simulated ArduCopter-like (or PX4-like) vehicles speaking MAVLink 2 over UDP, until "
    "'quit' on stdin, SIGTERM or SIGINT."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulator's options on ``parser`` (``python -m sim.sitl`` and
    ``groundstation sitl`` share them)."""
    parser.add_argument("--vehicles", type=int, required=True, help="number of vehicles")
    parser.add_argument(
        "--base-port", type=int, default=14560, help="UDP port of the first vehicle (0: any)"
    )
    parser.add_argument("--first-sysid", type=int, default=1, help="sysid of the first vehicle")
    parser.add_argument(
        "--positions-ned",
        default=None,
        help="start positions 'n,e;n,e;...' in m (default: a 2 m grid)",
    )
    parser.add_argument(
        "--ready-after", type=float, default=2.0, help="s until the estimator has a position"
    )
    parser.add_argument("--signing-key", default=None, help="MAVLink 2 signing key, 64 hex")
    parser.add_argument(
        "--out",
        action="append",
        default=[],
        metavar="HOST:PORT",
        help="fixed output address: once for all vehicles, or once per vehicle",
    )
    parser.add_argument(
        "--battery-flight-s", type=float, default=600.0, help="s of armed time per battery"
    )
    parser.add_argument("--max-accel", type=float, default=3.0, help="m/s², horizontal")
    parser.add_argument("--max-speed", type=float, default=5.0, help="m/s, horizontal")
    parser.add_argument("--seed", type=int, default=0, help="seed of the garbage generator")
    parser.add_argument(
        "--origin",
        default=None,
        metavar="LAT,LON,ALT",
        help="geodetic origin of the positions (the world origin: each vehicle's home lies at "
        "its position about it); default ArduPilot SITL's home, "
        f"{DEFAULT_WORLD_ORIGIN.latitude_deg:g},{DEFAULT_WORLD_ORIGIN.longitude_deg:g},"
        f"{DEFAULT_WORLD_ORIGIN.altitude_amsl_m:g}",
    )
    parser.add_argument(
        "--ekf-origin",
        action="append",
        default=[],
        metavar="SYSID:LAT,LON,ALT",
        help="an EKF origin the vehicle has from boot (one that booted long ago elsewhere); "
        "by default each sets its own where it stands when its estimator is ready",
    )
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a parameter every vehicle has at boot instead of its default (repeatable)",
    )
    parser.add_argument(
        "--autopilot",
        default="ardupilot",
        help="personality: ardupilot or px4, once for all vehicles or comma-separated per vehicle",
    )
    parser.add_argument(
        "--altitude-error",
        type=float,
        default=None,
        help=f"m the estimated altitude reads high (default {PX4_ALTITUDE_ERROR_M:g} for px4, "
        "0 for ardupilot)",
    )


PX4_ALTITUDE_ERROR_M = 0.3
"""The default altitude error of a simulated PX4: its home then lies 0.3 m below its EKF
origin, within what PX4 v1.16 SITL showed (0.75 m below to 0.4 m above)."""
