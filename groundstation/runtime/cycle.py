"""The control cycle: what the station does once every control period T_s.

One cycle (:meth:`ControlCycle.step`):

1. run what the operator asked for since the last cycle (on this thread) and take in
   the outcomes of the vehicles' commands (:class:`~groundstation.runtime.fleet.CommandDone`);
2. snapshot every bridge's telemetry (the pose table, from mocap if there is a source);
3. run the safety monitors on it and start what they latch (hold, brake, land, kill),
   the blocking commands on the vehicle's own command thread;
4. while flocking, step DMPC-ADMM for the vehicles under flock control, with every
   vehicle that is not (lost, landing, braking, out of GUIDED) as an obstacle;
5. pass every setpoint through the choke point and hand it to the bridge, which keeps
   re-sending it at its own rate;
6. record the cycle (the log record and the dashboard snapshot, from one
   :class:`~groundstation.runtime.records.CycleFacts`).

Cycles run on an absolute schedule (t0 + k T_s) whose phase, while flocking, follows the
arrival of the poses (:func:`next_cycle_start`), so a cycle computes on poses that have
just arrived. Time is injected: the clock, the wait between cycles (which a stop request
cuts short) and the sleep (landing: not cut short), so a test can run the cycle in
simulated time, advancing its clock by hand.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np

from bridges.base import BridgeError, FlightMode, Pose, Setpoint, SetpointKind, VehicleBridge
from groundstation.control.types import FloatArray, FlockState, Obstacle, Reference
from groundstation.missions import Mission, ReferencePlan
from groundstation.runtime.compose import obstacle_body_id
from groundstation.runtime.fleet import ON_GROUND, CommandDone, Fleet, Status, Vehicle
from groundstation.runtime.gap import GapMonitor
from groundstation.runtime.records import FlightRecords
from groundstation.runtime.threaded import FlockStepResult
from groundstation.runtime.workers import WorkerResult
from groundstation.safety.choke import choke
from groundstation.safety.monitors import (
    Action,
    ControllerHealth,
    InterlockEvent,
    SafetySupervisor,
    VehicleView,
    pose_finite,
)
from groundstation.safety.stop import StopProfile

__all__ = [
    "CLAMP_REPORT_EXCESS",
    "MOCAP_POSE_GUARD_S",
    "POSE_GUARD_S",
    "ControlCycle",
    "FlockStepper",
    "PoseSource",
    "next_cycle_start",
]

CLAMP_REPORT_EXCESS = 0.01
"""A setpoint clamped by more than this (relative) is reported as an interlock event."""

POSE_GUARD_S = 0.004
"""How long after the expected arrival of the flock's poses a phase-locked cycle starts:
room for the bridges' threads to take in a burst of poses and for stream jitter."""

MOCAP_POSE_GUARD_S = 0.0015
"""The same for a mocap source: every body's pose comes from one frame, published
together by one thread, so only the frame's jitter needs room."""


class PoseSource(Protocol):
    """Poses by vehicle id (a mocap source); ``None`` when it has none."""

    def pose(self, vehicle_id: str) -> Pose | None:
        """The latest pose (check its age)."""
        ...


class FlockStepper(Protocol):
    """The flock controller as the cycle uses it
    (:class:`~groundstation.runtime.threaded.ThreadedDmpc`)."""

    fallback_reason: str | None

    def reset(self) -> None:
        """Forget plans, multipliers and warm starts before the next step."""
        ...

    def step(
        self,
        states: Mapping[int, FloatArray],
        reference: Reference,
        obstacles: Sequence[Obstacle],
        deadline_s: float,
        on_result: Callable[[WorkerResult], None] | None = None,
    ) -> FlockStepResult:
        """One step of Algorithm 1 for the vehicles in ``states``; ``on_result`` with
        each vehicle's result as soon as it is in (on the calling thread)."""
        ...

    def close(self) -> None:
        """End the controller's threads and processes."""
        ...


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


class ControlCycle:
    """The station's control cycle and the setpoints it sends (station thread only).

    Args:
        mission: The validated mission.
        fleet: The vehicles' book and command threads.
        supervisor: The interlocks.
        records: Where each cycle is recorded.
        clock: Station monotonic clock (the bridges' clock).
        stop: A stop request: :meth:`run` returns at the next cycle (unless landing).
        wait: Waits up to the given seconds between cycles, returning early once
            ``stop`` is set (default: ``stop.wait``).
        sleep: Waits the given seconds between landing cycles, whatever ``stop`` says
            (default: ``time.sleep``).
        before_cycle: Called first in every cycle: the operator's queue runs here.
        poses: Where poses come from instead of the vehicles' telemetry (mocap), or None.
        align_to_poses: Phase-lock the flocking cycles to the arrival of the poses.
        progress_interval_s: Time between progress lines.
    """

    def __init__(
        self,
        mission: Mission,
        fleet: Fleet,
        supervisor: SafetySupervisor,
        records: FlightRecords,
        *,
        clock: Callable[[], float] = time.monotonic,
        stop: threading.Event | None = None,
        wait: Callable[[float], object] | None = None,
        sleep: Callable[[float], object] = time.sleep,
        before_cycle: Callable[[], None] = lambda: None,
        poses: PoseSource | None = None,
        align_to_poses: bool = True,
        progress_interval_s: float = 2.0,
    ) -> None:
        self.mission = mission
        self.fleet = fleet
        self.supervisor = supervisor
        self.records = records
        self._clock = clock
        self.stop = stop or threading.Event()
        self._wait = wait or self.stop.wait
        self._sleep = sleep
        self._before_cycle = before_cycle
        self._poses = poses
        self._align = align_to_poses
        self._pose_guard_s = POSE_GUARD_S if poses is None else MOCAP_POSE_GUARD_S
        self._progress_s = progress_interval_s
        self._last_progress = -math.inf
        self.controller: FlockStepper | None = None
        """The flock controller (set before flocking)."""
        self.gap: GapMonitor | None = None
        """The cost-gap monitor, or None."""
        self.altitude_m = mission.takeoff_altitude_m
        """The altitude hold's height above each vehicle's home (the takeoff's)."""
        self.paused = False
        self.flock_start_s: float | None = None
        """When the (last) flocking step began; None before any."""
        self._plan = mission.reference
        self._plan_t = 0.0
        self._plan_clock: float | None = None
        self._newest_pose_s: float | None = None

    # ------------------------------------------------------------------ the schedule

    def run(self, until: Callable[[float], bool], *, control: bool, stoppable: bool = True) -> None:
        """Run cycles every T_s until ``until(now)`` holds before a cycle (or a stop
        request, if ``stoppable``); ``control``: step the flock controller."""
        period = self.mission.flock.sample_time_s
        figures = self.records.figures
        next_s = self._clock()
        while True:
            now = self._clock()
            if stoppable and self.stop.is_set():
                return
            if until(now):
                return
            lateness = now - next_s
            figures.lateness.add(1e3 * max(lateness, 0.0))
            deadline = next_s + period
            self.step(now, deadline, control=control)
            end = self._clock()
            if end > deadline:
                figures.missed += 1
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
                    self._wait(wait)  # returns early on a stop request
                else:
                    self._sleep(wait)  # landing: keep the schedule, ignore stop requests

    def step(self, now: float, deadline: float, *, control: bool) -> None:
        """One cycle at ``now`` whose setpoints are due by ``deadline`` (station time)."""
        self._newest_pose_s = None
        self._before_cycle()
        self.take_command_events()
        views = self.views(now, control=control)
        self.apply(self.supervisor.evaluate(now, views))
        self.update_landed(views)
        if control:
            self._advance_reference(now)
        # What the cycle's parts share, taken once: the reference and the obstacles
        # (mocap lookups for tracked ones).
        reference = self.reference(now)
        obstacles = self.mission_obstacles(now)
        if control and self.controller is not None:
            self._control(now, deadline, views, reference, obstacles)
        else:
            self._hold_overridden(views)
            self._hover_flocking(views)
        telemetry = [views[v.vid].telemetry for v in self.fleet]
        if self.flock_start_s is not None:  # after the setpoints are out: not on their path
            self.records.measure(telemetry, obstacles)
        facts = self.records.facts(
            now, telemetry, control=control, reference=reference, obstacles=obstacles
        )  # once, for the log and the dashboard
        self.records.log_cycle(facts)
        self.records.publish(facts, paused=self.paused)
        if now - self._last_progress >= self._progress_s:
            self._last_progress = now
            self.records.progress(self.records.progress_line(now))

    def publish_snapshot(self) -> None:
        """A snapshot outside the cycles (waiting for the operator before connecting, the
        end of the flight), from each bridge's telemetry now."""
        now = self._clock()
        facts = self.records.facts(
            now,
            [v.bridge.telemetry() for v in self.fleet],
            control=False,
            reference=self.reference(now),
            obstacles=self.mission_obstacles(now),
        )
        self.records.publish(facts, paused=self.paused)

    def views(self, now: float, *, control: bool = False) -> dict[str, VehicleView]:
        """What the supervisor sees of each vehicle this cycle.

        A vehicle counts as controlled (its controller must produce results within
        ``controller_timeout_s``) only in control cycles: one that reached the takeoff
        altitude hovers on its hover setpoint while the others climb, or while the
        station waits for the operator, and no controller is asked for it then.
        """
        views: dict[str, VehicleView] = {}
        for v in self.fleet:
            tel = v.bridge.telemetry()
            if self._poses is not None:  # the pose table comes from mocap
                tel = dataclasses.replace(tel, pose=self._poses.pose(v.vid))
            if tel.pose is not None:
                v.last_pose = tel.pose
            v.home_z = v.home_z_of(tel)
            flying = v.status in (Status.FLOCKING, Status.OVERRIDDEN) and v.took_off
            views[v.vid] = VehicleView(
                tel,
                ControllerHealth(v.last_result_s, v.error, v.fallback_streak),
                flying,
                controlled=control and v.status == Status.FLOCKING and not self.paused,
                steered=self._steered(v),
            )
        return views

    def _steered(self, v: Vehicle) -> bool:
        """Whether the station steers ``v`` with setpoints now, so that it must be in
        GUIDED: flocking (once its request for GUIDED after the takeoff, if any, has
        been answered), or braking / held on the station's stop setpoints."""
        if not v.took_off or v.guided_due_s is not None or v.guided_pending:
            return False
        if v.status == Status.FLOCKING:
            return True
        return v.status == Status.OVERRIDDEN and (
            v.operator_hold or self.supervisor.action(v.vid) == Action.BRAKE
        )

    # ------------------------------------------------------------------ interlocks

    def apply(self, events: Sequence[InterlockEvent]) -> None:
        """Record the interlock events and start what each vehicle's latched action
        asks for, once per rise of the action."""
        self.records.interlocks(events)
        for ev in events:
            if ev.kind == "control_mode" and (v := self.fleet.get(ev.vehicle_id or "")):
                v.disobeying = True
                if not v.lost_control:
                    v.lost_control = ev.detail.removeprefix(f"{v.vid}: ")
            self.records.progress(
                f"interlock {ev.kind} {ev.vehicle_id or 'all'}: {ev.action.name} ({ev.detail})"
            )
        timeout = self.mission.settings.command_timeout_s
        for v in self.fleet:
            action = self.supervisor.action(v.vid)
            if action <= v.handled:
                continue
            v.handled = action
            if v.status in ON_GROUND:
                if action == Action.KILL and v.status != Status.KILLED:
                    self.fleet.submit(v, "kill", v.bridge.kill, timeout)
                continue
            if action == Action.KILL:
                v.status = Status.KILLED
                self.fleet.submit(v, "kill", v.bridge.kill, timeout)
            elif action == Action.LAND:
                v.status = Status.LANDING
                self.land(v)
            elif action == Action.HOLD:
                v.status = Status.OVERRIDDEN
                self.fleet.submit(v, "hold", _hold_mode, v.bridge, timeout)
            elif action == Action.BRAKE:
                v.status = Status.OVERRIDDEN

    def take_command_events(self) -> None:
        """Apply what the vehicles' command threads finished (station thread)."""
        for done in self.fleet.events():
            self._command_done(done)

    def _command_done(self, done: CommandDone) -> None:
        v = self.fleet.vehicle(done.vehicle_id)
        if done.name == "land":
            v.land_pending = False
            if done.ok:
                v.land_sent = True
            elif done.expected:
                self._failed(v, f"land failed: {done.error} (will retry when its link is back)")
            else:  # a bug in a bridge: report it, retry later
                self._failed(v, f"land raised {done.error}")
        elif done.name == "guided":
            v.guided_pending = False
            if not done.ok:
                v.lost_control = f"not put back into GUIDED after its takeoff: {done.error}"
                self._failed(v, f"GUIDED after takeoff failed: {done.error}")
        elif not done.ok:
            verb = "failed:" if done.expected else "raised"
            self._failed(v, f"{done.name} {verb} {done.error}")

    def _failed(self, v: Vehicle, what: str) -> None:
        """Tell the operator and the log that a command to ``v`` failed."""
        self.records.report(f"{v.vid}: {what}")

    def land(self, v: Vehicle) -> None:
        """Send LAND on the vehicle's command thread (again later if it fails)."""
        self.take_command_events()
        if v.land_pending:
            return  # one in flight
        v.land_pending = True
        self.fleet.submit(v, "land", v.bridge.land, self.mission.settings.command_timeout_s)

    def update_landed(self, views: Mapping[str, VehicleView]) -> None:
        """Land again a landing vehicle whose link came back; mark the ones down."""
        self.take_command_events()
        for v in self.fleet:
            tel = views[v.vid].telemetry
            if v.status == Status.LANDING and not v.land_sent and tel.link_ok:
                self.land(v)  # its link came back: land it now
            if v.status in (Status.LANDING, Status.KILLED) and tel.landed and not tel.armed:
                v.status = Status.LANDED if v.status == Status.LANDING else Status.KILLED

    # ------------------------------------------------------------------ the operator

    def set_paused(self, paused: bool) -> None:
        """Every flocking vehicle stops and holds, and the reference waits (or goes on)."""
        if paused == self.paused:
            return
        self.paused = paused
        for v in self.fleet:
            if v.status == Status.FLOCKING:
                v.stop = None  # a fresh stop on pause, none on resume
                # Controllers idle while paused: the timeout restarts when they resume.
                v.last_result_s = None
        self.records.mission_event("pause" if paused else "resume")

    def hold_one(self, vehicle_id: str) -> None:
        """Take one vehicle out of the flock: it stops and holds (an obstacle to the rest)."""
        v = self.fleet.vehicle(vehicle_id)
        if v.status in (Status.FLOCKING, Status.TAKING_OFF):
            v.status = Status.OVERRIDDEN
            v.operator_hold = True
            v.stop = None
            self.records.mission_event(f"operator hold {vehicle_id}")

    def land_some(self, vehicle_id: str | None) -> None:
        """Land one vehicle, or every one in the air."""
        targets = list(self.fleet) if vehicle_id is None else [self.fleet.vehicle(vehicle_id)]
        for v in targets:
            if v.airborne and v.status != Status.LANDING:
                v.status = Status.LANDING
                self.land(v)
        self.records.mission_event(f"operator land {vehicle_id or 'all'}")

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        """Fly on from the current reference position at this velocity (clamped to v̄).

        Raises:
            ValueError: Not two finite numbers.
        """
        if velocity_mps.shape != (2,) or not np.all(np.isfinite(velocity_mps)):
            raise ValueError(f"reference velocity must be 2 finite numbers, got {velocity_mps}")
        speed = float(np.linalg.norm(velocity_mps))
        vmax = self.mission.flock.max_speed_mps
        if speed > vmax:
            velocity_mps = velocity_mps * (vmax / speed)
        here = self._plan.at(self._plan_t).position_m
        self._plan = ReferencePlan(here, velocity_mps)
        self._plan_t = 0.0
        self.records.mission_event(f"reference velocity {velocity_mps.round(3).tolist()} m/s")

    def estop(self, vehicle_id: str | None) -> None:
        """The emergency stop of one vehicle or all (the interlock's action)."""
        self.apply(self.supervisor.estop(self._clock(), vehicle_id))

    def request_kill(self, vehicle_id: str | None) -> str:
        """The first step of a kill: its token."""
        return self.supervisor.request_kill(self._clock(), vehicle_id)

    def confirm_kill(self, token: str) -> None:
        """The second step of a kill (raises ``KillRejected`` for a bad token)."""
        self.apply(self.supervisor.confirm_kill(self._clock(), token))

    # ------------------------------------------------------------------ flocking

    def begin_flocking(self) -> None:
        """A flocking step starts: the controller starts afresh, every vehicle's
        controller timeout counts from now, the obstacles move from now."""
        assert self.controller is not None  # started by the station, since the sequence flocks
        self.controller.reset()  # a fresh start for every flocking step
        for v in self.fleet:
            v.last_result_s = None  # the controller timeout counts from this step's start
        if self.controller.fallback_reason:
            self.records.progress(
                f"warning: {self.controller.fallback_reason}; those controllers run here"
            )
        self.flock_start_s = self._clock()

    def flock_time(self, now: float) -> float:
        """Time since the flocking step began (0 before)."""
        return 0.0 if self.flock_start_s is None else now - self.flock_start_s

    def reference(self, now: float) -> Reference:
        """The reference now."""
        return self._plan.at(self._plan_t)

    def mission_obstacles(self, now: float) -> tuple[Obstacle, ...]:
        """Mission obstacles now: measured by mocap where tracked and seen lately,
        else predicted with constant velocity (17) from the mission's values."""
        dt = self.flock_time(now)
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
        if self._plan_clock is not None and not self.paused:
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
        assert self.controller is not None
        flock = self.mission.flock
        if self.paused:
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
        for v in self.fleet:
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
                and v.airborne
                and pose is not None
                and pose_finite(pose)
                and now - pose.time_s <= pose_timeout
            ):
                # Out of the station's control but measured: where it is, moving as it
                # moves (its autopilot or its pilot flies it, not the station's stop).
                obstacles.append(
                    Obstacle(pose.position_enu_m[:2], pose.velocity_enu_mps[:2], r_uncontrolled)
                )
            elif v.airborne and v.last_pose is not None:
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
            v = self.fleet[msg.sender]
            if msg.result is None:
                v.error = msg.error
                return
            v.last_result_s = self._clock()
            v.fallback_streak = v.fallback_streak + 1 if msg.result.fallback else 0
            v.last_input = np.asarray(msg.result.input_mps2)
            v.plan, v.plan_t = msg.result.plan_mps2, now
            pose = poses[msg.sender]
            planned_v = states[msg.sender][flock.dim :]
            sp = self.flock_setpoint(v, pose, planned_v, v.last_input)
            self.send(v, sp, pose)

        result = self.controller.step(
            states,
            reference,
            obstacles,
            deadline - 0.1 * flock.sample_time_s,
            on_result=send,
        )
        self.records.figures.compute.add(result.compute_ms)
        self.records.last_step = result
        for i in result.late:
            self._fly_last_plan(self.fleet[i], poses[i], states[i][flock.dim :], now)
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
        if self.gap is None:
            return
        order = sorted(states)
        plans = [result.results[i].nominal_mps2 if i in result.results else None for i in order]
        if order and all(p is not None for p in plans):
            m = self.mission.flock.dim
            x = np.array([states[i] for i in order])
            self.gap.offer(
                self.records.cycles,  # the cycles before this one
                FlockState(x[:, :m], x[:, m:]),
                reference,
                obstacles,
                np.stack([p for p in plans if p is not None]),
            )
        self.records.cost_gaps(self.gap.results())

    def _fly_last_plan(self, v: Vehicle, pose: Pose, planned_v: FloatArray, now: float) -> None:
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
        self.send(v, self.flock_setpoint(v, pose, planned_v, v.last_input), pose)

    # ------------------------------------------------------------------ stopping

    def _hold_overridden(self, views: Mapping[str, VehicleView]) -> None:
        """BRAKE (and pause, and an operator hold): stop, then hold where the stop ends.

        The stop is :class:`~groundstation.safety.stop.StopProfile`'s: the same duration
        v̄/ū for every vehicle, so vehicles that brake together (a pause, a flock whose
        controllers all failed) keep their formation while they stop.
        """
        now = self._clock()
        for v in self.fleet:
            braking = v.status == Status.OVERRIDDEN and (
                v.operator_hold or self.supervisor.action(v.vid) == Action.BRAKE
            )
            paused = self.paused and v.status == Status.FLOCKING
            if braking or paused:
                pose = views[v.vid].telemetry.pose
                if pose is None or not pose_finite(pose):
                    continue  # the bridge keeps its last setpoint; the pose monitors act
                if v.disobeying:
                    # It does not fly the stop; should it come back to GUIDED, it stops
                    # where it is then, not back at where the stop began.
                    self.send(v, self.hover(v, pose), None)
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
                self.send(v, self._stop_setpoint(v, pose, v.stop, now), None)

    def _hover_flocking(self, views: Mapping[str, VehicleView]) -> None:
        """Outside control cycles (the others still climbing, the operator deciding, the
        PX4 OFFBOARD request after takeoff): each vehicle up and waiting for the flock
        hovers on the altitude hold, refreshed every cycle."""
        for v in self.fleet:
            if v.status != Status.FLOCKING or not v.took_off or self.paused:
                continue
            pose = views[v.vid].telemetry.pose
            if pose is not None and pose_finite(pose):
                self.send(v, self.hover(v, pose), None)

    def _lost_obstacle(self, v: Vehicle, now: float, radius_m: float) -> Obstacle:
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

    # ------------------------------------------------------------------ setpoints

    def _stop_setpoint(self, v: Vehicle, pose: Pose, stop: StopProfile, now: float) -> Setpoint:
        """The stop's velocity and deceleration, with feedback onto its position."""
        position, velocity, accel = stop.at(now)
        gain = self.mission.settings.altitude_gain
        vxy = velocity + gain * (position - pose.position_enu_m[:2])
        vel = np.array([vxy[0], vxy[1], self._vertical_velocity(v, pose)])
        if not accel.any():  # stopped: hold the end point against drift (wind, a push)
            return Setpoint(SetpointKind.VELOCITY, vel, np.zeros(3))
        return Setpoint(SetpointKind.VELOCITY_ACCEL, vel, np.array([accel[0], accel[1], 0.0]))

    def _vertical_velocity(self, v: Vehicle, pose: Pose) -> float:
        """The altitude hold: toward ``v``'s own home height + the takeoff altitude."""
        err = v.home_z + self.altitude_m - float(pose.position_enu_m[2])
        return self.mission.settings.altitude_gain * err

    def flock_setpoint(
        self, v: Vehicle, pose: Pose, planned_v: FloatArray, u: FloatArray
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

    def hover(self, v: Vehicle, pose: Pose) -> Setpoint:
        """Stay where it is, on the altitude hold."""
        return Setpoint(
            SetpointKind.VELOCITY,
            np.array([0.0, 0.0, self._vertical_velocity(v, pose)]),
            np.zeros(3),
        )

    def send(self, v: Vehicle, setpoint: Setpoint, pose: Pose | None) -> None:
        """The one way a cycle's setpoint goes out: through the choke point (a clamped or
        replaced one is reported to the interlocks), not to a vehicle with LAND or KILL
        latched that is not overridden; ``pose``: the pose it came from (for the
        pose-to-setpoint latency), or None."""
        now = self._clock()
        checked = choke(setpoint, self.mission.limits)  # the one choke point
        if checked.replaced or checked.excess > CLAMP_REPORT_EXCESS:
            self.apply(self.supervisor.record_setpoint(now, v.vid, checked))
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
            self.records.figures.latency.add(1e3 * (self._clock() - pose.time_s))


def _hold_mode(bridge: VehicleBridge, timeout_s: float) -> None:
    """On the command thread: stop streaming and switch to HOLD."""
    bridge.stop_setpoints()
    bridge.set_mode(FlightMode.HOLD, timeout_s)
