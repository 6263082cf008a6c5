"""Probe how a real autopilot sets, reports and takes an EKF origin (docs/autopilots.md).

An independent MAVLink 2 client (plain pymavlink, not the project's bridge): it sends a
GCS heartbeat at 1 Hz, asks for LOCAL_POSITION_NED (5 Hz), the estimator report (1 Hz)
and GLOBAL_POSITION_INT (2 Hz), sends REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN and
HOME_POSITION every 2 s (unless ``--no-request``), and at the times given sends
SET_GPS_GLOBAL_ORIGIN with a point at a NED offset from the vehicle's home. It prints
every GPS_GLOBAL_ORIGIN and HOME_POSITION that changes, as offsets from the home,
LOCAL_POSITION_NED every 2 s, STATUSTEXTs and the estimator flags when they change.

Run the autopilot and this probe in one private network namespace, e.g.::

    unshare -n bash -c 'ip link set lo up
        cd /tmp/ap0 && arducopter --model quad -I0 --sysid 1 \\
            --home=-35.363261,149.165230,584,0 -w --defaults copter.parm &
        python benchmarks/probe_ekf_origin.py --url tcp:127.0.0.1:5760 --sysid 1 \\
            --home=-35.363261,149.165230,584 --set 8:20,0,0 --set 60:0,30,5
        kill %1'
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence

os.environ.setdefault("MAVLINK20", "1")

import pymap3d
from pymavlink import mavutil

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
STREAMS_HZ = {32: 5.0, 193: 1.0, 230: 1.0, 33: 2.0}  # LOCAL_POSITION_NED, EKF, EST, GPI
REQUESTED = (49, 242)  # GPS_GLOBAL_ORIGIN, HOME_POSITION


def _parse_set(text: str) -> tuple[float, float, float, float]:
    """``T:N,E,U`` -> (time s, north m, east m, up m)."""
    at, _, offsets = text.partition(":")
    north, east, up = (float(v) for v in offsets.split(","))
    return float(at), north, east, up


def main(argv: Sequence[str] | None = None) -> int:
    """Probe one vehicle for ``--duration`` seconds; prints what it saw."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", required=True, help="pymavlink connection string")
    parser.add_argument("--sysid", type=int, default=1)
    parser.add_argument("--home", required=True, help="LAT,LON,ALT of the vehicle's home")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="T:N,E,U",
        help="at T s send SET_GPS_GLOBAL_ORIGIN with the home + (N north, E east, U up) m",
    )
    parser.add_argument("--no-request", action="store_true", help="never send REQUEST_MESSAGE")
    parser.add_argument("--duration", type=float, default=70.0)
    args = parser.parse_args(argv)
    lat0, lon0, alt0 = (float(v) for v in args.home.split(","))
    pending = sorted(_parse_set(text) for text in args.set)
    conn = mavutil.mavlink_connection(args.url, source_system=255, source_component=190)
    t0 = time.monotonic()

    def log(*parts: object) -> None:
        print(f"[{time.monotonic() - t0:6.2f}]", *parts, flush=True)

    def offset(lat_e7: int, lon_e7: int, alt_mm: int) -> str:
        n, e, d = pymap3d.geodetic2ned(
            lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3, lat0, lon0, alt0
        )
        return f"home + NED({n:.2f}, {e:.2f}, {d:.2f}) m"

    heartbeat_at = request_at = -1e9
    pose_at = -1e9
    streams_asked = False
    seen: dict[str, object] = {}
    while time.monotonic() - t0 < args.duration:
        now = time.monotonic() - t0
        if now - heartbeat_at >= 1.0:
            heartbeat_at = now
            conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        if not streams_asked and conn.target_system:
            streams_asked = True
            for message_id, rate_hz in STREAMS_HZ.items():
                conn.mav.command_long_send(
                    args.sysid,
                    1,
                    MAV_CMD_SET_MESSAGE_INTERVAL,
                    0,
                    message_id,
                    1e6 / rate_hz,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
        if streams_asked and not args.no_request and now - request_at >= 2.0:
            request_at = now
            for message_id in REQUESTED:
                conn.mav.command_long_send(
                    args.sysid, 1, MAV_CMD_REQUEST_MESSAGE, 0, message_id, 0, 0, 0, 0, 0, 0
                )
        while pending and now >= pending[0][0]:
            _, north, east, up = pending.pop(0)
            lat, lon, alt = pymap3d.ned2geodetic(north, east, -up, lat0, lon0, alt0)
            conn.mav.set_gps_global_origin_send(
                args.sysid,
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1000),
                int(time.time() * 1e6),
            )
            log(f"sent SET_GPS_GLOBAL_ORIGIN home + ({north}, {east}, up {up}) m")
        msg = conn.recv_match(blocking=True, timeout=0.05)
        if msg is None or msg.get_srcSystem() != args.sysid:
            continue
        kind = msg.get_type()
        if kind == "GPS_GLOBAL_ORIGIN":
            key = (msg.latitude, msg.longitude, msg.altitude)
            if seen.get(kind) != key:
                log(f"GPS_GLOBAL_ORIGIN {key} = {offset(*key)}")
            seen[kind] = key
        elif kind == "HOME_POSITION":
            key = (msg.latitude, msg.longitude, msg.altitude, msg.x, msg.y, msg.z)
            if seen.get(kind) != key:
                log(
                    f"HOME_POSITION = {offset(*key[:3])}; local ({msg.x:.2f}, {msg.y:.2f}, "
                    f"{msg.z:.2f}) m"
                )
            seen[kind] = key
        elif kind == "LOCAL_POSITION_NED" and now - pose_at >= 2.0:
            pose_at = now
            log(f"LOCAL_POSITION_NED ({msg.x:.2f}, {msg.y:.2f}, {msg.z:.2f}) m")
        elif kind == "COMMAND_ACK" and msg.command == MAV_CMD_REQUEST_MESSAGE:
            if seen.get(kind) != msg.result:
                log(f"REQUEST_MESSAGE answered {msg.result}")
            seen[kind] = msg.result
        elif kind == "STATUSTEXT":
            log("STATUSTEXT", msg.text)
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            if seen.get(kind) != msg.flags:
                log(f"{kind} flags 0x{msg.flags:04x}")
            seen[kind] = msg.flags
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
