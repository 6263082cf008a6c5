"""The mission sequence and the operator's queue.

:class:`MissionSequence` runs a mission's steps in order on the station thread (connect →
pre-arm → arm → takeoff → flock → land) and always ends with every airborne vehicle
landing. The steps that wait for the vehicles (connect, ready, arm, takeoff) run their
commands on the vehicles' command threads all at once; the steps that fly (takeoff,
flock, land, and waiting for the operator) run the control cycle
(:class:`~groundstation.runtime.cycle.ControlCycle`) until they are done.

:class:`OperatorQueue` is how an operator (the dashboard, any thread) acts on a flight:
each action is queued and run on the station thread at the start of the next cycle, its
result or error handed back through a future, so the station's state has one owner.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from bridges.base import FlightMode, WorldFrameBridge
from groundstation.control.types import FloatArray
from groundstation.errors import GroundStationError
from groundstation.geodesy import GeodeticPoint
from groundstation.missions import ACTIONS, Mission
from groundstation.runtime.compose import known_world_origin, world_origin_from_anchor
from groundstation.runtime.cycle import ControlCycle, PoseSource
from groundstation.runtime.fleet import ON_GROUND, Fleet, Status, Vehicle
from groundstation.runtime.records import FlightRecords, FlightSummary
from groundstation.safety.monitors import SafetySupervisor
from groundstation.safety.preflight import PreflightSource, read_report, report_lines

__all__ = [
    "GUIDED_AFTER_TAKEOFF_DELAY_S",
    "OPERATOR_TIMEOUT_S",
    "TAKEOFF_SIGNAL_MIN_FRACTION",
    "MissionAborted",
    "MissionSequence",
    "OperatorQueue",
]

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

OPERATOR_TIMEOUT_S = 5.0
"""How long an operator's call waits for the station thread to run it."""


class MissionAborted(GroundStationError):
    """The mission could not go on (before takeoff: nothing left the ground)."""


class OperatorQueue:
    """Actions from any thread, run on the station thread (:meth:`drain`, once a cycle)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: list[Callable[[], None]] = []

    def call(self, action: Callable[..., object], *args: object) -> concurrent.futures.Future[Any]:
        """Run ``action(*args)`` on the station thread at the next cycle; its result or
        error comes back through the future."""
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                future.set_result(action(*args))
            except Exception as e:  # handed back to the caller's thread
                future.set_exception(e)

        with self._lock:
            self._pending.append(run)
        return future

    def drain(self) -> None:
        """Run every queued action (station thread)."""
        with self._lock:
            pending, self._pending = self._pending, []
        for action in pending:
            action()


class MissionSequence:
    """Runs the mission's steps on the station thread, and takes the operator's calls.

    Args:
        mission: The validated mission.
        fleet: The vehicles' book and command threads.
        supervisor: The interlocks (pre-arm, lost vehicles).
        records: The flight's records (progress lines, log, summary).
        cycle: The control cycle the flying steps run.
        operator: The queue the cycle drains.
        clock: Station monotonic clock.
        stop: Set it to land everything and end.
        wait: Waits up to the given seconds, returning early once ``stop`` is set.
        interactive: Wait for :meth:`proceed` before every step, and flock until
            :meth:`proceed` rather than for the step's duration.
        poses: A mocap pose source, or None.
        progress_interval_s: Time between progress lines while waiting.
    """

    def __init__(
        self,
        mission: Mission,
        fleet: Fleet,
        supervisor: SafetySupervisor,
        records: FlightRecords,
        cycle: ControlCycle,
        operator: OperatorQueue,
        *,
        clock: Callable[[], float] = time.monotonic,
        stop: threading.Event,
        wait: Callable[[float], object] | None = None,
        interactive: bool = False,
        poses: PoseSource | None = None,
        progress_interval_s: float = 2.0,
    ) -> None:
        self.mission = mission
        self._fleet = fleet
        self._supervisor = supervisor
        self._records = records
        self._cycle = cycle
        self._operator = operator
        self._clock = clock
        self.stop = stop
        self._wait = wait or stop.wait
        self._interactive = interactive
        self._poses = poses
        self._progress_s = progress_interval_s
        self._progress = records.progress
        self._proceed = threading.Event()
        self.phases = {action: threading.Event() for action in ACTIONS}
        """Set when the mission step of that name starts (tests and the TUI wait on them)."""
        self.world_origin: GeodeticPoint | None = None
        """The world origin every bridge was given (None until it is known)."""
        self.flock_s = 0.0
        """Time spent flocking."""

    # ------------------------------------------------------------------ operator (any thread)

    def proceed(self) -> None:
        """Start the next mission step (interactive mode), or end flocking early."""
        self._proceed.set()

    def pause(self) -> None:
        """Every flocking vehicle stops and holds; the reference stops too."""
        self._operator.call(self._cycle.set_paused, True).result(timeout=OPERATOR_TIMEOUT_S)

    def resume(self) -> None:
        """Release a pause."""
        self._operator.call(self._cycle.set_paused, False).result(timeout=OPERATOR_TIMEOUT_S)

    def hold(self, vehicle_id: str) -> None:
        """Take one vehicle out of the flock: it stops and holds (an obstacle to the rest)."""
        self._operator.call(self._cycle.hold_one, vehicle_id).result(timeout=OPERATOR_TIMEOUT_S)

    def land(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle, or all of them."""
        self._operator.call(self._cycle.land_some, vehicle_id).result(timeout=OPERATOR_TIMEOUT_S)

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        """Fly on from the current reference position at this velocity (clamped to v̄)."""
        velocity = np.asarray(velocity_mps, float)
        self._operator.call(self._cycle.set_reference_velocity, velocity).result(
            timeout=OPERATOR_TIMEOUT_S
        )

    def request_estop(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle or all (any thread); takes effect at the next cycle."""
        self._operator.call(self._cycle.estop, vehicle_id).result(timeout=OPERATOR_TIMEOUT_S)

    def request_kill(self, vehicle_id: str | None = None) -> str:
        """First step of a kill (any thread): returns the token to confirm with.

        Nothing happens to the vehicle until :meth:`confirm_kill` is called with the
        token within the interlocks' ``kill_confirm_s``.
        """
        token: str = self._operator.call(self._cycle.request_kill, vehicle_id).result(
            timeout=OPERATOR_TIMEOUT_S
        )
        return token

    def confirm_kill(self, token: str) -> None:
        """Second step of a kill (any thread): stops the motors at the next cycle.

        Raises:
            KillRejected: The token is wrong, used or expired; nothing happens.
        """
        self._operator.call(self._cycle.confirm_kill, token).result(timeout=OPERATOR_TIMEOUT_S)

    # ------------------------------------------------------------------ the sequence

    def run(self, *, controller_processes: int = 1) -> FlightSummary:
        """Run the mission's steps; always ends with every airborne vehicle landing.

        Args:
            controller_processes: Processes that run the controller workers, the
                station's included (for the summary).
        """
        completed, reason = False, ""
        try:
            for step in self.mission.sequence:
                if self.stop.is_set():
                    reason = "stop requested"
                    break
                if self._interactive:
                    self._wait_for_operator(step.action)
                    if self.stop.is_set():
                        reason = "stop requested"
                        break
                self._records.phase = step.action
                self._records.mission_event(f"step {step.action}")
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
                completed = not self.stop.is_set()
                if not completed:
                    reason = "stop requested"
        except MissionAborted as e:
            reason = str(e)
            self._progress(f"mission aborted: {reason}")
        finally:
            try:
                if any(v.airborne or v.status == Status.ARMED for v in self._fleet):
                    self._records.phase = "land"
                    self._land_all(reason or "end of mission")
            finally:
                self._records.phase = "done"
                self._cycle.publish_snapshot()
                summary = self._summary(completed, reason, controller_processes)
        return summary

    def _summary(self, completed: bool, reason: str, controller_processes: int) -> FlightSummary:
        self._cycle.update_landed(self._cycle.views(self._clock()))
        return self._records.summary(
            completed=completed,
            reason=reason,
            flock_s=self.flock_s,
            flocked=self._cycle.flock_start_s is not None,
            controller_processes=controller_processes,
        )

    def _wait_for_operator(self, step: str) -> None:
        """Interactive mode: keep cycling (monitors, snapshots) until proceed()."""
        self._records.phase = f"ready: {step}"
        self._progress(f"waiting for the operator to start: {step}")
        connected = any(v.status != Status.IDLE for v in self._fleet)
        period = self.mission.flock.sample_time_s
        while not self._proceed.is_set() and not self.stop.is_set():
            if connected:
                self._cycle.run(until=lambda now: self._proceed.is_set(), control=False)
            else:
                self._operator.drain()
                self._cycle.publish_snapshot()
                self._wait(period)
        self._proceed.clear()

    def _parallel(
        self, name: str, action: Callable[[Vehicle], None], vehicles: Sequence[Vehicle]
    ) -> list[tuple[Vehicle, Exception]]:
        """``action`` for every vehicle at once, each on its command thread; the
        failures, each reported with the vehicle's name."""
        return self._failures(name, {self._fleet.call(v, action, v): v for v in vehicles})

    def _failures(
        self, name: str, futures: Mapping[concurrent.futures.Future[Any], Vehicle]
    ) -> list[tuple[Vehicle, Exception]]:
        """Each vehicle's command result (waiting for it); the failures, each reported
        with the vehicle's name."""
        failures: list[tuple[Vehicle, Exception]] = []
        for fut, v in futures.items():
            try:
                fut.result()
            except Exception as e:  # collected and reported with the vehicle's name
                failures.append((v, e))
                self._progress(f"{v.vid}: {name} failed: {e}")
        return failures

    def _connect(self) -> None:
        timeout = self.mission.settings.connect_timeout_s
        failures = self._parallel(
            "connect", lambda v: v.bridge.connect(timeout), self._fleet.vehicles
        )
        if failures:
            raise MissionAborted(
                "could not connect to " + ", ".join(f"{v.vid} ({e})" for v, e in failures)
            )
        for v in self._fleet:
            v.status = Status.CONNECTED
        self._progress(f"connected to {len(self._fleet)} vehicles")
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
            bridge = self._fleet.vehicle(anchor).bridge
            start = self._clock()
            deadline = start + (timeout_s or 0.0)
            last_line = start
            ekf_origin = bridge.telemetry().ekf_origin
            while ekf_origin is None and timeout_s is not None:
                now = self._clock()
                if now >= deadline or self.stop.is_set():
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
                self._wait(0.05)  # telemetry is published every <= 50 ms
                ekf_origin = bridge.telemetry().ekf_origin
            if ekf_origin is None:
                return
            origin = world_origin_from_anchor(self.mission, ekf_origin)
            spec = self.mission.vehicles[self._fleet.vehicle(anchor).index]
            self._records.mission_event(
                f"world origin {origin}: {anchor}'s EKF origin {ekf_origin} at its start "
                f"({spec.start_enu_m[0]:g}, {spec.start_enu_m[1]:g}) m"
            )
        elif origin is not None:
            self._records.mission_event(f"world origin {origin}")
        if origin is None:
            return  # no vehicle reports about an origin of its own
        self.world_origin = origin
        for v in self._fleet:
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
        problems = self._supervisor.prearm(
            now,
            self._cycle.views(now),
            starts_enu_m={spec.vehicle_id: spec.start_enu_m for spec in self.mission.vehicles},
            start_tolerance_m=self.mission.world.start_tolerance_m,
        )
        problems = parameter_problems + problems
        if problems:
            raise MissionAborted("pre-arm checks failed: " + "; ".join(problems))
        self._progress("pre-arm checks passed")

    def _wait_ready(self, timeout_s: float) -> list[tuple[Vehicle, Exception]]:
        """Every vehicle's ``wait_ready`` at once; meanwhile, every progress interval, a
        line with how long the station has waited and what each vehicle still lacks
        (``Telemetry.not_ready``: EKF flags by name, GPS fix, pose, origin)."""
        start = self._clock()
        futures = {self._fleet.call(v, v.bridge.wait_ready, timeout_s): v for v in self._fleet}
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
                f"waiting for {len(waiting)} of {len(self._fleet)} vehicles to be ready "
                f"({self._clock() - start:.0f} s of {timeout_s:.0f} s): "
                + "; ".join(
                    f"{', '.join(vids)} {'lacks' if len(vids) == 1 else 'lack'} {what}"
                    for what, vids in lacking.items()
                )
            )
        return self._failures("wait ready", futures)

    def _check_parameters(self) -> list[str]:
        """Read the autopilot parameters of every MAVLink vehicle (all at once, each on
        its command thread), report them and their contradictions with the flock, log
        them, and return what breaks the mission's ``[parameters]`` (safety/preflight.py)."""
        mission = self.mission
        futures = [
            self._fleet.call(
                v,
                read_report,
                v.vid,
                spec.autopilot,
                v.bridge,
                mission.parameters,
                mission.flock,
                has_fence=mission.fence is not None,
            )
            for v, spec in zip(self._fleet, mission.vehicles, strict=True)
            if isinstance(v.bridge, PreflightSource)
        ]
        reports = [future.result() for future in futures]
        for line in report_lines(reports):
            self._progress(line)
        self._records.preflight(reports)
        return [problem.message for report in reports for problem in report.problems]

    def _wait_for_poses(self, timeout_s: float) -> None:
        """With a separate pose source (mocap), wait until it has a fresh pose of every
        vehicle (it publishes a body only after a few consistent frames), bounded by
        ``timeout_s``; the pre-arm check then reports whoever still has none."""
        if self._poses is None:
            return
        fresh = self.mission.interlocks.pose_timeout_s
        deadline = self._clock() + timeout_s
        while self._clock() < deadline and not self.stop.is_set():
            now = self._clock()
            poses = [self._poses.pose(v.vid) for v in self._fleet]
            if all(p is not None and now - p.time_s <= fresh for p in poses):
                return
            self._wait(0.05)  # mocap frames come at ~100 Hz

    def _arm(self) -> None:
        self._establish_world_frame(self.mission.settings.ready_timeout_s)  # if no prearm
        timeout = self.mission.settings.command_timeout_s

        def arm(v: Vehicle) -> None:
            v.bridge.set_mode(FlightMode.GUIDED, timeout)
            v.bridge.arm(timeout)

        failures = self._parallel("arm", arm, self._fleet.vehicles)
        for v in self._fleet:
            if all(v is not f[0] for f in failures):
                v.status = Status.ARMED
        if failures:
            raise MissionAborted(
                "arming failed: " + ", ".join(f"{v.vid} ({e})" for v, e in failures)
            )
        self._progress(f"armed {len(self._fleet)} vehicles in GUIDED")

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
        self._cycle.altitude_m = altitude_m
        timeout = self.mission.settings.command_timeout_s
        ready = [v for v in self._fleet if v.status == Status.ARMED]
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
            self._cycle.take_command_events()  # a GUIDED request answered since
            done = True
            for v in self._fleet:
                if v.status == Status.TAKING_OFF:
                    done = self._took_off(v, altitude_m, tol, now) and done
                if v.guided_due_s is not None and now >= v.guided_due_s:
                    v.guided_due_s = None
                    v.guided_pending = True
                    self._fleet.submit(v, "guided", v.bridge.set_mode, FlightMode.GUIDED, timeout)
                if v.guided_due_s is not None or v.guided_pending:
                    done = False
            return done

        self._cycle.run(until=lambda now: up(now) or now > limit, control=False)
        slow = [v.vid for v in self._fleet if v.status == Status.TAKING_OFF]
        if slow:
            raise MissionAborted(f"{', '.join(slow)} did not reach {altitude_m:g} m in time")
        self._progress(f"all {len(self._fleet)} vehicles at {altitude_m:g} m")

    def _took_off(self, v: Vehicle, altitude_m: float, tol: float, now: float) -> bool:
        """Whether ``v`` (taking off) is up now; if so it joins the flock's hover."""
        tel = v.bridge.telemetry()
        if tel.taking_off:
            v.saw_takeoff = True
        pose = tel.pose
        if pose is None:
            return False
        v.home_z = v.home_z_of(tel)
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
        self._cycle.send(v, self._cycle.hover(v, pose), None)  # through the choke point
        if tel.mode is FlightMode.HOLD:  # the autopilot's own end of takeoff (PX4)
            v.guided_due_s = now + GUIDED_AFTER_TAKEOFF_DELAY_S
            line = (
                f"{v.vid}: takeoff ended in {tel.mode_name} at {height:.2f} m above home; "
                f"asking for GUIDED in {GUIDED_AFTER_TAKEOFF_DELAY_S:g} s"
            )
            self._progress(line)
            self._records.mission_event(line)
        return True

    def _flock(self, duration_s: float) -> None:
        self._cycle.begin_flocking()
        assert self._cycle.flock_start_s is not None
        end = self._cycle.flock_start_s + duration_s
        if self._interactive:  # until the operator moves on
            self._cycle.run(until=lambda now: self._proceed.is_set(), control=True)
            self._proceed.clear()
        else:
            self._cycle.run(until=lambda now: now >= end, control=True)
        self.flock_s = self._cycle.flock_time(self._clock())
        for v in self._fleet:
            pose = v.bridge.telemetry().pose
            if v.status == Status.FLOCKING and pose is not None:
                self._cycle.send(v, self._cycle.hover(v, pose), None)

    def _land_all(self, why: str) -> None:
        for v in self._fleet:
            if v.status in ON_GROUND:
                continue
            if v.status != Status.LANDING:
                v.status = Status.LANDING
                self._cycle.land(v)
        self._progress(f"landing all vehicles ({why})")
        alt = self.mission.takeoff_altitude_m
        limit = self._clock() + alt / max(self.mission.limits.max_descent_mps, 0.1) + 20.0
        self._cycle.run(
            until=lambda now: self._all_down() or now > limit, control=False, stoppable=False
        )

    def _all_down(self) -> bool:
        for v in self._fleet:
            tel = v.bridge.telemetry()
            if v.status in (Status.IDLE, Status.CONNECTED):
                continue
            if tel.armed or not tel.landed:
                if self._supervisor.lost(v.vid):
                    continue  # cannot know; its own failsafe lands it
                return False
        return True
