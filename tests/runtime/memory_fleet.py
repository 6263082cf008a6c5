"""A fleet in memory, flown in simulated time: what the control cycle's tests fly.

- :class:`SimClock`: the station's clock, which moves only when a test advances it;
  advancing it integrates every vehicle's physics over the interval.
- :class:`MemoryVehicle`: a :class:`~bridges.base.VehicleBridge` over a double
  integrator (3) in the world ENU frame with the velocity loop of a multicopter
  autopilot (a = u_ff + (v_target − v)/τ), a dead time between a setpoint and its effect,
  takeoff (ArduCopter's, or PX4's that ends short of the height in AUTO.LOITER), HOLD,
  LAND, kill and ArduCopter's GUID_TIMEOUT, and faults a test switches on (poses that
  stop coming, a command that fails, a cut link, a drained battery, a push, a mode
  another ground station switches it to).
- :class:`SyncDmpc`: the flock controller (the cycle's ``FlockStepper``) as Algorithm 1
  run synchronously on the calling thread (:class:`~groundstation.control.dmpc.
  DmpcController`), so a step takes no simulated time and its outcome does not depend on
  how loaded the machine is; a vehicle's controller can be made to fail or to be late.
- :class:`InlineExecutor`: runs a vehicle's commands at once on the calling thread, so
  their outcome events are there at the cycle's next look.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
from collections import deque
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any

import numpy as np

from bridges.base import (
    CommandTimeout,
    FlightMode,
    Pose,
    Setpoint,
    SetpointKind,
    Telemetry,
)
from groundstation.control.dmpc import DmpcController
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import FloatArray, FlockState, Obstacle, Reference
from groundstation.geodesy import DEFAULT_WORLD_ORIGIN
from groundstation.missions import Mission
from groundstation.runtime.threaded import FlockStepResult
from groundstation.runtime.workers import WorkerResult

PHYSICS_STEP_S = 0.01
"""The integration step, and the period of each vehicle's pose stream (100 Hz)."""

VELOCITY_TAU_S = 0.5
"""The time constant of the autopilot's velocity loop (ArduCopter measured ~0.53 s)."""

MAX_ACCEL_MPS2 = 4.0
"""What the airframe can do in each axis."""

LAND_SPEED_MPS = 0.5
TAKEOFF_SPEED_MPS = 1.0


GUIDED_TIMEOUT_S = 3.0
"""ArduCopter's GUID_TIMEOUT (the simulator's default): a velocity target older than
this becomes zero, so a vehicle that hears no setpoint brakes and hovers."""

PX4_TAKEOFF_ACCEPT_M = 0.6
"""How far short of its height PX4 calls its takeoff done (sim/mavlink_vehicle.py's)."""


class SimClock:
    """Station time that moves only when :meth:`advance` is called."""

    def __init__(self, start_s: float = 100.0) -> None:
        self._now = start_s
        self._lock = threading.Lock()
        self._bodies: list[MemoryVehicle] = []
        self._watchers: list[Callable[[float], bool]] = []

    def watch(self, fn: Callable[[float], bool]) -> None:
        """Call ``fn(now)`` after every physics step until it returns True (a fault a
        test injects at a moment of the flight, on the thread that moves the clock)."""
        self._watchers.append(fn)

    def __call__(self) -> float:
        with self._lock:
            return self._now

    def attach(self, vehicle: MemoryVehicle) -> None:
        """Integrate ``vehicle`` whenever the clock moves."""
        self._bodies.append(vehicle)

    def advance(self, dt_s: float) -> None:
        """Move time on by ``dt_s``, integrating every vehicle in steps of at most
        :data:`PHYSICS_STEP_S`."""
        remaining = float(dt_s)
        while remaining > 1e-12:
            h = min(PHYSICS_STEP_S, remaining)
            with self._lock:
                self._now += h
                now = self._now
            for body in self._bodies:
                body.integrate(h, now)
            self._watchers = [fn for fn in self._watchers if not fn(now)]
            remaining -= h


class MemoryVehicle:
    """One vehicle in memory (every method safe from any thread).

    Args:
        vehicle_id: Its name.
        clock: The simulated clock (the vehicle integrates when it moves).
        start_enu_m: (3,) where it is at the start.
        airborne: Start in the air: armed, in GUIDED, at ``start_enu_m``.
        response_delay_s: Dead time from a setpoint's arrival to its effect.
        px4: Take off as PX4 does: in AUTO.TAKEOFF (``taking_off``), ended
            :data:`PX4_TAKEOFF_ACCEPT_M` short of the height in AUTO.LOITER (HOLD).
    """

    def __init__(
        self,
        vehicle_id: str,
        clock: SimClock,
        start_enu_m: FloatArray,
        *,
        airborne: bool = False,
        response_delay_s: float = 0.0,
        px4: bool = False,
    ) -> None:
        self.vehicle_id = vehicle_id
        self._clock = clock
        self._lock = threading.Lock()
        self.position_enu_m = np.array(start_enu_m, dtype=float)
        self.velocity_enu_mps = np.zeros(3)
        self.armed = airborne
        self.landed = not airborne
        self.mode = FlightMode.GUIDED if airborne else FlightMode.OTHER
        self._delay_s = response_delay_s
        self._sent: deque[tuple[float, Setpoint | None]] = deque()
        self._active: Setpoint | None = None
        self._takeoff_z: float | None = None
        self.connected = airborne
        self.setpoints_sent = 0
        self.poses_stopped = False
        """A fault: no pose arrives any more (the station's table keeps the last)."""
        self.fail_commands: dict[str, str] = {}
        """A fault: command name → the reason it times out with."""
        self.commands: list[str] = []
        """Every command the vehicle took, in order."""
        self.battery_fraction: float | None = None
        """The charge left (None: the vehicle reports none); a test drains it."""
        self.push_enu_mps2 = np.zeros(3)
        """A fault: a disturbance added after the autopilot's control (wind, a push)."""
        self.link_up = True
        """False: the link is cut, nothing passes either way (see :meth:`cut_link`)."""
        self.mode_name: str | None = None
        """The autopilot's own name of its mode, where it is not the station's word."""
        self.px4 = px4
        self.taking_off = False
        self._heard_s = clock()
        self._last_setpoint_s: float | None = None
        self._pose: Pose | None = None
        self._publish(clock())
        self._heard = self._telemetry()
        clock.attach(self)

    # ------------------------------------------------------------------ faults

    def cut_link(self) -> None:
        """Cut the link: no telemetry, setpoint or command passes (the station's table
        keeps what it heard last) until :meth:`restore_link`."""
        with self._lock:
            self.link_up = False

    def restore_link(self) -> None:
        with self._lock:
            self.link_up = True

    def switch_mode(self, mode: FlightMode, name: str) -> None:
        """Another ground station (or a pilot) puts it in ``mode``, ``name`` in its
        autopilot's words."""
        with self._lock:
            self.mode, self.mode_name = mode, name

    # ------------------------------------------------------------------ the bridge

    def _command(self, name: str) -> None:
        if not self.link_up:
            raise CommandTimeout(self.vehicle_id, "no link")
        self.commands.append(name)
        reason = self.fail_commands.get(name)
        if reason is not None:
            raise CommandTimeout(self.vehicle_id, reason)

    def connect(self, timeout_s: float) -> None:
        with self._lock:
            self._command("connect")
            self.connected = True

    def wait_ready(self, timeout_s: float) -> None:
        pass

    def set_mode(self, mode: FlightMode, timeout_s: float) -> None:
        with self._lock:
            self._command(f"mode {mode.value}")
            self.mode, self.mode_name = mode, None

    def arm(self, timeout_s: float) -> None:
        with self._lock:
            self._command("arm")
            self.armed = True

    def takeoff(self, altitude_m: float, timeout_s: float) -> None:
        with self._lock:
            self._command("takeoff")
            self._takeoff_z = self.position_enu_m[2] + altitude_m
            self.landed = False
            if self.px4:
                self.taking_off = True
                self.mode, self.mode_name = FlightMode.OTHER, "AUTO.TAKEOFF"

    def send_setpoint(self, setpoint: Setpoint) -> None:
        with self._lock:
            self.setpoints_sent += 1
            if self.link_up:
                self._sent.append((self._clock(), setpoint))

    def stop_setpoints(self) -> None:
        with self._lock:
            self._sent.append((self._clock(), None))

    def land(self, timeout_s: float) -> None:
        with self._lock:
            self._command("land")
            self.mode, self.mode_name = FlightMode.LAND, None
            self._takeoff_z = None
            self._sent.clear()
            self._active = None

    def kill(self, timeout_s: float) -> None:
        with self._lock:
            self._command("kill")
            self.armed = False
            self.landed = True
            self.position_enu_m[2] = 0.0
            self.velocity_enu_mps[:] = 0.0

    def forward_pose(self, pose: Pose) -> None:
        pass

    def telemetry(self) -> Telemetry:
        with self._lock:
            if self.link_up:
                self._heard = self._telemetry()
                return self._heard
            # A bridge that no longer hears its vehicle: what it heard last, the link down.
            return dataclasses.replace(self._heard, link_ok=False, time_s=self._clock())

    def _telemetry(self) -> Telemetry:
        """What the vehicle reports now (lock held)."""
        now = self._clock()
        return Telemetry(
            vehicle_id=self.vehicle_id,
            pose=self._pose,
            mode=self.mode,
            mode_name=self.mode_name or self.mode.value.upper(),
            armed=self.armed,
            landed=self.landed,
            ready=True,
            battery_fraction=self.battery_fraction,
            battery_voltage_v=None,
            last_heartbeat_s=now,
            link_ok=self.connected,
            setpoints_sent=self.setpoints_sent,
            max_setpoint_gap_s=0.0,
            time_s=now,
            taking_off=self.taking_off,
            ekf_origin=DEFAULT_WORLD_ORIGIN,
        )

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ the physics

    def integrate(self, h: float, now: float) -> None:
        """One step of ``h`` seconds ending at ``now``: the double integrator (3) under
        the autopilot's mode."""
        with self._lock:
            while self._sent and self._sent[0][0] <= now - self._delay_s:
                self._active = self._sent.popleft()[1]
                self._last_setpoint_s = now
                if not self.taking_off:
                    self._takeoff_z = None  # the station flies it from its first setpoint
            if self._last_setpoint_s is not None and now - self._last_setpoint_s > GUIDED_TIMEOUT_S:
                self._active = None  # GUID_TIMEOUT: the old target is dropped; it brakes
            climbing = self.taking_off and self._takeoff_z is not None
            if climbing and self._takeoff_z - self.position_enu_m[2] <= PX4_TAKEOFF_ACCEPT_M:
                # PX4 calls it done short of the height and loiters there.
                self.taking_off, self._takeoff_z = False, None
                self.mode, self.mode_name = FlightMode.HOLD, "AUTO.LOITER"
            accel = self._accel()
            if self.mode not in (FlightMode.HOLD, FlightMode.LAND):
                # LOITER and LAND hold position against a steady disturbance (the
                # loiter controller's integrator); a velocity target does not.
                accel = accel + self.push_enu_mps2
            if self.armed and not self.landed:
                self.position_enu_m += h * self.velocity_enu_mps + 0.5 * h * h * accel
                self.velocity_enu_mps += h * accel
            if self.position_enu_m[2] <= 0.0 and self.velocity_enu_mps[2] <= 0.0:
                self.position_enu_m[2] = 0.0
                self.velocity_enu_mps[:] = 0.0
                if self.mode is FlightMode.LAND or not self.armed:
                    self.landed, self.armed = True, False
            if not self.poses_stopped:
                self._publish(now)

    def _accel(self) -> FloatArray:
        """The autopilot's acceleration command now (lock held)."""
        target = np.zeros(3)
        ff = np.zeros(3)
        if self._takeoff_z is not None and self.mode is not FlightMode.LAND:
            # climbs to the height, then holds it
            error = self._takeoff_z - self.position_enu_m[2]
            target[2] = np.clip(2.0 * error, -TAKEOFF_SPEED_MPS, TAKEOFF_SPEED_MPS)
        elif self.mode is FlightMode.LAND:
            target[2] = -LAND_SPEED_MPS
        elif self.mode is FlightMode.GUIDED and self._active is not None:
            sp = self._active
            if sp.kind in (SetpointKind.VELOCITY, SetpointKind.VELOCITY_ACCEL):
                target = np.array(sp.velocity_enu_mps)
            if sp.kind in (SetpointKind.VELOCITY_ACCEL, SetpointKind.ACCEL):
                ff = np.array(sp.accel_enu_mps2)
            if sp.kind is SetpointKind.ACCEL:
                return np.clip(ff, -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)
        # GUIDED without a setpoint and HOLD: brake to a stop.
        accel = ff + (target - self.velocity_enu_mps) / VELOCITY_TAU_S
        return np.clip(accel, -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)

    def _publish(self, now: float) -> None:
        self._pose = Pose(self.position_enu_m.copy(), self.velocity_enu_mps.copy(), now, "memory")


def memory_fleet(
    mission: Mission, clock: SimClock, *, airborne_m: float | None = None
) -> dict[str, MemoryVehicle]:
    """A memory vehicle for each of the mission's, at its ``start_m``; ``airborne_m``:
    already flying at that height (armed, GUIDED), with the mission's response delays
    (and PX4's takeoff for a vehicle whose ``autopilot`` is ``"px4"``)."""
    return {
        spec.vehicle_id: MemoryVehicle(
            spec.vehicle_id,
            clock,
            np.array([*spec.start_enu_m, airborne_m or 0.0]),
            airborne=airborne_m is not None,
            response_delay_s=spec.response_delay_s,
            px4=spec.autopilot == "px4",
        )
        for spec in mission.vehicles
    }


class SyncDmpc:
    """Algorithm 1 for the vehicles in each step's ``states``, synchronously.

    A step over another set of vehicles than the last starts their local controllers
    afresh (as the station's reset at every flocking step does). Vehicles in
    :attr:`failing` report an error instead of a result, as a worker that raised does;
    those in :attr:`late` take part in the step but their results come after its
    deadline (the step reports them late, as a stalled worker's).

    Args:
        flock: Model, limits and radii.
        admm: ADMM settings.
    """

    fallback_reason: str | None = None

    def __init__(self, flock: FlockParams, admm: AdmmParams) -> None:
        self._flock = flock
        self._admm = admm
        self._members: tuple[int, ...] = ()
        self._dmpc: DmpcController | None = None
        self.failing: set[int] = set()
        self.late: set[int] = set()
        self.steps = 0

    def reset(self) -> None:
        self._members = ()
        self._dmpc = None

    def close(self) -> None:
        pass

    def step(
        self,
        states: Mapping[int, FloatArray],
        reference: Reference,
        obstacles: Sequence[Obstacle],
        deadline_s: float,
        on_result: Callable[[WorkerResult], None] | None = None,
    ) -> FlockStepResult:
        self.steps += 1
        failed = sorted(i for i in states if i in self.failing)
        members = tuple(sorted(i for i in states if i not in self.failing))
        report = on_result or (lambda _msg: None)
        for i in failed:
            report(WorkerResult(i, self.steps, None, 0, "RuntimeError: injected", deadline_s))
        if not members:
            return _empty_result(failed)
        if members != self._members or self._dmpc is None:
            self._dmpc = DmpcController(self._flock, self._admm, len(members))
            self._members = members
        m = self._flock.dim
        x = np.array([states[i] for i in members])
        out = self._dmpc.step(FlockState(x[:, :m], x[:, m:]), reference, obstacles)
        computed = dict(zip(members, self._dmpc.last_results, strict=True))
        late = tuple(i for i in members if i in self.late)
        results = {i: r for i, r in computed.items() if i not in self.late}
        for i, r in results.items():
            report(WorkerResult(i, self.steps, r, out.stats.iterations, None, deadline_s))
        return FlockStepResult(
            inputs={i: r.input_mps2 for i, r in results.items()},
            fallback={i: r.fallback for i, r in results.items()},
            infeasible=out.stats.infeasible,
            errors={i: "RuntimeError: injected" for i in failed},
            late=late,
            iterations=out.stats.iterations,
            residual=out.stats.residual,
            compute_ms=out.stats.compute_ms,
            solver_ms=out.stats.solver_ms,
            vehicle_iterations={i: out.stats.iterations for i in results},
            results=results,
            separation_bound_m=out.stats.separation_bound_m,
        )


def _empty_result(failed: Collection[int]) -> FlockStepResult:
    return FlockStepResult(
        inputs={},
        fallback={},
        infeasible=0,
        errors={i: "RuntimeError: injected" for i in failed},
        late=(),
        iterations=0,
        residual=0.0,
        compute_ms=0.0,
        solver_ms=0.0,
        vehicle_iterations={},
    )


class InlineExecutor(concurrent.futures.Executor):
    """Runs each submitted call at once on the caller's thread."""

    def submit(
        self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any
    ) -> concurrent.futures.Future[Any]:
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # handed to whoever waits on the future
            future.set_exception(e)
        return future
