"""Message transport between controller worker threads.

Each worker owns one :class:`Mailbox`; the only way to reach another worker is to put
a frozen message into its mailbox through :class:`QueueTransport`. Workers wait for
the messages of one ADMM phase with a deadline and keep early messages (of a later
phase) for later, so a slow neighbour never makes a worker read stale data.

Deadlines are station time, and a mailbox waits on the :class:`Clock` it is given: any
callable such as ``time.monotonic`` waits in real time (:class:`WallClock`), a
:class:`SimulatedClock` in simulated time, so that a test of what happens at a deadline
(a late neighbour dropped, a step given up, a stale step skipped) depends on no
machine's speed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from groundstation.control.admm import Message

# --------------------------------------------------------------------------- time


@runtime_checkable
class Clock(Protocol):
    """Station time and the one way a thread waits on it."""

    def __call__(self) -> float:
        """Now (s, monotonic)."""

    def wait_for(
        self, condition: threading.Condition, ready: Callable[[], bool], deadline_s: float
    ) -> bool:
        """With ``condition`` held (as :meth:`threading.Condition.wait_for`): wait until
        ``ready()`` holds, woken by ``condition``'s notifications, or until the clock
        reads ``deadline_s``. Returns ``ready()``."""


class WallClock:
    """A clock read from ``now`` (``time.monotonic``), waited on in real time."""

    def __init__(self, now: Callable[[], float] = time.monotonic) -> None:
        self._now = now

    def __call__(self) -> float:
        """Now (s)."""
        return self._now()

    def wait_for(
        self, condition: threading.Condition, ready: Callable[[], bool], deadline_s: float
    ) -> bool:
        """See :meth:`Clock.wait_for`."""
        while not ready():
            remaining = deadline_s - self._now()
            if remaining <= 0.0:
                return False
            condition.wait(remaining)
        return True


def as_clock(clock: Callable[[], float]) -> Clock:
    """``clock`` itself if it is a :class:`Clock`, else a :class:`WallClock` reading it."""
    return clock if isinstance(clock, Clock) else WallClock(clock)


@dataclass(slots=True)
class _Wait:
    condition: threading.Condition
    ready: Callable[[], bool]
    deadline_s: float


class SimulatedClock:
    """Station time that stands still while any of ``participants`` threads runs and,
    once every one of them waits, jumps to the earliest deadline they wait for.

    A discrete-event clock for tests: the workers and the coordinator of a
    :class:`~groundstation.runtime.threaded.ThreadedDmpc` (``participants`` = vehicles + 1,
    the thread calling ``step``) take no simulated time to compute, so a step's outcome
    depends on its messages and deadlines only, never on how fast the machine is. Work
    that should take time says so with :meth:`sleep`. While the coordinating thread runs
    its own code between steps, time does not move.

    Args:
        participants: The threads that wait on this clock; time moves only when all of
            them wait (a wrong count stalls time, or moves it while one still runs;
            a thread that ends early calls :meth:`leave`).
        start_s: The time it reads first (s).
    """

    _POLL_S = 0.5
    """Real seconds a waiter sleeps between looks when nothing wakes it (a safety net:
    every change that matters notifies it)."""

    def __init__(self, participants: int, start_s: float = 0.0) -> None:
        self._participants = participants
        self._now = start_s
        self._lock = threading.Lock()
        self._waits: dict[int, _Wait] = {}
        self._advancing = False
        self.jumps = 0
        """How many times time moved on."""

    def __call__(self) -> float:
        """Now (simulated s)."""
        with self._lock:
            return self._now

    def wait_for(
        self, condition: threading.Condition, ready: Callable[[], bool], deadline_s: float
    ) -> bool:
        """See :meth:`Clock.wait_for`; the wait takes simulated time only."""
        wait = _Wait(condition, ready, deadline_s)
        token = id(wait)
        with self._lock:
            self._waits[token] = wait
        try:
            while not ready():
                if self() >= deadline_s:
                    return False
                self._advance_if_idle(wait)
                if ready() or self() >= deadline_s:
                    continue
                condition.wait(self._POLL_S)
            return True
        finally:
            with self._lock:
                del self._waits[token]

    def sleep(self, duration_s: float) -> None:
        """Take ``duration_s`` of simulated time (a slow solver, a stall)."""
        condition = threading.Condition()
        with condition:
            self.wait_for(condition, lambda: False, self() + duration_s)

    def leave(self) -> None:
        """The calling participant takes no more part: time moves without it."""
        with self._lock:
            self._participants -= 1
        self._advance_if_idle(None)

    def _advance_if_idle(self, own: _Wait | None) -> None:
        # Called by a waiter holding its own condition (``own``'s), or by one leaving.
        # Only one thread advances at a time, and it takes each other waiter's
        # condition only to notify it: a thread holds a condition while it puts a
        # message or between entering wait_for and waiting on it, never while it takes
        # another's, so this cannot deadlock.
        with self._lock:
            if self._advancing:
                return
            # Read while holding the lock: a waiter that registers later cannot have
            # been counted idle before the message that made another ready was put.
            idle = [w for w in self._waits.values() if not w.ready() and w.deadline_s > self._now]
            if not idle or len(idle) < max(self._participants, len(self._waits)):
                return
            self._now = min(w.deadline_s for w in idle)
            self.jumps += 1
            self._advancing = True
            others = [w for w in self._waits.values() if w is not own]
        try:
            for w in others:
                if w.condition.acquire(timeout=self._POLL_S):
                    try:
                        w.condition.notify_all()
                    finally:
                        w.condition.release()
        finally:
            with self._lock:
                self._advancing = False


class Inbox(Protocol):
    """Where messages for one worker (or the coordinator) are delivered: a
    :class:`Mailbox` in this process, or the pipe to the process that holds it
    (:mod:`groundstation.runtime.shards`)."""

    def put(self, message: object) -> None:
        """Deliver ``message`` (any thread); never blocks on the receiver."""


class BatchLink(Protocol):
    """A link to another process: one message, or several in one write."""

    def send(self, destination: int, message: object) -> None:
        """Send ``message`` for ``destination`` (dropped if the other end is gone)."""

    def send_batch(self, batch: list[tuple[int, object]]) -> None:
        """Send every ``(destination, message)`` of ``batch`` at once."""


class RemoteInbox:
    """The inbox of ``destination`` in another process, reached over ``link``
    (:class:`~groundstation.runtime.shards.PipeInbox`): :func:`put_all` batches the
    messages for one link into one write."""

    def __init__(self, link: BatchLink, destination: int) -> None:
        self.link = link
        self.destination = destination

    def put(self, message: object) -> None:
        """Send ``message``; dropped if the other process is gone."""
        self.link.send(self.destination, message)


@dataclass(frozen=True, slots=True)
class Departed:
    """Worker ``sender`` will send nothing more in step k (it failed)."""

    sender: int
    receiver: int
    k: int


class Mailbox:
    """The inbox of one worker: a thread-safe queue plus the early messages it holds.

    Args:
        clock: Station time; deadlines are waited for on it (:func:`as_clock`).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._queue: deque[Any] = deque()
        self._arrived = threading.Condition(threading.Lock())
        self._held: list[Any] = []
        self._clock = as_clock(clock)

    def put(self, message: object) -> None:
        """Deliver ``message`` (any thread)."""
        with self._arrived:
            self._queue.append(message)
            self._arrived.notify()

    def _has_mail(self) -> bool:
        return bool(self._queue)

    def _next(self, deadline_s: float) -> tuple[bool, object]:
        """(True, the next message delivered), or (False, None) once ``deadline_s`` has
        passed with none; a message already there is taken after the deadline too."""
        with self._arrived:
            if self._clock.wait_for(self._arrived, self._has_mail, deadline_s):
                return True, self._queue.popleft()
        return False, None

    def get(self, deadline_s: float) -> object | None:
        """The next message not held back, or None once ``deadline_s`` has passed."""
        if self._held:
            return self._held.pop(0)
        return self._next(deadline_s)[1]

    def collect(
        self,
        accept: Callable[[object], bool],
        keep: Callable[[object], bool],
        senders: Collection[int],
        deadline_s: float,
        step: int | None = None,
    ) -> list[Any]:
        """Messages for which ``accept`` holds, one per sender in ``senders``.

        Waits until every sender has delivered or the deadline passes. Messages that
        ``keep`` says belong to a later phase are held for the next call; everything
        else (stale iterations, duplicates) is dropped. A :class:`Departed` notice of
        step ``step`` takes its sender off the list (and is held for later phases).
        """
        wanted = set(senders)
        got: dict[int, Any] = {}
        later: list[Any] = []
        held, self._held = self._held, []
        pending = list(held)
        while wanted - got.keys():
            if pending:
                msg: object | None = pending.pop(0)
            else:
                arrived, msg = self._next(deadline_s)
                if not arrived:
                    break
            if isinstance(msg, Departed):
                # The sender gave up on this step: nobody waits for it any more.
                if step is None or msg.k == step:
                    wanted.discard(msg.sender)
                    later.append(msg)
                elif msg.k > step:
                    later.append(msg)
                continue
            if accept(msg):
                sender = int(getattr(msg, "sender", -1))
                if sender in wanted and sender not in got:
                    got[sender] = msg
                    continue
            if keep(msg):  # a later phase's (or a second message of one sender)
                later.append(msg)
        self._held = later + pending
        return [got[s] for s in sorted(got)]


def put_all(boxes: Mapping[int, Inbox], items: Iterable[tuple[int, object]]) -> int:
    """Deliver each ``(receiver, message)`` to ``boxes[receiver]`` (dropped if none);
    the messages for one pipe to another process go as one write, before those for
    this process. Returns how many were delivered."""
    batches: dict[int, tuple[BatchLink, list[tuple[int, object]]]] = {}
    here: list[tuple[Inbox, object]] = []
    for receiver, message in items:
        box = boxes.get(receiver)
        if box is None:
            continue
        if isinstance(box, RemoteInbox):
            batches.setdefault(id(box.link), (box.link, []))[1].append((box.destination, message))
        else:
            here.append((box, message))
    for link, batch in batches.values():  # first, so that the other processes start
        link.send_batch(batch)
    for box, message in here:
        box.put(message)
    return len(here) + sum(len(b) for _, b in batches.values())


class QueueTransport:
    """Carries ADMM messages between worker threads, one mailbox per vehicle index.

    ``mailboxes`` is used as given, not copied: its owner may move a vehicle's inbox
    (a worker taken back from a controller process that failed to start).
    """

    def __init__(self, mailboxes: Mapping[int, Inbox]) -> None:
        self._boxes = mailboxes
        self.sent = 0

    def send(self, message: Message | Departed) -> None:
        """Deliver ``message`` to its receiver's mailbox (dropped if it has none)."""
        box = self._boxes.get(message.receiver)
        if box is not None:
            box.put(message)
            self.sent += 1

    def send_all(self, messages: Iterable[Message | Departed]) -> None:
        """Deliver ``messages``; those for one other process go as one write."""
        self.sent += put_all(self._boxes, ((m.receiver, m) for m in messages))


__all__ = [
    "Clock",
    "Departed",
    "Inbox",
    "Mailbox",
    "QueueTransport",
    "SimulatedClock",
    "WallClock",
    "as_clock",
    "put_all",
]
