"""The station: composition root of one flight.

It flies a :class:`~groundstation.missions.Mission` with the vehicles' bridges. The
thread that calls :meth:`Station.fly` runs the mission sequence and, at every control
period, one *cycle*:

1. snapshot every bridge's telemetry (the pose table);
2. run the safety monitors on it and start what they latch (hold, brake, land, kill)
   on the vehicle's own command thread, so no blocking command stalls the cycle;
3. while flocking, step DMPC-ADMM over the worker threads for the vehicles under flock
   control, with every vehicle that is not (lost, landing, braking) as an obstacle;
4. pass every setpoint through the choke point and hand it to the bridge, which keeps
   re-sending it at its own rate;
5. post the cycle to the log thread.

Cycles run on an absolute schedule (t0 + k T_s) whose phase, while flocking, follows the
arrival of the poses (:func:`next_cycle_start`), so a cycle computes on poses that have
just arrived; how late each one starts, how long it takes and the pose-to-setpoint
latency of every vehicle are measured and logged.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import functools
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from bridges.base import (
    BridgeError,
    FlightMode,
    Pose,
    Setpoint,
    SetpointKind,
    Telemetry,
    VehicleBridge,
    WorldFrameBridge,
)
from groundstation.control.graph import edges as graph_edges
from groundstation.control.guarantee import guarantees
from groundstation.control.metrics import (
    min_obstacle_distance,
    min_pairwise_distance,
    q_weights,
    tracking_error,
)
from groundstation.control.model import admm_adjustments
from groundstation.control.types import (
    ControlStats,
    FloatArray,
    FlockState,
    Obstacle,
    Reference,
    StepRecord,
)
from groundstation.errors import GroundStationError
from groundstation.geodesy import GeodeticPoint
from groundstation.missions import ACTIONS, Mission, ReferencePlan, velocity_lead
from groundstation.runtime.compose import (
    known_world_origin,
    obstacle_body_id,
    world_origin_from_anchor,
)
from groundstation.runtime.cycle_stats import FlightFigures
from groundstation.runtime.delay import InputHistory
from groundstation.runtime.gap import TOPIC_COST_GAP, GapMonitor, cost_gap_payload
from groundstation.runtime.logsink import LogSink
from groundstation.runtime.shards import controller_processes
from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.runtime.threaded import FlockStepResult, ThreadedDmpc, processes_possible
from groundstation.runtime.workers import ControllerFactory, WorkerResult, default_controllers
from groundstation.safety.choke import choke
from groundstation.safety.monitors import (
    Action,
    ControllerHealth,
    InterlockEvent,
    SafetySupervisor,
    VehicleView,
    pose_finite,
)
from groundstation.safety.preflight import PreflightSource, read_report, report_lines
from groundstation.safety.stop import StopProfile

TOPIC_VEHICLES = "/station/vehicles"
CLAMP_REPORT_EXCESS = 0.01
"""A setpoint clamped by more than this (relative) is reported as an interlock event."""
TOPIC_INTERLOCKS = "/station/interlocks"
TOPIC_CYCLE = "/station/cycle"
TOPIC_MISSION = "/station/mission"
TOPIC_GUARANTEES = "/station/guarantees"
"""Once at the start: what holds for the mission's numbers (Lemma 1, Assumption 2, the
safety filter and its range)."""
TOPIC_PREFLIGHT = "/station/preflight"


class PoseSource(Protocol):
    """Poses by vehicle id (a mocap source); ``None`` when it has none."""

    def pose(self, vehicle_id: str) -> Pose | None:
        """The latest pose (check its age)."""
        ...


class MissionAborted(GroundStationError):
    """The mission could not go on (before takeoff: nothing left the ground)."""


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


@dataclass(frozen=True, slots=True)
class VehicleSummary:
    """How one vehicle's flight ended.

    Attributes:
        vehicle_id: Its name.
        status: Final status.
        took_off: Whether it reached the takeoff altitude.
        landed: Whether it ended on the ground.
        armed: Whether it was still armed at the end.
        action: The latched interlock action at the end (``"NONE"`` = none).
        setpoints_sent: Setpoints its bridge put on the wire.
        max_setpoint_gap_s: Longest gap in its setpoint stream while streaming.
        late_plan_steps: Steps its controller's result came too late and it flew on
            the shifted last plan.
        flock_cycles: Control cycles in which it flew under flock control and was in
            the mode that obeys setpoints (GUIDED / OFFBOARD).
        lost_control: Why it did not obey the station (the ``control_mode`` interlock's
            detail, or its failed mode request), or "".
    """

    vehicle_id: str
    status: str
    took_off: bool
    landed: bool
    armed: bool
    action: str
    setpoints_sent: int
    max_setpoint_gap_s: float
    late_plan_steps: int = 0
    flock_cycles: int = 0
    lost_control: str = ""


@dataclass(frozen=True, slots=True)
class FlightSummary:
    """What a flight did, for the operator and for tests.

    Attributes:
        mission: Mission name.
        completed: Whether the whole sequence ran (no abort, no stop request). A flight
            that completed may still have ``problems``; :attr:`clean` is both.
        reason: Why it ended early ("" when completed).
        duration_s: Wall time from the first connect to the end.
        flock_s: Time spent flocking.
        cycles: Control cycles run.
        missed_deadlines: Cycles that ended after the next one was due.
        lateness_ms: (p50, p99, max) of cycle start lateness.
        compute_ms: (p50, p99, max) of the DMPC step time.
        latency_ms: (p50, p99, max) pose-to-setpoint latency over all setpoints.
        min_separation_m: Smallest horizontal distance between two airborne vehicles.
        separation_floor_m: r_n − α, the distance the controller guarantees.
        separation_violations: Cycles with a pair of airborne vehicles below the floor.
        min_obstacle_distance_m: Smallest distance from a flocking vehicle to a mission
            obstacle's centre (inf if there are none).
        vehicles: Per-vehicle summaries.
        events: Every interlock event.
        log_path: The flight log, or "".
        log_error: The log thread's first error, or None.
        controller_processes: Processes that ran the controller workers (the
            station's included).
        problems: What went wrong although the sequence ran, one line per vehicle: a
            vehicle that did not obey its setpoints (left GUIDED / OFFBOARD, or was
            never put back into it after its takeoff), one that never flew the flock.
    """

    mission: str
    completed: bool
    reason: str
    duration_s: float
    flock_s: float
    cycles: int
    missed_deadlines: int
    lateness_ms: tuple[float, float, float]
    compute_ms: tuple[float, float, float]
    latency_ms: tuple[float, float, float]
    min_separation_m: float
    separation_floor_m: float
    separation_violations: int
    min_obstacle_distance_m: float
    vehicles: tuple[VehicleSummary, ...]
    events: tuple[InterlockEvent, ...]
    log_path: str
    log_error: str | None
    controller_processes: int = 1
    problems: tuple[str, ...] = ()

    @property
    def clean(self) -> bool:
        """The whole sequence ran and every vehicle flew the flock as told."""
        return self.completed and not self.problems


POSE_GUARD_S = 0.004
"""How long after the expected arrival of the flock's poses a phase-locked cycle starts:
room for the bridges' threads to take in a burst of poses and for stream jitter."""

MOCAP_POSE_GUARD_S = 0.0015
"""The same for a mocap source: every body's pose comes from one frame, published
together by one thread, so only the frame's jitter needs room."""

GUIDED_AFTER_TAKEOFF_DELAY_S = 1.0
"""How long after an autopilot ended its own takeoff in HOLD (PX4: AUTO.TAKEOFF, then
AUTO.LOITER) the station asks for GUIDED (OFFBOARD) again, streaming its altitude-hold
setpoints meanwhile. Measured on PX4 v1.16 SITL: asking at the very moment of LOITER
with zero-velocity setpoints froze the climb 0.6 m short (PX4 calls its takeoff done
about 0.4-0.7 m below the target and climbs the rest in LOITER); with the station's
altitude hold streaming, asking at once climbed on. A second lets PX4 settle into LOITER
first; OFFBOARD itself needs only a setpoint within COM_OF_LOSS_T (docs/autopilots.md)."""

TAKEOFF_SIGNAL_MIN_FRACTION = 0.5
"""The autopilot's own end of takeoff counts only above this fraction of the takeoff
height (PX4 measured: LOITER at 2.3-2.6 m of 3 m); the station's altitude hold climbs
the rest."""


def next_cycle_start(
    deadline_s: float,
    end_s: float,
    period_s: float,
    newest_pose_s: float | None = None,
    guard_s: float = POSE_GUARD_S,
) -> float:
    """When the next cycle starts: the absolute schedule, phase-locked to the poses.

    Without poses the next cycle starts at this one's deadline (t0 + k T_s). After an
    overrun it starts at once, and the lost time is dropped: catching up on the old
    schedule would give the next step less than a period, so a controller that once ran
    long would run late again with ever less time, until the whole flock is late.

    With ``newest_pose_s``, the arrival of the newest pose the cycle used, the next cycle
    starts ``guard_s`` (:data:`POSE_GUARD_S`, :data:`MOCAP_POSE_GUARD_S`) after the
    arrival one period later, if that lies within half a period of the deadline and
    after the cycle's end: pose streams repeat with the control period (a 100 Hz mocap,
    a 30 Hz LOCAL_POSITION_NED at a 10 Hz cycle), so the cycle then starts on fresh poses
    instead of ones up to a stream period old, which is most of the pose-to-setpoint
    latency otherwise. A stream that does not repeat with the period only moves the
    phase around; any phase is as good as the plain schedule's.
    """
    if end_s > deadline_s:  # overran: a full period for the next one, from now
        return end_s
    if newest_pose_s is not None:
        start = newest_pose_s + period_s + guard_s
        if abs(start - deadline_s) <= 0.5 * period_s and start > end_s:
            return start
    return deadline_s


@dataclass
class _Vehicle:
    """The station's book-keeping of one vehicle (owned by the station thread)."""

    index: int
    vid: str
    bridge: VehicleBridge
    commands: concurrent.futures.ThreadPoolExecutor
    inputs: InputHistory  # the accelerations sent to it, for the prediction (.delay)
    velocity_lead: float  # where in the step its velocity target lies (_flock_setpoint)
    status: Status = Status.IDLE
    took_off: bool = False
    handled: Action = Action.NONE
    land_sent: bool = False  # a land command was acknowledged (set on the station thread)
    # The land command in flight on the command thread; its result (acknowledged or not)
    # is read back on the station thread (_land_result), never written from the other.
    land_request: concurrent.futures.Future[bool] | None = None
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
    guided_request: concurrent.futures.Future[None] | None = None
    disobeying: bool = False  # it left the mode that obeys setpoints while steered
    lost_control: str = ""  # why it did not obey (for the summary)
    flock_cycles: int = 0  # control cycles under flock control in GUIDED


class Station:
    """Flies one mission.

    Args:
        mission: The validated mission.
        bridges: Vehicle id → its bridge (one per mission vehicle, not yet connected).
        log: Where the flight is logged, or None.
        clock: Station monotonic clock (must match the bridges' clock).
        controllers: Builds the local controllers (tests inject faulty ones).
        progress: Receives one human-readable line at a time.
        stop: Set it (from a signal handler, say) to land everything and end.
        progress_interval_s: Time between progress lines while flying.
        interactive: Wait for :meth:`proceed` before every mission step, and flock
            until :meth:`proceed` rather than for the step's duration (the dashboard).
        poses: Where poses come from instead of the vehicles' telemetry (a mocap
            source, started and closed by the caller); None: the telemetry.
        pin_cpu: While flying, keep this process on one CPU (Linux). Its threads take
            turns on the GIL anyway; on one core each hand-over is a cheap same-core
            wake-up instead of a cross-core one, which measured the DMPC step at
            about half the time with 10 vehicles (docs/benchmarks.md).
        align_to_poses: Phase-lock the flocking cycles to the arrival of the poses
            (:func:`next_cycle_start`); False: the plain absolute schedule.
    """

    def __init__(
        self,
        mission: Mission,
        bridges: Mapping[str, VehicleBridge],
        *,
        log: LogSink | None = None,
        clock: Callable[[], float] = time.monotonic,
        controllers: ControllerFactory = default_controllers,
        progress: Callable[[str], None] | None = None,
        stop: threading.Event | None = None,
        progress_interval_s: float = 2.0,
        interactive: bool = False,
        pin_cpu: bool = True,
        poses: PoseSource | None = None,
        align_to_poses: bool = True,
    ) -> None:
        missing = [v.vehicle_id for v in mission.vehicles if v.vehicle_id not in bridges]
        if missing:
            raise ValueError(f"no bridge for {', '.join(missing)}")
        self.mission = mission
        self._log = log
        self._clock = clock
        self._controllers = controllers
        self._progress = progress or (lambda line: None)
        self.stop_requested = stop or threading.Event()
        self._progress_s = progress_interval_s
        self._vehicles = [
            _Vehicle(
                i,
                spec.vehicle_id,
                bridges[spec.vehicle_id],
                concurrent.futures.ThreadPoolExecutor(
                    1, thread_name_prefix=f"cmd-{spec.vehicle_id}"
                ),
                InputHistory(spec.response_delay_s),
                velocity_lead(spec),
            )
            for i, spec in enumerate(mission.vehicles)
        ]
        self._by_id = {v.vid: v for v in self._vehicles}
        self.supervisor = SafetySupervisor(
            mission.interlocks, mission.fence, [v.vid for v in self._vehicles]
        )
        _, alpha = admm_adjustments(mission.flock, mission.admm)
        self.separation_floor_m = mission.flock.r_sep_m - float(alpha)
        self._dmpc: ThreadedDmpc | None = None
        self._pose_guard_s = POSE_GUARD_S if poses is None else MOCAP_POSE_GUARD_S
        self.controller_processes = 1
        """Processes that ran the controller workers (the station's included)."""
        self._t0 = clock()
        self._cycle_k = 0
        self.figures = FlightFigures()  # bounded: a flight of any length
        self._flock_s = 0.0
        self._last_progress = -math.inf
        self._operator: list[Callable[[], None]] = []
        self._flock_start: float | None = None
        self._interactive = interactive
        self._poses = poses
        self._pin_cpu = pin_cpu
        self._align = align_to_poses
        self._newest_pose_s: float | None = None
        self._proceed = threading.Event()
        self._phase = "idle"
        self._paused = False
        self._plan = mission.reference
        self._plan_t = 0.0
        self._plan_clock: float | None = None
        self._snapshot: StationSnapshot | None = None
        self._recent: list[InterlockEvent] = []
        self.phases = {action: threading.Event() for action in ACTIONS}
        """Set when the mission step of that name starts (tests and the TUI wait on them)."""
        self._last_step: FlockStepResult | None = None
        self._operator_lock = threading.Lock()
        self.world_origin: GeodeticPoint | None = None
        """The world origin every bridge was given (None until it is known)."""
        self._altitude_m = mission.takeoff_altitude_m
        self.guarantees = guarantees(mission.flock, mission.admm)
        """What holds for the mission's numbers (Lemma 1, Assumption 2, the filter)."""
        self._gap: GapMonitor | None = None
        self._last_gap = math.nan

    # ------------------------------------------------------------------ public

    def fly(self) -> FlightSummary:
        """Run the mission sequence; always ends with every airborne vehicle landing."""
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        flocks = any(step.action == "flock" for step in self.mission.sequence)
        every = self.mission.settings.cost_gap_every
        if flocks and every > 0:  # before pinning: its process runs on every CPU, niced
            self._gap = GapMonitor(self.mission.flock, every)
        if self._log is not None:
            self._log.event(TOPIC_GUARANTEES, dataclasses.asdict(self.guarantees), 0.0)
        affinity = _pin_to_one_cpu() if self._pin_cpu else None
        try:
            if flocks:
                # Before connecting: controller processes start while the vehicles do,
                # on the CPUs this process no longer uses if it is pinned.
                free = sorted(affinity - os.sched_getaffinity(0)) if affinity else None
                self._dmpc = self._start_controllers(cpus, free)
            return self._fly()
        finally:
            if affinity is not None:
                os.sched_setaffinity(0, affinity)

    def _start_controllers(self, cpus: int, free: Sequence[int] | None) -> ThreadedDmpc:
        """The flock controller: its workers in this process and, if the mission, the
        controllers and the ``cpus`` allow, in child processes (on the ``free`` CPUs)."""
        n = len(self._vehicles)
        wanted = self.mission.settings.controller_processes
        possible = processes_possible(self._controllers, self._clock)
        processes = controller_processes(wanted, n, cpus) if possible else 1
        dmpc = ThreadedDmpc(
            self.mission.flock,
            self.mission.admm,
            n,
            clock=self._clock,
            controllers=self._controllers,
            processes=processes,
            cpus=free or None,
        )
        if processes > 1:
            self._progress(f"controllers in {processes} processes ({n} vehicles)")
        self.controller_processes = processes
        return dmpc

    def _fly(self) -> FlightSummary:
        completed, reason = False, ""
        try:
            for step in self.mission.sequence:
                if self.stop_requested.is_set():
                    reason = "stop requested"
                    break
                if self._interactive:
                    self._wait_for_operator(step.action)
                    if self.stop_requested.is_set():
                        reason = "stop requested"
                        break
                self._phase = step.action
                self._mission_event(f"step {step.action}")
                self.phases[step.action].set()
                if step.action == "connect":
                    self._connect()
                elif step.action == "prearm":
                    self._prearm()
                elif step.action == "arm":
                    self._arm()
                elif step.action == "takeoff":
                    self._takeoff(step.altitude_m or self.mission.takeoff_altitude_m)
                elif step.action == "flock":
                    self._flock(step.duration_s or 0.0)
                elif step.action == "land":
                    self._land_all("mission")
            else:
                completed = not self.stop_requested.is_set()
                if not completed:
                    reason = "stop requested"
        except MissionAborted as e:
            reason = str(e)
            self._progress(f"mission aborted: {reason}")
        finally:
            try:
                if any(self._airborne(v) or v.status == Status.ARMED for v in self._vehicles):
                    self._phase = "land"
                    self._land_all(reason or "end of mission")
            finally:
                self._phase = "done"
                self._publish_snapshot(self._clock(), None)
                summary = self._summary(completed, reason)
                self._shutdown()
        return summary

    # ------------------------------------------------------------------ operator

    def snapshot(self) -> StationSnapshot | None:
        """The latest snapshot (any thread; None before the first)."""
        return self._snapshot

    def proceed(self) -> None:
        """Start the next mission step (interactive mode), or end flocking early."""
        self._proceed.set()

    def pause(self) -> None:
        """Every flocking vehicle stops and holds; the reference stops too."""
        self._operator_call(self._set_paused, True).result(timeout=5.0)

    def resume(self) -> None:
        """Release a pause."""
        self._operator_call(self._set_paused, False).result(timeout=5.0)

    def hold(self, vehicle_id: str) -> None:
        """Take one vehicle out of the flock: it stops and holds (an obstacle to the rest)."""
        self._operator_call(self._hold_one, vehicle_id).result(timeout=5.0)

    def land(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle, or all of them."""
        self._operator_call(self._land_some, vehicle_id).result(timeout=5.0)

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        """Fly on from the current reference position at this velocity (clamped to v̄)."""
        self._operator_call(self._set_velocity, np.asarray(velocity_mps, float)).result(timeout=5.0)

    def _set_paused(self, paused: bool) -> None:
        if paused == self._paused:
            return
        self._paused = paused
        for v in self._vehicles:
            if v.status == Status.FLOCKING:
                v.stop = None  # a fresh stop on pause, none on resume
                # Controllers idle while paused: the timeout restarts when they resume.
                v.last_result_s = None
        self._mission_event("pause" if paused else "resume")

    def _hold_one(self, vehicle_id: str) -> None:
        v = self._vehicle(vehicle_id)
        if v.status in (Status.FLOCKING, Status.TAKING_OFF):
            v.status = Status.OVERRIDDEN
            v.operator_hold = True
            v.stop = None
            self._mission_event(f"operator hold {vehicle_id}")

    def _land_some(self, vehicle_id: str | None) -> None:
        targets = self._vehicles if vehicle_id is None else [self._vehicle(vehicle_id)]
        for v in targets:
            if self._airborne(v) and v.status != Status.LANDING:
                v.status = Status.LANDING
                self._land(v)
        self._mission_event(f"operator land {vehicle_id or 'all'}")

    def _set_velocity(self, velocity_mps: FloatArray) -> None:
        if velocity_mps.shape != (2,) or not np.all(np.isfinite(velocity_mps)):
            raise ValueError(f"reference velocity must be 2 finite numbers, got {velocity_mps}")
        speed = float(np.linalg.norm(velocity_mps))
        vmax = self.mission.flock.max_speed_mps
        if speed > vmax:
            velocity_mps = velocity_mps * (vmax / speed)
        here = self._plan.at(self._plan_t).position_m
        self._plan = ReferencePlan(here, velocity_mps)
        self._plan_t = 0.0
        self._mission_event(f"reference velocity {velocity_mps.round(3).tolist()} m/s")

    def _vehicle(self, vehicle_id: str) -> _Vehicle:
        v = self._by_id.get(vehicle_id)
        if v is None:
            raise ValueError(f"no vehicle {vehicle_id!r} (known: {', '.join(self._by_id)})")
        return v

    def _wait_for_operator(self, step: str) -> None:
        """Interactive mode: keep cycling (monitors, snapshots) until proceed()."""
        self._phase = f"ready: {step}"
        self._progress(f"waiting for the operator to start: {step}")
        connected = any(v.status != Status.IDLE for v in self._vehicles)
        period = self.mission.flock.sample_time_s
        while not self._proceed.is_set() and not self.stop_requested.is_set():
            if connected:
                self._run_cycles(until=lambda now: self._proceed.is_set(), control=False)
            else:
                self._drain_operator()
                self._publish_snapshot(self._clock(), None)
                self.stop_requested.wait(period)
        self._proceed.clear()

    def request_estop(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle or all (any thread); takes effect at the next cycle."""
        self._operator_call(
            lambda: self._apply(self.supervisor.estop(self._clock(), vehicle_id))
        ).result(timeout=5.0)

    def request_kill(self, vehicle_id: str | None = None) -> str:
        """First step of a kill (any thread): returns the token to confirm with.

        Nothing happens to the vehicle until :meth:`confirm_kill` is called with the
        token within the interlocks' ``kill_confirm_s``.
        """
        token: str = self._operator_call(
            lambda: self.supervisor.request_kill(self._clock(), vehicle_id)
        ).result(timeout=5.0)
        return token

    def confirm_kill(self, token: str) -> None:
        """Second step of a kill (any thread): stops the motors at the next cycle.

        Raises:
            KillRejected: The token is wrong, used or expired; nothing happens.
        """
        self._operator_call(
            lambda: self._apply(self.supervisor.confirm_kill(self._clock(), token))
        ).result(timeout=5.0)

    def _operator_call(
        self, action: Callable[..., object], *args: object
    ) -> concurrent.futures.Future[Any]:
        """Run ``action(*args)`` on the station thread at the next cycle; its result or
        error comes back through the future."""
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                future.set_result(action(*args))
            except Exception as e:  # handed back to the caller's thread
                future.set_exception(e)

        with self._operator_lock:
            self._operator.append(run)
        return future

    # ------------------------------------------------------------------ phases

    def _parallel(
        self, name: str, action: Callable[[_Vehicle], None], vehicles: Sequence[_Vehicle]
    ) -> list[tuple[_Vehicle, Exception]]:
        failures: list[tuple[_Vehicle, Exception]] = []
        futures = {v.commands.submit(action, v): v for v in vehicles}
        for fut, v in futures.items():
            try:
                fut.result()
            except Exception as e:  # collected and reported with the vehicle's name
                failures.append((v, e))
                self._progress(f"{v.vid}: {name} failed: {e}")
        return failures

    def _connect(self) -> None:
        timeout = self.mission.settings.connect_timeout_s
        failures = self._parallel("connect", lambda v: v.bridge.connect(timeout), self._vehicles)
        if failures:
            raise MissionAborted(
                "could not connect to " + ", ".join(f"{v.vid} ({e})" for v, e in failures)
            )
        for v in self._vehicles:
            v.status = Status.CONNECTED
        self._progress(f"connected to {len(self._vehicles)} vehicles")
        self._establish_world_frame(None)

    def _establish_world_frame(self, timeout_s: float | None) -> None:
        """Give every bridge that converts from a frame of its vehicle's own
        (:class:`WorldFrameBridge`) the world origin: the mission's, or the one that puts
        the anchor vehicle's EKF origin at its ``start_m``, once the anchor reports it.

        Args:
            timeout_s: How long to wait for the anchor's EKF origin; None: do not wait
                (it is established later if the anchor has not reported it yet).

        Raises:
            MissionAborted: The anchor reported no EKF origin within ``timeout_s``.
        """
        if self.world_origin is not None:
            return
        origin = known_world_origin(self.mission)
        anchor = self.mission.world.anchor
        if origin is None and anchor is not None:
            bridge = self._by_id[anchor].bridge
            start = self._clock()
            deadline = start + (timeout_s or 0.0)
            last_line = start
            ekf_origin = bridge.telemetry().ekf_origin
            while ekf_origin is None and timeout_s is not None:
                now = self._clock()
                if now >= deadline or self.stop_requested.is_set():
                    raise MissionAborted(
                        f"no world frame: {anchor}, whose EKF origin anchors it ([world] "
                        f"anchor), reported none (GPS_GLOBAL_ORIGIN) within {timeout_s:g} s"
                    )
                if now - last_line >= self._progress_s:
                    last_line = now
                    self._progress(
                        f"waiting for {anchor}'s EKF origin to place the world frame "
                        f"({now - start:.0f} s of {timeout_s:g} s)"
                    )
                self.stop_requested.wait(0.05)  # telemetry is published every <= 50 ms
                ekf_origin = bridge.telemetry().ekf_origin
            if ekf_origin is None:
                return
            origin = world_origin_from_anchor(self.mission, ekf_origin)
            spec = self.mission.vehicles[self._by_id[anchor].index]
            self._mission_event(
                f"world origin {origin}: {anchor}'s EKF origin {ekf_origin} at its start "
                f"({spec.start_enu_m[0]:g}, {spec.start_enu_m[1]:g}) m"
            )
        elif origin is not None:
            self._mission_event(f"world origin {origin}")
        if origin is None:
            return  # no vehicle reports about an origin of its own
        self.world_origin = origin
        for v in self._vehicles:
            if isinstance(v.bridge, WorldFrameBridge):
                v.bridge.use_world_frame(origin)

    def _prearm(self) -> None:
        timeout = self.mission.settings.ready_timeout_s
        start = self._clock()
        self._establish_world_frame(timeout)
        remaining = max(0.0, start + timeout - self._clock())
        failures = self._wait_ready(remaining)
        if failures:
            raise MissionAborted("not ready: " + ", ".join(f"{v.vid} ({e})" for v, e in failures))
        self._wait_for_poses(timeout)
        parameter_problems = self._check_parameters()
        now = self._clock()
        problems = self.supervisor.prearm(
            now,
            self._views(now),
            starts_enu_m={spec.vehicle_id: spec.start_enu_m for spec in self.mission.vehicles},
            start_tolerance_m=self.mission.world.start_tolerance_m,
        )
        problems = parameter_problems + problems
        if problems:
            raise MissionAborted("pre-arm checks failed: " + "; ".join(problems))
        self._progress("pre-arm checks passed")

    def _wait_ready(self, timeout_s: float) -> list[tuple[_Vehicle, Exception]]:
        """Every vehicle's ``wait_ready`` at once; meanwhile, every progress interval, a
        line with how long the station has waited and what each vehicle still lacks
        (``Telemetry.not_ready``: EKF flags by name, GPS fix, pose, origin)."""
        start = self._clock()
        futures = {v.commands.submit(v.bridge.wait_ready, timeout_s): v for v in self._vehicles}
        pending = set(futures)
        while pending:
            _, pending = concurrent.futures.wait(pending, timeout=self._progress_s)
            if not pending:
                break
            waiting = sorted((futures[f] for f in pending), key=lambda v: v.index)
            lacking: dict[str, list[str]] = {}  # what is missing -> who lacks it
            for v in waiting:
                tel = v.bridge.telemetry()
                what = ", ".join(tel.not_ready) if tel.not_ready else "a fresh pose"
                lacking.setdefault(what, []).append(v.vid)
            self._progress(
                f"waiting for {len(waiting)} of {len(self._vehicles)} vehicles to be ready "
                f"({self._clock() - start:.0f} s of {timeout_s:.0f} s): "
                + "; ".join(
                    f"{', '.join(vids)} {'lacks' if len(vids) == 1 else 'lack'} {what}"
                    for what, vids in lacking.items()
                )
            )
        failures: list[tuple[_Vehicle, Exception]] = []
        for fut, v in futures.items():
            try:
                fut.result()
            except Exception as e:  # collected and reported with the vehicle's name
                failures.append((v, e))
                self._progress(f"{v.vid}: wait ready failed: {e}")
        return failures

    def _check_parameters(self) -> list[str]:
        """Read the autopilot parameters of every MAVLink vehicle (all at once, each on
        its command thread), report them and their contradictions with the flock, log
        them, and return what breaks the mission's ``[parameters]`` (safety/preflight.py)."""
        mission = self.mission
        futures = [
            v.commands.submit(
                read_report,
                v.vid,
                spec.autopilot,
                v.bridge,
                mission.parameters,
                mission.flock,
                has_fence=mission.fence is not None,
            )
            for v, spec in zip(self._vehicles, mission.vehicles, strict=True)
            if isinstance(v.bridge, PreflightSource)
        ]
        reports = [future.result() for future in futures]
        for line in report_lines(reports):
            self._progress(line)
        if self._log is not None:
            t = max(self._clock() - self._t0, 0.0)
            for report in reports:
                self._log.event(TOPIC_PREFLIGHT, report.as_payload(), t)
        return [problem.message for report in reports for problem in report.problems]

    def _wait_for_poses(self, timeout_s: float) -> None:
        """With a separate pose source (mocap), wait until it has a fresh pose of every
        vehicle (it publishes a body only after a few consistent frames), bounded by
        ``timeout_s``; the pre-arm check then reports whoever still has none."""
        if self._poses is None:
            return
        fresh = self.mission.interlocks.pose_timeout_s
        deadline = self._clock() + timeout_s
        while self._clock() < deadline and not self.stop_requested.is_set():
            now = self._clock()
            poses = [self._poses.pose(v.vid) for v in self._vehicles]
            if all(p is not None and now - p.time_s <= fresh for p in poses):
                return
            self.stop_requested.wait(0.05)  # mocap frames come at ~100 Hz

    def _arm(self) -> None:
        self._establish_world_frame(self.mission.settings.ready_timeout_s)  # if no prearm
        timeout = self.mission.settings.command_timeout_s

        def arm(v: _Vehicle) -> None:
            v.bridge.set_mode(FlightMode.GUIDED, timeout)
            v.bridge.arm(timeout)

        failures = self._parallel("arm", arm, self._vehicles)
        for v in self._vehicles:
            if all(v is not f[0] for f in failures):
                v.status = Status.ARMED
        if failures:
            raise MissionAborted(
                "arming failed: " + ", ".join(f"{v.vid} ({e})" for v, e in failures)
            )
        self._progress(f"armed {len(self._vehicles)} vehicles in GUIDED")

    def _takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` above each vehicle's home, and put each back into
        the mode that obeys setpoints where its autopilot leaves another by design.

        A vehicle is up when its autopilot no longer flies a takeoff of its own
        (``Telemetry.taking_off``), it is in GUIDED or in the HOLD an autopilot ends its
        takeoff in (PX4's AUTO.LOITER), and either its height above its home is within
        the takeoff tolerance or its autopilot's takeoff has ended (seen and gone) above
        :data:`TAKEOFF_SIGNAL_MIN_FRACTION` of the height: it then hovers on the
        station's altitude hold (home + ``altitude_m``). One that ended its takeoff in
        HOLD is asked for GUIDED (PX4 OFFBOARD) :data:`GUIDED_AFTER_TAKEOFF_DELAY_S`
        later; the step ends once every vehicle is up and every such request answered
        (one that failed trips the ``control_mode`` interlock when flocking starts).
        """
        self._altitude_m = altitude_m
        timeout = self.mission.settings.command_timeout_s
        ready = [v for v in self._vehicles if v.status == Status.ARMED]
        for v in ready:  # where the ground is, for a vehicle that reports no home
            pose = v.bridge.telemetry().pose
            v.ground_z = None if pose is None else float(pose.position_enu_m[2])
        failures = self._parallel("takeoff", lambda v: v.bridge.takeoff(altitude_m, timeout), ready)
        for v in ready:
            if all(v is not f[0] for f in failures):
                v.status = Status.TAKING_OFF
        if failures:
            raise MissionAborted(
                "takeoff refused: " + ", ".join(f"{v.vid} ({e})" for v, e in failures)
            )
        climb = self.mission.limits.max_climb_mps
        limit = self._clock() + altitude_m / min(climb, 1.0) + 15.0
        tol = self.mission.settings.takeoff_tolerance_m

        def up(now: float) -> bool:
            done = True
            for v in self._vehicles:
                if v.status == Status.TAKING_OFF:
                    done = self._took_off(v, altitude_m, tol, now) and done
                if v.guided_due_s is not None and now >= v.guided_due_s:
                    v.guided_due_s = None
                    v.guided_request = v.commands.submit(
                        v.bridge.set_mode, FlightMode.GUIDED, timeout
                    )
                if v.guided_due_s is not None or self._guided_pending(v):
                    done = False
            return done

        self._run_cycles(until=lambda now: up(now) or now > limit, control=False)
        slow = [v.vid for v in self._vehicles if v.status == Status.TAKING_OFF]
        if slow:
            raise MissionAborted(f"{', '.join(slow)} did not reach {altitude_m:g} m in time")
        self._progress(f"all {len(self._vehicles)} vehicles at {altitude_m:g} m")

    def _took_off(self, v: _Vehicle, altitude_m: float, tol: float, now: float) -> bool:
        """Whether ``v`` (taking off) is up now; if so it joins the flock's hover."""
        tel = v.bridge.telemetry()
        if tel.taking_off:
            v.saw_takeoff = True
        pose = tel.pose
        if pose is None:
            return False
        v.home_z = self._home_z(v, tel)
        height = float(pose.position_enu_m[2]) - v.home_z
        reached = abs(height - altitude_m) <= tol
        signalled = (
            v.saw_takeoff
            and tel.armed
            and not tel.landed
            and height >= TAKEOFF_SIGNAL_MIN_FRACTION * altitude_m
        )
        # Never while the autopilot still flies its own takeoff (PX4 in AUTO.TAKEOFF
        # whose height reads right already: measured on real PX4, its home and its
        # estimate disagree by tenths of a metre), and only in GUIDED or in the HOLD an
        # autopilot ends its takeoff in by design: another mode is a failsafe or a pilot.
        if (
            not (reached or signalled)
            or tel.taking_off
            or tel.mode not in (FlightMode.GUIDED, FlightMode.HOLD)
        ):
            return False
        v.status = Status.FLOCKING
        v.took_off = True
        v.bridge.send_setpoint(self._hover(v, pose))
        if tel.mode is FlightMode.HOLD:  # the autopilot's own end of takeoff (PX4)
            v.guided_due_s = now + GUIDED_AFTER_TAKEOFF_DELAY_S
            line = (
                f"{v.vid}: takeoff ended in {tel.mode_name} at {height:.2f} m above home; "
                f"asking for GUIDED in {GUIDED_AFTER_TAKEOFF_DELAY_S:g} s"
            )
            self._progress(line)
            self._mission_event(line)
        return True

    def _guided_pending(self, v: _Vehicle) -> bool:
        """Whether ``v``'s request for GUIDED after its takeoff is still running; when it
        has ended in failure, the failure is reported (once)."""
        request = v.guided_request
        if request is None:
            return False
        if not request.done():
            return True
        v.guided_request = None
        error = request.exception()
        if error is not None:
            v.lost_control = f"not put back into GUIDED after its takeoff: {error}"
            self._failed(v, f"GUIDED after takeoff failed: {error}")
        return False

    def _home_z(self, v: _Vehicle, tel: Telemetry) -> float:
        """World z of ``v``'s home (m): its autopilot's HOME_POSITION where the bridge
        reports it, else the ground it stood on at takeoff, else 0."""
        if tel.home_enu_m is not None:
            return float(tel.home_enu_m[2])
        return 0.0 if v.ground_z is None else v.ground_z

    def _flock(self, duration_s: float) -> None:
        assert self._dmpc is not None  # started by fly(), since the sequence flocks
        self._dmpc.reset()  # a fresh start for every flocking step
        for v in self._vehicles:
            v.last_result_s = None  # the controller timeout counts from this step's start
        if self._dmpc.fallback_reason:
            self._progress(f"warning: {self._dmpc.fallback_reason}; those controllers run here")
        self._flock_start = self._clock()
        end = self._flock_start + duration_s
        if self._interactive:  # until the operator moves on
            self._run_cycles(until=lambda now: self._proceed.is_set(), control=True)
            self._proceed.clear()
        else:
            self._run_cycles(until=lambda now: now >= end, control=True)
        self._flock_s = self._flock_time(self._clock())
        for v in self._vehicles:
            pose = v.bridge.telemetry().pose
            if v.status == Status.FLOCKING and pose is not None:
                v.bridge.send_setpoint(self._hover(v, pose))

    def _land_all(self, why: str) -> None:
        for v in self._vehicles:
            if v.status in (Status.LANDED, Status.KILLED, Status.IDLE, Status.CONNECTED):
                continue
            if v.status != Status.LANDING:
                v.status = Status.LANDING
                self._land(v)
        self._progress(f"landing all vehicles ({why})")
        alt = self.mission.takeoff_altitude_m
        limit = self._clock() + alt / max(self.mission.limits.max_descent_mps, 0.1) + 20.0
        self._run_cycles(
            until=lambda now: self._all_down() or now > limit, control=False, stoppable=False
        )

    # ------------------------------------------------------------------ the cycle

    def _run_cycles(
        self, until: Callable[[float], bool], *, control: bool, stoppable: bool = True
    ) -> None:
        period = self.mission.flock.sample_time_s
        next_s = self._clock()
        while True:
            now = self._clock()
            if stoppable and self.stop_requested.is_set():
                return
            if until(now):
                return
            lateness = now - next_s
            self.figures.lateness.add(1e3 * max(lateness, 0.0))
            deadline = next_s + period
            self._newest_pose_s = None
            self._cycle(now, deadline, control)
            end = self._clock()
            if end > deadline:
                self.figures.missed += 1
            next_s = next_cycle_start(
                deadline,
                end,
                period,
                self._newest_pose_s if self._align else None,
                self._pose_guard_s,
            )
            wait = next_s - self._clock()
            if wait > 0.0:
                if stoppable:
                    self.stop_requested.wait(wait)  # returns early on a stop request
                else:
                    time.sleep(wait)  # landing: keep the schedule, ignore stop requests

    def _views(self, now: float, *, control: bool = False) -> dict[str, VehicleView]:
        """What the supervisor sees of each vehicle this cycle.

        A vehicle counts as controlled (its controller must produce results within
        ``controller_timeout_s``) only in control cycles: one that reached the takeoff
        altitude hovers on its hover setpoint while the others climb, or while the
        station waits for the operator, and no controller is asked for it then.
        """
        views: dict[str, VehicleView] = {}
        for v in self._vehicles:
            tel = v.bridge.telemetry()
            if self._poses is not None:  # the pose table comes from mocap
                tel = dataclasses.replace(tel, pose=self._poses.pose(v.vid))
            if tel.pose is not None:
                v.last_pose = tel.pose
            v.home_z = self._home_z(v, tel)
            flying = v.status in (Status.FLOCKING, Status.OVERRIDDEN) and v.took_off
            views[v.vid] = VehicleView(
                tel,
                ControllerHealth(v.last_result_s, v.error, v.fallback_streak),
                flying,
                controlled=control and v.status == Status.FLOCKING and not self._paused,
                steered=self._steered(v),
            )
        return views

    def _steered(self, v: _Vehicle) -> bool:
        """Whether the station steers ``v`` with setpoints now, so that it must be in
        GUIDED: flocking (once its request for GUIDED after the takeoff, if any, has
        been answered), or braking / held on the station's stop setpoints."""
        if not v.took_off or v.guided_due_s is not None or v.guided_request is not None:
            return False
        if v.status == Status.FLOCKING:
            return True
        return v.status == Status.OVERRIDDEN and (
            v.operator_hold or self.supervisor.action(v.vid) == Action.BRAKE
        )

    def _drain_operator(self) -> None:
        with self._operator_lock:
            pending, self._operator = self._operator, []
        for action in pending:
            action()

    def _cycle(self, now: float, deadline: float, control: bool) -> None:
        self._drain_operator()
        views = self._views(now, control=control)
        self._apply(self.supervisor.evaluate(now, views))
        self._update_landed(views)
        if control:
            self._advance_reference(now)
        # What the cycle's parts share, taken once: the reference and the obstacles
        # (mocap lookups for tracked ones).
        reference = self._reference(now)
        obstacles = self._mission_obstacles(now)
        if control and self._dmpc is not None:
            self._control(now, deadline, views, reference, obstacles)
        else:
            self._hold_overridden(views)
            self._hover_flocking(views)
        self._measure(views, obstacles)  # after the setpoints are out: not on their path
        geometry = self._cycle_geometry(views)  # once, for the log and the dashboard
        self._log_cycle(now, views, control, reference, obstacles, geometry)
        self._publish_snapshot(now, views, reference, obstacles, geometry)
        if now - self._last_progress >= self._progress_s:
            self._last_progress = now
            self._progress(self._progress_line(now, views))

    def _apply(self, events: Sequence[InterlockEvent]) -> None:
        self._recent = (self._recent + list(events))[-50:]
        for ev in events:
            if ev.kind == "control_mode" and ev.vehicle_id in self._by_id:
                v = self._by_id[ev.vehicle_id]
                v.disobeying = True
                if not v.lost_control:
                    v.lost_control = ev.detail.removeprefix(f"{v.vid}: ")
            self._progress(
                f"interlock {ev.kind} {ev.vehicle_id or 'all'}: {ev.action.name} ({ev.detail})"
            )
            if self._log is not None:
                self._log.event(
                    TOPIC_INTERLOCKS,
                    {
                        "vehicle": ev.vehicle_id,
                        "kind": ev.kind,
                        "action": ev.action.name,
                        "detail": ev.detail,
                    },
                    max(ev.time_s - self._t0, 0.0),
                )
        timeout = self.mission.settings.command_timeout_s
        for v in self._vehicles:
            action = self.supervisor.action(v.vid)
            if action <= v.handled:
                continue
            v.handled = action
            if v.status in (Status.LANDED, Status.KILLED, Status.IDLE, Status.CONNECTED):
                if action == Action.KILL and v.status != Status.KILLED:
                    self._submit(v, "kill", v.bridge.kill, timeout)
                continue
            if action == Action.KILL:
                v.status = Status.KILLED
                self._submit(v, "kill", v.bridge.kill, timeout)
            elif action == Action.LAND:
                v.status = Status.LANDING
                self._land(v)
            elif action == Action.HOLD:
                v.status = Status.OVERRIDDEN
                self._submit(v, "hold", self._hold_mode, v, timeout)
            elif action == Action.BRAKE:
                v.status = Status.OVERRIDDEN

    def _submit(self, v: _Vehicle, name: str, fn: Callable[..., None], *args: object) -> None:
        """Run a blocking command on the vehicle's own command thread."""
        v.commands.submit(self._command, v, name, functools.partial(fn, *args))

    def _hold_mode(self, v: _Vehicle, timeout: float) -> None:
        v.bridge.stop_setpoints()
        v.bridge.set_mode(FlightMode.HOLD, timeout)

    def _command(self, v: _Vehicle, name: str, action: Callable[[], None]) -> None:
        try:
            action()
        except BridgeError as e:
            self._failed(v, f"{name} failed: {e}")

    def _failed(self, v: _Vehicle, what: str) -> None:
        """Tell the operator and the log that a command to ``v`` failed (any thread)."""
        self._progress(f"{v.vid}: {what}")
        self._mission_event(f"{v.vid}: {what}")

    def _land(self, v: _Vehicle) -> None:
        """Send LAND on the vehicle's command thread (again later if it fails)."""
        self._land_result(v)
        if v.land_request is not None:
            return  # one in flight
        v.land_request = v.commands.submit(self._land_command, v)

    def _land_command(self, v: _Vehicle) -> bool:
        """On the command thread: whether the vehicle acknowledged LAND."""
        try:
            v.bridge.land(self.mission.settings.command_timeout_s)
            return True
        except BridgeError as e:
            self._failed(v, f"land failed: {e} (will retry when its link is back)")
            return False

    def _land_result(self, v: _Vehicle) -> None:
        """Take a finished land command's result (station thread)."""
        request = v.land_request
        if request is None or not request.done():
            return
        v.land_request = None
        try:
            v.land_sent = v.land_sent or request.result()
        except Exception as e:  # a bug in a bridge: report it, retry later
            self._failed(v, f"land raised {type(e).__name__}: {e}")

    def _update_landed(self, views: Mapping[str, VehicleView]) -> None:
        for v in self._vehicles:
            tel = views[v.vid].telemetry
            self._land_result(v)
            if v.status == Status.LANDING and not v.land_sent and tel.link_ok:
                self._land(v)  # its link came back: land it now
            if v.status in (Status.LANDING, Status.KILLED) and tel.landed and not tel.armed:
                v.status = Status.LANDED if v.status == Status.LANDING else Status.KILLED

    def _all_down(self) -> bool:
        for v in self._vehicles:
            tel = v.bridge.telemetry()
            if v.status in (Status.IDLE, Status.CONNECTED):
                continue
            if tel.armed or not tel.landed:
                if self.supervisor.lost(v.vid):
                    continue  # cannot know; its own failsafe lands it
                return False
        return True

    def _airborne(self, v: _Vehicle) -> bool:
        return v.status in (Status.TAKING_OFF, Status.FLOCKING, Status.OVERRIDDEN, Status.LANDING)

    # ------------------------------------------------------------------ control

    def _flock_time(self, now: float) -> float:
        return 0.0 if self._flock_start is None else now - self._flock_start

    def _reference(self, now: float) -> Reference:
        return self._plan.at(self._plan_t)

    def _mission_obstacles(self, now: float) -> tuple[Obstacle, ...]:
        """Mission obstacles now: measured by mocap where tracked and seen lately,
        else predicted with constant velocity (17) from the mission's values."""
        dt = self._flock_time(now)
        out = [o.at(dt) for o in self.mission.obstacles]
        if self._poses is not None:
            for t in self.mission.tracked_obstacles:
                pose = self._poses.pose(obstacle_body_id(t.body))
                if pose is not None and now - pose.time_s <= self.mission.interlocks.pose_timeout_s:
                    out[t.index] = Obstacle(
                        pose.position_enu_m[:2], pose.velocity_enu_mps[:2], out[t.index].radius_m
                    )
        return tuple(out)

    def _advance_reference(self, now: float) -> None:
        if self._plan_clock is not None and not self._paused:
            self._plan_t += now - self._plan_clock  # the reference waits during a pause
        self._plan_clock = now

    def _control(
        self,
        now: float,
        deadline: float,
        views: Mapping[str, VehicleView],
        reference: Reference,
        mission_obstacles: Sequence[Obstacle],
    ) -> None:
        assert self._dmpc is not None
        flock = self.mission.flock
        if self._paused:
            self._hold_overridden(views)
            return
        pose_timeout = self.mission.interlocks.pose_timeout_s
        # A vehicle the station does not steer is an obstacle the others keep clear of on
        # their own, the whole r_n: a margin covers the few centimetres their velocity
        # loops carry them inside a constraint the controller holds exactly.
        r_uncontrolled = flock.r_sep_m + self.mission.settings.uncontrolled_margin_m
        states: dict[int, FloatArray] = {}
        obstacles = list(mission_obstacles)
        poses: dict[int, Pose] = {}
        for v in self._vehicles:
            pose = views[v.vid].telemetry.pose
            under_control = (
                v.status == Status.FLOCKING
                and self.supervisor.action(v.vid) == Action.NONE
                and pose is not None
                and now - pose.time_s <= pose_timeout
            )
            if under_control and pose is not None:
                # Plan from where the vehicle will be when this step's input acts.
                p, vel = v.inputs.predict(
                    pose.position_enu_m[:2],
                    pose.velocity_enu_mps[:2],
                    pose.time_s,
                    now + v.inputs.delay_s,
                )
                states[v.index] = np.concatenate([p, vel])
                poses[v.index] = pose
                if views[v.vid].telemetry.mode is FlightMode.GUIDED:
                    v.flock_cycles += 1
            elif (
                v.disobeying
                and self._airborne(v)
                and pose is not None
                and pose_finite(pose)
                and now - pose.time_s <= pose_timeout
            ):
                # Out of the station's control but measured: where it is, moving as it
                # moves (its autopilot or its pilot flies it, not the station's stop).
                obstacles.append(
                    Obstacle(pose.position_enu_m[:2], pose.velocity_enu_mps[:2], r_uncontrolled)
                )
            elif self._airborne(v) and v.last_pose is not None:
                # Not under flock control but in the air: an obstacle for the others.
                # Braking or lost: it ends (and is held) at its stopping point, braking
                # from where the inputs it was sent carried it after its last pose.
                if v.stop is not None:
                    obstacles.append(Obstacle(v.stop.end_m, np.zeros(2), r_uncontrolled))
                else:
                    obstacles.append(self._lost_obstacle(v, now, r_uncontrolled))
        self._hold_overridden(views)
        if not states:
            return
        self._newest_pose_s = max(p.time_s for p in poses.values())

        def send(msg: WorkerResult) -> None:
            v = self._vehicles[msg.sender]
            if msg.result is None:
                v.error = msg.error
                return
            v.last_result_s = self._clock()
            v.fallback_streak = v.fallback_streak + 1 if msg.result.fallback else 0
            v.last_input = np.asarray(msg.result.input_mps2)
            v.plan, v.plan_t = msg.result.plan_mps2, now
            pose = poses[msg.sender]
            planned_v = states[msg.sender][flock.dim :]
            sp = self._flock_setpoint(v, pose, planned_v, v.last_input)
            self._send(v, sp, pose)

        result = self._dmpc.step(
            states,
            reference,
            obstacles,
            deadline - 0.1 * flock.sample_time_s,
            on_result=send,
        )
        self.figures.compute.add(result.compute_ms)
        self._last_step = result
        for i in result.late:
            self._fly_last_plan(self._vehicles[i], poses[i], states[i][flock.dim :], now)
        self._offer_gap(states, reference, obstacles, result)

    def _offer_gap(
        self,
        states: Mapping[int, FloatArray],
        reference: Reference,
        obstacles: Sequence[Obstacle],
        result: FlockStepResult,
    ) -> None:
        """Hand this step to the cost-gap monitor (it samples one in ``cost_gap_every``,
        never blocks) and log the gaps it has finished."""
        if self._gap is None:
            return
        order = sorted(states)
        plans = [result.results[i].nominal_mps2 if i in result.results else None for i in order]
        if order and all(p is not None for p in plans):
            m = self.mission.flock.dim
            x = np.array([states[i] for i in order])
            self._gap.offer(
                self._cycle_k,
                FlockState(x[:, :m], x[:, m:]),
                reference,
                obstacles,
                np.stack([p for p in plans if p is not None]),
            )
        for g in self._gap.results():
            self._last_gap = g.relative
            if self._log is not None:
                self._log.event(
                    TOPIC_COST_GAP, cost_gap_payload(g), max(self._clock() - self._t0, 0.0)
                )

    def _fly_last_plan(self, v: _Vehicle, pose: Pose, planned_v: FloatArray, now: float) -> None:
        """A late worker's vehicle: the next input of its last plan, shifted (33).

        Its controller's result did not come in time, so rather than keep the last
        setpoint (a constant acceleration), the vehicle flies on along the plan it was
        coordinated with; the controller-failure interlock still trips once no result
        has come for ``controller_timeout_s`` (at most half the plan: mission validation).
        """
        if v.plan is None:
            return
        shift = round((now - v.plan_t) / self.mission.flock.sample_time_s)
        if not 0 < shift < len(v.plan):
            return
        v.late_plan_steps += 1
        v.last_input = np.asarray(v.plan[shift])
        self._send(v, self._flock_setpoint(v, pose, planned_v, v.last_input), pose)

    def _hold_overridden(self, views: Mapping[str, VehicleView]) -> None:
        """BRAKE (and pause, and an operator hold): stop, then hold where the stop ends.

        The stop is :class:`~groundstation.safety.stop.StopProfile`'s: the same duration
        v̄/ū for every vehicle, so vehicles that brake together (a pause, a flock whose
        controllers all failed) keep their formation while they stop.
        """
        now = self._clock()
        for v in self._vehicles:
            braking = v.status == Status.OVERRIDDEN and (
                v.operator_hold or self.supervisor.action(v.vid) == Action.BRAKE
            )
            paused = self._paused and v.status == Status.FLOCKING
            if braking or paused:
                pose = views[v.vid].telemetry.pose
                if pose is None or not pose_finite(pose):
                    continue  # the bridge keeps its last setpoint; the pose monitors act
                if v.disobeying:
                    # It does not fly the stop; should it come back to GUIDED, it stops
                    # where it is then, not back at where the stop began.
                    self._send(v, self._hover(v, pose), None)
                    continue
                if v.stop is None:
                    flock = self.mission.flock
                    v.stop = StopProfile.begin(
                        now,
                        pose.position_enu_m[:2],
                        pose.velocity_enu_mps[:2],
                        flock.max_speed_mps,
                        flock.max_accel_mps2,
                    )
                self._send(v, self._stop_setpoint(v, pose, v.stop, now), None)

    def _hover_flocking(self, views: Mapping[str, VehicleView]) -> None:
        """Outside control cycles (the others still climbing, the operator deciding, the
        PX4 OFFBOARD request after takeoff): each vehicle up and waiting for the flock
        hovers on the altitude hold, refreshed every cycle."""
        for v in self._vehicles:
            if v.status != Status.FLOCKING or not v.took_off or self._paused:
                continue
            pose = views[v.vid].telemetry.pose
            if pose is not None and pose_finite(pose):
                self._send(v, self._hover(v, pose), None)

    def _lost_obstacle(self, v: _Vehicle, now: float, radius_m: float) -> Obstacle:
        """Where a vehicle the station neither measures nor steers stops, as an obstacle.

        Its last pose moved on through the inputs sent since (they went on while its
        pose aged towards ``pose_timeout_s``) gives where it was when it left the flock.
        From there it stops on its own: at once (a landing holds where it begins) or
        braking at ū (a failsafe that brakes as gently as the flock may). The obstacle
        covers both ends: centred between them, widened by half their distance.
        """
        last = v.last_pose
        assert last is not None
        p, vel = v.inputs.coast(
            last.position_enu_m[:2], last.velocity_enu_mps[:2], last.time_s, now
        )
        braked = p + vel * (float(np.linalg.norm(vel)) / (2.0 * self.mission.flock.max_accel_mps2))
        half = 0.5 * float(np.linalg.norm(braked - p))
        return Obstacle(0.5 * (p + braked), np.zeros(2), radius_m + half)

    def _stop_setpoint(self, v: _Vehicle, pose: Pose, stop: StopProfile, now: float) -> Setpoint:
        """The stop's velocity and deceleration, with feedback onto its position."""
        position, velocity, accel = stop.at(now)
        gain = self.mission.settings.altitude_gain
        vxy = velocity + gain * (position - pose.position_enu_m[:2])
        vel = np.array([vxy[0], vxy[1], self._vertical_velocity(v, pose)])
        if not accel.any():  # stopped: hold the end point against drift (wind, a push)
            return Setpoint(SetpointKind.VELOCITY, vel, np.zeros(3))
        return Setpoint(SetpointKind.VELOCITY_ACCEL, vel, np.array([accel[0], accel[1], 0.0]))

    def _vertical_velocity(self, v: _Vehicle, pose: Pose) -> float:
        """The altitude hold: toward ``v``'s own home height + the takeoff altitude."""
        err = v.home_z + self._altitude_m - float(pose.position_enu_m[2])
        return self.mission.settings.altitude_gain * err

    def _flock_setpoint(
        self, v: _Vehicle, pose: Pose, planned_v: FloatArray, u: FloatArray
    ) -> Setpoint:
        """``u`` as a velocity target with ``u`` as its feed-forward.

        ``planned_v`` is the velocity the step planned from: the measured one moved on
        through the inputs in flight (:mod:`.delay`), the vehicle's velocity when this
        setpoint acts. The target is the planned velocity ``velocity_lead`` of the way
        through the step (3). Half-way for a velocity loop that follows the feed-forward,
        a(t) = u + (v_target − v(t))/τ (ArduCopter, a Crazyflie): it then averages u over
        the step, where the velocity one step ahead adds ts·u/(2τ) to every input (9 % on
        ArduCopter, τ ≈ 0.53 s, at ts = 0.1 s). One step ahead for PX4, whose loop
        follows the feed-forward at about 84 % (the bridge kind's ``velocity_lead``,
        ``bridges.kinds``).
        """
        ts = self.mission.flock.sample_time_s
        vxy = planned_v + v.velocity_lead * ts * u
        vel = np.array([vxy[0], vxy[1], self._vertical_velocity(v, pose)])
        acc = np.array([u[0], u[1], 0.0])
        return Setpoint(SetpointKind.VELOCITY_ACCEL, vel, acc)

    def _hover(self, v: _Vehicle, pose: Pose) -> Setpoint:
        return Setpoint(
            SetpointKind.VELOCITY,
            np.array([0.0, 0.0, self._vertical_velocity(v, pose)]),
            np.zeros(3),
        )

    def _send(self, v: _Vehicle, setpoint: Setpoint, pose: Pose | None) -> None:
        now = self._clock()
        checked = choke(setpoint, self.mission.limits)  # the one choke point
        if checked.replaced or checked.excess > CLAMP_REPORT_EXCESS:
            self._apply(self.supervisor.record_setpoint(now, v.vid, checked))
        if self.supervisor.action(v.vid) >= Action.LAND and v.status != Status.OVERRIDDEN:
            return
        try:
            v.bridge.send_setpoint(checked.setpoint)
            v.inputs.record(now, checked.setpoint.accel_enu_mps2[:2])
            v.last_setpoint = checked.setpoint
            v.setpoint_refused = False
        except (BridgeError, ValueError) as e:
            if not v.setpoint_refused:  # once per run of refusals, not every cycle
                self._failed(v, f"setpoint refused by the bridge: {e}")
            v.setpoint_refused = True
            return
        if pose is not None:
            self.figures.latency.add(1e3 * (self._clock() - pose.time_s))

    # ------------------------------------------------------------------ measuring

    def _measure(self, views: Mapping[str, VehicleView], obstacles: Sequence[Obstacle]) -> None:
        if self._flock_start is None:
            return
        pts = [
            pose.position_enu_m[:2]
            for v in self._vehicles
            if (pose := views[v.vid].telemetry.pose) is not None
            and v.took_off
            and v.status in (Status.FLOCKING, Status.OVERRIDDEN)
        ]
        if not pts:
            return
        p = np.array(pts)
        if len(pts) >= 2:
            self.figures.separation(min_pairwise_distance(p), self.separation_floor_m)
        self.figures.obstacle(min_obstacle_distance(p, obstacles))

    def _step_stats(self, step: FlockStepResult | None) -> ControlStats:
        """The figures of the last DMPC step, for the log record and the dashboard alike
        (zeros before the first)."""
        if step is None:
            return ControlStats(iterations=0, converged=False, separation_bound_m=math.inf)
        changed, kept, relaxed = step.filter_counts
        return ControlStats(
            iterations=step.iterations,
            residual=float(step.residual),
            converged=bool(step.residual <= self.mission.admm.epsilon),
            compute_ms=float(step.compute_ms),
            solver_ms=float(step.solver_ms),
            fallbacks=int(sum(step.fallback.values())),
            infeasible=int(step.infeasible),
            filtered=changed + kept,
            kept=kept,
            relaxed=relaxed,
            separation_bound_m=step.separation_bound_m,
        )

    def _cycle_geometry(
        self, views: Mapping[str, VehicleView] | None
    ) -> tuple[FloatArray, FloatArray, tuple[tuple[int, int], ...]]:
        """(positions, velocities) in the plane by vehicle index (nan where unknown) and
        the proximity graph (4) of the vehicles with a pose: computed once a cycle
        for the log record and the dashboard snapshot."""
        n = len(self._vehicles)
        pos = np.full((n, 2), np.nan)
        vel = np.full((n, 2), np.nan)
        for v in self._vehicles:
            tel = views[v.vid].telemetry if views is not None else v.bridge.telemetry()
            if tel.pose is not None:
                pos[v.index] = tel.pose.position_enu_m[:2]
                vel[v.index] = tel.pose.velocity_enu_mps[:2]
        idx = np.flatnonzero(np.all(np.isfinite(pos), axis=1))
        edges = (
            tuple(
                (int(idx[i]), int(idx[j]))
                for i, j in graph_edges(pos[idx], self.mission.flock.r_comm_m)
            )
            if idx.size
            else ()
        )
        return pos, vel, edges

    def _log_cycle(
        self,
        now: float,
        views: Mapping[str, VehicleView],
        control: bool,
        reference: Reference,
        obstacles: tuple[Obstacle, ...],
        geometry: tuple[FloatArray, FloatArray, tuple[tuple[int, int], ...]],
    ) -> None:
        self._cycle_k += 1
        if self._log is None:
            return
        t = max(now - self._t0, 0.0)
        vehicles = []
        for v in self._vehicles:
            tel = views[v.vid].telemetry
            vehicles.append(
                _vehicle_payload(
                    v.vid, v.status.value, self.supervisor.action(v.vid).name, tel, now
                )
            )
        self._log.event(TOPIC_VEHICLES, {"t": t, "vehicles": vehicles}, t)
        step = self._last_step if control else None
        pos, vel, e = geometry
        inputs = np.array([v.last_input for v in self._vehicles], dtype=float).reshape(-1, 2)
        stats = self._step_stats(step)
        changed, kept, relaxed = stats.filtered - stats.kept, stats.kept, stats.relaxed
        mask = np.array([bool(step and step.fallback.get(v.index, False)) for v in self._vehicles])
        record = StepRecord(
            k=self._cycle_k,
            t_s=t,
            position_m=pos,
            velocity_mps=vel,
            input_mps2=inputs,
            reference=reference,
            obstacles=obstacles,
            edges=e,
            stats=stats,
            fallback_mask=mask,
        )
        self._log.step(record)
        self._log.event(
            TOPIC_CYCLE,
            {
                "t": t,
                "lateness_ms": self.figures.lateness.last if self.figures.lateness.count else 0.0,
                "compute_ms": stats.compute_ms,
                "late_workers": list(step.late) if step else [],
                "errors": {str(k): v for k, v in (step.errors.items() if step else [])},
                "separation_bound_m": (
                    step.separation_bound_m
                    if step and math.isfinite(step.separation_bound_m)
                    else None
                ),
                "filter": {"changed": changed, "kept": kept, "relaxed": relaxed},
            },
            t,
        )

    def _publish_snapshot(
        self,
        now: float,
        views: Mapping[str, VehicleView] | None,
        reference: Reference | None = None,
        obstacles: tuple[Obstacle, ...] | None = None,
        geometry: tuple[FloatArray, FloatArray, tuple[tuple[int, int], ...]] | None = None,
    ) -> None:
        vehicles = []
        positions: list[FloatArray] = []
        flocking_states: list[FloatArray] = []
        for v in self._vehicles:
            tel = views[v.vid].telemetry if views is not None else v.bridge.telemetry()
            pose = tel.pose
            vehicles.append(
                VehicleSnapshot(
                    vehicle_id=v.vid,
                    status=v.status.value,
                    action=self.supervisor.action(v.vid).name,
                    mode=tel.mode_name,
                    armed=tel.armed,
                    landed=tel.landed,
                    link_ok=tel.link_ok,
                    battery_fraction=tel.battery_fraction,
                    pose_age_s=None if pose is None else now - pose.time_s,
                    position_enu_m=None if pose is None else pose.position_enu_m,
                    velocity_enu_mps=None if pose is None else pose.velocity_enu_mps,
                    setpoint_velocity_enu_mps=(
                        None if v.last_setpoint is None else v.last_setpoint.velocity_enu_mps
                    ),
                )
            )
            if pose is not None and v.took_off and self._airborne(v):
                positions.append(pose.position_enu_m[:2])
                if v.status == Status.FLOCKING:
                    flocking_states.append(
                        np.concatenate([pose.position_enu_m[:2], pose.velocity_enu_mps[:2]])
                    )
        ref = self._reference(now) if reference is None else reference
        sep = min_pairwise_distance(np.array(positions)) if len(positions) >= 2 else math.inf
        err = math.nan
        if flocking_states:
            err = tracking_error(
                np.array(flocking_states), ref.stacked(), q_weights(self.mission.flock)
            )
        stats = self._step_stats(self._last_step)
        flocking = {v.index for v in self._vehicles if v.status == Status.FLOCKING}
        edges: tuple[tuple[int, int], ...] = ()
        if flocking and all(vehicles[i].position_enu_m is not None for i in flocking):
            # The proximity graph (4) among the flocking vehicles: the same edges as the
            # log's graph of every measured vehicle, restricted to them.
            all_edges = (geometry or self._cycle_geometry(views))[2]
            edges = tuple((a, b) for a, b in all_edges if a in flocking and b in flocking)
        fence = self.mission.fence
        self._snapshot = StationSnapshot(
            t_s=now - self._t0,
            mission=self.mission.settings.name,
            phase="paused" if self._paused else self._phase,
            vehicles=tuple(vehicles),
            reference_position_m=ref.position_m,
            reference_velocity_mps=ref.velocity_mps,
            obstacles=self._mission_obstacles(now) if obstacles is None else obstacles,
            edges=edges,
            fence_polygon_m=None if fence is None else fence.polygon_enu_m,
            r_sep_m=self.mission.flock.r_sep_m,
            r_comm_m=self.mission.flock.r_comm_m,
            min_separation_m=sep,
            tracking_error_m=err,
            iterations=stats.iterations,
            residual=stats.residual,
            compute_ms=stats.compute_ms,
            period_ms=1e3 * self.mission.flock.sample_time_s,
            fallbacks=stats.fallbacks,
            missed_deadlines=self.figures.missed,
            events=tuple(self._recent),
            separation_bound_m=stats.separation_bound_m,
            filter_changed=stats.filtered - stats.kept,
            filter_kept=stats.kept,
            cost_gap=self._last_gap,
            guarantees=tuple(self.guarantees.lines()),
        )

    def _mission_event(self, text: str) -> None:
        if self._log is not None:
            self._log.event(TOPIC_MISSION, {"text": text}, max(self._clock() - self._t0, 0.0))

    def _progress_line(self, now: float, views: Mapping[str, VehicleView]) -> str:
        counts: dict[str, int] = {}
        for v in self._vehicles:
            counts[v.status.value] = counts.get(v.status.value, 0) + 1
        status = " ".join(f"{k}={c}" for k, c in sorted(counts.items()))
        fig = self.figures
        sep = "-" if math.isinf(fig.min_separation_m) else f"{fig.min_separation_m:.2f} m"
        comp = f"{fig.compute.recent_median():.0f} ms" if fig.compute.count else "-"
        return (
            f"t={now - self._t0:6.1f} s  {status}  min sep {sep}  step {comp}  missed {fig.missed}"
        )

    def _summary(self, completed: bool, reason: str) -> FlightSummary:
        self._update_landed(self._views(self._clock()))
        vehicles = []
        for v in self._vehicles:
            tel = v.bridge.telemetry()
            vehicles.append(
                VehicleSummary(
                    v.vid,
                    v.status.value,
                    v.took_off,
                    tel.landed,
                    tel.armed,
                    self.supervisor.action(v.vid).name,
                    tel.setpoints_sent,
                    tel.max_setpoint_gap_s,
                    v.late_plan_steps,
                    v.flock_cycles,
                    v.lost_control,
                )
            )
        return FlightSummary(
            mission=self.mission.settings.name,
            completed=completed,
            reason=reason,
            duration_s=self._clock() - self._t0,
            flock_s=self._flock_s,
            cycles=self._cycle_k,
            missed_deadlines=self.figures.missed,
            lateness_ms=self.figures.lateness.summary(),
            compute_ms=self.figures.compute.summary(),
            latency_ms=self.figures.latency.summary(),
            min_separation_m=self.figures.min_separation_m,
            separation_floor_m=self.separation_floor_m,
            separation_violations=self.figures.violations,
            min_obstacle_distance_m=self.figures.min_obstacle_m,
            vehicles=tuple(vehicles),
            events=self.supervisor.events(),
            log_path=str(self._log.path) if self._log is not None else "",
            log_error=self._log.error if self._log is not None else None,
            controller_processes=self.controller_processes,
            problems=self._problems(),
        )

    def _problems(self) -> tuple[str, ...]:
        """One line per vehicle that did not fly the flock as told, and one if the flock
        came below its separation floor (for the summary)."""
        flocked = self._flock_start is not None
        out = []
        for v in self._vehicles:
            never = flocked and v.took_off and v.flock_cycles == 0
            if v.lost_control and never:
                out.append(f"{v.vid} never flew the flock: {v.lost_control}")
            elif v.lost_control:
                out.append(
                    f"{v.vid} left the station's control after {v.flock_cycles} flock "
                    f"cycles: {v.lost_control}"
                )
            elif never:
                out.append(f"{v.vid} never flew the flock")
        if self.figures.violations:
            out.append(
                f"separation below the floor {self.separation_floor_m:.2f} m in "
                f"{self.figures.violations} cycles (closest {self.figures.min_separation_m:.2f} m)"
            )
        return tuple(out)

    def _shutdown(self) -> None:
        if self._gap is not None:
            self._gap.close()
        if self._dmpc is not None:
            self._dmpc.close()
        for v in self._vehicles:
            v.commands.shutdown(wait=True, cancel_futures=False)
        for v in self._vehicles:
            v.bridge.close()


def _pin_to_one_cpu() -> set[int] | None:
    """Keep this process on its last allowed CPU; returns the previous set (or None)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        return None
    os.sched_setaffinity(0, {max(allowed)})
    return set(allowed)


def _vehicle_payload(
    vid: str, status: str, action: str, tel: Telemetry, now: float
) -> dict[str, object]:
    pose = tel.pose

    def vec(values: FloatArray | None) -> list[float | None] | None:
        if values is None:
            return None
        return [float(x) if math.isfinite(float(x)) else None for x in values]

    return {
        "id": vid,
        "status": status,
        "action": action,
        "mode": tel.mode_name,
        "armed": tel.armed,
        "landed": tel.landed,
        "link_ok": tel.link_ok,
        "battery": tel.battery_fraction,
        "pose_age_s": (now - pose.time_s) if pose is not None else None,
        "position": vec(pose.position_enu_m) if pose is not None else None,
        "velocity": vec(pose.velocity_enu_mps) if pose is not None else None,
        "setpoints_sent": tel.setpoints_sent,
    }


__all__ = [
    "FlightSummary",
    "MissionAborted",
    "Station",
    "Status",
    "VehicleSummary",
]
