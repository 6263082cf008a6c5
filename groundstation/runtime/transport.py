"""Message transport between controller worker threads.

Each worker owns one :class:`Mailbox`; the only way to reach another worker is to put
a frozen message into its mailbox through :class:`QueueTransport`. Workers wait for
the messages of one ADMM phase with a deadline and keep early messages (of a later
phase) for later, so a slow neighbour never makes a worker read stale data.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from groundstation.control.admm import Message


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
    """The inbox of one worker: a thread-safe queue plus the early messages it holds."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._held: list[Any] = []
        self._clock = clock

    def put(self, message: object) -> None:
        """Deliver ``message`` (any thread)."""
        self._queue.put(message)

    def get(self, deadline_s: float) -> object | None:
        """The next message not held back, or None once ``deadline_s`` has passed."""
        if self._held:
            return self._held.pop(0)
        timeout = deadline_s - self._clock()
        if timeout <= 0.0:
            try:
                return self._queue.get_nowait()
            except queue.Empty:
                return None
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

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
                timeout = deadline_s - self._clock()
                try:
                    msg = (
                        self._queue.get(timeout=timeout)
                        if timeout > 0.0
                        else self._queue.get_nowait()
                    )
                except queue.Empty:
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


__all__ = ["Departed", "Inbox", "Mailbox", "QueueTransport", "put_all"]
