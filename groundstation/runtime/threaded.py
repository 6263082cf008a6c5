"""The flock controller of the runtime: DMPC-ADMM over the workers of ``workers.py``.

:class:`ThreadedDmpc` runs on the station's control thread. It starts one
:class:`~groundstation.runtime.workers.ControllerWorker` per vehicle, in this process or
spread over child processes (``shards.py``), sends each step's command, answers every
iteration with a decision (the stop criterion (12)) and collects the results into a
:class:`FlockStepResult`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.admm import (
    LocalController,
    LocalResult,
    stopping_vehicles,
)
from groundstation.control.committed import in_range, safety_range_m, separation_bound
from groundstation.control.graph import neighbour_sets
from groundstation.control.model import DoubleIntegrator
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.problem import (
    obstacle_predictions,
    reference_trajectory,
    vehicle_obstacles,
)
from groundstation.control.types import FloatArray, Obstacle, Reference
from groundstation.runtime.shards import COORDINATOR, ControllerProcess
from groundstation.runtime.transport import Departed, Inbox, Mailbox, QueueTransport, put_all
from groundstation.runtime.workers import (
    ControllerFactory,
    ControllerWorker,
    Decision,
    Reset,
    ResidualReport,
    Shutdown,
    StepCommand,
    WorkerResult,
    default_controllers,
    message_of,
)

# --------------------------------------------------------------------------- coordinator


def _report_or_result(
    k: int, iteration: int, iterating: frozenset[int]
) -> Callable[[object], bool]:
    # A result of a worker still iterating means it raised instead of reporting.
    report = message_of(ResidualReport, k, iteration)
    return lambda m: (
        report(m) or (isinstance(m, WorkerResult) and m.k == k and m.sender in iterating)
    )


def _report_after(k: int, iteration: int) -> Callable[[object], bool]:
    # Later reports, and the results of workers that stopped (taken after the loop).
    return lambda m: (
        (isinstance(m, ResidualReport) and m.k == k and m.iteration > iteration)
        or (isinstance(m, WorkerResult) and m.k == k)
    )


@dataclass(frozen=True, slots=True)
class FlockStepResult:
    """What one threaded DMPC step produced.

    Attributes:
        inputs: Vehicle index → u_i(k) (m,) for every worker that answered in time.
        fallback: Vehicle index → whether its input is a fallback.
        infeasible: Infeasible QP solves in the step.
        errors: Vehicle index → error text of a worker that raised.
        late: Vehicles whose worker did not answer by the deadline.
        iterations: ADMM iterations of the step (the coordinator's count: the most any
            worker ran).
        residual: Largest of the workers' last residuals.
        compute_ms: Wall time of the step.
        solver_ms: Time inside QP solvers, summed over workers.
        vehicle_iterations: Vehicle index → ADMM iterations (solves of P_i) its worker
            ran, for every worker that answered in time.
        results: Vehicle index → its local controller's result (plans, the safety
            filter's outcome), for every worker that answered in time.
        separation_bound_m: What the safety filter guarantees between the executed
            positions of the pairs that both answered
            (:func:`~groundstation.control.committed.separation_bound`); inf without.
    """

    inputs: Mapping[int, FloatArray]
    fallback: Mapping[int, bool]
    infeasible: int
    errors: Mapping[int, str]
    late: tuple[int, ...]
    iterations: int
    residual: float
    compute_ms: float
    solver_ms: float
    vehicle_iterations: Mapping[int, int]
    results: Mapping[int, LocalResult] = dataclasses.field(default_factory=dict)
    separation_bound_m: float = math.inf

    @property
    def filter_counts(self) -> tuple[int, int, int]:
        """(changed, kept, relaxed): vehicles whose safety filter changed ADMM's first
        input, that flew their previous commitment, whose filter relaxed rows."""
        rs = self.results.values()
        kept = sum(r.kept for r in rs)
        return sum(r.filtered for r in rs) - kept, kept, sum(r.relaxed for r in rs)


_PROCESS_ENDED = "RuntimeError: the controller process of this vehicle ended"


def processes_possible(controllers: ControllerFactory, clock: Callable[[], float]) -> bool:
    """Whether workers may run in child processes: a child builds the default
    controllers itself, and deadlines cross processes on ``time.monotonic``."""
    return controllers is default_controllers and clock is time.monotonic


class ThreadedDmpc:
    """DMPC-ADMM over worker threads: the runtime's flock controller.

    With ``processes`` > 1 the workers are spread over this process and
    ``processes`` - 1 child processes (:mod:`groundstation.runtime.shards`), vehicle i
    in process i mod ``processes``: the same workers and messages, each process with
    its own interpreter lock, so the local problems of one ADMM iteration are solved on
    as many CPUs. A child that fails to start within ``start_timeout_s`` is replaced by
    threads here (``fallback_reason`` says why).

    Args:
        flock: Model, limits and radii.
        admm: ADMM settings.
        n_vehicles: Number of vehicles (worker i controls vehicle i).
        clock: Station monotonic clock, on which every worker and the coordinator wait
            for their deadlines: any callable waits in real time, a
            :class:`~groundstation.runtime.transport.Clock` its own way (a
            :class:`~groundstation.runtime.transport.SimulatedClock` in simulated time,
            for tests). Must be ``time.monotonic`` with processes: deadlines cross
            process boundaries.
        controllers: Builds the local controllers (tests inject faulty ones; threads
            only).
        processes: Processes that run workers, this one included.
        cpus: The CPUs the children may use, one each in turn (None: any).
        start_timeout_s: How long the first step waits for the children to be ready.
    """

    def __init__(
        self,
        flock: FlockParams,
        admm: AdmmParams,
        n_vehicles: int,
        *,
        clock: Callable[[], float] = time.monotonic,
        controllers: ControllerFactory = default_controllers,
        processes: int = 1,
        cpus: Sequence[int] | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        if processes > 1 and not processes_possible(controllers, clock):
            raise ValueError("controller processes need the default controllers and time.monotonic")
        self.flock = flock
        self.admm = admm
        self._clock = clock
        self._model = DoubleIntegrator(flock.dim, flock.sample_time_s)
        self._n = n_vehicles
        self._coordinator = Mailbox(clock)
        self._children = [
            ControllerProcess(
                flock,
                admm,
                n_vehicles,
                range(p, n_vehicles, processes),
                cpus[(p - 1) % len(cpus)] if cpus else None,
            )
            for p in range(1, min(processes, n_vehicles))
        ]
        remote = {i for c in self._children for i in c.vehicles}
        self._local_boxes = {i: Mailbox(clock) for i in range(n_vehicles) if i not in remote}
        self._boxes: dict[int, Inbox] = dict(self._local_boxes)
        for child in self._children:
            self._boxes.update((i, child.inbox(i)) for i in child.vehicles)
        self._transport = QueueTransport(self._boxes)
        self._workers: list[ControllerWorker] = []
        self._start_workers(controllers(flock, admm, n_vehicles), exclude=remote)
        self._start_timeout_s = start_timeout_s
        self._waiting = list(self._children)  # children whose readiness is unconfirmed
        self.fallback_reason: str | None = None
        """Why some workers run as threads here instead of in their child process."""
        self._k = 0
        self._applied: dict[int, int] = {}  # vehicle → the step of its last result handed on
        self._current_k = -1  # the step under way (read by the children's reader threads)
        self._closing = False

    def _start_workers(
        self, controllers: Sequence[LocalController], exclude: Collection[int]
    ) -> None:
        for c in controllers:
            if c.vehicle in exclude:
                continue
            box = self._local_boxes.setdefault(c.vehicle, Mailbox(self._clock))
            self._boxes[c.vehicle] = box
            w = ControllerWorker(
                c, box, self._transport, self._coordinator, self.admm.max_iterations, self._clock
            )
            w.start()
            self._workers.append(w)

    def _deliver(self, destination: int, message: object) -> None:
        """Route what a child sent: to the coordinator, a worker here, or another child."""
        box = self._coordinator if destination == COORDINATOR else self._boxes.get(destination)
        if box is not None:
            box.put(message)

    def _ensure_started(self) -> None:
        """Wait for children not yet confirmed; run the workers of failed ones here."""
        waiting, self._waiting = self._waiting, []
        failed: list[ControllerProcess] = []
        for child in waiting:
            if not child.wait_ready(self._start_timeout_s, self._deliver, self._child_ended):
                failed.append(child)
        if failed:
            self._children = [c for c in self._children if c not in failed]
            self.fallback_reason = "; ".join(
                f"controller process for vehicles {list(c.vehicles)} failed: {c.error}"
                for c in failed
            )
            vehicles = {i for c in failed for i in c.vehicles}
            every = default_controllers(self.flock, self.admm, self._n)
            self._start_workers([c for c in every if c.vehicle in vehicles], exclude=())

    def _child_ended(self, child: ControllerProcess) -> None:
        """A child's pipe closed (it crashed, or was closed): nobody waits for its vehicles.

        Its vehicles' workers are reported to the coordinator as failed in the step under
        way, and every other worker hears that they have departed; later steps report
        them failed at once (:meth:`step`).
        """
        if self._closing:
            return
        k = self._current_k
        now = self._clock()
        for j in child.vehicles:
            self._coordinator.put(WorkerResult(j, k, None, 0, _PROCESS_ENDED, now))
        others = [i for i in self._boxes if i not in child.vehicles]
        put_all(self._boxes, ((i, Departed(j, i, k)) for j in child.vehicles for i in others))

    @property
    def process_ids(self) -> dict[int, int]:
        """Vehicle index → process id of a child running its worker (the others run here)."""
        return {i: c.pid for c in self._children for i in c.vehicles}

    @property
    def skipped(self) -> dict[int, int]:
        """Vehicle → steps its worker skipped because their deadline had passed (the
        workers in this process)."""
        return {w.vehicle: w.skipped for w in self._workers}

    def reset(self) -> None:
        """Every worker forgets its plans, multipliers and warm starts before its next step."""
        self._ensure_started()
        self._applied.clear()
        put_all(self._boxes, ((i, Reset()) for i in self._boxes))

    def kill_process_of(self, vehicle: int) -> None:
        """End the child process that runs ``vehicle``'s worker at once (fault tests)."""
        for c in self._children:
            if vehicle in c.vehicles:
                c.kill()

    def close(self) -> None:
        """End every worker thread and child process."""
        self._closing = True
        for box in self._local_boxes.values():
            box.put(Shutdown())
        for w in self._workers:
            w.join(2.0)
        for c in self._children:
            c.close()

    def step(
        self,
        states: Mapping[int, FloatArray],
        reference: Reference,
        obstacles: Sequence[Obstacle],
        deadline_s: float,
        on_result: Callable[[WorkerResult], None] | None = None,
    ) -> FlockStepResult:
        """One step of Algorithm 1 for the vehicles in ``states`` (index → (2m,) state).

        Vehicles not in ``states`` take no part (the caller lists them as obstacles).
        ``on_result`` is called (on this thread) with each worker's result as soon as it
        is in, so a late worker holds back only its own vehicle's setpoint.
        """
        self._ensure_started()
        start = self._clock()
        k = self._k
        self._k += 1
        self._current_k = k
        ended = {i for c in self._children if not c.alive for i in c.vehicles} & states.keys()
        if ended:  # their workers are gone: they fail at once and hold nobody back
            states = {i: s for i, s in states.items() if i not in ended}
        # ADMM is an anytime algorithm: rather than lose a step to the deadline, stop
        # iterating while the result can still arrive in time (the last iteration took
        # as long as the next will), and let workers give up on a silent neighbour a
        # little before the coordinator gives up on them.
        budget = max(deadline_s - start, 0.0)
        worker_deadline = deadline_s - 0.15 * budget
        flock = self.flock
        active = sorted(states)
        ref = reference_trajectory(self._model, reference.stacked(), flock.horizon)
        obs_pos, obs_r = obstacle_predictions(
            [(o.position_m, o.velocity_mps, o.radius_m) for o in obstacles],
            flock.sample_time_s,
            flock.horizon,
            flock.dim,
        )
        x = np.array([states[i] for i in active]).reshape(-1, 2 * flock.dim)
        positions, velocities = x[:, : flock.dim], x[:, flock.dim :]
        local = neighbour_sets(positions, flock.r_comm_m) if active else []
        obstacles_of = vehicle_obstacles(
            obs_pos,
            obs_r,
            positions,
            velocities,
            local,
            flock,
            avoid_uncoordinated=self.admm.avoid_uncoordinated,
        )
        nbrs = [tuple(active[b] for b in local[a]) for a in range(len(active))]
        ranges = (
            [tuple(active[b] for b in r) for r in in_range(positions, safety_range_m(flock))]
            if self.admm.safety_filter and active
            else [() for _ in active]
        )
        commands = [
            (
                i,
                StepCommand(
                    k,
                    np.asarray(states[i], float),
                    ref,
                    nbrs[a],
                    *obstacles_of[a],
                    worker_deadline,
                    ranges[a],
                    self._applied.get(i),
                ),
            )
            for a, i in enumerate(active)
        ]
        put_all(self._boxes, commands)

        iterations = 0
        finished = {i: WorkerResult(i, k, None, 0, _PROCESS_ENDED, start) for i in ended}
        running = set(active)  # workers whose result is still to come
        iterating = set(active)  # workers that still iterate
        neighbours = {i: set(nbrs[a]) for a, i in enumerate(active)}
        last: dict[int, float] = {}  # each worker's latest residual of (12)
        iteration_start = self._clock()
        for it in range(1, self.admm.max_iterations + 1):
            msgs = self._coordinator.collect(
                _report_or_result(k, it, frozenset(iterating)),
                _report_after(k, it),
                iterating,
                deadline_s,
            )
            reports = [m for m in msgs if isinstance(m, ResidualReport)]
            for m in msgs:
                if isinstance(m, WorkerResult):  # it raised (or ended) instead of reporting
                    finished[m.sender] = m
                    running.discard(m.sender)
                    iterating.discard(m.sender)
                    last.pop(m.sender, None)  # it holds nobody back
            if not reports:
                break
            iterations = it
            last.update((r.sender, r.residual) for r in reports)
            now = self._clock()
            last_iteration_s = now - iteration_start
            iteration_start = now
            stop_all = (
                it == self.admm.max_iterations
                or len(reports) < len(iterating)  # someone is late: finish by the deadline
                or now + 1.5 * last_iteration_s > worker_deadline  # no time for another
            )
            reporting = {r.sender for r in reports}
            stopped = (
                frozenset(reporting)
                if stop_all
                else stopping_vehicles(
                    self.admm.stop, self.admm.epsilon, reporting, last, neighbours
                )
            )
            put_all(
                self._boxes,
                (
                    (r, Decision(k, it, r in stopped, tuple(sorted(neighbours[r] & stopped))))
                    for r in sorted(reporting)
                ),
            )
            iterating -= stopped
            if not iterating:
                break
        for msg in finished.values():
            if msg.result is not None:
                self._applied[msg.sender] = msg.k
            if on_result is not None:
                on_result(msg)
        waiting = running - finished.keys()
        while waiting:  # hand each result on as soon as it is in
            got = self._coordinator.get(deadline_s)
            if got is None:
                break
            if isinstance(got, WorkerResult) and got.k == k and got.sender in waiting:
                finished[got.sender] = got
                waiting.discard(got.sender)
                if got.result is not None:
                    self._applied[got.sender] = got.k
                if on_result is not None:
                    on_result(got)
        inputs = {i: r.result.input_mps2 for i, r in finished.items() if r.result is not None}
        results = {i: r.result for i, r in finished.items() if r.result is not None}
        return FlockStepResult(
            inputs=inputs,
            fallback={i: r.result.fallback for i, r in finished.items() if r.result is not None},
            infeasible=sum(r.result.infeasible for r in finished.values() if r.result is not None),
            errors={i: r.error for i, r in finished.items() if r.error is not None},
            late=tuple(i for i in active if i not in finished),
            iterations=iterations,
            residual=max(last.values(), default=0.0),
            compute_ms=1e3 * (self._clock() - start),
            solver_ms=sum(r.result.solver_ms for r in finished.values() if r.result is not None),
            vehicle_iterations={i: r.iterations for i, r in finished.items()},
            results=results,
            separation_bound_m=separation_bound(
                {i: r.half_slack_m for i, r in results.items()},
                flock.r_sep_m + self.admm.margin_m,
            ),
        )


__all__ = [
    "ControllerFactory",
    "ControllerWorker",
    "Decision",
    "FlockStepResult",
    "Reset",
    "ResidualReport",
    "Shutdown",
    "StepCommand",
    "ThreadedDmpc",
    "WorkerResult",
    "default_controllers",
    "processes_possible",
]
