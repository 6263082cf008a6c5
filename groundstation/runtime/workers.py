"""One controller worker thread per vehicle, and the messages it exchanges.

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

import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from groundstation.control.admm import (
    ConsensusMessage,
    LocalController,
    LocalResult,
    PlanMessage,
    StateAnnouncement,
)
from groundstation.control.dmpc import DmpcController
from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import FloatArray
from groundstation.runtime.transport import Departed, Inbox, Mailbox, QueueTransport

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
        clock: Station monotonic clock; the mailbox's, on which its deadlines are
            waited for (a :class:`~groundstation.runtime.transport.SimulatedClock` in
            tests).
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
                message_of(PlanMessage, k, it),
                _after(k, 3 * it - 2),
                members,
                deadline,
                k,
            )
            self._transport.send_all(ctrl.average(plans))  # (23)
            zs = self._box.collect(
                message_of(ConsensusMessage, k, it),
                _after(k, 3 * it - 1),
                members,
                deadline,
                k,
            )
            residual = ctrl.update(zs)  # (24)
            self._coordinator.put(ResidualReport(self.vehicle, k, it, residual))
            decision = self._box.collect(
                message_of(Decision, k, it),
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


def message_of(kind: type, k: int, iteration: int) -> Callable[[object], bool]:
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


ControllerFactory = Callable[[FlockParams, AdmmParams, int], Sequence[LocalController]]


def default_controllers(flock: FlockParams, admm: AdmmParams, n: int) -> Sequence[LocalController]:
    """The local controllers of Algorithm 1, built exactly as :class:`DmpcController` does."""
    return DmpcController(flock, admm, n).controllers
