"""Start a mission's simulated MAVLink vehicles as a separate process.

The vehicles run in ``python -m sim.sitl`` (real MAVLink 2 over UDP on 127.0.0.1, like
an ArduCopter SITL). :class:`SitlProcess` starts it with the mission's vehicles (ports,
system ids, homes: the mission's world origin, or
:data:`~groundstation.geodesy.DEFAULT_WORLD_ORIGIN`, plus each ``start_m``; each vehicle
then sets its own EKF origin at its home), waits until it is ready, and offers its fault-injection
commands (``cut``, ``pose-off``, ``battery``, ``push``, ``garbage``, ``state``) for
tests and demonstrations.
"""

from __future__ import annotations

import contextlib
import json
import queue
import random
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from bridges.mavlink.frames import enu_to_ned
from groundstation.errors import ConfigError, GroundStationError
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN, GeodeticPoint
from groundstation.missions import Mission

_ADDRESS = re.compile(r"^udpout:127\.0\.0\.1:(\d+)$")


class SitlError(GroundStationError):
    """The simulated vehicles could not be started or did not answer."""


@dataclass(frozen=True, slots=True)
class SitlLayout:
    """Where the simulated vehicles of a mission listen.

    Attributes:
        base_port: UDP port of the first vehicle (the others follow in order).
        first_sysid: System id of the first vehicle (the others follow in order).
        positions_ned_m: (n, 2) start positions, NED about ``world_origin`` (m).
        world_origin: Where the positions are measured from: the mission's world origin,
            or :data:`DEFAULT_WORLD_ORIGIN` (with an anchor vehicle that is then where
            the world frame ends up, since the anchor's home is its start_m about it).
    """

    base_port: int
    first_sysid: int
    positions_ned_m: tuple[tuple[float, float], ...]
    world_origin: GeodeticPoint = DEFAULT_WORLD_ORIGIN


def free_udp_ports(count: int, attempts: int = 50) -> int:
    """A base port such that base..base+count-1 are free UDP ports on 127.0.0.1 now
    (for simulated vehicles started by tests and benchmarks)."""
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randrange(20000, 60000 - count)
        socks: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise SitlError(f"no {count} consecutive free UDP ports found")


def sitl_layout(mission: Mission) -> SitlLayout:
    """The layout of simulated vehicles that a mission's addresses describe.

    Raises:
        ConfigError: A vehicle whose address is not ``udpout:127.0.0.1:PORT`` with
            consecutive ports and system ids in mission order.
    """
    ports, sysids = [], []
    for i, v in enumerate(mission.vehicles):
        m = _ADDRESS.match(v.address)
        if m is None or v.bridge != "mavlink":
            raise ConfigError(
                mission.source,
                f"vehicles[{i}].address",
                f"simulated vehicles need udpout:127.0.0.1:PORT addresses, got {v.address!r}",
            )
        ports.append(int(m.group(1)))
        sysids.append(v.sysid)
    for i in range(1, len(ports)):
        if ports[i] != ports[0] + i:
            raise ConfigError(
                mission.source,
                f"vehicles[{i}].address",
                "simulated vehicles need consecutive ports",
            )
        if sysids[i] != sysids[0] + i:
            raise ConfigError(
                mission.source, f"vehicles[{i}].sysid", "simulated vehicles need consecutive sysids"
            )
    positions = []
    for v in mission.vehicles:
        ned = enu_to_ned([float(v.start_enu_m[0]), float(v.start_enu_m[1]), 0.0])
        positions.append((float(ned[0]), float(ned[1])))
    origin = mission.world.origin or DEFAULT_WORLD_ORIGIN
    return SitlLayout(ports[0], sysids[0], tuple(positions), origin)


class SimProcess:
    """Simulated vehicles in a child process that prints ``ready`` and then answers
    one stdin command per line with ``ok ...`` or ``error ...``.

    Use as a context manager; the process is always ended on exit.

    Args:
        argv: The command line.
        start_timeout_s: How long to wait for the ``ready`` line.
    """

    def __init__(self, argv: Sequence[str], *, start_timeout_s: float = 20.0) -> None:
        self.banner: list[str] = []
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        try:
            self._proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
        except OSError as e:
            raise SitlError(f"cannot start the simulated vehicles: {e}") from e
        self._stderr: list[str] = []
        threading.Thread(target=self._read_stdout, name="sitl-stdout", daemon=True).start()
        threading.Thread(target=self._read_stderr, name="sitl-stderr", daemon=True).start()
        deadline = time.monotonic() + start_timeout_s
        while True:
            line = self._next_line(deadline)
            if line is None:
                self.close()
                raise SitlError(
                    "simulated vehicles did not become ready: " + " | ".join(self._stderr[-5:])
                )
            if line.strip() == "ready":
                break
            self.banner.append(line)

    def _read_stdout(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _read_stderr(self) -> None:
        assert self._proc.stderr is not None
        for line in self._proc.stderr:
            self._stderr.append(line.rstrip("\n"))
            del self._stderr[:-50]

    def _next_line(self, deadline_s: float) -> str | None:
        timeout = deadline_s - time.monotonic()
        if timeout <= 0.0:
            return None
        try:
            return self._lines.get(timeout=timeout)
        except queue.Empty:
            return None

    def command(self, line: str, timeout_s: float = 5.0) -> str:
        """Send one stdin command and return its ``ok ...`` reply.

        Raises:
            SitlError: The process answered ``error ...``, ended, or did not answer.
        """
        with self._lock:
            if self._proc.poll() is not None or self._proc.stdin is None:
                raise SitlError(f"simulated vehicles have exited (code {self._proc.returncode})")
            try:
                self._proc.stdin.write(line.strip() + "\n")
                self._proc.stdin.flush()
            except OSError as e:
                raise SitlError(f"cannot write to the simulated vehicles: {e}") from e
            deadline = time.monotonic() + timeout_s
            while True:
                reply = self._next_line(deadline)
                if reply is None:
                    raise SitlError(f"no answer to {line!r}")
                if reply.startswith("error"):
                    raise SitlError(f"{line!r}: {reply}")
                if reply.startswith("ok") or reply.startswith("{"):
                    return reply

    def state(self) -> dict[str, Any]:
        """Every simulated vehicle's state (the ``state`` command's JSON)."""
        reply = self.command("state")
        text = reply[reply.index("{") :] if "{" in reply else reply
        try:
            out = json.loads(text)
        except json.JSONDecodeError as e:
            raise SitlError(f"state is not JSON: {reply!r}") from e
        if not isinstance(out, dict):
            raise SitlError(f"state is not a JSON object: {reply!r}")
        return out

    def close(self) -> None:
        """Ask the process to quit, then make sure it has (idempotent)."""
        if self._proc.poll() is None:
            try:
                if self._proc.stdin is not None:
                    self._proc.stdin.write("quit\n")
                    self._proc.stdin.flush()
            except OSError:
                pass  # already gone
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5.0)
        for stream in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):  # a pipe of a dead process
                    stream.close()

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


class SitlProcess(SimProcess):
    """The simulated autopilots of a mission (``python -m sim.sitl``), each with its
    vehicle's personality (``autopilot = "ardupilot"`` or ``"px4"``).

    Args:
        mission: The mission whose vehicles to simulate (MAVLink vehicles on
            consecutive ``udpout:127.0.0.1`` ports with consecutive sysids).
        extra_args: Further ``sim.sitl`` options (e.g. ``["--ready-after", "1.0"]``).
        start_timeout_s: How long to wait for the ``ready`` line.
        configure: Start the vehicles with the parameter values the mission's
            ``[parameters.<autopilot>]`` require, as an operator configures real ones;
            False: with the personality's defaults (what pre-arm must refuse).
    """

    def __init__(
        self,
        mission: Mission,
        *,
        extra_args: Sequence[str] = (),
        start_timeout_s: float = 20.0,
        configure: bool = True,
    ) -> None:
        layout = sitl_layout(mission)
        self.layout = layout
        positions = ";".join(f"{n:.3f},{e:.3f}" for n, e in layout.positions_ned_m)
        argv = [
            sys.executable,
            "-m",
            "sim.sitl",
            "--vehicles",
            str(len(mission.vehicles)),
            "--base-port",
            str(layout.base_port),
            "--first-sysid",
            str(layout.first_sysid),
            "--positions-ned",
            positions,
            # One word with "=": a southern latitude would read as an option.
            "--origin="
            + ",".join(
                f"{v:.9f}"
                for v in (
                    layout.world_origin.latitude_deg,
                    layout.world_origin.longitude_deg,
                    layout.world_origin.altitude_amsl_m,
                )
            ),
            "--autopilot",
            ",".join(v.autopilot for v in mission.vehicles),  # each its own personality
            # configured as the mission requires, as an operator configures real ones
            *(f"--param={k}={v:.9g}" for k, v in (_required(mission) if configure else {}).items()),
            *extra_args,
        ]
        # A mission that installs its key meets vehicles without one, as out of the box.
        install = mission.signing_install
        if mission.signing_key is not None and not install and "--signing-key" not in extra_args:
            argv += ["--signing-key", mission.signing_key.hex()]
        super().__init__(argv, start_timeout_s=start_timeout_s)


_CF_URI = re.compile(r"^udp://127\.0\.0\.1:(\d+)$")


class ExperimentProcess(SimProcess):
    """Simulated Crazyflies, their simulated mocap stream and the mission's tracked
    obstacle (``python -m sim.experiment``): the paper's Vicon rig in one process.

    Args:
        mission: A mission of Crazyflies on consecutive ``udp://127.0.0.1`` ports with
            ``[mocap] system = "sim"``.
        extra_args: Further ``sim.experiment`` options.
        start_timeout_s: How long to wait for the ``ready`` line.

    Raises:
        ConfigError: A mission the simulator cannot stand in for.
    """

    def __init__(
        self,
        mission: Mission,
        *,
        extra_args: Sequence[str] = (),
        start_timeout_s: float = 20.0,
    ) -> None:
        ports = []
        for i, v in enumerate(mission.vehicles):
            m = _CF_URI.match(v.address)
            if v.bridge != "crazyflie" or m is None:
                raise ConfigError(
                    mission.source,
                    f"vehicles[{i}].address",
                    f"simulated Crazyflies need udp://127.0.0.1:PORT, got {v.address!r}",
                )
            ports.append(int(m.group(1)))
            if i and ports[i] != ports[0] + i:
                raise ConfigError(
                    mission.source, f"vehicles[{i}].address", "need consecutive ports"
                )
        mocap = mission.mocap
        if mocap is None or mocap.system != "sim":
            raise ConfigError(mission.source, "mocap.system", 'simulation needs system = "sim"')
        argv = [
            sys.executable,
            "-m",
            "sim.experiment",
            "--crazyflies",
            str(len(mission.vehicles)),
            "--base-port",
            str(ports[0]),
            "--positions",
            ";".join(f"{v.start_enu_m[0]:.3f},{v.start_enu_m[1]:.3f}" for v in mission.vehicles),
            "--names",
            ",".join(v.body for v in mission.vehicles),
            "--mocap-port",
            mocap.address.rsplit(":", 1)[1],
            "--mocap-rate",
            f"{mocap.rate_hz:g}",
        ]
        for t in mission.tracked_obstacles[:1]:
            o = mission.obstacles[t.index]
            argv += [
                "--obstacle",
                f"{t.body}:{o.position_m[0]:g},{o.position_m[1]:g}:"
                f"{o.velocity_mps[0]:g},{o.velocity_mps[1]:g}",
            ]
        super().__init__([*argv, *extra_args], start_timeout_s=start_timeout_s)


def start_obstacle_with_flock(
    sim: SimProcess | None, mission: Mission, flock_started: threading.Event
) -> None:
    """In a simulated Crazyflie rig, set the tracked obstacle moving when flocking
    starts (x_o(0) at the flock's t = 0, as in the paper's experiment)."""
    if not isinstance(sim, ExperimentProcess) or not mission.tracked_obstacles:
        return
    rig = sim

    def go() -> None:
        if flock_started.wait(timeout=3600.0):
            rig.command("obstacle-go")

    threading.Thread(target=go, name="obstacle-go", daemon=True).start()


def mission_parameters(mission: Mission, autopilot: str) -> dict[str, float]:
    """Parameter values that meet the mission's ``[parameters.<autopilot>]`` rules: each
    SITL vehicle started for a mission is configured as the mission requires, as an
    operator would have configured a real one. A rule's exact value; the first of
    ``one_of``; the middle of two bounds, else the one bound given."""
    out: dict[str, float] = {}
    for rule in mission.parameters.for_autopilot(autopilot):
        if rule.equals is not None:
            out[rule.name] = rule.equals
        elif rule.one_of:
            out[rule.name] = rule.one_of[0]
        elif rule.minimum is not None and rule.maximum is not None:
            out[rule.name] = 0.5 * (rule.minimum + rule.maximum)
        elif rule.minimum is not None:
            out[rule.name] = rule.minimum
        elif rule.maximum is not None:
            out[rule.name] = rule.maximum
    return out


def _required(mission: Mission) -> dict[str, float]:
    """The parameter values the mission's ``[parameters.<autopilot>]`` require, for the
    autopilot its simulated MAVLink vehicles are (the first one's; one kind a fleet)."""
    kinds = {v.autopilot for v in mission.vehicles if v.bridge == "mavlink"}
    if len(kinds) != 1:
        return {}
    (kind,) = kinds
    return mission_parameters(mission, kind)


SIMULATORS: dict[str, Callable[[Mission, Sequence[str]], SimProcess]] = {
    "mavlink": lambda mission, extra: SitlProcess(mission, extra_args=extra),
    "crazyflie": lambda mission, extra: ExperimentProcess(mission, extra_args=extra),
}
"""What stands in for a mission of one bridge kind (the kind's name, ``bridges.kinds``):
simulated ArduCopter / PX4 vehicles over MAVLink, or simulated Crazyflies with their mocap
rig. A new kind with a simulator adds its entry here."""


def start_simulation(mission: Mission, extra_args: Sequence[str] = ()) -> SimProcess:
    """The simulator that stands in for a mission's vehicles (and mocap), by their kind.

    Raises:
        ConfigError: Vehicles of more than one kind, or of a kind without a simulator.
    """
    kinds = sorted({v.bridge for v in mission.vehicles})
    if len(kinds) != 1:
        raise ConfigError(
            mission.source,
            "vehicles",
            "one simulator stands in for one kind of vehicle; this mission has "
            + " and ".join(kinds),
        )
    start = SIMULATORS.get(kinds[0])
    if start is None:
        raise ConfigError(
            mission.source,
            "vehicles[0].bridge",
            f"no simulator stands in for {kinds[0]} vehicles (simulated: {', '.join(SIMULATORS)})",
        )
    return start(mission, extra_args)


__all__ = [
    "SIMULATORS",
    "ExperimentProcess",
    "SimProcess",
    "SitlError",
    "SitlLayout",
    "SitlProcess",
    "free_udp_ports",
    "mission_parameters",
    "sitl_layout",
    "start_obstacle_with_flock",
    "start_simulation",
]
