"""What the station records of a flight: the log, the dashboard's snapshot, the
operator's progress lines and the summary, all from one place.

Each control cycle builds one :class:`CycleFacts` (:meth:`FlightRecords.facts`: the
telemetry taken, positions and velocities in the plane, the proximity graph (4), the
figures of the last DMPC step); the log record (:meth:`FlightRecords.log_cycle`) and the
dashboard snapshot (:meth:`FlightRecords.publish`) are both drawn from it, so the two can
never disagree on what a cycle saw. The flight's figures are kept in fixed memory
(:class:`~groundstation.runtime.cycle_stats.FlightFigures`), however long it flies.

Owned by the station thread; :meth:`FlightRecords.snapshot` is the one thing other
threads read (a single reference to a frozen snapshot).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bridges.base import Telemetry
from groundstation.control.gap import CostGap
from groundstation.control.graph import edges as graph_edges
from groundstation.control.guarantee import Guarantees
from groundstation.control.metrics import (
    min_obstacle_distance,
    min_pairwise_distance,
    q_weights,
    tracking_error,
)
from groundstation.control.model import admm_adjustments
from groundstation.control.types import ControlStats, FloatArray, Obstacle, Reference, StepRecord
from groundstation.missions import Mission
from groundstation.runtime.cycle_stats import FlightFigures
from groundstation.runtime.fleet import Fleet, Status
from groundstation.runtime.gap import TOPIC_COST_GAP, cost_gap_payload
from groundstation.runtime.logsink import LogSink
from groundstation.runtime.snapshot import StationSnapshot, VehicleSnapshot
from groundstation.runtime.threaded import FlockStepResult
from groundstation.safety.monitors import InterlockEvent, SafetySupervisor
from groundstation.safety.preflight import PreflightReport

__all__ = [
    "TOPIC_CYCLE",
    "TOPIC_GUARANTEES",
    "TOPIC_INTERLOCKS",
    "TOPIC_MISSION",
    "TOPIC_PREFLIGHT",
    "TOPIC_VEHICLES",
    "CycleFacts",
    "FlightRecords",
    "FlightSummary",
    "VehicleSummary",
    "separation_floor_m",
    "step_stats",
]

TOPIC_VEHICLES = "/station/vehicles"
TOPIC_INTERLOCKS = "/station/interlocks"
TOPIC_CYCLE = "/station/cycle"
TOPIC_MISSION = "/station/mission"
TOPIC_GUARANTEES = "/station/guarantees"
"""Once at the start: what holds for the mission's numbers (Lemma 1, Assumption 2, the
safety filter and its range)."""
TOPIC_PREFLIGHT = "/station/preflight"

RECENT_EVENTS = 50
"""Interlock events the snapshot carries (the latest)."""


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


def separation_floor_m(mission: Mission) -> float:
    """r_n − α: the separation DMPC-ADMM guarantees for the mission's numbers (Lemma 1)."""
    _, alpha = admm_adjustments(mission.flock, mission.admm)
    return mission.flock.r_sep_m - float(alpha)


def step_stats(step: FlockStepResult | None, epsilon: float) -> ControlStats:
    """The figures of a DMPC step, for the log record and the dashboard alike (zeros
    before the first); ``epsilon``: the stop criterion (12)'s ε."""
    if step is None:
        return ControlStats(iterations=0, converged=False, separation_bound_m=math.inf)
    changed, kept, relaxed = step.filter_counts
    return ControlStats(
        iterations=step.iterations,
        residual=float(step.residual),
        converged=bool(step.residual <= epsilon),
        compute_ms=float(step.compute_ms),
        solver_ms=float(step.solver_ms),
        fallbacks=int(sum(step.fallback.values())),
        infeasible=int(step.infeasible),
        filtered=changed + kept,
        kept=kept,
        relaxed=relaxed,
        separation_bound_m=step.separation_bound_m,
    )


@dataclass(frozen=True, slots=True)
class CycleFacts:
    """What one cycle saw, taken once for the log record and the dashboard snapshot.

    Attributes:
        now_s: Station time of the cycle.
        t_s: Time since the station started.
        telemetry: Each vehicle's telemetry as the cycle used it, by index.
        statuses: Each vehicle's status then.
        actions: Each vehicle's latched interlock action then (its name).
        position_m: (n, 2) positions in the plane by vehicle index, nan where unknown.
        velocity_mps: (n, 2) velocities likewise.
        edges: The proximity graph (4) of the vehicles with a pose.
        reference: The reference then.
        obstacles: The mission obstacles then.
        step: The last DMPC step (None before the first).
        stats: That step's figures (:func:`step_stats`), built once for both.
        control: Whether the cycle stepped the flock controller.
    """

    now_s: float
    t_s: float
    telemetry: tuple[Telemetry, ...]
    statuses: tuple[Status, ...]
    actions: tuple[str, ...]
    position_m: FloatArray
    velocity_mps: FloatArray
    edges: tuple[tuple[int, int], ...]
    reference: Reference
    obstacles: tuple[Obstacle, ...]
    step: FlockStepResult | None
    stats: ControlStats
    control: bool


class FlightRecords:
    """The flight's log, snapshot, figures and summary (owned by the station thread).

    Args:
        mission: The mission.
        fleet: The vehicles' book (read only).
        supervisor: The interlocks (read only: each vehicle's latched action).
        guarantees: What holds for the mission's numbers.
        log: Where the flight is logged, or None.
        clock: Station monotonic clock; the log's times count from its value now.
        progress: Receives one human-readable line at a time.
    """

    def __init__(
        self,
        mission: Mission,
        fleet: Fleet,
        supervisor: SafetySupervisor,
        guarantees: Guarantees,
        *,
        log: LogSink | None,
        clock: Callable[[], float],
        progress: Callable[[str], None],
    ) -> None:
        self.mission = mission
        self._fleet = fleet
        self._supervisor = supervisor
        self.guarantees = guarantees
        self._log = log
        self._clock = clock
        self.progress = progress
        self.t0 = clock()
        self.separation_floor_m = separation_floor_m(mission)
        self.figures = FlightFigures()  # bounded: a flight of any length
        self.cycles = 0
        self.phase = "idle"
        """The mission step running, as the snapshot shows it."""
        self.last_step: FlockStepResult | None = None
        self.last_gap = math.nan
        self._recent: deque[InterlockEvent] = deque(maxlen=RECENT_EVENTS)
        self._snapshot: StationSnapshot | None = None

    # ------------------------------------------------------------------ the log

    def elapsed(self, now: float) -> float:
        """Log time of station time ``now`` (s since the station started, never < 0)."""
        return max(now - self.t0, 0.0)

    def mission_event(self, text: str) -> None:
        """A line of the mission's story in the log (``/station/mission``)."""
        if self._log is not None:
            self._log.event(TOPIC_MISSION, {"text": text}, self.elapsed(self._clock()))

    def report(self, text: str) -> None:
        """A line for the operator and the log alike (a failed command, say)."""
        self.progress(text)
        self.mission_event(text)

    def guarantees_event(self) -> None:
        """What holds for the mission's numbers, once at the start."""
        if self._log is not None:
            self._log.event(TOPIC_GUARANTEES, dataclasses.asdict(self.guarantees), 0.0)

    def preflight(self, reports: Sequence[PreflightReport]) -> None:
        """The autopilot parameters read at pre-arm."""
        if self._log is not None:
            t = self.elapsed(self._clock())
            for report in reports:
                self._log.event(TOPIC_PREFLIGHT, report.as_payload(), t)

    def interlocks(self, events: Sequence[InterlockEvent]) -> None:
        """Interlock events: logged, and the latest kept for the snapshot."""
        self._recent.extend(events)
        if self._log is None:
            return
        for ev in events:
            self._log.event(
                TOPIC_INTERLOCKS,
                {
                    "vehicle": ev.vehicle_id,
                    "kind": ev.kind,
                    "action": ev.action.name,
                    "detail": ev.detail,
                },
                self.elapsed(ev.time_s),
            )

    def cost_gaps(self, gaps: Sequence[CostGap]) -> None:
        """Cost gaps the monitor has finished: the latest for the snapshot, all logged."""
        for g in gaps:
            self.last_gap = g.relative
            if self._log is not None:
                self._log.event(TOPIC_COST_GAP, cost_gap_payload(g), self.elapsed(self._clock()))

    # ------------------------------------------------------------------ each cycle

    def measure(self, telemetry: Sequence[Telemetry], obstacles: Sequence[Obstacle]) -> None:
        """Count the cycle's closest pair and closest approach to an obstacle among the
        vehicles up and flying (called once flocking has begun)."""
        pts = [
            pose.position_enu_m[:2]
            for v, tel in zip(self._fleet, telemetry, strict=True)
            if (pose := tel.pose) is not None
            and v.took_off
            and v.status in (Status.FLOCKING, Status.OVERRIDDEN)
        ]
        if not pts:
            return
        p = np.array(pts)
        if len(pts) >= 2:
            self.figures.separation(min_pairwise_distance(p), self.separation_floor_m)
        self.figures.obstacle(min_obstacle_distance(p, obstacles))

    def facts(
        self,
        now: float,
        telemetry: Sequence[Telemetry],
        *,
        control: bool,
        reference: Reference,
        obstacles: tuple[Obstacle, ...],
    ) -> CycleFacts:
        """What the cycle at ``now`` saw: built once, for the log and the snapshot.

        Positions and velocities by vehicle index (nan where unknown) and the proximity
        graph (4) of the vehicles with a pose.
        """
        n = len(self._fleet)
        pos = np.full((n, 2), np.nan)
        vel = np.full((n, 2), np.nan)
        for i, tel in enumerate(telemetry):
            if tel.pose is not None:
                pos[i] = tel.pose.position_enu_m[:2]
                vel[i] = tel.pose.velocity_enu_mps[:2]
        idx = np.flatnonzero(np.all(np.isfinite(pos), axis=1))
        edges = (
            tuple(
                (int(idx[i]), int(idx[j]))
                for i, j in graph_edges(pos[idx], self.mission.flock.r_comm_m)
            )
            if idx.size
            else ()
        )
        return CycleFacts(
            now_s=now,
            t_s=self.elapsed(now),
            telemetry=tuple(telemetry),
            statuses=tuple(v.status for v in self._fleet),
            actions=tuple(self._supervisor.action(v.vid).name for v in self._fleet),
            position_m=pos,
            velocity_mps=vel,
            edges=edges,
            reference=reference,
            obstacles=obstacles,
            step=self.last_step,
            stats=step_stats(self.last_step, self.mission.admm.epsilon),
            control=control,
        )

    def log_cycle(self, facts: CycleFacts) -> None:
        """The cycle's records: every vehicle's telemetry, the flock step (the
        simulator's record: positions, inputs, graph, step figures) and the cycle's
        timing. Counts the cycle whether or not there is a log."""
        self.cycles += 1
        if self._log is None:
            return
        t = facts.t_s
        vehicles = [
            _vehicle_payload(v.vid, status.value, action, tel, facts.now_s)
            for v, status, action, tel in zip(
                self._fleet, facts.statuses, facts.actions, facts.telemetry, strict=True
            )
        ]
        self._log.event(TOPIC_VEHICLES, {"t": t, "vehicles": vehicles}, t)
        step = facts.step if facts.control else None
        inputs = np.array([v.last_input for v in self._fleet], dtype=float).reshape(-1, 2)
        # a cycle that did not step the flock logs no step's figures
        stats = facts.stats if facts.control else step_stats(None, self.mission.admm.epsilon)
        changed, kept, relaxed = stats.filtered - stats.kept, stats.kept, stats.relaxed
        mask = np.array([bool(step and step.fallback.get(v.index, False)) for v in self._fleet])
        self._log.step(
            StepRecord(
                k=self.cycles,
                t_s=t,
                position_m=facts.position_m,
                velocity_mps=facts.velocity_mps,
                input_mps2=inputs,
                reference=facts.reference,
                obstacles=facts.obstacles,
                edges=facts.edges,
                stats=stats,
                fallback_mask=mask,
            )
        )
        lateness = self.figures.lateness
        self._log.event(
            TOPIC_CYCLE,
            {
                "t": t,
                "lateness_ms": lateness.last if lateness.count else 0.0,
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

    def publish(self, facts: CycleFacts, *, paused: bool) -> None:
        """The dashboard's snapshot of the cycle (a single reference swap)."""
        vehicles = []
        positions: list[FloatArray] = []
        flocking_states: list[FloatArray] = []
        for v, status, action, tel in zip(
            self._fleet, facts.statuses, facts.actions, facts.telemetry, strict=True
        ):
            pose = tel.pose
            vehicles.append(
                VehicleSnapshot(
                    vehicle_id=v.vid,
                    status=status.value,
                    action=action,
                    mode=tel.mode_name,
                    armed=tel.armed,
                    landed=tel.landed,
                    link_ok=tel.link_ok,
                    battery_fraction=tel.battery_fraction,
                    pose_age_s=None if pose is None else facts.now_s - pose.time_s,
                    position_enu_m=None if pose is None else pose.position_enu_m,
                    velocity_enu_mps=None if pose is None else pose.velocity_enu_mps,
                    setpoint_velocity_enu_mps=(
                        None if v.last_setpoint is None else v.last_setpoint.velocity_enu_mps
                    ),
                )
            )
            if pose is not None and v.took_off and v.airborne:
                positions.append(pose.position_enu_m[:2])
                if status == Status.FLOCKING:
                    flocking_states.append(
                        np.concatenate([pose.position_enu_m[:2], pose.velocity_enu_mps[:2]])
                    )
        ref = facts.reference
        flock = self.mission.flock
        sep = min_pairwise_distance(np.array(positions)) if len(positions) >= 2 else math.inf
        err = math.nan
        if flocking_states:
            err = tracking_error(np.array(flocking_states), ref.stacked(), q_weights(flock))
        stats = facts.stats
        flocking = {i for i, status in enumerate(facts.statuses) if status == Status.FLOCKING}
        edges: tuple[tuple[int, int], ...] = ()
        if flocking and all(vehicles[i].position_enu_m is not None for i in flocking):
            # The proximity graph (4) among the flocking vehicles: the same edges as the
            # log's graph of every measured vehicle, restricted to them.
            edges = tuple((a, b) for a, b in facts.edges if a in flocking and b in flocking)
        fence = self.mission.fence
        self._snapshot = StationSnapshot(
            t_s=facts.now_s - self.t0,
            mission=self.mission.settings.name,
            phase="paused" if paused else self.phase,
            vehicles=tuple(vehicles),
            reference_position_m=ref.position_m,
            reference_velocity_mps=ref.velocity_mps,
            obstacles=facts.obstacles,
            edges=edges,
            fence_polygon_m=None if fence is None else fence.polygon_enu_m,
            r_sep_m=flock.r_sep_m,
            r_comm_m=flock.r_comm_m,
            min_separation_m=sep,
            tracking_error_m=err,
            iterations=stats.iterations,
            residual=stats.residual,
            compute_ms=stats.compute_ms,
            period_ms=1e3 * flock.sample_time_s,
            fallbacks=stats.fallbacks,
            missed_deadlines=self.figures.missed,
            events=tuple(self._recent),
            separation_bound_m=stats.separation_bound_m,
            filter_changed=stats.filtered - stats.kept,
            filter_kept=stats.kept,
            cost_gap=self.last_gap,
            guarantees=tuple(self.guarantees.lines()),
        )

    def snapshot(self) -> StationSnapshot | None:
        """The latest snapshot (any thread; None before the first)."""
        return self._snapshot

    def progress_line(self, now: float) -> str:
        """The operator's line while flying: statuses, closest pair, step time, misses."""
        counts: dict[str, int] = {}
        for v in self._fleet:
            counts[v.status.value] = counts.get(v.status.value, 0) + 1
        status = " ".join(f"{k}={c}" for k, c in sorted(counts.items()))
        fig = self.figures
        sep = "-" if math.isinf(fig.min_separation_m) else f"{fig.min_separation_m:.2f} m"
        comp = f"{fig.compute.recent_median():.0f} ms" if fig.compute.count else "-"
        t = now - self.t0
        return f"t={t:6.1f} s  {status}  min sep {sep}  step {comp}  missed {fig.missed}"

    # ------------------------------------------------------------------ the end

    def summary(
        self,
        *,
        completed: bool,
        reason: str,
        flock_s: float,
        flocked: bool,
        controller_processes: int,
    ) -> FlightSummary:
        """What the flight did (read each vehicle's telemetry once more)."""
        vehicles = []
        for v in self._fleet:
            tel = v.bridge.telemetry()
            vehicles.append(
                VehicleSummary(
                    v.vid,
                    v.status.value,
                    v.took_off,
                    tel.landed,
                    tel.armed,
                    self._supervisor.action(v.vid).name,
                    tel.setpoints_sent,
                    tel.max_setpoint_gap_s,
                    v.late_plan_steps,
                    v.flock_cycles,
                    v.lost_control,
                )
            )
        fig = self.figures
        # A vehicle the station flew and still has a link to, but not down and disarmed
        # when the landing's time ran out (a lost one lands on its own failsafe, and its
        # loss is a problem already).
        unlanded = tuple(
            f"{vs.vehicle_id} had not landed and disarmed when the flight ended "
            f"({'armed' if vs.armed else 'disarmed'}, {'landed' if vs.landed else 'in the air'})"
            for v, vs in zip(self._fleet, vehicles, strict=True)
            if v.took_off
            and (vs.armed or not vs.landed)
            and not v.lost_control
            and not self._supervisor.lost(v.vid)
        )
        return FlightSummary(
            mission=self.mission.settings.name,
            completed=completed,
            reason=reason,
            duration_s=self._clock() - self.t0,
            flock_s=flock_s,
            cycles=self.cycles,
            missed_deadlines=fig.missed,
            lateness_ms=fig.lateness.summary(),
            compute_ms=fig.compute.summary(),
            latency_ms=fig.latency.summary(),
            min_separation_m=fig.min_separation_m,
            separation_floor_m=self.separation_floor_m,
            separation_violations=fig.violations,
            min_obstacle_distance_m=fig.min_obstacle_m,
            vehicles=tuple(vehicles),
            events=self._supervisor.events(),
            log_path=str(self._log.path) if self._log is not None else "",
            log_error=self._log.error if self._log is not None else None,
            controller_processes=controller_processes,
            problems=self.problems(flocked=flocked) + unlanded,
        )

    def problems(self, *, flocked: bool) -> tuple[str, ...]:
        """One line per vehicle that did not fly the flock as told, and one if the flock
        came below its separation floor (for the summary); ``flocked``: a flocking step
        began."""
        out = []
        for v in self._fleet:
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
        fig = self.figures
        if fig.violations:
            out.append(
                f"separation below the floor {self.separation_floor_m:.2f} m in "
                f"{fig.violations} cycles (closest {fig.min_separation_m:.2f} m)"
            )
        return tuple(out)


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
