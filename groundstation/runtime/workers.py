"""One controller worker thread per vehicle, and the flock controller that drives them.

A :class:`ControllerWorker` owns its vehicle's
:class:`~groundstation.control.admm.LocalController` (its problem, solver workspaces,
multipliers and plans). No other thread touches it: the worker hears of a new step as
a :class:`StepCommand` in its mailbox, talks to its neighbours only through ADMM
messages (22)-(24) in their mailboxes, and reports its residual of (12) and its result
to the coordinator's mailbox. The coordinator (:class:`ThreadedDmpc`, on the station's
control thread) answers every iteration with a :class:`Decision` for each worker still
iterating (the stop criterion (12) as ``AdmmParams.stop`` reads it: for the whole flock,
or for the worker's neighbourhood, :func:`~groundstation.control.admm.stopping_vehicles`)
and collects the results. A worker that stops finishes its step at once; the decisions
of its neighbours name it, and they take its last messages as final.

Every wait has the step's deadline: a worker that is late or dead delays nobody past
it. Its neighbours carry on with the plans they have; its own vehicle gets no result
this step (the station flies it on its last plan, and its safety layer decides what
happens if that goes on). A worker that falls behind skips the steps whose deadline has
passed instead of computing them, so a stall cannot snowball into a flock that stays
behind.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
import traceback
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.admm import (
    ConsensusMessage,
    LocalController,
    LocalResult,
    PlanMessage,
    StateAnnouncement,
    stopping_vehicles,
)
from groundstation.control.committed import in_range, safety_range_m, separation_bound
from groundstation.control.dmpc import DmpcController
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

# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class StepCommand:
    """Start control step k (coordinator → worker).

    Attributes:
        k: Step index.
        state: (2m,) measured state of the worker's vehicle.
        reference_traj: (H+1, 2m) reference over the horizon.
        neighbours: N_i(k) among the vehicles under flock control.
        obstacle_position_m: (n_o, H, m) predicted obstacle positions (17).
        obstacle_radius_m: (n_o,) their radii.
        deadline_s: Station time by which the worker must have finished; it stops
            waiting for silent neighbours then.
        in_range: The vehicles under flock control within the safety range (their
            committed plans are exchanged; :mod:`~groundstation.control.committed`).
        applied_k: The step whose result of this worker was applied last (None: none);
            a result that came too late was not, and its vehicle flew the commitment
            before it.
    """

    k: int
    state: FloatArray
    reference_traj: FloatArray
    neighbours: tuple[int, ...]
    obstacle_position_m: FloatArray
    obstacle_radius_m: FloatArray
    deadline_s: float
    in_range: tuple[int, ...] = ()
    applied_k: int | None = None


@dataclass(frozen=True, slots=True)
class ResidualReport:
    """A worker's residual of (12) after iteration ``iteration`` (worker → coordinator)."""

    sender: int
    k: int
    iteration: int
    residual: float


@dataclass(frozen=True, slots=True)
class Decision:
    """Whether to stop after iteration ``iteration`` (coordinator → worker).

    Attributes:
        k: Step index.
        iteration: ADMM iteration (1-based).
        stop: Whether the worker stops iterating.
        stopped_neighbours: Neighbours that stop after this iteration: their last
            messages are final.
    """

    k: int
    iteration: int
    stop: bool
    stopped_neighbours: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class WorkerResult:
    """What worker ``sender`` applies at step k (worker → coordinator).

    Attributes:
        sender: Vehicle index.
        k: Step index.
        result: The local controller's result, or None if it raised.
        iterations: ADMM iterations it ran.
        error: The exception (type and message) if it raised, else None.
        finished_s: Station time at which it finished.
    """

    sender: int
    k: int
    result: LocalResult | None
    iterations: int
    error: str | None
    finished_s: float


@dataclass(frozen=True, slots=True)
class Shutdown:
    """Ask a worker to end its thread."""


@dataclass(frozen=True, slots=True)
class Reset:
    """Ask a worker to forget its plans, multipliers and warm starts (a new flocking
    phase after a pause in control)."""


# --------------------------------------------------------------------------- worker


class ControllerWorker:
    """The thread that runs one vehicle's local controller.

    Args:
        controller: The local controller; the worker becomes its only user.
        mailbox: The worker's inbox.
        transport: Where ADMM messages to the neighbours go.
        coordinator: The coordinator's inbox.
        max_iterations: ADMM iteration cap.
        clock: Station monotonic clock.
    """

    def __init__(
        self,
        controller: LocalController,
        mailbox: Mailbox,
        transport: QueueTransport,
        coordinator: Inbox,
        max_iterations: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.vehicle = controller.vehicle
        self._ctrl = controller
        self._box = mailbox
        self._transport = transport
        self._coordinator = coordinator
        self._cap = max_iterations
        self._clock = clock
        self.skipped = 0
        """Steps skipped because their deadline had passed when the worker got to them."""
        self._thread = threading.Thread(
            target=self._run, name=f"controller-{self.vehicle}", daemon=True
        )

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        """Wait for the thread to end after a shutdown."""
        self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        """Whether the thread is running."""
        return self._thread.is_alive()

    def _run(self) -> None:
        done = -1  # the last step run
        early: list[object] = []  # neighbours' messages of a step whose command is not in
        while True:
            msg = self._box.get(self._clock() + 3600.0)
            if isinstance(msg, Shutdown):
                return
            if isinstance(msg, Reset):
                self._ctrl.reset()
                continue
            if not isinstance(msg, StepCommand):
                # A neighbour that got its command first may already have announced the
                # next step: keep that for it; drop what belongs to a step that is over.
                mk = getattr(msg, "k", None)
                if isinstance(mk, int) and mk > done:
                    early.append(msg)
                continue
            done = msg.k
            for m in early:  # back into the mailbox, for the step's own phases
                if getattr(m, "k", None) == msg.k:
                    self._box.put(m)
            early = [m for m in early if getattr(m, "k", -1) > msg.k]
            if msg.deadline_s <= self._clock():
                # The worker fell behind (a stall, a starved CPU) and the coordinator has
                # given up on this step: computing it would only keep the worker behind
                # and, with its neighbours doing the same, the whole flock behind. Skip
                # to the newest command.
                self.skipped += 1
                continue
            try:
                result, iterations = self._step(msg)
                error = None
            except Exception as e:  # reported to the coordinator, never swallowed
                for j in msg.neighbours:  # so that no neighbour waits for it
                    self._transport.send(Departed(self.vehicle, j, msg.k))
                result, iterations = None, 0
                error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"
            self._coordinator.put(
                WorkerResult(self.vehicle, msg.k, result, iterations, error, self._clock())
            )

    def _step(self, cmd: StepCommand) -> tuple[LocalResult, int]:
        ctrl, k, deadline = self._ctrl, cmd.k, cmd.deadline_s
        ctrl.adopt(cmd.applied_k)
        self._transport.send_all(
            ctrl.announce(k, cmd.state, cmd.reference_traj, cmd.neighbours, cmd.in_range)
        )
        anns = self._box.collect(
            lambda m: isinstance(m, StateAnnouncement) and m.k == k,
            lambda m: _later(m, k, 0),
            tuple(sorted(set(cmd.neighbours) | set(cmd.in_range))),
            deadline,
            k,
        )
        ctrl.begin_step(cmd.reference_traj, anns, cmd.obstacle_position_m, cmd.obstacle_radius_m)
        members = tuple(a.sender for a in anns if a.coupled)
        iterations = 0
        for it in range(1, self._cap + 1):
            iterations = it
            self._transport.send_all(ctrl.solve())  # (22)
            plans = self._box.collect(
                _of(PlanMessage, k, it),
                _after(k, 3 * it - 2),
                members,
                deadline,
                k,
            )
            self._transport.send_all(ctrl.average(plans))  # (23)
            zs = self._box.collect(
                _of(ConsensusMessage, k, it),
                _after(k, 3 * it - 1),
                members,
                deadline,
                k,
            )
            residual = ctrl.update(zs)  # (24)
            self._coordinator.put(ResidualReport(self.vehicle, k, it, residual))
            decision = self._box.collect(
                _of(Decision, k, it),
                _after(k, 3 * it),
                (-1,),
                deadline,
                k,
            )
            if not decision or decision[0].stop:
                break
            gone = decision[0].stopped_neighbours
            ctrl.neighbours_stopped(gone)
            members = tuple(j for j in members if j not in gone)
        return ctrl.finish_step(), iterations


def _phase(msg: object) -> int:
    """Order of a message within a step: announcement, then per iteration plan,
    consensus, decision."""
    if isinstance(msg, StateAnnouncement):
        return 0
    it = int(getattr(msg, "iteration", 0))
    if isinstance(msg, PlanMessage):
        return 3 * it - 2
    if isinstance(msg, ConsensusMessage):
        return 3 * it - 1
    return 3 * it


def _of(kind: type, k: int, iteration: int) -> Callable[[object], bool]:
    """Predicate: a ``kind`` message of step k and ADMM iteration ``iteration``."""

    def accept(msg: object) -> bool:
        return (
            isinstance(msg, kind)
            and getattr(msg, "k", None) == k
            and getattr(msg, "iteration", None) == iteration
        )

    return accept


def _after(k: int, phase: int) -> Callable[[object], bool]:
    """Predicate: a message that belongs after phase ``phase`` of step k."""
    return lambda msg: _later(msg, k, phase)


def _later(msg: object, k: int, phase: int) -> bool:
    """Whether ``msg`` belongs after phase ``phase`` of step k and must be kept."""
    if isinstance(msg, StepCommand | Shutdown | Reset):
        return True
    mk = getattr(msg, "k", None)
    if mk is None:
        return False
    return bool(mk > k or (mk == k and _phase(msg) > phase))


# --------------------------------------------------------------------------- coordinator


def _report_or_result(
    k: int, iteration: int, iterating: frozenset[int]
) -> Callable[[object], bool]:
    # A result of a worker still iterating means it raised instead of reporting.
    report = _of(ResidualReport, k, iteration)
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

ControllerFactory = Callable[[FlockParams, AdmmParams, int], Sequence[LocalController]]


def default_controllers(flock: FlockParams, admm: AdmmParams, n: int) -> Sequence[LocalController]:
    """The local controllers of Algorithm 1, built exactly as :class:`DmpcController` does."""
    return DmpcController(flock, admm, n).controllers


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
        clock: Station monotonic clock (must be ``time.monotonic`` with processes:
            deadlines cross process boundaries).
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
