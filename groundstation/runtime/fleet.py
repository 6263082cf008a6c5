"""The fleet book: what the station knows of each vehicle, and the command threads that
run each vehicle's blocking commands.

Every :class:`Vehicle` is read and written by the station thread alone. A blocking
command (land, hold, kill, a mode change) runs on its vehicle's own command thread
(:meth:`Fleet.submit`), so that no slow or dead link stalls the control cycle; what it
came to comes back as a :class:`CommandDone` on the fleet's event queue, which the station
thread drains (:meth:`Fleet.events`) and applies to the book. A command thread writes
nothing of the book and reports nothing itself.

The mission sequence's own steps (connect, wait ready, arm, takeoff, the parameter read)
block the station thread until every vehicle has answered: they run on the same command
threads through :meth:`Fleet.call`, whose future the station thread waits on.
"""

from __future__ import annotations

import concurrent.futures
import enum
import functools
import queue
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from bridges.base import BridgeError, Pose, Setpoint, Telemetry, VehicleBridge
from groundstation.control.types import FloatArray
from groundstation.missions import Mission, velocity_lead
from groundstation.runtime.delay import InputHistory
from groundstation.safety.monitors import Action
from groundstation.safety.stop import StopProfile

__all__ = ["CommandDone", "Fleet", "Status", "Vehicle"]

T = TypeVar("T")


class Status(enum.Enum):
    """Where a vehicle is in the mission, as the station sees it."""

    IDLE = "idle"
    CONNECTED = "connected"
    ARMED = "armed"
    TAKING_OFF = "taking-off"
    FLOCKING = "flocking"
    OVERRIDDEN = "overridden"
    LANDING = "landing"
    LANDED = "landed"
    KILLED = "killed"


ON_GROUND = (Status.LANDED, Status.KILLED, Status.IDLE, Status.CONNECTED)
"""Statuses of a vehicle the station has not put in the air (or that is down again)."""


@dataclass(frozen=True, slots=True)
class CommandDone:
    """What a command run on a vehicle's command thread came to.

    Attributes:
        vehicle_id: The vehicle.
        name: What was asked (``"land"``, ``"hold"``, ``"kill"``, ``"guided"``).
        error: Why it failed (the bridge's words), or None: it was acknowledged.
        expected: Whether the failure is one a bridge reports (a :class:`BridgeError`:
            a refusal, a timeout, a lost link) rather than a bug in the bridge.
    """

    vehicle_id: str
    name: str
    error: str | None = None
    expected: bool = True

    @property
    def ok(self) -> bool:
        """The vehicle acknowledged the command."""
        return self.error is None


@dataclass
class Vehicle:
    """The station's book of one vehicle (read and written by the station thread only)."""

    index: int
    vid: str
    bridge: VehicleBridge
    inputs: InputHistory  # the accelerations sent to it, for the prediction (.delay)
    velocity_lead: float  # where in the step its velocity target lies (flock_setpoint)
    status: Status = Status.IDLE
    took_off: bool = False
    handled: Action = Action.NONE
    land_sent: bool = False  # a land command was acknowledged (CommandDone "land")
    land_pending: bool = False  # a land command is on its command thread
    last_result_s: float | None = None
    error: str | None = None
    fallback_streak: int = 0
    last_input: FloatArray = field(default_factory=lambda: np.zeros(2))
    last_pose: Pose | None = None
    stop: StopProfile | None = None  # the stop a braking vehicle flies, then holds the end of
    operator_hold: bool = False  # held by the operator (not an interlock)
    last_setpoint: Setpoint | None = None
    setpoint_refused: bool = False  # the bridge refused the last setpoint
    plan: FloatArray | None = None  # (H, m) the last planned inputs, and when
    plan_t: float = 0.0
    late_plan_steps: int = 0  # late steps flown on the last plan
    ground_z: float | None = None  # world z of the ground under it at takeoff (no home)
    home_z: float = 0.0  # world z of its home (altitude hold: home + takeoff altitude)
    saw_takeoff: bool = False  # its autopilot reported its own takeoff in progress
    guided_due_s: float | None = None  # when to ask for GUIDED again after the takeoff
    guided_pending: bool = False  # that request is on its command thread
    disobeying: bool = False  # it left the mode that obeys setpoints while steered
    lost_control: str = ""  # why it did not obey (for the summary)
    flock_cycles: int = 0  # control cycles under flock control in GUIDED

    @property
    def airborne(self) -> bool:
        """Whether the station has it in the air (taking off, flying, landing)."""
        return self.status in (
            Status.TAKING_OFF,
            Status.FLOCKING,
            Status.OVERRIDDEN,
            Status.LANDING,
        )

    def home_z_of(self, tel: Telemetry) -> float:
        """World z of its home (m): its autopilot's HOME_POSITION where the bridge reports
        it, else the ground it stood on at takeoff, else 0."""
        if tel.home_enu_m is not None:
            return float(tel.home_enu_m[2])
        return 0.0 if self.ground_z is None else self.ground_z


class Fleet:
    """Every vehicle's book and command thread.

    Args:
        mission: The mission (its vehicles, in order, give the indices).
        bridges: Vehicle id → its bridge.
        executor: Builds a vehicle's command thread from its id (default: a thread of
            its own, ``cmd-<id>``); a test may run commands inline.
    """

    def __init__(
        self,
        mission: Mission,
        bridges: Mapping[str, VehicleBridge],
        *,
        executor: Callable[[str], concurrent.futures.Executor] | None = None,
    ) -> None:
        missing = [v.vehicle_id for v in mission.vehicles if v.vehicle_id not in bridges]
        if missing:
            raise ValueError(f"no bridge for {', '.join(missing)}")
        self.vehicles: tuple[Vehicle, ...] = tuple(
            Vehicle(
                i,
                spec.vehicle_id,
                bridges[spec.vehicle_id],
                InputHistory(spec.response_delay_s),
                velocity_lead(spec),
            )
            for i, spec in enumerate(mission.vehicles)
        )
        self._by_id = {v.vid: v for v in self.vehicles}
        make = executor or _command_thread
        self._threads = {v.vid: make(v.vid) for v in self.vehicles}
        self._done: queue.SimpleQueue[CommandDone] = queue.SimpleQueue()

    def __iter__(self) -> Iterator[Vehicle]:
        return iter(self.vehicles)

    def __len__(self) -> int:
        return len(self.vehicles)

    def __getitem__(self, index: int) -> Vehicle:
        return self.vehicles[index]

    @property
    def ids(self) -> tuple[str, ...]:
        """The vehicle ids in mission order."""
        return tuple(self._by_id)

    def get(self, vehicle_id: str) -> Vehicle | None:
        """The vehicle of that id, or None."""
        return self._by_id.get(vehicle_id)

    def vehicle(self, vehicle_id: str) -> Vehicle:
        """The vehicle of that id.

        Raises:
            ValueError: No vehicle has that id.
        """
        v = self._by_id.get(vehicle_id)
        if v is None:
            raise ValueError(f"no vehicle {vehicle_id!r} (known: {', '.join(self._by_id)})")
        return v

    def submit(self, v: Vehicle, name: str, fn: Callable[..., object], *args: object) -> None:
        """Run ``fn(*args)`` on ``v``'s command thread; a :class:`CommandDone` named
        ``name`` comes back on the event queue when it ends."""
        self._threads[v.vid].submit(self._run, v.vid, name, functools.partial(fn, *args))

    def _run(self, vid: str, name: str, action: Callable[[], object]) -> None:
        """On the command thread: run the command and post its outcome, nothing else."""
        try:
            action()
        except BridgeError as e:
            self._done.put(CommandDone(vid, name, str(e)))
        except Exception as e:  # a bug in a bridge: posted to the station thread
            self._done.put(CommandDone(vid, name, f"{type(e).__name__}: {e}", expected=False))
        else:
            self._done.put(CommandDone(vid, name))

    def events(self, timeout_s: float = 0.0) -> list[CommandDone]:
        """The commands that ended since the last call (the station thread drains them,
        never waiting); with ``timeout_s``, wait that long for the first one."""
        out = []
        try:
            out.append(
                self._done.get(timeout=timeout_s) if timeout_s > 0.0 else self._done.get_nowait()
            )
            while True:
                out.append(self._done.get_nowait())
        except queue.Empty:
            return out

    def call(
        self, v: Vehicle, fn: Callable[..., T], *args: Any, **kwargs: Any
    ) -> concurrent.futures.Future[T]:
        """Run ``fn`` on ``v``'s command thread; the caller waits on the future (the
        mission sequence's blocking steps)."""
        return self._threads[v.vid].submit(fn, *args, **kwargs)

    def close(self) -> None:
        """Let every command thread finish what it runs, then close every bridge."""
        for pool in self._threads.values():
            pool.shutdown(wait=True, cancel_futures=False)
        for v in self.vehicles:
            v.bridge.close()


def _command_thread(vehicle_id: str) -> concurrent.futures.Executor:
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"cmd-{vehicle_id}")
