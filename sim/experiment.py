"""The paper's experiment rig in one process: N Crazyflies, their mocap stream, one obstacle.

``python -m sim.experiment --crazyflies N`` runs a
:class:`~sim.crazyflie.CrazyflieSimServer` (cflib connects to each vehicle at
``udp://127.0.0.1:PORT``) and a :class:`~sim.mocap.SimMocapServer` on 127.0.0.1 that
streams the vehicles' true poses (:func:`~sim.mocap.crazyflie_source`) plus, optionally,
one obstacle: a rigid body that stands at its start until ``obstacle-go`` and then moves
at a constant velocity in the plane at a fixed height (world frame, z up, metres). A
ground station flies the flock
through the Crazyflies and sees both the flock and the obstacle through the mocap, as
in the paper's experiments.

On start it prints one line per Crazyflie, ``crazyflie NAME udp://127.0.0.1:PORT``,
then ``mocap udp://127.0.0.1:PORT``, then ``ready`` (flushed), and from then on reads
commands from stdin, one per line, answering each with one line on stdout that starts
with ``ok`` or ``error``:

==================================  ===============================================
``cut NAME``                        drop all traffic of Crazyflie NAME (link loss)
``restore NAME``                    undo ``cut``
``loss NAME FRACTION``              drop that share of its outgoing packets
``battery NAME VOLTS``              set its battery voltage
``push NAME AX AY AZ``              constant disturbance acceleration, world, m/s²
``reboot NAME``                     power-cycle it (clears an emergency-stop lock)
``mocap-dropout BODY SECONDS``      leave the body out of the frames that long
                                    (``inf``: until ``mocap-restore``)
``mocap-occlude BODY SECONDS``      send it flagged "not tracked" (NaN) that long
``mocap-restore BODY``              end a dropout or occlusion now
``mocap-nan BODY FRAMES``           NaN position and attitude in the next FRAMES frames
``mocap-swap BODY1 BODY2 FRAMES``   the two bodies' names swapped for FRAMES frames
``mocap-rename BODY NEW FRAMES``    the body sent as NEW for FRAMES frames
``mocap-noise BODY SIGMA``          Gaussian position noise, m per axis (0: off)
``mocap-body-latency BODY SECONDS`` the body's sample that much older
``mocap-latency SECONDS``           every frame held back that long
``mocap-rate HZ``                   the frame rate
``mocap-pause`` / ``mocap-resume``  stop / restart the stream
``obstacle-go``                     the obstacle starts moving (again: no change)
``state``                           ``ok state {json}``: one line, see :func:`state_json`
``quit``                            ``ok quit``, then exit 0
==================================  ===============================================

Successful answers echo the command (``ok mocap-nan cf1 5``); failures say why
(``error unknown body cf9``). End of stdin is not a quit (a parent may close it): the
process then runs until ``quit``, SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

from groundstation.errors import ConfigError
from sim.crazyflie import (
    DEFAULT_BASE_PORT,
    CrazyflieConfig,
    CrazyflieSimServer,
    grid_positions,
)
from sim.crazyflie import (
    execute_command as execute_crazyflie_command,
)
from sim.mocap import (
    BodySample,
    SimMocapError,
    SimMocapServer,
    crazyflie_source,
    yaw_sample,
)
from sim.process import parse_command, serve_process

ARGUMENTS_SOURCE = "<arguments>"
DEFAULT_OBSTACLE_HEIGHT_M = 0.5
MAX_CRAZYFLIES = 100


# ====================================================================== the obstacle


@dataclass(frozen=True, slots=True)
class ObstacleConfig:
    """A rigid body moving at constant velocity in the plane (world frame, z up).

    Attributes:
        name: Its mocap rigid-body name.
        start_xy_m: (x, y) where it stands until it starts, m.
        velocity_xy_mps: (vx, vy) once started, m/s.
        height_m: Its constant height z, m.

    Raises:
        ConfigError: On an empty or too long name or a non-finite number.
    """

    name: str
    start_xy_m: tuple[float, float]
    velocity_xy_mps: tuple[float, float] = (0.0, 0.0)
    height_m: float = DEFAULT_OBSTACLE_HEIGHT_M

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not 1 <= len(self.name.encode("utf-8")) <= 64:
            raise ConfigError(ARGUMENTS_SOURCE, "obstacle.name", "must be 1..64 UTF-8 bytes")
        if any(c.isspace() for c in self.name):
            raise ConfigError(ARGUMENTS_SOURCE, "obstacle.name", "must not contain spaces")
        for key in ("start_xy_m", "velocity_xy_mps"):
            values = tuple(float(v) for v in getattr(self, key))
            if len(values) != 2 or not all(math.isfinite(v) for v in values):
                raise ConfigError(ARGUMENTS_SOURCE, f"obstacle.{key}", "must be 2 finite numbers")
            object.__setattr__(self, key, values)
        height = float(self.height_m)
        if not math.isfinite(height):
            raise ConfigError(ARGUMENTS_SOURCE, "obstacle.height_m", "must be finite")
        object.__setattr__(self, "height_m", height)


@dataclass(frozen=True, slots=True)
class ObstacleState:
    """Where the obstacle is (world frame, z up).

    Attributes:
        name: Its mocap name.
        position_m: (x, y, z), m.
        velocity_mps: (vx, vy, 0) while moving, zeros before, m/s.
        moving: Whether ``obstacle-go`` has started it.
    """

    name: str
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    moving: bool

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "name": self.name,
            "position_m": list(self.position_m),
            "velocity_mps": list(self.velocity_mps),
            "moving": self.moving,
        }


def obstacle_state(
    config: ObstacleConfig, started_at_s: float | None, now_s: float
) -> ObstacleState:
    """The obstacle at ``now_s``, started at ``started_at_s`` (None: not yet).

    Args:
        config: The obstacle.
        started_at_s: When it started moving (the same clock as ``now_s``), s.
        now_s: The time of interest, s.
    """
    x0, y0 = config.start_xy_m
    if started_at_s is None:
        return ObstacleState(config.name, (x0, y0, config.height_m), (0.0, 0.0, 0.0), False)
    vx, vy = config.velocity_xy_mps
    elapsed = max(0.0, now_s - started_at_s)
    return ObstacleState(
        config.name,
        (x0 + vx * elapsed, y0 + vy * elapsed, config.height_m),
        (vx, vy, 0.0),
        True,
    )


class MovingObstacle:
    """The obstacle of a running rig: still until :meth:`go`, then at constant velocity.

    Safe from any thread: its only mutable thing is the start time, set once (a single
    reference assignment); everything else is computed from it and the clock.

    Args:
        config: The obstacle.
        clock: Monotonic clock, s (the mocap server's, so that poses match capture times).
    """

    def __init__(self, config: ObstacleConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._started_at_s: float | None = None
        self._go_lock = threading.Lock()

    @property
    def name(self) -> str:
        """Its mocap name."""
        return self.config.name

    def go(self) -> bool:
        """Start moving now; returns False (and changes nothing) if it already moves."""
        with self._go_lock:  # two concurrent go() calls: only the first sets the time
            if self._started_at_s is not None:
                return False
            self._started_at_s = self._clock()
            return True

    def state(self) -> ObstacleState:
        """Where it is now."""
        return obstacle_state(self.config, self._started_at_s, self._clock())

    def sample(self) -> BodySample:
        """Its true pose now, facing along its velocity (heading 0 if it has none)."""
        vx, vy = self.config.velocity_xy_mps
        yaw = math.atan2(vy, vx) if (vx, vy) != (0.0, 0.0) else 0.0
        return yaw_sample(self.state().position_m, yaw)


def parse_obstacle(text: str, height_m: float = DEFAULT_OBSTACLE_HEIGHT_M) -> ObstacleConfig:
    """Parse ``NAME:x,y:vx,vy`` (m, m/s) into an obstacle at ``height_m``.

    Raises:
        ConfigError: On a malformed text or an impossible value.
    """
    parts = text.split(":")
    if len(parts) != 3:
        raise ConfigError(ARGUMENTS_SOURCE, "obstacle", f"expected NAME:x,y:vx,vy, got {text!r}")
    name, start, velocity = parts
    try:
        x, y = (float(v) for v in start.split(","))
        vx, vy = (float(v) for v in velocity.split(","))
    except ValueError as e:
        raise ConfigError(
            ARGUMENTS_SOURCE, "obstacle", f"expected NAME:x,y:vx,vy, got {text!r}"
        ) from e
    return ObstacleConfig(name, (x, y), (vx, vy), height_m)


def parse_positions(text: str, count: int) -> list[tuple[float, float]]:
    """Parse ``"x,y;x,y;..."`` into ``count`` world (x, y) pairs in metres.

    Raises:
        ConfigError: On a malformed list, a non-finite number or the wrong count.
    """
    positions: list[tuple[float, float]] = []
    for item in text.split(";"):
        try:
            x, y = (float(p) for p in item.split(","))
        except ValueError as e:
            raise ConfigError(ARGUMENTS_SOURCE, "positions", f"expected 'x,y', got {item!r}") from e
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ConfigError(ARGUMENTS_SOURCE, "positions", f"not finite: {item!r}")
        positions.append((x, y))
    if len(positions) != count:
        raise ConfigError(
            ARGUMENTS_SOURCE, "positions", f"{len(positions)} positions for {count} crazyflies"
        )
    return positions


def parse_names(text: str, count: int) -> list[str]:
    """Parse ``"cf1,cf2,..."`` into ``count`` distinct names.

    Raises:
        ConfigError: On an empty name, one with a space (the stdin protocol splits on
            spaces), a duplicate or the wrong count.
    """
    names = [n.strip() for n in text.split(",")]
    if any(not n or any(c.isspace() for c in n) for n in names):
        raise ConfigError(ARGUMENTS_SOURCE, "names", f"empty name or a space in {text!r}")
    if len(set(names)) != len(names):
        raise ConfigError(ARGUMENTS_SOURCE, "names", f"duplicate names in {text!r}")
    if len(names) != count:
        raise ConfigError(ARGUMENTS_SOURCE, "names", f"{len(names)} names for {count} crazyflies")
    return names


# ====================================================================== the rig


class ExperimentRig:
    """The Crazyflies, the mocap that sees them, and the obstacle: the composition root.

    The rig owns nothing mutable itself: each server owns its vehicles or frames on its
    own loop thread, and the obstacle's state is its start time.

    Args:
        crazyflies: One config per vehicle (distinct names).
        base_port: UDP port of the first Crazyflie (the others follow), 0 for any.
        mocap_port: UDP port of the mocap stream, 0 for any.
        mocap_rate_hz: Mocap frame rate, Hz.
        obstacle: The obstacle body, or None.
        seed: Seed of the Crazyflies' packet loss and the mocap noise.
        clock: Monotonic clock (s) of the mocap and the obstacle.

    Raises:
        ConfigError: On an impossible value, or an obstacle named like a Crazyflie.
    """

    def __init__(
        self,
        crazyflies: Sequence[CrazyflieConfig],
        *,
        base_port: int = DEFAULT_BASE_PORT,
        mocap_port: int = 0,
        mocap_rate_hz: float = 100.0,
        obstacle: ObstacleConfig | None = None,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if isinstance(mocap_port, bool) or not isinstance(mocap_port, int):
            raise ConfigError(ARGUMENTS_SOURCE, "mocap_port", "must be an integer")
        if mocap_port != 0 and not 1024 <= mocap_port <= 65535:
            raise ConfigError(ARGUMENTS_SOURCE, "mocap_port", f"out of range: {mocap_port}")
        if obstacle is not None and obstacle.name in {c.name for c in crazyflies}:
            raise ConfigError(
                ARGUMENTS_SOURCE, "obstacle.name", f"{obstacle.name!r} is also a crazyflie"
            )
        self._clock = clock
        self._closest_lock = threading.Lock()
        self._closest: tuple[float, tuple[str, str] | None] = (math.inf, None)
        self.crazyflies = CrazyflieSimServer(crazyflies, base_port=base_port, seed=seed)
        self.obstacle = None if obstacle is None else MovingObstacle(obstacle, clock)
        self.mocap = SimMocapServer(
            self._bodies_source(),
            rate_hz=mocap_rate_hz,
            host="127.0.0.1",
            port=mocap_port,
            seed=seed,
            clock=clock,
        )

    def _bodies_source(self) -> Callable[[], Mapping[str, BodySample]]:
        vehicles = crazyflie_source(self.crazyflies)
        obstacle = self.obstacle

        def sample() -> Mapping[str, BodySample]:
            bodies = dict(vehicles())
            self._track_closest()
            if obstacle is not None:
                bodies[obstacle.name] = obstacle.sample()
            return bodies

        return sample

    def _track_closest(self) -> None:
        """The closest two airborne Crazyflies have come, in truth (not as the mocap
        or the station saw them), at every mocap frame: what a flight test holds the
        flock's separation to."""
        flying = [s for s in self.crazyflies.states() if s.flying]
        for i, a in enumerate(flying):
            for b in flying[i + 1 :]:
                d = math.dist(a.position_m, b.position_m)
                with self._closest_lock:
                    if d < self._closest[0]:
                        self._closest = (d, (a.name, b.name))

    def closest(self) -> tuple[float, tuple[str, str] | None]:
        """The smallest true distance between two airborne Crazyflies so far (m), and
        which two (inf and None before two have flown)."""
        with self._closest_lock:
            return self._closest

    @property
    def body_names(self) -> tuple[str, ...]:
        """Every mocap body: the Crazyflies in order, then the obstacle."""
        names = self.crazyflies.names
        return names if self.obstacle is None else (*names, self.obstacle.name)

    @property
    def mocap_uri(self) -> str:
        """``udp://127.0.0.1:PORT`` of the mocap stream (after :meth:`start`)."""
        host, port = self.mocap.address
        return f"udp://{host}:{port}"

    def now(self) -> float:
        """The rig's clock, s."""
        return self._clock()

    def start(self) -> None:
        """Bind every socket and start both loops.

        Raises:
            OSError: A port cannot be bound (nothing is left running then).
        """
        self.crazyflies.start()
        try:
            self.mocap.start()
        except BaseException:
            self.crazyflies.stop()
            raise

    def stop(self) -> None:
        """Stop both loops and close every socket (idempotent)."""
        self.mocap.stop()
        self.crazyflies.stop()

    def __enter__(self) -> ExperimentRig:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """Whether both loops are alive."""
        return self.crazyflies.running and self.mocap.running

    @property
    def error(self) -> BaseException | None:
        """The exception that ended a loop, if one did."""
        return self.crazyflies.error or self.mocap.error


def state_json(rig: ExperimentRig) -> str:
    """The ``state`` answer's JSON (one line) of a running rig.

    ``{"time_s": t, "crazyflies": [...], "obstacle": {...} | null, "mocap": {...}}``:
    each Crazyflie is its :class:`~sim.crazyflie.CrazyflieState` (``name``,
    ``position_m``, ``velocity_mps``, ``yaw_rad``, ``armed``, ``flying``, ``locked``,
    ``crashed``, ``battery_v``, ``link_cut``, ``counts``, ...) plus ``uri`` and
    ``landed`` (not flying); the obstacle is an :class:`ObstacleState`; the mocap has
    ``port``, ``rate_hz``, ``latency_s``, ``paused``, ``subscribers`` (how many) and
    ``counts`` (:class:`~sim.mocap.MocapCounts`); ``closest`` is the smallest true
    distance between two airborne Crazyflies so far (``distance_m``, null before two
    flew) and their names (``pair``). ``time_s`` is the rig's clock.
    """
    uris = dict(zip(rig.crazyflies.names, rig.crazyflies.uris, strict=True))
    crazyflies = []
    for s in rig.crazyflies.states():
        entry = s.as_dict()
        entry["uri"] = uris[s.name]
        entry["landed"] = not s.flying
        crazyflies.append(entry)
    mocap = rig.mocap.state()
    closest_m, pair = rig.closest()
    payload = {
        "time_s": rig.now(),
        "crazyflies": crazyflies,
        "closest": {"distance_m": closest_m if math.isfinite(closest_m) else None, "pair": pair},
        "obstacle": None if rig.obstacle is None else rig.obstacle.state().as_dict(),
        "mocap": {
            "port": mocap.port,
            "rate_hz": mocap.rate_hz,
            "latency_s": mocap.latency_s,
            "paused": mocap.paused,
            "subscribers": len(mocap.subscribers),
            "counts": asdict(mocap.counts),
        },
    }
    return json.dumps(payload, separators=(",", ":"))


# ====================================================================== commands

_CRAZYFLIE_COMMANDS = frozenset({"cut", "restore", "loss", "battery", "push", "reboot"})

_ARITY = {
    "mocap-dropout": 2,
    "mocap-occlude": 2,
    "mocap-restore": 1,
    "mocap-nan": 2,
    "mocap-swap": 3,
    "mocap-rename": 3,
    "mocap-noise": 2,
    "mocap-body-latency": 2,
    "mocap-latency": 1,
    "mocap-rate": 1,
    "mocap-pause": 0,
    "mocap-resume": 0,
    "obstacle-go": 0,
    "state": 0,
    "quit": 0,
}

_BODY_ARGUMENTS = {
    "mocap-dropout": 1,
    "mocap-occlude": 1,
    "mocap-restore": 1,
    "mocap-nan": 1,
    "mocap-swap": 2,
    "mocap-rename": 1,
    "mocap-noise": 1,
    "mocap-body-latency": 1,
}
"""How many leading arguments of each mocap command name a body that must exist."""


def _number(text: str, key: str, *, allow_inf: bool = False) -> float:
    try:
        value = float(text)
    except ValueError as e:
        raise ConfigError(ARGUMENTS_SOURCE, key, f"not a number: {text!r}") from e
    if math.isnan(value) or (math.isinf(value) and not (allow_inf and value > 0.0)):
        raise ConfigError(ARGUMENTS_SOURCE, key, f"not finite: {text!r}")
    return value


def _frames(text: str, key: str) -> int:
    try:
        return int(text)
    except ValueError as e:
        raise ConfigError(ARGUMENTS_SOURCE, key, f"not a whole number of frames: {text!r}") from e


def execute_command(rig: ExperimentRig, line: str) -> tuple[str, bool]:
    """Run one stdin command (see the module docstring) against a running ``rig``.

    Returns:
        The answer line (without newline) and whether the process should quit.
    """
    words = line.split()
    if words and words[0] in _CRAZYFLIE_COMMANDS:
        return execute_crazyflie_command(rig.crazyflies, line)
    parsed = parse_command(line, _ARITY)
    if isinstance(parsed, str):
        return parsed, False
    name, args = parsed
    if name == "quit":
        return "ok quit", True
    known = rig.body_names
    for body in args[: _BODY_ARGUMENTS.get(name, 0)]:
        if body not in known:
            return f"error unknown body {body}", False
    mocap = rig.mocap
    try:
        if name == "state":
            return "ok state " + state_json(rig), False
        if name == "obstacle-go":
            if rig.obstacle is None:
                return "error obstacle-go: no obstacle", False
            rig.obstacle.go()
            return "ok obstacle-go", False
        actions: dict[str, Callable[[], None]] = {
            "mocap-dropout": lambda: mocap.dropout(
                args[0], _number(args[1], "dropout", allow_inf=True)
            ),
            "mocap-occlude": lambda: mocap.dropout(
                args[0], _number(args[1], "occlude", allow_inf=True), flagged=True
            ),
            "mocap-restore": lambda: mocap.restore_body(args[0]),
            "mocap-nan": lambda: mocap.nan_frames(args[0], _frames(args[1], "nan")),
            "mocap-swap": lambda: mocap.swap_names(args[0], args[1], _frames(args[2], "swap")),
            "mocap-rename": lambda: mocap.rename(args[0], args[1], _frames(args[2], "rename")),
            "mocap-noise": lambda: mocap.set_noise(args[0], _number(args[1], "noise")),
            "mocap-body-latency": lambda: mocap.set_body_latency(
                args[0], _number(args[1], "latency")
            ),
            "mocap-latency": lambda: mocap.set_latency(_number(args[0], "latency")),
            "mocap-rate": lambda: mocap.set_rate(_number(args[0], "rate")),
            "mocap-pause": lambda: mocap.pause(True),
            "mocap-resume": lambda: mocap.pause(False),
        }
        actions[name]()
    except ConfigError as e:
        return f"error {name}: {e.reason}", False
    except SimMocapError as e:
        return f"error {name}: {e}", False
    return "ok " + " ".join(words), False


# ====================================================================== command line


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m sim.experiment``."""
    parser = argparse.ArgumentParser(
        prog="sim.experiment",
        description="Simulated Crazyflies (cflib udp://), their mocap stream and an obstacle.",
    )
    parser.add_argument("--crazyflies", type=int, required=True, help="number of Crazyflies")
    parser.add_argument(
        "--base-port",
        type=int,
        default=DEFAULT_BASE_PORT,
        help="UDP port of the first Crazyflie (0: any)",
    )
    parser.add_argument(
        "--positions", default=None, help="start positions 'x,y;x,y;...', m (default: 1 m grid)"
    )
    parser.add_argument("--names", default=None, help="names 'cf1,cf2,...' (default: cf1..cfN)")
    parser.add_argument("--mocap-port", type=int, default=0, help="UDP port of the mocap (0: any)")
    parser.add_argument("--mocap-rate", type=float, default=100.0, help="mocap frame rate, Hz")
    parser.add_argument(
        "--obstacle",
        default=None,
        metavar="NAME:x,y:vx,vy",
        help="an obstacle body: start (m) and velocity once 'obstacle-go' arrives (m/s)",
    )
    parser.add_argument(
        "--obstacle-height",
        type=float,
        default=DEFAULT_OBSTACLE_HEIGHT_M,
        help="the obstacle's height, m",
    )
    parser.add_argument(
        "--estimator",
        choices=("internal", "extpos"),
        default="internal",
        help="Crazyflie position source (extpos: needs the station to forward mocap poses)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of packet loss and mocap noise")
    return parser


def build_rig(args: argparse.Namespace) -> ExperimentRig:
    """A (not yet started) rig from parsed arguments.

    Raises:
        ConfigError: On any impossible value.
    """
    count = args.crazyflies
    if not 1 <= count <= MAX_CRAZYFLIES:
        raise ConfigError(
            ARGUMENTS_SOURCE, "crazyflies", f"must be in [1, {MAX_CRAZYFLIES}], got {count}"
        )
    positions = (
        grid_positions(count) if args.positions is None else parse_positions(args.positions, count)
    )
    names = (
        [f"cf{i + 1}" for i in range(count)]
        if args.names is None
        else parse_names(args.names, count)
    )
    configs = [
        CrazyflieConfig(name=name, start_position_m=(x, y, 0.0), estimator=args.estimator)
        for name, (x, y) in zip(names, positions, strict=True)
    ]
    obstacle = (
        None if args.obstacle is None else parse_obstacle(args.obstacle, args.obstacle_height)
    )
    return ExperimentRig(
        configs,
        base_port=args.base_port,
        mocap_port=args.mocap_port,
        mocap_rate_hz=args.mocap_rate,
        obstacle=obstacle,
        seed=args.seed,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the rig until ``quit``, SIGTERM or SIGINT: ``python -m sim.experiment``.

    Args:
        argv: Arguments without the program name; ``sys.argv[1:]`` if omitted.

    Returns:
        0 on a clean exit, 1 if a port could not be bound or a loop died, 2 on a bad
        argument value.
    """
    args = build_parser().parse_args(None if argv is None else list(argv))
    try:
        rig = build_rig(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return serve_process(
        rig,
        functools.partial(execute_command, rig),
        lambda: [
            *(
                f"crazyflie {name} {uri}"
                for name, uri in zip(rig.crazyflies.names, rig.crazyflies.uris, strict=True)
            ),
            f"mocap {rig.mocap_uri}",
        ],
        name="experiment-stdin",
    )


__all__ = [
    "DEFAULT_OBSTACLE_HEIGHT_M",
    "ExperimentRig",
    "MovingObstacle",
    "ObstacleConfig",
    "ObstacleState",
    "build_parser",
    "build_rig",
    "execute_command",
    "main",
    "obstacle_state",
    "parse_names",
    "parse_obstacle",
    "parse_positions",
    "state_json",
]


if __name__ == "__main__":
    sys.exit(main())
