"""The station: one flight of a :class:`~groundstation.missions.Mission`, composed of
parts that each own one thing.

- :mod:`.fleet`: the fleet book (each vehicle's status and what the station knows of it)
  and the vehicles' command threads, whose outcomes come back as events;
- :mod:`.cycle`: the control cycle (the pose table, the interlocks, DMPC, the choke
  point, the setpoints) on an injected clock;
- :mod:`.records`: the log, the dashboard snapshot, the figures and the summary, built
  once a cycle from one :class:`~groundstation.runtime.records.CycleFacts`;
- :mod:`.sequence`: the mission's steps and the operator's queue.

:class:`Station` wires them together, starts the flock controller and the cost-gap
monitor when the mission flocks, and keeps the one interface the command line, the
dashboard (:class:`~groundstation.runtime.snapshot.OperatorControls`) and the tests use.
The thread that calls :meth:`Station.fly` is the station thread: it runs the sequence and
every cycle, and is the only one that touches the parts' state.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence

from bridges.base import VehicleBridge
from groundstation.control.guarantee import guarantees
from groundstation.control.types import FloatArray
from groundstation.geodesy import GeodeticPoint
from groundstation.missions import Mission
from groundstation.runtime.cycle import ControlCycle, PoseSource
from groundstation.runtime.cycle_stats import FlightFigures
from groundstation.runtime.fleet import Fleet, Status
from groundstation.runtime.gap import GapMonitor
from groundstation.runtime.logsink import LogSink
from groundstation.runtime.records import FlightRecords, FlightSummary, VehicleSummary
from groundstation.runtime.sequence import MissionAborted, MissionSequence, OperatorQueue
from groundstation.runtime.shards import controller_processes
from groundstation.runtime.snapshot import StationSnapshot
from groundstation.runtime.threaded import ThreadedDmpc, processes_possible
from groundstation.runtime.workers import ControllerFactory, default_controllers
from groundstation.safety.monitors import SafetySupervisor

__all__ = [
    "FlightSummary",
    "MissionAborted",
    "Station",
    "Status",
    "VehicleSummary",
]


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
            (:func:`~groundstation.runtime.cycle.next_cycle_start`); False: the plain
            absolute schedule.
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
        self.mission = mission
        self.stop_requested = stop or threading.Event()
        self._clock = clock
        self._controllers = controllers
        self._pin_cpu = pin_cpu
        self._fleet = Fleet(mission, bridges)
        self.supervisor = SafetySupervisor(mission.interlocks, mission.fence, self._fleet.ids)
        self.guarantees = guarantees(mission.flock, mission.admm)
        """What holds for the mission's numbers (Lemma 1, Assumption 2, the filter)."""
        self._records = FlightRecords(
            mission,
            self._fleet,
            self.supervisor,
            self.guarantees,
            log=log,
            clock=clock,
            progress=progress or (lambda line: None),
        )
        self._operator = OperatorQueue()
        self._cycle = ControlCycle(
            mission,
            self._fleet,
            self.supervisor,
            self._records,
            clock=clock,
            stop=self.stop_requested,
            before_cycle=self._operator.drain,
            poses=poses,
            align_to_poses=align_to_poses,
            progress_interval_s=progress_interval_s,
        )
        self._sequence = MissionSequence(
            mission,
            self._fleet,
            self.supervisor,
            self._records,
            self._cycle,
            self._operator,
            clock=clock,
            stop=self.stop_requested,
            interactive=interactive,
            poses=poses,
            progress_interval_s=progress_interval_s,
        )
        self.controller_processes = 1
        """Processes that ran the controller workers (the station's included)."""
        self.phases = self._sequence.phases
        """Set when the mission step of that name starts (tests and the TUI wait on them)."""

    # ------------------------------------------------------------------ public

    @property
    def figures(self) -> FlightFigures:
        """What the station measures of the flight (bounded)."""
        return self._records.figures

    @property
    def separation_floor_m(self) -> float:
        """r_n − α, the separation the controller guarantees."""
        return self._records.separation_floor_m

    @property
    def world_origin(self) -> GeodeticPoint | None:
        """The world origin every bridge was given (None until it is known)."""
        return self._sequence.world_origin

    def snapshot(self) -> StationSnapshot | None:
        """The latest snapshot (any thread; None before the first)."""
        return self._records.snapshot()

    # The operator's interface (OperatorControls; any thread): each call is run on the
    # station thread at its next cycle (MissionSequence, OperatorQueue).

    def proceed(self) -> None:
        """Start the next mission step (interactive mode), or end flocking early."""
        self._sequence.proceed()

    def pause(self) -> None:
        """Every flocking vehicle stops and holds; the reference stops too."""
        self._sequence.pause()

    def resume(self) -> None:
        """Release a pause."""
        self._sequence.resume()

    def hold(self, vehicle_id: str) -> None:
        """Take one vehicle out of the flock: it stops and holds (an obstacle to the rest)."""
        self._sequence.hold(vehicle_id)

    def land(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle, or all of them."""
        self._sequence.land(vehicle_id)

    def set_reference_velocity(self, velocity_mps: FloatArray) -> None:
        """Fly on from the current reference position at this velocity (clamped to v̄)."""
        self._sequence.set_reference_velocity(velocity_mps)

    def request_estop(self, vehicle_id: str | None = None) -> None:
        """Land one vehicle or all; takes effect at the next cycle."""
        self._sequence.request_estop(vehicle_id)

    def request_kill(self, vehicle_id: str | None = None) -> str:
        """First step of a kill: returns the token to confirm with (nothing happens to
        the vehicle until :meth:`confirm_kill`, within the interlocks' ``kill_confirm_s``)."""
        return self._sequence.request_kill(vehicle_id)

    def confirm_kill(self, token: str) -> None:
        """Second step of a kill: stops the motors at the next cycle.

        Raises:
            KillRejected: The token is wrong, used or expired; nothing happens.
        """
        self._sequence.confirm_kill(token)

    def problems(self) -> tuple[str, ...]:
        """What went wrong so far although the sequence ran (the summary's lines)."""
        return self._records.problems(flocked=self._cycle.flock_start_s is not None)

    def fly(self) -> FlightSummary:
        """Run the mission sequence; always ends with every airborne vehicle landing."""
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        flocks = any(step.action == "flock" for step in self.mission.sequence)
        every = self.mission.settings.cost_gap_every
        if flocks and every > 0:  # before pinning: its process runs on every CPU, niced
            self._cycle.gap = GapMonitor(self.mission.flock, every)
        self._records.guarantees_event()
        affinity = _pin_to_one_cpu() if self._pin_cpu else None
        try:
            try:
                if flocks:
                    # Before connecting: controller processes start while the vehicles
                    # do, on the CPUs this process no longer uses if it is pinned.
                    free = sorted(affinity - os.sched_getaffinity(0)) if affinity else None
                    self._cycle.controller = self._start_controllers(cpus, free)
                return self._sequence.run(controller_processes=self.controller_processes)
            finally:
                self.close()
        finally:
            if affinity is not None:
                os.sched_setaffinity(0, affinity)

    def close(self) -> None:
        """End the controller, the cost-gap monitor, the command threads and the bridges
        (:meth:`fly` does at its end; a station never flown is closed with it)."""
        if self._cycle.gap is not None:
            self._cycle.gap.close()
        if self._cycle.controller is not None:
            self._cycle.controller.close()
        self._fleet.close()
        self._cycle.take_command_events()  # report what the last commands came to

    def _start_controllers(self, cpus: int, free: Sequence[int] | None) -> ThreadedDmpc:
        """The flock controller: its workers in this process and, if the mission, the
        controllers and the ``cpus`` allow, in child processes (on the ``free`` CPUs)."""
        n = len(self._fleet)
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
            self._records.progress(f"controllers in {processes} processes ({n} vehicles)")
        self.controller_processes = processes
        return dmpc


def _pin_to_one_cpu() -> set[int] | None:
    """Keep this process on its last allowed CPU; returns the previous set (or None)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        return None
    os.sched_setaffinity(0, {max(allowed)})
    return set(allowed)
