"""Real ArduCopter and PX4 SITL for a mission: the autopilots themselves, not the
project's simulator.

:class:`AutopilotFleet` starts one real software-in-the-loop instance per mission
vehicle (ArduPilot's ``arducopter`` or PX4's ``bin/px4`` with SIH), each in its own
working directory, where it stands in the mission (its home is the mission's world
origin plus the vehicle's ``start_m``) and with the mission's system id. Between the
station and each instance sits a fault-injection **relay** on the address the mission
names, so that a test can cut the link and restore it as a radio would lose it (the
connection stays up, no byte passes either way). Beside the station's link, a
**monitor** listens on another port of each instance (ArduPilot's SERIAL1, PX4's GCS
link) as an independent observer: what the autopilot itself reports (mode, armed,
landed state, GLOBAL_POSITION_INT, STATUSTEXT), whatever the station does and whether
its link is cut, written to ``reports.jsonl`` in the vehicle's working directory.

Ports (all on 127.0.0.1):

* ArduCopter: the mission's address is ``tcp:127.0.0.1:PORT`` (5760 + 10 i in the
  examples, as ``-I i`` would give). The relay listens there; the instance runs with
  ``-I i --sysid SYSID --base-port B`` on a free port B (SERIAL0 on B, SERIAL1 on B + 2).
  Its SERIAL0 starts the firmware only once a client connects: the relay does at once.
* PX4: the mission's address is ``udpin:0.0.0.0:PORT`` (14540 + i in the examples:
  where PX4's offboard link sends). The instance runs as ``px4 -i j`` with j free on
  this machine (PX4 locks ``/tmp/px4_lock-j``, a path no network namespace separates);
  PX4's own hook, a ``px4-rc.mavlink`` found first in ``PATH``, is its stock file with
  the offboard link sent to the relay instead of 14540 + j and ``MAV_SYS_ID`` set to
  the mission's sysid. The relay forwards to the mission's port.

Processes always end: PX4 with SIGINT, ArduCopter with SIGTERM, each followed by SIGKILL
if it lingers; each runs in a session of its own, so a Ctrl-C at the terminal reaches
the station (which lands the vehicles) and not the autopilots. Console output and the
autopilots' own logs stay in the working directories.

``python -m groundstation.runtime.autopilot_sitl MISSION --autopilot ardupilot`` runs a
fleet as a child process with a stdin protocol like ``sim.sitl``'s (see :func:`main`);
:class:`AutopilotSitlProcess` starts and speaks to it (the CLI's ``--sitl ardupilot``,
the tests, the benchmark). :class:`PrivateNetwork` is a network namespace of its own,
loopback only, for a fleet and the stations that fly it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import fcntl
import json
import math
import os
import queue
import random
import re
import selectors
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, TextIO, cast

import numpy as np

from bridges.mavlink.modes import decode_mode
from groundstation.errors import ConfigError, GroundStationError
from groundstation.geodesy import (
    DEFAULT_WORLD_ORIGIN,
    FloatArray,
    GeodeticPoint,
    enu_to_geodetic,
    geodetic_to_enu,
)
from groundstation.missions import Mission, resolve_mission
from groundstation.runtime.sitl import SimProcess, SitlError, mission_parameters, start_simulation
from groundstation.safety.preflight import parse_parameter_items

Autopilot = Literal["ardupilot", "px4"]
AUTOPILOTS: tuple[Autopilot, ...] = ("ardupilot", "px4")

ARDUPILOT_ENV = "ARDUPILOT_SITL"
PX4_ENV = "PX4_SITL"
PROJECT_ROOT = Path(__file__).resolve().parents[2]
SHARED_BINARIES = {
    "ardupilot": Path("..", "shared", "ardupilot-sitl", "arducopter"),
    "px4": Path("..", "shared", "px4-sitl", "bin", "px4"),
}
_NAMES = {"ardupilot": "ArduCopter SITL", "px4": "PX4 SITL"}
_ENV = {"ardupilot": ARDUPILOT_ENV, "px4": PX4_ENV}

ARDUPILOT_FAST_SPEEDUP = 10.0
"""``--speedup`` of a fast boot: the firmware's clock runs this much faster than the
wall clock until its EKF uses GPS, then SIM_SPEEDUP is set to 1 (measured: ready in
4.3 s instead of 41 s; every flight after that at 1)."""

PX4_MAX_INSTANCE = 9
"""PX4's start-up scripts give instances above 9 one shared offboard port."""

MONITOR_SYSID = 250
"""The monitor's MAVLink system id: not a GCS id (ArduPilot's GCS failsafe listens to
255; the monitor sends no heartbeat at all), so it never keeps a failsafe from firing."""
MONITOR_COMPID = 191
MONITOR_HEAR_OUT_S = 1.5
"""How long closing a fleet waits for a monitor that still reads its vehicle armed: one
heartbeat period and a half (see :meth:`AutopilotFleet.close`)."""

# Messages the monitor asks for, Hz (its own link; the station's requests are its own).
_MONITOR_STREAMS_HZ = {
    33: 20.0,  # GLOBAL_POSITION_INT: lat/lon/alt and NED velocity, the autopilot's own
    245: 2.0,  # EXTENDED_SYS_STATE: landed state
    242: 0.5,  # HOME_POSITION
}
_ARDUPILOT_STREAMS_HZ = {193: 2.0}  # EKF_STATUS_REPORT
# PX4's GCS link streams these at 50 Hz by default; the monitor does not need them.
_PX4_QUIET = (30, 31, 32, 36, 65, 83, 85, 105, 111, 132, 141, 331)
_PX4_STREAMS_HZ = {230: 2.0}  # ESTIMATOR_STATUS

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
MAV_MODE_FLAG_SAFETY_ARMED = 128
EKF_POS_HORIZ_ABS = 16
EKF_CONST_POS_MODE = 128
PX4_GPS_GLITCH = 1024

_RELAY_BUFFER_BYTES = 1 << 20
_END_TIMEOUT_S = 10.0


class AutopilotSitlError(SitlError):
    """Real SITL instances could not be started, or did not answer."""


class AutopilotNotFound(AutopilotSitlError):
    """The SITL binary (or what it needs beside it) is not where it was looked for.

    Attributes:
        autopilot: ``"ardupilot"`` or ``"px4"``.
        path: The path that was looked at.
    """

    def __init__(self, autopilot: str, path: Path, reason: str) -> None:
        self.autopilot = autopilot
        self.path = path
        super().__init__(reason)


# --------------------------------------------------------------------------- binaries


@dataclass(frozen=True, slots=True)
class AutopilotBinary:
    """Where one autopilot's SITL build is.

    Attributes:
        autopilot: ``"ardupilot"`` or ``"px4"``.
        executable: ``arducopter`` or ``bin/px4``.
        data: ArduCopter's ``copter.parm`` defaults, or PX4's ``etc/`` (its ROMFS).
    """

    autopilot: Autopilot
    executable: Path
    data: Path


def find_autopilot(
    autopilot: Autopilot,
    *,
    environ: Mapping[str, str] | None = None,
    root: Path = PROJECT_ROOT,
) -> AutopilotBinary:
    """The SITL build of ``autopilot``: ``ARDUPILOT_SITL`` / ``PX4_SITL`` if set, else
    ``../shared/...`` beside the project root.

    Raises:
        AutopilotNotFound: Naming the variable and the path looked at, and what is missing.
    """
    env = os.environ if environ is None else environ
    variable = _ENV[autopilot]
    name = _NAMES[autopilot]
    given = env.get(variable, "")
    if given:
        exe = Path(given).expanduser().resolve()
        where = f"{variable}={given}"
    else:
        exe = (root / SHARED_BINARIES[autopilot]).resolve()
        where = f"{variable} is not set and the default {exe}"
    if not exe.is_file():
        raise AutopilotNotFound(
            autopilot,
            exe,
            f"{name} not found: {where} does not exist (set {variable} to the "
            + ("arducopter binary)" if autopilot == "ardupilot" else "bin/px4 path)"),
        )
    if not os.access(exe, os.X_OK):
        raise AutopilotNotFound(autopilot, exe, f"{name} at {exe} is not executable")
    if autopilot == "ardupilot":
        data = exe.parent / "copter.parm"
        if not data.is_file():
            raise AutopilotNotFound(
                autopilot, data, f"{name}: no copter.parm beside {exe} (ArduPilot's defaults)"
            )
    else:
        data = exe.parent.parent / "etc"
        if not (data / "init.d-posix" / "rcS").is_file():
            raise AutopilotNotFound(
                autopilot, data, f"{name}: no etc/init.d-posix/rcS beside {exe.parent}"
            )
    return AutopilotBinary(autopilot, exe, data)


def autopilot_missing(autopilot: Autopilot) -> str | None:
    """Why ``autopilot``'s SITL cannot be used here, or None if it can."""
    try:
        find_autopilot(autopilot)
    except AutopilotNotFound as e:
        return str(e)
    return None


# --------------------------------------------------------------------------- the plan

_ARDUPILOT_ADDRESS = re.compile(r"^tcp:(?:127\.0\.0\.1|localhost):(\d+)$")
_PX4_ADDRESS = re.compile(r"^udpin:(?:0\.0\.0\.0|127\.0\.0\.1|localhost):(\d+)$")


@dataclass(frozen=True, slots=True)
class InstancePlan:
    """One vehicle's SITL instance, as the mission asks for it.

    Attributes:
        vehicle_id: The mission's name of the vehicle.
        index: Its place in the mission (ArduCopter's ``-I``).
        sysid: Its MAVLink system id.
        station_port: ArduCopter: the TCP port the station connects to (the relay's);
            PX4: the UDP port the station listens on (``udpin``), where the relay sends.
        home: Where it stands at boot: the world origin plus its ``start_m``.
    """

    vehicle_id: str
    index: int
    sysid: int
    station_port: int
    home: GeodeticPoint


def world_origin(mission: Mission) -> GeodeticPoint:
    """The geodetic world origin of ``mission``: its ``[world] origin_lla``, else
    :data:`~groundstation.geodesy.DEFAULT_WORLD_ORIGIN`."""
    origin = mission.world.origin
    return DEFAULT_WORLD_ORIGIN if origin is None else origin


_SIMULATED_ADDRESS = re.compile(r"^udpout:(?:127\.0\.0\.1|localhost):(\d+)$")


def sitl_mission(mission: Mission, autopilot: Autopilot) -> Mission:
    """``mission`` with the project simulator's addresses (``udpout:127.0.0.1:PORT``, as in
    ``examples/sitl-4.toml``) in the form a local SITL instance serves on the same port:
    ArduCopter ``tcp:127.0.0.1:PORT``, PX4 ``udpin:0.0.0.0:PORT``. Other addresses are
    kept (and checked by :func:`fleet_plan`). So every example mission for simulated
    vehicles also flies on real SITL, with the station connecting where the relays are.
    """
    form = "tcp:127.0.0.1:{}" if autopilot == "ardupilot" else "udpin:0.0.0.0:{}"
    vehicles = []
    for v in mission.vehicles:
        m = _SIMULATED_ADDRESS.match(v.address) if v.bridge == "mavlink" else None
        vehicles.append(v if m is None else dataclasses.replace(v, address=form.format(m[1])))
    return dataclasses.replace(mission, vehicles=tuple(vehicles))


def fleet_plan(mission: Mission, autopilot: Autopilot) -> tuple[InstancePlan, ...]:
    """The instances that stand in for ``mission``'s vehicles (pure; nothing starts).

    The project simulator's addresses are taken in their SITL form (:func:`sitl_mission`).

    Raises:
        ConfigError: A vehicle that is not a MAVLink ``autopilot`` vehicle, or whose
            address is not one a local SITL instance can serve (ArduCopter
            ``tcp:127.0.0.1:PORT``, PX4 ``udpin:0.0.0.0:PORT``), or two on one port.
    """
    if autopilot not in AUTOPILOTS:
        raise ConfigError(mission.source, "vehicles", f"no SITL for autopilot {autopilot!r}")
    pattern, form = (
        (_ARDUPILOT_ADDRESS, "tcp:127.0.0.1:PORT")
        if autopilot == "ardupilot"
        else (_PX4_ADDRESS, "udpin:0.0.0.0:PORT")
    )
    mission = sitl_mission(mission, autopilot)
    origin = world_origin(mission)
    plans: list[InstancePlan] = []
    ports: dict[int, str] = {}
    for i, v in enumerate(mission.vehicles):
        if v.bridge != "mavlink" or v.autopilot != autopilot:
            raise ConfigError(
                mission.source,
                f"vehicles[{i}].autopilot",
                f"{v.vehicle_id} is a {v.bridge} vehicle with autopilot {v.autopilot!r}; "
                f"real {_NAMES[autopilot]} stands in only for autopilot = {autopilot!r}",
            )
        m = pattern.match(v.address)
        if m is None:
            raise ConfigError(
                mission.source,
                f"vehicles[{i}].address",
                f"{_NAMES[autopilot]} needs {form}, got {v.address!r}",
            )
        port = int(m.group(1))
        if not 0 < port < 65536 or port in ports:
            raise ConfigError(
                mission.source,
                f"vehicles[{i}].address",
                f"port {port} is invalid or also {ports.get(port, '')}'s",
            )
        ports[port] = v.vehicle_id
        east, north = (float(c) for c in v.start_enu_m)
        home = enu_to_geodetic([east, north, 0.0], origin)
        plans.append(InstancePlan(v.vehicle_id, i, v.sysid, port, home))
    return tuple(plans)


# --------------------------------------------------------------------------- ports


def _free(kind: int, ports: Sequence[int]) -> bool:
    socks: list[socket.socket] = []
    try:
        for port in ports:
            s = socket.socket(socket.AF_INET, kind)
            socks.append(s)
            s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def _free_port_block(
    kind: int, offsets: Sequence[int], taken: set[int], attempts: int = 200
) -> int:
    """A base port B with B + offset free for every offset (and none in ``taken``)."""
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randrange(20000, 60000)
        wanted = [base + o for o in offsets]
        if taken.isdisjoint(wanted) and _free(kind, wanted):
            taken.update(wanted)
            return base
    raise AutopilotSitlError(f"no free ports {list(offsets)} above a base found")


def _px4_instance_free(instance: int) -> bool:
    """Whether no PX4 on this machine holds instance ``instance`` (its lock file)."""
    path = f"/tmp/px4_lock-{instance}"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return True
    finally:
        os.close(fd)


def _px4_instances(plans: Sequence[InstancePlan]) -> list[int]:
    """A free PX4 instance number per plan: sysid − 1 where free (PX4's own choice)."""
    free = [j for j in range(PX4_MAX_INSTANCE + 1) if _px4_instance_free(j)]
    out: list[int] = []
    for plan in plans:
        j = plan.sysid - 1 if plan.sysid - 1 in free else (free[0] if free else -1)
        if j < 0:
            raise AutopilotSitlError(
                f"no free PX4 instance number for {plan.vehicle_id}: PX4 runs instances "
                f"0..{PX4_MAX_INSTANCE} and every /tmp/px4_lock-N is held"
            )
        free.remove(j)
        out.append(j)
    return out


# --------------------------------------------------------------------------- relays


@dataclass(frozen=True, slots=True)
class RelayStats:
    """What one relay has passed and dropped.

    Attributes:
        cut: Whether the link is cut now.
        station_connected: Whether a station is connected (TCP) or has sent (UDP).
        station_connections: Station connections accepted (TCP) so far.
        to_vehicle_bytes: Bytes passed from the station to the autopilot.
        to_station_bytes: Bytes passed from the autopilot to the station.
        dropped_bytes: Bytes dropped: while cut, or with no station to pass them to.
        station_frames: MAVLink frames from the station (counted while not cut).
        station_frames_signed: Those among them carrying a MAVLink 2 signature.
    """

    cut: bool = False
    station_connected: bool = False
    station_connections: int = 0
    to_vehicle_bytes: int = 0
    to_station_bytes: int = 0
    dropped_bytes: int = 0
    station_frames: int = 0
    station_frames_signed: int = 0


class _FrameCounter:
    """Counts MAVLink frames, and signed ones, in a byte stream that starts on a frame
    (lengths only; a stray byte resynchronises on the next start marker)."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.frames = 0
        self.signed = 0

    def feed(self, data: bytes) -> None:
        buf = self._buffer
        buf += data
        i = 0
        while i < len(buf):
            magic = buf[i]
            if magic == 0xFD:
                if len(buf) - i < 3:
                    break
                signed = bool(buf[i + 2] & 1)
                size = 12 + buf[i + 1] + (13 if signed else 0)
            elif magic == 0xFE:
                if len(buf) - i < 2:
                    break
                signed, size = False, 8 + buf[i + 1]
            else:
                i += 1
                continue
            if len(buf) - i < size:
                break
            self.frames += 1
            self.signed += signed
            i += size
        del buf[:i]
        if len(buf) > 4096:  # never a frame: junk
            buf.clear()


class _Relay:
    """Base of the per-vehicle relays; every method runs on the hub thread."""

    def __init__(self) -> None:
        self.stats = RelayStats()
        self.frames = _FrameCounter()

    def count(self, **increments: int) -> None:
        s = self.stats
        self.stats = replace(s, **{k: getattr(s, k) + v for k, v in increments.items()})

    def from_station(self, data: bytes) -> bool:
        """Book-keeping of station bytes; whether to pass them."""
        if self.stats.cut:
            self.count(dropped_bytes=len(data))
            return False
        self.frames.feed(data)
        self.count(to_vehicle_bytes=len(data))
        self.stats = replace(
            self.stats,
            station_frames=self.frames.frames,
            station_frames_signed=self.frames.signed,
        )
        return True

    def register(self, sel: selectors.BaseSelector) -> None:
        raise NotImplementedError

    def on_event(self, sel: selectors.BaseSelector, key: selectors.SelectorKey, mask: int) -> None:
        raise NotImplementedError

    def flush(self, sel: selectors.BaseSelector) -> None:
        """Send what is queued (TCP only)."""

    def close(self) -> None:
        raise NotImplementedError


class _TcpRelay(_Relay):
    """ArduCopter: a TCP server on the station's port, one upstream connection to the
    instance's SERIAL0 for the fleet's whole life (the firmware starts on it). A new
    station connection replaces the previous one."""

    def __init__(self, station_port: int, upstream: socket.socket) -> None:
        super().__init__()
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind(("127.0.0.1", station_port))
        except OSError:
            self.listener.close()
            raise
        self.listener.listen(4)
        self.listener.setblocking(False)
        self.upstream = upstream
        self.upstream.setblocking(False)
        self.upstream.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client: socket.socket | None = None
        self.pending: dict[socket.socket, bytearray] = {}
        self.upstream_closed = False

    def register(self, sel: selectors.BaseSelector) -> None:
        sel.register(self.listener, selectors.EVENT_READ, self)
        sel.register(self.upstream, selectors.EVENT_READ, self)

    def _queue(self, sel: selectors.BaseSelector, sock: socket.socket, data: bytes) -> None:
        buf = self.pending.setdefault(sock, bytearray())
        if len(buf) + len(data) > _RELAY_BUFFER_BYTES:
            self.count(dropped_bytes=len(data))  # a peer that does not read: drop, not block
            return
        buf += data
        self._send(sel, sock)

    def _send(self, sel: selectors.BaseSelector, sock: socket.socket) -> None:
        buf = self.pending.get(sock)
        if not buf:
            return
        try:
            sent = sock.send(buf)
        except BlockingIOError:
            sent = 0
        except OSError:
            buf.clear()
            if sock is self.client:
                self._drop_client(sel)
            return
        del buf[:sent]
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if buf else 0)
        with contextlib.suppress(KeyError, ValueError):
            sel.modify(sock, events, self)

    def _drop_client(self, sel: selectors.BaseSelector) -> None:
        if self.client is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            sel.unregister(self.client)
        self.pending.pop(self.client, None)
        self.client.close()
        self.client = None
        self.stats = replace(self.stats, station_connected=False)

    def on_event(self, sel: selectors.BaseSelector, key: selectors.SelectorKey, mask: int) -> None:
        sock = cast(socket.socket, key.fileobj)
        if sock is self.listener:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            self._drop_client(sel)
            client.setblocking(False)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.client = client
            self.frames = _FrameCounter()
            sel.register(client, selectors.EVENT_READ, self)
            self.stats = replace(self.stats, station_connected=True)
            self.count(station_connections=1)
            return
        if mask & selectors.EVENT_WRITE:
            self._send(sel, sock)
        if not mask & selectors.EVENT_READ:
            return
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if sock is self.upstream:
            if not data:
                self.upstream_closed = True
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(self.upstream)
                self._drop_client(sel)
                return
            if self.stats.cut or self.client is None:
                self.count(dropped_bytes=len(data))
            else:
                self.count(to_station_bytes=len(data))
                self._queue(sel, self.client, data)
        elif not data:
            self._drop_client(sel)
        elif self.from_station(data):
            self._queue(sel, self.upstream, data)

    def close(self) -> None:
        for s in (self.client, self.listener, self.upstream):
            if s is not None:
                s.close()


class _UdpRelay(_Relay):
    """PX4: PX4's offboard link sends to ``relay_port``; the relay passes each datagram
    to the station's ``udpin`` port from a socket of its own, and the station's answers
    back to PX4's offboard port (14580 + instance) from ``relay_port``."""

    def __init__(self, relay_port: int, station_port: int, vehicle_port: int) -> None:
        super().__init__()
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.station_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.vehicle_side.bind(("127.0.0.1", relay_port))
            self.station_side.bind(("127.0.0.1", 0))
        except OSError:
            self.close()
            raise
        for s in (self.vehicle_side, self.station_side):
            s.setblocking(False)
        self.station = ("127.0.0.1", station_port)
        self.vehicle = ("127.0.0.1", vehicle_port)

    def register(self, sel: selectors.BaseSelector) -> None:
        sel.register(self.vehicle_side, selectors.EVENT_READ, self)
        sel.register(self.station_side, selectors.EVENT_READ, self)

    def on_event(self, sel: selectors.BaseSelector, key: selectors.SelectorKey, mask: int) -> None:
        sock = cast(socket.socket, key.fileobj)
        for _ in range(256):  # drain, bounded
            try:
                data, source = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error of an earlier datagram
                continue
            try:
                if sock is self.vehicle_side:
                    self.vehicle = source
                    if self.stats.cut:
                        self.count(dropped_bytes=len(data))
                    else:
                        self.station_side.sendto(data, self.station)
                        self.count(to_station_bytes=len(data))
                else:
                    if not self.stats.station_connected:
                        self.stats = replace(self.stats, station_connected=True)
                        self.count(station_connections=1)
                    if self.from_station(data):
                        self.vehicle_side.sendto(data, self.vehicle)
            except OSError:  # nobody listening yet: a datagram lost
                self.count(dropped_bytes=len(data))

    def close(self) -> None:
        self.vehicle_side.close()
        self.station_side.close()


class _RelayHub:
    """One thread that owns every relay's sockets. Other threads act through
    :meth:`call`, which runs a function on the hub thread and returns its result."""

    def __init__(self, relays: Mapping[str, _Relay]) -> None:
        self.relays = dict(relays)
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        for relay in self.relays.values():
            relay.register(self._sel)
        self._thread = threading.Thread(target=self._run, name="autopilot-relays", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                for key, mask in self._sel.select(timeout=0.5):
                    if key.data is None:
                        with contextlib.suppress(BlockingIOError):
                            self._wake_r.recv(4096)
                        continue
                    cast(_Relay, key.data).on_event(self._sel, key, mask)
                while True:
                    try:
                        fn, future = self._calls.get_nowait()
                    except queue.Empty:
                        break
                    try:
                        future.set_result(fn())
                    except Exception as e:  # handed to the caller, who raises it
                        future.set_exception(e)
        except BaseException as e:  # the hub is dead: say why in state
            self.error = e
            raise

    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Run ``fn`` on the hub thread and return its result."""
        if not self._thread.is_alive():
            raise AutopilotSitlError(f"the relay thread has died: {self.error!r}")
        future: Future[Any] = Future()
        self._calls.put((fn, future))
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        try:
            return future.result(timeout_s)
        except FutureTimeout as e:
            raise AutopilotSitlError("the relay thread did not answer") from e

    def set_cut(self, vehicle_id: str, cut: bool) -> None:
        relay = self.relays[vehicle_id]

        def apply() -> None:
            relay.stats = replace(relay.stats, cut=cut)

        self.call(apply)

    def stats(self) -> dict[str, RelayStats]:
        return cast(
            dict[str, RelayStats], self.call(lambda: {k: r.stats for k, r in self.relays.items()})
        )

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._thread.join(5.0)
        for relay in self.relays.values():
            relay.close()
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()


# --------------------------------------------------------------------------- monitor


@dataclass(frozen=True, slots=True)
class AutopilotReport:
    """What one autopilot last said about itself on the monitor's link.

    Attributes:
        heartbeats: HEARTBEATs received from it.
        messages: Messages received from it.
        signed_messages: Those that carried a MAVLink 2 signature.
        custom_mode: HEARTBEAT ``custom_mode``, or None before the first.
        mode: The autopilot's name of that mode ("GUIDED", "AUTO.LOITER", ...).
        armed: Whether the last HEARTBEAT showed it armed.
        system_status: HEARTBEAT ``system_status`` (MAV_STATE).
        landed_state: EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE), or None.
        position: The last GLOBAL_POSITION_INT as a place, or None.
        relative_altitude_m: Its altitude above home, m.
        velocity_ned_mps: Its velocity (north, east, down), m/s.
        ekf_flags: The last EKF_STATUS_REPORT / ESTIMATOR_STATUS flags, or None.
        home: The last HOME_POSITION, or None.
        texts: The last STATUSTEXT lines, oldest first.
        first_heartbeat_s: Seconds from the instance's start to its first heartbeat.
        ready_s: Seconds from the start to the first EKF report of an absolute
            horizontal position (:func:`_estimator_ready`), or None.
    """

    heartbeats: int = 0
    messages: int = 0
    signed_messages: int = 0
    custom_mode: int | None = None
    mode: str = ""
    armed: bool = False
    system_status: int = 0
    landed_state: int | None = None
    position: GeodeticPoint | None = None
    relative_altitude_m: float = math.nan
    velocity_ned_mps: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    ekf_flags: int | None = None
    home: GeodeticPoint | None = None
    texts: tuple[str, ...] = ()
    first_heartbeat_s: float | None = None
    ready_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (places as [lat, lon, alt])."""
        out = asdict(self)
        for key in ("position", "home"):
            p = getattr(self, key)
            out[key] = None if p is None else [p.latitude_deg, p.longitude_deg, p.altitude_amsl_m]
        out["relative_altitude_m"] = _finite_or_none(self.relative_altitude_m)
        out["velocity_ned_mps"] = [_finite_or_none(v) for v in self.velocity_ned_mps]
        return out


def _estimator_ready(autopilot: Autopilot, flags: int) -> bool:
    """Whether EKF flags show an absolute horizontal position: ArduPilot's
    EKF_STATUS_REPORT outside constant-position mode; PX4's ESTIMATOR_STATUS without a
    GPS glitch (PX4 sets its constant-position bit whenever it is at rest)."""
    if not flags & EKF_POS_HORIZ_ABS:
        return False
    if autopilot == "ardupilot":
        return not flags & EKF_CONST_POS_MODE
    return not flags & PX4_GPS_GLITCH


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


class _Monitor:
    """The independent observer of one instance: one thread owning one socket, one
    parser and one report file; it publishes :class:`AutopilotReport` snapshots.

    Args:
        autopilot: Which autopilot (mode names, which EKF message, which streams).
        sysid: The autopilot's system id (others are ignored).
        sock: Its socket (ArduCopter: connected by TCP to SERIAL1; PX4: a bound UDP
            socket), which it owns from now on.
        destination: None for TCP; PX4: its GCS link's address, which learns the
            monitor's address from the monitor's first datagram.
        report_path: The JSONL file of every report.
        started_s: ``time.monotonic()`` when the instance started.
        fast_boot: ArduCopter booted fast: :meth:`finish_fast_boot` sets SIM_SPEEDUP to 1
            once the EKF uses GPS.
    """

    def __init__(
        self,
        autopilot: Autopilot,
        sysid: int,
        sock: socket.socket,
        destination: tuple[str, int] | None,
        report_path: Path,
        started_s: float,
        *,
        fast_boot: bool = False,
    ) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        self._mavlink2 = mavlink2
        self.autopilot = autopilot
        self.sysid = sysid
        self._sock = sock
        self._destination = destination
        self._started_s = started_s
        self._parser = mavlink2.MAVLink(None, srcSystem=MONITOR_SYSID, srcComponent=MONITOR_COMPID)
        self._parser.robust_parsing = True
        self._encoder = mavlink2.MAVLink(None, srcSystem=MONITOR_SYSID, srcComponent=MONITOR_COMPID)
        self._file: TextIO = report_path.open("a", encoding="utf-8")
        self._report = AutopilotReport()
        self._texts: deque[str] = deque(maxlen=20)
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._waiters: list[tuple[Callable[[Any], bool], Future[Any]]] = []
        self._stop = threading.Event()
        self.booted = threading.Event()  # its first heartbeat
        self.error: BaseException | None = None
        self._speed_set = not fast_boot
        self._next_requests_s = 0.0
        self._requests_sent = 0
        self._last_flush_s = 0.0
        self._thread = threading.Thread(
            target=self._run, name=f"autopilot-monitor-{sysid}", daemon=True
        )

    def start(self) -> None:
        self._thread.start()

    @property
    def report(self) -> AutopilotReport:
        return self._report

    def ready(self) -> bool:
        """Whether its EKF has reported an absolute horizontal position."""
        return self._report.ready_s is not None

    # -- thread

    def _run(self) -> None:
        try:
            self._sock.settimeout(0.05)
            while not self._stop.is_set():
                self._serve_requests()
                self._receive()
                self._housekeeping()
        except BaseException as e:  # the owner reads it from state()
            self.error = e
        finally:
            self._sock.close()
            self._file.close()
            for _, future in self._waiters:
                if not future.done():
                    future.set_exception(
                        AutopilotSitlError(f"the monitor has stopped: {self.error!r}")
                    )

    def _send(self, msg: Any, encoder: Any = None) -> None:
        data = msg.pack(encoder or self._encoder)
        try:
            if self._destination is None:
                self._sock.sendall(data)
            else:
                self._sock.sendto(data, self._destination)
        except OSError as e:
            if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                raise

    def _receive(self) -> None:
        try:
            data = self._sock.recv(65536)
        except (TimeoutError, BlockingIOError):
            return
        except ConnectionRefusedError:  # PX4 not listening yet
            time.sleep(0.05)
            return
        if not data and self._destination is None:
            raise AutopilotSitlError("the autopilot closed the monitor's connection")
        for msg in self._parser.parse_buffer(data) or ():
            if msg.get_srcSystem() != self.sysid or msg.get_type() == "BAD_DATA":
                continue
            self._handle(msg)

    def _handle(self, msg: Any) -> None:
        now = time.monotonic()
        wall = time.time()
        r = self._report
        kind = msg.get_type()
        signed = bool(msg.get_msgbuf()[0] == 0xFD and msg.get_msgbuf()[2] & 1)
        r = replace(r, messages=r.messages + 1, signed_messages=r.signed_messages + signed)
        if kind == "HEARTBEAT" and msg.type != 6:
            armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            mode = decode_mode(self.autopilot, msg.custom_mode)[1]
            if r.custom_mode != msg.custom_mode or r.armed != armed:
                self._write({"wall_s": wall, "type": "heartbeat", "mode": mode, "armed": armed})
            r = replace(
                r,
                heartbeats=r.heartbeats + 1,
                custom_mode=msg.custom_mode,
                mode=mode,
                armed=armed,
                system_status=msg.system_status,
                first_heartbeat_s=r.first_heartbeat_s or now - self._started_s,
            )
        elif kind == "GLOBAL_POSITION_INT":
            vel = (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
            place = GeodeticPoint.from_mavlink(msg.lat, msg.lon, msg.alt)
            r = replace(
                r,
                position=place,
                relative_altitude_m=msg.relative_alt / 1000.0,
                velocity_ned_mps=vel,
            )
            self._write(
                {
                    "wall_s": wall,
                    "type": "position",
                    "boot_ms": msg.time_boot_ms,
                    "lla": [place.latitude_deg, place.longitude_deg, place.altitude_amsl_m],
                    "relative_alt_m": msg.relative_alt / 1000.0,
                    "velocity_ned_mps": list(vel),
                },
                flush=False,
            )
        elif kind == "EXTENDED_SYS_STATE":
            if r.landed_state != msg.landed_state:
                self._write({"wall_s": wall, "type": "landed", "state": msg.landed_state})
            r = replace(r, landed_state=msg.landed_state)
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            flags = int(msg.flags)
            ready = _estimator_ready(self.autopilot, flags)
            if r.ekf_flags != flags:
                self._write({"wall_s": wall, "type": "ekf", "flags": flags})
            r = replace(
                r,
                ekf_flags=flags,
                ready_s=r.ready_s if r.ready_s is not None or not ready else now - self._started_s,
            )
        elif kind == "HOME_POSITION":
            r = replace(
                r, home=GeodeticPoint.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
            )
        elif kind == "STATUSTEXT":
            text = (
                msg.text
                if isinstance(msg.text, str)
                else bytes(msg.text).decode("ascii", "replace")
            )
            text = text.rstrip("\x00")
            self._texts.append(text)
            r = replace(r, texts=tuple(self._texts))
            self._write({"wall_s": wall, "type": "text", "severity": msg.severity, "text": text})
        self._report = r
        for matches, future in list(self._waiters):
            if matches(msg):
                self._waiters.remove((matches, future))
                if not future.done():
                    future.set_result(msg)

    def _write(self, record: Mapping[str, Any], *, flush: bool = True) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
        if flush:
            self._file.flush()

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now - self._last_flush_s > 0.5:
            self._file.flush()
            self._last_flush_s = now
        r = self._report
        if self._destination is not None and r.heartbeats == 0 and now >= self._next_requests_s:
            # PX4's GCS link sends only to an address it has heard from.
            self._request_streams()
            self._next_requests_s = now + 1.0
            return
        if r.heartbeats and self._requests_sent < 2 and now >= self._next_requests_s:
            self._request_streams()  # twice, 2 s apart: a request may come too early
            self._requests_sent += 1
            self._next_requests_s = now + 2.0
        if r.heartbeats:
            self.booted.set()

    def _request_streams(self) -> None:
        streams = dict(_MONITOR_STREAMS_HZ)
        if self.autopilot == "ardupilot":
            streams.update(_ARDUPILOT_STREAMS_HZ)
        else:
            streams.update(_PX4_STREAMS_HZ)
            streams.update({m: 0.0 for m in _PX4_QUIET})
        for msg_id, hz in streams.items():
            interval = -1.0 if hz <= 0.0 else 1e6 / hz
            self._send(self._command(MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval)))
        self._send(self._command(MAV_CMD_REQUEST_MESSAGE, (49,)))  # GPS_GLOBAL_ORIGIN

    def _command(self, command: int, params: Sequence[float], encoder: Any = None) -> Any:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        return (encoder or self._encoder).command_long_encode(self.sysid, 1, command, 0, *p)

    def _param_set_message(self, name: str, value: float, param_type: int) -> Any:
        wire = value
        if self.autopilot == "px4" and param_type == MAV_PARAM_TYPE_INT32:
            # PX4 takes integer parameters bytewise in the float field.
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return self._encoder.param_set_encode(self.sysid, 1, name.encode("ascii"), wire, param_type)

    def _serve_requests(self) -> None:
        while True:
            try:
                fn, future = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                future.set_result(fn())
            except Exception as e:  # handed to the caller
                future.set_exception(e)

    # -- other threads

    def _on_thread(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        if not self._thread.is_alive():
            raise AutopilotSitlError(f"the monitor of {self.sysid} has stopped: {self.error!r}")
        future: Future[Any] = Future()
        self._requests.put((fn, future))
        try:
            return future.result(timeout_s)
        except FutureTimeout as e:
            raise AutopilotSitlError(f"the monitor of {self.sysid} did not answer") from e

    def _await(
        self,
        send: Callable[[], None],
        matches: Callable[[Any], bool],
        timeout_s: float,
        retries: int,
    ) -> Any | None:
        """Send (and resend ``retries`` times) until a message ``matches``; None if none."""
        per_try = timeout_s / (retries + 1)
        for _ in range(retries + 1):
            future: Future[Any] = Future()

            def post(future: Future[Any] = future) -> None:
                self._waiters.append((matches, future))
                send()

            self._on_thread(post)
            try:
                return future.result(per_try)
            except FutureTimeout:

                def forget(future: Future[Any] = future) -> None:
                    self._waiters = [(m, f) for m, f in self._waiters if f is not future]

                self._on_thread(forget)
        return None

    def set_parameter(self, name: str, value: float, timeout_s: float = 10.0) -> float:
        """Set one parameter; its value as the autopilot echoes it.

        Raises:
            AutopilotSitlError: No echo (an unknown name, or signing refusing the monitor).
        """
        wanted = name.encode("ascii")

        def is_value(msg: Any) -> bool:
            if msg.get_type() != "PARAM_VALUE":
                return False
            pid = msg.param_id
            pid = pid.encode("ascii") if isinstance(pid, str) else bytes(pid)
            return bool(pid.rstrip(b"\x00") == wanted)

        current = self._await(
            lambda: self._send(self._encoder.param_request_read_encode(self.sysid, 1, wanted, -1)),
            is_value,
            timeout_s / 2,
            retries=2,
        )
        if current is None:
            raise AutopilotSitlError(f"sysid {self.sysid}: no parameter {name} (no PARAM_VALUE)")
        param_type = int(current.param_type)
        echo = self._await(
            lambda: self._send(self._param_set_message(name, value, param_type)),
            is_value,
            timeout_s / 2,
            retries=2,
        )
        if echo is None:
            raise AutopilotSitlError(f"sysid {self.sysid}: {name} = {value:g} not echoed")
        got = float(echo.param_value)
        if self.autopilot == "px4" and param_type == MAV_PARAM_TYPE_INT32:
            got = float(struct.unpack("<i", struct.pack("<f", got))[0])
        return got

    def command(
        self,
        command: int,
        params: Sequence[float],
        *,
        signing_key: bytes | None = None,
        timeout_s: float = 3.0,
    ) -> int | None:
        """Send one COMMAND_LONG from the monitor (unsigned, or signed with
        ``signing_key``); the COMMAND_ACK result, or None if no ACK came."""
        encoder = None
        if signing_key is not None:
            encoder = self._mavlink2.MAVLink(
                None, srcSystem=MONITOR_SYSID, srcComponent=MONITOR_COMPID
            )
            encoder.signing.secret_key = signing_key
            encoder.signing.link_id = 7
            encoder.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            encoder.signing.sign_outgoing = True
        ack = self._await(
            lambda: self._send(self._command(command, params, encoder), encoder),
            lambda msg: msg.get_type() == "COMMAND_ACK" and msg.command == command,
            timeout_s,
            retries=0,
        )
        return None if ack is None else int(ack.result)

    def finish_fast_boot(self, timeout_s: float) -> None:
        """With a fast boot: wait for the EKF, then set SIM_SPEEDUP to 1 (echoed)."""
        if self._speed_set:
            return
        deadline = time.monotonic() + timeout_s
        while self._report.ready_s is None:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise AutopilotSitlError(
                    f"sysid {self.sysid}: EKF not using GPS after {timeout_s:.0f} s "
                    f"(flags {self._report.ekf_flags})"
                )
            time.sleep(0.05)
        speed = self.set_parameter(
            "SIM_SPEEDUP", 1.0, timeout_s=max(deadline - time.monotonic(), 4.0)
        )
        if abs(speed - 1.0) > 1e-6:
            raise AutopilotSitlError(f"sysid {self.sysid}: SIM_SPEEDUP stayed {speed:g}")
        self._speed_set = True

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(3.0)


# --------------------------------------------------------------------------- instances


class _Instance:
    """One SITL process in its working directory, in a session of its own."""

    def __init__(
        self,
        argv: Sequence[str],
        *,
        workdir: Path,
        log_name: str,
        env: Mapping[str, str] | None,
        interrupt: signal.Signals,
    ) -> None:
        self.argv = list(argv)
        self.workdir = workdir
        self.log_path = workdir / log_name
        self.interrupt = interrupt
        self.started_s = time.monotonic()
        with self.log_path.open("ab") as log:
            try:
                self.proc = subprocess.Popen(
                    self.argv,
                    cwd=workdir,
                    env=None if env is None else dict(env),
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,  # a terminal's Ctrl-C is for the station
                )
            except OSError as e:
                raise AutopilotSitlError(f"cannot start {argv[0]}: {e}") from e

    def exit_code(self) -> int | None:
        return self.proc.poll()

    def tail(self, lines: int = 8) -> str:
        """The last lines of its console log (for an error message)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return " | ".join(text.strip().splitlines()[-lines:])

    def end(self) -> int | None:
        """Interrupt it, then kill its process group if it lingers; its exit code."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(self.interrupt)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(_END_TIMEOUT_S)
        # Its children (PX4's module clients, if any) are in its own process group.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(_END_TIMEOUT_S)
        return self.proc.returncode


def _connect_tcp(port: int, deadline_s: float, instance: _Instance) -> socket.socket:
    """A TCP connection to 127.0.0.1:``port``, retried until ``deadline_s``."""
    last: OSError | None = None
    while time.monotonic() < deadline_s:
        if instance.exit_code() is not None:
            raise AutopilotSitlError(
                f"{instance.argv[0]} exited with code {instance.exit_code()}: {instance.tail()}"
            )
        try:
            return socket.create_connection(("127.0.0.1", port), timeout=1.0)
        except OSError as e:
            last = e
            time.sleep(0.05)
    raise AutopilotSitlError(f"nothing accepted a connection on 127.0.0.1:{port}: {last}")


def _write_parm(path: Path, parameters: Mapping[str, float]) -> None:
    path.write_text("".join(f"{name} {value:.9g}\n" for name, value in parameters.items()))


_PX4_REMOTE_LINE = "udp_offboard_port_remote=$((14540+px4_instance))"


def _px4_rc_hook(etc: Path, hook_dir: Path, relay_port: int, sysid: int) -> None:
    """PX4's stock ``px4-rc.mavlink`` with the offboard link sent to ``relay_port`` and
    MAV_SYS_ID set to ``sysid`` (the rcS sources the first ``px4-rc.mavlink`` in PATH)."""
    stock = (etc / "init.d-posix" / "px4-rc.mavlink").read_text()
    if _PX4_REMOTE_LINE not in stock:
        raise AutopilotSitlError(
            f"{etc}/init.d-posix/px4-rc.mavlink has no line {_PX4_REMOTE_LINE!r}: "
            "a PX4 other than v1.16's start-up scripts"
        )
    hook_dir.mkdir(parents=True, exist_ok=True)
    (hook_dir / "px4-rc.mavlink").write_text(
        f"# written by groundstation.runtime.autopilot_sitl from {etc}\n"
        f"param set MAV_SYS_ID {sysid}\n"
        + stock.replace(_PX4_REMOTE_LINE, f"udp_offboard_port_remote={relay_port}")
    )


# --------------------------------------------------------------------------- the fleet


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One vehicle of a fleet: its instance, its relay and its autopilot's report.

    Attributes:
        vehicle_id: The mission's name of it.
        sysid: Its system id.
        autopilot: ``"ardupilot"`` or ``"px4"``.
        home: Where it was started.
        workdir: Its working directory (console log, the autopilot's logs, reports).
        exit_code: The instance's exit code, or None while it runs.
        relay: The relay's counters.
        report: What the autopilot last said on the monitor's link.
        monitor_error: Why the monitor stopped, or "".
    """

    vehicle_id: str
    sysid: int
    autopilot: Autopilot
    home: GeodeticPoint
    workdir: Path
    exit_code: int | None
    relay: RelayStats
    report: AutopilotReport
    monitor_error: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "id": self.vehicle_id,
            "sysid": self.sysid,
            "autopilot": self.autopilot,
            "home": [self.home.latitude_deg, self.home.longitude_deg, self.home.altitude_amsl_m],
            "workdir": str(self.workdir),
            "exit_code": self.exit_code,
            "relay": asdict(self.relay),
            "report": self.report.as_dict(),
            "monitor_error": self.monitor_error,
        }


@dataclass(slots=True)
class _Member:
    plan: InstancePlan
    workdir: Path
    instance: _Instance
    monitor: _Monitor | None = None


class AutopilotFleet:
    """Real SITL instances for a mission's vehicles, with a relay and a monitor each.

    Use as a context manager (or call :meth:`close`): every process it started is
    ended on exit, whatever happened; the working directories stay.

    Args:
        mission: The mission whose vehicles the instances stand in for.
        autopilot: ``"ardupilot"`` or ``"px4"`` (every vehicle must name it).
        workdir: Parent of the per-vehicle working directories (created; a new
            temporary directory when None). Reused directories are wiped per vehicle.
        parameters: Autopilot parameters set at boot, by name (ArduCopter: a defaults
            file after copter.parm; PX4: ``PX4_PARAM_*``), over those the mission
            requires (:func:`~groundstation.runtime.sitl.mission_parameters`).
        fast_boot: ArduCopter only: boot at ``ARDUPILOT_FAST_SPEEDUP`` until the EKF
            uses GPS, then run at speed 1 (for tests; a benchmark of readiness boots
            at 1).
        wait_ready: Also wait until each EKF reports an absolute position.
        start_timeout_s: Per step of the start (connect, first heartbeat, readiness).
        binary: The SITL build (default: :func:`find_autopilot`).

    Raises:
        AutopilotNotFound: No SITL build where it was looked for.
        ConfigError: A mission the instances cannot stand in for (:func:`fleet_plan`).
        AutopilotSitlError: An instance that did not start or answer.
    """

    def __init__(
        self,
        mission: Mission,
        autopilot: Autopilot,
        *,
        workdir: Path | None = None,
        parameters: Mapping[str, float] | None = None,
        fast_boot: bool = False,
        wait_ready: bool = False,
        start_timeout_s: float = 60.0,
        binary: AutopilotBinary | None = None,
    ) -> None:
        self.mission = mission
        self.autopilot: Autopilot = autopilot
        self.plans = fleet_plan(mission, autopilot)
        self.binary = binary or find_autopilot(autopilot)
        self.parameters = {**mission_parameters(mission, autopilot), **(parameters or {})}
        self.fast_boot = fast_boot and autopilot == "ardupilot"
        self.root = (
            Path(workdir)
            if workdir is not None
            else Path(tempfile.mkdtemp(prefix=f"gs-{autopilot}-"))
        )
        self.root.mkdir(parents=True, exist_ok=True)
        self._members: list[_Member] = []
        self._hub: _RelayHub | None = None
        self.started_s = time.monotonic()
        try:
            self._start(start_timeout_s, wait_ready)
        except BaseException:
            self.close()
            raise

    # -- start

    def _workdir(self, plan: InstancePlan) -> Path:
        path = self.root / f"{plan.index}-{plan.vehicle_id}"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        return path

    def _start(self, timeout_s: float, wait_ready: bool) -> None:
        relays: dict[str, _Relay] = {}
        taken: set[int] = {p.station_port for p in self.plans}
        deadline = time.monotonic() + timeout_s
        if self.autopilot == "ardupilot":
            for plan in self.plans:
                base = _free_port_block(socket.SOCK_STREAM, (0, 2, 3), taken)
                member = self._start_arducopter(plan, base)
                self._members.append(member)
                upstream = _connect_tcp(base, deadline, member.instance)
                relays[plan.vehicle_id] = _TcpRelay(plan.station_port, upstream)
                serial1 = _connect_tcp(base + 2, deadline, member.instance)
                member.monitor = self._monitor(member, serial1, None)
        else:
            for plan, j in zip(self.plans, _px4_instances(self.plans), strict=True):
                relay_port = _free_port_block(socket.SOCK_DGRAM, (0,), taken)
                relays[plan.vehicle_id] = _UdpRelay(relay_port, plan.station_port, 14580 + j)
                member = self._start_px4(plan, j, relay_port)
                self._members.append(member)
                gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                gcs.bind(("127.0.0.1", 0))
                member.monitor = self._monitor(member, gcs, ("127.0.0.1", 18570 + j))
        self._hub = _RelayHub(relays)
        monitors = [self._monitor_of(m.plan.vehicle_id) for m in self._members]
        for monitor in monitors:
            monitor.start()
        for member, monitor in zip(self._members, monitors, strict=True):
            self._wait(member, monitor.booted.is_set, "no heartbeat", deadline)
        if self.fast_boot:
            for monitor in monitors:
                monitor.finish_fast_boot(max(deadline - time.monotonic(), 1.0))
        if wait_ready:
            ready_deadline = time.monotonic() + timeout_s
            for member, monitor in zip(self._members, monitors, strict=True):
                self._wait(
                    member, monitor.ready, "EKF without an absolute position", ready_deadline
                )

    def _wait(
        self, member: _Member, done: Callable[[], bool], what: str, deadline_s: float
    ) -> None:
        while not done():
            code = member.instance.exit_code()
            if code is not None:
                raise AutopilotSitlError(
                    f"{member.plan.vehicle_id}: {self.binary.executable.name} exited with "
                    f"code {code} (log {member.instance.log_path}): {member.instance.tail()}"
                )
            assert member.monitor is not None
            if member.monitor.error is not None:
                raise AutopilotSitlError(
                    f"{member.plan.vehicle_id}: monitor: {member.monitor.error}"
                ) from member.monitor.error
            if time.monotonic() > deadline_s:
                raise AutopilotSitlError(
                    f"{member.plan.vehicle_id}: {what} after "
                    f"{time.monotonic() - self.started_s:.0f} s (log {member.instance.log_path})"
                )
            time.sleep(0.05)

    def _start_arducopter(self, plan: InstancePlan, base_port: int) -> _Member:
        workdir = self._workdir(plan)
        defaults = str(self.binary.data)
        if self.parameters:
            extra = workdir / "mission.parm"
            _write_parm(extra, self.parameters)
            defaults += f",{extra}"
        h = plan.home
        argv = [
            str(self.binary.executable),
            "--model",
            "quad",
            "--speedup",
            f"{ARDUPILOT_FAST_SPEEDUP if self.fast_boot else 1.0:g}",
            "--base-port",
            str(base_port),
            "-I",
            str(plan.index),
            "--sysid",
            str(plan.sysid),
            "--home",
            f"{h.latitude_deg:.8f},{h.longitude_deg:.8f},{h.altitude_amsl_m:.3f},0",
            "-w",
            "--defaults",
            defaults,
        ]
        instance = _Instance(
            argv, workdir=workdir, log_name="arducopter.log", env=None, interrupt=signal.SIGTERM
        )
        return _Member(plan, workdir, instance)

    def _start_px4(self, plan: InstancePlan, instance_number: int, relay_port: int) -> _Member:
        workdir = self._workdir(plan)
        hooks = workdir / "rc"
        _px4_rc_hook(self.binary.data, hooks, relay_port, plan.sysid)
        h = plan.home
        env = dict(os.environ)
        env.update(
            {
                "PX4_SIM_MODEL": "sihsim_quadx",
                "PX4_HOME_LAT": f"{h.latitude_deg:.8f}",
                "PX4_HOME_LON": f"{h.longitude_deg:.8f}",
                "PX4_HOME_ALT": f"{h.altitude_amsl_m:.3f}",
                "PATH": f"{hooks}{os.pathsep}{env.get('PATH', '')}",
            }
        )
        env.update({f"PX4_PARAM_{k}": f"{v:.9g}" for k, v in self.parameters.items()})
        argv = [
            str(self.binary.executable),
            "-i",
            str(instance_number),
            "-d",
            "-w",
            str(workdir),
            str(self.binary.data),
        ]
        instance = _Instance(
            argv, workdir=workdir, log_name="px4.log", env=env, interrupt=signal.SIGINT
        )
        return _Member(plan, workdir, instance)

    def _monitor(
        self, member: _Member, sock: socket.socket, destination: tuple[str, int] | None
    ) -> _Monitor:
        return _Monitor(
            self.autopilot,
            member.plan.sysid,
            sock,
            destination,
            member.workdir / "reports.jsonl",
            member.instance.started_s,
            fast_boot=self.fast_boot,
        )

    # -- use

    def _member(self, vehicle: str | int) -> _Member:
        for m in self._members:
            if vehicle in (m.plan.vehicle_id, str(m.plan.sysid)) or vehicle == m.plan.sysid:
                return m
        raise AutopilotSitlError(f"no vehicle {vehicle!r} in this fleet")

    def _monitor_of(self, vehicle: str | int) -> _Monitor:
        monitor = self._member(vehicle).monitor
        assert monitor is not None
        return monitor

    def cut(self, vehicle: str | int) -> None:
        """Drop every byte between the station and ``vehicle`` (id or sysid), both ways."""
        assert self._hub is not None
        self._hub.set_cut(self._member(vehicle).plan.vehicle_id, True)

    def restore(self, vehicle: str | int) -> None:
        """Undo :meth:`cut`."""
        assert self._hub is not None
        self._hub.set_cut(self._member(vehicle).plan.vehicle_id, False)

    def set_parameter(self, vehicle: str | int, name: str, value: float) -> float:
        """Set one autopilot parameter over the monitor's link; the echoed value."""
        return float(self._monitor_of(vehicle).set_parameter(name, value))

    def command(
        self,
        vehicle: str | int,
        command: int,
        params: Sequence[float],
        *,
        signing_key: bytes | None = None,
        timeout_s: float = 3.0,
    ) -> int | None:
        """A COMMAND_LONG from the monitor (not the station): its ACK result, or None
        when the autopilot did not answer (as it ignores unsigned commands once signing
        is on)."""
        return self._monitor_of(vehicle).command(
            command, params, signing_key=signing_key, timeout_s=timeout_s
        )

    def state(self) -> list[VehicleState]:
        """Every vehicle's instance, relay and last report."""
        stats = self._hub.stats() if self._hub is not None else {}
        out = []
        for m in self._members:
            monitor = m.monitor
            out.append(
                VehicleState(
                    vehicle_id=m.plan.vehicle_id,
                    sysid=m.plan.sysid,
                    autopilot=self.autopilot,
                    home=m.plan.home,
                    workdir=m.workdir,
                    exit_code=m.instance.exit_code(),
                    relay=stats.get(m.plan.vehicle_id, RelayStats()),
                    report=monitor.report if monitor is not None else AutopilotReport(),
                    monitor_error=""
                    if monitor is None or monitor.error is None
                    else repr(monitor.error),
                )
            )
        return out

    @property
    def running(self) -> bool:
        """Whether every instance and the relay thread still run."""
        return (
            self._hub is not None
            and self._hub.error is None
            and all(m.instance.exit_code() is None for m in self._members)
        )

    @property
    def error(self) -> BaseException | None:
        """Why the fleet is not running, if it is not."""
        if self._hub is not None and self._hub.error is not None:
            return self._hub.error
        for m in self._members:
            code = m.instance.exit_code()
            if code is not None:
                return AutopilotSitlError(
                    f"{m.plan.vehicle_id}: exited with code {code}: {m.instance.tail()}"
                )
        return None

    def close(self) -> dict[str, int | None]:
        """End every instance (idempotent); their exit codes by vehicle id.

        A monitor that still reads its vehicle armed is first given up to
        :data:`MONITOR_HEAR_OUT_S` to hear otherwise: the station may have seen the
        disarm on its own link up to a heartbeat period sooner (an autopilot sends each
        MAVLink link its 1 Hz heartbeat on a phase of its own; 0.8 s apart measured on
        PX4 1.16), and the monitor's record is the autopilot's word on how it ended.
        """
        codes: dict[str, int | None] = {}
        deadline = time.monotonic() + MONITOR_HEAR_OUT_S
        while time.monotonic() < deadline and any(
            m.monitor is not None and m.monitor.report.armed for m in self._members
        ):
            time.sleep(0.05)
        for m in self._members:
            if m.monitor is not None:
                m.monitor.stop()
        for m in self._members:
            codes[m.plan.vehicle_id] = m.instance.end()
        if self._hub is not None:
            self._hub.close()
            self._hub = None
        return codes

    def __enter__(self) -> AutopilotFleet:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------- reports


@dataclass(frozen=True, slots=True)
class PositionReport:
    """One GLOBAL_POSITION_INT as the monitor wrote it.

    Attributes:
        wall_s: Unix time it arrived, s.
        place: Where the autopilot said it was.
        relative_altitude_m: Its altitude above home, m.
        velocity_ned_mps: (north, east, down), m/s.
    """

    wall_s: float
    place: GeodeticPoint
    relative_altitude_m: float
    velocity_ned_mps: tuple[float, float, float]

    @property
    def horizontal_speed_mps(self) -> float:
        return math.hypot(self.velocity_ned_mps[0], self.velocity_ned_mps[1])


def read_reports(workdir: Path) -> Iterator[dict[str, Any]]:
    """Every record of a vehicle's ``reports.jsonl`` (a torn last line is skipped)."""
    path = Path(workdir) / "reports.jsonl"
    with path.open(encoding="utf-8") as f:
        for line in f:
            with contextlib.suppress(json.JSONDecodeError):
                yield json.loads(line)


def read_positions(
    workdir: Path, since_wall_s: float = -math.inf, until_wall_s: float = math.inf
) -> list[PositionReport]:
    """The GLOBAL_POSITION_INT reports of one vehicle between two Unix times."""
    out = []
    for r in read_reports(workdir):
        if r.get("type") == "position" and since_wall_s <= r["wall_s"] <= until_wall_s:
            lat, lon, alt = r["lla"]
            vel = r["velocity_ned_mps"]
            out.append(
                PositionReport(
                    r["wall_s"],
                    GeodeticPoint(lat, lon, alt),
                    r["relative_alt_m"],
                    (vel[0], vel[1], vel[2]),
                )
            )
    return out


REPORT_GRID_S = 0.05
"""Step of the common time grid onto which :func:`reported_flight` interpolates the
vehicles' GLOBAL_POSITION_INT reports (they arrive at 20 Hz, each on its own clock)."""


@dataclass(frozen=True, slots=True)
class ReportedFlight:
    """A time window of a flight as the autopilots themselves reported it (their
    GLOBAL_POSITION_INT on the monitors' links), in the world frame.

    Attributes:
        vehicles: The vehicle ids, in order.
        start_wall_s: Unix time of the window's start.
        t_s: (K,) grid times from the start, s.
        position_enu_m: (K, n, 3) world ENU positions, linearly interpolated.
        speed_mps: (n,) the highest horizontal speed each reported in the window.
        reports: (n,) reports in the window per vehicle.
    """

    vehicles: tuple[str, ...]
    start_wall_s: float
    t_s: FloatArray
    position_enu_m: FloatArray
    speed_mps: FloatArray
    reports: tuple[int, ...]

    def separations_m(self) -> FloatArray:
        """(K,) the smallest horizontal distance between two vehicles at each grid time."""
        xy = self.position_enu_m[:, :, :2]
        n = xy.shape[1]
        if n < 2:
            return np.full(xy.shape[0], np.inf)
        i, j = np.triu_indices(n, 1)
        return np.linalg.norm(xy[:, i] - xy[:, j], axis=2).min(axis=1)

    def pair_distances_m(self, a: str, b: str) -> FloatArray:
        """(K,) the horizontal distance between vehicles ``a`` and ``b`` at each grid time."""
        i, j = self.vehicles.index(a), self.vehicles.index(b)
        xy = self.position_enu_m[:, :, :2]
        return np.asarray(np.linalg.norm(xy[:, i] - xy[:, j], axis=1), dtype=np.float64)

    def closest(self) -> tuple[float, str, str, float]:
        """(distance m, vehicle, vehicle, time s from the start) of the closest approach."""
        xy = self.position_enu_m[:, :, :2]
        best = (math.inf, "", "", math.nan)
        for a in range(len(self.vehicles)):
            for b in range(a + 1, len(self.vehicles)):
                d = np.linalg.norm(xy[:, a] - xy[:, b], axis=1)
                k = int(np.argmin(d))
                if d[k] < best[0]:
                    best = (float(d[k]), self.vehicles[a], self.vehicles[b], float(self.t_s[k]))
        return best

    @property
    def top_speed_mps(self) -> float:
        """The highest horizontal speed any vehicle reported, m/s."""
        return float(max(self.speed_mps)) if len(self.speed_mps) else math.nan


def reported_flight(
    workdirs: Mapping[str, Path],
    origin: GeodeticPoint,
    since_wall_s: float,
    until_wall_s: float,
) -> ReportedFlight:
    """The autopilots' own account of ``[since_wall_s, until_wall_s]`` (Unix times).

    Args:
        workdirs: Each vehicle's working directory (its ``reports.jsonl``), by id.
        origin: The world origin (positions are ENU about it).
        since_wall_s: Start of the window.
        until_wall_s: End of the window.

    Raises:
        AutopilotSitlError: A vehicle with fewer than two reports in the window.
    """
    grid = np.arange(since_wall_s, until_wall_s, REPORT_GRID_S)
    tracks, speeds, counts = [], [], []
    for vid, workdir in workdirs.items():
        # one report either side of the window, so the grid's ends interpolate
        reports = read_positions(workdir, since_wall_s - 1.0, until_wall_s + 1.0)
        inside = [r for r in reports if since_wall_s <= r.wall_s <= until_wall_s]
        if len(reports) < 2 or not inside:
            raise AutopilotSitlError(
                f"{vid}: {len(reports)} GLOBAL_POSITION_INT reports in the window"
            )
        t = np.array([r.wall_s for r in reports])
        enu = np.array([geodetic_to_enu(r.place, origin) for r in reports])
        tracks.append(np.stack([np.interp(grid, t, enu[:, c]) for c in range(3)], axis=1))
        speeds.append(max(r.horizontal_speed_mps for r in inside))
        counts.append(len(inside))
    return ReportedFlight(
        vehicles=tuple(workdirs),
        start_wall_s=since_wall_s,
        t_s=grid - since_wall_s,
        position_enu_m=np.stack(tracks, axis=1),
        speed_mps=np.array(speeds),
        reports=tuple(counts),
    )


# --------------------------------------------------------------------------- the child process

_ARITY = {
    "cut": 1,
    "restore": 1,
    "state": 0,
    "param": 3,
    "command": 9,
    "signed-command": 10,
    "quit": 0,
}


def execute_command(fleet: AutopilotFleet, line: str) -> tuple[str, bool]:
    """Run one stdin command against ``fleet``: (the answer line, whether to quit)."""
    words = line.split()
    if not words:
        return "error empty command", False
    name, args = words[0], words[1:]
    if name not in _ARITY:
        return f"error unknown command {name!r}", False
    if len(args) != _ARITY[name]:
        return f"error {name} takes {_ARITY[name]} argument(s), got {len(args)}", False
    try:
        if name == "quit":
            return "ok quit", True
        if name == "state":
            vehicles = [s.as_dict() for s in fleet.state()]
            return "ok state " + json.dumps({"vehicles": vehicles}, separators=(",", ":")), False
        if name == "cut":
            fleet.cut(args[0])
        elif name == "restore":
            fleet.restore(args[0])
        elif name == "param":
            value = fleet.set_parameter(args[0], args[1], float(args[2]))
            return f"ok param {args[0]} {args[1]} {value:.9g}", False
        else:
            key = bytes.fromhex(args.pop(1)) if name == "signed-command" else None
            result = fleet.command(
                args[0], int(args[1]), [float(a) for a in args[2:]], signing_key=key
            )
            return f"ok {name} {args[0]} {args[1]} {'none' if result is None else result}", False
    except (AutopilotSitlError, ValueError) as e:
        return f"error {name}: {e}", False
    return f"ok {' '.join(words)}", False


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m groundstation.runtime.autopilot_sitl``."""
    ap = argparse.ArgumentParser(
        prog="python -m groundstation.runtime.autopilot_sitl",
        description="Real ArduCopter or PX4 SITL instances for a mission's vehicles, with "
        "a fault-injection relay each; commands on stdin (cut ID, restore ID, state, "
        "param ID NAME VALUE, command ID CMD P1..P7, signed-command ID KEYHEX CMD P1..P7, "
        "quit).",
    )
    ap.add_argument("mission", help="mission TOML file or built-in mission name")
    ap.add_argument("--autopilot", choices=AUTOPILOTS, default=None)
    ap.add_argument("--workdir", type=Path, default=None, help="parent of the working dirs")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--fast-boot", action="store_true", help="ArduCopter: boot at speedup 10")
    ap.add_argument("--wait-ready", action="store_true", help="wait until every EKF is ready")
    ap.add_argument("--start-timeout", type=float, default=90.0, help="seconds per start step")
    ap.add_argument(
        "--own-session",
        action="store_true",
        help="leave the terminal's process group: a Ctrl-C there is for the parent station",
    )
    return ap


def mission_autopilot(mission: Mission) -> Autopilot:
    """The one autopilot that every vehicle of ``mission`` names.

    Raises:
        ConfigError: Vehicles of different autopilots.
    """
    kinds = {v.autopilot for v in mission.vehicles}
    if len(kinds) != 1:
        raise ConfigError(mission.source, "vehicles", f"one autopilot for all, got {sorted(kinds)}")
    return cast(Autopilot, kinds.pop())


def main(argv: Sequence[str] | None = None) -> int:
    """Run a fleet until ``quit``, end of stdin, SIGTERM or SIGINT.

    Prints ``vehicle ID SYSID ADDRESS LAT,LON,ALT WORKDIR`` per vehicle, then ``ready``;
    answers each stdin command with one ``ok ...`` or ``error ...`` line. End of stdin
    (the parent is gone) ends the fleet too.

    Returns:
        0 on a clean exit, 1 if the fleet could not start or died, 2 on a bad argument.
    """
    args = build_parser().parse_args(None if argv is None else list(argv))
    try:
        mission = resolve_mission(args.mission)
        autopilot = args.autopilot or mission_autopilot(mission)
        parameters = parse_parameter_items(args.param)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.own_session:
        os.setsid()  # the parent lands the vehicles on a Ctrl-C; the autopilots fly on
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    try:
        fleet = AutopilotFleet(
            mission,
            autopilot,
            workdir=args.workdir,
            parameters=parameters,
            fast_boot=args.fast_boot,
            wait_ready=args.wait_ready,
            start_timeout_s=args.start_timeout,
        )
    except GroundStationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ConfigError) else 1
    try:
        for s in fleet.state():
            spec = next(v for v in mission.vehicles if v.vehicle_id == s.vehicle_id)
            h = s.home
            print(
                f"vehicle {s.vehicle_id} {s.sysid} {spec.address} "
                f"{h.latitude_deg:.8f},{h.longitude_deg:.8f},{h.altitude_amsl_m:.2f} {s.workdir}"
            )
        print("ready", flush=True)

        def serve() -> None:
            for line in sys.stdin:
                if not line.strip():
                    continue
                answer, quit_now = execute_command(fleet, line)
                print(answer, flush=True)
                if quit_now:
                    break
            stop.set()  # quit, or the parent closed our stdin

        threading.Thread(target=serve, name="autopilot-stdin", daemon=True).start()
        while not stop.wait(0.5):
            if not fleet.running:
                print(f"error: fleet died: {fleet.error}", file=sys.stderr, flush=True)
                return 1
        return 0
    finally:
        fleet.close()


class AutopilotSitlProcess(SimProcess):
    """A fleet in a child process (``python -m groundstation.runtime.autopilot_sitl``).

    The same stdin protocol as :class:`~groundstation.runtime.sitl.SitlProcess`
    (``cut``, ``restore``, ``state``, ...). The child runs in a session of its own (a
    Ctrl-C at the terminal is the station's to handle), and ends its instances when
    its stdin closes, so a parent that dies takes the autopilots with it.

    Args:
        mission: The mission (its ``source`` must be a file or a built-in name).
        autopilot: ``"ardupilot"`` or ``"px4"``.
        prefix: A command to run the child under (e.g. :attr:`PrivateNetwork.prefix`).
        workdir: Parent of the working directories (default: a new temporary one).
        parameters: Autopilot parameters set at boot.
        fast_boot: ArduCopter: boot at speedup 10, fly at 1.
        wait_ready: Wait until every EKF reports an absolute position.
        start_timeout_s: How long to wait for ``ready``.
        extra_args: Further options of the child (``--param NAME=VALUE``, ...).

    Attributes:
        vehicles: Per vehicle id: (sysid, station address, home, working directory).
    """

    def __init__(
        self,
        mission: Mission,
        autopilot: Autopilot,
        *,
        prefix: Sequence[str] = (),
        workdir: Path | None = None,
        parameters: Mapping[str, float] | None = None,
        fast_boot: bool = False,
        wait_ready: bool = False,
        start_timeout_s: float = 120.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        fleet_plan(mission, autopilot)  # refuse a mission before starting anything
        find_autopilot(autopilot)
        self.autopilot: Autopilot = autopilot
        builtin = re.fullmatch(r"<builtin:(.+)>", mission.source)
        argv = [
            *prefix,
            sys.executable,
            "-m",
            "groundstation.runtime.autopilot_sitl",
            builtin.group(1) if builtin else mission.source,
            "--autopilot",
            autopilot,
            "--start-timeout",
            f"{start_timeout_s:g}",
            "--own-session",
        ]
        if workdir is not None:
            argv += ["--workdir", str(workdir)]
        argv += [f"--param={k}={v:.9g}" for k, v in (parameters or {}).items()]
        if fast_boot:
            argv.append("--fast-boot")
        if wait_ready:
            argv.append("--wait-ready")
        argv += list(extra_args)
        super().__init__(argv, start_timeout_s=start_timeout_s + 10.0)
        self.vehicles: dict[str, tuple[int, str, GeodeticPoint, Path]] = {}
        for line in self.banner:
            words = line.split()
            if len(words) == 6 and words[0] == "vehicle":
                lat, lon, alt = (float(x) for x in words[4].split(","))
                self.vehicles[words[1]] = (
                    int(words[2]),
                    words[3],
                    GeodeticPoint(lat, lon, alt),
                    Path(words[5]),
                )

    def workdir(self, vehicle_id: str) -> Path:
        """The working directory of one vehicle's instance."""
        return self.vehicles[vehicle_id][3]


SITL_KINDS = ("sim", *AUTOPILOTS)
"""What ``--sitl`` may start: the project's simulator, or real ArduCopter / PX4 SITL."""


def start_sitl(mission: Mission, kind: str, extra_args: Sequence[str] = ()) -> SimProcess:
    """Start what stands in for ``mission``'s vehicles: ``"sim"`` the project's simulator
    (:func:`~groundstation.runtime.sitl.start_simulation`), ``"ardupilot"`` or ``"px4"``
    real SITL instances (:class:`AutopilotSitlProcess`); ``extra_args`` go to its
    command line.

    Raises:
        ConfigError: A mission it cannot stand in for, or an unknown ``kind``.
        AutopilotNotFound: No SITL build of that autopilot.
    """
    if kind == "sim":
        return start_simulation(mission, extra_args=extra_args)
    if kind not in AUTOPILOTS:
        raise ConfigError("<arguments>", "sitl", f"one of {', '.join(SITL_KINDS)}, got {kind!r}")
    return AutopilotSitlProcess(mission, cast(Autopilot, kind), extra_args=extra_args)


# --------------------------------------------------------------------------- namespaces


# The holder: bring up loopback (SIOCSIFFLAGS: IFF_UP | IFF_LOOPBACK | IFF_RUNNING; no
# need for iproute2), say so, then live until stdin closes.
_HOLDER = """
import fcntl, socket, struct, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
fcntl.ioctl(s, 0x8914, struct.pack("16sH22x", b"lo", 0x1 | 0x8 | 0x40))
print("up", flush=True)
sys.stdin.read()
"""


class PrivateNetwork:
    """A network namespace of its own with only loopback, held open by a small process.

    Commands run inside with :attr:`prefix` (``nsenter`` into the holder's namespace),
    so a fleet started once can be flown by any number of stations. As root the
    holder is ``unshare --net``; otherwise ``unshare --user --map-root-user --net``
    (an unprivileged user namespace). The namespace goes when the holder and every
    process inside have ended; the holder ends when :meth:`close` closes its stdin,
    or when this process dies.

    Raises:
        AutopilotSitlError: ``unshare`` or ``nsenter`` (util-linux) is missing, or the
            kernel refuses the namespace (the reason is in the message).
    """

    def __init__(self) -> None:
        missing = [tool for tool in ("unshare", "nsenter") if shutil.which(tool) is None]
        if missing:
            raise AutopilotSitlError(f"no private network namespace: {', '.join(missing)} missing")
        root = os.geteuid() == 0
        unshare = (
            ["unshare", "--net"] if root else ["unshare", "--user", "--map-root-user", "--net"]
        )
        self._holder = subprocess.Popen(
            [*unshare, sys.executable, "-c", _HOLDER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self._holder.stdout is not None
        line = self._holder.stdout.readline().strip()
        if line != "up":
            err = self._holder.stderr.read() if self._holder.stderr else ""
            self.close()
            raise AutopilotSitlError(f"no private network namespace: {err.strip() or 'refused'}")
        pid = self._holder.pid
        self.prefix: tuple[str, ...] = (
            ("nsenter", f"--net=/proc/{pid}/ns/net")
            if root
            else ("nsenter", "--target", str(pid), "--user", "--net", "--preserve-credentials")
        )

    def run(self, argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
        """Run one command inside (``subprocess.run`` arguments, text mode)."""
        return subprocess.run([*self.prefix, *argv], text=True, check=False, **kwargs)

    def close(self) -> None:
        """Let the namespace go (idempotent): close the holder's stdin and reap it."""
        if self._holder.poll() is None:
            with contextlib.suppress(OSError):
                if self._holder.stdin is not None:
                    self._holder.stdin.close()
            try:
                self._holder.wait(5.0)
            except subprocess.TimeoutExpired:
                self._holder.kill()
                self._holder.wait(5.0)
        for stream in (self._holder.stdout, self._holder.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> PrivateNetwork:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def private_network_missing() -> str | None:
    """Why no :class:`PrivateNetwork` can be made here, or None if one can."""
    try:
        PrivateNetwork().close()
    except AutopilotSitlError as e:
        return str(e)
    return None


__all__ = [
    "ARDUPILOT_ENV",
    "AUTOPILOTS",
    "PX4_ENV",
    "SITL_KINDS",
    "AutopilotBinary",
    "AutopilotFleet",
    "AutopilotNotFound",
    "AutopilotReport",
    "AutopilotSitlError",
    "AutopilotSitlProcess",
    "InstancePlan",
    "PositionReport",
    "PrivateNetwork",
    "RelayStats",
    "VehicleState",
    "autopilot_missing",
    "find_autopilot",
    "fleet_plan",
    "main",
    "mission_autopilot",
    "private_network_missing",
    "read_positions",
    "read_reports",
    "reported_flight",
    "start_sitl",
    "world_origin",
]


if __name__ == "__main__":
    sys.exit(main())
