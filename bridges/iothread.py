"""The I/O thread of one vehicle's link: what the links of every bridge kind share.

A bridge (the caller-side half of a :class:`~bridges.base.VehicleBridge`) drives one
:class:`IoThread` per vehicle. The thread is the only owner of the link's state and of
its transport; other threads reach it in two ways only:

* requests into its inbox (:meth:`IoThread.post`, which wakes it). A request that is
  answered is an :class:`Answered`, carrying its deadline and a ``Future``;
  :meth:`IoThread.ask` posts one and waits for the answer;
* the immutable snapshot it publishes after every cycle by one reference swap
  (:attr:`IoThread.snapshot`), which :meth:`IoThread.wait_for` waits on.

Each cycle applies the inbox (:meth:`IoThread._apply`), reads the transport
(:meth:`IoThread._receive`), does what is due (:meth:`IoThread._service`), publishes,
and then sleeps until the next thing is due (:meth:`IoThread._next_wakeup`), a request
comes, or the transport's descriptors (:meth:`IoThread._descriptors`) turn readable: at
most :data:`MAX_IDLE_S`. An answer is given only after the next publish, so that a
caller who gets it already sees the telemetry that decided it (armed after arm(), the
reverted mode, ...). When the thread ends, whatever the reason, everything still waiting
is failed with a :class:`~bridges.base.BridgeError` and a last snapshot (not alive) is
published.

A link takes what it needs of the rest: :class:`CommandQueue` (commands one at a time,
in order), :class:`SetpointStream` (the setpoint re-sent on a steady grid),
:func:`next_on_grid`, and the requests every kind takes (:class:`StreamSetpoint`,
:class:`StopStream`, :class:`ForwardPose`). A new kind of link subclasses
:class:`IoThread` and implements the five abstract methods.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import select
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, InvalidStateError
from concurrent.futures import TimeoutError as FutureTimeoutError
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from bridges.base import BridgeError, CommandTimeout, Pose, Setpoint

__all__ = [
    "ANSWER_MARGIN_S",
    "MAX_IDLE_S",
    "ActiveCommand",
    "Answered",
    "CommandQueue",
    "ForwardPose",
    "IoThread",
    "SetpointStream",
    "StopStream",
    "StreamSetpoint",
    "next_on_grid",
]

_log = logging.getLogger(__name__)

MAX_IDLE_S = 0.05
"""The thread publishes at least this often (s), even with nothing to do."""
POLL_S = 0.01
"""How often a transport without a descriptor is read (s)."""
ANSWER_MARGIN_S = 1.0
"""A caller waits this much longer than a request's deadline (s): the I/O thread, which
enforces the deadline, always answers first."""

_T = TypeVar("_T")
_S = TypeVar("_S")  # the snapshot a link publishes
_I = TypeVar("_I")  # what its inbox holds: requests, and the kind's own events
_P = TypeVar("_P")  # what a setpoint stream sends


# ---- requests every kind takes ------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Answered(Generic[_T]):
    """A request that is answered: the base of a link's commands and the like.

    Attributes:
        deadline_s: Station time after which it has failed (the thread enforces it).
        result: Resolved with the answer, or failed with a :class:`BridgeError`.
    """

    deadline_s: float
    result: Future[_T] = field(default_factory=Future)


@dataclass(frozen=True, slots=True)
class StreamSetpoint:
    """Make ``setpoint`` the one streamed from now on (starts the stream)."""

    setpoint: Setpoint


@dataclass(frozen=True, slots=True)
class StopStream:
    """Stop streaming setpoints."""


@dataclass(frozen=True, slots=True)
class ForwardPose:
    """Hand an external (mocap) pose to the vehicle's estimator."""

    pose: Pose


@dataclass(frozen=True, slots=True)
class _Shutdown:
    pass


# ---- the pieces a link's thread owns ------------------------------------------------


def next_on_grid(next_s: float, period_s: float, now: float) -> float:
    """The send after one due at ``next_s``: a steady grid, not drifting, restarted from
    ``now`` when it fell a whole period behind."""
    next_s += period_s
    return now + period_s if next_s <= now else next_s


class SetpointStream(Generic[_P]):
    """The setpoint a link re-sends every ``period_s`` (owned by the I/O thread).

    A stream starts with its first setpoint sent at once, and then keeps a steady grid. A
    newer setpoint replaces the streamed one and goes out at once too, unless one went
    out less than half a period ago (it then waits for its slot on the grid).

    Args:
        period_s: The re-send period (s).

    Attributes:
        payload: What is streamed (a setpoint, or its wire form), or None.
        since_s: Station time the stream began, or None.
        next_s: Station time of the next send (inf: none).
        sent: Setpoints sent, over every stream of the link.
        max_gap_s: The longest time between two sends of one stream (s).
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.payload: _P | None = None
        self.since_s: float | None = None
        self.next_s = math.inf
        self.sent = 0
        self.max_gap_s = 0.0
        self._last_s: float | None = None

    def update(self, payload: _P, now: float) -> None:
        """Stream ``payload`` from now on."""
        self.payload = payload
        if self.since_s is None:
            self.since_s = now
            self.next_s = now  # a new stream goes out at once
        elif self._last_s is None or now - self._last_s >= 0.5 * self.period_s:
            self.next_s = now  # a fresh setpoint goes out now, not at the next tick

    def stop(self) -> bool:
        """End the stream; whether one was running."""
        running = self.since_s is not None
        self.payload = None
        self.since_s = None
        self.next_s = math.inf
        self._last_s = None
        return running

    def due(self, now: float) -> _P | None:
        """What to send now, or None."""
        return self.payload if now >= self.next_s else None

    def advance(self, now: float, *, sent: bool = True) -> None:
        """The send due now is done (``sent``: it went out); move to the next slot."""
        if sent:
            if self._last_s is not None:
                self.max_gap_s = max(self.max_gap_s, now - self._last_s)
            self._last_s = now
            self.sent += 1
        self.next_s = next_on_grid(self.next_s, self.period_s, now)


class ActiveCommand(Generic[_T]):
    """I/O-thread-only state of the command in progress: its request and its sends."""

    __slots__ = ("request", "sends", "sent_at")

    def __init__(self, request: _T) -> None:
        self.request = request
        self.sends = 0
        self.sent_at = -math.inf


_C = TypeVar("_C", bound=Answered[Any])
_A = TypeVar("_A", bound=ActiveCommand[Any])


class CommandQueue(Generic[_C, _A]):
    """Commands run one at a time, in the order posted (owned by the I/O thread).

    Args:
        start: The state of a command that starts (an :class:`ActiveCommand`).
        answer: How an answer is given (:meth:`IoThread._answer`: after the publish).
    """

    def __init__(
        self,
        start: Callable[[_C], _A],
        answer: Callable[[Future[Any], Any, BridgeError | None], None],
    ) -> None:
        self._start = start
        self._answer = answer
        self._pending: deque[_C] = deque()
        self.active: _A | None = None
        """The command in progress, or None."""

    def submit(self, request: _C) -> None:
        """Queue a command behind those posted before it."""
        self._pending.append(request)

    def current(self) -> _A | None:
        """The command in progress; when there is none, the next one starts (one that its
        caller has cancelled is skipped)."""
        while self.active is None and self._pending:
            request = self._pending.popleft()
            if request.result.set_running_or_notify_cancel():
                self.active = self._start(request)
        return self.active

    def finish(self, active: _A, error: BridgeError | None) -> None:
        """Answer ``active`` (None: it succeeded) and end it."""
        if self.active is active:
            self.active = None
        self._answer(active.request.result, None, error)

    def fail(self, error: BridgeError) -> None:
        """Fail the command in progress and every one queued."""
        if self.active is not None:
            self.finish(self.active, error)
        while self._pending:
            self._answer(self._pending.popleft().result, None, error)


# ---- the thread ---------------------------------------------------------------------


class IoThread(ABC, Generic[_S, _I]):
    """One daemon thread that owns a vehicle's link; subclassed by each kind's link.

    A subclass calls ``super().__init__`` before anything that may post or publish, and
    ends its own ``__init__`` by setting the first :attr:`snapshot`
    (``self._build_snapshot(clock(), alive=True)``).

    Args:
        vehicle_id: The mission's name of the vehicle (for errors and logs).
        thread_name: The thread's name.
        clock: Station monotonic clock (s): every deadline and time is on it.

    Attributes:
        vehicle_id: The mission's name of the vehicle.
        snapshot: The latest published snapshot (read without a lock).
        fatal_error: What ended the thread if it failed, or None.
    """

    snapshot: _S

    def __init__(self, vehicle_id: str, *, thread_name: str, clock: Callable[[], float]) -> None:
        self.vehicle_id = vehicle_id
        self._clock = clock
        self._inbox: queue.SimpleQueue[_I | _Shutdown] = queue.SimpleQueue()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._published = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self.fatal_error: BaseException | None = None
        # (future, value, error), answered after the next publish (I/O thread only)
        self._answers: list[tuple[Future[Any], Any, BridgeError | None]] = []

    # ---- called from other threads -------------------------------------------------

    def start(self) -> None:
        """Start the I/O thread."""
        self._thread.start()

    @property
    def alive(self) -> bool:
        """Whether the I/O thread is running."""
        return self._thread.is_alive()

    def post(self, request: _I) -> None:
        """Hand a request to the I/O thread and wake it.

        Raises:
            BridgeError: If the I/O thread is not running.
        """
        if not self._thread.is_alive():
            raise self._dead_error()
        self._put(request)

    def ask(self, request: Answered[_T], label: str) -> _T:
        """Post ``request`` and wait for its answer.

        The I/O thread answers by ``request.deadline_s``; this waits
        :data:`ANSWER_MARGIN_S` more before it gives up on the thread.

        Raises:
            BridgeError: The request's own failure, or the I/O thread is not running.
            CommandTimeout: The I/O thread did not answer.
        """
        self.post(request)  # type: ignore[arg-type]  # every kind's inbox takes its requests
        wait_s = max(0.0, request.deadline_s - self._clock()) + ANSWER_MARGIN_S
        try:
            return request.result.result(timeout=wait_s)
        except FutureTimeoutError as e:
            raise CommandTimeout(self.vehicle_id, f"{label}: the I/O thread did not answer") from e

    def wait_for(self, predicate: Callable[[_S], bool], deadline_s: float) -> bool:
        """Wait until a published snapshot satisfies ``predicate`` or ``deadline_s`` passes.

        Returns:
            Whether the predicate held before the deadline.
        """
        with self._published:
            while True:
                if predicate(self.snapshot):
                    return True
                remaining = deadline_s - self._clock()
                if remaining <= 0.0 or not self._thread.is_alive():
                    return bool(predicate(self.snapshot))
                self._published.wait(min(remaining, 0.1))

    def stop(self, join_timeout_s: float) -> None:
        """Stop the thread, joined within ``join_timeout_s``, and close its wake-up pipe."""
        if self._thread.is_alive():
            self._put(_Shutdown())
            self._thread.join(join_timeout_s)
            if self._thread.is_alive():
                _log.warning(
                    "%s: I/O thread did not stop within %.1f s", self.vehicle_id, join_timeout_s
                )
        for sock in (self._wake_r, self._wake_w):
            sock.close()

    def _put(self, item: _I | _Shutdown) -> None:
        """Queue ``item`` and wake the thread (any thread; never raises: the callbacks of
        a transport's own threads post their events with it)."""
        self._inbox.put(item)
        # A full wake-up pipe means a wake-up is pending anyway; a closed one, shutdown.
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def _dead_error(self) -> BridgeError:
        if self.fatal_error is not None:
            return BridgeError(self.vehicle_id, f"I/O thread failed: {self.fatal_error!r}")
        return BridgeError(self.vehicle_id, "link is closed")

    # ---- what a kind implements (I/O thread) -----------------------------------------

    @abstractmethod
    def _apply(self, item: _I, now: float) -> None:
        """Apply one request or event from the inbox."""

    @abstractmethod
    def _service(self, now: float) -> None:
        """Do what is due: commands, periodic sends, ..."""

    @abstractmethod
    def _next_wakeup(self, now: float) -> float:
        """Station time by which the thread must run again (it runs at least every
        :data:`MAX_IDLE_S` anyway)."""

    @abstractmethod
    def _build_snapshot(self, now: float, *, alive: bool) -> _S:
        """The snapshot to publish."""

    @abstractmethod
    def _fail_work(self, error: BridgeError) -> None:
        """Fail every request the thread has taken in and not answered yet (its
        :class:`CommandQueue`, readings in progress, ...) with ``error``."""

    def _open(self) -> None:
        """Open the transport, first thing on the thread (default: nothing)."""

    def _close(self) -> None:
        """Close what :meth:`_open` opened, last thing on the thread (default: nothing)."""

    def _receive(self) -> None:
        """Read the transport, after the inbox each cycle (default: nothing; a transport
        whose own threads deliver events posts them to the inbox instead)."""

    def _descriptors(self) -> Sequence[Any] | None:
        """Descriptors whose readability wakes the thread besides a request (default:
        none). None: a transport without one, read every :data:`POLL_S`."""
        return ()

    def _io_error(self, what: str, error: OSError | ValueError) -> None:
        """A socket error survived by the thread (default: logged)."""
        _log.debug("%s: %s: %s", self.vehicle_id, what, error)

    # ---- the thread --------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._open()
            self._loop()
        except BaseException as e:  # recorded, every waiter is told, then the thread ends
            self.fatal_error = e
            _log.exception("%s: I/O thread failed", self.vehicle_id)
        finally:
            self._close()
            self._fail_all(self._dead_error())
            self._publish(self._clock(), alive=False)

    def _loop(self) -> None:
        while True:
            if not self._drain_inbox(self._clock()):
                return
            self._receive()
            now = self._clock()
            self._service(now)
            self._publish(now, alive=True)
            self._sleep_until(self._next_wakeup(now))

    def _drain_inbox(self, now: float) -> bool:
        """Apply every posted item; False on shutdown."""
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return True
            if isinstance(item, _Shutdown):
                return False
            self._apply(item, now)

    def _sleep_until(self, wake_s: float) -> None:
        timeout_s = min(max(wake_s - self._clock(), 0.0), MAX_IDLE_S)
        descriptors = self._descriptors()
        readers: list[Any] = [self._wake_r]
        if descriptors is None:
            timeout_s = min(timeout_s, POLL_S)
        else:
            readers.extend(descriptors)
        try:
            ready, _, _ = select.select(readers, [], [], timeout_s)
        except (OSError, ValueError) as e:  # a descriptor closed under us
            self._io_error("select", e)
            time.sleep(timeout_s)
            return
        if self._wake_r in ready:
            with contextlib.suppress(OSError):  # BlockingIOError once it is empty
                while self._wake_r.recv(4096):
                    pass

    def _fail_all(self, error: BridgeError) -> None:
        """At the end of the thread: fail what it holds and what is still in the inbox."""
        self._fail_work(error)
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, Answered):
                self._answer(item.result, None, error)

    def _answer(self, future: Future[Any], value: Any, error: BridgeError | None) -> None:
        """Answer ``future`` after the next publish."""
        self._answers.append((future, value, error))

    def _publish(self, now: float, *, alive: bool) -> None:
        snapshot = self._build_snapshot(now, alive=alive)
        with self._published:
            self.snapshot = snapshot  # one reference swap; readers never lock
            self._published.notify_all()
        answers, self._answers = self._answers, []
        for future, value, error in answers:
            if future.done():
                continue  # cancelled by its caller
            # A caller may cancel it meanwhile.
            with contextlib.suppress(InvalidStateError):
                if error is None:
                    future.set_result(value)
                else:
                    future.set_exception(error)
